"""Implementations register themselves on import (see pcdet_ev.registry)."""

from . import dsec3dod, ev_waymo
from .dataloader import build_dataloader
from .dataset import DatasetTemplate
from .dsec3dod import DSEC3DODDataset
from .ev_waymo import EvWaymoDataset

__all__ = [
    "DSEC3DODDataset",
    "DatasetTemplate",
    "EvWaymoDataset",
    "build_dataloader",
    "dsec3dod",
    "ev_waymo",
]
