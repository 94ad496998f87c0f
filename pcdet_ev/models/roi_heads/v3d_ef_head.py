"""V3DEFHead: Ev-3DOD's blind-time head (the paper's Sec. 3.3-3.5).

For the active-time boxes B0 of a sample and any number T of blind times t, from the event
features of [0, t) and the frozen active-time voxel features V0:

1. **Virtual 3D event features.** The voxel-point centroids of the non-empty voxels of each
   pooled level (x_conv3, x_conv4; ``batch_dict['voxel_centroids']``, as the stage-1 RoI head
   computed them) are projected with ``calib_K`` and ``T_cam_lidar`` of the (augmented) sample
   and the event features are sampled there bilinearly.
2. **RoI grid pooling, separately.** 6x6x6 grid points per box; the virtual event features and
   V0 are each pooled by their own multi-radius ball-query blocks (``StackSAModuleMSG``) and
   concatenated **after** pooling (FUSION ``after``). The ball query and the V0 pooling do not
   depend on t, so ``prepare`` runs them once per sample and ``blind`` reuses them for every t.
3. **Implicit motion field** -> shared FC -> (a) motion (dx, dy, dz, dalpha) in B0's frame,
   coded as the ResidualCoder (dx, dy over the box diagonal, dz over its height), B_t = g(B0, M)
   with the size kept (``box_utils.boxes_from_box_frame``); (b) motion confidence, trained with
   the paper's IoU ramp between B_t and the GT at t (theta_L, theta_H), BCE; p_t = p0 * p_{0->t}.

Ablation switches: FUSION ``after`` (ours) | ``before`` (V0 and event features concatenated per
centroid, pooled together) | ``lidar_only`` | ``event_only``; NONEMPTY_MASK False samples the
event features at the RoI grid points themselves instead of at the non-empty voxels' centroids;
MOTION_CONFIDENCE False keeps p0.

This module builds the head and runs it (``prepare`` at the active time, ``blind`` per blind
time, ``fuse_scores``). Its parts live beside it: the keys and their checks in
``v3d_ef_config``, the training targets and losses in ``v3d_ef_targets`` (a mixin), the motion
code in ``model_utils.motion_coding`` and the event sampling in ``model_utils.event_sampling``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ...config.errors import ConfigError
from ...registry import ROI_HEAD
from ..model_utils.event_sampling import (
    project_to_features,
    repeat_group,
    sample_at_points,
    sample_projected,
)
from ..model_utils.motion_coding import (
    PRIOR_INPUT_SCALE,
    ROI_GEOMETRY_WIDTH,
    ego_rate,
    prior_codes,
    roi_geometry_features,
)
from ..model_utils.roi_grid_pool import StackSAModuleMSG, get_global_grid_points_of_roi
from .roi_head_template import make_fc_layers
from .v3d_ef_config import CONFIG_KEYS, resolve_v3d_ef_config
from .v3d_ef_targets import V3DEFTargetsMixin

__all__ = ["V3DEFHead"]

POINT_MOTION_HIDDEN = 32


# ---------------------------------------------------------------------------------- head
@ROI_HEAD.register
class V3DEFHead(V3DEFTargetsMixin, nn.Module):
    """Virtual 3D event fusion -> motion (dx, dy, dz, dalpha) and motion confidence per box."""

    # the batch_dict keys `prepare` reads (docs/BATCH_DICT.md); `blind` takes tensors
    BATCH_READS = ("voxel_centroids", "multi_scale_3d_features", "track_prior")
    BATCH_WRITES = ()

    CONFIG_KEYS = CONFIG_KEYS  # declared in v3d_ef_config (type, default, meaning)

    def __init__(
        self,
        *,
        model_cfg: Mapping[str, Any],
        backbone_channels: Mapping[str, int],
        event_channels: int,
    ) -> None:
        super().__init__()
        self.model_cfg = model_cfg
        parsed = self.resolve_config(model_cfg)
        cfg = parsed["head"]
        self.fusion = str(cfg["FUSION"])
        self.score_fusion = str(cfg["SCORE_FUSION"])
        self.nonempty_mask = bool(cfg["NONEMPTY_MASK"])
        self.motion_confidence = bool(cfg["MOTION_CONFIDENCE"])
        self.time_input = bool(cfg["TIME_INPUT"])
        self.motion_param = str(cfg["MOTION_PARAM"])
        self.scene_grid = tuple(int(v) for v in cfg["SCENE_CONTEXT"] or ()) or None
        self.use_lidar = self.fusion in ("after", "before", "lidar_only")
        self.use_events = self.fusion in ("after", "before", "event_only")
        self.pool_cfg, self.target_cfg = parsed["ROI_GRID_POOL"], parsed["TARGET_CONFIG"]
        self.loss_cfg = parsed["LOSS_CONFIG"]
        self.jitter_cfg = self.target_cfg["GT_JITTER"]  # defaults filled in by resolve_config
        self.grid_size = int(self.pool_cfg["GRID_SIZE"])
        self.sources = list(self.pool_cfg["FEATURES_SOURCE"])
        self.event_channels = int(event_channels)
        layers_cfg = self.pool_cfg["POOL_LAYERS"]

        def sa_block(src: str, in_channels: int) -> StackSAModuleMSG:
            if src not in layers_cfg:
                raise ConfigError(
                    f"MODEL.EVENT_ROI_HEAD.ROI_GRID_POOL.POOL_LAYERS: no entry for {src!r}"
                )
            if src not in backbone_channels:
                raise ConfigError(
                    f"MODEL.EVENT_ROI_HEAD.ROI_GRID_POOL.FEATURES_SOURCE: {src!r} is not a level "
                    f"of the 3D backbone (has {sorted(backbone_channels)})"
                )
            layer = layers_cfg[src]
            return StackSAModuleMSG(
                in_channels=in_channels,
                radii=layer["POOL_RADIUS"],
                nsamples=layer["NSAMPLE"],
                mlps=layer["MLPS"],
            )

        g3 = self.grid_size**3
        self.lidar_pool = nn.ModuleList()
        self.event_pool = nn.ModuleList()
        lidar_width = event_width = 0
        for src in self.sources:
            c_lidar = int(backbone_channels.get(src, 0))
            if self.fusion == "before":
                self.event_pool.append(sa_block(src, c_lidar + self.event_channels))
                event_width += self.event_pool[-1].out_channels
                continue
            if self.use_lidar:
                self.lidar_pool.append(sa_block(src, c_lidar))
                lidar_width += self.lidar_pool[-1].out_channels
            if self.use_events and self.nonempty_mask:
                self.event_pool.append(sa_block(src, self.event_channels))
                event_width += self.event_pool[-1].out_channels
        self.event_point_mlp: Optional[nn.Sequential] = None
        if self.use_events and not self.nonempty_mask:
            widths = [int(w) for w in self.pool_cfg["EVENT_MLPS"]]
            layers: List[nn.Module] = []
            pre = self.event_channels
            for w in widths:
                layers += [nn.Linear(pre, w, bias=False), nn.BatchNorm1d(w), nn.ReLU()]
                pre = w
            self.event_point_mlp = nn.Sequential(*layers)
            event_width = pre
        self.lidar_width, self.event_width = lidar_width, event_width
        # The first shared FC layer is split into its V0 and event columns: W [l; e] = W_l l +
        # W_e e, so the V0 term is computed once per box and added for every t.
        shared = [int(w) for w in cfg["SHARED_FC"]]
        if not shared:
            raise ConfigError("MODEL.EVENT_ROI_HEAD.SHARED_FC: expected at least one width")
        self.lidar_fc0 = nn.Linear(g3 * lidar_width, shared[0], bias=False) if lidar_width else None
        self.event_fc0 = nn.Linear(g3 * event_width, shared[0], bias=False) if event_width else None
        self.time_fc = nn.Linear(1, shared[0], bias=False) if self.time_input else None
        self.geometry_fc = (
            nn.Linear(ROI_GEOMETRY_WIDTH, shared[0], bias=False)
            if cfg["ROI_GEOMETRY_INPUT"]
            else None
        )
        self.ego_fc = nn.Linear(3, shared[0], bias=False) if cfg["EGO_MOTION_INPUT"] else None
        self.motion_prior = bool(cfg["MOTION_PRIOR"])
        self.prior_fc = nn.Linear(5, shared[0], bias=False) if self.motion_prior else None
        self.scene_fc = None
        if self.scene_grid is not None:
            cells = self.scene_grid[0] * self.scene_grid[1]
            self.scene_fc = nn.Linear(self.event_channels * cells, shared[0], bias=False)
        dp = float(cfg["DP_RATIO"])
        rest, width = make_fc_layers(shared[0], shared[1:], dp)
        self.shared_fc_rest = nn.Sequential(
            nn.BatchNorm1d(shared[0]), nn.ReLU(), *([nn.Dropout(dp)] if shared[1:] and dp else []),
            *rest,
        )  # fmt: skip
        self.reg_fc, reg_width = make_fc_layers(width, [int(w) for w in cfg["REG_FC"]], dp)
        self.reg_pred = nn.Linear(reg_width, 4)
        self.cls_fc, cls_width = make_fc_layers(width, [int(w) for w in cfg["CLS_FC"]], dp)
        self.cls_pred = nn.Linear(cls_width, 1)
        self.point_motion_weight = float(self.loss_cfg["POINT_MOTION_WEIGHT"])
        self.point_motion_fc = nn.ModuleList()
        if self.point_motion_weight > 0:
            if not (self.use_events and self.nonempty_mask):
                raise ConfigError(
                    "MODEL.EVENT_ROI_HEAD.LOSS_CONFIG.POINT_MOTION_WEIGHT: the point motion loss "
                    "reads the virtual event features at the voxel centroids: it needs an event "
                    "path and NONEMPTY_MASK True"
                )
            for src in self.sources:
                width_in = self.event_channels + int(backbone_channels.get(src, 0)) + 3
                self.point_motion_fc.append(
                    nn.Sequential(
                        nn.Linear(width_in, POINT_MOTION_HIDDEN),
                        nn.ReLU(),
                        nn.Linear(POINT_MOTION_HIDDEN, 3),
                    )
                )
        self.init_weights()
        self.forward_ret_dict: Dict[str, Any] = {}

    @classmethod
    def resolve_config(cls, model_cfg: Mapping[str, Any]) -> Dict[str, Dict[str, Any]]:
        """MODEL.EVENT_ROI_HEAD checked (ConfigError) with defaults filled in
        (``v3d_ef_config.resolve_v3d_ef_config``); builds nothing."""
        return resolve_v3d_ef_config(model_cfg)

    @classmethod
    def check_config(cls, model_cfg: Mapping[str, Any], context: Mapping[str, Any]) -> None:
        """Load-time check (models.module_config.check_model_keys)."""
        cls.resolve_config(model_cfg)

    def init_weights(self) -> None:
        """Xavier FC layers; the motion output N(0, 0.001) (start at 'no motion')."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_normal_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.reg_pred.weight, 0.0, 0.001)
        nn.init.normal_(self.cls_pred.weight, 0.0, 0.01)

    # -------------------------------------------------------------------------- active time
    def prepare(
        self,
        batch_dict: Mapping[str, Any],
        rois: torch.Tensor,
    ) -> Dict[str, Any]:
        """What does not depend on t, once per sample: rois (B, R, 7) -> a context with the
        RoI grid points, the ball queries and the pooled V0 features (with autograd where the
        V0 blocks train)."""
        batch_size, num_rois = rois.shape[0], rois.shape[1]
        g3 = self.grid_size**3
        grid_xyz, _ = get_global_grid_points_of_roi(rois.reshape(-1, 7).detach(), self.grid_size)
        flat_xyz = grid_xyz.reshape(-1, 3).contiguous()
        grid_batch = torch.arange(batch_size, device=rois.device).repeat_interleave(num_rois * g3)
        ctx: Dict[str, Any] = {
            "batch_size": batch_size,
            "num_rois": num_rois,
            "grid_xyz": grid_xyz.view(batch_size, num_rois * g3, 3),
            "query_xyz": flat_xyz,
            "query_batch": grid_batch,
            "levels": [],
        }
        centroids = batch_dict.get("voxel_centroids", {})
        blocks = (
            self.event_pool if self.fusion == "before" else (self.lidar_pool or self.event_pool)
        )
        lidar_parts = []
        for k, src in enumerate(self.sources):
            if not (self.nonempty_mask or self.use_lidar):
                break
            if src not in centroids:
                raise ValueError(
                    f"V3D-EF head: batch_dict['voxel_centroids'] has no {src!r} (the stage-1 RoI "
                    "head computes the centroids of its FEATURES_SOURCE levels)"
                )
            entry = centroids[src]
            features = batch_dict["multi_scale_3d_features"][src].features[entry["site_index"]]
            groups = blocks[k].group(flat_xyz, grid_batch, entry["xyz"], entry["batch_idx"])
            level = {"xyz": entry["xyz"], "batch": entry["batch_idx"], "v0": features,
                     "groups": groups, "plan": None}  # fmt: skip
            if self.use_events and self.nonempty_mask:
                # At test every blind time pools new event features at these same points.
                level["plan"] = self.event_pool[k].plan(flat_xyz, grid_batch, entry["xyz"],
                                                        entry["batch_idx"], groups)  # fmt: skip
            ctx["levels"].append(level)
            if self.use_lidar and self.fusion != "before":
                pooled = self.lidar_pool[k](
                    flat_xyz, grid_batch, entry["xyz"], entry["batch_idx"], features, groups
                )
                lidar_parts.append(pooled)
        ctx["lidar_fc"] = None
        if lidar_parts:
            lidar = torch.cat(lidar_parts, dim=-1).view(batch_size * num_rois, -1)
            ctx["lidar_fc"] = self.lidar_fc0(lidar)  # (B * R, SHARED_FC[0])
        if self.geometry_fc is not None:
            geometry = roi_geometry_features(rois.reshape(-1, 7).detach())
            ctx["geometry_fc"] = self.geometry_fc(geometry)  # (B * R, SHARED_FC[0])
        if self.prior_fc is not None:
            if batch_dict.get("track_prior") is None:
                raise ValueError(
                    "V3D-EF head: MOTION_PRIOR needs batch_dict['track_prior'] (tools/train.py "
                    "and tools/test.py attach the table: pcdet_ev.training.track_prior)"
                )
            prior = prior_codes(rois.detach(), batch_dict["track_prior"])
            scale = prior.new_tensor(PRIOR_INPUT_SCALE + (1.0,))
            ctx["prior_code"] = prior[..., 0:4]  # (B, R, 4)
            ctx["prior_fc"] = self.prior_fc((prior[..., 0:5] * scale).reshape(-1, 5))
        return ctx

    # -------------------------------------------------------------------------- blind time
    def blind(
        self,
        ctx: Mapping[str, Any],
        event_features: Optional[torch.Tensor],
        event_stride: float,
        calib_K: torch.Tensor,
        T_cam_lidar: torch.Tensor,
        image_shape: torch.Tensor,
        times: torch.Tensor,
        ego_motion: Optional[torch.Tensor] = None,
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """event_features (B, T, C, Hf, Wf) of the windows [0, t) (None without an event path),
        their times (B, T) (fractions of the period) and the ego's odometry ego_motion (B, T, 3)
        over them (EGO_MOTION_INPUT) -> motion codes (B, T, R, 4) and confidence logits
        (B, T, R)."""
        batch_size, num_rois = ctx["batch_size"], ctx["num_rois"]
        num_t = times.shape[1]
        if event_features is not None and event_features.shape[1] != num_t:
            raise ValueError(
                f"V3D-EF head: {event_features.shape[1]} event windows for {num_t} blind times"
            )
        times = times.to(ctx["query_xyz"].dtype)
        hidden = 0
        if ctx["lidar_fc"] is not None:
            hidden = ctx["lidar_fc"].view(batch_size, 1, num_rois, -1)
        if self.use_events:
            assert event_features is not None
            event = self._pooled_events(ctx, event_features, event_stride, calib_K, T_cam_lidar,
                                        image_shape)  # fmt: skip
            hidden = hidden + self.event_fc0(event).view(batch_size, num_t, num_rois, -1)
        if ctx.get("geometry_fc") is not None:
            hidden = hidden + ctx["geometry_fc"].view(batch_size, 1, num_rois, -1)
        if self.scene_fc is not None:
            assert event_features is not None
            scene = F.adaptive_avg_pool2d(event_features.flatten(0, 1), self.scene_grid)
            hidden = hidden + self.scene_fc(scene.flatten(1)).view(batch_size, num_t, 1, -1)
        if self.ego_fc is not None:
            if ego_motion is None:
                raise ValueError(
                    "V3D-EF head: EGO_MOTION_INPUT needs the ego's odometry over [0, t) "
                    "(batch_dict['ego_motion'], from the dataset's pose_at_t)"
                )
            hidden = hidden + self.ego_fc(ego_rate(ego_motion.to(times.dtype), times))[:, :, None]
        if ctx.get("prior_fc") is not None:
            hidden = hidden + ctx["prior_fc"].view(batch_size, 1, num_rois, -1)
        if self.time_fc is not None:
            hidden = hidden + self.time_fc(times[..., None])[:, :, None, :]
        hidden = hidden.expand(batch_size, num_t, num_rois, hidden.shape[-1])
        shared = self.shared_fc_rest(hidden.reshape(batch_size * num_t * num_rois, -1))
        codes = self.reg_pred(self.reg_fc(shared)).view(batch_size, num_t, num_rois, 4)
        if self.motion_param == "rate":
            if ctx.get("prior_code") is not None:
                codes = codes + ctx["prior_code"][:, None]
            codes = codes * times[:, :, None, None]
        elif ctx.get("prior_code") is not None:
            codes = codes + ctx["prior_code"][:, None] * times[:, :, None, None]
        logits = self.cls_pred(self.cls_fc(shared)).view(batch_size, num_t, num_rois)
        return codes, logits

    def _pooled_events(
        self,
        ctx: Mapping[str, Any],
        event_features: torch.Tensor,
        stride: float,
        calib_K: torch.Tensor,
        T_cam_lidar: torch.Tensor,
        image_shape: torch.Tensor,
    ) -> torch.Tensor:
        """Pooled virtual event features (B * T * R, G^3 * event_width), rows (b, t, r)."""
        batch_size, num_t = event_features.shape[0], event_features.shape[1]
        num_rois, g3 = ctx["num_rois"], self.grid_size**3
        if not self.nonempty_mask:
            grid = ctx["grid_xyz"]  # (B, R * G^3, 3)
            batch = torch.arange(batch_size, device=grid.device).repeat_interleave(grid.shape[1])
            sampled = sample_at_points(grid.reshape(-1, 3), batch, event_features, stride, calib_K,
                                       T_cam_lidar, image_shape)  # fmt: skip
            # sampled (T, B * R * G^3, C) -> rows (b, t, r)
            per_point = self.event_point_mlp(sampled.reshape(-1, sampled.shape[-1]))
            per_point = per_point.view(num_t, batch_size, num_rois, g3, -1).transpose(0, 1)
            return per_point.reshape(batch_size * num_t * num_rois, -1)
        pooled = []
        planned = all(level.get("plan") is not None for level in ctx["levels"])
        if planned:  # test time: every block writes its columns of one buffer
            width = sum(block.out_channels for block in self.event_pool)
            # every column is written below (empty balls as zeros)
            buffer = event_features.new_empty(num_t, ctx["query_xyz"].shape[0], width)
            column = 0
        for level, block in zip(ctx["levels"], self.event_pool):
            key = (tuple(event_features.shape[3:]), float(stride), event_features.dtype)
            if level.get("projection", (None,))[0] != key:
                # The points, the camera and the map size are those of every blind time.
                level["projection"] = (key, project_to_features(
                    level["xyz"], level["batch"], event_features.shape, stride, calib_K,
                    T_cam_lidar, image_shape, dtype=event_features.dtype))  # fmt: skip
            virtual = sample_projected(level["projection"][1], event_features)
            if self.training and len(self.point_motion_fc):
                level["virtual_events"] = virtual  # (T, M, C), for the point motion loss
            num_src = virtual.shape[1]
            if self.fusion == "before":
                v0 = level["v0"].to(virtual.dtype)
                virtual = torch.cat((v0.expand(num_t, -1, -1), virtual), dim=-1)
            if planned:
                columns = slice(column, column + block.out_channels)
                for t in range(num_t):
                    block.forward_planned(level["plan"], virtual[t], buffer[t, :, columns])
                column += block.out_channels
                continue
            groups = [repeat_group(idx, empty, num_t, num_src) for idx, empty in level["groups"]]
            # T copies of the sample batch: copy t's queries only reach copy t's sources.
            out = block(
                ctx["query_xyz"].repeat(num_t, 1),
                ctx["query_batch"].repeat(num_t),
                level["xyz"].repeat(num_t, 1),
                level["batch"].repeat(num_t),
                virtual.reshape(num_t * num_src, -1),
                groups,
            )
            pooled.append(out.view(num_t, batch_size, num_rois, g3, -1))
        # (B, T, R, G^3, C)
        if planned:
            event = buffer.view(num_t, batch_size, num_rois, g3, -1).transpose(0, 1)
        else:
            event = torch.cat(pooled, dim=-1).transpose(0, 1)
        return event.reshape(batch_size * num_t * num_rois, -1)

    # -------------------------------------------------------------------------- outputs
    def fuse_scores(self, roi_scores: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        """p_t from p0 (..., R) and the confidence logits (..., R)."""
        if not self.motion_confidence or self.score_fusion == "none":
            return roi_scores
        p = torch.sigmoid(logits) * roi_scores
        return torch.sqrt(p) if self.score_fusion == "sqrt" else p
