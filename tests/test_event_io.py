"""Event container, half-open windows, window voxel grids and the official raw-event readers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pcdet_ev.datasets.events import (
    Events,
    cumulative_windows,
    read_dsec3dod_events,
    read_ev_waymo_events,
    window_event_array,
    window_voxel_grids,
)
from pcdet_ev.ops.event_voxel import events_to_voxel_grid

H, W = 24, 32


def random_events(rng, n, t_max=100_000, dup_at=()):
    """Sorted random events with duplicated timestamps at the given values."""
    t = np.concatenate([rng.integers(0, t_max, n), np.repeat(np.asarray(dup_at, np.int64), 3)])
    t = np.sort(t)
    return Events(
        rng.integers(0, W, t.shape[0]),
        rng.integers(0, H, t.shape[0]),
        t,
        rng.integers(0, 2, t.shape[0]),
    )


def brute_window(ev, t0, t1):
    keep = [i for i, ti in enumerate(ev.t.tolist()) if t0 <= ti < t1]
    return np.asarray(keep, dtype=np.int64)


# --------------------------------------------------------------------------------------------
# Events container


def test_events_converts_dtypes_and_polarity():
    ev = Events(np.array([1, 2], np.uint16), [3, 4], np.array([5, 6], np.uint32), [0, 1])
    assert ev.x.dtype == np.int32 and ev.y.dtype == np.int32
    assert ev.t.dtype == np.int64 and ev.p.dtype == np.int8
    assert ev.p.tolist() == [-1, 1]
    assert Events([0], [0], [0], np.array([True])).p.tolist() == [1]
    assert Events([0, 0], [0, 0], [0, 1], [-1, 1]).p.tolist() == [-1, 1]
    assert len(ev) == 2 and len(Events.empty()) == 0
    t_ev = Events(torch.tensor([1]), torch.tensor([2]), torch.tensor([3]), torch.tensor([1]))
    assert isinstance(t_ev.t, np.ndarray) and t_ev.t.tolist() == [3]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(x=[0, 1], y=[0], t=[0, 1], p=[0, 1]), "same length"),
        (dict(x=[0], y=[0], t=[0.5], p=[1]), "integer microseconds"),
        (dict(x=[0, 0], y=[0, 0], t=[0, 1], p=[0, -1]), "p: expected"),
        (dict(x=[0], y=[0], t=[0], p=[2]), "p: expected"),
        (dict(x=[[0]], y=[0], t=[0], p=[1]), "x: expected a 1-D"),
    ],
)
def test_events_rejects_bad_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Events(**kwargs)


def test_validate_names_source_and_checks_order():
    ev = Events([0, 1, 2], [0, 0, 0], [10, 30, 20], [1, 1, 0])
    with pytest.raises(ValueError, match=r"seq7/0001.*non-decreasing.*index 2 \(30 -> 20\)"):
        ev.validate(H, W, "seq7/0001")
    with pytest.raises(ValueError, match="slice_time"):
        ev.slice_time(0, 5)
    outside = Events([W], [0], [0], [1])
    with pytest.raises(ValueError, match="cam0: x"):
        outside.validate(H, W, "cam0")
    good = Events([0, 1], [0, 1], [5, 5], [0, 1])
    assert good.validate(H, W) is good


def test_slice_time_matches_brute_force():
    rng = np.random.default_rng(0)
    bounds = [0, 1000, 25_000, 50_000, 99_999]
    ev = random_events(rng, 500, dup_at=bounds)
    windows = [
        (0, 1000),
        (1000, 1000),
        (25_000, 50_000),
        (-50, 10),
        (99_999, 100_000),
        (100_000, 200_000),
        (-200, -100),
        (0, 10**9),
    ]
    windows += [tuple(sorted(rng.integers(-1000, 101_000, 2).tolist())) for _ in range(40)]
    for t0, t1 in windows:
        part = ev.slice_time(t0, t1)
        keep = brute_window(ev, t0, t1)
        np.testing.assert_array_equal(part.t, ev.t[keep])
        np.testing.assert_array_equal(part.x, ev.x[keep])
        np.testing.assert_array_equal(part.p, ev.p[keep])
    # The duplicates at a bound belong to the window that starts there.
    assert np.all(ev.slice_time(0, 25_000).t < 25_000)
    assert np.count_nonzero(ev.slice_time(25_000, 25_001).t == 25_000) >= 3
    with pytest.raises(ValueError, match="t0_us <= t1_us"):
        ev.slice_time(10, 5)
    with pytest.raises(ValueError, match="t0_us"):
        ev.slice_time(0.5, 5)


def test_concatenate_round_trips_slices():
    rng = np.random.default_rng(1)
    ev = random_events(rng, 200)
    parts = [ev.slice_time(a, b) for a, b in [(0, 30_000), (30_000, 60_000), (60_000, 100_000)]]
    joined = Events.concatenate(parts)
    for key in "xytp":
        np.testing.assert_array_equal(getattr(joined, key), getattr(ev, key))
    assert len(Events.concatenate([])) == 0
    # Slices keep the values and know their order without re-checking it.
    assert ev[10:20].is_sorted and ev[10:20].t.tolist() == ev.t[10:20].tolist()
    assert not ev[::-1].is_sorted and ev[::-1][:1].is_sorted
    with pytest.raises(TypeError, match="only slices"):
        ev[3]
    assert not Events.concatenate(parts[::-1]).is_sorted


# --------------------------------------------------------------------------------------------
# Windows and voxel grids


def test_cumulative_windows():
    times = [0.0, 0.1, 0.2, 0.3, 0.5, 0.9]
    windows = cumulative_windows(1_000_000, 100_000, times)
    assert windows == [
        (1_000_000, 1_000_000),
        (1_000_000, 1_010_000),
        (1_000_000, 1_020_000),
        (1_000_000, 1_030_000),
        (1_000_000, 1_050_000),
        (1_000_000, 1_090_000),
    ]
    assert all(isinstance(a, int) and isinstance(b, int) for a, b in windows)
    assert cumulative_windows(0, 100_000, np.arange(1, 10) / 10)[-1] == (0, 90_000)
    with pytest.raises(ValueError, match=r"times\[1\]"):
        cumulative_windows(0, 100_000, [0.1, -0.1])
    with pytest.raises(ValueError, match="period_us"):
        cumulative_windows(0, 0, [0.1])


def test_window_voxel_grids_match_per_window_reference():
    rng = np.random.default_rng(2)
    ev = random_events(rng, 400, dup_at=[20_000])
    windows = cumulative_windows(0, 100_000, [0.0, 0.2, 0.5, 0.9])
    windows.append((200_000, 300_000))  # after every event: empty
    grids = window_voxel_grids(ev, windows, 5, H, W)
    assert grids.shape == (5, 5, H, W) and grids.dtype == np.float32
    assert not grids[0].any() and not grids[4].any()
    for i, (t0, t1) in enumerate(windows[1:4], start=1):
        keep = brute_window(ev, t0, t1)
        expected = events_to_voxel_grid(
            ev.x[keep], ev.y[keep], ev.t[keep], ev.p[keep], 5, H, W, True, t0, t1
        )
        np.testing.assert_array_equal(grids[i], expected)
        assert grids[i].any()
    # Bins are fixed by the window bounds: all events in the first 20 % of a window land in
    # bins 0 and 1 (t* <= 0.8).
    early = Events([1, 2], [1, 1], [0, 20_000], [1, 1])
    grid = window_voxel_grids(early, [(0, 100_000)], 5, H, W, normalize=False)[0]
    assert grid[2:].sum() == 0 and grid[0, 1, 1] == 1.0
    np.testing.assert_allclose(grid[:2, 1, 2], [0.2, 0.8], atol=1e-6)
    assert window_voxel_grids(ev, [], 5, H, W).shape == (0, 5, H, W)


# --------------------------------------------------------------------------------------------
# Readers


def waymo_file(tmp_path, rng, n=300, name="0001.npz"):
    ev = random_events(rng, n)
    data = np.stack([ev.x, ev.y, (ev.p > 0).astype(np.int64), ev.t], axis=1).astype(np.float64)
    path = tmp_path / name
    np.savez_compressed(path, data=data)
    return path, ev


def dsec3dod_file(tmp_path, rng, n=300, name="000002.npy"):
    ev = random_events(rng, n)
    data = np.stack([ev.t, ev.x, ev.y, (ev.p > 0).astype(np.int64)], axis=1).astype(np.float64)
    path = tmp_path / name
    np.save(path, data)
    return path, ev


def assert_same(a, b):
    for key in "xytp":
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))


def test_readers_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    path, ev = waymo_file(tmp_path, rng)
    got = read_ev_waymo_events(path, height=H, width=W)
    assert_same(got, ev)
    assert got.x.dtype == np.int32 and got.t.dtype == np.int64
    path, ev = dsec3dod_file(tmp_path, rng)
    assert_same(read_dsec3dod_events(path, height=H, width=W), ev)
    # Seconds (as v2e writes them) with time_unit='s'.
    secs = np.stack([ev.x, ev.y, ev.p, ev.t / 1e6], axis=1)
    np.savez(tmp_path / "s.npz", data=secs)
    assert_same(read_ev_waymo_events(tmp_path / "s.npz", height=H, width=W, time_unit="s"), ev)
    with pytest.raises(ValueError, match="fractional microsecond.*time_unit"):
        read_ev_waymo_events(tmp_path / "s.npz", height=H, width=W)
    # Rectified (non-integral) coordinates stay float.
    rect = np.stack([ev.t, ev.x + 0.25, ev.y, ev.p], axis=1)
    np.save(tmp_path / "rect.npy", rect)
    got = read_dsec3dod_events(tmp_path / "rect.npy", height=H, width=W)
    assert got.x.dtype == np.float64 and got.y.dtype == np.int32
    np.testing.assert_array_equal(got.x, ev.x + 0.25)


def test_reader_errors_name_the_file(tmp_path):
    rng = np.random.default_rng(4)
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        read_ev_waymo_events(tmp_path / "missing.npz", height=H, width=W)
    with pytest.raises(FileNotFoundError, match="missing.npy"):
        read_dsec3dod_events(tmp_path / "missing.npy", height=H, width=W)

    path, _ = waymo_file(tmp_path, rng, n=2000)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="cut.npz.*truncated or corrupt"):
        read_ev_waymo_events(cut, height=H, width=W)
    path, _ = dsec3dod_file(tmp_path, rng, n=2000)
    cut = tmp_path / "cut.npy"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="cut.npy.*truncated or corrupt"):
        read_dsec3dod_events(cut, height=H, width=W)
    garbage = tmp_path / "garbage.npy"
    garbage.write_bytes(b"not an array")
    with pytest.raises(ValueError, match="garbage.npy"):
        read_dsec3dod_events(garbage, height=H, width=W)

    np.savez(tmp_path / "nokey.npz", events=np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"nokey.npz: no key 'data'.*events"):
        read_ev_waymo_events(tmp_path / "nokey.npz", height=H, width=W)
    np.savez(tmp_path / "cols.npz", data=np.zeros((3, 5)))
    with pytest.raises(ValueError, match=r"cols.npz: expected shape \(N, 4\).*'x', 'y', 'p', 't'"):
        read_ev_waymo_events(tmp_path / "cols.npz", height=H, width=W)
    np.save(tmp_path / "flat.npy", np.zeros(8))
    with pytest.raises(ValueError, match=r"flat.npy: expected shape \(N, 4\)"):
        read_dsec3dod_events(tmp_path / "flat.npy", height=H, width=W)
    with pytest.raises(ValueError, match="npz.*npy array"):
        read_ev_waymo_events(tmp_path / "flat.npy", height=H, width=W)
    with pytest.raises(ValueError, match="npz archive"):
        read_dsec3dod_events(tmp_path / "nokey.npz", height=H, width=W)


def test_reader_rejects_wrong_column_order_and_bad_values(tmp_path):
    rng = np.random.default_rng(5)
    path, _ = dsec3dod_file(tmp_path, rng)
    # A DSEC-3DOD file read as Ev-Waymo puts t into p and x into t.
    data = np.load(path)
    np.savez(tmp_path / "swapped.npz", data=data)
    with pytest.raises(ValueError, match="swapped.npz"):
        read_ev_waymo_events(tmp_path / "swapped.npz", height=H, width=W)
    data = np.array([[0, 0, 0, 1], [10, 0, 0, 1], [5, 0, 0, 0]], np.int64)  # t, x, y, p
    np.save(tmp_path / "order.npy", data)
    with pytest.raises(ValueError, match="order.npy: t: timestamps must be non-decreasing"):
        read_dsec3dod_events(tmp_path / "order.npy", height=H, width=W)
    data = np.array([[0, W, 0, 1]], np.int64)
    np.save(tmp_path / "outside.npy", data)
    with pytest.raises(ValueError, match=r"outside.npy: x: 1 event outside \[0, 32\)"):
        read_dsec3dod_events(tmp_path / "outside.npy", height=H, width=W)
    data = np.array([[0, 0, 0, 3]], np.int64)
    np.save(tmp_path / "pol.npy", data)
    with pytest.raises(ValueError, match="pol.npy: p: expected"):
        read_dsec3dod_events(tmp_path / "pol.npy", height=H, width=W)
    np.save(tmp_path / "empty.npy", np.zeros((0, 4)))
    assert len(read_dsec3dod_events(tmp_path / "empty.npy", height=H, width=W)) == 0


def test_window_event_array_edges():
    """No windows, no events, a t = 0 window, and windows with different starts."""
    ev = Events(
        np.array([1, 2, 3]), np.array([0, 1, 2]), np.array([10, 20, 30]), np.array([1, -1, 1])
    )
    arr, counts = window_event_array(ev, [])
    assert arr.shape == (0, 4) and counts.shape == (0,)
    arr, counts = window_event_array(ev, [(20, 20), (20, 31), (20, 25)], coord_scale=2.0)
    np.testing.assert_array_equal(arr, [[4, 2, 0, -1], [6, 4, 10, 1]])
    np.testing.assert_array_equal(counts, [0, 2, 1])
    arr, counts = window_event_array(Events.empty(), [(0, 5)])
    assert arr.shape == (0, 4) and counts.tolist() == [0]
    with pytest.raises(ValueError, match="one start"):
        window_event_array(ev, [(0, 5), (1, 5)])
