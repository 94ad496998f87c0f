"""Reports of the evaluation slices (pcdet_ev.evaluation.slices): a markdown section and a bar
chart per slice. ``slices`` maps a method name to what ``evaluate_slices`` returns."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, List, Mapping

from .reports import PathLike, agg_figure_classes, safe_file_name
from .slices import SLICE_BINS

__all__ = ["format_slices_tables", "plot_slices"]


def _cell(res: Mapping[str, Any]) -> str:
    value = res.get("mAPH_L2")
    return "-" if value is None else f"{100.0 * value:.2f}"


def _error(res: Mapping[str, Any]) -> str:
    ce = res.get("centre_error_t09") or {}
    if ce.get("median") is None:
        return "-"
    return f"{ce['median']:.2f} / {ce['p90']:.2f}"


def format_slices_tables(slices: Mapping[str, Mapping[str, Any]]) -> str:
    """One markdown table per slice: a row per method, per bin its mAPH L2 and the median / p90
    centre error at t = 0.9 (m); the box counts in the header; then the births' recall."""
    if not slices:
        return ""
    first = next(iter(slices.values()))
    parts: List[str] = []
    for name, bins in SLICE_BINS.items():
        heads = [f"{b} ({first[name][b]['boxes']} boxes)" for b in bins]
        lines = [
            f"### {name}: mAPH L2 (%) | centre error at t = 0.9, median / p90 (m)",
            "",
            "| Method | " + " | ".join(f"{h} mAPH | {b} error" for h, b in zip(heads, bins)) + " |",
            "|---|" + "---:|---:|" * len(bins),
        ]
        for method, res in slices.items():
            cells = [f"{_cell(res[name][b])} | {_error(res[name][b])}" for b in bins]
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    births = [
        f"| {m} | {r['births']['recalled']} / {r['births']['boxes']} | "
        + ("-" if r["births"]["recall"] is None else f"{100.0 * r['births']['recall']:.1f}")
        + " |"
        for m, r in slices.items()
    ]
    parts.append(
        "### Blind-time births (absent at t = 0): recall (%)\n\n"
        "| Method | recalled / boxes | recall |\n|---|---:|---:|\n" + "\n".join(births)
    )
    return "\n\n".join(parts)


def plot_slices(slices: Mapping[str, Mapping[str, Any]], out_dir: PathLike) -> List[Path]:
    """A grouped bar chart of mAPH L2 per bin per method for each slice
    (``slices_{slice}.png``); empty bins are left out. Returns the paths."""
    Figure, FigureCanvasAgg = agg_figure_classes()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    methods = list(slices)
    first = next(iter(slices.values()), None)
    if first is None:
        return paths
    for name, bins in SLICE_BINS.items():
        shown = [b for b in bins if first[name][b]["boxes"]]
        fig = Figure(figsize=(6.0, 3.6), dpi=120)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        width = 0.8 / max(len(methods), 1)
        for m, method in enumerate(methods):
            ys = [slices[method][name][b]["mAPH_L2"] for b in shown]
            ys = [math.nan if v is None else 100.0 * v for v in ys]
            xs = [i + (m - (len(methods) - 1) / 2) * width for i in range(len(shown))]
            ax.bar(xs, ys, width=width, label=str(method))
        ax.set_xticks(range(len(shown)))
        ax.set_xticklabels([f"{b}\n({first[name][b]['boxes']})" for b in shown], fontsize=8)
        ax.set_ylabel("mAPH L2 (%)")
        ax.set_ylim(0.0, 100.0)
        ax.set_title(f"mAPH L2 by {name} (boxes per bin below)", fontsize=10)
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out / f"slices_{safe_file_name(name)}.png"
        fig.savefig(path)
        paths.append(path)
    return paths
