"""torch.distributed on the CPU (gloo): DDP gradients, the samplers, and train.py under torchrun."""

from __future__ import annotations

import os
import pickle
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from pcdet_ev.config import ROOT_DIR, cfg_from_list, cfg_from_yaml_file
from pcdet_ev.datasets import DatasetTemplate, build_dataloader
from pcdet_ev.datasets.dataloader import DistributedEvalSampler, TrainingSampler
from pcdet_ev.models import build_network, load_data_to_gpu

CFG = ROOT_DIR / "cfgs" / "ev_synth_models" / "centerpoint_voxel.yaml"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cfg(root: Path):
    cfg = cfg_from_yaml_file(CFG)
    cfg_from_list(["DATA_CONFIG.DATA_PATH", str(root)], cfg)
    return cfg


def _model_and_samples(root: Path):
    cfg = _cfg(root)
    dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0)
    torch.manual_seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    model.train()
    # BatchNorm in eval mode: per-rank batch statistics would differ from one process's by
    # design; with running statistics the per-sample gradients are the same computation.
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
    return model, [dataset[0], dataset[1]]


def _grads(model: torch.nn.Module, batch: dict) -> dict:
    model.zero_grad()
    batch = load_data_to_gpu(DatasetTemplate.collate_batch(batch), "cpu")
    ret, _, _ = model(batch)
    ret["loss"].backward()
    return {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}


def _ddp_worker(rank: int, world: int, port: int, root: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    model, samples = _model_and_samples(Path(root))
    ddp = torch.nn.parallel.DistributedDataParallel(model)
    ddp.zero_grad()
    batch = load_data_to_gpu(DatasetTemplate.collate_batch([samples[rank]]), "cpu")
    ret, _, _ = ddp(batch)
    ret["loss"].backward()
    if rank == 0:
        grads = {
            n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None
        }
        torch.save(grads, out)
    torch.distributed.destroy_process_group()


def test_ddp_gradients_are_the_mean_of_the_per_rank_gradients(tiny_synth_root, tmp_path):
    out = tmp_path / "ddp_grads.pt"
    port = _free_port()
    mp.start_processes(
        _ddp_worker,
        args=(2, port, str(tiny_synth_root), str(out)),
        nprocs=2,
        join=True,
        start_method="spawn",
    )
    ddp = torch.load(out)
    torch.set_num_threads(1)
    model, samples = _model_and_samples(tiny_synth_root)
    g0 = _grads(model, [samples[0]])
    g1 = _grads(model, [samples[1]])
    assert set(ddp) == set(g0)
    for name, grad in ddp.items():
        expected = (g0[name] + g1[name]) / 2
        torch.testing.assert_close(grad, expected, rtol=1e-4, atol=1e-6, msg=name)
    # the all-reduce really mixed in rank 1's gradients: rank 0's own differ by far more
    diff = sum(float((ddp[n] - g0[n]).square().sum()) for n in ddp)
    assert diff > 1e-4 * sum(float(g.square().sum()) for g in g0.values())


def test_training_sampler_splits_the_epoch_across_ranks_and_resumes():
    whole = list(TrainingSampler(10, seed=3))
    assert sorted(whole) == list(range(10))
    ranks = [TrainingSampler(10, seed=3, num_replicas=2, rank=r) for r in range(2)]
    parts = [list(s) for s in ranks]
    assert sorted(parts[0] + parts[1]) == sorted(whole) and len(parts[0]) == len(parts[1]) == 5
    s = TrainingSampler(10, seed=3)
    s.set_epoch(1)
    epoch1 = list(s)
    assert epoch1 != whole and sorted(epoch1) == list(range(10))
    s.set_epoch(1, start=4)
    assert list(s) == epoch1[4:] and len(s) == 6
    padded = [list(DistributedEvalSampler(5, 2, r)) for r in range(2)]
    assert padded == [[0, 2, 4], [1, 3, 0]]


@pytest.mark.skipif(sys.platform != "linux", reason="torchrun with gloo is tested on linux")
def test_train_py_under_torchrun_two_processes(tiny_synth_root, tmp_path):
    out = tmp_path / "exp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        str(_free_port()),
        str(ROOT_DIR / "tools" / "train.py"),
        "--launcher",
        "pytorch",
        "--cfg_file",
        str(CFG),
        "--batch_size",
        "2",
        "--workers",
        "0",
        "--epochs",
        "1",
        "--output_dir",
        str(out),
        "--no_progress",
        "--threads",
        "1",
        "--oracle_cache",
        str(tmp_path / "oracle_cache"),  # not the repo's output/cache
        "--set",
        "DATA_CONFIG.DATA_PATH",
        str(tiny_synth_root),
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run(
        cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env, check=False
    )
    assert res.returncode == 0, res.stderr[-4000:]
    state = torch.load(
        out / "ckpt" / "checkpoint_epoch_1.pth", map_location="cpu", weights_only=False
    )
    assert state["it"] == 3  # 6 samples, 2 ranks x 1 per iteration
    log = sorted(out.glob("log_train_*.txt"))[-1].read_text()
    assert "processes: 2 (DDP gloo)" in log
    metrics = out / "eval" / "eval_with_train" / "epoch_1" / "val" / "metrics.json"
    with open(metrics.parent / "result.pkl", "rb") as f:
        preds = pickle.load(f)
    # 3 val frames split over 2 ranks (one padded repeat), gathered and de-duplicated
    assert sorted(p["frame_id"] for p in preds) == sorted({p["frame_id"] for p in preds})
    assert len(preds) == 3
