"""Drop-in: the MODEL sections of OpenPCDet's Waymo CenterPoint configs build with build_network
on an Ev-Waymo-layout dataset and train (one iteration here), every key accepted and honoured.

The sections below are those of OpenPCDet's tools/cfgs/waymo_models/centerpoint.yaml (MeanVFE +
VoxelResBackBone8x), centerpoint_without_resnet.yaml (VoxelBackBone8x) and
centerpoint_pillar_1x.yaml (PillarVFE + PointPillarScatter) at open-mmlab/OpenPCDet 8cacccec,
key for key; only the YAML layout is ours (and the pillar case's point cloud range, below).
"""

from __future__ import annotations

import pytest
import torch
import yaml
from easydict import EasyDict
from helpers import small_training_step, train_step_and_predict

from pcdet_ev.config import ROOT_DIR, ConfigError, cfg_from_list, cfg_from_yaml_file
from pcdet_ev.datasets import DatasetTemplate, EvWaymoDataset
from pcdet_ev.models import build_network, load_data_to_gpu

CENTER_HEAD = """
  NAME: CenterHead
  CLASS_AGNOSTIC: False
  CLASS_NAMES_EACH_HEAD: [['Vehicle', 'Pedestrian', 'Cyclist']]
  SHARED_CONV_CHANNEL: 64
  USE_BIAS_BEFORE_NORM: True
  NUM_HM_CONV: 2
  SEPARATE_HEAD_CFG:
    HEAD_ORDER: ['center', 'center_z', 'dim', 'rot']
    HEAD_DICT: {'center': {'out_channels': 2, 'num_conv': 2},
                'center_z': {'out_channels': 1, 'num_conv': 2},
                'dim': {'out_channels': 3, 'num_conv': 2},
                'rot': {'out_channels': 2, 'num_conv': 2}}
  TARGET_ASSIGNER_CONFIG:
    FEATURE_MAP_STRIDE: @STRIDE@
    NUM_MAX_OBJS: 500
    GAUSSIAN_OVERLAP: 0.1
    MIN_RADIUS: 2
  LOSS_CONFIG:
    LOSS_WEIGHTS: {'cls_weight': 1.0, 'loc_weight': 2.0,
                   'code_weights': [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]}
  POST_PROCESSING:
    SCORE_THRESH: 0.1
    POST_CENTER_LIMIT_RANGE: @LIMIT@
    MAX_OBJ_PER_SAMPLE: 500
    NMS_CONFIG: {NMS_TYPE: nms_gpu, NMS_THRESH: 0.7, NMS_PRE_MAXSIZE: 4096,
                 NMS_POST_MAXSIZE: 500}
"""
POST = "POST_PROCESSING: {RECALL_THRESH_LIST: [0.3, 0.5, 0.7], EVAL_METRIC: waymo}"


def center_head(stride: int, limit: str) -> str:
    return CENTER_HEAD.replace("@STRIDE@", str(stride)).replace("@LIMIT@", limit)


def _indent(text: str) -> str:
    return "\n".join("  " + line if line.strip() else line for line in text.splitlines())


def voxel_model(backbone: str, name: str = "CenterPoint", head: str = "", post: str = "") -> str:
    head = head or center_head(8, "[-75.2, -75.2, -2, 75.2, 75.2, 4]")
    return f"""
NAME: {name}
VFE: {{NAME: MeanVFE}}
BACKBONE_3D: {{NAME: {backbone}}}
MAP_TO_BEV: {{NAME: HeightCompression, NUM_BEV_FEATURES: 256}}
BACKBONE_2D:
  NAME: BaseBEVBackbone
  LAYER_NUMS: [5, 5]
  LAYER_STRIDES: [1, 2]
  NUM_FILTERS: [128, 256]
  UPSAMPLE_STRIDES: [1, 2]
  NUM_UPSAMPLE_FILTERS: [256, 256]
DENSE_HEAD:{_indent(head)}
{post or POST}
"""


def pillar_model(name: str, vfe_filters: str, head: str, post: str) -> str:
    return f"""
NAME: {name}
VFE: {{NAME: PillarVFE, WITH_DISTANCE: False, USE_ABSLOTE_XYZ: True, USE_NORM: True,
      NUM_FILTERS: {vfe_filters}}}
MAP_TO_BEV: {{NAME: PointPillarScatter, NUM_BEV_FEATURES: 64}}
BACKBONE_2D:
  NAME: BaseBEVBackbone
  LAYER_NUMS: [3, 5, 5]
  LAYER_STRIDES: [1, 2, 2]
  NUM_FILTERS: [64, 128, 256]
  UPSAMPLE_STRIDES: [1, 2, 4]
  NUM_UPSAMPLE_FILTERS: [128, 128, 128]
DENSE_HEAD:{_indent(head)}
{post}
"""


PILLAR_MODEL = pillar_model(
    "CenterPoint", "[64, 64]", center_head(1, "[-80, -80, -10.0, 80, 80, 10.0]"), POST
)
# The official DATA_CONFIG keys of centerpoint_pillar_1x; only its POINT_CLOUD_RANGE,
# [-74.88, -74.88, -2, 74.88, 74.88, 4.0], is cut to the synthetic data's (stage1_dataset.yaml:
# every point lies in x 3..75 m, |y| < 19.2 m): the same 0.32 m pillars, 240 x 120 of them
# instead of 468 x 468 (the stride-1 head convolves the whole grid: 70 s -> 10 s).
PILLAR_DATA = """
POINT_CLOUD_RANGE: [0, -19.2, -2, 76.8, 19.2, 4.0]
DATA_PROCESSOR:
  - {NAME: mask_points_and_boxes_outside_range, REMOVE_OUTSIDE_BOXES: True}
  - {NAME: shuffle_points, SHUFFLE_ENABLED: {'train': True, 'test': True}}
  - NAME: transform_points_to_voxels
    VOXEL_SIZE: [0.32, 0.32, 6.0]
    MAX_POINTS_PER_VOXEL: 20
    MAX_NUMBER_OF_VOXELS: {'train': 150000, 'test': 150000}
"""

ANCHOR_HEAD = """
  NAME: AnchorHeadSingle
  CLASS_AGNOSTIC: False
  USE_DIRECTION_CLASSIFIER: True
  DIR_OFFSET: 0.78539
  DIR_LIMIT_OFFSET: 0.0
  NUM_DIR_BINS: 2
  ANCHOR_GENERATOR_CONFIG: [
    {'class_name': 'Vehicle', 'anchor_sizes': [[4.7, 2.1, 1.7]], 'anchor_rotations': [0, 1.57],
     'anchor_bottom_heights': [0], 'align_center': False, 'feature_map_stride': @STRIDE@,
     'matched_threshold': 0.55, 'unmatched_threshold': 0.4},
    {'class_name': 'Pedestrian', 'anchor_sizes': [[0.91, 0.86, 1.73]],
     'anchor_rotations': [0, 1.57], 'anchor_bottom_heights': [0], 'align_center': False,
     'feature_map_stride': @STRIDE@, 'matched_threshold': 0.5, 'unmatched_threshold': 0.35},
    {'class_name': 'Cyclist', 'anchor_sizes': [[1.78, 0.84, 1.78]],
     'anchor_rotations': [0, 1.57], 'anchor_bottom_heights': [0], 'align_center': False,
     'feature_map_stride': @STRIDE@, 'matched_threshold': 0.5, 'unmatched_threshold': 0.35}
  ]
  TARGET_ASSIGNER_CONFIG:
    NAME: AxisAlignedTargetAssigner
    POS_FRACTION: -1.0
    SAMPLE_SIZE: 512
    NORM_BY_NUM_EXAMPLES: False
    MATCH_HEIGHT: False
    BOX_CODER: ResidualCoder
  LOSS_CONFIG:
    LOSS_WEIGHTS: {'cls_weight': 1.0, 'loc_weight': 2.0, 'dir_weight': 0.2,
                   'code_weights': [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]}
"""
ANCHOR_POST = """POST_PROCESSING:
  RECALL_THRESH_LIST: [0.3, 0.5, 0.7]
  SCORE_THRESH: 0.1
  OUTPUT_RAW_SCORE: False
  EVAL_METRIC: waymo
  NMS_CONFIG: {MULTI_CLASSES_NMS: False, NMS_TYPE: nms_gpu, NMS_THRESH: 0.7,
               NMS_PRE_MAXSIZE: 4096, NMS_POST_MAXSIZE: 500}
"""
# OpenPCDet's second.yaml and pointpillar_1x.yaml MODEL sections
SECOND_MODEL = voxel_model(
    "VoxelBackBone8x", "SECONDNet", ANCHOR_HEAD.replace("@STRIDE@", "8"), ANCHOR_POST
)
POINTPILLAR_MODEL = pillar_model(
    "PointPillar", "[64]", ANCHOR_HEAD.replace("@STRIDE@", "1"), ANCHOR_POST
)

# centerpoint_dyn_pillar_1x: the pillar model with DynPillarVFE, the grid from the placeholder
DYN_PILLAR_MODEL = PILLAR_MODEL.replace("NAME: PillarVFE", "NAME: DynPillarVFE")
DYN_PILLAR_DATA = PILLAR_DATA.split("  - NAME: transform_points_to_voxels")[0] + (
    "  - NAME: transform_points_to_voxels_placeholder\n    VOXEL_SIZE: [0.32, 0.32, 6.0]\n"
)

CASES = {
    "centerpoint_dyn_pillar_1x": (DYN_PILLAR_MODEL, DYN_PILLAR_DATA),
    "second": (SECOND_MODEL, ""),
    "pointpillar_1x": (POINTPILLAR_MODEL, PILLAR_DATA),
    "centerpoint": (voxel_model("VoxelResBackBone8x"), ""),
    "centerpoint_without_resnet": (voxel_model("VoxelBackBone8x"), ""),
    "centerpoint_pillar_1x": (PILLAR_MODEL, PILLAR_DATA),
}


def _dataset(root, data_overrides: str, training: bool) -> EvWaymoDataset:
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / "ev_waymo_dataset.yaml")
    cfg_from_list(["DATA_PATH", str(root)], cfg)
    cfg.EVENTS.OUTPUT = []
    cfg.BLIND_TIMES = {"train": [0.0], "test": [0.0]}
    cfg.update(yaml.safe_load(data_overrides) or {})
    return EvWaymoDataset(
        dataset_cfg=cfg, class_names=["Vehicle", "Pedestrian", "Cyclist"], training=training
    )


@pytest.mark.parametrize("name", list(CASES))
def test_openpcdet_model_section_builds_and_trains(name, tiny_synth_root):
    torch.set_num_threads(1)
    model_yaml, data_yaml = CASES[name]
    model_cfg = EasyDict(yaml.safe_load(model_yaml))
    train_set = _dataset(tiny_synth_root, data_yaml, True)
    torch.manual_seed(0)
    model = build_network(model_cfg, 3, train_set)
    model.train()
    batch = load_data_to_gpu(DatasetTemplate.collate_batch([train_set[0]]), "cpu")
    ret, tb, _ = model(batch)
    ret["loss"].backward()
    assert torch.isfinite(ret["loss"]) and tb["rpn_loss"] > 0
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert len(grads) == sum(1 for p in model.parameters() if p.requires_grad)
    model.eval()
    test_set = _dataset(tiny_synth_root, data_yaml, False)
    batch = load_data_to_gpu(DatasetTemplate.collate_batch([test_set[0]]), "cpu")
    with torch.no_grad():
        preds, recall = model(batch)
    assert preds[0]["pred_boxes"].shape[1] == 7 and recall["gt"] > 0


def test_unsupported_and_misspelled_keys_fail_at_build(tiny_synth_root):
    train_set = _dataset(tiny_synth_root, "", True)
    cfg = EasyDict(yaml.safe_load(voxel_model("VoxelBackBone8x")))
    cfg.BACKBONE_2D.LAYER_NUM = [5, 5]
    with pytest.raises(ConfigError, match=r"MODEL.BACKBONE_2D: unknown key 'LAYER_NUM'"):
        build_network(cfg, 3, train_set)
    cfg = EasyDict(yaml.safe_load(voxel_model("VoxelBackBone8x")))
    cfg.DENSE_HEAD.SEPARATE_HEAD_CFG.HEAD_DICT["iou"] = {"out_channels": 1, "num_conv": 2}
    with pytest.raises(ConfigError, match="not supported"):
        build_network(cfg, 3, train_set)
    cfg = EasyDict(yaml.safe_load(voxel_model("VoxelBackBone8x")))
    cfg.PFE = {"NAME": "VoxelSetAbstraction"}
    with pytest.raises(ConfigError, match=r"MODEL.PFE: not supported"):
        build_network(cfg, 3, train_set)
    cfg = EasyDict(yaml.safe_load(voxel_model("VoxelBackBone8x")))
    cfg.POST_PROCESSING.RECALL_THRESH = [0.5]
    with pytest.raises(ConfigError, match=r"MODEL.POST_PROCESSING: unknown key"):
        build_network(cfg, 3, train_set)


EV_WAYMO_CONFIGS = sorted((ROOT_DIR / "cfgs" / "ev_waymo_models").glob("*.yaml"))


@pytest.mark.parametrize(
    "path", [p for p in EV_WAYMO_CONFIGS if p.stem != "stage1_dataset"], ids=lambda p: p.stem
)
def test_ev_waymo_model_configs_build_train_and_predict(path, tiny_synth_root):
    """The Ev-Waymo configs (the official range) on data in the Ev-Waymo layout: build, one
    training iteration, one eval forward. train.py / test.py themselves are run end to end on
    the synthetic configs (test_train_test_tools.py), which share every module and key."""
    torch.set_num_threads(1)
    cfg = cfg_from_yaml_file(path)
    cfg_from_list(["DATA_CONFIG.DATA_PATH", str(tiny_synth_root)], cfg)
    small_training_step(cfg)
    first, _, _ = train_step_and_predict(cfg, EvWaymoDataset)
    assert first["pred_boxes"].shape[1] == 7


def test_zoo_check_tool_says_which_configs_build_and_why_not(tiny_synth_root, tmp_path):
    """tools/check_openpcdet_zoo.py on a folder of OpenPCDet-style configs: one line each."""
    import importlib.util

    folder = tmp_path / "waymo_models"
    folder.mkdir()
    data = yaml.safe_load(PILLAR_DATA)
    model = yaml.safe_load(POINTPILLAR_MODEL)
    (folder / "pointpillar_1x.yaml").write_text(
        yaml.safe_dump({"DATA_CONFIG": data, "MODEL": model}), encoding="utf-8"
    )
    (folder / "pv_rcnn.yaml").write_text(
        yaml.safe_dump({"DATA_CONFIG": data, "MODEL": {**model, "NAME": "PVRCNN"}}),
        encoding="utf-8",
    )
    spec = importlib.util.spec_from_file_location(
        "zoo", ROOT_DIR / "tools" / "check_openpcdet_zoo.py"
    )
    zoo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(zoo)
    out = tmp_path / "table.md"
    assert (
        zoo.main(
            [str(folder), "--data_path", str(tiny_synth_root), "--train_step", "--out", str(out)]
        )
        == 0
    )
    table = out.read_text(encoding="utf-8")
    assert "| pointpillar_1x | trains | PointPillar, loss" in table
    assert (
        "| pv_rcnn | fails | UnknownModuleError: MODEL.NAME: unknown DETECTOR NAME 'PVRCNN'"
        in table
    )
    assert table.rstrip().endswith("1 of 2 build (1 train a step), 1 fail")
