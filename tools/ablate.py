"""Ev-3DOD ablations (the paper's Tables 3-5 pattern): train each variant of one config on a short
schedule, evaluate it under the blind-time protocol and write one table.

    python tools/ablate.py --cfg_file cfgs/ev_synth_models/ev3dod_small.yaml \\
        --pretrained_model checkpoints/ev_synth_models/stage1_rcnn.pth \\
        [--train_sequences 16] [--val_sequences 6] [--epochs 1] [--jobs 2] \\
        [--variants after lidar_only ...] [--out docs/ABLATIONS.md]

Variants (``--set`` overrides of MODEL.EVENT_ROI_HEAD): ``after`` (ours: V0 and virtual event
features pooled separately, fused after pooling), ``before`` (fused per voxel centroid, then
pooled), ``lidar_only``, ``event_only``, ``mask_off`` (events sampled at the RoI grid points, not
at the non-empty voxels), ``mce_off`` (no motion confidence: p_t = p0). "No fusion" is
``online_hold``, read from the same evaluation. Every variant trains from the same frozen stage
1 on the same subset (the first ``--train_sequences`` of the train split, the first
``--val_sequences`` of val: a view of the dataset under ``<out_dir>/data`` made of links, so the
dataset itself is never written), runs as its own ``tools/train.py`` / ``tools/test.py``
processes (``--jobs`` at a time) and writes into ``<out_dir>/<variant>/``; a variant whose
``ckpt/checkpoint_epoch_<epochs>.pth`` is already there is only tested, not trained again (a
rerun after a failure trains only what is missing). A bad argument, or a user error reported by
one of those processes, prints one `error: ...` line and exits with code 2 (--debug or
PCDET_EV_DEBUG=1: with the traceback).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Dict, List, Optional

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pcdet_ev.config import load_config  # noqa: E402
from pcdet_ev.datasets.validation import read_split_file  # noqa: E402
from pcdet_ev.evaluation.reports import format_results_table  # noqa: E402
from pcdet_ev.utils.cli import (  # noqa: E402
    add_debug_argument,
    add_overwrite_argument,
    check_output_file,
    int_at_least,
    run_cli,
)

HEAD = "MODEL.EVENT_ROI_HEAD"
TITLE = "# Ev-3DOD ablations"  # the first line of every --out ablate writes
VARIANTS: Dict[str, Dict[str, str]] = {
    "after": {"label": "fusion after pooling (ours)", "set": f"{HEAD}.FUSION after"},
    "before": {"label": "fusion before pooling", "set": f"{HEAD}.FUSION before"},
    # the scene context is an event path too
    "lidar_only": {
        "label": "LiDAR (V0) only",
        "set": f"{HEAD}.FUSION lidar_only {HEAD}.SCENE_CONTEXT []",
    },
    "event_only": {"label": "events only", "set": f"{HEAD}.FUSION event_only"},
    "mask_off": {"label": "non-empty mask off", "set": f"{HEAD}.NONEMPTY_MASK False"},
    "mce_off": {"label": "motion confidence off", "set": f"{HEAD}.MOTION_CONFIDENCE False"},
}


def parse_args(argv: Optional[List[str]]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cfg_file", required=True)
    parser.add_argument("--pretrained_model", required=True, help="the stage-1 checkpoint")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--train_sequences", type=int_at_least(1), default=16)
    parser.add_argument("--val_sequences", type=int_at_least(1), default=6)
    parser.add_argument("--epochs", type=int_at_least(1), default=1)
    parser.add_argument("--batch_size", type=int, default=None)
    parser.add_argument("--jobs", type=int_at_least(1), default=2, help="variants trained at once")
    parser.add_argument("--threads", type=int_at_least(1), default=1, help="torch threads per job")
    parser.add_argument("--out_dir", default=str(ROOT / "output" / "ablations"))
    parser.add_argument(
        "--out",
        default=str(ROOT / "docs" / "ABLATIONS.md"),
        help="the Markdown file written (an existing one only if ablate wrote it, or --overwrite)",
    )
    add_overwrite_argument(parser, "--out")
    parser.add_argument("--data", default=None, help="DATA_CONFIG.DATA_PATH override")
    add_debug_argument(parser)
    parser.add_argument(
        "--set", dest="set_cfgs", nargs=argparse.REMAINDER, default=[],
        help="KEY VALUE ... overrides for every variant (last on the command line)",
    )  # fmt: skip
    return parser.parse_args(argv)


def make_data_view(data: Path, view: Path, n_train: int, n_val: int) -> Path:
    """A dataset view: links to the sequences' files (not their oracle/ sensors: ablations
    need no oracle_sensor) and ImageSets with the first n_train / n_val sequences."""
    view.mkdir(parents=True, exist_ok=True)
    (view / "ImageSets").mkdir(exist_ok=True)
    for split, count in (("train", n_train), ("val", n_val)):
        split_file = data / "ImageSets" / f"{split}_sample.txt"
        names = read_split_file(split_file, data)
        if len(names) < count:
            raise ValueError(f"{split_file}: {len(names)} sequences, {count} asked")
        (view / "ImageSets" / f"{split}_sample.txt").write_text("\n".join(names[:count]) + "\n")
        for name in names[:count]:
            seq_view = view / name
            seq_view.mkdir(exist_ok=True)
            for entry in (data / name).iterdir():
                link = seq_view / entry.name
                if entry.name != "oracle" and not link.exists():
                    os.symlink(entry.resolve(), link)
    return view


def run_tool(tool: str, args: List[str]) -> subprocess.CompletedProcess:
    """tools/<tool> in its own process (what a user would run), output captured."""
    cmd = [sys.executable, str(ROOT / "tools" / tool), *args]
    return subprocess.run(cmd, capture_output=True, text=True, check=False)


def _failed(name: str, tool: str, res: subprocess.CompletedProcess) -> Exception:
    """A user error of the sub-tool (exit 2, `error: ...` last) as a ValueError, else the tail
    of its stderr as a RuntimeError."""
    lines = res.stderr.strip().splitlines()
    if res.returncode == 2 and lines and lines[-1].startswith("error: "):
        return ValueError(f"{name}: {tool}: {lines[-1][len('error: ') :]}")
    return RuntimeError(f"{name}: {tool} failed:\n{res.stderr[-2000:]}")


def run_variant(name: str, args: argparse.Namespace, view: Path, log) -> Dict[str, object]:
    out = Path(args.out_dir) / name
    common = ["--cfg_file", args.cfg_file, "--output_dir", str(out), "--threads",
              str(args.threads), "--workers", "0", "--no_progress"]  # fmt: skip
    if args.batch_size:
        common += ["--batch_size", str(args.batch_size)]
    sets = ["--set", "DATA_CONFIG.DATA_PATH", str(view), *VARIANTS[name]["set"].split(),
            *args.set_cfgs]  # fmt: skip
    start = time.time()
    ckpt = out / "ckpt" / f"checkpoint_epoch_{args.epochs}.pth"
    if not ckpt.is_file():
        res = run_tool("train.py", common + ["--epochs", str(args.epochs), "--skip_eval",
                       "--pretrained_model", args.pretrained_model] + sets)  # fmt: skip
        if res.returncode != 0:
            raise _failed(name, "train.py", res)
    train_s = time.time() - start
    res = run_tool("test.py", common + ["--ckpt", str(ckpt), "--oracle_cache", "none"] + sets)
    if res.returncode != 0:
        raise _failed(name, "test.py", res)
    metrics = out / "eval" / f"epoch_{args.epochs}" / "val" / "metrics.json"
    doc = json.loads(metrics.read_text())
    log(f"{name}: trained in {train_s / 60:.1f} min, evaluated in "
        f"{(time.time() - start - train_s) / 60:.1f} min")  # fmt: skip
    return {"name": name, "doc": doc, "train_min": train_s / 60}


def write_table(results: List[Dict[str, object]], args: argparse.Namespace, classes: List[str]):
    """docs/ABLATIONS.md: the pooled table (format_results_table) and mAPH L2 over t."""
    first = results[0]["doc"]["methods"]
    rows = {"no fusion (= online_hold)": first["online_hold"]}
    for r in results:
        rows[VARIANTS[r["name"]]["label"]] = r["doc"]["methods"]["ev3dod"]
    times = ["0.0", "0.3", "0.6", "0.9"]
    over_t = ["| variant | " + " | ".join(f"t = {t}" for t in times) + " |",
              "|---|" + "---:|" * len(times)]  # fmt: skip
    for label, res in rows.items():
        cells = [f"{res['per_time'][t]['mAPH_L2'] * 100:.2f}" for t in times]
        over_t.append(f"| {label} | " + " | ".join(cells) + " |")
    minutes = ", ".join(f"{r['name']} {r['train_min']:.0f}" for r in results)
    text = (
        f"{TITLE}\n\n"
        f"`python tools/ablate.py --cfg_file {args.cfg_file} --pretrained_model "
        f"{args.pretrained_model} --train_sequences {args.train_sequences} --val_sequences "
        f"{args.val_sequences} --epochs {args.epochs}`: each variant trained from the same frozen "
        f"stage 1 on the first {args.train_sequences} train sequences for {args.epochs} "
        f"epoch(s), scored on the first {args.val_sequences} val sequences under the blind-time "
        "protocol (pooled over t = 0 ... 0.9, %). A short schedule: compare the rows with each "
        "other, not with docs/MODEL_ZOO.md.\n\n"
        + format_results_table(rows, classes)
        + "\n\nmAPH L2 (%) per blind time:\n\n"
        + "\n".join(over_t)
        + f"\n\nTraining minutes: {minutes}.\n"
    )
    Path(args.out).write_text(text)
    return text


def main(argv: Optional[List[str]] = None) -> None:
    args = parse_args(argv)
    # before any training: a file ablate did not write is not replaced unasked
    check_output_file(args.out, TITLE, args.overwrite, "tools/ablate.py")
    cfg = load_config(args.cfg_file)
    data = Path(args.data or cfg.DATA_CONFIG.DATA_PATH)
    data = data if data.is_absolute() else ROOT / data
    view = make_data_view(data, Path(args.out_dir) / "data", args.train_sequences,
                          args.val_sequences)  # fmt: skip
    print(f"ablations of {args.cfg_file}: {', '.join(args.variants)} on {view}", flush=True)
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = [pool.submit(run_variant, v, args, view, lambda m: print(m, flush=True))
                   for v in args.variants]  # fmt: skip
        results = [f.result() for f in futures]
    print(write_table(results, args, list(cfg.CLASS_NAMES)))


if __name__ == "__main__":
    sys.exit(run_cli(main))
