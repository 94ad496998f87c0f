"""Frame ids and label times of the 100 FPS infos, shared by the datasets and the evaluation.

These helpers sit below ``datasets/`` and ``evaluation/`` so a loader can name its frames and
label times without importing the evaluation (and the metric kernels it loads).
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Tuple

BLIND_TIMES: Tuple[float, ...] = tuple(i / 10 for i in range(10))


def frame_id_of(info: Mapping[str, Any]) -> str:
    """The frame id of an info dict: ``info["frame_id"]`` if present, else
    ``f"{sequence_name}_{sample_idx:03d}"`` (OpenPCDet's Waymo frame id)."""
    if "frame_id" in info:
        return str(info["frame_id"])
    if "sequence_name" not in info or "sample_idx" not in info:
        raise ValueError(
            "info: needs 'frame_id' or both 'sequence_name' and 'sample_idx' to name the frame, "
            f"has keys {sorted(info)}"
        )
    sample_idx = info["sample_idx"]
    try:
        return f"{info['sequence_name']}_{int(sample_idx):03d}"
    except (TypeError, ValueError):
        return f"{info['sequence_name']}_{sample_idx}"


def time_to_index(t: float, num_steps: int = 10) -> int:
    """The label index of time t in [0, 1) when an interval has `num_steps` labels (t = i / n)."""
    value = float(t) * num_steps
    index = int(round(value)) if math.isfinite(value) else -1
    if index < 0 or abs(value - index) > 1e-6 or index >= num_steps:
        labels = [round(i / num_steps, 6) for i in range(num_steps)]
        raise ValueError(f"t = {t}: not a label time of the 100 FPS infos (one of {labels})")
    return index


def index_to_time(index: int, num_steps: int = 10) -> float:
    """The label time of index `index` (i / n, rounded to 6 decimals so 0.3 prints as 0.3)."""
    return round(index / num_steps, 6)
