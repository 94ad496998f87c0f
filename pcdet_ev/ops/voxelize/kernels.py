"""numba kernels for voxelization and voxel-point centroids (see voxel_generator.py for the API).

Single-threaded on purpose: voxelization runs inside DataLoader worker processes, where extra
threads oversubscribe the cores (and numba's OpenMP layer is not fork-safe); one thread already
beats spconv's CPU PointToVoxel several times over.

A voxel is identified by a packed key ``(z << (bx + by)) | (y << bx) | x`` with bx, by the bit
widths of the grid's x and y sizes, so coordinates decode with shifts instead of divisions.
"""

from functools import cache

import numpy as np
from numba import njit

from ..hash_table import EMPTY, lookup_or_insert, new_table, prefetch_key, table_capacity

# How many points ahead the hash probe is prefetched (measured: 8-32 all give ~20 %).
PREFETCH_AHEAD = 16
# Points whose voxel keys are computed at a time (the key buffer stays in L1).
KEY_CHUNK = 1024


def key_bits(grid_size) -> tuple:
    """Bit widths (bx, by, bz) of a grid (3,) [x, y, z] for the packed voxel key."""
    return tuple(max(int(g - 1).bit_length(), 1) for g in grid_size)


@njit(cache=True)
def voxel_keys(points, pc_min, voxel_size, grid_size, bx, by):
    """(N,) int64 packed key of each point's voxel (points (N, >=3) C-contiguous), -1 outside
    the grid (see voxel_keys_into_flat)."""
    n = points.shape[0]
    keys = np.empty(n, dtype=np.int64)
    voxel_keys_into_flat(
        points.reshape(-1), n, points.shape[1], pc_min, voxel_size, grid_size, bx, by, keys
    )
    return keys


# Kernels specialised for a (max_points, num_features) pair up to this many floats per voxel:
# with the voxel size a compile-time constant LLVM writes a voxel with a few vector stores
# instead of a loop (measured 1.5x faster in total); larger voxels use the generic kernel.
MAX_SPECIALISED_VOXEL_FLOATS = 64


def _make_points_to_voxels_kernel(fixed_points: int, fixed_features: int):
    """The voxelization kernel with max_points / the feature count fixed at compile time (> 0)
    or read from the arguments (0). Each variant gets its own qualified name, so its on-disk
    cache (index and data files) is its own: numba numbers a function's cache entries by the
    length of its index, so two processes compiling two variants of one shared index at the same
    time wrote different kernels under the same file name, and a third process then loaded the
    wrong machine code ("NRT_adapt_ndarray_to_python: descr is NULL")."""

    def kernel(
        points, pc_min, voxel_size, grid_size, max_points, max_voxels, bx, by, table_buf, keys_buf
    ):
        """points (N, C) C-contiguous float32/64 -> voxels (M, T, C), coords (M, 3) int32 zyx,
        num_points (M,) int32, M.

        spconv's order semantics: voxels in order of first appearance, each keeping its first
        T points; after max_voxels voxels exist, points of new voxels are dropped. The outputs
        are allocated for min(N, max_voxels) voxels and trimmed by the caller. table_buf (>=
        table_capacity(min(N, max_voxels)),) and keys_buf (>= KEY_CHUNK + PREFETCH_AHEAD,)
        int64 are scratch space that a VoxelGenerator reuses between calls.
        """
        n = points.shape[0]
        t_max = fixed_points if fixed_points > 0 else max_points
        c = fixed_features if fixed_features > 0 else points.shape[1]
        flat = points.reshape(-1)
        cap = min(n, max_voxels)
        table = table_buf[: table_capacity(cap)]
        table[:] = EMPTY
        voxels = np.empty((cap, t_max, c), dtype=points.dtype)
        coords = np.empty((cap, 3), dtype=np.int32)
        num_points = np.zeros(cap, dtype=np.int32)
        mask_x = (np.int64(1) << bx) - 1
        mask_y = (np.int64(1) << by) - 1
        m = 0
        # Keys are computed per chunk (plus the prefetch look-ahead) into a buffer that stays in
        # L1, instead of one (N,) array that has to travel through memory twice.
        for i0 in range(0, n, KEY_CHUNK):
            i1 = min(i0 + KEY_CHUNK, n)
            e1 = min(i1 + PREFETCH_AHEAD, n)
            keys = keys_buf[: e1 - i0]
            voxel_keys_into_flat(
                flat[i0 * c : e1 * c], e1 - i0, c, pc_min, voxel_size, grid_size, bx, by, keys
            )
            for i in range(i0, i1):
                key = keys[i - i0]
                if key < 0:
                    continue
                ahead = i - i0 + PREFETCH_AHEAD
                if ahead < e1 - i0 and keys[ahead] >= 0:
                    prefetch_key(table, keys[ahead])
                vid = lookup_or_insert(table, key, m if m < max_voxels else -1)
                if vid < 0:  # a new voxel after max_voxels was reached
                    continue
                if vid == m:
                    # a new voxel: its first point and the zero padding in one pass
                    for j in range(c):
                        voxels[m, 0, j] = flat[i * c + j]
                    for k in range(1, t_max):
                        for j in range(c):
                            voxels[m, k, j] = 0
                    coords[m, 0] = key >> (bx + by)
                    coords[m, 1] = (key >> bx) & mask_y
                    coords[m, 2] = key & mask_x
                    num_points[m] = 1
                    m += 1
                    continue
                k = num_points[vid]
                if k < t_max:
                    for j in range(c):
                        voxels[vid, k, j] = flat[i * c + j]
                    num_points[vid] = k + 1
        return voxels, coords, num_points, m

    kernel.__name__ = f"points_to_voxels_{fixed_points}x{fixed_features}"
    kernel.__qualname__ = kernel.__name__
    return njit(cache=True)(kernel)


@njit(cache=True)
def voxel_keys_into_flat(flat, n, c, pc_min, voxel_size, grid_size, bx, by, keys):
    """Writes the packed key of each of n points into keys (>= n,), -1 outside the grid.

    flat (n * c,) is the flat view of C-contiguous (n, c >= 3) float32/64 points; pc_min and
    voxel_size (3,) of the same dtype: the arithmetic runs in the points' precision, as
    spconv's, so float32 points land in exactly spconv's voxels, on voxel borders too. ``floor``
    is a truncation here because only q >= 0 is kept; NaN fails every comparison and inf the
    upper bound. Branch-free so that LLVM vectorises it.
    """
    gx = grid_size[0]
    gy = grid_size[1]
    gz = grid_size[2]
    m0, m1, m2 = pc_min[0], pc_min[1], pc_min[2]
    v0, v1, v2 = voxel_size[0], voxel_size[1], voxel_size[2]
    for i in range(n):
        q0 = (flat[c * i] - m0) / v0
        q1 = (flat[c * i + 1] - m1) / v1
        q2 = (flat[c * i + 2] - m2) / v2
        ok = (q0 >= 0) & (q0 < gx) & (q1 >= 0) & (q1 < gy) & (q2 >= 0) & (q2 < gz)
        c0 = np.int64(q0 if ok else 0)
        c1 = np.int64(q1 if ok else 0)
        c2 = np.int64(q2 if ok else 0)
        key = (c2 << (bx + by)) | (c1 << bx) | c0
        keys[i] = key if ok else -1


_generic_points_to_voxels_kernel = _make_points_to_voxels_kernel(0, 0)


@cache
def points_to_voxels_kernel_for(max_points: int, num_features: int):
    """The voxelization kernel for voxels (max_points, num_features): specialised when small."""
    if max_points * num_features <= MAX_SPECIALISED_VOXEL_FLOATS:
        return _make_points_to_voxels_kernel(int(max_points), int(num_features))
    return _generic_points_to_voxels_kernel


@njit(cache=True)
def voxel_centroids_kernel(points, batch_idx, pc_min, voxel_size, grid_size, stride, bx, by, bz):
    """Mean xyz and count of the points of every non-empty voxel at `stride`.

    points (N, >=3) float32/64 (pc_min, voxel_size of the same dtype), batch_idx (N,) int64 >= 0.
    The voxel of a point is the one points_to_voxels gives it, integer-divided by `stride`.
    Returns coords (N, 4) int32 [b, z, y, x] in order of first appearance, centroids (N, 3)
    float64, counts (N,) int32 and M, the number of rows in use.
    """
    keys = voxel_keys(points, pc_min, voxel_size, grid_size, bx, by)
    n = keys.shape[0]
    table = new_table(n)
    coords = np.empty((n, 4), dtype=np.int32)
    sums = np.zeros((n, 3), dtype=np.float64)
    counts = np.zeros(n, dtype=np.int32)
    mask_x = (np.int64(1) << bx) - 1
    mask_y = (np.int64(1) << by) - 1
    m = 0
    for i in range(n):
        key = keys[i]
        if key < 0:
            continue
        z = (key >> (bx + by)) // stride
        y = ((key >> bx) & mask_y) // stride
        x = (key & mask_x) // stride
        skey = (((batch_idx[i] << bz) | z) << (bx + by)) | (y << bx) | x
        vid = lookup_or_insert(table, skey, m)
        if vid == m:
            coords[m, 0] = batch_idx[i]
            coords[m, 1] = z
            coords[m, 2] = y
            coords[m, 3] = x
            m += 1
        counts[vid] += 1
        for j in range(3):
            sums[vid, j] += points[i, j]
    for v in range(m):
        for j in range(3):
            sums[v, j] /= counts[v]
    return coords, sums, counts, m
