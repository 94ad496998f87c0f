"""Declared config keys of model modules, checked when a module is built.

Every registered model module declares the keys of its `MODEL.<SECTION>` that it reads, as
class attributes:

    CONFIG_KEYS = {"KEY": Key(type, default, doc), "NESTED": Section(...), ...}
    UNSUPPORTED_KEYS = {"KEY": "why not (what to use instead)", ...}   # optional

(`pcdet_ev.config.keys`: a Key carries the key's type, the default the code reads through
`keys.read` and its meaning; a plain one-line string is still accepted.)

`NAME` is always allowed. `check_module_cfg(cls, cfg, key_path)` (called by the detector builder
before the constructor) raises one-line ConfigError for a key that is neither declared nor
`NAME` (naming the section, the key and the allowed keys), and for a key of UNSUPPORTED_KEYS
(a key OpenPCDet has that pcdet_ev refuses rather than silently ignores). The declared keys are
the module's config documentation: `describe_module(cls)` prints them (`tools/print_config.py
--describe NAME`) and docs/CONFIGS.md's key tables are generated from them
(`tools/gen_config_docs.py`).

A module whose constructor also checks nested keys (a head's LOSS_CONFIG, TARGET_CONFIG, ...)
exposes that check without building anything as a classmethod

    check_config(model_cfg, context)   # context: {class_names, has_image_backbone}

and `check_model_keys(cfg, where)` runs all of it when a tool loads a config (the file named):
MODEL's own keys against its DETECTOR class, POST_PROCESSING, and every section the detector
class lists in `MODULE_SECTIONS` against the class its NAME registers. A NAME pcdet_ev does not
have is left to fail when built (it lists the known names).
"""

from __future__ import annotations

import difflib
import warnings
from collections.abc import Mapping
from typing import Any, Optional

from ..config.errors import ConfigError
from ..config.keys import describe_keys
from ..config.values import check_keys
from .post_processing_config import check_post_processing_cfg

__all__ = [
    "check_model_keys",
    "check_module_cfg",
    "describe_module",
    "inherits_keys",
    "section_keys",
]


def section_keys(cls: Any) -> Mapping[str, Any]:
    """The CONFIG_KEYS a class declares (an empty mapping when it declares none)."""
    return getattr(cls, "CONFIG_KEYS", None) or {}


def inherits_keys(cls: Any) -> bool:
    """True for a class from outside pcdet_ev that declares no CONFIG_KEYS of its own but
    inherits a parent's (a module written the OpenPCDet way, subclassing one of ours)."""
    return (
        isinstance(cls, type)
        and not cls.__module__.startswith("pcdet_ev.")
        and "CONFIG_KEYS" not in vars(cls)
        and bool(section_keys(cls))
    )


def check_module_cfg(cls: Any, cfg: Optional[Mapping], key_path: str) -> None:
    """Raises ConfigError for an undeclared or unsupported key of `cfg` (section `key_path`).

    A third-party class that declares no CONFIG_KEYS of its own (`inherits_keys`) gets its
    parent's checks, and the keys only it reads a one-line warning instead of an error."""
    if cfg is None:
        return
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{key_path}: expected a mapping, got {type(cfg).__name__}")
    unsupported = getattr(cls, "UNSUPPORTED_KEYS", None) or {}
    if inherits_keys(cls):
        declared = section_keys(cls)
        own = [k for k in cfg if k != "NAME" and k not in declared and k not in unsupported]
        if own:
            parent = next(c.__name__ for c in cls.__mro__[1:] if "CONFIG_KEYS" in vars(c))
            close = [
                f"{k!r} (did you mean {m[0]!r}?)" if m else repr(k)
                for k in own
                for m in [difflib.get_close_matches(str(k), [str(d) for d in declared], 1)]
            ]
            warnings.warn(
                f"{key_path}: {cls.__name__} declares no CONFIG_KEYS of its own; "
                f"{', '.join(close)} not in {parent}'s, so read by it alone and "
                f"unchecked (declare CONFIG_KEYS = {{**{parent}.CONFIG_KEYS, ...}} to check "
                "them)",
                stacklevel=2,
            )
            cfg = {k: v for k, v in cfg.items() if k not in own}
    check_keys(
        cfg,
        section_keys(cls),
        key_path,
        owner=getattr(cls, "__name__", str(cls)),
        unsupported=unsupported,
        also=("NAME",),
    )


def describe_module(cls: Any) -> str:
    """The declared keys of `cls`, one per line (nested sections indented), for
    `tools/print_config.py --describe`."""
    name = getattr(cls, "__name__", str(cls))
    doc = (getattr(cls, "__doc__", None) or "").strip().splitlines()
    lines = [f"{name}: {doc[0] if doc else ''}".rstrip()]
    declared = section_keys(cls)
    if not declared:
        lines.append("  (no config keys besides NAME)")
    lines.extend(describe_keys(declared, "  "))
    for key, why in sorted((getattr(cls, "UNSUPPORTED_KEYS", None) or {}).items()):
        lines.append(f"  {key}: not supported ({why})")
    return "\n".join(lines)


def check_model_keys(cfg: Mapping, where: str = "") -> None:
    """Checks the MODEL section of a loaded config (see the module docstring); a ConfigError
    starts with `where` (the config file) when given. No MODEL, or a DETECTOR NAME pcdet_ev
    does not have, checks nothing."""
    from ..registry import DETECTOR, UnknownModuleError

    model = cfg.get("MODEL") if isinstance(cfg, Mapping) else None
    if not isinstance(model, Mapping) or not isinstance(model.get("NAME"), str):
        return
    try:
        detector = DETECTOR.get(model["NAME"])
    except UnknownModuleError:
        return
    context = {
        "class_names": cfg.get("CLASS_NAMES"),
        "has_image_backbone": model.get("IMAGE_BACKBONE") is not None,
    }
    try:
        check_module_cfg(detector, model, "MODEL")
        check_post_processing_cfg(model.get("POST_PROCESSING", None))
        for section, registry in getattr(detector, "MODULE_SECTIONS", {}).items():
            sub = model.get(section, None)
            if not isinstance(sub, Mapping) or not isinstance(sub.get("NAME"), str):
                continue  # absent, or malformed: building names the problem
            try:
                cls = registry.get(sub["NAME"])
            except UnknownModuleError:
                continue
            check_module_cfg(cls, sub, f"MODEL.{section}")
            checker = getattr(cls, "check_config", None)
            if checker is not None:
                checker(sub, context)
    except ConfigError as exc:
        if where and not str(exc).startswith(where):
            raise ConfigError(f"{where}: {exc}") from None
        raise
