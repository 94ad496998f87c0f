"""Pinhole camera renderer of the synthetic scenes: ray-cast linear intensity images.

One ray per pixel centre (u, v) = (col + 0.5, row + 0.5), the convention under which
``Calibration.project`` puts a point seen by pixel (row, col) at floor(u) = col, floor(v) = row.
Rays go through ``raycast.cast_rays`` against the ground plane and the boxes; the world frame is
the one the boxes live in (the generator uses the LiDAR / world frame of the scene).

Radiance = albedo * (ambient + (1 - ambient) * max(0, n . sun)) with a fixed sun direction:
- ground: procedural albedo, a deterministic function of world (x, y) only (hashed value noise
  for asphalt, dashed and solid lane markings along world x, sidewalk; see ``GroundStyle``), so
  it moves exactly with the ego;
- boxes: per-box albedo times a checker pattern in face coordinates (cells of ``FACE_CELL_M``
  measured from the box corner), so a moving box carries edges inside its silhouette too;
- sky (no hit): a gradient with the ray elevation, unshaded.
The image is ``clip(brightness * radiance, 0, 1)``: brightness ~1 by day, ~0.1-0.3 at night.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Tuple, Union

import numpy as np

__all__ = [
    "AMBIENT",
    "DEFAULT_IMAGE_SHAPE",
    "FACE_CELL_M",
    "GroundStyle",
    "SUN_DIRECTION",
    "ground_albedo",
    "render_intensity",
    "shade_hits",
    "value_noise",
    "to_uint8",
]

DEFAULT_IMAGE_SHAPE = (240, 320)  # (H, W): the working resolution of DSEC-3DOD
# behind-left of an ego driving along +x, so the rear faces it sees are lit, the sides differ
SUN_DIRECTION = np.array([-0.5, 0.35, 0.79]) / np.linalg.norm([-0.5, 0.35, 0.79])
AMBIENT = 0.35
FACE_CELL_M = 0.5
_MARKING_WIDTH_M = 0.15
_DASH_PERIOD_M = 9.0
_DASH_LENGTH_M = 3.0


@dataclass(frozen=True)
class GroundStyle:
    """Road markings along world x, centred on y = 0 (metres), as ``scene.RoadSpec``: lane
    boundaries at y = k * lane_width, solid at the centre and at the road edges (|k| =
    lanes_per_side), dashed between; brighter concrete from |y| >= sidewalk_from_m."""

    lane_width: float = 3.5
    lanes_per_side: int = 2
    sidewalk_from_m: float = 9.4


Caster = Callable[..., Tuple[np.ndarray, ...]]


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice (ix, iy) int64 -> pseudo-random float64 in [0, 1) (splitmix-like mix)."""
    with np.errstate(over="ignore"):
        h = ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        h ^= iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
        h ^= np.uint64(seed & 0xFFFFFFFF) * np.uint64(0x165667B19E3779F9)
        h ^= h >> np.uint64(31)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(29)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def value_noise(x: np.ndarray, y: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) on a square lattice of `cell` metres (smoothstep bilinear)."""
    gx, gy = x / cell, y / cell
    fx, fy = np.floor(gx), np.floor(gy)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    tx, ty = gx - fx, gy - fy
    tx, ty = tx * tx * (3 - 2 * tx), ty * ty * (3 - 2 * ty)
    v00, v10 = _hash01(ix, iy, seed), _hash01(ix + 1, iy, seed)
    v01, v11 = _hash01(ix, iy + 1, seed), _hash01(ix + 1, iy + 1, seed)
    return (v00 * (1 - tx) + v10 * tx) * (1 - ty) + (v01 * (1 - tx) + v11 * tx) * ty


def ground_albedo(
    x: np.ndarray, y: np.ndarray, texture_seed: int = 0, style: Optional[GroundStyle] = None
) -> np.ndarray:
    """Ground albedo at world points x, y (N,) float64 -> (N,) float64 in [0, 1]."""
    st = GroundStyle() if style is None else style
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    seed = int(texture_seed)
    # asphalt: fine grain plus larger patches (repairs, wear)
    albedo = 0.16 + 0.10 * value_noise(x, y, 0.15, seed) + 0.08 * value_noise(x, y, 2.0, seed + 1)
    offset = np.abs(y)
    sidewalk = offset >= st.sidewalk_from_m
    albedo = np.where(sidewalk, albedo + 0.15, albedo)
    k = np.round(offset / st.lane_width)
    on_line = (np.abs(offset - k * st.lane_width) <= _MARKING_WIDTH_M / 2) & (
        k <= st.lanes_per_side
    )
    solid = (k == 0) | (k == st.lanes_per_side)
    dashed = np.mod(x, _DASH_PERIOD_M) < _DASH_LENGTH_M
    marking = on_line & (solid | dashed) & ~sidewalk
    return np.where(marking, 0.75, albedo)


def _pixel_rays(K: np.ndarray, T_world_cam: np.ndarray, h: int, w: int) -> tuple:
    """Unit world directions (H*W, 3) of the pixel centres and the camera origin (3,)."""
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([cols.ravel(), rows.ravel(), np.ones(h * w)], axis=1)
    dirs_cam = pix @ np.linalg.inv(K).T
    dirs = dirs_cam @ T_world_cam[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return dirs, T_world_cam[:3, 3].copy()


def _box_pattern(points: np.ndarray, normals: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Checker (0.7 or 1.0) in face coordinates of hit points (N, 3) on boxes (N, 7)."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    rel = points - boxes[:, :3]
    local = np.stack(
        [rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c, rel[:, 2]], axis=1
    )
    n_local = np.stack(
        [normals[:, 0] * c + normals[:, 1] * s, -normals[:, 0] * s + normals[:, 1] * c], axis=1
    )
    n_local = np.concatenate([n_local, normals[:, 2:3]], axis=1)
    axis = np.argmax(np.abs(n_local), axis=1)
    # coordinates from the box corner so the pattern is fixed to the box
    corner = local + boxes[:, 3:6] / 2
    cells = np.floor(corner / FACE_CELL_M).astype(np.int64)
    total = cells.sum(axis=1) - cells[np.arange(cells.shape[0]), axis]
    return np.where(total % 2 == 0, 1.0, 0.7)


def render_intensity(
    K: np.ndarray,
    T_world_cam: np.ndarray,
    boxes: np.ndarray,
    box_albedo: np.ndarray,
    image_shape: Sequence[int] = DEFAULT_IMAGE_SHAPE,
    texture_seed: int = 0,
    brightness: float = 1.0,
    *,
    ground_z: float = 0.0,
    max_range: float = 300.0,
    ground_style: Optional[GroundStyle] = None,
    return_hits: bool = False,
    caster: Optional[Caster] = None,
) -> Union[np.ndarray, Tuple[np.ndarray, np.ndarray]]:
    """Renders the scene: (H, W) float32 linear intensity in [0, 1].

    K (3, 3) intrinsics; T_world_cam (4, 4) camera -> world (OpenCV axes: x right, y down,
    z forward); boxes (M, 7) [x, y, z, dx, dy, dz, heading] in the world frame, z = centre;
    box_albedo (M,) in [0, 1]. With ``return_hits`` also the (H, W) int64 hit map of
    ``cast_rays`` (-1 ground, -2 sky, k box k). ``ground_style`` sets the road markings;
    ``caster`` replaces ``raycast.cast_rays`` (same signature, returning dist, hit, normals)."""
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_world_cam, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K: expected a finite (3, 3) with positive focal lengths, got {K}")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_cam: expected a finite (4, 4), got shape {T.shape}")
    if len(image_shape) != 2 or min(int(image_shape[0]), int(image_shape[1])) < 1:
        raise ValueError(f"image_shape: expected (H, W) with H, W >= 1, got {image_shape}")
    h, w = int(image_shape[0]), int(image_shape[1])
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7) if np.size(boxes) else np.zeros((0, 7))
    albedo = np.asarray(box_albedo, dtype=np.float64).reshape(-1)
    if albedo.shape[0] != b.shape[0]:
        raise ValueError(f"box_albedo: expected ({b.shape[0]},) like boxes, got {albedo.shape}")
    if albedo.size and not (np.all(np.isfinite(albedo)) and albedo.min() >= 0):
        raise ValueError("box_albedo: expected finite values >= 0")
    if not (np.isfinite(brightness) and brightness >= 0):
        raise ValueError(f"brightness: expected a finite value >= 0, got {brightness}")
    if caster is None:
        from .raycast import cast_rays as caster

    dirs, origin = _pixel_rays(K, T, h, w)
    origins = np.ascontiguousarray(np.broadcast_to(origin, dirs.shape))
    hits = caster(origins, dirs, b, ground_z, max_range)
    dist, hit = np.asarray(hits[0]), np.asarray(hits[1], dtype=np.int64)

    if len(hits) <= 2 and np.any(hit >= 0):
        raise ValueError("caster: expected (dist, hit, normals) for box shading")
    normals = np.asarray(hits[2]) if len(hits) > 2 else None

    def ground(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return ground_albedo(x, y, texture_seed, ground_style)

    radiance = shade_hits(origins, dirs, dist, hit, normals, b, albedo, ground)
    image = np.clip(brightness * radiance, 0.0, 1.0).astype(np.float32).reshape(h, w)
    if return_hits:
        return image, hit.reshape(h, w)
    return image


def shade_hits(
    origins: np.ndarray,
    dirs: np.ndarray,
    dist: np.ndarray,
    hit: np.ndarray,
    normals: Optional[np.ndarray],
    boxes: np.ndarray,
    box_albedo: np.ndarray,
    ground: Callable[[np.ndarray, np.ndarray], np.ndarray],
) -> np.ndarray:
    """Radiance (R,) float64 of rays origins, dirs (R, 3) with their hits (dist (R,), hit (R,)
    as ``cast_rays``, normals (R, 3)) against boxes (M, 7) of albedo (M,); ``ground(x, y)``
    gives the ground's albedo at world points (N,) (see the module docstring)."""
    radiance = 0.55 + 0.35 * np.clip(dirs[:, 2], 0.0, 1.0)  # sky
    on_ground = hit == -1
    on_box = hit >= 0
    points = origins + np.where(np.isfinite(dist), dist, 0.0)[:, None] * dirs
    sun_ground = AMBIENT + (1 - AMBIENT) * max(0.0, float(SUN_DIRECTION[2]))
    g = points[on_ground]
    radiance[on_ground] = ground(g[:, 0], g[:, 1]) * sun_ground
    if np.any(on_box):
        k = hit[on_box]
        n = np.asarray(normals)[on_box]
        lambert = np.clip(n @ SUN_DIRECTION, 0.0, None)
        pattern = _box_pattern(points[on_box], n, boxes[k])
        radiance[on_box] = box_albedo[k] * pattern * (AMBIENT + (1 - AMBIENT) * lambert)
    return radiance


def to_uint8(intensity: np.ndarray, gamma: float = 2.2) -> np.ndarray:
    """Linear intensity (H, W) in [0, 1] -> (H, W) uint8 display image (gamma-encoded)."""
    arr = np.clip(np.asarray(intensity, dtype=np.float64), 0.0, 1.0)
    if not gamma > 0:
        raise ValueError(f"gamma: expected > 0, got {gamma}")
    return np.round(255.0 * arr ** (1.0 / gamma)).astype(np.uint8)
