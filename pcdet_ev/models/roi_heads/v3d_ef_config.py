"""V3D-EF head config: MODEL.EVENT_ROI_HEAD checked, with its defaults filled in.

``resolve_v3d_ef_config`` is the one place that knows the head's keys, their defaults and
which values and combinations are allowed (a one-line ConfigError naming the key otherwise);
it builds nothing, so ``V3DEFHead.check_config`` runs it at load time. What each key means is
``V3DEFHead.CONFIG_KEYS`` (``tools/print_config.py --describe V3DEFHead``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Dict, Sequence

from ...config.errors import ConfigError
from .roi_head_template import resolve_section

__all__ = [
    "DEFAULTS",
    "FUSION_MODES",
    "GRID_DEFAULTS",
    "LAYER_KEYS",
    "LOSS_DEFAULTS",
    "MOTION_PARAMS",
    "SCORE_FUSIONS",
    "TARGET_DEFAULTS",
    "resolve_v3d_ef_config",
]

_PATH = "MODEL.EVENT_ROI_HEAD"
FUSION_MODES = ("after", "before", "lidar_only", "event_only")
SCORE_FUSIONS = ("product", "sqrt", "none")
MOTION_PARAMS = ("window", "rate")

DEFAULTS: Dict[str, Any] = {
    "FUSION": "after",
    "NONEMPTY_MASK": True,
    "MOTION_CONFIDENCE": True,
    "SCORE_FUSION": "product",
    "TIME_INPUT": False,
    "MOTION_PARAM": "window",
    "ROI_GEOMETRY_INPUT": False,
    "SCENE_CONTEXT": None,
    "EGO_MOTION_INPUT": False,
    "MOTION_PRIOR": False,
    "SHARED_FC": [128, 128],
    "REG_FC": [128, 128],
    "CLS_FC": [128, 128],
    "DP_RATIO": 0.3,
}
GRID_DEFAULTS: Dict[str, Any] = {
    "FEATURES_SOURCE": ["x_conv3", "x_conv4"],
    "GRID_SIZE": 6,
    "POOL_LAYERS": {
        "x_conv3": {"MLPS": [[16, 16], [16, 16]], "POOL_RADIUS": [0.8, 1.2], "NSAMPLE": [8, 8]},
        "x_conv4": {"MLPS": [[32, 32], [32, 32]], "POOL_RADIUS": [1.2, 2.4], "NSAMPLE": [8, 8]},
    },
    "EVENT_MLPS": [32],
}
LAYER_KEYS = {"MLPS": None, "POOL_RADIUS": None, "NSAMPLE": None}
TARGET_DEFAULTS: Dict[str, Any] = {
    "ROI_PER_IMAGE": 96,
    "REG_TARGET": "motion",
    "USE_DETECTIONS": True,
    "MATCH_IOU": 0.3,
    "GT_JITTER": {"COPIES": 1, "CENTER_STD": 0.1, "SIZE_STD": 0.05, "HEADING_STD": 0.05},
    "CONF_IOU_LOW": 0.25,
    "CONF_IOU_HIGH": 0.75,
}
LOSS_DEFAULTS: Dict[str, Any] = {
    "REG_WEIGHT": 1.0,
    "CORNER_WEIGHT": 1.0,
    "SCORE_WEIGHT": 1.0,
    "CODE_WEIGHTS": [1.0, 1.0, 1.0, 1.0],
    "POINT_MOTION_WEIGHT": 0.0,
}


def resolve_v3d_ef_config(model_cfg: Mapping[str, Any]) -> Dict[str, Dict[str, Any]]:
    """MODEL.EVENT_ROI_HEAD checked (ConfigError) with defaults filled in: {head: the
    top-level keys, ROI_GRID_POOL, TARGET_CONFIG, LOSS_CONFIG}; builds nothing."""
    cfg = {**DEFAULTS, **{k: v for k, v in model_cfg.items() if k in DEFAULTS}}
    if cfg["FUSION"] not in FUSION_MODES:
        raise ConfigError(
            f"MODEL.EVENT_ROI_HEAD.FUSION: expected one of {FUSION_MODES}, got {cfg['FUSION']!r}"
        )
    if cfg["SCORE_FUSION"] not in SCORE_FUSIONS:
        raise ConfigError(
            f"MODEL.EVENT_ROI_HEAD.SCORE_FUSION: expected one of {SCORE_FUSIONS}, got "
            f"{cfg['SCORE_FUSION']!r}"
        )
    if cfg["MOTION_PARAM"] not in MOTION_PARAMS:
        raise ConfigError(
            f"MODEL.EVENT_ROI_HEAD.MOTION_PARAM: expected one of {MOTION_PARAMS}, got "
            f"{cfg['MOTION_PARAM']!r}"
        )
    scene = cfg["SCENE_CONTEXT"]
    if scene is not None and len(scene) > 0:
        if not (
            isinstance(scene, Sequence)
            and len(scene) == 2
            and all(isinstance(v, int) and v > 0 for v in scene)
        ):
            raise ConfigError(
                f"MODEL.EVENT_ROI_HEAD.SCENE_CONTEXT: expected null, [] or [rows, cols] of "
                f"positive ints, got {scene!r}"
            )
        if cfg["FUSION"] == "lidar_only":
            raise ConfigError(
                "MODEL.EVENT_ROI_HEAD.SCENE_CONTEXT: needs the event path (FUSION "
                "lidar_only has none; set SCENE_CONTEXT [] with it)"
            )
    if cfg["FUSION"] == "before" and not cfg["NONEMPTY_MASK"]:
        raise ConfigError(
            "MODEL.EVENT_ROI_HEAD: FUSION before needs NONEMPTY_MASK True (events and V0 "
            "are fused at the voxel centroids)"
        )
    target = resolve_section(
        model_cfg.get("TARGET_CONFIG"),
        TARGET_DEFAULTS,
        f"{_PATH}.TARGET_CONFIG",
        nested=("GT_JITTER",),
    )
    if target["REG_TARGET"] not in ("motion", "box"):
        raise ConfigError(
            "MODEL.EVENT_ROI_HEAD.TARGET_CONFIG.REG_TARGET: expected motion or box, got "
            f"{target['REG_TARGET']!r}"
        )
    if not 0 <= target["CONF_IOU_LOW"] < target["CONF_IOU_HIGH"] <= 1:
        raise ConfigError(
            "MODEL.EVENT_ROI_HEAD.TARGET_CONFIG: expected 0 <= CONF_IOU_LOW < CONF_IOU_HIGH "
            f"<= 1, got {target['CONF_IOU_LOW']}, {target['CONF_IOU_HIGH']}"
        )
    pool = resolve_section(model_cfg.get("ROI_GRID_POOL"), GRID_DEFAULTS, f"{_PATH}.ROI_GRID_POOL")
    layers = pool["POOL_LAYERS"]
    if not isinstance(layers, Mapping):
        raise ConfigError(f"{_PATH}.ROI_GRID_POOL.POOL_LAYERS: expected a mapping, got {layers!r}")
    for src, layer in layers.items():
        resolve_section(layer, LAYER_KEYS, f"{_PATH}.ROI_GRID_POOL.POOL_LAYERS.{src}")
    return {
        "head": cfg,
        "ROI_GRID_POOL": pool,
        "TARGET_CONFIG": target,
        "LOSS_CONFIG": resolve_section(
            model_cfg.get("LOSS_CONFIG"), LOSS_DEFAULTS, f"{_PATH}.LOSS_CONFIG"
        ),
    }
