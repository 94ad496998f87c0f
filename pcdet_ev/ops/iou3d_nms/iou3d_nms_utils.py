"""Rotated BEV / 3D IoU and NMS on the CPU (numba), a drop-in for OpenPCDet's `iou3d_nms_utils`.

Boxes are `[x, y, z, dx, dy, dz, heading]` (LiDAR frame, z = geometric centre, heading
counter-clockwise from +x towards +y, dx along the heading); columns beyond 7 are ignored. Every
function takes numpy arrays or torch tensors and returns the kind of its first box argument (torch
results on that tensor's device). IoU outputs are float64 if either input is float64, else
float32; the computation is always float64.

Semantics and numerics:
- BEV intersection: box b is expressed in box a's frame (a's centre at the origin, its axes along
  a's heading), so far-away boxes lose no precision and a becomes an axis-aligned rectangle; b's
  corner quad is clipped by a's 4 half-planes (Sutherland-Hodgman, a point on an edge counts as
  inside) and the area is the shoelace formula. A centre distance above the sum of the two
  half-diagonals is rejected first (exactly: such boxes cannot overlap).
- Touching edges or corners give a zero-area polygon, so IoU 0. Identical boxes give 1 within
  rounding (~1e-15), a square vs. its 90-degree rotation 1, heading +pi vs. -pi the same box,
  containment area_small / area_big. The intersection is clamped to min(area_a, area_b) and the
  IoU to [0, 1].
- Degenerate boxes: dx <= 0, dy <= 0 or dx * dy <= 1e-20 m^2 (for 3D also dz <= 0 or volume <=
  1e-30 m^3) have IoU and overlap 0 with everything, never NaN. Tiny real boxes (1 mm) are exact.
- 3D IoU = inter_bev * h / (vol_a + vol_b - inter_bev * h), h = max(0, min(top) - max(bottom)).
- IoU(a, b) and IoU(b, a) agree to rounding (~1e-15), not bit for bit: the clip is asymmetric.
- NMS: stable sort by descending score (ties: lower index first), truncate to `pre_maxsize`, then
  greedy: keep the next unsuppressed box, suppress every later box whose IoU with it is > thresh
  (strict), stop after `post_max_size` kept boxes. Kept indices refer to the original arrays, in
  score order. The kept box is argument `a` of the same float64 routine as `boxes_iou_bev`, so a
  decision equals `boxes_iou_bev(boxes, boxes)[kept, j] > thresh` in float64. Degenerate boxes
  have IoU 0 with everything, so they are always kept (within pre/post limits), suppressing nothing.
- `nms_normal` uses the axis-aligned BEV IoU of x +- dx/2, y +- dy/2 (heading ignored), as
  OpenPCDet's `nms_normal_gpu`.
- Bad input raises ValueError naming the argument: not 2-D, fewer than 7 columns, non-finite box
  values (in the first 7 columns), scores not (N,) or NaN, NaN thresh, negative sizes.
"""

from __future__ import annotations

import operator
from typing import Any, Optional, Tuple

import numpy as np
import torch

from pcdet_ev.utils.array_utils import ArrayLike, as_numpy, float_dtype, like

from . import iou3d_nms_kernels as kernels

__all__ = [
    "boxes_iou_bev",
    "boxes_overlap_bev",
    "boxes_iou3d",
    "boxes_iou3d_gpu",
    "boxes_bev_iou_cpu",
    "nms_rotated",
    "nms_normal",
    "nms_gpu",
    "nms_normal_gpu",
]


def _prepare_boxes(boxes: Any, name: str) -> Tuple[np.ndarray, np.ndarray]:
    """Returns (the input as numpy, its first 7 columns as C-contiguous float64) after checks."""
    arr = as_numpy(boxes, name, ndim=2, min_cols=7)
    b7 = np.ascontiguousarray(arr[:, :7], dtype=np.float64)
    if not np.isfinite(b7).all():
        bad = int(np.argwhere(~np.isfinite(b7))[0, 0])
        raise ValueError(f"{name}: box values must be finite, row {bad} is {b7[bad].tolist()}")
    return arr, b7


def _pairwise(boxes_a: ArrayLike, boxes_b: ArrayLike, mode: int) -> ArrayLike:
    arr_a, a7 = _prepare_boxes(boxes_a, "boxes_a")
    arr_b, b7 = _prepare_boxes(boxes_b, "boxes_b")
    out_dtype = float_dtype(arr_a, arr_b)
    if a7.shape[0] == 0 or b7.shape[0] == 0:
        result = np.zeros((a7.shape[0], b7.shape[0]), dtype=out_dtype)
    else:
        result = kernels.pairwise_kernel(a7, b7, mode).astype(out_dtype, copy=False)
    return like(result, boxes_a)


def boxes_iou_bev(boxes_a: ArrayLike, boxes_b: ArrayLike) -> ArrayLike:
    """Rotated BEV IoU: boxes_a (N, 7+), boxes_b (M, 7+) float -> (N, M) float32/float64."""
    return _pairwise(boxes_a, boxes_b, kernels.MODE_IOU_BEV)


def boxes_overlap_bev(boxes_a: ArrayLike, boxes_b: ArrayLike) -> ArrayLike:
    """Rotated BEV intersection area (m^2): boxes_a (N, 7+), boxes_b (M, 7+) -> (N, M) float."""
    return _pairwise(boxes_a, boxes_b, kernels.MODE_OVERLAP)


def boxes_iou3d(boxes_a: ArrayLike, boxes_b: ArrayLike) -> ArrayLike:
    """Rotated 3D IoU: boxes_a (N, 7+), boxes_b (M, 7+) float -> (N, M) float32/float64."""
    return _pairwise(boxes_a, boxes_b, kernels.MODE_IOU_3D)


# OpenPCDet names, so code written against pcdet.ops.iou3d_nms.iou3d_nms_utils runs unchanged.
boxes_iou3d_gpu = boxes_iou3d
boxes_bev_iou_cpu = boxes_iou_bev


def _as_size(value: Any, name: str) -> Optional[int]:
    if value is None:
        return None
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    try:
        size = operator.index(value)
    except TypeError as err:
        raise ValueError(f"{name}: expected None or a non-negative int, got {value!r}") from err
    if size < 0:
        raise ValueError(f"{name}: expected None or a non-negative int, got {size}")
    return size


def _nms(
    boxes: ArrayLike,
    scores: ArrayLike,
    thresh: float,
    pre_maxsize: Optional[int],
    post_max_size: Optional[int],
    rotated: bool,
) -> ArrayLike:
    _, b7 = _prepare_boxes(boxes, "boxes")
    s = as_numpy(scores, "scores").astype(np.float64, copy=False)
    if s.shape != (b7.shape[0],):
        raise ValueError(
            f"scores: expected shape ({b7.shape[0]},) to match boxes, got {tuple(s.shape)}"
        )
    if np.isnan(s).any():
        raise ValueError("scores: NaN scores have no order")
    thresh = float(thresh)
    if not 0.0 <= thresh <= 1.0:  # an IoU threshold; NaN fails too
        raise ValueError(f"thresh: expected an IoU threshold in [0, 1], got {thresh}")
    pre = _as_size(pre_maxsize, "pre_maxsize")
    post = _as_size(post_max_size, "post_max_size")
    # Stable sort of -score: equal scores keep the lower index first.
    order = np.argsort(-s, kind="stable")
    if pre is not None:
        order = order[:pre]
    if order.shape[0] == 0 or post == 0:
        keep = np.zeros(0, dtype=np.int64)
    else:
        sorted_boxes = np.ascontiguousarray(b7[order])
        max_keep = -1 if post is None else post
        pos = kernels.nms_kernel(sorted_boxes, thresh, max_keep, rotated)
        keep = order[pos].astype(np.int64, copy=False)
    return like(keep, boxes)


def nms_rotated(
    boxes: ArrayLike,
    scores: ArrayLike,
    thresh: float,
    pre_maxsize: Optional[int] = None,
    post_max_size: Optional[int] = None,
) -> ArrayLike:
    """Rotated-BEV greedy NMS: boxes (N, 7+), scores (N,) -> kept indices (K,) int64, by score."""
    return _nms(boxes, scores, thresh, pre_maxsize, post_max_size, rotated=True)


def nms_normal(
    boxes: ArrayLike,
    scores: ArrayLike,
    thresh: float,
    pre_maxsize: Optional[int] = None,
    post_max_size: Optional[int] = None,
) -> ArrayLike:
    """Axis-aligned-BEV greedy NMS: boxes (N, 7+), scores (N,) -> kept indices (K,) int64."""
    return _nms(boxes, scores, thresh, pre_maxsize, post_max_size, rotated=False)


def nms_gpu(
    boxes: ArrayLike, scores: ArrayLike, thresh: float, pre_maxsize: Optional[int] = None, **kwargs
) -> Tuple[ArrayLike, None]:
    """OpenPCDet signature: boxes (N, 7+), scores (N,) -> (keep (K,) int64, None).

    Extra keyword arguments (OpenPCDet passes its whole NMS_CONFIG: NMS_TYPE, NMS_THRESH, ...) are
    ignored, except a lower-case `post_max_size`.
    """
    keep = nms_rotated(boxes, scores, thresh, pre_maxsize, kwargs.get("post_max_size"))
    return keep, None


def nms_normal_gpu(
    boxes: ArrayLike, scores: ArrayLike, thresh: float, pre_maxsize: Optional[int] = None, **kwargs
) -> Tuple[ArrayLike, None]:
    """OpenPCDet signature, axis-aligned IoU: boxes (N, 7+), scores (N,) -> (keep (K,), None)."""
    keep = nms_normal(boxes, scores, thresh, pre_maxsize, kwargs.get("post_max_size"))
    return keep, None
