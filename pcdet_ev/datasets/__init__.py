"""Implementations register themselves on import (see pcdet_ev.registry)."""

from . import ev_waymo
from .dataset import DatasetTemplate
from .ev_waymo import EvWaymoDataset

__all__ = ["DatasetTemplate", "EvWaymoDataset", "ev_waymo"]
