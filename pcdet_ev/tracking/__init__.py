"""Tracking: association of boxes between frames, box motion models, the online Kalman tracker
and the track-prior table built from it. Pure numpy on top of ``utils``: the evaluation
baselines, the training loops, the models' TRACK_FUSION / MOTION_PRIOR inputs and the live
``StreamingDetector`` all use this one implementation."""

from .association import (
    DEFAULT_MAX_DISTANCE,
    associate_boxes,
    check_pose,
    nearest_same_class,
    relative_transform,
    transform_boxes,
    wrap_angle,
    wrap_half_turn,
)
from .detections import check_detections
from .kalman import KalmanTracker, kalman_motion_prior, track_motion_rows
from .motion import extrapolate_ctrv, interpolate_boxes
from .track_prior import (
    TRACK_PRIOR_WIDTH,
    needs_track_prior,
    stage1_detections,
    track_prior_from_detections,
    track_prior_rows,
)

__all__ = [
    "DEFAULT_MAX_DISTANCE",
    "TRACK_PRIOR_WIDTH",
    "KalmanTracker",
    "associate_boxes",
    "check_detections",
    "check_pose",
    "extrapolate_ctrv",
    "interpolate_boxes",
    "kalman_motion_prior",
    "nearest_same_class",
    "needs_track_prior",
    "relative_transform",
    "stage1_detections",
    "track_motion_rows",
    "track_prior_from_detections",
    "track_prior_rows",
    "transform_boxes",
    "wrap_angle",
    "wrap_half_turn",
]
