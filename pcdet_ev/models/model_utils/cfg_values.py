"""Typed reads of a module's config values, shared by the module builders: one ValueError naming
`<section>.<key>` and what was expected, instead of a wrong size deep in torch."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, List, Optional

import numpy as np

__all__ = ["int_list", "is_positive_int", "positive_int"]


def is_positive_int(value: Any) -> bool:
    """A Python or numpy integer > 0 (not a bool)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value > 0


def positive_int(
    model_cfg: Optional[Mapping[str, Any]], key: str, default: int, section: str
) -> int:
    """model_cfg[key] (default when absent or no model_cfg) as a positive int."""
    value = default if model_cfg is None else model_cfg.get(key, default)
    if not is_positive_int(value):
        raise ValueError(f"{section}.{key}: expected a positive int, got {value!r}")
    return int(value)


def int_list(
    model_cfg: Optional[Mapping[str, Any]],
    key: str,
    default: Sequence[int],
    low: int,
    section: str,
) -> List[int]:
    """model_cfg[key] (default when absent) as a non-empty list of ints >= low."""
    value = default if model_cfg is None else model_cfg.get(key, default)
    ok = not isinstance(value, (str, bytes)) and isinstance(value, Sequence) and len(value) > 0
    if ok:
        ok = all(
            isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= low for v in value
        )
    if not ok:
        raise ValueError(
            f"{section}.{key}: expected a non-empty list of ints >= {low}, got {value!r}"
        )
    return [int(v) for v in value]
