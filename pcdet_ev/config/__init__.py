"""Configs, OpenPCDet's way: `_BASE_CONFIG_` inheritance, `--set` overrides, CUSTOM_IMPORTS and
the declared keys of every module checked at load.

``load_config(path, set_cfgs)`` is the one door: every tool, benchmark and
``StreamingDetector.from_config`` loads a config through it. The pieces below it:

- ``loader``: YAML in and out (`_BASE_CONFIG_`, duplicate keys, `1e-3` as a float), `--set`
  (``cfg_from_list``), CUSTOM_IMPORTS (``import_custom_modules``), logging and saving;
- ``errors``: ``ConfigError``, one line naming the file and the key;
- ``keys``: the declared keys as data (``Key(type, default, doc)``, ``Section``, ``StepList``,
  ``MapOf``), ``read(cfg, KEYS, name)`` (a value or its declared default), ``--describe`` lines
  and the markdown tables of docs/CONFIGS.md;
- ``values``: the typed reads every module checks its values with (``flag``, ``integer``,
  ``number``, ``int_list``, ``number_list``, ``check_keys``, ...).

Library modules import these directly (they sit below everything); ``load_config`` sits above
the datasets, models and training, whose key checks it runs (imported when it runs).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import Any, Callable, Optional, Sequence

from easydict import EasyDict

from .errors import ConfigError, ConfigFileNotFoundError
from .loader import (
    BASE_KEY,
    CONFIG_SEARCH_ROOTS,
    CUSTOM_IMPORTS_KEY,
    ROOT_DIR,
    PathLike,
    add_set_argument,
    cfg,
    cfg_from_list,
    cfg_from_yaml_file,
    config_to_yaml,
    import_custom_modules,
    log_config_to_file,
    save_config_to_file,
)
from .official import is_official_config, translate_official_config
from .values import check_keys

__all__ = [
    "BASE_KEY",
    "CONFIG_SEARCH_ROOTS",
    "CUSTOM_IMPORTS_KEY",
    "ROOT_DIR",
    "ConfigError",
    "ConfigFileNotFoundError",
    "add_set_argument",
    "cfg",
    "cfg_from_list",
    "cfg_from_yaml_file",
    "check_loaded_config",
    "config_to_yaml",
    "import_custom_modules",
    "load_config",
    "log_config_to_file",
    "save_config_to_file",
    "translate_official_config",
]


def _model_name(config: Mapping) -> str:
    model = config.get("MODEL")
    if isinstance(model, Mapping):
        return str(model.get("NAME"))
    return f"{config.get('DATASET')} (a dataset config)"


# The top level of a model config (OpenPCDet's): anything else is a typo.
MODEL_CONFIG_KEYS = ("CLASS_NAMES", "DATA_CONFIG", "MODEL", "OPTIMIZATION", "CUSTOM_IMPORTS")


def check_loaded_config(config: Any, where: str = "") -> None:
    """Every declared key of a loaded config: a model config's top level (MODEL_CONFIG_KEYS),
    DATA_CONFIG (or a dataset config file's top
    level) against its DATASET class, MODEL against its DETECTOR and each section's module,
    OPTIMIZATION against the optimizer builder's keys. One-line ConfigError naming `where` (the
    file), the key path and the allowed keys; names pcdet_ev does not have are left to fail when
    built."""
    # Imported here: the checks live with the classes they check, above this package.
    from ..datasets.dataset_config import check_config_keys
    from ..models.module_config import check_model_keys
    from ..training.optimization import check_optimization_cfg

    if isinstance(config, Mapping) and "MODEL" in config:
        # a typo here (OPTIMISATION:) would otherwise train silently with the defaults
        check_keys(
            config,
            MODEL_CONFIG_KEYS,
            where or "config",
            owner="a model config's top level",
            also=("TAG", "EXP_GROUP_PATH", "ROOT_DIR", "LOCAL_RANK"),  # set by the tools
        )
    check_config_keys(config, where=where)
    check_model_keys(config, where=where)
    if isinstance(config, Mapping) and config.get("OPTIMIZATION") is not None:
        check_optimization_cfg(config["OPTIMIZATION"], where=where)


def load_config(
    path: PathLike,
    set_cfgs: Optional[Sequence[Any]] = None,
    strict_official: bool = False,
    report: Optional[Callable[[str], None]] = None,
) -> EasyDict:
    """The resolved config of `path`: YAML with every `_BASE_CONFIG_`; an official Ev-3DOD
    config translated into pcdet_ev's (``official.translate_official_config``: one line per
    substitution and note through `report`, stderr by default; strict_official makes any
    substitution a ConfigError); then the `--set` pairs `set_cfgs` ([KEY, VALUE, ...], pcdet_ev
    keys), then the modules of CUSTOM_IMPORTS imported (they register themselves), then every
    declared key checked (``check_loaded_config``). Errors are one-line ConfigErrors naming the
    file and the key."""
    config = cfg_from_yaml_file(path)
    if is_official_config(config):
        translation = translate_official_config(config, str(path), strict=strict_official)
        config = translation.config
        say = report or (lambda line: print(line, file=sys.stderr))
        say(
            f"{path}: an official Ev-3DOD config, built as pcdet_ev's "
            f"{_model_name(config)} ({len(translation.substitutions)} substitutions, "
            f"{len(translation.notes)} notes)"
        )
        for line in translation.lines():
            say(f"  {line}")
    if set_cfgs:
        cfg_from_list(list(set_cfgs), config)
    import_custom_modules(config)
    check_loaded_config(config, where=str(path))
    return config
