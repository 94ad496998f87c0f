"""numba kernels for voxelization and voxel-point centroids (see voxel_generator.py for the API)."""

import numpy as np
from numba import njit, prange

from .hash_table import MAX_KEY, lookup_or_insert, new_table


@njit(cache=True, parallel=True)
def _voxel_keys(xyz, pc_min, voxel_size, grid_size, stride):
    """Linear key ((z * H + y) * W + x) of each point's voxel at `stride`, -1 if out of range.

    xyz (N, >=3) float32/64 with pc_min, voxel_size (3,) of the same dtype: the arithmetic runs in
    the points' precision, as spconv's (so float32 points land in exactly spconv's voxels, also on
    voxel borders). NaN/inf points fail the range test (every comparison with NaN is False) and get
    -1. The upper bound is exclusive, as in spconv. Keys use the strided grid's W and H.
    """
    n = xyz.shape[0]
    keys = np.empty(n, dtype=np.int64)
    gx = (grid_size[0] + stride - 1) // stride
    gy = (grid_size[1] + stride - 1) // stride
    for i in prange(n):
        fx = np.floor((xyz[i, 0] - pc_min[0]) / voxel_size[0])
        fy = np.floor((xyz[i, 1] - pc_min[1]) / voxel_size[1])
        fz = np.floor((xyz[i, 2] - pc_min[2]) / voxel_size[2])
        if (
            fx >= 0.0
            and fx < grid_size[0]
            and fy >= 0.0
            and fy < grid_size[1]
            and fz >= 0.0
            and fz < grid_size[2]
        ):
            cx = np.int64(fx)
            cy = np.int64(fy)
            cz = np.int64(fz)
            if stride != 1:  # integer division is slow: skip it on the voxelization path
                cx //= stride
                cy //= stride
                cz //= stride
            keys[i] = (cz * gy + cy) * gx + cx
        else:
            keys[i] = -1
    return keys


@njit(cache=True)
def _assign_voxels(keys, max_points, max_voxels):
    """Sequential pass keeping spconv's order semantics.

    Returns (slot (N,) int64: flat index voxel_id * max_points + k, or -1 if the point is dropped;
    voxel_keys (M,) int64 in order of first appearance; num_points (M,) int32).
    """
    n = keys.shape[0]
    table = new_table(min(n, max_voxels))
    slot = np.empty(n, dtype=np.int64)
    cap = min(n, max_voxels)
    voxel_keys = np.empty(cap, dtype=np.int64)
    num_points = np.zeros(cap, dtype=np.int32)
    m = 0
    for i in range(n):
        key = keys[i]
        if key < 0:
            slot[i] = -1
            continue
        vid = lookup_or_insert(table, key, m if m < max_voxels else -1)
        if vid < 0:  # a new voxel after max_voxels was reached: dropped
            slot[i] = -1
            continue
        if vid == m:
            voxel_keys[m] = key
            m += 1
        k = num_points[vid]
        if k < max_points:
            num_points[vid] = k + 1
            slot[i] = vid * max_points + k
        else:
            slot[i] = -1
    return slot, voxel_keys[:m], num_points[:m]


@njit(cache=True, parallel=True)
def _scatter_points(points, slot, voxels_flat):
    """Copies each kept point (slot >= 0) into row `slot` of voxels_flat (M * T, C)."""
    n, c = points.shape
    for i in prange(n):
        s = slot[i]
        if s >= 0:
            for j in range(c):
                voxels_flat[s, j] = points[i, j]


@njit(cache=True, parallel=True)
def _finish_voxels(voxels_flat, num_points, max_points, voxel_keys, grid_size):
    """Zeroes the unused slots of every voxel and decodes its key into coords (M, 3) [z, y, x]."""
    c = voxels_flat.shape[1]
    gx = grid_size[0]
    gy = grid_size[1]
    m = num_points.shape[0]
    coords = np.empty((m, 3), dtype=np.int32)
    for v in prange(m):
        for k in range(num_points[v], max_points):
            for j in range(c):
                voxels_flat[v * max_points + k, j] = 0
        key = voxel_keys[v]
        coords[v, 2] = key % gx
        coords[v, 1] = (key // gx) % gy
        coords[v, 0] = key // (gx * gy)
    return coords


@njit(cache=True)
def points_to_voxels_kernel(points, pc_min, voxel_size, grid_size, max_points, max_voxels):
    """points (N, C) float32/64 -> voxels (M, T, C), coords (M, 3) int32 zyx, num_points (M,)."""
    keys = _voxel_keys(points, pc_min, voxel_size, grid_size, 1)
    slot, voxel_keys, num_points = _assign_voxels(keys, max_points, max_voxels)
    m = voxel_keys.shape[0]
    c = points.shape[1]
    voxels = np.empty((m, max_points, c), dtype=points.dtype)
    flat = voxels.reshape(m * max_points, c)
    _scatter_points(points, slot, flat)
    coords = _finish_voxels(flat, num_points, max_points, voxel_keys, grid_size)
    return voxels, coords, num_points


@njit(cache=True)
def voxel_centroids_kernel(xyz, batch_idx, pc_min, voxel_size, grid_size, stride):
    """Mean xyz and count of the points of every non-empty voxel at `stride`.

    xyz (N, >=3) float32/64 (pc_min, voxel_size of the same dtype), batch_idx (N,) int64 >= 0.
    Returns keys (M,) int64 in order of first appearance (batch-major: b * cells + key), the
    centroids (M, 3) float64, counts (M,) int32, and the number of cells per batch.
    """
    keys = _voxel_keys(xyz, pc_min, voxel_size, grid_size, stride)
    n = keys.shape[0]
    cells = (
        ((grid_size[0] + stride - 1) // stride)
        * ((grid_size[1] + stride - 1) // stride)
        * ((grid_size[2] + stride - 1) // stride)
    )
    table = new_table(n)
    out_keys = np.empty(n, dtype=np.int64)
    sums = np.zeros((n, 3), dtype=np.float64)
    counts = np.zeros(n, dtype=np.int32)
    m = 0
    for i in range(n):
        key = keys[i]
        if key < 0:
            continue
        key = batch_idx[i] * cells + key
        vid = lookup_or_insert(table, key, m)
        if vid == m:
            out_keys[m] = key
            m += 1
        counts[vid] += 1
        sums[vid, 0] += xyz[i, 0]
        sums[vid, 1] += xyz[i, 1]
        sums[vid, 2] += xyz[i, 2]
    for v in range(m):
        sums[v, 0] /= counts[v]
        sums[v, 1] /= counts[v]
        sums[v, 2] /= counts[v]
    return out_keys[:m], sums[:m], counts[:m], cells


def max_key_for(grid_size: np.ndarray, stride: int, num_batches: int) -> int:
    """Largest linear key the kernels can produce; must stay below hash_table.MAX_KEY."""
    g = [(int(s) + stride - 1) // stride for s in grid_size]
    return num_batches * g[0] * g[1] * g[2]


__all__ = ["points_to_voxels_kernel", "voxel_centroids_kernel", "max_key_for", "MAX_KEY"]
