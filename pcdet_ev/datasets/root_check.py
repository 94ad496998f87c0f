"""What a dataset root holds, read as its loader reads it: `check_root` (tools/check_dataset.py).

For each split the config names it builds the loader (the split file, every info pkl, their
checks) and reads the split's first `frames` samples whole (points, image, events, labels; 0:
every sample), so every file-level problem a training run would meet on them shows up, in the
loader's own one-line message. It reports what it found (sequences, frames, label times, info
fields, the event files present and the one the config reads, image and event sizes, the time
unit of `time_stamp`) and flags what a user can act on.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, List, Mapping, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from ..registry import DATASET
from ..utils.cli import USER_ERRORS
from ..utils.frames import frame_id_of

__all__ = ["check_root"]

_MAX_SHOWN = 5  # problem lines per split


def check_root(
    data_cfg: Mapping, class_names: Sequence[str], frames: int = 1, progress: bool = False
) -> Tuple[List[str], bool]:
    """(report lines, whether every split of DATA_SPLIT loads and reads its first `frames`
    samples (0: every sample))."""
    splits = data_cfg.get("DATA_SPLIT") or {"train": "train", "test": "val"}
    names = list(dict.fromkeys(splits.values() if isinstance(splits, Mapping) else [splits]))
    lines = [f"DATA_PATH {data_cfg['DATA_PATH']} ({data_cfg['DATASET']})"]
    ok = True
    for split in names:
        split_lines, split_ok = _check_split(data_cfg, class_names, str(split), frames, progress)
        lines += split_lines
        ok = ok and split_ok
    lines.append("OK: the root will load" if ok else "FAILED: fix the lines marked 'problem'")
    return lines, ok


def _check_split(
    data_cfg: Mapping, class_names: Sequence[str], split: str, frames: int, progress: bool
) -> Tuple[List[str], bool]:
    cfg = copy.deepcopy(dict(data_cfg))
    cfg["DATA_SPLIT"] = {"train": split, "test": split}
    try:  # test mode: no augmentation, the sample is the one on disk
        ds = DATASET.build(cfg, class_names=list(class_names), training=False)
    except USER_ERRORS as err:
        return [f"[{split}] problem: the split does not load: {err}"], False
    lines = [f"[{split}] split file {ds.split_file(split)}"]
    lines.append(
        f"[{split}] {len(ds.sequences)} sequences in {ds.data_root}, {len(ds.infos)} frames"
        + (" (each sequence's last frame dropped: DROP_LAST_FRAME)" if ds.drop_last_frame else "")
    )
    info = ds.infos[0]
    fields = sorted(k for k in info if not str(k).startswith("_"))
    lines.append(f"[{split}] {len(info['annos'])} label times per frame; info fields: {fields}")
    lines += [f"[{split}] {line}" for line in _time_lines(ds)]
    lines += [f"[{split}] {line}" for line in _event_file_lines(ds, Path(info["_seq_dir"]))]
    count = len(ds) if frames <= 0 else min(int(frames), len(ds))
    failed, first = [], None
    for k in tqdm(range(count), desc=f"{split} frames", disable=not progress):
        try:
            sample = ds[k]
            first = sample if first is None else first
        except USER_ERRORS as err:
            failed.append(
                f"[{split}] problem: frame {frame_id_of(ds.infos[k])} does not read: {err}"
            )
    if failed:
        shown = failed[:_MAX_SHOWN]
        more = len(failed) - len(shown)
        tail = [f"[{split}] ... and {more} more frames that do not read"] if more > 0 else []
        return lines + shown + tail, False
    lines.append(f"[{split}] {count} of {len(ds)} frames read whole")
    sample = first
    h, w = sample["images"].shape[1:]
    shown = f"image {h} x {w} (IMAGE_SCALE {ds.image_scale})"
    if "event_voxels" in sample:
        grids = sample["event_voxels"]
        shown += f", event grids {tuple(grids.shape[1:])} at {grids.shape[0]} blind times"
    lines.append(f"[{split}] first frame: {len(sample['points'])} points, {shown}")
    return lines, True


def _time_lines(ds: Any) -> List[str]:
    """The unit of time_stamp, from its values and the spacing of one sequence's frames."""
    stamps = [
        info.get("time_stamp") for info in ds.infos if info["_seq_dir"] == ds.infos[0]["_seq_dir"]
    ]
    if any(s is None for s in stamps):
        return ["time_stamp: absent (the event windows start at each interval's own clock)"]
    values = np.asarray(stamps, dtype=np.float64)
    kind = "absolute (epoch) microseconds" if values[0] > 1e14 else "microseconds from a start"
    lines = [f"time_stamp: {kind}, first {int(values[0])}"]
    if len(values) > 1:
        step = float(np.median(np.diff(values)))
        note = f"frames {step:.0f} apart"
        if not 0.5 * ds.period_us <= step <= 2.0 * ds.period_us:
            note = (
                f"problem?: frames {step:.0f} apart, but EVENTS.PERIOD_US is {ds.period_us:.0f}"
                " (time_stamp in another unit than microseconds?)"
            )
        lines.append(note)
    return lines


def _event_file_lines(ds: Any, seq_dir: Path) -> List[str]:
    """The event files of the first sequence, and the source the config reads."""
    lines = []
    for folder in ("raw_events", "voxel"):
        files = (
            sorted(p.name for p in (seq_dir / folder).glob("*"))
            if (seq_dir / folder).is_dir()
            else []
        )
        shown = f"{len(files)} files ({', '.join(files[:3])}{', ...' if len(files) > 3 else ''})"
        lines.append(f"{seq_dir.name}/{folder}/: {shown if files else 'absent'}")
    lines.append(f"EVENTS.SOURCE {ds.event_source} (the files read for each frame)")
    per_time = getattr(ds, "uses_blind_time_files", None)
    if ds.event_source == "raw" and per_time is not None and ds.infos:
        info = ds.infos[0]
        if per_time(info, seq_dir, int(info["sample_idx"])):
            lines.append(
                f"EVENTS.RAW_FILES {ds.raw_files}: raw_events/ read per blind time "
                "({N+1:04d}_{j}.npz, the official naming: each file gridded whole)"
            )
        else:
            lines.append(f"EVENTS.RAW_FILES {ds.raw_files}: raw_events/ read per frame (NNNN.npz)")
    return lines
