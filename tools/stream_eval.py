"""Latency-aware evaluation: replay a dataset in (simulated) real time and score, at each label
time, the latest answer that was available then (streaming AP, Li, Wang and Ramanan 2020).

    python tools/stream_eval.py --cfg_file cfgs/ev_synth_models/ev3dod.yaml \\
        cfgs/ev_synth_models/ev3dod_small.yaml --ckpt checkpoints/ev_synth_models/ev3dod.pth \\
        checkpoints/ev_synth_models/ev3dod_small.pth [--data DIR] [--speedup 1] [--threads 2]

Each config is streamed with `--queries_per_frame` blind queries between active steps; the
baselines `online_hold` and `online_const_velocity` are streamed once, from the first config's
stage 1 (the shipped models share it). The schedule and the scoring are those of
`pcdet_ev.runtime.stream_eval`. Writes stream_table.md and stream_metrics.json to --out_dir.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections import OrderedDict
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch

from pcdet_ev.config import ROOT_DIR
from pcdet_ev.utils.cli import add_debug_argument, add_overwrite_argument, repo_path, run_cli

LOG = logging.getLogger("pcdet_ev.stream_eval")
MARKER = "stream_eval"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cfg_file", nargs="+", default=["cfgs/ev_synth_models/ev3dod.yaml"])
    p.add_argument("--ckpt", nargs="+", default=["checkpoints/ev_synth_models/ev3dod.pth"])
    p.add_argument("--data", default=None, help="dataset root (default: the config's DATA_PATH)")
    p.add_argument("--split", default="val")
    p.add_argument("--max_sequences", type=int, default=None)
    p.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        help="divide every measured latency by this (hardware k times faster)",
    )
    p.add_argument(
        "--queries_per_frame",
        type=int,
        default=3,
        help="blind queries an Ev3DOD state gets before a newer frame is taken",
    )
    p.add_argument("--threads", type=int, default=None, help="torch threads")
    p.add_argument("--out_dir", default=str(ROOT_DIR / "output" / "stream_eval"))
    add_overwrite_argument(p, "--out_dir")
    add_debug_argument(p)
    return p


def sequences_of(dataset, limit: Optional[int]) -> List[List[int]]:
    """Sample indices grouped by sequence, in time order."""
    groups: OrderedDict[str, List[int]] = OrderedDict()
    for i, info in enumerate(dataset.infos):
        groups.setdefault(info["_seq_dir"], []).append(i)
    seqs = [sorted(g, key=lambda i: int(dataset.infos[i]["time_stamp"])) for g in groups.values()]
    return seqs[:limit] if limit else seqs


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    from tqdm import tqdm

    from pcdet_ev.evaluation.blind_time import evaluate_blind_time
    from pcdet_ev.evaluation.reports import format_results_table, mean_key, write_metrics_json
    from pcdet_ev.runtime import StreamingDetector
    from pcdet_ev.runtime.replay import recorded_dataset
    from pcdet_ev.runtime.stream_eval import simulate_sequence, streaming_entries
    from pcdet_ev.utils.cli import check_output_dir, mark_output_dir

    if len(args.cfg_file) != len(args.ckpt):
        raise ValueError(
            f"--ckpt: expected one per --cfg_file ({len(args.cfg_file)}), got {len(args.ckpt)}"
        )
    if not args.speedup > 0:
        raise ValueError(f"--speedup: expected > 0, got {args.speedup}")
    out_dir = check_output_dir(repo_path(args.out_dir), args.overwrite, MARKER, what="--out_dir")
    if args.threads:
        torch.set_num_threads(args.threads)
    results: Dict[str, dict] = {}
    latency: Dict[str, dict] = {}
    dataset = None
    for k, (cfg_file, ckpt) in enumerate(zip(args.cfg_file, args.ckpt)):
        det = StreamingDetector.from_config(
            repo_path(cfg_file), repo_path(ckpt), logger=logging.getLogger("quiet")
        )
        if dataset is None:
            root = repo_path(args.data) if args.data else None
            dataset = recorded_dataset(det, root, args.split)
            seqs = sequences_of(dataset, args.max_sequences)
            infos = [dataset.infos[i] for s in seqs for i in s]
        name = Path(cfg_file).stem
        runs = [(name, args.queries_per_frame, ("ev3dod",))]
        if k == 0:
            runs.append(("stage 1 only", 0, ("online_hold", "online_const_velocity")))
        for label, q, methods in runs:
            entries = {m: [] for m in methods}
            active_ms, query_ms, processed = [], [], 0
            for seq in tqdm(seqs, desc=f"stream {label}", unit="seq"):
                stream = StreamingDetector(det.model, det.dataset)
                sched = simulate_sequence(
                    stream, dataset, seq, queries_per_frame=q, speedup=args.speedup
                )
                active_ms += sched.active_ms
                query_ms += sched.query_ms
                processed += len(sched.frames_processed)
                for m in methods:
                    entries[m] += streaming_entries(sched, dataset, seq, m, det.period_us)
            for m in methods:
                key = f"{name} (streaming)" if m == "ev3dod" else f"{m} (streaming)"
                results[key] = evaluate_blind_time(
                    infos, entries[m], dataset.class_names, warn=False
                )
            latency[label] = {
                "active_ms_median": float(np.median(active_ms)),
                "query_ms_median": float(np.median(query_ms)) if query_ms else None,
                "frames_processed": processed,
                "frames": len(infos),
            }
    mark_output_dir(out_dir, MARKER)
    table = format_results_table(results, dataset.class_names)

    def ms(value: Optional[float], digits: int) -> str:
        return "-" if value is None else f"{value:.{digits}f}"

    lat_lines = "\n".join(
        f"| {k} | {ms(v['active_ms_median'], 0)} | {ms(v['query_ms_median'], 1)} | "
        f"{v['frames_processed']} / {v['frames']} |"
        for k, v in latency.items()
    )
    text = (
        f"## Streaming evaluation: {len(infos)} frames, {len(seqs)} sequences, speedup "
        f"{args.speedup:g}, {torch.get_num_threads()} torch thread(s), "
        f"{args.queries_per_frame} queries per frame\n\n{table}\n\n"
        "| run | active step ms | query ms | frames taken |\n|---|---:|---:|---:|\n"
        f"{lat_lines}\n"
    )
    (out_dir / "stream_table.md").write_text(text)
    write_metrics_json(
        out_dir / "stream_metrics.json",
        results,
        meta={
            "latency": latency,
            "speedup": args.speedup,
            "queries_per_frame": args.queries_per_frame,
        },
    )
    print(text)
    best = max(results, key=lambda m: results[m]["pooled"].get(mean_key("LEVEL_2", "APH"), 0))
    print(f"best streaming mAPH L2: {best}; written to {out_dir}")
    (out_dir / "latency.json").write_text(json.dumps(latency, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
