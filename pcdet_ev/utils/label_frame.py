"""The frame of blind-time labels: the LiDAR frame of the active timestamp (`active`, what the
synthetic generator writes) or the LiDAR frame at each label time (`sensor_at_t`, what the real
Ev-Waymo labels most likely are: 10 FPS Waymo boxes, each in its own frame's vehicle
coordinates, interpolated to t; docs/DATASETS.md). A box moves between them with the info's
poses: `pose` (world_from_lidar at t = 0) and `pose_at_t[j]` (world_from_lidar at label time j).
"""

from __future__ import annotations

import copy
import math
from typing import Any, Dict, List, Mapping

import numpy as np

from .common_utils import limit_period

__all__ = [
    "LABEL_FRAMES",
    "annos_in_frame",
    "frame_transform",
    "in_active_frame",
    "info_in_frame",
    "transform_boxes",
]

LABEL_FRAMES = ("active", "sensor_at_t")


def frame_transform(from_world: np.ndarray, to_world: np.ndarray) -> np.ndarray:
    """(4, 4) float64 mapping points of the frame `from_world` (world_from_frame, (4, 4)) into
    the frame `to_world`: inv(to_world) @ from_world."""
    a = np.asarray(from_world, np.float64)
    b = np.asarray(to_world, np.float64)
    if a.shape != (4, 4) or b.shape != (4, 4):
        raise ValueError(f"poses: expected (4, 4) matrices, got {a.shape} and {b.shape}")
    return np.linalg.inv(b) @ a


def transform_boxes(boxes: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Boxes (G, 7 + C) float [x, y, z, dx, dy, dz, heading, (vx, vy), ...] -> the same boxes
    in the frame `transform` (4, 4) maps into: centres moved, headings turned by its yaw,
    (vx, vy) rotated (velocities over the ground are vectors); sizes and other columns kept.
    The transform is taken as a rotation about z plus a translation (LiDAR poses on the
    ground), as the heading convention needs."""
    boxes = np.asarray(boxes, np.float64)
    t = np.asarray(transform, np.float64)
    out = boxes.copy()
    if boxes.size == 0:
        return out.reshape(0, boxes.shape[-1] if boxes.ndim == 2 else 7)
    out[:, :3] = boxes[:, :3] @ t[:3, :3].T + t[:3, 3]
    yaw = math.atan2(t[1, 0], t[0, 0])
    out[:, 6] = limit_period(boxes[:, 6] + yaw, 0.5, 2.0 * math.pi)
    if boxes.shape[1] >= 9:
        out[:, 7:9] = boxes[:, 7:9] @ t[:2, :2].T
    return out


def annos_in_frame(info: Mapping[str, Any], source: str, target: str) -> List[Dict[str, Any]]:
    """The info's annos (one dict per label time) with `gt_boxes_lidar` moved from the label
    frame `source` to `target` (LABEL_FRAMES) with `pose` and `pose_at_t`, as float64; copies
    (the info is not changed). The same frame returns plain copies."""
    for name, frame in (("source", source), ("target", target)):
        if frame not in LABEL_FRAMES:
            raise ValueError(f"{name}: expected one of {LABEL_FRAMES}, got {frame!r}")
    annos = [dict(a) for a in info["annos"]]
    if source == target:
        return annos
    if "pose" not in info or info.get("pose_at_t") is None:
        raise ValueError(
            f"info (sample_idx {info.get('sample_idx')}): moving labels from {source} to "
            f"{target} needs its 'pose' and 'pose_at_t'"
        )
    poses = np.asarray(info["pose_at_t"], np.float64)
    if poses.ndim != 3 or len(poses) != len(annos):
        raise ValueError(
            f"info (sample_idx {info.get('sample_idx')}): pose_at_t {poses.shape} for "
            f"{len(annos)} label times"
        )
    pose0 = np.asarray(info["pose"], np.float64)
    for j, anno in enumerate(annos):
        to_sensor = frame_transform(pose0, poses[j])
        t = to_sensor if source == "active" else np.linalg.inv(to_sensor)
        anno["gt_boxes_lidar"] = transform_boxes(anno["gt_boxes_lidar"], t)  # float64
    return annos


def info_in_frame(info: Mapping[str, Any], source: str, target: str) -> Dict[str, Any]:
    """A shallow copy of `info` with annos_in_frame(info, source, target), its ``label_frame``
    saying `target` (so a second conversion of the copy is a no-op, not a second move)."""
    out = copy.copy(dict(info))
    out["annos"] = annos_in_frame(info, source, target)
    out["label_frame"] = target
    return out


def in_active_frame(info: Mapping[str, Any]) -> Mapping[str, Any]:
    """`info` with its blind-time labels in the active frame: moved there when its
    ``label_frame`` says 'sensor_at_t' (world v2), else `info` itself."""
    if info.get("label_frame") == "sensor_at_t":
        return info_in_frame(info, "sensor_at_t", "active")
    return info
