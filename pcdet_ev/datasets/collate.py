"""How `DatasetTemplate.collate_batch` batches each sample key: COLLATE_RULES maps a key to a
small named rule, (the B per-sample values of that key, the key for errors) -> the batched
value. Every sample key of the loaders has an entry; there is no fallback, so a key a loader
adds without a rule fails loudly instead of being stacked (or dropped) by accident. The shapes
and dtypes the rules give are the table of docs/BATCH_DICT.md.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Sequence

import numpy as np

__all__ = [
    "COLLATE_RULES",
    "concat",
    "concat_with_batch_index",
    "list_of",
    "one_flag",
    "pad_boxes",
    "pad_ids",
    "per_t_pad_boxes",
    "per_t_pad_ids",
    "stack",
    "str_array",
]


def concat(values: Sequence[np.ndarray], key: str) -> np.ndarray:
    """B arrays (N_b, ...) -> (sum N_b, ...), same dtype (voxels, voxel_num_points)."""
    return np.concatenate(values, axis=0)


def concat_with_batch_index(values: Sequence[np.ndarray], key: str) -> np.ndarray:
    """B arrays (N_b, C) -> (sum N_b, 1 + C), same dtype, the sample index b as column 0."""
    return np.concatenate(
        [
            np.pad(v, ((0, 0), (1, 0)), mode="constant", constant_values=i)
            for i, v in enumerate(values)
        ],
        axis=0,
    )


def pad_boxes(values: Sequence[np.ndarray], key: str) -> np.ndarray:
    """B arrays (G_b, W) -> (B, max(max G_b, 1), W) float32 with all-zero padding rows."""
    widths = {b.shape[1] for b in values}
    if len(widths) != 1:
        raise ValueError(f"{key}: samples have different box widths {sorted(widths)}")
    max_g = max(max(len(b) for b in values), 1)
    out = np.zeros((len(values), max_g, widths.pop()), dtype=np.float32)
    for k, b in enumerate(values):
        out[k, : len(b)] = b
    return out


def pad_ids(values: Sequence[np.ndarray], key: str) -> np.ndarray:
    """B arrays (G_b,) int -> (B, max(max G_b, 1)) int64, 0 as padding (ids start at 1)."""
    out = np.zeros((len(values), max(max(len(v) for v in values), 1)), dtype=np.int64)
    for k, v in enumerate(values):
        out[k, : len(v)] = v
    return out


def _columns_per_t(values: Sequence[Sequence[Any]], key: str) -> List[List[Any]]:
    """B lists over T -> T lists over B (ValueError when the samples' T differ)."""
    lengths = {len(v) for v in values}
    if len(lengths) != 1:
        raise ValueError(
            f"{key}: samples carry different numbers of blind times {sorted(lengths)}; use a "
            "fixed count (BLIND_TIMES)"
        )
    return [[v[t] for v in values] for t in range(lengths.pop())]


def per_t_pad_boxes(values: Sequence[Sequence[np.ndarray]], key: str) -> List[np.ndarray]:
    """B lists over T of (G_t, W) -> list over T of (B, max G_t, W) float32 (pad_boxes per t)."""
    return [pad_boxes(col, f"{key}[{t}]") for t, col in enumerate(_columns_per_t(values, key))]


def per_t_pad_ids(values: Sequence[Sequence[np.ndarray]], key: str) -> List[np.ndarray]:
    """B lists over T of (G_t,) int -> list over T of (B, max G_t) int64 (pad_ids per t)."""
    return [pad_ids(col, f"{key}[{t}]") for t, col in enumerate(_columns_per_t(values, key))]


def stack(values: Sequence[np.ndarray], key: str) -> np.ndarray:
    """B arrays of one shape S -> (B, *S), same dtype."""
    try:
        return np.stack(values, axis=0)
    except ValueError as err:
        raise ValueError(f"collate_batch: cannot stack key {key!r}: {err}") from None


def list_of(values: Sequence[Any], key: str) -> List[Any]:
    """B values of any kind (strings, Calibration objects, dicts) -> a list of B, unchanged."""
    return list(values)


def str_array(values: Sequence[str], key: str) -> np.ndarray:
    """B strings -> (B,) str array (OpenPCDet's frame_id)."""
    return np.array(values)


def one_flag(values: Sequence[Any], key: str) -> bool:
    """B bools that must agree (a pipeline setting, not per-sample data) -> one bool."""
    flags = {bool(v) for v in values}
    if len(flags) != 1:
        raise ValueError(f"collate_batch: key {key!r} differs between samples")
    return flags.pop()


COLLATE_RULES: Dict[str, Callable[[Any, str], Any]] = {
    "points": concat_with_batch_index,
    "voxel_coords": concat_with_batch_index,
    "events": concat_with_batch_index,
    "voxels": concat,
    "voxel_num_points": concat,
    "gt_boxes": pad_boxes,
    "gt_obj_ids": pad_ids,
    "gt_boxes_seq": per_t_pad_boxes,
    "gt_obj_ids_seq": per_t_pad_ids,
    "images": stack,
    "event_voxels": stack,
    "event_counts": stack,
    "blind_times": stack,
    "ego_motion": stack,
    "track_prior": pad_boxes,
    "image_shape": stack,
    "calib_K": stack,
    "T_cam_lidar": stack,
    "aug_matrix": stack,
    "calib": list_of,
    "gt_names": list_of,
    "gt_names_seq": list_of,
    "metadata": list_of,
    "frame_id": str_array,
    "use_lead_xyz": one_flag,
}
