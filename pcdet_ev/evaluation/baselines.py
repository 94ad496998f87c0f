"""Blind-time baselines computed from active-time detections alone (no events, no model).

Each baseline turns the detections of the active frames into predictions for every (frame, t)
in the prediction format of ``blind_time`` (a list of dicts with frame_id, time_index, t, name,
score, boxes_lidar (K, 7)), so it is scored exactly like Ev-3DOD:

- ``online_hold``: the t = 0 boxes kept for every t (the paper's online rows).
- ``online_const_velocity``: the previous and the current active frame's detections associated
  (Hungarian on BEV centre distance, class-gated), then each associated box extrapolated with a
  constant turn rate and velocity model (CTRV); unassociated boxes are held. Online: it uses the
  past only. The paper does not report it.
- ``online_kalman``: a Kalman tracker over all past frames of the sequence (AB3DMOT-style:
  predict, associate as above, update, birth, death after ``max_age`` missed periods) in the
  world frame, constant velocity with the heading filter's turn rate; each detection's box at t
  is its track's filtered box propagated by t, or the detection held while the track is new.
  What one would deploy without an event camera; online. The paper does not report it.
- ``online_kalman_motion``: the same tracker, but each detection keeps its own box and is moved
  by its track's velocity and yaw rate (the filtered box lags the detections at t = 0). Online;
  the motion a MOTION_PRIOR head starts from.
- ``offline_box_interp``: the current and the next active frame's detections associated, centre
  and size interpolated linearly, heading by SLERP (shortest arc); unassociated boxes are held.
  It uses the future, so it is an oracle.
- ``oracle_sensor(detect_fn, infos)``: a detector run on the true sensor data at t (synthetic
  data only, where that data exists).
- ``<name>_odometry`` (in ``BASELINES``): each of the above given the ego's odometry. The
  baselines predict in the active LiDAR frame; when an info's labels are in the sensor frame
  at t (``label_frame`` 'sensor_at_t', docs/DATASETS.md), the plain one leaves its boxes
  there (it does not know the ego moved) and the ``_odometry`` one moves them into the frame
  at t with ``pose`` and ``pose_at_t`` (``to_label_frame``). For 'active' labels both agree.

``detections`` maps frame_id (``blind_time.frame_id_of``) to {name (K,), score (K,), boxes_lidar
(K, 7 + C)} in that frame's LiDAR frame. Neighbouring frames are found by sequence_name and
sample_idx and moved into the current frame with the two poses (LiDAR-to-global, (4, 4)); a
frame missing from ``detections`` has no detections. Heading changes between frames are taken
modulo pi (a detector's heading flip is not read as a half turn). Times t are fractions of the
active period; frames ``g`` samples apart are ``g`` periods apart.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np

from ..tracking.association import (
    DEFAULT_MAX_DISTANCE,
    MaxDistance,
    associate_boxes,
    check_pose,
    relative_transform,
    scaled_limits,
    transform_boxes,
    wrap_angle,
    wrap_half_turn,
)
from ..tracking.detections import Detections, check_detections, frame_detections, warn_missing
from ..tracking.kalman import (
    DEFAULT_MEASUREMENT_NOISE,
    DEFAULT_PROCESS_NOISE,
    kalman_walk,
    track_motion_rows,
)
from ..tracking.motion import extrapolate_ctrv, interpolate_boxes
from ..tracking.sequences import FrameTable
from ..utils.array_utils import box_rows
from .blind_time import BLIND_TIMES, frame_id_of, index_to_time, time_to_index

DetectFn = Callable[[Mapping[str, Any], float], Mapping[str, Any]]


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
    table = FrameTable(infos, [])
    indices = _time_indices(times, num_steps)
    missing: Dict[str, None] = {}
    out = []
    for frame_id in table.frame_ids:
        det = frame_detections(detections, frame_id, missing)
        out.extend(_entry(frame_id, k, num_steps, det, det["boxes_lidar"]) for k in indices)
    warn_missing(missing, "online_hold")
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
    table = FrameTable(infos, context_infos)
    indices = _time_indices(times, num_steps)
    ts = np.array([index_to_time(k, num_steps) for k in indices], dtype=np.float64)
    missing: Dict[str, None] = {}
    out = []
    for info in infos:
        frame_id = frame_id_of(info)
        det = frame_detections(detections, frame_id, missing)
        boxes = np.broadcast_to(det["boxes_lidar"], (len(ts),) + det["boxes_lidar"].shape).copy()
        other, gap = table.neighbour(info, step, int(max_frame_gap))
        if other is not None and len(det["name"]):
            other_id = frame_id_of(other)
            other_det = frame_detections(detections, other_id, missing)
            pose = check_pose(info.get("pose"), f"info of frame '{frame_id}': field 'pose'")
            other_pose = check_pose(other.get("pose"), f"info of frame '{other_id}': field 'pose'")
            moved = transform_boxes(other_det["boxes_lidar"], relative_transform(other_pose, pose))
            limits = scaled_limits(max_distance, gap)
            ia, ib = associate_boxes(
                det["boxes_lidar"], det["name"], moved, other_det["name"], limits
            )
            if len(ia):
                if step < 0:
                    boxes[:, ia] = extrapolate_ctrv(moved[ib], det["boxes_lidar"][ia], gap, ts)
                else:
                    boxes[:, ia] = interpolate_boxes(det["boxes_lidar"][ia], moved[ib], ts / gap)
        out.extend(_entry(frame_id, k, num_steps, det, boxes[j]) for j, k in enumerate(indices))
    warn_missing(missing, name)
    return out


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


def online_kalman(
    infos: Sequence[Mapping[str, Any]],
    detections: Detections,
    times: Sequence[float] = BLIND_TIMES,
    *,
    num_steps: int = 10,
    max_distance: MaxDistance = DEFAULT_MAX_DISTANCE,
    max_frame_gap: int = 1,
    context_infos: Sequence[Mapping[str, Any]] = (),
    process_noise: Mapping[str, float] = DEFAULT_PROCESS_NOISE,
    measurement_noise: Mapping[str, float] = DEFAULT_MEASUREMENT_NOISE,
    max_age: int = 2,
    min_hits: int = 2,
) -> List[Dict[str, Any]]:
    """Predictions for every (info, t): a Kalman tracker over the detections up to the frame.

    Each sequence is walked in sample_idx order (infos and context_infos); tracks live in the
    world frame, are predicted to each frame, associated with its detections (Hungarian on BEV
    centre distance, class-gated, max_distance per period scaled by the gap) and updated;
    unmatched detections start tracks, tracks missed more than max_age periods end, and a gap
    over max_frame_gap samples ends them all. Each detection's box at t is its track's filtered
    box propagated t periods (in the detection's heading branch), or the detection held while its
    track has fewer than min_hits updates. process_noise / measurement_noise override keys of
    DEFAULT_PROCESS_NOISE / DEFAULT_MEASUREMENT_NOISE.
    """
    indices = _time_indices(times, num_steps)
    ts = np.array([index_to_time(k, num_steps) for k in indices], dtype=np.float64)
    entries: Dict[str, List[Dict[str, Any]]] = {}
    options = dict(max_distance=max_distance, max_frame_gap=max_frame_gap,
                   process_noise=process_noise, measurement_noise=measurement_noise,
                   max_age=max_age, min_hits=min_hits)  # fmt: skip
    walk = kalman_walk(infos, detections, context_infos, options, "online_kalman")
    for frame_id, det, pose, of_det in walk:
        boxes = np.broadcast_to(det["boxes_lidar"], (len(ts),) + det["boxes_lidar"].shape)
        boxes = boxes.copy()
        to_lidar = relative_transform(np.eye(4), pose)
        world = transform_boxes(det["boxes_lidar"], pose)
        for i, track in enumerate(of_det):
            if track is None:
                continue  # tentative: held
            heading = world[i, 6] + float(wrap_half_turn(track.h[0] - world[i, 6]))
            boxes[:, i] = transform_boxes(track.propagate(ts, heading), to_lidar)
        entries[frame_id] = [
            _entry(frame_id, k, num_steps, det, boxes[j]) for j, k in enumerate(indices)
        ]
    return [entry for info in infos for entry in entries[frame_id_of(info)]]


def online_kalman_motion(
    infos: Sequence[Mapping[str, Any]],
    detections: Detections,
    times: Sequence[float] = BLIND_TIMES,
    *,
    num_steps: int = 10,
    context_infos: Sequence[Mapping[str, Any]] = (),
    **tracker_options: Any,
) -> List[Dict[str, Any]]:
    """Predictions for every (info, t): each detection's own box moved t periods by its
    ``online_kalman`` track's velocity and yaw rate (kalman_motion_prior; linear, in the frame's
    LiDAR frame), held while its track is tentative. online_kalman propagates the track's
    filtered box instead, which lags the detections (it loses 3.6 mAPH L2 at t = 0 on the
    synthetic val split); this keeps the detection and takes only the tracker's motion.
    Online. tracker_options: KalmanTracker's."""
    indices = _time_indices(times, num_steps)
    ts = np.array([index_to_time(k, num_steps) for k in indices], dtype=np.float64)
    entries: Dict[str, List[Dict[str, Any]]] = {}
    walk = kalman_walk(infos, detections, context_infos, tracker_options, "online_kalman_motion")
    for frame_id, det, pose, of_det in walk:
        motion = track_motion_rows(of_det, pose).astype(np.float64)
        start = det["boxes_lidar"][:, :7].astype(np.float64)
        rows = []
        for j, k in enumerate(indices):
            boxes = start.copy()
            boxes[:, 0:3] += motion[:, 0:3] * ts[j]
            boxes[:, 6] = wrap_angle(boxes[:, 6] + motion[:, 3] * ts[j])
            rows.append(_entry(frame_id, k, num_steps, det, boxes))
        entries[frame_id] = rows
    return [entry for info in infos for entry in entries[frame_id_of(info)]]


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
    table = FrameTable(infos, [])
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
        boxes = box_rows(anno["gt_boxes_lidar"], len(names))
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


def label_frame_of(info: Mapping[str, Any]) -> str:
    """The frame an info's blind-time labels are in: its ``label_frame`` (stamped by the
    loaders from DATA_CONFIG.LABEL_FRAME; written by the synthetic generator), else 'active'."""
    frame = info.get("label_frame", "active")
    if frame not in ("active", "sensor_at_t"):
        raise ValueError(
            f"info of frame '{frame_id_of(info)}': field 'label_frame': expected 'active' or "
            f"'sensor_at_t', got {frame!r}"
        )
    return str(frame)


def to_label_frame(
    preds: List[Dict[str, Any]], infos: Sequence[Mapping[str, Any]], num_steps: int = 10
) -> List[Dict[str, Any]]:
    """Predictions made in each active LiDAR frame (the baselines') moved, with the ego's
    odometry (``pose``, ``pose_at_t``), into the frame the labels are in: the LiDAR frame at
    t for infos whose labels are 'sensor_at_t', unchanged for 'active' ones."""
    by_id = {frame_id_of(info): info for info in infos}
    out = []
    for pred in preds:
        info = by_id.get(pred["frame_id"])
        if info is None or label_frame_of(info) == "active":
            out.append(pred)
            continue
        poses = info.get("pose_at_t")
        if poses is None:
            raise ValueError(
                f"info of frame '{pred['frame_id']}': labels in 'sensor_at_t' need its "
                "'pose_at_t' (the ego's odometry)"
            )
        j = time_to_index(float(pred["t"]), num_steps)
        where = f"info of frame '{pred['frame_id']}'"
        pose0 = check_pose(info.get("pose"), f"{where}: field 'pose'")
        pose_t = check_pose(np.asarray(poses)[j], f"{where}: field 'pose_at_t'[{j}]")
        moved = dict(pred)
        moved["boxes_lidar"] = transform_boxes(
            pred["boxes_lidar"], relative_transform(pose0, pose_t)
        )
        out.append(moved)
    return out


def _with_odometry(fn: Callable[..., List[Dict[str, Any]]], name: str):
    def baseline(infos, detections, times=BLIND_TIMES, *, num_steps: int = 10, **kwargs):
        preds = fn(infos, detections, times, num_steps=num_steps, **kwargs)
        return to_label_frame(preds, infos, num_steps)

    baseline.__name__ = name
    baseline.__doc__ = (
        f"``{fn.__name__}`` given the ego's odometry: its boxes at t moved into the frame the "
        "labels are in (``to_label_frame``); the same as the plain one for 'active' labels."
    )
    return baseline


_PLAIN = {
    "online_hold": online_hold,
    "online_const_velocity": online_const_velocity,
    "online_kalman": online_kalman,
    "online_kalman_motion": online_kalman_motion,
    "offline_box_interp": offline_box_interp,
}
# A plain baseline knows nothing of the ego's motion after t = 0 (its boxes stay in the active
# frame's coordinates, as the paper's online rows); `<name>_odometry` is given it.
BASELINES: Dict[str, Callable[..., List[Dict[str, Any]]]] = {
    **_PLAIN,
    **{f"{k}_odometry": _with_odometry(fn, f"{k}_odometry") for k, fn in _PLAIN.items()},
}


def default_baselines(infos: Sequence[Mapping[str, Any]]) -> List[str]:
    """The baselines a report scores by default: the plain ones, and their `_odometry` twins
    when some info's labels are in the sensor frame at t (with 'active' labels they agree)."""
    names = list(_PLAIN)
    if any(label_frame_of(info) == "sensor_at_t" for info in infos):
        names += [f"{k}_odometry" for k in _PLAIN]
    return names
