"""Box association between two frames, and moving boxes between LiDAR frames with ego poses.

Poses follow Waymo / Ev-Waymo: ``pose`` (4, 4) maps the LiDAR (vehicle) frame of a frame to the
global frame, so a point p of frame A is ``inv(pose_B) @ pose_A @ p`` in frame B.

Association is one-to-one and solved by the Hungarian algorithm on the BEV (x, y) distance of
box centres. Pairs of different classes, or farther apart than the class's maximum distance, can
never be associated. Among the feasible pairs the solver maximises the number of associations
first and minimises their total distance second.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Tuple, Union

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..utils.array_utils import as_numpy, box_rows
from ..utils.common_utils import limit_period

MaxDistance = Union[float, Mapping[str, float]]

# BEV centre distance (metres per active period, after ego-motion compensation) beyond which two
# detections are not the same object: about 30 m/s for vehicles, 15 m/s for pedestrians (generous
# for detection noise), 25 m/s for cyclists.
DEFAULT_MAX_DISTANCE: Dict[str, float] = {
    "Vehicle": 3.0,
    "Pedestrian": 1.5,
    "Cyclist": 2.5,
    "default": 2.5,
}


def wrap_angle(angle: Any) -> np.ndarray:
    """Angles (any shape) wrapped to [-pi, pi); float64 (``limit_period`` with period 2 pi)."""
    return limit_period(np.asarray(angle, dtype=np.float64), 0.5, 2.0 * np.pi)


def wrap_half_turn(angle: Any) -> np.ndarray:
    """Angles (any shape) wrapped to [-pi/2, pi/2): a heading change taken modulo pi; float64.

    A detector may flip a heading by pi between frames; a real yaw change of more than 90 degrees
    within one active period (100 ms) is not plausible, so the flip is read as no turn.
    """
    return limit_period(np.asarray(angle, dtype=np.float64), 0.5, np.pi)


def check_pose(pose: Any, name: str) -> np.ndarray:
    """A (4, 4) finite rigid transform as float64, or ValueError naming `name`."""
    arr = as_numpy(pose, name, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{name}: expected a (4, 4) pose matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: pose contains non-finite values")
    if np.abs(arr[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-6:
        raise ValueError(f"{name}: bottom row {arr[3].tolist()}, expected [0, 0, 0, 1] (rigid)")
    rot = arr[:3, :3]
    if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-3 or np.linalg.det(rot) < 0:
        raise ValueError(f"{name}: the rotation block is not a rotation (R^T R != I or det < 0)")
    return arr


def relative_transform(pose_from: Any, pose_to: Any) -> np.ndarray:
    """(4, 4) float64 transform taking frame-`from` coordinates into frame `to`.

    pose_from, pose_to: (4, 4) LiDAR-to-global poses of the two frames.
    """
    src = check_pose(pose_from, "pose_from")
    dst = check_pose(pose_to, "pose_to")
    return np.linalg.solve(dst, src)


def transform_boxes(boxes: Any, transform: Any) -> np.ndarray:
    """Boxes (N, 7 + C) moved by a (4, 4) rigid transform; returns (N, 7) float64.

    The heading follows the rotated heading vector, so a small roll or pitch of the ego between
    frames changes it correctly; extra columns (velocities) are dropped.
    """
    arr = as_numpy(boxes, "boxes", dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 7:
        raise ValueError(f"boxes: expected shape (N, 7 + C), got {arr.shape}")
    mat = check_pose(transform, "transform")
    out = arr[:, :7].copy()
    out[:, 0:3] = arr[:, 0:3] @ mat[:3, :3].T + mat[:3, 3]
    direction = np.stack([np.cos(arr[:, 6]), np.sin(arr[:, 6]), np.zeros(len(arr))], axis=1)
    direction = direction @ mat[:3, :3].T
    out[:, 6] = wrap_angle(np.arctan2(direction[:, 1], direction[:, 0]))
    return out


def nearest_same_class(
    boxes: Any, names: Any, gt_boxes: Any, gt_names: Any, max_dist: float
) -> np.ndarray:
    """(K,) int64: for each of boxes (K, >= 2) with names (K,), the row of the gt_boxes
    (G, >= 2) of the same name (gt_names (G,)) whose BEV centre is nearest, or -1 where none is
    within max_dist metres (not one-to-one: a matching of predictions to the objects they
    describe, not an association)."""
    out = np.full(len(names), -1, dtype=np.int64)
    if len(names) == 0 or len(gt_names) == 0:
        return out
    boxes = box_rows(boxes, len(names))
    gt_boxes = box_rows(gt_boxes, len(gt_names))
    dist = np.linalg.norm(boxes[:, None, 0:2] - gt_boxes[None, :, 0:2], axis=-1)
    dist[np.asarray(names)[:, None] != np.asarray(gt_names)[None, :]] = np.inf
    j = np.argmin(dist, axis=1)
    near = dist[np.arange(len(boxes)), j] <= max_dist
    out[near] = j[near]
    return out


def _max_distance_per_box(names: np.ndarray, max_distance: MaxDistance) -> np.ndarray:
    if isinstance(max_distance, Mapping):
        default = max_distance.get("default")
        out = np.empty(len(names), dtype=np.float64)
        for i, name in enumerate(names):
            value = max_distance.get(str(name), default)
            if value is None:
                known = sorted(str(k) for k in max_distance)
                raise ValueError(
                    f"max_distance: no entry for class '{name}' and no 'default' (has: {known})"
                )
            out[i] = float(value)
        return out
    return np.full(len(names), float(max_distance), dtype=np.float64)


def associate_boxes(
    boxes_a: Any,
    names_a: Any,
    boxes_b: Any,
    names_b: Any,
    max_distance: MaxDistance,
) -> Tuple[np.ndarray, np.ndarray]:
    """One-to-one association of boxes_a (Na, >=2) with boxes_b (Nb, >=2) in the same frame.

    names_a (Na,), names_b (Nb,): class names; only equal names associate. max_distance: metres
    in BEV, one value or a mapping class name -> metres (key "default" for other classes).
    Returns (idx_a (M,), idx_b (M,)) int64, sorted by idx_a.
    """
    a = as_numpy(boxes_a, "boxes_a", dtype=np.float64)
    b = as_numpy(boxes_b, "boxes_b", dtype=np.float64)
    na = np.asarray(names_a).reshape(-1).astype(str)
    nb = np.asarray(names_b).reshape(-1).astype(str)
    for arr, names, label in ((a, na, "a"), (b, nb, "b")):
        if arr.ndim != 2 or (arr.shape[0] > 0 and arr.shape[1] < 2):
            raise ValueError(f"boxes_{label}: expected shape (N, >=2), got {arr.shape}")
        if len(names) != arr.shape[0]:
            raise ValueError(
                f"names_{label}: expected {arr.shape[0]} names (one per box), got {len(names)}"
            )
    empty = np.zeros(0, dtype=np.int64)
    if len(a) == 0 or len(b) == 0:
        return empty, empty
    limits = _max_distance_per_box(na, max_distance)
    pairs_a, pairs_b = [], []
    # Class gating makes the cost matrix block-diagonal: solving per class is equivalent and
    # keeps each Hungarian problem small.
    for cls in np.unique(na):
        ia = np.flatnonzero(na == cls)
        ib = np.flatnonzero(nb == cls)
        if len(ib) == 0:
            continue
        diff = a[ia, None, 0:2] - b[None, ib, 0:2]
        dist = np.sqrt(np.sum(diff * diff, axis=-1))
        feasible = dist <= limits[ia, None]
        if not feasible.any():
            continue
        # An infeasible pair costs more than any set of feasible pairs together, so the solver
        # first maximises the number of feasible pairs, then minimises their distance.
        big = (min(len(ia), len(ib)) + 1) * (float(dist[feasible].max()) + 1.0)
        cost = np.where(feasible, dist, big)
        rows, cols = linear_sum_assignment(cost)
        keep = feasible[rows, cols]
        pairs_a.append(ia[rows[keep]])
        pairs_b.append(ib[cols[keep]])
    if not pairs_a:
        return empty, empty
    idx_a = np.concatenate(pairs_a).astype(np.int64)
    idx_b = np.concatenate(pairs_b).astype(np.int64)
    order = np.argsort(idx_a, kind="stable")
    return idx_a[order], idx_b[order]


def scaled_limits(max_distance: MaxDistance, gap: int) -> MaxDistance:
    """max_distance (metres per period) scaled to a gap of `gap` periods."""
    if isinstance(max_distance, Mapping):
        return {k: float(v) * gap for k, v in max_distance.items()}
    return float(max_distance) * gap
