"""Implementations register themselves on import (see pcdet_ev.registry)."""

from . import backbones_2d, backbones_3d
from .backbones_2d import map_to_bev
from .backbones_3d import vfe

__all__ = ["backbones_2d", "backbones_3d", "map_to_bev", "vfe"]
