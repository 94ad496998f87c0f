"""BEV (2D) backbones and the map-to-BEV modules that feed them."""

from . import map_to_bev

__all__ = ["map_to_bev"]
