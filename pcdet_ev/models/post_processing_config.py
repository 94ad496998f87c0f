"""MODEL.POST_PROCESSING: the detector-level keys (score threshold, NMS, recall report) and
their check at config load (``module_config.check_model_keys``) and at build."""

from __future__ import annotations

from typing import Any, Dict, Optional

from ..config.keys import OPTIONAL, Key, Section
from ..config.values import check_keys

__all__ = [
    "NMS_CONFIG_KEYS",
    "NMS_KEYS",
    "NMS_TYPES",
    "POST_PROCESSING_KEYS",
    "check_post_processing_cfg",
]

NMS_TYPES = ("nms_gpu", "nms_rotated", "nms_normal_gpu", "nms_normal")
# Read by Detector3DTemplate.post_processing / _nms (RoI-head predictions).
NMS_CONFIG_KEYS: Dict[str, Key] = {
    "MULTI_CLASSES_NMS": Key("bool", False, "true: NMS per class"),
    "NMS_TYPE": Key("str", "nms_gpu", f"one of {', '.join(NMS_TYPES)} (normal: axis-aligned)"),
    "NMS_THRESH": Key("float", 0.7, "IoU above which the lower box goes"),
    "NMS_PRE_MAXSIZE": Key("int or null", None, "boxes into NMS, by score (null: all)"),
    "NMS_POST_MAXSIZE": Key("int or null", None, "boxes kept (null: all)"),
}
NMS_KEYS = tuple(NMS_CONFIG_KEYS)
POST_PROCESSING_KEYS: Dict[str, Any] = {
    "RECALL_THRESH_LIST": Key(
        "list of float", [0.3, 0.5, 0.7], "3D IoU thresholds of the recall report"
    ),
    "SCORE_THRESH": Key("float", 0.1, "RoI-head predictions below this score are dropped"),
    "OUTPUT_RAW_SCORE": Key("bool", False, "RoI head: report the logit instead of the sigmoid"),
    "EVAL_METRIC": Key(
        "str", OPTIONAL, "kept for OpenPCDet configs; pcdet_ev evaluates with the Waymo metric"
    ),
    "NMS_CONFIG": Section(Key("mapping", {}, "NMS of the RoI-head predictions"), NMS_CONFIG_KEYS),
    "ROI_SCORE_FUSION": Key(
        "str",
        "none",
        "none (OpenPCDet: the head's score) or sqrt (LoGoNet / Ev-3DOD: sqrt(sigmoid(cls) * "
        "roi_score))",
    ),
}


def check_post_processing_cfg(post: Optional[Dict[str, Any]]) -> None:
    """MODEL.POST_PROCESSING's keys and its NMS_CONFIG's; ConfigError naming the key."""
    post = post or {}
    check_keys(post, POST_PROCESSING_KEYS, "MODEL.POST_PROCESSING")
    nms = post.get("NMS_CONFIG", None) or {}
    check_keys(nms, NMS_CONFIG_KEYS, "MODEL.POST_PROCESSING.NMS_CONFIG")
