"""ProposalTargetLayer: samples training RoIs and their targets (OpenPCDet semantics).

Per sample, the RoIs are matched to the GT by rotated 3D IoU (``pcdet_ev.ops.iou3d_nms``), per
class when ``SAMPLE_ROI_BY_EACH_CLASS`` (a RoI only overlaps GT of its own label), and
``ROI_PER_IMAGE`` are drawn: up to ``round(FG_RATIO * ROI_PER_IMAGE)`` foreground (IoU >=
min(REG_FG_THRESH, CLS_FG_THRESH)) without replacement, the rest background with replacement,
``HARD_BG_RATIO`` of it hard (CLS_BG_THRESH_LO <= IoU < REG_FG_THRESH), the rest easy (IoU <
CLS_BG_THRESH_LO). Only foreground: ROI_PER_IMAGE foreground draws with replacement.

As in OpenPCDet, GT boxes are **not** appended to the RoIs, and zero-padded RoIs (label 0) take
part as easy background. A sample with no RoIs at all (R == 0) gets ROI_PER_IMAGE zero RoIs
(label 0, IoU 0: background), where OpenPCDet raises. A sample without GT has IoU 0 everywhere.

Targets: ``reg_valid_mask = IoU > REG_FG_THRESH``; ``rcnn_cls_labels`` for ``roi_iou``: 1 above
CLS_FG_THRESH, 0 below CLS_BG_THRESH, ``(IoU - bg) / (fg - bg)`` between; for ``cls``: 1 above
CLS_FG_THRESH, -1 (ignored) strictly between CLS_BG_THRESH and CLS_FG_THRESH, else 0.

Randomness: ``generator`` (a CPU ``torch.Generator``) if set, else torch's global generator
(seeded by ``common_utils.set_random_seed``): two runs from the same seed draw the same RoIs.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np
import torch
from torch import nn

from ...ops.iou3d_nms import boxes_iou3d

__all__ = ["ProposalTargetLayer"]


class ProposalTargetLayer(nn.Module):
    """roi_sampler_cfg: the resolved TARGET_CONFIG (keys listed in the module docstring)."""

    def __init__(
        self, *, roi_sampler_cfg: Mapping[str, Any], generator: Optional[torch.Generator] = None
    ) -> None:
        super().__init__()
        self.roi_sampler_cfg = dict(roi_sampler_cfg)
        self.generator = generator

    # ------------------------------------------------------------------------------ targets
    @torch.no_grad()
    def forward(self, batch_dict: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        """batch_dict: batch_size, rois (B, R, 7 + C), roi_scores (B, R), roi_labels (B, R) long,
        gt_boxes (B, G, 8 + C) (class last, 0 = padding). Returns, with M = ROI_PER_IMAGE:
        rois (B, M, 7 + C), gt_of_rois (B, M, 8) [box 7, class], gt_iou_of_rois (B, M),
        roi_scores (B, M), roi_labels (B, M) long, reg_valid_mask (B, M) long,
        rcnn_cls_labels (B, M) float."""
        cfg = self.roi_sampler_cfg
        rois, gt_of_rois, ious, scores, labels = self.sample_rois_for_rcnn(batch_dict)
        reg_valid_mask = (ious > cfg["REG_FG_THRESH"]).long()
        fg_t, bg_t = float(cfg["CLS_FG_THRESH"]), float(cfg["CLS_BG_THRESH"])
        if cfg["CLS_SCORE_TYPE"] == "cls":
            cls_labels = (ious > fg_t).float()
            cls_labels[(ious > bg_t) & (ious < fg_t)] = -1.0
        else:  # roi_iou: a linear ramp between the two thresholds
            cls_labels = (ious > fg_t).float()
            ramp = (ious >= bg_t) & (ious <= fg_t)
            cls_labels[ramp] = (ious[ramp] - bg_t) / (fg_t - bg_t)
        return {
            "rois": rois,
            "gt_of_rois": gt_of_rois,
            "gt_iou_of_rois": ious,
            "roi_scores": scores,
            "roi_labels": labels,
            "reg_valid_mask": reg_valid_mask,
            "rcnn_cls_labels": cls_labels,
        }

    def sample_rois_for_rcnn(self, batch_dict: Mapping[str, Any]) -> Tuple[torch.Tensor, ...]:
        """(rois (B, M, 7 + C), gt_of_rois (B, M, 8), ious (B, M), scores (B, M), labels (B, M))."""
        cfg = self.roi_sampler_cfg
        if "gt_boxes" not in batch_dict:
            raise ValueError(
                "ProposalTargetLayer: batch_dict has no gt_boxes (B, G, 8) in training"
            )
        batch_size = int(batch_dict["batch_size"])
        rois, roi_scores = batch_dict["rois"], batch_dict["roi_scores"]
        roi_labels, gt_boxes = batch_dict["roi_labels"], batch_dict["gt_boxes"]
        m = int(cfg["ROI_PER_IMAGE"])
        code_size = rois.shape[-1]
        out_rois = rois.new_zeros(batch_size, m, code_size)
        out_gt = rois.new_zeros(batch_size, m, 8)
        out_iou = rois.new_zeros(batch_size, m)
        out_scores = rois.new_zeros(batch_size, m)
        out_labels = torch.zeros(batch_size, m, dtype=torch.long, device=rois.device)
        for b in range(batch_size):
            cur_roi, cur_labels = rois[b], roi_labels[b].long()
            if cur_roi.shape[0] == 0:
                continue  # zero RoIs: M zero RoIs, background (module docstring)
            gt = gt_boxes[b]
            gt = gt[gt[:, -1] > 0]
            cur_gt = torch.cat((gt[:, :7], gt[:, -1:]), dim=1)
            if cur_gt.shape[0] == 0:
                cur_gt = cur_gt.new_zeros(1, 8)  # IoU 0 with every RoI (a degenerate box)
            iou = torch.as_tensor(boxes_iou3d(cur_roi[:, :7], cur_gt[:, :7])).to(
                device=rois.device, dtype=rois.dtype
            )
            if cfg["SAMPLE_ROI_BY_EACH_CLASS"]:
                iou = iou * (cur_labels[:, None] == cur_gt[None, :, 7].long()).to(iou.dtype)
            max_overlaps, gt_assignment = torch.max(iou, dim=1)
            sampled = self.subsample_rois(max_overlaps).to(rois.device)
            out_rois[b] = cur_roi[sampled]
            out_labels[b] = cur_labels[sampled]
            out_iou[b] = max_overlaps[sampled]
            out_scores[b] = roi_scores[b][sampled]
            out_gt[b] = cur_gt[gt_assignment[sampled]]
        return out_rois, out_gt, out_iou, out_scores, out_labels

    # ------------------------------------------------------------------------------ sampling
    def _randperm(self, n: int) -> torch.Tensor:
        return torch.randperm(n, generator=self.generator)

    def _randint(self, high: int, size: int) -> torch.Tensor:
        return torch.randint(0, high, (size,), generator=self.generator, dtype=torch.long)

    def subsample_rois(self, max_overlaps: torch.Tensor) -> torch.Tensor:
        """max_overlaps (R,) -> ROI_PER_IMAGE sampled RoI indices (CPU long): fg first, then bg."""
        cfg = self.roi_sampler_cfg
        m = int(cfg["ROI_PER_IMAGE"])
        fg_per_image = int(np.round(float(cfg["FG_RATIO"]) * m))
        fg_thresh = min(float(cfg["REG_FG_THRESH"]), float(cfg["CLS_FG_THRESH"]))
        ov = max_overlaps.detach().cpu()
        fg_inds = torch.nonzero(ov >= fg_thresh).view(-1)
        easy_bg_inds = torch.nonzero(ov < cfg["CLS_BG_THRESH_LO"]).view(-1)
        hard_bg_inds = torch.nonzero(
            (ov < cfg["REG_FG_THRESH"]) & (ov >= cfg["CLS_BG_THRESH_LO"])
        ).view(-1)
        num_fg = fg_inds.numel()
        num_bg = hard_bg_inds.numel() + easy_bg_inds.numel()
        if num_fg > 0 and num_bg > 0:
            fg_this = min(fg_per_image, num_fg)
            fg_inds = fg_inds[self._randperm(num_fg)[:fg_this]]
            bg_inds = self.sample_bg_inds(hard_bg_inds, easy_bg_inds, m - fg_this)
        elif num_fg > 0:
            fg_inds = fg_inds[self._randint(num_fg, m)]
            bg_inds = fg_inds[:0]
        elif num_bg > 0:
            fg_inds = fg_inds[:0]
            bg_inds = self.sample_bg_inds(hard_bg_inds, easy_bg_inds, m)
        else:  # unreachable for R > 0 (every IoU is fg or bg); kept as an internal invariant
            raise AssertionError(f"no RoI to sample (IoUs {ov.tolist()[:10]})")
        return torch.cat((fg_inds, bg_inds), dim=0)

    def sample_bg_inds(
        self, hard_bg_inds: torch.Tensor, easy_bg_inds: torch.Tensor, num: int
    ) -> torch.Tensor:
        """`num` background indices with replacement, HARD_BG_RATIO of them hard if any."""
        ratio = float(self.roi_sampler_cfg["HARD_BG_RATIO"])
        n_hard, n_easy = hard_bg_inds.numel(), easy_bg_inds.numel()
        if n_hard > 0 and n_easy > 0:
            hard_num = min(int(num * ratio), n_hard)
            hard = hard_bg_inds[self._randint(n_hard, hard_num)]
            easy = easy_bg_inds[self._randint(n_easy, num - hard_num)]
            return torch.cat((hard, easy), dim=0)
        if n_hard > 0:
            return hard_bg_inds[self._randint(n_hard, num)]
        return easy_bg_inds[self._randint(n_easy, num)]
