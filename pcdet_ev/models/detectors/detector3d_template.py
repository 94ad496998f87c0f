"""Detector3DTemplate: OpenPCDet's module topology, one model_info_dict, checkpoints.

`build_networks()` builds, in `MODULE_TOPOLOGY` order, the module of every `MODEL.<SECTION>`
present in the config from its registry. One `model_info_dict`, seeded by the dataset (point-cloud
range, voxel size, grid size, raw point features, image / event sensor facts), is threaded
through: each module receives, as keyword arguments, exactly the entries its constructor names,
and publishes what later modules need (`get_output_feature_dim()`, `num_point_features`,
`backbone_channels`, `num_bev_features`, `num_image_features`), so no width is repeated in YAML.
Before a module is built, its section is checked against the keys its class declares
(`models.module_config`): a misspelled key fails with one line naming it.

Checkpoints are OpenPCDet's dict `{epoch, it, model_state, optimizer_state, version}`;
`load_params_from_file` reports missing, unexpected and shape-mismatched keys and accepts
spconv 1.x sparse-conv weights `(kD, kH, kW, in, out)` by permuting them to spconv 2.x's
`(out, kD, kH, kW, in)`, which is ours.
"""

from __future__ import annotations

import inspect
import logging
import os
import pickle
from collections.abc import Mapping
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ...config.errors import ConfigError
from ...config.keys import OPTIONAL, REQUIRED, Key, Section, read
from ...ops.iou3d_nms import boxes_iou3d, nms_rotated
from ...registry import (
    BACKBONE_2D,
    BACKBONE_3D,
    DENSE_HEAD,
    IMAGE_BACKBONE,
    MAP_TO_BEV,
    ROI_HEAD,
    VFE,
    Registry,
    accepted_kwargs,
)
from ...utils.checkpoint_check import CorruptCheckpointError, check_dtypes, check_model_state
from ...utils.safe_pickle import RefusedInputError, load_checkpoint_file
from ..module_config import check_module_cfg
from ..post_processing_config import (
    NMS_CONFIG_KEYS,
    NMS_TYPES,
    POST_PROCESSING_KEYS,
    check_post_processing_cfg,
)

__all__ = [
    "Detector3DTemplate",
    "MODEL_KEYS",
    "model_info_from_dataset",
]

# topology entry -> (MODEL section, registry)
MODULE_TOPOLOGY: Tuple[Tuple[str, str, Registry], ...] = (
    ("vfe", "VFE", VFE),
    ("backbone_3d", "BACKBONE_3D", BACKBONE_3D),
    ("map_to_bev_module", "MAP_TO_BEV", MAP_TO_BEV),
    ("backbone_2d", "BACKBONE_2D", BACKBONE_2D),
    ("image_backbone", "IMAGE_BACKBONE", IMAGE_BACKBONE),
    ("dense_head", "DENSE_HEAD", DENSE_HEAD),
    ("roi_head", "ROI_HEAD", ROI_HEAD),
)

MODEL_KEYS: Dict[str, Any] = {
    "NAME": Key("str", REQUIRED, "the DETECTOR"),
    **{
        section: Key("mapping", OPTIONAL, f"the {section} module (its NAME and keys)", "none")
        for _, section, _ in MODULE_TOPOLOGY
    },
    "POST_PROCESSING": Section(
        Key("mapping", {}, "detector-level post-processing"), POST_PROCESSING_KEYS
    ),
}
UNSUPPORTED_MODEL_KEYS: Dict[str, str] = {
    "PFE": "point feature extraction (PV-RCNN's VoxelSetAbstraction) is not implemented",
    "POINT_HEAD": "point heads (PV-RCNN, PointRCNN) are not implemented",
    "FUSER": "BEVFusion's camera-LiDAR fuser is not implemented",
}


def model_info_from_dataset(dataset: Any) -> Dict[str, Any]:
    """The facts a dataset gives the model builder (OpenPCDet's model_info_dict seed)."""
    encoder = dataset.point_feature_encoder
    info: Dict[str, Any] = {
        "module_list": [],
        "num_rawpoint_features": int(encoder.num_point_features),
        "num_point_features": int(encoder.num_point_features),
        "grid_size": np.asarray(dataset.grid_size, dtype=np.int64),
        "point_cloud_range": np.asarray(dataset.point_cloud_range, dtype=np.float32),
        "voxel_size": np.asarray(dataset.voxel_size, dtype=np.float32),
        "depth_downsample_factor": getattr(dataset, "depth_downsample_factor", None),
        "class_names": list(dataset.class_names),
        "image_channels": 0,
    }
    # The event sensor facts are seeded for the stage-2 modules (event encoders).
    if hasattr(dataset, "num_bins"):
        info["num_event_bins"] = int(dataset.num_bins)
    return info


def _build_kwargs(cls: Any, candidates: Mapping[str, Any], where: str) -> Dict[str, Any]:
    """`accepted_kwargs`, and a ConfigError when the constructor needs an argument that no
    earlier module or the dataset provides."""
    kwargs = accepted_kwargs(cls, candidates)
    params = inspect.signature(cls).parameters
    missing = [
        n
        for n, p in params.items()
        if p.default is inspect.Parameter.empty
        and p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
        and n not in kwargs
        and n != "model_cfg"
    ]
    if missing:
        raise ConfigError(
            f"{where}: {cls.__name__} needs {missing}, which no earlier module or the dataset "
            f"provides (have: {sorted(candidates)})"
        )
    return kwargs


class Detector3DTemplate(nn.Module):
    """Builds `MODEL`'s modules in topology order; subclasses define forward / get_training_loss.

    Attributes: `module_list` (the built modules in order), one attribute per topology entry
    (None when the config has no such section), `model_info_dict`, `global_step` (buffer).
    """

    CONFIG_KEYS = MODEL_KEYS
    UNSUPPORTED_KEYS = UNSUPPORTED_MODEL_KEYS
    # MODEL section -> the registry its NAME is looked up in (config checks at load use it)
    MODULE_SECTIONS: Dict[str, Registry] = {section: reg for _, section, reg in MODULE_TOPOLOGY}

    def __init__(self, model_cfg: Mapping, num_class: int, dataset: Any) -> None:
        super().__init__()
        check_module_cfg(type(self), model_cfg, "MODEL")
        self.model_cfg = model_cfg
        self.num_class = int(num_class)
        self.dataset = dataset
        self.class_names = list(dataset.class_names)
        self.register_buffer("global_step", torch.zeros(1, dtype=torch.long))
        check_post_processing_cfg(model_cfg.get("POST_PROCESSING", None))
        self.model_info_dict = model_info_from_dataset(dataset)

    @property
    def mode(self) -> str:
        return "TRAIN" if self.training else "TEST"

    def update_global_step(self) -> None:
        self.global_step += 1

    # ------------------------------------------------------------------------------ building
    def build_networks(self) -> List[nn.Module]:
        """Builds every configured module; returns them in order. They are registered once, as
        the topology attributes (`vfe`, `backbone_3d`, ...): the list is a plain list, as in
        OpenPCDet, so state-dict keys are OpenPCDet's (`backbone_3d.conv1...`), never doubled
        under `module_list.N`."""
        info = self.model_info_dict
        for attr, section, registry in MODULE_TOPOLOGY:
            module = self._build_module(attr, section, registry, info)
            self.add_module(attr, module)
            if module is not None:
                info["module_list"].append(module)
        return list(info["module_list"])

    def _candidates(self, attr: str, info: Dict[str, Any]) -> Dict[str, Any]:
        """The keyword arguments a module of topology entry `attr` may take."""
        common = {
            "grid_size": info["grid_size"],
            "voxel_size": info["voxel_size"],
            "point_cloud_range": info["point_cloud_range"],
        }
        if attr == "vfe":
            return {
                **common,
                "num_point_features": info["num_rawpoint_features"],
                "depth_downsample_factor": info["depth_downsample_factor"],
            }
        if attr == "backbone_3d":
            return {**common, "input_channels": info["num_point_features"]}
        if attr == "map_to_bev_module":
            return {"grid_size": info["grid_size"]}
        if attr == "backbone_2d":
            return {"input_channels": info.get("num_bev_features")}
        if attr == "image_backbone":
            return {"input_channels": 3}
        if attr == "dense_head":
            agnostic = bool(self.model_cfg["DENSE_HEAD"].get("CLASS_AGNOSTIC", False))
            return {
                **common,
                "input_channels": info.get("num_bev_features"),
                "num_class": 1 if agnostic else self.num_class,
                "class_names": self.class_names,
                "predict_boxes_when_training": self.model_cfg.get("ROI_HEAD") is not None,
            }
        if attr == "roi_head":
            return {
                **common,
                "input_channels": info["num_point_features"],
                "backbone_channels": info.get("backbone_channels", {}),
                "num_class": 1
                if self.model_cfg["ROI_HEAD"].get("CLASS_AGNOSTIC", True)
                else self.num_class,
                "image_channels": info.get("image_channels", 0),
            }
        raise KeyError(attr)

    def _build_module(
        self, attr: str, section: str, registry: Registry, info: Dict[str, Any]
    ) -> Optional[nn.Module]:
        if self.model_cfg.get(section, None) is None:
            return None
        module = self.build_section(section, registry, self._candidates(attr, info))
        self._publish(attr, module, info)
        return module

    def build_section(
        self, section: str, registry: Registry, candidates: Mapping[str, Any]
    ) -> nn.Module:
        """The module `MODEL.<section>` names in `registry`, its keys checked, built with the
        `candidates` keyword arguments its constructor takes."""
        cfg = self.model_cfg.get(section, None)
        where = f"MODEL.{section}"
        if not isinstance(cfg, Mapping) or "NAME" not in cfg:
            raise ConfigError(
                f"{where}: expected a section with NAME (known: {', '.join(registry.names())})"
            )
        try:
            cls = registry.get(cfg["NAME"])
        except KeyError as exc:
            raise ConfigError(f"{where}.NAME: {exc}") from None
        check_module_cfg(cls, cfg, where)
        return cls(model_cfg=cfg, **_build_kwargs(cls, candidates, where))

    @staticmethod
    def _publish(attr: str, module: nn.Module, info: Dict[str, Any]) -> None:
        """Copies what later modules need from a built module into model_info_dict."""
        if attr == "vfe":
            info["num_point_features"] = int(module.get_output_feature_dim())
        elif attr == "backbone_3d":
            info["num_point_features"] = int(module.num_point_features)
            info["backbone_channels"] = dict(getattr(module, "backbone_channels", {}) or {})
        elif attr in ("map_to_bev_module", "backbone_2d"):
            info["num_bev_features"] = int(module.num_bev_features)
        elif attr == "image_backbone":
            info["image_channels"] = int(module.num_image_features)

    # ------------------------------------------------------------------------------ forward
    def forward(self, batch_dict: Dict[str, Any]) -> Any:
        raise NotImplementedError

    # ------------------------------------------------------------------------------ outputs
    def post_processing(self, batch_dict: Dict[str, Any]) -> Tuple[List[dict], Dict[str, Any]]:
        """RoI-head or anchor-head predictions -> (list of B {pred_boxes (K, 7), pred_scores
        (K,), pred_labels (K,) 1-based}, recall_dict), with MODEL.POST_PROCESSING's NMS and
        score threshold; CenterHead's own `final_box_dicts` without a RoI head."""
        post = self.model_cfg.get("POST_PROCESSING", None) or {}
        thresholds = list(read(post, POST_PROCESSING_KEYS, "RECALL_THRESH_LIST"))
        recall_dict: Dict[str, Any] = {}
        if "batch_box_preds" not in batch_dict:
            pred_dicts = batch_dict["final_box_dicts"]
            for b, pred in enumerate(pred_dicts):
                recall_dict = self.generate_recall_record(
                    pred["pred_boxes"], None, recall_dict, batch_dict, b, thresholds
                )
            return pred_dicts, recall_dict
        nms_cfg = post.get("NMS_CONFIG", None) or {}
        nms_type = read(nms_cfg, NMS_CONFIG_KEYS, "NMS_TYPE")
        if nms_type not in NMS_TYPES:
            raise ConfigError(
                f"MODEL.POST_PROCESSING.NMS_CONFIG.NMS_TYPE: {nms_type!r} is not supported "
                f"(known: {', '.join(NMS_TYPES)})"
            )
        fusion = str(read(post, POST_PROCESSING_KEYS, "ROI_SCORE_FUSION"))
        if fusion not in ("none", "sqrt"):
            raise ConfigError(
                f"MODEL.POST_PROCESSING.ROI_SCORE_FUSION: expected 'none' or 'sqrt', got {fusion!r}"
            )
        pred_dicts = []
        for b in range(int(batch_dict["batch_size"])):
            box_preds = batch_dict["batch_box_preds"][b]
            cls_logits = batch_dict["batch_cls_preds"][b]
            if "rois" in batch_dict:
                rois = batch_dict["rois"][b]
                # The labels are the RoIs' (the RoI heads score class-agnostic: one logit per
                # RoI), where OpenPCDet picks them by has_class_labels.
                labels = batch_dict["roi_labels"][b].long()
                valid = labels > 0  # padded RoIs carry label 0
            else:  # a dense head's boxes (AnchorHeadSingle): the best class's logit labels
                rois = None
                labels = cls_logits.argmax(dim=-1) + 1
                valid = torch.ones_like(labels, dtype=torch.bool)
            box_preds, cls_logits, labels = box_preds[valid], cls_logits[valid], labels[valid]
            raw = cls_logits.max(dim=-1).values if cls_logits.shape[-1] > 1 else cls_logits[:, 0]
            raw_score = read(post, POST_PROCESSING_KEYS, "OUTPUT_RAW_SCORE")
            if batch_dict.get("cls_preds_normalized", False) or raw_score:
                scores = raw
            else:
                scores = torch.sigmoid(raw)
            if fusion == "sqrt":
                if rois is None:
                    raise ConfigError(
                        "MODEL.POST_PROCESSING.ROI_SCORE_FUSION: sqrt needs a RoI head (its "
                        "roi_scores); this model has none"
                    )
                roi_scores = batch_dict["roi_scores"][b][valid].clamp_min(0)
                scores = torch.sqrt(scores.clamp_min(0) * roi_scores)
            keep = scores >= float(read(post, POST_PROCESSING_KEYS, "SCORE_THRESH"))
            box_preds, scores, labels = box_preds[keep], scores[keep], labels[keep]
            kept = self._nms(box_preds, scores, labels, nms_cfg, nms_type)
            pred_dicts.append(
                {
                    "pred_boxes": box_preds[kept],
                    "pred_scores": scores[kept],
                    "pred_labels": labels[kept],
                }
            )
            recall_dict = self.generate_recall_record(
                box_preds[kept],
                None if rois is None else rois[valid],
                recall_dict,
                batch_dict,
                b,
                thresholds,
            )
        return pred_dicts, recall_dict

    @staticmethod
    def _nms(
        boxes: torch.Tensor,
        scores: torch.Tensor,
        labels: torch.Tensor,
        nms_cfg: Mapping,
        nms_type: str,
    ) -> torch.Tensor:
        """Kept indices (score-descending) of class-agnostic or per-class rotated NMS.

        boxes (K, 7), scores (K,), labels (K,)."""
        from ...ops.iou3d_nms import nms_normal

        if boxes.shape[0] == 0:
            return torch.zeros(0, dtype=torch.long, device=boxes.device)
        fn = nms_normal if "normal" in nms_type else nms_rotated
        thresh = float(read(nms_cfg, NMS_CONFIG_KEYS, "NMS_THRESH"))
        pre = read(nms_cfg, NMS_CONFIG_KEYS, "NMS_PRE_MAXSIZE")
        post = read(nms_cfg, NMS_CONFIG_KEYS, "NMS_POST_MAXSIZE")

        def run(idx: torch.Tensor) -> torch.Tensor:
            keep = fn(
                boxes[idx].detach(),
                scores[idx].detach(),
                thresh,
                pre_maxsize=pre,
                post_max_size=post,
            )
            return idx[torch.as_tensor(keep, dtype=torch.long, device=boxes.device)]

        if not read(nms_cfg, NMS_CONFIG_KEYS, "MULTI_CLASSES_NMS"):
            return run(torch.arange(boxes.shape[0], device=boxes.device))
        kept = [run(torch.nonzero(labels == c).flatten()) for c in torch.unique(labels)]
        kept_all = torch.cat(kept)
        order = torch.argsort(scores[kept_all], descending=True)
        return kept_all[order][:post] if post else kept_all[order]

    @staticmethod
    def generate_recall_record(
        box_preds: torch.Tensor,
        rois: Optional[torch.Tensor],
        recall_dict: Dict[str, Any],
        batch_dict: Mapping[str, Any],
        index: int,
        thresh_list: Sequence[float],
    ) -> Dict[str, Any]:
        """Counts GT boxes recalled at each 3D IoU threshold (OpenPCDet's recall record).

        box_preds (K, 7), rois (R, 7) or None; GT from batch_dict['gt_boxes'] (B, G, 8)."""
        if "gt_boxes" not in batch_dict:
            return recall_dict
        if not recall_dict:
            recall_dict["gt"] = 0
            for t in thresh_list:
                recall_dict[f"roi_{t}"] = 0
                recall_dict[f"rcnn_{t}"] = 0
        gt = batch_dict["gt_boxes"][index]
        gt = gt[gt[:, -1] > 0] if gt.shape[0] else gt
        recall_dict["gt"] += int(gt.shape[0])
        if gt.shape[0] == 0:
            return recall_dict
        gt7 = gt[:, :7].detach()
        for key, boxes in (("rcnn", box_preds), ("roi", rois)):
            if boxes is None or boxes.shape[0] == 0:
                continue
            iou = torch.as_tensor(boxes_iou3d(boxes[:, :7].detach(), gt7))
            best = iou.max(dim=0).values
            for t in thresh_list:
                recall_dict[f"{key}_{t}"] += int((best > t).sum())
        return recall_dict

    # ------------------------------------------------------------------------------ checkpoints
    def _load_state_dict(
        self, model_state: Mapping[str, torch.Tensor], source: str = "checkpoint"
    ) -> Dict[str, List[str]]:
        """Loads matching keys; returns {'loaded', 'missing', 'unexpected', 'mismatched'}.
        Refuses (ValueError naming `source` and the key) a state that is not a dict of
        tensors, a non-finite floating tensor, and a dtype of another kind than the model's
        (pcdet_ev.utils.checkpoint_check)."""
        check_model_state(model_state, source)
        own = self.state_dict()
        check_dtypes(model_state, own, source)
        update: Dict[str, torch.Tensor] = {}
        report: Dict[str, List[str]] = {"missing": [], "unexpected": [], "mismatched": []}
        for key, val in model_state.items():
            if key.startswith("module_list."):
                continue  # checkpoints of pcdet_ev < 0.2 held every module twice
            if key not in own:
                report["unexpected"].append(key)
                continue
            target = own[key]
            if val.shape != target.shape and val.dim() == 5:
                # spconv 1.x stored sparse-conv weights as (kD, kH, kW, in, out)
                permuted = val.permute(4, 0, 1, 2, 3)
                if permuted.shape == target.shape:
                    val = permuted.contiguous()
            if val.shape != target.shape:
                report["mismatched"].append(
                    f"{key} (checkpoint {tuple(val.shape)}, model {tuple(target.shape)})"
                )
                continue
            update[key] = val
        mismatched = {m.split(" ")[0] for m in report["mismatched"]}
        report["missing"] = [k for k in own if k not in update and k not in mismatched]
        own.update(update)
        self.load_state_dict(own)
        report["loaded"] = sorted(update)
        return report

    @staticmethod
    def _read_checkpoint(filename: str, to_cpu: bool) -> Dict[str, Any]:
        if not os.path.isfile(filename):
            raise FileNotFoundError(f"{filename}: checkpoint not found")
        location = torch.device("cpu") if to_cpu or not torch.cuda.is_available() else None
        try:
            # weights only: a checkpoint holding code is refused (ValueError naming the file)
            checkpoint = load_checkpoint_file(filename, map_location=location)
        except (RefusedInputError, CorruptCheckpointError):
            raise
        except (
            RuntimeError,
            EOFError,
            OSError,
            ValueError,
            KeyError,
            pickle.UnpicklingError,
        ) as err:
            raise ValueError(
                f"{filename}: cannot read the checkpoint (truncated?): {err}"
            ) from None
        if not isinstance(checkpoint, Mapping):
            raise ValueError(f"{filename}: expected a checkpoint dict, got {type(checkpoint)}")
        return dict(checkpoint)

    def load_params_from_file(
        self,
        filename: str,
        logger: Optional[logging.Logger] = None,
        to_cpu: bool = True,
        pre_trained_path: Optional[str] = None,
    ) -> Dict[str, List[str]]:
        """Loads `model_state` (or a bare state dict) non-strictly; logs and returns the report
        of missing, unexpected and shape-mismatched keys. An official Ev-3DOD checkpoint (keys
        under lidar. / camera.) has the modules whose parameters are the same renamed onto
        ours (pcdet_ev.config.official.OFFICIAL_PARAM_PREFIXES: the 3D and 2D backbones and
        the dense head); the substituted modules' tensors are reported as unexpected."""
        from ...config.official import is_official_state_dict, map_official_state_dict

        logger = logger or logging.getLogger(__name__)
        checkpoint = self._read_checkpoint(filename, to_cpu)
        model_state = checkpoint.get("model_state", checkpoint)
        version = checkpoint.get("version", None)
        logger.info("==> Loading parameters from %s (version %s)", filename, version)
        skipped: Dict[str, int] = {}
        if isinstance(model_state, Mapping) and is_official_state_dict(model_state):
            model_state, skipped = map_official_state_dict(model_state)
            logger.info(
                "official Ev-3DOD checkpoint: %d tensors renamed onto pcdet_ev's modules; not "
                "loaded (modules pcdet_ev substitutes): %s",
                len(model_state),
                ", ".join(f"{p} ({n})" for p, n in skipped.items()) or "none",
            )
        report = self._load_state_dict(model_state, filename)
        report["unexpected"] += [f"{p}* ({n} tensors)" for p, n in skipped.items()]
        for kind in ("missing", "unexpected", "mismatched"):
            if report[kind]:
                shown = ", ".join(report[kind][:10])
                more = f" (+{len(report[kind]) - 10} more)" if len(report[kind]) > 10 else ""
                logger.info("%d %s keys: %s%s", len(report[kind]), kind, shown, more)
        logger.info("==> Done (loaded %d/%d)", len(report["loaded"]), len(self.state_dict()))
        return report

    def load_params_for_eval(
        self, filename: str, logger: Optional[logging.Logger] = None, to_cpu: bool = True
    ) -> Dict[str, List[str]]:
        """load_params_from_file for evaluation and inference: a checkpoint that misses or
        mismatches any weight of the model is refused (ValueError naming the file), since the
        model would otherwise run with untrained weights and give silently wrong answers."""
        report = self.load_params_from_file(filename, logger=logger, to_cpu=to_cpu)
        bad = report["missing"] + report["mismatched"]
        if bad:
            raise ValueError(
                f"{filename}: does not match the model ({len(report['missing'])} missing, "
                f"{len(report['mismatched'])} mismatched weights, e.g. {bad[:3]}): a checkpoint "
                "of another architecture or config?"
            )
        return report

    def load_params_with_optimizer(
        self,
        filename: str,
        to_cpu: bool = False,
        optimizer: Optional[torch.optim.Optimizer] = None,
        logger: Optional[logging.Logger] = None,
    ) -> Tuple[int, int]:
        """Resumes model and optimizer from an OpenPCDet checkpoint; returns (epoch, it)."""
        logger = logger or logging.getLogger(__name__)
        checkpoint = self._read_checkpoint(filename, to_cpu)
        logger.info("==> Resuming from %s", filename)
        if "model_state" not in checkpoint:
            raise ValueError(f"{filename}: cannot resume, the checkpoint has no 'model_state'")
        report = self._load_state_dict(checkpoint["model_state"], filename)
        if report["missing"] or report["mismatched"]:
            raise ValueError(
                f"{filename}: cannot resume, the checkpoint does not match the model "
                f"(missing {report['missing'][:5]}, mismatched {report['mismatched'][:5]})"
            )
        if optimizer is not None and checkpoint.get("optimizer_state") is not None:
            optimizer.load_state_dict(checkpoint["optimizer_state"])
        return int(checkpoint.get("epoch", 0)), int(checkpoint.get("it", 0))
