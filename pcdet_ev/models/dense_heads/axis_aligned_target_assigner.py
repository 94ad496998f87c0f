"""Anchor targets by axis-aligned BEV IoU (OpenPCDet's ``AxisAlignedTargetAssigner``).

Per sample and per anchor class (only the GT boxes of that class are seen by its anchors):
- the IoU is the "nearest BEV" one: each box is turned to the axis it is closest to (its BEV
  sizes swapped when |heading| wrapped to [0, pi/2] is >= pi/4) and the axis-aligned IoU taken;
- an anchor whose best IoU is >= the class's matched threshold is positive (its best GT's
  class, 1-based into CLASS_NAMES), below the unmatched threshold negative (0), between them
  ignored (-1);
- every anchor reaching some GT's best IoU (ties included; a GT overlapping no anchor forces
  none) is positive whatever its IoU, labelled with its own best GT;
- positives get the residual code of their best GT (``ResidualCoder``) and regression weight 1.
Without GT every anchor is negative. ``POS_FRACTION`` sampling is not supported (OpenPCDet's
Waymo configs turn it off with -1).
"""

from __future__ import annotations

from typing import Dict, List, Sequence

import numpy as np
import torch

from ...utils.box_coder_utils import ResidualCoder
from ...utils.common_utils import limit_period

__all__ = ["assign_anchor_targets", "nearest_bev_iou"]


def _aligned_bev(boxes: torch.Tensor) -> torch.Tensor:
    """boxes (N, 7+) -> (N, 4) [x0, y0, x1, y1] of each box turned to its nearest axis."""
    rot = torch.abs(limit_period(boxes[:, 6], 0.5, np.pi))
    swap = (rot >= np.pi / 4)[:, None]
    size = torch.where(swap, boxes[:, [4, 3]], boxes[:, [3, 4]])
    return torch.cat([boxes[:, 0:2] - size / 2, boxes[:, 0:2] + size / 2], dim=1)


def nearest_bev_iou(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """(N, M) float IoU of boxes_a (N, 7+) and boxes_b (M, 7+) turned to their nearest axes."""
    a, b = _aligned_bev(boxes_a), _aligned_bev(boxes_b)
    lo = torch.maximum(a[:, None, :2], b[None, :, :2])
    hi = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = torch.clamp_min(hi - lo, 0).prod(dim=-1)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / torch.clamp_min(area_a[:, None] + area_b[None, :] - inter, 1e-6)


def _assign_one_class(
    anchors: torch.Tensor,
    gt_boxes: torch.Tensor,
    gt_classes: torch.Tensor,
    matched: float,
    unmatched: float,
    coder: ResidualCoder,
) -> Dict[str, torch.Tensor]:
    """anchors (A, 7), gt_boxes (G, 7+), gt_classes (G,) int -> labels (A,) int32, box codes
    (A, code_size), reg weights (A,)."""
    n = anchors.shape[0]
    labels = torch.full((n,), -1, dtype=torch.int32)
    codes = anchors.new_zeros((n, coder.code_size))
    if gt_boxes.shape[0] == 0 or n == 0:
        labels[:] = 0
        return {"labels": labels, "codes": codes, "weights": anchors.new_zeros(n)}
    iou = nearest_bev_iou(anchors[:, :7], gt_boxes[:, :7])
    best_iou, best_gt = iou.max(dim=1)
    gt_best = iou.max(dim=0).values
    gt_best = torch.where(gt_best == 0, torch.full_like(gt_best, -1.0), gt_best)
    forced = torch.nonzero(iou == gt_best[None, :], as_tuple=False)[:, 0]
    labels[best_iou < unmatched] = 0
    positive = best_iou >= matched
    labels[positive] = gt_classes[best_gt[positive]].to(torch.int32)
    labels[forced] = gt_classes[best_gt[forced]].to(torch.int32)
    fg = labels > 0
    codes[fg] = coder.encode_torch(gt_boxes[best_gt[fg], : coder.code_size], anchors[fg])
    return {"labels": labels, "codes": codes, "weights": fg.to(anchors.dtype)}


def assign_anchor_targets(
    anchors_per_class: List[torch.Tensor],
    gt_boxes: torch.Tensor,
    class_names: Sequence[str],
    anchor_class_names: Sequence[str],
    thresholds: Sequence[tuple],
    coder: ResidualCoder,
) -> Dict[str, torch.Tensor]:
    """Targets of anchors_per_class (each (1, H, W, S, R, 7), one per anchor class
    anchor_class_names[i], (matched, unmatched) thresholds[i]) for gt_boxes (B, G, 8) (class
    last, 1-based into class_names; all-zero rows pad) -> box_cls_labels (B, N) int32,
    box_reg_targets (B, N, code_size), reg_weights (B, N), N over the anchors in the head's
    order (see ``anchor_generator``)."""
    batch = gt_boxes.shape[0]
    labels, codes, weights = [], [], []
    for b in range(batch):
        boxes = gt_boxes[b]
        keep = boxes[:, :7].abs().sum(dim=1) > 0
        boxes = boxes[keep]
        cls = boxes[:, -1].long()
        per_class = []
        for anchors, name, (matched, unmatched) in zip(
            anchors_per_class, anchor_class_names, thresholds
        ):
            mine = cls == list(class_names).index(name) + 1
            flat = anchors.reshape(-1, anchors.shape[-1])
            out = _assign_one_class(flat, boxes[mine][:, :-1], cls[mine], matched, unmatched, coder)
            h, w = anchors.shape[1], anchors.shape[2]
            per_class.append({k: v.view(h, w, -1, *v.shape[1:]) for k, v in out.items()})
        # per location: the classes' anchors one after another (the head's channel order)
        labels.append(torch.cat([t["labels"] for t in per_class], dim=2).reshape(-1))
        weights.append(torch.cat([t["weights"] for t in per_class], dim=2).reshape(-1))
        codes.append(torch.cat([t["codes"] for t in per_class], dim=2).reshape(-1, coder.code_size))
    return {
        "box_cls_labels": torch.stack(labels),
        "box_reg_targets": torch.stack(codes),
        "reg_weights": torch.stack(weights),
    }
