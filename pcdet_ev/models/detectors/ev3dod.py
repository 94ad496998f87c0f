"""Ev3DOD: the stage-1 RGB-LiDAR detector, frozen, plus the blind-time event path (Fig. 2(b)).

MODEL holds the stage-1 sections (VFE ... ROI_HEAD, loaded with ``--pretrained_model`` and
frozen: eval mode, no gradients, no optimizer state) plus ``EVENT_BACKBONE`` (an event encoder)
and ``EVENT_ROI_HEAD`` (``V3DEFHead``). For a batch of B samples carrying T blind times each
(``blind_times (B, T)``, ``event_voxels (B, T, bins, H, W)``):

1. the active step runs **once per sample**: stage 1 gives B0, p0 (the t = 0 predictions) and
   V0; the head's ``prepare`` pools V0 on B0's RoI grids;
2. all T windows of the batch run as one batch through the event encoder and the head's
   ``blind``, giving the motion and its confidence per (sample, t, box).

Eval output: ``(pred_dicts, recall_dict)`` with ``pred_dicts[b][k]`` the
``{pred_boxes (K, 7), pred_scores (K,), pred_labels (K,)}`` of sample b at ``blind_times[b,
k]``: t = 0 is stage 1's own output, t > 0 the moved boxes B_t with p_t = p0 * p_{0->t}.
Training: RoIs are stage 1's detections matched to the t = 0 GT plus jittered GT boxes
(``V3DEFHead.sample_training_rois``), targets followed to t by object id.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Tuple

import torch
from torch import nn

from ...config.errors import ConfigError
from ...config.keys import OPTIONAL, REQUIRED, Key, Section
from ...registry import DETECTOR, EVENT_BACKBONE, ROI_HEAD
from ..model_utils.motion_coding import decode_motion, prior_codes
from ..model_utils.track_fusion import TrackFusion
from .centerpoint import CenterPoint
from .detector3d_template import MODEL_KEYS

__all__ = ["Ev3DOD"]


@DETECTOR.register
class Ev3DOD(CenterPoint):
    """Frozen stage 1 (computed once per sample) -> event encoder + V3D-EF head per blind time."""

    BLIND_TIME_METHOD = "ev3dod"
    CONFIG_KEYS = {
        **MODEL_KEYS,
        "EVENT_BACKBONE": Key(
            "mapping",
            OPTIONAL,
            "the event encoder (EVENT_BACKBONE registry: EventResNetFPN, EventSmallConv)",
            "none (only for a head that uses no events, FUSION lidar_only)",
        ),
        "EVENT_ROI_HEAD": Key(
            "mapping", REQUIRED, "the blind-time head (ROI_HEAD registry: V3DEFHead)"
        ),
        "TRACK_FUSION": Section(
            Key(
                "mapping",
                None,
                "at test, blend the head's motion with each box's Kalman-track motion "
                "(batch_dict['track_prior']) per class and track age (model_utils.track_fusion; "
                "weights from tools/fit_track_fusion.py)",
                "the paper",
            ),
            TrackFusion.CONFIG_KEYS,
        ),
    }
    MODULE_SECTIONS = {
        **CenterPoint.MODULE_SECTIONS,
        "EVENT_BACKBONE": EVENT_BACKBONE,
        "EVENT_ROI_HEAD": ROI_HEAD,
    }
    # the batch_dict keys the detector itself reads and adds (docs/BATCH_DICT.md, stage 2)
    BATCH_READS = (
        *(k for k in CenterPoint.BATCH_READS if k != "final_box_dicts"),  # it has a RoI head
        "blind_times",
        "ego_motion",
        "event_voxels",
        "gt_obj_ids",
        "gt_boxes_seq",
        "gt_obj_ids_seq",
        "calib_K",
        "T_cam_lidar",
        "image_shape",
        "track_prior",  # TRACK_FUSION (eval): the Kalman tracks' motion
        "active_recall",
    )
    BATCH_WRITES = ("active_recall",)

    def __init__(self, *, model_cfg: Mapping, num_class: int, dataset: Any) -> None:
        super().__init__(model_cfg=model_cfg, num_class=num_class, dataset=dataset)
        if self.roi_head is None:
            raise ConfigError("MODEL.ROI_HEAD: Ev3DOD's stage 1 needs a RoI head (B0, p0, V0)")
        info = self.model_info_dict
        if "num_event_bins" not in info:
            raise ConfigError(
                "DATA_CONFIG: Ev3DOD needs a dataset with event voxel grids (EVENTS.NUM_BINS)"
            )
        self.event_backbone = None
        if self.model_cfg.get("EVENT_BACKBONE") is not None:
            self.event_backbone = self.build_section(
                "EVENT_BACKBONE", EVENT_BACKBONE, {"input_channels": info["num_event_bins"]}
            )
        channels = int(getattr(self.event_backbone, "num_event_features", 0) or 0)
        self.event_roi_head = self.build_section(
            "EVENT_ROI_HEAD",
            ROI_HEAD,
            {"backbone_channels": info.get("backbone_channels", {}), "event_channels": channels},
        )
        if self.event_roi_head.use_events and self.event_backbone is None:
            raise ConfigError(
                f"MODEL.EVENT_BACKBONE: FUSION {self.event_roi_head.fusion!r} uses events, so "
                "an event encoder is needed"
            )
        self.track_fusion = None
        if self.model_cfg.get("TRACK_FUSION") is not None:
            if self.event_roi_head.motion_prior:
                raise ConfigError(
                    "MODEL.TRACK_FUSION: the head has MOTION_PRIOR, which already takes the "
                    "track motion; use one of the two"
                )
            self.track_fusion = TrackFusion(
                self.model_cfg["TRACK_FUSION"], self.class_names, "MODEL.TRACK_FUSION"
            )
        for module in self.module_list:
            for p in module.parameters():
                p.requires_grad_(False)
        self.active_calls = 0  # samples that went through the active step (tests count it)
        self.train(self.training)

    def train(self, mode: bool = True) -> Ev3DOD:
        """Stage 1 stays in eval mode (frozen BN statistics, no dropout) whatever the mode."""
        super().train(mode)
        for module in self.module_list:
            module.eval()
        return self

    def stage1_named_modules(self) -> Iterator[Tuple[str, nn.Module]]:
        for attr in ("vfe", "backbone_3d", "map_to_bev_module", "backbone_2d", "image_backbone",
                     "dense_head", "roi_head"):  # fmt: skip
            module = getattr(self, attr, None)
            if module is not None:
                yield attr, module

    def active_state_dict(self) -> Dict[str, torch.Tensor]:
        """The frozen stage-1 weights, keyed as in a stage-1 detector's state dict."""
        return {
            f"{attr}.{key}": val
            for attr, module in self.stage1_named_modules()
            for key, val in module.state_dict().items()
        }

    # ------------------------------------------------------------------------------ active
    @torch.no_grad()
    def active_predictions(self, batch_dict: Dict[str, Any]) -> List[dict]:
        """The active step: stage 1 on the batch (once per sample) -> its t = 0 pred_dicts; the
        batch keeps V0 (multi_scale_3d_features) and the voxel centroids."""
        for module in self.module_list:
            batch_dict = module(batch_dict)
        pred_dicts, recall = self.post_processing(batch_dict)
        batch_dict["active_recall"] = recall
        self.active_calls += int(batch_dict["batch_size"])
        return pred_dicts

    # ------------------------------------------------------------------------------ forward
    def forward(self, batch_dict: Dict[str, Any]) -> Tuple[Any, ...]:
        if not self.training:
            state = self.active_step(batch_dict)
            times = batch_dict["blind_times"]
            # t = 0 is stage 1's own answer: only the t > 0 slots run the event path.
            slots = torch.nonzero((times > 0).any(dim=0), as_tuple=True)[0]
            voxels = batch_dict["event_voxels"][:, slots] if "event_voxels" in batch_dict else None
            ego = batch_dict.get("ego_motion")
            blind = self.blind_step(
                state, voxels, times[:, slots], None if ego is None else ego[:, slots]
            )
            outputs = []
            for b, pred0 in enumerate(state["preds0"]):
                per_slot = iter(blind[b])
                outputs.append([pred0 if float(t) == 0.0 else next(per_slot) for t in times[b]])
            return outputs, batch_dict.pop("active_recall", {})
        preds0 = self.active_predictions(batch_dict)
        head = self.event_roi_head
        times = batch_dict["blind_times"]
        sampled = head.sample_training_rois(
            [p["pred_boxes"] for p in preds0],
            [p["pred_labels"] for p in preds0],
            batch_dict["gt_boxes"],
            batch_dict["gt_obj_ids"],
        )
        rois, labels = sampled["rois"], sampled["roi_labels"]
        ctx = head.prepare(batch_dict, rois)
        context = {"ctx": ctx, **{k: batch_dict[k] for k in _CAMERA_KEYS}}
        voxels = batch_dict["event_voxels"] if head.use_events else None
        codes, logits = self._codes(context, voxels, times, batch_dict.get("ego_motion"))
        targets = head.assign_targets(
            rois,
            labels,
            sampled["roi_obj_ids"],
            codes,
            batch_dict["gt_boxes_seq"],
            batch_dict["gt_obj_ids_seq"],
            batch_dict["gt_boxes"],
            batch_dict["gt_obj_ids"],
        )
        if len(head.point_motion_fc):
            targets["point_motion"] = head.point_motion_targets(
                ctx, times, batch_dict["gt_boxes"], batch_dict["gt_obj_ids"],
                batch_dict["gt_boxes_seq"], batch_dict["gt_obj_ids_seq"],
            )  # fmt: skip
            targets["ctx"] = ctx
        head.forward_ret_dict = {"codes": codes, "logits": logits, "rois": rois, "times": times,
                                 **targets}  # fmt: skip
        loss, tb_dict = head.get_loss()
        return {"loss": loss}, tb_dict, {}

    @torch.no_grad()
    def active_step(
        self,
        batch_dict: Dict[str, Any],
        track_prior_fn: Optional[Callable[[List[dict]], torch.Tensor]] = None,
    ) -> Dict[str, Any]:
        """Eval: everything that does not depend on t, once per active frame: stage 1 (B0, p0,
        V0) and the head's ``prepare`` on B0. Returns the state ``blind_step`` reuses.
        track_prior_fn (a live tracker, MOTION_PRIOR or TRACK_FUSION): stage 1's pred_dicts ->
        the batch's ``track_prior`` (B, K, 10), set before ``prepare``."""
        preds0 = self.active_predictions(batch_dict)
        if track_prior_fn is not None:
            batch_dict["track_prior"] = track_prior_fn(preds0)
        rois, scores0, labels = _pad_predictions(preds0)
        ctx = self.event_roi_head.prepare(batch_dict, rois) if rois.shape[1] else None
        fusion = None
        if self.track_fusion is not None and rois.shape[1]:
            if batch_dict.get("track_prior") is None:
                raise ValueError(
                    "Ev3DOD: TRACK_FUSION needs batch_dict['track_prior'] (tools/test.py "
                    "attaches the table, pcdet_ev.training.track_prior; StreamingDetector "
                    "keeps a live tracker)"
                )
            prior = prior_codes(rois, batch_dict["track_prior"].to(rois.device))
            fusion = (prior, self.track_fusion.weights(labels, prior[..., 5]))
        return {"preds0": preds0, "rois": rois, "scores0": scores0, "labels": labels, "ctx": ctx,
                "fusion": fusion, **{k: batch_dict[k] for k in _CAMERA_KEYS}}  # fmt: skip

    @torch.no_grad()
    def blind_step(
        self,
        state: Mapping[str, Any],
        event_voxels: Any,
        times: Any,
        ego_motion: Optional[torch.Tensor] = None,
    ) -> List[List[dict]]:
        """Eval: the boxes of each sample at S blind times times (B, S) (fractions of the
        period; a float is one time for every sample) from their event voxel grids
        event_voxels (B, S, bins, H, W) of [0, t) (None without an event path) and, for a head
        with EGO_MOTION_INPUT, the ego's odometry ego_motion (B, S, 3) [dx, dy, dyaw] over
        [0, t) -> per sample a list of S pred_dicts {pred_boxes B_t, pred_scores p_t = p0 *
        p_{0->t}, pred_labels}."""
        rois, labels = state["rois"], state["labels"]
        if not isinstance(times, torch.Tensor):
            times = torch.full((len(state["preds0"]), 1), float(times), device=rois.device)
        num_times = times.shape[1]
        codes = logits = factor = None
        if state["ctx"] is not None and num_times > 0:
            codes, logits = self._codes(state, event_voxels, times, ego_motion)
            if state.get("fusion") is not None:
                prior, weights = state["fusion"]
                times_d = times.to(codes.device)
                if self.track_fusion.decays_scores:
                    factor = self.track_fusion.score_factor(codes, prior, times_d, rois, labels)
                codes = TrackFusion.fuse(codes, prior, weights, times_d)
        head = self.event_roi_head
        outputs = []
        for b, pred0 in enumerate(state["preds0"]):
            n = int((labels[b] > 0).sum())
            if codes is None or n == 0:
                outputs.append([pred0] * num_times)
                continue
            outputs.append(
                [
                    {
                        "pred_boxes": decode_motion(codes[b, i, :n], rois[b, :n]),
                        "pred_scores": _decayed(
                            head.fuse_scores(state["scores0"][b, :n], logits[b, i, :n]),
                            None if factor is None else factor[b, i, :n],
                        ),
                        "pred_labels": labels[b, :n],
                    }
                    for i in range(num_times)
                ]
            )
        return outputs

    def _codes(
        self,
        state: Mapping[str, Any],
        event_voxels: Any,
        times: torch.Tensor,
        ego_motion: Optional[torch.Tensor] = None,
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """Motion codes (B, S, R, 4) and confidence logits (B, S, R) of the S windows [0, t),
        times (B, S), ego_motion (B, S, 3) or None: all of them run as one batch through the
        event encoder and the head."""
        head = self.event_roi_head
        features, stride = None, 4.0
        if head.use_events:
            b, s = event_voxels.shape[0], event_voxels.shape[1]
            feats = self.event_backbone(event_voxels.flatten(0, 1))
            features = feats.view(b, s, *feats.shape[1:])
            stride = float(self.event_backbone.feature_stride)
        device = state["calib_K"].device
        if ego_motion is not None:
            ego_motion = ego_motion.to(device)
        return head.blind(state["ctx"], features, stride, state["calib_K"], state["T_cam_lidar"],
                          state["image_shape"], times.to(device), ego_motion)  # fmt: skip


_CAMERA_KEYS = ("calib_K", "T_cam_lidar", "image_shape")


def _decayed(scores: torch.Tensor, factor: Optional[torch.Tensor]) -> torch.Tensor:
    """scores (N,) times TRACK_FUSION's SCORE_DECAY factor (N,), when there is one."""
    return scores if factor is None else scores * factor.to(scores.dtype)


def _pad_predictions(preds: List[dict]) -> Tuple[torch.Tensor, ...]:
    """pred_dicts -> rois (B, K, 7), scores (B, K), labels (B, K) (0 = padding), K the max."""
    k = max([len(p["pred_boxes"]) for p in preds] + [0])
    ref = preds[0]["pred_boxes"]
    rois = ref.new_zeros(len(preds), k, 7)
    scores = ref.new_zeros(len(preds), k)
    labels = torch.zeros(len(preds), k, dtype=torch.long, device=ref.device)
    for b, p in enumerate(preds):
        n = len(p["pred_boxes"])
        rois[b, :n] = p["pred_boxes"][:, :7]
        scores[b, :n] = p["pred_scores"]
        labels[b, :n] = p["pred_labels"].long()
    return rois, scores, labels
