"""A Kalman tracker's blind-time error per evaluation slice, from GT boxes with centre noise.

    python benchmarks/tracker_slices.py                        # data/ev_synth, split val
    python benchmarks/tracker_slices.py --root DIR --split val --sigma 0.15 --seed 0

The "detector" is the GT at t = 0 (boxes with at least one LiDAR point, every class) with
Gaussian noise of `--sigma` m on x, y and z; `online_kalman_motion` moves each detection by its
track's velocity and yaw rate. For every object detected at t = 0 the script compares the moved
box with the object's GT box at t = 0.9 (same obj_id, so no matching is needed) and prints the
rms and median centre error per bin of the track-age, motion and ego slices
(pcdet_ev.evaluation.slices), with the box counts and the moving (>= 0.5 m/s) box counts. Each
sequence's last frame is dropped, as the loaders do.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np
from kalman_baseline_eval import load_split_infos

from pcdet_ev.evaluation.baselines import gt_detections, online_kalman_motion
from pcdet_ev.evaluation.blind_time import frame_id_of
from pcdet_ev.evaluation.slices import SLICE_BINS, slice_labels
from pcdet_ev.utils.array_utils import box_rows
from pcdet_ev.utils.label_frame import in_active_frame

REPO = Path(__file__).resolve().parents[1]
SLICES = ("track_age", "motion", "ego")


def infos_in_active_frame(infos: Sequence[Dict[str, Any]]) -> List[Dict[str, Any]]:
    """The infos with blind-time labels stored in the sensor frame at t (``label_frame``
    'sensor_at_t', world v2) moved into the active frame, where these benchmarks work."""
    return [in_active_frame(i) for i in infos]


def drop_last_frames(infos: Sequence[Dict[str, Any]]) -> List[Dict[str, Any]]:
    """Every sequence's infos without its last frame (DROP_LAST_FRAME)."""
    last: Dict[str, int] = {}
    for info in infos:
        seq = str(info.get("sequence_name", ""))
        last[seq] = max(last.get(seq, -1), int(info["sample_idx"]))
    return [i for i in infos if int(i["sample_idx"]) != last[str(i.get("sequence_name", ""))]]


def tracker_errors(infos: Sequence[Dict[str, Any]], sigma: float, seed: int) -> Dict[str, Any]:
    """{slice: {bin: [errors (m)]}} and {slice: {bin: moving count}} at t = 0.9."""
    rng = np.random.default_rng(seed)
    detections = gt_detections(infos)
    ids_of = {}
    for info in infos:
        anno = info["annos"][0]
        keep = np.asarray(anno["num_points_in_gt"]).reshape(-1) >= 1
        ids_of[frame_id_of(info)] = np.asarray(anno["obj_ids"])[keep]
        det = detections[frame_id_of(info)]
        det["boxes_lidar"] = det["boxes_lidar"].copy()
        det["boxes_lidar"][:, :3] += rng.normal(0.0, sigma, (len(det["boxes_lidar"]), 3))
    preds = online_kalman_motion(infos, detections)
    last = len(infos[0]["annos"]) - 1
    moved = {p["frame_id"]: p for p in preds if int(p["time_index"]) == last}
    labels = slice_labels(infos, times=[last / len(infos[0]["annos"])])
    errors: Dict[str, Dict[str, List[float]]] = {s: defaultdict(list) for s in SLICES}
    moving: Dict[str, Dict[str, int]] = {s: defaultdict(int) for s in SLICES}
    for f, info in enumerate(infos):
        frame = frame_id_of(info)
        anno = info["annos"][last]
        gt = box_rows(anno["gt_boxes_lidar"], len(anno["name"]))
        row_of = {o: k for k, o in enumerate(np.asarray(anno["obj_ids"]))}
        gt0 = info["annos"][0]
        b0 = box_rows(gt0["gt_boxes_lidar"], len(gt0["name"]))
        c0 = {o: b0[k, :3] for k, o in enumerate(np.asarray(gt0["obj_ids"]))}
        for oid, box in zip(ids_of[frame], moved[frame]["boxes_lidar"]):
            k = row_of.get(oid)
            if k is None:
                continue  # left the labels before t = 0.9
            err = float(np.linalg.norm(box[:3] - gt[k, :3]))
            speed = float(np.linalg.norm(gt[k, :2] - c0[oid][:2])) / 0.09
            for s in SLICES:
                b = str(labels[f][0][s][k])
                errors[s][b].append(err)
                moving[s][b] += int(speed >= 0.5)
    return {"errors": errors, "moving": moving}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=REPO / "data" / "ev_synth")
    parser.add_argument("--split", default="val")
    parser.add_argument("--sigma", type=float, default=0.15, help="centre noise (m)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    infos = infos_in_active_frame(drop_last_frames(load_split_infos(args.root, args.split)))
    res = tracker_errors(infos, args.sigma, args.seed)
    print(
        f"online_kalman_motion on GT + {args.sigma} m noise, {args.root} {args.split} "
        f"({len(infos)} frames, {time.perf_counter() - start:.0f} s): centre error at t = 0.9"
    )
    print("\n| slice | bin | boxes | moving boxes | rms (m) | median (m) |")
    print("|---|---|---:|---:|---:|---:|")
    for s in SLICES:
        for b in SLICE_BINS[s]:
            e = np.asarray(res["errors"][s].get(b, []))
            if len(e) == 0:
                print(f"| {s} | {b} | 0 | 0 | - | - |")
                continue
            rms = float(np.sqrt(np.mean(e**2)))
            print(f"| {s} | {b} | {len(e)} | {res['moving'][s][b]} | {rms:.3f} | "
                  f"{float(np.median(e)):.3f} |")  # fmt: skip


if __name__ == "__main__":
    main()
