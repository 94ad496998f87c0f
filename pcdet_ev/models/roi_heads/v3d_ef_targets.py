"""V3D-EF head training: the RoIs it trains on, their targets at each blind time, the losses.

``V3DEFTargetsMixin`` gives ``V3DEFHead`` its training half: ``sample_training_rois`` (jittered
t = 0 GT plus the stage-1 detections, matched to the GT objects), ``assign_targets`` (per blind
time the regression target box and the paper's IoU ramp as the confidence target, Eq. 6),
``point_motion_targets`` / ``point_motion_loss`` (LOSS_CONFIG.POINT_MOTION_WEIGHT, not in the
paper) and ``get_loss`` (lambda_1 smooth-L1 on the motion codes + corner loss, lambda_2 BCE on
the confidence). Inference never calls them.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ...ops.iou3d_nms import boxes_iou3d
from ...ops.points_in_boxes import points_in_boxes
from ...utils import box_utils, loss_utils
from ..model_utils.motion_coding import decode_motion, encode_motion, rigid_follow

__all__ = ["V3DEFTargetsMixin", "confidence_target"]


def confidence_target(iou: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """The paper's IoU ramp (Eq. 6): 0 below theta_L, 1 at or above theta_H, linear between."""
    return ((iou - low) / (high - low)).clamp(0.0, 1.0)


class V3DEFTargetsMixin:
    """Training targets and losses of ``V3DEFHead``, which sets the config and modules below
    (``V3DEFHead.CONFIG_KEYS``: TARGET_CONFIG, LOSS_CONFIG, MOTION_PARAM, MOTION_CONFIDENCE)
    and, before ``get_loss``, ``forward_ret_dict`` (the detector's training step)."""

    target_cfg: Mapping[str, Any]
    jitter_cfg: Mapping[str, Any]
    loss_cfg: Mapping[str, Any]
    motion_param: str
    motion_confidence: bool
    point_motion_weight: float
    point_motion_fc: nn.ModuleList
    forward_ret_dict: Dict[str, Any]

    def sample_training_rois(
        self,
        det_boxes: Sequence[torch.Tensor],
        det_labels: Sequence[torch.Tensor],
        gt_boxes: torch.Tensor,
        gt_obj_ids: torch.Tensor,
        generator: Optional[torch.Generator] = None,
    ) -> Dict[str, torch.Tensor]:
        """Training RoIs per sample: GT_JITTER copies of the t = 0 GT, then the stage-1
        detections (USE_DETECTIONS) by score, cut / padded to ROI_PER_IMAGE. det_boxes: B of
        (K_b, 7); gt_boxes (B, G, 8) [box 7, class]; gt_obj_ids (B, G). Returns rois (B, R, 7),
        roi_labels (B, R) (0 = padding), roi_obj_ids (B, R) (0 = background: matches no GT)."""
        cap = int(self.target_cfg["ROI_PER_IMAGE"])
        jit = self.jitter_cfg
        batch_size = gt_boxes.shape[0]
        device = gt_boxes.device
        rois = gt_boxes.new_zeros(batch_size, cap, 7)
        labels = torch.zeros(batch_size, cap, dtype=torch.long, device=device)
        obj_ids = torch.zeros(batch_size, cap, dtype=torch.long, device=device)
        for b in range(batch_size):
            # the class is the last column, also after TRAIN_WITH_SPEED's (vx, vy)
            valid = gt_boxes[b, :, -1] > 0
            gt, gt_cls = gt_boxes[b, valid, :7], gt_boxes[b, valid, -1].long()
            gt_ids = gt_obj_ids[b, valid]
            parts, part_labels = [], []
            for _ in range(int(jit["COPIES"])):
                if len(gt) == 0:
                    break
                noise = torch.randn(len(gt), 7, generator=generator).to(gt)
                box = gt.clone()
                box[:, 0:3] += noise[:, 0:3] * float(jit["CENTER_STD"]) * gt[:, 3:6]
                box[:, 3:6] *= (1 + noise[:, 3:6] * float(jit["SIZE_STD"])).clamp(min=0.5)
                box[:, 6] += noise[:, 6] * float(jit["HEADING_STD"])
                parts.append(box)
                part_labels.append(gt_cls)
            # The jittered GT first, so the detections (score-ordered) fill the remaining slots.
            if self.target_cfg["USE_DETECTIONS"] and len(det_boxes[b]):
                parts.append(det_boxes[b][:, :7].to(gt))
                part_labels.append(det_labels[b].long().to(device))
            if not parts:
                continue
            boxes, box_labels = torch.cat(parts)[:cap], torch.cat(part_labels)[:cap]
            n = len(boxes)
            rois[b, :n], labels[b, :n] = boxes, box_labels
            if len(gt):
                iou = boxes_iou3d(boxes, gt)
                iou = torch.where(box_labels[:, None] == gt_cls[None, :], iou, -1.0)
                best, arg = iou.max(dim=1)
                hit = best >= float(self.target_cfg["MATCH_IOU"])
                obj_ids[b, :n] = torch.where(hit, gt_ids[arg], 0)
        return {"rois": rois, "roi_labels": labels, "roi_obj_ids": obj_ids}

    def assign_targets(
        self,
        rois: torch.Tensor,
        roi_labels: torch.Tensor,
        roi_obj_ids: torch.Tensor,
        codes: torch.Tensor,
        gt_boxes_seq: Sequence[torch.Tensor],
        gt_obj_ids_seq: Sequence[torch.Tensor],
        gt_boxes: Optional[torch.Tensor] = None,
        gt_obj_ids: Optional[torch.Tensor] = None,
    ) -> Dict[str, torch.Tensor]:
        """Targets at each blind time: rois (B, R, 7), roi_obj_ids (B, R), codes (B, T, R, 4)
        predicted, gt_boxes_seq T of (B, G_t, 8) [box 7, class] (or (B, G_t, 10) with
        velocity: the class is the last column), gt_obj_ids_seq T of (B, G_t) int64 (0 =
        padding); gt_boxes (B, G, 8) and gt_obj_ids (B, G) at t = 0 (REG_TARGET motion).
        Returns gt_of_rois (B, T, R, 7) (the regression target box), reg_valid (B, T, R) (the
        RoI's object exists at t), conf_target (B, T, R) (the IoU ramp of the moved box against
        its object's GT at t; for background RoIs against any GT at t), valid (B, T, R) (not
        padding).

        REG_TARGET ``motion``: the RoI moved rigidly with its object from 0 to t (the object's
        rotation about its centre and its translation), so the motion at t -> 0 is zero whatever
        the RoI's own error; ``box``: the object's GT box at t (motion plus refinement)."""
        batch_size, num_t, num_rois = codes.shape[0], codes.shape[1], codes.shape[2]
        gt_of_rois = rois.new_zeros(batch_size, num_t, num_rois, 7)
        reg_valid = torch.zeros(batch_size, num_t, num_rois, dtype=torch.bool, device=rois.device)
        conf = rois.new_zeros(batch_size, num_t, num_rois)
        low, high = float(self.target_cfg["CONF_IOU_LOW"]), float(self.target_cfg["CONF_IOU_HIGH"])
        rigid = self.target_cfg["REG_TARGET"] == "motion"
        if rigid and (gt_boxes is None or gt_obj_ids is None):
            raise ValueError(
                "V3D-EF head: REG_TARGET motion needs gt_boxes and gt_obj_ids at t = 0"
            )
        with torch.no_grad():
            for b in range(batch_size):
                n = int((roi_labels[b] > 0).sum())
                if n == 0:
                    continue
                ids = roi_obj_ids[b, :n]
                start = None
                if rigid:
                    # each RoI's object at t = 0 (ids are unique per sample)
                    match0 = (ids[:, None] > 0) & (ids[:, None] == gt_obj_ids[b][None, :])
                    start = gt_boxes[b, match0.float().argmax(dim=1), :7]
                for k in range(num_t):
                    real = gt_boxes_seq[k][b][:, -1] > 0  # padding rows have class 0
                    gt, gt_ids = gt_boxes_seq[k][b][real], gt_obj_ids_seq[k][b][real]
                    moved = decode_motion(codes[b, k, :n].detach(), rois[b, :n])
                    if len(gt) == 0:
                        continue
                    # ids are 1-based per sample; a RoI's object present at t is an id match.
                    match = (ids[:, None] > 0) & (ids[:, None] == gt_ids[None, :])
                    has = match.any(dim=1)
                    j = match.float().argmax(dim=1)
                    target = gt[j, :7]
                    if rigid:
                        target = rigid_follow(rois[b, :n], start, target)
                    gt_of_rois[b, k, :n] = target
                    reg_valid[b, k, :n] = has
                    iou = boxes_iou3d(moved, gt[:, :7])
                    own = iou.gather(1, j[:, None])[:, 0]
                    iou_t = torch.where(has, own, iou.max(dim=1).values)
                    conf[b, k, :n] = confidence_target(iou_t, low, high)
        valid = (roi_labels > 0)[:, None, :].expand(batch_size, num_t, num_rois)
        return {"gt_of_rois": gt_of_rois, "reg_valid": reg_valid, "conf_target": conf,
                "valid": valid}  # fmt: skip

    @torch.no_grad()
    def point_motion_targets(
        self,
        ctx: Mapping[str, Any],
        times: torch.Tensor,
        gt_boxes: torch.Tensor,
        gt_obj_ids: torch.Tensor,
        gt_boxes_seq: Sequence[torch.Tensor],
        gt_obj_ids_seq: Sequence[torch.Tensor],
    ) -> List[Dict[str, torch.Tensor]]:
        """Per pooled level, the motion per period of each voxel centroid over [0, t): times
        (B, T); gt_boxes (B, G, 8) and gt_obj_ids (B, G) at t = 0; gt_boxes_seq / gt_obj_ids_seq
        T of (B, G_t, 8) / (B, G_t). A centroid in a GT box at t = 0 moves rigidly with it;
        one in no box stays. Returns per level {rate (T, M, 3) metres per period, fg (T, M)
        bool (in a box), valid (T, M) bool (t > 0 and, for fg, its object exists at t)}."""
        out = []
        for level in ctx["levels"]:
            xyz, batch = level["xyz"], level["batch"]
            num_t, num_pts = times.shape[1], xyz.shape[0]
            rate = xyz.new_zeros(num_t, num_pts, 3)
            fg = torch.zeros(num_t, num_pts, dtype=torch.bool, device=xyz.device)
            valid = torch.zeros_like(fg)
            for b in range(times.shape[0]):
                rows = torch.nonzero(batch == b, as_tuple=True)[0]
                real0 = gt_boxes[b, :, -1] > 0
                boxes0, ids0 = gt_boxes[b, real0, :7], gt_obj_ids[b, real0]
                if rows.numel() == 0:
                    continue
                pts = xyz[rows]
                inside = (
                    points_in_boxes(pts.detach().cpu(), boxes0.detach().cpu()).to(xyz.device)
                    if len(boxes0)
                    else torch.full((len(rows),), -1, dtype=torch.long, device=xyz.device)
                )
                hit = inside >= 0
                box_of = inside.clamp(min=0)
                for k in range(num_t):
                    t = float(times[b, k])
                    if t <= 0:
                        continue
                    real = gt_boxes_seq[k][b][:, -1] > 0
                    boxes_t, ids_t = gt_boxes_seq[k][b][real, :7], gt_obj_ids_seq[k][b][real]
                    match = ids0[:, None] == ids_t[None, :]  # (G, G_t), ids unique per sample
                    present = match.any(dim=1)
                    end = boxes_t[match.float().argmax(dim=1)] if len(boxes_t) else boxes0
                    moved = pts.clone()
                    if hit.any() and len(boxes_t):
                        start_of, end_of = boxes0[box_of[hit]], end[box_of[hit]]
                        local = box_utils.points_to_box_frame(pts[hit][:, None], start_of)
                        moved[hit] = box_utils.points_from_box_frame(local, end_of)[:, 0]
                    rate[k, rows] = (moved - pts) / t
                    fg[k, rows] = hit
                    kept = torch.zeros_like(hit)
                    if hit.any():
                        kept[hit] = present[box_of[hit]]
                    valid[k, rows] = ~hit | kept
            out.append({"rate": rate, "fg": fg, "valid": valid})
        return out

    def point_motion_loss(self) -> torch.Tensor:
        """Smooth-L1 between the predicted and the target centroid motion per period, the
        fore- and background points' means weighing half each, summed over the levels."""
        ret = self.forward_ret_dict
        total = ret["codes"].sum() * 0.0
        scale = ret["codes"].new_tensor([50.0, 50.0, 5.0])
        for level, target, mlp in zip(ret["ctx"]["levels"], ret["point_motion"],
                                      self.point_motion_fc):  # fmt: skip
            virtual = level["virtual_events"]  # (T, M, C)
            num_t = virtual.shape[0]
            v0 = level["v0"].to(virtual.dtype).detach()
            where = (level["xyz"] / scale).to(virtual.dtype)
            inputs = torch.cat((virtual, v0.expand(num_t, -1, -1), where.expand(num_t, -1, -1)),
                               dim=-1)  # fmt: skip
            diff = mlp(inputs) - target["rate"]
            err = loss_utils.WeightedSmoothL1Loss.smooth_l1_loss(diff, 1.0 / 9.0).sum(-1)
            for part in (target["valid"] & target["fg"], target["valid"] & ~target["fg"]):
                if part.any():
                    total = total + 0.5 * err[part].mean()
        return total

    def get_loss(
        self, tb_dict: Optional[Dict[str, float]] = None
    ) -> Tuple[torch.Tensor, Dict[str, float]]:
        """lambda_1 (smooth-L1 on the motion codes + corner loss) + lambda_2 BCE(confidence)."""
        tb_dict = {} if tb_dict is None else tb_dict
        ret = self.forward_ret_dict
        codes, logits = ret["codes"], ret["logits"]
        rois = ret["rois"][:, None].expand(-1, codes.shape[1], -1, -1)
        fg = ret["reg_valid"]
        weights = codes.new_tensor([float(w) for w in self.loss_cfg["CODE_WEIGHTS"]])
        num_fg = fg.sum().clamp(min=1).float()
        zero = codes.sum() * 0.0
        reg = corner = zero
        if fg.any():
            target = encode_motion(ret["gt_of_rois"][fg], rois[fg])
            diff = codes[fg] - target
            if self.motion_param == "rate":
                # the loss is on the rate the head predicts (codes / t); at t = 0 the motion is
                # zero by construction and nothing is left to learn
                t = ret["times"][:, :, None].expand_as(fg)[fg]
                diff = torch.where(t[:, None] > 0, diff / t.clamp(min=1e-6)[:, None], 0.0)
            reg = (loss_utils.WeightedSmoothL1Loss.smooth_l1_loss(diff, 1.0 / 9.0) * weights).sum()
            reg = reg / num_fg
            moved = decode_motion(codes[fg], rois[fg])
            corner = loss_utils.get_corner_loss_lidar(moved, ret["gt_of_rois"][fg]).sum() / num_fg
        valid = ret["valid"]
        score = zero
        if self.motion_confidence and valid.any():
            score = F.binary_cross_entropy_with_logits(logits[valid], ret["conf_target"][valid])
        lw = self.loss_cfg
        loss = (
            float(lw["REG_WEIGHT"]) * reg
            + float(lw["CORNER_WEIGHT"]) * corner
            + float(lw["SCORE_WEIGHT"]) * score
        )
        if "point_motion" in ret:
            point = self.point_motion_loss()
            loss = loss + self.point_motion_weight * point
            tb_dict["ev_loss_point_motion"] = float(point.detach())
        tb_dict.update(
            ev_loss_reg=float(reg.detach()), ev_loss_corner=float(corner.detach()),
            ev_loss_score=float(score.detach()),
            ev_loss=float(loss.detach()), ev_num_fg=float(fg.sum()),
        )  # fmt: skip
        return loss, tb_dict
