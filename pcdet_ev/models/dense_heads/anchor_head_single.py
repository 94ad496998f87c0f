"""OpenPCDet's ``AnchorHeadSingle`` (SECOND, PointPillar): 1x1 convs predicting, per BEV cell and
anchor, class logits, a residual box code and a direction bin.

Anchors come from ``anchor_generator`` (ANCHOR_GENERATOR_CONFIG), targets from
``axis_aligned_target_assigner`` (TARGET_ASSIGNER_CONFIG), boxes are coded by
``ResidualCoder``. Losses, as OpenPCDet's AnchorHeadTemplate: sigmoid focal loss (alpha 0.25,
gamma 2) over the classes with the ignored anchors weighted 0, smooth-L1 (beta 1/9) of the codes
with the heading compared through sin(pred - target), and a cross-entropy direction loss (the
target heading's bin after DIR_OFFSET), each summed, divided by each sample's positives (at
least 1) and by the batch size. Decoding: the codes on the anchors, then the heading moved into
the predicted direction bin: ``limit_period(h - DIR_OFFSET, DIR_LIMIT_OFFSET, 2 pi / bins) +
DIR_OFFSET + bin * 2 pi / bins``. The detector's MODEL.POST_PROCESSING scores (sigmoid, the
best class) and NMSes the boxes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Dict, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...config.errors import ConfigError
from ...config.keys import REQUIRED, Key, Section
from ...registry import DENSE_HEAD
from ...utils.box_coder_utils import ResidualCoder
from ...utils.common_utils import limit_period
from ...utils.loss_utils import WeightedSmoothL1Loss
from ..module_config import check_module_cfg
from .anchor_generator import AnchorClassConfig, generate_anchors
from .axis_aligned_target_assigner import assign_anchor_targets

__all__ = ["AnchorHeadSingle"]

_SECTION = "MODEL.DENSE_HEAD"
_ANCHOR_KEYS = {
    "class_name": Key("str", REQUIRED, "a class of CLASS_NAMES"),
    "anchor_sizes": Key("list of [dx, dy, dz]", REQUIRED, "anchor sizes (m)"),
    "anchor_rotations": Key("list of numbers", REQUIRED, "anchor headings (rad)"),
    "anchor_bottom_heights": Key("list of 1 number", REQUIRED, "the anchors' bottom z (m)"),
    "align_center": Key("bool", False, "centres at cell centres (false: edge to edge)"),
    "feature_map_stride": Key("int >= 1", REQUIRED, "BEV map stride in voxels (all equal)"),
    "matched_threshold": Key("number in [0, 1]", REQUIRED, "nearest-BEV IoU of a positive"),
    "unmatched_threshold": Key("number in [0, 1]", REQUIRED, "below it an anchor is negative"),
}
_TARGET_KEYS = {
    "NAME": Key("str", "AxisAlignedTargetAssigner", "the only assigner"),
    "BOX_CODER": Key("str", "ResidualCoder", "the only box coder"),
    "POS_FRACTION": Key("number", -1.0, "-1 (no sampling; the only value supported)"),
    "SAMPLE_SIZE": Key("int", 512, "unused without POS_FRACTION"),
    "NORM_BY_NUM_EXAMPLES": Key("bool", False, "false (the only value supported)"),
    "MATCH_HEIGHT": Key("bool", False, "false: nearest-BEV IoU (the only value supported)"),
}
_LOSS_WEIGHT_KEYS = {
    "cls_weight": Key("number >= 0", 1.0, "focal classification loss weight"),
    "loc_weight": Key("number >= 0", 2.0, "box code loss weight"),
    "dir_weight": Key("number >= 0", 0.2, "direction-bin loss weight"),
    "code_weights": Key("list of 7 numbers", REQUIRED, "per code [x, y, z, dx, dy, dz, heading]"),
}
CONFIG_KEYS = {
    "CLASS_AGNOSTIC": Key("bool", False, "read by the detector: one class score for all"),
    "USE_DIRECTION_CLASSIFIER": Key("bool", False, "predict a heading bin (OpenPCDet: on)"),
    "DIR_OFFSET": Key("number", 0.78539, "the bins start here (rad)"),
    "DIR_LIMIT_OFFSET": Key("number", 0.0, "limit_period offset of the decoded heading"),
    "NUM_DIR_BINS": Key("int >= 1", 2, "direction bins over 2 pi"),
    "ANCHOR_GENERATOR_CONFIG": Key(
        "list of mappings", REQUIRED, "one entry per class: " + ", ".join(_ANCHOR_KEYS)
    ),
    "TARGET_ASSIGNER_CONFIG": Section(Key("mapping", REQUIRED, "anchor targets"), _TARGET_KEYS),
    "LOSS_CONFIG": Section(
        Key("mapping", REQUIRED, "the losses"),
        {"LOSS_WEIGHTS": Section(Key("mapping", REQUIRED, "loss weights"), _LOSS_WEIGHT_KEYS)},
    ),
}
UNSUPPORTED_KEYS = {
    "USE_MULTIHEAD": "the multi-head anchor head (AnchorHeadMulti) is not implemented",
}


def _anchor_configs(entries: Any, class_names: Sequence[str]) -> Tuple[list, int, list]:
    """(AnchorClassConfig list, feature-map stride, (matched, unmatched) list), checked."""
    path = f"{_SECTION}.ANCHOR_GENERATOR_CONFIG"
    if not isinstance(entries, (list, tuple)) or not entries:
        raise ConfigError(f"{path}: expected a non-empty list of per-class mappings")
    configs, strides, thresholds = [], set(), []
    for i, e in enumerate(entries):
        where = f"{path}[{i}]"
        if not isinstance(e, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {type(e).__name__}")
        unknown = sorted(set(e) - set(_ANCHOR_KEYS))
        missing = [k for k, key in _ANCHOR_KEYS.items() if key.default is REQUIRED and k not in e]
        if unknown or missing:
            raise ConfigError(
                f"{where}: unknown keys {unknown} / missing keys {missing} (allowed: "
                f"{', '.join(_ANCHOR_KEYS)})"
            )
        if e["class_name"] not in class_names:
            raise ConfigError(f"{where}.class_name: {e['class_name']!r} is not in {class_names}")
        sizes = np.asarray(e["anchor_sizes"], dtype=np.float64)
        if sizes.ndim != 2 or sizes.shape[1] != 3 or not np.all(sizes > 0):
            raise ConfigError(f"{where}.anchor_sizes: expected [[dx, dy, dz], ...] > 0")
        rots = [float(r) for r in e["anchor_rotations"]]
        heights = [float(h) for h in e["anchor_bottom_heights"]]
        if not rots or len(heights) != 1:
            raise ConfigError(
                f"{where}: expected >= 1 anchor_rotations and exactly 1 anchor_bottom_heights "
                f"(got {len(rots)} and {len(heights)})"
            )
        matched, unmatched = float(e["matched_threshold"]), float(e["unmatched_threshold"])
        if not 0 <= unmatched <= matched <= 1:
            raise ConfigError(
                f"{where}: expected 0 <= unmatched_threshold <= matched_threshold <= 1"
            )
        configs.append(
            AnchorClassConfig(
                e["class_name"],
                tuple(tuple(s) for s in sizes.tolist()),
                tuple(rots),
                heights[0],
                bool(e.get("align_center", False)),
            )
        )
        strides.add(int(e["feature_map_stride"]))
        thresholds.append((matched, unmatched))
    if len(strides) != 1 or len({c.num_per_location // len(c.sizes) for c in configs}) != 1:
        raise ConfigError(
            f"{path}: every class needs the same feature_map_stride and number of rotations "
            "(one BEV map, one anchor layout)"
        )
    return configs, strides.pop(), thresholds


def _check_supported(model_cfg: Mapping) -> None:
    target = model_cfg.get("TARGET_ASSIGNER_CONFIG", {}) or {}
    fixed = {
        "NAME": "AxisAlignedTargetAssigner",
        "BOX_CODER": "ResidualCoder",
        "NORM_BY_NUM_EXAMPLES": False,
        "MATCH_HEIGHT": False,
    }
    for key, want in fixed.items():
        if key in target and target[key] != want:
            raise ConfigError(
                f"{_SECTION}.TARGET_ASSIGNER_CONFIG.{key}: only {want!r} is supported, got "
                f"{target[key]!r}"
            )
    if float(target.get("POS_FRACTION", -1.0)) >= 0:
        raise ConfigError(
            f"{_SECTION}.TARGET_ASSIGNER_CONFIG.POS_FRACTION: anchor sampling is not supported "
            "(use -1.0, as OpenPCDet's Waymo configs)"
        )


def _sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Elementwise focal loss (alpha 0.25, gamma 2) of logits and 0/1 targets, same shape."""
    p = torch.sigmoid(logits)
    alpha_w = targets * 0.25 + (1 - targets) * 0.75
    pt = targets * (1 - p) + (1 - targets) * p
    bce = torch.clamp_min(logits, 0) - logits * targets + torch.log1p(torch.exp(-logits.abs()))
    return alpha_w * pt.pow(2.0) * bce


@DENSE_HEAD.register
class AnchorHeadSingle(nn.Module):
    """SECOND / PointPillar's anchor head (see the module docstring).

    batch_dict keys:
        required: ``spatial_features_2d`` (B, C, H, W) float at stride feature_map_stride of
        the voxel grid; in training ``gt_boxes`` (B, G, 8) float (class last, 1-based; zero
        rows pad).
        added in eval: ``batch_cls_preds`` (B, N, num_class) float logits, ``batch_box_preds``
        (B, N, 7) float, ``cls_preds_normalized`` False (N = H * W * anchors per cell).
    Parameter names are OpenPCDet's (conv_cls, conv_box, conv_dir_cls).
    """

    CONFIG_KEYS = CONFIG_KEYS
    UNSUPPORTED_KEYS = UNSUPPORTED_KEYS
    BATCH_READS = ("spatial_features_2d", "gt_boxes")
    BATCH_WRITES = ("batch_cls_preds", "batch_box_preds", "cls_preds_normalized")

    @classmethod
    def check_config(cls, model_cfg: Mapping[str, Any], context: Mapping[str, Any]) -> None:
        """Load-time check: the anchors against CLASS_NAMES, the supported assigner values."""
        _check_supported(model_cfg)
        if context.get("class_names") is not None:
            _anchor_configs(model_cfg.get("ANCHOR_GENERATOR_CONFIG"), list(context["class_names"]))

    def __init__(
        self,
        model_cfg: Mapping[str, Any],
        input_channels: int,
        num_class: int,
        class_names: Sequence[str],
        grid_size: Sequence[int],
        point_cloud_range: Sequence[float],
        voxel_size: Sequence[float] = (),
        predict_boxes_when_training: bool = False,
    ) -> None:
        super().__init__()
        check_module_cfg(type(self), model_cfg, _SECTION)
        _check_supported(model_cfg)
        if predict_boxes_when_training:
            raise ConfigError(
                f"{_SECTION}: AnchorHeadSingle before a RoI head (PV-RCNN, PartA2) is not "
                "supported; use CenterHead as the RPN"
            )
        self.class_names = list(class_names)
        self.num_class = int(num_class)
        configs, stride, self.thresholds = _anchor_configs(
            model_cfg["ANCHOR_GENERATOR_CONFIG"], self.class_names
        )
        self.anchor_class_names = [c.class_name for c in configs]
        grid = np.asarray(grid_size, dtype=np.int64)
        self.feature_map_size = (int(grid[0]) // stride, int(grid[1]) // stride)  # (nx, ny)
        self.anchors = generate_anchors(point_cloud_range, self.feature_map_size, configs)
        nx, ny = self.feature_map_size
        # the prediction order's anchors, once (a buffer follows the module's device; not
        # persistent, so state dicts stay OpenPCDet's)
        per_cell = torch.cat([a.view(ny, nx, -1, 7) for a in self.anchors], dim=2)
        self.register_buffer("anchors_flat", per_cell.reshape(-1, 7), persistent=False)
        self.num_anchors_per_location = sum(c.num_per_location for c in configs)
        self.use_direction_classifier = bool(model_cfg.get("USE_DIRECTION_CLASSIFIER", False))
        self.dir_offset = float(model_cfg.get("DIR_OFFSET", 0.78539))
        self.dir_limit_offset = float(model_cfg.get("DIR_LIMIT_OFFSET", 0.0))
        self.num_dir_bins = int(model_cfg.get("NUM_DIR_BINS", 2))
        weights = model_cfg["LOSS_CONFIG"]["LOSS_WEIGHTS"]
        self.cls_weight = float(weights.get("cls_weight", 1.0))
        self.loc_weight = float(weights.get("loc_weight", 2.0))
        self.dir_weight = float(weights.get("dir_weight", 0.2))
        code_weights = [float(w) for w in weights["code_weights"]]
        if len(code_weights) != 7:
            raise ConfigError(
                f"{_SECTION}.LOSS_CONFIG.LOSS_WEIGHTS.code_weights: expected 7 numbers, got "
                f"{len(code_weights)}"
            )
        self.box_coder = ResidualCoder()
        a = self.num_anchors_per_location
        self.conv_cls = nn.Conv2d(int(input_channels), a * self.num_class, kernel_size=1)
        self.conv_box = nn.Conv2d(int(input_channels), a * self.box_coder.code_size, kernel_size=1)
        self.conv_dir_cls = (
            nn.Conv2d(int(input_channels), a * self.num_dir_bins, kernel_size=1)
            if self.use_direction_classifier
            else None
        )
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - 0.01) / 0.01))
        nn.init.normal_(self.conv_box.weight, mean=0.0, std=0.001)
        self.reg_loss_func = WeightedSmoothL1Loss(code_weights=code_weights)
        self.forward_ret_dict: Dict[str, Any] = {}

    # ------------------------------------------------------------------ anchors and targets
    def flat_anchors(self, device: torch.device) -> torch.Tensor:
        """(N, 7) float anchors in the head's prediction order."""
        return self.anchors_flat.to(device)

    def assign_targets(self, gt_boxes: torch.Tensor) -> Dict[str, torch.Tensor]:
        """gt_boxes (B, G, 8) -> box_cls_labels (B, N) int32, box_reg_targets (B, N, 7),
        reg_weights (B, N)."""
        classes = gt_boxes[..., -1]
        if torch.any((classes < 0) | (classes > len(self.class_names))):
            raise ValueError(
                f"gt_boxes: class indices must lie in 0..{len(self.class_names)} (0 pads)"
            )
        anchors = [a.to(gt_boxes.device) for a in self.anchors]
        return assign_anchor_targets(
            anchors,
            gt_boxes.detach(),
            self.class_names,
            self.anchor_class_names,
            self.thresholds,
            self.box_coder,
        )

    # ------------------------------------------------------------------ losses
    def get_loss(self) -> Tuple[torch.Tensor, Dict[str, float]]:
        """(loss, tb_dict with rpn_loss_cls, rpn_loss_loc, rpn_loss_dir, rpn_loss) of the last
        training forward."""
        ret = self.forward_ret_dict
        if "box_cls_labels" not in ret:
            raise RuntimeError("AnchorHeadSingle.get_loss: call forward in training mode first")
        labels = ret["box_cls_labels"].long()
        batch = labels.shape[0]
        cls_preds = ret["cls_preds"].view(batch, -1, self.num_class)
        box_preds = ret["box_preds"].view(batch, -1, self.box_coder.code_size)
        positives = (labels > 0).float()
        normalizer = torch.clamp_min(positives.sum(dim=1, keepdim=True), 1.0)
        cls_weights = ((labels >= 0).float()) / normalizer
        reg_weights = positives / normalizer

        targets = labels.clamp_min(0)
        if self.num_class == 1:
            targets = (targets > 0).long()
        one_hot = F.one_hot(targets, self.num_class + 1)[..., 1:].to(cls_preds.dtype)
        cls_loss = (_sigmoid_focal_loss(cls_preds, one_hot) * cls_weights[..., None]).sum()
        cls_loss = cls_loss / batch * self.cls_weight

        reg_targets = ret["box_reg_targets"]
        # the heading through sin(pred - target): a box and its flip cost the same
        pred_h, tgt_h = box_preds[..., 6:7], reg_targets[..., 6:7]
        pred_sin = torch.sin(pred_h) * torch.cos(tgt_h)
        tgt_sin = torch.cos(pred_h) * torch.sin(tgt_h)
        box_preds = torch.cat([box_preds[..., :6], pred_sin], dim=-1)
        reg_targets = torch.cat([reg_targets[..., :6], tgt_sin], dim=-1)
        loc_loss = self.reg_loss_func(box_preds, reg_targets, reg_weights).sum()
        loc_loss = loc_loss / batch * self.loc_weight
        loss = cls_loss + loc_loss
        tb = {"rpn_loss_cls": cls_loss.item(), "rpn_loss_loc": loc_loss.item()}
        if self.conv_dir_cls is not None:
            anchors = self.flat_anchors(labels.device)
            heading = ret["box_reg_targets"][..., 6] + anchors[None, :, 6]
            offset = limit_period(heading - self.dir_offset, 0.0, 2 * np.pi)
            bins = torch.floor(offset / (2 * np.pi / self.num_dir_bins)).long()
            bins = bins.clamp(0, self.num_dir_bins - 1)
            dir_logits = ret["dir_cls_preds"].view(batch, -1, self.num_dir_bins)
            ce = F.cross_entropy(dir_logits.permute(0, 2, 1), bins, reduction="none")
            dir_loss = (ce * reg_weights).sum() / batch * self.dir_weight
            loss = loss + dir_loss
            tb["rpn_loss_dir"] = dir_loss.item()
        tb["rpn_loss"] = loss.item()
        return loss, tb

    # ------------------------------------------------------------------ decoding
    @torch.no_grad()
    def generate_predicted_boxes(
        self, batch_size: int, cls_preds: torch.Tensor, box_preds: torch.Tensor, dir_preds: Any
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """(B, H, W, A*C) maps -> batch_cls_preds (B, N, num_class) logits, batch_box_preds
        (B, N, 7)."""
        anchors = self.flat_anchors(box_preds.device)[None].expand(batch_size, -1, -1)
        batch_cls = cls_preds.reshape(batch_size, -1, self.num_class).float()
        codes = box_preds.reshape(batch_size, -1, self.box_coder.code_size)
        boxes = self.box_coder.decode_torch(codes, anchors)
        if dir_preds is not None:
            period = 2 * np.pi / self.num_dir_bins
            bins = dir_preds.reshape(batch_size, -1, self.num_dir_bins).argmax(dim=-1)
            rot = limit_period(boxes[..., 6] - self.dir_offset, self.dir_limit_offset, period)
            boxes[..., 6] = rot + self.dir_offset + period * bins.to(boxes.dtype)
        return batch_cls, boxes

    # ------------------------------------------------------------------ forward
    def forward(self, batch_dict: Dict[str, Any]) -> Dict[str, Any]:
        """Predicts the maps, assigns targets in training, decodes boxes in eval."""
        feats = batch_dict["spatial_features_2d"]
        nx, ny = self.feature_map_size
        if feats.ndim != 4 or tuple(feats.shape[2:]) != (ny, nx):
            raise ValueError(
                f"spatial_features_2d: expected (B, C, {ny}, {nx}) (the grid over "
                f"feature_map_stride), got {tuple(feats.shape)}"
            )
        cls_preds = self.conv_cls(feats).permute(0, 2, 3, 1).contiguous()
        box_preds = self.conv_box(feats).permute(0, 2, 3, 1).contiguous()
        dir_preds = None
        if self.conv_dir_cls is not None:
            dir_preds = self.conv_dir_cls(feats).permute(0, 2, 3, 1).contiguous()
        ret: Dict[str, Any] = {"cls_preds": cls_preds, "box_preds": box_preds}
        if dir_preds is not None:
            ret["dir_cls_preds"] = dir_preds
        if self.training:
            if "gt_boxes" not in batch_dict:
                raise KeyError("AnchorHeadSingle: training needs batch_dict['gt_boxes'] (B, G, 8)")
            ret.update(self.assign_targets(batch_dict["gt_boxes"]))
        self.forward_ret_dict = ret
        if not self.training:
            batch_cls, batch_box = self.generate_predicted_boxes(
                feats.shape[0], cls_preds, box_preds, dir_preds
            )
            batch_dict["batch_cls_preds"] = batch_cls
            batch_dict["batch_box_preds"] = batch_box
            batch_dict["cls_preds_normalized"] = False
        return batch_dict

    def extra_repr(self) -> str:
        nx, ny = self.feature_map_size
        return f"anchors per cell {self.num_anchors_per_location}, feature map {nx} x {ny}"
