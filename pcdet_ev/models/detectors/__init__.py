"""Detectors (DETECTOR registry): wire the modules of MODEL, compute nothing themselves."""

from .centerpoint import CenterPoint
from .detector3d_template import Detector3DTemplate
from .ev3dod import Ev3DOD

__all__ = ["CenterPoint", "Detector3DTemplate", "Ev3DOD"]
