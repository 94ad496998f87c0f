"""Score saved blind-time predictions against Ev-Waymo 100 FPS labels (Waymo AP/APH L1/L2).

    python tools/eval_predictions.py --gt data/ev_synth/*/*_interpolate_fov_bbox_lidar_check.pkl \\
        --pred output/preds.pkl --out output/eval --method ev3dod \\
        [--baselines online_hold online_const_velocity online_kalman offline_box_interp]

--gt takes pickles of 100 FPS info lists (a folder is searched for *interpolate*.pkl); --pred
pickles hold a list of prediction dicts (docs/EVALUATION.md), or a dict {"predictions": [...],
"method": NAME}. --baselines scores the baselines built from the t = 0 entries of the first
--pred file. Prints the table, writes metrics.json, table.md and AP-vs-time PNGs into --out.
A missing file or a bad format prints one `error: ...` line and exits with code 2.
"""

from __future__ import annotations

import argparse
import pickle
import sys
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from pcdet_ev.evaluation.baselines import BASELINES, detections_at_time
from pcdet_ev.evaluation.blind_time import (
    DEFAULT_CLASSES,
    evaluate_blind_time,
    num_label_steps,
    time_to_index,
)
from pcdet_ev.evaluation.reports import format_results_table, plot_ap_vs_time, write_metrics_json

_PICKLE_ERRORS = (
    pickle.UnpicklingError,
    EOFError,
    AttributeError,
    ImportError,
    IndexError,
    KeyError,
    TypeError,
    ValueError,
    MemoryError,
)


def _load_pickle(path: Path, flag: str) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{flag}: file not found: {path}")
    try:
        with path.open("rb") as f:
            return pickle.load(f)
    except _PICKLE_ERRORS as err:
        raise ValueError(
            f"{flag} {path}: not a readable pickle ({type(err).__name__}: {err})"
        ) from err


def _gt_files(paths: Sequence[str]) -> List[Path]:
    files: List[Path] = []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            found = sorted(path.rglob("*interpolate*.pkl"))
            if not found:
                raise FileNotFoundError(f"--gt: no *interpolate*.pkl file under {path}")
            files.extend(found)
        elif path.is_file():
            files.append(path)
        else:
            raise FileNotFoundError(f"--gt: file not found: {path}")
    return files


def load_gt_infos(paths: Sequence[str]) -> List[dict]:
    """100 FPS info dicts from pickles of info lists (or folders holding them), in order."""
    infos: List[dict] = []
    for path in _gt_files(paths):
        data = _load_pickle(path, "--gt")
        if not isinstance(data, (list, tuple)) or not all(isinstance(i, dict) for i in data):
            raise ValueError(
                f"--gt {path}: expected a list of info dicts (an Ev-Waymo "
                f"*_interpolate_fov_bbox_lidar_check.pkl), got {type(data).__name__}"
            )
        try:
            num_label_steps(data)
        except ValueError as err:
            raise ValueError(f"--gt {path}: {err}") from err
        infos.extend(data)
    if not infos:
        raise ValueError("--gt: the files hold no frames")
    return infos


def load_predictions(path: str) -> Dict[str, Any]:
    """{"predictions": list, "method": name or None} from a predictions pickle."""
    data = _load_pickle(Path(path), "--pred")
    if isinstance(data, dict):
        if "predictions" not in data:
            raise ValueError(
                f"--pred {path}: a dict must hold a 'predictions' list "
                f"(has {sorted(map(str, data))})"
            )
        return {"predictions": data["predictions"], "method": data.get("method")}
    if isinstance(data, (list, tuple)):
        return {"predictions": list(data), "method": None}
    raise ValueError(
        f"--pred {path}: expected a list of prediction dicts, got {type(data).__name__}"
    )


def _parse_args(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Blind-time (100 FPS) Waymo AP/APH of saved predictions.",
    )
    parser.add_argument("--gt", nargs="+", required=True, help="100 FPS info pickles or folders")
    parser.add_argument("--pred", nargs="+", required=True, help="prediction pickles")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--classes", nargs="+", default=list(DEFAULT_CLASSES))
    parser.add_argument("--method", nargs="+", default=None, help="a name per --pred file")
    parser.add_argument(
        "--baselines",
        nargs="*",
        default=[],
        choices=sorted(BASELINES),
        help="baselines from the t = 0 entries of the first --pred file",
    )
    parser.add_argument(
        "--times", nargs="+", type=float, default=None, help="label times (default 0.0 ... 0.9)"
    )
    parser.add_argument("--period-ms", type=float, default=100.0, help="active period (plots)")
    parser.add_argument("--no-plots", action="store_true")
    return parser.parse_args(argv)


def _evaluate(gt_infos, predictions, classes, times, label) -> Dict[str, Any]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = evaluate_blind_time(gt_infos, predictions, classes, times)
    for w in caught:
        print(f"warning: {label}: {w.message}", file=sys.stderr)
    return result


def run(args: argparse.Namespace) -> int:
    gt_infos = load_gt_infos(args.gt)
    num_steps = num_label_steps(gt_infos)
    if args.times is None:
        times = [i / num_steps for i in range(num_steps)]
    else:
        times = list(args.times)
        for t in times:
            time_to_index(t, num_steps)
    if args.method is not None and len(args.method) != len(args.pred):
        raise ValueError(f"--method: {len(args.method)} names for {len(args.pred)} --pred files")
    results: Dict[str, Any] = {}
    first_predictions = None
    for i, path in enumerate(args.pred):
        loaded = load_predictions(path)
        if first_predictions is None:
            first_predictions = loaded["predictions"]
        name = args.method[i] if args.method else (loaded["method"] or Path(path).stem)
        if name in results:
            raise ValueError(f"--method: the name '{name}' is used twice")
        try:
            results[name] = _evaluate(gt_infos, loaded["predictions"], args.classes, times, name)
        except ValueError as err:
            raise ValueError(f"--pred {path}: {err}") from err
    if args.baselines:
        detections = detections_at_time(first_predictions, 0, num_steps)
        for name in args.baselines:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                preds = BASELINES[name](gt_infos, detections, times, num_steps=num_steps)
            for w in caught:
                print(f"warning: {name}: {w.message}", file=sys.stderr)
            results[name] = _evaluate(gt_infos, preds, args.classes, times, name)
    table = format_results_table(results, args.classes)
    print(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(table + "\n")
    meta = {
        "gt_files": [str(p) for p in _gt_files(args.gt)],
        "pred_files": list(args.pred),
        "baselines_from": args.pred[0] if args.baselines else None,
        "command": "tools/eval_predictions.py",
    }
    metrics_path = write_metrics_json(out / "metrics.json", results, meta)
    print(f"wrote {metrics_path}")
    if not args.no_plots:
        try:
            paths = plot_ap_vs_time(results, out / "plots", args.classes, period_ms=args.period_ms)
            print(f"wrote {len(paths)} plots to {out / 'plots'}")
        except ImportError as err:
            print(f"warning: plots skipped: {err}", file=sys.stderr)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _parse_args(argv)
    try:
        return run(args)
    except (OSError, ValueError) as err:
        message = " ".join(str(err).split())
        print(f"error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
