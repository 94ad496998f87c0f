"""DSEC3DODDataset: the official DSEC-3DOD layout, with EvWaymoDataset's sample contract.

Layout read (docs/DATASETS.md "DSEC-3DOD"). The sequences are in DATA_PATH, or in
DATA_PATH/<tag>/ with PROCESSED_DATA_TAG set (the official root, e.g. `dsec_detection`, with
the split files at DATA_PATH); the split file is looked for at DATA_PATH, beside the sequences,
then in DATA_PATH's parent; "root" below is the sequences' folder:
    detection_{split}_sample_new.txt          one sequence name per line (SPLIT_FILE)
    {seq}/{seq}_interpolate_lidar_check.pkl   100 FPS infos (annos = list of 10 dicts; INFO_SUFFIX)
    info['disparity_path'] (root-relative)    (N, >= 3) npy x, y, z: points from stereo disparity
    info['lidar_path'] (root-relative)        (N, >= 3) npy x, y, z: LiDAR points
    info['image']['image_0_path']             the image (intrinsic image_0_intrinsic is for it)
    {seq}/raw_events/{M:06d}.npy              (E, 4) (t, x, y, p), 640 x 480 events  (SOURCE raw)
    {seq}/voxel/{M:06d}_{j}.npz               key `voxel`, (bins, 480, 640), j = 1..9 (SOURCE voxel)
    EVENTS.H5_PATH, EVENTS.RECTIFY_MAP_PATH   raw DSEC events.h5 (+ rectify_map.h5)   (SOURCE h5)
M = int(basename(info['image']['event_0_path'])[:6]) + EVENTS.FILE_INDEX_OFFSET (2): the
official loader's voxel name; the official voxel script names voxel/X_j.npz after
raw_events/X.npy, so raw_events/{M}.npy holds the events of the interval after the active frame.

Points (PCD_SOURCE): `both` (default, the official Stage-2 loader) = the disparity points with
flag 0 then the LiDAR points with flag 1, as (N, 4) x, y, z, intensity (= the flag);
`disparity` / `lidar` one of them. MAX_DIST (None: off, as Stage 2) keeps points with xy norm
<= MAX_DIST of the loaded cloud (Stage 1 uses 50 + 1 = 51 on the merged cloud).

Camera: T_cam_lidar = rigid inverse of image_0_extrinsic (camera -> LiDAR), K =
image_0_intrinsic[:, :3] for the image file; the image is resized by IMAGE_SCALE (0.5, bilinear
with half-pixel centres as cv2.resize) and K scaled with it. Events (640 x 480 sensor,
EVENTS.SENSOR_SIZE [H, W]) are gridded at the sensor size and resized by EVENT_SCALE (0.5,
nearest, as the official F.interpolate); the resized grid must have the image's size (the event
camera is assumed pixel-aligned with image_0, as the official code assumes).

Event windows: [t0, t0 + round(t * PERIOD_US)) per blind time t. SOURCE raw: t0 from
EVENTS.TIME_REFERENCE as EvWaymoDataset (`time_stamp`: absolute t, t0 = info time_stamp;
`interval`: t0 = 0). SOURCE h5: t0 = info time_stamp + EVENTS.H5_TIME_OFFSET_US in the DSEC
clock (the clock of image_timestamps.txt; the slicer adds the file's t_offset); with
RECTIFY_MAP_PATH the events are rectified (float pixels, bilinear in the grid). SOURCE voxel:
the official pre-computed grids (label times only).

Sample: exactly EvWaymoDataset's (ev_waymo_dataset module docstring); event_voxels (T, bins,
H, W) with (H, W) = images' size, e.g. 240 x 320 at scale 0.5; with EVENTS.OUTPUT `events` the
raw events' x, y are scaled by EVENT_SCALE into image pixels (floats). Bad input (missing /
truncated files, events outside the sensor, decreasing timestamps) raises FileNotFoundError /
ValueError naming the file. An empty disparity (or LiDAR) point file is valid.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

from ...config.keys import Key, Section, read
from ...registry import DATASET
from ...utils.calibration import Calibration
from ..event_dataset import EventDataset
from ..events import Events, cumulative_windows, read_dsec3dod_events
from ..image_resize import positive_scale, resize_bilinear, resize_nearest
from ..sensor_io import load_npy, read_png
from .dsec_io import (
    DSEC_EVENT_HEIGHT,
    DSEC_EVENT_WIDTH,
    DSECEventSlicer,
    read_rectify_map,
    rectify_events,
)

__all__ = ["DSEC3DODDataset", "resize_bilinear", "resize_nearest", "rigid_inverse"]

PCD_SOURCES = ("disparity", "lidar", "both")


def rigid_inverse(T: np.ndarray) -> np.ndarray:  # noqa: N803
    """T (4, 4) [R t; 0 1] -> (4, 4) float64 [R^-1, -R^-1 t; 0 1] (the official inverse_T)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T: expected a finite (4, 4) matrix, got shape {T.shape}")
    r_inv = np.linalg.inv(T[:3, :3])
    out = np.eye(4)
    out[:3, :3] = r_inv
    out[:3, 3] = -r_inv @ T[:3, 3]
    return out


@DATASET.register
class DSEC3DODDataset(EventDataset):
    """DSEC-3DOD samples in EvWaymoDataset's contract (layout and keys in the module docstring)."""

    EVENT_SOURCES = ("raw", "voxel", "h5")
    # The official DSEC loader never reads `time_stamp`: infos without it load (SOURCE voxel,
    # raw on the interval's clock); SOURCE h5 and TIME_REFERENCE time_stamp say they need it.
    REQUIRED_INFO_FIELDS = ("sample_idx", "image", "annos")

    EVENTS_KEYS = {
        **EventDataset.EVENTS_KEYS,
        "SOURCE": Key(
            "str",
            "raw",
            "raw (raw_events/*.npy), voxel (voxel/{M}_{j}.npz, official) or h5 (the raw DSEC "
            "events.h5)",
        ),
        "SENSOR_SIZE": Key("[H, W] int", [DSEC_EVENT_HEIGHT, DSEC_EVENT_WIDTH], "the event camera"),
        "FILE_INDEX_OFFSET": Key("int", 2, "M = int(event_0_path basename[:6]) + offset"),
        "H5_PATH": Key("str", "{seq}/events/left/events.h5", "SOURCE h5 file under DATA_PATH"),
        "RECTIFY_MAP_PATH": Key("str or null", None, "SOURCE h5 rectify map under DATA_PATH"),
        "H5_TIME_OFFSET_US": Key("int", 0, "added to the info time_stamp (DSEC clock)"),
    }
    CONFIG_KEYS = {
        # GENERATOR stays allowed (not read): cfgs/dsec_models/stage1_rcnn.yaml is based on
        # the ev_synth one, whose DATA_CONFIG carries it.
        **EventDataset.CONFIG_KEYS,
        "EVENTS": Section(Key("mapping", {}, "event input"), EVENTS_KEYS),
        "IMAGE_SCALE": Key(
            "float > 0", 0.5, "image resize factor (K scaled)", "the official DSEC-3DOD configs"
        ),
        "SPLIT_FILE": Key("str", "detection_{split}_sample_new.txt", "the split list"),
        "INFO_SUFFIX": Key(
            "str", "_interpolate_lidar_check.pkl", "100 FPS infos ({seq}/{seq}<suffix>)"
        ),
        "PCD_SOURCE": Key("str", "both", "disparity, lidar or both point sources"),
        "MAX_DIST": Key("float > 0 or null", None, "xy-norm cut of the points (m)"),
        "EVENT_SCALE": Key("float > 0", 0.5, "event grid resize factor (nearest)"),
    }

    def configure(self, dataset_cfg: Mapping) -> None:
        """EventDataset's keys, then DSEC-3DOD's (runs before any info is read, so the
        split and info hooks below can use every attribute set here)."""
        super().configure(dataset_cfg)
        if self.event_history > 0:
            raise ValueError(
                f"EVENTS.HISTORY {self.event_history}: DSEC-3DOD windows start at the active "
                "frame (HISTORY 0); only EvWaymoDataset reads the previous frames' events"
            )
        if len(self.src_features) != 4:
            raise ValueError(
                "POINT_FEATURE_ENCODING.src_feature_list: DSEC-3DOD points have 4 features "
                f"[x, y, z, intensity (= source flag)], got {self.src_features}"
            )
        keys, ev_keys = self.CONFIG_KEYS, self.EVENTS_KEYS

        def key(name: str) -> Any:
            return read(dataset_cfg, keys, name)

        self.split_pattern = str(key("SPLIT_FILE"))
        self.info_suffix = str(key("INFO_SUFFIX"))
        self.pcd_source = str(key("PCD_SOURCE"))
        if self.pcd_source not in PCD_SOURCES:
            raise ValueError(f"PCD_SOURCE: expected one of {PCD_SOURCES}, got {self.pcd_source!r}")
        max_dist = key("MAX_DIST")
        self.max_dist = None if max_dist is None else positive_scale(max_dist, "MAX_DIST")
        self.event_scale = positive_scale(key("EVENT_SCALE"), "EVENT_SCALE")
        ev_cfg = key("EVENTS") or {}

        def event_key(name: str) -> Any:
            return read(ev_cfg, ev_keys, name)

        size = event_key("SENSOR_SIZE")
        if len(size) != 2 or any(int(v) < 1 for v in size):
            raise ValueError(f"EVENTS.SENSOR_SIZE: expected [height, width], got {size!r}")
        self.sensor_size = (int(size[0]), int(size[1]))
        self.file_index_offset = int(event_key("FILE_INDEX_OFFSET"))
        self.h5_pattern = str(event_key("H5_PATH"))
        rect = event_key("RECTIFY_MAP_PATH")
        self.rectify_pattern = None if rect in (None, "") else str(rect)
        self.h5_time_offset_us = int(event_key("H5_TIME_OFFSET_US"))
        # per-sequence caches: an h5 file and its rectify map are opened once per worker
        self._slicers: Dict[str, DSECEventSlicer] = {}
        self._rectify_maps: Dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------------------ hooks
    def split_file_name(self, split: str) -> str:
        """`detection_{split}_sample_new.txt` (SPLIT_FILE, `{split}` substituted) (hook;
        EventDataset.split_file says where)."""
        return self.split_pattern.format(split=split)

    def info_path(self, seq: str) -> Path:
        """`{sequences}/{seq}/{seq}_interpolate_lidar_check.pkl` (INFO_SUFFIX)."""
        return self.data_root / seq / f"{seq}{self.info_suffix}"

    @staticmethod
    def _info_file(root: Path, info: Mapping, key: str, where: str) -> Path:
        value = info.get(key)
        if not isinstance(value, (str, os.PathLike)) or not str(value):
            raise ValueError(f"{where}: info has no {key!r} (a path relative to DATA_PATH)")
        return root / value

    @staticmethod
    def _xyz_with_flag(path: Path, what: str, flag: float) -> np.ndarray:
        pts = load_npy(path, what)
        if pts.size == 0:
            return np.zeros((0, 4), np.float32)
        if pts.ndim != 2 or pts.shape[1] < 3 or pts.dtype.kind not in "iuf":
            raise ValueError(
                f"{path}: expected a numeric (N, >= 3) array x, y, z, got {pts.dtype} {pts.shape}"
            )
        xyz = np.asarray(pts[:, :3], dtype=np.float32)
        if not np.all(np.isfinite(xyz)):
            raise ValueError(f"{path}: non-finite point values")
        return np.concatenate([xyz, np.full((len(xyz), 1), flag, np.float32)], axis=1)

    def sample_points(self, info: Mapping, seq_dir: Path, idx: int) -> np.ndarray:
        """(N, 4) float32 x, y, z, flag: disparity points (0) then LiDAR points (1) (PCD_SOURCE)."""
        where = f"{info['_info_path']} (sample_idx {info['sample_idx']})"
        parts = []
        if self.pcd_source in ("disparity", "both"):
            path = self._info_file(self.data_root, info, "disparity_path", where)
            parts.append(self._xyz_with_flag(path, "disparity points", 0.0))
        if self.pcd_source in ("lidar", "both"):
            path = self._info_file(self.data_root, info, "lidar_path", where)
            parts.append(self._xyz_with_flag(path, "LiDAR points", 1.0))
        pts = np.concatenate(parts, axis=0)
        if self.max_dist is not None:
            pts = pts[np.linalg.norm(pts[:, :2], axis=1) <= self.max_dist]
        if len(pts) == 0:
            warnings.warn(f"{where}: no points (PCD_SOURCE {self.pcd_source})", stacklevel=3)
        return np.ascontiguousarray(pts)

    def image_and_calib(self, info: Mapping, seq_dir: Path, idx: int, where: str) -> tuple:
        """image (3, H * IMAGE_SCALE, W * IMAGE_SCALE) float32 RGB and its Calibration."""
        img_info = info["image"]
        if not isinstance(img_info, Mapping):
            raise ValueError(f"{where}: 'image' must be a dict")
        image_path = self._info_file(self.data_root, img_info, "image_0_path", where)
        image = read_png(image_path)
        h0, w0 = image.shape[1:]
        h, w = int(h0 * self.image_scale), int(w0 * self.image_scale)
        if "image_shape_0" in img_info:
            # The official loader overwrites image_shape_0 with the scaled shape: accept both.
            given = tuple(int(v) for v in img_info["image_shape_0"])
            if given not in ((h0, w0), (h, w)):
                raise ValueError(
                    f"{where}: image_shape_0 {given} but {image_path} is {(h0, w0)} "
                    f"({(h, w)} at IMAGE_SCALE {self.image_scale})"
                )
        try:
            intr = np.asarray(img_info["image_0_intrinsic"], dtype=np.float64)
            if intr.shape not in ((3, 3), (3, 4)):
                raise ValueError(f"image_0_intrinsic: expected (3, 3) or (3, 4), got {intr.shape}")
            T = rigid_inverse(img_info["image_0_extrinsic"])  # noqa: N806
            calib = Calibration(intr[:, :3], T, (h0, w0)).scaled(self.image_scale)
        except (KeyError, ValueError, np.linalg.LinAlgError) as err:
            raise ValueError(f"{where}: bad camera calibration: {err}") from None
        return resize_bilinear(image, h, w), calib

    # ------------------------------------------------------------------------------ events
    def _event_file_number(self, info: Mapping, where: str) -> int:
        path = info["image"].get("event_0_path") if isinstance(info["image"], Mapping) else None
        name = os.path.basename(str(path)) if path is not None else ""
        if not name[:6].isdigit():
            raise ValueError(
                f"{where}: image['event_0_path'] {path!r} must start (basename) with a 6-digit "
                "event file number"
            )
        return int(name[:6]) + self.file_index_offset

    def _slicer(self, seq_dir: Path) -> DSECEventSlicer:
        key = str(seq_dir)
        if key not in self._slicers:
            path = self.data_root / self.h5_pattern.format(seq=seq_dir.name)
            h, w = self.sensor_size
            self._slicers[key] = DSECEventSlicer(path, height=h, width=w)
        return self._slicers[key]

    def _rectify_map(self, seq_dir: Path) -> Optional[np.ndarray]:
        if self.rectify_pattern is None:
            return None
        key = str(seq_dir)
        if key not in self._rectify_maps:
            path = self.data_root / self.rectify_pattern.format(seq=seq_dir.name)
            self._rectify_maps[key] = read_rectify_map(path, *self.sensor_size)
        return self._rectify_maps[key]

    def _h5_events(self, seq_dir: Path, t0: int, t1: int) -> Events:
        events = self._slicer(seq_dir).get_events(t0, t1)
        rmap = self._rectify_map(seq_dir)
        if rmap is None or len(events) == 0:
            return events
        x, y = rectify_events(events.x, events.y, rmap)
        return Events(x, y, events.t, events.p)

    def event_sensor_shape(self, info: Mapping, image_shape: tuple) -> Tuple[int, int]:
        """EVENTS.SENSOR_SIZE (480, 640), after checking that EVENT_SCALE maps it onto the image."""
        sh, sw = self.sensor_size
        out_h, out_w = int(sh * self.event_scale), int(sw * self.event_scale)
        if (out_h, out_w) != tuple(image_shape):
            where = f"{info['_info_path']} (sample_idx {info['sample_idx']})"
            raise ValueError(
                f"{where}: events {sw} x {sh} at EVENT_SCALE {self.event_scale} give "
                f"{out_w} x {out_h} grids but the image is {image_shape[1]} x {image_shape[0]} "
                f"at IMAGE_SCALE {self.image_scale}; set the scales so the sizes agree"
            )
        return self.sensor_size

    @property
    def event_coord_scale(self) -> float:  # event pixels -> image pixels
        return self.event_scale

    def voxel_file(self, info: Mapping, seq_dir: Path, idx: int, j: int) -> Path:
        number = self._event_file_number(info, f"{info['_info_path']} (sample_idx {idx})")
        return seq_dir / "voxel" / f"{number:06d}_{j}.npz"

    def window_events(
        self, info: Mapping, seq_dir: Path, idx: int, times: np.ndarray, shape: tuple
    ) -> Tuple[Events, List[Tuple[int, int]]]:
        """SOURCE h5: events.h5 sliced over [t0, t0 + max t * PERIOD_US); raw: the npy file."""
        if self.event_source == "h5":
            if "time_stamp" not in info:
                raise ValueError(
                    f"{info['_info_path']} (sample_idx {idx}): EVENTS.SOURCE h5 needs the info's "
                    "'time_stamp' (the window start on the events.h5 clock), which it lacks"
                )
            t0 = int(info["time_stamp"]) + self.h5_time_offset_us
            windows = cumulative_windows(t0, self.period_us, times.tolist())
            t_end = max([t1 for _, t1 in windows], default=t0)
            return self._h5_events(seq_dir, t0, t_end), windows
        where = f"{info['_info_path']} (sample_idx {idx})"
        path = seq_dir / "raw_events" / f"{self._event_file_number(info, where):06d}.npy"
        events = read_dsec3dod_events(path, height=self.sensor_size[0], width=self.sensor_size[1])
        t0 = self.window_start(info, events, path)
        return events, cumulative_windows(t0, self.period_us, times.tolist())
