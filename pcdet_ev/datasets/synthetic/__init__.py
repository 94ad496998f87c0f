"""Synthetic Ev-Waymo generator: scenes and kinematics, ray casting, LiDAR (camera, events and
the writer live in their own modules)."""

from .kinematics import CLASS_LIMITS, MotionLimits, Trajectory, sample_trajectory
from .lidar import LidarConfig, beam_directions, count_points_in_boxes, simulate_sweep
from .raycast import HIT_GROUND, HIT_NOTHING, RayHits, cast_rays
from .scene import CLASS_NAMES, Actor, RoadSpec, Scene, make_scene

__all__ = [
    "CLASS_LIMITS",
    "CLASS_NAMES",
    "HIT_GROUND",
    "HIT_NOTHING",
    "Actor",
    "LidarConfig",
    "MotionLimits",
    "RayHits",
    "RoadSpec",
    "Scene",
    "Trajectory",
    "beam_directions",
    "cast_rays",
    "count_points_in_boxes",
    "make_scene",
    "sample_trajectory",
    "simulate_sweep",
]
