"""The streaming (latency-aware) evaluation: the schedule a worker of known speed follows, and
the rule that scores each label time with the latest answer available then."""

from __future__ import annotations

import numpy as np
import pytest

from pcdet_ev.runtime.replay import StreamFrame
from pcdet_ev.runtime.stream_eval import Answer, Schedule, simulate_sequence, streaming_entries

PERIOD = 100_000


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class FakeDetector:
    """Active step `active_ms`, query `query_ms` on the fake clock; one box that moves +1 m
    in x per 10 ms of blind time."""

    period_us = PERIOD

    def __init__(self, clock: FakeClock, active_ms: float, query_ms: float) -> None:
        self.clock, self.active_ms, self.query_ms = clock, active_ms, query_ms
        self.calls = []

    def _out(self, x: float) -> dict:
        return {"boxes": np.array([[x, 0, 0, 4, 2, 1.5, 0]], np.float32),
                "scores": np.array([0.9], np.float32), "names": np.array(["Vehicle"])}  # fmt: skip

    def push_frame(self, points, image, t_us, calib, pose=None):
        self.clock.t += self.active_ms / 1e3
        self.t0 = t_us
        self.calls.append(("frame", t_us))
        return self._out(0.0)

    def push_events(self, *chunk):
        self.calls.append(("events", len(chunk[2])))

    def query(self, t_us):
        self.clock.t += self.query_ms / 1e3
        self.calls.append(("query", t_us))
        return self._out((t_us - self.t0) / 10_000)


def fake_dataset(n: int):
    infos = [{"frame_id": f"s_{i:03d}", "time_stamp": i * PERIOD, "pose": np.eye(4)}
             for i in range(n)]  # fmt: skip

    def read(ds, i):
        t0 = i * PERIOD
        t = np.arange(t0, t0 + PERIOD, 500, dtype=np.int64)
        z = np.zeros(len(t), np.int32)
        return StreamFrame(np.zeros((0, 4)), None, None, t0, (z, z, t, np.ones(len(t))), infos[i])

    class DS:
        pass

    ds = DS()
    ds.infos = infos
    return ds, read


def run(active_ms, query_ms, q, n=5, speedup=1.0):
    clock = FakeClock()
    det = FakeDetector(clock, active_ms, query_ms)
    ds, read = fake_dataset(n)
    sched = simulate_sequence(det, ds, list(range(n)), queries_per_frame=q, speedup=speedup,
                              read_frame=read, clock=clock)  # fmt: skip
    return det, ds, sched


def test_fast_worker_answers_every_frame_at_100_hz():
    det, _, sched = run(active_ms=5, query_ms=1, q=9)
    assert sched.frames_processed == [0, 1, 2, 3, 4]
    queries = [t for kind, t in det.calls if kind == "query"]
    # ticks at t0 + 10 ms ... t0 + 90 ms (the first after the 5 ms active step)
    assert queries[:9] == [k * 10_000 for k in range(1, 10)]
    assert all(abs(a.available_us - a.t_us - (5e3 if a.active else 1e3)) < 1 for a in sched.answers)


def test_slow_active_step_skips_frames_and_speedup_undoes_it():
    _, _, slow = run(active_ms=250, query_ms=40, q=2, n=10)
    assert slow.frames_processed[0] == 0 and len(slow.frames_processed) < 10
    # every frame taken is the newest that had arrived when the worker became free
    for prev, cur in zip(slow.answers, slow.answers[1:]):
        if cur.active:
            assert cur.t_us == (int(prev.available_us) // PERIOD) * PERIOD
    _, _, fast = run(active_ms=250, query_ms=40, q=2, n=10, speedup=10)
    assert fast.frames_processed == list(range(10))


def test_queries_stop_at_the_interval_end_until_a_new_frame():
    det, _, sched = run(active_ms=5, query_ms=1, q=50, n=2)
    queries = [t for kind, t in det.calls if kind == "query"]
    assert max(queries[:10]) == PERIOD - 1  # the last query of frame 0 is clamped to its end
    assert sched.frames_processed == [0, 1]


def test_each_label_time_gets_the_latest_answer_available_then():
    ds, _ = fake_dataset(2)
    ds.infos[1]["pose"] = np.eye(4)
    ds.infos[1]["pose"][0, 3] = 5.0  # frame 1's LiDAR is 5 m ahead of frame 0's
    box = lambda x: np.array([[x, 0, 0, 4, 2, 1.5, 0]])  # noqa: E731
    sched = Schedule(answers=[
        Answer(30_000, 0, 0, box(0.0), np.array([0.9]), np.array(["Vehicle"]), True),
        Answer(65_000, 40_000, 0, box(4.0), np.array([0.8]), np.array(["Vehicle"]), False),
    ])  # fmt: skip
    ev = streaming_entries(sched, ds, [0, 1], "ev3dod", PERIOD)
    hold = streaming_entries(sched, ds, [0, 1], "online_hold", PERIOD)
    x = {(e["frame_id"], e["time_index"]): e["boxes_lidar"][:, 0] for e in ev}
    assert len(x[("s_000", 0)]) == 0 and len(x[("s_000", 2)]) == 0  # nothing available yet
    assert x[("s_000", 3)] == pytest.approx([0.0])  # the active answer, out at 30 ms
    assert x[("s_000", 6)] == pytest.approx([0.0]) and x[("s_000", 7)] == pytest.approx([4.0])
    # frame 1 was never processed: frame 0's answer, moved into frame 1's LiDAR frame
    assert x[("s_001", 0)] == pytest.approx([4.0 - 5.0])
    assert all(e["boxes_lidar"][:, 0].tolist() in ([], [0.0], [-5.0]) for e in hold)
    assert len(ev) == len(hold) == 20


def test_const_velocity_extrapolates_the_latest_pair():
    ds, _ = fake_dataset(3)
    box = lambda x: np.array([[x, 0, 0, 4, 2, 1.5, 0]])  # noqa: E731
    a = lambda t, f, x: Answer(t + 1, t, f, box(x), np.array([0.9]), np.array(["Vehicle"]), True)  # noqa: E731
    sched = Schedule(answers=[a(0, 0, 0.0), a(100_000, 1, 1.0)])
    cv = streaming_entries(sched, ds, [0, 1, 2], "online_const_velocity", PERIOD)
    x = {(e["frame_id"], e["time_index"]): float(e["boxes_lidar"][0, 0]) for e in cv
         if len(e["boxes_lidar"])}  # fmt: skip
    assert x[("s_001", 5)] == pytest.approx(1.5)  # 1 m per period, half a period later
    assert x[("s_002", 5)] == pytest.approx(2.5)  # frame 2 never processed: extrapolated on
    with pytest.raises(ValueError, match="method"):
        streaming_entries(sched, ds, [0, 1, 2], "kalman", PERIOD)
