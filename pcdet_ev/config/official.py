"""The official Ev-3DOD configs (mickeykang16/Ev3DOD, `Stage2/detection/tools/cfgs/`) run
unmodified: a config whose MODEL.NAME or DATASET is an official name is rewritten into the
closest pcdet_ev config, Ev3DOD (stage 1 + V3D-EF) on EvWaymoDataset / DSEC3DODDataset.

How: the shipped pcdet_ev config of that dataset (`TEMPLATES`) is the skeleton, and every official
value that means the same here is carried over onto it (`translate_official_config`; the key
map is docs/CONFIGS.md "Official Ev-3DOD configs"). Each official module is looked up in
`MODULE_ALIASES`: the same computation under another name is an alias (a note); a different
module is a **substitution** (one line saying what changed and that the official weights will
not fit that part). A key that changes nothing here is accepted with a note. `strict=True`
(tools: `--strict_official`) turns every substitution into one ConfigError.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from easydict import EasyDict

from .errors import ConfigError

__all__ = [
    "MODULE_ALIASES",
    "OFFICIAL_PARAM_PREFIXES",
    "is_official_state_dict",
    "map_official_state_dict",
    "OFFICIAL_DATASETS",
    "OFFICIAL_DETECTORS",
    "OfficialTranslation",
    "is_official_config",
    "translate_official_config",
]

# official DATASET -> (pcdet_ev DATASET, the shipped model config of that dataset)
OFFICIAL_DATASETS = {
    "WaymoTrainingDataset": ("EvWaymoDataset", "cfgs/ev_waymo_models"),
    "DSECTrainingDataset": ("DSEC3DODDataset", "cfgs/dsec_models"),
}
# official MODEL.NAME -> (pcdet_ev detector, template config file name)
OFFICIAL_DETECTORS = {
    "CenterPointMM": ("Ev3DOD", "ev3dod.yaml"),
    "CenterPointMM_TIME": ("Ev3DOD", "ev3dod.yaml"),
    "CenterPointPC": ("CenterPoint", "centerpoint_voxel.yaml"),
}

_WEIGHTS = "the official weights will not fit this part"


@dataclass(frozen=True)
class Alias:
    """An official module: its pcdet_ev counterpart (None: dropped), whether it computes the
    same (alias) or not (substitution), what differs, and whether the official weights load
    into it (`OFFICIAL_PARAM_PREFIXES`)."""

    ours: Optional[str]
    same: bool
    what: str
    weights_fit: bool = False


# (official section, official NAME) -> Alias. Section "MODEL" is MODEL.NAME itself.
MODULE_ALIASES: Dict[Tuple[str, str], Alias] = {
    ("MODEL", "CenterPointMM"): Alias(
        "Ev3DOD",
        False,
        "LoGoNet stage 1 + LoGoHeadEv -> pcdet_ev's stage 1 + V3D-EF (the modules below)",
        True,
    ),
    ("MODEL", "CenterPointMM_TIME"): Alias(
        "Ev3DOD",
        False,
        "as CenterPointMM, with the window length t as a head input (TIME_INPUT)",
        True,
    ),
    ("MODEL", "CenterPointPC"): Alias(
        "CenterPoint",
        False,
        "the LiDAR-only one-stage detector (no image, no events, no RoI head)",
        True,
    ),
    ("VFE", "DynamicMeanVFE"): Alias(
        "MeanVFE",
        False,
        "the mean of each voxel's points: of at most MAX_POINTS_PER_VOXEL of them here, of all "
        "in the official (no weights)",
        True,
    ),
    ("BACKBONE_3D", "Backbone3D_align"): Alias(
        "VoxelResBackBone8x",
        True,
        "the same sparse ResNet backbone (8x), parameter for parameter",
        True,
    ),
    ("BACKBONE_3D", "Backbone3D"): Alias(
        "VoxelBackBone8x", False, "LoGoNet's sparse backbone -> VoxelBackBone8x"
    ),
    ("MAP_TO_BEV", "HeightCompression"): Alias("HeightCompression", True, "the same", True),
    ("BACKBONE_2D", "Backbone2D"): Alias(
        "BaseBEVBackbone", True, "OpenPCDet's BEV backbone, parameter for parameter", True
    ),
    ("DENSE_HEAD", "CenterHead"): Alias(
        "CenterHead", True, "the same, parameter for parameter", True
    ),
    ("DENSE_HEAD", "CenterHeadIOU"): Alias(
        "CenterHead", False, "CenterHead without the IoU branch (IOU_WEIGHT)"
    ),
    ("IMAGE_BACKBONE", "MMDETFPN"): Alias(
        "ResNetFPN", False, "the Swin-T + FPN image encoder -> a ResNet-FPN (stride 4)"
    ),
    ("EVENT_BACKBONE", "MMDETFPNEV"): Alias(
        "EventResNetFPN", False, "the Swin-T + FPN event encoder -> a ResNet-FPN (stride 4)"
    ),
    ("EVENT_BACKBONE", "MMDETFPNEVDOWN"): Alias(
        "EventResNetFPN", False, "the downsampling Swin event encoder -> a ResNet-FPN (stride 4)"
    ),
    ("EI_FUSION", "EIFUSION"): Alias(
        None, False, "event-image fusion in the encoders dropped: V3D-EF reads the event features"
    ),
    ("ROI_HEAD", "LoGoHead"): Alias(
        "RGBLiDARRoIHead",
        False,
        "LoGoNet's head (local-global fusion, GOF_LSTM, attention) -> the RGB-LiDAR RoI head "
        "(RoI-grid pooling of V0 + image features, fused after pooling)",
    ),
    ("ROI_HEAD_EV", "LoGoHeadEv"): Alias(
        "V3DEFHead",
        False,
        "the official event head -> V3D-EF (virtual 3D event features at the non-empty voxels, "
        "RoI-grid pooled with V0, motion + motion confidence)",
    ),
}

# An official checkpoint's state_dict prefixes (CenterPointMM: self.lidar / self.camera; the
# LiDAR modules registered as vfe, backbone3d, map_to_bev, backbone2d, dense_head) -> ours, for
# the modules whose parameters are the same; the other official prefixes are not loaded.
OFFICIAL_PARAM_PREFIXES = {
    "lidar.global_step": "global_step",
    "lidar.backbone3d.": "backbone_3d.",
    "lidar.backbone2d.": "backbone_2d.",
    "lidar.dense_head.": "dense_head.",
}
OFFICIAL_SKIPPED_PREFIXES = {
    "camera.img_backbone.": "the Swin image encoder (ResNetFPN here)",
    "camera.ev_backbone.": "the Swin event encoder (EventResNetFPN here)",
    "lidar.roi_head.": "LoGoHead (RGBLiDARRoIHead here)",
    "lidar.roi_head_ev.": "LoGoHeadEv (V3DEFHead here)",
}


def is_official_state_dict(state: Mapping[str, Any]) -> bool:
    """True for the state_dict of an official Ev-3DOD model (keys under lidar. / camera.)."""
    return bool(state) and all(str(k).startswith(("lidar.", "camera.")) for k in state)


def map_official_state_dict(state: Mapping[str, Any]) -> Tuple[Dict[str, Any], Dict[str, int]]:
    """An official state_dict -> (the tensors of the same modules under pcdet_ev's names,
    {official prefix: count} of those not loaded: the substituted modules' and any other)."""
    mapped: Dict[str, Any] = {}
    skipped: Dict[str, int] = {}
    for key, value in state.items():
        for theirs, ours in OFFICIAL_PARAM_PREFIXES.items():
            if key == theirs or (theirs.endswith(".") and key.startswith(theirs)):
                mapped[ours + key[len(theirs) :]] = value
                break
        else:
            prefix = next(
                (p for p in OFFICIAL_SKIPPED_PREFIXES if key.startswith(p)),
                ".".join(key.split(".")[:2]) + ".",
            )
            skipped[prefix] = skipped.get(prefix, 0) + 1
    return mapped, skipped


# DATA_CONFIG keys copied as they are (the same meaning here).
_DATA_KEYS = (
    "DATA_PATH",
    "PROCESSED_DATA_TAG",
    "POINT_CLOUD_RANGE",
    "DATA_SPLIT",
    "IMAGE_SCALE",
    "POINT_FEATURE_ENCODING",
)
_DATA_NOTES = {
    "USE_IMAGE": "the image is always read",
    "TTA": "no test-time augmentation",
    "OSS_PATH": "the official loaders' object-store path",
    "SAMPLED_INTERVAL": "every info is used",
    "SWEEP_COUNT": "one sweep: the active frame",
}
_RENAMED_STEPS = {"transform_points_to_voxels_placeholder": "transform_points_to_voxels"}
_DROPPED_STEPS = {
    "generate_voxel_coords": "LoGoNet's coarse voxel coordinates; our RoI pooling needs none",
    "pad_image": "images are not padded; the encoders take any size",
}
# Backbone3D / Backbone3D_align without CHANNELS (their default).
_OFFICIAL_3D_CHANNELS = (16, 32, 64, 128)
# Point features only the official multi-sweep loader adds (absent from one sweep's files).
_SWEEP_FEATURES = ("offset", "frameid")
# The official event head's TARGET_CONFIG / LOSS_WEIGHTS keys -> V3DEFHead's.
_EVENT_TARGET_KEYS = (
    ("ROI_PER_IMAGE", "ROI_PER_IMAGE"),
    ("CLS_FG_THRESH", "CONF_IOU_HIGH"),
    ("CLS_BG_THRESH", "CONF_IOU_LOW"),
)
_EVENT_LOSS_KEYS = (
    ("rcnn_reg_weight", "REG_WEIGHT"),
    ("rcnn_cls_weight", "SCORE_WEIGHT"),
    ("rcnn_corner_weight", "CORNER_WEIGHT"),
)
_CENTER_HEADS = ("center", "center_z", "dim", "rot")
_ROI_HEAD_KEYS = ("CLASS_AGNOSTIC", "SHARED_FC", "CLS_FC", "REG_FC", "DP_RATIO")


@dataclass
class OfficialTranslation:
    """The pcdet_ev config of an official one, with what was substituted and what only noted."""

    config: EasyDict
    substitutions: List[str] = field(default_factory=list)
    notes: List[str] = field(default_factory=list)

    def lines(self) -> List[str]:
        """One line per substitution, then one per note, as the tools print them."""
        return [f"substituted: {s}" for s in self.substitutions] + [
            f"note: {n}" for n in self.notes
        ]


def _name(section: Any) -> Optional[str]:
    return section.get("NAME") if isinstance(section, Mapping) else None


def is_official_config(config: Mapping) -> bool:
    """True when MODEL.NAME or the DATASET (DATA_CONFIG's, or a dataset config's top level) is
    an official Ev-3DOD name."""
    if not isinstance(config, Mapping):
        return False
    if _name(config.get("MODEL")) in OFFICIAL_DETECTORS:
        return True
    data = config.get("DATA_CONFIG", config)
    return isinstance(data, Mapping) and data.get("DATASET") in OFFICIAL_DATASETS


class _Translator:
    def __init__(self, official: Mapping, source: str) -> None:
        self.official = official
        self.source = source
        self.substitutions: List[str] = []
        self.notes: List[str] = []

    def substitute(self, path: str, text: str) -> None:
        self.substitutions.append(f"{path}: {text}")

    def note(self, path: str, text: str) -> None:
        self.notes.append(f"{path}: {text}")

    def module(self, section: str, path: str, name: Any) -> Optional[str]:
        """Our NAME for an official module (recording the alias or substitution); ConfigError
        for a name in no table."""
        alias = MODULE_ALIASES.get((section, name))
        if alias is None:
            known = sorted(n for s, n in MODULE_ALIASES if s == section)
            raise ConfigError(
                f"{self.source}: {path}.NAME: {name!r} is not an official Ev-3DOD module pcdet_ev "
                f"knows (known: {', '.join(known) or 'none'})"
            )
        if alias.same:
            self.note(f"{path}.NAME", f"{name} -> {alias.ours} ({alias.what})")
        else:
            target = alias.ours or "none"
            weights = "" if alias.weights_fit else f"; {_WEIGHTS}"
            self.substitute(f"{path}.NAME", f"{name} -> {target}: {alias.what}{weights}")
        return alias.ours

    # ------------------------------------------------------------------------------ data
    def data_config(self, data: Mapping, template: Mapping) -> EasyDict:
        """The translated DATA_CONFIG (or dataset config): the template's, with the official
        values of the same meaning."""
        out = EasyDict(copy.deepcopy(dict(template)))
        ours, _ = OFFICIAL_DATASETS[data["DATASET"]]
        out.DATASET = ours
        self.note("DATA_CONFIG.DATASET", f"{data['DATASET']} -> {ours}")
        for key in _DATA_KEYS:
            if key in data:
                out[key] = copy.deepcopy(data[key])
        if "IMAGE_SCALE" in data:  # `1` in some official files; the key is a float
            out.IMAGE_SCALE = float(data["IMAGE_SCALE"])
        self.sweep_features(out)
        if "EVENT_SCALE" in data:
            if ours == "DSEC3DODDataset":
                out.EVENT_SCALE = float(data["EVENT_SCALE"])
            else:
                self.note("DATA_CONFIG.EVENT_SCALE", "Ev-Waymo's events follow IMAGE_SCALE")
        for key, why in _DATA_NOTES.items():
            if key not in data:
                continue
            value = data[key]
            default = {
                "USE_IMAGE": True, "TTA": False, "SWEEP_COUNT": [0, 0]
            }.get(key)  # fmt: skip
            if key == "SAMPLED_INTERVAL" and isinstance(value, Mapping):
                changes = any(int(v) != 1 for v in value.values())
            else:
                changes = default is not None and value != default
            if changes:
                self.substitute(f"DATA_CONFIG.{key}", f"{value!r} -> {why}")
            else:
                self.note(f"DATA_CONFIG.{key}", f"{value!r}: {why}")
        if "GT_POINT_NUM" in data:
            self.substitute(
                "DATA_CONFIG.GT_POINT_NUM",
                f"{data['GT_POINT_NUM']} -> every labelled box kept (the official DSEC loader's "
                "minimum points per GT box)",
            )
        # The official loaders read the voxel/ files.
        out.setdefault("EVENTS", EasyDict())
        out.EVENTS.SOURCE = "voxel"
        self.note("DATA_CONFIG.EVENTS.SOURCE", "voxel: the official loader's voxel/ files")
        if "DATA_AUGMENTOR" in data:
            out.DATA_AUGMENTOR = self.augmentor(data["DATA_AUGMENTOR"])
        if "DATA_PROCESSOR" in data:
            out.DATA_PROCESSOR = self.processor(data["DATA_PROCESSOR"], template)
        out.pop("_BASE_CONFIG_", None)
        return out

    def sweep_features(self, out: EasyDict) -> None:
        """The multi-sweep point features (offset, frameid) dropped: one sweep is read."""
        enc = out.get("POINT_FEATURE_ENCODING") or {}
        for key in ("used_feature_list", "src_feature_list"):
            names = list(enc.get(key) or [])
            dropped = [n for n in names if n in _SWEEP_FEATURES]
            if dropped:
                enc[key] = [n for n in names if n not in _SWEEP_FEATURES]
                self.substitute(
                    f"DATA_CONFIG.POINT_FEATURE_ENCODING.{key}",
                    f"{', '.join(dropped)} dropped (the multi-sweep loader's; one sweep is read)",
                )

    def augmentor(self, official: Mapping) -> EasyDict:
        disabled = list(official.get("DISABLE_AUG_LIST") or [])
        steps = []
        for step in official.get("AUG_CONFIG_LIST") or []:
            step = EasyDict(copy.deepcopy(dict(step)))
            name = step.get("NAME")
            where = f"DATA_CONFIG.DATA_AUGMENTOR.{name}"
            if name == "gt_sampling":
                if name in disabled:
                    self.note(where, "disabled in the config (DISABLE_AUG_LIST)")
                else:
                    self.substitute(where, "dropped: pcdet_ev has no GT database sampling")
                continue
            noise = [k for k in step if str(k).startswith("RETURN_NOISE")]
            for k in noise:
                step.pop(k)
            if noise:
                self.note(where, f"{', '.join(noise)}: the augmentor always keeps its transforms")
            steps.append(step)
        return EasyDict(
            DISABLE_AUG_LIST=[d for d in disabled if d != "gt_sampling"], AUG_CONFIG_LIST=steps
        )

    def processor(self, official: List[Mapping], template: Mapping) -> List[EasyDict]:
        ours_by_name = {s.get("NAME"): s for s in template.get("DATA_PROCESSOR") or []}
        steps = []
        for step in official:
            name = step.get("NAME")
            where = f"DATA_CONFIG.DATA_PROCESSOR.{name}"
            if name in _DROPPED_STEPS:
                self.note(where, f"not needed: {_DROPPED_STEPS[name]}")
                continue
            new = EasyDict(copy.deepcopy(dict(step)))
            if name in _RENAMED_STEPS:
                new.NAME = _RENAMED_STEPS[name]
                base = ours_by_name.get(new.NAME, {})
                for k in ("MAX_POINTS_PER_VOXEL", "MAX_NUMBER_OF_VOXELS"):
                    if k not in new and k in base:
                        new[k] = copy.deepcopy(base[k])
                self.note(where, f"-> {new.NAME} (pcdet_ev voxelises in the data pipeline)")
            steps.append(new)
        return steps

    # ------------------------------------------------------------------------------ model
    def model(self, official: Mapping, template: Mapping) -> EasyDict:
        out = EasyDict(copy.deepcopy(dict(template)))
        name = official["NAME"]
        out.NAME = self.module("MODEL", "MODEL", name)
        for key in ("SECOND_STAGE", "PRETRAIN"):
            if key in official:
                self.note(
                    f"MODEL.{key}", f"{official[key]!r}: not read (the stages are the NAME's)"
                )
        if official.get("TRAIN_EV_CLS_ONLY"):
            self.substitute(
                "MODEL.TRAIN_EV_CLS_ONLY", "True -> the whole event head trains (motion and score)"
            )
        for section in ("VFE", "BACKBONE_3D", "MAP_TO_BEV", "BACKBONE_2D", "DENSE_HEAD"):
            if section in official:
                self.lidar_module(section, official[section], out)
        if "IMAGE_BACKBONE" in official and "IMAGE_BACKBONE" in out:
            self.module("IMAGE_BACKBONE", "MODEL.IMAGE_BACKBONE", _name(official["IMAGE_BACKBONE"]))
        if "EI_FUSION" in official:
            self.module("EI_FUSION", "MODEL.EI_FUSION", _name(official["EI_FUSION"]))
        if "ROI_HEAD" in official and "ROI_HEAD" in out:
            self.roi_head(official["ROI_HEAD"], out.ROI_HEAD)
        if out.NAME == "Ev3DOD":
            self.event_modules(official, out, name)
        if "POST_PROCESSING" in official:
            self.post_processing(official["POST_PROCESSING"], out)
        return out

    def lidar_module(self, section: str, official: Mapping, out: EasyDict) -> None:
        path = f"MODEL.{section}"
        ours = self.module(section, path, _name(official))
        # BACKBONE_3D's widths are the official config's alone (none of the template's kept).
        target = out[section] = (
            EasyDict() if section == "BACKBONE_3D" else out.setdefault(section, EasyDict())
        )
        target.NAME = ours
        carried = {
            "BACKBONE_3D": ("CHANNELS",),
            "MAP_TO_BEV": ("NUM_BEV_FEATURES",),
            "BACKBONE_2D": (
                "LAYER_NUMS", "LAYER_STRIDES", "NUM_FILTERS", "UPSAMPLE_STRIDES",
                "NUM_UPSAMPLE_FILTERS",
            ),
            "DENSE_HEAD": (
                "CLASS_AGNOSTIC", "CLASS_NAMES_EACH_HEAD", "SHARED_CONV_CHANNEL",
                "USE_BIAS_BEFORE_NORM", "NUM_HM_CONV", "SEPARATE_HEAD_CFG",
                "TARGET_ASSIGNER_CONFIG", "LOSS_CONFIG", "POST_PROCESSING",
            ),
        }.get(section, ())  # fmt: skip
        for key in carried:
            if key in official:
                target[key] = copy.deepcopy(official[key])
        if section == "BACKBONE_3D":
            if "CHANNELS" not in official:
                target.CHANNELS = list(_OFFICIAL_3D_CHANNELS)  # the official modules' default
            if ours == "VoxelBackBone8x":  # the official conv_out is as wide as the last stage
                target.NUM_OUT_FEATURES = int(target.CHANNELS[-1])
        if section == "DENSE_HEAD":
            self.dense_head_outputs(target, path)
            if "IOU_WEIGHT" in official:
                self.note(f"{path}.IOU_WEIGHT", "not read (CenterHead has no IoU branch here)")

    def dense_head_outputs(self, head: EasyDict, path: str) -> None:
        """The official heads beyond CenterHead's (vel, iou) dropped, with their code weights."""
        sep = head.get("SEPARATE_HEAD_CFG") or {}
        heads = sep.get("HEAD_DICT") or {}
        extra = [k for k in heads if k not in _CENTER_HEADS]
        if not extra:
            return
        for k in extra:
            heads.pop(k)
        sep.HEAD_ORDER = [k for k in sep.get("HEAD_ORDER", []) if k in _CENTER_HEADS]
        weights = (head.get("LOSS_CONFIG") or {}).get("LOSS_WEIGHTS") or {}
        codes = weights.get("code_weights")
        if codes is not None and len(codes) > 8:
            weights.code_weights = list(codes[:8])
        self.substitute(
            f"{path}.SEPARATE_HEAD_CFG.HEAD_DICT",
            f"{', '.join(extra)} dropped (CenterHead predicts center, center_z, dim, rot); "
            f"{_WEIGHTS}",
        )

    def roi_grid_pool(self, official: Mapping, target: EasyDict, path: str) -> None:
        pool = target.setdefault("ROI_GRID_POOL", EasyDict())
        if "GRID_SIZE" in official:
            pool.GRID_SIZE = official["GRID_SIZE"]
        levels = official.get("FEATURE_LOCATIONS", official.get("FEATURES_SOURCE"))
        layers = official.get("POOL_LAYERS") or {}
        if levels:
            pool.FEATURES_SOURCE = list(levels)
            pool.POOL_LAYERS = EasyDict(
                {
                    lv: EasyDict({k: copy.deepcopy(layers[lv][k]) for k in
                                  ("MLPS", "POOL_RADIUS", "NSAMPLE") if k in layers[lv]})
                    for lv in levels
                    if lv in layers
                }
            )  # fmt: skip
        extra = sorted(
            {k for lv in layers.values() if isinstance(lv, Mapping) for k in lv}
            - {"MLPS", "POOL_RADIUS", "NSAMPLE"}
        )
        if extra:
            self.note(f"{path}.ROI_GRID_POOL.POOL_LAYERS", f"{', '.join(extra)}: not read")
        for key in ("FUSION", "EVFUSION", "ATTENTION", "DENSITYQUERY"):
            if key in official:
                what = _name(official[key]) or key
                self.substitute(
                    f"{path}.ROI_GRID_POOL.{key}",
                    f"{what} dropped (the head pools and fuses as its NAME does); {_WEIGHTS}",
                )

    def roi_head(self, official: Mapping, target: EasyDict) -> None:
        path = "MODEL.ROI_HEAD"
        target.NAME = self.module("ROI_HEAD", path, _name(official))
        for key in _ROI_HEAD_KEYS:
            if key in official:
                target[key] = copy.deepcopy(official[key])
        for key in ("TARGET_CONFIG", "LOSS_CONFIG"):
            if key in official:
                target[key] = copy.deepcopy(official[key])
        self.roi_grid_pool(official.get("ROI_GRID_POOL") or {}, target, path)
        for key in ("GOF_LSTM", "VOXEL_AGGREGATION", "DENSITY_CONFIDENCE"):
            if key in official:
                self.substitute(f"{path}.{key}", f"dropped (LoGoNet's); {_WEIGHTS}")
        if "NMS_CONFIG" in official:
            self.note(f"{path}.NMS_CONFIG", "proposals come from DENSE_HEAD.POST_PROCESSING")

    def event_modules(self, official: Mapping, out: EasyDict, detector: str) -> None:
        if "EVENT_BACKBONE" in official:
            self.module("EVENT_BACKBONE", "MODEL.EVENT_BACKBONE", _name(official["EVENT_BACKBONE"]))
        else:
            self.substitute("MODEL.EVENT_BACKBONE", "absent -> EventResNetFPN (the template's)")
        head = out.EVENT_ROI_HEAD
        if detector == "CenterPointMM_TIME":
            head.TIME_INPUT = True
        head.SCORE_FUSION = "sqrt"
        self.note("MODEL.EVENT_ROI_HEAD.SCORE_FUSION", "sqrt (the official p_t = sqrt(p0 p))")
        official_head = official.get("ROI_HEAD_EV")
        if official_head is None:
            self.substitute("MODEL.ROI_HEAD_EV", "absent -> V3DEFHead with the template's settings")
            return
        path = "MODEL.ROI_HEAD_EV"
        self.module("ROI_HEAD_EV", path, _name(official_head))
        for key in _ROI_HEAD_KEYS:
            if key in official_head and key != "CLASS_AGNOSTIC":
                head[key] = copy.deepcopy(official_head[key])
        self.roi_grid_pool(official_head.get("ROI_GRID_POOL") or {}, head, path)
        _copy_renamed(
            official_head.get("TARGET_CONFIG") or {},
            head.setdefault("TARGET_CONFIG", EasyDict()),
            _EVENT_TARGET_KEYS,
        )
        lc = (official_head.get("LOSS_CONFIG") or {}).get("LOSS_WEIGHTS") or {}
        losses = head.setdefault("LOSS_CONFIG", EasyDict())
        _copy_renamed(lc, losses, _EVENT_LOSS_KEYS)
        codes = lc.get("code_weights")
        if codes is not None and len(codes) == 7:
            losses.CODE_WEIGHTS = [codes[0], codes[1], codes[2], codes[6]]
            if any(float(c) != 0 for c in codes[3:6]):
                self.note(
                    f"{path}.LOSS_CONFIG.LOSS_WEIGHTS.code_weights",
                    "the size weights are not read (V3D-EF predicts no size change)",
                )
        for key in ("GOF_LSTM", "VOXEL_AGGREGATION"):
            if key in official_head:
                self.substitute(f"{path}.{key}", f"dropped (LoGoNet's); {_WEIGHTS}")
        if official_head.get("TRAIN_EV_CLS_ONLY"):
            self.substitute(f"{path}.TRAIN_EV_CLS_ONLY", "True -> the whole event head trains")

    def post_processing(self, official: Mapping, out: EasyDict) -> None:
        target = out.setdefault("POST_PROCESSING", EasyDict())
        for key in ("RECALL_THRESH_LIST", "SCORE_THRESH", "EVAL_METRIC", "NMS_CONFIG"):
            if key in official:
                target[key] = copy.deepcopy(official[key])
        for key in ("EV_SCORE_THRESH", "OUTPUT_RAW_SCORE"):
            if key in official:
                self.note(f"MODEL.POST_PROCESSING.{key}", f"{official[key]!r}: not read")


def _copy_renamed(src: Mapping, dst: EasyDict, pairs: Tuple[Tuple[str, str], ...]) -> None:
    """dst[ours] = src[theirs] for each (theirs, ours) pair src has."""
    for theirs, ours in pairs:
        if theirs in src:
            dst[ours] = src[theirs]


def _template(folder: str, file: str) -> EasyDict:
    # Imported here: the loader sits beside this module and resolves the template's bases.
    from .loader import ROOT_DIR, cfg_from_yaml_file

    path = Path(ROOT_DIR) / folder / file
    if not path.is_file():
        raise ConfigError(
            f"{path}: the pcdet_ev config the official configs are translated onto is missing "
            "(run from a pcdet_ev checkout)"
        )
    return cfg_from_yaml_file(path)


def translate_official_config(
    config: Mapping, source: str = "config", strict: bool = False
) -> OfficialTranslation:
    """The pcdet_ev config of an official Ev-3DOD one (a model config, or a dataset config
    with DATASET at its top level), with its substitutions and notes. strict: ConfigError
    listing every substitution if there is any. Errors name `source` (the file)."""
    tr = _Translator(config, source)
    model = config.get("MODEL")
    is_model = isinstance(model, Mapping)
    data = config.get("DATA_CONFIG") if is_model else config
    if not isinstance(data, Mapping) or data.get("DATASET") not in OFFICIAL_DATASETS:
        got = data.get("DATASET") if isinstance(data, Mapping) else None
        raise ConfigError(
            f"{source}: DATA_CONFIG.DATASET: expected an official dataset "
            f"({', '.join(OFFICIAL_DATASETS)}), got {got!r}"
        )
    _, folder = OFFICIAL_DATASETS[data["DATASET"]]
    if is_model:
        detector = _name(model)
        if detector not in OFFICIAL_DETECTORS:
            raise ConfigError(
                f"{source}: MODEL.NAME: expected an official detector "
                f"({', '.join(OFFICIAL_DETECTORS)}) with an official DATASET, got {detector!r}"
            )
        file = OFFICIAL_DETECTORS[detector][1]
        if detector == "CenterPointPC":
            folder = "cfgs/ev_waymo_models"  # the LiDAR-only detector exists for Ev-Waymo only
        template = _template(folder, file)
        out = EasyDict(copy.deepcopy(dict(template)))
        if "CLASS_NAMES" in config:
            out.CLASS_NAMES = list(config["CLASS_NAMES"])
        out.DATA_CONFIG = tr.data_config(data, template.DATA_CONFIG)
        out.MODEL = tr.model(model, template.MODEL)
        if "OPTIMIZATION" in config:
            out.OPTIMIZATION = EasyDict(copy.deepcopy(dict(config["OPTIMIZATION"])))
    else:
        template = _template(folder, "ev3dod.yaml").DATA_CONFIG
        out = tr.data_config(data, template)
    if strict and tr.substitutions:
        raise ConfigError(
            f"{source}: --strict_official: {len(tr.substitutions)} substitution(s): "
            + "; ".join(tr.substitutions)
        )
    return OfficialTranslation(out, tr.substitutions, tr.notes)
