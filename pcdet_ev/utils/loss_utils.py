"""Detection losses with OpenPCDet's names and semantics (`pcdet/utils/loss_utils.py`).

CenterPoint's heatmap / regression losses (`FocalLossCenterNet`, `RegLossCenterNet`) and the
RoI-head losses (`WeightedSmoothL1Loss`, `get_corner_loss_lidar`). Device-agnostic: every
constant is built on the device of the input.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch
from torch import nn

from . import box_utils

__all__ = [
    "FocalLossCenterNet",
    "RegLossCenterNet",
    "WeightedSmoothL1Loss",
    "get_corner_loss_lidar",
    "neg_loss_cornernet",
    "reg_loss_centernet",
    "transpose_and_gather_feat",
]


def neg_loss_cornernet(
    pred: torch.Tensor, gt: torch.Tensor, mask: Optional[torch.Tensor] = None
) -> torch.Tensor:
    """CornerNet's penalty-reduced focal loss, a scalar.

    pred: (B, C, H, W) probabilities, already clamped away from 0 and 1 (the caller clamps
    the sigmoid to [1e-4, 1 - 1e-4]); gt: (B, C, H, W) gaussian heatmap, 1 at object centres;
    mask: optional (B, H, W), cells that count. Positives weigh (1 - p)^2, negatives
    p^2 (1 - gt)^4; the sum is divided by the number of positives, or, without positives, the
    negative term alone is returned (OpenPCDet).
    """
    pos = gt.eq(1).to(pred.dtype)
    neg = gt.lt(1).to(pred.dtype)
    neg_weights = torch.pow(1 - gt, 4)
    pos_loss = torch.log(pred) * torch.pow(1 - pred, 2) * pos
    neg_loss = torch.log(1 - pred) * torch.pow(pred, 2) * neg_weights * neg
    if mask is not None:
        cell_mask = mask[:, None, :, :].to(pred.dtype)
        pos_loss = pos_loss * cell_mask
        neg_loss = neg_loss * cell_mask
        pos = pos * cell_mask
    num_pos = pos.sum()
    pos_sum = pos_loss.sum()
    neg_sum = neg_loss.sum()
    # torch.where instead of an `if` on num_pos: no device-to-host sync.
    normalised = -(pos_sum + neg_sum) / torch.clamp_min(num_pos, 1.0)
    return torch.where(num_pos > 0, normalised, -neg_sum)


def transpose_and_gather_feat(feat: torch.Tensor, ind: torch.Tensor) -> torch.Tensor:
    """Features at flat cell indices: feat (B, C, H, W), ind (B, M) long in [0, H*W) ->
    (B, M, C)."""
    b, c = feat.shape[:2]
    flat = feat.permute(0, 2, 3, 1).reshape(b, -1, c)
    return flat.gather(1, ind.long().unsqueeze(2).expand(-1, -1, c))


def reg_loss_centernet(
    regr: torch.Tensor, gt_regr: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Masked L1 per code: regr, gt_regr (B, M, D), mask (B, M) -> (D,), each summed over the
    valid objects and divided by max(#valid, 1). NaN targets count as zero loss."""
    num = mask.to(regr.dtype).sum()
    code_mask = mask.unsqueeze(2).expand_as(gt_regr).to(regr.dtype)
    code_mask = code_mask * (~torch.isnan(gt_regr)).to(regr.dtype)
    # nan_to_num: NaN * 0 is still NaN, so the ignored targets must be replaced, not masked.
    gt_clean = torch.nan_to_num(gt_regr, nan=0.0)
    loss = torch.abs(regr * code_mask - gt_clean * code_mask)
    return loss.sum(dim=(0, 1)) / torch.clamp_min(num, 1.0)


class FocalLossCenterNet(nn.Module):
    """CenterPoint's heatmap loss (`neg_loss_cornernet`)."""

    def forward(
        self, out: torch.Tensor, target: torch.Tensor, mask: Optional[torch.Tensor] = None
    ) -> torch.Tensor:
        """out: (B, C, H, W) clamped probabilities, target: (B, C, H, W) heatmap,
        mask: optional (B, H, W) -> scalar loss."""
        return neg_loss_cornernet(out, target, mask=mask)


class RegLossCenterNet(nn.Module):
    """CenterPoint's box regression loss: L1 at the object centre cells, per code."""

    def forward(
        self,
        output: torch.Tensor,
        mask: torch.Tensor,
        ind: Optional[torch.Tensor] = None,
        target: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """output: (B, D, H, W) map (gathered at `ind` (B, M)) or, without `ind`, (B, M, D)
        predictions; mask: (B, M); target: (B, M, D) -> (D,) loss per code."""
        if target is None:
            raise ValueError("RegLossCenterNet: target (B, M, D) is required")
        pred = output if ind is None else transpose_and_gather_feat(output, ind)
        return reg_loss_centernet(pred, target, mask)


class WeightedSmoothL1Loss(nn.Module):
    """Code-wise weighted smooth-L1 (fvcore form): 0.5 x^2 / beta where |x| < beta, else
    |x| - 0.5 beta, with x = (input - target) * code_weight; beta < 1e-5 gives plain L1."""

    def __init__(self, beta: float = 1.0 / 9.0, code_weights: Optional[Sequence[float]] = None):
        super().__init__()
        self.beta = float(beta)
        if code_weights is None:
            self.code_weights: Optional[torch.Tensor] = None
        else:
            # A non-persistent buffer: it follows the module's device, and state dicts stay
            # OpenPCDet's (there it is a plain attribute, not a state-dict entry).
            self.register_buffer(
                "code_weights",
                torch.as_tensor(np.asarray(code_weights, dtype=np.float32)),
                persistent=False,
            )

    @staticmethod
    def smooth_l1_loss(diff: torch.Tensor, beta: float) -> torch.Tensor:
        """Elementwise smooth-L1 of `diff` (any shape, same shape out)."""
        n = torch.abs(diff)
        if beta < 1e-5:
            return n
        return torch.where(n < beta, 0.5 * n**2 / beta, n - 0.5 * beta)

    def forward(
        self, input: torch.Tensor, target: torch.Tensor, weights: Optional[torch.Tensor] = None
    ) -> torch.Tensor:
        """input, target: (B, N, C) float; weights: (B, N) or None -> (B, N, C) loss, not
        reduced. NaN targets take the input's value (zero loss)."""
        target = torch.where(torch.isnan(target), input, target)
        diff = input - target
        if self.code_weights is not None:
            diff = diff * self.code_weights.to(diff).view(1, 1, -1)
        loss = self.smooth_l1_loss(diff, self.beta)
        if weights is not None:
            if weights.shape != loss.shape[:2]:
                raise ValueError(
                    f"weights: expected shape {tuple(loss.shape[:2])}, got {tuple(weights.shape)}"
                )
            loss = loss * weights.unsqueeze(-1)
        return loss


def get_corner_loss_lidar(pred_bbox3d: torch.Tensor, gt_bbox3d: torch.Tensor) -> torch.Tensor:
    """Corner loss: pred_bbox3d, gt_bbox3d (N, 7) float -> (N,) float.

    Mean over the 8 corners of smooth-L1 (beta 1) of the corner distance, taking per corner the
    smaller distance to the GT and to the GT turned by pi (a box and its flip share corners
    up to order, so the heading's direction is not penalised).
    """
    if pred_bbox3d.shape[0] != gt_bbox3d.shape[0]:
        raise ValueError(
            f"get_corner_loss_lidar: {pred_bbox3d.shape[0]} predicted vs "
            f"{gt_bbox3d.shape[0]} GT boxes"
        )
    pred_corners = box_utils.boxes_to_corners_3d(pred_bbox3d[:, :7])
    gt_corners = box_utils.boxes_to_corners_3d(gt_bbox3d[:, :7])
    gt_flip = gt_bbox3d[:, :7].clone()
    gt_flip[:, 6] += np.pi
    gt_corners_flip = box_utils.boxes_to_corners_3d(gt_flip)
    corner_dist = torch.min(
        torch.norm(pred_corners - gt_corners, dim=2),
        torch.norm(pred_corners - gt_corners_flip, dim=2),
    )
    return WeightedSmoothL1Loss.smooth_l1_loss(corner_dist, beta=1.0).mean(dim=1)
