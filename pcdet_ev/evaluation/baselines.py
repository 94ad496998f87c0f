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

``detections`` maps frame_id (``blind_time.frame_id_of``) to {name (K,), score (K,), boxes_lidar
(K, 7 + C)} in that frame's LiDAR frame. Neighbouring frames are found by sequence_name and
sample_idx and moved into the current frame with the two poses (LiDAR-to-global, (4, 4)); a
frame missing from ``detections`` has no detections. Heading changes between frames are taken
modulo pi (a detector's heading flip is not read as a half turn). Times t are fractions of the
active period; frames ``g`` samples apart are ``g`` periods apart.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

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


# ---------------------------------------------------------------- online Kalman tracker

# Motion uncertainty of the tracker, per active period (0.1 s). acceleration: sigma of the white
# acceleration noise (m/period^2; 0.03 is 3 m/s^2, a firm brake); yaw_acceleration: the same for
# the turn rate (rad/period^2); size: random walk of the box sizes (m/period); initial_velocity /
# initial_yaw_rate: sigma of a new track's (zero) velocity and turn rate.
DEFAULT_PROCESS_NOISE: Dict[str, float] = {
    "acceleration": 0.03,
    "yaw_acceleration": 0.01,
    "size": 0.01,
    "initial_velocity": 1.0,
    "initial_vertical_velocity": 0.1,
    "initial_yaw_rate": 0.05,
}
# Detector noise the tracker assumes: sigma of the centre (m, each axis), heading (rad) and size
# (m) of a detection.
DEFAULT_MEASUREMENT_NOISE: Dict[str, float] = {"position": 0.1, "heading": 0.05, "size": 0.1}


def _noise_params(
    given: Mapping[str, float], default: Mapping[str, float], label: str
) -> Dict[str, float]:
    """The defaults updated by `given`, or ValueError naming an unknown key or a bad value."""
    if not isinstance(given, Mapping):
        raise ValueError(f"{label}: expected a dict with keys from {sorted(default)}, got {given}")
    out = dict(default)
    for key, value in given.items():
        if key not in default:
            raise ValueError(f"{label}: unknown key '{key}' (known: {sorted(default)})")
        try:
            number = float(value)
        except (TypeError, ValueError):
            number = math.nan
        if not (math.isfinite(number) and number > 0):
            raise ValueError(f"{label}['{key}']: expected a finite number > 0, got {value!r}")
        out[key] = number
    return out


def turn_matrices(omega: float, dt: float) -> Tuple[np.ndarray, np.ndarray]:
    """(A (2, 2), R (2, 2)) of a BEV velocity v turning at omega for dt: moves A v, ends R v."""
    angle = omega * dt
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    if abs(angle) < 1e-6:
        # The series of sin(a) / omega and (1 - cos(a)) / omega: no 0 / 0 when not turning.
        return dt * np.array([[1.0, -0.5 * angle], [0.5 * angle, 1.0]]), rot
    return np.array([[s, c - 1.0], [1.0 - c, s]]) / omega, rot


class _Track:
    """One object's filtered state in the world frame: three small linear Kalman filters.

    Centre [x, y, z, vx, vy, vz] with the BEV velocity turning at the heading filter's rate
    (constant velocity and turn rate, linear once the rate is given); [heading, yaw rate] with
    constant rate; the sizes as a random walk.
    """

    def __init__(self, name: str, box: np.ndarray, q: Mapping[str, float], r: Mapping[str, float]):
        self.name = name
        self.x = np.concatenate([box[0:3], np.zeros(3)])
        v0 = [q["initial_velocity"] ** 2] * 2 + [q["initial_vertical_velocity"] ** 2]
        self.p = np.diag([r["position"] ** 2] * 3 + v0)
        self.h = np.array([box[6], 0.0])
        self.ph = np.diag([r["heading"] ** 2, q["initial_yaw_rate"] ** 2])
        self.size = box[3:6].copy()
        self.size_var = np.full(3, r["size"] ** 2)
        self.hits = 1
        self.since_update = 0

    def predict(self, dt: float, q: Mapping[str, float]) -> None:
        """Moves the state dt periods on, adding the process noise."""
        a, rot = turn_matrices(float(self.h[1]), dt)
        f = np.eye(6)
        f[0:2, 3:5] = a
        f[3:5, 3:5] = rot
        f[2, 5] = dt
        g = np.array([0.5 * dt * dt, dt])
        gg = np.outer(g, g)
        qa = np.zeros((6, 6))
        for i in range(3):  # white acceleration noise per axis
            qa[np.ix_([i, i + 3], [i, i + 3])] = q["acceleration"] ** 2 * gg
        self.x = f @ self.x
        self.p = f @ self.p @ f.T + qa
        fh = np.array([[1.0, dt], [0.0, 1.0]])
        self.h = fh @ self.h
        self.ph = fh @ self.ph @ fh.T + q["yaw_acceleration"] ** 2 * gg
        self.size_var = self.size_var + q["size"] ** 2 * dt
        self.since_update += int(dt)

    def update(self, box: np.ndarray, r: Mapping[str, float]) -> None:
        """Folds in one detection box (7,) in the world frame."""
        s = self.p[0:3, 0:3] + r["position"] ** 2 * np.eye(3)
        gain = np.linalg.solve(s, self.p[0:3]).T  # P H^T S^-1, S symmetric
        self.x = self.x + gain @ (box[0:3] - self.x[0:3])
        self.p = self.p - gain @ self.p[0:3]
        self.p = 0.5 * (self.p + self.p.T)
        # The heading residual modulo pi: a detector's heading flip is not a half turn.
        gain_h = self.ph[:, 0] / (self.ph[0, 0] + r["heading"] ** 2)
        self.h = self.h + gain_h * float(wrap_half_turn(box[6] - self.h[0]))
        self.h[0] = float(wrap_angle(self.h[0]))
        self.ph = self.ph - np.outer(gain_h, self.ph[0])
        gain_s = self.size_var / (self.size_var + r["size"] ** 2)
        self.size = self.size + gain_s * (box[3:6] - self.size)
        self.size_var = (1.0 - gain_s) * self.size_var
        self.hits += 1
        self.since_update = 0

    def box(self) -> np.ndarray:
        """The filtered box (7,) in the world frame."""
        return np.concatenate([self.x[0:3], self.size, self.h[0:1]])

    def propagate(self, ts: np.ndarray, heading: float) -> np.ndarray:
        """World boxes (T, 7) ts (T,) periods on; the heading starts at `heading` (its branch)."""
        out = np.empty((len(ts), 7))
        for j, t in enumerate(ts):
            a, _ = turn_matrices(float(self.h[1]), float(t))
            out[j, 0:2] = self.x[0:2] + a @ self.x[3:5]
            out[j, 2] = self.x[2] + self.x[5] * t
        out[:, 3:6] = self.size
        out[:, 6] = wrap_angle(heading + self.h[1] * ts)
        return out


def _sequences(
    infos: Sequence[Mapping[str, Any]], table: _FrameTable
) -> Dict[str, List[Tuple[int, Mapping[str, Any]]]]:
    """{sequence_name: [(sample_idx, info)] sorted} of every predicted and context frame."""
    for info in infos:
        if "sequence_name" not in info or "sample_idx" not in info:
            raise ValueError(
                f"info of frame '{frame_id_of(info)}': needs 'sequence_name' and 'sample_idx' "
                "to order the frames of its sequence"
            )
        _sample_index(info)
    by_seq: Dict[str, List[Tuple[int, Mapping[str, Any]]]] = {}
    for (seq, idx), info in table.by_seq.items():
        by_seq.setdefault(seq, []).append((idx, info))
    return {seq: sorted(frames, key=lambda item: item[0]) for seq, frames in by_seq.items()}


def _track_step(
    tracks: List[_Track],
    det: Mapping[str, np.ndarray],
    pose: np.ndarray,
    limits: MaxDistance,
    q: Mapping[str, float],
    r: Mapping[str, float],
) -> Tuple[List[_Track], List[Optional[_Track]]]:
    """Associates and updates predicted tracks with one frame; returns (tracks, track per det)."""
    to_lidar = relative_transform(np.eye(4), pose)
    world = transform_boxes(det["boxes_lidar"], pose)
    predicted = np.array([t.box() for t in tracks]).reshape(-1, 7)
    names = np.array([t.name for t in tracks], dtype=str)
    ia, ib = associate_boxes(
        det["boxes_lidar"], det["name"], transform_boxes(predicted, to_lidar), names, limits
    )
    of_det: List[Optional[_Track]] = [None] * len(world)
    for i, j in zip(ia, ib):
        tracks[j].update(world[i], r)
        of_det[i] = tracks[j]
    for i in np.setdiff1d(np.arange(len(world)), ia):
        track = _Track(str(det["name"][i]), world[i], q, r)
        tracks.append(track)
        of_det[i] = track
    return tracks, of_det


class KalmanTracker:
    """The ``online_kalman`` tracker of one sequence, fed one active frame at a time (the
    batch baselines walk each sequence with one; ``StreamingDetector`` keeps one live)."""

    def __init__(
        self,
        *,
        max_distance: MaxDistance = DEFAULT_MAX_DISTANCE,
        max_frame_gap: int = 1,
        process_noise: Mapping[str, float] = DEFAULT_PROCESS_NOISE,
        measurement_noise: Mapping[str, float] = DEFAULT_MEASUREMENT_NOISE,
        max_age: int = 2,
        min_hits: int = 2,
    ) -> None:
        if int(max_frame_gap) < 1:
            raise ValueError(f"max_frame_gap: expected an int >= 1, got {max_frame_gap}")
        if int(max_age) < 0 or int(min_hits) < 1:
            raise ValueError(f"max_age >= 0 and min_hits >= 1 expected, got {max_age}, {min_hits}")
        self.q = _noise_params(process_noise, DEFAULT_PROCESS_NOISE, "process_noise")
        self.r = _noise_params(measurement_noise, DEFAULT_MEASUREMENT_NOISE, "measurement_noise")
        self.max_distance = max_distance
        self.max_frame_gap = int(max_frame_gap)
        self.max_age = int(max_age)
        self.min_hits = int(min_hits)
        self.tracks: List[_Track] = []

    def step(
        self, det: Mapping[str, np.ndarray], pose: np.ndarray, gap: int = 1
    ) -> List[Optional[_Track]]:
        """Predicts the tracks `gap` periods on (a gap over max_frame_gap ends them all),
        associates and updates them with one frame's detections det (check_detections' dict,
        LiDAR frame) at pose (4, 4) LiDAR-to-world; returns each detection's track, None while
        it has fewer than min_hits updates (tentative)."""
        if gap > self.max_frame_gap:
            self.tracks = []
        for track in self.tracks:
            track.predict(float(gap), self.q)
        limits = _scaled_limits(self.max_distance, gap)
        self.tracks, of_det = _track_step(self.tracks, det, pose, limits, self.q, self.r)
        self.tracks = [t for t in self.tracks if t.since_update <= self.max_age]
        return [t if t is not None and t.hits >= self.min_hits else None for t in of_det]


def track_motion_rows(of_det: Sequence[Optional[_Track]], pose: np.ndarray) -> np.ndarray:
    """(K, 6) float32 [vx, vy, vz, yaw_rate, confirmed, hits] of KalmanTracker.step's tracks in
    the LiDAR frame at pose (4, 4): metres and radians per period, and the track's number of
    updates (its age in detections); all zero for a None track."""
    rot = relative_transform(np.eye(4), pose)[:3, :3]
    rows = np.zeros((len(of_det), 6), dtype=np.float32)
    for i, track in enumerate(of_det):
        if track is not None:
            rows[i, 0:3] = rot @ track.x[3:6]
            rows[i, 3] = track.h[1]
            rows[i, 4] = 1.0
            rows[i, 5] = track.hits
    return rows


def _kalman_walk(
    infos: Sequence[Mapping[str, Any]],
    detections: Detections,
    context_infos: Sequence[Mapping[str, Any]],
    tracker_options: Mapping[str, Any],
    where: str,
) -> Iterator[Tuple[str, Mapping[str, np.ndarray], np.ndarray, List[Optional[_Track]]]]:
    """A KalmanTracker(**tracker_options) walked over every sequence in sample_idx order:
    yields (frame_id, det, pose, KalmanTracker.step's tracks) for each frame of `infos`
    (context frames only feed the tracks)."""
    KalmanTracker(**tracker_options)  # bad options fail before any frame is read
    table = _FrameTable(infos, context_infos)
    wanted = set(table.frame_ids)
    missing: Dict[str, None] = {}
    for frames in _sequences(infos, table).values():
        tracker = KalmanTracker(**tracker_options)
        last = None
        for idx, info in frames:
            frame_id = frame_id_of(info)
            det = _frame_detections(detections, frame_id, missing)
            pose = check_pose(info.get("pose"), f"info of frame '{frame_id}': field 'pose'")
            of_det = tracker.step(det, pose, 1 if last is None else idx - last)
            last = idx
            if frame_id in wanted:
                yield frame_id, det, pose, of_det
    _warn_missing(missing, where)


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
    walk = _kalman_walk(infos, detections, context_infos, options, "online_kalman")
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
    walk = _kalman_walk(infos, detections, context_infos, tracker_options, "online_kalman_motion")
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


def kalman_motion_prior(
    infos: Sequence[Mapping[str, Any]],
    detections: Detections,
    *,
    context_infos: Sequence[Mapping[str, Any]] = (),
    **tracker_options: Any,
) -> Dict[str, np.ndarray]:
    """{frame_id: (K, 6) float32 [vx, vy, vz, yaw_rate, confirmed, hits]} per detection of each
    frame of `infos`: the velocity (metres per period, in that frame's LiDAR frame) and yaw rate
    (radians per period) of its ``online_kalman`` track after that frame's update; confirmed 1
    for a track with min_hits updates (hits: their number), else the row is all zero
    (track_motion_rows). Online: the past only. tracker_options: KalmanTracker's."""
    walk = _kalman_walk(infos, detections, context_infos, tracker_options, "kalman_motion_prior")
    return {frame_id: track_motion_rows(of_det, pose) for frame_id, _, pose, of_det in walk}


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
    "online_kalman": online_kalman,
    "online_kalman_motion": online_kalman_motion,
    "offline_box_interp": offline_box_interp,
}
