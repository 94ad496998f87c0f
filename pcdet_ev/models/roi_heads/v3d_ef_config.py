"""V3D-EF head config: MODEL.EVENT_ROI_HEAD checked, with its defaults filled in.

The head's keys are declared once here (``CONFIG_KEYS``, which is ``V3DEFHead.CONFIG_KEYS``:
each key's type, default and meaning, ``pcdet_ev.config.keys``); the ``*_DEFAULTS`` are derived
from the declarations. ``resolve_v3d_ef_config`` fills them in and checks which values and
combinations are allowed (a one-line ConfigError naming the key otherwise); it builds nothing,
so ``V3DEFHead.check_config`` runs it at load time (``tools/print_config.py --describe
V3DEFHead`` lists the keys).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Dict, Sequence

from ...config.errors import ConfigError
from ...config.keys import Key, Section
from ...config.keys import defaults as declared_defaults
from .roi_head_template import grid_level_keys, resolve_section

__all__ = [
    "CONFIG_KEYS",
    "DEFAULTS",
    "FUSION_MODES",
    "GRID_DEFAULTS",
    "GRID_KEYS",
    "HEAD_KEYS",
    "JITTER_KEYS",
    "LAYER_KEYS",
    "LOSS_DEFAULTS",
    "LOSS_KEYS",
    "MOTION_PARAMS",
    "SCORE_FUSIONS",
    "TARGET_DEFAULTS",
    "TARGET_KEYS",
    "resolve_v3d_ef_config",
]

_PATH = "MODEL.EVENT_ROI_HEAD"
FUSION_MODES = ("after", "before", "lidar_only", "event_only")
SCORE_FUSIONS = ("product", "sqrt", "none")
MOTION_PARAMS = ("window", "rate")

# The declared keys of MODEL.EVENT_ROI_HEAD (V3DEFHead.CONFIG_KEYS): their defaults are the
# *_DEFAULTS resolve_v3d_ef_config fills in (derived below, never a second copy).
HEAD_KEYS: Dict[str, Key] = {
    "FUSION": Key(
        "str",
        "after",
        "after (ours: pool V0 and events separately, concat after) | before | lidar_only | "
        "event_only",
    ),
    "NONEMPTY_MASK": Key(
        "bool",
        True,
        "sample events at the non-empty voxels' centroids (False: at the RoI grid points)",
    ),
    "MOTION_CONFIDENCE": Key("bool", True, "p_t = p0 * p_{0->t} (False: p_t = p0)"),
    "SCORE_FUSION": Key(
        "str",
        "product",
        "product (p0 * p) | sqrt (the official: sqrt(p0 * p)) | none (p_t = p0: the "
        "confidence head trains but does not rescore)",
        "the paper",
    ),
    "TIME_INPUT": Key(
        "bool",
        False,
        "add a learned term of the window length t to the first shared FC layer (the voxel "
        "grid normalises time over [0, t), so the events alone do not say how long the window "
        "is)",
        "the paper",
    ),
    "MOTION_PARAM": Key(
        "str",
        "window",
        "window (the head predicts the motion of [0, t)) | rate (it predicts a motion per "
        "period, scaled by t: M = t * rate, zero at t = 0; the regression loss is on the rate, "
        "one target for every t of a constant-velocity object)",
        "the paper",
    ),
    "ROI_GEOMETRY_INPUT": Key(
        "bool",
        False,
        "add a learned term of the RoI's own box (position, size, heading) to the first shared "
        "FC layer (the pooled features are box-local, so the head cannot tell where the box "
        "is, and the image motion of an object depends on its depth, bearing and heading)",
        "the paper",
    ),
    "SCENE_CONTEXT": Key(
        "null, [] or [rows, cols] of int >= 1",
        None,
        "[rows, cols]: add a learned term of the whole window's event features, average-pooled "
        "to a rows x cols grid, to the first shared FC layer (labels at t are in the active "
        "frame, so the head must tell the ego's motion, which moves every event, from the "
        "object's); null or []: none",
        "the paper",
    ),
    "EGO_MOTION_INPUT": Key(
        "bool",
        False,
        "add a learned term of the ego's odometry over [0, t) (batch_dict['ego_motion'] "
        "(B, T, 3) [dx, dy, dyaw] in the t = 0 LiDAR frame, as a rate per period) to the first "
        "shared FC layer (the labels at t are in the active frame, and an object's events show "
        "its motion relative to the moving ego)",
        "the paper",
    ),
    "MOTION_PRIOR": Key(
        "bool",
        False,
        "a tracker's motion as a prior. Each RoI takes the Kalman track velocity and yaw rate "
        "of its nearest stage-1 detection (batch_dict['track_prior'], built online from the "
        "past active frames by pcdet_ev.tracking.track_prior); as a motion code per period it "
        "is added to the first shared FC layer and to the predicted motion (the head predicts "
        "the correction)",
        "the paper",
    ),
    "SHARED_FC": Key("list of int", [128, 128], "Linear+BN+ReLU on the flattened grid"),
    "REG_FC": Key("list of int", [128, 128], "motion branch before Linear(., 4)"),
    "CLS_FC": Key("list of int", [128, 128], "confidence branch before Linear(., 1)"),
    "DP_RATIO": Key("float", 0.3, "dropout between FC layers"),
}
LAYER_KEYS: Dict[str, Key] = {
    "MLPS": Key("list of [int, ...], one per radius", doc="MLP widths per ball"),
    "POOL_RADIUS": Key("list of number > 0", doc="ball radii (m)"),
    "NSAMPLE": Key("list of int >= 1, one per radius", doc="neighbours per ball"),
}
GRID_KEYS: Dict[str, Any] = {
    **grid_level_keys(
        LAYER_KEYS, "one entry per FEATURES_SOURCE level (V0 and event blocks alike)"
    ),
    "EVENT_MLPS": Key(
        "list of int",
        [32],
        "per-grid-point MLP on the sampled event features (used with NONEMPTY_MASK False)",
    ),
}
JITTER_KEYS: Dict[str, Key] = {
    "COPIES": Key("int >= 0", 1, "jittered copies of each GT box as training RoIs"),
    "CENTER_STD": Key("number >= 0", 0.1, "centre noise (fractions of the size)"),
    "SIZE_STD": Key("number >= 0", 0.05, "size noise (fractions of the size)"),
    "HEADING_STD": Key("number >= 0", 0.05, "heading noise (rad)"),
}
TARGET_KEYS: Dict[str, Any] = {
    "ROI_PER_IMAGE": Key("int >= 1", 96, "training RoIs per sample"),
    "REG_TARGET": Key(
        "str",
        "motion",
        "motion (the RoI moved rigidly with its object) | box (the object's GT box at t: "
        "motion and refinement)",
    ),
    "USE_DETECTIONS": Key("bool", True, "stage-1 boxes as training RoIs"),
    "MATCH_IOU": Key("number in [0, 1]", 0.3, "3D IoU to a t = 0 GT of the same class"),
    "GT_JITTER": Section(Key("mapping", {}, "jittered GT boxes as training RoIs"), JITTER_KEYS),
    "CONF_IOU_LOW": Key(
        "number in [0, 1]", 0.25, "theta_L: IoU below which the confidence target is 0"
    ),
    "CONF_IOU_HIGH": Key(
        "number in [0, 1]", 0.75, "theta_H: IoU at or above which it is 1 (> CONF_IOU_LOW)"
    ),
}
LOSS_KEYS: Dict[str, Key] = {
    "REG_WEIGHT": Key("number >= 0", 1.0, "lambda_1: the smooth-L1 motion loss"),
    "CORNER_WEIGHT": Key("number >= 0", 1.0, "the corner loss"),
    "SCORE_WEIGHT": Key("number >= 0", 1.0, "lambda_2: the BCE confidence loss"),
    "CODE_WEIGHTS": Key("list of 4 numbers", [1.0, 1.0, 1.0, 1.0], "per motion code"),
    "POINT_MOTION_WEIGHT": Key(
        "number >= 0",
        0.0,
        "> 0 adds a dense training-only loss: a small MLP per pooled level regresses each "
        "non-empty voxel centroid's motion per period in the active frame, from its virtual "
        "event feature, its V0 feature and its position; the target is its GT box's rigid "
        "motion, zero off the objects; fore- and background points weigh half each",
        "the paper: none",
    ),
}
CONFIG_KEYS: Dict[str, Any] = {
    **HEAD_KEYS,
    "ROI_GRID_POOL": Section(Key("mapping", {}, "RoI grid pooling of V0 and events"), GRID_KEYS),
    "TARGET_CONFIG": Section(Key("mapping", {}, "training RoIs and targets"), TARGET_KEYS),
    "LOSS_CONFIG": Section(Key("mapping", {}, "the losses"), LOSS_KEYS),
}

DEFAULTS: Dict[str, Any] = declared_defaults(HEAD_KEYS)
GRID_DEFAULTS: Dict[str, Any] = declared_defaults(GRID_KEYS)
TARGET_DEFAULTS: Dict[str, Any] = {
    **declared_defaults(TARGET_KEYS),
    "GT_JITTER": declared_defaults(JITTER_KEYS),
}
LOSS_DEFAULTS: Dict[str, Any] = declared_defaults(LOSS_KEYS)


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
        resolve_section(
            layer, dict.fromkeys(LAYER_KEYS), f"{_PATH}.ROI_GRID_POOL.POOL_LAYERS.{src}"
        )
    return {
        "head": cfg,
        "ROI_GRID_POOL": pool,
        "TARGET_CONFIG": target,
        "LOSS_CONFIG": resolve_section(
            model_cfg.get("LOSS_CONFIG"), LOSS_DEFAULTS, f"{_PATH}.LOSS_CONFIG"
        ),
    }
