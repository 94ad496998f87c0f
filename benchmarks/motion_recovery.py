"""How much of the true motion a blind-time method recovers, from saved predictions.

    python benchmarks/motion_recovery.py --pred output/.../eval/epoch_2/val/result.pkl \
        [--data data/ev_synth] [--split val] [--score 0.3]

For every t = 0 prediction (score >= --score) matched to a GT box of its class at t = 0 (centre
within 1 m), and every label time t > 0 at which that object is labelled, it compares the
predicted centre displacement from t = 0 with the true one. Per class and t it prints the mean
true displacement, the least-squares slope of predicted on true displacement (1: the motion is
right; 0: the box is held), and the median centre error of the method against holding the
t = 0 box. The predictions must keep the t = 0 order at every t (Ev3DOD moves B0's boxes).

--ceiling also scores (Waymo mAPH L2, pooled and per t) what a perfect motion head would give:
every matched t = 0 box moved rigidly with its object's true motion (rotated about the object's
centre by its heading change, translated with it; size and score kept), the others held, beside
the method and online_hold. It is the ceiling of any method that moves the t = 0 boxes and
keeps their scores.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch

from pcdet_ev.evaluation.blind_time import evaluate_blind_time
from pcdet_ev.models.model_utils.motion_coding import rigid_follow
from pcdet_ev.tracking.association import nearest_same_class
from pcdet_ev.utils.frames import frame_id_of
from pcdet_ev.utils.safe_pickle import load_pickle


def load_infos(data: Path, split: str) -> Dict[str, dict]:
    """frame id -> 100 FPS info (annos at the 10 label times) of the sequences of `split`."""
    names = (data / "ImageSets" / f"{split}_sample.txt").read_text().split()
    out = {}
    for seq in names:
        path = data / seq / f"{seq}_interpolate_fov_bbox_lidar_check.pkl"
        for info in load_pickle(path):
            out[frame_id_of(info)] = info
    return out


def match_to_gt0(p0: dict, gt0: dict, max_dist: float = 1.0) -> np.ndarray:
    """(K,) row of the t = 0 GT of its class whose BEV centre is nearest each box of the
    prediction p0, or -1 beyond max_dist metres."""
    return nearest_same_class(p0["boxes_lidar"], p0["name"], gt0["gt_boxes_lidar"],
                              gt0["name"], max_dist)  # fmt: skip


def true_motion_predictions(preds: List[dict], infos: Dict[str, dict]) -> List[dict]:
    """The t = 0 predictions of `preds` at every label time, each box matched to a t = 0 GT
    moved with that object's true motion (held where unmatched or the object is gone)."""
    out = []
    for p0 in (p for p in preds if int(p["time_index"]) == 0):
        annos = infos[p0["frame_id"]]["annos"]
        gt0 = annos[0]
        rows = match_to_gt0(p0, gt0)
        for k in range(len(annos)):
            boxes = np.array(p0["boxes_lidar"], dtype=np.float64)[:, :7].copy()
            for i, j in enumerate(rows):
                if j < 0:
                    continue
                at_k = np.nonzero(annos[k]["obj_ids"] == gt0["obj_ids"][j])[0]
                if len(at_k):
                    end = annos[k]["gt_boxes_lidar"][at_k[0]]
                    moved = rigid_follow(
                        *(
                            torch.from_numpy(np.asarray(b, np.float64)[None, :7])
                            for b in (boxes[i], gt0["gt_boxes_lidar"][j], end)
                        )
                    )
                    boxes[i] = moved[0].numpy()
            out.append({"frame_id": p0["frame_id"], "time_index": k, "t": k / len(annos),
                        "name": p0["name"],
                        "score": p0["score"], "boxes_lidar": boxes})  # fmt: skip
    return out


MOVING_SPEED = 0.5  # m/s over the ground


def motion_recovery(
    preds: List[dict], labels: Dict[str, List[dict]], score: float, by_motion: bool = False
) -> dict:
    """(class, label index) -> lists of true / predicted displacements (2,) and centre errors;
    by_motion: classes split into '<class> moving' (ground speed at t = 0, the labels' vx, vy,
    >= MOVING_SPEED) and '<class> static'."""
    by_frame: Dict[str, Dict[int, dict]] = defaultdict(dict)
    for p in preds:
        by_frame[p["frame_id"]][int(p["time_index"])] = p
    acc: dict = defaultdict(lambda: defaultdict(list))
    for fid, per_t in by_frame.items():
        if fid not in labels or 0 not in per_t:
            continue
        annos, p0 = labels[fid], per_t[0]
        gt0 = annos[0]
        matched = match_to_gt0(p0, gt0)
        for i in np.nonzero(p0["score"] >= score)[0]:
            b0, cls = p0["boxes_lidar"][i], p0["name"][i]
            j = int(matched[i])
            if j < 0:
                continue
            key = cls
            if by_motion:
                speed = float(np.linalg.norm(gt0["gt_boxes_lidar"][j][7:9]))
                key = f"{cls} {'moving' if speed >= MOVING_SPEED else 'static'}"
            for k in range(1, len(annos)):
                rows = np.nonzero(annos[k]["obj_ids"] == gt0["obj_ids"][j])[0]
                if len(rows) == 0 or k not in per_t:
                    continue
                gt_k = annos[k]["gt_boxes_lidar"][rows[0]]
                moved = per_t[k]["boxes_lidar"][i]
                a = acc[(key, k)]
                a["true"].append(gt_k[:2] - gt0["gt_boxes_lidar"][j][:2])
                a["pred"].append(moved[:2] - b0[:2])
                a["err"].append(float(np.linalg.norm(moved[:2] - gt_k[:2])))
                a["hold"].append(float(np.linalg.norm(b0[:2] - gt_k[:2])))
    return acc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pred", required=True, help="result.pkl of tools/test.py")
    parser.add_argument("--data", default="data/ev_synth", help="dataset root")
    parser.add_argument("--split", default="val")
    parser.add_argument("--score", type=float, default=0.3, help="t = 0 score threshold")
    parser.add_argument(
        "--ceiling", action="store_true", help="also score the t = 0 boxes moved by the true motion"
    )
    parser.add_argument(
        "--by_motion",
        action="store_true",
        help=f"split each class into moving (>= {MOVING_SPEED} m/s at t = 0) and static objects",
    )
    args = parser.parse_args()
    preds = load_pickle(args.pred)
    infos = load_infos(Path(args.data), args.split)
    labels = {fid: info["annos"] for fid, info in infos.items()}
    acc = motion_recovery(preds, labels, args.score, args.by_motion)
    print("| class | t | boxes | mean true motion (m) | slope | median error (m) | hold |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for cls in sorted({c for c, _ in acc}):
        for k in sorted(k for c, k in acc if c == cls):
            a = acc[(cls, k)]
            true, pred = np.array(a["true"]), np.array(a["pred"])
            # a static object's true motion is ~0: its slope is noise, its error is what counts
            slope = float((pred * true).sum() / max((true * true).sum(), 1e-12))
            print(
                f"| {cls} | 0.{k} | {len(true)} | {np.linalg.norm(true, axis=1).mean():.3f} | "
                f"{slope:.2f} | {np.median(a['err']):.3f} | {np.median(a['hold']):.3f} |"
            )

    if args.ceiling:
        print_ceiling(preds, infos)


def print_ceiling(preds: List[dict], infos: Dict[str, dict]) -> None:
    """mAPH L2 (%) pooled and per t of the method, online_hold and the true-motion ceiling."""
    frames = {p["frame_id"] for p in preds}
    gt = [info for fid, info in infos.items() if fid in frames]
    hold = []
    for p in (p for p in preds if int(p["time_index"]) == 0):
        steps = len(infos[p["frame_id"]]["annos"])
        hold += [{**p, "time_index": k, "t": k / steps} for k in range(steps)]
    rows = {
        "method": preds,
        "online_hold": hold,
        "true motion": true_motion_predictions(preds, infos),
    }
    results = {name: evaluate_blind_time(gt, p, warn=False) for name, p in rows.items()}
    times = sorted(results["method"]["per_time"])
    print("\n| mAPH L2 | pooled | " + " | ".join(f"t = {t:.1f}" for t in times) + " |")
    print("|---|---:|" + "---:|" * len(times))
    for name, res in results.items():
        cells = [res["pooled"]["mAPH_L2"]] + [res["per_time"][t]["mAPH_L2"] for t in times]
        print(f"| {name} | " + " | ".join(f"{100 * v:.2f}" for v in cells) + " |")


if __name__ == "__main__":
    main()
