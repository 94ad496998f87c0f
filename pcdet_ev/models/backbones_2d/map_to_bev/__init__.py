"""Sparse or pillar features -> dense BEV maps (MAP_TO_BEV registry)."""

from .height_compression import HeightCompression
from .pointpillar_scatter import PointPillarScatter

__all__ = ["HeightCompression", "PointPillarScatter"]
