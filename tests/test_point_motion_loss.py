"""LOSS_CONFIG.POINT_MOTION_WEIGHT (not in the paper): a dense, training-only loss on the
virtual event features, each voxel centroid's motion per period in the active frame."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from pcdet_ev.config import ConfigError, cfg_from_yaml_file
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.models import build_network, load_data_to_gpu
from pcdet_ev.models.roi_heads.v3d_ef_head import V3DEFHead

CFG_DIR = Path(__file__).resolve().parents[1] / "cfgs" / "ev_synth_models"


def _head(**loss) -> V3DEFHead:
    cfg = {"SHARED_FC": [16], "REG_FC": [16], "CLS_FC": [16],
           "LOSS_CONFIG": {"POINT_MOTION_WEIGHT": 1.0, **loss}}  # fmt: skip
    return V3DEFHead(model_cfg=cfg, backbone_channels={"x_conv3": 8, "x_conv4": 8},
                     event_channels=4)  # fmt: skip


def test_point_motion_targets_by_hand():
    head = _head()
    # a 4 x 2 x 2 box at (10, 0, 1), heading 0, moving to (11, 0.5, 1) and turning 0.1 rad by
    # t = 0.5; a second object (id 2) that leaves the view before t = 0.5
    gt0 = torch.tensor([[[10.0, 0.0, 1.0, 4.0, 2.0, 2.0, 0.0, 1.0],
                         [30.0, 5.0, 1.0, 4.0, 2.0, 2.0, 0.0, 1.0]]])  # fmt: skip
    ids0 = torch.tensor([[1, 2]])
    gt_t = [torch.tensor([[[11.0, 0.5, 1.0, 4.0, 2.0, 2.0, 0.1, 1.0]]]), gt0]
    ids_t = [torch.tensor([[1]]), ids0]
    xyz = torch.tensor([[10.0, 0.0, 1.0], [11.0, 0.0, 1.0], [20.0, 0.0, 1.0], [30.0, 5.0, 1.0]])
    ctx = {"levels": [{"xyz": xyz, "batch": torch.zeros(4, dtype=torch.long)}] * 2}
    times = torch.tensor([[0.5, 0.0]])
    out = head.point_motion_targets(ctx, times, gt0, ids0, gt_t, ids_t)
    assert len(out) == 2
    rate, fg, valid = out[0]["rate"], out[0]["fg"], out[0]["valid"]
    assert fg[0].tolist() == [True, True, False, True]
    assert valid[0].tolist() == [True, True, True, False]  # id 2 is gone at t = 0.5
    assert not valid[1].any()  # t = 0: nothing to learn
    assert torch.allclose(rate[0, 0], torch.tensor([2.0, 1.0, 0.0]))  # (1, 0.5, 0) / 0.5
    c, s = math.cos(0.1), math.sin(0.1)
    moved = torch.tensor([11.0 + c, 0.5 + s, 1.0])  # the offset (1, 0, 0) turned with the box
    assert torch.allclose(rate[0, 1], (moved - xyz[1]) / 0.5, atol=1e-5)
    assert torch.equal(rate[0, 2], torch.zeros(3))  # background stays


def test_point_motion_needs_the_event_path_at_the_centroids():
    with pytest.raises(ConfigError, match="POINT_MOTION_WEIGHT"):
        V3DEFHead(model_cfg={"FUSION": "lidar_only", "LOSS_CONFIG": {"POINT_MOTION_WEIGHT": 1.0}},
                  backbone_channels={"x_conv3": 8, "x_conv4": 8}, event_channels=4)  # fmt: skip
    with pytest.raises(ConfigError, match="POINT_MOTION_WEIGHT"):
        V3DEFHead(model_cfg={"NONEMPTY_MASK": False,
                             "LOSS_CONFIG": {"POINT_MOTION_WEIGHT": 1.0}},
                  backbone_channels={"x_conv3": 8, "x_conv4": 8}, event_channels=4)  # fmt: skip
    assert len(_head(POINT_MOTION_WEIGHT=0.0).point_motion_fc) == 0  # the paper: no module


def test_point_motion_loss_alone_trains_the_event_encoder(tiny_synth_root):
    torch.manual_seed(0)
    cfg = cfg_from_yaml_file(CFG_DIR / "ev3dod_small.yaml")
    cfg.DATA_CONFIG.DATA_PATH = str(tiny_synth_root)
    loss_cfg = cfg.MODEL.EVENT_ROI_HEAD.LOSS_CONFIG
    loss_cfg.POINT_MOTION_WEIGHT = 1.0
    loss_cfg.REG_WEIGHT = loss_cfg.CORNER_WEIGHT = loss_cfg.SCORE_WEIGHT = 0.0
    ds, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0,
                                     training=True, seed=0)  # fmt: skip
    batch = load_data_to_gpu(next(iter(loader)), torch.device("cpu"))
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).train()
    ret, tb, _ = model(batch)
    assert tb["ev_loss_point_motion"] > 0
    assert float(ret["loss"].detach()) == pytest.approx(tb["ev_loss_point_motion"], rel=1e-5)
    ret["loss"].backward()
    grads = [p.grad for p in model.event_backbone.parameters() if p.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0
    fc0 = model.event_roi_head.event_fc0.weight.grad  # only the point branch trained
    assert fc0 is None or not fc0.any()
    model.eval()  # eval ignores the training-only branch
    with torch.no_grad():
        preds, _ = model(batch)
    assert len(preds[0]) == batch["blind_times"].shape[1]


def test_point_motion_targets_without_boxes_at_t0():
    """No GT at t = 0 (an object enters later): every centroid is background and stays."""
    head = _head()
    gt0 = torch.zeros(1, 0, 8)
    ids0 = torch.zeros(1, 0, dtype=torch.long)
    gt_t = [torch.tensor([[[11.0, 0.5, 1.0, 4.0, 2.0, 2.0, 0.1, 1.0]]])]
    ids_t = [torch.tensor([[1]])]
    xyz = torch.tensor([[11.0, 0.5, 1.0], [20.0, 0.0, 1.0]])
    ctx = {"levels": [{"xyz": xyz, "batch": torch.zeros(2, dtype=torch.long)}]}
    out = head.point_motion_targets(ctx, torch.tensor([[0.5]]), gt0, ids0, gt_t, ids_t)[0]
    assert not out["fg"].any() and out["valid"].all()
    assert torch.equal(out["rate"], torch.zeros(1, 2, 3))
