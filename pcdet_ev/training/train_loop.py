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
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional

import torch
from torch.nn.utils import clip_grad_norm_

from ..config.keys import read
from ..models.builder import load_data_to_gpu
from .checkpoint import (
    checkpoint_state,
    list_epoch_checkpoints,
    restore_rng_state,
    save_checkpoint,
)
from .distributed import unwrap_model
from .optimization import OPTIMIZATION_KEYS
from .scalar_log import ScalarLog

__all__ = ["TrainingInterrupted", "train_model"]


class TrainingInterrupted(OSError):
    """Ctrl-C during training (an OSError, so a tool prints it as one line): where it stopped,
    and the checkpoint saved there (None when nothing could be saved)."""

    def __init__(self, epoch: int, done: int, total: int, saved: Optional[Path]) -> None:
        where = f"interrupted in epoch {epoch + 1} after {done} of {total} batches"
        if saved is not None:
            how = f"saved {saved}; run the same command again to resume from it"
        else:
            how = "nothing saved there (resume goes on from the newest checkpoint)"
        super().__init__(f"{where}: {how}")
        self.saved = saved


class _StopAtBatchEnd:
    """While active (main thread only), the first Ctrl-C asks the loop to stop at the end of the
    current batch (`requested`) instead of tearing it; a second one interrupts at once."""

    def __init__(self) -> None:
        self.requested = False
        self._previous = None

    def _handler(self, signum, frame) -> None:
        self.requested = True
        signal.signal(signal.SIGINT, self._previous or signal.default_int_handler)
        logging.getLogger(__name__).warning(
            "Ctrl-C: stopping at the end of this batch to save (Ctrl-C again: at once)"
        )

    def __enter__(self) -> _StopAtBatchEnd:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self._previous)


def _step(model, optimizer, batch, device, clip, where: str) -> tuple:
    """One optimisation step on `batch` -> (loss, grad norm or None, the model's tb_dict)."""
    load_data_to_gpu(batch, device)
    optimizer.zero_grad(set_to_none=True)
    ret_dict, tb_dict, _ = model(batch)
    loss = ret_dict["loss"].mean()
    if not torch.isfinite(loss):
        raise FloatingPointError(
            f"{where}: the loss is {loss.item()} ({ {k: v for k, v in tb_dict.items()} })"
        )
    loss.backward()
    grad_norm = clip_grad_norm_(model.parameters(), clip) if clip else None
    optimizer.step()
    unwrap_model(model).update_global_step()
    return float(loss.item()), grad_norm, tb_dict


def _log_step(tb_log, it, loss, lr, t_iter, grad_norm, tb_dict) -> None:
    tb_log.add_scalar("train/loss", loss, it)
    tb_log.add_scalar("meta_data/learning_rate", lr, it)
    tb_log.add_scalar("meta_data/s_per_it", t_iter, it)
    if grad_norm is not None:
        tb_log.add_scalar("train/grad_norm", float(grad_norm), it)
    for key, val in tb_dict.items():
        tb_log.add_scalar(f"train/{key}", float(val), it)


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
    save_latest: Callable[..., Path],
    ckpt_save_time_interval: float,
    show_progress: bool,
    logger: logging.Logger,
    resume_rng: Optional[Dict[str, torch.Tensor]] = None,
) -> int:
    """One epoch (from batch `skip` on); returns the new global iteration count. resume_rng: the
    generators of a mid-epoch checkpoint, set once the epoch's batches are drawn (the loader's
    iterator takes its seed first, as it did in the run that saved them). Ctrl-C stops at the
    end of the current batch, saves `latest_model.pth` there and raises TrainingInterrupted."""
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
    iterator = iter(loader)
    restore_rng_state(resume_rng)
    done = skip
    with _StopAtBatchEnd() as stop:
        try:
            for k, batch in enumerate(iterator, start=skip):
                t_data = time.time() - t_prev
                step_schedule(accumulated_iter)
                last_loss, grad_norm, tb_dict = _step(
                    model, optimizer, batch, device, clip, f"epoch {epoch + 1}, iteration "
                    f"{accumulated_iter}"
                )  # fmt: skip
                accumulated_iter, done = accumulated_iter + 1, k + 1
                t_iter, t_prev = time.time() - t_prev, time.time()
                if rank == 0:
                    lr = _current_lr(optimizer)
                    bar.set_postfix(loss=f"{last_loss:.3f}", lr=f"{lr:.2e}",
                                    s_it=f"{t_iter:.2f}", data=f"{t_data:.2f}")  # fmt: skip
                    bar.update(1)
                    if tb_log is not None:
                        _log_step(tb_log, accumulated_iter, last_loss, lr, t_iter, grad_norm,
                                  tb_dict)  # fmt: skip
                    if time.time() - last_save >= ckpt_save_time_interval and done < total:
                        save_latest(accumulated_iter, done)
                        last_save = time.time()
                if stop.requested:
                    # at a batch's end: weights, optimizer, BN statistics and generators are
                    # those after batch `done`, so the restarted run goes on exactly
                    bar.close()
                    saved = save_latest(accumulated_iter, done) if rank == 0 else None
                    raise TrainingInterrupted(epoch, done, total, saved)
        except KeyboardInterrupt:  # a second Ctrl-C, or no handler (not the main thread)
            bar.close()
            raise TrainingInterrupted(epoch, done, total, None) from None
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
    start_rng_state: Optional[Dict[str, torch.Tensor]] = None,
) -> Dict[str, Any]:
    """Trains epochs [start_epoch, total_epochs); returns {'epoch', 'it'} reached.

    `start_iter_in_epoch` batches of `start_epoch` are skipped (a mid-epoch resume) and
    `start_rng_state` (the resumed checkpoint's `rng_state`) sets the generators where that
    run stopped; `step_schedule(it)` sets the learning rate / momentum of global iteration `it`.
    Ctrl-C: TrainingInterrupted, after saving `latest_model.pth` at the last finished batch.
    """
    logger = logger or logging.getLogger(__name__)
    device = torch.device("cpu") if device is None else device
    ckpt_save_dir = Path(ckpt_save_dir)
    batch_size = int(train_loader.batch_size)
    dataset = train_loader.dataset
    if merge_all_iters_to_one_epoch:  # the sampler walks every epoch's shuffle in one pass
        total_epochs = 1
    accumulated_iter = int(start_iter)

    def save_latest(it: int, iter_in_epoch: int, rng: Optional[dict] = None) -> Path:
        state = checkpoint_state(model, optimizer, cur_epoch, it, iter_in_epoch)
        if rng is not None:
            state["rng_state"] = rng
        return save_checkpoint(state, ckpt_save_dir / "latest_model.pth")

    for cur_epoch in range(start_epoch, total_epochs):
        skip = int(start_iter_in_epoch) if cur_epoch == start_epoch else 0
        sampler.set_epoch(cur_epoch, skip * batch_size)
        dataset.set_epoch(cur_epoch)
        resume_rng = start_rng_state if cur_epoch == start_epoch else None
        if resume_rng is not None and skip == 0:
            # an end-of-epoch checkpoint: the generators as the next epoch began
            restore_rng_state(resume_rng)
            resume_rng = None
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
            resume_rng=resume_rng,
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
