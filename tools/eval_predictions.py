"""Score saved blind-time predictions against Ev-Waymo 100 FPS labels (Waymo AP/APH L1/L2).

    python tools/eval_predictions.py --gt data/ev_synth/*/*_interpolate_fov_bbox_lidar_check.pkl \\
        --pred output/preds.pkl --out output/eval --method ev3dod \\
        [--baselines online_hold online_const_velocity online_kalman offline_box_interp]

--gt takes pickles of 100 FPS info lists (a folder is searched for *interpolate*.pkl); --pred
pickles hold a list of prediction dicts (docs/EVALUATION.md), or a dict {"predictions": [...],
"method": NAME}. --baselines scores the baselines built from the t = 0 entries of the first
--pred file. Prints the table, writes metrics.json, table.md and AP-vs-time PNGs into --out.
A missing file or a bad format prints one `error: ...` line and exits with code 2 (--debug or
PCDET_EV_DEBUG=1: with the traceback). Refused: an empty prediction list, GT infos whose number
of label times is not --label-steps (10) or disagrees with their `time_stamp_at_t`, and an
existing non-empty --out that is not an earlier eval_predictions output (--overwrite: write
into it anyway).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from pcdet_ev.datasets.validation import annos_as_list, check_label_times
from pcdet_ev.evaluation.baselines import BASELINES, detections_at_time
from pcdet_ev.evaluation.blind_time import (
    DEFAULT_CLASSES,
    evaluate_blind_time,
    frame_id_of,
    num_label_steps,
    time_to_index,
)
from pcdet_ev.evaluation.reports import format_results_table, plot_ap_vs_time, write_metrics_json
from pcdet_ev.evaluation.slice_reports import format_slices_tables, plot_slices
from pcdet_ev.evaluation.slices import evaluate_slices
from pcdet_ev.utils.cli import (
    add_debug_argument,
    add_overwrite_argument,
    check_output_dir,
    int_at_least,
    mark_output_dir,
    run_cli,
)
from pcdet_ev.utils.safe_pickle import safe_load

MARKER = "eval_predictions"  # the marker file of its --out folders (pcdet_ev.utils.cli)


def _load_pickle(path: Path, flag: str) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{flag}: file not found: {path}")
    # Only arrays, containers and scalars; anything else (or a corrupt file) is a ValueError.
    return safe_load(path, f"{flag} {path}")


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


def load_gt_infos(
    paths: Sequence[str],
    label_steps: Optional[int] = 10,
    period_us: float = 100000.0,
    drop_last_frame: bool = False,
    label_frame: Optional[str] = None,
) -> List[dict]:
    """100 FPS info dicts from pickles of info lists (or folders holding them), in order; each
    info has `label_steps` label times (None: any), matching its time_stamp_at_t if present.
    drop_last_frame: each file's last info left out, as the loaders' DROP_LAST_FRAME (what
    tools/test.py evaluates). label_frame ('active' | 'sensor_at_t', the loaders'
    DATA_CONFIG.LABEL_FRAME): the frame the blind-time labels are stored in, stamped on each
    info (real Ev-Waymo infos do not say); an info stating another frame is refused. None:
    each info's own ``label_frame``, else 'active'."""
    infos: List[dict] = []
    for path in _gt_files(paths):
        data = _load_pickle(path, "--gt")
        if not isinstance(data, (list, tuple)) or not all(isinstance(i, dict) for i in data):
            raise ValueError(
                f"--gt {path}: expected a list of info dicts (an Ev-Waymo "
                f"*_interpolate_fov_bbox_lidar_check.pkl), got {type(data).__name__}"
            )
        data = [annos_as_list(info) for info in data]
        if drop_last_frame:
            data = data[:-1]
        try:
            num_label_steps(data)
        except ValueError as err:
            raise ValueError(f"--gt {path}: {err}") from err
        for k, info in enumerate(data):
            where = f"--gt {path}: gt_infos[{k}] (frame '{frame_id_of(info)}')"
            check_label_times(info, where, label_steps, period_us)
            if label_frame is not None:
                stated = info.get("label_frame", label_frame)
                if stated != label_frame:
                    raise ValueError(
                        f"{where}: field 'label_frame' is {stated!r}, but --label-frame is "
                        f"{label_frame!r} (give the frame the labels are stored in)"
                    )
                info["label_frame"] = label_frame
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
        predictions, method = data["predictions"], data.get("method")
    elif isinstance(data, (list, tuple)):
        predictions, method = list(data), None
    else:
        raise ValueError(
            f"--pred {path}: expected a list of prediction dicts, got {type(data).__name__}"
        )
    if isinstance(predictions, (list, tuple)) and len(predictions) == 0:
        raise ValueError(
            f"--pred {path}: the prediction list is empty (a method with no detections still "
            "has one entry per (frame, t), with empty arrays)"
        )
    return {"predictions": predictions, "method": method}


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return value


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
    parser.add_argument(
        "--period-ms",
        type=_positive_float,
        default=100.0,
        help="active period (plots, time_stamp_at_t)",
    )
    parser.add_argument(
        "--label-steps",
        type=int_at_least(0),
        default=10,
        help="label times per info (10: 100 FPS; 0: any)",
    )
    parser.add_argument(
        "--drop-last-frame",
        action="store_true",
        help="leave out each --gt file's last frame, as the loaders' DROP_LAST_FRAME (the "
        "frames tools/test.py evaluates: use it for a test.py result.pkl)",
    )
    parser.add_argument(
        "--label-frame",
        choices=("active", "sensor_at_t"),
        default=None,
        help="frame the blind-time labels are stored in, as DATA_CONFIG.LABEL_FRAME (default: "
        "each info's own label_frame field, else active; docs/DATASETS.md 'Label frames')",
    )
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument(
        "--no-slices",
        action="store_true",
        help="skip the evaluation slices (track age, motion, hold, ego, range, births)",
    )
    add_overwrite_argument(parser)
    add_debug_argument(parser)
    return parser.parse_args(argv)


def _evaluate(gt_infos, predictions, classes, times, label) -> Dict[str, Any]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = evaluate_blind_time(gt_infos, predictions, classes, times)
    for w in caught:
        hint = ""
        if "have no prediction" in str(w.message):
            hint = (
                " (a tools/test.py result.pkl has none for each sequence's last frame: "
                "--drop-last-frame)"
            )
        print(f"warning: {label}: {w.message}{hint}", file=sys.stderr)
    return result


def run(args: argparse.Namespace) -> int:
    out = check_output_dir(args.out, args.overwrite, marker=MARKER)
    gt_infos = load_gt_infos(
        args.gt,
        args.label_steps or None,
        args.period_ms * 1000.0,
        args.drop_last_frame,
        args.label_frame,
    )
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
    predictions: Dict[str, Any] = {}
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
            predictions[name] = loaded["predictions"]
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
            predictions[name] = preds
    slices = None
    if not args.no_slices:
        period_us = args.period_ms * 1000.0
        slices = {
            name: evaluate_slices(gt_infos, preds, args.classes, times, period_us=period_us)
            for name, preds in predictions.items()
        }
    table = format_results_table(results, args.classes)
    print(table)
    mark_output_dir(out, MARKER)
    text = table
    if slices:
        text += "\n\n## Slices (GT boxes by situation; docs/EVALUATION.md)\n\n"
        text += format_slices_tables(slices)
        print(f"slices (track age, motion, hold, ego, range, births): {out / 'table.md'}")
    (out / "table.md").write_text(text + "\n")
    meta = {
        "gt_files": [str(p) for p in _gt_files(args.gt)],
        "pred_files": list(args.pred),
        "baselines_from": args.pred[0] if args.baselines else None,
        "command": "tools/eval_predictions.py",
    }
    metrics_path = write_metrics_json(out / "metrics.json", results, meta, slices)
    print(f"wrote {metrics_path}")
    if not args.no_plots:
        try:
            paths = plot_ap_vs_time(results, out / "plots", args.classes, period_ms=args.period_ms)
            if slices:
                paths += plot_slices(slices, out / "plots")
            print(f"wrote {len(paths)} plots to {out / 'plots'}")
        except ImportError as err:
            print(f"warning: plots skipped: {err}", file=sys.stderr)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Runs the tool; returns the exit code (2 after one `error: ...` line on stderr)."""
    return run_cli(lambda args: run(_parse_args(args)), argv)


if __name__ == "__main__":
    sys.exit(main())
