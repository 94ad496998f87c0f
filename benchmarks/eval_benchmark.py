"""Speed of `compute_waymo_metrics` on 1,000 frames (~30 GT, ~80 predictions each), and the
official TF op's on the same input where a Python with `waymo_open_dataset` is available.

    python benchmarks/eval_benchmark.py                 # ours: median of 3 after a warm-up
    WAYMO_ORACLE_PYTHON=/path/to/waymo_venv/bin/python python benchmarks/eval_benchmark.py
    python benchmarks/eval_benchmark.py --frames 20 --runs 1    # a quick smoke run

With WAYMO_ORACLE_PYTHON set, the frames are written to JSON and `tools/waymo_oracle.py` runs
the op on them (its own wall time, TensorFlow's import excluded, median of the same number of
calls after a warm-up call); the script prints both times and whether every AP / APH agrees
to the float32 bit.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np

from pcdet_ev.evaluation.waymo_metric import compute_waymo_metrics

REPO = Path(__file__).resolve().parents[1]
CLASSES = ("Vehicle", "Pedestrian", "Cyclist")
CLASS_P = (0.6, 0.3, 0.1)
SIZES = {"Vehicle": (4.6, 2.0, 1.7), "Pedestrian": (0.9, 0.8, 1.8), "Cyclist": (1.8, 0.8, 1.7)}


def make_frames(
    n_frames: int, seed: int = 0, n_gt: int = 30, n_pred: int = 80
) -> Tuple[List[Dict[str, np.ndarray]], List[Dict[str, np.ndarray]]]:
    """A detector-like workload: ~80 % of GT found (with noise, some twice), the rest FPs."""
    rng = np.random.default_rng(seed)
    gts, dets = [], []
    for _ in range(n_frames):
        g = int(rng.integers(n_gt - 5, n_gt + 6))
        names = rng.choice(CLASSES, g, p=CLASS_P)
        size = np.array([SIZES[n] for n in names]) * rng.uniform(0.85, 1.15, (g, 3))
        centre = np.c_[rng.uniform(-75, 75, (g, 2)), rng.uniform(-0.5, 1.0, g)]
        boxes = np.c_[centre, size, rng.uniform(-np.pi, np.pi, g)]
        points = rng.choice([1, 3, 5, 20, 100, 500], g, p=[0.05, 0.05, 0.05, 0.25, 0.3, 0.3])
        gts.append({"name": names, "gt_boxes_lidar": boxes, "num_points_in_gt": points})

        found = rng.random(g) < 0.8
        twice = found & (rng.random(g) < 0.15)
        src = np.r_[np.nonzero(found)[0], np.nonzero(twice)[0]]
        tp_boxes = boxes[src].copy()
        tp_boxes[:, :3] += rng.normal(0, 0.15, (len(src), 3))
        tp_boxes[:, 3:6] *= rng.normal(1, 0.05, (len(src), 3))
        tp_boxes[:, 6] += rng.normal(0, 0.15, len(src)) + np.pi * (rng.random(len(src)) < 0.05)
        n_fp = max(0, int(rng.integers(n_pred - 10, n_pred + 11)) - len(src))
        fp_names = rng.choice(CLASSES, n_fp, p=CLASS_P)
        fp_size = np.array([SIZES[n] for n in fp_names]).reshape(n_fp, 3)
        fp_centre = np.c_[rng.uniform(-75, 75, (n_fp, 2)), rng.uniform(-0.5, 1.0, n_fp)]
        fp_boxes = np.c_[fp_centre, fp_size, rng.uniform(-np.pi, np.pi, n_fp)]
        dets.append(
            {
                "name": np.r_[names[src], fp_names],
                "score": np.r_[rng.beta(5, 2, len(src)), rng.beta(2, 5, n_fp)],
                "boxes_lidar": np.r_[tp_boxes, fp_boxes].reshape(-1, 7),
            }
        )
    return gts, dets


def to_json(gts: List[Dict[str, Any]], dets: List[Dict[str, Any]], path: Path) -> None:
    """Writes the frames as `tools/waymo_oracle.py` reads them (float32 values, exactly)."""

    def conv(anno: Dict[str, Any]) -> Dict[str, Any]:
        out = {}
        for key, val in anno.items():
            arr = np.asarray(val)
            if key in ("gt_boxes_lidar", "boxes_lidar", "score"):
                arr = arr.astype(np.float32)
            out[key] = arr.tolist()
        return out

    payload = {"gt_annos": [conv(g) for g in gts], "det_annos": [conv(d) for d in dets]}
    payload["class_names"] = list(CLASSES)
    path.write_text(json.dumps(payload))


def time_ours(gts: list, dets: list, runs: int) -> Tuple[float, Dict[str, float], float]:
    """(median s of `runs` calls after one warm-up, metrics, first-call s incl. JIT/cache load)."""
    t0 = time.perf_counter()
    metrics = compute_waymo_metrics(gts, dets, CLASSES)
    first = time.perf_counter() - t0
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        compute_waymo_metrics(gts, dets, CLASSES)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), metrics, first


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    gts, dets = make_frames(args.frames, args.seed)
    n_gt = sum(len(g["name"]) for g in gts) / max(1, len(gts))
    n_pd = sum(len(d["name"]) for d in dets) / max(1, len(dets))
    print(f"{args.frames} frames, {n_gt:.1f} GT and {n_pd:.1f} predictions per frame")
    ours, metrics, first = time_ours(gts, dets, args.runs)
    print(
        f"  pcdet_ev compute_waymo_metrics     {ours:8.3f} s   (median of {args.runs}; "
        f"first call {first:.2f} s incl. numba cache load / compile)"
    )
    print(
        f"  mAP/mAPH L1 {metrics['mAP_L1']:.4f}/{metrics['mAPH_L1']:.4f}  "
        f"L2 {metrics['mAP_L2']:.4f}/{metrics['mAPH_L2']:.4f}"
    )

    oracle = os.environ.get("WAYMO_ORACLE_PYTHON")
    if not oracle:
        print(
            "  official op: set WAYMO_ORACLE_PYTHON (a Python with waymo_open_dataset) to compare"
        )
        return
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.json"
        to_json(gts, dets, path)
        cmd = [
            oracle,
            str(REPO / "tools" / "waymo_oracle.py"),
            str(path),
            "--repeat",
            str(args.runs + 1),
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        print(f"  official op failed (exit {res.returncode}):\n{res.stderr[-2000:]}")
        sys.exit(1)
    off = json.loads(res.stdout)
    op_time = statistics.median(off["op_time_s"][1:]) if args.runs else off["op_time_s"][0]
    print(
        f"  official op (TF {off['tensorflow']})       {op_time:8.3f} s   (median of "
        f"{args.runs} after a warm-up call; first call {off['op_time_s'][0]:.3f} s)"
    )
    print(f"  speed ratio op / ours: {op_time / ours:.2f}x")
    diffs = {k: abs(metrics[k] - v) for k, v in off["metrics"].items()}
    same = all(np.float32(metrics[k]) == np.float32(v) for k, v in off["metrics"].items())
    print(f"  metrics identical to the op (float32): {same}; max |diff| {max(diffs.values()):.3g}")


if __name__ == "__main__":
    main()
