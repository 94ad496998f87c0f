"""Latency-aware (streaming) evaluation: the streaming-AP rule of Li, Wang and Ramanan (ECCV
2020) for blind-time detection. At each label time tau the method is scored with the latest
answer that was *available* at tau, so a slow model pays for its latency.

The replay is a simulation on a clock that advances by the measured wall time of each real
computation (divided by `speedup`, to ask "what if the hardware were k times faster"). One
worker (this process) runs the jobs; whenever it is free at time `now` it takes:

- an **active step** on the newest frame that has arrived (t_n <= now), if it is newer than
  the detector's state and the state has been queried `queries_per_frame` times or up to its
  interval's end (or there is no state); its answer (stage 1's boxes, for time t_n) is
  available when the step ends;
- otherwise a **blind query** for time min(now, end of the state's interval - 1 us), from the
  events of [t_m, that time) (pushing them is part of the job), at most every 10 ms (100 Hz:
  a fast worker idles until the next tick); when the state's interval is answered to its end
  and no newer frame has come, the worker idles until the next frame arrives.

Scoring: for frame n and label j (tau = t_n + j * period / 10), the latest answer available
at tau, moved from the LiDAR frame of its own frame m into frame n's with the two poses (the
labels of an interval are in its frame's LiDAR frame); no answer yet is an empty prediction.

The baselines run the same schedule with no blind queries (their answers cost nothing beyond
the active step): `online_hold` answers tau with the latest available stage-1 boxes;
`online_const_velocity` extrapolates them to tau along the motion between the two latest
processed frames (CTRV, the offline baseline's association and gates).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np

from pcdet_ev.evaluation.blind_time import frame_id_of
from pcdet_ev.tracking.association import (
    DEFAULT_MAX_DISTANCE,
    associate_boxes,
    relative_transform,
    transform_boxes,
)
from pcdet_ev.tracking.motion import extrapolate_ctrv

from .replay import StreamFrame, event_chunks, read_stream_frame
from .streaming_detector import StreamingDetector

__all__ = ["Answer", "simulate_sequence", "streaming_entries", "STREAM_METHODS"]

STREAM_METHODS = ("ev3dod", "online_hold", "online_const_velocity")


@dataclass
class Answer:
    """An output: available at `available_us` (simulated clock), for time `t_us`, in the LiDAR
    frame of sequence frame `frame` (boxes (K, 7), scores (K,), names (K,))."""

    available_us: float
    t_us: int
    frame: int
    boxes: np.ndarray
    scores: np.ndarray
    names: np.ndarray
    active: bool


@dataclass
class Schedule:
    """What one simulated replay of a sequence did."""

    answers: List[Answer] = field(default_factory=list)
    active_ms: List[float] = field(default_factory=list)
    query_ms: List[float] = field(default_factory=list)
    frames_processed: List[int] = field(default_factory=list)


def _answer(available: float, t_us: int, frame: int, out: Mapping[str, Any], active: bool):
    return Answer(
        available,
        int(t_us),
        frame,
        out["boxes"].astype(np.float64),
        out["scores"],
        np.asarray(out["names"]).astype(str),
        active,
    )


def simulate_sequence(
    detector: StreamingDetector,
    dataset: Any,
    indices: Sequence[int],
    *,
    queries_per_frame: int,
    speedup: float = 1.0,
    query_interval_us: int = 10_000,
    read_frame: Callable[[Any, int], StreamFrame] = read_stream_frame,
    clock: Callable[[], float] = time.perf_counter,
) -> Schedule:
    """Replays the frames `indices` (one sequence, in time order) through `detector` on the
    simulated clock of the module docstring; queries at most every `query_interval_us` (100 Hz).
    queries_per_frame 0: active steps only. clock: seconds, for the jobs' wall times."""
    if not speedup > 0:
        raise ValueError(f"speedup: expected > 0, got {speedup}")
    period = detector.period_us
    times = [int(dataset.infos[i]["time_stamp"]) for i in indices]
    end = times[-1] + period
    sched = Schedule()
    now = float(times[0])
    state: Optional[int] = None  # position in `indices` of the detector's frame
    frame: Optional[StreamFrame] = None
    queries = pushed = 0
    next_query = now
    while now < end:
        newest = int(np.searchsorted(times, now, side="right")) - 1
        next_frame = float(times[newest + 1]) if newest + 1 < len(times) else end
        answered = frame is not None and pushed >= frame.t0_us + period  # up to its end
        if state is None or (newest > state and (queries >= queries_per_frame or answered)):
            frame = read_frame(dataset, indices[newest])
            start = clock()
            out = detector.push_frame(
                frame.points, frame.image, frame.t0_us, frame.calib, pose=frame.pose
            )
            wall = 1e3 * (clock() - start)
            now += wall * 1e3 / speedup
            sched.active_ms.append(wall)
            sched.frames_processed.append(newest)
            sched.answers.append(_answer(now, frame.t0_us, newest, out, True))
            state, queries, pushed = newest, 0, frame.t0_us
            next_query = frame.t0_us + query_interval_us
            continue
        last = frame.t0_us + period - 1
        if queries_per_frame == 0 or pushed > last:  # nothing left to answer: wait for a frame
            now = next_frame
            continue
        if now < next_query:  # 100 Hz at most: idle until the next tick (or a new frame)
            now = min(float(next_query), next_frame)
            continue
        t_q = int(min(now, last))
        next_query = now + query_interval_us
        start = clock()
        for chunk in event_chunks(frame.events, pushed, t_q, 1000):
            detector.push_events(*chunk)
        out = detector.query(t_q)
        wall = 1e3 * (clock() - start)
        now += wall * 1e3 / speedup
        pushed = t_q + (1 if t_q == last else 0)
        sched.query_ms.append(wall)
        sched.answers.append(_answer(now, t_q, state, out, False))
        queries += 1
    return sched


def _const_velocity(prev: Answer, cur: Answer, pose_prev, pose_cur, t_us: int, period: int):
    """cur's boxes extrapolated to t_us along their motion since prev (in cur's frame)."""
    boxes = cur.boxes.copy()
    if len(prev.boxes) and len(cur.boxes):
        moved = transform_boxes(prev.boxes, relative_transform(pose_prev, pose_cur))
        gap = (cur.t_us - prev.t_us) / period
        limits = {k: v * gap for k, v in DEFAULT_MAX_DISTANCE.items()}
        ia, ib = associate_boxes(cur.boxes, cur.names, moved, prev.names, limits)
        if len(ia):
            dt = [(t_us - cur.t_us) / period]
            boxes[ia] = extrapolate_ctrv(moved[ib], cur.boxes[ia], gap, dt)[0]
    return boxes


def streaming_entries(
    sched: Schedule,
    dataset: Any,
    indices: Sequence[int],
    method: str,
    period_us: int,
    num_steps: int = 10,
) -> List[Dict[str, Any]]:
    """Prediction entries of every (frame, label time) of the sequence under the streaming
    rule (module docstring), for `method` in STREAM_METHODS."""
    if method not in STREAM_METHODS:
        raise ValueError(f"method: expected one of {STREAM_METHODS}, got {method!r}")
    infos = [dataset.infos[i] for i in indices]
    avail = np.array([a.available_us for a in sched.answers])
    order = np.argsort(avail, kind="stable")
    avail_sorted = avail[order]
    entries = []
    for n, info in enumerate(infos):
        for j in range(num_steps):
            tau = int(info["time_stamp"]) + j * period_us // num_steps
            k = int(np.searchsorted(avail_sorted, tau, side="right"))
            usable = [sched.answers[i] for i in order[:k]]
            if method != "ev3dod":
                usable = [a for a in usable if a.active]
            boxes, scores, names = np.zeros((0, 7)), np.zeros(0), np.zeros(0, str)
            if usable:
                ans = max(usable, key=lambda a: (a.t_us, a.available_us))
                boxes, scores, names = ans.boxes, ans.scores, ans.names
                if method == "online_const_velocity":
                    older = [a for a in usable if a.frame < ans.frame]
                    if older:
                        prev = max(older, key=lambda a: a.t_us)
                        boxes = _const_velocity(
                            prev,
                            ans,
                            infos[prev.frame]["pose"],
                            infos[ans.frame]["pose"],
                            tau,
                            period_us,
                        )
                if ans.frame != n:
                    move = relative_transform(infos[ans.frame]["pose"], info["pose"])
                    boxes = transform_boxes(boxes, move) if len(boxes) else boxes
            entries.append(
                {
                    "frame_id": frame_id_of(info),
                    "time_index": j,
                    "t": j / num_steps,
                    "name": names,
                    "score": scores,
                    "boxes_lidar": np.asarray(boxes, np.float64).reshape(-1, 7),
                }
            )
    return entries
