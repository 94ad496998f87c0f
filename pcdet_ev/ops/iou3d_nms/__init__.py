"""Rotated BEV / 3D IoU and NMS (numba); `iou3d_nms_utils` mirrors OpenPCDet's module."""

from . import iou3d_nms_utils
from .iou3d_nms_utils import (
    boxes_bev_iou_cpu,
    boxes_iou3d,
    boxes_iou3d_gpu,
    boxes_iou_bev,
    boxes_overlap_bev,
    nms_gpu,
    nms_normal,
    nms_normal_gpu,
    nms_rotated,
)

__all__ = [
    "iou3d_nms_utils",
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
