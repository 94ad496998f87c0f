"""Ev-3DOD speed: the active step against a blind-time step (batch 1, eval, medians after a
warm-up, torch threads 1 and 2), for each config given, side by side in one run.

    python benchmarks/ev3dod_benchmark.py --cfg_file cfgs/ev_synth_models/ev3dod.yaml \\
        cfgs/ev_synth_models/ev3dod_small.yaml [--ckpt CKPT ...] [--iters 20] [--t 0.5]

- active step: collate + stage 1 (B0, p0, V0) + the V3D-EF head's t-independent part (RoI grid
  points, ball queries, V0 pooling): what runs once per LiDAR frame;
- blind step: the event voxel grid of [0, t) ([-HISTORY, t) with DATA_CONFIG.EVENTS.HISTORY)
  from the raw events (numba), the event encoder and the head's t-dependent part for one t,
  with the boxes decoded: what runs per query.
A MOTION_PRIOR head or a TRACK_FUSION model reads its track prior table (built once and cached
under output/cache/track_prior, as tools/test.py does); the live tracker's own update (about
20 ms per active frame, docs/BENCHMARKS.md) is not in these figures.
The issue's bars: blind step <= 10 % of the active step; Small >= 100 Hz blind-time steps.
"""

from __future__ import annotations

import argparse
import platform
import resource
import statistics
import sys
from pathlib import Path
from typing import List

import numpy as np
import torch

from pcdet_ev.config import ROOT_DIR, load_config
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.models import build_network, load_data_to_gpu
from pcdet_ev.ops.event_voxel import events_to_voxel_grid
from pcdet_ev.training.track_prior import attach_track_prior

sys.path.insert(0, str(Path(__file__).resolve().parent))
from detector_benchmark import timed  # noqa: E402  (the same warm-up + synchronised timer)


def bench_config(cfg_file: str, ckpt: str, args: argparse.Namespace, device: torch.device):
    cfg = load_config(cfg_file, ["DATA_CONFIG.DATA_PATH", args.data] if args.data else None)
    cfg.DATA_CONFIG.EVENTS.OUTPUT = ["events"]  # raw events: the grid is part of the step
    cfg.DATA_CONFIG.BLIND_TIMES.test = [args.t]
    test_set, _, _ = build_dataloader(
        cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0, training=False
    )
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), test_set).to(device).eval()
    if ckpt:
        model.load_params_from_file(ckpt, to_cpu=True)
    attach_track_prior(model, test_set, device, cache_dir=ROOT_DIR / "output" / "cache" /
                       "track_prior", show_progress=False)  # fmt: skip
    samples = [test_set[i] for i in range(0, min(len(test_set), 20 * 5), 20)]
    bins = int(cfg.DATA_CONFIG.EVENTS.NUM_BINS)
    period = float(cfg.DATA_CONFIG.EVENTS.get("PERIOD_US", 100000))
    # the events' t count from the window start, HISTORY periods before the active frame
    history = float(cfg.DATA_CONFIG.EVENTS.get("HISTORY", 0.0))
    n_params = sum(p.numel() for p in model.parameters())
    print(f"{cfg_file}: {n_params / 1e6:.2f} M parameters, event encoder "
          f"{cfg.MODEL.EVENT_BACKBONE.NAME}")  # fmt: skip
    rows = {}
    for threads in args.threads:
        torch.set_num_threads(threads)
        states, batches = [], []
        for sample in samples:
            batch = load_data_to_gpu(test_set.collate_batch([sample]), device)
            batches.append(batch)
            states.append(model.active_step(dict(batch)))
        counter = iter(range(10**9))

        def active(k=counter) -> None:
            batch = test_set.collate_batch([samples[next(k) % len(samples)]])
            load_data_to_gpu(batch, device)
            model.active_step(batch)

        def blind(k=counter, batches=batches, states=states) -> None:
            i = next(k) % len(samples)
            batch, state = batches[i], states[i]
            ev = batch["events"].cpu().numpy()
            h, w = batch["images"].shape[2], batch["images"].shape[3]
            t1 = (history + args.t) * period
            grid = events_to_voxel_grid(ev[:, 1].astype(np.int64), ev[:, 2].astype(np.int64),
                                        ev[:, 3], ev[:, 4], bins, h, w, True, 0.0, t1)  # fmt: skip
            voxels = torch.from_numpy(grid).to(device)[None, None]
            model.blind_step(state, voxels, args.t)

        act = timed(active, 2, args.iters)
        bl = timed(blind, 3, args.iters * 3)
        boxes = statistics.median(len(s["preds0"][0]["pred_boxes"]) for s in states)
        rows[threads] = (statistics.median(act), statistics.median(bl))
        print(
            f"  {threads} thread(s): active step {rows[threads][0] * 1e3:7.1f} ms, blind step "
            f"{rows[threads][1] * 1e3:6.1f} ms ({1 / rows[threads][1]:5.1f} Hz) = "
            f"{rows[threads][1] / rows[threads][0] * 100:4.1f} % of active "
            f"(median {boxes:.0f} boxes, {len(samples)} val frames, t = {args.t}); peak RSS "
            f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB"
        )
    return rows


def main(argv: List[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cfg_file", nargs="+", required=True)
    parser.add_argument("--ckpt", nargs="*", default=[], help="one per --cfg_file (optional)")
    parser.add_argument("--data", default=None, help="DATA_CONFIG.DATA_PATH override")
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--t", type=float, default=0.5, help="blind time of the timed window")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args(argv)
    if args.ckpt and len(args.ckpt) != len(args.cfg_file):
        parser.error("--ckpt: give one checkpoint per --cfg_file")
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}, {device}")
    for i, cfg_file in enumerate(args.cfg_file):
        bench_config(cfg_file, args.ckpt[i] if args.ckpt else None, args, device)


if __name__ == "__main__":
    main(sys.argv[1:])
