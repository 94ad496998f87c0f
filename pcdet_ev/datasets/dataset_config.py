"""Declared DATA_CONFIG keys of datasets, checked when a dataset is built and when a tool loads
a config.

Every registered dataset class declares the keys it reads, as the model modules do
(pcdet_ev.models.module_config), in one class attribute:

    CONFIG_KEYS = {"KEY": Key(type, default, doc), "EVENTS": Section(...), ...}

An entry (pcdet_ev.config.keys) is a `Key` (a leaf key: its type, default and meaning; a plain
one-line string is still accepted), a `Section` (a nested mapping with its own keys;
`mode=True` for OpenPCDet's mode values: a plain value or `{train: .., test: ..}`), a `MapOf`
(names the config chooses, each a section with the same keys) or a `StepList` (a list of
`{NAME: step, ...}` entries, each step with its own keys: the DATA_PROCESSOR and
DATA_AUGMENTOR.AUG_CONFIG_LIST queues). `NAME` is always allowed in a step. The code reads a
default from the declaration (`pcdet_ev.config.keys.read`).

`check_dataset_cfg(cls, cfg, key_path, where)` raises one-line ConfigError for the first
undeclared key, naming the file (`where`, when known), the key path
(`DATA_CONFIG.EVENTS.NUM_BIN`) and the allowed keys. `check_config_keys(cfg, where)` checks the
DATA_CONFIG of a whole config (or a dataset config file's top level) when its DATASET names a
registered class; a config naming a class pcdet_ev does not have (OpenPCDet's WaymoDataset) is
left unchecked and fails only when built. `describe_dataset(cls)` prints the declared keys
(`python tools/print_config.py --describe EvWaymoDataset`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ..config.errors import ConfigError
from ..config.keys import (
    MODE_KEYS,
    OPTIONAL,
    REQUIRED,
    Key,
    MapOf,
    Section,
    StepList,
    describe_keys,
    mode_section,
)

__all__ = [
    "GENERATOR_KEYS",
    "MODE_KEYS",
    "OPENPCDET_DATASET_KEYS",
    "MapOf",
    "Section",
    "StepList",
    "check_config_keys",
    "check_dataset_cfg",
    "check_section",
    "describe_dataset",
    "mode_section",
]


# OpenPCDet keys its dataset configs carry (tools/cfgs/dataset_configs/waymo_dataset.yaml and
# the KITTI ones): accepted so that such a config loads with DATASET: EvWaymoDataset, not read.
_NOT_READ = "accepted, not read"
OPENPCDET_DATASET_KEYS = {
    "PROCESSED_DATA_TAG": Key(
        "str", OPTIONAL, f"OpenPCDet's processed-data folder name; {_NOT_READ}"
    ),
    "INFO_PATH": Key(
        "{train: [..], test: [..]}",
        OPTIONAL,
        f"OpenPCDet's info pickles; {_NOT_READ} (the infos are found by DATA_SPLIT)",
    ),
    "SAMPLED_INTERVAL": Key(
        "int >= 1 or {train: int, test: int}",
        OPTIONAL,
        "OpenPCDet's frame subsampling: every k-th info of the split (over its sequences in "
        "split-file order, as OpenPCDet; 1 or absent: all); the skipped frames still give "
        "the event history",
    ),
    "FILTER_EMPTY_BOXES_FOR_TRAIN": Key("bool", OPTIONAL, f"OpenPCDet key; {_NOT_READ}"),
    "DISABLE_NLZ_FLAG_ON_POINTS": Key("bool", OPTIONAL, f"OpenPCDet key; {_NOT_READ}"),
    "USE_SHARED_MEMORY": Key("bool", OPTIONAL, f"OpenPCDet key; {_NOT_READ}"),
    "SHARED_MEMORY_FILE_LIMIT": Key("int", OPTIONAL, f"OpenPCDet key; {_NOT_READ}"),
}

# GENERATOR (cfgs/dataset_configs/ev_synth_dataset.yaml): how `python -m
# pcdet_ev.datasets.synthetic --cfg CFG` generates the dataset; its flags override each key, and
# these defaults are the CLI's (a test checks HFOV_DEG and MAX_SUBSTEPS against GeneratorConfig).
GENERATOR_KEYS = {
    "SEQUENCES": Section(
        Key(
            "int or {train: int, val: int}",
            64,
            "sequences (--sequences is the total, --val the val part)",
            default_doc="val a quarter",
        ),
        {
            "train": Key("int >= 0", 0, "train sequences"),
            "val": Key("int >= 0", 0, "val sequences"),
        },
        mode=True,
    ),
    "VERSION": Key(
        "1 or 2",
        1,
        "world: 1 the straight road, 2 the city with a causal 1 px event camera "
        "(--generator-version; docs/DATASETS.md)",
    ),
    "LABEL_FRAME": Key(
        "active or sensor_at_t",
        OPTIONAL,
        "frame of the blind-time labels written (--label-frame)",
        default_doc="the version's: 1 active, 2 sensor_at_t",
    ),
    "FRAMES": Key("int >= 1", 20, "active frames (10 Hz) per sequence (--frames)"),
    "SEED": Key("int", 0, "generator seed (--seed)"),
    "IMAGE_SHAPE": Key(
        "[H, W] int >= 8", [240, 320], "image_0 and event sensor size in px (--height, --width)"
    ),
    "HFOV_DEG": Key("float in [10, 150]", 70.0, "camera horizontal field of view (--hfov-deg)"),
    "MAX_SUBSTEPS": Key(
        "int >= 1", 8, "version 1: renders per 100 ms interval fed to ESIM (--max-substeps)"
    ),
    "ORACLE": Key("bool", False, "also write sensors at blind times (--oracle)"),
    "VOXELS": Key("bool", False, "also write voxel/*.npz event grids (--voxels)"),
}


def _fail(where: str, message: str) -> ConfigError:
    return ConfigError(f"{where}: {message}" if where else message)


def _join(path: str, key: Any) -> str:
    return f"{path}.{key}" if path else str(key)


def _check_keys(
    cfg: Mapping, declared: Mapping[str, Any], path: str, owner: str, where: str
) -> None:
    """Checks the keys of mapping `cfg` (at `path`) against `declared`, recursing into
    sections and step lists."""
    for key in cfg:
        if key not in declared:
            allowed = ", ".join(sorted(declared)) or "none"
            raise _fail(
                where,
                f"{_join(path, key)}: unknown key {key!r} for {owner} (allowed: {allowed})",
            )
        _check_value(cfg[key], declared[key], _join(path, key), owner, where, cfg)


def _check_value(value: Any, spec: Any, path: str, owner: str, where: str, parent: Mapping) -> None:
    if value is None or isinstance(spec, (str, Key)):
        return
    if isinstance(spec, MapOf):
        if not isinstance(value, Mapping):
            raise _fail(where, f"{path}: expected a mapping, got {type(value).__name__}")
        for name, sub in value.items():
            _check_value(sub, Section(spec.doc, spec.keys), _join(path, name), owner, where, value)
        return
    if isinstance(spec, Section):
        if isinstance(value, Mapping):
            _check_keys(value, spec.keys, path, owner, where)
        elif not spec.mode:
            raise _fail(where, f"{path}: expected a mapping, got {type(value).__name__}")
        return
    if isinstance(spec, StepList):
        _check_steps(value, spec, path, owner, where, parent)
        return
    raise TypeError(
        f"{owner}.CONFIG_KEYS[{path}]: expected a Key, str, Section, MapOf or StepList, "
        f"got {spec!r}"
    )


def _check_steps(
    value: Any, spec: StepList, path: str, owner: str, where: str, parent: Mapping
) -> None:
    if not isinstance(value, (list, tuple)):
        raise _fail(where, f"{path}: expected a list of {{NAME: ...}} steps, got {value!r}")
    disabled = set((parent.get(spec.disabled_key) if spec.disabled_key else None) or [])
    known = ", ".join(sorted(spec.steps))
    for i, entry in enumerate(value):
        at = f"{path}[{i}]"
        if not isinstance(entry, Mapping) or "NAME" not in entry:
            raise _fail(where, f"{at}: expected a mapping with NAME (known: {known})")
        name = entry["NAME"]
        if name in disabled:
            continue  # never run, so its keys are not read
        if name not in spec.steps:
            raise _fail(where, f"{at}.NAME: unknown step {name!r} (known: {known})")
        step_keys = {"NAME": Key("str", REQUIRED, "the step"), **spec.steps[name]}
        _check_keys(entry, step_keys, at, f"{owner} {name}", where)


def check_section(
    cfg: Any, declared: Mapping[str, Any], key_path: str, owner: str, where: str = ""
) -> None:
    """Like check_dataset_cfg for one section with its own table (e.g. GENERATOR_KEYS)."""
    if not isinstance(cfg, Mapping):
        raise _fail(where, f"{key_path}: expected a mapping, got {type(cfg).__name__}")
    _check_keys(cfg, declared, key_path, owner, where)


def dataset_keys(cls: Any) -> Mapping[str, Any]:
    """The CONFIG_KEYS a dataset class declares (an empty mapping when it declares none)."""
    return getattr(cls, "CONFIG_KEYS", None) or {}


def check_dataset_cfg(cls: Any, cfg: Any, key_path: str = "DATA_CONFIG", where: str = "") -> None:
    """Raises one-line ConfigError for the first key of dataset config `cfg` (at `key_path`,
    "" for a dataset config file's top level) that `cls.CONFIG_KEYS` does not declare, at any
    level. `where` (the config file, when known) starts the message."""
    if cfg is None:
        return
    name = getattr(cls, "__name__", str(cls))
    if not isinstance(cfg, Mapping):
        raise _fail(where, f"{key_path or 'config'}: expected a mapping, got {type(cfg).__name__}")
    _check_keys(cfg, dataset_keys(cls), key_path, name, where)


def check_config_keys(cfg: Mapping, where: str = "") -> None:
    """Checks the dataset keys of a loaded config: `DATA_CONFIG` of a model config, or the top
    level of a dataset config file (one with DATASET and no DATA_CONFIG). Nothing is checked
    when there is no DATASET or it names a class pcdet_ev does not have (building it fails)."""
    from ..registry import DATASET, UnknownModuleError

    data_cfg = cfg.get("DATA_CONFIG") if isinstance(cfg, Mapping) else None
    key_path = "DATA_CONFIG"
    if data_cfg is None and isinstance(cfg, Mapping) and "DATASET" in cfg:
        data_cfg, key_path = cfg, ""
    if not isinstance(data_cfg, Mapping) or not isinstance(data_cfg.get("DATASET"), str):
        return
    try:
        cls = DATASET.get(data_cfg["DATASET"])
    except UnknownModuleError:
        return  # not a pcdet_ev dataset (OpenPCDet's WaymoDataset): building it fails
    check_dataset_cfg(cls, data_cfg, key_path, where)


def describe_dataset(cls: Any) -> str:
    """The declared keys of dataset class `cls`, nested sections indented, for
    `python tools/print_config.py --describe NAME`."""
    name = getattr(cls, "__name__", str(cls))
    doc = (getattr(cls, "__doc__", None) or "").strip().splitlines()
    lines = [f"{name}: {doc[0] if doc else ''}".rstrip()]
    declared = dataset_keys(cls)
    if not declared:
        lines.append("  (no declared config keys)")
    lines.extend(describe_keys(declared, "  "))
    return "\n".join(lines)
