"""OpenPCDet checkpoints, written atomically, and the newest valid one found for resuming.

A checkpoint is OpenPCDet's dict `{epoch, it, model_state, optimizer_state, version}` plus
`iter_in_epoch` (batches of `epoch` already done; 0 for an end-of-epoch checkpoint), so a run
killed mid-epoch resumes at the same batch, and `rng_state` (the torch, numpy and Python
generators where training stopped, as tensors), so a resumed run draws what the uninterrupted
one would have drawn (`restore_rng_state`; bit-identical for one process). Files are written to
a temporary name in the same folder, fsynced and renamed over the target: a reader never sees a
half-written checkpoint, whatever moment the writer is killed at.
"""

from __future__ import annotations

import glob
import logging
import math
import os
import pickle
import random
import re
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np
import torch

from ..utils.checkpoint_check import CorruptCheckpointError, check_model_state
from ..utils.safe_pickle import RefusedInputError, load_checkpoint_file
from ..version import __version__
from .distributed import unwrap_model

__all__ = [
    "checkpoint_state",
    "restore_rng_state",
    "rng_state",
    "find_resume_checkpoint",
    "list_epoch_checkpoints",
    "read_checkpoint",
    "save_checkpoint",
]

PathLike = Union[str, "os.PathLike[str]"]
_EPOCH_RE = re.compile(r"checkpoint_epoch_(\d+)\.pth$")


def rng_state() -> Dict[str, torch.Tensor]:
    """The generators a training step may draw from, as tensors (a weights-only load reads
    them): torch's CPU (and CUDA) state, numpy's and Python's global ones."""
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    version, py_keys, py_gauss = random.getstate()
    out = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np.asarray(np_keys, np.int64)),
        "numpy_pos": torch.tensor([int(np_pos), int(np_has_gauss)], dtype=torch.int64),
        "numpy_gauss": torch.tensor([float(np_gauss)], dtype=torch.float64),
        "python_keys": torch.tensor(list(py_keys), dtype=torch.int64),
        "python_gauss": torch.tensor(
            [math.nan if py_gauss is None else float(py_gauss)], dtype=torch.float64
        ),
        "python_version": torch.tensor([int(version)], dtype=torch.int64),
    }
    if torch.cuda.is_available():
        out["cuda"] = torch.stack(torch.cuda.get_rng_state_all())
    return out


def restore_rng_state(state: Optional[Dict[str, torch.Tensor]]) -> bool:
    """Sets the generators to a ``rng_state``; False (nothing changed) for a checkpoint
    without one (written before it was saved, or by another tool)."""
    if not state:
        return False
    torch.set_rng_state(state["torch"].to(torch.uint8))
    pos, has_gauss = (int(v) for v in state["numpy_pos"].tolist())
    np.random.set_state(
        ("MT19937", state["numpy_keys"].numpy().astype(np.uint32), pos, has_gauss,
         float(state["numpy_gauss"][0]))
    )  # fmt: skip
    gauss = float(state["python_gauss"][0])
    random.setstate(
        (int(state["python_version"][0]), tuple(int(v) for v in state["python_keys"].tolist()),
         None if math.isnan(gauss) else gauss)
    )  # fmt: skip
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))
    return True


def checkpoint_state(
    model: Optional[torch.nn.Module] = None,
    optimizer: Optional[torch.optim.Optimizer] = None,
    epoch: Optional[int] = None,
    it: Optional[int] = None,
    iter_in_epoch: int = 0,
) -> Dict[str, Any]:
    """The checkpoint dict; weights on the CPU and taken from `model.module` under DDP."""
    model_state = None
    if model is not None:
        model_state = {k: v.detach().cpu() for k, v in unwrap_model(model).state_dict().items()}
    return {
        "epoch": epoch,
        "it": it,
        "iter_in_epoch": int(iter_in_epoch),
        "model_state": model_state,
        "optimizer_state": optimizer.state_dict() if optimizer is not None else None,
        "rng_state": rng_state(),
        "version": f"pcdet_ev+{__version__}",
    }


def save_checkpoint(state: Dict[str, Any], filename: PathLike) -> Path:
    """Writes `state` to `filename` (`.pth` added if missing) atomically; returns the path."""
    path = Path(filename)
    if path.suffix != ".pth":
        path = path.with_name(path.name + ".pth")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    # The rename itself must reach the disk, or a crash could leave the old name behind.
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def read_checkpoint(filename: PathLike) -> Dict[str, Any]:
    """The checkpoint dict on the CPU; ValueError naming the file if it is not one."""
    path = Path(filename)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        # weights only: a checkpoint holding code is refused (ValueError naming the file)
        state = load_checkpoint_file(path, map_location="cpu")
    except (RefusedInputError, CorruptCheckpointError):
        raise
    except (
        RuntimeError, EOFError, OSError, ValueError, AttributeError, ImportError, KeyError,
        pickle.UnpicklingError,
    ) as err:  # fmt: skip
        raise ValueError(
            f"{path}: not a readable checkpoint ({type(err).__name__}: {err})"
        ) from None
    if not isinstance(state, dict) or "model_state" not in state:
        raise ValueError(f"{path}: not a checkpoint dict with 'model_state'")
    check_model_state(state["model_state"], str(path))  # tensors, finite
    return state


def list_epoch_checkpoints(ckpt_dir: PathLike) -> List[Path]:
    """`checkpoint_epoch_N.pth` files of `ckpt_dir`, by increasing N."""
    found = []
    for name in glob.glob(os.path.join(str(ckpt_dir), "checkpoint_epoch_*.pth")):
        match = _EPOCH_RE.search(name)
        if match:
            found.append((int(match.group(1)), Path(name)))
    return [p for _, p in sorted(found)]


def _progress(state: Dict[str, Any]) -> tuple:
    return (int(state.get("it") or 0), int(state.get("epoch") or 0))


def find_resume_checkpoint(
    ckpt_dir: PathLike, logger: Optional[logging.Logger] = None
) -> Optional[Path]:
    """The checkpoint of `ckpt_dir` that is furthest into training and reads back whole
    (`latest_model.pth` or a `checkpoint_epoch_N.pth`); unreadable files are logged and
    skipped; None if there is none."""
    logger = logger or logging.getLogger(__name__)
    candidates = list_epoch_checkpoints(ckpt_dir)
    latest = Path(ckpt_dir) / "latest_model.pth"
    if latest.is_file():
        candidates.append(latest)
    best, best_key = None, None
    for path in candidates:
        try:
            state = read_checkpoint(path)
        except ValueError as err:
            logger.warning("skipping %s: %s", path, err)
            continue
        key = _progress(state)
        if best_key is None or key > best_key:
            best, best_key = path, key
    return best
