"""What a dataset's labels hold for blind-time detection, from its 100 FPS infos: manoeuvres,
the ego's turns, births outside sequence starts, sequence-start boxes and a moving vehicle's
image motion. The synthetic generator writes them to `<out>/stats.json`; for any root in the
Ev-Waymo layout:

    python -m pcdet_ev.datasets.synthetic.stats DATA_PATH [--split val] [--out stats.json]

Definitions (objects by `obj_ids`; one "box" per object per active frame, at t = 0; velocity
is the interval's, from the centre at the first and last label time in the fixed active frame):
- moving: speed >= 0.5 m/s; yaw rate over the interval; acceleration from the change of the
  interval velocity (in world axes, by each frame's `pose`) since the previous frame (frames
  in a row only);
- ego yaw rate over the interval from `pose_at_t`;
- first sighting: an object at t = 0 of a frame but not at t = 0 of the previous one, in frames
  other than a sequence's first (per moving-object box, and the share within 30 m);
- blind-time birth: an object at some t > 0 of an interval, with LiDAR points, but not at t = 0;
- image motion: how far the projected centre of a moving vehicle moves in the t = 0 camera
  between t = 0 and the last label time (its own motion; pixels of image_0 at file size).
Labels stored in the sensor frame at t (an info's ``label_frame`` "sensor_at_t", world v2) are
moved into the active frame first. Each figure is printed beside the synthetic v2 target of
issue 27.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from ...utils.calibration import Calibration
from ...utils.common_utils import limit_period
from ...utils.label_frame import in_active_frame
from ...utils.safe_pickle import load_pickle

__all__ = ["TARGETS", "dataset_stats", "split_infos", "format_stats"]

MOVING_SPEED = 0.5
# (key, comparison, value): the v2 targets of issue 27 on the default dataset.
TARGETS = {
    "vehicle_yaw_rate_gt_0.15": (">=", 0.15),
    "vehicle_accel_gt_2": (">=", 0.10),
    "ego_yaw_rate_gt_0.1": (">=", 0.15),
    "first_sightings_per_moving_box": ("in", (0.02, 0.03)),
    "first_sightings_within_30m": (">=", 0.5),
    "sequence_start_boxes": ("<", 0.02),
    "vehicle_image_motion_px_median": (">=", 1.5),
}


def _objects(anno: Mapping[str, Any]) -> Dict[Any, np.ndarray]:
    boxes = np.asarray(anno["gt_boxes_lidar"], np.float64)
    boxes = boxes.reshape(len(boxes), -1) if boxes.size else np.zeros((0, 7))
    ids = [i.item() if hasattr(i, "item") else i for i in np.asarray(anno["obj_ids"])]
    return dict(zip(ids, boxes))


def split_infos(root: Path, split: str) -> List[Dict[str, Any]]:
    """The 100 FPS infos of ImageSets/{split}_sample.txt's sequences (each sequence's last
    frame kept)."""
    lines = (root / "ImageSets" / f"{split}_sample.txt").read_text().split()
    infos: List[Dict[str, Any]] = []
    for line in lines:
        seq = line[: -len(".tfrecord")] if line.endswith(".tfrecord") else line
        infos.extend(load_pickle(root / seq / f"{seq}_interpolate_fov_bbox_lidar_check.pkl"))
    return infos


def dataset_stats(infos: Sequence[Mapping[str, Any]], period_us: float = 100000.0) -> Dict:
    """The statistics of the module docstring, as fractions / medians with their counts."""
    period = float(period_us) * 1e-6
    by_seq: Dict[str, List[Mapping[str, Any]]] = defaultdict(list)
    for info in infos:
        info = in_active_frame(info)  # the figures are the active frame's
        by_seq[str(info.get("sequence_name", ""))].append(info)
    veh_moving = veh_yaw = veh_accel = veh_accel_known = 0
    moving_boxes = first = first_near = 0
    start_boxes = all_boxes = 0
    births = 0
    ego_intervals = ego_turning = 0
    image_motion: List[float] = []
    for frames in by_seq.values():
        frames = sorted(frames, key=lambda i: int(i["sample_idx"]))
        prev_ids: Optional[set] = None
        prev_vel: Dict[Any, np.ndarray] = {}
        prev_idx = None
        for n, info in enumerate(frames):
            annos = info["annos"]
            steps = len(annos)
            span = (steps - 1) * period / steps
            at0 = _objects(annos[0])
            atl = _objects(annos[-1])
            consecutive = prev_idx is not None and int(info["sample_idx"]) == prev_idx + 1
            all_boxes += len(at0)
            if n == 0:
                start_boxes += len(at0)
            seen_later = set()
            for anno in annos[1:]:
                pts = np.asarray(anno["num_points_in_gt"]).reshape(-1)
                for (oid, _), p in zip(_objects(anno).items(), pts):
                    if oid not in at0 and p > 0:
                        seen_later.add(oid)
            births += len(seen_later)
            names0 = dict(zip(_objects(annos[0]).keys(), np.asarray(annos[0]["name"]).astype(str)))
            vel: Dict[Any, np.ndarray] = {}
            calib = _calibration(info)
            for oid, box0 in at0.items():
                box1 = atl.get(oid)
                if box1 is None or span <= 0:
                    continue
                v = _to_world(info, (box1[:2] - box0[:2]) / span)
                vel[oid] = v
                speed = float(np.linalg.norm(v))
                if speed < MOVING_SPEED:
                    continue
                moving_boxes += 1
                if n > 0 and prev_ids is not None and oid not in prev_ids:
                    first += 1
                    first_near += int(np.hypot(box0[0], box0[1]) < 30.0)
                if names0.get(oid) != "Vehicle":
                    continue
                veh_moving += 1
                turn = float(limit_period(np.asarray(box1[6] - box0[6]), 0.5, 2.0 * math.pi))
                veh_yaw += int(abs(turn) / span > 0.15)
                if consecutive and oid in prev_vel:
                    veh_accel_known += 1
                    veh_accel += int(np.linalg.norm(v - prev_vel[oid]) / period > 2.0)
                if calib is not None:
                    uv, depth = calib.lidar_to_img(np.stack([box0[:3], box1[:3]]))
                    if np.all(np.asarray(depth) > 0.5):
                        image_motion.append(float(np.linalg.norm(uv[1] - uv[0])))
            poses = info.get("pose_at_t")
            if poses is not None and len(poses) > 1:
                rel = np.linalg.inv(np.asarray(poses[0])) @ np.asarray(poses[-1])
                ego_intervals += 1
                ego_turning += int(abs(math.atan2(rel[1, 0], rel[0, 0])) / span > 0.1)
            prev_ids, prev_vel, prev_idx = set(at0), vel, int(info["sample_idx"])

    def frac(a: int, b: int) -> Optional[float]:
        return a / b if b else None

    return {
        "frames": len(infos),
        "sequences": len(by_seq),
        "boxes_t0": all_boxes,
        "moving_boxes": moving_boxes,
        "moving_vehicle_boxes": veh_moving,
        "vehicle_yaw_rate_gt_0.15": frac(veh_yaw, veh_moving),
        "vehicle_accel_gt_2": frac(veh_accel, veh_accel_known),
        "ego_intervals": ego_intervals,
        "ego_yaw_rate_gt_0.1": frac(ego_turning, ego_intervals),
        "first_sightings": first,
        "first_sightings_per_moving_box": frac(first, moving_boxes),
        "first_sightings_within_30m": frac(first_near, first),
        "blind_time_births": births,
        "sequence_start_boxes": frac(start_boxes, all_boxes),
        "vehicle_image_motion_px_median": (
            float(np.median(image_motion)) if image_motion else None
        ),
    }


def _to_world(info: Mapping[str, Any], v: np.ndarray) -> np.ndarray:
    """An xy velocity of the frame's LiDAR frame in world axes (its `pose` rotation), so that
    velocities of consecutive frames compare while the ego turns; as given without a pose."""
    pose = info.get("pose")
    if pose is None:
        return v
    return np.asarray(pose, np.float64)[:2, :2] @ v


def _calibration(info: Mapping[str, Any]) -> Optional[Calibration]:
    image = info.get("image") or {}
    try:
        shape = tuple(int(v) for v in image["image_shape_0"])
        return Calibration.from_waymo(image["image_0_intrinsic"], image["image_0_extrinsic"], shape)
    except (KeyError, TypeError, ValueError):
        return None


def format_stats(stats: Mapping[str, Any]) -> str:
    """One line per figure, with its v2 target and whether it is met."""
    lines = []
    for key, value in stats.items():
        shown = "-" if value is None else (f"{value:.4f}" if isinstance(value, float) else value)
        target = TARGETS.get(key)
        if target is None:
            lines.append(f"{key}: {shown}")
            continue
        op, bound = target
        if value is None:
            met = "n/a"
        elif op == "in":
            met = "met" if bound[0] <= value <= bound[1] else "not met"
        else:
            ok = value >= bound if op == ">=" else value < bound
            met = "met" if ok else "not met"
        want = f"in [{bound[0]}, {bound[1]}]" if op == "in" else f"{op} {bound}"
        lines.append(f"{key}: {shown} (v2 target {want}: {met})")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data_path", type=Path)
    parser.add_argument("--split", default="val")
    parser.add_argument("--out", type=Path, default=None, help="also write the stats as JSON")
    args = parser.parse_args(argv)
    stats = dataset_stats(split_infos(args.data_path, args.split))
    print(f"{args.data_path} ({args.split}):\n{format_stats(stats)}")
    if args.out is not None:
        args.out.write_text(json.dumps(stats, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
