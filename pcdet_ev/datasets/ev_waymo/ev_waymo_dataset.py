"""EvWaymoDataset: the official Ev-Waymo layout (the synthetic generator writes the same).

Layout read (docs/DATASETS.md). The sequences are in DATA_PATH, or in DATA_PATH/<tag>/ with
PROCESSED_DATA_TAG set (the official root: DATA_PATH/ImageSets/ beside the tag folder); the
split file is ImageSets/{split}_sample.txt at DATA_PATH, beside the sequences or in DATA_PATH's
parent (DATA_PATH the tag folder), the first that exists. Per sequence:
    ImageSets/{split}_sample.txt                 one sequence name per line (`.tfrecord` dropped)
    {seq}/{seq}_interpolate_fov_bbox_lidar_check.pkl   list of per-frame infos, 100 FPS annos
    {seq}/lidar_fov/NNNN.npy                     (N, >= 4) x, y, z, intensity, ...
    {seq}/image_0/NNNN.png                       camera image at t = 0
    {seq}/raw_events/{N:04d}.npz                 key `data`, (E, 4) (x, y, p, t) of the
                                                 interval [t_N, t_N+1) after frame N, or
    {seq}/raw_events/{N+1:04d}_{j}.npz           the same key and columns, the events of the
                                                 window [0, j / 10), j = 1..9 (the official
                                                 naming, EVENTS.RAW_FILES)
    {seq}/voxel/{N+1:04d}_{j}.npz                key `voxel`, (bins, H, W), window [0, j / 10)
NNNN / N is the frame's `sample_idx`. With INFO_PATHS (default True) the file names of the
info's `lidar_path`, `image['image_0_path']` (or the LoGoNet preprocessing's
`image['image_<i>_path']`, whose number is then N of the event and voxel files, as the official
loader) and `event_path` are used where present, in the
sequence's lidar_fov/, image_0/ and raw_events/ (the official loader's rewrite: the stored
folders, absolute paths of the preprocessing machine, are never read).
Info fields used: sample_idx, sequence_name, time_stamp (us), image{image_shape_0 (H, W),
image_0_intrinsic, image_0_extrinsic (camera -> vehicle)}, annos
(list of one dict per label time t = i / len(annos), each {name (G,), gt_boxes_lidar (G, 9),
obj_ids (G,)}); the boxes of every t are in the LiDAR frame of the active timestamp.

Sample (before prepare_data; after it see DatasetTemplate): points (N, F) float32, images
(3, H, W) float32 RGB in [0, 1], calib (Calibration), blind_times (T,) float32, event_voxels
(T, NUM_BINS, H, W) float32 (window [t_start, t_start + t * PERIOD_US) per blind time; t = 0
is all zero; EVENTS.OUTPUT `voxels`, the default), events (E, 4) float32 [x, y, t, p] (t in us
since the window start t0, p +-1; the raw events of the widest window, sorted) and event_counts
(T,) int64 (blind time k has events[:event_counts[k]]; EVENTS.OUTPUT `events`, raw sources
only; EVENTS.OUTPUT [] reads no events, for the active-time detector), gt_boxes (G, 7)
[x, y, z, dx, dy, dz, heading] float32, gt_names (G,) str and gt_obj_ids (G,) int64 at t = 0,
gt_boxes_seq / gt_names_seq / gt_obj_ids_seq the same per blind time, frame_id, metadata
{sequence_name, sample_idx, time_stamp, label_indices}. Object ids are remapped per sample to
1, 2, ... (0 is collate padding), the same object keeping one id at every t; they are arrays
of their own, row-aligned with the boxes (the official Ev-3DOD code stores them as a box
column, whose index then moves with the velocity columns). Velocity columns are dropped
unless TRAIN_WITH_SPEED (then every box keeps (vx, vy) after the 7 box values, as OpenPCDet:
gt_boxes (G, 9), and the augmentor rotates them). After prepare_data (what `__getitem__`
returns): gt_boxes (G, 8) [box 7, class] and every gt_boxes_seq[t] (G_t, 8) alike; with
TRAIN_WITH_SPEED (G, 10) / (G_t, 10) [box 7, vx, vy, class]; gt_obj_ids (G,) and every
gt_obj_ids_seq[t] (G_t,) int64 with the rows their boxes kept. `calib_K (3, 3)` and
`T_cam_lidar (4, 4)` float32 are the sample's calibration after augmentation (collated to
(B, 3, 3) / (B, 4, 4) for the RoI heads).

Config (DATA_CONFIG): BLIND_TIMES {train, test}: `all` (every label time), an int k (a seeded
random subset of k label times per sample, sorted) or a list of times; EVENTS.SOURCE `raw`
(grids computed from raw_events) or `voxel` (read from voxel/, label times only);
EVENTS.RAW_FILES `auto` (the frame's file when it exists, else the blind-time files), `frame`
or `blind_time` (each file gridded whole, time normalised over its first and last event: the
official voxel script's formula; label times only);
EVENTS.PERIOD_US (100000) and EVENTS.TIME_REFERENCE `time_stamp` (event t are absolute us, the
window starts at the info's time_stamp), `interval` (event t start at 0 for each interval) or
`auto` (per file, whichever of the two its times fall in); DROP_LAST_FRAME (True, as the
official Stage-2 loader); TRAIN_WITH_SPEED (False, as OpenPCDet); LABEL_STEPS (10: the
number of label times, len(annos), every 100 FPS info must have).

Bad input: a missing split file / pkl / frame file raises FileNotFoundError naming it; a
truncated or malformed file (pkl, npy, npz, png), events outside the sensor, decreasing event
timestamps, or events that miss the frame's interval (a wrong TIME_REFERENCE) raise ValueError
naming the file. An empty LiDAR frame ((0, F) array) is valid: it warns (naming the file) and
the sample has no points and no voxels. The split file and every info pkl are checked when the
dataset is built (pcdet_ev.datasets.validation): a split file that is not UTF-8, lists no
sequence or one twice, an info pkl holding no frames, a split of 0 samples, an info whose
`annos` count is not LABEL_STEPS or disagrees with its `time_stamp_at_t`, and GT boxes that are
not finite or have a size <= 0 raise ValueError naming the file, the sample and the field.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Dict, List, Mapping, Tuple

import numpy as np

from ...config.keys import Key, Section, read
from ...ops.event_voxel import events_to_voxel_grid
from ...registry import DATASET
from ...utils.calibration import Calibration
from ..event_dataset import EventDataset
from ..events import Events, cumulative_windows, read_ev_waymo_events
from ..pipeline import event_grid_to_image, to_model_sample
from ..sensor_io import load_npy, read_png

# read_png lives in sensor_io; it stays importable from here for existing callers.
__all__ = ["EvWaymoDataset", "read_png"]

INFO_SUFFIX = "_interpolate_fov_bbox_lidar_check.pkl"


@DATASET.register
class EvWaymoDataset(EventDataset):
    """Ev-Waymo samples with 100 FPS labels and event windows (layout in the module docstring):
    the Ev-Waymo layout's hooks of EventDataset."""

    EVENTS_KEYS = {
        **EventDataset.EVENTS_KEYS,
        "RAW_FILES": Key(
            "str",
            "auto",
            "SOURCE raw: frame (raw_events/NNNN.npz, the frame's interval, windows cut from it), "
            "blind_time (raw_events/{N+1:04d}_{j}.npz, the events of window [0, j / 10) each, "
            "the official naming, gridded whole as the official voxel script) or auto (frame "
            "when the frame's file exists, else blind_time)",
        ),
    }
    CONFIG_KEYS = {
        **EventDataset.CONFIG_KEYS,
        "EVENTS": Section(Key("mapping", {}, "event input"), EVENTS_KEYS),
    }

    def configure(self, dataset_cfg: Mapping) -> None:
        """EventDataset's keys, then EVENTS.RAW_FILES."""
        super().configure(dataset_cfg)
        self.raw_files = str(read(dataset_cfg.get("EVENTS") or {}, self.EVENTS_KEYS, "RAW_FILES"))
        if self.raw_files not in ("auto", "frame", "blind_time"):
            raise ValueError(
                f"EVENTS.RAW_FILES: expected 'auto', 'frame' or 'blind_time', got "
                f"{self.raw_files!r}"
            )
        if self.raw_files == "blind_time" and self.event_history > 0:
            raise ValueError(
                f"EVENTS.HISTORY {self.event_history}: needs the frames' event files "
                "(EVENTS.RAW_FILES frame or auto), the blind-time files hold [0, t) only"
            )

    def split_file_name(self, split: str) -> str:
        """ImageSets/{split}_sample.txt (hook; EventDataset.split_file says where)."""
        return f"ImageSets/{split}_sample.txt"

    def info_path(self, seq: str) -> Path:
        """The 100 FPS info pkl of sequence `seq` (hook)."""
        return self.data_root / seq / f"{seq}{INFO_SUFFIX}"

    def info_file(self, given: Any, default: Path) -> Path:
        """A frame's file: with INFO_PATHS, the file name the info stores (`given`) in the
        sequence's folder of that kind (`default`'s: lidar_fov/, image_0/, raw_events/), else
        `default`. The stored folder is never used, as in the official loader: the LoGoNet
        preprocessing stores its authors' absolute paths, and its `lidar_path` folder holds the
        360-degree sweep, not the camera-FOV points of lidar_fov/."""
        if self.use_info_paths and isinstance(given, (str, os.PathLike)):
            name = os.fspath(given).replace("\\", "/").rsplit("/", 1)[-1]
            if name not in ("", ".", ".."):
                return default.parent / name
        return default

    @staticmethod
    def stored_image_path(img_info: Mapping) -> Any:
        """The image path an info stores: `image_0_path` (pcdet_ev's writer), else the last key
        holding `path` (`image_<i>_path` of the LoGoNet preprocessing, i the info's position;
        the official loader reads every such key into image_0/, the last one winning)."""
        if "image_0_path" in img_info:
            return img_info["image_0_path"]
        keys = [k for k in img_info if isinstance(k, str) and "path" in k]
        return img_info[keys[-1]] if keys else None

    def frame_number(self, info: Mapping, idx: int) -> int:
        """N of the frame's event files ({N+1:04d}_{j}.npz): with INFO_PATHS the number of the
        stored image's file name (the official loader's rule), else sample_idx."""
        given = self.stored_image_path(info["image"]) if self.use_info_paths else None
        if isinstance(given, (str, os.PathLike)):
            stem = Path(os.fspath(given).replace("\\", "/")).stem
            if stem.isdigit():
                return int(stem)
        return idx

    def read_points(self, path: Path) -> np.ndarray:
        pts = load_npy(path, "LiDAR points")
        f = len(self.src_features)
        if pts.size == 0:
            warnings.warn(f"{path}: empty LiDAR frame (the sample has no points)", stacklevel=4)
            return np.zeros((0, f), dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] < f or pts.dtype.kind not in "iuf":
            raise ValueError(
                f"{path}: expected a numeric (N, >= {f}) array {self.src_features}, got "
                f"{pts.dtype} {pts.shape}"
            )
        pts = np.ascontiguousarray(pts[:, :f], dtype=np.float32)
        if not np.all(np.isfinite(pts)):
            raise ValueError(f"{path}: non-finite point values")
        return pts

    def sample_points(self, info: Mapping, seq_dir: Path, idx: int) -> np.ndarray:
        """(N, len(src_feature_list)) float32 points of the active frame (hook)."""
        return self.read_points(
            self.info_file(info.get("lidar_path"), seq_dir / "lidar_fov" / f"{idx:04d}.npy")
        )

    def image_and_calib(self, info: Mapping, seq_dir: Path, idx: int, where: str) -> tuple:
        """(image (3, H, W) float32 RGB in [0, 1], Calibration of that image) (hook)."""
        img_info = info["image"]
        image_path = self.info_file(
            self.stored_image_path(img_info), seq_dir / "image_0" / f"{idx:04d}.png"
        )
        image = read_png(image_path)
        h, w = image.shape[1:]
        if "image_shape_0" in img_info and tuple(int(v) for v in img_info["image_shape_0"]) != (
            h,
            w,
        ):
            raise ValueError(
                f"{where}: image_shape_0 {tuple(img_info['image_shape_0'])} but "
                f"{image_path} is {(h, w)}"
            )
        try:
            calib = Calibration.from_waymo(
                img_info["image_0_intrinsic"], img_info["image_0_extrinsic"], (h, w)
            )
        except (KeyError, ValueError) as err:
            raise ValueError(f"{where}: bad camera calibration: {err}") from None
        return self.pipeline.scale_image(image, calib)

    # ------------------------------------------------------------------------------ events
    def frame_event_file(self, info: Mapping, seq_dir: Path, idx: int) -> Path:
        """raw_events/NNNN.npz of frame idx (or the info's event_path name, INFO_PATHS)."""
        return self.info_file(info.get("event_path"), seq_dir / "raw_events" / f"{idx:04d}.npz")

    def blind_time_event_file(self, info: Mapping, seq_dir: Path, idx: int, j: int) -> Path:
        """raw_events/{N+1:04d}_{j}.npz (N: frame_number): the events of window [0, j / 10)
        (official naming, the raw file each official voxel/ file is computed from)."""
        return seq_dir / "raw_events" / f"{self.frame_number(info, idx) + 1:04d}_{j}.npz"

    def uses_blind_time_files(self, info: Mapping, seq_dir: Path, idx: int) -> bool:
        """EVENTS.RAW_FILES: whether frame idx's raw events are read per blind time (auto: only
        when the frame's own file is missing and the blind-time files exist)."""
        if self.raw_files != "auto":
            return self.raw_files == "blind_time"
        if self.frame_event_file(info, seq_dir, idx).is_file():
            return False
        return self.blind_time_event_file(info, seq_dir, idx, 1).is_file()

    def raw_event_data(
        self, info: Mapping, seq_dir: Path, idx: int, times: np.ndarray, shape: tuple
    ) -> Dict[str, np.ndarray] | None:
        """EVENTS.OUTPUT from the blind-time files `raw_events/{N+1:04d}_{j}.npz` (hook; None:
        the frame's file, through window_events). Each file is gridded whole with time
        normalised over its own first and last event, which is the official voxel script's
        formula, so the grids equal the official voxel/ files; t = 0 is all zero. `events` are
        the widest file's, t since its first event, and event_counts[k] the length of file k
        (the files of one frame are prefixes of each other: checked)."""
        if not self.uses_blind_time_files(info, seq_dir, idx):
            return None
        if self.event_history > 0:
            raise ValueError(
                f"{self.frame_event_file(info, seq_dir, idx)}: not found, and EVENTS.HISTORY "
                f"{self.event_history} needs the frames' event files (the blind-time files "
                f"raw_events/{self.frame_number(info, idx) + 1:04d}_j.npz hold [0, t) only)"
            )
        sensor = self.event_sensor_shape(info, shape)
        label_steps = self.label_steps
        files: List[Tuple[int, Events, Path]] = []
        for k, t in enumerate(times):  # label times (select_blind_times)
            j = int(round(float(t) * label_steps))
            if j == 0:
                files.append((k, Events.empty(), seq_dir / "raw_events" / "(t = 0)"))
                continue
            path = self.blind_time_event_file(info, seq_dir, idx, j)
            if not path.is_file():
                frame = self.frame_event_file(info, seq_dir, idx)
                raise FileNotFoundError(
                    f"{path}: event file of blind time {j}/{label_steps} not found (nor the "
                    f"frame's {frame.name}; EVENTS.RAW_FILES {self.raw_files})"
                )
            files.append((k, read_ev_waymo_events(path, height=sensor[0], width=sensor[1]), path))
        out: Dict[str, np.ndarray] = {}
        if "voxels" in self.event_outputs:
            grids = np.zeros((len(times), self.num_bins) + tuple(sensor), np.float32)
            for k, ev, _ in files:
                grids[k] = events_to_voxel_grid(
                    ev.x,
                    ev.y,
                    ev.t,
                    ev.p,
                    self.num_bins,
                    sensor[0],
                    sensor[1],
                    self.normalize_events,
                )
            out["event_voxels"] = event_grid_to_image(grids, shape)
        if "events" in self.event_outputs:
            out["events"], out["event_counts"] = self._prefix_event_array(files)
        return out

    def _prefix_event_array(self, files: List[Tuple[int, Events, Path]]) -> tuple:
        """(events (E, 4) float32 [x, y, t since the first event, p] of the widest file,
        counts (T,) int64 per blind time): window_event_array's contract."""
        counts = np.array([len(ev) for _, ev, _ in files], np.int64)
        if not files:
            return np.zeros((0, 4), np.float32), counts
        _, widest, widest_path = files[int(np.argmax(counts))]
        for (_, ev, path), n in zip(files, counts):
            if n and not (
                np.array_equal(ev.t, widest.t[:n]) and np.array_equal(ev.x, widest.x[:n])
            ):
                raise ValueError(
                    f"{path}: expected the first {n} events of {widest_path} (the blind-time "
                    "files of a frame hold cumulative windows [0, t))"
                )
        t0 = int(widest.t[0]) if len(widest) else 0
        arr = np.empty((len(widest), 4), np.float32)
        arr[:, 0] = widest.x * self.event_coord_scale
        arr[:, 1] = widest.y * self.event_coord_scale
        arr[:, 2] = widest.t - t0
        arr[:, 3] = widest.p
        return arr, counts

    def window_events(
        self, info: Mapping, seq_dir: Path, idx: int, times: np.ndarray, shape: tuple
    ) -> Tuple[Events, List[Tuple[int, int]]]:
        """The raw events of the frame's interval (pixels of the event sensor) and the window
        [t0, t0 + t * PERIOD_US) of each blind time (hook)."""
        sensor = self.event_sensor_shape(info, shape)
        events, t0 = self._frame_events(info, seq_dir, idx, sensor)
        windows = cumulative_windows(t0, self.period_us, times.tolist(), self.event_history)
        if self.event_history > 0:
            events = Events.concatenate([*self._history_events(info, t0, sensor), events])
        return events, windows

    def _frame_events(
        self, info: Mapping, seq_dir: Path, idx: int, sensor: Tuple[int, int]
    ) -> Tuple[Events, int]:
        """The raw events of frame idx's interval and its start (us, the file's clock)."""
        path = self.frame_event_file(info, seq_dir, idx)
        events = read_ev_waymo_events(path, height=sensor[0], width=sensor[1])
        return events, self.window_start(info, events, path)

    def _history_events(self, info: Mapping, t0: int, sensor: Tuple[int, int]) -> List[Events]:
        """EVENTS.HISTORY: the previous frames' events of [t0 - HISTORY * PERIOD_US, t0) on the
        active frame's clock, oldest first; fewer (none) near the sequence's first frame."""
        start = t0 - int(round(self.event_history * self.period_us))
        seq_dir, idx = info["_seq_dir"], int(info["sample_idx"])
        parts: List[Events] = []
        for back in range(1, int(np.ceil(self.event_history - 1e-9)) + 1):
            pos = self.frame_positions.get((seq_dir, idx - back))
            if pos is None:
                break
            prev = self.all_infos[pos]
            events, prev_t0 = self._frame_events(prev, Path(seq_dir), idx - back, sensor)
            # Its interval starts (time_stamp difference) before t0 on this frame's clock,
            # whichever clock (absolute or per interval) its file uses.
            shift = t0 - (int(info["time_stamp"]) - int(prev["time_stamp"])) - prev_t0
            shifted = Events(events.x, events.y, events.t + shift, events.p)
            parts.insert(0, shifted.slice_time(start, t0))
        return parts

    def voxel_file(self, info: Mapping, seq_dir: Path, idx: int, j: int) -> Path:
        """The pre-computed grid of window [0, j / 10) (hook; official naming, N + 1 with N
        the frame_number)."""
        return seq_dir / "voxel" / f"{self.frame_number(info, idx) + 1:04d}_{j}.npz"

    def event_sensor_shape(self, info: Mapping, image_shape: tuple) -> Tuple[int, int]:
        """(H, W) of the event sensor (hook): Ev-Waymo's events are pixel-aligned with image_0
        at its file resolution, before IMAGE_SCALE."""
        if self.image_scale == 1.0:
            return tuple(image_shape)
        given = info["image"].get("image_shape_0")
        if given is not None:
            return tuple(int(v) for v in given)
        return tuple(int(round(v / self.image_scale)) for v in image_shape)

    @property
    def event_coord_scale(self) -> float:  # event pixel -> image pixel (DSEC: EVENT_SCALE)
        return self.image_scale

    # ------------------------------------------------------------------------------ oracle
    def has_oracle(self) -> bool:
        """True when every sequence has `oracle/` sensor data (synthetic `--oracle` datasets)."""
        return bool(self.sequences) and all(
            (self.data_root / seq / "oracle" / "lidar_fov").is_dir() for seq in self.sequences
        )

    def oracle_sample(self, index: int, label_index: int) -> Dict[str, Any]:
        """The test sample of `index` with the true LiDAR and image at label time
        `label_index` / len(annos) (`oracle/lidar_fov/NNNN_j.npy`, `oracle/image_0/NNNN_j.png`,
        points in the LiDAR frame of that time) instead of the active frame's; GT boxes of that
        time. The `oracle_sensor` method runs the detector on it."""
        info = self.infos[index]
        seq_dir = Path(info["_seq_dir"])
        idx, j = int(info["sample_idx"]), int(label_index)
        where = f"{info['_info_path']} (sample_idx {idx}, oracle j = {j})"
        data = self.get_raw_sample(index, self.sample_rng(index))
        data["points"] = self.read_points(seq_dir / "oracle" / "lidar_fov" / f"{idx:04d}_{j}.npy")
        data["images"] = read_png(seq_dir / "oracle" / "image_0" / f"{idx:04d}_{j}.png")
        if data["images"].shape[1:] != tuple(data["image_shape"]):
            raise ValueError(
                f"{where}: oracle image {data['images'].shape[1:]} differs from "
                f"image_0 {tuple(data['image_shape'])}"
            )
        ids: Dict[Any, int] = {}
        labels = self.labels_at(info["annos"][j], ids, where)
        data["gt_boxes"], data["gt_names"], data["gt_obj_ids"] = labels
        seq_keys = ("gt_boxes_seq", "gt_names_seq", "gt_obj_ids_seq")
        for key in seq_keys + ("event_voxels", "events", "event_counts", "ego_motion"):
            data.pop(key, None)
        data["blind_times"] = np.zeros(0, np.float32)
        return to_model_sample(self.prepare_data(data))
