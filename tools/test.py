"""Evaluate a checkpoint (OpenPCDet's tools/test.py flags; runs from any working directory).

    python tools/test.py --cfg_file cfgs/ev_synth_models/centerpoint.yaml --ckpt CKPT
    python tools/test.py --cfg_file ... --eval_all [--ckpt_dir DIR]
    torchrun --nproc_per_node 2 tools/test.py --launcher pytorch --cfg_file ... --ckpt CKPT

The stage-1 detector is scored at the active frames (Waymo AP/APH at t = 0) and the blind-time
baselines built from its detections under the 100 FPS protocol. Writes result.pkl,
metrics.json, table.md and plots/ into output/<cfg path>/<extra_tag>/eval/epoch_N/<split>/
(eval_all: one such folder per checkpoint, and eval_all_<eval_tag>/<split>/eval_list.txt).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional

import torch

from pcdet_ev.config import add_set_argument, log_config_to_file
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.models import build_network
from pcdet_ev.training.checkpoint import list_epoch_checkpoints, read_checkpoint
from pcdet_ev.training.distributed import model_device
from pcdet_ev.training.eval_loop import eval_one_epoch
from pcdet_ev.training.tool_utils import (
    add_common_arguments,
    add_oracle_cache_argument,
    epoch_of_checkpoint,
    experiment_dir,
    load_tool_config,
    log_file_name,
    oracle_cache_dir,
    run_tool,
    setup_distributed,
    track_prior_cache_dir,
)
from pcdet_ev.utils.common_utils import create_logger


def parse_args(argv: Optional[list]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description="Evaluate a pcdet_ev detector")
    add_common_arguments(parser)
    parser.add_argument(
        "--ckpt_dir",
        type=str,
        default=None,
        help="--eval_all: folder of checkpoint_epoch_N.pth (default the experiment's ckpt/)",
    )
    add_oracle_cache_argument(parser)
    parser.add_argument("--eval_all", action="store_true", help="evaluate every epoch checkpoint")
    parser.add_argument("--eval_tag", type=str, default="default", help="evaluation sub-folder")
    parser.add_argument(
        "--save_to_file", action="store_true", help="also write final_result/data/predictions.pkl"
    )
    parser.add_argument(
        "--no_slices",
        action="store_true",
        help="skip the evaluation slices (track age, motion, hold, ego, range, births)",
    )
    add_set_argument(parser)
    return parser.parse_args(argv)


def main(argv: Optional[list] = None) -> None:
    args = parse_args(argv)
    cfg = load_tool_config(args)
    dist, world, rank, local_rank = setup_distributed(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    if not args.eval_all and args.ckpt is None:
        raise ValueError("--ckpt: give the checkpoint to evaluate (or --eval_all)")
    batch_size = (
        args.batch_size // world
        if args.batch_size
        else int(cfg.OPTIMIZATION.get("BATCH_SIZE_PER_GPU", 1))
    )
    out_dir = experiment_dir(cfg, args)
    split = str(cfg.DATA_CONFIG.get("DATA_SPLIT", {}).get("test", "val"))
    eval_root = out_dir / "eval"
    logger = create_logger(eval_root / log_file_name("log_eval"), rank=rank)
    for key, val in vars(args).items():
        logger.info("%-24s %s", key, val)
    log_config_to_file(cfg, logger=logger)

    test_set, test_loader, _ = build_dataloader(
        cfg.DATA_CONFIG,
        cfg.CLASS_NAMES,
        batch_size,
        dist,
        workers=args.workers,
        logger=logger,
        training=False,
    )
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), test_set)
    device = model_device(local_rank)
    model.to(device)
    if args.eval_all:
        ckpt_dir = Path(args.ckpt_dir) if args.ckpt_dir else out_dir / "ckpt"
        ckpts = list_epoch_checkpoints(ckpt_dir)
        if not ckpts:
            raise FileNotFoundError(f"{ckpt_dir}: no checkpoint_epoch_*.pth to evaluate")
    else:
        ckpts = [Path(args.ckpt)]
    tag = "" if args.eval_tag == "default" else args.eval_tag
    summary = []
    for ckpt in ckpts:
        state = read_checkpoint(ckpt)
        epoch = epoch_of_checkpoint(ckpt, state.get("epoch"))
        model.load_params_for_eval(str(ckpt), logger=logger, to_cpu=True)
        model.to(device)
        result_dir = eval_root / f"epoch_{epoch}" / split / tag
        scores = eval_one_epoch(
            model,
            test_loader,
            epoch,
            result_dir,
            device,
            logger=logger,
            save_to_file=args.save_to_file,
            show_progress=not args.no_progress,
            oracle_cache_dir=oracle_cache_dir(args),
            track_prior_cache_dir=track_prior_cache_dir(args),
            slices=not args.no_slices,
        )
        if scores is not None:
            active = scores["active_time"]["pooled"]
            summary.append(
                {"epoch": epoch, "ckpt": str(ckpt), **{k: active[k] for k in ("mAP_L2", "mAPH_L2")}}
            )
    if rank == 0 and args.eval_all:
        list_dir = eval_root / f"eval_all_{args.eval_tag}" / split
        list_dir.mkdir(parents=True, exist_ok=True)
        (list_dir / "eval_list.txt").write_text("".join(json.dumps(row) + "\n" for row in summary))
        logger.info("evaluated %d checkpoints: %s", len(summary), list_dir / "eval_list.txt")


if __name__ == "__main__":
    run_tool(main, sys.argv[1:])
