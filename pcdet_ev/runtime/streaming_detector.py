"""`StreamingDetector`: Ev-3DOD on a live stream, answering "the boxes at time t" for any t.

    det = StreamingDetector.from_config("cfgs/ev_synth_models/ev3dod.yaml",
                                        "checkpoints/ev_synth_models/ev3dod.pth")
    det.push_frame(points, image, t_us=frame_time, calib=calib,   # 10 Hz: the active step
                   pose=lidar_to_world)            # (MOTION_PRIOR / TRACK_FUSION: the tracker)
    det.push_events(x, y, t, p)                                   # chunks of any size
    out = det.query(frame_time + 37_512)                          # any t in the interval
    out["boxes"]  # (K, 7) [x, y, z, dx, dy, dz, heading] in the LiDAR frame of the last frame

The interval of a frame pushed at t0 is [t0, t0 + PERIOD_US) (DATA_CONFIG.EVENTS.PERIOD_US,
100 ms): ``query(t)`` answers for t0 <= t < t0 + PERIOD_US from the events of [t0, t), through
the same pipeline as the dataset loader and the batch model (at t = t0: stage 1's boxes). A t
outside that interval, or a query before the first frame, is a ValueError. Event handling
(late, out of order, duplicates, bounded memory) is `EventBuffer`'s; `stats` counts it. With
DATA_CONFIG.EVENTS.HISTORY h > 0 the windows are [t0 - h * PERIOD_US, t) as the loader's: the
detector keeps that much of the closed intervals' events when a frame arrives.

Threads: every public method may be called from any thread; the calls are serialised by one
lock (a `query` of one thread waits while another thread's `push_frame` runs the active step).
A typical robot stack pushes from its sensor callbacks and queries from its planner thread.

The event grid of [t0, t) is built from the held events at each query: its time axis is
normalised to the window (a bin is a fixed fraction of [t0, t)), so every event's bin weights
change with t and no running sum gives the same grid. What is incremental: the events are kept
sorted as they arrive (a window is a binary search, no copy or re-validation), and an answer is
cached per (t, events before t), so a repeated query costs nothing (docs/BENCHMARKS.md has the
grid's share of a query).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from functools import partial
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Union

import numpy as np
import torch

from pcdet_ev.config import load_config
from pcdet_ev.datasets.ev_waymo import EvWaymoDataset
from pcdet_ev.datasets.event_dataset import EventDataset
from pcdet_ev.datasets.events import as_timestamp_us
from pcdet_ev.datasets.pipeline import collate_batch, event_grid_to_image
from pcdet_ev.ops.event_voxel import events_to_voxel_grid
from pcdet_ev.registry import DATASET
from pcdet_ev.tracking.association import check_pose
from pcdet_ev.tracking.detections import check_detections
from pcdet_ev.tracking.kalman import KalmanTracker, track_motion_rows
from pcdet_ev.tracking.track_prior import needs_track_prior, stage1_detections, track_prior_rows
from pcdet_ev.utils.calibration import Calibration

from .event_buffer import EventBuffer, EventStreamStats, integer_option, read_chunk

__all__ = ["StreamingDetector"]

PathLike = Union[str, Path]
CalibLike = Union[Calibration, Mapping[str, Any]]


def _as_image(image: Any) -> np.ndarray:
    """(3, H, W) float in [0, 1] or (H, W, 3) uint8 RGB -> (3, H, W) float32 in [0, 1]."""
    arr = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if arr.ndim == 3 and min(arr.shape) == 0:
        raise ValueError(f"push_frame: image: empty {arr.shape}, expected an RGB image")
    if arr.ndim == 3 and arr.shape[2] == 3 and arr.dtype == np.uint8:
        return np.ascontiguousarray(arr.transpose(2, 0, 1), np.float32) / np.float32(255.0)
    if arr.ndim != 3 or arr.shape[0] != 3 or arr.dtype.kind != "f":
        raise ValueError(
            "push_frame: image: expected (3, H, W) float RGB in [0, 1] or (H, W, 3) uint8 RGB, "
            f"got {arr.dtype} {arr.shape}"
        )
    if not np.all(np.isfinite(arr)) or arr.min() < 0.0 or arr.max() > 1.0:
        raise ValueError("push_frame: image: float values must be finite and in [0, 1]")
    return np.ascontiguousarray(arr, np.float32)


def _as_calibration(calib: CalibLike, image_shape: Sequence[int]) -> Calibration:
    if isinstance(calib, Calibration):
        own = calib.image_shape
        if own is not None and tuple(own) != tuple(image_shape):
            raise ValueError(
                f"push_frame: calib: its image size {tuple(own)} differs from the image's "
                f"{tuple(image_shape)} (a calibration of another camera or scale?)"
            )
        return calib
    if isinstance(calib, Mapping):
        try:
            if "K" in calib:
                return Calibration(calib["K"], calib["T_cam_lidar"], image_shape)
            return Calibration.from_waymo(
                calib["image_0_intrinsic"], calib["image_0_extrinsic"], image_shape
            )
        except KeyError as err:
            raise ValueError(
                f"push_frame: calib: missing {err}; expected a Calibration, {{K (3, 3), "
                "T_cam_lidar (4, 4)}} or a Waymo info's {image_0_intrinsic, image_0_extrinsic}"
            ) from None
        except ValueError as err:
            raise ValueError(f"push_frame: calib: {err}") from None
    raise ValueError(f"push_frame: calib: expected a Calibration or a mapping, got {type(calib)}")


class StreamingDetector:
    """Ev-3DOD on a stream: `push_frame` (active step), `push_events`, `query(t_us)`.

    model: an eval-mode ``Ev3DOD``; dataset: an ``EvWaymoDataset`` of the same config built with
    ``include_infos=False`` (its processing turns pushed frames into the model's samples).
    tolerance_us, late_policy, drop_duplicates, max_events: see `EventBuffer`. cache_size:
    answers kept per interval.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        dataset: EvWaymoDataset,
        *,
        device: Union[str, torch.device] = "cpu",
        tolerance_us: int = 10000,
        late_policy: str = "raise",
        drop_duplicates: bool = False,
        max_events: int = 10_000_000,
        cache_size: int = 256,
    ) -> None:
        for method in ("active_step", "blind_step"):
            if not callable(getattr(model, method, None)):
                raise ValueError(
                    f"StreamingDetector: the model ({type(model).__name__}) has no {method}: "
                    "stream an Ev3DOD config (e.g. cfgs/ev_synth_models/ev3dod.yaml)"
                )
        head = getattr(model, "event_roi_head", None)
        if getattr(head, "ego_fc", None) is not None:
            raise ValueError(
                "StreamingDetector: this model's V3D-EF head reads the ego's odometry over [0, t) "
                "(EGO_MOTION_INPUT), which query() does not take: stream a config without it"
            )
        self.model = model.eval()
        self.dataset = dataset
        # MOTION_PRIOR / TRACK_FUSION: the Kalman tracker of the pushed frames' stage-1 boxes, as
        # the batch tables build it (pcdet_ev.tracking.track_prior); it needs each frame's pose
        self.tracker = KalmanTracker() if needs_track_prior(model) else None
        self.device = torch.device(device)
        self.period_us = int(round(dataset.period_us))
        # checked now, not at the first frame (an int-valued option that is not one is refused)
        check = EventBuffer(
            1,
            1,
            tolerance_us=tolerance_us,
            late_policy=late_policy,
            drop_duplicates=bool(drop_duplicates),
            max_events=max_events,
        )
        self.buffer_options = {"tolerance_us": check.tolerance_us, "late_policy": late_policy,
                               "drop_duplicates": check.drop_duplicates,
                               "max_events": check.current.max_events}  # fmt: skip
        self.cache_size = integer_option(cache_size, "cache_size", 0)
        self.events: Optional[EventBuffer] = None
        # EVENTS.HISTORY: the closed intervals' events of [t0 - HISTORY * PERIOD_US, t0)
        self.history_us = int(round(float(getattr(dataset, "event_history", 0.0)) * self.period_us))
        self._history = _empty_columns()
        self.state: Optional[Dict[str, Any]] = None
        self.frame_t_us: Optional[int] = None
        self.sensor_shape: Optional[tuple] = None
        self.image_shape: Optional[tuple] = None
        self.calib: Optional[Calibration] = None
        self.frames = 0
        self._early_dropped = 0  # events pushed before the first frame
        self.timings: Dict[str, float] = {}
        self._answers: OrderedDict[tuple, dict] = OrderedDict()
        self._lock = threading.RLock()

    # ------------------------------------------------------------------------------ build
    @classmethod
    def from_config(
        cls,
        cfg_file: PathLike,
        ckpt: PathLike,
        *,
        set_cfgs: Sequence[str] = (),
        device: Union[str, torch.device] = "cpu",
        logger: Optional[logging.Logger] = None,
        **options: Any,
    ) -> StreamingDetector:
        """The detector of an Ev3DOD config (DATASET EvWaymoDataset) with its checkpoint; every
        weight of the model must be in it (ValueError naming the file otherwise). options:
        the constructor's keyword arguments."""
        from pcdet_ev.models import build_network  # models import the registries' modules

        logger = logger or logging.getLogger(__name__)
        cfg = load_config(cfg_file, set_cfgs)
        name = cfg.DATA_CONFIG.get("DATASET")
        dataset_cls = DATASET.get(name) if isinstance(name, str) and name in DATASET else None
        if dataset_cls is None or not issubclass(dataset_cls, EventDataset):
            raise ValueError(f"{cfg_file}: DATA_CONFIG.DATASET {name!r}: the streaming detector "
                             "takes Ev-Waymo-layout configs (EvWaymoDataset)")  # fmt: skip
        if dataset_cls is not EvWaymoDataset:
            # DSEC-3DOD's events need its rectification maps and LiDAR merge: not streamed yet.
            raise ValueError(
                f"{cfg_file}: DATA_CONFIG.DATASET {name!r}: only EvWaymoDataset configs stream "
                "(pixel-aligned events); DSEC-3DOD does not yet"
            )
        dataset = EvWaymoDataset(
            dataset_cfg=cfg.DATA_CONFIG,
            class_names=cfg.CLASS_NAMES,
            training=False,
            logger=logger,
            include_infos=False,
        )
        model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
        model.load_params_for_eval(str(ckpt), logger=logger, to_cpu=True)
        return cls(model.to(device), dataset, device=device, **options)

    # ------------------------------------------------------------------------------ inputs
    def push_frame(
        self,
        points: Any,
        image: Any,
        t_us: int,
        calib: Optional[CalibLike] = None,
        pose: Any = None,
    ) -> Dict[str, Any]:
        """A new active frame at t_us: points (N, >= F) float LiDAR (DATA_CONFIG's
        src_feature_list), image (3, H, W) float RGB in [0, 1] or (H, W, 3) uint8 RGB at the
        event sensor's resolution, calib (Calibration / {K, T_cam_lidar}; None: the previous
        frame's), pose (4, 4) LiDAR-to-world (odometry; needed by a MOTION_PRIOR or
        TRACK_FUSION model, whose tracker takes consecutive frames one period apart). Runs the
        active step; opens the interval [t_us, t_us + PERIOD_US); returns the answer at t_us
        (stage 1's boxes)."""
        t_us = as_timestamp_us(t_us, "push_frame: t_us")
        pts = self._as_points(points)
        img = _as_image(image)
        if self.tracker is not None and pose is None:
            raise ValueError(
                "push_frame: pose: this model uses a tracker over the frames' boxes "
                "(MOTION_PRIOR / TRACK_FUSION): give each frame's LiDAR-to-world pose (4, 4)"
            )
        if pose is not None:  # checked whether or not this model reads it
            pose = check_pose(pose, "push_frame: pose")
        with self._lock:
            if self.frame_t_us is not None and t_us <= self.frame_t_us:
                raise ValueError(f"push_frame: t_us {t_us} is not after the last frame's "
                                 f"{self.frame_t_us}")  # fmt: skip
            shape = tuple(img.shape[1:])
            if self.sensor_shape is not None and shape != self.sensor_shape:
                raise ValueError(f"push_frame: image: {shape} differs from the first frame's "
                                 f"{self.sensor_shape} (the event sensor's size)")  # fmt: skip
            if calib is None and self.calib is None:
                raise ValueError("push_frame: calib: needed for the first frame")
            raw_calib = self.calib if calib is None else _as_calibration(calib, shape)
            cx, cy = float(raw_calib.K[0, 2]), float(raw_calib.K[1, 2])
            if not (0.0 < cx < shape[1] and 0.0 < cy < shape[0]):
                raise ValueError(
                    f"push_frame: calib: principal point ({cx:g}, {cy:g}) lies outside the "
                    f"{shape[1]} x {shape[0]} image: a calibration of another image size?"
                )
            start = time.perf_counter()
            pipeline = self.dataset.pipeline
            image_in, calib_in = pipeline.scale_image(img, raw_calib)
            sample = {"points": pts, "images": image_in, "calib": calib_in,
                      "frame_id": f"stream_{self.frames:06d}",
                      "image_shape": np.array(image_in.shape[1:], np.int64)}  # fmt: skip
            batch = collate_batch([pipeline.model_sample(sample)])
            from pcdet_ev.models import load_data_to_gpu

            load_data_to_gpu(batch, self.device)
            prior_fn = None
            if self.tracker is not None:
                gap = 1
                if self.frame_t_us is not None:  # frames skipped by a slow consumer
                    gap = max(1, int(round((t_us - self.frame_t_us) / self.period_us)))
                prior_fn = partial(self._track_prior, pose=pose, gap=gap)
            self.state = self.model.active_step(batch, prior_fn)
            self.timings = {"active_ms": 1e3 * (time.perf_counter() - start)}
            if self.events is None:
                self.sensor_shape = shape
                self.events = EventBuffer(*shape, **self.buffer_options)
            self.image_shape = tuple(image_in.shape[1:])
            self.calib = raw_calib
            self.frame_t_us = t_us
            self.frames += 1
            self._answers.clear()
            self._keep_history(t_us)
            self.events.start_interval(t_us, t_us + self.period_us)
            return self._answer_t0()

    def push_events(self, x: Any, y: Any, t_us: Any, p: Any) -> int:
        """A chunk of events x, y (M,) integer pixels of the event sensor, t_us (M,) int
        microseconds on the frames' clock, p (M,) polarity ({0, 1}, {-1, +1} or bool); any M,
        any order within the tolerance. Returns the events kept (rules: `EventBuffer`). Events
        pushed before the first frame have no interval: they are counted in
        `stats["before_frame_dropped"]` and dropped."""
        with self._lock:
            if self.events is None:
                # no sensor size yet: the format is checked all the same, then they are dropped
                early = read_chunk(x, y, t_us, p)
                if len(early) and (min(early.x.min(), early.y.min()) < 0):
                    raise ValueError("push_events: x, y: expected pixels >= 0")
                self._early_dropped += len(early)
                return 0
            return self.events.push(x, y, t_us, p)

    # ------------------------------------------------------------------------------ output
    def query(self, t_us: int) -> Dict[str, Any]:
        """The boxes at t_us, t0 <= t_us < t0 + PERIOD_US (t0 the last frame's time):
        {boxes (K, 7) float32, scores (K,) float32, labels (K,) int64 1-based, names (K,),
        t_us, frame_t_us, elapsed (fraction of the period)}."""
        t_us = as_timestamp_us(t_us, "query: t_us")
        with self._lock:
            if self.frame_t_us is None:
                raise ValueError("query: no frame yet (push_frame first)")
            t0, t1 = self.frame_t_us, self.frame_t_us + self.period_us
            if not t0 <= t_us < t1:
                raise ValueError(
                    f"query: t_us {t_us} is outside the current interval [{t0}, {t1}) of the "
                    f"last frame (t0 = {t0}, PERIOD_US {self.period_us})"
                )
            if t_us == t0:
                return self._answer_t0()
            key = (t_us, self.events.count_before(t_us))
            cached = self._answers.get(key)
            if cached is not None:
                self._answers.move_to_end(key)
                self.timings = {"grid_ms": 0.0, "model_ms": 0.0, "cached": 1.0}
                return _copied(cached)
            start = time.perf_counter()
            grid = self.event_grid(t_us)
            mid = time.perf_counter()
            voxels = torch.from_numpy(grid).to(self.device)[None, None]
            elapsed = (t_us - t0) / self.period_us
            pred = self.model.blind_step(self.state, voxels, elapsed)[0][0]
            answer = self._answer(pred, t_us)
            self.timings = {"grid_ms": 1e3 * (mid - start),
                            "model_ms": 1e3 * (time.perf_counter() - mid)}  # fmt: skip
            self._answers[key] = answer
            while len(self._answers) > self.cache_size:
                self._answers.popitem(last=False)
            return _copied(answer)

    def event_grid(self, t_us: int) -> np.ndarray:
        """(bins, H, W) float32: the model's event voxel grid of [t0 - HISTORY * PERIOD_US,
        t_us) (image size; EVENTS.HISTORY 0: [t0, t_us))."""
        with self._lock:
            x, y, t, p = self.events.window(t_us)
            if self.history_us:
                old = self._history
                x, y, t, p = (np.concatenate((old[k], v)) for k, v in zip("xytp", (x, y, t, p)))
            h, w = self.sensor_shape
            ds = self.dataset
            grid = events_to_voxel_grid(x, y, t, p, ds.num_bins, h, w, ds.normalize_events,
                                        self.frame_t_us - self.history_us, t_us)  # fmt: skip
            return event_grid_to_image(grid[None], self.image_shape)[0]

    def _keep_history(self, t_us: int) -> None:
        """Before the interval of a new frame at t_us opens: keep the events of [t_us -
        HISTORY * PERIOD_US, t_us) from the closing interval and the history before it."""
        if not self.history_us or self.events is None or self.frame_t_us is None:
            return
        x, y, t, p = self.events.window(t_us)
        joined = {k: np.concatenate((self._history[k], v)) for k, v in zip("xytp", (x, y, t, p))}
        keep = joined["t"] >= t_us - self.history_us
        self._history = {k: v[keep].copy() for k, v in joined.items()}

    @property
    def stats(self) -> Dict[str, int]:
        """Event counts (received, accepted, reordered, late / before-frame / duplicate /
        overflow drops), frames pushed and events held now."""
        with self._lock:
            counts = self.events.stats if self.events is not None else EventStreamStats()
            counts = counts.as_dict()
            counts["received"] += self._early_dropped
            counts["before_frame_dropped"] += self._early_dropped
            held = len(self.events) if self.events is not None else 0
            return {**counts, "frames": self.frames, "events_held": held}

    @property
    def interval(self) -> Optional[tuple]:
        """(t0, t1) microseconds of the interval queries answer for (None before a frame)."""
        if self.frame_t_us is None:
            return None
        return self.frame_t_us, self.frame_t_us + self.period_us

    # ------------------------------------------------------------------------------ helpers
    def _as_points(self, points: Any) -> np.ndarray:
        arr = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else points
        arr = np.asarray(arr)
        f = len(self.dataset.src_features)
        if arr.size == 0:
            return np.zeros((0, f), np.float32)
        if arr.ndim != 2 or arr.shape[1] < f or arr.dtype.kind not in "iuf":
            raise ValueError(
                f"push_frame: points: expected a numeric (N, >= {f}) array "
                f"{self.dataset.src_features}, got {arr.dtype} {arr.shape}"
            )
        arr = np.ascontiguousarray(arr[:, :f], np.float32)
        if not np.all(np.isfinite(arr)):
            bad = int(np.count_nonzero(~np.isfinite(arr).all(axis=1)))
            raise ValueError(f"push_frame: points: {bad} point(s) with NaN / inf values")
        return arr

    def _track_prior(
        self, preds0: Sequence[Mapping[str, torch.Tensor]], pose: np.ndarray, gap: int
    ) -> torch.Tensor:
        """The live tracker updated with the frame's stage-1 boxes -> track_prior (1, K, 10)."""
        assert self.tracker is not None
        det = stage1_detections(preds0[0], self.dataset.class_names)
        of_det = self.tracker.step(check_detections(det, "push_frame: stage-1 boxes"), pose, gap)
        rows = track_prior_rows(det["boxes_lidar"], det["label"], track_motion_rows(of_det, pose))
        return torch.from_numpy(rows)[None].to(self.device)

    def _answer_t0(self) -> Dict[str, Any]:
        return self._answer(self.state["preds0"][0], self.frame_t_us)

    def _answer(self, pred: Mapping[str, torch.Tensor], t_us: int) -> Dict[str, Any]:
        labels = pred["pred_labels"].detach().cpu().numpy().astype(np.int64)
        names = np.array(self.dataset.class_names, dtype=object)
        return {
            "boxes": pred["pred_boxes"][:, :7].detach().cpu().numpy().astype(np.float32),
            "scores": pred["pred_scores"].detach().cpu().numpy().astype(np.float32),
            "labels": labels,
            "names": names[labels - 1] if labels.size else np.zeros(0, object),
            "t_us": int(t_us),
            "frame_t_us": int(self.frame_t_us),
            "elapsed": (int(t_us) - int(self.frame_t_us)) / self.period_us,
        }


def _copied(answer: Mapping[str, Any]) -> Dict[str, Any]:
    """An answer whose arrays the caller owns: changing them leaves the cache as it was."""
    return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in answer.items()}


def _empty_columns() -> Dict[str, np.ndarray]:
    """No events, as the event buffer's columns x, y (int32), t (int64), p (int8)."""
    return {"x": np.zeros(0, np.int32), "y": np.zeros(0, np.int32), "t": np.zeros(0, np.int64),
            "p": np.zeros(0, np.int8)}  # fmt: skip
