"""OpenPCDet-compatible YAML configs: `_BASE_CONFIG_` inheritance, `--set` overrides, logging.

Configs are values: `cfg_from_yaml_file(path)` returns a new EasyDict and touches nothing global.
`cfg_from_yaml_file(path, cfg)` merges into the EasyDict it is given and returns it, as OpenPCDet
users call it with their global `cfg`. The module-level `cfg` (ROOT_DIR, LOCAL_RANK) exists for
OpenPCDet familiarity only; the loader never writes to it unless it is passed in.

`_BASE_CONFIG_` may appear in any mapping of the tree (the usual `DATA_CONFIG: {_BASE_CONFIG_: ..}`
or at the top level), and bases may have bases. A base path is looked up relative to the including
file's folder, then to each folder above it (so OpenPCDet's own tree loads unchanged: its bases
are relative to its tools/ folder), then to each folder in `CONFIG_SEARCH_ROOTS` (the repo root,
then the repo's `cfgs/`); never relative to the working directory alone. The base mapping is
loaded first, then the including mapping's other keys are merged on top: mappings merge key by
key, every other value (lists included) replaces the base value whole. The resolved config has
no `_BASE_CONFIG_` keys left in it.

`pcdet_ev.config.load_config` is the door every tool uses: this, then CUSTOM_IMPORTS and the
key checks. `tools/print_config.py CFG [--set ...]` prints a resolved config.
"""

from __future__ import annotations

import argparse
import ast
import copy
import importlib
import logging
import os
import re
from collections.abc import Mapping, MutableMapping
from pathlib import Path
from types import ModuleType
from typing import Any, List, Optional, Sequence, Tuple, Union

import yaml
from easydict import EasyDict

from .errors import ConfigError, ConfigFileNotFoundError
from .values import is_int, is_number

__all__ = [
    "BASE_KEY",
    "CONFIG_SEARCH_ROOTS",
    "ROOT_DIR",
    "ConfigError",
    "add_set_argument",
    "ConfigFileNotFoundError",
    "cfg",
    "cfg_from_list",
    "cfg_from_yaml_file",
    "config_to_yaml",
    "import_custom_modules",
    "log_config_to_file",
    "save_config_to_file",
]

PathLike = Union[str, "os.PathLike[str]"]

BASE_KEY = "_BASE_CONFIG_"
CUSTOM_IMPORTS_KEY = "CUSTOM_IMPORTS"

# The repo root is the folder holding pcdet_ev/ (and cfgs/).
ROOT_DIR = Path(__file__).resolve().parents[2]

# Read at call time, so tests (and embedding projects) can point the fallback lookup elsewhere.
CONFIG_SEARCH_ROOTS: List[Path] = [ROOT_DIR, ROOT_DIR / "cfgs"]

# OpenPCDet's global cfg, kept for familiarity; nothing in this module writes to it.
cfg = EasyDict({"ROOT_DIR": ROOT_DIR, "LOCAL_RANK": 0})

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- YAML in and out

# YAML 1.1 (PyYAML) reads `1e-3` as a string; configs mean a float (OpenPCDet's LR: 1e-3 trap).
_SCI_FLOAT = re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$")


class _Loader(yaml.SafeLoader):
    """safe_load plus scientific floats without a dot and an error on duplicate keys."""


class _Dumper(yaml.SafeDumper):
    """safe_dump that knows the same float spelling, so a string '1e-3' is written quoted."""


_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _SCI_FLOAT, list("-+0123456789"))
_Dumper.add_implicit_resolver("tag:yaml.org,2002:float", _SCI_FLOAT, list("-+0123456789"))


def _construct_mapping_no_duplicates(loader: _Loader, node: yaml.MappingNode) -> dict:
    seen = set()
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(key_node, yaml.ScalarNode):
            continue
        key = loader.construct_object(key_node, deep=True)
        if key in seen:
            # PyYAML keeps the last one silently, so half of a repeated section would vanish.
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark
            )
        seen.add(key)
    return loader.construct_mapping(node, deep=True)


_Loader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping_no_duplicates
)


def _yaml_error_message(path: Path, exc: yaml.YAMLError) -> str:
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(path)
        detail = exc.problem or exc.context or "invalid YAML"
        if exc.context and exc.problem:
            detail = f"{exc.problem} ({exc.context})"
        return f"{where}: invalid YAML: {detail}"
    return f"{path}: invalid YAML: {exc}"


def _load_yaml(path: Path) -> dict:
    """Reads one YAML file whose top level must be a mapping (an empty file is `{}`)."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read config file: {exc}") from exc
    try:
        data = yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise ConfigError(_yaml_error_message(path, exc)) from exc
    except RecursionError:
        raise ConfigError(
            f"{path}: invalid YAML: nested too deeply to read (thousands of levels of brackets "
            "or keys; a config is a few levels deep)"
        ) from None
    if data is None:
        return {}
    _check_expanded_size(data, path)
    if not isinstance(data, dict):
        raise ConfigError(
            f"{path}: the top level of a config must be a mapping of KEY: value, "
            f"got {type(data).__name__}"
        )
    return data


MAX_CONFIG_NODES = 200_000  # values of a config once its aliases are expanded


def _check_expanded_size(data: Any, path: Path) -> None:
    """Refuses a YAML whose aliases expand it beyond MAX_CONFIG_NODES values (an "alias bomb":
    460 bytes can stand for billions), counted without expanding (each shared node once)."""
    sizes: dict = {}

    def size(value: Any, depth: int) -> int:
        key = id(value)
        if key in sizes:
            return sizes[key]
        if depth > 500:
            raise ConfigError(f"{path}: invalid YAML: nested more than 500 levels deep")
        if isinstance(value, dict):
            n = 1 + sum(size(k, depth + 1) + size(v, depth + 1) for k, v in value.items())
        elif isinstance(value, list):
            n = 1 + sum(size(v, depth + 1) for v in value)
        else:
            return 1
        sizes[key] = n
        if n > MAX_CONFIG_NODES:
            raise ConfigError(
                f"{path}: invalid YAML: its aliases expand it to more than {MAX_CONFIG_NODES:,} "
                "values (an alias bomb?); a config holds a few thousand"
            )
        return n

    size(data, 0)


def _to_plain(value: Any, key_path: str) -> Any:
    """Turns EasyDicts, Paths, tuples and numpy/torch values into plain YAML-safe data."""
    if isinstance(value, Mapping):
        return {k: _to_plain(v, _join(key_path, k)) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v, f"{key_path}[{i}]") for i, v in enumerate(value)]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "tolist"):  # numpy arrays and scalars, torch tensors
        return _to_plain(value.tolist(), key_path)
    raise ConfigError(
        f"cannot write {key_path or 'config'} to YAML: unsupported type {type(value).__name__}"
    )


def config_to_yaml(config: Mapping) -> str:
    """The config as YAML text, keys in config order; loads back to an equal dict."""
    return yaml.dump(
        _to_plain(config, ""),
        Dumper=_Dumper,
        sort_keys=False,
        default_flow_style=None,
        allow_unicode=True,
        width=100,
    )


# --------------------------------------------------------------------------- _BASE_CONFIG_


def _join(prefix: str, key: Any) -> str:
    return f"{prefix}.{key}" if prefix else str(key)


def _type_name(value: Any) -> str:
    return "dict" if isinstance(value, Mapping) else type(value).__name__


def _candidates(name: PathLike, including_dir: Optional[Path]) -> List[Path]:
    rel = Path(name).expanduser()
    if rel.is_absolute():
        return [rel]
    # The including file's folder, then each folder above it (OpenPCDet's configs name bases
    # relative to its tools/ folder, an ancestor of the including file), then the search roots.
    ancestors = [including_dir, *including_dir.parents] if including_dir is not None else []
    dirs = ancestors + [Path(r) for r in CONFIG_SEARCH_ROOTS]
    out: List[Path] = []
    for d in dirs:
        cand = d / rel
        if cand not in out:
            out.append(cand)
    return out


def _find_base(value: Any, including_file: Path, key_path: str) -> Path:
    where = _join(key_path, BASE_KEY)
    if not isinstance(value, (str, os.PathLike)) or not os.fspath(value).strip():
        raise ConfigError(
            f"{including_file}: {where} must be a YAML file path, got {_type_name(value)} {value!r}"
        )
    tried = _candidates(value, including_file.parent)
    for cand in tried:
        if cand.is_file():
            return cand.resolve()
    raise ConfigFileNotFoundError(
        f"{including_file}: {where} '{os.fspath(value)}' not found "
        f"(tried: {', '.join(str(p) for p in tried)})"
    )


def _merge_value(
    dst: MutableMapping, key: str, val: Any, src_file: Path, base_desc: str, key_path: str
) -> None:
    """OpenPCDet's merge_new_config for one key: dicts merge key by key, the rest replaces."""
    if key in dst:
        old = dst[key]
        old_is_map, new_is_map = isinstance(old, Mapping), isinstance(val, Mapping)
        if old_is_map and new_is_map:
            for sub_key, sub_val in val.items():
                _merge_value(old, sub_key, sub_val, src_file, base_desc, _join(key_path, sub_key))
            return
        # None on either side is how a section is switched off (ROI_HEAD: null) or left for
        # the including file to fill in, so it is not a type clash.
        if old_is_map != new_is_map and old is not None and val is not None:
            raise ConfigError(
                f"{src_file}: wrong type for {key_path}: expected {_type_name(old)} "
                f"as in {base_desc}, got {_type_name(val)}"
            )
    dst[key] = val


def _resolve_value(value: Any, file: Path, chain: Tuple[Path, ...], key_path: str) -> Any:
    if isinstance(value, dict):
        return _resolve_mapping(value, file, chain, key_path)
    if isinstance(value, list):
        return [_resolve_value(v, file, chain, f"{key_path}[{i}]") for i, v in enumerate(value)]
    return value


def _resolve_mapping(node: dict, file: Path, chain: Tuple[Path, ...], key_path: str) -> dict:
    """A fresh dict for `node` with its `_BASE_CONFIG_` (and all bases below it) expanded."""
    out: dict = {}
    base_desc = None
    if BASE_KEY in node:
        base_path = _find_base(node[BASE_KEY], file, key_path)
        if base_path in chain:
            cycle = " -> ".join(str(p) for p in chain + (base_path,))
            raise ConfigError(f"{file}: _BASE_CONFIG_ cycle: {cycle}")
        base = _load_yaml(base_path)
        out = _resolve_mapping(base, base_path, chain + (base_path,), key_path)
        base_desc = f"base {base_path}"
    for key, val in node.items():
        if key == BASE_KEY:
            continue
        if not isinstance(key, str):
            # EasyDict turns keys into attributes, which must be strings.
            raise ConfigError(
                f"{file}: key {key!r} under {key_path or 'the top level'} is "
                f"{type(key).__name__}; config keys must be strings (quote it)"
            )
        sub_path = _join(key_path, key)
        resolved = _resolve_value(val, file, chain, sub_path)
        if base_desc is None:
            out[key] = resolved
        else:
            _merge_value(out, key, resolved, file, base_desc, sub_path)
    return out


def _find_config_file(cfg_file: PathLike) -> Path:
    given = Path(cfg_file).expanduser()
    tried = [given] if given.is_absolute() else [given] + _candidates(given, None)
    for cand in tried:
        if cand.is_file():
            return cand.resolve()
    raise ConfigFileNotFoundError(
        f"config file '{os.fspath(cfg_file)}' not found (tried: {', '.join(map(str, tried))})"
    )


def cfg_from_yaml_file(cfg_file: PathLike, cfg: Optional[MutableMapping] = None) -> EasyDict:
    """Loads `cfg_file` with every `_BASE_CONFIG_` expanded.

    With `cfg=None` the result is a new EasyDict. With a `cfg` (OpenPCDet's call
    `cfg_from_yaml_file(path, cfg)`) the file is merged into it by the same rules and it is
    returned. A relative `cfg_file` is tried from the working directory, then from
    `CONFIG_SEARCH_ROOTS`. Raises ConfigError (one line, naming file and key) on any problem.
    """
    path = _find_config_file(cfg_file)
    resolved = _resolve_mapping(_load_yaml(path), path, (path,), "")
    if cfg is None:
        return EasyDict(resolved)
    for key, val in resolved.items():
        _merge_value(cfg, key, val, path, "the cfg passed in", key)
    return cfg


# --------------------------------------------------------------------------- --set KEY VALUE


def _literal(raw: str) -> Any:
    try:
        return ast.literal_eval(raw)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        return raw


def _mismatch(key: str, current: Any, raw: Any, note: str = "") -> ConfigError:
    expected = _type_name(current)
    return ConfigError(
        f"--set {key}: expected {expected} (current value {current!r}), got '{raw}'{note}"
    )


def _number_list(items: Sequence[Tuple[Any, Optional[str]]], current: Sequence, key: str) -> list:
    """--set's rule for a numeric list's new elements (Python ints and floats in any order):
    all float when the current list or the new one holds a float (an int list widens), else
    ints."""
    new = []
    for i, (v, r) in enumerate(items):
        if not is_number(v, numpy=False):
            shown = r if r is not None else repr(v)
            kind = "float" if any(isinstance(c, float) for c in current) else "int or float"
            raise ConfigError(
                f"--set {key}[{i}]: expected {kind} (current value of {key}: {list(current)!r}),"
                f" got '{shown}'"
            )
        new.append(v)
    if any(isinstance(v, float) for v in list(current) + new):
        return [float(v) for v in new]
    return new


def _find_key(d: Mapping, name: str) -> Any:
    """The key of `d` spelled `name` on the command line (keys are matched as text)."""
    if name in d:
        return name
    for k in d:
        if str(k) == name:
            return k
    return None


def _unknown_key(full_key: str, name: str, level: str, d: Mapping) -> ConfigError:
    allowed = ", ".join(sorted(str(k) for k in d)) or "none"
    return ConfigError(
        f"--set {full_key}: unknown key '{name}' under {level or 'the top level'} "
        f"(allowed: {allowed})"
    )


def _convert(value: Any, raw: Optional[str], current: Any, key: str) -> Any:
    """`value` (literal_eval'd; `raw` is the text it came from, None when it came from a
    literal container) made to fit `current`'s type by OpenPCDet's --set rules."""
    shown = raw if raw is not None else repr(value)
    if current is None:
        return value
    if isinstance(current, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):  # YAML spelling
            return value.lower() == "true"
        raise _mismatch(key, current, shown, " (use True or False)")
    if isinstance(current, float):
        if is_number(value, numpy=False):
            return float(value)
        raise _mismatch(key, current, shown)
    if isinstance(current, int):
        if is_int(value, numpy=False):
            return value
        raise _mismatch(key, current, shown)
    if isinstance(current, str):
        if isinstance(value, str):
            return value
        raise _mismatch(key, current, shown, f" (quote it to pass a string: \"'{shown}'\")")
    if isinstance(current, Mapping):
        if isinstance(value, Mapping):
            pairs = [(k, v, None) for k, v in value.items()]
        elif isinstance(value, str) and raw is not None:
            pairs = []
            for item in raw.split(","):
                if ":" not in item:
                    raise _mismatch(key, current, shown, " (a dict takes 'k:v,k2:v2')")
                sub_key, sub_raw = (s.strip() for s in item.split(":", 1))
                pairs.append((sub_key, _literal(sub_raw), sub_raw))
        else:
            raise _mismatch(key, current, shown, " (a dict takes 'k:v,k2:v2')")
        updates = {}
        for sub_key, sub_val, sub_raw in pairs:
            found = _find_key(current, str(sub_key))
            if found is None:
                raise _unknown_key(_join(key, sub_key), str(sub_key), key, current)
            updates[found] = _convert(sub_val, sub_raw, current[found], _join(key, found))
        merged = copy.deepcopy(current)
        merged.update(updates)
        return merged
    if isinstance(current, (list, tuple)):
        if isinstance(value, (list, tuple)):
            items = [(v, None) for v in value]
        elif raw is not None:
            pieces = [s.strip() for s in raw.split(",")]
            items = [] if pieces == [""] else [(_literal(s), s) for s in pieces]
        else:
            raise _mismatch(key, current, shown)
        if len(current) == 0:
            return [v for v, _ in items]
        if all(is_number(c, numpy=False) for c in current):  # unlike OpenPCDet: cfg_from_list
            return _number_list(items, current, key)
        # OpenPCDet casts every element to the type of the existing element 0.
        return [_convert(v, r, current[0], f"{key}[{i}]") for i, (v, r) in enumerate(items)]
    if type(value) is type(current):
        return value
    raise _mismatch(key, current, shown)


def _apply_set(cfg_list: Sequence[Any], config: MutableMapping) -> None:
    for full_key, raw in zip(cfg_list[0::2], cfg_list[1::2]):
        if not isinstance(full_key, str) or not full_key:
            raise ConfigError(f"--set: a key must be a non-empty dotted name, got {full_key!r}")
        parts = full_key.split(".")
        d: Any = config
        level = ""
        for part in parts[:-1]:
            found = _find_key(d, part)
            if found is None:
                raise _unknown_key(full_key, part, level, d)
            d = d[found]
            level = _join(level, part)
            if not isinstance(d, MutableMapping):
                raise ConfigError(
                    f"--set {full_key}: {level} is a {_type_name(d)} ({d!r}), not a section"
                )
        found = _find_key(d, parts[-1])
        if found is None:
            raise _unknown_key(full_key, parts[-1], level, d)
        if isinstance(raw, str):
            new = _convert(_literal(raw), raw, d[found], full_key)
        else:  # called from Python with a ready value
            new = _convert(raw, None, d[found], full_key)
        if isinstance(d[found], MutableMapping) and isinstance(new, Mapping):
            # Keep the section object: code may hold a reference to it (model_cfg = cfg.MODEL).
            _update_in_place(d[found], new)
        else:
            d[found] = new


def _update_in_place(dst: MutableMapping, src: Mapping) -> None:
    for key, val in src.items():
        if isinstance(dst.get(key), MutableMapping) and isinstance(val, Mapping):
            _update_in_place(dst[key], val)
        else:
            dst[key] = val


def cfg_from_list(cfg_list: Sequence[Any], config: MutableMapping) -> None:
    """Applies `--set KEY VALUE ...` pairs to `config` in place (OpenPCDet's cfg_from_list).

    Keys are dotted and must exist. Values are literal_eval'd (else kept as text) and must fit
    the current type: int -> float is allowed, a dict takes "k:v,k2:v2" (merged), a list takes
    "a,b" or a literal list (elements cast to the type of element 0), bool takes True/False
    only, a None value takes anything. Nothing is changed unless every pair is valid.

    Unlike OpenPCDet, a list of numbers takes ints and floats in any order, whatever element 0
    is: `POINT_CLOUD_RANGE 0,-75.2,-2,75.2,75.2,4` fits `[0, -75.2, ...]` (OpenPCDet casts
    every element to int(element 0) and fails on -75.2). The new list is all float when the
    current or the new one holds a float (an int list widens), else all int; an error names
    the element and shows the whole current list.
    """
    if len(cfg_list) % 2 != 0:
        items = " ".join(map(str, cfg_list))
        raise ConfigError(f"--set needs KEY VALUE pairs, got {len(cfg_list)} items: {items}")
    # Dry run on a copy first, so a bad last pair leaves the config untouched.
    try:
        trial = copy.deepcopy(config)
    except (TypeError, copy.Error):  # something uncopyable in the cfg: apply pair by pair
        trial = None
    if trial is not None:
        _apply_set(cfg_list, trial)
    _apply_set(cfg_list, config)


# --------------------------------------------------------------------------- logging, saving


def log_config_to_file(
    cfg: Mapping, pre: str = "cfg", logger: Optional[logging.Logger] = None
) -> None:
    """Logs every leaf as `pre.KEY.SUB: value`, a `----------- KEY -----------` line per section
    (OpenPCDet's format)."""
    log = logger if logger is not None else logging.getLogger(__name__)
    for key, val in cfg.items():
        if isinstance(val, Mapping):
            log.info("----------- %s -----------", key)
            log_config_to_file(val, pre=f"{pre}.{key}", logger=log)
            continue
        log.info("%s.%s: %s", pre, key, val)


def save_config_to_file(cfg: Mapping, path: PathLike) -> Path:
    """Writes the resolved config as YAML (folders created); cfg_from_yaml_file reads it back
    to an equal dict. Returns the path written."""
    out = Path(path)
    text = config_to_yaml(cfg)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    return out


# --------------------------------------------------------------------------- user modules


def import_custom_modules(cfg: Mapping) -> List[ModuleType]:
    """Imports the modules named in the optional top-level `CUSTOM_IMPORTS: [pkg.mod, ...]`, so
    that a user's own modules register themselves; returns them. A failing import is a
    ConfigError naming the module."""
    names = cfg.get(CUSTOM_IMPORTS_KEY)
    if names is None:
        return []
    if isinstance(names, str):
        names = [names]
    if not isinstance(names, (list, tuple)):
        raise ConfigError(
            f"{CUSTOM_IMPORTS_KEY} must be a list of module names, got {_type_name(names)}"
        )
    modules = []
    for i, name in enumerate(names):
        if not isinstance(name, str) or not name.strip():
            raise ConfigError(
                f"{CUSTOM_IMPORTS_KEY}[{i}] must be a module name such as 'my_pkg.my_vfe', "
                f"got {name!r}"
            )
        try:
            modules.append(importlib.import_module(name.strip()))
        except Exception as exc:  # any failure inside the user's module: name it, keep the cause
            raise ConfigError(
                f"{CUSTOM_IMPORTS_KEY}: cannot import '{name}': {type(exc).__name__}: {exc}"
            ) from exc
    return modules


# --------------------------------------------------------------------------- tools


def add_set_argument(parser: argparse.ArgumentParser) -> None:
    """Adds OpenPCDet's `--set KEY VALUE ...` (argparse REMAINDER, so it must come last) as
    `args.set_cfgs`, for `cfg_from_list`, and `--strict_official` (load_config's
    strict_official); every tool that loads a config uses this one definition."""
    parser.add_argument(
        "--strict_official",
        action="store_true",
        help="an official Ev-3DOD config: fail on any module pcdet_ev substitutes (default: "
        "one line per substitution, then build)",
    )
    parser.add_argument(
        "--set",
        dest="set_cfgs",
        nargs=argparse.REMAINDER,
        default=None,
        metavar="KEY VALUE",
        help="override config keys (dotted), must come last",
    )
