"""BEV (2D) backbones and the map-to-BEV modules that feed them."""

from . import map_to_bev
from .base_bev_backbone import BaseBEVBackbone

__all__ = ["BaseBEVBackbone", "map_to_bev"]
