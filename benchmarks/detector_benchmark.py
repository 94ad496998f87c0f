"""Stage-1 detector speed: one active step (batch 1, eval, torch.no_grad) and one training
iteration (the config's batch size), medians after a warm-up, at 1 and 2 torch threads, with
the process's peak resident memory.

    python benchmarks/detector_benchmark.py --cfg_file cfgs/ev_synth_models/stage1_rcnn.yaml \\
        [--ckpt checkpoints/stage1_rcnn.pth] [--data data/ev_synth] [--iters 10]

The active step is what the streaming detector runs once per LiDAR frame: collate + move to the
device + forward + post-processing; data loading (file reads, voxelization) is timed apart.
"""

from __future__ import annotations

import argparse
import platform
import resource
import statistics
import sys
import time
from typing import Callable, List

import torch

from pcdet_ev.config import load_config
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.models import build_network, load_data_to_gpu


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(fn: Callable[[], None], warmup: int, iters: int) -> List[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(iters):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        out.append(time.perf_counter() - start)
    return out


def main(argv: List[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cfg_file", required=True)
    parser.add_argument("--ckpt", default=None)
    parser.add_argument("--data", default=None, help="DATA_CONFIG.DATA_PATH override")
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--skip_train", action="store_true")
    args = parser.parse_args(argv)
    cfg = load_config(args.cfg_file, ["DATA_CONFIG.DATA_PATH", args.data] if args.data else None)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}, {device}")
    test_set, _, _ = build_dataloader(
        cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0, training=False
    )
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), test_set).to(device)
    if args.ckpt:
        model.load_params_from_file(args.ckpt, to_cpu=True)
    n_params = sum(p.numel() for p in model.parameters())
    print(f"{cfg.MODEL.NAME} {args.cfg_file}: {n_params / 1e6:.2f} M parameters")
    samples = [test_set[i] for i in range(min(len(test_set), args.iters + 3))]
    load = timed(lambda: test_set[0], 1, 5)
    print(f"  sample load (read, voxelize)         {statistics.median(load) * 1e3:8.1f} ms median")
    for threads in args.threads:
        torch.set_num_threads(threads)
        model.eval()
        counter = iter(range(10**9))

        def active_step(k=counter) -> None:
            batch = test_set.collate_batch([samples[next(k) % len(samples)]])
            load_data_to_gpu(batch, device)
            with torch.no_grad():
                model(batch)

        times = timed(active_step, 3, args.iters)
        print(
            f"  active step, batch 1, {threads} thread(s)     "
            f"{statistics.median(times) * 1e3:8.1f} ms median (min {min(times) * 1e3:.1f}), "
            f"target <= 500 ms; peak RSS {peak_rss_mb():.0f} MB"
        )
    if args.skip_train:
        return
    bs = int(cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU)
    train_set, train_loader, _ = build_dataloader(
        cfg.DATA_CONFIG, cfg.CLASS_NAMES, bs, False, workers=0, training=True
    )
    batches = []
    for batch in train_loader:
        batches.append(batch)
        if len(batches) == 4:
            break
    optim = torch.optim.AdamW(model.parameters(), lr=1e-4)
    model.train()
    for threads in args.threads:
        torch.set_num_threads(threads)
        counter = iter(range(10**9))

        def train_step(j=counter) -> None:
            batch = dict(batches[next(j) % len(batches)])
            load_data_to_gpu(batch, device)
            optim.zero_grad()
            ret, _, _ = model(batch)
            ret["loss"].backward()
            optim.step()

        times = timed(train_step, 2, max(args.iters // 2, 3))
        print(
            f"  train iteration, batch {bs}, {threads} thread(s)  "
            f"{statistics.median(times):8.2f} s median (min {min(times):.2f}); "
            f"peak RSS {peak_rss_mb():.0f} MB"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
