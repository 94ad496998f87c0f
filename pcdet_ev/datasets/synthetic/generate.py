"""One synthetic Ev-Waymo sequence: scene -> per active frame LiDAR, image, events, labels.

Times: active frame n is at ``t_n = n * 0.1`` s (10 Hz); its interval is ``[t_n, t_n+1)``; the
100 FPS labels are at ``t_n + j * 0.01`` s, j = 0..9 (blind time ``j / 10`` of the interval).
Timestamps on disk are integer microseconds from the start of the sequence.

Frames (see docs/DATASETS.md):
- LiDAR frame at t: x forward, y left, z up, ``scene.lidar_height`` above the ground; the
  "vehicle" frame of the Waymo calibration is this LiDAR frame. ``pose`` = world_from_lidar.
- Camera: Waymo axes (x forward, y left, z up) at ``camera_position_m`` in the LiDAR frame,
  pitched down by ``camera_pitch_deg``; ``image_0_extrinsic`` is that camera -> vehicle 4 x 4, so
  ``Calibration.from_waymo(intrinsic, extrinsic)`` gives ``T_cam_lidar`` (OpenCV axes). The
  intrinsic is Waymo's 3 x 4 ``[[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0]]``; the event camera is
  pixel-aligned with image_0.
- Labels of every t of interval n are in the LiDAR frame of t_n (where B0 lives);
  ``pose_at_t[j]`` is world_from_lidar at t, so ``inv(pose_at_t[j]) @ pose`` maps them into
  the LiDAR frame at t. With ``label_frame="sensor_at_t"`` they are written in the LiDAR
  frame at their own t instead (``pcdet_ev.utils.label_frame`` moves them back).

Choices:
- ``lidar_fov``: a sweep over the camera's horizontal FOV plus a margin, then only the points
  that project inside the image (depth > 0) are kept.
- An object is labelled at t when its box centre projects into the image at t and lies within
  ``label_range_m`` of the LiDAR; ``num_points_in_gt`` counts the points of a FOV-cropped sweep
  simulated at t (label boxes in the LiDAR frame at t), so at j = 0 it equals the count on
  ``lidar_fov``. difficulty = 2 (LEVEL_2) if num_points_in_gt <= 5 else 1. Boxes with 0 points
  are kept (the Waymo metric drops them).
- Events: ESIM (``EventSimulator``) over renders at ``S`` equally spaced times per interval,
  ``S = adaptive_substeps(max pixel motion, max_step_px)`` capped at ``max_substeps`` (fast ego
  motion near the bottom of the image then moves more than 1 px per render; the cap keeps the
  generation time bounded). The motion estimate projects actor corners, clutter corners and
  ground points (a 16 px grid of the image) with the camera at both ends of the interval. ESIM
  emits in (t_prev, t]; events are assigned to the interval that holds them ([t_n, t_n+1)), so an
  event at exactly t_n+1 goes to interval n + 1 (and is dropped after the last frame).
- Brightness: day (1.0) or, with probability ``night_probability``, night (0.1-0.3).
- Oracle (optional): the FOV-cropped LiDAR (in the LiDAR frame at t) and the image at the blind
  times t_n + j * 0.01, j = 1..9.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Iterator, List, Tuple

import numpy as np

from ...utils.calibration import Calibration
from .camera import GroundStyle, render_intensity, to_uint8
from .esim import EventSimulator, adaptive_substeps
from .kinematics import Trajectory
from .lidar import count_points_in_boxes, simulate_sweep
from .scene import Scene, make_scene

__all__ = [
    "FrameRecord",
    "SequenceSensors",
    "GeneratorConfig",
    "box_corners",
    "build_sequence",
    "events_array",
    "frame_labels",
    "camera_model",
    "generate_sequence",
    "generator_preset",
    "make_sequence_scene",
]

PERIOD_US = 100_000
LABEL_STEPS = 10


@dataclass(frozen=True)
class GeneratorConfig:
    """Sensor, event and scene settings of the generator (lengths m, angles deg, times us)."""

    frames: int = 20
    image_shape: Tuple[int, int] = (240, 320)
    hfov_deg: float = 70.0
    camera_position_m: Tuple[float, float, float] = (0.5, 0.0, -0.4)
    camera_pitch_deg: float = 2.0
    label_range_m: float = 75.0
    max_step_px: float = 1.0
    max_substeps: int = 8
    contrast: float = 0.2
    contrast_sigma: float = 0.03
    refractory_us: int = 500
    shot_noise_rate_hz: float = 0.001
    leak_rate_hz: float = 0.01
    night_probability: float = 0.2
    oracle: bool = False
    static_ego: bool = False  # ego parked at its start (tests: events of moving actors only)
    scene_kwargs: Dict[str, float] = field(default_factory=dict)
    generator: int = 1  # 1: the straight road (v1); 2: the city (generate_v2)
    label_min_points: int = 0  # labels need this many LiDAR points (v2: 1, as Waymo's)
    label_frame: str = "active"  # blind-time labels in the active LiDAR frame or "sensor_at_t"
    event_camera: Dict[str, float] = field(default_factory=dict)  # v2: EventCameraConfig keys
    labels_only: bool = False  # v2: infos only (no LiDAR, image or event files; statistics)

    def __post_init__(self) -> None:
        h, w = self.image_shape
        checks = (
            ("frames", self.frames >= 1, ">= 1"),
            ("image_shape", min(h, w) >= 8, "(H, W) with H, W >= 8"),
            ("hfov_deg", 10.0 <= self.hfov_deg <= 150.0, "in [10, 150]"),
            ("max_substeps", self.max_substeps >= 1, ">= 1"),
            ("max_step_px", self.max_step_px > 0, "> 0"),
            ("label_range_m", self.label_range_m > 0, "> 0"),
            ("night_probability", 0.0 <= self.night_probability <= 1.0, "in [0, 1]"),
            ("generator", self.generator in (1, 2), "1 or 2"),
            ("label_min_points", self.label_min_points >= 0, ">= 0"),
            (
                "label_frame",
                self.label_frame in ("active", "sensor_at_t"),
                "'active' or 'sensor_at_t'",
            ),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"GeneratorConfig.{name}: expected {expected}, got "
                                 f"{getattr(self, name)}")  # fmt: skip


@dataclass
class FrameRecord:
    """One active frame n and its interval [t_n, t_n+1) (shapes in the module docstring).

    points (N, 4) float32; image (H, W, 3) uint8; events (E, 4) float64 columns (x, y, p, t)
    with p in {0, 1} and t integer us; annos: 10 label dicts; pose_at_t (10, 4, 4) float64;
    oracle_points / oracle_images: 9 entries (j = 1..9) or empty."""

    index: int
    time_stamp_us: int
    pose: np.ndarray
    points: np.ndarray
    image: np.ndarray
    events: np.ndarray
    annos: List[dict]
    pose_at_t: np.ndarray
    substeps: int
    oracle_points: List[np.ndarray] = field(default_factory=list)
    oracle_images: List[np.ndarray] = field(default_factory=list)


def generator_preset(version: int) -> GeneratorConfig:
    """The GeneratorConfig defaults of world `version`: 1 as the class; 2 the city
    (``generate_v2``), labels only with LiDAR points (Waymo's), 640 x 480, blind-time labels
    in the LiDAR frame at their own time (the real Ev-Waymo's likely convention)."""
    if version == 1:
        return GeneratorConfig()
    if version == 2:
        return GeneratorConfig(
            generator=2, label_min_points=1, image_shape=(480, 640), label_frame="sensor_at_t"
        )
    raise ValueError(f"version: expected 1 or 2, got {version!r}")


def camera_model(config: GeneratorConfig) -> Tuple[np.ndarray, np.ndarray, Calibration]:
    """(3, 4) Waymo intrinsic, (4, 4) camera -> vehicle extrinsic and the Calibration."""
    h, w = config.image_shape
    f = 0.5 * w / math.tan(math.radians(0.5 * config.hfov_deg))
    intrinsic = np.array([[f, 0.0, 0.5 * w, 0.0], [0.0, f, 0.5 * h, 0.0], [0.0, 0.0, 1.0, 0.0]])
    pitch = math.radians(config.camera_pitch_deg)
    c, s = math.cos(pitch), math.sin(pitch)
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]  # +pitch looks down
    extrinsic[:3, 3] = config.camera_position_m
    calib = Calibration.from_waymo(intrinsic, extrinsic, (h, w))
    return intrinsic, extrinsic, calib


def make_sequence_scene(seed: int, config: GeneratorConfig) -> Scene:
    """The scene of one sequence over [0, frames * 0.1] s (ego parked if config.static_ego)."""
    scene = make_scene(int(seed), config.frames * PERIOD_US * 1e-6, **config.scene_kwargs)
    if config.static_ego:
        s = scene.ego.state_at(0.0)
        scene.ego = Trajectory.static(
            float(s[0]), float(s[1]), float(s[2]), scene.duration_s + 0.05
        )
    return scene


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(M, 7) boxes -> (M, 8, 3) corners."""
    signs = np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5])).reshape(3, -1).T
    local = signs[None] * boxes[:, None, 3:6]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, :3]


class SequenceSensors:
    """Camera, LiDAR crop, rendering and labels of one scene."""

    def __init__(self, scene: Scene, config: GeneratorConfig, brightness: float) -> None:
        self.scene, self.config, self.brightness = scene, config, brightness
        self.intrinsic, self.extrinsic, self.calib = camera_model(config)
        self.K = self.intrinsic[:, :3]
        self.cam_from_lidar = self.calib.T_cam_lidar
        self.lidar_from_cam = np.linalg.inv(self.cam_from_lidar)
        self.style = GroundStyle(scene.road.lane_width, scene.road.lanes_per_side,
                                 scene.road.sidewalk_inner)  # fmt: skip
        self.sweep_fov = min(360.0, config.hfov_deg + 40.0)
        self.seen_ids: set = set()  # objects the LiDAR has seen (label_min_points)

    def world_from_cam(self, t: float) -> np.ndarray:
        return self.scene.lidar_pose(t) @ self.lidar_from_cam

    def render(self, t: float) -> np.ndarray:
        """(H, W) float32 linear intensity at t."""
        boxes, refl = self.scene.raycast_boxes_world(t)
        return render_intensity(
            self.K, self.world_from_cam(t), boxes, refl, self.config.image_shape,
            self.scene.ground_texture_seed, self.brightness, ground_style=self.style,
        )  # fmt: skip

    def sweep(self, t: float) -> np.ndarray:
        """(N, 4) float32 points at t in the LiDAR frame at t, inside the camera image."""
        pts = simulate_sweep(self.scene, t, fov_deg=self.sweep_fov)
        _, _, inside = self.calib.project(pts[:, :3].astype(np.float64))
        return np.ascontiguousarray(pts[inside])

    def project_world(self, xyz: np.ndarray, t: float) -> Tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixels (N, 2), in-image mask (N,) with the camera at t."""
        lidar = (xyz - self.scene.lidar_pose(t)[:3, 3]) @ self.scene.lidar_pose(t)[:3, :3]
        uv, _, inside = self.calib.project(lidar)
        return uv, inside

    def max_pixel_motion(self, t0: float, t1: float) -> float:
        """Largest image displacement (px) over [t0, t1] of sampled scene points seen at both."""
        scene = self.scene
        h, w = self.config.image_shape
        rows, cols = np.mgrid[0:h:16, 0:w:16]
        pix = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5, np.ones(cols.size)], axis=1)
        T = self.world_from_cam(t0)
        dirs = pix @ np.linalg.inv(self.K).T @ T[:3, :3].T
        origin = T[:3, 3]
        down = dirs[:, 2] < -1e-6
        ground = origin + dirs[down] * (-origin[2] / dirs[down, 2])[:, None]
        ground = ground[np.linalg.norm(ground - origin, axis=1) < 150.0]
        static = np.concatenate([ground, box_corners(scene.clutter_boxes).reshape(-1, 3)])
        a0 = box_corners(scene.boxes_world(t0)).reshape(-1, 3)
        a1 = box_corners(scene.boxes_world(t1)).reshape(-1, 3)
        uv0, in0 = self.project_world(np.concatenate([static, a0]), t0)
        uv1, in1 = self.project_world(np.concatenate([static, a1]), t1)
        both = in0 & in1
        if not np.any(both):
            return 0.0
        return float(np.max(np.linalg.norm(uv1[both] - uv0[both], axis=1)))

    def annos(self, t: float, ref_t: float, sweep: np.ndarray, seq_name: str) -> dict:
        """Labels at t in the LiDAR frame at ref_t (official anno fields); with
        ``config.label_min_points`` only objects that have had that many points of a sweep
        at some label time so far (call in time order)."""
        scene = self.scene
        own = scene.boxes_in_lidar_frame(t)
        uv, depth, inside = self.calib.project(own[:, :3])
        keep = inside & (np.linalg.norm(own[:, :3], axis=1) <= self.config.label_range_m)
        counts = np.asarray(count_points_in_boxes(sweep[:, :3], own[keep, :7]), dtype=np.int32)
        if self.config.label_min_points > 0:
            # labelled from the first time the LiDAR sees it, then tracked while in view (a
            # labeller's track goes on through a brief occlusion; the metric drops 0-point boxes)
            ids_kept = scene.ids[keep]
            seen = counts >= self.config.label_min_points
            self.seen_ids.update(ids_kept[seen].tolist())
            tracked = seen | np.isin(ids_kept, list(self.seen_ids))
            keep[np.flatnonzero(keep)[~tracked]] = False
            counts = counts[tracked]
        boxes = _boxes_to_frame(
            own[keep], np.linalg.inv(scene.lidar_pose(ref_t)) @ scene.lidar_pose(t)
        )
        ids = scene.ids[keep]
        return {
            "name": scene.names[keep],
            "gt_boxes_lidar": boxes.astype(np.float32),
            "obj_ids": np.array([f"{seq_name}_{i:04d}" for i in ids], dtype="<U64"),
            "difficulty": np.where(counts <= 5, 2, 1).astype(np.int32),
            "num_points_in_gt": counts,
        }


def _boxes_to_frame(boxes: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """(G, 9) boxes with velocities -> the frame of the rigid, yaw-only transform (4, 4)."""
    out = boxes.copy()
    out[:, :3] = boxes[:, :3] @ transform[:3, :3].T + transform[:3, 3]
    yaw = math.atan2(transform[1, 0], transform[0, 0])
    out[:, 6] = (boxes[:, 6] + yaw + np.pi) % (2.0 * np.pi) - np.pi
    out[:, 7:9] = boxes[:, 7:9] @ transform[:2, :2].T
    return out


def events_array(parts: List[Tuple[np.ndarray, ...]]) -> np.ndarray:
    """ESIM outputs [(x, y, t, p)] -> (E, 4) float64 columns (x, y, p in {0, 1}, t us)."""
    if not parts:
        return np.zeros((0, 4))
    x, y, t, p = (np.concatenate([q[i] for q in parts]) for i in range(4))
    return np.stack([x, y, (p > 0).astype(np.float64), t], axis=1).astype(np.float64)


def build_sequence(seed: int, config: GeneratorConfig) -> Tuple[Scene, SequenceSensors, int]:
    """The scene, its sensors (camera, LiDAR, renderer) and the ESIM seed of one sequence."""
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5E0])
    scene = make_sequence_scene(int(rng.integers(0, 2**31 - 1)), config)
    night = rng.random() < config.night_probability
    brightness = float(rng.uniform(0.1, 0.3)) if night else 1.0
    return scene, SequenceSensors(scene, config, brightness), int(rng.integers(0, 2**31 - 1))


def frame_labels(
    scene: Scene, sensors: SequenceSensors, sequence_name: str, config: GeneratorConfig, n: int
) -> Tuple[np.ndarray, List[dict], np.ndarray, List[np.ndarray]]:
    """Interval n's LiDAR at t_n (N, 4), its 10 label dicts (in ``config.label_frame``), the
    poses at the label times (10, 4, 4) and the 10 sweeps the labels counted points in."""
    t0_us = n * PERIOD_US
    t0 = t0_us * 1e-6
    points = sensors.sweep(t0)
    annos, poses, sweeps = [], [], []
    for j in range(LABEL_STEPS):
        t_j = (t0_us + j * PERIOD_US // LABEL_STEPS) * 1e-6
        sweep = points if j == 0 else sensors.sweep(t_j)
        sweeps.append(sweep)
        ref_t = t_j if config.label_frame == "sensor_at_t" else t0
        annos.append(sensors.annos(t_j, ref_t, sweep, sequence_name))
        poses.append(scene.lidar_pose(t_j))
    return points, annos, np.stack(poses), sweeps


def generate_sequence(
    seed: int, sequence_name: str, config: GeneratorConfig
) -> Iterator[FrameRecord]:
    """Frames 0..frames-1 of one sequence, in order; deterministic per (seed, config)."""
    scene, sensors, esim_seed = build_sequence(seed, config)
    h, w = config.image_shape
    esim = EventSimulator(
        h, w, config.contrast, config.contrast_sigma, config.refractory_us,
        esim_seed, shot_noise_rate_hz=config.shot_noise_rate_hz,
        leak_rate_hz=config.leak_rate_hz,
    )  # fmt: skip
    frame = sensors.render(0.0)
    esim.reset(frame, 0)
    carry: List[Tuple[np.ndarray, ...]] = []  # events at exactly t_n from the previous interval
    for n in range(config.frames):
        t0_us, t1_us = n * PERIOD_US, (n + 1) * PERIOD_US
        t0, t1 = t0_us * 1e-6, t1_us * 1e-6  # seconds, for the scene
        image = np.repeat(to_uint8(frame)[..., None], 3, axis=2)
        points, annos, poses, sweeps = frame_labels(scene, sensors, sequence_name, config, n)
        motion = sensors.max_pixel_motion(t0, t1)
        steps = min(config.max_substeps, adaptive_substeps(motion, config.max_step_px))
        parts, next_carry = list(carry), []
        for k in range(1, steps + 1):
            t_k_us = t0_us + (k * PERIOD_US) // steps
            frame = sensors.render(t_k_us * 1e-6)
            x, y, t, p = esim.step(frame, t_k_us)
            late = t >= t1_us
            parts.append((x[~late], y[~late], t[~late], p[~late]))
            if np.any(late):
                next_carry.append((x[late], y[late], t[late], p[late]))
        carry = next_carry
        record = FrameRecord(
            index=n, time_stamp_us=t0_us, pose=scene.lidar_pose(t0), points=points, image=image,
            events=events_array(parts), annos=annos, pose_at_t=poses, substeps=steps,
        )  # fmt: skip
        if config.oracle:
            for j in range(1, LABEL_STEPS):
                t_j = (t0_us + j * PERIOD_US // LABEL_STEPS) * 1e-6
                record.oracle_points.append(sweeps[j])
                img = to_uint8(sensors.render(t_j))
                record.oracle_images.append(np.repeat(img[..., None], 3, axis=2))
        yield record
