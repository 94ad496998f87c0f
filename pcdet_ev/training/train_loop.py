"""The training loop of tools/train.py (OpenPCDet's train_utils.train_model, resumable mid-epoch).

Per iteration: schedule step (the global iteration index, so a resumed run continues the same
learning-rate sequence), forward, `loss.mean()`, backward, `clip_grad_norm_(GRAD_NORM_CLIP)`,
optimizer step, `global_step += 1`. Rank 0 writes `checkpoint_epoch_N.pth` every
`ckpt_save_interval` epochs (keeping the newest `max_ckpt_save_num`) and `latest_model.pth`
every `ckpt_save_time_interval` seconds mid-epoch, each with the batch it stopped after.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional

import torch
from torch.nn.utils import clip_grad_norm_

from ..config.keys import read
from ..models.builder import load_data_to_gpu
from .checkpoint import checkpoint_state, list_epoch_checkpoints, save_checkpoint
from .distributed import unwrap_model
from .optimization import OPTIMIZATION_KEYS
from .scalar_log import ScalarLog

__all__ = ["train_model"]


def _current_lr(optimizer: torch.optim.Optimizer) -> float:
    return float(optimizer.param_groups[0]["lr"])


def train_one_epoch(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    loader: Any,
    step_schedule: Callable[[int], None],
    accumulated_iter: int,
    optim_cfg: Mapping,
    *,
    epoch: int,
    skip: int,
    rank: int,
    device: torch.device,
    tb_log: Optional[ScalarLog],
    save_latest: Callable[[int, int], None],
    ckpt_save_time_interval: float,
    show_progress: bool,
    logger: logging.Logger,
) -> int:
    """One epoch (from batch `skip` on); returns the new global iteration count."""
    from tqdm import tqdm

    total = len(loader) + skip
    bar = tqdm(
        total=total,
        initial=skip,
        desc=f"epoch {epoch + 1}",
        dynamic_ncols=True,
        leave=False,
        disable=not show_progress or rank != 0,
    )
    clip = read(optim_cfg, OPTIMIZATION_KEYS, "GRAD_NORM_CLIP")
    last_save = time.time()
    t_prev = time.time()
    model.train()
    last_loss = math.nan
    for k, batch in enumerate(loader, start=skip):
        t_data = time.time() - t_prev
        step_schedule(accumulated_iter)
        load_data_to_gpu(batch, device)
        optimizer.zero_grad(set_to_none=True)
        ret_dict, tb_dict, _ = model(batch)
        loss = ret_dict["loss"].mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"epoch {epoch + 1}, iteration {accumulated_iter}: the loss is {loss.item()} "
                f"({ {k2: v for k2, v in tb_dict.items()} })"
            )
        loss.backward()
        last_loss = float(loss.item())
        grad_norm = clip_grad_norm_(model.parameters(), clip) if clip else None
        optimizer.step()
        unwrap_model(model).update_global_step()
        accumulated_iter += 1
        t_iter = time.time() - t_prev
        t_prev = time.time()
        if rank == 0:
            lr = _current_lr(optimizer)
            bar.set_postfix(
                loss=f"{last_loss:.3f}", lr=f"{lr:.2e}", s_it=f"{t_iter:.2f}", data=f"{t_data:.2f}"
            )
            bar.update(1)
            if tb_log is not None:
                tb_log.add_scalar("train/loss", last_loss, accumulated_iter)
                tb_log.add_scalar("meta_data/learning_rate", lr, accumulated_iter)
                tb_log.add_scalar("meta_data/s_per_it", t_iter, accumulated_iter)
                if grad_norm is not None:
                    tb_log.add_scalar("train/grad_norm", float(grad_norm), accumulated_iter)
                for key, val in tb_dict.items():
                    tb_log.add_scalar(f"train/{key}", float(val), accumulated_iter)
            if time.time() - last_save >= ckpt_save_time_interval and k + 1 < total:
                save_latest(accumulated_iter, k + 1)
                last_save = time.time()
    bar.close()
    if rank == 0:
        logger.info(
            "epoch %d done: %d iterations, last loss %.4f, lr %.3e",
            epoch + 1,
            accumulated_iter,
            last_loss,
            _current_lr(optimizer),
        )
    return accumulated_iter


def train_model(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    train_loader: Any,
    sampler: Any,
    step_schedule: Callable[[int], None],
    optim_cfg: Mapping,
    *,
    start_epoch: int,
    total_epochs: int,
    start_iter: int,
    start_iter_in_epoch: int = 0,
    rank: int = 0,
    device: Optional[torch.device] = None,
    tb_log: Optional[ScalarLog] = None,
    ckpt_save_dir: Path,
    ckpt_save_interval: int = 1,
    max_ckpt_save_num: int = 50,
    ckpt_save_time_interval: float = 300.0,
    merge_all_iters_to_one_epoch: bool = False,
    show_progress: bool = True,
    logger: Optional[logging.Logger] = None,
) -> Dict[str, Any]:
    """Trains epochs [start_epoch, total_epochs); returns {'epoch', 'it'} reached.

    `start_iter_in_epoch` batches of `start_epoch` are skipped (a mid-epoch resume);
    `step_schedule(it)` sets the learning rate / momentum of global iteration `it`.
    """
    logger = logger or logging.getLogger(__name__)
    device = torch.device("cpu") if device is None else device
    ckpt_save_dir = Path(ckpt_save_dir)
    batch_size = int(train_loader.batch_size)
    dataset = train_loader.dataset
    if merge_all_iters_to_one_epoch:  # the sampler walks every epoch's shuffle in one pass
        total_epochs = 1
    accumulated_iter = int(start_iter)

    def save_latest(it: int, iter_in_epoch: int) -> None:
        state = checkpoint_state(model, optimizer, cur_epoch, it, iter_in_epoch)
        save_checkpoint(state, ckpt_save_dir / "latest_model.pth")

    for cur_epoch in range(start_epoch, total_epochs):
        skip = int(start_iter_in_epoch) if cur_epoch == start_epoch else 0
        sampler.set_epoch(cur_epoch, skip * batch_size)
        dataset.set_epoch(cur_epoch)
        accumulated_iter = train_one_epoch(
            model,
            optimizer,
            train_loader,
            step_schedule,
            accumulated_iter,
            optim_cfg,
            epoch=cur_epoch,
            skip=skip,
            rank=rank,
            device=device,
            tb_log=tb_log,
            save_latest=save_latest,
            ckpt_save_time_interval=ckpt_save_time_interval,
            show_progress=show_progress,
            logger=logger,
        )
        trained_epoch = cur_epoch + 1
        if rank == 0 and (trained_epoch % ckpt_save_interval == 0 or trained_epoch == total_epochs):
            path = ckpt_save_dir / f"checkpoint_epoch_{trained_epoch}.pth"
            save_checkpoint(
                checkpoint_state(model, optimizer, trained_epoch, accumulated_iter), path
            )
            logger.info("saved %s", path)
            old = list_epoch_checkpoints(ckpt_save_dir)
            for stale in old[: max(len(old) - int(max_ckpt_save_num), 0)]:
                stale.unlink()
            latest = ckpt_save_dir / "latest_model.pth"
            if latest.exists():  # superseded by the epoch checkpoint
                latest.unlink()
    return {"epoch": max(total_epochs, start_epoch), "it": accumulated_iter}
