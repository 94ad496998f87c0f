"""Writes synthetic sequences in the official Ev-Waymo layout (docs/DATASETS.md).

```
OUT/
  ImageSets/train_sample.txt, val_sample.txt   one sequence name per line
  <seq>/lidar_fov/NNNN.npy        (N, 4) float32 x, y, z, intensity; LiDAR frame of frame NNNN
  <seq>/image_0/NNNN.png          (H, W, 3) uint8 (grey replicated), gamma-encoded
  <seq>/raw_events/NNNN.npz       key 'data': (E, 4) float64 columns (x, y, p, t) of the interval
                                  [t_N, t_N+1) that starts at frame NNNN = N; x column, y row,
                                  p in {0, 1}, t integer microseconds from the sequence start
                                  (whole numbers stored as float64, exact), sorted by t
  <seq>/voxel/{N+1:04d}_{j}.npz   optional, key 'voxel': (5, H, W) float32, events of
                                  [t_N, t_N + j * 10 ms), j = 1..9 (window_voxel_grids, time
                                  normalised over the window, non-zero cells normalised)
  <seq>/oracle/lidar_fov/NNNN_j.npy, oracle/image_0/NNNN_j.png   optional: sensors at
                                  t_N + j * 10 ms, j = 1..9, points in the LiDAR frame at that t
  <seq>/<seq>_fov_bbox_lidar_check.pkl               list of 10 FPS infos (one per frame)
  <seq>/<seq>_interpolate_fov_bbox_lidar_check.pkl   the same infos, annos = list of 10 dicts
  stats.json                      per split, pcdet_ev.datasets.synthetic.stats (manoeuvres,
                                  ego turns, births, image motion)
```
With ``GeneratorConfig.labels_only`` (world v2, ``--labels-only``) only ImageSets/, the two
info pkls and stats.json are written: the labels and poses the full dataset would hold (they
depend on the scene and the LiDAR, not on the cameras), for statistics and tracker benchmarks
on many sequences; the loaders cannot read such a root (no sensor files).

Info fields: ``sample_idx`` (int frame index), ``sequence_name``, ``sequence_len``,
``time_stamp`` (int us), ``pose`` (4, 4) float64 world_from_lidar, ``lidar_path`` /
``event_path`` / ``image['image_0_path']`` (relative to OUT), ``image`` {``image_shape_0``
(H, W), ``image_0_extrinsic`` (4, 4) camera -> vehicle (Waymo axes), ``image_0_intrinsic``
(3, 4)}, ``annos`` {``name`` (G,) str, ``gt_boxes_lidar`` (G, 9) float32 [x, y, z, dx, dy, dz,
heading, vx, vy], ``obj_ids`` (G,) str unique in the dataset, ``difficulty`` (G,) int32 (1 or
2), ``num_points_in_gt`` (G,) int32}. The 100 FPS infos add ``pose_at_t`` (10, 4, 4) and
``time_stamp_at_t`` (10,) int us; their boxes at every t are in the LiDAR frame of
``time_stamp`` (the active frame). World v2 (``GeneratorConfig.generator == 2``) adds
``blind_time_births`` (B,) str (the obj_ids labelled at some t > 0 of the interval, with
LiDAR points, but not at t = 0) and ``event_max_px_per_step`` (float, the largest image
motion between two samples of any event pixel in the interval). With
``GeneratorConfig.label_frame == "sensor_at_t"`` (v2's default) the boxes at label time j
are in the LiDAR frame at that time (``pose_at_t[j]``), and the info says so in
``label_frame``.
"""

from __future__ import annotations

import copy
import json
import multiprocessing
import os
import pickle
import secrets
import shutil
from dataclasses import replace
from typing import Iterable, List, Optional, Sequence, Tuple

import numpy as np
from PIL import Image

from ..events import Events, cumulative_windows, window_voxel_grids
from .generate import (
    LABEL_STEPS,
    PERIOD_US,
    FrameRecord,
    GeneratorConfig,
    camera_model,
    generate_sequence,
)

__all__ = ["sequence_names", "sequence_seed", "write_dataset", "write_sequence"]

NUM_BINS = 5
_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def sequence_seed(seed: int, index: int) -> int:
    """Seed of sequence `index` of a dataset generated with `seed` (independent streams)."""
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(index)]).generate_state(1)[0])


def sequence_names(seed: int, count: int) -> List[str]:
    """Names of the sequences 0..count-1 of a dataset generated with `seed`."""
    return [f"segment-synth{int(seed) & 0xFFFFFFFF}_{i:04d}" for i in range(count)]


def _write_png(path: str, image: np.ndarray) -> None:
    Image.fromarray(image).save(path, compress_level=1)


def _save_frame(root: str, seq: str, rec: FrameRecord, config: GeneratorConfig, voxels: bool):
    base = os.path.join(root, seq)
    name = f"{rec.index:04d}"
    np.save(os.path.join(base, "lidar_fov", name + ".npy"), rec.points.astype(np.float32))
    _write_png(os.path.join(base, "image_0", name + ".png"), rec.image)
    np.savez_compressed(os.path.join(base, "raw_events", name + ".npz"), data=rec.events)
    ev_name = f"{rec.index + 1:04d}"  # the official voxel files of frame N are named N + 1
    if voxels:
        h, w = config.image_shape
        ev = rec.events
        events = Events(ev[:, 0].astype(np.int32), ev[:, 1].astype(np.int32),
                        ev[:, 3].astype(np.int64), ev[:, 2].astype(np.int8))  # fmt: skip
        times = [j / LABEL_STEPS for j in range(1, LABEL_STEPS)]
        windows = cumulative_windows(rec.time_stamp_us, PERIOD_US, times)
        grids = window_voxel_grids(events, windows, NUM_BINS, h, w)
        for j in range(1, LABEL_STEPS):
            path = os.path.join(base, "voxel", f"{ev_name}_{j}.npz")
            np.savez_compressed(path, voxel=grids[j - 1])
    for j, (pts, img) in enumerate(zip(rec.oracle_points, rec.oracle_images), start=1):
        np.save(os.path.join(base, "oracle", "lidar_fov", f"{name}_{j}.npy"), pts)
        _write_png(os.path.join(base, "oracle", "image_0", f"{name}_{j}.png"), img)


def _info(seq: str, rec: FrameRecord, config: GeneratorConfig, n_frames: int) -> dict:
    intrinsic, extrinsic, _ = camera_model(config)
    name = f"{rec.index:04d}"
    return {
        "sample_idx": rec.index,
        "sequence_name": seq,
        "sequence_len": n_frames,
        "time_stamp": rec.time_stamp_us,
        "pose": rec.pose.astype(np.float64),
        "lidar_path": f"{seq}/lidar_fov/{name}.npy",
        "event_path": f"{seq}/raw_events/{name}.npz",
        "image": {
            "image_shape_0": tuple(int(v) for v in config.image_shape),
            "image_0_extrinsic": extrinsic,
            "image_0_intrinsic": intrinsic,
            "image_0_path": f"{seq}/image_0/{name}.png",
        },
    }


def write_sequence(
    root: str, seq: str, seed: int, config: GeneratorConfig, voxels: bool = False
) -> dict:
    """Generates and writes one sequence under root/seq; returns stats {frames, substeps,
    events} (v2: and max_px_per_step per interval). Infos are written last, so a sequence
    with pkl files is complete."""
    base = os.path.join(root, seq)
    dirs = ["lidar_fov", "image_0", "raw_events"] + (["voxel"] if voxels else [])
    if config.labels_only:
        dirs = []
    elif config.oracle:
        dirs += [os.path.join("oracle", "lidar_fov"), os.path.join("oracle", "image_0")]
    os.makedirs(base, exist_ok=True)
    for d in dirs:
        os.makedirs(os.path.join(base, d), exist_ok=True)
    infos, infos_100, substeps, n_events, worst_px = [], [], [], 0, []
    if config.generator == 2:
        from .generate_v2 import generate_city_sequence as frames
    else:
        frames = generate_sequence
    for rec in frames(seed, seq, config):
        if not config.labels_only:
            _save_frame(root, seq, rec, config, voxels)
        info = _info(seq, rec, config, config.frames)
        info_100 = copy.deepcopy(info)
        info["annos"] = rec.annos[0]
        info_100["annos"] = rec.annos
        info_100["pose_at_t"] = rec.pose_at_t
        info_100["time_stamp_at_t"] = np.array(
            [rec.time_stamp_us + j * PERIOD_US // LABEL_STEPS for j in range(LABEL_STEPS)],
            dtype=np.int64,
        )
        if config.label_frame != "active":
            info_100["label_frame"] = config.label_frame
        if config.generator == 2:
            info_100["blind_time_births"] = np.array(rec.births, dtype="<U64")
            info_100["event_max_px_per_step"] = float(rec.max_px_per_step)
            worst_px.append(float(rec.max_px_per_step))
        infos.append(info)
        infos_100.append(info_100)
        substeps.append(rec.substeps)
        n_events += rec.events.shape[0]
    for suffix, data in (("fov_bbox_lidar_check", infos),
                         ("interpolate_fov_bbox_lidar_check", infos_100)):  # fmt: skip
        with open(os.path.join(base, f"{seq}_{suffix}.pkl"), "wb") as f:
            pickle.dump(data, f)
    out = {"frames": len(infos), "substeps": substeps, "events": n_events}
    if worst_px:
        out["max_px_per_step"] = worst_px
    return out


def _init_worker() -> None:
    # one BLAS / torch thread per process: the workers already fill the cores
    import torch

    torch.set_num_threads(1)


def _work(task: Tuple[str, str, int, GeneratorConfig, bool]) -> Tuple[str, dict]:
    root, seq, seed, config, voxels = task
    return seq, write_sequence(root, seq, seed, config, voxels)


def write_dataset(
    out: str,
    sequences: int,
    frames: int = 20,
    seed: int = 0,
    workers: int = 1,
    val: Optional[int] = None,
    oracle: bool = False,
    voxels: bool = False,
    config: Optional[GeneratorConfig] = None,
    progress: bool = True,
    overwrite: bool = False,
) -> dict:
    """Generates `sequences` sequences (the last `val` ones, default a quarter, form the val
    split) into `out`; parallel over sequences with `workers` spawned processes. Returns
    {seq: stats}. Deterministic per (seed, config): worker count and order do not matter.

    An existing non-empty `out` is refused (FileExistsError, nothing changed) unless
    `overwrite`. The dataset is written into a hidden sibling folder `.<name>.partial-*` that
    replaces `out` only once complete (the old content is then removed), so a failed run
    leaves `out` as it was and a killed one leaves at most that sibling, never a half dataset."""
    if sequences < 1:
        raise ValueError(f"sequences: expected >= 1, got {sequences}")
    n_val = sequences // 4 if val is None else int(val)
    if not 0 <= n_val <= sequences:
        raise ValueError(f"val: expected in [0, {sequences}], got {val}")
    if workers < 1:
        raise ValueError(f"workers: expected >= 1, got {workers}")
    config = replace(config or GeneratorConfig(), frames=int(frames), oracle=bool(oracle))
    final = os.path.realpath(out)
    _check_out(out, final, overwrite)
    staging = _staging_dir(final)
    try:
        results = _write_all(staging, sequences, n_val, seed, workers, voxels, config, progress)
        write_stats(staging)
        _move_into_place(staging, final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return results


def _check_out(out: str, final: str, overwrite: bool) -> None:
    if os.path.exists(final) and not os.path.isdir(final):
        raise FileExistsError(f"--out {out}: exists and is not a folder")
    if os.path.isdir(final) and os.listdir(final) and not overwrite:
        raise FileExistsError(
            f"--out {out}: folder exists and is not empty; pass --overwrite (overwrite=True) to "
            "replace it (the old content is removed once the new dataset is complete)"
        )


def _staging_dir(final: str) -> str:
    """A new empty hidden sibling of `final` (same file system, so a rename moves it)."""
    parent, name = os.path.split(final)
    os.makedirs(parent, exist_ok=True)
    path = os.path.join(parent, f".{name}.partial-{os.getpid()}-{secrets.token_hex(4)}")
    os.mkdir(path)  # not mkdtemp: the dataset keeps the umask's permissions
    return path


def _move_into_place(staging: str, final: str) -> None:
    """Replaces `final` (absent, empty or the old dataset) by the complete `staging` folder."""
    if not os.path.lexists(final):
        os.rename(staging, final)
        return
    old = staging + ".old"
    try:
        os.rename(final, old)
    except OSError:  # e.g. a mount point: empty it and move the new content in
        for entry in os.listdir(final):
            path = os.path.join(final, entry)
            if os.path.isdir(path) and not os.path.islink(path):
                shutil.rmtree(path)
            else:
                os.remove(path)
        for entry in os.listdir(staging):
            os.rename(os.path.join(staging, entry), os.path.join(final, entry))
        os.rmdir(staging)
        return
    try:
        os.rename(staging, final)
    except OSError:
        os.rename(old, final)  # put the old dataset back
        raise
    shutil.rmtree(old)


def _write_all(
    out: str,
    sequences: int,
    n_val: int,
    seed: int,
    workers: int,
    voxels: bool,
    config: GeneratorConfig,
    progress: bool,
) -> dict:
    names = sequence_names(seed, sequences)
    os.makedirs(os.path.join(out, "ImageSets"), exist_ok=True)
    splits = {"train": names[: sequences - n_val], "val": names[sequences - n_val :]}
    for split, members in splits.items():
        with open(os.path.join(out, "ImageSets", f"{split}_sample.txt"), "w") as f:
            f.writelines(m + "\n" for m in members)
    tasks = [(out, name, sequence_seed(seed, i), config, voxels) for i, name in enumerate(names)]
    results = {}
    bar = _progress(len(tasks), progress)
    if workers == 1:
        done: Iterable = map(_work, tasks)
        for seq, stats in done:
            results[seq] = stats
            bar.update(1)
    else:
        # one BLAS thread per worker (read when a spawned worker imports numpy): the workers
        # fill the cores, and BLAS threads on top of them spin against each other
        saved = {k: os.environ.get(k) for k in _THREAD_VARS}
        for k in _THREAD_VARS:
            os.environ.setdefault(k, "1")
        try:
            with multiprocessing.get_context("spawn").Pool(workers, _init_worker) as pool:
                for seq, stats in pool.imap_unordered(_work, tasks):
                    results[seq] = stats
                    bar.update(1)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    bar.close()
    return {name: results[name] for name in names}


def write_stats(out: str) -> str:
    """<out>/stats.json: pcdet_ev.datasets.synthetic.stats of each split that has sequences
    ({split: stats}); returns its path."""
    from pathlib import Path

    from .stats import dataset_stats, split_infos

    doc = {}
    for split in ("train", "val"):
        if read_split(out, split):
            doc[split] = dataset_stats(split_infos(Path(out), split))
    path = os.path.join(out, "stats.json")
    with open(path, "w") as f:
        json.dump(doc, f, indent=2)
        f.write("\n")
    return path


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="sequences", unit="seq", disable=not enabled)


def read_split(out: str, split: str) -> Sequence[str]:
    """Sequence names of ImageSets/{split}_sample.txt."""
    with open(os.path.join(out, "ImageSets", f"{split}_sample.txt")) as f:
        return [line.strip() for line in f if line.strip()]
