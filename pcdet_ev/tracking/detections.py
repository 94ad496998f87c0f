"""The per-frame detections the tracker and the blind-time baselines take, and their checks.

``Detections`` maps frame_id (``utils.frames.frame_id_of``) to {name (K,), score (K,),
boxes_lidar (K, 7 + C)} in that frame's LiDAR frame; ``check_detections`` validates one entry.
A frame missing from the mapping has no detections (``frame_detections`` counts it).
"""

from __future__ import annotations

import warnings
from typing import Any, Dict, Mapping, Optional

import numpy as np

from ..utils.array_utils import as_numpy

__all__ = [
    "Detections",
    "check_box_array",
    "check_detections",
    "check_field_1d",
    "frame_detections",
    "warn_missing",
]

Detections = Mapping[str, Mapping[str, Any]]


def check_field_1d(value: Any, where: str, field: str, length: Optional[int]) -> np.ndarray:
    try:
        arr = as_numpy(value, f"{where}: field '{field}'")
    except TypeError as err:
        raise ValueError(str(err)) from err
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise ValueError(f"{where}: field '{field}': expected shape (K,), got {arr.shape}")
    if length is not None and len(arr) != length:
        raise ValueError(
            f"{where}: field '{field}': expected {length} values (one per box), got {len(arr)}"
        )
    return arr


def check_box_array(value: Any, where: str, field: str) -> np.ndarray:
    try:
        arr = as_numpy(value, f"{where}: field '{field}'", dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: field '{field}': not a numeric array ({err})") from err
    if arr.ndim == 2 and arr.shape[0] == 0:
        arr = arr.reshape(0, max(arr.shape[1], 7))
    elif arr.size == 0:
        arr = arr.reshape(0, 7)
    if arr.ndim != 2 or arr.shape[1] < 7:
        raise ValueError(f"{where}: field '{field}': expected shape (K, >=7), got {arr.shape}")
    if not np.all(np.isfinite(arr[:, :7])):
        raise ValueError(f"{where}: field '{field}': contains non-finite values")
    bad = np.flatnonzero(np.any(arr[:, 3:6] <= 0, axis=1))
    if bad.size:
        k = int(bad[0])
        raise ValueError(
            f"{where}: field '{field}': box {k} has size (dx, dy, dz) = "
            f"{tuple(float(v) for v in arr[k, 3:6])}, expected every size > 0 ({bad.size} such)"
        )
    return arr


def check_detections(det: Any, where: str) -> Dict[str, np.ndarray]:
    """Validates one detection dict {name (K,), score (K,) in [0, 1], boxes_lidar (K, >=7),
    finite, sizes > 0}.

    Returns {name (K,) str, score (K,) float64, boxes_lidar (K, 7) float64}; `where` names the
    entry in error messages.
    """
    if not isinstance(det, Mapping):
        raise ValueError(f"{where}: expected a dict, got {type(det).__name__}")
    for field in ("name", "score", "boxes_lidar"):
        if field not in det:
            raise ValueError(f"{where}: missing field '{field}' (has {sorted(map(str, det))})")
    boxes = check_box_array(det["boxes_lidar"], where, "boxes_lidar")
    names = check_field_1d(det["name"], where, "name", len(boxes)).astype(str)
    scores = check_field_1d(det["score"], where, "score", len(boxes))
    if not np.issubdtype(scores.dtype, np.number) or not np.all(np.isfinite(scores)):
        raise ValueError(f"{where}: field 'score': expected finite numbers, got {scores[:5]}")
    out = np.flatnonzero((scores < 0) | (scores > 1))
    if out.size:
        raise ValueError(
            f"{where}: field 'score': expected confidences in [0, 1], got {float(scores[out[0]])} "
            f"(box {int(out[0])}; {out.size} outside; logits? apply a sigmoid first)"
        )
    return {"name": names, "score": scores.astype(np.float64), "boxes_lidar": boxes[:, :7]}


def frame_detections(
    detections: Detections, frame_id: str, missing: Dict[str, None]
) -> Dict[str, np.ndarray]:
    """`detections[frame_id]` checked, or no detections (recording frame_id in `missing`)."""
    if frame_id not in detections:
        missing[frame_id] = None
        return check_detections({"name": [], "score": [], "boxes_lidar": []}, "empty")
    return check_detections(detections[frame_id], f"detections['{frame_id}']")


def warn_missing(missing: Dict[str, None], where: str) -> None:
    """One warning naming how many frames `frame_detections` found missing."""
    if missing:
        warnings.warn(
            f"{where}: {len(missing)} frames have no entry in detections and count as no "
            f"detections (first: '{next(iter(missing))}')",
            stacklevel=3,
        )
