"""Typed reads of config values: what a flag, an int, a number or a list of them is in a config,
and the one-line ConfigError ``<path>: expected <what>, got <value>`` when a value is not one.

Every module that checks a config value uses these (they replace the private ``_number``,
``_flag``, ``_is_int`` ... each module used to carry). Two layers:

- predicates, ``True`` / ``False``: ``is_bool``, ``is_int``, ``is_number``, ``in_range``,
  ``is_sequence``, ``is_list``;
- reads, the value converted or a ConfigError naming ``path`` (the key path, e.g.
  ``MODEL.DENSE_HEAD.NUM_HM_CONV``): ``flag``, ``integer``, ``number``, ``int_list``,
  ``number_list``, ``mapping``, and ``check_keys`` for the keys of a section. ``expected=``
  replaces the generated "what was expected" text where a caller says it better.

What counts, everywhere: a bool is never an int or a number (``LR: True`` is a typo, not 1.0);
numpy integers and floats count as ints and numbers unless ``numpy=False`` (then an int is a
Python ``int`` and a number an ``int`` or ``float``, np.float64 included: it is a float);
``whole_float=True`` also takes a float with an integral value (``4.0``) as an int. A bound
(``low`` / ``high``, closed unless ``low_open`` / ``high_open``) rejects NaN; without bounds a
number may be NaN or infinite. A sequence is a list, a tuple or another non-string Sequence;
``lists_only=True`` takes only lists and tuples.

This module sits at the bottom of the config layer: it imports only ``errors`` and the standard
library (numpy scalars are recognised through the ``numbers`` ABCs numpy registers them with).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any, Iterable, List, Optional

from .errors import ConfigError

__all__ = [
    "check_keys",
    "fail",
    "flag",
    "in_range",
    "int_list",
    "integer",
    "is_bool",
    "is_int",
    "is_list",
    "is_number",
    "is_sequence",
    "mapping",
    "number",
    "number_list",
    "range_text",
]


# ---------------------------------------------------------------------------------- predicates


def is_bool(value: Any) -> bool:
    """A Python bool (YAML true / false)."""
    return isinstance(value, bool)


def is_int(value: Any, *, numpy: bool = True, whole_float: bool = False) -> bool:
    """An integer that is not a bool: a Python int or (``numpy``) a numpy integer; with
    ``whole_float`` also a number with an integral value (4.0, not 4.5, inf or NaN)."""
    if isinstance(value, bool):
        return False
    if isinstance(value, numbers.Integral if numpy else int):
        return True
    return whole_float and is_number(value, numpy=numpy) and float(value).is_integer()


def is_number(value: Any, *, numpy: bool = True) -> bool:
    """A real number that is not a bool: any ``numbers.Real`` (numpy scalars included), or
    without ``numpy`` a Python int or float (np.float64 is a float)."""
    if isinstance(value, bool):
        return False
    return isinstance(value, numbers.Real if numpy else (int, float))


def in_range(
    value: Any,
    low: Optional[float] = None,
    high: Optional[float] = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> bool:
    """``value`` (a number) within the bounds given; NaN is within no bound."""
    if low is not None and not (value > low if low_open else value >= low):
        return False
    if high is not None and not (value < high if high_open else value <= high):
        return False
    return True


def is_sequence(value: Any, *, lists_only: bool = False) -> bool:
    """A list or tuple, or (unless ``lists_only``) any other Sequence that is not a string."""
    if lists_only:
        return isinstance(value, (list, tuple))
    return isinstance(value, Sequence) and not isinstance(value, (str, bytes, bytearray))


def is_list(value: Any) -> bool:
    """A list or a tuple (what YAML and --set give)."""
    return isinstance(value, (list, tuple))


# ---------------------------------------------------------------------------------- messages


def _num_text(bound: float) -> str:
    if isinstance(bound, float) and bound.is_integer():
        return str(int(bound))
    return f"{bound:g}" if isinstance(bound, float) else str(bound)


def range_text(
    low: Optional[float] = None,
    high: Optional[float] = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> str:
    """The bounds as text: '', '>= 1', '> 0', '<= 1', 'in [0, 1)'."""
    if low is not None and high is not None:
        left, right = "(" if low_open else "[", ")" if high_open else "]"
        return f"in {left}{_num_text(low)}, {_num_text(high)}{right}"
    if low is not None:
        return f"{'>' if low_open else '>='} {_num_text(low)}"
    if high is not None:
        return f"{'<' if high_open else '<='} {_num_text(high)}"
    return ""


def _with_range(noun: str, bounds: str) -> str:
    return f"{noun} {bounds}" if bounds else noun


def fail(path: str, expected: str, value: Any, hint: str = "") -> ConfigError:
    """The ConfigError ``<path>: expected <expected>, got <value!r><hint>`` (to raise)."""
    return ConfigError(f"{path}: expected {expected}, got {value!r}{hint}")


def _string_hint(value: Any) -> str:
    """PyYAML reads `1e-7` (no dot) as a string: say so, it is the usual cause."""
    if not isinstance(value, str) or "e" not in value.lower():
        return ""
    try:
        float(value)
    except ValueError:
        return ""
    mantissa, exponent = value.lower().split("e", 1)
    dotted = mantissa if "." in mantissa else f"{mantissa}.0"
    return f"; YAML reads {value} as a string, write {dotted}e{exponent}"


# ---------------------------------------------------------------------------------- reads


def flag(value: Any, path: str, *, expected: Optional[str] = None) -> bool:
    """``value`` as a bool; ConfigError unless it is true or false."""
    if not is_bool(value):
        raise fail(path, expected or "true or false", value)
    return value


def integer(
    value: Any,
    path: str,
    *,
    low: Optional[int] = None,
    high: Optional[int] = None,
    numpy: bool = True,
    whole_float: bool = False,
    expected: Optional[str] = None,
) -> int:
    """``value`` as an int within [low, high]; ConfigError otherwise (see the module docstring
    for ``numpy`` and ``whole_float``)."""
    if not (is_int(value, numpy=numpy, whole_float=whole_float) and in_range(value, low, high)):
        what = expected or _with_range("an int", range_text(low, high))
        raise fail(path, what, value, _string_hint(value))
    return int(value)


def number(
    value: Any,
    path: str,
    *,
    low: Optional[float] = None,
    high: Optional[float] = None,
    low_open: bool = False,
    high_open: bool = False,
    numpy: bool = True,
    expected: Optional[str] = None,
) -> float:
    """``value`` as a finite float within the bounds given; ConfigError otherwise (no config
    number means infinity: ``LR: 1e999`` is a typo, not a schedule)."""
    bounds = dict(low_open=low_open, high_open=high_open)
    if not (
        is_number(value, numpy=numpy)
        and math.isfinite(value)
        and in_range(value, low, high, **bounds)
    ):
        what = expected or _with_range("a number", range_text(low, high, **bounds))
        raise fail(path, what, value, _string_hint(value))
    return float(value)


def _length_text(length: Optional[int], min_length: int) -> str:
    if length is not None:
        return f"{length} "
    if min_length == 1:
        return "a non-empty list of "
    if min_length > 1:
        return f"a list of at least {min_length} "
    return "a list of "


def _list_ok(value: Any, length: Optional[int], min_length: int, lists_only: bool) -> bool:
    if not is_sequence(value, lists_only=lists_only):
        return False
    return len(value) == length if length is not None else len(value) >= min_length


def int_list(
    value: Any,
    path: str,
    *,
    length: Optional[int] = None,
    min_length: int = 0,
    low: Optional[int] = None,
    high: Optional[int] = None,
    numpy: bool = True,
    whole_float: bool = False,
    lists_only: bool = False,
    expected: Optional[str] = None,
) -> List[int]:
    """``value`` as a list of ints within [low, high]: exactly ``length`` of them when given,
    else at least ``min_length``; ConfigError naming the whole value otherwise."""
    ok = _list_ok(value, length, min_length, lists_only) and all(
        is_int(v, numpy=numpy, whole_float=whole_float) and in_range(v, low, high) for v in value
    )
    if not ok:
        bounds = range_text(low, high)
        what = expected or _with_range(_length_text(length, min_length) + "ints", bounds)
        raise fail(path, what, value)
    return [int(v) for v in value]


def number_list(
    value: Any,
    path: str,
    *,
    length: Optional[int] = None,
    min_length: int = 0,
    low: Optional[float] = None,
    high: Optional[float] = None,
    low_open: bool = False,
    high_open: bool = False,
    numpy: bool = True,
    lists_only: bool = False,
    expected: Optional[str] = None,
) -> List[float]:
    """``value`` as a list of finite floats within the bounds: exactly ``length`` of them when
    given, else at least ``min_length``; ConfigError naming the whole value otherwise."""
    bounds = dict(low_open=low_open, high_open=high_open)
    ok = _list_ok(value, length, min_length, lists_only) and all(
        is_number(v, numpy=numpy) and math.isfinite(v) and in_range(v, low, high, **bounds)
        for v in value
    )
    if not ok:
        what = expected or _with_range(
            _length_text(length, min_length) + "numbers", range_text(low, high, **bounds)
        )
        raise fail(path, what, value)
    return [float(v) for v in value]


def mapping(value: Any, path: str) -> Mapping:
    """``value`` as a mapping; ConfigError ``<path>: expected a mapping, got <type>``."""
    if not isinstance(value, Mapping):
        raise ConfigError(f"{path}: expected a mapping, got {type(value).__name__}")
    return value


def check_keys(
    section: Mapping,
    allowed: Iterable[str],
    path: str,
    *,
    owner: str = "",
    unsupported: Optional[Mapping[str, str]] = None,
    required: Iterable[str] = (),
    also: Iterable[str] = (),
) -> None:
    """ConfigError for the first key of ``section`` that is ``unsupported`` (``<path>.<key>: not
    supported[ by <owner>]: <why>``) or neither ``allowed`` nor in ``also`` (``<path>: unknown
    key '<key>'[ for <owner>] (allowed: <sorted allowed>)``), then for missing ``required`` keys
    (``<path>: missing required key(s) A, B``). ``also``: accepted keys not listed (NAME)."""
    allowed = list(allowed)
    accepted = set(allowed) | set(also)
    unsupported = unsupported or {}
    for key in section:
        if key in unsupported:
            by = f" by {owner}" if owner else ""
            raise ConfigError(f"{path}.{key}: not supported{by}: {unsupported[key]}")
        if key not in accepted:
            listed = ", ".join(sorted(allowed)) or "none"
            owned = f" for {owner}" if owner else ""
            raise ConfigError(f"{path}: unknown key {key!r}{owned} (allowed: {listed})")
    missing = [k for k in required if k not in section]
    if missing:
        raise ConfigError(f"{path}: missing required key(s) {', '.join(missing)}")
