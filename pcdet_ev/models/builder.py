"""build_network and load_data_to_gpu with OpenPCDet's signatures, device-agnostic."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Dict, Optional, Union

import numpy as np
import torch

from ..registry import DETECTOR

__all__ = ["build_network", "default_device", "load_data_to_gpu"]

# Keys that stay as they are collated (strings, Python objects, per-sample lists).
_KEEP_KEYS = frozenset(
    {
        "frame_id",
        "metadata",
        "calib",
        "gt_names",
        "gt_names_seq",
        "frame_ids_seq",
        "batch_size",
        "use_lead_xyz",
        "image_paths",
    }
)


def build_network(model_cfg: Mapping, num_class: int, dataset: Any) -> torch.nn.Module:
    """The DETECTOR named by MODEL.NAME, built on `dataset`'s model_info facts."""
    return DETECTOR.build(model_cfg, key_path="MODEL", num_class=num_class, dataset=dataset)


def default_device() -> torch.device:
    """CUDA when torch has it, else the CPU."""
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def _to_tensor(value: np.ndarray, device: torch.device) -> torch.Tensor:
    if value.dtype.kind == "f":
        return torch.from_numpy(np.ascontiguousarray(value, dtype=np.float32)).to(device)
    if value.dtype.kind == "b":
        return torch.from_numpy(np.ascontiguousarray(value)).to(device)
    if value.dtype.kind in "iu":
        return torch.from_numpy(np.ascontiguousarray(value, dtype=np.int64)).to(device)
    raise TypeError(f"cannot move an array of dtype {value.dtype} to a tensor")


def load_data_to_gpu(
    batch_dict: Dict[str, Any], device: Optional[Union[str, torch.device]] = None
) -> Dict[str, Any]:
    """Moves a collated batch to `device` in place (default: CUDA when available, else CPU).

    float arrays -> float32 tensors, integer arrays -> int64 tensors, lists of arrays (the *_seq
    keys) element-wise; strings, metadata and calibration objects stay as they are.
    """
    device = default_device() if device is None else torch.device(device)
    for key, val in list(batch_dict.items()):
        if key in _KEEP_KEYS:
            continue
        if isinstance(val, np.ndarray) and val.dtype.kind in "fbiu":
            batch_dict[key] = _to_tensor(val, device)
        elif isinstance(val, torch.Tensor):
            batch_dict[key] = val.to(device)
        elif isinstance(val, list) and val and all(isinstance(v, np.ndarray) for v in val):
            if all(v.dtype.kind in "fbiu" for v in val):
                batch_dict[key] = [_to_tensor(v, device) for v in val]
    return batch_dict
