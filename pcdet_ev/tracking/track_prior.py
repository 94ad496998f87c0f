"""The track-prior table of a MOTION_PRIOR / TRACK_FUSION model: per active frame, every
stage-1 detection's Kalman track motion (``kalman.kalman_motion_prior``, online: the past frames
of the sequence only).

A table is ``{frame_id: (K, 10) float32 [x, y, z, vx, vy, vz, yaw_rate, confirmed, label,
hits]}``: the detection's centre, its track's velocity in m per period and yaw rate in rad per
period in that frame's LiDAR frame, confirmed 1 for a track of >= 2 updates, the 1-based label,
the track's number of updates (0 for a tentative track). ``track_prior_from_detections`` builds
it from a split's stage-1 detections; ``training.track_prior`` runs stage 1 over a split and
caches it, ``StreamingDetector`` builds the rows of each live frame.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Sequence

import numpy as np
import torch

from ..utils.common_utils import unwrap_model
from .detections import Detections
from .kalman import kalman_motion_prior

__all__ = [
    "TRACK_PRIOR_WIDTH",
    "needs_track_prior",
    "stage1_detections",
    "track_prior_from_detections",
    "track_prior_rows",
]

TRACK_PRIOR_WIDTH = 10


def track_prior_rows(boxes: np.ndarray, labels: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """A frame's prior rows (K, 10) float32 from its detections boxes (K, 7 + C), labels (K,)
    1-based and their track motion (K, 6) (kalman.track_motion_rows)."""
    motion = np.asarray(motion)
    rows = np.zeros((len(labels), TRACK_PRIOR_WIDTH), dtype=np.float32)
    rows[:, 0:3] = np.asarray(boxes)[:, 0:3]
    rows[:, 3:8] = motion[:, 0:5]
    rows[:, 8] = labels
    rows[:, 9] = motion[:, 5]
    return rows


def track_prior_from_detections(
    infos: Sequence[Mapping[str, Any]], detections: Detections
) -> Dict[str, np.ndarray]:
    """The table (module docstring) of the frames `detections` has ({frame_id: {boxes_lidar
    (K, 7), label (K,) 1-based, name, score}}), the tracker walked over `infos`' sequences."""
    prior = kalman_motion_prior(infos, detections)
    return {
        frame_id: track_prior_rows(det["boxes_lidar"], det["label"], prior[frame_id])
        for frame_id, det in detections.items()
    }


def needs_track_prior(model: torch.nn.Module, training: bool = False) -> bool:
    """True for a detector whose blind-time head has MOTION_PRIOR, or, outside training, one
    with TRACK_FUSION (a test-time blend: its training does not read the table)."""
    net = unwrap_model(model)
    head = getattr(net, "event_roi_head", None)
    if bool(getattr(head, "motion_prior", False)):
        return True
    return not training and getattr(net, "track_fusion", None) is not None


def stage1_detections(
    pred: Mapping[str, torch.Tensor], class_names: Sequence[str]
) -> Dict[str, np.ndarray]:
    """One sample's stage-1 pred_dict -> {name (K,), score (K,), boxes_lidar (K, 7) float64,
    label (K,) int64 1-based}: the detections the tracker takes."""
    labels = pred["pred_labels"].cpu().numpy().astype(np.int64)
    return {
        "name": np.array([class_names[k - 1] for k in labels], dtype=str),
        "score": pred["pred_scores"].cpu().numpy().astype(np.float64),
        "boxes_lidar": pred["pred_boxes"][:, :7].cpu().numpy().astype(np.float64),
        "label": labels,
    }
