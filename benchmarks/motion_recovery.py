"""How much of the true motion a blind-time method recovers, from saved predictions.

    python benchmarks/motion_recovery.py --pred output/.../eval/epoch_2/val/result.pkl \
        [--data data/ev_synth] [--split val] [--score 0.3]

For every t = 0 prediction (score >= --score) matched to a GT box of its class at t = 0 (centre
within 1 m), and every label time t > 0 at which that object is labelled, it compares the
predicted centre displacement from t = 0 with the true one. Per class and t it prints the mean
true displacement, the least-squares slope of predicted on true displacement (1: the motion is
right; 0: the box is held), and the median centre error of the method against holding the
t = 0 box. The predictions must keep the t = 0 order at every t (Ev3DOD moves B0's boxes).
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path
from typing import Dict, List

import numpy as np

from pcdet_ev.utils.frames import frame_id_of
from pcdet_ev.utils.safe_pickle import load_pickle


def load_label_infos(data: Path, split: str) -> Dict[str, List[dict]]:
    """frame id -> annos at the 10 label times, from the 100 FPS info pickles of `split`."""
    names = (data / "ImageSets" / f"{split}_sample.txt").read_text().split()
    out = {}
    for seq in names:
        path = data / seq / f"{seq}_interpolate_fov_bbox_lidar_check.pkl"
        for info in load_pickle(path):
            out[frame_id_of(info)] = info["annos"]
    return out


def motion_recovery(preds: List[dict], labels: Dict[str, List[dict]], score: float) -> dict:
    """(class, label index) -> lists of true / predicted displacements (2,) and centre errors."""
    by_frame: Dict[str, Dict[int, dict]] = defaultdict(dict)
    for p in preds:
        by_frame[p["frame_id"]][int(p["time_index"])] = p
    acc: dict = defaultdict(lambda: defaultdict(list))
    for fid, per_t in by_frame.items():
        if fid not in labels or 0 not in per_t:
            continue
        annos, p0 = labels[fid], per_t[0]
        gt0 = annos[0]
        if len(gt0["gt_boxes_lidar"]) == 0:
            continue
        for i in np.nonzero(p0["score"] >= score)[0]:
            b0, cls = p0["boxes_lidar"][i], p0["name"][i]
            dist = np.linalg.norm(gt0["gt_boxes_lidar"][:, :2] - b0[:2], axis=1)
            dist[gt0["name"] != cls] = np.inf
            j = int(np.argmin(dist))
            if dist[j] > 1.0:
                continue
            for k in range(1, len(annos)):
                rows = np.nonzero(annos[k]["obj_ids"] == gt0["obj_ids"][j])[0]
                if len(rows) == 0 or k not in per_t:
                    continue
                gt_k = annos[k]["gt_boxes_lidar"][rows[0]]
                moved = per_t[k]["boxes_lidar"][i]
                a = acc[(cls, k)]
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
    args = parser.parse_args()
    preds = load_pickle(args.pred)
    acc = motion_recovery(preds, load_label_infos(Path(args.data), args.split), args.score)
    print("| class | t | boxes | mean true motion (m) | slope | median error (m) | hold |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for cls in sorted({c for c, _ in acc}):
        for k in sorted(k for c, k in acc if c == cls):
            a = acc[(cls, k)]
            true, pred = np.array(a["true"]), np.array(a["pred"])
            slope = float((pred * true).sum() / max((true * true).sum(), 1e-12))
            print(
                f"| {cls} | 0.{k} | {len(true)} | {np.linalg.norm(true, axis=1).mean():.3f} | "
                f"{slope:.2f} | {np.median(a['err']):.3f} | {np.median(a['hold']):.3f} |"
            )


if __name__ == "__main__":
    main()
