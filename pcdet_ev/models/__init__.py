"""Implementations register themselves on import (see pcdet_ev.registry)."""

from . import backbones_2d, backbones_3d, backbones_image, dense_heads, detectors, roi_heads
from .backbones_2d import map_to_bev
from .backbones_3d import vfe
from .builder import build_network, default_device, load_data_to_gpu

__all__ = [
    "build_network",
    "default_device",
    "load_data_to_gpu",
    "backbones_2d",
    "backbones_3d",
    "backbones_image",
    "dense_heads",
    "detectors",
    "map_to_bev",
    "roi_heads",
    "vfe",
]
