"""Replaying a recorded Ev-Waymo-layout dataset as a live stream (the demo, `stream_eval`,
`tools/benchmark.py`): a frame's sensor data as a robot would deliver it, and one interval
pushed through a `StreamingDetector` with events in chunks and queries at a fixed rate."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence

import numpy as np

from pcdet_ev.datasets.ev_waymo.ev_waymo_dataset import EvWaymoDataset, read_png
from pcdet_ev.datasets.events import read_ev_waymo_events
from pcdet_ev.evaluation.blind_time import frame_id_of
from pcdet_ev.utils.calibration import Calibration

from .streaming_detector import StreamingDetector

__all__ = [
    "StreamFrame",
    "recorded_dataset",
    "read_stream_frame",
    "event_chunks",
    "replay_interval",
    "answer_entry",
]


@dataclass
class StreamFrame:
    """One active frame as delivered: points (N, F) float32, image (3, H, W) float32 at file
    resolution, calib, t0_us, events x, y, t, p of its interval, and its info (GT, poses);
    pose (4, 4) LiDAR-to-world, the odometry a MOTION_PRIOR model's tracker takes."""

    points: np.ndarray
    image: np.ndarray
    calib: Calibration
    t0_us: int
    events: tuple
    info: Mapping[str, Any]
    pose: Optional[np.ndarray] = None


def recorded_dataset(
    detector: StreamingDetector,
    root: Any = None,
    split: str = "val",
    logger: Any = None,
) -> EvWaymoDataset:
    """The detector's DATA_CONFIG over recorded data at `root` (default its DATA_PATH), split
    `split`, to replay frames from."""
    cfg = dict(detector.dataset.dataset_cfg, DATA_SPLIT={"train": split, "test": split})
    return EvWaymoDataset(
        dataset_cfg=cfg,
        class_names=detector.dataset.class_names,
        training=False,
        root_path=root,
        logger=logger,
    )


def read_stream_frame(dataset: EvWaymoDataset, index: int) -> StreamFrame:
    """Sample `index` of an Ev-Waymo-layout dataset as raw sensor data (not model input)."""
    info = dataset.infos[index]
    seq, idx = Path(info["_seq_dir"]), int(info["sample_idx"])
    image = read_png(
        dataset.info_file(info["image"].get("image_0_path"), seq / "image_0" / f"{idx:04d}.png")
    )
    h, w = image.shape[1:]
    calib = Calibration.from_waymo(
        info["image"]["image_0_intrinsic"], info["image"]["image_0_extrinsic"], (h, w)
    )
    path = dataset.info_file(info.get("event_path"), seq / "raw_events" / f"{idx:04d}.npz")
    events = read_ev_waymo_events(path, height=h, width=w)
    points = dataset.sample_points(info, seq, idx)
    return StreamFrame(
        points,
        image,
        calib,
        int(info["time_stamp"]),
        (events.x, events.y, events.t, events.p),
        info,
        None if info.get("pose") is None else np.asarray(info["pose"], dtype=np.float64),
    )


def event_chunks(events: tuple, t_from: int, t_to: int, chunk_us: int) -> Iterator[tuple]:
    """The events of [t_from, t_to) (t sorted) as consecutive chunks of `chunk_us` each."""
    t = events[2]
    for start in range(int(t_from), int(t_to), int(chunk_us)):
        i0, i1 = np.searchsorted(t, [start, min(start + chunk_us, t_to)], side="left")
        if i1 > i0:
            yield tuple(a[i0:i1] for a in events)


def replay_interval(
    detector: StreamingDetector,
    frame: StreamFrame,
    query_offsets_us: Sequence[int],
    chunk_us: int = 1000,
) -> List[Dict[str, Any]]:
    """Pushes `frame`, then its events in `chunk_us` chunks in time order, querying at each
    offset (us after t0, ascending) once the events before it are pushed. Returns the answers
    (offset 0: the frame's own), each with `latency_ms` (the query's wall time)."""
    start = time.perf_counter()
    answers = []
    first = detector.push_frame(
        frame.points, frame.image, frame.t0_us, frame.calib, pose=frame.pose
    )
    first["latency_ms"] = 1e3 * (time.perf_counter() - start)
    pushed = frame.t0_us
    for offset in query_offsets_us:
        t_q = frame.t0_us + int(offset)
        for chunk in event_chunks(frame.events, pushed, t_q, chunk_us):
            detector.push_events(*chunk)
        pushed = max(pushed, t_q)
        if offset == 0:
            answers.append(first)
            continue
        start = time.perf_counter()
        answer = detector.query(t_q)
        answer["latency_ms"] = 1e3 * (time.perf_counter() - start)
        answers.append(answer)
    return answers


def answer_entry(
    dataset: EvWaymoDataset, frame: StreamFrame, answer: Mapping[str, Any], time_index: int
) -> Dict[str, Any]:
    """A query answer -> the prediction entry `evaluation.blind_time` scores."""
    batch = {"frame_id": [frame_id_of(frame.info)], "metadata": [{}]}
    pred = {
        "pred_boxes": answer["boxes"],
        "pred_scores": answer["scores"],
        "pred_labels": answer["labels"],
    }
    return dataset.generate_prediction_dicts(
        batch, [pred], dataset.class_names, time_index=time_index
    )[0]
