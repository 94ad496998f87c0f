"""The online Kalman tracker (AB3DMOT-style) of the ``online_kalman*`` baselines, the
MOTION_PRIOR / TRACK_FUSION track motion and the live ``StreamingDetector``.

Tracks live in the world frame: predict, associate (``association.associate_boxes``: Hungarian
on BEV centre distance, class-gated), update, birth, death after ``max_age`` missed periods;
constant velocity with the heading filter's turn rate. Times are in active periods.
"""

from __future__ import annotations

import math
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..utils.frames import frame_id_of
from .association import (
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
from .detections import Detections, frame_detections, warn_missing
from .sequences import FrameTable, ordered_sequences

__all__ = [
    "DEFAULT_MEASUREMENT_NOISE",
    "DEFAULT_PROCESS_NOISE",
    "KalmanTracker",
    "Track",
    "kalman_motion_prior",
    "kalman_walk",
    "track_motion_rows",
    "turn_matrices",
]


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


class Track:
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


def _track_step(
    tracks: List[Track],
    det: Mapping[str, np.ndarray],
    pose: np.ndarray,
    limits: MaxDistance,
    q: Mapping[str, float],
    r: Mapping[str, float],
) -> Tuple[List[Track], List[Optional[Track]]]:
    """Associates and updates predicted tracks with one frame; returns (tracks, track per det)."""
    to_lidar = relative_transform(np.eye(4), pose)
    world = transform_boxes(det["boxes_lidar"], pose)
    predicted = np.array([t.box() for t in tracks]).reshape(-1, 7)
    names = np.array([t.name for t in tracks], dtype=str)
    ia, ib = associate_boxes(
        det["boxes_lidar"], det["name"], transform_boxes(predicted, to_lidar), names, limits
    )
    of_det: List[Optional[Track]] = [None] * len(world)
    for i, j in zip(ia, ib):
        tracks[j].update(world[i], r)
        of_det[i] = tracks[j]
    for i in np.setdiff1d(np.arange(len(world)), ia):
        track = Track(str(det["name"][i]), world[i], q, r)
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
        self.tracks: List[Track] = []

    def step(
        self, det: Mapping[str, np.ndarray], pose: np.ndarray, gap: int = 1
    ) -> List[Optional[Track]]:
        """Predicts the tracks `gap` periods on (a gap over max_frame_gap ends them all),
        associates and updates them with one frame's detections det (check_detections' dict,
        LiDAR frame) at pose (4, 4) LiDAR-to-world; returns each detection's track, None while
        it has fewer than min_hits updates (tentative)."""
        if gap > self.max_frame_gap:
            self.tracks = []
        for track in self.tracks:
            track.predict(float(gap), self.q)
        limits = scaled_limits(self.max_distance, gap)
        self.tracks, of_det = _track_step(self.tracks, det, pose, limits, self.q, self.r)
        self.tracks = [t for t in self.tracks if t.since_update <= self.max_age]
        return [t if t is not None and t.hits >= self.min_hits else None for t in of_det]


def track_motion_rows(of_det: Sequence[Optional[Track]], pose: np.ndarray) -> np.ndarray:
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


def kalman_walk(
    infos: Sequence[Mapping[str, Any]],
    detections: Detections,
    context_infos: Sequence[Mapping[str, Any]],
    tracker_options: Mapping[str, Any],
    where: str,
) -> Iterator[Tuple[str, Mapping[str, np.ndarray], np.ndarray, List[Optional[Track]]]]:
    """A KalmanTracker(**tracker_options) walked over every sequence in sample_idx order:
    yields (frame_id, det, pose, KalmanTracker.step's tracks) for each frame of `infos`
    (context frames only feed the tracks)."""
    KalmanTracker(**tracker_options)  # bad options fail before any frame is read
    table = FrameTable(infos, context_infos)
    wanted = set(table.frame_ids)
    missing: Dict[str, None] = {}
    for frames in ordered_sequences(infos, table).values():
        tracker = KalmanTracker(**tracker_options)
        last = None
        for idx, info in frames:
            frame_id = frame_id_of(info)
            det = frame_detections(detections, frame_id, missing)
            pose = check_pose(info.get("pose"), f"info of frame '{frame_id}': field 'pose'")
            of_det = tracker.step(det, pose, 1 if last is None else idx - last)
            last = idx
            if frame_id in wanted:
                yield frame_id, det, pose, of_det
    warn_missing(missing, where)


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
    walk = kalman_walk(infos, detections, context_infos, tracker_options, "kalman_motion_prior")
    return {frame_id: track_motion_rows(of_det, pose) for frame_id, _, pose, of_det in walk}
