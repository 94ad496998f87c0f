"""numpy/torch interchange for the ops: numpy or torch in, the same kind out.

The numba kernels work on numpy arrays. Every public op converts its inputs with `as_numpy`
(zero-copy for contiguous CPU tensors) and hands results back with `like`, so a caller passing
torch tensors gets torch tensors on the same device.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence, Union

import numpy as np
import torch

ArrayLike = Union[np.ndarray, torch.Tensor]


def is_tensor(x: Any) -> bool:
    return isinstance(x, torch.Tensor)


def as_numpy(
    x: Any,
    name: str,
    *,
    dtype: Optional[Union[np.dtype, type]] = None,
    ndim: Optional[int] = None,
    min_cols: Optional[int] = None,
    cols: Optional[int] = None,
) -> np.ndarray:
    """Converts `x` (numpy, torch or sequence) to a C-contiguous numpy array and checks its shape.

    `name` is used in error messages ("points", "boxes_a"); `min_cols`/`cols` check the last axis.
    """
    if is_tensor(x):
        x = x.detach()
        if x.device.type != "cpu":
            x = x.cpu()
        arr = x.numpy()
    elif isinstance(x, np.ndarray):
        arr = x
    else:
        try:
            arr = np.asarray(x)
        except Exception as err:  # noqa: BLE001 - re-raised with the argument's name
            raise TypeError(
                f"{name}: expected a numpy array or torch tensor, got {type(x)}"
            ) from err
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimensions, got shape {tuple(arr.shape)}")
    if cols is not None and arr.shape[-1] != cols:
        raise ValueError(f"{name}: expected shape (..., {cols}), got {tuple(arr.shape)}")
    if min_cols is not None and arr.shape[-1] < min_cols:
        raise ValueError(f"{name}: expected at least {min_cols} columns, got {tuple(arr.shape)}")
    if dtype is not None and arr.dtype != dtype:
        try:
            arr = arr.astype(dtype)
        except (TypeError, ValueError) as err:  # 'eye', objects: name the argument
            raise ValueError(
                f"{name}: expected a numeric array, got {arr.dtype} {tuple(arr.shape)} ({err})"
            ) from None
    return np.ascontiguousarray(arr)


def like(result: np.ndarray, ref: Any) -> ArrayLike:
    """Returns numpy `result` as the kind of `ref`: a torch tensor on `ref`'s device, else numpy."""
    if is_tensor(ref):
        out = torch.from_numpy(np.ascontiguousarray(result))
        return out.to(ref.device) if ref.device.type != "cpu" else out
    return result


def float_dtype(*arrays: np.ndarray) -> type:
    """float64 if any input is float64 (it keeps its precision), else float32."""
    return np.float64 if any(a.dtype == np.float64 for a in arrays) else np.float32


def as_float_vector(values: Sequence[float], name: str, length: int) -> np.ndarray:
    """Checks a config vector such as voxel_size (3,) or point_cloud_range (6,); float64."""
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.shape[0] != length:
        raise ValueError(f"{name}: expected {length} values, got {arr.shape[0]} ({list(values)})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: values must be finite, got {arr.tolist()}")
    return arr


def box_rows(values: Any, count: int, min_width: int = 7) -> np.ndarray:
    """Boxes values (count, C) as float64 (count, C); with no boxes (count 0, or any shape
    holding no element: ``[]``, (0,), (0, 9)) a (0, max(C, min_width)) array, which numpy's
    ``reshape(0, -1)`` cannot infer."""
    arr = np.asarray(values, np.float64)
    if count == 0 or arr.size == 0:
        width = arr.shape[-1] if arr.ndim == 2 else 0
        return np.zeros((0, max(width, min_width)))
    return arr.reshape(int(count), -1)
