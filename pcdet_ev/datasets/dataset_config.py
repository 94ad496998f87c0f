"""Declared DATA_CONFIG keys of datasets, checked when a dataset is built and when a tool loads
a config.

Every registered dataset class declares the keys it reads, as the model modules do
(pcdet_ev.models.module_config), in one class attribute:

    CONFIG_KEYS = {"KEY": "one line: type, default, meaning", "EVENTS": Section(...), ...}

A value is either a one-line description (a leaf key), a `Section` (a nested mapping with its
own keys; `mode=True` for OpenPCDet's mode values: a plain value or `{train: .., test: ..}`) or
a `StepList` (a list of `{NAME: step, ...}` entries, each step with its own keys: the
DATA_PROCESSOR and DATA_AUGMENTOR.AUG_CONFIG_LIST queues). `NAME` is always allowed in a step.

`check_dataset_cfg(cls, cfg, key_path, where)` raises one-line ConfigError for the first
undeclared key, naming the file (`where`, when known), the key path
(`DATA_CONFIG.EVENTS.NUM_BIN`) and the allowed keys. `check_config_keys(cfg, where)` checks the
DATA_CONFIG of a whole config (or a dataset config file's top level) when its DATASET names a
registered class; a config naming a class pcdet_ev does not have (OpenPCDet's WaymoDataset) is
left unchecked and fails only when built. `describe_dataset(cls)` prints the declared keys
(`python -m pcdet_ev.config --describe EvWaymoDataset`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, List, Optional

from ..config.errors import ConfigError

__all__ = [
    "GENERATOR_KEYS",
    "MODE_KEYS",
    "OPENPCDET_DATASET_KEYS",
    "Section",
    "StepList",
    "check_config_keys",
    "check_dataset_cfg",
    "check_section",
    "describe_dataset",
    "mode_section",
]


@dataclass(frozen=True)
class Section:
    """A nested mapping key: `doc` (type, default, meaning) and its own declared `keys`.

    With `mode` the value may also be a plain (non-mapping) value; `None` is always accepted
    (a section switched off)."""

    doc: str
    keys: Mapping[str, Any] = field(default_factory=dict)
    mode: bool = False


@dataclass(frozen=True)
class StepList:
    """A list of `{NAME: step, ...}` entries; `steps` maps each known NAME to its keys.
    `disabled_key` names a sibling key listing step NAMEs that are skipped (and not checked)."""

    doc: str
    steps: Mapping[str, Mapping[str, Any]]
    disabled_key: Optional[str] = None


MODE_KEYS = {"train": "the value in training", "test": "the value in testing"}


def mode_section(doc: str) -> Section:
    """A key whose value is a plain value or OpenPCDet's `{train: .., test: ..}`."""
    return Section(doc, MODE_KEYS, mode=True)


# OpenPCDet keys its dataset configs carry (tools/cfgs/dataset_configs/waymo_dataset.yaml and
# the KITTI ones): accepted so that such a config loads with DATASET: EvWaymoDataset, not read.
OPENPCDET_DATASET_KEYS = {
    "PROCESSED_DATA_TAG": "str: OpenPCDet's processed-data folder name; accepted, not read",
    "INFO_PATH": "{train: [..], test: [..]}: OpenPCDet's info pickles; accepted, not read "
    "(the infos are found by DATA_SPLIT)",
    "SAMPLED_INTERVAL": "{train: int, test: int}: OpenPCDet's frame subsampling; accepted, not "
    "read (every info is used)",
    "FILTER_EMPTY_BOXES_FOR_TRAIN": "bool: OpenPCDet key; accepted, not read",
    "DISABLE_NLZ_FLAG_ON_POINTS": "bool: OpenPCDet key; accepted, not read",
    "USE_SHARED_MEMORY": "bool: OpenPCDet key; accepted, not read",
    "SHARED_MEMORY_FILE_LIMIT": "int: OpenPCDet key; accepted, not read",
}

# GENERATOR (cfgs/dataset_configs/ev_synth_dataset.yaml): how `python -m
# pcdet_ev.datasets.synthetic --cfg CFG` generates the dataset; its flags override each key.
GENERATOR_KEYS = {
    "SEQUENCES": Section(
        "int or {train: int, val: int}, default 64 (val a quarter): sequences (--sequences is "
        "the total, --val the val part)",
        {"train": "int >= 0: train sequences", "val": "int >= 0: val sequences"},
        mode=True,
    ),
    "FRAMES": "int >= 1, default 20: active frames (10 Hz) per sequence (--frames)",
    "SEED": "int, default 0: generator seed (--seed)",
    "IMAGE_SHAPE": "[H, W] int, default [240, 320]: image_0 and event sensor size in px "
    "(--height, --width)",
    "HFOV_DEG": "float in [10, 150], default 70.0: camera horizontal field of view (--hfov-deg)",
    "MAX_SUBSTEPS": "int >= 1, default 8: renders per 100 ms interval fed to ESIM (--max-substeps)",
    "ORACLE": "bool, default False: also write sensors at blind times (--oracle)",
    "VOXELS": "bool, default False: also write voxel/*.npz event grids (--voxels)",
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
    if value is None or isinstance(spec, str):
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
    raise TypeError(f"{owner}.CONFIG_KEYS[{path}]: expected str, Section or StepList, got {spec!r}")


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
        step_keys = {"NAME": "str: the step", **spec.steps[name]}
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


def _describe_keys(declared: Mapping[str, Any], indent: str) -> List[str]:
    lines = []
    for key in sorted(declared):
        spec = declared[key]
        if isinstance(spec, str):
            lines.append(f"{indent}{key}: {spec}")
        elif isinstance(spec, Section):
            lines.append(f"{indent}{key}: {spec.doc}")
            if spec.keys is not MODE_KEYS:
                lines.extend(_describe_keys(spec.keys, indent + "  "))
        elif isinstance(spec, StepList):
            lines.append(f"{indent}{key}: {spec.doc}")
            for step in sorted(spec.steps):
                lines.append(f"{indent}  - NAME: {step}")
                keys = spec.steps[step]
                if not keys:
                    lines.append(f"{indent}      (no keys besides NAME)")
                lines.extend(_describe_keys(keys, indent + "      "))
    return lines


def describe_dataset(cls: Any) -> str:
    """The declared keys of dataset class `cls`, nested sections indented, for
    `python -m pcdet_ev.config --describe NAME`."""
    name = getattr(cls, "__name__", str(cls))
    doc = (getattr(cls, "__doc__", None) or "").strip().splitlines()
    lines = [f"{name}: {doc[0] if doc else ''}".rstrip()]
    declared = dataset_keys(cls)
    if not declared:
        lines.append("  (no declared config keys)")
    lines.extend(_describe_keys(declared, "  "))
    return "\n".join(lines)
