"""Ev-Waymo loader (official layout; the synthetic data uses the same)."""

from .ev_waymo_dataset import EvWaymoDataset, read_png

__all__ = ["EvWaymoDataset", "read_png"]
