"""pcdet_ev: Ev-3DOD (event-based 3D object detection in blind time), OpenPCDet-style, CPU-first."""

from .version import __version__

__all__ = ["__version__"]
