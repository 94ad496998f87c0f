"""Checks of what a dataset reads, by kind, shared by every loader (EvWaymoDataset and
DSEC3DODDataset, through EventDataset) and by tools/eval_predictions.py.

Each check raises one ValueError (FileNotFoundError for a missing file) whose message names the
file, the sample and the field, so a bad input never becomes a silently wrong sample:
    read_split_file   exists, decodes as UTF-8, lists at least one sequence, each once
    check_info_list   an info pkl holds a non-empty list of info dicts
    annos_as_list     `annos` stored as a 1-D object array (the official loaders accept it) -> list
    check_label_times an info's `annos` has one dict per label time, as many as expected, and
                      its `time_stamp_at_t` (when present) agrees: same count, first = time_stamp,
                      increasing, t_j - t_0 = j / n of the period (within a quarter step)
    check_anno        one anno dict: name, gt_boxes_lidar, obj_ids of one length G, boxes via
    check_gt_boxes    (G, >= 7) numeric, finite, sizes dx, dy, dz > 0
    check_num_samples a split of zero samples is an error naming the split file and data path
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, List, Mapping, Optional, Sequence

import numpy as np

__all__ = [
    "annos_as_list",
    "check_anno",
    "check_gt_boxes",
    "check_info_list",
    "check_label_times",
    "check_num_samples",
    "read_split_file",
]

BOX_FIELDS = ("x", "y", "z", "dx", "dy", "dz", "heading", "vx", "vy")


def read_split_file(path: Path, data_path: Optional[Path] = None) -> List[str]:
    """The sequence names of a split file (one per line, blank lines skipped, a `.tfrecord`
    suffix removed as the official lists carry it)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: split file not found")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{path}: split file is not UTF-8 text (byte {err.start}); expected one sequence "
            "name per line"
        ) from None
    if "\x00" in text:
        raise ValueError(f"{path}: split file holds NUL bytes (a binary file?)")
    names: List[str] = []
    first_line = {}
    for line_no, line in enumerate(text.splitlines(), start=1):
        name = line.strip()
        if not name:
            continue
        if name.endswith(".tfrecord"):
            name = name[: -len(".tfrecord")]
        if name in first_line:
            raise ValueError(
                f"{path}: sequence {name!r} listed twice (lines {first_line[name]} and {line_no})"
            )
        first_line[name] = line_no
        names.append(name)
    if not names:
        where = f" (DATA_PATH {data_path})" if data_path is not None else ""
        raise ValueError(f"{path}: split file lists no sequences{where}")
    return names


def check_info_list(infos: Any, path: Path) -> None:
    """An info pkl's content: a non-empty list of info dicts."""
    if not isinstance(infos, list) or not all(isinstance(i, Mapping) for i in infos):
        raise ValueError(f"{path}: expected a list of info dicts, got {type(infos).__name__}")
    if not infos:
        raise ValueError(f"{path}: the info list is empty (no frames)")


def annos_as_list(info: Mapping) -> Mapping:
    """The info with `annos` as a list: the official Ev-3DOD loaders wrap `annos` with
    np.array themselves, so a pkl may hold it as a 1-D object array of anno dicts."""
    annos = info.get("annos")
    if isinstance(annos, np.ndarray) and annos.dtype == object and annos.ndim == 1:
        return {**info, "annos": list(annos)}
    return info


def check_label_times(
    info: Mapping, where: str, expected: Optional[int], period_us: float = 100000.0
) -> int:
    """The number of label times of a 100 FPS info (len(annos)), checked against `expected`
    (None: any) and against `time_stamp_at_t` when the info carries it; returns it."""
    annos = info.get("annos")
    if not isinstance(annos, Sequence) or isinstance(annos, (str, Mapping)) or not annos:
        raise ValueError(f"{where}: 'annos' must be a list of anno dicts (100 FPS infos)")
    n = len(annos)
    if expected is not None and n != int(expected):
        raise ValueError(
            f"{where}: 'annos' has {n} label times, expected {int(expected)} (LABEL_STEPS; "
            f"labels at t = 0, 1/{int(expected)}, ... of the period)"
        )
    stamps = info.get("time_stamp_at_t")
    if stamps is None:
        return n
    try:
        ts = np.asarray(stamps, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: time_stamp_at_t is not a list of numbers") from None
    if len(ts) != n:
        raise ValueError(f"{where}: time_stamp_at_t has {len(ts)} times but 'annos' has {n}")
    if not np.all(np.isfinite(ts)):
        raise ValueError(f"{where}: time_stamp_at_t holds non-finite values")
    t0 = float(info.get("time_stamp", ts[0]))
    frac = (ts - t0) / float(period_us)
    want = np.arange(n) / n
    bad = np.flatnonzero(np.abs(frac - want) > 0.25 / n)
    if len(bad):
        j = int(bad[0])
        raise ValueError(
            f"{where}: time_stamp_at_t[{j}] = {ts[j]:.0f} us is {frac[j] * period_us:.0f} us "
            f"after time_stamp, expected {want[j] * period_us:.0f} us ({n} label times over "
            f"PERIOD_US {period_us:g}): the times do not match the number of annos"
        )
    return n


def check_gt_boxes(boxes: Any, where: str, width: int = 7, hint: str = "") -> np.ndarray:
    """(G, >= width) float64 boxes [x, y, z, dx, dy, dz, heading, ...]: numeric, the first
    `width` columns finite, dx, dy, dz > 0. G = 0 is valid."""
    try:
        arr = np.asarray(boxes)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: not an array ({err})") from None
    if arr.size == 0:
        return np.zeros((0, max(width, 7)), np.float64)
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{where}: expected numeric boxes, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] < width:
        raise ValueError(f"{where}: expected shape (G, >= {width}){hint}, got {arr.shape}")
    arr = arr.astype(np.float64, copy=False)
    used = arr[:, :width]
    bad = np.argwhere(~np.isfinite(used))
    if len(bad):
        g, c = (int(v) for v in bad[0])
        raise ValueError(
            f"{where}[{g}, {c}] ({BOX_FIELDS[c] if c < len(BOX_FIELDS) else c}): non-finite "
            f"value {used[g, c]}"
        )
    bad = np.argwhere(arr[:, 3:6] <= 0)
    if len(bad):
        g, c = int(bad[0][0]), int(bad[0][1]) + 3
        raise ValueError(
            f"{where}[{g}, {c}] ({BOX_FIELDS[c]}): box size {arr[g, c]:g} m, expected > 0"
        )
    return arr


def check_anno(anno: Any, where: str, width: int = 7, hint: str = "") -> None:
    """One anno dict (one label time): fields name, gt_boxes_lidar, obj_ids of one length G;
    boxes by check_gt_boxes (`width` 9 when the velocity columns are read)."""
    if not isinstance(anno, Mapping):
        raise ValueError(f"{where}: expected an anno dict, got {type(anno).__name__}")
    for key in ("name", "gt_boxes_lidar", "obj_ids"):
        if key not in anno:
            raise ValueError(f"{where} has no field {key!r}")
    boxes = check_gt_boxes(anno["gt_boxes_lidar"], f"{where}.gt_boxes_lidar", width, hint)
    for key in ("name", "obj_ids"):
        n = len(np.atleast_1d(np.asarray(anno[key])))
        if n != len(boxes):
            raise ValueError(f"{where}.{key}: {n} entries for {len(boxes)} gt_boxes_lidar")


def check_num_samples(n: int, split_file: Path, data_path: Path, note: str = "") -> None:
    """A dataset split must hold at least one sample."""
    if n == 0:
        raise ValueError(f"{split_file}: the split has 0 samples (DATA_PATH {data_path}){note}")
