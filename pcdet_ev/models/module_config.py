"""Declared config keys of model modules, checked when a module is built.

Every registered model module declares the keys of its `MODEL.<SECTION>` that it reads, as
class attributes:

    CONFIG_KEYS = {"KEY": "one line: type, default, meaning", ...}
    UNSUPPORTED_KEYS = {"KEY": "why not (what to use instead)", ...}   # optional

`NAME` is always allowed. `check_module_cfg(cls, cfg, key_path)` (called by the detector builder
before the constructor) raises one-line ConfigError for a key that is neither declared nor
`NAME` (naming the section, the key and the allowed keys), and for a key of UNSUPPORTED_KEYS
(a key OpenPCDet has that pcdet_ev refuses rather than silently ignores). The declared keys are
the module's config documentation: `describe_module(cls)` prints them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Optional

from ..config import ConfigError

__all__ = ["check_module_cfg", "describe_module", "section_keys"]


def section_keys(cls: Any) -> Mapping[str, str]:
    """The CONFIG_KEYS a class declares (an empty mapping when it declares none)."""
    return getattr(cls, "CONFIG_KEYS", None) or {}


def check_module_cfg(cls: Any, cfg: Optional[Mapping], key_path: str) -> None:
    """Raises ConfigError for an undeclared or unsupported key of `cfg` (section `key_path`)."""
    if cfg is None:
        return
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{key_path}: expected a mapping, got {type(cfg).__name__}")
    declared = section_keys(cls)
    unsupported = getattr(cls, "UNSUPPORTED_KEYS", None) or {}
    name = getattr(cls, "__name__", str(cls))
    for key in cfg:
        if key in unsupported:
            raise ConfigError(f"{key_path}.{key}: not supported by {name}: {unsupported[key]}")
        if key != "NAME" and key not in declared:
            allowed = ", ".join(sorted(declared)) or "none"
            raise ConfigError(f"{key_path}: unknown key {key!r} for {name} (allowed: {allowed})")


def describe_module(cls: Any) -> str:
    """The declared keys of `cls`, one per line, for `python -m pcdet_ev.config --describe`."""
    name = getattr(cls, "__name__", str(cls))
    doc = (getattr(cls, "__doc__", None) or "").strip().splitlines()
    lines = [f"{name}: {doc[0] if doc else ''}".rstrip()]
    declared = section_keys(cls)
    if not declared:
        lines.append("  (no config keys besides NAME)")
    for key in sorted(declared):
        lines.append(f"  {key}: {declared[key]}")
    for key, why in sorted((getattr(cls, "UNSUPPORTED_KEYS", None) or {}).items()):
        lines.append(f"  {key}: not supported ({why})")
    return "\n".join(lines)
