"""Voxelization (spconv PointToVoxel semantics) and voxel-point centroids, without a dense grid.

Semantics, kept identical to spconv 2.x's CPU ``PointToVoxel`` so that OpenPCDet data pipelines
give the same voxels:
- voxel of a point: ``floor((p - pc_min) / voxel_size)`` per axis, computed in the points' dtype
  (float32 points: float32 arithmetic, exactly spconv's voxels on voxel borders too); a point
  is inside when ``0 <= c < grid_size`` (upper bound exclusive), with
  ``grid_size = round((pc_max - pc_min) / voxel_size)``; NaN / inf points are dropped;
- voxels come in order of first appearance; each keeps its first ``max_points_per_voxel`` points
  in input order (the rest of the voxel is zero-filled); once ``max_voxels`` voxels exist, points
  of new voxels are dropped while points of existing voxels are still added.

Memory is O(N): a hash table of the occupied voxels replaces spconv's dense table of the whole
grid (about 362 MB for the Ev-Waymo range at 0.1 x 0.1 x 0.15 m). The kernels are
single-threaded (see kernels.py): they are meant for DataLoader workers.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import numpy as np

from ...utils.array_utils import ArrayLike, as_float_vector, as_numpy, like
from ..hash_table import KEY_BITS, table_capacity
from .kernels import (
    KEY_CHUNK,
    PREFETCH_AHEAD,
    key_bits,
    points_to_voxels_kernel_for,
    voxel_centroids_kernel,
)


def compute_grid_size(
    voxel_size: Sequence[float], point_cloud_range: Sequence[float]
) -> np.ndarray:
    """(3,) int64 grid size in x, y, z order, ``round((max - min) / voxel_size)`` as OpenPCDet."""
    vs = as_float_vector(voxel_size, "voxel_size", 3)
    pcr = as_float_vector(point_cloud_range, "point_cloud_range", 6)
    if np.any(vs <= 0):
        raise ValueError(f"voxel_size: expected 3 positive values, got {vs.tolist()}")
    if np.any(pcr[3:] <= pcr[:3]):
        raise ValueError(
            "point_cloud_range: expected [x_min, y_min, z_min, x_max, y_max, z_max] with "
            f"max > min, got {pcr.tolist()}"
        )
    grid = np.round((pcr[3:] - pcr[:3]) / vs).astype(np.int64)
    if np.any(grid < 1):
        raise ValueError(f"point_cloud_range / voxel_size give an empty grid {grid.tolist()}")
    return grid


def _check_points(points: ArrayLike, name: str = "points") -> np.ndarray:
    arr = as_numpy(points, name)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{name}: expected shape (N, 3 + C), got {tuple(arr.shape)}")
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float32)
    return arr


class _Scratch:
    """Hash table and key buffers reused across calls (what a VoxelGenerator keeps)."""

    def __init__(self) -> None:
        self.table = np.empty(0, dtype=np.int64)
        self.keys = np.empty(KEY_CHUNK + PREFETCH_AHEAD, dtype=np.int64)

    def get(self, num_points: int, max_voxels: int) -> Tuple[np.ndarray, np.ndarray]:
        need = int(table_capacity(min(num_points, max_voxels)))
        if self.table.shape[0] < need:
            self.table = np.empty(need, dtype=np.int64)
        return self.table, self.keys


def points_to_voxels(
    points: ArrayLike,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    max_points_per_voxel: int,
    max_voxels: int,
    _scratch: Optional[_Scratch] = None,
) -> Tuple[ArrayLike, ArrayLike, ArrayLike]:
    """Groups points (N, 3 + C) float32/64 into voxels.

    Returns ``voxels (M, T, C)`` of the points' dtype, ``coords (M, 3)`` int32 ``[z, y, x]`` and
    ``num_points (M,)`` int32, numpy or torch as the input; M <= max_voxels and
    T = max_points_per_voxel.
    """
    pts = _check_points(points)
    if int(max_points_per_voxel) < 1 or int(max_voxels) < 0:
        raise ValueError(
            f"max_points_per_voxel must be >= 1 and max_voxels >= 0, got "
            f"{max_points_per_voxel} and {max_voxels}"
        )
    grid = compute_grid_size(voxel_size, point_cloud_range)
    bx, by, _ = _checked_key_bits(grid, 0)
    if pts.shape[1] > 3 and pts.shape[0]:
        # a point with a NaN / inf feature is dropped as one with a NaN coordinate is, so no
        # non-finite value reaches a voxel (and the VFE's mean)
        finite = np.isfinite(pts[:, 3:]).all(axis=1)
        if not finite.all():
            pts = pts[finite]
    vs = np.asarray(voxel_size, dtype=pts.dtype)
    pc_min = np.asarray(point_cloud_range, dtype=pts.dtype)[:3]
    table_buf, keys_buf = (_scratch or _Scratch()).get(pts.shape[0], int(max_voxels))
    kernel = points_to_voxels_kernel_for(int(max_points_per_voxel), pts.shape[1])
    voxels, coords, num_points, m = kernel(
        np.ascontiguousarray(pts),
        pc_min,
        vs,
        grid,
        np.int64(max_points_per_voxel),
        np.int64(max_voxels),
        bx,
        by,
        table_buf,
        keys_buf,
    )
    voxels, coords, num_points = _trim(m, voxels, coords, num_points)
    return like(voxels, points), like(coords, points), like(num_points, points)


def _checked_key_bits(grid: np.ndarray, batch_bits: int) -> tuple:
    bits = key_bits(grid)
    if sum(bits) + batch_bits > KEY_BITS:
        raise ValueError(
            f"grid {grid.tolist()} needs {sum(bits) + batch_bits} key bits, more than the voxel "
            f"hash holds ({KEY_BITS}): use larger voxels or a smaller point_cloud_range"
        )
    return tuple(np.int64(b) for b in bits)


def _trim(m: int, *arrays: np.ndarray) -> tuple:
    """The first m rows; copied when that frees most of the buffer the kernel allocated."""
    cap = arrays[0].shape[0]
    if 2 * m < cap:
        return tuple(a[:m].copy() for a in arrays)
    return tuple(a[:m] for a in arrays)


class VoxelGenerator:
    """Reusable voxelizer with fixed settings; ``generate(points)`` -> (voxels, coords, num_points).

    The constructor mirrors spconv 1.x ``VoxelGenerator`` / OpenPCDet ``VoxelGeneratorWrapper``;
    ``grid_size`` is (3,) int64 in x, y, z order. Coordinates are ``[z, y, x]`` int32. It keeps
    its hash table between calls (like spconv's buffers), so one generator per thread; the
    returned arrays are always new.
    """

    def __init__(
        self,
        voxel_size: Sequence[float],
        point_cloud_range: Sequence[float],
        max_num_points: int,
        max_voxels: int,
        num_point_features: Optional[int] = None,
    ) -> None:
        self.grid_size = compute_grid_size(voxel_size, point_cloud_range)
        self.voxel_size = np.asarray(voxel_size, dtype=np.float64)
        self.point_cloud_range = np.asarray(point_cloud_range, dtype=np.float64)
        self.max_num_points = int(max_num_points)
        self.max_voxels = int(max_voxels)
        self.num_point_features = num_point_features
        self._scratch = _Scratch()

    def generate(self, points: ArrayLike) -> Tuple[ArrayLike, ArrayLike, ArrayLike]:
        """points (N, 3 + C) -> voxels (M, T, C), coords (M, 3) int32 [z,y,x], num_points (M,)."""
        if self.num_point_features is not None:
            c = points.shape[1] if getattr(points, "ndim", 0) == 2 else None
            if c != self.num_point_features:
                raise ValueError(
                    f"points: expected {self.num_point_features} features per point, got shape "
                    f"{tuple(points.shape)}"
                )
        return points_to_voxels(
            points,
            self.voxel_size,
            self.point_cloud_range,
            self.max_num_points,
            self.max_voxels,
            _scratch=self._scratch,
        )

    __call__ = generate

    def __repr__(self) -> str:
        return (
            f"VoxelGenerator(voxel_size={self.voxel_size.tolist()}, "
            f"point_cloud_range={self.point_cloud_range.tolist()}, "
            f"max_num_points={self.max_num_points}, max_voxels={self.max_voxels}, "
            f"grid_size={self.grid_size.tolist()})"
        )


def voxel_point_centroids(
    points: ArrayLike,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    stride: int = 1,
    batch_idx: Optional[ArrayLike] = None,
) -> Tuple[ArrayLike, ArrayLike, ArrayLike]:
    """Mean of the raw points in every non-empty voxel at `stride` (V3D-EF's voxel-point centroids).

    points (N, 3 + C) float; batch_idx (N,) int in [0, B) or None (one sample). A point's voxel at
    stride s is ``floor((p - pc_min) / voxel_size) // s`` (OpenPCDet's level mapping for a sparse
    backbone level of stride s), the voxel computed exactly as ``points_to_voxels`` does.
    Returns ``coords (M, 4)`` int32 ``[b, z, y, x]`` at that stride in order of first appearance,
    ``centroids (M, 3)`` (float64 for float64 points, else float32; accumulated in float64) and
    ``counts (M,)`` int32, numpy or torch as `points`.
    """
    pts = _check_points(points)
    if int(stride) < 1:
        raise ValueError(f"stride: expected an integer >= 1, got {stride}")
    stride = int(stride)
    grid = compute_grid_size(voxel_size, point_cloud_range)
    if batch_idx is None:
        bidx = np.zeros(pts.shape[0], dtype=np.int64)
    else:
        bidx = as_numpy(batch_idx, "batch_idx", ndim=1)
        if bidx.shape[0] != pts.shape[0]:
            raise ValueError(
                f"batch_idx: expected {pts.shape[0]} entries (one per point), got {bidx.shape[0]}"
            )
        if bidx.size and (
            not np.all(np.isfinite(bidx)) or bidx.min() < 0 or np.any(bidx != np.floor(bidx))
        ):
            raise ValueError("batch_idx: expected non-negative integers (the sample of each point)")
        bidx = bidx.astype(np.int64)
    num_batches = int(bidx.max()) + 1 if bidx.size else 1
    bx, by, bz = _checked_key_bits(grid, max(num_batches - 1, 0).bit_length())
    coords, centroids, counts, m = voxel_centroids_kernel(
        np.ascontiguousarray(pts),
        bidx,
        np.asarray(point_cloud_range, dtype=pts.dtype)[:3],
        np.asarray(voxel_size, dtype=pts.dtype),
        grid,
        np.int64(stride),
        bx,
        by,
        bz,
    )
    coords, centroids, counts = _trim(m, coords, centroids, counts)
    out_dtype = np.float64 if pts.dtype == np.float64 else np.float32
    return (
        like(coords, points),
        like(centroids.astype(out_dtype, copy=False), points),
        like(counts, points),
    )
