"""Max over contiguous row segments (numba, one CPU core): the max pooling of a ball query's
(query, hit) pairs at test time (``roi_grid_pool.StackSAModuleMSG.forward_planned``).

``segment_max(values, starts) -> (P, C)``: row p is the element-wise max of
``values[starts[p]:starts[p + 1]]`` (values (N, C) float, starts (P + 1,) int, non-decreasing,
``starts[0] == 0``, ``starts[P] == N``); an empty segment gives zeros. Equal to
``scatter_reduce(..., "amax", include_self=False)`` into zeros with each row's segment as its
index, about twice as fast on this machine (torch's scatter is generic over any index order).
Torch (CPU or not: a non-CPU tensor takes the scatter) or numpy in, the same kind out. Not
differentiable: for inference only.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from numba import njit

__all__ = ["segment_max"]


@njit(cache=True, fastmath=True)
def _segment_max(values, starts, out):
    channels = values.shape[1]
    for p in range(starts.shape[0] - 1):
        a, b = starts[p], starts[p + 1]
        if a == b:
            continue
        for c in range(channels):
            out[p, c] = values[a, c]
        for r in range(a + 1, b):
            for c in range(channels):
                v = values[r, c]
                if v > out[p, c]:
                    out[p, c] = v


def segment_max(values: Any, starts: Any) -> Any:
    """Element-wise max (P, C) of the row segments values[starts[p]:starts[p + 1]] of values
    (N, C) float, starts (P + 1,) int non-decreasing from 0 to N; zeros for an empty segment."""
    is_torch = isinstance(values, torch.Tensor)
    starts_np = (starts.cpu().numpy() if isinstance(starts, torch.Tensor) else
                 np.asarray(starts)).astype(np.int64, copy=False)  # fmt: skip
    if values.ndim != 2:
        raise ValueError(f"segment_max: values: expected (N, C), got shape {tuple(values.shape)}")
    if starts_np.ndim != 1 or len(starts_np) < 1:
        raise ValueError(f"segment_max: starts: expected (P + 1,), got shape {starts_np.shape}")
    n = int(values.shape[0])
    if starts_np[0] != 0 or starts_np[-1] != n or np.any(np.diff(starts_np) < 0):
        raise ValueError(
            f"segment_max: starts: expected non-decreasing offsets from 0 to N = {n}, got "
            f"{starts_np[0]} ... {starts_np[-1]}"
        )
    num_segments = len(starts_np) - 1
    if is_torch and values.device.type != "cpu":
        counts = torch.as_tensor(np.diff(starts_np), device=values.device)
        rows = torch.repeat_interleave(torch.arange(num_segments, device=values.device), counts)
        out = values.new_zeros(num_segments, values.shape[1])
        return out.scatter_reduce_(0, rows[:, None].expand(-1, values.shape[1]), values, "amax",
                                   include_self=False)  # fmt: skip
    arr = values.detach().contiguous().numpy() if is_torch else np.ascontiguousarray(values)
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"segment_max: values: expected a float array, got {arr.dtype}")
    out_np = np.zeros((num_segments, arr.shape[1]), dtype=arr.dtype)
    if n:
        _segment_max(arr, starts_np, out_np)
    return torch.from_numpy(out_np) if is_torch else out_np
