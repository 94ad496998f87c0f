"""Which points lie in which rotated 3D boxes (OpenPCDet roiaware_pool3d semantics, numba).

A point p is in box ``[x, y, z, dx, dy, dz, heading]`` when ``|p_z - z| <= dz / 2`` and its
coordinates in the box frame satisfy ``-dx/2 < local_x < dx/2`` and ``-dy/2 < local_y < dy/2``
(the inclusive z and strict x/y tests of OpenPCDet's ``check_pt_in_box3d``). NaN points are in
no box. Computed in float64, single-threaded (data pipelines call it from DataLoader workers).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..utils.array_utils import ArrayLike, as_numpy, like


@njit(cache=True)
def _box_frames(boxes):
    """(M, 7) -> (M, 8) [x, y, z, half_dx, half_dy, half_dz, cos, sin] plus (M,) xy radius^2."""
    m = boxes.shape[0]
    frames = np.empty((m, 8), dtype=np.float64)
    radius2 = np.empty(m, dtype=np.float64)
    for k in range(m):
        for j in range(3):
            frames[k, j] = boxes[k, j]
        frames[k, 3] = 0.5 * boxes[k, 3]
        frames[k, 4] = 0.5 * boxes[k, 4]
        frames[k, 5] = 0.5 * boxes[k, 5]
        frames[k, 6] = np.cos(boxes[k, 6])
        frames[k, 7] = np.sin(boxes[k, 6])
        radius2[k] = frames[k, 3] ** 2 + frames[k, 4] ** 2
    return frames, radius2


@njit(cache=True, inline="always")
def _inside(px, py, pz, f, r2):
    dx = px - f[0]
    dy = py - f[1]
    if not (dx * dx + dy * dy <= r2 and abs(pz - f[2]) <= f[5]):  # NaN-safe: NaN fails
        return False
    local_x = dx * f[6] + dy * f[7]
    local_y = -dx * f[7] + dy * f[6]
    return -f[3] < local_x < f[3] and -f[4] < local_y < f[4]


@njit(cache=True)
def _box_grid(frames, radius2):
    """Buckets boxes by the xy cells their bounding circles touch (CSR: starts, box ids).

    Turns the N x M test into a test against the few boxes near each point. Box ids within a
    cell ascend, so the first hit is the lowest box index, as in a brute-force loop.
    Returns (origin_x, origin_y, cell, nx, ny, starts (nx * ny + 1,), ids).
    """
    m = frames.shape[0]
    radius = np.sqrt(radius2)
    x0 = np.inf
    y0 = np.inf
    x1 = -np.inf
    y1 = -np.inf
    mean_d = 0.0
    for k in range(m):
        x0 = min(x0, frames[k, 0] - radius[k])
        y0 = min(y0, frames[k, 1] - radius[k])
        x1 = max(x1, frames[k, 0] + radius[k])
        y1 = max(y1, frames[k, 1] + radius[k])
        mean_d += 2.0 * radius[k] / m
    # cells about one box wide, at most 1024 x 1024 of them
    cell = max(mean_d, (x1 - x0) / 1024.0, (y1 - y0) / 1024.0, 1e-3)
    nx = int((x1 - x0) / cell) + 1
    ny = int((y1 - y0) / cell) + 1
    counts = np.zeros(nx * ny + 1, dtype=np.int64)
    for k in range(m):
        cx0 = int((frames[k, 0] - radius[k] - x0) / cell)
        cx1 = int((frames[k, 0] + radius[k] - x0) / cell)
        cy0 = int((frames[k, 1] - radius[k] - y0) / cell)
        cy1 = int((frames[k, 1] + radius[k] - y0) / cell)
        for cy in range(cy0, cy1 + 1):
            for cx in range(cx0, cx1 + 1):
                counts[cy * nx + cx + 1] += 1
    starts = np.cumsum(counts)
    ids = np.empty(starts[-1], dtype=np.int64)
    fill = starts[:-1].copy()
    for k in range(m):
        cx0 = int((frames[k, 0] - radius[k] - x0) / cell)
        cx1 = int((frames[k, 0] + radius[k] - x0) / cell)
        cy0 = int((frames[k, 1] - radius[k] - y0) / cell)
        cy1 = int((frames[k, 1] + radius[k] - y0) / cell)
        for cy in range(cy0, cy1 + 1):
            for cx in range(cx0, cx1 + 1):
                ids[fill[cy * nx + cx]] = k
                fill[cy * nx + cx] += 1
    return x0, y0, cell, nx, ny, starts, ids


@njit(cache=True, inline="always")
def _cell_of(px, py, x0, y0, cell, nx, ny):
    """Cell index of (px, py) in the box grid, or -1 outside it (NaN included)."""
    fx = (px - x0) / cell
    fy = (py - y0) / cell
    if not (fx >= 0.0 and fx < nx and fy >= 0.0 and fy < ny):
        return -1
    return int(fy) * nx + int(fx)


@njit(cache=True)
def points_in_boxes_kernel(points, boxes):
    """points (N, 3) float64, boxes (M, 7) float64 -> (N,) int64 index of the first box, or -1."""
    n = points.shape[0]
    out = np.full(n, -1, dtype=np.int64)
    if boxes.shape[0] == 0:
        return out
    frames, radius2 = _box_frames(boxes)
    x0, y0, cell, nx, ny, starts, ids = _box_grid(frames, radius2)
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        c = _cell_of(px, py, x0, y0, cell, nx, ny)
        if c < 0:
            continue
        for s in range(starts[c], starts[c + 1]):
            k = ids[s]
            if _inside(px, py, pz, frames[k], radius2[k]):
                out[i] = k
                break
    return out


@njit(cache=True)
def points_in_boxes_mask_kernel(points, boxes):
    """points (N, 3) float64, boxes (M, 7) float64 -> (M, N) bool membership."""
    n = points.shape[0]
    m = boxes.shape[0]
    mask = np.zeros((m, n), dtype=np.bool_)
    if m == 0:
        return mask
    frames, radius2 = _box_frames(boxes)
    x0, y0, cell, nx, ny, starts, ids = _box_grid(frames, radius2)
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        c = _cell_of(px, py, x0, y0, cell, nx, ny)
        if c < 0:
            continue
        for s in range(starts[c], starts[c + 1]):
            k = ids[s]
            if _inside(px, py, pz, frames[k], radius2[k]):
                mask[k, i] = True
    return mask


@njit(cache=True)
def num_points_in_boxes_kernel(points, boxes):
    """points (N, 3) float64, boxes (M, 7) float64 -> (M,) int64 number of points inside."""
    m = boxes.shape[0]
    counts = np.zeros(m, dtype=np.int64)
    if m == 0:
        return counts
    frames, radius2 = _box_frames(boxes)
    x0, y0, cell, nx, ny, starts, ids = _box_grid(frames, radius2)
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        c = _cell_of(px, py, x0, y0, cell, nx, ny)
        if c < 0:
            continue
        for s in range(starts[c], starts[c + 1]):
            k = ids[s]
            if _inside(px, py, pz, frames[k], radius2[k]):
                counts[k] += 1
    return counts


MAX_EXTENT_M = 1e6  # |centre| and size bound of a box: squares of larger ones overflow


def _prepare(points: ArrayLike, boxes: ArrayLike) -> tuple:
    pts = as_numpy(points, "points")
    bxs = as_numpy(boxes, "boxes")
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points: expected shape (N, 3 + C), got {tuple(pts.shape)}")
    if bxs.ndim != 2 or bxs.shape[1] < 7:
        raise ValueError(f"boxes: expected shape (M, 7 + C), got {tuple(bxs.shape)}")
    bxs = np.ascontiguousarray(bxs[:, :7], dtype=np.float64)
    if not np.all(np.isfinite(bxs)):
        raise ValueError("boxes: expected finite values, got NaN or inf")
    if bxs.size and np.abs(bxs[:, :6]).max() > MAX_EXTENT_M:
        k = int(np.argmax(np.abs(bxs[:, :6]).max(axis=1)))
        raise ValueError(
            f"boxes: box {k} has a centre or size beyond {MAX_EXTENT_M:g} m "
            f"({bxs[k, :6].tolist()}): not a box of a driving scene (its squared radius would "
            "overflow)"
        )
    return np.ascontiguousarray(pts[:, :3], dtype=np.float64), bxs


def points_in_boxes(points: ArrayLike, boxes: ArrayLike) -> ArrayLike:
    """points (N, 3 + C), boxes (M, 7 + C) -> (N,) int64: first box holding each point or -1."""
    pts, bxs = _prepare(points, boxes)
    return like(points_in_boxes_kernel(pts, bxs), points)


def points_in_boxes_mask(points: ArrayLike, boxes: ArrayLike) -> ArrayLike:
    """points (N, 3 + C), boxes (M, 7 + C) -> (M, N) bool: point n lies in box m."""
    pts, bxs = _prepare(points, boxes)
    return like(points_in_boxes_mask_kernel(pts, bxs), points)


def num_points_in_boxes(points: ArrayLike, boxes: ArrayLike) -> ArrayLike:
    """points (N, 3 + C), boxes (M, 7 + C) -> (M,) int64 number of points in each box."""
    pts, bxs = _prepare(points, boxes)
    return like(num_points_in_boxes_kernel(pts, bxs), points)


def remove_points_in_boxes3d(points: ArrayLike, boxes3d: ArrayLike) -> ArrayLike:
    """points (N, 3 + C) without those inside any of boxes3d (M, 7 + C) (OpenPCDet's
    ``box_utils.remove_points_in_boxes3d``; lives here so utils/ does not import ops/)."""
    inside = points_in_boxes(points, boxes3d) >= 0
    return points[~inside]


# OpenPCDet names (roiaware_pool3d_utils), so ported code keeps working.
points_in_boxes_cpu = points_in_boxes_mask


def points_in_boxes_gpu(points: ArrayLike, boxes: ArrayLike) -> ArrayLike:
    """OpenPCDet's batched form: points (B, N, 3), boxes (B, M, 7) -> (B, N) box index or -1."""
    pts = as_numpy(points, "points")
    bxs = as_numpy(boxes, "boxes")
    if pts.ndim != 3 or bxs.ndim != 3 or pts.shape[0] != bxs.shape[0]:
        raise ValueError(
            f"points, boxes: expected (B, N, 3) and (B, M, 7), got {tuple(pts.shape)} and "
            f"{tuple(bxs.shape)}"
        )
    out = (
        np.stack([points_in_boxes(p, b) for p, b in zip(pts, bxs)])
        if pts.shape[0]
        else (np.zeros((0, pts.shape[1]), dtype=np.int64))
    )
    return like(out, points)
