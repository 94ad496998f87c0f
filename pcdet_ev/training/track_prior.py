"""The track-prior table of a split (``tracking.track_prior``: per active frame, every
stage-1 detection's Kalman track motion), computed with the frozen stage 1 and cached.

``track_prior_table`` runs the frozen stage 1 once over a split (test-mode processing: no
augmentation, the frames as a user's detector sees them), walks the tracker over each sequence
and returns the table (``tracking.track_prior_from_detections``). The table is cached under
``cache_dir/<active_fingerprint>.pkl`` (the stage-1 weights, the split's frames and
processing), so a training and every test of the same stage 1 share it.
``attach_track_prior`` sets it on a dataset (``DatasetTemplate.track_prior``), whose samples
then carry ``track_prior`` (augmented with the boxes in training).
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

import numpy as np
import torch

from ..models.builder import load_data_to_gpu
from ..tracking.track_prior import (
    TRACK_PRIOR_WIDTH,
    needs_track_prior,
    stage1_detections,
    track_prior_from_detections,
)
from ..utils.common_utils import unwrap_model
from ..utils.frames import frame_id_of
from ..utils.safe_pickle import dump_pickle_atomic, load_pickle
from .distributed import get_dist_info
from .fingerprint import active_fingerprint

__all__ = ["attach_track_prior", "track_prior_table"]


def _stage1_loader(dataset: Any, workers: int) -> Any:
    """A test-mode loader over `dataset`'s split and frames, carrying only t = 0."""
    from ..datasets import build_dataloader

    cfg = copy.deepcopy(dict(dataset.dataset_cfg))
    split = getattr(dataset, "split", None)
    if split is not None:
        cfg["DATA_SPLIT"] = {"train": split, "test": split}
    cfg["BLIND_TIMES"] = [0.0]
    test_set, loader, _ = build_dataloader(
        cfg, dataset.class_names, 1, False, root_path=dataset.root_path, workers=workers,
        training=False,
    )  # fmt: skip
    ours = [frame_id_of(info) for info in getattr(dataset, "infos", [])]
    theirs = [frame_id_of(info) for info in test_set.infos]
    if ours and ours != theirs:
        raise ValueError(
            f"track_prior: the test-mode copy of split {split!r} has other frames than the "
            "dataset (a custom dataset must expose `split` and list its frames in `infos`)"
        )
    return loader


@torch.no_grad()
def _stage1_detections(
    model: torch.nn.Module, loader: Any, device: torch.device, show_progress: bool
) -> Dict[str, Dict[str, np.ndarray]]:
    """{frame_id: {name (K,), score (K,), boxes_lidar (K, 7), label (K,)}} of stage 1."""
    from tqdm import tqdm

    net = unwrap_model(model)
    was_training = net.training
    net.eval()
    names = list(loader.dataset.class_names)
    out: Dict[str, Dict[str, np.ndarray]] = {}
    try:
        for batch in tqdm(loader, desc="track prior: stage 1", dynamic_ncols=True, leave=False,
                          disable=not show_progress):  # fmt: skip
            load_data_to_gpu(batch, device)
            preds = net.active_predictions(batch)
            for frame_id, pred in zip(batch["frame_id"], preds):
                out[str(frame_id)] = stage1_detections(pred, names)
    finally:
        net.train(was_training)
    return out


def track_prior_table(
    model: torch.nn.Module,
    dataset: Any,
    device: torch.device,
    *,
    cache_dir: Optional[Path] = None,
    logger: Optional[logging.Logger] = None,
    workers: int = 0,
    show_progress: bool = True,
) -> Dict[str, np.ndarray]:
    """The prior table of `dataset`'s split (module docstring), read from / written to
    `cache_dir` (None: no cache)."""
    logger = logger or logging.getLogger(__name__)
    loader = _stage1_loader(dataset, workers)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{active_fingerprint(model, loader.dataset)}.pkl"
        if path.is_file():
            table = load_pickle(path)
            if all(np.shape(r)[1:] == (TRACK_PRIOR_WIDTH,) for r in table.values()):
                logger.info("track prior read from %s", path)
                return table
            logger.info("track prior: %s holds rows of an older layout; rebuilding it", path)
    logger.info("track prior: stage 1 over %d frames, then the Kalman tracker",
                len(loader.dataset))  # fmt: skip
    dets = _stage1_detections(model, loader, device, show_progress)
    table = track_prior_from_detections(loader.dataset.infos, dets)
    confirmed = sum(int(r[:, 7].sum()) for r in table.values())
    total = sum(len(r) for r in table.values())
    logger.info("track prior: %d of %d detections on a confirmed track", confirmed, total)
    if path is not None:
        dump_pickle_atomic(table, path)
        logger.info("track prior cached in %s", path)
    return table


def attach_track_prior(
    model: torch.nn.Module,
    dataset: Any,
    device: torch.device,
    *,
    cache_dir: Optional[Path] = None,
    logger: Optional[logging.Logger] = None,
    show_progress: bool = True,
) -> Optional[Mapping[str, np.ndarray]]:
    """Sets `dataset.track_prior` when the model needs it (needs_track_prior, a training-mode
    dataset counting as training); returns the table or None. Under torch.distributed rank 0
    builds (and caches) it first, then every rank reads the cache (a cache_dir is needed
    then)."""
    if not needs_track_prior(model, training=bool(getattr(dataset, "training", False))):
        return None
    rank, world = get_dist_info()
    if world > 1:
        if cache_dir is None:
            raise ValueError("track_prior: a cache folder is needed under torch.distributed")
        if rank == 0:
            track_prior_table(model, dataset, device, cache_dir=cache_dir, logger=logger,
                              show_progress=show_progress)  # fmt: skip
        torch.distributed.barrier()
    table = track_prior_table(model, dataset, device, cache_dir=cache_dir, logger=logger,
                              show_progress=show_progress and rank == 0)  # fmt: skip
    dataset.track_prior = table
    return table
