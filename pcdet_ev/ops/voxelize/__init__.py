"""Voxelization ops: ``points_to_voxels``, ``VoxelGenerator``, ``voxel_point_centroids``."""

from .voxel_generator import (
    VoxelGenerator,
    compute_grid_size,
    points_to_voxels,
    voxel_point_centroids,
)

__all__ = ["VoxelGenerator", "compute_grid_size", "points_to_voxels", "voxel_point_centroids"]
