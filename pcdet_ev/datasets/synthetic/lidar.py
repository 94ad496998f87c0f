"""Waymo-like spinning LiDAR: 64 beams ray-cast against the ground, the actors and the clutter.

The sweep is instantaneous (all rays at time t, no rolling shutter), so the points agree with
the boxes at t exactly. Beam elevations are evenly spaced over [-17.6, +2.4] degrees; azimuths
step by 0.2 degrees over 360 degrees, or over a horizontal field of view centred on +x (the
camera's, as Ev-Waymo's ``lidar_fov``). Each return gets Gaussian range noise along its ray and
is dropped with a small probability; intensity is ``reflectivity * |cos(incidence)|`` in
[0, 1], with brighter lane markings on the road.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Optional, Tuple, Union

import numpy as np

from ...ops.points_in_boxes import num_points_in_boxes
from ...utils.array_utils import ArrayLike
from .raycast import HIT_GROUND, cast_rays
from .scene import Scene

GROUND_REFLECTIVITY = 0.12
MARKING_REFLECTIVITY = 0.6


@dataclass(frozen=True)
class LidarConfig:
    """Beam pattern and noise model; angles in degrees, lengths in metres."""

    n_beams: int = 64
    elevation_min_deg: float = -17.6
    elevation_max_deg: float = 2.4
    azimuth_step_deg: float = 0.2
    max_range_m: float = 75.0
    range_noise_m: float = 0.02
    dropout: float = 0.02

    def __post_init__(self) -> None:
        checks = (
            ("n_beams", self.n_beams >= 1, ">= 1"),
            ("elevation_max_deg", self.elevation_max_deg >= self.elevation_min_deg, ">= min"),
            ("azimuth_step_deg", self.azimuth_step_deg > 0, "> 0"),
            ("max_range_m", self.max_range_m > 0, "> 0"),
            ("range_noise_m", self.range_noise_m >= 0, ">= 0"),
            ("dropout", 0 <= self.dropout < 1, "in [0, 1)"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(
                    f"LidarConfig.{name}: expected {expected}, got {getattr(self, name)}"
                )


def beam_directions(config: LidarConfig, fov_deg: Optional[float] = None) -> np.ndarray:
    """(R, 3) float64 unit ray directions in the LiDAR frame, beam-major (all azimuths of the
    lowest beam first); azimuth 0 is +x, positive towards +y (left). Read-only, cached."""
    fov_deg = 360.0 if fov_deg is None else float(fov_deg)
    if not 0.0 < fov_deg <= 360.0:
        raise ValueError(f"fov_deg: expected a field of view in (0, 360] degrees, got {fov_deg}")
    return _beam_directions(config, fov_deg)


@lru_cache(maxsize=16)
def _beam_directions(config: LidarConfig, fov_deg: float) -> np.ndarray:
    n_az = max(1, int(round(float(fov_deg) / config.azimuth_step_deg)))
    az = np.deg2rad((np.arange(n_az) + 0.5) * config.azimuth_step_deg - 0.5 * fov_deg)
    el = np.deg2rad(np.linspace(config.elevation_min_deg, config.elevation_max_deg, config.n_beams))
    cos_el = np.cos(el)[:, None]
    sin_el = np.repeat(np.sin(el)[:, None], n_az, axis=1)
    dirs = np.stack([cos_el * np.cos(az), cos_el * np.sin(az), sin_el], axis=-1)
    dirs = np.ascontiguousarray(dirs.reshape(-1, 3))
    dirs.flags.writeable = False
    return dirs


def _ground_reflectivity(scene: Scene, xy: np.ndarray) -> np.ndarray:
    """(N,) reflectivity of ground points (N, 2) world: asphalt, lane markings 15 cm wide
    (solid at the road edges and the centre line, 3 m dashes every 12 m between lanes)."""
    road = scene.road
    y = xy[:, 1] / road.lane_width
    k = np.round(y)
    near = np.abs(y - k) * road.lane_width < 0.075
    solid = (k == 0) | (np.abs(k) == road.lanes_per_side)
    dashed = (np.abs(k) < road.lanes_per_side) & (np.mod(xy[:, 0], 12.0) < 3.0)
    return np.where(near & (solid | dashed), MARKING_REFLECTIVITY, GROUND_REFLECTIVITY)


def simulate_sweep(
    scene: Scene,
    t: float,
    fov_deg: Optional[float] = None,
    rng: Union[np.random.Generator, int, None] = None,
    config: Optional[LidarConfig] = None,
    return_surface: bool = False,
) -> Union[np.ndarray, Tuple[np.ndarray, np.ndarray]]:
    """One sweep at time t -> points (N, 4) float32 [x, y, z, intensity] in the LiDAR frame.

    ``rng`` (Generator or seed) drives noise and dropout; None derives a seed from the scene's
    seed and t, so a sweep is deterministic per scene and time. With ``return_surface`` also
    returns (N,) int64: actor index k >= 0 (into ``scene.actors``), -1 ground, -2 - j clutter j.
    """
    config = config or LidarConfig()
    if not np.isfinite(t):
        raise ValueError(f"t: expected a finite time in seconds, got {t}")
    if rng is None:
        t_key = int(round(float(t) * 1e6)) & 0xFFFFFFFFFFFF  # non-negative for SeedSequence
        rng = np.random.default_rng([scene.seed & 0xFFFFFFFF, t_key, 0x11DA])
    elif not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(rng)
    dirs_lidar = beam_directions(config, fov_deg)
    pose = scene.lidar_pose(t)
    rot, origin = pose[:3, :3], pose[:3, 3]
    # column-wise product: a BLAS matmul on (R, 3) x (3, 3) is slow and fights numba's threads
    dirs = (
        dirs_lidar[:, :1] * rot[:, 0]
        + dirs_lidar[:, 1:2] * rot[:, 1]
        + dirs_lidar[:, 2:] * rot[:, 2]
    )
    boxes, refl = scene.raycast_boxes_world(t)
    near = boxes_within_range(boxes, origin, config.max_range_m)
    hits = cast_rays(
        np.broadcast_to(origin, dirs.shape), dirs, boxes[near], 0.0, config.max_range_m
    )
    if near.shape[0] < boxes.shape[0]:  # back to indices into all boxes (order kept: same ties)
        hit = hits.hit.copy()
        hit[hit >= 0] = near[hit[hit >= 0]]
        hits = hits._replace(hit=hit)
    keep = (hits.hit != -2) & (rng.random(hits.hit.shape[0]) >= config.dropout)
    idx = np.flatnonzero(keep)
    noise = rng.normal(0.0, config.range_noise_m, idx.shape[0])
    rng_m = np.maximum(hits.dist[idx] + noise, 0.0)
    hit = hits.hit[idx]
    is_box = hit >= 0
    rho = np.empty(idx.shape[0])
    rho[is_box] = refl[hit[is_box]]
    ground_xy = origin[:2] + dirs[idx[~is_box], :2] * hits.dist[idx[~is_box], None]
    ground = getattr(scene, "ground_reflectivity", None)  # world v2's city ground
    rho[~is_box] = (
        ground(ground_xy) if ground is not None else _ground_reflectivity(scene, ground_xy)
    )
    cos_inc = np.abs(np.sum(hits.normals[idx] * dirs[idx], axis=1))
    points = np.empty((idx.shape[0], 4), dtype=np.float32)
    points[:, :3] = dirs_lidar[idx] * rng_m[:, None]
    points[:, 3] = np.clip(rho * cos_inc, 0.0, 1.0)
    if not return_surface:
        return points
    owner = getattr(scene, "part_owner", None)  # world v2: actors of several boxes
    if owner is not None:
        n_parts = int(np.count_nonzero(owner >= 0))
        of_box = np.where(hit >= 0, owner[np.maximum(hit, 0)], 0)
        surface = np.where(
            hit == HIT_GROUND, -1, np.where(of_box >= 0, of_box, -2 - (hit - n_parts))
        )
        return points, surface.astype(np.int64)
    n_act = len(scene.actors)
    surface = np.where(hit == HIT_GROUND, -1, np.where(hit < n_act, hit, -2 - (hit - n_act)))
    return points, surface.astype(np.int64)


def boxes_within_range(boxes: np.ndarray, origin: np.ndarray, max_range: float) -> np.ndarray:
    """Indices (K,) int64, ascending, of the boxes (M, 7) whose bounding sphere comes within
    max_range of origin (3,): the others cannot be hit (nor hide anything) within range."""
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    radius = 0.5 * np.linalg.norm(b[:, 3:6], axis=1)
    dist = np.linalg.norm(b[:, :3] - np.asarray(origin, np.float64), axis=1)
    return np.flatnonzero(dist - radius <= max_range + 1e-6)


def count_points_in_boxes(points: ArrayLike, boxes: ArrayLike) -> ArrayLike:
    """points (N, 3 + C), boxes (M, 7 + C) in one frame -> (M,) int64 num_points_in_gt
    (OpenPCDet's points-in-box test: inclusive in z, strict in the box's x and y)."""
    return num_points_in_boxes(points, boxes)


def horizontal_fov_mask(xyz: np.ndarray, fov_deg: float) -> np.ndarray:
    """xyz (N, 3 + C) LiDAR-frame positions -> (N,) bool: azimuth within +-fov_deg / 2 of +x."""
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    return np.abs(az) <= 0.5 * float(fov_deg)
