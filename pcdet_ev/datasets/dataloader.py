"""build_dataloader with OpenPCDet's signature: the dataset, its DataLoader and its sampler.

Training uses a TrainingSampler (shuffled by (seed, epoch), split across ranks like a
DistributedSampler under torch.distributed; call `sampler.set_epoch` every epoch); evaluation
a sampler that gives rank r the unshuffled indices r, r + n, ..., padded to equal length as
OpenPCDet's, so gathered predictions are de-duplicated by frame id. Worker seeds derive from
`seed` and the worker id; the samples themselves are seeded per (SEED, epoch, index) by the
dataset, so a batch does not depend on the number of workers.
"""

from __future__ import annotations

import logging
import math
from functools import partial
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence, Tuple

import torch
from torch.utils.data import DataLoader, Sampler

from ..config.keys import read
from ..registry import DATASET
from ..utils.common_utils import worker_init_fn
from .pipeline import SamplePipeline

__all__ = ["DistributedEvalSampler", "TrainingSampler", "build_dataloader"]


class DistributedEvalSampler(Sampler):
    """Rank r of n gets indices r, r + n, ... padded with the first ones to equal length."""

    def __init__(self, dataset_len: int, num_replicas: int, rank: int) -> None:
        self.dataset_len = int(dataset_len)
        self.num_replicas = int(num_replicas)
        self.rank = int(rank)
        self.num_samples = int(math.ceil(self.dataset_len / self.num_replicas))

    def __iter__(self) -> Iterator[int]:
        indices = list(range(self.dataset_len))
        total = self.num_samples * self.num_replicas
        indices += indices[: total - len(indices)]
        return iter(indices[self.rank : total : self.num_replicas])

    def __len__(self) -> int:
        return self.num_samples


class TrainingSampler(Sampler):
    """Shuffled indices, a function of (seed, epoch) only, split across ranks as
    DistributedSampler does (padded to equal length); `set_epoch(epoch, start)` skips the first
    `start` indices of this rank, so a run resumed mid-epoch continues at the same batch."""

    def __init__(
        self, dataset_len: int, seed: int, num_replicas: int = 1, rank: int = 0, epochs: int = 1
    ) -> None:
        self.dataset_len = int(dataset_len)
        self.seed = int(seed)
        self.num_replicas = int(num_replicas)
        self.rank = int(rank)
        # merge_all_iters_to_one_epoch: one "epoch" walks `epochs` shuffles in a row
        self.epochs = max(int(epochs), 1)
        self.per_epoch = int(math.ceil(self.dataset_len / self.num_replicas))
        self.epoch = 0
        self.start = 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch = int(epoch)
        self.start = int(start)

    def _one_shuffle(self, k: int) -> list:
        g = torch.Generator()
        g.manual_seed(self.seed * 1000003 + k)
        indices = torch.randperm(self.dataset_len, generator=g).tolist()
        total = self.per_epoch * self.num_replicas
        indices += indices[: total - len(indices)]
        return indices[self.rank : total : self.num_replicas]

    def __iter__(self) -> Iterator[int]:
        order = []
        for k in range(self.epochs):
            order += self._one_shuffle(self.epoch * self.epochs + k)
        return iter(order[self.start :])

    def __len__(self) -> int:
        return self.per_epoch * self.epochs - self.start


def build_dataloader(
    dataset_cfg: Mapping,
    class_names: Sequence[str],
    batch_size: int,
    dist: bool,
    root_path: Optional[Path] = None,
    workers: int = 4,
    seed: Optional[int] = None,
    logger: Optional[logging.Logger] = None,
    training: bool = True,
    merge_all_iters_to_one_epoch: bool = False,
    total_epochs: int = 0,
) -> Tuple[Any, DataLoader, Optional[Sampler]]:
    """(dataset, dataloader, sampler) for DATA_CONFIG; `batch_size` per process.

    `dist`: torch.distributed is initialised (a DistributedSampler per rank). `seed` seeds the
    shuffling order and the workers (default: DATA_CONFIG.SEED or 0). The returned sampler
    has `set_epoch` in training; call it at the start of every epoch.
    """
    dataset = DATASET.build(
        dataset_cfg,
        key_path="DATA_CONFIG",
        class_names=list(class_names),
        training=training,
        root_path=root_path,
        logger=logger,
    )
    if len(dataset) == 0:
        raise ValueError(
            f"DATA_CONFIG: the {'training' if training else 'test'} split of "
            f"{dataset.root_path} has no samples"
        )
    seed = int(read(dataset_cfg, SamplePipeline.CONFIG_KEYS, "SEED") if seed is None else seed)
    sampler: Optional[Sampler]
    rank, world = (
        (torch.distributed.get_rank(), torch.distributed.get_world_size()) if dist else (0, 1)
    )
    if training:
        epochs = total_epochs if merge_all_iters_to_one_epoch else 1
        sampler = TrainingSampler(len(dataset), seed, world, rank, epochs)
    elif dist:
        sampler = DistributedEvalSampler(len(dataset), world, rank)
    else:
        sampler = None
    loader = DataLoader(
        dataset,
        batch_size=int(batch_size),
        pin_memory=torch.cuda.is_available(),
        num_workers=int(workers),
        shuffle=False,
        collate_fn=dataset.collate_batch,
        drop_last=False,
        sampler=sampler,
        timeout=0,
        worker_init_fn=partial(worker_init_fn, seed=seed),
        persistent_workers=False,
    )
    return dataset, loader, sampler
