"""Sparse or pillar features -> dense BEV maps (MAP_TO_BEV registry)."""

from .height_compression import HeightCompression

__all__ = ["HeightCompression"]
