"""Ball query of RoI grid points against voxel-point centroids (numba, one CPU core).

``ball_query_centroids(grid_points, grid_batch, centroids, centroid_batch, radius, nsample)``
-> ``idx (P, nsample) int32, count (P,) int32``.

Contract (kept stable: the RoI heads and the tests call it):

- ``grid_points (P, 3)`` and ``centroids (M, 3)``: float (float32 in the heads; any float dtype
  is accepted), finite. ``grid_batch (P,)`` and ``centroid_batch (M,)``: non-negative integers,
  the sample of each row. Rows of different samples never match.
- For each query point, ``idx[q]`` holds the first ``nsample`` centroids of the same sample
  with ``d^2 < radius^2`` (strict, as OpenPCDet's ``pointnet2_stack`` ball query), in
  increasing centroid index order; the distance is computed in float64 from the input values.
  ``count[q] = min(number of hits, nsample)``; the entries after ``count[q]`` are ``-1``
  (padding). ``pad_with_first=True`` gives OpenPCDet's layout instead: the slots after the hits
  repeat the first hit (rows without hits stay ``-1``); ``roi_grid_pool`` uses it, so max/avg
  pooling and BatchNorm statistics match OpenPCDet.
- ``radius == 0`` (or no centroids / no queries) gives no hits: all ``-1``, count 0.
- numpy or torch in (the kind of ``grid_points`` decides), the same kind out (torch on
  ``grid_points``' device). The computation runs on the CPU; it is not differentiable (indices).
- Bad input raises a one-line ValueError naming the argument.

Speed: a uniform grid of cell size ``radius`` (coarser only when the extent would overflow the
37-bit cell keys) is built once per call over the centroids: cell ids in a direct key -> cell
array when the grid has at most 2**23 cells (else the open-addressing hash table of
``ops.hash_table``), and the centroids of each cell stored contiguously in increasing
index order. A query visits the (at most 3 x 3 x 3) cells overlapping its ball, skips cells whose
box is farther than ``radius``, keeps the ``nsample`` smallest hit indices, and stops scanning a
cell once its remaining indices cannot enter the kept set. Measured on one (shared) core: 58k
LiDAR-like x_conv2 centroids x 110k RoI grid points, r 0.4 / 0.8, nsample 16: 21 / 32 ms; 100k
centroids x 100k queries in a denser synthetic scene: 33 ms at r 0.8 (1.4 hits per ball), 76 ms
at r 2.4 (37 hits per ball); ``benchmarks/roi_head_benchmark.py`` prints the head's figures.
"""

from __future__ import annotations

import operator
from typing import Any, Tuple

import numpy as np
from numba import njit

from ..utils.array_utils import ArrayLike, is_tensor, like
from .hash_table import KEY_BITS, lookup, lookup_or_insert, new_table

__all__ = ["ball_query_centroids"]

_MAX_CELLS = float(1 << KEY_BITS)
_MAX_DENSE_CELLS = 1 << 23  # 32 MB of int32 at most


@njit(cache=True)
def _cell_layout(src, src_batch, radius):
    """Origin (3,) float64, cell size, cells per axis (nx, ny, nz) and the number of samples.

    The cell size starts at `radius` and doubles until b * z * y * x cell keys fit KEY_BITS (only
    for a tiny radius over a huge extent; a coarser grid is still exact, just slower).
    """
    lo = np.empty(3, dtype=np.float64)
    hi = np.empty(3, dtype=np.float64)
    for a in range(3):
        lo[a] = src[0, a]
        hi[a] = src[0, a]
    nb = 0
    for i in range(src.shape[0]):
        for a in range(3):
            v = np.float64(src[i, a])
            if v < lo[a]:
                lo[a] = v
            if v > hi[a]:
                hi[a] = v
        if src_batch[i] + 1 > nb:
            nb = src_batch[i] + 1
    cell = np.float64(radius)
    while True:
        nx = np.int64((hi[0] - lo[0]) / cell) + 1
        ny = np.int64((hi[1] - lo[1]) / cell) + 1
        nz = np.int64((hi[2] - lo[2]) / cell) + 1
        if float(nb) * float(nx) * float(ny) * float(nz) < _MAX_CELLS:
            return lo, cell, nx, ny, nz, nb
        cell *= 2.0


@njit(cache=True)
def _axis_cell(v, lo, cell, n):
    """Cell index of coordinate v, clamped into [0, n) (float math first: no int overflow)."""
    f = np.floor((v - lo) / cell)
    if f < 0.0:
        return np.int64(0)
    if f > n - 1:
        return np.int64(n - 1)
    return np.int64(f)


@njit(cache=True)
def _axis_range(v, r, lo, cell, n):
    """First and last cell index (clamped) that [v - r, v + r] overlaps; first > last if none."""
    f0 = np.floor((v - r - lo) / cell)
    f1 = np.floor((v + r - lo) / cell)
    if f1 < 0.0 or f0 > n - 1:
        return np.int64(1), np.int64(0)
    a = np.int64(0) if f0 < 0.0 else np.int64(f0)
    b = np.int64(n - 1) if f1 > n - 1 else np.int64(f1)
    return a, b


@njit(cache=True)
def _axis_gap(v, c, lo, cell):
    """Distance from v to the interval of cell c along one axis (0 inside)."""
    c0 = lo + c * cell
    if v < c0:
        return c0 - v
    c1 = c0 + cell
    if v > c1:
        return v - c1
    return 0.0


@njit(cache=True)
def ball_query_kernel(query, query_batch, src, src_batch, radius, nsample, pad_with_first):
    """See the module docstring. query (P, 3) float, query_batch (P,) int64, src (M, 3) float,
    src_batch (M,) int64, radius float64 >= 0, nsample int64 >= 1, pad_with_first bool.
    Returns idx (P, nsample) int32 and count (P,) int32."""
    p = query.shape[0]
    m = src.shape[0]
    idx = np.full((p, nsample), -1, dtype=np.int32)
    count = np.zeros(p, dtype=np.int32)
    if p == 0 or m == 0 or not radius > 0.0:
        return idx, count
    lo, cell, nx, ny, nz, nb = _cell_layout(src, src_batch, radius)

    # Cells by first appearance; then a CSR layout (cell_start) whose slices list the centroids
    # of each cell in increasing index order (filled by one ascending pass), with their xyz
    # copied next to each other so that a cell's scan reads memory sequentially.
    num_keys = nb * nx * ny * nz
    # A direct key -> cell array when the cell grid is small (the usual case: ~10^5-10^6 cells
    # for radii of 0.4 m and more): a load instead of a hash probe per visited cell.
    use_dense = num_keys <= _MAX_DENSE_CELLS
    dense = np.full(num_keys if use_dense else 1, -1, dtype=np.int32)
    table = new_table(0 if use_dense else m)
    src_cell = np.empty(m, dtype=np.int64)
    cell_count = np.zeros(m + 1, dtype=np.int64)
    num_cells = 0
    for i in range(m):
        cx = _axis_cell(np.float64(src[i, 0]), lo[0], cell, nx)
        cy = _axis_cell(np.float64(src[i, 1]), lo[1], cell, ny)
        cz = _axis_cell(np.float64(src[i, 2]), lo[2], cell, nz)
        key = ((src_batch[i] * nz + cz) * ny + cy) * nx + cx
        if use_dense:
            c = np.int64(dense[key])
            if c < 0:
                c = np.int64(num_cells)
                dense[key] = c
        else:
            c = lookup_or_insert(table, key, num_cells)
        if c == num_cells:
            num_cells += 1
        src_cell[i] = c
        cell_count[c + 1] += 1
    cell_start = np.cumsum(cell_count[: num_cells + 1])
    fill = cell_start[:num_cells].copy()
    order = np.empty(m, dtype=np.int32)
    sxyz = np.empty((m, 3), dtype=np.float64)
    for i in range(m):
        s = fill[src_cell[i]]
        fill[src_cell[i]] += 1
        order[s] = i
        for a in range(3):
            sxyz[s, a] = src[i, a]

    r = np.float64(radius)
    r2 = r * r
    buf = np.empty(nsample, dtype=np.int32)
    for q in range(p):
        b = query_batch[q]
        if b >= nb:
            continue
        x = np.float64(query[q, 0])
        y = np.float64(query[q, 1])
        z = np.float64(query[q, 2])
        x0, x1 = _axis_range(x, r, lo[0], cell, nx)
        y0, y1 = _axis_range(y, r, lo[1], cell, ny)
        z0, z1 = _axis_range(z, r, lo[2], cell, nz)
        cnt = 0
        for cz in range(z0, z1 + 1):
            gz = _axis_gap(z, cz, lo[2], cell)
            for cy in range(y0, y1 + 1):
                gy = _axis_gap(y, cy, lo[1], cell)
                gzy = gz * gz + gy * gy
                if gzy >= r2:
                    continue
                row = ((b * nz + cz) * ny + cy) * nx
                for cx in range(x0, x1 + 1):
                    gx = _axis_gap(x, cx, lo[0], cell)
                    if gzy + gx * gx >= r2:
                        continue  # the whole cell is outside the ball
                    c = dense[row + cx] if use_dense else lookup(table, row + cx)
                    if c < 0:
                        continue
                    for s in range(cell_start[c], cell_start[c + 1]):
                        j = order[s]
                        if cnt == nsample and j >= buf[nsample - 1]:
                            break  # later entries of this cell have larger indices still
                        dx = sxyz[s, 0] - x
                        dy = sxyz[s, 1] - y
                        dz = sxyz[s, 2] - z
                        if dx * dx + dy * dy + dz * dz < r2:
                            # Insert j into the sorted buffer of the nsample smallest hits.
                            k = cnt if cnt < nsample else nsample - 1
                            while k > 0 and buf[k - 1] > j:
                                buf[k] = buf[k - 1]
                                k -= 1
                            buf[k] = j
                            if cnt < nsample:
                                cnt += 1
        for k in range(cnt):
            idx[q, k] = buf[k]
        if pad_with_first and cnt > 0:
            for k in range(cnt, nsample):
                idx[q, k] = buf[0]
        count[q] = cnt
    return idx, count


def _points(x: Any, name: str) -> np.ndarray:
    if is_tensor(x):
        arr = x.detach().cpu().numpy()
    elif isinstance(x, np.ndarray):
        arr = x
    else:
        raise ValueError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}")
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{name}: expected shape (N, 3) float32, got {arr.shape} {arr.dtype}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite coordinates")
    return np.ascontiguousarray(arr)


def _batch(x: Any, name: str, n: int) -> np.ndarray:
    if is_tensor(x):
        arr = x.detach().cpu().numpy()
    elif isinstance(x, np.ndarray):
        arr = x
    else:
        raise ValueError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}")
    if arr.shape != (n,) or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name}: expected shape ({n},) int, got {arr.shape} {arr.dtype}")
    if n and arr.min() < 0:
        raise ValueError(f"{name}: expected non-negative sample indices, got min {arr.min()}")
    return np.ascontiguousarray(arr, dtype=np.int64)


def ball_query_centroids(
    grid_points: ArrayLike,
    grid_batch: ArrayLike,
    centroids: ArrayLike,
    centroid_batch: ArrayLike,
    radius: float,
    nsample: int,
    pad_with_first: bool = False,
) -> Tuple[ArrayLike, ArrayLike]:
    """First `nsample` centroids (index order) of the same sample within `radius` of each query.

    grid_points (P, 3) float, grid_batch (P,) int, centroids (M, 3) float, centroid_batch (M,)
    int -> idx (P, nsample) int32 (-1 padded, or with `pad_with_first` the slots after the hits
    repeat the first hit; rows without hits stay -1), count (P,) int32; see the module docstring.
    """
    query = _points(grid_points, "grid_points")
    src = _points(centroids, "centroids")
    qb = _batch(grid_batch, "grid_batch", query.shape[0])
    sb = _batch(centroid_batch, "centroid_batch", src.shape[0])
    try:
        radius_f = float(radius)
    except (TypeError, ValueError):
        radius_f = float("nan")
    if not np.isfinite(radius_f) or radius_f < 0:
        raise ValueError(f"radius: expected a finite number >= 0, got {radius!r}")
    try:
        ns = operator.index(nsample)
    except TypeError:
        ns = 0
    if ns < 1:
        raise ValueError(f"nsample: expected an int >= 1, got {nsample!r}")
    idx, count = ball_query_kernel(
        query, qb, src, sb, np.float64(radius_f), np.int64(ns), bool(pad_with_first)
    )
    return like(idx, grid_points), like(count, grid_points)
