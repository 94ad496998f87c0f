"""RGBLiDARRoIHead: active-time RoI refinement by RoI grid pooling of voxel features and image
features sampled at the projected grid points (Voxel R-CNN / LoGoNet-style).

Reads from batch_dict (torch tensors on the model's device):
  - ``rois (B, R, 7)``, ``roi_scores (B, R)``, ``roi_labels (B, R)`` long 1-based (0 = padding);
    without ``rois``, ``batch_box_preds`` / ``batch_cls_preds`` go through ``proposal_layer``.
  - ``batch_size`` int; ``points (N, 1 + 3 + C)`` [b, x, y, z, ...] (QUERY_POINTS centroids).
  - ``multi_scale_3d_features`` {name: SparseConvTensor} and ``multi_scale_3d_strides``
    {name: int} for every FEATURES_SOURCE.
  - with the image branch: ``image_features (B, Ci, Hf, Wf)``, ``image_features_stride`` int,
    ``calib_K (B, 3, 3)``, ``T_cam_lidar (B, 4, 4)``, ``image_shape (B, 2)`` (H, W).
  - training: ``gt_boxes (B, G, 8)`` [box 7, class 1-based], zero rows = padding.
Writes:
  - ``batch_cls_preds (B, R', 1)`` logits, ``batch_box_preds (B, R', 7)``,
    ``cls_preds_normalized`` False (R' = ROI_PER_IMAGE in training, else R);
  - training: ``rois``, ``roi_scores``, ``roi_labels`` replaced by the sampled RoIs, and
    ``self.forward_ret_dict`` for ``get_loss``;
  - ``voxel_centroids`` {name: {xyz (M, 3) float32, batch_idx (M,) long, site_index (M,) long}}
    (QUERY_POINTS centroids; reused when already present, e.g. by the stage-2 head).

Voxel-point centroids (LoGoNet / V3D-EF): the mean of the raw points of each voxel of a level's
stride (``voxel_point_centroids``), kept where that voxel is a non-empty site of the level's
sparse tensor, carrying the site's feature. ``VoxelRCNNHead`` (registered too) is the same head
with OpenPCDet's Voxel R-CNN defaults: voxel centres as query points and the pre-MLP block.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ...config.keys import Key, Section
from ...config.keys import defaults as declared_defaults
from ...ops.voxelize import voxel_point_centroids
from ...registry import ROI_HEAD
from ...utils.common_utils import get_voxel_centers
from ..backbones_3d.spconv_backbone import LEVEL_STRIDES
from ..model_utils.roi_grid_pool import (
    POOL_METHODS,
    NeighborVoxelSAModuleMSG,
    StackSAModuleMSG,
    get_global_grid_points_of_roi,
    sample_image_features,
)
from ..module_config import check_module_cfg
from .roi_head_template import (
    RoIHeadTemplate,
    check,
    grid_level_keys,
    make_fc_layers,
    resolve_section,
    resolve_template_cfg,
    template_config_keys,
)

__all__ = ["RGBLiDARRoIHead", "VoxelRCNNHead"]

_PATH = "MODEL.ROI_HEAD"

LAYER_KEYS: Dict[str, Key] = {
    "MLPS": Key("list of [int, ...], one per radius", [[16, 16], [16, 16]], "MLP widths per ball"),
    "POOL_RADIUS": Key("list of number > 0", [0.8, 1.2], "ball radii (m)"),
    "NSAMPLE": Key("list of int >= 1, one per radius", [8, 8], "neighbours per ball"),
    "POOL_METHOD": Key("str", "max_pool", "max_pool or avg_pool"),
    "QUERY_RANGES": Key(
        "list of [z, y, x] per radius or null",
        None,
        "OpenPCDet's voxel-query window; accepted when it does not bind",
    ),
}
LAYER_UNSUPPORTED = {"USE_DENSITY": "LoGoHead's KDE density feature is not implemented"}
_GRID_LEVELS = grid_level_keys(LAYER_KEYS, "one entry per FEATURES_SOURCE level")
GRID_POOL_KEYS: Dict[str, Any] = {
    **{k: v for k, v in _GRID_LEVELS.items() if k != "POOL_LAYERS"},
    "PRE_MLP": Key("bool", False, "true: the Voxel R-CNN block (a pre-MLP per level)"),
    "QUERY_POINTS": Key("str", "centroids", "centroids (voxel-point centroids) or voxel_centers"),
    "POOL_LAYERS": _GRID_LEVELS["POOL_LAYERS"],
}
IMAGE_KEYS: Dict[str, Key] = {
    "ENABLED": Key("bool", True, "used when an image backbone gives image_channels > 0"),
    "MLPS": Key("list of int >= 1", [32], "per-grid-point MLP on the sampled image features"),
    "POOL": Key("str", "concat", "concat or max over the grid points"),
}
HEAD_KEYS: Dict[str, Key] = {
    "CLASS_AGNOSTIC": Key("bool", True, "must be true (one class-agnostic score and box)"),
    "SHARED_FC": Key("list of int >= 1", [256, 256], "Linear+BN+ReLU on the flattened grid"),
    "CLS_FC": Key("list of int >= 1", [256, 256], "the score branch before its Linear(., 1)"),
    "REG_FC": Key("list of int >= 1", [256, 256], "the box branch before its Linear(., 7)"),
    "DP_RATIO": Key("number in [0, 1)", 0.3, "dropout between FC layers"),
}


def _head_config_keys(grid_pool_keys: Mapping[str, Any]) -> Dict[str, Any]:
    return {
        **HEAD_KEYS,
        "ROI_GRID_POOL": Section(
            Key("mapping", {}, "RoI grid pooling of the voxel features"),
            grid_pool_keys,
        ),
        "IMAGE_FUSION": Section(
            Key("mapping", {}, "image features at the projected grid points"),
            IMAGE_KEYS,
        ),
        **template_config_keys(),
    }


LAYER_DEFAULTS: Dict[str, Any] = declared_defaults(LAYER_KEYS)
GRID_POOL_DEFAULTS: Dict[str, Any] = declared_defaults(GRID_POOL_KEYS)
IMAGE_DEFAULTS: Dict[str, Any] = declared_defaults(IMAGE_KEYS)
HEAD_DEFAULTS: Dict[str, Any] = declared_defaults(HEAD_KEYS)
# VoxelRCNNHead: OpenPCDet's Voxel R-CNN defaults (voxel centres, the pre-MLP block).
VOXEL_RCNN_GRID_POOL_KEYS: Dict[str, Any] = {
    **GRID_POOL_KEYS,
    "PRE_MLP": replace(GRID_POOL_KEYS["PRE_MLP"], default=True),
    "QUERY_POINTS": replace(GRID_POOL_KEYS["QUERY_POINTS"], default="voxel_centers"),
}


@ROI_HEAD.register
class RGBLiDARRoIHead(RoIHeadTemplate):
    """RoI grid pooling of voxel(-centroid) features (+ image features) -> IoU score + box."""

    CONFIG_KEYS = _head_config_keys(GRID_POOL_KEYS)
    GRID_POOL_DEFAULTS = GRID_POOL_DEFAULTS
    # the batch_dict keys forward reads / adds or replaces (docs/BATCH_DICT.md). Training
    # replaces rois / roi_scores / roi_labels with the sampled ones; without rois (no dense head
    # giving them) the proposal layer makes them from batch_box_preds / batch_cls_preds.
    BATCH_READS = (
        "batch_size",
        "rois",
        "roi_scores",
        "roi_labels",
        "gt_boxes",
        "points",
        "multi_scale_3d_features",
        "multi_scale_3d_strides",
        "voxel_centroids",
        "image_features",
        "image_features_stride",
        "image_shape",
        "calib_K",
        "T_cam_lidar",
        "batch_box_preds",
        "batch_cls_preds",
    )
    BATCH_WRITES = (
        "rois",
        "roi_scores",
        "roi_labels",
        "voxel_centroids",
        "batch_box_preds",
        "batch_cls_preds",
        "cls_preds_normalized",
    )

    def __init__(
        self,
        *,
        model_cfg: Mapping[str, Any],
        input_channels: int,
        backbone_channels: Mapping[str, int],
        point_cloud_range: Sequence[float],
        voxel_size: Sequence[float],
        num_class: int = 1,
        image_channels: int = 0,
    ) -> None:
        """model_cfg: MODEL.ROI_HEAD; input_channels: the backbone's num_point_features (unused:
        the pooled widths come from backbone_channels); backbone_channels {x_conv1..4: C};
        point_cloud_range (6,), voxel_size (3,); image_channels: Ci of image_features, 0 = none."""
        cfg = self.resolve_config(model_cfg, num_class=num_class, image_channels=image_channels)
        super().__init__(model_cfg=cfg, num_class=1)
        self.point_cloud_range = np.asarray(point_cloud_range, dtype=np.float32).reshape(6)
        self.voxel_size = np.asarray(voxel_size, dtype=np.float32).reshape(3)
        self.input_channels = int(input_channels)
        pool_cfg = cfg["ROI_GRID_POOL"]
        self.pool_cfg = pool_cfg
        self.grid_size = pool_cfg["GRID_SIZE"]

        self.roi_grid_pool_layers = nn.ModuleList()
        c_out = 0
        for src in pool_cfg["FEATURES_SOURCE"]:
            check(
                src in backbone_channels,
                f"{_PATH}.ROI_GRID_POOL.FEATURES_SOURCE",
                f"{src!r} is not a backbone level (have: {sorted(backbone_channels)})",
            )
            layer_cfg = pool_cfg["POOL_LAYERS"][src]
            block = NeighborVoxelSAModuleMSG if pool_cfg["PRE_MLP"] else StackSAModuleMSG
            layer = block(
                in_channels=int(backbone_channels[src]),
                radii=layer_cfg["POOL_RADIUS"],
                nsamples=layer_cfg["NSAMPLE"],
                mlps=layer_cfg["MLPS"],
                pool_method=layer_cfg["POOL_METHOD"],
            )
            self.roi_grid_pool_layers.append(layer)
            c_out += layer.out_channels
        self.lidar_channels = c_out
        self._check_query_ranges()
        g3 = self.grid_size**3

        image_cfg = cfg["IMAGE_FUSION"]
        self.use_image = bool(image_cfg["ENABLED"]) and int(image_channels) > 0
        self.image_channels = int(image_channels)
        pre_channel = g3 * c_out
        if self.use_image:
            self.image_mlp, c_img = make_fc_layers(self.image_channels, image_cfg["MLPS"], 0.0)
            pre_channel += g3 * c_img if image_cfg["POOL"] == "concat" else c_img

        dp = float(cfg["DP_RATIO"])
        self.shared_fc_layer, pre_channel = make_fc_layers(pre_channel, cfg["SHARED_FC"], dp)
        self.cls_fc_layers, cls_pre = make_fc_layers(pre_channel, cfg["CLS_FC"], dp)
        self.cls_pred_layer = nn.Linear(cls_pre, self.num_class, bias=True)
        self.reg_fc_layers, reg_pre = make_fc_layers(pre_channel, cfg["REG_FC"], dp)
        self.reg_pred_layer = nn.Linear(reg_pre, self.box_coder.code_size * self.num_class)
        self.init_weights()

    # ------------------------------------------------------------------------------ config
    @classmethod
    def resolve_config(
        cls, model_cfg: Mapping[str, Any], *, num_class: int = 1, image_channels: int = 0
    ) -> Dict[str, Any]:
        """MODEL.ROI_HEAD with defaults filled in, every nested key checked (ConfigError); no
        tensors built, so a tool checks a config with it before building anything."""
        check_module_cfg(cls, model_cfg, _PATH)
        cfg = resolve_section(
            {k: v for k, v in model_cfg.items() if k != "NAME"},
            {
                **HEAD_DEFAULTS,
                "ROI_GRID_POOL": None,
                "IMAGE_FUSION": None,
                "NMS_CONFIG": None,
                "TARGET_CONFIG": None,
                "LOSS_CONFIG": None,
            },
            _PATH,
        )
        cfg.update(resolve_template_cfg(model_cfg, _PATH))
        cfg["ROI_GRID_POOL"] = cls._resolve_grid_pool(model_cfg.get("ROI_GRID_POOL", None))
        cfg["IMAGE_FUSION"] = cls._resolve_image(
            model_cfg.get("IMAGE_FUSION", None), int(image_channels)
        )
        check(
            bool(cfg["CLASS_AGNOSTIC"]) and int(num_class) == 1,
            f"{_PATH}.CLASS_AGNOSTIC",
            f"not supported: per-class heads (CLASS_AGNOSTIC False, num_class {num_class})",
        )
        for key in ("SHARED_FC", "CLS_FC", "REG_FC"):
            value = cfg[key]
            check(
                isinstance(value, list) and all(isinstance(w, int) and w > 0 for w in value),
                f"{_PATH}.{key}",
                f"expected a list of positive ints, got {value!r}",
            )
        dp_ok = isinstance(cfg["DP_RATIO"], (int, float)) and 0 <= cfg["DP_RATIO"] < 1
        check(dp_ok, f"{_PATH}.DP_RATIO", f"expected a number in [0, 1), got {cfg['DP_RATIO']!r}")
        return cfg

    @classmethod
    def check_config(cls, model_cfg: Mapping[str, Any], context: Mapping[str, Any]) -> None:
        """Load-time check (models.module_config.check_model_keys): `context` says whether the
        model has an image backbone."""
        cls.resolve_config(model_cfg, image_channels=int(bool(context.get("has_image_backbone"))))

    @classmethod
    def _resolve_grid_pool(cls, raw: Any) -> Dict[str, Any]:
        path = f"{_PATH}.ROI_GRID_POOL"
        cfg = resolve_section(raw, cls.GRID_POOL_DEFAULTS, path)
        sources = cfg["FEATURES_SOURCE"]
        check(
            isinstance(sources, list) and len(sources) > 0,
            f"{path}.FEATURES_SOURCE",
            f"expected a non-empty list of level names, got {sources!r}",
        )
        cfg["GRID_SIZE"] = int(cfg["GRID_SIZE"])
        check(cfg["GRID_SIZE"] >= 1, f"{path}.GRID_SIZE", "expected an int >= 1")
        check(
            cfg["QUERY_POINTS"] in ("centroids", "voxel_centers"),
            f"{path}.QUERY_POINTS",
            f"expected 'centroids' or 'voxel_centers', got {cfg['QUERY_POINTS']!r}",
        )
        layers_in = cfg["POOL_LAYERS"]
        check(isinstance(layers_in, Mapping), f"{path}.POOL_LAYERS", "expected a mapping")
        layers = {}
        for src in sources:
            lp = f"{path}.POOL_LAYERS.{src}"
            check(
                src in layers_in,
                f"{path}.POOL_LAYERS",
                f"no entry for FEATURES_SOURCE {src!r} (have: {sorted(layers_in)})",
            )
            layer = resolve_section(
                layers_in[src], LAYER_DEFAULTS, lp, unsupported=LAYER_UNSUPPORTED
            )
            n = len(layer["POOL_RADIUS"])
            check(
                len(layer["MLPS"]) == n == len(layer["NSAMPLE"]) and n > 0,
                lp,
                "MLPS, POOL_RADIUS and NSAMPLE need the same non-zero length",
            )
            check(
                all(float(r) > 0 for r in layer["POOL_RADIUS"]),
                f"{lp}.POOL_RADIUS",
                "expected radii > 0",
            )
            check(
                all(isinstance(s, int) and s >= 1 for s in layer["NSAMPLE"]),
                f"{lp}.NSAMPLE",
                "expected ints >= 1",
            )
            check(
                layer["POOL_METHOD"] in POOL_METHODS,
                f"{lp}.POOL_METHOD",
                f"expected one of {POOL_METHODS}, got {layer['POOL_METHOD']!r}",
            )
            if cfg["PRE_MLP"]:
                check(
                    all(len(m) == 2 for m in layer["MLPS"]),
                    f"{lp}.MLPS",
                    "PRE_MLP (Voxel R-CNN block) needs [c1, c2] per radius",
                )
            layers[src] = layer
        cfg["POOL_LAYERS"] = layers
        return cfg

    def _check_query_ranges(self) -> None:
        """QUERY_RANGES (OpenPCDet's voxel-query window, [z, y, x] voxels) is honoured when it
        does not bind: every point within the radius lies in a voxel within ceil(r / voxel) of
        the grid point's voxel. A binding window would need the scan-window query: refused."""
        for src in self.pool_cfg["FEATURES_SOURCE"]:
            layer = self.pool_cfg["POOL_LAYERS"][src]
            ranges = layer["QUERY_RANGES"]
            if ranges is None:
                continue
            lp = f"{_PATH}.ROI_GRID_POOL.POOL_LAYERS.{src}.QUERY_RANGES"
            check(
                isinstance(ranges, list) and len(ranges) == len(layer["POOL_RADIUS"]),
                lp,
                "expected one [z, y, x] window per radius",
            )
            check(src in LEVEL_STRIDES, lp, f"not supported for a level of unknown stride {src!r}")
            voxel_zyx = self.voxel_size[::-1] * LEVEL_STRIDES[src]
            for window, radius in zip(ranges, layer["POOL_RADIUS"]):
                need = [math.ceil(float(radius) / float(v) - 1e-9) for v in voxel_zyx]
                check(
                    all(int(w) >= n for w, n in zip(window, need)),
                    lp,
                    f"not supported: window {window} is narrower than POOL_RADIUS {radius} "
                    f"needs ({need} voxels [z, y, x]); widen it or drop QUERY_RANGES",
                )

    @staticmethod
    def _resolve_image(raw: Any, image_channels: int) -> Dict[str, Any]:
        path = f"{_PATH}.IMAGE_FUSION"
        cfg = resolve_section(raw, IMAGE_DEFAULTS, path)
        explicit = isinstance(raw, Mapping) and bool(raw.get("ENABLED", False))
        check(
            not (explicit and image_channels <= 0),
            f"{path}.ENABLED",
            "True, but there is no image backbone (image_channels 0)",
        )
        check(
            cfg["POOL"] in ("concat", "max"),
            f"{path}.POOL",
            f"expected 'concat' or 'max', got {cfg['POOL']!r}",
        )
        mlps = cfg["MLPS"]
        check(
            isinstance(mlps, list)
            and len(mlps) > 0
            and all(isinstance(w, int) and w > 0 for w in mlps),
            f"{path}.MLPS",
            f"expected a non-empty list of ints, got {mlps!r}",
        )
        return cfg

    def init_weights(self) -> None:
        """Voxel R-CNN: xavier FC layers, score output N(0, 0.01), box output N(0, 0.001)."""
        modules = [self.shared_fc_layer, self.cls_fc_layers, self.reg_fc_layers]
        if self.use_image:
            modules.append(self.image_mlp)
        for seq in modules:
            for m in seq.modules():
                if isinstance(m, nn.Linear):
                    nn.init.xavier_normal_(m.weight)
                    if m.bias is not None:
                        nn.init.constant_(m.bias, 0)
        nn.init.normal_(self.cls_pred_layer.weight, 0, 0.01)
        nn.init.constant_(self.cls_pred_layer.bias, 0)
        nn.init.normal_(self.reg_pred_layer.weight, mean=0, std=0.001)
        nn.init.constant_(self.reg_pred_layer.bias, 0)

    # ------------------------------------------------------------------------------ sources
    def source_points(
        self, batch_dict: Dict[str, Any], src: str
    ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Query points of level `src`: xyz (M, 3) float32, batch (M,) long, features (M, C)."""
        try:
            sp = batch_dict["multi_scale_3d_features"][src]
            stride = int(batch_dict["multi_scale_3d_strides"][src])
        except KeyError as err:
            raise ValueError(
                f"RoI head: batch_dict lacks multi_scale_3d_features/strides[{src!r}] "
                "(FEATURES_SOURCE must name a level of the 3D backbone)"
            ) from err
        if self.pool_cfg["QUERY_POINTS"] == "voxel_centers":
            xyz = get_voxel_centers(
                sp.indices[:, 1:4], stride, self.voxel_size, self.point_cloud_range
            )
            return xyz, sp.indices[:, 0].long(), sp.features
        cache = batch_dict.setdefault("voxel_centroids", {})
        if src not in cache:
            cache[src] = self.voxel_centroids_of_level(batch_dict["points"], sp, stride)
        entry = cache[src]
        return entry["xyz"], entry["batch_idx"], sp.features[entry["site_index"]]

    @torch.no_grad()
    def voxel_centroids_of_level(self, points: torch.Tensor, sp: Any, stride: int) -> Dict:
        """Centroids of the raw points per voxel at `stride`, kept on the non-empty sites of the
        sparse tensor `sp`: {xyz (M, 3) float32, batch_idx (M,) long, site_index (M,) long}."""
        device = sp.features.device
        coords, xyz, _ = voxel_point_centroids(
            points[:, 1:4].float(),
            self.voxel_size,
            self.point_cloud_range,
            stride,
            points[:, 0].long(),
        )
        coords = coords.to(device).long()
        d, h, w = sp.spatial_shape
        inside = (
            (coords[:, 0] < sp.batch_size)
            & (coords[:, 1] < d)
            & (coords[:, 2] < h)
            & (coords[:, 3] < w)
        )
        coords, xyz = coords[inside], xyz.to(device)[inside]

        def keys(c: torch.Tensor) -> torch.Tensor:
            return ((c[:, 0] * d + c[:, 1]) * h + c[:, 2]) * w + c[:, 3]

        site_keys, perm = torch.sort(keys(sp.indices.long()))
        cent_keys = keys(coords)
        pos = torch.searchsorted(site_keys, cent_keys).clamp(max=max(site_keys.numel() - 1, 0))
        found = site_keys[pos] == cent_keys if site_keys.numel() else cent_keys < 0
        return {
            "xyz": xyz[found].float().contiguous(),
            "batch_idx": coords[found, 0],
            "site_index": perm[pos[found]],
        }

    # ------------------------------------------------------------------------------ forward
    def roi_grid_pool(
        self, batch_dict: Dict[str, Any]
    ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """Pooled grid features of batch_dict['rois'] (B, R, 7): LiDAR (B*R, G^3, C_lidar) and,
        with the image branch, the per-grid-point image features (B*R, G^3, C_img), else None."""
        rois = batch_dict["rois"]
        batch_size, num_rois = rois.shape[0], rois.shape[1]
        g3 = self.grid_size**3
        # RoIs are inputs here (proposals / sampled RoIs), not refined through the pooling.
        grid_xyz, _ = get_global_grid_points_of_roi(
            rois.reshape(-1, rois.shape[-1]).detach(), self.grid_size
        )
        flat_xyz = grid_xyz.reshape(-1, 3).contiguous()
        grid_batch = torch.arange(batch_size, device=rois.device).repeat_interleave(num_rois * g3)
        pooled = []
        for src, layer in zip(self.pool_cfg["FEATURES_SOURCE"], self.roi_grid_pool_layers):
            xyz, bidx, feats = self.source_points(batch_dict, src)
            pooled.append(layer(flat_xyz, grid_batch, xyz, bidx, feats))
        lidar = torch.cat(pooled, dim=-1).view(batch_size * num_rois, g3, self.lidar_channels)
        if not self.use_image:
            return lidar, None
        for key in (
            "image_features",
            "image_features_stride",
            "calib_K",
            "T_cam_lidar",
            "image_shape",
        ):
            if key not in batch_dict:
                raise ValueError(f"RoI head (IMAGE_FUSION): batch_dict has no {key!r}")
        img_feats = batch_dict["image_features"]
        if img_feats.dim() != 4 or img_feats.shape[1] != self.image_channels:
            raise ValueError(
                f"image_features: expected (B, {self.image_channels}, Hf, Wf), got "
                f"{tuple(img_feats.shape)}"
            )
        sampled, _ = sample_image_features(
            grid_xyz.view(batch_size, num_rois * g3, 3),
            img_feats,
            float(batch_dict["image_features_stride"]),
            batch_dict["calib_K"],
            batch_dict["T_cam_lidar"],
            batch_dict["image_shape"],
        )
        img = self.image_mlp(sampled.reshape(batch_size * num_rois * g3, self.image_channels))
        return lidar, img.view(batch_size * num_rois, g3, img.shape[-1])

    def forward(self, batch_dict: Dict[str, Any]) -> Dict[str, Any]:
        """See the module docstring for the keys read and written."""
        nms_cfg = self.model_cfg["NMS_CONFIG"]["TRAIN" if self.training else "TEST"]
        self.proposal_layer(batch_dict, nms_cfg)
        targets: Optional[Dict[str, torch.Tensor]] = None
        if self.training:
            targets = self.assign_targets(batch_dict)
            batch_dict["rois"] = targets["rois"]
            batch_dict["roi_labels"] = targets["roi_labels"]
            batch_dict["roi_scores"] = targets["roi_scores"]
        rois = batch_dict["rois"]
        batch_size = int(batch_dict["batch_size"])
        if rois.shape[0] != batch_size:
            raise ValueError(f"rois: expected {batch_size} samples, got shape {tuple(rois.shape)}")

        lidar, img = self.roi_grid_pool(batch_dict)
        # Fusion after pooling: per grid point ("concat") or one max-pooled image
        # vector per RoI ("max"), then the shared FC.
        if img is None:
            flat = lidar.flatten(1)
        elif self.model_cfg["IMAGE_FUSION"]["POOL"] == "concat":
            flat = torch.cat((lidar, img), dim=-1).flatten(1)
        else:
            flat = torch.cat((lidar.flatten(1), img.max(dim=1).values), dim=1)
        shared = self.shared_fc_layer(flat)
        rcnn_cls = self.cls_pred_layer(self.cls_fc_layers(shared))
        rcnn_reg = self.reg_pred_layer(self.reg_fc_layers(shared))

        cls_preds, box_preds = self.generate_predicted_boxes(batch_size, rois, rcnn_cls, rcnn_reg)
        batch_dict["batch_cls_preds"] = cls_preds
        batch_dict["batch_box_preds"] = box_preds
        batch_dict["cls_preds_normalized"] = False
        if targets is not None:
            targets["rcnn_cls"] = rcnn_cls
            targets["rcnn_reg"] = rcnn_reg
            self.forward_ret_dict = targets
        return batch_dict


@ROI_HEAD.register
class VoxelRCNNHead(RGBLiDARRoIHead):
    """RGBLiDARRoIHead with OpenPCDet Voxel R-CNN defaults (query voxel centres, pre-MLP block).

    Accepts the keys of OpenPCDet's VoxelRCNNHead configs (e.g.
    ``waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml``). Differences: neighbours are the
    first NSAMPLE in voxel-row order (OpenPCDet: its window scan order), which only matters when
    a ball holds more than NSAMPLE voxels; QUERY_RANGES is accepted when it does not bind.
    """

    CONFIG_KEYS = _head_config_keys(VOXEL_RCNN_GRID_POOL_KEYS)
    GRID_POOL_DEFAULTS = declared_defaults(VOXEL_RCNN_GRID_POOL_KEYS)
