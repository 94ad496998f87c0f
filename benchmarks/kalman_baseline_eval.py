"""Blind-time baselines on the synthetic val split, from a simulated detector (no model needed).

    python benchmarks/kalman_baseline_eval.py                       # data/ev_synth, split val
    python benchmarks/kalman_baseline_eval.py --root data/ev_synth --split val --seed 0

The "detector" is the GT at t = 0 (boxes with at least one LiDAR point): once exact, once with
10 cm Gaussian noise on the centre, 3 degrees on the heading, 10 % of the boxes missed and a few
false positives per frame (seeded). Each baseline is built from those t = 0 detections and scored
with the blind-time Waymo metric (mAPH L2 pooled over t = 0.0 ... 0.9, and per class); the script
prints one table per detector.
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np

from pcdet_ev.datasets.synthetic.writer import read_split
from pcdet_ev.evaluation.baselines import BASELINES, gt_detections
from pcdet_ev.evaluation.blind_time import DEFAULT_CLASSES, evaluate_blind_time, frame_id_of
from pcdet_ev.utils.safe_pickle import load_pickle

REPO = Path(__file__).resolve().parents[1]
METHODS = ("online_hold", "online_const_velocity", "online_kalman", "offline_box_interp")
FP_SIZES = {"Vehicle": (4.5, 1.9, 1.6), "Pedestrian": (0.8, 0.8, 1.75), "Cyclist": (1.8, 0.7, 1.7)}


def load_split_infos(root: Path, split: str) -> List[Dict[str, Any]]:
    """The 100 FPS infos of every sequence of ImageSets/{split}_sample.txt, in order."""
    infos: List[Dict[str, Any]] = []
    for seq in read_split(str(root), split):
        path = root / seq / f"{seq}_interpolate_fov_bbox_lidar_check.pkl"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing 100 FPS infos of sequence '{seq}'")
        infos.extend(load_pickle(path))  # arrays, containers and scalars only
    return infos


def noisy_detections(
    infos: Sequence[Dict[str, Any]],
    *,
    seed: int = 0,
    sigma_xyz: float = 0.1,
    sigma_heading_deg: float = 3.0,
    miss_rate: float = 0.1,
    fp_per_frame: float = 2.0,
) -> Dict[str, Dict[str, np.ndarray]]:
    """GT detections at t = 0 with Gaussian centre / heading noise, misses and false positives.

    True positives score U(0.5, 1), false positives U(0.05, 0.6); the false positives are
    placed uniformly over the BEV extent of the frame's GT with a random class and heading.
    """
    rng = np.random.default_rng(seed)
    out = {}
    for frame_id, det in gt_detections(infos, class_names=DEFAULT_CLASSES).items():
        keep = rng.random(len(det["name"])) >= miss_rate
        boxes = det["boxes_lidar"][keep].copy()
        boxes[:, 0:3] += rng.normal(0.0, sigma_xyz, (len(boxes), 3))
        boxes[:, 6] += rng.normal(0.0, math.radians(sigma_heading_deg), len(boxes))
        n_fp = int(rng.poisson(fp_per_frame))
        ref = det["boxes_lidar"] if len(det["name"]) else np.zeros((1, 7))
        lo, hi = ref[:, 0:2].min(axis=0) - 5.0, ref[:, 0:2].max(axis=0) + 5.0
        fp_names = rng.choice(DEFAULT_CLASSES, n_fp)
        fp = np.zeros((n_fp, 7))
        fp[:, 0:2] = rng.uniform(lo, hi, (n_fp, 2))
        fp[:, 2] = rng.uniform(0.5, 1.0, n_fp)
        fp[:, 3:6] = np.array([FP_SIZES[n] for n in fp_names]).reshape(n_fp, 3)
        fp[:, 6] = rng.uniform(-math.pi, math.pi, n_fp)
        out[frame_id] = {
            "name": np.concatenate([det["name"][keep], fp_names]).astype(str),
            "score": np.concatenate(
                [rng.uniform(0.5, 1.0, len(boxes)), rng.uniform(0.05, 0.6, n_fp)]
            ),
            "boxes_lidar": np.concatenate([boxes, fp]),
        }
    return out


def score_methods(
    infos: Sequence[Dict[str, Any]], detections: Dict[str, Dict[str, np.ndarray]]
) -> Dict[str, Dict[str, float]]:
    """{method: {"mAPH_L2", per-class APH L2, "seconds"}} of each baseline from `detections`."""
    rows = {}
    for name in METHODS:
        if name not in BASELINES:
            continue
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            preds = BASELINES[name](infos, detections)
        build_s = time.perf_counter() - start
        res = evaluate_blind_time(infos, preds, DEFAULT_CLASSES, warn=False)
        pooled = res["pooled"]
        row = {"mAPH_L2": pooled["mAPH_L2"], "build_s": build_s}
        for cls in DEFAULT_CLASSES:
            row[cls] = pooled[f"OBJECT_TYPE_TYPE_{cls.upper()}_LEVEL_2/APH"]
        row["t=0.9"] = res["per_time"][0.9]["mAPH_L2"]
        rows[name] = row
    return rows


def format_table(title: str, rows: Dict[str, Dict[str, float]]) -> str:
    """A markdown table: one row per method, APH L2 in fractions."""
    head = ["method", "mAPH L2", *(f"{c} APH" for c in DEFAULT_CLASSES), "mAPH L2 @0.9", "build s"]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        cells = [r["mAPH_L2"], *(r[c] for c in DEFAULT_CLASSES), r["t=0.9"]]
        lines.append(
            f"| {name} | " + " | ".join(f"{v:.3f}" for v in cells) + f" | {r['build_s']:.2f} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default=str(REPO / "data" / "ev_synth"))
    parser.add_argument("--split", default="val")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    infos = load_split_infos(Path(args.root), args.split)
    frames = {frame_id_of(i) for i in infos}
    print(f"{args.root} split {args.split}: {len(frames)} frames")
    noisy = noisy_detections(infos, seed=args.seed)
    print(
        format_table("noisy detector (10 cm, 3 deg, 10 % misses, FPs)", score_methods(infos, noisy))
    )
    print()
    perfect = gt_detections(infos, class_names=DEFAULT_CLASSES)
    print(format_table("perfect detections", score_methods(infos, perfect)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
