"""Small shared helpers (OpenPCDet names): angle wrapping, rotation about z, seeding, logging."""

from __future__ import annotations

import logging
import os
import random
from pathlib import Path
from typing import Any, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from .array_utils import ArrayLike  # the one definition; re-exported (OpenPCDet-style callers)


def check_numpy_to_torch(x: Any) -> Tuple[Any, bool]:
    """(x as a torch tensor, True) for a numpy array (zero-copy), else (x, False)."""
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x), True
    return x, False


def limit_period(val: ArrayLike, offset: float = 0.5, period: float = np.pi) -> ArrayLike:
    """Wraps angles into [-offset * period, (1 - offset) * period); numpy or torch, any shape.

    The one angle-wrap function of the package (``tracking.association.wrap_angle`` and
    ``wrap_half_turn`` call it). Floating numpy arrays are wrapped in numpy, bit-identical to the
    torch route and without its round trip (so scalars, read-only and negative-stride arrays
    work too). ``ops.waymo_eval.matching.normalize_angle`` stays separate: it is the numba copy
    of the official C++ ``NormalizeAngle`` (fmod arithmetic), which the metric must match.
    """
    if isinstance(val, np.ndarray) and np.issubdtype(val.dtype, np.floating):
        return val - np.floor(val / period + offset) * period
    val_t, is_numpy = check_numpy_to_torch(val)
    ans = val_t - torch.floor(val_t / period + offset) * period
    return ans.numpy() if is_numpy else ans


def rotate_points_along_z(points: ArrayLike, angle: ArrayLike) -> ArrayLike:
    """Rotates points (B, N, 3 + C) counter-clockwise about z by angle (B,) radians; extra
    columns are kept. numpy or torch, the dtype of `points`."""
    points_t, is_numpy = check_numpy_to_torch(points)
    angle_t, _ = check_numpy_to_torch(angle)
    angle_t = torch.as_tensor(angle_t, dtype=points_t.dtype, device=points_t.device)
    cosa = torch.cos(angle_t)
    sina = torch.sin(angle_t)
    zeros = angle_t.new_zeros(points_t.shape[0])
    ones = angle_t.new_ones(points_t.shape[0])
    # Row-vector convention: p' = p @ R with R = [[c, s, 0], [-s, c, 0], [0, 0, 1]] (CCW).
    rot_matrix = torch.stack((cosa, sina, zeros, -sina, cosa, zeros, zeros, zeros, ones), dim=1)
    rot_matrix = rot_matrix.view(-1, 3, 3)
    points_rot = torch.matmul(points_t[:, :, 0:3], rot_matrix)
    points_rot = torch.cat((points_rot, points_t[:, :, 3:]), dim=-1)
    return points_rot.numpy() if is_numpy else points_rot


def get_voxel_centers(
    voxel_coords: ArrayLike,
    downsample_times: int,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
) -> ArrayLike:
    """Metric centres (N, 3) float32 xyz of voxel coords (N, 3) [z, y, x] at a given stride."""
    coords_t, is_numpy = check_numpy_to_torch(voxel_coords)
    xyz = coords_t[:, [2, 1, 0]].to(torch.float64)
    vs = torch.as_tensor(voxel_size, dtype=torch.float64, device=xyz.device) * downsample_times
    pc_min = torch.as_tensor(point_cloud_range[0:3], dtype=torch.float64, device=xyz.device)
    centers = ((xyz + 0.5) * vs + pc_min).to(torch.float32)
    return centers.numpy() if is_numpy else centers


def keep_arrays_by_name(gt_names: np.ndarray, used_classes: Sequence[str]) -> np.ndarray:
    """(K,) int64 indices of the names (N,) str that are in used_classes."""
    return np.array([i for i, x in enumerate(gt_names) if x in used_classes], dtype=np.int64)


def set_random_seed(seed: int, deterministic: bool = False) -> None:
    """Seeds Python, numpy and torch; `deterministic` also asks torch for deterministic kernels."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    os.environ["PYTHONHASHSEED"] = str(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False


def worker_init_fn(worker_id: int, seed: int = 666) -> None:
    """DataLoader worker seeding (OpenPCDet's): each worker gets seed + worker_id."""
    s = seed + worker_id
    random.seed(s)
    np.random.seed(s % (2**32))
    torch.manual_seed(s)


def create_logger(
    log_file: Optional[Union[str, Path]] = None,
    rank: int = 0,
    log_level: int = logging.INFO,
    name: str = "pcdet_ev",
) -> logging.Logger:
    """A logger printing on rank 0 only (ERROR elsewhere) and, if given, also to `log_file`."""
    logger = logging.getLogger(name)
    logger.setLevel(log_level if rank == 0 else logging.ERROR)
    logger.propagate = False
    for handler in list(logger.handlers):  # re-creating must not duplicate every line
        logger.removeHandler(handler)
    formatter = logging.Formatter("%(asctime)s  %(levelname)5s  %(message)s")
    console = logging.StreamHandler()
    console.setLevel(log_level if rank == 0 else logging.ERROR)
    console.setFormatter(formatter)
    logger.addHandler(console)
    if log_file is not None:
        Path(log_file).parent.mkdir(parents=True, exist_ok=True)
        file_handler = logging.FileHandler(filename=str(log_file))
        file_handler.setLevel(log_level if rank == 0 else logging.ERROR)
        file_handler.setFormatter(formatter)
        logger.addHandler(file_handler)
    return logger


def unwrap_model(model: torch.nn.Module) -> torch.nn.Module:
    """The model inside a DistributedDataParallel wrapper (itself otherwise)."""
    return model.module if hasattr(model, "module") else model
