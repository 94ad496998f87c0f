"""EventDataset: the base of the event datasets (EvWaymoDataset, DSEC3DODDataset): the
DATA_CONFIG keys they share, the infos of a split, blind-time selection, labels at every t,
event windows as grids or raw events, and `__getitem__` through the sample pipeline. The
sample contract is in ev_waymo_dataset's module docstring; the layouts are the siblings'.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..config import values
from ..config.keys import OPTIONAL, Key, Section, mode_section, read
from ..utils.frames import frame_id_of, time_to_index
from ..utils.safe_pickle import load_pickle
from .dataset import DatasetTemplate
from .dataset_config import GENERATOR_KEYS
from .events import (
    NPY_LOAD_ERRORS,
    Events,
    history_periods,
    window_event_array,
    window_voxel_grids,
)
from .image_resize import positive_scale
from .pipeline import event_grid_to_image, to_model_sample
from .processor import mode_value
from .validation import (
    annos_as_list,
    check_anno,
    check_info_list,
    check_label_times,
    check_num_samples,
    read_split_file,
)

__all__ = ["EventDataset"]


class EventDataset(DatasetTemplate):
    """The shared base of the event datasets: 100 FPS labels, event windows and the sample
    contract (ev_waymo_dataset's module docstring); a sibling per layout defines the hooks.

    Construction is a template method, so no subclass sets state before `super().__init__`:
    DatasetTemplate stores the config, paths and the sample pipeline; then
    `configure(dataset_cfg)` reads this class's DATA_CONFIG keys into attributes; only then are
    the infos read (the split file and every info pkl, through the hooks). A subclass that
    reads its own keys overrides `configure`, calls `super().configure(dataset_cfg)` first and
    may use every attribute set there; it does not override `__init__`.

    Hooks (the layout): `split_file_name`, `info_path`, `sample_points`, `image_and_calib`,
    `window_events`, `raw_event_data`, `voxel_file`, `event_sensor_shape`, `event_coord_scale`;
    a layout may extend EVENT_SOURCES. The processing after them (`event_grid_to_image`,
    `prepare_data`, `to_model_sample`, `collate_batch`) is the sample pipeline's, the same for
    every layout and for `StreamingDetector`.
    """

    EVENT_SOURCES: tuple = ("raw", "voxel")
    # Info fields every 100 FPS info of the layout must have (checked when the infos are read).
    REQUIRED_INFO_FIELDS: tuple = ("sample_idx", "time_stamp", "image", "annos")

    # EVENTS keys (DSEC3DODDataset adds its own).
    EVENTS_KEYS = {
        "NUM_BINS": Key("int", 5, "time bins of the event voxel grid"),
        "NORMALIZE": Key("bool", True, "normalise each grid (mean / std of non-zero cells)"),
        "SOURCE": Key(
            "str", "raw", "raw (raw_events/*.npz, gridded on the fly) or voxel (voxel/*.npz)"
        ),
        "OUTPUT": Key("list of voxels / events", ["voxels"], "what samples carry ([] for none)"),
        "PERIOD_US": Key("float", 100000, "active period (us)"),
        "TIME_REFERENCE": Key(
            "str",
            "time_stamp",
            "time_stamp (absolute event t), interval (t from 0 per file) or auto",
        ),
        "HISTORY": Key(
            "float >= 0",
            0.0,
            "periods of events before the active frame each window also holds, [-HISTORY, t), "
            "read from the previous frames' files of the sequence (none before its first "
            "frame); SOURCE raw only",
            "the paper: windows [0, t)",
        ),
    }
    CONFIG_KEYS = {
        **DatasetTemplate.CONFIG_KEYS,
        "DATA_SPLIT": mode_section(
            Key("str or {train, test}", {"train": "train", "test": "val"}, "the split read")
        ),
        "EVENTS": Section(Key("mapping", {}, "event input"), EVENTS_KEYS),
        "BLIND_TIMES": mode_section(
            Key(
                "all, an int k (k random), a list of t in [0, 1) or {train, test}",
                "all",
                "the blind times a sample carries",
            )
        ),
        "PROCESSED_DATA_TAG": Key(
            "str",
            OPTIONAL,
            "the official preprocessing's folder of sequences under DATA_PATH "
            "(waymo_processed_data_v4, dsec_detection, ...): sequences are read from "
            "DATA_PATH/<tag>/ when that folder exists, else from DATA_PATH (which may be the "
            "tag folder itself); the split file is looked for where the official loaders "
            "put it, at DATA_PATH, then beside the sequences, then in DATA_PATH's parent",
            "absent: the sequences are in DATA_PATH",
        ),
        "DROP_LAST_FRAME": Key("bool", True, "drop each sequence's last info (official)"),
        "MAX_RESAMPLE": Key("int", 100, "draws for a training sample with a box at t = 0"),
        "INFO_PATHS": Key(
            "bool",
            True,
            "Ev-Waymo: file names from the infos' lidar_path / image_0_path / event_path, in the "
            "sequence's lidar_fov/, image_0/, raw_events/ (the stored folders are never used); "
            "else NNNN from sample_idx. DSEC-3DOD always reads its infos' paths, relative to the "
            "sequences' folder (DATA_PATH or DATA_PATH/<PROCESSED_DATA_TAG>), as the official "
            "loader does",
        ),
        "TRAIN_WITH_SPEED": Key("bool", False, "boxes carry (vx, vy) in columns 7:9"),
        "EGO_MOTION": Key(
            "bool",
            False,
            "samples carry ego_motion (T, 3), the LiDAR's odometry over [0, t) from the 100 FPS "
            "file's pose_at_t (read by a V3D-EF head with EGO_MOTION_INPUT)",
        ),
        "LABEL_STEPS": Key("int >= 1", 10, "label times per 100 FPS info (checked)"),
        "LABEL_FRAME": Key(
            "active or sensor_at_t",
            "active",
            "the frame the stored blind-time labels are in: the active LiDAR frame, or the "
            "LiDAR frame at each label time (the real Ev-Waymo's likely convention, "
            "docs/DATASETS.md). Labels are used as stored (the official loader's rule); each "
            "info is stamped with it (the baselines' `_odometry` variants and oracle_sensor "
            "read it), and an info that states another frame is refused",
        ),
        "IMAGE_SCALE": Key(
            "float > 0",
            1.0,
            "image resize factor (K scaled)",
            "the official Ev-Waymo configs use 0.5 on the 1920 x 1280 camera",
        ),
        "GENERATOR": Section(
            Key(
                "mapping",
                OPTIONAL,
                "how the synthetic generator makes this dataset (python -m "
                "pcdet_ev.datasets.synthetic --cfg CFG); not read by the dataset",
            ),
            GENERATOR_KEYS,
        ),
    }

    def __init__(
        self,
        *,
        dataset_cfg: Mapping,
        class_names: Sequence[str],
        training: bool = True,
        root_path: Optional[Path] = None,
        logger: Optional[logging.Logger] = None,
        include_infos: bool = True,
    ) -> None:
        super().__init__(
            dataset_cfg=dataset_cfg,
            class_names=class_names,
            training=training,
            root_path=root_path,
            logger=logger,
        )
        self.configure(dataset_cfg)
        self.infos: List[Dict[str, Any]] = []
        # every info of the split; infos is every SAMPLED_INTERVAL-th of them
        self.all_infos: List[Dict[str, Any]] = []
        self.sequences: List[str] = []
        # (seq dir, sample_idx) -> index in all_infos
        self.frame_positions: Dict[Tuple[str, int], int] = {}
        # include_infos False builds the processing only (no files read): the streaming
        # detector feeds samples it was pushed through the same pipeline.
        if include_infos:
            self.include_data(self.split)

    def configure(self, dataset_cfg: Mapping) -> None:
        """Reads this class's DATA_CONFIG keys into attributes (hook: runs after
        DatasetTemplate.__init__, before any info is read; a subclass calls super() first)."""
        keys, ev_keys = self.CONFIG_KEYS, self.EVENTS_KEYS

        def key(name: str) -> Any:
            return read(dataset_cfg, keys, name)

        self.split = mode_value(key("DATA_SPLIT"), self.training)
        ev_cfg = key("EVENTS") or {}

        def event_key(name: str) -> Any:
            return read(ev_cfg, ev_keys, name)

        self.num_bins = int(event_key("NUM_BINS"))
        self.normalize_events = bool(event_key("NORMALIZE"))
        self.event_source = str(event_key("SOURCE"))
        self.period_us = float(event_key("PERIOD_US"))
        if not (math.isfinite(self.period_us) and self.period_us >= 1.0):
            raise ValueError(
                f"EVENTS.PERIOD_US: expected the active period in us (>= 1, e.g. 100000 for 10 "
                f"Hz), got {event_key('PERIOD_US')!r}"
            )
        if int(event_key("NUM_BINS")) < 1:
            raise ValueError(f"EVENTS.NUM_BINS: expected >= 1, got {event_key('NUM_BINS')!r}")
        self.time_reference = str(event_key("TIME_REFERENCE"))
        outputs = event_key("OUTPUT")
        self.event_outputs = tuple([outputs] if isinstance(outputs, str) else outputs)
        # An empty list reads no events at all: the stage-1 (active-time) detector needs none.
        if outputs is None or not set(self.event_outputs) <= {"voxels", "events"}:
            raise ValueError(
                f"EVENTS.OUTPUT: expected a list of 'voxels' and / or 'events' ([] for none), "
                f"got {outputs!r}"
            )
        if "events" in self.event_outputs and self.event_source == "voxel":
            raise ValueError(
                "EVENTS.OUTPUT 'events' needs raw events: EVENTS.SOURCE 'voxel' has only grids"
            )
        if self.event_source not in self.EVENT_SOURCES:
            expected = " or ".join(repr(s) for s in self.EVENT_SOURCES)
            raise ValueError(f"EVENTS.SOURCE: expected {expected}, got {self.event_source!r}")
        if self.time_reference not in ("time_stamp", "interval", "auto"):
            raise ValueError(
                f"EVENTS.TIME_REFERENCE: expected 'time_stamp', 'interval' or 'auto', got "
                f"{self.time_reference!r}"
            )
        self.event_history = history_periods(event_key("HISTORY"), "EVENTS.HISTORY")
        if self.event_history > 0 and self.event_source != "raw":
            raise ValueError(
                f"EVENTS.HISTORY {self.event_history}: needs EVENTS.SOURCE raw (the event files "
                f"of the previous frames), got {self.event_source!r}"
            )
        self.blind_times_cfg = mode_value(key("BLIND_TIMES"), self.training)
        self.drop_last_frame = bool(key("DROP_LAST_FRAME"))
        self.data_root = self._sequences_folder(dataset_cfg.get("PROCESSED_DATA_TAG"))
        self.max_resample = int(key("MAX_RESAMPLE"))
        self.use_info_paths = bool(key("INFO_PATHS"))
        self.train_with_speed = bool(key("TRAIN_WITH_SPEED"))
        interval = mode_value(dataset_cfg.get("SAMPLED_INTERVAL", 1) or 1, self.training)
        self.sampled_interval = values.integer(
            interval, "DATA_CONFIG.SAMPLED_INTERVAL", low=1, numpy=False, whole_float=True
        )
        self.ego_motion = bool(key("EGO_MOTION"))
        self.label_frame = str(key("LABEL_FRAME"))
        if self.label_frame not in ("active", "sensor_at_t"):
            raise ValueError(
                f"LABEL_FRAME: expected 'active' or 'sensor_at_t', got {self.label_frame!r}"
            )
        self.label_steps = values.integer(
            key("LABEL_STEPS"),
            "LABEL_STEPS",
            low=1,
            numpy=False,
            expected="an int >= 1 (10 for 100 FPS)",
        )
        self.image_scale = positive_scale(key("IMAGE_SCALE"), "IMAGE_SCALE")
        self.pipeline.image_scale = self.image_scale
        self.src_features = list(dataset_cfg["POINT_FEATURE_ENCODING"]["src_feature_list"])

    # ------------------------------------------------------------------------------ infos
    def include_data(self, split: str) -> None:
        """Reads the split file and every listed sequence's 100 FPS info pkl."""
        split_file = self.split_file(split)
        self.sequences = read_split_file(split_file, self.root_path)
        for seq in self.sequences:
            infos = self._load_infos(seq)
            if self.drop_last_frame:
                infos = infos[:-1]
            for info in infos:
                info = dict(info)
                info["_seq_dir"] = str(self.data_root / seq)
                info["_info_path"] = str(self.info_path(seq))
                key = (info["_seq_dir"], int(info["sample_idx"]))
                self.frame_positions[key] = len(self.all_infos)
                self.all_infos.append(info)
        # OpenPCDet's SAMPLED_INTERVAL: every k-th info over the split's concatenated sequences
        self.infos = self.all_infos[:: self.sampled_interval]
        dropped = "; DROP_LAST_FRAME drops each last frame" if self.drop_last_frame else ""
        if self.sampled_interval > 1:
            dropped += f"; SAMPLED_INTERVAL {self.sampled_interval} of {len(self.all_infos)}"
        note = f" ({len(self.sequences)} sequences{dropped})"
        check_num_samples(len(self.infos), split_file, self.root_path, note)
        self.logger.info(
            "%s %s: %d samples, %d sequences",
            type(self).__name__,
            split,
            len(self.infos),
            len(self.sequences),
        )

    def _load_infos(self, seq: str) -> List[Dict[str, Any]]:
        path = self.info_path(seq)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: info pkl of sequence {seq!r} not found (no labels)")
        # Only arrays, containers and scalars: ValueError naming the file for anything else.
        infos = load_pickle(path)
        check_info_list(infos, path)
        infos = [annos_as_list(info) for info in infos]
        width = 9 if self.train_with_speed else 7
        hint = " [.., vx, vy] (TRAIN_WITH_SPEED)" if self.train_with_speed else ""
        for k, info in enumerate(infos):
            for key in self.REQUIRED_INFO_FIELDS:
                if key not in info:
                    raise ValueError(f"{path}: info [{k}] has no field {key!r}")
            where = f"{path}: info [{k}] (sample_idx {info['sample_idx']})"
            check_label_times(info, where, self.label_steps, self.period_us)
            for j, anno in enumerate(info["annos"]):
                check_anno(anno, f"{where} annos[{j}]", width, hint)
            stated = info.get("label_frame", self.label_frame)
            if stated != self.label_frame:
                raise ValueError(
                    f"{where}: field 'label_frame' is {stated!r}, but DATA_CONFIG.LABEL_FRAME "
                    f"is {self.label_frame!r} (set it to the frame the labels are stored in)"
                )
            info["label_frame"] = self.label_frame
        return infos

    def __len__(self) -> int:
        return len(self.infos)

    # ------------------------------------------------------------------------------ sample
    def select_blind_times(self, num_steps: int, rng: np.random.Generator) -> np.ndarray:
        """(T,) int label indices of the blind times this sample carries (BLIND_TIMES)."""
        cfg = self.blind_times_cfg
        if cfg == "all":
            return np.arange(num_steps)
        if isinstance(cfg, (int, np.integer)) and not isinstance(cfg, bool):
            if not 1 <= cfg <= num_steps:
                raise ValueError(f"BLIND_TIMES: expected 1..{num_steps} random times, got {cfg}")
            return np.sort(rng.choice(num_steps, size=int(cfg), replace=False))
        if isinstance(cfg, Sequence) and not isinstance(cfg, str):
            return np.array([time_to_index(t, num_steps) for t in cfg], dtype=np.int64)
        raise ValueError(f"BLIND_TIMES: expected 'all', an int or a list of times, got {cfg!r}")

    def labels_at(self, anno: Mapping, ids: Dict[Any, int], where: str) -> tuple:
        """One label time -> (boxes (G, 7) float32, or (G, 9) [box 7, vx, vy] with
        TRAIN_WITH_SPEED; names (G,) str; object ids (G,) int64). `ids` maps the dataset's
        object ids to the sample's 1, 2, ... and grows, so an object keeps its id at every t."""
        boxes = np.asarray(anno["gt_boxes_lidar"], dtype=np.float64)
        names = np.asarray(anno["name"]).astype(str)
        obj = np.asarray(anno["obj_ids"])
        if boxes.size == 0:
            boxes = boxes.reshape(0, 9)
        width = 9 if self.train_with_speed else 7
        if (
            boxes.ndim != 2
            or boxes.shape[1] < width
            or len(names) != len(boxes)
            or len(obj) != len(boxes)
        ):
            need = " [.., vx, vy] (TRAIN_WITH_SPEED)" if self.train_with_speed else ""
            raise ValueError(
                f"{where}: expected gt_boxes_lidar (G, >= {width}){need} with G names and "
                f"obj_ids, got {boxes.shape}, {len(names)} names, {len(obj)} ids"
            )
        obj_ids = np.array(
            [ids.setdefault(o.item() if hasattr(o, "item") else o, len(ids) + 1) for o in obj],
            dtype=np.int64,
        )
        return boxes[:, :width].astype(np.float32), names, obj_ids

    @staticmethod
    def _ego_motion(info: Mapping, label_idx: np.ndarray, where: str) -> np.ndarray:
        """(T, 3) float32 [dx, dy, dyaw] of the LiDAR at each selected label time in the LiDAR
        frame of the active frame (the ego's odometry over [0, t)), from `pose` and the 100 FPS
        file's `pose_at_t` (EGO_MOTION)."""
        if "pose_at_t" not in info or "pose" not in info:
            raise ValueError(
                f"{where}: EGO_MOTION needs the info's pose and pose_at_t (the 100 FPS file's "
                "poses at each label time)"
            )
        poses = np.asarray(info["pose_at_t"], dtype=np.float64)
        pose0 = np.asarray(info["pose"], dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or pose0.shape != (4, 4):
            raise ValueError(
                f"{where}: expected pose (4, 4) and pose_at_t (T, 4, 4), got {pose0.shape} and "
                f"{poses.shape}"
            )
        if len(label_idx) and int(np.max(label_idx)) >= len(poses):
            raise ValueError(
                f"{where}: pose_at_t has {len(poses)} poses, label time {int(np.max(label_idx))} "
                "asked"
            )
        rel = np.linalg.inv(pose0)[None] @ poses[np.asarray(label_idx, dtype=np.int64)]
        yaw = np.arctan2(rel[:, 1, 0], rel[:, 0, 0])
        return np.stack((rel[:, 0, 3], rel[:, 1, 3], yaw), axis=-1).astype(np.float32)

    def get_raw_sample(self, index: int, rng: np.random.Generator) -> Dict[str, Any]:
        """The sample of `index` before prepare_data (keys in the module docstring)."""
        info = self.infos[index]
        seq_dir = Path(info["_seq_dir"])
        where = f"{info['_info_path']} (sample_idx {info['sample_idx']})"
        idx = int(info["sample_idx"])
        annos = info["annos"]
        label_idx = self.select_blind_times(len(annos), rng)
        times = label_idx.astype(np.float64) / len(annos)
        image, calib = self.image_and_calib(info, seq_dir, idx, where)
        h, w = image.shape[1:]
        ids: Dict[Any, int] = {}
        gt_boxes, gt_names, gt_obj_ids = self.labels_at(annos[0], ids, where)
        seq = [self.labels_at(annos[int(k)], ids, where) for k in label_idx]
        sample = {
            "points": self.sample_points(info, seq_dir, idx),
            "frame_id": frame_id_of(info),
            "images": image,
            "calib": calib,
            "blind_times": times.astype(np.float32),
            **self._event_data(info, seq_dir, idx, times, (h, w)),
            "gt_boxes": gt_boxes,
            "gt_names": gt_names,
            "gt_obj_ids": gt_obj_ids,
            "gt_boxes_seq": [b for b, _, _ in seq],
            "gt_boxes_with_velocity": self.train_with_speed,
            "gt_names_seq": [n for _, n, _ in seq],
            "gt_obj_ids_seq": [o for _, _, o in seq],
            "image_shape": np.array([h, w], dtype=np.int64),
            "metadata": {
                "sequence_name": info.get("sequence_name", seq_dir.name),
                "sample_idx": idx,
                "time_stamp": info.get("time_stamp"),  # optional in DSEC-3DOD infos
                "label_indices": label_idx,
            },
            "rng": rng,
        }
        if self.ego_motion:
            sample["ego_motion"] = self._ego_motion(info, label_idx, where)
        return sample

    def __getitem__(self, index: int) -> Dict[str, Any]:
        for attempt in range(self.max_resample):
            rng = self.sample_rng(index, attempt)
            data = self.prepare_data(self.get_raw_sample(index, rng))
            if data is not None:
                return to_model_sample(data)
            index = self.resample_index(rng)
        raise RuntimeError(
            f"{type(self).__name__}: no sample with GT boxes after {self.max_resample} draws"
        )

    # ------------------------------------------------------------------------------ events
    def _event_data(
        self, info: Mapping, seq_dir: Path, idx: int, times: np.ndarray, shape: tuple
    ) -> Dict[str, np.ndarray]:
        """EVENTS.OUTPUT of the blind times: `event_voxels (T, bins, H, W)` and / or `events
        (E, 4)` [x, y, t us since t0, p] with `event_counts (T,)` (see window_event_array)."""
        if not self.event_outputs:
            return {}
        sensor = self.event_sensor_shape(info, shape)
        if self.event_source == "voxel":
            grids = self._read_voxel_windows(
                times, lambda j: self.voxel_file(info, seq_dir, idx, j), sensor
            )
            return {"event_voxels": event_grid_to_image(grids, shape)}
        from_files = self.raw_event_data(info, seq_dir, idx, times, shape)
        if from_files is not None:
            return from_files
        events, windows = self.window_events(info, seq_dir, idx, times, shape)
        out: Dict[str, np.ndarray] = {}
        if "voxels" in self.event_outputs:
            grids = window_voxel_grids(
                events, windows, self.num_bins, sensor[0], sensor[1], self.normalize_events
            )
            out["event_voxels"] = event_grid_to_image(grids, shape)
        if "events" in self.event_outputs:
            out["events"], out["event_counts"] = window_event_array(
                events, windows, self.event_coord_scale
            )
        return out

    def _read_voxel_windows(
        self, times: np.ndarray, path_of: Callable[[int], Path], shape: tuple
    ) -> np.ndarray:
        """(T, NUM_BINS, H, W) pre-computed grids of the label times (file j holds [0, j / 10));
        t = 0 is all zero."""
        out = np.zeros((len(times), self.num_bins) + tuple(shape), np.float32)
        for k, t in enumerate(times):
            j = int(round(float(t) * 10))
            if abs(t * 10 - j) > 1e-6:
                raise ValueError(f"EVENTS.SOURCE voxel: blind time {t} has no voxel file")
            if j == 0:
                continue
            path = path_of(j)
            grid = self._read_voxel(path)
            if grid.shape != out.shape[1:]:
                raise ValueError(f"{path}: expected voxel shape {out.shape[1:]}, got {grid.shape}")
            out[k] = grid
        return out

    def window_start(self, info: Mapping, events: Events, path: Path) -> int:
        """Start (us, the events' clock) of the frame's interval, from EVENTS.TIME_REFERENCE:
        `time_stamp` (absolute event times: the info's time_stamp), `interval` (times start at 0
        for each interval) or `auto` (whichever of the two the file's times fall in)."""
        if "time_stamp" in info:
            stamp = int(info["time_stamp"])
            candidates = {"time_stamp": [stamp], "interval": [0], "auto": [stamp, 0]}
        elif self.time_reference == "time_stamp":
            raise ValueError(
                f"{info['_info_path']} (sample_idx {info['sample_idx']}): EVENTS.TIME_REFERENCE "
                f"time_stamp needs the info's 'time_stamp', which it lacks (the events of {path} "
                "starting at 0: TIME_REFERENCE interval or auto)"
            )
        else:  # no time_stamp: the events can only be on the interval's own clock
            candidates = {"interval": [0], "auto": [0]}
        starts = candidates[self.time_reference]
        if not len(events):
            return starts[0]
        for t0 in starts:
            if events.t[-1] >= t0 and events.t[0] < t0 + self.period_us:
                return t0
        # Relative timestamps read as absolute (or the reverse) would give all-zero grids.
        raise ValueError(
            f"{path}: event timestamps [{int(events.t[0])}, {int(events.t[-1])}] do not "
            f"overlap the interval "
            + " or ".join(f"[{t0}, {t0 + int(self.period_us)})" for t0 in starts)
            + f" (EVENTS.TIME_REFERENCE {self.time_reference!r}, PERIOD_US {self.period_us})"
        )

    @staticmethod
    def _read_voxel(path: Path) -> np.ndarray:
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path}: event voxel file not found")
        try:
            with np.load(path, allow_pickle=False) as archive:
                return np.asarray(archive["voxel"], dtype=np.float32)
        except NPY_LOAD_ERRORS as err:
            raise ValueError(
                f"{path}: cannot read key 'voxel' (truncated or corrupt?): {err}"
            ) from None

    def _sequences_folder(self, tag: Any) -> Path:
        """DATA_PATH/<PROCESSED_DATA_TAG> when the tag is given and that folder exists, else
        DATA_PATH (a root without the tag folder, or the tag folder itself)."""
        if tag is None:
            return self.root_path
        if not isinstance(tag, str) or not tag.strip() or Path(tag).is_absolute():
            raise values.fail(
                "DATA_CONFIG.PROCESSED_DATA_TAG", "a folder name under DATA_PATH", tag
            )
        folder = self.root_path / tag
        return folder if folder.is_dir() else self.root_path

    # ------------------------------------------------------------------------------ hooks
    # The layout of a dataset: each sibling (EvWaymoDataset, DSEC3DODDataset) defines them.
    def split_file(self, split: str) -> Path:
        """The file listing the sequences of `split` (`split_file_name`): the first that exists
        of DATA_PATH/<name> (the official place, with the sequences in
        DATA_PATH/<PROCESSED_DATA_TAG>/), <sequences>/<name> and DATA_PATH/../<name> (DATA_PATH
        the tag folder: the official Stage-1 place); FileNotFoundError naming every place tried
        if none does."""
        name = self.split_file_name(split)
        candidates = [self.root_path / name, self.data_root / name, self.root_path.parent / name]
        tried = list(dict.fromkeys(candidates))
        for path in tried:
            if path.is_file():
                return path
        also = f" (also tried: {', '.join(map(str, tried[1:]))})" if len(tried) > 1 else ""
        raise FileNotFoundError(f"{tried[0]}: split file not found{also}")

    def split_file_name(self, split: str) -> str:
        """The split file of `split`, relative to where `split_file` looks for it."""
        raise NotImplementedError

    def info_path(self, seq: str) -> Path:
        """The 100 FPS info pkl of sequence `seq`."""
        raise NotImplementedError

    def sample_points(self, info: Mapping, seq_dir: Path, idx: int) -> np.ndarray:
        """(N, len(src_feature_list)) float32 points of the active frame."""
        raise NotImplementedError

    def image_and_calib(self, info: Mapping, seq_dir: Path, idx: int, where: str) -> tuple:
        """(image (3, H, W) float32 RGB in [0, 1] at IMAGE_SCALE, Calibration of that image)."""
        raise NotImplementedError

    def window_events(
        self, info: Mapping, seq_dir: Path, idx: int, times: np.ndarray, shape: tuple
    ) -> Tuple[Events, List[Tuple[int, int]]]:
        """The raw events of the frame's interval (pixels of the event sensor) and the window
        [t0, t0 + t * PERIOD_US) of each blind time."""
        raise NotImplementedError

    def voxel_file(self, info: Mapping, seq_dir: Path, idx: int, j: int) -> Path:
        """The pre-computed grid of window [0, j / 10) (EVENTS.SOURCE voxel)."""
        raise NotImplementedError

    def raw_event_data(
        self, info: Mapping, seq_dir: Path, idx: int, times: np.ndarray, shape: tuple
    ) -> Optional[Dict[str, np.ndarray]]:
        """EVENTS.OUTPUT of SOURCE raw from files of their own (Ev-Waymo's per-blind-time
        files), or None (the default): the frame's events through `window_events`."""
        return None

    def event_sensor_shape(self, info: Mapping, image_shape: tuple) -> Tuple[int, int]:
        """(H, W) of the event sensor, whose grids `event_grid_to_image` maps to image_shape."""
        raise NotImplementedError

    @property
    def event_coord_scale(self) -> float:
        """Event pixel -> image pixel (the raw events' coordinates in `events`)."""
        raise NotImplementedError
