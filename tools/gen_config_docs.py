"""Rewrite the generated key tables of docs/CONFIGS.md from the declarations (works from any cwd).

    python tools/gen_config_docs.py           # rewrite the section between the markers
    python tools/gen_config_docs.py --check   # exit 1 when the doc is not what it would write

Every registered module's and dataset's CONFIG_KEYS (pcdet_ev.config.keys: a Key's type,
default and meaning; nested sections as SECTION.KEY rows), UNSUPPORTED_KEYS and the
OPTIMIZATION keys are rendered as markdown tables between BEGIN_MARKER and END_MARKER.
tests/test_config_docs.py fails when the doc is not current.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple

from pcdet_ev.config import ROOT_DIR, ConfigError
from pcdet_ev.config.keys import markdown_table
from pcdet_ev.utils.cli import add_debug_argument, run_cli

DOC = ROOT_DIR / "docs" / "CONFIGS.md"
BEGIN_MARKER = "<!-- BEGIN GENERATED KEYS: python tools/gen_config_docs.py -->"
END_MARKER = "<!-- END GENERATED KEYS -->"
# The order of the registries in the doc (DETECTOR first: MODEL's own keys).
KIND_ORDER = (
    "DETECTOR",
    "VFE",
    "BACKBONE_3D",
    "MAP_TO_BEV",
    "BACKBONE_2D",
    "IMAGE_BACKBONE",
    "DENSE_HEAD",
    "ROI_HEAD",
    "EVENT_BACKBONE",
    "DATASET",
)


def _summary(cls: Any) -> str:
    """The first paragraph of the class docstring, on one line."""
    doc = (getattr(cls, "__doc__", None) or "").strip()
    return " ".join(line.strip() for line in doc.split("\n\n")[0].splitlines())


def _paragraph(text: str) -> List[str]:
    return textwrap.wrap(text, width=100, break_on_hyphens=False) + [""]


def _registered() -> List[Tuple[str, type, List[str]]]:
    """(registry kind, class, its registered names) of the package's own registrations, one
    entry per class (an alias adds a name), in KIND_ORDER then name order."""
    from pcdet_ev.registry import REGISTRIES

    out = []
    for kind in KIND_ORDER:
        names: Dict[type, List[str]] = {}
        for name, cls in REGISTRIES[kind].items():
            if cls.__module__.startswith("pcdet_ev."):  # not a test's or a user's
                names.setdefault(cls, []).append(name)
        for cls, aliases in sorted(names.items(), key=lambda item: item[0].__name__):
            out.append((kind, cls, sorted(aliases, key=lambda n: (n != cls.__name__, n))))
    return out


def _class_section(kind: str, cls: type, names: Sequence[str]) -> List[str]:
    lines = [f"#### `{cls.__name__}` ({kind})", ""]
    about = _summary(cls)
    also = [n for n in names if n != cls.__name__]
    if also:
        about = about if about.endswith(".") else f"{about}."
        about += f" Also registered as {', '.join(f'`{n}`' for n in also)}."
    if about:
        lines += _paragraph(about)
    declared = getattr(cls, "CONFIG_KEYS", None) or {}
    unsupported = getattr(cls, "UNSUPPORTED_KEYS", None) or {}
    if declared or unsupported:
        lines += [markdown_table(declared, unsupported), ""]
    else:
        lines += ["No config keys besides `NAME`.", ""]
    return lines


def render_section() -> str:
    """The generated text between the markers (without them)."""
    from pcdet_ev.training.optimization import OPTIMIZATION_KEYS

    lines = [
        "",
        "<!-- Generated from the declarations; edit the CONFIG_KEYS, not this text. -->",
        "",
        *_paragraph(
            "Every table lists a section's keys: `type`; `default`, in backticks the value the "
            "code uses when the key is absent, `required` when it must be given, plain text or "
            "empty when there is no single value (the text or the meaning says what absence "
            "does); and what the key means. Nested keys "
            "are `SECTION.KEY` rows, the keys of a step list `LIST[step].KEY` rows, a section per "
            "name of the config's choosing `SECTION.<name>.KEY` rows. `NAME` (the registered "
            "name) is always allowed. Model modules are listed under their registry (the "
            "`MODEL` section they are named in; `V3DEFHead` goes in `EVENT_ROI_HEAD`), "
            "datasets under `DATASET` (`DATA_CONFIG`)."
        ),
    ]
    kind = None
    for entry_kind, cls, names in _registered():
        if entry_kind != kind:
            kind = entry_kind
            lines += [f"### {kind}", ""]
        lines += _class_section(entry_kind, cls, names)
    lines += [
        "### OPTIMIZATION",
        "",
        *_paragraph(
            "Checked by `pcdet_ev.training.optimization.check_optimization_cfg`; which keys an "
            "`OPTIMIZER` requires is in each key's meaning."
        ),
        markdown_table(OPTIMIZATION_KEYS),
        "",
    ]
    return "\n".join(lines)


def rewrite(text: str) -> str:
    """`text` (docs/CONFIGS.md) with the section between the markers regenerated."""
    begin, end = text.find(BEGIN_MARKER), text.find(END_MARKER)
    if begin < 0 or end < begin:
        raise ConfigError(f"{DOC}: no {BEGIN_MARKER!r} ... {END_MARKER!r} section")
    return text[: begin + len(BEGIN_MARKER)] + "\n" + render_section() + "\n" + text[end:]


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="tools/gen_config_docs.py", description="Regenerate docs/CONFIGS.md's key tables."
    )
    parser.add_argument(
        "--check", action="store_true", help="only check: exit 1 when the doc is not current"
    )
    add_debug_argument(parser)
    args = parser.parse_args(argv)
    text = DOC.read_text(encoding="utf-8")
    new = rewrite(text)
    if args.check:
        if new != text:
            sys.stderr.write(f"{DOC} is not current: run python tools/gen_config_docs.py\n")
            return 1
        return 0
    if new != text:
        DOC.write_text(new, encoding="utf-8")
        sys.stdout.write(f"rewrote {Path(DOC).relative_to(ROOT_DIR)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
