"""Blind-time baselines computed from active-time detections alone (no events, no model).

Each baseline turns the detections of the active frames into predictions for every (frame, t)
in the prediction format of ``blind_time`` (a list of dicts with frame_id, time_index, t, name,
score, boxes_lidar (K, 7)), so it is scored exactly like Ev-3DOD:

- ``online_hold``: the t = 0 boxes kept for every t (the paper's online rows).
- ``online_const_velocity``: the previous and the current active frame's detections associated
  (Hungarian on BEV centre distance, class-gated), then each associated box extrapolated with a
  constant turn rate and velocity model (CTRV); unassociated boxes are held. Online: it uses the
  past only. The paper does not report it.
- ``offline_box_interp``: the current and the next active frame's detections associated, centre
  and size interpolated linearly, heading by SLERP (shortest arc); unassociated boxes are held.
  It uses the future, so it is an oracle.
- ``oracle_sensor(detect_fn, infos)``: a detector run on the true sensor data at t (synthetic
  data only, where that data exists).

``detections`` maps frame_id (``blind_time.frame_id_of``) to {name (K,), score (K,), boxes_lidar
(K, 7 + C)} in that frame's LiDAR frame. Neighbouring frames are found by sequence_name and
sample_idx and moved into the current frame with the two poses (LiDAR-to-global, (4, 4)); a
frame missing from ``detections`` has no detections. Heading changes between frames are taken
modulo pi (a detector's heading flip is not read as a half turn). Times t are fractions of the
active period; frames ``g`` samples apart are ``g`` periods apart.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .association import (
    MaxDistance,
    associate_boxes,
    check_pose,
    relative_transform,
    transform_boxes,
    wrap_angle,
    wrap_half_turn,
)
from .blind_time import (
    BLIND_TIMES,
    check_detections,
    frame_id_of,
    index_to_time,
    time_to_index,
)

# BEV centre distance (metres per active period, after ego-motion compensation) beyond which two
# detections are not the same object: about 30 m/s for vehicles, 15 m/s for pedestrians (generous
# for detection noise), 25 m/s for cyclists.
DEFAULT_MAX_DISTANCE: Dict[str, float] = {
    "Vehicle": 3.0,
    "Pedestrian": 1.5,
    "Cyclist": 2.5,
    "default": 2.5,
}

Detections = Mapping[str, Mapping[str, Any]]
DetectFn = Callable[[Mapping[str, Any], float], Mapping[str, Any]]


def extrapolate_ctrv(prev_boxes: Any, cur_boxes: Any, gap: float, times: Any) -> np.ndarray:
    """Boxes (T, M, 7) at times (T,) after the current frame, from associated pairs.

    prev_boxes (M, 7), cur_boxes (M, 7) float: the same objects `gap` periods apart, both in the
    current frame. The centre moves on a circular arc at constant speed and turn rate: the
    velocity direction now is the chord direction plus half the turn over the gap (exact for
    CTRV motion, whatever the offset between heading and velocity). z moves linearly, sizes are
    the current ones, the heading turns at the same rate.
    """
    prev = np.asarray(prev_boxes, dtype=np.float64).reshape(-1, 7)
    cur = np.asarray(cur_boxes, dtype=np.float64).reshape(-1, 7)
    ts = np.asarray(times, dtype=np.float64).reshape(-1, 1)
    gap = float(gap)
    omega = wrap_half_turn(cur[:, 6] - prev[:, 6]) / gap
    chord = cur[:, 0:2] - prev[:, 0:2]
    length = np.hypot(chord[:, 0], chord[:, 1])
    half = 0.5 * omega * gap
    small = np.abs(half) < 1e-9
    arc_factor = np.where(small, 1.0, half / np.where(small, 1.0, np.sin(half)))
    speed = length / gap * arc_factor
    phi = np.arctan2(chord[:, 1], chord[:, 0]) + half
    out = np.broadcast_to(cur, (len(ts),) + cur.shape).copy()
    turning = np.abs(omega) >= 1e-9
    safe_omega = np.where(turning, omega, 1.0)
    angle = phi + omega * ts
    dx_turn = speed / safe_omega * (np.sin(angle) - np.sin(phi))
    dy_turn = speed / safe_omega * (np.cos(phi) - np.cos(angle))
    dx_line = speed * ts * np.cos(phi)
    dy_line = speed * ts * np.sin(phi)
    out[:, :, 0] += np.where(turning, dx_turn, dx_line)
    out[:, :, 1] += np.where(turning, dy_turn, dy_line)
    out[:, :, 2] += (cur[:, 2] - prev[:, 2]) / gap * ts
    out[:, :, 6] = wrap_angle(cur[:, 6] + omega * ts)
    return out


def interpolate_boxes(boxes0: Any, boxes1: Any, fractions: Any) -> np.ndarray:
    """Boxes (T, M, 7) between associated boxes0 (M, 7) and boxes1 (M, 7) at fractions (T,).

    Centre and size linear, heading by SLERP on the unit circle (the shorter arc, with a change
    taken modulo pi, so a heading flip between the two frames is not a half turn).
    """
    b0 = np.asarray(boxes0, dtype=np.float64).reshape(-1, 7)
    b1 = np.asarray(boxes1, dtype=np.float64).reshape(-1, 7)
    s = np.asarray(fractions, dtype=np.float64).reshape(-1, 1, 1)
    out = b0[None] + s * (b1 - b0)[None]
    turn = wrap_half_turn(b1[:, 6] - b0[:, 6])
    out[:, :, 6] = wrap_angle(b0[None, :, 6] + s[:, :, 0] * turn[None])
    return out


def _sample_index(info: Mapping[str, Any]) -> int:
    try:
        return int(info["sample_idx"])
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"info of frame '{frame_id_of(info)}': field 'sample_idx' must be an integer frame "
            f"number to find neighbouring frames, got {info['sample_idx']!r}"
        ) from err


class _FrameTable:
    """Infos indexed by frame id and by (sequence_name, sample_idx) for neighbour lookups."""

    def __init__(self, infos: Sequence[Mapping[str, Any]], context: Sequence[Mapping[str, Any]]):
        self.frame_ids: List[str] = []
        self.by_seq: Dict[Tuple[str, int], Mapping[str, Any]] = {}
        seen = set()
        for label, group in (("infos", infos), ("context_infos", context)):
            if not isinstance(group, (list, tuple)):
                raise ValueError(f"{label}: expected a list of info dicts")
            for i, info in enumerate(group):
                if not isinstance(info, Mapping):
                    raise ValueError(f"{label}[{i}]: expected an info dict")
                frame_id = frame_id_of(info)
                if frame_id in seen:
                    if label == "context_infos":
                        continue  # context may repeat frames that are predicted
                    raise ValueError(f"{label}[{i}]: frame '{frame_id}' appears twice")
                seen.add(frame_id)
                if label == "infos":
                    self.frame_ids.append(frame_id)
                if "sequence_name" in info and "sample_idx" in info:
                    try:
                        key = (str(info["sequence_name"]), _sample_index(info))
                    except ValueError:
                        continue  # neighbour() reports it if a baseline needs it
                    self.by_seq[key] = info

    def neighbour(
        self, info: Mapping[str, Any], step: int, max_gap: int
    ) -> Tuple[Optional[Mapping[str, Any]], int]:
        """The nearest info `step` (+1 next, -1 previous) direction within max_gap samples."""
        if "sequence_name" not in info or "sample_idx" not in info:
            raise ValueError(
                f"info of frame '{frame_id_of(info)}': needs 'sequence_name' and 'sample_idx' "
                "to find its neighbouring frames"
            )
        seq, idx = str(info["sequence_name"]), _sample_index(info)
        for gap in range(1, max_gap + 1):
            other = self.by_seq.get((seq, idx + step * gap))
            if other is not None:
                return other, gap
        return None, 0


def _frame_detections(
    detections: Detections, frame_id: str, missing: Dict[str, None]
) -> Dict[str, np.ndarray]:
    if frame_id not in detections:
        missing[frame_id] = None
        return check_detections({"name": [], "score": [], "boxes_lidar": []}, "empty")
    return check_detections(detections[frame_id], f"detections['{frame_id}']")


def _warn_missing(missing: Dict[str, None], where: str) -> None:
    if missing:
        warnings.warn(
            f"{where}: {len(missing)} frames have no entry in detections and count as no "
            f"detections (first: '{next(iter(missing))}')",
            stacklevel=3,
        )


def _time_indices(times: Sequence[float], num_steps: int) -> List[int]:
    indices = [time_to_index(t, num_steps) for t in times]
    if len(set(indices)) != len(indices):
        raise ValueError(f"times: repeated label times in {list(times)}")
    return indices


def _entry(
    frame_id: str, index: int, num_steps: int, det: Mapping[str, np.ndarray], boxes: np.ndarray
) -> Dict[str, Any]:
    return {
        "frame_id": frame_id,
        "time_index": index,
        "t": index_to_time(index, num_steps),
        "name": det["name"].copy(),
        "score": det["score"].copy(),
        "boxes_lidar": np.ascontiguousarray(boxes, dtype=np.float64),
    }


def online_hold(
    infos: Sequence[Mapping[str, Any]],
    detections: Detections,
    times: Sequence[float] = BLIND_TIMES,
    *,
    num_steps: int = 10,
) -> List[Dict[str, Any]]:
    """Predictions for every (info, t): the active frame's detections kept unchanged."""
    table = _FrameTable(infos, [])
    indices = _time_indices(times, num_steps)
    missing: Dict[str, None] = {}
    out = []
    for frame_id in table.frame_ids:
        det = _frame_detections(detections, frame_id, missing)
        out.extend(_entry(frame_id, k, num_steps, det, det["boxes_lidar"]) for k in indices)
    _warn_missing(missing, "online_hold")
    return out


def _moved_predictions(
    infos: Sequence[Mapping[str, Any]],
    detections: Detections,
    times: Sequence[float],
    num_steps: int,
    max_distance: MaxDistance,
    max_frame_gap: int,
    context_infos: Sequence[Mapping[str, Any]],
    step: int,
    name: str,
) -> List[Dict[str, Any]]:
    if int(max_frame_gap) < 1:
        raise ValueError(f"max_frame_gap: expected an int >= 1, got {max_frame_gap}")
    table = _FrameTable(infos, context_infos)
    indices = _time_indices(times, num_steps)
    ts = np.array([index_to_time(k, num_steps) for k in indices], dtype=np.float64)
    missing: Dict[str, None] = {}
    out = []
    for info in infos:
        frame_id = frame_id_of(info)
        det = _frame_detections(detections, frame_id, missing)
        boxes = np.broadcast_to(det["boxes_lidar"], (len(ts),) + det["boxes_lidar"].shape).copy()
        other, gap = table.neighbour(info, step, int(max_frame_gap))
        if other is not None and len(det["name"]):
            other_id = frame_id_of(other)
            other_det = _frame_detections(detections, other_id, missing)
            pose = check_pose(info.get("pose"), f"info of frame '{frame_id}': field 'pose'")
            other_pose = check_pose(other.get("pose"), f"info of frame '{other_id}': field 'pose'")
            moved = transform_boxes(other_det["boxes_lidar"], relative_transform(other_pose, pose))
            limits = _scaled_limits(max_distance, gap)
            ia, ib = associate_boxes(
                det["boxes_lidar"], det["name"], moved, other_det["name"], limits
            )
            if len(ia):
                if step < 0:
                    boxes[:, ia] = extrapolate_ctrv(moved[ib], det["boxes_lidar"][ia], gap, ts)
                else:
                    boxes[:, ia] = interpolate_boxes(det["boxes_lidar"][ia], moved[ib], ts / gap)
        out.extend(_entry(frame_id, k, num_steps, det, boxes[j]) for j, k in enumerate(indices))
    _warn_missing(missing, name)
    return out


def _scaled_limits(max_distance: MaxDistance, gap: int) -> MaxDistance:
    if isinstance(max_distance, Mapping):
        return {k: float(v) * gap for k, v in max_distance.items()}
    return float(max_distance) * gap


def online_const_velocity(
    infos: Sequence[Mapping[str, Any]],
    detections: Detections,
    times: Sequence[float] = BLIND_TIMES,
    *,
    num_steps: int = 10,
    max_distance: MaxDistance = DEFAULT_MAX_DISTANCE,
    max_frame_gap: int = 1,
    context_infos: Sequence[Mapping[str, Any]] = (),
) -> List[Dict[str, Any]]:
    """Predictions for every (info, t): CTRV extrapolation from the previous active frame.

    max_distance: association gate in metres per period (one value or per class, key
    "default" for others), scaled by the frame gap; max_frame_gap: how many samples back the
    previous frame may be. context_infos: extra infos used only as neighbours.
    """
    return _moved_predictions(
        infos,
        detections,
        times,
        num_steps,
        max_distance,
        max_frame_gap,
        context_infos,
        -1,
        "online_const_velocity",
    )


def offline_box_interp(
    infos: Sequence[Mapping[str, Any]],
    detections: Detections,
    times: Sequence[float] = BLIND_TIMES,
    *,
    num_steps: int = 10,
    max_distance: MaxDistance = DEFAULT_MAX_DISTANCE,
    max_frame_gap: int = 1,
    context_infos: Sequence[Mapping[str, Any]] = (),
) -> List[Dict[str, Any]]:
    """Predictions for every (info, t): interpolation towards the next active frame's boxes.

    Arguments as ``online_const_velocity``; the next frame (t = 1) is looked up forwards.
    """
    return _moved_predictions(
        infos,
        detections,
        times,
        num_steps,
        max_distance,
        max_frame_gap,
        context_infos,
        +1,
        "offline_box_interp",
    )


def oracle_sensor(
    detect_fn: DetectFn,
    infos: Sequence[Mapping[str, Any]],
    times: Sequence[float] = BLIND_TIMES,
    *,
    num_steps: int = 10,
) -> List[Dict[str, Any]]:
    """Predictions for every (info, t) from detect_fn(info, t) -> {name, score, boxes_lidar}.

    The hook for running the active-time detector on the true sensor data at t (which only the
    synthetic dataset has); detect_fn's boxes must be in the active frame's LiDAR frame.
    """
    if not callable(detect_fn):
        raise ValueError(f"detect_fn: expected a callable (info, t) -> detections, got {detect_fn}")
    table = _FrameTable(infos, [])
    indices = _time_indices(times, num_steps)
    out = []
    for info, frame_id in zip(infos, table.frame_ids):
        for k in indices:
            t = index_to_time(k, num_steps)
            det = check_detections(
                detect_fn(info, t), f"detect_fn(frame '{frame_id}', t = {t}) result"
            )
            out.append(_entry(frame_id, k, num_steps, det, det["boxes_lidar"]))
    return out


def gt_detections(
    infos: Sequence[Mapping[str, Any]],
    time_index: int = 0,
    *,
    class_names: Optional[Sequence[str]] = None,
    min_points: int = 1,
    score: float = 1.0,
) -> Dict[str, Dict[str, np.ndarray]]:
    """Perfect detections: the GT boxes at label `time_index` of every 100 FPS info.

    Keeps boxes of class_names (all if None) with at least min_points LiDAR points; every score is
    `score`. Returns {frame_id: {name, score, boxes_lidar (K, 7)}}.
    """
    out = {}
    for i, info in enumerate(infos):
        frame_id = frame_id_of(info)
        annos = info.get("annos")
        if not isinstance(annos, (list, tuple)) or time_index >= len(annos):
            raise ValueError(
                f"infos[{i}] (frame '{frame_id}'): expected a list 'annos' with an entry for "
                f"time_index {time_index}"
            )
        anno = annos[time_index]
        names = np.asarray(anno["name"]).astype(str)
        keep = np.asarray(anno["num_points_in_gt"]).reshape(-1) >= min_points
        if class_names is not None:
            keep &= np.isin(names, list(class_names))
        boxes = np.asarray(anno["gt_boxes_lidar"], dtype=np.float64).reshape(len(names), -1)
        out[frame_id] = check_detections(
            {
                "name": names[keep],
                "score": np.full(int(keep.sum()), float(score)),
                "boxes_lidar": boxes[keep, :7],
            },
            f"infos[{i}]",
        )
    return out


def detections_at_time(
    predictions: Sequence[Mapping[str, Any]], time_index: int = 0, num_steps: int = 10
) -> Dict[str, Dict[str, np.ndarray]]:
    """Active-time detections {frame_id: {name, score, boxes_lidar}} from a prediction list:
    its entries at `time_index` (0 = the active frame), to feed the baselines."""
    from .blind_time import validate_predictions

    preds = validate_predictions(predictions, num_steps)
    return {frame_id: det for (frame_id, k), det in preds.items() if k == time_index}


BASELINES: Dict[str, Callable[..., List[Dict[str, Any]]]] = {
    "online_hold": online_hold,
    "online_const_velocity": online_const_velocity,
    "offline_box_interp": offline_box_interp,
}
