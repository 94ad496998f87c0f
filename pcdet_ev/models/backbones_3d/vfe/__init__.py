"""Voxel feature encoders (VFE registry): map the points of each voxel to one feature vector."""

from .mean_vfe import MeanVFE

__all__ = ["MeanVFE"]
