"""The ego's odometry over [0, t) (`ego_motion`): read from the 100 FPS file's poses, carried
through the world augmentation like the boxes, batched, and read by a V3D-EF head with
EGO_MOTION_INPUT (not in the paper)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pcdet_ev.config import cfg_from_yaml_file
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.datasets.augmentor.data_augmentor import apply_world_transform
from pcdet_ev.datasets.pipeline import augmented_ego_motion
from pcdet_ev.models import build_network, load_data_to_gpu
from pcdet_ev.models.model_utils.motion_coding import ego_rate
from pcdet_ev.models.roi_heads.v3d_ef_head import V3DEFHead

CFG_DIR = Path(__file__).resolve().parents[1] / "cfgs" / "ev_synth_models"


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_dataset_ego_motion_is_the_lidar_pose_at_t_in_the_active_frame(tiny_synth_root):
    cfg = cfg_from_yaml_file(CFG_DIR / "ev3dod.yaml")
    cfg.DATA_CONFIG.DATA_PATH = str(tiny_synth_root)
    ds, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0,
                                training=False)  # fmt: skip
    assert "ego_motion" not in ds[1]  # only when asked: DATA_CONFIG.EGO_MOTION
    cfg.DATA_CONFIG.EGO_MOTION = True
    ds, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0,
                                training=False)  # fmt: skip
    sample = ds[1]
    info = ds.infos[1]
    assert sample["ego_motion"].shape == (10, 3) and sample["ego_motion"].dtype == np.float32
    for k in (0, 4, 9):
        rel = np.linalg.inv(info["pose"]) @ info["pose_at_t"][k]
        expected = [rel[0, 3], rel[1, 3], math.atan2(rel[1, 0], rel[0, 0])]
        assert np.allclose(sample["ego_motion"][k], expected, atol=1e-5)
    assert np.array_equal(sample["ego_motion"][0], np.zeros(3, np.float32))
    batch = ds.collate_batch([ds[0], ds[1]])
    assert batch["ego_motion"].shape == (2, 10, 3)


def test_ego_motion_without_poses_is_an_error_naming_the_file(tiny_synth_root):
    cfg = cfg_from_yaml_file(CFG_DIR / "ev3dod.yaml")
    cfg.DATA_CONFIG.DATA_PATH = str(tiny_synth_root)
    cfg.DATA_CONFIG.EGO_MOTION = True
    ds, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0,
                                training=False)  # fmt: skip
    del ds.infos[0]["pose_at_t"]
    with pytest.raises(ValueError, match=r"\.pkl.*EGO_MOTION needs the info's pose and pose_at_t"):
        ds[0]


def test_augmented_ego_motion_moves_like_an_augmented_box():
    """The ego at 0 and at t as two boxes, through the augmentor's own transform: their
    displacement and heading change are augmented_ego_motion's."""
    ego = np.array([[1.2, 0.3, 0.04]], dtype=np.float32)
    for yaw, mirror, scale in ((0.3, False, 1.0), (-0.2, True, 1.04), (0.0, True, 0.96)):
        lin = _yaw_matrix(yaw) * scale
        if mirror:
            lin = lin @ np.diag([1.0, -1.0, 1.0])
        boxes = np.array([[0, 0, 0, 1, 1, 1, 0.0], [ego[0, 0], ego[0, 1], 0, 1, 1, 1, ego[0, 2]]],
                         dtype=np.float32)  # fmt: skip
        data = {"points": np.zeros((0, 3), np.float32), "gt_boxes": boxes}
        heading = (lambda h: -h) if mirror else (lambda h: h)
        apply_world_transform(data, lin, lambda h, f=heading, y=yaw: f(h) + y, scale,
                              np.array([0.5, -0.3, 0.1]))  # fmt: skip
        moved = data["gt_boxes"]
        out = augmented_ego_motion(ego, data["aug_matrix"])
        assert np.allclose(out[0, :2], moved[1, :2] - moved[0, :2], atol=1e-5)
        assert np.isclose(out[0, 2], moved[1, 6] - moved[0, 6], atol=1e-6)


def test_ego_rate_by_hand():
    ego = torch.tensor([[[0.0, 0.0, 0.0], [0.5, -0.1, 0.02]]])
    rate = ego_rate(ego, torch.tensor([[0.0, 0.5]]))
    assert torch.equal(rate[0, 0], torch.zeros(3))
    assert torch.allclose(rate[0, 1], torch.tensor([1.0, -0.2, 0.4]))


def _head(**keys) -> V3DEFHead:
    torch.manual_seed(0)
    cfg = {"FUSION": "lidar_only", "SHARED_FC": [16], "REG_FC": [16], "CLS_FC": [16], **keys}
    head = V3DEFHead(model_cfg=cfg, backbone_channels={"x_conv3": 8, "x_conv4": 8},
                     event_channels=4)  # fmt: skip
    torch.nn.init.normal_(head.reg_pred.weight, 0.0, 0.5)
    return head.eval()


def _blind(head: V3DEFHead, ego):
    ctx = {"batch_size": 1, "num_rois": 2, "query_xyz": torch.zeros(1, 3),
           "lidar_fc": torch.ones(2, head.lidar_fc0.out_features)}  # fmt: skip
    cam = torch.eye(3)[None], torch.eye(4)[None], torch.ones(1, 2)
    with torch.no_grad():
        return head.blind(ctx, None, 4.0, *cam, torch.tensor([[0.5, 0.5]]), ego)


def test_head_reads_the_ego_motion_and_refuses_to_run_without_it():
    head = _head(EGO_MOTION_INPUT=True)
    ego = torch.tensor([[[0.0, 0.0, 0.0], [0.7, 0.0, 0.0]]])
    codes, _ = _blind(head, ego)
    assert not torch.allclose(codes[0, 0], codes[0, 1], atol=1e-4)  # a parked vs a driving ego
    with pytest.raises(ValueError, match="EGO_MOTION_INPUT needs"):
        _blind(head, None)
    codes, _ = _blind(_head(), ego)  # the paper's head ignores it
    assert torch.allclose(codes[0, 0], codes[0, 1], atol=1e-6)


def test_ev3dod_with_ego_motion_trains_and_predicts(tiny_synth_root):
    torch.manual_seed(0)
    cfg = cfg_from_yaml_file(CFG_DIR / "ev3dod_small.yaml")
    cfg.DATA_CONFIG.DATA_PATH = str(tiny_synth_root)
    cfg.MODEL.POST_PROCESSING.SCORE_THRESH = 0.0
    cfg.MODEL.EVENT_ROI_HEAD.EGO_MOTION_INPUT = True
    cfg.DATA_CONFIG.EGO_MOTION = True
    for training in (True, False):
        ds, loader, _ = build_dataloader(
            cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0, training=training, seed=0
        )
        batch = load_data_to_gpu(next(iter(loader)), torch.device("cpu"))
        model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).train(training)
        if training:
            ret, _, _ = model(batch)
            ret["loss"].backward()
            assert model.event_roi_head.ego_fc.weight.grad.abs().sum() > 0
        else:
            with torch.no_grad():
                preds, _ = model(batch)
            assert len(preds[0]) == batch["blind_times"].shape[1]
