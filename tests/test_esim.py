"""ESIM event simulator vs a plain-Python reference of esim.cpp's rules, plus physics checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pcdet_ev.datasets.synthetic.esim import (
    EventSimulator,
    adaptive_substeps,
    lin_log,
    log_intensity,
)


def reference_events(frames, times, cpos, cneg, refractory_us, log_eps=1e-3, mode="log"):
    """Plain loops over pixels: esim.cpp semantics with integer-us ceil timestamps."""
    h, w = frames[0].shape
    logs = [log_intensity(f, log_eps, mode).reshape(-1) for f in frames]
    i0 = list(logs[0])
    ref = list(logs[0])
    last = [None] * (h * w)
    out = []
    for frame_log, t0, t1 in zip(logs[1:], times[:-1], times[1:]):
        dt = t1 - t0
        events = []
        for k in range(h * w):
            a, b = i0[k], frame_log[k]
            if abs(b - a) > 1e-6:
                pol = 1 if b >= a else -1
                c = cpos[k] if pol > 0 else cneg[k]
                while True:
                    cross = ref[k] + pol * c
                    inside = (a < cross <= b) if pol > 0 else (b <= cross < a)
                    if not inside:
                        break
                    t = t0 + min(max(math.ceil((cross - a) / (b - a) * dt), 1), dt)
                    if last[k] is None or t - last[k] >= refractory_us:
                        events.append((t, k % w, k // w, pol))
                        last[k] = t
                    ref[k] = cross
            i0[k] = b
        events.sort(key=lambda e: e[0])  # stable: ties keep pixel order
        out.append(events)
    return out, np.array(ref).reshape(h, w)


def run_sim(sim, frames, times):
    sim.reset(frames[0], times[0])
    return [sim.step(f, t) for f, t in zip(frames[1:], times[1:])]


def as_tuples(ev):
    x, y, t, p = ev
    return [(int(a), int(b), int(c), int(d)) for a, b, c, d in zip(t, x, y, p)]


@pytest.mark.parametrize("refractory_us", [0, 250])
@pytest.mark.parametrize("mode", ["log", "linlog"])
def test_matches_reference_on_random_frames(refractory_us, mode):
    rng = np.random.default_rng(3)
    h, w = 5, 7
    frames = [rng.random((h, w)) for _ in range(6)]
    frames[2] = frames[1].copy()  # an unchanged frame
    times = [1000, 1700, 2000, 3001, 3500, 6000]
    sim = EventSimulator(h, w, refractory_us=refractory_us, seed=5, log_mode=mode, sigma=0.05)
    got = run_sim(sim, frames, times)
    expected, ref = reference_events(
        frames, times, sim.contrast_pos, sim.contrast_neg, refractory_us, mode=mode
    )
    assert sum(len(e) for e in expected) > 100
    for g, e in zip(got, expected):
        assert as_tuples(g) == e
    np.testing.assert_array_equal(sim.reference, ref)
    assert len(got[1][0]) == 0


def test_output_format_times_in_interval_and_sorted():
    rng = np.random.default_rng(0)
    sim = EventSimulator(12, 9, seed=1)
    sim.reset(rng.random((12, 9)), 10**15)  # Waymo-like absolute microseconds
    x, y, t, p = sim.step(rng.random((12, 9)), 10**15 + 333)
    assert (x.dtype, y.dtype, t.dtype, p.dtype) == (np.uint16, np.uint16, np.int64, np.int8)
    assert len(t) > 50
    assert t.min() > 10**15 and t.max() <= 10**15 + 333
    assert np.all(np.diff(t) >= 0)
    assert set(np.unique(p)) == {-1, 1}
    assert x.max() < 9 and y.max() < 12
    assert sim.time_us == 10**15 + 333


def test_constant_image_gives_no_events():
    frame = np.random.default_rng(1).random((8, 8))
    sim = EventSimulator(8, 8, seed=0)
    sim.reset(frame, 0)
    for k in range(1, 4):
        x, y, t, p = sim.step(frame.copy(), k * 1000)
        assert len(x) == len(y) == len(t) == len(p) == 0
        assert t.dtype == np.int64 and x.dtype == np.uint16


@pytest.mark.parametrize("steps", [1, 10])
@pytest.mark.parametrize("direction", [1, -1])
def test_brightness_ramp_count_and_polarity(steps, direction):
    h, w = 6, 10
    lo, hi = 0.05, 0.6
    a, b = (lo, hi) if direction > 0 else (hi, lo)
    levels = np.geomspace(a + 1e-3, b + 1e-3, steps + 1) - 1e-3
    sim = EventSimulator(h, w, contrast=0.2, sigma=0.03, seed=2)
    sim.reset(np.full((h, w), levels[0]), 0)
    counts = np.zeros(h * w, np.int64)
    for k, level in enumerate(levels[1:], start=1):
        x, y, t, p = sim.step(np.full((h, w), level), k * 1000)
        assert np.all(p == direction)
        np.add.at(counts, y.astype(np.int64) * w + x, 1)
    delta = abs(math.log(b + 1e-3) - math.log(a + 1e-3))
    c = sim.contrast_pos if direction > 0 else sim.contrast_neg
    np.testing.assert_array_equal(counts, np.floor(delta / c).astype(np.int64))
    assert counts.min() >= 8  # |dlog| = 2.4, C ~ 0.2


def test_refractory_suppresses_but_moves_reference():
    sim = EventSimulator(1, 1, contrast=0.2, sigma=0.0, refractory_us=300, seed=0)
    base = 0.1
    sim.reset(np.full((1, 1), base), 0)
    log0 = math.log(base + 1e-3)
    # five crossings, at about 200, 400, ..., 1000 us
    bright = math.exp(log0 + 1.0 + 1e-9) - 1e-3
    x, y, t, p = sim.step(np.full((1, 1), bright), 1000)
    assert np.abs(t - np.array([200, 600, 1000])).max() <= 1
    assert np.all(p == 1)
    assert sim.reference[0, 0] == pytest.approx(log0 + 1.0, abs=1e-9)
    # the next crossing lands ~100 us after the last event: suppressed, reference still moves
    brighter = math.exp(log0 + 1.2 + 2e-9) - 1e-3
    x, y, t, p = sim.step(np.full((1, 1), brighter), 1200)
    assert len(t) == 0
    assert sim.reference[0, 0] == pytest.approx(log0 + 1.2, abs=1e-9)
    # without a refractory period all of them come out
    sim0 = EventSimulator(1, 1, contrast=0.2, sigma=0.0, refractory_us=0, seed=0)
    sim0.reset(np.full((1, 1), base), 0)
    assert len(sim0.step(np.full((1, 1), bright), 1000)[2]) == 5


def test_deterministic_per_seed():
    rng = np.random.default_rng(4)
    frames = [rng.random((10, 11)) for _ in range(3)]
    times = [0, 500, 1000]
    kw = dict(refractory_us=50, shot_noise_rate_hz=200.0, leak_rate_hz=100.0)
    a = run_sim(EventSimulator(10, 11, seed=9, **kw), frames, times)
    b = run_sim(EventSimulator(10, 11, seed=9, **kw), frames, times)
    c = run_sim(EventSimulator(10, 11, seed=10, **kw), frames, times)
    for ea, eb in zip(a, b):
        for u, v in zip(ea, eb):
            np.testing.assert_array_equal(u, v)
    assert any(as_tuples(ea) != as_tuples(ec) for ea, ec in zip(a, c))


def test_thresholds_distribution():
    sim = EventSimulator(100, 100, contrast=0.2, sigma=0.03, seed=0)
    for c in (sim.contrast_pos, sim.contrast_neg):
        assert c.mean() == pytest.approx(0.2, abs=0.002)
        assert c.std() == pytest.approx(0.03, abs=0.002)
    assert not np.array_equal(sim.contrast_pos, sim.contrast_neg)
    wide = EventSimulator(100, 100, contrast=0.05, sigma=0.1, seed=0)
    assert wide.contrast_pos.min() == 0.01


def test_noise_events_rates_and_polarity():
    h, w, dt = 40, 50, 100_000
    frame = np.full((h, w), 0.3)
    shot = EventSimulator(h, w, seed=1, shot_noise_rate_hz=5.0)
    shot.reset(frame, 0)
    x, y, t, p = shot.step(frame, dt)
    expected = 5.0 * h * w * dt * 1e-6  # 1000
    assert abs(len(t) - expected) < 5 * math.sqrt(expected)
    assert abs(np.mean(p == 1) - 0.5) < 0.1
    assert t.min() > 0 and t.max() <= dt and np.all(np.diff(t) >= 0)
    leak = EventSimulator(h, w, seed=1, leak_rate_hz=5.0)
    leak.reset(frame, 0)
    x, y, t, p = leak.step(frame, dt)
    assert abs(len(t) - expected) < 5 * math.sqrt(expected)
    assert np.all(p == 1)
    # noise leaves the reference alone
    np.testing.assert_array_equal(leak.reference, log_intensity(frame))


def test_adaptive_substeps():
    assert adaptive_substeps(0.0) == 1
    assert adaptive_substeps(1.0) == 1
    assert adaptive_substeps(1.01) == 2
    assert adaptive_substeps(37.2) == 38
    assert adaptive_substeps(10.0, max_step_px=0.5) == 20
    with pytest.raises(ValueError, match="max_pixel_motion"):
        adaptive_substeps(float("nan"))
    with pytest.raises(ValueError, match="max_step_px"):
        adaptive_substeps(3.0, max_step_px=0.0)


def test_lin_log_is_continuous_and_log_above_20dn():
    x = np.array([0.0, 10 / 255, 20 / 255, 100 / 255, 1.0])
    y = lin_log(x)
    assert y[0] == 0.0
    assert y[1] == pytest.approx(10 * math.log(20) / 20, abs=1e-8)
    assert y[2] == pytest.approx(math.log(20), abs=1e-8)
    assert y[3] == pytest.approx(math.log(100), abs=1e-8)
    assert y[4] == pytest.approx(math.log(255), abs=1e-8)


def test_bad_input_raises_value_error():
    sim = EventSimulator(4, 5)
    with pytest.raises(RuntimeError, match="reset"):
        sim.step(np.zeros((4, 5)), 10)
    with pytest.raises(ValueError, match="first_frame"):
        sim.reset(np.zeros((5, 4)), 0)
    sim.reset(np.zeros((4, 5)), 100)
    with pytest.raises(ValueError, match="t_us"):
        sim.step(np.zeros((4, 5)), 100)
    with pytest.raises(ValueError, match="frame"):
        sim.step(np.full((4, 5), -0.1), 200)
    with pytest.raises(ValueError, match="frame"):
        sim.step(np.full((4, 5), np.nan), 200)
    with pytest.raises(ValueError, match="contrast"):
        EventSimulator(4, 5, contrast=0.0)
    with pytest.raises(ValueError, match="height"):
        EventSimulator(0, 5)
    with pytest.raises(ValueError, match="refractory_us"):
        EventSimulator(4, 5, refractory_us=-1)
    with pytest.raises(ValueError, match="log_mode"):
        EventSimulator(4, 5, log_mode="exp")


def test_moving_box_events_concentrate_on_it():
    from pcdet_ev.datasets.synthetic.camera import render_intensity
    from pcdet_ev.utils.calibration import Calibration

    h, w = 120, 160
    K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    T = np.eye(4)  # camera at 1.6 m looking along +x (world), static
    T[:3, :3] = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=float).T
    T[:3, 3] = [0, 0, 1.6]
    calib = Calibration(K, np.linalg.inv(T), (h, w))

    def box_at(s):  # a car crossing from left to right at 12 m, 20 m/s for 0.1 s
        return np.array([[12.0, 1.0 - 2.0 * s, 0.8, 4.5, 1.9, 1.6, 0.0]])

    def corners(box):
        x, y, z, dx, dy, dz, _ = box[0]
        g = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        return np.array([x, y, z]) + g * np.array([dx, dy, dz]) / 2

    uv0 = calib.project(corners(box_at(0.0)))[0]
    uv1 = calib.project(corners(box_at(1.0)))[0]
    n = adaptive_substeps(np.abs(uv1 - uv0).max())
    assert n >= 20
    sim = EventSimulator(h, w, seed=0, refractory_us=100)
    sim.reset(render_intensity(K, T, box_at(0.0), [0.6], (h, w)), 0)
    ev = [
        sim.step(render_intensity(K, T, box_at(k / n), [0.6], (h, w)), k * 100_000 // n)
        for k in range(1, n + 1)
    ]
    x = np.concatenate([e[0] for e in ev]).astype(int)
    y = np.concatenate([e[1] for e in ev]).astype(int)
    uv = np.concatenate([uv0, uv1])
    u_lo, v_lo = np.floor(uv.min(0)).astype(int) - 1
    u_hi, v_hi = np.ceil(uv.max(0)).astype(int) + 1
    inside = (x >= u_lo) & (x <= u_hi) & (y >= v_lo) & (y <= v_hi)
    area_in = (u_hi - u_lo + 1) * (v_hi - v_lo + 1)
    density_in = inside.sum() / area_in
    density_out = (~inside).sum() / (h * w - area_in)
    assert inside.sum() > 500
    assert (~inside).sum() <= 0.01 * inside.sum()
    assert density_in > 50 * max(density_out, 1e-3)


def _frame_with_log(target, eps=1e-3):
    """A (1, 1) intensity whose log(I + eps) is exactly `target` (searched ulp by ulp)."""
    value = math.exp(target) - eps
    for _ in range(200):
        got = float(log_intensity(np.array([[value]]), eps)[0, 0])
        if got == target:
            return np.array([[value]])
        value = np.nextafter(value, np.inf if got < target else -np.inf)
    raise AssertionError("no exact intensity found")


@pytest.mark.parametrize("pol", [1, -1])
def test_crossing_exactly_at_the_new_level_fires_at_t1(pol):
    sim = EventSimulator(1, 1, contrast=0.25, sigma=0.0, seed=0)
    first = np.array([[0.3]])
    sim.reset(first, 0)
    target = float(log_intensity(first)[0, 0]) + pol * 0.25
    x, y, t, p = sim.step(_frame_with_log(target), 1000)
    assert t.tolist() == [1000] and p.tolist() == [pol]
    assert sim.reference[0, 0] == target
