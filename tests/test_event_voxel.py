"""Event voxel grid: numba kernel vs a plain Python loop over events written here."""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from pcdet_ev.ops.event_voxel import EventVoxelGrid, events_to_voxel_grid, validate_events

# --------------------------------------------------------------------------------------------
# Reference: V(b, y, x) = sum_i p_i k(x - x_i) k(y - y_i) k(b - t*_i), k(a) = max(0, 1 - |a|).


def triangle(a):
    return max(0.0, 1.0 - abs(a))


def reference_grid(x, y, t, p, num_bins, height, width, t_start=None, t_end=None):
    """Plain loop, float64; exact integer time differences (Python ints / Fractions)."""
    xs, ys, ps = np.asarray(x).tolist(), np.asarray(y).tolist(), np.asarray(p).tolist()
    ts = [Fraction(v) for v in np.asarray(t).tolist()]
    grid = np.zeros((num_bins, height, width), np.float64)
    if not ts:
        return grid
    t0 = Fraction(t_start) if t_start is not None else min(ts)
    t1 = Fraction(t_end) if t_end is not None else max(ts)
    for xi, yi, ti, pi in zip(xs, ys, ts, ps):
        polarity = 1.0 if pi > 0 else -1.0
        t_norm = float((num_bins - 1) * (ti - t0) / (t1 - t0)) if t1 != t0 else 0.0
        for b in range(num_bins):
            wt = triangle(b - t_norm)
            if wt == 0.0:
                continue
            # k is zero beyond one pixel, so the neighbourhood of floor(x) holds every term.
            for yc in range(math.floor(yi) - 1, math.floor(yi) + 3):
                wy = triangle(yc - yi)
                if not (0 <= yc < height) or wy == 0.0:
                    continue
                for xc in range(math.floor(xi) - 1, math.floor(xi) + 3):
                    wx = triangle(xc - xi)
                    if 0 <= xc < width and wx > 0.0:
                        grid[b, yc, xc] += polarity * wt * wy * wx
    return grid


def reference_normalize(grid):
    """float64 numpy: non-zero cells only, unbiased std, mean-only when std is 0 or undefined."""
    out = np.array(grid, np.float64)
    mask = out != 0
    values = out[mask]
    if values.size == 0:
        return out
    std = values.std(ddof=1) if values.size >= 2 else 0.0
    out[mask] = (values - values.mean()) / std if std > 0 else values - values.mean()
    return out


POLARITIES = {
    "uint8_01": lambda r, n: r.integers(0, 2, n).astype(np.uint8),
    "int8_pm1": lambda r, n: r.choice([-1, 1], n).astype(np.int8),
    "bool": lambda r, n: r.integers(0, 2, n).astype(bool),
    "int64_01": lambda r, n: r.integers(0, 2, n).astype(np.int64),
    "float32_01": lambda r, n: r.integers(0, 2, n).astype(np.float32),
    "float64_pm1": lambda r, n: r.choice([-1.0, 1.0], n),
}
# (num_bins, height, width, pixel dtype, time dtype)
SHAPES = [
    (5, 6, 7, np.uint16, np.int64),
    (3, 4, 11, np.int64, np.float64),
    (1, 5, 3, np.int32, np.int64),
    (9, 3, 4, np.uint8, np.uint32),
    (2, 7, 2, np.int16, np.float32),
]


def random_events(rng, n, num_bins, height, width, polarity, pixel_dtype, time_dtype, sort):
    x = rng.integers(0, width, n).astype(pixel_dtype)
    y = rng.integers(0, height, n).astype(pixel_dtype)
    if np.dtype(time_dtype).kind == "f":
        t = (rng.random(n) * 0.05 + 10.0).astype(time_dtype)
    else:
        t = rng.integers(1_000, 1_000 + 37 * n, n).astype(time_dtype)
    if sort:
        t = np.sort(t)
    return x, y, t, POLARITIES[polarity](rng, n)


def assert_grid(actual, expected, atol=1e-5):
    assert isinstance(actual, np.ndarray) and actual.dtype == np.float32
    assert actual.shape == expected.shape
    np.testing.assert_allclose(actual, expected, rtol=1e-5, atol=atol)


# --------------------------------------------------------------------------------------------
# Integer pixels


@pytest.mark.parametrize("normalize", [False, True])
@pytest.mark.parametrize("sort", [True, False])
@pytest.mark.parametrize("polarity", sorted(POLARITIES))
def test_integer_pixels_match_reference(polarity, sort, normalize):
    rng = np.random.default_rng([sorted(POLARITIES).index(polarity), sort, normalize])
    for num_bins, height, width, pixel_dtype, time_dtype in SHAPES:
        n = int(rng.integers(1, 300))
        x, y, t, p = random_events(
            rng, n, num_bins, height, width, polarity, pixel_dtype, time_dtype, sort
        )
        expected = reference_grid(x, y, t, p, num_bins, height, width)
        if normalize:
            expected = reference_normalize(expected)
        actual = events_to_voxel_grid(x, y, t, p, num_bins, height, width, normalize=normalize)
        assert_grid(actual, expected)
        assert np.count_nonzero(expected) > 0


def test_unsorted_equals_sorted():
    rng = np.random.default_rng(1)
    x, y, t, p = random_events(rng, 2000, 5, 20, 30, "uint8_01", np.uint16, np.int64, True)
    perm = rng.permutation(len(t))
    sorted_grid = events_to_voxel_grid(x, y, t, p, 5, 20, 30, normalize=False)
    shuffled = events_to_voxel_grid(x[perm], y[perm], t[perm], p[perm], 5, 20, 30, normalize=False)
    np.testing.assert_allclose(shuffled, sorted_grid, atol=1e-6)
    # Ends at the extreme timestamps, not at the first/last array element.
    assert t[perm][0] != t.min() and t[perm][-1] != t.max()


def test_polarity_false_and_zero_count_negative():
    x, y, t = np.array([1, 1, 2]), np.array([0, 0, 0]), np.array([0, 0, 0])
    for p in (np.array([True, False, False]), np.array([1, 0, 0], np.uint8)):
        grid = events_to_voxel_grid(x, y, t, p, 2, 1, 3, normalize=False)
        np.testing.assert_array_equal(grid[0], [[0.0, 0.0, -1.0]])  # +1 and -1 cancel at x=1
        np.testing.assert_array_equal(grid[1], 0.0)


def test_linear_time_weights_exact():
    # Window [0, 8] us with 5 bins: t* = t / 2, so t = 3 puts 0.5 into bins 1 and 2.
    x, y = np.zeros(3, np.int64), np.zeros(3, np.int64)
    t, p = np.array([0, 3, 8]), np.array([1, 1, 0])
    grid = events_to_voxel_grid(x, y, t, p, 5, 1, 1, normalize=False)
    np.testing.assert_array_equal(grid[:, 0, 0], [1.0, 0.5, 0.5, 0.0, -1.0])


@pytest.mark.parametrize("span", [49, 98, 30_000, 90_001])
def test_events_on_bin_edges_leave_no_weight_in_the_bin_before(span):
    """An event exactly on a bin edge (the last event of a window always is) weighs 1 in that
    bin and exactly 0 in the one before: (B - 1) * dt / span, the division last as the official
    formula. dt * ((B - 1) / span) gives 3.9999999999999996 for span 49, and the 1e-16 left in
    bin 3 would count as a non-zero cell and be normalised to -mean / std."""
    t = np.array([0, span // 2, span], np.int64)
    g = events_to_voxel_grid(
        np.array([0, 1, 2]), np.zeros(3, np.int64), t, np.array([1, 0, 1]), 5, 1, 3, normalize=False
    )
    np.testing.assert_array_equal(g[:, 0, 2], [0, 0, 0, 0, 1])
    np.testing.assert_array_equal(g[:, 0, 0], [1, 0, 0, 0, 0])
    assert np.count_nonzero(g) == 2 + np.count_nonzero(g[:, 0, 1])
    normalised = events_to_voxel_grid(
        np.array([0, 1, 2]), np.zeros(3, np.int64), t, np.array([1, 0, 1]), 5, 1, 3
    )
    assert np.count_nonzero(normalised[:, 0, 2]) == 1


# --------------------------------------------------------------------------------------------
# Float (rectified) coordinates


@pytest.mark.parametrize("normalize", [False, True])
def test_rectified_coordinates_match_reference(normalize):
    rng = np.random.default_rng(2)
    height, width, num_bins = 6, 8, 4
    border_x = [-1.5, -1.0, -0.999, -0.5, -0.25, 0.0, 0.5, 3.0, 6.999, 7.0, 7.25, 7.5, 7.999, 8.0]
    border_y = [-1.0, -0.5, 0.0, 2.0, 4.75, 5.0, 5.5, 5.999, 6.0, 9.0]
    xb, yb = np.meshgrid(border_x, border_y)
    n_random = 400
    x = np.concatenate([rng.uniform(-1.5, width + 0.5, n_random), xb.ravel()])
    y = np.concatenate([rng.uniform(-1.5, height + 0.5, n_random), yb.ravel()])
    t = rng.integers(0, 10_000, len(x))
    p = rng.integers(0, 2, len(x)).astype(np.uint8)
    for dtype in (np.float64, np.float32):
        xd, yd = x.astype(dtype), y.astype(dtype)
        expected = reference_grid(xd, yd, t, p, num_bins, height, width)
        if normalize:
            expected = reference_normalize(expected)
        actual = events_to_voxel_grid(xd, yd, t, p, num_bins, height, width, normalize=normalize)
        assert_grid(actual, expected)


def test_rectified_border_weights():
    t, p = np.array([0]), np.array([1])
    cases = {
        # x -> expected weights on columns 0..3 (width 4)
        -0.5: [0.5, 0, 0, 0],
        -1.0: [0, 0, 0, 0],
        -0.25: [0.75, 0, 0, 0],
        1.0: [0, 1, 0, 0],
        1.25: [0, 0.75, 0.25, 0],
        3.5: [0, 0, 0, 0.5],
        4.0: [0, 0, 0, 0],
    }
    for xv, weights in cases.items():
        grid = events_to_voxel_grid(np.array([xv]), np.array([0.0]), t, p, 1, 1, 4, False)
        np.testing.assert_allclose(grid[0, 0], weights, atol=1e-7, err_msg=f"x={xv}")


def test_integral_float_coordinates_equal_integer_pixels():
    rng = np.random.default_rng(3)
    x, y, t, p = random_events(rng, 500, 5, 9, 13, "int8_pm1", np.int64, np.int64, False)
    as_int = events_to_voxel_grid(x, y, t, p, 5, 9, 13)
    as_float = events_to_voxel_grid(x.astype(np.float32), y.astype(np.float64), t, p, 5, 9, 13)
    np.testing.assert_allclose(as_float, as_int, atol=1e-6)
    mixed = events_to_voxel_grid(x, y.astype(np.float64), t, p, 5, 9, 13)
    np.testing.assert_allclose(mixed, as_int, atol=1e-6)


# --------------------------------------------------------------------------------------------
# Time edge cases


@pytest.mark.parametrize("normalize", [False, True])
def test_all_equal_timestamps(normalize):
    rng = np.random.default_rng(4)
    x, y, _, p = random_events(rng, 200, 5, 4, 5, "int8_pm1", np.int64, np.int64, False)
    t = np.full(200, 1_600_000_000_000, np.int64)
    grid = events_to_voxel_grid(x, y, t, p, 5, 4, 5, normalize=normalize)
    assert np.isfinite(grid).all()
    np.testing.assert_array_equal(grid[1:], 0.0)  # t* = 0 for every event
    expected = reference_grid(x, y, t, p, 5, 4, 5)
    assert_grid(grid, reference_normalize(expected) if normalize else expected)
    assert np.count_nonzero(grid[0]) > 0


def test_single_event():
    grid = events_to_voxel_grid([2], [1], [7], [0], 3, 2, 4, normalize=False)
    expected = np.zeros((3, 2, 4), np.float32)
    expected[0, 1, 2] = -1.0
    np.testing.assert_array_equal(grid, expected)
    normalized = events_to_voxel_grid([2], [1], [7], [0], 3, 2, 4, normalize=True)
    np.testing.assert_array_equal(normalized, 0.0)


def test_normalization_with_zero_std_subtracts_mean():
    # Two cells of equal value: std 0, so v - mean = 0 everywhere; zero cells stay 0.
    grid = events_to_voxel_grid([0, 2], [0, 0], [5, 5], [1, 1], 2, 1, 3, normalize=True)
    np.testing.assert_array_equal(grid, 0.0)
    # Cells (+1, +1, -2): mean 0, unbiased std sqrt(3).
    x, y, t, p = [0, 1, 2, 2], [0, 0, 0, 0], [0, 0, 0, 0], [1, 1, 0, 0]
    grid = events_to_voxel_grid(x, y, t, p, 1, 1, 4, normalize=True)
    np.testing.assert_allclose(grid[0, 0], np.array([1, 1, -2, 0]) / math.sqrt(3), rtol=1e-6)
    assert grid[0, 0, 3] == 0.0


@pytest.mark.parametrize("normalize", [False, True])
def test_empty_input(normalize):
    empty_i, empty_f = np.zeros(0, np.int64), np.zeros(0, np.float64)
    grid = events_to_voxel_grid(empty_i, empty_i, empty_i, empty_i, 5, 3, 4, normalize=normalize)
    assert isinstance(grid, np.ndarray) and grid.dtype == np.float32 and grid.shape == (5, 3, 4)
    np.testing.assert_array_equal(grid, 0.0)
    tensor = torch.zeros(0, dtype=torch.int64)
    grid = events_to_voxel_grid(empty_f, empty_f, tensor, tensor.bool(), 2, 3, 4, normalize)
    assert isinstance(grid, torch.Tensor) and grid.shape == (2, 3, 4) and not grid.any()
    grid = events_to_voxel_grid(empty_i, empty_i, empty_i, empty_i, 2, 3, 4, t_start=0, t_end=9)
    np.testing.assert_array_equal(grid, 0.0)


def test_num_bins_one():
    rng = np.random.default_rng(5)
    x, y, t, p = random_events(rng, 300, 1, 5, 6, "bool", np.int64, np.int64, False)
    grid = events_to_voxel_grid(x, y, t, p, 1, 5, 6, normalize=False)
    counts = np.zeros((5, 6))
    np.add.at(counts, (y, x), np.where(p, 1.0, -1.0))  # every event fully in the only bin
    np.testing.assert_allclose(grid[0], counts, atol=1e-6)


@pytest.mark.parametrize("normalize", [False, True])
def test_explicit_window(normalize):
    rng = np.random.default_rng(6)
    x, y, t, p = random_events(rng, 300, 4, 5, 6, "uint8_01", np.int64, np.int64, False)
    t_start, t_end = int(t.min()) - 500, int(t.max()) + 2_000
    grid = events_to_voxel_grid(x, y, t, p, 4, 5, 6, normalize, t_start, t_end)
    expected = reference_grid(x, y, t, p, 4, 5, 6, t_start, t_end)
    assert_grid(grid, reference_normalize(expected) if normalize else expected)
    # Only one end given: the other is the data's extreme.
    grid = events_to_voxel_grid(x, y, t, p, 4, 5, 6, normalize, t_start=t_start)
    expected = reference_grid(x, y, t, p, 4, 5, 6, t_start, int(t.max()))
    assert_grid(grid, reference_normalize(expected) if normalize else expected)
    # A fractional start on integer timestamps.
    grid = events_to_voxel_grid(x, y, t, p, 4, 5, 6, normalize, t_start=t_start + 0.25)
    expected = reference_grid(x, y, t, p, 4, 5, 6, t_start + 0.25, int(t.max()))
    assert_grid(grid, reference_normalize(expected) if normalize else expected)


def test_explicit_window_rejects_outside_events():
    x, y, t, p = [0, 1, 2], [0, 0, 0], [10, 20, 30], [1, 0, 1]
    with pytest.raises(ValueError, match=r"t: 1 event outside \[t_start, t_end\]"):
        events_to_voxel_grid(x, y, t, p, 3, 1, 3, t_start=15, t_end=30)
    with pytest.raises(ValueError, match=r"t: 2 events outside"):
        events_to_voxel_grid(x, y, t, p, 3, 1, 3, t_start=0, t_end=15)
    with pytest.raises(ValueError, match="t_start <= t_end"):
        events_to_voxel_grid(x, y, t, p, 3, 1, 3, t_start=40, t_end=35)
    with pytest.raises(ValueError, match="t_end"):
        events_to_voxel_grid(x, y, t, p, 3, 1, 3, t_start=0, t_end=float("nan"))
    # The window is closed: events at both ends are inside.
    grid = events_to_voxel_grid(x, y, t, p, 3, 1, 3, False, t_start=10, t_end=30)
    np.testing.assert_array_equal(grid[:, 0], np.diag([1.0, -1.0, 1.0]))


@pytest.mark.parametrize("base", [1_600_000_000_000_000, 1_600_000_000_000_000_000])
def test_huge_integer_timestamps_keep_precision(base):
    # 1.6e15 us (real data) and 1.6e18 (beyond float64's 2^53 integers: a float conversion
    # before subtracting would move every timestamp by up to 128).
    window = 1_000_000
    offsets = np.array([0, 1, 3, 250_000, 250_001, 999_999, window])
    t = base + offsets.astype(np.int64)
    x, y = np.arange(7), np.zeros(7, np.int64)
    p = np.ones(7, np.uint8)
    grid = events_to_voxel_grid(x, y, t, p, 5, 1, 7, normalize=False)
    expected = reference_grid(x, y, t, p, 5, 1, 7)
    np.testing.assert_allclose(grid, expected, rtol=1e-6, atol=1e-9)
    # 1 us of a 1 s window is t* = 4e-6: that much weight moves to the next bin.
    assert grid[1, 0, 1] == pytest.approx(4e-6, rel=1e-6)
    assert grid[2, 0, 4] == pytest.approx(4e-6, rel=1e-6)
    if base > 2**52:
        return  # base - 0.5 is not a float there
    # A fractional window start (0.5 us before the first event).
    grid = events_to_voxel_grid(x, y, t, p, 5, 1, 7, False, t_start=base - 0.5, t_end=t[-1])
    assert grid[0, 0, 0] == pytest.approx(1 - 4 * 0.5 / (window + 0.5), rel=1e-6)
    assert grid[1, 0, 0] == pytest.approx(4 * 0.5 / (window + 0.5), rel=1e-5)


# --------------------------------------------------------------------------------------------
# Kinds, mutation, interface


def test_inputs_not_mutated():
    rng = np.random.default_rng(7)
    x, y, t, p = random_events(rng, 200, 5, 6, 7, "uint8_01", np.uint16, np.int64, False)
    cases = [
        (x, y, t, p),
        (x, y, t, p.astype(bool)),
        (x.astype(np.float32) - 0.3, y.astype(np.float64), t.astype(np.float64), p.view(np.int8)),
        tuple(torch.from_numpy(a.astype(np.int64)) for a in (x, y, t, p)),
        (torch.from_numpy(x.astype(np.float32)), y, torch.from_numpy(t), torch.from_numpy(p != 0)),
    ]
    for case in cases:
        copies = [a.clone() if isinstance(a, torch.Tensor) else a.copy() for a in case]
        for normalize in (False, True):
            events_to_voxel_grid(*case, 5, 6, 7, normalize=normalize)
            events_to_voxel_grid(*case, 5, 6, 7, normalize, t_start=0, t_end=10**9)
        for before, after in zip(copies, case):
            if isinstance(after, torch.Tensor):
                assert torch.equal(before, after) and before.dtype == after.dtype
            else:
                np.testing.assert_array_equal(before, after)
                assert before.dtype == after.dtype


def test_torch_in_torch_out_numpy_in_numpy_out():
    rng = np.random.default_rng(8)
    x, y, t, p = random_events(rng, 300, 5, 6, 7, "int8_pm1", np.int64, np.int64, False)
    ref = events_to_voxel_grid(x, y, t, p, 5, 6, 7)
    assert isinstance(ref, np.ndarray) and ref.dtype == np.float32
    out = events_to_voxel_grid(*map(torch.from_numpy, (x, y, t, p)), 5, 6, 7)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    assert out.shape == (5, 6, 7) and out.device.type == "cpu"
    np.testing.assert_array_equal(out.numpy(), ref)
    # The kind follows t.
    assert isinstance(events_to_voxel_grid(x, y, torch.from_numpy(t), p, 5, 6, 7), torch.Tensor)
    mixed = events_to_voxel_grid(*map(torch.from_numpy, (x, y)), t, p, 5, 6, 7)
    assert isinstance(mixed, np.ndarray)


def test_event_voxel_grid_interface():
    rep = EventVoxelGrid(num_bins=5, height=6, width=7)
    assert rep.get_shape() == (5, 6, 7) and rep.normalize is True
    rng = np.random.default_rng(9)
    x, y, t, p = random_events(rng, 100, 5, 6, 7, "bool", np.int64, np.int64, True)
    np.testing.assert_array_equal(
        rep.construct(x, y, t, p), events_to_voxel_grid(x, y, t, p, 5, 6, 7)
    )
    raw = EventVoxelGrid(3, 6, 7, normalize=False)
    np.testing.assert_array_equal(
        raw.construct(x, y, t, p, t_start=0, t_end=10**6),
        events_to_voxel_grid(x, y, t, p, 3, 6, 7, False, 0, 10**6),
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        rep.num_bins = 3
    assert EventVoxelGrid(5, 6, 7) == rep and hash(EventVoxelGrid(5, 6, 7)) == hash(rep)
    with pytest.raises(ValueError, match="num_bins"):
        EventVoxelGrid(0, 6, 7)
    with pytest.raises(ValueError, match="width"):
        EventVoxelGrid(5, 6, 7.5)


# --------------------------------------------------------------------------------------------
# validate_events


def good_events(n=6):
    return (
        np.arange(n) % 4,
        np.arange(n) % 3,
        np.arange(n, dtype=np.int64) * 10,
        np.arange(n) % 2,
    )


def test_validate_accepts_valid_formats():
    x, y, t, p = good_events()
    validate_events(x, y, t, p, 3, 4)
    validate_events(x - 0.5, y * 10.0 - 7, t.astype(np.float32), p.astype(bool), 3, 4)
    validate_events(x, y, t, np.where(p, 1, -1), 3, 4)
    validate_events(x, y, t, np.ones(6, np.float32), 3, 4)
    validate_events(x, y, t, -np.ones(6, np.int16), 3, 4)
    validate_events(*(np.zeros(0, d) for d in (np.int64, np.int64, np.int64, np.uint8)), 3, 4)
    validate_events(*map(torch.from_numpy, (x, y, t, p)), 3, 4)


def _replace(field, value, n=6):
    events = dict(zip("xytp", good_events(n)))
    events[field] = value
    return events["x"], events["y"], events["t"], events["p"]


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("x", np.array([0, 1, 4, 5, 9, 3]), r"x: 3 events outside \[0, 4\)"),
        ("x", np.array([0, 1, 2, 3, 0, -1], np.int8), r"x: 1 event outside \[0, 4\)"),
        ("y", np.array([0, 1, 2, 3, 0, 0], np.uint16), r"y: 1 event outside \[0, 3\)"),
        ("y", np.array([0, -1, -2, 0, 0, 0]), r"y: 2 events outside \[0, 3\)"),
        ("x", np.array([0.0, np.nan, 1.0, 2.0, 3.0, 0.0]), r"x: 1 event with a non-finite"),
        ("y", np.array([0.0, np.inf, 1.0, 2.0, -np.inf, 0.0]), r"y: 2 events with a non-finite"),
        ("x", np.ones(6, bool), r"x: expected an integer \(pixel\) or float"),
        ("t", np.array([0.0, 1.0, np.nan, 3.0, 4.0, 5.0]), r"t: 1 event with a non-finite"),
        ("t", np.array([0.0, 1.0, np.inf, 3.0, 4.0, 5.0]), r"t: 1 event with a non-finite"),
        ("t", np.ones(6, bool), r"t: expected an integer or float dtype"),
        ("t", np.ones(6, complex), r"t: expected an integer or float dtype"),
        ("t", np.array([0, 2**63 + 5, 0, 0, 0, 0], np.uint64), r"t: .*beyond int64"),
        (
            "p",
            np.array([0, 1, 2, 1, 0, 1]),
            r"p: expected .* 1 event with other values \(e\.g\. 2\)",
        ),
        ("p", np.array([1, 1, -3, 1, 1, -1], np.int8), r"p: expected .*\(e\.g\. -3\)"),
        ("p", np.array([0, 1, 0.5, 1, 0, 1]), r"p: expected .*\(e\.g\. 0\.5\)"),
        ("p", np.array([0, 1, np.nan, 1, 0, 1]), r"p: expected .* other values"),
        ("p", np.array([0, 1, -1, 1, 0, 1]), r"p: mixes 0 and -1 \(2 zeros, 1 -1s\)"),
        ("p", np.array([0.0, -1.0, 1.0, 1.0, 1.0, 1.0]), r"p: mixes 0 and -1"),
        ("p", np.array(list("010101")), r"p: expected .* got dtype <U1"),
        ("x", np.zeros((6, 1), np.int64), r"x: expected a 1-D array, got shape \(6, 1\)"),
        ("p", np.zeros((2, 3), np.int64), r"p: expected a 1-D array, got shape \(2, 3\)"),
        ("t", np.int64(5), r"t: expected a 1-D array, got shape \(\)"),
        ("t", np.arange(4), r"x, y, t, p must have the same length, got x: 6, y: 6, t: 4, p: 6"),
        (
            "y",
            np.arange(7) % 3,
            r"x, y, t, p must have the same length, got x: 6, y: 7, t: 6, p: 6",
        ),
    ],
)
def test_validate_rejects(field, value, message):
    events = _replace(field, value)
    with pytest.raises(ValueError, match=f"^seq_042: {message}"):
        validate_events(*events, 3, 4, source="seq_042")
    # The voxel grid runs the same check before any kernel.
    with pytest.raises(ValueError, match=f"^events: {message}"):
        events_to_voxel_grid(*events, 2, 3, 4)


def test_validate_rejects_torch_inputs_too():
    x, y, t, p = good_events()
    with pytest.raises(ValueError, match=r"events: x: 1 event outside \[0, 4\)"):
        validate_events(torch.tensor([0, 1, 2, 3, 4, 0]), y, t, p, 3, 4)
    with pytest.raises(ValueError, match="p: mixes 0 and -1"):
        validate_events(x, y, torch.from_numpy(t), torch.tensor([0, -1, 1, 1, 1, 1]), 3, 4)


@pytest.mark.parametrize(
    "name, sizes", [("height", (0, 4)), ("width", (3, -2)), ("width", (3, 2.0))]
)
def test_validate_rejects_bad_sizes(name, sizes):
    with pytest.raises(ValueError, match=f"^{name}: expected a positive integer"):
        validate_events(*good_events(), *sizes)


@pytest.mark.parametrize("bad", [0, -1, 2.5, True])
def test_voxel_grid_rejects_bad_num_bins(bad):
    with pytest.raises(ValueError, match="^num_bins: expected a positive integer"):
        events_to_voxel_grid(*good_events(), bad, 3, 4)
