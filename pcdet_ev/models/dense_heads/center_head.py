"""CenterPoint's dense head (OpenPCDet `dense_heads/center_head.py` semantics, CPU-friendly).

A shared 3x3 conv, then one `SeparateHead` per CLASS_NAMES_EACH_HEAD group predicting a class
heatmap and the box maps center (2), center_z (1), dim (3, log metres) and rot (2, cos / sin).
Submodule and parameter names are OpenPCDet's (`shared_conv.*`, `heads_list.{i}.{hm,center,
center_z,dim,rot}.*`), so its state dicts load.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn
from torch.nn.init import kaiming_normal_

from ...config import values
from ...config.errors import ConfigError
from ...config.keys import REQUIRED, Key, Section, read, required_keys
from ...ops.iou3d_nms import nms_normal, nms_rotated
from ...registry import DENSE_HEAD
from ...utils import loss_utils
from ..model_utils import centernet_utils
from ..module_config import check_module_cfg

__all__ = ["CenterHead", "CenterHeadConfig", "SeparateHead", "parse_center_head_cfg"]

_SECTION = "MODEL.DENSE_HEAD"
# The regression target layout is fixed ([off_x, off_y, z, log dims, cos, sin], then OpenPCDet's
# optional velocity (vx, vy)), so the heads and their order are too.
HEAD_ORDER = ("center", "center_z", "dim", "rot")
HEAD_ORDER_WITH_VEL = HEAD_ORDER + ("vel",)
_HEAD_CHANNELS = {"center": 2, "center_z": 1, "dim": 3, "rot": 2, "vel": 2}
# OpenPCDet's names (nms_gpu, nms_normal_gpu) and ours, as MODEL.POST_PROCESSING accepts.
_NMS_FUNCS: Dict[str, Callable[..., Any]] = {
    "nms_gpu": nms_rotated,
    "nms_rotated": nms_rotated,
    "nms_normal_gpu": nms_normal,
    "nms_normal": nms_normal,
}
_POST_UNSUPPORTED = {
    "USE_IOU_TO_RECTIFY_SCORE": "needs the 'iou' head, which CenterHead does not build",
    "IOU_RECTIFIER": "needs the 'iou' head, which CenterHead does not build",
}

# The declared keys (CONFIG_KEYS below): every nested section's table, the checks and defaults
# of parse_center_head_cfg. Numbers are Python ints / floats (numpy=False), an int may be
# written 4.0 (whole_float), as OpenPCDet's YAML sometimes does.
_HEAD_DICT_KEYS = {
    name: Section(
        Key("mapping", REQUIRED, f"the {name} branch"),
        {
            "out_channels": Key("int", REQUIRED, f"must be {channels}"),
            "num_conv": Key("int >= 1", REQUIRED, "convs of the branch (the last one predicts)"),
        },
    )
    for name, channels in _HEAD_CHANNELS.items()
}
_SEPARATE_HEAD_KEYS = {
    "HEAD_ORDER": Key("list of str", REQUIRED, "[center, center_z, dim, rot], optionally then vel"),
    "HEAD_DICT": Section(
        Key("mapping", REQUIRED, "a branch per HEAD_ORDER head (vel: TRAIN_WITH_SPEED; no iou)"),
        _HEAD_DICT_KEYS,
    ),
}
_TARGET_KEYS = {
    "FEATURE_MAP_STRIDE": Key("number >= 1e-9", REQUIRED, "BEV map stride in voxels"),
    "NUM_MAX_OBJS": Key("int >= 0", REQUIRED, "targets per sample and head"),
    "GAUSSIAN_OVERLAP": Key("number in (0, 1)", REQUIRED, "CornerNet min overlap (the radius)"),
    "MIN_RADIUS": Key("int >= 0", REQUIRED, "smallest Gaussian radius (cells)"),
}
_LOSS_WEIGHT_KEYS = {
    "cls_weight": Key("number >= 0", REQUIRED, "heatmap (focal) loss weight"),
    "loc_weight": Key("number >= 0", REQUIRED, "box regression loss weight"),
    "code_weights": Key(
        f"list of {centernet_utils.NUM_REG_CODES} (10 with vel) numbers",
        REQUIRED,
        "per regression code [off_x, off_y, z, log dx, log dy, log dz, cos, sin, (vx, vy)]",
    ),
}
_NMS_KEYS = {
    "NMS_TYPE": Key(
        "str", REQUIRED, "nms_gpu / nms_rotated (rotated) or nms_normal_gpu / nms_normal"
    ),
    "NMS_THRESH": Key("number >= 0", REQUIRED, "IoU above which the lower box goes"),
    "NMS_PRE_MAXSIZE": Key("int >= 0", REQUIRED, "boxes into NMS, by score"),
    "NMS_POST_MAXSIZE": Key("int >= 0", REQUIRED, "boxes kept"),
    "MULTI_CLASSES_NMS": Key("bool", False, "true: NMS per class within a head"),
}
_POST_KEYS = {
    "SCORE_THRESH": Key("number", REQUIRED, "boxes scoring above it are kept"),
    "POST_CENTER_LIMIT_RANGE": Key(
        "list of 6 numbers", REQUIRED, "[x0, y0, z0, x1, y1, z1]: box centres outside are dropped"
    ),
    "MAX_OBJ_PER_SAMPLE": Key("int >= 1", REQUIRED, "top-K heatmap peaks per head"),
    "NMS_CONFIG": Section(Key("mapping", REQUIRED, "NMS within each head"), _NMS_KEYS),
}
CONFIG_KEYS = {
    "CLASS_AGNOSTIC": Key(
        "bool",
        False,
        "read by the detector (num_class 1); true is refused (the heatmaps are per class)",
    ),
    "CLASS_NAMES_EACH_HEAD": Key(
        "list of lists of class names",
        REQUIRED,
        "one SeparateHead per group; each class of CLASS_NAMES in exactly one group (other names "
        "are dropped)",
    ),
    "SHARED_CONV_CHANNEL": Key(
        "int >= 1", REQUIRED, "channels of the shared 3x3 conv (OpenPCDet: 64)"
    ),
    "USE_BIAS_BEFORE_NORM": Key("bool", False, "convs followed by BatchNorm have a bias"),
    "NUM_HM_CONV": Key("int >= 1", REQUIRED, "convs of each heatmap branch"),
    "BN_EPS": Key("float >= 0", 1e-5, "BatchNorm2d eps of the whole head"),
    "BN_MOM": Key("float >= 0", 0.1, "BatchNorm2d momentum of the whole head"),
    "SEPARATE_HEAD_CFG": Section(
        Key("mapping", REQUIRED, "the box branches (fixed: the regression target layout)"),
        _SEPARATE_HEAD_KEYS,
    ),
    "TARGET_ASSIGNER_CONFIG": Section(
        Key("mapping", REQUIRED, "heatmap and box targets"), _TARGET_KEYS
    ),
    "LOSS_CONFIG": Section(
        Key("mapping", REQUIRED, "the loss"),
        {"LOSS_WEIGHTS": Section(Key("mapping", REQUIRED, "loss weights"), _LOSS_WEIGHT_KEYS)},
    ),
    "POST_PROCESSING": Section(Key("mapping", REQUIRED, "box decoding"), _POST_KEYS),
}
UNSUPPORTED_KEYS = {
    "IOU_REG_LOSS": "OpenPCDet's IoU branch and losses are not implemented",
}


@dataclass(frozen=True)
class CenterHeadConfig:
    """The validated values of a MODEL.DENSE_HEAD section (see CenterHead.CONFIG_KEYS)."""

    class_names_each_head: List[List[str]]
    shared_conv_channel: int
    use_bias_before_norm: bool
    num_hm_conv: int
    bn_eps: float
    bn_momentum: float
    head_dict: Dict[str, Dict[str, int]]
    feature_map_stride: float
    num_max_objs: int
    gaussian_overlap: float
    min_radius: int
    cls_weight: float
    loc_weight: float
    code_weights: List[float]
    score_thresh: float
    post_center_limit_range: List[float]
    max_obj_per_sample: int
    nms_type: str
    nms_thresh: float
    nms_pre_maxsize: int
    nms_post_maxsize: int
    multi_classes_nms: bool


def _section(
    parent: Mapping,
    key: str,
    declared: Mapping[str, Any],
    where: str,
    unsupported: Optional[Mapping[str, str]] = None,
) -> Mapping:
    """parent[key] (declared[key], a Section) checked: present, a mapping, only its declared
    keys, every required one there; ConfigError otherwise."""
    if key not in parent:
        raise ConfigError(f"{where}: missing required key {key!r}")
    path = f"{where}.{key}"
    section = values.mapping(parent[key], path)
    table = declared[key].keys
    values.check_keys(section, table, path, unsupported=unsupported, required=required_keys(table))
    return section


def _int(value: Any, path: str, low: int = 0) -> int:
    return values.integer(value, path, low=low, numpy=False, whole_float=True)


def _number(value: Any, path: str, low: Optional[float] = 0.0) -> float:
    return values.number(value, path, low=low, numpy=False)


def _numbers(value: Any, path: str, length: int) -> List[float]:
    return values.number_list(value, path, length=length, numpy=False, lists_only=True)


def _head_groups(cfg: Mapping, class_names: Sequence[str]) -> List[List[str]]:
    path = f"{_SECTION}.CLASS_NAMES_EACH_HEAD"
    groups = cfg["CLASS_NAMES_EACH_HEAD"]
    if (
        not isinstance(groups, (list, tuple))
        or not all(
            isinstance(g, (list, tuple)) and g and all(isinstance(n, str) for n in g)
            for g in groups
        )
        or not groups
    ):
        raise ConfigError(f"{path}: expected a list of non-empty lists of class names")
    # As OpenPCDet: a group keeps only the classes the dataset uses.
    kept = [[n for n in g if n in class_names] for g in groups]
    flat = [n for g in kept for n in g]
    if any(not g for g in kept) or sorted(flat) != sorted(class_names):
        raise ConfigError(
            f"{path}: every class of CLASS_NAMES {list(class_names)} must be in exactly one "
            f"head and every head needs one of them, got {[list(g) for g in groups]}"
        )
    return kept


def _head_dict(cfg: Mapping) -> Dict[str, Dict[str, int]]:
    sep = _section(cfg, "SEPARATE_HEAD_CFG", CONFIG_KEYS, _SECTION)
    path = f"{_SECTION}.SEPARATE_HEAD_CFG"
    head_dict = sep["HEAD_DICT"]
    if not isinstance(head_dict, Mapping):
        raise ConfigError(
            f"{path}.HEAD_DICT: expected a mapping name -> {{out_channels, num_conv}}"
        )
    for name in head_dict:
        if name not in _HEAD_CHANNELS:
            raise ConfigError(
                f"{path}.HEAD_DICT: head {name!r} not supported (supported: "
                f"{', '.join(HEAD_ORDER_WITH_VEL)})"
            )
    order = HEAD_ORDER_WITH_VEL if "vel" in head_dict else HEAD_ORDER
    missing = [n for n in order if n not in head_dict]
    if missing:
        raise ConfigError(f"{path}.HEAD_DICT: missing head(s) {', '.join(missing)}")
    if list(sep["HEAD_ORDER"]) != list(order):
        raise ConfigError(
            f"{path}.HEAD_ORDER: must be {list(order)} (the order of the regression "
            f"targets), got {sep['HEAD_ORDER']!r}"
        )
    out: Dict[str, Dict[str, int]] = {}
    for name in order:
        spec = _section(head_dict, name, _HEAD_DICT_KEYS, f"{path}.HEAD_DICT")
        where = f"{path}.HEAD_DICT.{name}"
        channels = _int(spec["out_channels"], f"{where}.out_channels")
        if channels != _HEAD_CHANNELS[name]:
            raise ConfigError(
                f"{where}.out_channels: must be {_HEAD_CHANNELS[name]}, got {channels}"
            )
        num_conv = _int(spec["num_conv"], f"{where}.num_conv", low=1)
        out[name] = {"out_channels": channels, "num_conv": num_conv}
    return out


def parse_center_head_cfg(cfg: Mapping, class_names: Sequence[str]) -> CenterHeadConfig:
    """Validates a MODEL.DENSE_HEAD section (nested keys included) against CONFIG_KEYS, the
    absent optional keys at their declared defaults; ConfigError on a missing, unknown,
    unsupported or ill-typed key."""
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{_SECTION}: expected a mapping, got {type(cfg).__name__}")
    missing = [k for k in required_keys(CONFIG_KEYS) if k not in cfg]
    if missing:
        raise ConfigError(f"{_SECTION}: missing required key(s) {', '.join(missing)}")

    def top(key: str) -> Any:
        return read(cfg, CONFIG_KEYS, key)

    if values.flag(top("CLASS_AGNOSTIC"), f"{_SECTION}.CLASS_AGNOSTIC"):
        raise ConfigError(
            f"{_SECTION}.CLASS_AGNOSTIC: true is not supported by CenterHead (its heatmaps are "
            "per class; NMS is already class-agnostic within a head)"
        )
    target = _section(cfg, "TARGET_ASSIGNER_CONFIG", CONFIG_KEYS, _SECTION)
    tpath = f"{_SECTION}.TARGET_ASSIGNER_CONFIG"
    loss = _section(cfg, "LOSS_CONFIG", CONFIG_KEYS, _SECTION)
    loss_keys = CONFIG_KEYS["LOSS_CONFIG"].keys
    weights = _section(loss, "LOSS_WEIGHTS", loss_keys, f"{_SECTION}.LOSS_CONFIG")
    wpath = f"{_SECTION}.LOSS_CONFIG.LOSS_WEIGHTS"
    post = _section(cfg, "POST_PROCESSING", CONFIG_KEYS, _SECTION, _POST_UNSUPPORTED)
    ppath = f"{_SECTION}.POST_PROCESSING"
    nms = _section(post, "NMS_CONFIG", _POST_KEYS, ppath)
    npath = f"{ppath}.NMS_CONFIG"
    if nms["NMS_TYPE"] not in _NMS_FUNCS:
        raise ConfigError(
            f"{npath}.NMS_TYPE: {nms['NMS_TYPE']!r} not supported (supported: "
            f"{', '.join(sorted(_NMS_FUNCS))}; circle_nms and class_specific_nms are not)"
        )
    head_dict = _head_dict(cfg)
    overlap = values.number(target["GAUSSIAN_OVERLAP"], f"{tpath}.GAUSSIAN_OVERLAP", numpy=False)
    if not values.in_range(overlap, 0, 1, low_open=True, high_open=True):
        raise ConfigError(f"{tpath}.GAUSSIAN_OVERLAP: expected a number in (0, 1), got {overlap}")
    return CenterHeadConfig(
        class_names_each_head=_head_groups(cfg, class_names),
        shared_conv_channel=_int(top("SHARED_CONV_CHANNEL"), f"{_SECTION}.SHARED_CONV_CHANNEL", 1),
        use_bias_before_norm=values.flag(
            top("USE_BIAS_BEFORE_NORM"), f"{_SECTION}.USE_BIAS_BEFORE_NORM"
        ),
        num_hm_conv=_int(top("NUM_HM_CONV"), f"{_SECTION}.NUM_HM_CONV", 1),
        bn_eps=_number(top("BN_EPS"), f"{_SECTION}.BN_EPS"),
        bn_momentum=_number(top("BN_MOM"), f"{_SECTION}.BN_MOM"),
        head_dict=head_dict,
        feature_map_stride=_number(
            target["FEATURE_MAP_STRIDE"], f"{tpath}.FEATURE_MAP_STRIDE", low=1e-9
        ),
        num_max_objs=_int(target["NUM_MAX_OBJS"], f"{tpath}.NUM_MAX_OBJS"),
        gaussian_overlap=overlap,
        min_radius=_int(target["MIN_RADIUS"], f"{tpath}.MIN_RADIUS"),
        cls_weight=_number(weights["cls_weight"], f"{wpath}.cls_weight"),
        loc_weight=_number(weights["loc_weight"], f"{wpath}.loc_weight"),
        code_weights=_numbers(
            weights["code_weights"],
            f"{wpath}.code_weights",
            centernet_utils.NUM_REG_CODES + (2 if "vel" in head_dict else 0),
        ),
        score_thresh=_number(post["SCORE_THRESH"], f"{ppath}.SCORE_THRESH", low=None),
        post_center_limit_range=_numbers(
            post["POST_CENTER_LIMIT_RANGE"], f"{ppath}.POST_CENTER_LIMIT_RANGE", 6
        ),
        max_obj_per_sample=_int(post["MAX_OBJ_PER_SAMPLE"], f"{ppath}.MAX_OBJ_PER_SAMPLE", 1),
        nms_type=nms["NMS_TYPE"],
        nms_thresh=_number(nms["NMS_THRESH"], f"{npath}.NMS_THRESH"),
        nms_pre_maxsize=_int(nms["NMS_PRE_MAXSIZE"], f"{npath}.NMS_PRE_MAXSIZE"),
        nms_post_maxsize=_int(nms["NMS_POST_MAXSIZE"], f"{npath}.NMS_POST_MAXSIZE"),
        multi_classes_nms=values.flag(
            read(nms, _NMS_KEYS, "MULTI_CLASSES_NMS"), f"{npath}.MULTI_CLASSES_NMS"
        ),
    )


class SeparateHead(nn.Module):
    """One branch per entry of `sep_head_dict` {name: {out_channels, num_conv}}: (num_conv - 1)
    x (Conv3x3, norm, ReLU) then a Conv3x3 to out_channels. Branches whose name contains 'hm'
    start with bias `init_bias` on the last conv; the others get kaiming-normal weights and
    zero biases (OpenPCDet)."""

    def __init__(
        self,
        *,
        input_channels: int,
        sep_head_dict: Mapping[str, Mapping[str, int]],
        init_bias: float = -2.19,
        use_bias: bool = False,
        norm_func: Optional[Callable[[int], nn.Module]] = None,
    ) -> None:
        super().__init__()
        self.sep_head_dict = {name: dict(spec) for name, spec in sep_head_dict.items()}
        norm = norm_func or nn.BatchNorm2d
        for name, spec in self.sep_head_dict.items():
            layers: List[nn.Module] = []
            for _ in range(int(spec["num_conv"]) - 1):
                layers.append(
                    nn.Sequential(
                        nn.Conv2d(input_channels, input_channels, 3, 1, 1, bias=use_bias),
                        norm(input_channels),
                        nn.ReLU(),
                    )
                )
            layers.append(nn.Conv2d(input_channels, int(spec["out_channels"]), 3, 1, 1, bias=True))
            branch = nn.Sequential(*layers)
            if "hm" in name:
                # -2.19 = logit(0.1): the heatmap starts near the background rate (focal-loss init).
                nn.init.constant_(branch[-1].bias, init_bias)
            else:
                for m in branch.modules():
                    if isinstance(m, nn.Conv2d):
                        kaiming_normal_(m.weight)
                        if m.bias is not None:
                            nn.init.constant_(m.bias, 0)
            self.add_module(name, branch)

    def forward(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        """x: (B, C, H, W) -> {name: (B, out_channels, H, W)}."""
        return {name: getattr(self, name)(x) for name in self.sep_head_dict}


@DENSE_HEAD.register
class CenterHead(nn.Module):
    """CenterPoint head: per-class gaussian heatmaps plus box regression at object centres.

    batch_dict keys:
        required: ``spatial_features_2d`` (B, C, H, W) float at stride FEATURE_MAP_STRIDE of the
        voxel grid; in training also ``gt_boxes`` (B, G, 8) float [x, y, z, dx, dy, dz,
        heading, class] (class 1-based into class_names, last column; all-zero rows pad; with a
        vel head (B, G, 10) [box 7, vx, vy, class], DATA_CONFIG.TRAIN_WITH_SPEED).
        added (eval, or always when predict_boxes_when_training): without predict_boxes_when_
        training ``final_box_dicts``, B dicts {pred_boxes (K, 7) float ((K, 9) [box 7, vx, vy]
        with vel), pred_scores (K,) float,
        pred_labels (K,) int64 1-based}; with it ``rois`` (B, N, 7), ``roi_scores`` (B, N),
        ``roi_labels`` (B, N) int64 1-based (0 pads), N = max(1, most boxes in a sample).
        Decoded boxes carry no gradient.

    Differences from OpenPCDet: gt_boxes are not modified in place (OpenPCDet rewrites the class
    column per head); HEAD_DICT is center / center_z / dim / rot, optionally vel (no iou);
    NMS_TYPE circle_nms and class_specific_nms are refused; a K above the number of cells is
    capped instead of failing in torch.topk.
    """

    CONFIG_KEYS = CONFIG_KEYS
    UNSUPPORTED_KEYS = UNSUPPORTED_KEYS
    # the batch_dict keys forward reads / adds or replaces (docs/BATCH_DICT.md): gt_boxes in
    # training; rois ... with a RoI head after it, final_box_dicts without one
    BATCH_READS = ("spatial_features_2d", "gt_boxes")
    BATCH_WRITES = ("rois", "roi_scores", "roi_labels", "final_box_dicts")

    @classmethod
    def check_config(cls, model_cfg: Mapping[str, Any], context: Mapping[str, Any]) -> None:
        """Load-time check (models.module_config.check_model_keys): every nested key, against
        the config's CLASS_NAMES when it has them."""
        if context.get("class_names") is not None:
            parse_center_head_cfg(model_cfg, list(context["class_names"]))

    def __init__(
        self,
        model_cfg: Mapping[str, Any],
        input_channels: int,
        num_class: int,
        class_names: Sequence[str],
        grid_size: Sequence[int],
        point_cloud_range: Sequence[float],
        voxel_size: Sequence[float],
        predict_boxes_when_training: bool = False,
    ) -> None:
        super().__init__()
        check_module_cfg(type(self), model_cfg, _SECTION)
        cfg = parse_center_head_cfg(model_cfg, class_names)
        if not values.is_int(input_channels) or input_channels < 1:
            raise ValueError(f"input_channels: expected a positive int, got {input_channels!r}")
        self.model_cfg = model_cfg
        self.cfg = cfg
        self.num_class = num_class
        self.class_names = list(class_names)
        self.grid_size = np.asarray(grid_size, dtype=np.int64)
        self.point_cloud_range = np.asarray(point_cloud_range, dtype=np.float64)
        self.voxel_size = np.asarray(voxel_size, dtype=np.float64)
        shapes = (self.grid_size.shape, self.point_cloud_range.shape, self.voxel_size.shape)
        if shapes != ((3,), (6,), (3,)):
            raise ValueError(
                "CenterHead: expected grid_size (3,), point_cloud_range (6,), voxel_size (3,), "
                f"got {shapes}"
            )
        self.feature_map_stride = cfg.feature_map_stride
        self.with_vel = "vel" in cfg.head_dict
        self.head_order = HEAD_ORDER_WITH_VEL if self.with_vel else HEAD_ORDER
        self.class_names_each_head = cfg.class_names_each_head
        # Per head: local 0-based class -> global 0-based index into class_names.
        self.class_id_mapping_each_head = [
            [self.class_names.index(n) for n in names] for names in self.class_names_each_head
        ]

        norm_func = partial(nn.BatchNorm2d, eps=cfg.bn_eps, momentum=cfg.bn_momentum)
        channels = cfg.shared_conv_channel
        self.shared_conv = nn.Sequential(
            nn.Conv2d(int(input_channels), channels, 3, 1, 1, bias=cfg.use_bias_before_norm),
            norm_func(channels),
            nn.ReLU(),
        )
        self.separate_head_cfg = model_cfg["SEPARATE_HEAD_CFG"]
        self.heads_list = nn.ModuleList()
        for names in self.class_names_each_head:
            head_dict = copy.deepcopy(cfg.head_dict)
            head_dict["hm"] = {"out_channels": len(names), "num_conv": cfg.num_hm_conv}
            self.heads_list.append(
                SeparateHead(
                    input_channels=channels,
                    sep_head_dict=head_dict,
                    init_bias=-2.19,
                    use_bias=cfg.use_bias_before_norm,
                    norm_func=norm_func,
                )
            )
        self.predict_boxes_when_training = bool(predict_boxes_when_training)
        self.forward_ret_dict: Dict[str, Any] = {}
        self.hm_loss_func = loss_utils.FocalLossCenterNet()
        self.reg_loss_func = loss_utils.RegLossCenterNet()

    # ------------------------------------------------------------------ targets

    def assign_targets(
        self, gt_boxes: torch.Tensor, feature_map_size: Sequence[int]
    ) -> Dict[str, List[torch.Tensor]]:
        """Targets of every head: gt_boxes (B, G, 8+) float (class last, 1-based; 0 pads),
        feature_map_size (H, W). Returns lists over heads of heatmaps (B, C_head, H, W),
        target_boxes (B, NUM_MAX_OBJS, 8) (10 with vel), inds (B, NUM_MAX_OBJS) int64 and masks
        (B, NUM_MAX_OBJS) int64, on gt_boxes' device."""
        height, width = int(feature_map_size[0]), int(feature_map_size[1])
        if gt_boxes.ndim != 3 or gt_boxes.shape[-1] < (10 if self.with_vel else 8):
            need = "(B, G, 10) [box 7, vx, vy, class] (the vel head: DATA_CONFIG.TRAIN_WITH_SPEED)"
            raise ValueError(
                f"gt_boxes: expected {need if self.with_vel else '(B, G, 8+) [box 7, ..., class]'}"
                f", got {tuple(gt_boxes.shape)}"
            )
        gt = gt_boxes.detach().cpu().numpy().astype(np.float32, copy=False)
        labels = gt[..., -1].astype(np.int64)
        if labels.size and (labels.min() < 0 or labels.max() > len(self.class_names)):
            raise ValueError(
                f"gt_boxes: class indices must lie in 0..{len(self.class_names)} (0 pads, 1-based "
                f"into {self.class_names}), got {labels.min()}..{labels.max()}"
            )
        tcfg = self.cfg
        ret: Dict[str, List[torch.Tensor]] = {
            "heatmaps": [],
            "target_boxes": [],
            "inds": [],
            "masks": [],
        }
        for mapping in self.class_id_mapping_each_head:
            # global 1-based class -> 1-based class within this head, 0 where not in the head.
            to_local = np.zeros(len(self.class_names) + 1, dtype=np.int64)
            to_local[np.asarray(mapping, dtype=np.int64) + 1] = np.arange(1, len(mapping) + 1)
            per_sample = []
            for b in range(gt.shape[0]):
                local = to_local[labels[b]]
                keep = local > 0
                extras = gt[b, keep, 7:9] if self.with_vel else gt[b, keep, 7:7]
                boxes = np.concatenate(
                    [gt[b, keep, :7], extras, local[keep, None].astype(np.float32)], axis=1
                )
                per_sample.append(
                    centernet_utils.assign_target_of_single_head(
                        boxes,
                        num_classes=len(mapping),
                        feature_map_size=(width, height),
                        feature_map_stride=tcfg.feature_map_stride,
                        point_cloud_range=self.point_cloud_range,
                        voxel_size=self.voxel_size,
                        num_max_objs=tcfg.num_max_objs,
                        gaussian_overlap=tcfg.gaussian_overlap,
                        min_radius=tcfg.min_radius,
                    )
                )
            for key, pos in (("heatmaps", 0), ("target_boxes", 1), ("inds", 2), ("masks", 3)):
                stacked = np.stack([t[pos] for t in per_sample], axis=0)
                ret[key].append(torch.from_numpy(stacked).to(gt_boxes.device))
        return ret

    # ------------------------------------------------------------------ loss

    @staticmethod
    def sigmoid(x: torch.Tensor) -> torch.Tensor:
        """sigmoid clamped to [1e-4, 1 - 1e-4], so the focal loss's logs stay finite."""
        return torch.clamp(x.sigmoid(), min=1e-4, max=1 - 1e-4)

    def get_loss(self) -> Tuple[torch.Tensor, Dict[str, float]]:
        """(loss scalar tensor, tb_dict) of the last training forward; tb_dict has floats
        hm_loss_head_{i}, loc_loss_head_{i} and rpn_loss (the total)."""
        if "target_dicts" not in self.forward_ret_dict:
            raise RuntimeError("CenterHead.get_loss: call forward in training mode first")
        pred_dicts = self.forward_ret_dict["pred_dicts"]
        targets = self.forward_ret_dict["target_dicts"]
        tb_dict: Dict[str, float] = {}
        loss = None
        for idx, pred in enumerate(pred_dicts):
            hm_loss = self.hm_loss_func(self.sigmoid(pred["hm"]), targets["heatmaps"][idx])
            hm_loss = hm_loss * self.cfg.cls_weight
            pred_boxes = torch.cat([pred[name] for name in self.head_order], dim=1)
            reg_loss = self.reg_loss_func(
                pred_boxes,
                targets["masks"][idx],
                targets["inds"][idx],
                targets["target_boxes"][idx],
            )
            code_weights = reg_loss.new_tensor(self.cfg.code_weights)
            loc_loss = (reg_loss * code_weights).sum() * self.cfg.loc_weight
            head_loss = hm_loss + loc_loss
            loss = head_loss if loss is None else loss + head_loss
            tb_dict[f"hm_loss_head_{idx}"] = hm_loss.item()
            tb_dict[f"loc_loss_head_{idx}"] = loc_loss.item()
        tb_dict["rpn_loss"] = loss.item()
        return loss, tb_dict

    # ------------------------------------------------------------------ decoding

    def _nms(self, boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """Kept indices (k,) int64 into boxes (N, 7) / scores (N,): class-agnostic, or per class
        with MULTI_CLASSES_NMS (classes in ascending order, each by score)."""
        nms_cfg = self.cfg
        nms_func = _NMS_FUNCS[nms_cfg.nms_type]

        def run(idx: torch.Tensor) -> torch.Tensor:
            keep = nms_func(
                boxes[idx],
                scores[idx],
                nms_cfg.nms_thresh,
                nms_cfg.nms_pre_maxsize,
                nms_cfg.nms_post_maxsize,
            )
            return idx[keep.to(idx.device)]

        all_idx = torch.arange(boxes.shape[0], device=boxes.device)
        if boxes.shape[0] == 0:
            return all_idx
        if not nms_cfg.multi_classes_nms:
            return run(all_idx)
        kept = [run(all_idx[labels == k]) for k in torch.unique(labels).tolist()]
        return torch.cat(kept)

    @torch.no_grad()
    def generate_predicted_boxes(
        self, batch_size: int, pred_dicts: List[Dict[str, torch.Tensor]]
    ) -> List[Dict[str, torch.Tensor]]:
        """Decoded, NMS'ed boxes: a list of batch_size dicts {pred_boxes (K, 7), pred_scores
        (K,), pred_labels (K,) int64 1-based into class_names}, heads concatenated in order."""
        c = self.cfg
        out: List[Dict[str, List[torch.Tensor]]] = [
            {"pred_boxes": [], "pred_scores": [], "pred_labels": []} for _ in range(batch_size)
        ]
        for idx, pred in enumerate(pred_dicts):
            decoded = centernet_utils.decode_bbox_from_heatmap(
                heatmap=pred["hm"].sigmoid(),
                rot_cos=pred["rot"][:, 0:1],
                rot_sin=pred["rot"][:, 1:2],
                center=pred["center"],
                center_z=pred["center_z"],
                dim=pred["dim"].exp(),
                point_cloud_range=self.point_cloud_range,
                voxel_size=self.voxel_size,
                feature_map_stride=self.feature_map_stride,
                K=c.max_obj_per_sample,
                score_thresh=c.score_thresh,
                post_center_limit_range=c.post_center_limit_range,
                vel=pred["vel"] if self.with_vel else None,
            )
            mapping = torch.as_tensor(
                self.class_id_mapping_each_head[idx], dtype=torch.long, device=pred["hm"].device
            )
            for b, det in enumerate(decoded):
                local = det["pred_labels"].long()
                selected = self._nms(det["pred_boxes"], det["pred_scores"], local)
                out[b]["pred_boxes"].append(det["pred_boxes"][selected])
                out[b]["pred_scores"].append(det["pred_scores"][selected])
                out[b]["pred_labels"].append(mapping[local[selected]] + 1)
        return [{key: torch.cat(parts, dim=0) for key, parts in d.items()} for d in out]

    @staticmethod
    def reorder_rois_for_refining(
        batch_size: int, pred_dicts: List[Dict[str, torch.Tensor]]
    ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Pads per-sample boxes into rois (B, N, 7), roi_scores (B, N), roi_labels (B, N)
        int64 with N = max(1, most boxes in a sample); padding is zeros (label 0)."""
        num_max_rois = max([1] + [len(d["pred_boxes"]) for d in pred_dicts])
        ref = pred_dicts[0]["pred_boxes"]
        rois = ref.new_zeros((batch_size, num_max_rois, 7))  # a RoI is a box (vel dropped)
        roi_scores = ref.new_zeros((batch_size, num_max_rois))
        roi_labels = ref.new_zeros((batch_size, num_max_rois), dtype=torch.long)
        for b, d in enumerate(pred_dicts):
            n = len(d["pred_boxes"])
            rois[b, :n] = d["pred_boxes"][:, :7]
            roi_scores[b, :n] = d["pred_scores"]
            roi_labels[b, :n] = d["pred_labels"]
        return rois, roi_scores, roi_labels

    # ------------------------------------------------------------------ forward

    def _check_feature_map(self, feats: torch.Tensor) -> None:
        if feats.ndim != 4:
            raise ValueError(
                f"spatial_features_2d: expected (B, C, H, W), got {tuple(feats.shape)}"
            )
        expected = self.grid_size[:2] / self.feature_map_stride  # (x, y) = (W, H)
        got = np.array([feats.shape[3], feats.shape[2]], dtype=np.float64)
        # Backbones round odd sizes either way; more than one cell off is a wrong stride.
        if np.any(np.abs(got - expected) >= 1):
            raise ValueError(
                f"spatial_features_2d: (H, W) = {tuple(feats.shape[2:])} does not match grid "
                f"size {tuple(self.grid_size[:2])} (x, y) / {_SECTION}.TARGET_ASSIGNER_CONFIG."
                f"FEATURE_MAP_STRIDE {self.feature_map_stride}"
            )

    def forward(self, batch_dict: Dict[str, Any]) -> Dict[str, Any]:
        """Predicts the maps, assigns targets in training and decodes boxes when needed (see
        the class docstring for the keys)."""
        feats = batch_dict["spatial_features_2d"]
        self._check_feature_map(feats)
        x = self.shared_conv(feats)
        pred_dicts = [head(x) for head in self.heads_list]
        if self.training:
            if "gt_boxes" not in batch_dict:
                raise KeyError("CenterHead: training needs batch_dict['gt_boxes'] (B, G, 8)")
            self.forward_ret_dict["target_dicts"] = self.assign_targets(
                batch_dict["gt_boxes"], feature_map_size=feats.shape[2:]
            )
        else:
            self.forward_ret_dict.pop("target_dicts", None)
        self.forward_ret_dict["pred_dicts"] = pred_dicts

        if not self.training or self.predict_boxes_when_training:
            final = self.generate_predicted_boxes(feats.shape[0], pred_dicts)
            if self.predict_boxes_when_training:
                rois, roi_scores, roi_labels = self.reorder_rois_for_refining(feats.shape[0], final)
                batch_dict["rois"] = rois
                batch_dict["roi_scores"] = roi_scores
                batch_dict["roi_labels"] = roi_labels
            else:
                batch_dict["final_box_dicts"] = final
        return batch_dict
