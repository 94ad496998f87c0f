"""tools/train.py and tools/test.py end to end on a tiny synthetic dataset, as a user runs them
(subprocesses started from another working directory): train, checkpoint, resume, evaluate."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Callable

import pytest
import torch
from helpers import (
    TrainedRun,
    data_path_args,
    oracle_cache_use,
    run_tool,
    tiny_tool_args,
    train_once_per_config,
)

from pcdet_ev.config import ROOT_DIR

SYNTH_MODELS = ROOT_DIR / "cfgs" / "ev_synth_models"
STAGE1_CONFIGS = sorted(SYNTH_MODELS.glob("centerpoint*.yaml"))
STAGE1_CONFIGS += sorted(SYNTH_MODELS.glob("stage1*rcnn*.yaml"))
# One config per tool chain: a one-stage detector (the default) and the two-stage one with its
# RoI head and image encoder. The other stage-1 configs go through the same train.py / test.py
# code; test_each_stage1_config_builds_trains_and_predicts builds each of them.
TOOL_CHAIN_CONFIGS = [SYNTH_MODELS / "centerpoint_res.yaml", SYNTH_MODELS / "stage1_rcnn.yaml"]
CENTERPOINT_RES = SYNTH_MODELS / "centerpoint_res.yaml"
CENTERPOINT_VOXEL = SYNTH_MODELS / "centerpoint_voxel.yaml"


@pytest.fixture(scope="module")
def stage1_training(
    tiny_synth_root, oracle_cache, tmp_path_factory
) -> Callable[[Path], TrainedRun]:
    """One epoch of train.py per tool-chain config, with its end-of-training evaluation: the
    per-chain test checks it and runs test.py on its checkpoint; the resume test continues
    centerpoint_res's from a copy of its ckpt/ (one training less)."""
    return train_once_per_config(
        tmp_path_factory, tiny_synth_root, ["--epochs", "1", "--oracle_cache", str(oracle_cache)]
    )


@pytest.mark.parametrize("cfg", TOOL_CHAIN_CONFIGS, ids=lambda p: p.stem)
def test_train_then_test_each_stage1_chain(
    cfg, stage1_training, tiny_synth_root, oracle_cache, tmp_path
):
    out, res = stage1_training(cfg)
    assert res.returncode == 0, res.stderr[-3000:]
    ckpt = out / "ckpt" / "checkpoint_epoch_1.pth"
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert set(state) >= {"epoch", "it", "model_state", "optimizer_state", "version"}
    assert state["epoch"] == 1 and state["it"] == 3  # 6 train samples / batch 2
    assert list(out.glob("log_train_*.txt")) and (out / "tensorboard" / "scalars.csv").is_file()
    assert (out / f"{cfg.stem}.yaml").is_file()
    metrics = out / "eval" / "eval_with_train" / "epoch_1" / "val" / "metrics.json"
    doc = json.loads(metrics.read_text())
    # the tiny dataset has oracle/ sensors, so the oracle_sensor row is there too
    assert set(doc["methods"]) == {
        "online_hold",
        "online_const_velocity",
        "online_kalman",
        "online_kalman_motion",
        "offline_box_interp",
        "oracle_sensor",
    }
    assert "mAPH_L2" in doc["meta"]["active_time"]

    res = run_tool(
        "test.py",
        tiny_tool_args(cfg, tiny_synth_root, out)
        + ["--ckpt", str(ckpt), "--oracle_cache", str(oracle_cache)]
        + data_path_args(tiny_synth_root),
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    eval_dir = out / "eval" / "epoch_1" / "val"
    for name in ("result.pkl", "metrics.json", "table.md"):
        assert (eval_dir / name).is_file(), name
    assert list((eval_dir / "plots").glob("*.png"))
    with open(eval_dir / "result.pkl", "rb") as f:
        preds = pickle.load(f)
    assert len(preds) == 3 and all(p["time_index"] == 0 for p in preds)  # 1 val seq x 3 frames
    # the same weights give the same numbers in train.py's evaluation and test.py's
    test_doc = json.loads((eval_dir / "metrics.json").read_text())
    assert test_doc["meta"]["active_time"] == doc["meta"]["active_time"]
    # ... and the same cache key: test.py read the oracle_sensor train.py's evaluation cached
    how, cached = oracle_cache_use(out)
    assert how == "read from" and cached.parent == oracle_cache, (how, cached)
    assert set(test_doc["methods"]) == set(doc["methods"])


@pytest.mark.parametrize("cfg", STAGE1_CONFIGS, ids=lambda p: p.stem)
def test_each_stage1_config_builds_trains_and_predicts(cfg, tiny_synth_root):
    """Every shipped stage-1 config on its own dataset section: the network builds, one
    training step reaches every trainable parameter, an eval forward gives 7-DoF boxes (the
    tool chain around it is test_train_then_test_each_stage1_chain's)."""
    from pcdet_ev.config import load_config
    from pcdet_ev.datasets import build_dataloader
    from pcdet_ev.models import build_network, load_data_to_gpu

    config = load_config(cfg, ["DATA_CONFIG.DATA_PATH", str(tiny_synth_root)])
    torch.manual_seed(0)
    batches = {}
    for training in (True, False):
        ds, loader, _ = build_dataloader(
            config.DATA_CONFIG, config.CLASS_NAMES, 1, False, workers=0, training=training, seed=0
        )
        batches[training] = load_data_to_gpu(next(iter(loader)), "cpu")
    model = build_network(config.MODEL, len(config.CLASS_NAMES), ds).train()
    ret, _, _ = model(batches[True])
    ret["loss"].backward()
    assert torch.isfinite(ret["loss"])
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing
    with torch.no_grad():
        preds, _ = model.eval()(batches[False])
    assert preds[0]["pred_boxes"].shape[1] == 7


def test_resume_continues_where_training_stopped(stage1_training, tiny_synth_root, tmp_path):
    first = stage1_training(CENTERPOINT_RES)  # epoch 1, as train.py left it
    assert first.result.returncode == 0, first.result.stderr[-3000:]
    out = tmp_path / "exp"
    shutil.copytree(first.out / "ckpt", out / "ckpt")
    base = tiny_tool_args(CENTERPOINT_RES, tiny_synth_root, out)
    base += ["--skip_eval", "--fix_random_seed"]
    res = run_tool("train.py", base + ["--epochs", "2"] + data_path_args(tiny_synth_root), tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    log = sorted(out.glob("log_train_*.txt"))[-1].read_text()
    assert "resumed from" in log and "epoch 1, iteration 3" in log
    state = torch.load(
        out / "ckpt" / "checkpoint_epoch_2.pth", map_location="cpu", weights_only=False
    )
    assert state["epoch"] == 2 and state["it"] == 6


def test_tools_print_one_error_line(tmp_path):
    res = run_tool("train.py", ["--cfg_file", str(tmp_path / "missing.yaml")], tmp_path)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "missing.yaml" in res.stderr, res.stderr
    res = run_tool(
        "test.py",
        [
            "--cfg_file",
            str(STAGE1_CONFIGS[0]),
            "--ckpt",
            str(tmp_path / "none.pth"),
            "--set",
            "DATA_CONFIG.DATA_PATH",
            str(tmp_path),
        ],
        tmp_path,
    )
    last = res.stderr.strip().splitlines()[-1]
    assert res.returncode == 2 and last.startswith("error:") and "split file" in last, last


def test_seeded_training_losses_repeat_exactly(tiny_synth_root):
    """Two runs from the same seed give identical losses (the loss-regression guard)."""
    from pcdet_ev.config import cfg_from_list, cfg_from_yaml_file
    from pcdet_ev.datasets import build_dataloader
    from pcdet_ev.models import build_network, load_data_to_gpu
    from pcdet_ev.training.optimization import build_optimizer
    from pcdet_ev.utils.common_utils import set_random_seed

    torch.set_num_threads(1)
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "ev_synth_models" / "stage1_rcnn.yaml")
    cfg_from_list(["DATA_CONFIG.DATA_PATH", str(tiny_synth_root)], cfg)

    def run() -> list:
        set_random_seed(666)
        dataset, loader, sampler = build_dataloader(
            cfg.DATA_CONFIG, cfg.CLASS_NAMES, 2, False, workers=0
        )
        model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
        optimizer = build_optimizer(model, cfg.OPTIMIZATION)
        model.train()
        losses = []
        sampler.set_epoch(0)
        for batch in loader:
            load_data_to_gpu(batch, "cpu")
            optimizer.zero_grad()
            ret, tb, _ = model(batch)
            ret["loss"].backward()
            optimizer.step()
            losses.append((float(ret["loss"].detach()), tb["rcnn_loss_cls"]))
        return losses

    first, second = run(), run()
    assert len(first) == 3
    assert first == second
    assert first[0] != first[1]  # the optimizer really stepped


def test_killed_run_resumes_from_its_last_checkpoint(tiny_synth_root, tmp_path):
    """kill -9 mid-epoch, restart: training continues at the batch the newest readable
    checkpoint stopped after, and ends where an uninterrupted run ends."""
    import signal
    import time

    out = tmp_path / "exp"
    args = [
        "--cfg_file",
        str(CENTERPOINT_VOXEL),
        "--batch_size",
        "1",
        "--workers",
        "0",
        "--output_dir",
        str(out),
        "--no_progress",
        "--threads",
        "1",
        "--epochs",
        "2",
        "--skip_eval",
        "--ckpt_save_time_interval",
        "0",
    ] + data_path_args(tiny_synth_root)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, str(ROOT_DIR / "tools" / "train.py"), *args],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    latest = out / "ckpt" / "latest_model.pth"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if latest.exists() and torch.load(latest, weights_only=False)["it"] >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "training ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # a torn file left by some other crash must be skipped, never read as a checkpoint
    (out / "ckpt" / "checkpoint_epoch_7.pth").write_bytes(b"PK\x03\x04 truncated")
    killed_at = torch.load(latest, weights_only=False)
    assert 0 < killed_at["iter_in_epoch"] < 6 or killed_at["epoch"] == 1
    res = run_tool("train.py", args, tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    log = sorted(out.glob("log_train_*.txt"))[-1].read_text()
    assert "resumed from" in log and "latest_model.pth" in log
    assert "skipping" in log and "checkpoint_epoch_7.pth" in log
    final = torch.load(out / "ckpt" / "checkpoint_epoch_2.pth", weights_only=False)
    assert final["it"] == 12  # 6 samples x 2 epochs, none repeated or skipped


def test_ctrl_c_saves_and_the_resumed_run_is_bit_identical(tiny_synth_root, tmp_path):
    """Ctrl-C mid-epoch: one line saying where it stopped and what was saved; the restarted run
    ends with exactly the weights of an uninterrupted run (the RoI head's sampling draws from
    the generators, so they must be restored too)."""
    import signal
    import time

    def args(out):
        return [
            "--cfg_file", str(SYNTH_MODELS / "stage1_rcnn.yaml"), "--batch_size", "2",
            "--workers", "0", "--output_dir", str(out), "--no_progress", "--threads", "1",
            "--epochs", "2", "--skip_eval", "--fix_random_seed",
            "--ckpt_save_time_interval", "0",
        ] + data_path_args(tiny_synth_root)  # fmt: skip

    env = dict(os.environ, OMP_NUM_THREADS="1")
    ref = run_tool("train.py", args(tmp_path / "ref"), tmp_path)
    assert ref.returncode == 0, ref.stderr[-3000:]
    out = tmp_path / "cut"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT_DIR / "tools" / "train.py"), *args(out)],
        cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    latest = out / "ckpt" / "latest_model.pth"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if latest.exists() and torch.load(latest, weights_only=False)["it"] >= 4:
            break  # epoch 2, one batch in
        time.sleep(0.05)
    assert proc.poll() is None, "training ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    last = err.strip().splitlines()[-1]
    assert proc.returncode == 2 and "Traceback" not in err, err[-2000:]
    assert last.startswith("error: interrupted in epoch 2 after ") and "latest_model.pth" in last
    assert "run the same command again to resume" in last
    res = run_tool("train.py", args(out), tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    a = torch.load(tmp_path / "ref" / "ckpt" / "checkpoint_epoch_2.pth", weights_only=False)
    b = torch.load(out / "ckpt" / "checkpoint_epoch_2.pth", weights_only=False)
    assert a["it"] == b["it"] == 6
    differ = [
        k for k in a["model_state"] if not torch.equal(a["model_state"][k], b["model_state"][k])
    ]
    assert differ == []


def test_a_checkpoints_generators_restore_what_they_would_have_drawn(tmp_path):
    import random

    import numpy as np

    from pcdet_ev.training.checkpoint import (
        checkpoint_state,
        read_checkpoint,
        restore_rng_state,
        save_checkpoint,
    )

    torch.manual_seed(3), np.random.seed(4), random.seed(5)
    np.random.randn(), random.gauss(0, 1)  # a cached Gaussian in both
    path = save_checkpoint(checkpoint_state(torch.nn.Linear(2, 2), None, 1, 3), tmp_path / "c")

    def draw():
        return (torch.rand(4).tolist(), np.random.rand(3).tolist(), np.random.randn(),
                random.random(), random.gauss(0, 1))  # fmt: skip

    expected = draw()
    torch.manual_seed(0), np.random.seed(0), random.seed(0)
    assert restore_rng_state(read_checkpoint(path)["rng_state"])
    assert draw() == expected
    assert restore_rng_state(None) is False  # an older checkpoint: nothing changes
