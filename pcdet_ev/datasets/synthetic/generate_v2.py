"""World v2's sequences: the city scene (``city_scene``) seen by the LiDAR, a 640 x 480 camera
and a causal, motion-adaptive event camera (``event_camera``), with v1's file contents.

Times, frames, label fields and the writer are v1's (``generate``; docs/DATASETS.md). What
differs:
- the scene is a ``CityScene``; the camera renders it with ``TiledRenderer`` (the image at t_n
  is the full render the event camera makes at t_n, so image and events agree);
- events come slot by slot (10 ms, the label grid) from ``EventCamera``, with background
  activity and hot pixels; ``FrameRecord.substeps`` holds the interval's tile renders divided
  by the number of tiles (full-render equivalents) and ``max_px_per_step`` the largest image
  motion between two samples of any pixel;
- blind-time labels are in the LiDAR frame at their own time with ``config.label_frame``
  "sensor_at_t" (v2's default; t = 0's are the active frame's either way);
- labels need ``config.label_min_points`` LiDAR points at their t (v2's default 1: an object
  hidden behind a van is not labelled until it is seen), and each interval records its
  blind-time births (``births``: the obj_ids labelled at some t > 0 but not at t = 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, List, Tuple

import numpy as np

from .camera import to_uint8
from .city_scene import CityScene, make_city_scene
from .event_camera import SLOT_US, EventCamera, EventCameraConfig, TiledRenderer
from .generate import (
    LABEL_STEPS,
    PERIOD_US,
    FrameRecord,
    GeneratorConfig,
    SequenceSensors,
    box_corners,
    events_array,
    frame_labels,
)

__all__ = ["CityFrameRecord", "build_city_sequence", "generate_city_sequence"]


@dataclass
class CityFrameRecord(FrameRecord):
    """A v1 FrameRecord plus ``max_px_per_step`` (float) and ``births`` (list of obj_id
    strings, blind-time births of the interval)."""

    max_px_per_step: float = 0.0
    births: List[str] = field(default_factory=list)


class CitySensors(SequenceSensors):
    """SequenceSensors (LiDAR crop, labels) of a CityScene, with the tiled camera."""

    def __init__(self, scene: CityScene, config: GeneratorConfig, brightness: float) -> None:
        super().__init__(scene, config, brightness)
        self.renderer = TiledRenderer(
            self.K,
            config.image_shape,
            EventCameraConfig(**config.event_camera).tile_px,
            self.world_from_cam,
            scene.raycast_boxes_world,
            scene.city.ground_albedo,
            brightness,
        )
        h, w = config.image_shape
        rows, cols = np.mgrid[0:h:16, 0:w:16]
        pix = np.stack([cols.ravel() + 8.0, rows.ravel() + 8.0, np.ones(cols.size)], axis=1)
        self._grid_dirs = pix @ np.linalg.inv(self.K).T
        self._owner = scene.part_owner

    def render(self, t: float) -> np.ndarray:
        return self.renderer.image(t)

    def project(self, xyz: np.ndarray, t: float) -> Tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixels (N, 2), depth (N,) with the camera at t (s)."""
        T = np.linalg.inv(self.world_from_cam(t))
        cam = xyz @ T[:3, :3].T + T[:3, 3]
        depth = cam[:, 2]
        uv = cam[:, :2] / np.where(np.abs(depth) < 1e-9, 1e-9, depth)[:, None]
        uv = uv * np.array([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]
        return uv, depth

    def static_points(self, t: float) -> np.ndarray:
        """(S, 3) ground points under a 16 px grid of the image (< 150 m) and the corners of
        buildings and poles within 150 m, with the camera at t."""
        T = self.world_from_cam(t)
        dirs = self._grid_dirs @ T[:3, :3].T
        o = T[:3, 3]
        down = dirs[:, 2] < -1e-6
        ground = o + dirs[down] * (-o[2] / dirs[down, 2])[:, None]
        ground = ground[np.linalg.norm(ground - o, axis=1) < 150.0]
        clutter = self.scene.clutter_boxes
        near = np.linalg.norm(clutter[:, :2] - o[:2], axis=1) < 150.0
        return np.concatenate([ground, box_corners(clutter[near]).reshape(-1, 3)])

    def actor_corners(self, ta: float, tb: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The parts' corners of the actors within 120 m of the camera at ta: (8P, 3) at ta,
        (8P, 3) at tb and each corner's actor (8P,) int64."""
        n_parts = int(np.count_nonzero(self._owner >= 0))
        owner = self._owner[:n_parts]
        boxes_a = self.scene.raycast_boxes_world(ta)[0][:n_parts]
        boxes_b = self.scene.raycast_boxes_world(tb)[0][:n_parts]
        o = self.world_from_cam(ta)[:3, 3]
        near = np.isin(owner, owner[np.linalg.norm(boxes_a[:, :2] - o[:2], axis=1) < 120.0])
        ca = box_corners(boxes_a[near]).reshape(-1, 3)
        cb = box_corners(boxes_b[near]).reshape(-1, 3)
        return ca, cb, np.repeat(owner[near], 8)


def build_city_sequence(seed: int, config: GeneratorConfig) -> Tuple[CityScene, CitySensors, int]:
    """The city scene, its sensors and the event camera's seed of one sequence."""
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5E2])
    duration = config.frames * PERIOD_US * 1e-6
    scene = make_city_scene(int(rng.integers(0, 2**31 - 1)), duration, **config.scene_kwargs)
    night = rng.random() < config.night_probability
    brightness = float(rng.uniform(0.1, 0.3)) if night else 1.0
    return scene, CitySensors(scene, config, brightness), int(rng.integers(0, 2**31 - 1))


def _frame_labels(scene, sensors, sequence_name: str, config: GeneratorConfig, n: int):
    """``generate.frame_labels`` and the interval's blind-time births (sorted obj_ids)."""
    points, annos, poses, sweeps = frame_labels(scene, sensors, sequence_name, config, n)
    at0 = set(annos[0]["obj_ids"].tolist())
    births = sorted({i for a in annos[1:] for i in a["obj_ids"].tolist()} - at0)
    return points, annos, poses, sweeps, births


def _labels_only(scene, sensors, sequence_name: str, config: GeneratorConfig):
    """The frames' labels, poses and births without rendering (empty points, image and
    events): the labels the full generator writes (they depend on the scene and the LiDAR)."""
    h, w = config.image_shape
    for n in range(config.frames):
        _, annos, poses, _, births = _frame_labels(scene, sensors, sequence_name, config, n)
        yield CityFrameRecord(
            index=n,
            time_stamp_us=n * PERIOD_US,
            pose=scene.lidar_pose(n * PERIOD_US * 1e-6),
            points=np.zeros((0, 4), np.float32),
            image=np.zeros((h, w, 3), np.uint8),
            events=np.zeros((0, 4)),
            annos=annos,
            pose_at_t=poses,
            substeps=0,
            births=births,
        )


def generate_city_sequence(
    seed: int, sequence_name: str, config: GeneratorConfig
) -> Iterator[CityFrameRecord]:
    """Frames 0..frames-1 of one v2 sequence, in order; deterministic per (seed, config)."""
    scene, sensors, cam_seed = build_city_sequence(seed, config)
    if config.labels_only:
        yield from _labels_only(scene, sensors, sequence_name, config)
        return
    camera = EventCamera(
        sensors.renderer,
        EventCameraConfig(**config.event_camera),
        cam_seed,
        sensors.project,
        sensors.static_points,
        sensors.actor_corners,
    )
    frame = camera.reset(0)
    n_tiles = sensors.renderer.n_tiles
    carry: List[Tuple[np.ndarray, ...]] = []
    for n in range(config.frames):
        t0_us, t1_us = n * PERIOD_US, (n + 1) * PERIOD_US
        image = np.repeat(to_uint8(frame)[..., None], 3, axis=2)
        images = [image]
        parts, next_carry = list(carry), []
        worst, renders = 0.0, 0
        for j in range(LABEL_STEPS):
            (x, y, t, p), w, r = camera.slot(t0_us + j * SLOT_US)
            worst, renders = max(worst, w), renders + r
            late = t >= t1_us
            parts.append((x[~late], y[~late], t[~late], p[~late]))
            if np.any(late):
                next_carry.append((x[late], y[late], t[late], p[late]))
            if j < LABEL_STEPS - 1:
                images.append(camera.last_image)
        carry = next_carry
        frame = camera.last_image  # the full render at t_{n+1}
        t0 = t0_us * 1e-6
        points, annos, poses, sweeps, births = _frame_labels(
            scene, sensors, sequence_name, config, n
        )
        record = CityFrameRecord(
            index=n,
            time_stamp_us=t0_us,
            pose=scene.lidar_pose(t0),
            points=points,
            image=image,
            events=events_array(parts),
            annos=annos,
            pose_at_t=poses,
            substeps=int(round(renders / n_tiles)),
            max_px_per_step=worst,
            births=births,
        )
        if config.oracle:
            for j in range(1, LABEL_STEPS):
                record.oracle_points.append(sweeps[j])
                img = to_uint8(images[j])
                record.oracle_images.append(np.repeat(img[..., None], 3, axis=2))
        yield record
