"""Reports of blind-time results: a markdown table (the paper's Table 1), metrics.json, plots.

``results`` maps a method name to the dict ``blind_time.evaluate_blind_time`` returns
({"pooled", "per_time", "counts", "class_names", "times"}). The metrics.json schema is in
docs/EVALUATION.md.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

from ..version import __version__

SCHEMA = "pcdet_ev.blind_time_metrics"
SCHEMA_VERSION = 1
LEVELS = ("LEVEL_1", "LEVEL_2")
_SHORT_LEVEL = {"LEVEL_1": "L1", "LEVEL_2": "L2"}

PathLike = Union[str, os.PathLike]
LINESTYLES = ("-", "--", "-.", ":")
MARKERS = ("o", "s", "^", "v", "D", "x")


def metric_key(class_name: str, level: str = "LEVEL_2", kind: str = "AP") -> str:
    """The Waymo/OpenPCDet key of a class metric, e.g. OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2/AP."""
    if level not in LEVELS:
        raise ValueError(f"level: expected one of {LEVELS}, got {level!r}")
    if kind not in ("AP", "APH"):
        raise ValueError(f"kind: expected 'AP' or 'APH', got {kind!r}")
    return f"OBJECT_TYPE_TYPE_{class_name.upper()}_{level}/{kind}"


def mean_key(level: str = "LEVEL_2", kind: str = "AP") -> str:
    """The key of the class mean, e.g. mAP_L2 or mAPH_L1."""
    metric_key("x", level, kind)
    return f"m{kind}_{_SHORT_LEVEL[level]}"


def _check_results(results: Mapping[str, Mapping[str, Any]]) -> None:
    if not isinstance(results, Mapping) or not results:
        raise ValueError("results: expected a non-empty dict method name -> blind-time result")
    for method, res in results.items():
        if not isinstance(res, Mapping) or "pooled" not in res or "per_time" not in res:
            raise ValueError(
                f"results['{method}']: expected a blind-time result with 'pooled' and 'per_time'"
            )


def _class_names(results: Mapping[str, Mapping[str, Any]], class_names: Optional[Sequence[str]]):
    if class_names is not None:
        return [str(c) for c in class_names]
    for res in results.values():
        if res.get("class_names"):
            return [str(c) for c in res["class_names"]]
    raise ValueError("class_names: not given and the results do not name their classes")


def _pct(value: Any) -> str:
    if value is None:
        return "-"
    value = float(value)
    return "-" if math.isnan(value) else f"{100.0 * value:.2f}"


def format_results_table(
    results: Mapping[str, Mapping[str, Any]],
    class_names: Optional[Sequence[str]] = None,
    class_levels: Sequence[str] = ("LEVEL_2",),
) -> str:
    """A markdown table, one row per method: pooled mAP/mAPH at L1 and L2, then AP/APH per class
    at each of class_levels, all in %; a metric a result lacks shows as "-"."""
    _check_results(results)
    names = _class_names(results, class_names)
    columns = []
    for level in LEVELS:
        for kind in ("AP", "APH"):
            columns.append((f"m{kind} {_SHORT_LEVEL[level]}", mean_key(level, kind)))
    for cls in names:
        for level in class_levels:
            for kind in ("AP", "APH"):
                columns.append(
                    (f"{cls} {kind} {_SHORT_LEVEL[level]}", metric_key(cls, level, kind))
                )
    header = "| Method | " + " | ".join(title for title, _ in columns) + " |"
    rule = "|---|" + "---:|" * len(columns)
    rows = [header, rule]
    for method, res in results.items():
        pooled = res["pooled"]
        cells = [_pct(pooled.get(key)) for _, key in columns]
        rows.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _json_number(value: Any) -> Optional[float]:
    if value is None:
        return None
    value = float(value)
    return None if math.isnan(value) or math.isinf(value) else value


def _json_metrics(metrics: Mapping[str, Any]) -> Dict[str, Optional[float]]:
    return {str(k): _json_number(v) for k, v in metrics.items()}


def _time_key(t: Any) -> str:
    return str(round(float(t), 6))


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def _gt_counts(counts: Mapping[str, Any]) -> Dict[str, Any]:
    return {k: counts[k] for k in ("frames", "times", "pairs", "gt_boxes") if k in counts}


def metrics_document(
    results: Mapping[str, Mapping[str, Any]],
    meta: Optional[Mapping[str, Any]] = None,
    slices: Optional[Mapping[str, Mapping[str, Any]]] = None,
) -> Dict[str, Any]:
    """The metrics.json content as a dict (docs/EVALUATION.md); `slices` ({method:
    evaluate_slices result}) is added as its "slices" block. All methods must have been
    evaluated on the same GT (classes, times, frame and box counts), else ValueError."""
    _check_results(results)
    first_method, first = next(iter(results.items()))
    reference = (
        list(first.get("class_names", [])),
        [_time_key(t) for t in first["per_time"]],
        _gt_counts(first.get("counts", {})),
    )
    methods = {}
    for method, res in results.items():
        this = (
            list(res.get("class_names", [])),
            [_time_key(t) for t in res["per_time"]],
            _gt_counts(res.get("counts", {})),
        )
        if this != reference:
            raise ValueError(
                f"results['{method}']: evaluated on other GT than results['{first_method}'] "
                f"(classes, times or counts differ: {this} vs {reference})"
            )
        methods[str(method)] = {
            "pooled": _json_metrics(res["pooled"]),
            "per_time": {_time_key(t): _json_metrics(m) for t, m in res["per_time"].items()},
            "counts": _jsonable(res.get("counts", {})),
        }
    doc_meta = {
        "pcdet_ev_version": __version__,
        "class_names": reference[0],
        "times": [float(t) for t in reference[1]],
        "counts": _jsonable(reference[2]),
    }
    doc_meta.update(_jsonable(dict(meta or {})))
    doc = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "meta": doc_meta,
        "methods": methods,
    }
    if slices:
        doc["slices"] = _jsonable({str(m): dict(s) for m, s in slices.items()})
    return doc


def write_metrics_json(
    path: PathLike,
    results: Mapping[str, Mapping[str, Any]],
    meta: Optional[Mapping] = None,
    slices: Optional[Mapping[str, Mapping[str, Any]]] = None,
) -> Path:
    """Writes metrics.json (docs/EVALUATION.md schema) and returns its path; meta entries are
    added to (and may override) the meta block; `slices` gives the "slices" block."""
    doc = metrics_document(results, meta, slices)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path


def read_metrics_json(path: PathLike) -> Dict[str, Any]:
    """Reads metrics.json back as {"meta": ..., "results": ...}, results in the
    evaluate_blind_time shape with float per_time keys, so tables and plots can be redrawn."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not a readable metrics.json ({err})") from err
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise ValueError(f"{path}: not a pcdet_ev metrics.json (schema '{SCHEMA}' expected)")
    if doc.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(
            f"{path}: schema_version {doc.get('schema_version')}, this reader knows "
            f"{SCHEMA_VERSION}"
        )
    meta = doc["meta"]
    results = {}
    for method, res in doc["methods"].items():
        results[method] = {
            "pooled": res["pooled"],
            "per_time": {float(t): m for t, m in res["per_time"].items()},
            "counts": res.get("counts", {}),
            "class_names": list(meta.get("class_names", [])),
            "times": [float(t) for t in res["per_time"]],
        }
    return {"meta": meta, "results": results, "slices": doc.get("slices", {})}


def agg_figure_classes():
    """(matplotlib's Figure, FigureCanvasAgg): drawing without pyplot, a display or a global
    backend; ImportError naming the extra when matplotlib is missing."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError(
            "the blind-time plots need matplotlib: pip install 'pcdet_ev[viz]' (or matplotlib)"
        ) from err
    return Figure, FigureCanvasAgg


def safe_file_name(name: str) -> str:
    """`name` with every character but letters, digits, '-' and '_' replaced by '_'."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


def plot_ap_vs_time(
    results: Mapping[str, Mapping[str, Any]],
    out_dir: PathLike,
    class_names: Optional[Sequence[str]] = None,
    level: str = "LEVEL_2",
    kind: str = "AP",
    period_ms: float = 100.0,
) -> List[Path]:
    """PNGs of AP (or APH) vs elapsed time since the active frame, one line per method: one
    per class (``{kind}_vs_time_{L2}_{class}.png``) and one of the class mean (``..._mean.png``).

    The x axis is in milliseconds: t times period_ms (100 ms at Ev-Waymo's 10 Hz). Drawn with
    matplotlib's Agg canvas, so no display and no global backend change. Returns the paths.
    """
    _check_results(results)
    names = _class_names(results, class_names)
    Figure, FigureCanvasAgg = agg_figure_classes()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    short = _SHORT_LEVEL.get(level, level)
    panels = [(cls, metric_key(cls, level, kind), safe_file_name(cls)) for cls in names]
    panels.append((f"mean of {', '.join(names)}", mean_key(level, kind), "mean"))
    paths = []
    for title, key, stem in panels:
        fig = Figure(figsize=(5.0, 3.6), dpi=120)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        for m, (method, res) in enumerate(results.items()):
            per_time = sorted((float(t), m) for t, m in res["per_time"].items())
            xs = [t * period_ms for t, _ in per_time]
            values = [_json_number(m.get(key)) for _, m in per_time]
            ys = [math.nan if v is None else 100.0 * v for v in values]
            # Line style and marker vary too, so methods with equal numbers stay visible.
            ax.plot(
                xs,
                ys,
                linestyle=LINESTYLES[m % len(LINESTYLES)],
                marker=MARKERS[m % len(MARKERS)],
                markersize=4,
                label=str(method),
            )
        ax.set_xlabel("elapsed time since the active frame (ms)")
        ax.set_ylabel(f"{kind} {short} (%)")
        ax.set_title(f"{kind} {short} vs elapsed time: {title}", fontsize=10)
        ax.set_ylim(-2.0, 102.0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"{kind}_vs_time_{short}_{stem}.png"
        fig.savefig(path)
        paths.append(path)
    return paths
