"""Voxel feature encoders (VFE registry): map the points of each voxel to one feature vector."""

from .dynamic_vfe import DynamicMeanVFE, DynamicPillarVFE
from .mean_vfe import MeanVFE
from .pillar_vfe import PFNLayer, PillarVFE

__all__ = ["DynamicMeanVFE", "DynamicPillarVFE", "MeanVFE", "PFNLayer", "PillarVFE"]
