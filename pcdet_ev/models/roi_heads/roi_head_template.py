"""RoIHeadTemplate: proposals, target assignment, losses and box decoding of second-stage heads.

OpenPCDet semantics (``roi_heads/roi_head_template.py``):

- ``proposal_layer(batch_dict, nms_config)``: when ``batch_dict`` has no ``rois`` yet, NMS over
  the dense head's ``batch_box_preds`` / ``batch_cls_preds`` -> ``rois (B, POST, 7 + C)``,
  ``roi_scores (B, POST)`` (the max class score, as given), ``roi_labels (B, POST)`` long
  1-based, zero-padded. Skipped when ``rois`` exist (CenterHead writes them).
- ``assign_targets``: ``ProposalTargetLayer`` samples the RoIs, then the GT of each RoI is moved
  into its canonical frame (centre at 0, heading 0; heading folded into [-pi/2, pi/2]).
- Losses: ``rcnn_loss_cls`` BCE on the sigmoid of the logits (``rcnn_cls_labels >= 0``),
  ``rcnn_loss_reg`` smooth-L1 (beta 1/9, code weights) of the ResidualCoder residual against the
  zero-centred RoI over ``reg_valid_mask``, plus ``rcnn_loss_corner`` (min over the pi-flipped GT,
  smooth-L1 beta 1) over the same RoIs; all times their LOSS_WEIGHTS.
- ``generate_predicted_boxes``: decode the residual on the zero-centred RoI, rotate by the RoI
  heading, add the RoI centre.

Config sections (``resolve_template_cfg``): NMS_CONFIG {TRAIN, TEST}, TARGET_CONFIG, LOSS_CONFIG;
every missing key takes the default its declaration states (NMS_KEYS, TARGET_KEYS, LOSS_KEYS:
the *_DEFAULTS are derived from them), an unknown key raises a one-line ConfigError naming its
path and the allowed keys.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...config import values
from ...config.errors import ConfigError
from ...config.keys import Key, MapOf, Section
from ...config.keys import defaults as declared_defaults
from ...ops.iou3d_nms import nms_normal, nms_rotated
from ...utils import loss_utils
from ...utils.box_coder_utils import ResidualCoder
from ...utils.common_utils import rotate_points_along_z
from .proposal_target_layer import ProposalTargetLayer

__all__ = [
    "LOSS_DEFAULTS",
    "NMS_DEFAULTS",
    "NMS_FUNCTIONS",
    "RoIHeadTemplate",
    "LOSS_KEYS",
    "NMS_KEYS",
    "TARGET_DEFAULTS",
    "TARGET_KEYS",
    "grid_level_keys",
    "make_fc_layers",
    "resolve_section",
    "resolve_template_cfg",
    "template_config_keys",
]

# NMS_TYPE -> (rotated?) ; OpenPCDet's names and ours (docs/OPS.md).
NMS_FUNCTIONS = {
    "nms_gpu": nms_rotated,
    "nms_rotated": nms_rotated,
    "nms_normal_gpu": nms_normal,
    "nms_normal": nms_normal,
}


def _nms_keys(pre_maxsize: int, post_maxsize: int, thresh: float) -> Dict[str, Key]:
    return {
        "NMS_TYPE": Key(
            "str", "nms_gpu", "nms_gpu / nms_rotated (rotated) or nms_normal_gpu / nms_normal"
        ),
        "MULTI_CLASSES_NMS": Key("bool", False, "true: NMS per class"),
        "NMS_PRE_MAXSIZE": Key("int >= 0", pre_maxsize, "boxes into NMS, by score"),
        "NMS_POST_MAXSIZE": Key("int >= 0", post_maxsize, "proposals kept"),
        "NMS_THRESH": Key("number in [0, 1]", thresh, "IoU above which the lower box goes"),
    }


# The declared keys of NMS_CONFIG, TARGET_CONFIG and LOSS_CONFIG (the RoI heads' CONFIG_KEYS
# use them); their defaults are the *_DEFAULTS resolve_template_cfg fills in.
NMS_KEYS: Dict[str, Section] = {
    "TRAIN": Section(Key("mapping", {}, "training proposals"), _nms_keys(9000, 512, 0.8)),
    "TEST": Section(Key("mapping", {}, "test proposals"), _nms_keys(1024, 512, 0.7)),
}
TARGET_KEYS: Dict[str, Key] = {
    "BOX_CODER": Key("str", "ResidualCoder", "the only box coder"),
    "BOX_CODER_CONFIG": Key(
        "mapping", {}, "only code_size 7 and encode_angle_by_sincos false (the 7-value coder)"
    ),
    "ROI_PER_IMAGE": Key("int >= 1", 128, "RoIs sampled per sample in training"),
    "FG_RATIO": Key("number in [0, 1]", 0.5, "foreground share of the sampled RoIs"),
    "SAMPLE_ROI_BY_EACH_CLASS": Key("bool", True, "a RoI matches only GT of its own label"),
    "CLS_SCORE_TYPE": Key("str", "roi_iou", "roi_iou (IoU-interpolated) or cls (0 / 1) targets"),
    "CLS_FG_THRESH": Key("number in [0, 1]", 0.75, "IoU above which the score target is 1"),
    "CLS_BG_THRESH": Key("number in [0, 1]", 0.25, "IoU below which it is 0 (< CLS_FG_THRESH)"),
    "CLS_BG_THRESH_LO": Key("number in [0, 1]", 0.1, "IoU below which a RoI is easy background"),
    "HARD_BG_RATIO": Key("number in [0, 1]", 0.8, "hard share of the background RoIs"),
    "REG_FG_THRESH": Key("number in [0, 1]", 0.55, "IoU above which a RoI regresses its box"),
}
LOSS_WEIGHT_KEYS: Dict[str, Key] = {
    "rcnn_cls_weight": Key("number >= 0", 1.0, "score loss weight"),
    "rcnn_reg_weight": Key("number >= 0", 1.0, "box residual loss weight"),
    "rcnn_corner_weight": Key("number >= 0", 1.0, "corner loss weight"),
    "code_weights": Key("list of 7 numbers", [1.0] * 7, "per residual code"),
}
LOSS_KEYS: Dict[str, Any] = {
    "CLS_LOSS": Key("str", "BinaryCrossEntropy", "the only one (one class-agnostic score)"),
    "REG_LOSS": Key("str", "smooth-l1", "the only one"),
    "CORNER_LOSS_REGULARIZATION": Key("bool", True, "add the corner loss"),
    "GRID_3D_IOU_LOSS": Key("bool", False, "only false (not implemented)"),
    "LOSS_WEIGHTS": Section(Key("mapping", {}, "the weights"), LOSS_WEIGHT_KEYS),
}


def template_config_keys() -> Dict[str, Section]:
    """The NMS_CONFIG, TARGET_CONFIG and LOSS_CONFIG entries of a RoI head's CONFIG_KEYS."""
    return {
        "NMS_CONFIG": Section(
            Key("mapping", {}, "proposals when batch_dict has no rois"),
            NMS_KEYS,
        ),
        "TARGET_CONFIG": Section(
            Key("mapping", {}, "training RoI sampling and targets"),
            TARGET_KEYS,
        ),
        "LOSS_CONFIG": Section(Key("mapping", {}, "the losses"), LOSS_KEYS),
    }


def grid_level_keys(layer_keys: Mapping[str, Any], pool_layers_doc: str) -> Dict[str, Any]:
    """FEATURES_SOURCE, GRID_SIZE and POOL_LAYERS (one ``layer_keys`` section per level) of a
    RoI grid pool: the RGB-LiDAR and the V3D-EF heads pool the same two levels by default."""
    layer = {"MLPS": [[16, 16], [16, 16]], "POOL_RADIUS": [0.8, 1.2], "NSAMPLE": [8, 8]}
    wide = {"MLPS": [[32, 32], [32, 32]], "POOL_RADIUS": [1.2, 2.4], "NSAMPLE": [8, 8]}
    return {
        "FEATURES_SOURCE": Key("list of level names", ["x_conv3", "x_conv4"], "backbone levels"),
        "GRID_SIZE": Key("int >= 1", 6, "grid points per RoI side (GRID_SIZE ** 3 per RoI)"),
        "POOL_LAYERS": MapOf(
            Key("mapping level -> layer", {"x_conv3": layer, "x_conv4": wide}, pool_layers_doc),
            layer_keys,
        ),
    }


NMS_DEFAULTS: Dict[str, Dict[str, Any]] = {
    mode: declared_defaults(section.keys) for mode, section in NMS_KEYS.items()
}
TARGET_DEFAULTS: Dict[str, Any] = declared_defaults(TARGET_KEYS)
LOSS_DEFAULTS: Dict[str, Any] = {
    **declared_defaults(LOSS_KEYS),
    "LOSS_WEIGHTS": declared_defaults(LOSS_WEIGHT_KEYS),
}


# ---------------------------------------------------------------------------------- config


def resolve_section(
    cfg: Any,
    defaults: Mapping[str, Any],
    path: str,
    *,
    nested: Iterable[str] = (),
    unsupported: Optional[Mapping[str, str]] = None,
) -> Dict[str, Any]:
    """`defaults` (deep-copied) updated with `cfg`; keys in `nested` are resolved recursively
    against their default mapping. Unknown keys raise ConfigError naming `path`."""
    if cfg is None:
        cfg = {}
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{path}: expected a mapping, got {type(cfg).__name__} {cfg!r}")
    values.check_keys(cfg, defaults, path, unsupported=unsupported)
    out = copy.deepcopy({k: v for k, v in defaults.items()})
    nested = set(nested)
    for key, value in cfg.items():
        if key in nested:
            out[key] = resolve_section(value, defaults[key], f"{path}.{key}")
        else:
            out[key] = copy.deepcopy(_plain(value))
    return out


def _plain(value: Any) -> Any:
    """EasyDict / tuples -> plain dicts and lists (resolved configs are plain values)."""
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def check(cond: bool, path: str, message: str) -> None:
    """ConfigError(f'{path}: {message}') unless `cond`."""
    if not cond:
        raise ConfigError(f"{path}: {message}")


def resolve_template_cfg(model_cfg: Mapping[str, Any], path: str) -> Dict[str, Any]:
    """NMS_CONFIG, TARGET_CONFIG and LOSS_CONFIG of `model_cfg`, defaults filled in, checked."""
    nms_in = model_cfg.get("NMS_CONFIG", None) or {}
    check(isinstance(nms_in, Mapping), f"{path}.NMS_CONFIG", "expected a mapping {TRAIN, TEST}")
    nms = resolve_section(nms_in, NMS_DEFAULTS, f"{path}.NMS_CONFIG", nested=("TRAIN", "TEST"))
    for mode in ("TRAIN", "TEST"):
        p = f"{path}.NMS_CONFIG.{mode}"
        c = nms[mode]
        check(
            c["NMS_TYPE"] in NMS_FUNCTIONS,
            f"{p}.NMS_TYPE",
            f"expected one of {sorted(NMS_FUNCTIONS)}, got {c['NMS_TYPE']!r}",
        )
        values.integer(c["NMS_PRE_MAXSIZE"], f"{p}.NMS_PRE_MAXSIZE", low=0)
        values.integer(c["NMS_POST_MAXSIZE"], f"{p}.NMS_POST_MAXSIZE", low=0)
        values.number(c["NMS_THRESH"], f"{p}.NMS_THRESH", low=0.0, high=1.0)

    tp = f"{path}.TARGET_CONFIG"
    target = resolve_section(model_cfg.get("TARGET_CONFIG", None), TARGET_DEFAULTS, tp)
    check(
        target["BOX_CODER"] == "ResidualCoder",
        f"{tp}.BOX_CODER",
        f"only ResidualCoder is supported, got {target['BOX_CODER']!r}",
    )
    coder_cfg = target["BOX_CODER_CONFIG"] or {}
    check(
        isinstance(coder_cfg, Mapping)
        and all(
            (k == "code_size" and v == 7) or (k == "encode_angle_by_sincos" and not v)
            for k, v in coder_cfg.items()
        ),
        f"{tp}.BOX_CODER_CONFIG",
        f"not supported: {coder_cfg} (the RoI heads use the 7-value ResidualCoder)",
    )
    values.integer(target["ROI_PER_IMAGE"], f"{tp}.ROI_PER_IMAGE", low=1)
    for key in (
        "FG_RATIO",
        "CLS_FG_THRESH",
        "CLS_BG_THRESH",
        "CLS_BG_THRESH_LO",
        "HARD_BG_RATIO",
        "REG_FG_THRESH",
    ):
        values.number(target[key], f"{tp}.{key}", low=0.0, high=1.0)
    check(
        target["CLS_BG_THRESH"] < target["CLS_FG_THRESH"],
        tp,
        "CLS_BG_THRESH must be below CLS_FG_THRESH",
    )
    check(
        target["CLS_SCORE_TYPE"] in ("roi_iou", "cls"),
        f"{tp}.CLS_SCORE_TYPE",
        f"expected 'roi_iou' or 'cls', got {target['CLS_SCORE_TYPE']!r}",
    )

    lp = f"{path}.LOSS_CONFIG"
    loss = resolve_section(
        model_cfg.get("LOSS_CONFIG", None), LOSS_DEFAULTS, lp, nested=("LOSS_WEIGHTS",)
    )
    check(
        loss["CLS_LOSS"] == "BinaryCrossEntropy",
        f"{lp}.CLS_LOSS",
        f"only BinaryCrossEntropy is supported (one class-agnostic score), "
        f"got {loss['CLS_LOSS']!r}",
    )
    check(
        loss["REG_LOSS"] == "smooth-l1",
        f"{lp}.REG_LOSS",
        f"only smooth-l1 is supported, got {loss['REG_LOSS']!r}",
    )
    check(not loss["GRID_3D_IOU_LOSS"], f"{lp}.GRID_3D_IOU_LOSS", "not supported (set False)")
    weights = loss["LOSS_WEIGHTS"]
    for key in ("rcnn_cls_weight", "rcnn_reg_weight", "rcnn_corner_weight"):
        values.number(weights[key], f"{lp}.LOSS_WEIGHTS.{key}", low=0.0)
    cw = weights["code_weights"]
    check(
        isinstance(cw, list) and len(cw) == 7,
        f"{lp}.LOSS_WEIGHTS.code_weights",
        f"expected 7 numbers, got {cw!r}",
    )
    return {"NMS_CONFIG": nms, "TARGET_CONFIG": target, "LOSS_CONFIG": loss}


def make_fc_layers(
    input_channels: int, fc_list: Sequence[int], dp_ratio: float
) -> Tuple[nn.Sequential, int]:
    """Voxel R-CNN's FC stack: (Linear without bias, BN1d, ReLU) per width, Dropout(dp_ratio)
    between layers (not after the last). Returns (layers, output width)."""
    layers: List[nn.Module] = []
    pre = int(input_channels)
    for k, width in enumerate(fc_list):
        layers += [nn.Linear(pre, int(width), bias=False), nn.BatchNorm1d(int(width)), nn.ReLU()]
        pre = int(width)
        if k != len(fc_list) - 1 and dp_ratio > 0:
            layers.append(nn.Dropout(float(dp_ratio)))
    return nn.Sequential(*layers), pre


# ---------------------------------------------------------------------------------- template


class RoIHeadTemplate(nn.Module):
    """Base of the RoI heads; `model_cfg` is the resolved config (``resolve_template_cfg``)."""

    def __init__(self, *, model_cfg: Mapping[str, Any], num_class: int = 1) -> None:
        super().__init__()
        self.model_cfg = model_cfg
        self.num_class = int(num_class)
        self.box_coder = ResidualCoder(code_size=7)
        self.proposal_target_layer = ProposalTargetLayer(roi_sampler_cfg=model_cfg["TARGET_CONFIG"])
        weights = model_cfg["LOSS_CONFIG"]["LOSS_WEIGHTS"]
        self.reg_loss_func = loss_utils.WeightedSmoothL1Loss(code_weights=weights["code_weights"])
        self.forward_ret_dict: Optional[Dict[str, torch.Tensor]] = None

    # ------------------------------------------------------------------------------ proposals
    @torch.no_grad()
    def proposal_layer(self, batch_dict: Dict[str, Any], nms_config: Mapping[str, Any]) -> Dict:
        """NMS proposals from batch_box_preds (B, N, 7 + C) and batch_cls_preds (B, N, K) ->
        rois, roi_scores, roi_labels (1-based); a no-op when batch_dict already has rois."""
        if batch_dict.get("rois", None) is not None:
            return batch_dict
        for key in ("batch_box_preds", "batch_cls_preds"):
            if key not in batch_dict:
                raise ValueError(f"RoI head: batch_dict has neither rois nor {key} (proposals)")
        batch_size = int(batch_dict["batch_size"])
        box_preds_all, cls_preds_all = batch_dict["batch_box_preds"], batch_dict["batch_cls_preds"]
        post = int(nms_config["NMS_POST_MAXSIZE"])
        rois = box_preds_all.new_zeros(batch_size, post, box_preds_all.shape[-1])
        roi_scores = box_preds_all.new_zeros(batch_size, post)
        roi_labels = torch.zeros(batch_size, post, dtype=torch.long, device=rois.device)
        for b in range(batch_size):
            box_preds, cls_preds = box_preds_all[b], cls_preds_all[b]
            scores, labels = torch.max(cls_preds, dim=1)
            selected = self._nms(box_preds, scores, labels, nms_config)
            n = selected.numel()
            rois[b, :n] = box_preds[selected]
            roi_scores[b, :n] = scores[selected]
            roi_labels[b, :n] = labels[selected] + 1
        batch_dict["rois"] = rois
        batch_dict["roi_scores"] = roi_scores
        batch_dict["roi_labels"] = roi_labels
        return batch_dict

    @staticmethod
    def _nms(
        boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, cfg: Mapping[str, Any]
    ) -> torch.Tensor:
        """Kept indices (score order, at most NMS_POST_MAXSIZE), class-agnostic or per class."""
        fn = NMS_FUNCTIONS[cfg["NMS_TYPE"]]
        pre, post = int(cfg["NMS_PRE_MAXSIZE"]), int(cfg["NMS_POST_MAXSIZE"])

        def run(idx: torch.Tensor) -> torch.Tensor:
            if idx.numel() == 0:
                return idx
            keep = fn(boxes[idx, :7], scores[idx], float(cfg["NMS_THRESH"]), pre, post)
            return idx[torch.as_tensor(keep, dtype=torch.long, device=idx.device)]

        all_idx = torch.arange(boxes.shape[0], device=boxes.device)
        if not cfg["MULTI_CLASSES_NMS"]:
            return run(all_idx)
        kept = torch.cat([run(all_idx[labels == c]) for c in torch.unique(labels)] + [all_idx[:0]])
        order = torch.argsort(scores[kept], descending=True, stable=True)
        return kept[order][:post]

    # ------------------------------------------------------------------------------ targets
    def assign_targets(self, batch_dict: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        """Sampled RoIs and targets (ProposalTargetLayer) with gt_of_rois (B, M, 8) moved into
        each RoI's canonical frame; gt_of_rois_src keeps the LiDAR-frame GT."""
        batch_size = int(batch_dict["batch_size"])
        with torch.no_grad():
            targets = self.proposal_target_layer(batch_dict)
        rois, gt_of_rois = targets["rois"], targets["gt_of_rois"]
        targets["gt_of_rois_src"] = gt_of_rois.clone().detach()
        roi_ry = rois[:, :, 6] % (2 * np.pi)
        gt_of_rois[:, :, 0:3] = gt_of_rois[:, :, 0:3] - rois[:, :, 0:3]
        gt_of_rois[:, :, 6] = gt_of_rois[:, :, 6] - roi_ry
        gt_of_rois = rotate_points_along_z(
            gt_of_rois.view(-1, 1, gt_of_rois.shape[-1]), -roi_ry.view(-1)
        ).view(batch_size, -1, gt_of_rois.shape[-1])
        # A GT facing the other way has the same corners: fold the heading into [-pi/2, pi/2].
        heading = gt_of_rois[:, :, 6] % (2 * np.pi)
        opposite = (heading > np.pi * 0.5) & (heading < np.pi * 1.5)
        heading = torch.where(opposite, (heading + np.pi) % (2 * np.pi), heading)
        heading = torch.where(heading > np.pi, heading - 2 * np.pi, heading)
        gt_of_rois[:, :, 6] = torch.clamp(heading, min=-np.pi / 2, max=np.pi / 2)
        targets["gt_of_rois"] = gt_of_rois
        return targets

    # ------------------------------------------------------------------------------ losses
    def get_box_reg_layer_loss(
        self, forward_ret_dict: Mapping[str, torch.Tensor]
    ) -> Tuple[torch.Tensor, Dict[str, float]]:
        """Smooth-L1 on the residual code over reg_valid RoIs (+ corner loss); (loss, tb)."""
        loss_cfg = self.model_cfg["LOSS_CONFIG"]
        weights = loss_cfg["LOSS_WEIGHTS"]
        code_size = self.box_coder.code_size
        reg_valid_mask = forward_ret_dict["reg_valid_mask"].view(-1)
        gt_ct = forward_ret_dict["gt_of_rois"][..., 0:code_size].reshape(-1, code_size)
        gt_src = forward_ret_dict["gt_of_rois_src"][..., 0:code_size].reshape(-1, code_size)
        rcnn_reg = forward_ret_dict["rcnn_reg"].reshape(-1, code_size)
        rois = forward_ret_dict["rois"][..., 0:code_size].reshape(-1, code_size)
        n = gt_ct.shape[0]
        fg_mask = reg_valid_mask > 0
        fg_sum = int(fg_mask.sum().item())

        anchors = rois.clone().detach()
        anchors[:, 0:3] = 0
        anchors[:, 6] = 0
        reg_targets = self.box_coder.encode_torch(gt_ct, anchors)
        loss_reg = self.reg_loss_func(rcnn_reg.unsqueeze(0), reg_targets.unsqueeze(0)).view(n, -1)
        loss_reg = (loss_reg * fg_mask.unsqueeze(-1).to(loss_reg.dtype)).sum() / max(fg_sum, 1)
        loss_reg = loss_reg * float(weights["rcnn_reg_weight"])
        tb = {"rcnn_loss_reg": float(loss_reg.item()), "rcnn_loss_corner": 0.0}

        if loss_cfg["CORNER_LOSS_REGULARIZATION"] and fg_sum > 0:
            fg_rois = rois[fg_mask]
            local = fg_rois.clone().detach()
            local[:, 0:3] = 0
            pred = self.box_coder.decode_torch(rcnn_reg[fg_mask], local)
            pred = rotate_points_along_z(pred.unsqueeze(1), fg_rois[:, 6]).squeeze(1)
            pred = torch.cat((pred[:, 0:3] + fg_rois[:, 0:3], pred[:, 3:]), dim=1)
            loss_corner = loss_utils.get_corner_loss_lidar(pred[:, 0:7], gt_src[fg_mask][:, 0:7])
            loss_corner = loss_corner.mean() * float(weights["rcnn_corner_weight"])
            loss_reg = loss_reg + loss_corner
            tb["rcnn_loss_corner"] = float(loss_corner.item())
        return loss_reg, tb

    def get_box_cls_layer_loss(
        self, forward_ret_dict: Mapping[str, torch.Tensor]
    ) -> Tuple[torch.Tensor, Dict[str, float]]:
        """BCE of sigmoid(rcnn_cls) against rcnn_cls_labels (labels < 0 ignored); (loss, tb)."""
        weights = self.model_cfg["LOSS_CONFIG"]["LOSS_WEIGHTS"]
        rcnn_cls = forward_ret_dict["rcnn_cls"].reshape(-1)
        labels = forward_ret_dict["rcnn_cls_labels"].reshape(-1).to(rcnn_cls.dtype)
        valid = (labels >= 0).to(rcnn_cls.dtype)
        # The logits form of BCE(sigmoid(x)): the same values, stable for large |x|.
        loss = F.binary_cross_entropy_with_logits(rcnn_cls, labels.clamp(min=0), reduction="none")
        loss = (loss * valid).sum() / torch.clamp(valid.sum(), min=1.0)
        loss = loss * float(weights["rcnn_cls_weight"])
        return loss, {"rcnn_loss_cls": float(loss.item())}

    def get_loss(self, tb_dict: Optional[Dict[str, float]] = None) -> Tuple[torch.Tensor, Dict]:
        """(rcnn_loss, tb_dict) with rcnn_loss_cls, rcnn_loss_reg, rcnn_loss_corner, rcnn_loss."""
        if self.forward_ret_dict is None:
            raise RuntimeError("RoI head: get_loss() needs a forward pass in training mode first")
        tb_dict = {} if tb_dict is None else tb_dict
        loss_cls, tb_cls = self.get_box_cls_layer_loss(self.forward_ret_dict)
        loss_reg, tb_reg = self.get_box_reg_layer_loss(self.forward_ret_dict)
        loss = loss_cls + loss_reg
        tb_dict.update(tb_cls)
        tb_dict.update(tb_reg)
        tb_dict["rcnn_loss"] = float(loss.item())
        return loss, tb_dict

    # ------------------------------------------------------------------------------ decoding
    def generate_predicted_boxes(
        self, batch_size: int, rois: torch.Tensor, cls_preds: torch.Tensor, box_preds: torch.Tensor
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """rois (B, N, 7 + C), cls_preds (B*N, K), box_preds (B*N, 7) ->
        batch_cls_preds (B, N, K), batch_box_preds (B, N, 7) in the LiDAR frame."""
        code_size = self.box_coder.code_size
        batch_cls_preds = cls_preds.view(batch_size, -1, cls_preds.shape[-1])
        rois7 = rois[..., 0:code_size].reshape(-1, code_size)
        local = rois7.clone().detach()
        local[:, 0:3] = 0
        boxes = self.box_coder.decode_torch(box_preds.view(-1, code_size), local)
        if boxes.shape[0] > 0:
            boxes = rotate_points_along_z(boxes.unsqueeze(1), rois7[:, 6]).squeeze(1)
        boxes = torch.cat((boxes[:, 0:3] + rois7[:, 0:3], boxes[:, 3:]), dim=1)
        return batch_cls_preds, boxes.view(batch_size, -1, code_size)
