"""CLI: ``python -m pcdet_ev.datasets.synthetic --out DIR --sequences N --frames F --seed S``.

Writes a synthetic dataset in the official Ev-Waymo layout (see ``writer`` and
docs/DATASETS.md), parallel over sequences (spawned processes), deterministic per seed. A
non-empty --out is refused unless --overwrite; a bad argument prints one `error: ...` line and
exits with code 2 (--debug: with the traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from typing import List, Optional

from ...utils.cli import add_debug_argument, run_cli
from .generate import GeneratorConfig
from .writer import write_dataset


def build_parser(prog: Optional[str] = None) -> argparse.ArgumentParser:
    """The generator's argument parser (shared with tools/create_data.py ev_synth)."""
    p = argparse.ArgumentParser(prog=prog, description="Synthetic Ev-Waymo generator")
    p.add_argument("--out", required=True, help="output folder (the dataset root)")
    p.add_argument("--sequences", type=int, default=64, help="number of sequences")
    p.add_argument("--frames", type=int, default=20, help="active frames (10 Hz) per sequence")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="parallel processes")
    p.add_argument("--val", type=int, default=None, help="val sequences (default: a quarter)")
    p.add_argument("--oracle", action="store_true", help="also write sensors at blind times")
    p.add_argument("--voxels", action="store_true", help="also write voxel/{N+1:04d}_{j}.npz")
    p.add_argument("--height", type=int, default=240, help="image height (px)")
    p.add_argument("--width", type=int, default=320, help="image width (px)")
    p.add_argument("--max-substeps", type=int, default=GeneratorConfig.max_substeps,
                   help="cap on the renders per 100 ms interval fed to ESIM")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a non-empty --out (once the new dataset is complete)")  # fmt: skip
    add_debug_argument(p)
    return p


def main(argv: Optional[List[str]] = None, prog: Optional[str] = None) -> dict:
    """Parses argv, writes the dataset, prints a one-line JSON summary; returns the stats."""
    args = build_parser(prog).parse_args(argv)
    config = replace(GeneratorConfig(), image_shape=(args.height, args.width),
                     max_substeps=args.max_substeps)  # fmt: skip
    start = time.perf_counter()
    stats = write_dataset(
        args.out, args.sequences, args.frames, args.seed, args.workers, args.val, args.oracle,
        args.voxels, config, progress=not args.quiet, overwrite=args.overwrite,
    )  # fmt: skip
    seconds = time.perf_counter() - start
    n_events = sum(s["events"] for s in stats.values())
    print(json.dumps({"out": args.out, "sequences": len(stats), "seconds": round(seconds, 1),
                      "events": n_events}))  # fmt: skip
    return stats


if __name__ == "__main__":
    sys.exit(run_cli(main))
