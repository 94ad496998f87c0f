"""Official Ev-3DOD Stage-2 configs as the official repository lays them out
(`tools/cfgs/det_dataset_cfgs/*.yaml`, `tools/cfgs/det_model_cfgs/{waymo,dsec}/*.yaml`, the
model config naming its dataset config in DATA_CONFIG._BASE_CONFIG_ relative to tools/), written
from the official configs' module names, keys and values (mickeykang16/Ev3DOD @1cb3d06), and the
official roots the official loaders read, for tests/test_official_configs.py."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Dict

import numpy as np
import yaml
from helpers import (
    DSEC_SEQS,
    EV_WAYMO_PERIOD,
    EV_WAYMO_SEQ,
    ev_waymo_fixture_cfg,
    write_dsec_fixture,
    write_ev_waymo_fixture,
)

_AUGMENTOR = {
    "DISABLE_AUG_LIST": ["placeholder", "gt_sampling"],
    "AUG_CONFIG_LIST": [
        {"NAME": "gt_sampling", "USE_ROAD_PLANE": False, "DB_INFO_PATH": ["dbinfos.pkl"],
         "PREPARE": {"filter_by_min_points": ["Vehicle:5"], "filter_by_difficulty": [-1]},
         "NUM_POINT_FEATURES": 6, "SAMPLE_GROUPS": ["Vehicle:15"],
         "REMOVE_EXTRA_WIDTH": [0.0, 0.0, 0.0], "LIMIT_WHOLE_SCENE": True},
        {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"], "RETURN_NOISE_FLIP": True},
        {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-0.78539816, 0.78539816],
         "RETURN_NOISE_ROTATE": True},
        {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.95, 1.05],
         "RETURN_NOISE_SCALE": True},
        {"NAME": "random_world_translation", "STD": 0.5, "RETURN_NOISE_TRANSLATION": True},
    ],
}  # fmt: skip


def _processor(pad_shape) -> list:
    voxels = {"VOXEL_SIZE": [0.1, 0.1, 0.15], "MAX_POINTS_PER_VOXEL": 5,
              "MAX_NUMBER_OF_VOXELS": {"train": 150000, "test": 200000}}  # fmt: skip
    coarse = dict(voxels, VOXEL_SIZE=[0.8, 0.8, 1.2])
    return [
        {"NAME": "mask_points_and_boxes_outside_range", "REMOVE_OUTSIDE_BOXES": True},
        {"NAME": "shuffle_points", "SHUFFLE_ENABLED": {"train": True, "test": False}},
        {"NAME": "transform_points_to_voxels", **voxels},
        {"NAME": "generate_voxel_coords", **coarse},
        {"NAME": "pad_image", "TARGET_SHAPE": pad_shape},
    ]


def waymo_dataset_cfg() -> dict:
    """det_dataset_cfgs/waymo_one_sweep_mm.yaml."""
    return {
        "DATASET": "WaymoTrainingDataset",
        "DATA_PATH": "./data/waymo",
        "PROCESSED_DATA_TAG": "waymo_processed_data_v4",
        "POINT_CLOUD_RANGE": [0, -75.2, -2, 75.2, 75.2, 4],
        "DATA_SPLIT": {"train": "train", "test": "val"},
        "SAMPLED_INTERVAL": {"train": 1, "test": 1},
        "SWEEP_COUNT": [0, 0],
        "TTA": False,
        "USE_IMAGE": True,
        "IMAGE_SCALE": 0.5,
        "DATA_AUGMENTOR": copy.deepcopy(_AUGMENTOR),
        "POINT_FEATURE_ENCODING": {
            "encoding_type": "absolute_coordinates_encoding",
            "used_feature_list": ["x", "y", "z"],
            "src_feature_list": ["x", "y", "z"],
        },
        "DATA_PROCESSOR": _processor([960, 640]),
    }


def dsec_dataset_cfg() -> dict:
    """det_dataset_cfgs/dsec_one_sweep_mm_image0.5_event0.5.yaml."""
    cfg = waymo_dataset_cfg()
    cfg.update(
        DATASET="DSECTrainingDataset",
        DATA_PATH="./data",
        PROCESSED_DATA_TAG="dsec_detection",
        POINT_CLOUD_RANGE=[0, -52.8, -2, 52.8, 52.8, 4],
        GT_POINT_NUM=2,
        EVENT_SCALE=0.5,
        DATA_PROCESSOR=_processor([640, 480]),
    )
    cfg["POINT_FEATURE_ENCODING"]["used_feature_list"] = ["x", "y", "z", "intensity"]
    cfg["POINT_FEATURE_ENCODING"]["src_feature_list"] = ["x", "y", "z", "intensity"]
    return cfg


def _swin_fpn(name: str) -> dict:
    return {
        "NAME": name,
        "FREEZE_IMGBACKBONE": False,
        "IFN": {"ARGS": {"feat_extract_layer": ["layer1"]},
                "CHANNEL_REDUCE": {"in_channels": [128], "out_channels": [32],
                                   "kernel_size": [1], "stride": [1], "bias": [False]}},
        "IMGCONFIG": {"type": "SwinTransformer", "embed_dim": 32, "depths": [2, 2, 4, 2],
                      "num_heads": [2, 4, 8, 16], "window_size": 7, "qk_scale": "None"},
        "FPNCONFIG": {"type": "FPN", "in_channels": [32, 64, 128, 256], "out_channels": 128,
                      "num_outs": 5},
    }  # fmt: skip


def _logo_head(name: str, fusion_key: str, fusion_name: str, cls_weight: float) -> dict:
    pool = {"MLPS": [[16, 16], [16, 16]], "POOL_RADIUS": [0.8, 1.2], "NSAMPLE": [8, 8],
            "POOL_METHOD": "max_pool", "USE_DENSITY": True}  # fmt: skip
    return {
        "NAME": name,
        "CLASS_AGNOSTIC": True,
        "SHARED_FC": [128, 128],
        "CLS_FC": [128, 128],
        "REG_FC": [128, 128],
        "DP_RATIO": 0.3,
        "NMS_CONFIG": {"TRAIN": {"NMS_TYPE": "nms_gpu", "NMS_THRESH": 0.8},
                       "TEST": {"NMS_TYPE": "nms_gpu", "NMS_THRESH": 0.7}},
        "GOF_LSTM": {"NAME": "GOF_LSTM", "EMBED_DIM": 32},
        "VOXEL_AGGREGATION": {"NUM_FEATURES": [32, 64],
                              "FEATURE_LOCATIONS": ["x_conv3", "x_conv4"]},
        "ROI_GRID_POOL": {
            "FEATURE_LOCATIONS": ["x_conv3", "x_conv4"],
            "GRID_SIZE": 6,
            "POOL_LAYERS": {
                "x_conv3": pool,
                "x_conv4": dict(pool, MLPS=[[32, 32], [32, 32]], POOL_RADIUS=[1.2, 2.4]),
            },
            fusion_key: {"NAME": fusion_name, "FUSE_MODE": "crossattention_deform",
                         "IMAGE_SCALE": 0.5, "MID_CHANNELS": 32},
            "ATTENTION": {"ENABLED": True, "NUM_FEATURES": 96},
        },
        "TARGET_CONFIG": {"BOX_CODER": "ResidualCoder", "ROI_PER_IMAGE": 128, "FG_RATIO": 0.5,
                          "SAMPLE_ROI_BY_EACH_CLASS": True, "CLS_SCORE_TYPE": "roi_iou",
                          "CLS_FG_THRESH": 0.75, "CLS_BG_THRESH": 0.25, "CLS_BG_THRESH_LO": 0.1,
                          "HARD_BG_RATIO": 0.8, "REG_FG_THRESH": 0.55},
        "LOSS_CONFIG": {"CLS_LOSS": "BinaryCrossEntropy", "REG_LOSS": "smooth-l1",
                        "CORNER_LOSS_REGULARIZATION": True,
                        "LOSS_WEIGHTS": {"rcnn_cls_weight": cls_weight, "rcnn_reg_weight": 1.0,
                                         "rcnn_corner_weight": 1.0,
                                         "code_weights": [1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0]}},
    }  # fmt: skip


def model_cfg(classes, dataset_base: str, name: str = "CenterPointMM") -> dict:
    """det_model_cfgs/waymo/LoGoNet-1f-small-only-position.yaml's structure."""
    head_dict = {k: {"out_channels": c, "num_conv": 2}
                 for k, c in (("center", 2), ("center_z", 1), ("dim", 3), ("rot", 2))}  # fmt: skip
    return {
        "CLASS_NAMES": list(classes),
        "DATA_CONFIG": {"_BASE_CONFIG_": dataset_base},
        "MODEL": {
            "NAME": name,
            "SECOND_STAGE": True,
            "PRETRAIN": False,
            "VFE": {"NAME": "DynamicMeanVFE"},
            "IMAGE_BACKBONE": _swin_fpn("MMDETFPN"),
            "EVENT_BACKBONE": _swin_fpn("MMDETFPNEV"),
            "EI_FUSION": {"NAME": "EIFUSION", "EMBED_DIM": 32},
            "BACKBONE_3D": {"NAME": "Backbone3D_align", "CHANNELS": [8, 16, 32, 64]},
            "MAP_TO_BEV": {"NAME": "HeightCompression", "NUM_BEV_FEATURES": 128},
            "BACKBONE_2D": {"NAME": "Backbone2D", "LAYER_NUMS": [5, 5], "LAYER_STRIDES": [1, 2],
                            "NUM_FILTERS": [64, 128], "UPSAMPLE_STRIDES": [1, 2],
                            "NUM_UPSAMPLE_FILTERS": [128, 128]},
            "DENSE_HEAD": {
                "NAME": "CenterHead",
                "CLASS_AGNOSTIC": False,
                "CLASS_NAMES_EACH_HEAD": [list(classes)],
                "SHARED_CONV_CHANNEL": 64,
                "USE_BIAS_BEFORE_NORM": True,
                "NUM_HM_CONV": 2,
                "IOU_WEIGHT": 1,
                "SEPARATE_HEAD_CFG": {"HEAD_ORDER": ["center", "center_z", "dim", "rot"],
                                      "HEAD_DICT": head_dict},
                "TARGET_ASSIGNER_CONFIG": {"FEATURE_MAP_STRIDE": 8, "NUM_MAX_OBJS": 500,
                                           "GAUSSIAN_OVERLAP": 0.1, "MIN_RADIUS": 2},
                "LOSS_CONFIG": {"LOSS_WEIGHTS": {"cls_weight": 1.0, "loc_weight": 2.0,
                                                 "code_weights": [1.0] * 8}},
                "POST_PROCESSING": {"SCORE_THRESH": 0.1,
                                    "POST_CENTER_LIMIT_RANGE": [-80, -80, -10.0, 80, 80, 10.0],
                                    "MAX_OBJ_PER_SAMPLE": 500,
                                    "NMS_CONFIG": {"NMS_TYPE": "nms_gpu", "NMS_THRESH": 0.7,
                                                   "NMS_PRE_MAXSIZE": 4096,
                                                   "NMS_POST_MAXSIZE": 500}},
            },
            "ROI_HEAD_EV": _logo_head("LoGoHeadEv", "EVFUSION", "EVVoxelWithPointProjectionV2",
                                      0.1),
            "ROI_HEAD": _logo_head("LoGoHead", "FUSION", "VoxelWithPointProjectionV2", 1.0),
            "POST_PROCESSING": {"RECALL_THRESH_LIST": [0.3, 0.5, 0.7], "SCORE_THRESH": 0.1,
                                "EV_SCORE_THRESH": 0.1, "OUTPUT_RAW_SCORE": False,
                                "EVAL_METRIC": "waymo",
                                "NMS_CONFIG": {"MULTI_CLASSES_NMS": False, "NMS_TYPE": "nms_gpu",
                                               "NMS_THRESH": 0.7, "NMS_PRE_MAXSIZE": 4096,
                                               "NMS_POST_MAXSIZE": 500}},
        },
        "OPTIMIZATION": {"BATCH_SIZE_PER_GPU": 2, "NUM_EPOCHS": 15, "OPTIMIZER": "adam_onecycle",
                         "LR": 0.001, "WEIGHT_DECAY": 0.01, "MOMENTUM": 0.9,
                         "MOMS": [0.95, 0.85], "PCT_START": 0.4, "DIV_FACTOR": 10,
                         "DECAY_STEP_LIST": [35, 45], "LR_DECAY": 0.1, "LR_CLIP": 1e-07,
                         "LR_WARMUP": False, "WARMUP_EPOCH": 1, "GRAD_NORM_CLIP": 10},
    }  # fmt: skip


WAYMO_CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]
DSEC_CLASSES = ["Vehicle", "Pedestrian"]


def official_model_variants() -> Dict[str, dict]:
    """One config per kind the official folders hold: the V3D-EF configs (CenterPointMM with
    ROI_HEAD_EV; _TIME; the MMDETFPNEVDOWN encoder), a LoGoNet-only one (no event modules), a
    multi-sweep one (CenterHeadIOU with an iou head, placeholder voxels, SWEEP_COUNT), the
    LiDAR-only one-stage CenterPointPC, and a DSEC one."""
    waymo_base = "cfgs/det_dataset_cfgs/waymo_one_sweep_mm.yaml"
    out = {"waymo/only-position.yaml": model_cfg(WAYMO_CLASSES, waymo_base)}
    out["waymo/only-position-time.yaml"] = model_cfg(
        WAYMO_CLASSES, waymo_base, "CenterPointMM_TIME"
    )
    down = model_cfg(WAYMO_CLASSES, waymo_base)
    down["MODEL"]["EVENT_BACKBONE"]["NAME"] = "MMDETFPNEVDOWN"
    down["MODEL"]["ROI_HEAD_EV"]["TARGET_CONFIG"]["CLS_FG_THRESH"] = 0.5
    down["MODEL"]["ROI_HEAD_EV"]["TRAIN_EV_CLS_ONLY"] = True
    out["waymo/backbone-grid-roi-param-cls.yaml"] = down
    logo = model_cfg(WAYMO_CLASSES, waymo_base)
    for key in ("EVENT_BACKBONE", "EI_FUSION", "ROI_HEAD_EV"):
        logo["MODEL"].pop(key)
    out["waymo/1f.yaml"] = logo
    multi = model_cfg(WAYMO_CLASSES, "cfgs/det_dataset_cfgs/waymo_three_sweeps_mm.yaml")
    multi["MODEL"]["DENSE_HEAD"]["NAME"] = "CenterHeadIOU"
    sep = multi["MODEL"]["DENSE_HEAD"]["SEPARATE_HEAD_CFG"]
    sep["HEAD_ORDER"].append("iou")
    sep["HEAD_DICT"]["iou"] = {"out_channels": 1, "num_conv": 2}
    multi["MODEL"]["ROI_HEAD"]["DENSITY_CONFIDENCE"] = {"ENABLED": False, "GRID_SIZE": 1}
    for key in ("EVENT_BACKBONE", "EI_FUSION", "ROI_HEAD_EV"):
        multi["MODEL"].pop(key)
    multi["DATA_CONFIG"]["DATA_PROCESSOR"] = _processor([960, 640])[:2] + [
        {"NAME": "transform_points_to_voxels_placeholder", "VOXEL_SIZE": [0.1, 0.1, 0.15]}
    ]
    out["waymo/3f.yaml"] = multi
    pc = model_cfg(WAYMO_CLASSES, "cfgs/det_dataset_cfgs/waymo_three_sweeps_mm.yaml",
                   "CenterPointPC")  # fmt: skip
    for key in ("IMAGE_BACKBONE", "EVENT_BACKBONE", "EI_FUSION", "ROI_HEAD_EV", "ROI_HEAD"):
        pc["MODEL"].pop(key)
    pc["MODEL"]["BACKBONE_3D"] = {"NAME": "Backbone3D"}  # default widths: 128 x depth 2
    pc["MODEL"]["MAP_TO_BEV"]["NUM_BEV_FEATURES"] = 256
    pc["MODEL"]["DENSE_HEAD"]["SEPARATE_HEAD_CFG"]["HEAD_ORDER"].append("vel")
    pc["MODEL"]["DENSE_HEAD"]["SEPARATE_HEAD_CFG"]["HEAD_DICT"]["vel"] = {
        "out_channels": 2, "num_conv": 2
    }  # fmt: skip
    pc["MODEL"]["DENSE_HEAD"]["LOSS_CONFIG"]["LOSS_WEIGHTS"]["code_weights"] = [1.0] * 10
    out["waymo/1stage-nomm.yaml"] = pc
    dsec_base = "cfgs/det_dataset_cfgs/dsec_one_sweep_mm_image0.5_event0.5.yaml"
    dsec = model_cfg(DSEC_CLASSES, dsec_base)
    out["dsec/only-position-image0.5-event0.5.yaml"] = dsec
    return out


def write_official_configs(tools: Path) -> Dict[str, Path]:
    """The dataset configs and official_model_variants() under tools/cfgs/ -> {name: path}."""
    data_dir = tools / "cfgs" / "det_dataset_cfgs"
    data_dir.mkdir(parents=True, exist_ok=True)
    three = waymo_dataset_cfg()
    three.update(SWEEP_COUNT=[-2, 0], POINT_CLOUD_RANGE=[-75.2, -75.2, -2, 75.2, 75.2, 4])
    for name, cfg in (
        ("waymo_one_sweep_mm.yaml", waymo_dataset_cfg()),
        ("waymo_three_sweeps_mm.yaml", three),
        ("dsec_one_sweep_mm_image0.5_event0.5.yaml", dsec_dataset_cfg()),
    ):
        (data_dir / name).write_text(yaml.safe_dump(cfg, sort_keys=False))
    paths = {}
    for name, cfg in official_model_variants().items():
        path = tools / "cfgs" / "det_model_cfgs" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(cfg, sort_keys=False))
        paths[name] = path
    return paths


def write_official_ev_waymo_root(root: Path) -> Path:
    """The official Ev-Waymo root: ImageSets/ beside waymo_processed_data_v4/<seq>/ with
    lidar_fov/, image_0/, voxel/{N+1:04d}_{j}.npz (the loader's files) and the 100 FPS pkl."""
    flat = root.parent / (root.name + "_flat")
    write_ev_waymo_fixture(flat, frames=3)
    from pcdet_ev.datasets import EvWaymoDataset

    cfg = ev_waymo_fixture_cfg(flat)
    ds = EvWaymoDataset(dataset_cfg=cfg, class_names=WAYMO_CLASSES, training=False)
    voxel = flat / EV_WAYMO_SEQ / "voxel"
    voxel.mkdir()
    ds.drop_last_frame = False
    for k in range(len(ds)):
        n = int(ds.infos[k]["sample_idx"])
        grids = ds.get_raw_sample(k, ds.sample_rng(k))["event_voxels"]
        for j in range(1, 10):
            np.savez(voxel / f"{n + 1:04d}_{j}.npz", voxel=grids[j])
    tag = root / "waymo_processed_data_v4"
    tag.mkdir(parents=True)
    (flat / "ImageSets").rename(root / "ImageSets")
    (flat / EV_WAYMO_SEQ).rename(tag / EV_WAYMO_SEQ)
    return root


def write_official_dsec_root(root: Path) -> Path:
    """The official DSEC-3DOD root: detection_{split}_sample_new.txt beside dsec_detection/<seq>/
    (voxel/ files included); `detection` (the other official tag) links to the same folder."""
    write_dsec_fixture(root)
    tag = root / "dsec_detection"
    tag.mkdir()
    for seq in DSEC_SEQS:
        (root / seq).rename(tag / seq)
    (root / "detection").symlink_to(tag, target_is_directory=True)
    return root


def fixture_set_cfgs(dataset: str, root: Path) -> list:
    """The --set pairs a run on the tiny fixture needs (the configs stay unmodified): DATA_PATH,
    scale 1 (the fixture's 48 x 64 images at 0.5 leave 1 x 1 cells at stride 32), the fixture's
    DSEC sensor size and fewer voxels."""
    pairs = ["DATA_CONFIG.DATA_PATH", str(root), "DATA_CONFIG.IMAGE_SCALE", "1.0"]
    if dataset == "dsec":
        from helpers import DSEC_SH, DSEC_SW

        pairs += ["DATA_CONFIG.EVENT_SCALE", "1.0",
                  "DATA_CONFIG.EVENTS.SENSOR_SIZE", f"[{DSEC_SH}, {DSEC_SW}]"]  # fmt: skip
    return pairs


def write_blind_time_event_files(root: Path, written: dict) -> None:
    """The official event naming: raw_events/{N+1:04d}_{j}.npz, j = 1..9, the events of
    [t_N, t_N + j / 10 P) each; the per-frame files removed. One polarity per pixel: opposite
    events cancelling in a cell leave a rounding residue that counts as non-zero or not
    depending on the float type and summation order (float32 in the official script), which
    no two implementations share."""
    raw = root / EV_WAYMO_SEQ / "raw_events"
    for n, (info, ev) in enumerate(zip(written["infos"], written["events"])):
        ts = int(info["time_stamp"])
        ev = ev.copy()
        ev[:, 2] = (ev[:, 0] + ev[:, 1]) % 2
        for j in range(1, 10):
            keep = ev[:, 3] < ts + j * EV_WAYMO_PERIOD // 10
            np.savez(raw / f"{n + 1:04d}_{j}.npz", data=ev[keep])
        (raw / f"{n:04d}.npz").unlink()
