"""Train a detector (OpenPCDet's tools/train.py flags; runs from any working directory).

    python tools/train.py --cfg_file cfgs/ev_synth_models/centerpoint.yaml [--epochs N]
        [--batch_size B] [--extra_tag TAG] [--pretrained_model P] [--ckpt C] [--set K V ...]
    torchrun --nproc_per_node 2 tools/train.py --launcher pytorch --cfg_file ...

Output: output/<cfg path below cfgs/>/<extra_tag>/{ckpt/checkpoint_epoch_N.pth,
ckpt/latest_model.pth (mid-epoch), log_train_*.txt, tensorboard/, <cfg>.yaml, eval/}. A
restarted run resumes from the newest readable checkpoint in ckpt/ (at the batch it stopped
after); after training the last weights are evaluated on the test split unless --skip_eval
(oracle_sensor cached in --oracle_cache, as test.py does: testing the same checkpoint reuses it).
"""

from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path
from typing import Optional

import torch

from pcdet_ev.config import add_set_argument, log_config_to_file, save_config_to_file
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.models import build_network
from pcdet_ev.training.checkpoint import find_resume_checkpoint, read_checkpoint
from pcdet_ev.training.distributed import model_device
from pcdet_ev.training.eval_loop import eval_one_epoch
from pcdet_ev.training.optimization import build_optimizer, build_scheduler, step_schedulers
from pcdet_ev.training.scalar_log import ScalarLog
from pcdet_ev.training.tool_utils import (
    add_common_arguments,
    add_oracle_cache_argument,
    experiment_dir,
    load_tool_config,
    log_file_name,
    oracle_cache_dir,
    run_tool,
    setup_distributed,
    track_prior_cache_dir,
)
from pcdet_ev.training.track_prior import attach_track_prior
from pcdet_ev.training.train_loop import train_model
from pcdet_ev.utils.cli import (
    add_overwrite_argument,
    check_output_dir,
    int_at_least,
    mark_output_dir,
)
from pcdet_ev.utils.common_utils import create_logger, set_random_seed

MARKER = "train"  # the marker file of its experiment folders (pcdet_ev.utils.cli)


def _check_experiment_dir(out_dir: Path, overwrite: bool) -> None:
    """train.py writes, resumes from and prunes checkpoints in its experiment folder: a
    non-empty folder must be one of its own (its marker, or an earlier experiment's ckpt/ of
    OpenPCDet's layout), else --overwrite; nothing is changed when refused."""
    ckpt = out_dir / "ckpt"
    earlier = ckpt.is_dir() and any(ckpt.glob("*.pth"))
    if earlier or (out_dir.is_dir() and not any(out_dir.iterdir())):
        return
    check_output_dir(out_dir, overwrite, MARKER, what="--output_dir")


def parse_args(argv: Optional[list]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description="Train a pcdet_ev detector")
    add_common_arguments(parser)
    parser.add_argument("--epochs", type=int, default=None, help="default OPTIMIZATION.NUM_EPOCHS")
    parser.add_argument(
        "--pretrained_model",
        type=str,
        default=None,
        help="weights to start from (shape-matched keys; no optimizer state)",
    )
    parser.add_argument("--sync_bn", action="store_true", help="SyncBatchNorm under DDP (CUDA)")
    parser.add_argument(
        "--fix_random_seed",
        action="store_true",
        help="seed Python, numpy and torch (666 + rank) for repeatable runs",
    )
    parser.add_argument(
        "--ckpt_save_interval",
        type=int_at_least(1, "0 would divide by zero and save no epoch"),
        default=1,
        help="epochs per checkpoint",
    )
    parser.add_argument(
        "--max_ckpt_save_num",
        type=int_at_least(1, "0 or less would delete every checkpoint, the newest included"),
        default=30,
        help="epoch checkpoints kept (oldest deleted)",
    )
    parser.add_argument(
        "--ckpt_save_time_interval",
        type=float,
        default=300,
        help="seconds between mid-epoch latest_model.pth checkpoints",
    )
    parser.add_argument("--merge_all_iters_to_one_epoch", action="store_true")
    parser.add_argument("--skip_eval", action="store_true", help="no evaluation after training")
    add_overwrite_argument(parser, "--output_dir")
    add_oracle_cache_argument(parser)
    add_set_argument(parser)
    return parser.parse_args(argv)


def main(argv: Optional[list] = None) -> None:
    args = parse_args(argv)
    cfg = load_tool_config(args)
    dist, world, rank, local_rank = setup_distributed(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    optim_cfg = cfg.OPTIMIZATION
    if args.batch_size is None:
        batch_size = int(optim_cfg.BATCH_SIZE_PER_GPU)
    else:
        if args.batch_size % world:
            raise ValueError(f"--batch_size {args.batch_size}: not divisible by {world} processes")
        batch_size = args.batch_size // world
    epochs = int(args.epochs if args.epochs is not None else optim_cfg.NUM_EPOCHS)
    if args.fix_random_seed:
        set_random_seed(666 + rank)

    out_dir = experiment_dir(cfg, args)
    ckpt_dir = out_dir / "ckpt"
    if rank == 0:
        _check_experiment_dir(out_dir, args.overwrite)
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        mark_output_dir(out_dir, MARKER)
    if dist:  # no rank writes (its log file) before rank 0 has checked the folder
        torch.distributed.barrier()
    logger = create_logger(out_dir / log_file_name("log_train"), rank=rank)
    logger.info("********************** start logging **********************")
    logger.info("output: %s", out_dir)
    logger.info(
        "processes: %d (%s), batch size per process: %d",
        world,
        "DDP " + ("nccl" if torch.cuda.is_available() else "gloo") if dist else "single",
        batch_size,
    )
    for key, val in vars(args).items():
        logger.info("%-24s %s", key, val)
    if rank == 0:
        log_config_to_file(cfg, logger=logger)
        save_config_to_file(cfg, out_dir / f"{cfg.TAG}.yaml")

    train_set, train_loader, sampler = build_dataloader(
        cfg.DATA_CONFIG,
        cfg.CLASS_NAMES,
        batch_size,
        dist,
        workers=args.workers,
        logger=logger,
        training=True,
        merge_all_iters_to_one_epoch=args.merge_all_iters_to_one_epoch,
        total_epochs=epochs,
    )
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), train_set)
    device = model_device(local_rank)
    if args.sync_bn:
        if not torch.cuda.is_available():
            raise ValueError("--sync_bn: SyncBatchNorm needs CUDA (torch has none here)")
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    model.to(device)
    n_params = sum(p.numel() for p in model.parameters())
    logger.info("model %s: %d parameters", cfg.MODEL.NAME, n_params)
    optimizer = build_optimizer(model, optim_cfg)

    if args.pretrained_model is not None:
        model.load_params_from_file(args.pretrained_model, logger=logger, to_cpu=dist)
    start_epoch, it, iter_in_epoch, rng = 0, 0, 0, None
    resume = Path(args.ckpt) if args.ckpt else find_resume_checkpoint(ckpt_dir, logger)
    if resume is not None:
        state = read_checkpoint(resume)
        start_epoch, it = model.load_params_with_optimizer(
            str(resume), to_cpu=dist, optimizer=optimizer, logger=logger
        )
        iter_in_epoch = int(state.get("iter_in_epoch", 0) or 0)
        # the generators where that run stopped (one process: the continuation is exact)
        rng = state.get("rng_state") if not dist else None
        logger.info(
            "resumed from %s: epoch %d, iteration %d (+%d batches into the epoch)",
            resume,
            start_epoch,
            it,
            iter_in_epoch,
        )

    # a MOTION_PRIOR head: stage 1 (loaded above, frozen) over the training split, once, cached
    attach_track_prior(model, train_set, device, cache_dir=track_prior_cache_dir(args),
                       logger=logger, show_progress=not args.no_progress)  # fmt: skip
    model.train()
    if dist:
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    iters_per_epoch = (
        len(train_loader)
        if not args.merge_all_iters_to_one_epoch
        else (len(train_loader) // max(epochs, 1))
    )
    lr_scheduler, lr_warmup_scheduler = build_scheduler(
        optimizer, iters_per_epoch, epochs, last_epoch=start_epoch - 1, optim_cfg=optim_cfg
    )

    step_schedule = partial(step_schedulers, lr_scheduler, lr_warmup_scheduler)

    logger.info(
        "**********************start training %s/%s(%s)**********************",
        cfg.EXP_GROUP_PATH,
        cfg.TAG,
        args.extra_tag,
    )
    tb_log = ScalarLog(out_dir / "tensorboard") if rank == 0 else None
    try:
        reached = train_model(
            model,
            optimizer,
            train_loader,
            sampler,
            step_schedule,
            optim_cfg,
            start_epoch=start_epoch,
            total_epochs=epochs,
            start_iter=it,
            start_iter_in_epoch=iter_in_epoch,
            rank=rank,
            device=device,
            tb_log=tb_log,
            ckpt_save_dir=ckpt_dir,
            ckpt_save_interval=args.ckpt_save_interval,
            max_ckpt_save_num=args.max_ckpt_save_num,
            ckpt_save_time_interval=args.ckpt_save_time_interval,
            merge_all_iters_to_one_epoch=args.merge_all_iters_to_one_epoch,
            show_progress=not args.no_progress,
            logger=logger,
            start_rng_state=rng,
        )
    finally:
        if tb_log is not None:
            tb_log.close()
    logger.info(
        "*************** end training (epoch %d, %d iterations) ***************",
        reached["epoch"],
        reached["it"],
    )
    if args.skip_eval:
        return
    test_set, test_loader, _ = build_dataloader(
        cfg.DATA_CONFIG,
        cfg.CLASS_NAMES,
        batch_size,
        dist,
        workers=args.workers,
        logger=logger,
        training=False,
    )
    split = cfg.DATA_CONFIG.get("DATA_SPLIT", {}).get("test", "val")
    eval_dir = out_dir / "eval" / "eval_with_train" / f"epoch_{reached['epoch']}" / str(split)
    eval_one_epoch(
        model,
        test_loader,
        reached["epoch"],
        eval_dir,
        device,
        logger=logger,
        show_progress=not args.no_progress,
        oracle_cache_dir=oracle_cache_dir(args),
        track_prior_cache_dir=track_prior_cache_dir(args),
    )


if __name__ == "__main__":
    run_tool(main, sys.argv[1:])
