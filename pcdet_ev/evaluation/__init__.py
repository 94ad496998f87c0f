"""Evaluation: Waymo AP/APH (L1/L2) without TensorFlow, the 100 FPS blind-time protocol, the
baselines computed from active-time detections, and the reports (see docs/EVALUATION.md)."""

from .baselines import (
    BASELINES,
    gt_detections,
    offline_box_interp,
    online_const_velocity,
    online_hold,
    oracle_sensor,
)
from .blind_time import BLIND_TIMES, evaluate_blind_time, frame_id_of
from .reports import format_results_table, plot_ap_vs_time, write_metrics_json
from .waymo_metric import compute_waymo_measurements, compute_waymo_metrics

__all__ = [
    "BASELINES",
    "BLIND_TIMES",
    "compute_waymo_measurements",
    "compute_waymo_metrics",
    "evaluate_blind_time",
    "format_results_table",
    "frame_id_of",
    "gt_detections",
    "offline_box_interp",
    "online_const_velocity",
    "online_hold",
    "oracle_sensor",
    "plot_ap_vs_time",
    "write_metrics_json",
]
