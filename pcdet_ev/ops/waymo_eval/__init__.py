"""numba kernels of the Waymo detection metric, ported from the official C++ (see each module).

- `box_iou`: 3D IoU with `iou.cc` / `polygon2d.cc` semantics and operation order.
- `hungarian`: the `hungarian.cc` solver, tie-breaking included.
- `matching`: per-frame matching and TP / FP / FN / heading-accuracy counting over score cut-offs.
`pcdet_ev.evaluation.waymo_metric` validates the annotations and turns the counts into AP / APH.
"""

from .box_iou import box_corners, iou3d_matrix
from .hungarian import hungarian
from .matching import count_frame_class, evaluate_frames, heading_accuracy, normalize_angle

__all__ = [
    "box_corners",
    "iou3d_matrix",
    "hungarian",
    "count_frame_class",
    "evaluate_frames",
    "heading_accuracy",
    "normalize_angle",
]
