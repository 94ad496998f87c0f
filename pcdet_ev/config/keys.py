"""Declared config keys as data: each key's type, default and meaning, written once.

A module declares the keys it reads in a table ``{"KEY": entry, ...}`` (``CONFIG_KEYS`` of a
model module or a dataset, ``OPTIMIZATION_KEYS``, ...). An entry is

- ``Key(type, default, doc)``: a leaf key. ``type`` is prose ("int >= 1", "list of float");
  ``default`` is the value the code uses when the key is absent, ``REQUIRED`` (the key must be
  given) or ``OPTIONAL`` (absent means something no single value says: ``default_doc`` or
  ``doc`` tells what); ``default_doc`` annotates the default ("the paper", "ImageNet"). Its
  ``str()`` is the one line ``--describe`` prints: ``int, default 5: time bins ...``;
- ``Section(doc, keys)``: a nested mapping with its own table (``mode=True``: OpenPCDet's mode
  values, a plain value or ``{train: .., test: ..}``);
- ``StepList(doc, steps)``: a list of ``{NAME: step, ...}`` entries, each step with its table;
- ``MapOf(doc, keys)``: a mapping from names the config chooses to sections with one table
  (the RoI heads' ``POOL_LAYERS``);
- a plain string: the old one-line prose (still accepted; it has no typed default).

``doc`` of a Section, StepList or MapOf is a ``Key`` (its type, default and meaning) or a string.
Code reads a default from the declaration, never a second copy: ``read(cfg, KEYS, "NUM_BINS")``
is ``cfg["NUM_BINS"]`` when present, else (a copy of) the declared default. ``describe_keys``
renders a table for ``--describe``; ``markdown_table`` renders it for docs/CONFIGS.md
(``tools/gen_config_docs.py``).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Dict, Iterator, List, Optional, Tuple, Union

__all__ = [
    "MODE_KEYS",
    "OPTIONAL",
    "REQUIRED",
    "Key",
    "MapOf",
    "Section",
    "StepList",
    "defaults",
    "describe_keys",
    "entry_doc",
    "flat_rows",
    "markdown_table",
    "mode_section",
    "read",
    "render_value",
    "required_keys",
]


class _Marker:
    """A default that is not a value (REQUIRED, OPTIONAL)."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __repr__(self) -> str:
        return self.name

    def __copy__(self) -> _Marker:
        return self

    def __deepcopy__(self, memo: Any) -> _Marker:
        return self

    def __reduce__(self) -> str:
        return self.name


REQUIRED = _Marker("REQUIRED")
OPTIONAL = _Marker("OPTIONAL")


def render_value(value: Any) -> str:
    """A default as YAML-ish text: true / false / null, [a, b], {k: v}, 1e-5, raw."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, float):
        text = repr(value)
        if "e" in text:  # 1e-05 -> 1e-5
            mantissa, exponent = text.split("e")
            sign = "-" if exponent.startswith("-") else ""
            text = f"{mantissa}e{sign}{exponent.lstrip('+-').lstrip('0') or '0'}"
        return text
    if isinstance(value, str):
        plain = (
            value
            and not any(c in value for c in " {}[]:,#'\"")
            and value.lower()
            not in (
                "true",
                "false",
                "null",
                "none",
            )
        )
        return value if plain else repr(value)
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k}: {render_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(render_value(v) for v in value) + "]"
    return str(value)


@dataclass(frozen=True)
class Key:
    """A leaf key: its ``type`` (prose), ``default`` (a value, REQUIRED or OPTIONAL), ``doc``
    (what it means) and ``default_doc`` (a note on the default, or what absence means)."""

    type: str
    default: Any = REQUIRED
    doc: str = ""
    default_doc: str = ""

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    @property
    def has_default(self) -> bool:
        """Whether ``default`` is a value the code uses (not REQUIRED / OPTIONAL)."""
        return not isinstance(self.default, _Marker)

    def default_text(self) -> str:
        """'required', '5', '0 (the paper)', 'ImageNet ...' or '' (OPTIONAL without a note)."""
        if self.default is REQUIRED:
            return "required"
        if self.default is OPTIONAL:
            return self.default_doc
        text = render_value(self.default)
        return f"{text} ({self.default_doc})" if self.default_doc else text

    def describe(self) -> str:
        """The one line: ``type, default X: doc`` (``type, required: doc``, ``type: doc``)."""
        parts = [self.type]
        text = self.default_text()
        if text:
            parts.append(text if self.required else f"default {text}")
        head = ", ".join(p for p in parts if p)
        return f"{head}: {self.doc}" if self.doc else head

    def __str__(self) -> str:
        return self.describe()


DocLike = Union[str, Key]


@dataclass(frozen=True)
class Section:
    """A nested mapping key: ``doc`` (a Key or one line) and its own declared ``keys``.

    With ``mode`` the value may also be a plain (non-mapping) value; ``None`` is always accepted
    (a section switched off)."""

    doc: DocLike
    keys: Mapping[str, Any] = field(default_factory=dict)
    mode: bool = False


@dataclass(frozen=True)
class StepList:
    """A list of ``{NAME: step, ...}`` entries; ``steps`` maps each known NAME to its keys.
    ``disabled_key`` names a sibling key listing step NAMEs that are skipped (and not checked)."""

    doc: DocLike
    steps: Mapping[str, Mapping[str, Any]]
    disabled_key: Optional[str] = None


@dataclass(frozen=True)
class MapOf:
    """A mapping from names the config chooses (e.g. backbone levels) to sections that all
    have the declared ``keys``."""

    doc: DocLike
    keys: Mapping[str, Any] = field(default_factory=dict)


MODE_KEYS = {"train": "the value in training", "test": "the value in testing"}


def mode_section(doc: DocLike) -> Section:
    """A key whose value is a plain value or OpenPCDet's ``{train: .., test: ..}``."""
    return Section(doc, MODE_KEYS, mode=True)


# ---------------------------------------------------------------------------------- reading


def _entry_key(entry: Any) -> Optional[Key]:
    """The Key of a table entry (a Key, or the doc Key of a Section / StepList / MapOf)."""
    if isinstance(entry, Key):
        return entry
    doc = getattr(entry, "doc", None)
    return doc if isinstance(doc, Key) else None


_NO_DEFAULT = object()


def read(
    cfg: Optional[Mapping], declared: Mapping[str, Any], name: str, default: Any = _NO_DEFAULT
) -> Any:
    """``cfg[name]`` when ``cfg`` has it, else a copy of the default ``declared[name]`` states
    (None for a REQUIRED or OPTIONAL key: the caller says what is missing). ``default`` gives
    the default of an OPTIONAL key that the code derives (``= the x_conv4 width``); a key with
    a declared default takes none (one place). The caller checks the value
    (pcdet_ev.config.values)."""
    if name not in declared:
        raise KeyError(f"{name!r} is not a declared key (declared: {', '.join(declared)})")
    key = _entry_key(declared[name])
    if default is not _NO_DEFAULT and key is not None and key.has_default:
        raise TypeError(f"{name!r} declares its default {key.default!r}; read it from there")
    if isinstance(cfg, Mapping) and name in cfg:
        return cfg[name]
    if default is not _NO_DEFAULT:
        return default
    if key is None or not key.has_default:
        return None
    return copy.deepcopy(key.default)


def required_keys(declared: Mapping[str, Any]) -> List[str]:
    """The names of the REQUIRED entries of ``declared``, in declaration order."""
    return [name for name, entry in declared.items() if getattr(_entry_key(entry), "required", 0)]


def defaults(declared: Mapping[str, Any]) -> Dict[str, Any]:
    """{name: default} of every entry of ``declared`` with a default value (copies)."""
    out = {}
    for name, entry in declared.items():
        key = _entry_key(entry)
        if key is not None and key.has_default:
            out[name] = copy.deepcopy(key.default)
    return out


# ---------------------------------------------------------------------------------- rendering


def entry_doc(entry: Any) -> str:
    """The one line of a table entry (a Key's description, a string, a Section's doc)."""
    if isinstance(entry, (str, Key)):
        return str(entry)
    doc = getattr(entry, "doc", None)
    if isinstance(doc, (str, Key)):
        return str(doc)
    raise TypeError(f"expected a Key, a string, Section, StepList or MapOf, got {entry!r}")


def describe_keys(declared: Mapping[str, Any], indent: str = "  ") -> List[str]:
    """One line per key (sorted), nested sections indented, for ``--describe``."""
    lines = []
    for key in sorted(declared):
        spec = declared[key]
        lines.append(f"{indent}{key}: {entry_doc(spec)}")
        if isinstance(spec, Section):
            if spec.keys is not MODE_KEYS:
                lines.extend(describe_keys(spec.keys, indent + "  "))
        elif isinstance(spec, MapOf):
            lines.append(f"{indent}  <name>:")
            lines.extend(describe_keys(spec.keys, indent + "    "))
        elif isinstance(spec, StepList):
            for step in sorted(spec.steps):
                lines.append(f"{indent}  - NAME: {step}")
                keys = spec.steps[step]
                if not keys:
                    lines.append(f"{indent}      (no keys besides NAME)")
                lines.extend(describe_keys(keys, indent + "      "))
    return lines


def _columns(entry: Any) -> Tuple[str, str, str]:
    """(type, default, meaning) cells of one entry; a plain string is all meaning."""
    key = _entry_key(entry)
    if key is None:
        return "", "", entry_doc(entry)
    if key.has_default:
        default = f"`{render_value(key.default)}`"
        default += f" ({key.default_doc})" if key.default_doc else ""
    else:
        default = key.default_text()
    return key.type, default, key.doc


def flat_rows(declared: Mapping[str, Any], prefix: str = "") -> Iterator[Tuple[str, Any]]:
    """(dotted key path, entry) of every key, nested ones after their section, sorted."""
    for name in sorted(declared):
        spec = declared[name]
        path = f"{prefix}{name}"
        yield path, spec
        if isinstance(spec, Section) and spec.keys is not MODE_KEYS:
            yield from flat_rows(spec.keys, f"{path}.")
        elif isinstance(spec, MapOf):
            yield from flat_rows(spec.keys, f"{path}.<name>.")
        elif isinstance(spec, StepList):
            for step in sorted(spec.steps):
                yield from flat_rows(spec.steps[step], f"{path}[{step}].")


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ").strip()


def markdown_table(
    declared: Mapping[str, Any], unsupported: Optional[Mapping[str, str]] = None
) -> str:
    """A markdown table key | type | default | meaning of ``declared`` (nested keys as
    ``SECTION.KEY`` rows, step keys as ``LIST[step].KEY``), then one row per ``unsupported``
    key."""
    lines = ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
    for path, spec in flat_rows(declared):
        kind, default, doc = _columns(spec)
        if isinstance(spec, StepList):
            doc = f"{doc} (steps: {', '.join(sorted(spec.steps))})".lstrip()
        lines.append(f"| `{path}` | {_cell(kind)} | {_cell(default)} | {_cell(doc)} |")
    for name, why in sorted((unsupported or {}).items()):
        lines.append(f"| `{name}` | | | not supported: {_cell(why)} |")
    return "\n".join(lines)
