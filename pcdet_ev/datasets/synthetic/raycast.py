"""Ray casting against a ground plane and rotated 3D boxes (numba), shared by LiDAR and camera.

Semantics (the tests check each against a per-ray Python reference):
- Boxes are ``[x, y, z, dx, dy, dz, heading]`` (z = geometric centre, heading about +z). A ray
  is tested with the exact slab method in each box's own frame; the nearest hit over the ground
  and all boxes wins, ties go to the lower box index, and a box beats the ground at equal range.
- A box that contains the ray origin (or has it on its surface with the ray leaving) is
  ignored for that ray: the ray sees out of it, never its inside faces. A ray starting on a
  surface and entering the box hits it at distance 0.
- The ground is the plane z = ground_z, hit by any ray that crosses it at distance >= 0 (from
  above or below); ``ground_z=None`` means no ground.
- Hits beyond ``max_range`` are dropped (dist = inf, hit = -2); a hit at exactly max_range counts.
- Normals are unit outward face normals (the ground's normal faces the ray origin's side), zero
  where nothing is hit. A ray entering exactly through an edge takes the face of the lowest
  axis (x, then y, then z) among those tied.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np
from numba import njit

HIT_GROUND = -1
HIT_NOTHING = -2


class RayHits(NamedTuple):
    """dist (R,) float64 (inf: no hit), hit (R,) int64 (-1 ground, -2 nothing, k box k),
    normals (R, 3) float64 unit outward surface normals (zeros where no hit)."""

    dist: np.ndarray
    hit: np.ndarray
    normals: np.ndarray


@njit(cache=True)
def _box_frames(boxes):
    """boxes (M, 7) -> (M, 9): centre, half sizes, cos, sin, bounding-sphere radius."""
    m = boxes.shape[0]
    frames = np.empty((m, 9))
    for k in range(m):
        frames[k, 0] = boxes[k, 0]
        frames[k, 1] = boxes[k, 1]
        frames[k, 2] = boxes[k, 2]
        frames[k, 3] = 0.5 * boxes[k, 3]
        frames[k, 4] = 0.5 * boxes[k, 4]
        frames[k, 5] = 0.5 * boxes[k, 5]
        frames[k, 6] = np.cos(boxes[k, 6])
        frames[k, 7] = np.sin(boxes[k, 6])
        frames[k, 8] = np.sqrt(frames[k, 3] ** 2 + frames[k, 4] ** 2 + frames[k, 5] ** 2)
    return frames


@njit(cache=True, inline="always")
def _cast_ray(ox, oy, oz, dx, dy, dz, frames, cand, c0, c1, has_ground, ground_z):
    """Nearest hit of one ray among boxes cand[c0:c1] (ascending) and the ground ->
    (dist, box index or HIT_GROUND / HIT_NOTHING, nx, ny, nz)."""
    best = np.inf
    best_k = HIT_NOTHING
    nx = 0.0
    ny = 0.0
    nz = 0.0
    if has_ground and dz != 0.0:
        tg = (ground_z - oz) / dz
        if tg >= 0.0:
            best = tg
            best_k = HIT_GROUND
            nz = 1.0 if oz >= ground_z else -1.0
    for q in range(c0, c1):
        k = cand[q]
        cx = frames[k, 0] - ox
        cy = frames[k, 1] - oy
        cz = frames[k, 2] - oz
        proj = cx * dx + cy * dy + cz * dz
        rad = frames[k, 8]
        # bounding-sphere culling: behind the ray, farther than the best hit, or missed
        if proj + rad < 0.0 or proj - rad > best:
            continue
        if cx * cx + cy * cy + cz * cz - proj * proj > rad * rad * (1.0 + 1e-9) + 1e-12:
            continue
        c, s = frames[k, 6], frames[k, 7]
        # ray in the box frame (origin relative to the centre)
        lo = (-cx * c - cy * s, cx * s - cy * c, -cz)
        ld = (dx * c + dy * s, -dx * s + dy * c, dz)
        tmin = -np.inf
        tmax = np.inf
        axis = -1
        miss = False
        for a in range(3):
            h = frames[k, 3 + a]
            o_a = lo[a]
            d_a = ld[a]
            if d_a == 0.0:
                if o_a < -h or o_a > h:
                    miss = True
                    break
                continue
            t1 = (-h - o_a) / d_a
            t2 = (h - o_a) / d_a
            if t1 > t2:
                t1, t2 = t2, t1
            if t1 > tmin:
                tmin = t1
                axis = a
            if t2 < tmax:
                tmax = t2
        if miss or tmin > tmax or tmin < 0.0 or axis < 0:
            continue
        if tmin < best or (tmin == best and best_k == HIT_GROUND):
            best = tmin
            best_k = k
            sign = -1.0 if ld[axis] > 0.0 else 1.0
            if axis == 0:
                nx, ny, nz = sign * c, sign * s, 0.0
            elif axis == 1:
                nx, ny, nz = -sign * s, sign * c, 0.0
            else:
                nx, ny, nz = 0.0, 0.0, sign
    return best, best_k, nx, ny, nz


@njit(cache=True, inline="always")
def _store_hit(i, hit_of_ray, max_range, dist, hit, normals):
    best, best_k, nx, ny, nz = hit_of_ray
    if best_k != HIT_NOTHING and best <= max_range:
        dist[i] = best
        hit[i] = best_k
        normals[i, 0] = nx
        normals[i, 1] = ny
        normals[i, 2] = nz


@njit(cache=True)
def cast_rays_kernel(origins, dirs, boxes, has_ground, ground_z, max_range):
    """origins, dirs (R, 3) float64, boxes (M, 7) float64 -> dist (R,), hit (R,), normals (R, 3)."""
    r = origins.shape[0]
    m = boxes.shape[0]
    dist = np.full(r, np.inf)
    hit = np.full(r, HIT_NOTHING, dtype=np.int64)
    normals = np.zeros((r, 3))
    frames = _box_frames(boxes)
    every = np.arange(m)
    for i in range(r):
        ox, oy, oz = origins[i, 0], origins[i, 1], origins[i, 2]
        dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        found = _cast_ray(ox, oy, oz, dx, dy, dz, frames, every, 0, m, has_ground, ground_z)
        _store_hit(i, found, max_range, dist, hit, normals)
    return dist, hit, normals


@njit(cache=True)
def cast_groups_kernel(
    origins, dirs, boxes, ray_bounds, cand_bounds, cand, has_ground, ground_z, max_range
):
    """cast_rays_kernel for rays in groups: group g's rays origins, dirs[ray_bounds[g] :
    ray_bounds[g + 1]] (R, 3) float64 are cast against boxes (M, 7) cand[cand_bounds[g] :
    cand_bounds[g + 1]] only (ascending indices into boxes) -> dist (R,), hit (R,) (indices
    into boxes), normals (R, 3)."""
    r = origins.shape[0]
    dist = np.full(r, np.inf)
    hit = np.full(r, HIT_NOTHING, dtype=np.int64)
    normals = np.zeros((r, 3))
    frames = _box_frames(boxes)
    for g in range(ray_bounds.shape[0] - 1):
        c0, c1 = cand_bounds[g], cand_bounds[g + 1]
        for i in range(ray_bounds[g], ray_bounds[g + 1]):
            ox, oy, oz = origins[i, 0], origins[i, 1], origins[i, 2]
            dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
            found = _cast_ray(ox, oy, oz, dx, dy, dz, frames, cand, c0, c1, has_ground, ground_z)
            _store_hit(i, found, max_range, dist, hit, normals)
    return dist, hit, normals


def _check_rays(origins: np.ndarray, dirs: np.ndarray) -> tuple:
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"origins: expected shape (R, 3), got {tuple(o.shape)}")
    if d.shape != o.shape:
        raise ValueError(f"dirs: expected shape {tuple(o.shape)} like origins, got {d.shape}")
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
        raise ValueError("origins, dirs: expected finite values, got NaN or inf")
    norm2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
    if d.shape[0] and np.max(np.abs(norm2 - 1.0)) > 1e-6:
        raise ValueError("dirs: expected unit vectors (|d| = 1 within 1e-6)")
    return np.ascontiguousarray(o), np.ascontiguousarray(d)


def cast_rays(
    origins: np.ndarray,
    dirs: np.ndarray,
    boxes: np.ndarray,
    ground_z: Optional[float] = 0.0,
    max_range: float = np.inf,
) -> RayHits:
    """Nearest hit of each ray against the ground plane and the boxes.

    origins (R, 3) float64, dirs (R, 3) float64 unit vectors, boxes (M, 7) float64
    ``[x, y, z, dx, dy, dz, heading]`` (extra columns ignored). Returns ``RayHits(dist (R,)
    float64 with inf for no hit, hit (R,) int64 with -1 ground / -2 nothing / k box k, normals
    (R, 3) float64)``; see the module docstring for edge cases (origins inside boxes, ties).
    """
    o, d = _check_rays(origins, dirs)
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] < 7:
        if not (b.size == 0):
            raise ValueError(f"boxes: expected shape (M, 7), got {tuple(b.shape)}")
        b = np.zeros((0, 7))
    b = np.ascontiguousarray(b[:, :7])
    if not np.all(np.isfinite(b)):
        raise ValueError("boxes: expected finite values, got NaN or inf")
    if np.any(b[:, 3:6] < 0):
        raise ValueError("boxes: expected sizes dx, dy, dz >= 0")
    if ground_z is not None and not np.isfinite(ground_z):
        raise ValueError(f"ground_z: expected a finite float or None, got {ground_z}")
    max_range = float(max_range)
    if not max_range > 0:
        raise ValueError(f"max_range: expected > 0, got {max_range}")
    dist, hit, normals = cast_rays_kernel(
        o, d, b, ground_z is not None, 0.0 if ground_z is None else float(ground_z), max_range
    )
    return RayHits(dist, hit, normals)
