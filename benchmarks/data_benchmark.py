"""Data pipeline figures: synthetic dataset generation time, and the time to load a training
batch of 4 samples with all ten blind times (augmentation, event grids, voxelization, collate).

    python benchmarks/data_benchmark.py                       # small dataset in a temp folder
    python benchmarks/data_benchmark.py --data data/ev_synth  # an existing dataset: loading only
    python benchmarks/data_benchmark.py --out data/ev_synth --sequences 64 --val 16 --frames 20
                                                              # the default dataset, timed
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import statistics
import sys
import tempfile
import time
from typing import List, Optional

import numpy as np
import torch

from pcdet_ev.config import load_config
from pcdet_ev.datasets import DatasetTemplate, EvWaymoDataset
from pcdet_ev.datasets.dataset import REPO_ROOT
from pcdet_ev.datasets.synthetic.__main__ import main as generate_main

DEFAULT_SEQUENCES, DEFAULT_FRAMES = 64, 20  # cfgs/dataset_configs/ev_synth_dataset.yaml


def time_generation(args: argparse.Namespace, out: str) -> float:
    """Writes the dataset with the generator's CLI; returns the wall time in seconds."""
    argv = ["--out", out, "--sequences", str(args.sequences), "--frames", str(args.frames)]
    argv += ["--seed", str(args.seed), "--workers", str(args.workers)]
    if args.val is not None:
        argv += ["--val", str(args.val)]
    if args.quick:
        argv += ["--height", "60", "--width", "80"]
    start = time.perf_counter()
    generate_main(argv + ["--quiet"])
    return time.perf_counter() - start


def time_batches(root: str, batches: int, batch_size: int) -> List[float]:
    """Seconds per training batch (ds[i] for batch_size samples + collate_batch)."""
    cfg = load_config(REPO_ROOT / "cfgs/dataset_configs/ev_synth_dataset.yaml")
    cfg.DATA_PATH = root
    logger = logging.getLogger("data_benchmark")
    ds = EvWaymoDataset(dataset_cfg=cfg, class_names=cfg.CLASS_NAMES, training=True, logger=logger)
    rng = np.random.default_rng(0)
    order = rng.permutation(len(ds))
    DatasetTemplate.collate_batch([ds[int(i)] for i in order[:batch_size]])  # warm-up (JIT)
    times = []
    for b in range(batches):
        idx = order[(b * batch_size) % len(ds) :][:batch_size]
        if len(idx) < batch_size:
            idx = order[:batch_size]
        start = time.perf_counter()
        batch = DatasetTemplate.collate_batch([ds[int(i)] for i in idx])
        times.append(time.perf_counter() - start)
    t, _, h, w = batch["event_voxels"].shape[1:]
    print(
        f"  batch: {batch['batch_size']} samples x {t} blind times, event_voxels {h}x{w}, "
        f"{batch['voxels'].shape[0]} voxels, {len(ds)} training samples"
    )
    return times


def main(argv: Optional[List[str]] = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", help="an existing dataset root: time loading only")
    p.add_argument("--out", help="generate into this folder (default: a temp folder)")
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--val", type=int, default=None)
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batches", type=int, default=15, help="timed batches")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--quick", action="store_true", help="tiny images, 2 batches (smoke test)")
    args = p.parse_args(argv)
    if args.quick:
        args.sequences, args.frames, args.batches, args.val = 2, 3, 2, 1
    torch.set_num_threads(1)  # what a DataLoader worker gets
    print(
        f"pcdet_ev data benchmark | {platform.machine()} | {os.cpu_count()} cores | "
        f"python {platform.python_version()} | torch {torch.__version__}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data
        if root is None:
            root = args.out or tmp
            seconds = time_generation(args, root)
            per = seconds / (args.sequences * args.frames)
            print("[generation]")
            print(
                f"  {args.sequences} sequences x {args.frames} frames on {args.workers} workers: "
                f"{seconds:.1f} s ({per * 1000:.0f} ms of wall time per frame)"
            )
            if args.quick:
                pass  # tiny images: no extrapolation
            elif (args.sequences, args.frames) != (DEFAULT_SEQUENCES, DEFAULT_FRAMES):
                est = per * DEFAULT_SEQUENCES * DEFAULT_FRAMES
                print(
                    f"  extrapolated to the default dataset ({DEFAULT_SEQUENCES} x "
                    f"{DEFAULT_FRAMES}): {est / 60:.1f} min (target <= 15 min)"
                )
            else:
                print(f"  default dataset: {seconds / 60:.1f} min (target <= 15 min)")
        print("[loading]")
        times = time_batches(root, args.batches, args.batch_size)
        print(
            f"  training batch: median {statistics.median(times):.3f} s, min {min(times):.3f}, "
            f"max {max(times):.3f} over {len(times)} batches (target <= 0.5 s)"
        )


if __name__ == "__main__":
    sys.exit(main())
