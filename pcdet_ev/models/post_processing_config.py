"""MODEL.POST_PROCESSING: the detector-level keys (score threshold, NMS, recall report) and
their check at config load (``module_config.check_model_keys``) and at build."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Dict, Optional, Sequence

from ..config.errors import ConfigError

__all__ = ["NMS_KEYS", "NMS_TYPES", "POST_PROCESSING_KEYS", "check_post_processing_cfg"]

POST_PROCESSING_KEYS: Dict[str, str] = {
    "RECALL_THRESH_LIST": "list of float: 3D IoU thresholds of the recall report",
    "SCORE_THRESH": "float (0.1): RoI-head predictions below this score are dropped",
    "OUTPUT_RAW_SCORE": "bool (False): RoI head: report the logit instead of the sigmoid",
    "EVAL_METRIC": "str: kept for OpenPCDet configs; pcdet_ev evaluates with the Waymo metric",
    "NMS_CONFIG": "mapping: MULTI_CLASSES_NMS, NMS_TYPE, NMS_THRESH, NMS_PRE_MAXSIZE, "
    "NMS_POST_MAXSIZE (RoI-head predictions)",
    "ROI_SCORE_FUSION": "'none' (OpenPCDet: the head's score) or 'sqrt' (LoGoNet / Ev-3DOD: "
    "sqrt(sigmoid(cls) * roi_score))",
}
NMS_KEYS = ("MULTI_CLASSES_NMS", "NMS_TYPE", "NMS_THRESH", "NMS_PRE_MAXSIZE", "NMS_POST_MAXSIZE")
NMS_TYPES = ("nms_gpu", "nms_rotated", "nms_normal_gpu", "nms_normal")


def _check_section(cfg: Mapping, allowed: Sequence[str], where: str) -> None:
    for key in cfg:
        if key not in allowed:
            raise ConfigError(
                f"{where}: unknown key {key!r} (allowed: {', '.join(sorted(allowed))})"
            )


def check_post_processing_cfg(post: Optional[Mapping]) -> None:
    """MODEL.POST_PROCESSING's keys and its NMS_CONFIG's; ConfigError naming the key."""
    post = post or {}
    _check_section(post, list(POST_PROCESSING_KEYS), "MODEL.POST_PROCESSING")
    _check_section(post.get("NMS_CONFIG", None) or {}, NMS_KEYS, "MODEL.POST_PROCESSING.NMS_CONFIG")
