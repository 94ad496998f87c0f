"""The tracker motion prior (MOTION_PRIOR): the Kalman track motion per detection, its rows
through the augmentor, its motion code per RoI, the head's residual on it, and train.py /
test.py building and caching the tables end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import (
    MOVING_LINEAR,
    assert_moved_by_track_motion,
    constant_track_table,
    data_path_args,
    make_scene_infos,
    run_tool,
    tiny_tool_args,
)

from pcdet_ev.config import ROOT_DIR, cfg_from_yaml_file
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.datasets.augmentor import DataAugmentor
from pcdet_ev.datasets.pipeline import augmented_track_prior
from pcdet_ev.evaluation.baselines import gt_detections
from pcdet_ev.models import build_network, load_data_to_gpu
from pcdet_ev.models.model_utils.motion_coding import (
    PRIOR_MATCH_DISTANCE,
    encode_motion,
    prior_codes,
)
from pcdet_ev.tracking.kalman import kalman_motion_prior
from pcdet_ev.utils.frames import frame_id_of

CFG_DIR = ROOT_DIR / "cfgs" / "ev_synth_models"
STAGE1_CKPT = ROOT_DIR / "checkpoints" / "ev_synth_models" / "stage1_rcnn.pth"


def test_kalman_motion_prior_recovers_the_velocity_in_the_lidar_frame():
    # the ego drives and turns (helpers.ego_pose), so the LiDAR-frame velocity differs per frame
    infos = make_scene_infos(MOVING_LINEAR, 6)
    prior = kalman_motion_prior(infos, gt_detections(infos))
    first, last = infos[0], infos[-1]
    fid = lambda info: f"{info['sequence_name']}_{info['sample_idx']:03d}"  # noqa: E731
    assert prior[fid(first)].shape == (len(MOVING_LINEAR), 6)
    assert not prior[fid(first)].any()  # one update: tentative, no motion
    assert np.all(prior[fid(infos[1])][:, 4] == 1.0)
    assert np.all(prior[fid(infos[1])][:, 5] == 2.0)  # hits: the track's updates so far
    assert np.all(prior[fid(last)][:, 5] == len(infos))
    rows = prior[fid(last)]
    gt0 = last["annos"][0]["gt_boxes_lidar"]
    gt9 = last["annos"][9]["gt_boxes_lidar"]
    predicted = gt0[:, 0:3] + 0.9 * rows[:, 0:3]
    assert np.abs(predicted - gt9[:, 0:3]).max() < 0.05
    true_rate = (gt9[:, 0:2] - gt0[:, 0:2]) / 0.9
    assert np.abs(rows[:, 0:2] - true_rate).max() < 0.05
    assert np.abs(rows[:, 3]).max() < 0.02  # straight paths: no yaw rate


@pytest.mark.parametrize("seed", range(4))
def test_augmented_track_prior_moves_like_the_boxes(seed):
    aug = DataAugmentor(
        {"AUG_CONFIG_LIST": [
            {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x", "y"]},
            {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-1.0, 1.0]},
            {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.8, 1.2]},
            {"NAME": "random_world_translation", "NOISE_TRANSLATE_STD": 1.0},
        ]},
        ["Vehicle"],
    )  # fmt: skip
    box0 = np.array([[10.0, -3.0, 1.0, 4.5, 2.0, 1.6, 0.7]], dtype=np.float32)
    v, vz, omega, t = np.array([1.2, -0.5]), 0.05, 0.08, 0.6
    box_t = box0.copy()
    box_t[0, 0:2] += v * t
    box_t[0, 2] += vz * t
    box_t[0, 6] += omega * t
    data = {
        "points": np.zeros((0, 4), np.float32),
        "gt_boxes": box0.copy(),
        "gt_boxes_seq": [box_t.copy()],
        "rng": np.random.default_rng(seed),
    }
    data = aug.forward(data)
    prior = np.array([[*box0[0, 0:3], *v, vz, omega, 1.0, 1.0, 3.0]], dtype=np.float32)
    moved = augmented_track_prior(prior, data["aug_matrix"])
    np.testing.assert_allclose(moved[0, 0:3], data["gt_boxes"][0, 0:3], atol=1e-4)
    np.testing.assert_allclose(moved[0, 0:3] + t * moved[0, 3:6], data["gt_boxes_seq"][0][0, 0:3],
                               atol=1e-4)  # fmt: skip
    dh = data["gt_boxes_seq"][0][0, 6] - data["gt_boxes"][0, 6]
    assert math.isclose(float(moved[0, 6]) * t, float(dh), abs_tol=1e-5)
    np.testing.assert_array_equal(moved[0, 7:10], [1.0, 1.0, 3.0])


def test_prior_codes_equal_the_motion_code_of_the_tracked_move():
    rois = torch.tensor([[[5.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.9],
                          [30.0, 30.0, 0.5, 4.0, 2.0, 1.5, -2.0],
                          [-8.0, 1.0, 0.3, 0.8, 0.6, 1.7, 0.2],
                          [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]])  # fmt: skip
    prior = torch.tensor([[[5.3, 2.1, 0.5, 0.8, -0.6, 0.02, 0.04, 1.0, 1.0, 4.0],  # near RoI 0
                           [-8.1, 1.0, 0.3, 0.3, 0.1, 0.0, 0.1, 0.0, 2.0, 0.0],  # tentative
                           [30.0, 30.0, 0.5, 9.0, 9.0, 0.0, 0.0, 1.0, 0.0, 3.0]]])  # fmt: skip
    codes = prior_codes(rois, prior)  # row 2 is padding (label 0)
    assert codes.shape == (1, 4, 6)
    moved = rois[0, 0].clone()
    moved[0] += 0.8
    moved[1] -= 0.6
    moved[2] += 0.02
    moved[6] += 0.04
    want = encode_motion(moved[None], rois[0, 0:1])[0]
    torch.testing.assert_close(codes[0, 0, 0:4], want, atol=1e-5, rtol=1e-5)
    assert codes[0, 0, 4] == 1.0 and codes[0, 0, 5] == 4.0  # confirmed, its track's hits
    assert not codes[0, 1].any()  # only the padding row is near: no prior
    assert not codes[0, 2].any()  # tentative track
    far = prior.clone()
    far[0, 0, 0] += PRIOR_MATCH_DISTANCE + 0.1
    assert not prior_codes(rois, far)[0, 0].any()
    assert not prior_codes(rois, prior[:, :0]).any()  # a frame without detections


def _prior_cfg(root: Path):
    cfg = cfg_from_yaml_file(CFG_DIR / "ev3dod_small.yaml")
    cfg.DATA_CONFIG.DATA_PATH = str(root)
    cfg.MODEL.POST_PROCESSING.SCORE_THRESH = 0.0  # untrained stage 1: keep its boxes
    cfg.MODEL.EVENT_ROI_HEAD.MOTION_PRIOR = True
    return cfg


def test_head_adds_the_prior_to_its_motion_and_needs_the_table(tiny_synth_root):
    torch.manual_seed(0)
    cfg = _prior_cfg(tiny_synth_root)
    ds, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False,
                                     workers=0, training=False)  # fmt: skip
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).eval()
    with pytest.raises(ValueError, match="MOTION_PRIOR needs batch_dict\\['track_prior'\\]"):
        batch = load_data_to_gpu(next(iter(loader)), torch.device("cpu"))
        model(batch)
    head = model.event_roi_head
    torch.nn.init.zeros_(head.reg_pred.weight)
    torch.nn.init.zeros_(head.reg_pred.bias)  # the head's own motion is zero: the prior alone
    with torch.no_grad():
        preds0 = model.active_predictions(load_data_to_gpu(next(iter(loader)), "cpu"))
    boxes0 = preds0[0]["pred_boxes"].numpy()
    assert len(boxes0) > 0
    rows = constant_track_table(ds, preds0[0], hits=4.0)
    batch = load_data_to_gpu(next(iter(loader)), torch.device("cpu"))
    assert batch["track_prior"].shape == (1, len(rows), 10)
    with torch.no_grad():
        preds, _ = model(batch)
    t = float(batch["blind_times"][0, 5])
    got = preds[0][5]["pred_boxes"]
    assert_moved_by_track_motion(got, boxes0, t)


def test_dataset_rejects_a_table_of_other_frames(tiny_synth_root):
    cfg = _prior_cfg(tiny_synth_root)
    ds, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False,
                                workers=0, training=True)  # fmt: skip
    ds.track_prior = {"another_frame": np.zeros((0, 10), np.float32)}
    with pytest.raises(ValueError, match="track_prior: no rows for frame"):
        ds[0]


def test_train_and_test_build_and_cache_the_track_prior(tiny_synth_root, oracle_cache, tmp_path):
    cfg = tmp_path / "ev3dod_small_prior.yaml"
    cfg.write_text(
        f"_BASE_CONFIG_: {CFG_DIR / 'ev3dod_small.yaml'}\n"
        "MODEL:\n  EVENT_ROI_HEAD:\n    MOTION_PRIOR: True\n"
    )
    out = tmp_path / "exp"
    cache = tmp_path / "cache" / "oracle"
    common = tiny_tool_args(cfg, tiny_synth_root, out) + ["--oracle_cache", str(cache)]
    sets = data_path_args(tiny_synth_root) + ["OPTIMIZATION.PCT_START", "0.4"]
    res = run_tool(
        "train.py",
        common + ["--epochs", "1", "--pretrained_model", str(STAGE1_CKPT), "--skip_eval"] + sets,
        cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    tables = sorted((tmp_path / "cache" / "track_prior").glob("*.pkl"))
    assert len(tables) == 1  # the training split's
    ckpt = out / "ckpt" / "checkpoint_epoch_1.pth"
    res = run_tool("test.py", common + ["--ckpt", str(ckpt)] + data_path_args(tiny_synth_root),
                   cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert len(sorted((tmp_path / "cache" / "track_prior").glob("*.pkl"))) == 2  # + val
    doc = json.loads((out / "eval" / "epoch_1" / "val" / "metrics.json").read_text())
    assert np.isfinite(doc["methods"]["ev3dod"]["pooled"]["mAPH_L2"])
    res = run_tool("test.py", common + ["--ckpt", str(ckpt)] + data_path_args(tiny_synth_root),
                   cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0 and "track prior read from" in res.stdout + res.stderr


def test_streaming_tracker_gives_the_batch_table_answers(tiny_synth_root):
    from pcdet_ev.datasets.ev_waymo import EvWaymoDataset
    from pcdet_ev.runtime import StreamingDetector
    from pcdet_ev.runtime.replay import read_stream_frame
    from pcdet_ev.training.track_prior import track_prior_table

    torch.manual_seed(0)
    cfg = _prior_cfg(tiny_synth_root)
    ds, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False,
                                workers=0, training=False)  # fmt: skip
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds)
    model.load_params_from_file(str(STAGE1_CKPT))  # a real stage 1: boxes to track
    model.eval()
    ds.track_prior = track_prior_table(model, ds, torch.device("cpu"), show_progress=False)
    last = len(ds.infos) - 1
    assert last >= 1 and ds.track_prior[frame_id_of(ds.infos[last])][:, 7].any()
    stream_ds = EvWaymoDataset(dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES,
                               training=False, include_infos=False)  # fmt: skip
    det = StreamingDetector(model, stream_ds)
    frame = read_stream_frame(ds, 0)
    with pytest.raises(ValueError, match="push_frame: pose"):
        det.push_frame(frame.points, frame.image, frame.t0_us, frame.calib)
    for i in range(last + 1):
        frame = read_stream_frame(ds, i)
        det.push_frame(frame.points, frame.image, frame.t0_us, frame.calib, frame.pose)
        det.push_events(*frame.events)
    batch = load_data_to_gpu(ds.collate_batch([ds[last]]), torch.device("cpu"))
    with torch.no_grad():
        ref, _ = model(batch)
    got = det.query(frame.t0_us + 50_000)
    np.testing.assert_allclose(got["boxes"], ref[0][5]["pred_boxes"][:, :7].numpy(), atol=1e-4)
