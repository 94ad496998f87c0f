"""Latency of the streaming detector, the paper's protocol: batch 1, warm-up first, medians,
synchronised timing on a GPU when there is one; each (config, torch threads) in its own process
so its peak memory is its own.

    python tools/benchmark.py                     # ev3dod and ev3dod_small, threads 1 and 2
    python tools/benchmark.py --cfg_file CFG ... --ckpt CKPT ... --threads 1 2 4 [--data DIR]

Per run: the active step (`push_frame`: voxelisation, stage 1, the head's t-independent part),
the blind step (`query` at a new t: the event grid of [t0, t) from the held events, the event
encoder, the head's t-dependent part, decoding), its event-grid share, a repeated query (the
answer cache), the blind-time rate (1 / blind step) and the peak memory (max RSS of the
process; on CUDA also torch's peak allocation). Frames come from --data (default the config's
DATA_PATH, val split) or, when that has none, a sequence generated for the benchmark.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from pcdet_ev.config import ROOT_DIR
from pcdet_ev.utils.cli import (
    add_debug_argument,
    add_overwrite_argument,
    check_output_file,
    int_at_least,
    repo_path,
    run_cli,
)

DEFAULT_CFGS = ["cfgs/ev_synth_models/ev3dod.yaml", "cfgs/ev_synth_models/ev3dod_small.yaml"]
DEFAULT_CKPTS = [
    "checkpoints/ev_synth_models/ev3dod.pth",
    "checkpoints/ev_synth_models/ev3dod_small.pth",
]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cfg_file", nargs="+", default=DEFAULT_CFGS)
    p.add_argument("--ckpt", nargs="+", default=DEFAULT_CKPTS)
    p.add_argument("--threads", type=int_at_least(1), nargs="+", default=[1, 2])
    p.add_argument("--data", default=None, help="Ev-Waymo-layout data (default: the config's)")
    p.add_argument(
        "--frames", type=int_at_least(1), default=6, help="timed frames (9 queries each)"
    )
    p.add_argument("--warmup", type=int_at_least(0), default=2, help="untimed frames first")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="the device")
    p.add_argument(
        "--out",
        default=None,
        help="also write the results as JSON here (an existing file only if benchmark.py wrote "
        "it, or --overwrite)",
    )
    add_overwrite_argument(p, "--out")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    add_debug_argument(p)
    return p


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(job: Dict[str, Any]) -> Dict[str, Any]:
    """One (config, threads) run in this process -> its figures (module docstring)."""
    import torch

    from pcdet_ev.datasets.events import Events, cumulative_windows, window_voxel_grids
    from pcdet_ev.runtime import StreamingDetector
    from pcdet_ev.runtime.replay import read_stream_frame, recorded_dataset

    torch.set_num_threads(int(job["threads"]))
    device = torch.device(job["device"])
    det = StreamingDetector.from_config(
        job["cfg_file"], job["ckpt"], device=device, logger=logging.getLogger("quiet")
    )
    dataset = recorded_dataset(det, job["data"], "val", logging.getLogger("quiet"))
    n = job["frames"] + job["warmup"]
    picks = np.linspace(0, len(dataset.infos) - 1, n).round().astype(int)
    frames = [read_stream_frame(dataset, int(i)) for i in picks]
    offsets = [k * det.period_us // 10 for k in range(1, 10)]
    active, blind, grid, cached, scratch, boxes = [], [], [], [], [], []
    for f, frame in enumerate(frames):
        stream = StreamingDetector(det.model, det.dataset, device=device)
        _sync(device)
        start = time.perf_counter()
        stream.push_frame(frame.points, frame.image, frame.t0_us, frame.calib, pose=frame.pose)
        _sync(device)
        a_ms = 1e3 * (time.perf_counter() - start)
        stream.push_events(*frame.events)
        b_ms, g_ms = [], []
        for off in offsets:
            _sync(device)
            start = time.perf_counter()
            stream.query(frame.t0_us + off)
            _sync(device)
            b_ms.append(1e3 * (time.perf_counter() - start))
            g_ms.append(stream.timings["grid_ms"])
        start = time.perf_counter()
        stream.query(frame.t0_us + offsets[-1])  # the same t again: the cached answer
        c_ms = 1e3 * (time.perf_counter() - start)
        # the loader's way for comparison: build Events (checks), slice, grid from scratch
        start = time.perf_counter()
        events = Events(*frame.events).validate(*stream.sensor_shape, "bench")
        window_voxel_grids(
            events,
            cumulative_windows(frame.t0_us, det.period_us, [0.5]),
            det.dataset.num_bins,
            *stream.sensor_shape,
        )
        s_ms = 1e3 * (time.perf_counter() - start)
        if f >= job["warmup"]:
            active.append(a_ms)
            blind += b_ms
            grid += g_ms
            cached.append(c_ms)
            scratch.append(s_ms)
            boxes.append(len(stream.state["preds0"][0]["pred_boxes"]))
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = {
        "cfg": Path(job["cfg_file"]).stem,
        "threads": int(job["threads"]),
        "device": str(device),
        "frames": len(active),
        "boxes_median": float(np.median(boxes)),
        "events_per_interval_median": float(np.median([len(f.events[2]) for f in frames])),
        "active_ms": float(np.median(active)),
        "blind_ms": float(np.median(blind)),
        "blind_ms_p90": float(np.percentile(blind, 90)),
        "grid_ms": float(np.median(grid)),
        "grid_from_scratch_ms": float(np.median(scratch)),
        "cached_query_ms": float(np.median(cached)),
        "blind_hz": 1e3 / float(np.median(blind)),
        "blind_over_active": float(np.median(blind)) / float(np.median(active)),
        "peak_rss_mb": rss_kb / 1024.0,
    }
    if device.type == "cuda":
        out["peak_cuda_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
    return out


def _data_root(args, cfg_file: Path) -> Path:
    """--data, else the config's DATA_PATH when it has a val split, else a generated sequence."""
    if args.data:
        return repo_path(args.data)
    from pcdet_ev.config import load_config

    root = Path(load_config(cfg_file).DATA_CONFIG.DATA_PATH)
    root = root if root.is_absolute() else ROOT_DIR / root
    if (root / "ImageSets" / "val_sample.txt").is_file():
        return root
    from pcdet_ev.datasets.synthetic.writer import write_dataset

    gen = Path(tempfile.mkdtemp(prefix="pcdet_ev_bench_")) / "data"
    logging.info("no val data in %s: generating a benchmark sequence in %s", root, gen)
    write_dataset(
        str(gen), 1, frames=args.frames + args.warmup + 1, seed=7, workers=1, val=1, progress=False
    )
    return gen


def _is_results_json(text: str) -> bool:
    """Whether `text` is a --out file of this tool (a JSON list of result rows)."""
    try:
        rows = json.loads(text)
    except ValueError:
        return False
    return isinstance(rows, list) and all(
        isinstance(r, dict) and {"cfg", "blind_hz"} <= set(r) for r in rows
    )


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    if args.child:
        print("RESULT " + json.dumps(measure(json.loads(args.child))))
        return 0
    if len(args.cfg_file) != len(args.ckpt):
        raise ValueError(f"--ckpt: expected one per --cfg_file ({len(args.cfg_file)})")
    if args.out:  # checked before the timing runs: a file benchmark.py did not write stays
        check_output_file(args.out, _is_results_json, args.overwrite, "tools/benchmark.py")
    import torch

    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    results = []
    for cfg_file, ckpt in zip(args.cfg_file, args.ckpt):
        cfg_path, ckpt_path = repo_path(cfg_file), repo_path(ckpt)
        for path, flag in ((cfg_path, "--cfg_file"), (ckpt_path, "--ckpt")):
            if not path.is_file():
                raise FileNotFoundError(f"{flag} {path}: not found")
        data = _data_root(args, cfg_path)
        for threads in args.threads:
            job = {
                "cfg_file": str(cfg_path),
                "ckpt": str(ckpt_path),
                "threads": threads,
                "data": str(data),
                "frames": args.frames,
                "warmup": args.warmup,
                "device": device,
            }
            logging.info("benchmarking %s, %d thread(s) on %s", cfg_path.stem, threads, device)
            env = dict(os.environ, OMP_NUM_THREADS=str(threads))
            proc = subprocess.run(
                [sys.executable, __file__, "--child", json.dumps(job)],
                capture_output=True,
                text=True,
                env=env,
            )
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            err = proc.stderr.strip().splitlines()
            if proc.returncode == 2 and err and err[-1].startswith("error: "):
                # a user error of the child (a bad checkpoint, data, ...): one line, as here
                raise ValueError(f"benchmark of {cfg_path.stem}: {err[-1][len('error: ') :]}")
            if proc.returncode != 0 or not lines:
                raise RuntimeError(f"benchmark of {cfg_path.stem} failed:\n{proc.stderr[-3000:]}")
            results.append(json.loads(lines[-1][len("RESULT ") :]))
    print(
        f"# tools/benchmark.py on {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, torch {torch.__version__}, device {device}"
    )
    print(
        "| config | threads | active ms | blind ms (p90) | grid ms | grid from scratch ms | "
        "cached query ms | blind Hz | blind / active | peak RSS MB | boxes |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        print(
            f"| {r['cfg']} | {r['threads']} | {r['active_ms']:.1f} | {r['blind_ms']:.1f} "
            f"({r['blind_ms_p90']:.1f}) | {r['grid_ms']:.2f} | {r['grid_from_scratch_ms']:.2f} "
            f"| {r['cached_query_ms']:.3f} | {r['blind_hz']:.1f} | {r['blind_over_active']:.3f} "
            f"| {r['peak_rss_mb']:.0f} | {r['boxes_median']:.0f} |"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
