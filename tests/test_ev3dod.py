"""Ev-3DOD stage 2: motion coding g(), the IoU-ramp target, the event encoders, the V3D-EF head
(shapes, gradients into the event encoder, T copies of a ball query), the Ev3DOD detector
(frozen stage 1, one active step per sample) and train.py / test.py end to end."""

from __future__ import annotations

import copy
import json
import math
import shutil

import numpy as np
import pytest
import torch
from helpers import (
    data_path_args,
    gt_track_prior,
    oracle_cache_use,
    run_tool,
    tiny_tool_args,
)

from pcdet_ev.config import ROOT_DIR, cfg_from_yaml_file
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.models import build_network, load_data_to_gpu
from pcdet_ev.models.backbones_image.event_backbones import EventResNetFPN, EventSmallConv
from pcdet_ev.models.model_utils.event_sampling import repeat_group, sample_at_points
from pcdet_ev.models.model_utils.motion_coding import decode_motion, encode_motion
from pcdet_ev.models.model_utils.roi_grid_pool import StackSAModuleMSG
from pcdet_ev.models.roi_heads.v3d_ef_targets import confidence_target
from pcdet_ev.training.optimization import build_optimizer

CFG_DIR = ROOT_DIR / "cfgs" / "ev_synth_models"
STAGE1_CKPT = ROOT_DIR / "checkpoints" / "ev_synth_models" / "stage1_rcnn.pth"
EV3DOD_SMALL = CFG_DIR / "ev3dod_small.yaml"


# ---------------------------------------------------------------------------------- g()
def test_decode_motion_hand_made_moves():
    roi = torch.tensor([[10.0, 5.0, 1.0, 4.0, 3.0, 2.0, math.pi / 2]])
    diag = 5.0  # sqrt(4^2 + 3^2)
    # forward along the heading (+y in the LiDAR frame) by 1 m, up 0.5 m, turn by 0.1 rad
    codes = torch.tensor([[1.0 / diag, 0.0, 0.5 / 2.0, 0.1]])
    out = decode_motion(codes, roi)
    expect = torch.tensor([[10.0, 6.0, 1.5, 4.0, 3.0, 2.0, math.pi / 2 + 0.1]])
    assert torch.allclose(out, expect, atol=1e-5)
    # sideways (box-local +y = LiDAR -x for heading pi/2)
    out = decode_motion(torch.tensor([[0.0, 2.0 / diag, 0.0, 0.0]]), roi)
    assert torch.allclose(out[0, :3], torch.tensor([8.0, 5.0, 1.0]), atol=1e-5)
    # zero motion keeps the box
    assert torch.allclose(decode_motion(torch.zeros(1, 4), roi), roi, atol=1e-6)


def test_encode_decode_roundtrip_and_heading_flip():
    gen = torch.Generator().manual_seed(0)
    rois = torch.rand(50, 7, generator=gen) * torch.tensor([60, 30, 2, 4, 2, 2, 6.0]) + 0.5
    gt = rois.clone()
    gt[:, :3] += torch.randn(50, 3, generator=gen)
    gt[:, 6] += torch.rand(50, generator=gen) * 2.8 - 1.4  # within (-pi/2, pi/2)
    codes = encode_motion(gt, rois)
    back = decode_motion(codes, rois)
    assert torch.allclose(back[:, :6], gt[:, :6], atol=1e-4)
    dh = torch.remainder(back[:, 6] - gt[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert torch.allclose(dh, torch.zeros(50), atol=1e-4)
    # a GT turned by pi (the detector's heading flip) is kept as a small heading change
    flipped = gt.clone()
    flipped[:, 6] += math.pi
    assert torch.all(encode_motion(flipped, rois)[:, 3].abs() <= math.pi / 2 + 1e-5)


def test_confidence_target_is_the_iou_ramp():
    iou = torch.tensor([0.0, 0.25, 0.5, 0.75, 0.9, 0.1])
    out = confidence_target(iou, 0.25, 0.75)
    assert torch.allclose(out, torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0, 0.0]))


# ---------------------------------------------------------------------------------- parts
@pytest.mark.parametrize("cls", [EventResNetFPN, EventSmallConv])
def test_event_backbones_stride4_and_gradients(cls):
    net = cls(model_cfg={}, input_channels=5)
    x = torch.randn(3, 5, 61, 83, requires_grad=True)
    out = net(x)
    assert out.shape == (3, net.num_event_features, 16, 21) and net.feature_stride == 4
    out.sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="NUM_BINS = 5"):
        net(torch.zeros(1, 4, 8, 8))


def test_repeated_ball_query_equals_pooling_each_copy():
    gen = torch.Generator().manual_seed(1)
    block = StackSAModuleMSG(in_channels=6, radii=[0.5, 1.0], nsamples=[4, 8], mlps=[[8], [8]])
    block.eval()
    src = torch.rand(40, 3, generator=gen) * 3
    src_b = (torch.arange(40) >= 25).long()
    q = torch.rand(30, 3, generator=gen) * 3
    q_b = (torch.arange(30) >= 12).long()
    feats = torch.randn(3, 40, 6, generator=gen)  # T = 3 feature sets of the same points
    groups = block.group(q, q_b, src, src_b)
    rep = [repeat_group(i, e, 3, 40) for i, e in groups]
    together = block(q.repeat(3, 1), q_b.repeat(3), src.repeat(3, 1), src_b.repeat(3),
                     feats.reshape(120, 6), rep)  # fmt: skip
    for t in range(3):
        alone = block(q, q_b, src, src_b, feats[t])
        assert torch.allclose(together[30 * t : 30 * (t + 1)], alone, atol=1e-5)


def test_sample_at_points_matches_the_image_sampler():
    from pcdet_ev.models.model_utils.roi_grid_pool import sample_image_features

    gen = torch.Generator().manual_seed(2)
    feats = torch.randn(2, 1, 4, 6, 8, generator=gen)
    K = torch.tensor([[20.0, 0, 16], [0, 20.0, 12], [0, 0, 1]]).expand(2, 3, 3)
    T = torch.eye(4).expand(2, 4, 4).clone()
    T[:, :3, :3] = torch.tensor([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])  # LiDAR -> OpenCV
    shape = torch.tensor([[24, 32], [24, 32]])
    pts = torch.rand(2, 50, 3, generator=gen) * torch.tensor([10.0, 8, 4]) - torch.tensor(
        [-1.0, 4, 2]
    )  # fmt: skip
    ref, _ = sample_image_features(pts, feats[:, 0], 4.0, K, T, shape)
    got = sample_at_points(pts.reshape(-1, 3), torch.arange(2).repeat_interleave(50), feats, 4.0,
                           K, T, shape)  # fmt: skip
    assert torch.allclose(got[0].view(2, 50, 4), ref, atol=1e-5)
    # batch 1 (every point in one sample: no scatter into rows), and a sample with no points
    one = sample_at_points(pts[1], torch.zeros(50, dtype=torch.long), feats[1:], 4.0, K[1:],
                           T[1:], shape[1:])  # fmt: skip
    assert one.is_contiguous() and torch.allclose(one[0], ref[1], atol=1e-5)
    none = sample_at_points(pts[1], torch.ones(50, dtype=torch.long), feats, 4.0, K, T, shape)
    assert torch.allclose(none[0], ref[1], atol=1e-5)


# ---------------------------------------------------------------------------------- detector
def _tiny_cfg(name: str, root):
    cfg = cfg_from_yaml_file(CFG_DIR / name)
    cfg.DATA_CONFIG.DATA_PATH = str(root)
    cfg.MODEL.POST_PROCESSING.SCORE_THRESH = 0.0  # untrained stage 1: keep its boxes
    return cfg


def _batch(cfg, training: bool, batch_size: int = 2):
    ds, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=batch_size,
                                     dist=False, workers=0, training=training, seed=0)  # fmt: skip
    if cfg.MODEL.EVENT_ROI_HEAD.get("MOTION_PRIOR"):
        gt_track_prior(ds)  # the shipped configs' head reads a track prior
    batch = next(iter(loader))
    load_data_to_gpu(batch, torch.device("cpu"))
    return ds, batch


@pytest.mark.parametrize("name", ["ev3dod.yaml", "ev3dod_small.yaml"])
def test_training_step_trains_events_not_stage1(name, tiny_synth_root):
    torch.manual_seed(0)
    cfg = _tiny_cfg(name, tiny_synth_root)
    ds, batch = _batch(cfg, training=True)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds)
    model.train()
    assert not any(m.training for m in model.module_list)  # stage 1 stays in eval mode
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    trainable = {id(p) for g in optimizer.param_groups for p in g["params"]}
    stage1 = {k: v.clone() for k, v in model.active_state_dict().items()}
    assert not any(id(p) in trainable for m in model.module_list for p in m.parameters())
    ret, tb_dict, _ = model(batch)
    assert model.active_calls == 2  # once per sample, for its 3 blind times
    assert tb_dict["ev_num_fg"] > 0 and math.isfinite(ret["loss"].detach().item())
    ret["loss"].backward()
    grads = [p.grad for p in model.event_backbone.parameters()]
    assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0
    optimizer.step()
    after = model.active_state_dict()
    assert all(torch.equal(stage1[k], after[k]) for k in stage1)  # BN statistics included


def test_eval_outputs_per_blind_time_and_one_active_step(tiny_synth_root):
    torch.manual_seed(0)
    cfg = _tiny_cfg("ev3dod_small.yaml", tiny_synth_root)
    ds, batch = _batch(cfg, training=False)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).eval()
    stage1_batch = copy.copy(batch)
    with torch.no_grad():
        preds0 = model.active_predictions(stage1_batch)
        model.active_calls = 0
        preds, _ = model(batch)
    assert model.active_calls == 2  # T = 10 blind times, one active step per sample
    times = batch["blind_times"]
    assert times.shape == (2, 10) and len(preds) == 2 and all(len(p) == 10 for p in preds)
    for b in range(2):
        assert len(preds0[b]["pred_boxes"]) > 0
        # t = 0 is stage 1's own answer; later times move the same boxes, sizes kept
        assert torch.equal(preds[b][0]["pred_boxes"], preds0[b]["pred_boxes"])
        for k in range(1, 10):
            out = preds[b][k]
            assert out["pred_boxes"].shape == preds0[b]["pred_boxes"].shape
            assert torch.allclose(out["pred_boxes"][:, 3:6], preds0[b]["pred_boxes"][:, 3:6])
            assert torch.all(out["pred_scores"] <= preds0[b]["pred_scores"] + 1e-6)
            assert torch.equal(out["pred_labels"], preds0[b]["pred_labels"])


@pytest.mark.parametrize(
    "name, fusion", [("ev3dod.yaml", "after"), ("ev3dod_small.yaml", "before")]
)
def test_blind_step_pools_through_the_active_steps_plan(name, fusion, tiny_synth_root):
    # prepare works out each level's pooling once (StackSAModuleMSG.plan); the blind step must
    # give what the unplanned pooling gives, for every blind time of the batch
    torch.manual_seed(0)
    cfg = _tiny_cfg(name, tiny_synth_root)
    cfg.MODEL.EVENT_ROI_HEAD.FUSION = fusion
    ds, batch = _batch(cfg, training=False, batch_size=2)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).eval()
    for m in model.event_roi_head.modules():
        if isinstance(m, torch.nn.BatchNorm2d):  # not the identity of a fresh BN
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    with torch.no_grad():
        state = model.active_step(dict(batch))
        levels = state["ctx"]["levels"]
        assert levels and all(level["plan"] is not None for level in levels)
        codes, logits = model._codes(state, batch["event_voxels"], batch["blind_times"])
        for level in levels:
            level["plan"] = None
        ref_codes, ref_logits = model._codes(state, batch["event_voxels"], batch["blind_times"])
    assert codes.shape[:2] == (2, 10)
    torch.testing.assert_close(codes, ref_codes, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(logits, ref_logits, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("fusion", ["before", "lidar_only", "event_only"])
def test_ablation_variants_build_and_step(fusion, tiny_synth_root):
    torch.manual_seed(0)
    cfg = _tiny_cfg("ev3dod_small.yaml", tiny_synth_root)
    cfg.MODEL.EVENT_ROI_HEAD.FUSION = fusion
    if fusion == "lidar_only":  # the scene context is an event path too
        cfg.MODEL.EVENT_ROI_HEAD.SCENE_CONTEXT = []
    ds, batch = _batch(cfg, training=True, batch_size=1)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).train()
    ret, _, _ = model(batch)
    ret["loss"].backward()
    assert math.isfinite(ret["loss"].item())


def test_nonempty_mask_off_and_no_confidence(tiny_synth_root):
    torch.manual_seed(0)
    cfg = _tiny_cfg("ev3dod_small.yaml", tiny_synth_root)
    cfg.MODEL.EVENT_ROI_HEAD.NONEMPTY_MASK = False
    cfg.MODEL.EVENT_ROI_HEAD.MOTION_CONFIDENCE = False
    ds, batch = _batch(cfg, training=False, batch_size=1)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).eval()
    with torch.no_grad():
        preds, _ = model(batch)
    # without the confidence head p_t = p0
    assert torch.equal(preds[0][5]["pred_scores"], preds[0][0]["pred_scores"])


def test_score_fusion_none_keeps_p0_and_product_lowers_it(tiny_synth_root):
    torch.manual_seed(0)
    cfg = _tiny_cfg("ev3dod_small.yaml", tiny_synth_root)
    ds, batch = _batch(cfg, training=False, batch_size=1)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).eval()
    assert model.event_roi_head.score_fusion == "none"  # the shipped default
    with torch.no_grad():
        model.event_roi_head.score_fusion = "product"
        product, _ = model(dict(batch))
        model.event_roi_head.score_fusion = "none"
        none, _ = model(dict(batch))
    p0 = product[0][0]["pred_scores"]
    assert torch.equal(none[0][5]["pred_scores"], p0)
    assert torch.equal(none[0][5]["pred_boxes"], product[0][5]["pred_boxes"])
    assert torch.all(product[0][5]["pred_scores"] < p0)  # p0 * sigmoid(.) < p0


# ---------------------------------------------------------------------------------- tools
def test_train_then_test_ev3dod(tiny_ev3dod_run, tiny_synth_root, oracle_cache, tmp_path):
    # One Ev3DOD config through the tools: ev3dod.yaml differs from it in the event encoder only
    # (test_training_step_trains_events_not_stage1 trains both in process)
    cfg = EV3DOD_SMALL
    out, res = tiny_ev3dod_run
    assert res.returncode == 0, res.stderr[-3000:]
    common = tiny_tool_args(cfg, tiny_synth_root, out)
    ckpt = out / "ckpt" / "checkpoint_epoch_1.pth"
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    ref = torch.load(STAGE1_CKPT, map_location="cpu", weights_only=False)["model_state"]
    key = "backbone_3d.conv_input.0.weight"
    assert torch.equal(state["model_state"][key], ref[key].float())  # stage 1 frozen
    # the session's cache (also the track-fusion test's, which tests the same frozen stage 1)
    res = run_tool(
        "test.py",
        common + ["--ckpt", str(ckpt), "--oracle_cache", str(oracle_cache)]
        + data_path_args(tiny_synth_root),
        cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    metrics = out / "eval" / "epoch_1" / "val" / "metrics.json"
    doc = json.loads(metrics.read_text())
    assert set(doc["methods"]) == {
        "ev3dod",
        "online_hold",
        "online_const_velocity",
        "online_kalman",
        "online_kalman_motion",
        "offline_box_interp",
        "oracle_sensor",
    }
    per_t = doc["methods"]["ev3dod"]
    assert np.isfinite(per_t["pooled"]["mAPH_L2"])
    # the evaluation slices of every method, in metrics.json, table.md and the plots
    assert set(doc["slices"]) == set(doc["methods"])
    assert "## Slices" in (metrics.parent / "table.md").read_text()
    assert (metrics.parent / "plots" / "slices_hold.png").is_file()
    # oracle_sensor cached for the next run (or read from the track-fusion test's)
    _, cached = oracle_cache_use(out)
    assert cached.parent == oracle_cache and cached.is_file()


def test_track_fusion_config_tests_the_small_checkpoint(
    tiny_ev3dod_run, tiny_synth_root, oracle_cache, tmp_path
):
    # ev3dod_small_track_fusion.yaml reuses ev3dod_small.yaml's checkpoint: test.py builds the
    # val split's track table (stage 1 + the tracker) and blends the motions
    trained = tiny_ev3dod_run
    assert trained.result.returncode == 0, trained.result.stderr[-3000:]
    out = tmp_path / "fused"
    cfg = CFG_DIR / "ev3dod_small_track_fusion.yaml"
    res = run_tool(
        "test.py",
        tiny_tool_args(cfg, tiny_synth_root, out)
        + ["--ckpt", str(trained.out / "ckpt" / "checkpoint_epoch_1.pth"),
           "--oracle_cache", str(oracle_cache)]
        + data_path_args(tiny_synth_root),
        cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert "track prior" in res.stdout + res.stderr  # built, or read from the session cache
    doc = json.loads((out / "eval" / "epoch_1" / "val" / "metrics.json").read_text())
    assert np.isfinite(doc["methods"]["ev3dod"]["pooled"]["mAPH_L2"])


def test_ablate_tool_writes_the_table(tiny_ev3dod_run, tiny_synth_root, tmp_path):
    # `after` is the tool test's ev3dod_small run: with its checkpoint in place ablate only
    # tests it (a variant whose checkpoint exists is not retrained) and trains mce_off
    trained = tiny_ev3dod_run
    assert trained.result.returncode == 0, trained.result.stderr[-3000:]
    shutil.copytree(trained.out / "ckpt", tmp_path / "abl" / "after" / "ckpt")
    out_md = tmp_path / "ABLATIONS.md"
    res = run_tool(
        "ablate.py",
        ["--cfg_file", str(CFG_DIR / "ev3dod_small.yaml"), "--pretrained_model",
         str(STAGE1_CKPT), "--variants", "after", "mce_off", "--train_sequences", "2",
         "--val_sequences", "1", "--batch_size", "2", "--jobs", "2", "--data",
         str(tiny_synth_root), "--out_dir", str(tmp_path / "abl"), "--out", str(out_md),
         "--set", "OPTIMIZATION.PCT_START", "0.4"],
        cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    text = out_md.read_text()
    for row in ("no fusion (= online_hold)", "fusion after pooling (ours)",
                "motion confidence off"):  # fmt: skip
        assert f"| {row} |" in text
    assert not list((tmp_path / "abl" / "after").glob("log_train_*.txt"))  # not retrained
    assert list((tmp_path / "abl" / "mce_off").glob("log_train_*.txt"))
    # the view links the dataset's files; nothing is written into the dataset
    assert (tmp_path / "abl" / "data" / "ImageSets" / "train_sample.txt").read_text().count(
        "\n"
    ) == 2
    assert not any((tmp_path / "abl" / "data").glob("*/oracle"))


def test_rigid_follow_moves_a_roi_with_its_object():
    from pcdet_ev.models.model_utils.motion_coding import rigid_follow

    start = torch.tensor([[10.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0]])
    end = torch.tensor([[12.0, 1.0, 1.2, 4.0, 2.0, 1.5, math.pi / 2]])  # +2, +1, a quarter turn
    roi = torch.tensor([[11.0, 0.0, 1.1, 4.2, 2.1, 1.6, math.pi]])  # 1 m ahead, heading flipped
    out = rigid_follow(roi, start, end)
    # the 1 m offset along x turns to +y; the heading change is -pi/2 folded (flip-agnostic)
    dtheta = -math.pi / 2
    off = torch.tensor([math.cos(dtheta), math.sin(dtheta)])
    assert torch.allclose(out[0, :2], end[0, :2] + off, atol=1e-5)
    assert torch.allclose(out[0, 2], torch.tensor(1.3)) and torch.equal(out[0, 3:6], roi[0, 3:6])
    assert math.isclose(float(out[0, 6]), math.pi + dtheta, abs_tol=1e-5)
    # no motion: the RoI is its own target (zero motion code whatever its error)
    assert torch.allclose(rigid_follow(roi, start, start), roi)
    assert torch.allclose(encode_motion(rigid_follow(roi, start, start), roi), torch.zeros(1, 4),
                          atol=1e-6)  # fmt: skip


@pytest.mark.parametrize("name", ["ev3dod", "ev3dod_small"])
def test_shipped_ev3dod_carries_the_frozen_stage1_weights(name):
    path = ROOT_DIR / "checkpoints" / "ev_synth_models" / f"{name}.pth"
    if not path.is_file():
        pytest.skip(f"{path} not shipped")
    state = torch.load(path, map_location="cpu", weights_only=False)["model_state"]
    ref = torch.load(STAGE1_CKPT, map_location="cpu", weights_only=False)["model_state"]
    shared = [k for k in ref if k != "global_step"]
    assert shared and all(k in state for k in shared)
    assert all(torch.equal(state[k].float(), ref[k].float()) for k in shared)
    assert any(k.startswith("event_roi_head.") for k in state)
