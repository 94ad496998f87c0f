"""Event voxel grid (Zhu et al. 2019), the event representation of Ev-3DOD's blind-time stage.

V(b, y, x) = sum_i p_i k(x - x_i) k(y - y_i) k(b - t*_i) with the triangle kernel
k(a) = max(0, 1 - |a|) and t*_i = (B - 1)(t_i - t0) / (t1 - t0) in [0, B - 1]: linear in time,
and bilinear in space for float (rectified) pixel coordinates; for integer pixels the spatial
kernel is exactly the pixel. This is uzh-rpg/DSEC `VoxelGrid.convert` (which Ev-3DOD copies),
with its failure modes fixed: t1 == t0 gives t* = 0 instead of NaN, empty input gives zeros,
t0/t1 are min/max (unsorted input is fine), coordinates in (-1, 0) use floor (not truncation),
and polarity False/0 counts as -1 (tonic counts it +1).

Optional normalisation (always on in DSEC / E-RAFT / Ev-3DOD): over the non-zero cells only,
v = (v - mean) / std with the unbiased (N - 1) std as torch `.std()`, or v = v - mean when that
std is 0 or undefined; zero cells stay exactly 0.

Events are four 1-D arrays (docs/ARCHITECTURE.md, Conventions): x (column), y (row), t (integer
microseconds, or float), p in {0, 1}, {-1, +1} or bool. `validate_events` is the one check of
that format.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from typing import Any, Tuple, Union

import numpy as np
from numba import njit

from pcdet_ev.utils.array_utils import ArrayLike, as_numpy, like

__all__ = ["EventVoxelGrid", "events_to_voxel_grid", "validate_events"]

_INT64_MAX = int(np.iinfo(np.int64).max)
_INT64_MIN = int(np.iinfo(np.int64).min)
_POLARITY_SETS = "{0, 1}, {-1, +1} or bool"
Number = Union[int, float]


def _size(value: Any, name: str) -> int:
    """A positive integer size argument (num_bins, height, width)."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    try:
        size = operator.index(value)
    except TypeError:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}") from None
    if size < 1:
        raise ValueError(f"{name}: expected a positive integer, got {size}")
    return size


def _count_message(count: int, what: str) -> str:
    return f"{count} event{'s' if count != 1 else ''} {what}"


def _check_coordinate(a: np.ndarray, source: str, name: str, size: int) -> None:
    if a.dtype.kind in "iu":
        if a.shape[0] and (int(a.min()) < 0 or int(a.max()) >= size):
            bad = int(np.count_nonzero((a < 0) | (a >= size)))
            raise ValueError(f"{source}: {name}: {_count_message(bad, f'outside [0, {size})')}")
    elif a.dtype.kind == "f":
        # Rectified coordinates may leave the grid (their out-of-grid corners are dropped), but
        # NaN / inf has no pixel at all.
        if a.shape[0] and not np.isfinite(a).all():
            bad = int(np.count_nonzero(~np.isfinite(a)))
            raise ValueError(
                f"{source}: {name}: {_count_message(bad, 'with a non-finite coordinate')}"
            )
    else:
        raise ValueError(
            f"{source}: {name}: expected an integer (pixel) or float (rectified) dtype, "
            f"got {a.dtype}"
        )


def _check_time(t: np.ndarray, source: str) -> Tuple[Number | None, Number | None]:
    """Checks t and returns (min, max) as Python numbers (None for empty t)."""
    if t.dtype.kind not in "iuf":
        raise ValueError(f"{source}: t: expected an integer or float dtype, got {t.dtype}")
    if t.shape[0] == 0:
        return None, None
    t_min, t_max = t.min().item(), t.max().item()
    if t.dtype.kind == "f" and not (math.isfinite(t_min) and math.isfinite(t_max)):
        bad = int(np.count_nonzero(~np.isfinite(t)))
        raise ValueError(f"{source}: t: {_count_message(bad, 'with a non-finite timestamp')}")
    if t.dtype.kind in "iu" and (t_max > _INT64_MAX or t_max - t_min > _INT64_MAX):
        raise ValueError(f"{source}: t: timestamps span [{t_min}, {t_max}], beyond int64")
    return t_min, t_max


def _check_polarity(p: np.ndarray, source: str) -> None:
    if p.dtype.kind not in "biuf":
        raise ValueError(f"{source}: p: expected {_POLARITY_SETS}, got dtype {p.dtype}")
    if p.dtype.kind == "b" or p.shape[0] == 0:
        return
    p_min, p_max = p.min().item(), p.max().item()
    if p.dtype.kind == "f":
        valid = (p == 1) | (p == 0) | (p == -1)
        bad = p.shape[0] - int(np.count_nonzero(valid))
    else:
        bad = 0 if (p_min >= -1 and p_max <= 1) else int(np.count_nonzero((p < -1) | (p > 1)))
    if bad:
        example = p[(p != 1) & (p != 0) & (p != -1)][0].item()
        raise ValueError(
            f"{source}: p: expected {_POLARITY_SETS}, got {_count_message(bad, 'with')} other "
            f"values (e.g. {example})"
        )
    if p_min == -1:
        zeros = int(np.count_nonzero(p == 0))
        if zeros:
            raise ValueError(
                f"{source}: p: mixes 0 and -1 ({zeros} zeros, {int(np.count_nonzero(p == -1))} "
                f"-1s); expected {_POLARITY_SETS}"
            )


def _checked_events(x: Any, y: Any, t: Any, p: Any, height: int, width: int, source: str):
    """validate_events, returning the numpy views and (t_min, t_max)."""
    height = _size(height, "height")
    width = _size(width, "width")
    arrays = {}
    for name, value in (("x", x), ("y", y), ("t", t), ("p", p)):
        # Shape checked before as_numpy, whose ascontiguousarray turns a 0-d scalar into (1,).
        shape = tuple(value.shape) if hasattr(value, "shape") else np.shape(value)
        if len(shape) != 1:
            raise ValueError(f"{source}: {name}: expected a 1-D array, got shape {shape}")
        arr = as_numpy(value, f"{source}: {name}")
        arrays[name] = arr
    lengths = {name: arr.shape[0] for name, arr in arrays.items()}
    if len(set(lengths.values())) != 1:
        listed = ", ".join(f"{name}: {n}" for name, n in lengths.items())
        raise ValueError(f"{source}: x, y, t, p must have the same length, got {listed}")
    _check_coordinate(arrays["x"], source, "x", width)
    _check_coordinate(arrays["y"], source, "y", height)
    t_range = _check_time(arrays["t"], source)
    _check_polarity(arrays["p"], source)
    return arrays["x"], arrays["y"], arrays["t"], arrays["p"], t_range


def validate_events(
    x: ArrayLike,
    y: ArrayLike,
    t: ArrayLike,
    p: ArrayLike,
    height: int,
    width: int,
    source: str = "events",
) -> None:
    """Checks the event format; raises ValueError naming `source` and the field.

    x, y: (N,) integer pixels in [0, width) / [0, height), or float (rectified, any finite value);
    t: (N,) integer or float, finite; p: (N,) bool, {0, 1} or {-1, +1} (never 0 and -1 mixed).
    """
    _checked_events(x, y, t, p, height, width, source)


def _time_value(value: Any, name: str) -> Number:
    if hasattr(value, "item") and not isinstance(value, (int, float)):
        if getattr(value, "ndim", 0) != 0:
            raise ValueError(f"{name}: expected a scalar timestamp, got shape {value.shape}")
        value = value.item()  # numpy scalar or 0-d torch tensor
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name}: expected an int or float timestamp, got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite timestamp, got {value}")
    return value


def _split(value: Number) -> Tuple[int, float]:
    """value = whole + frac with an integer whole, exactly (floor of a float is exact)."""
    whole = math.floor(value)
    return whole, float(value - whole)


@njit(cache=True)
def _time_weight(tv, t_base, t_offset, span, num_bins):
    """Bin index b0 and fraction of an event's normalised time, clamped to [0, B - 1]."""
    # (B - 1) * dt / span, the division last as in DSEC / Ev-3DOD: an event on a bin edge (the
    # window's last event above all) gets fraction exactly 0. dt * ((B - 1) / span) can land
    # one ulp below the edge and leave a 1e-16 weight in the bin before, a cell that then
    # counts as non-zero in the normalisation.
    if span <= 0.0:
        return 0, 0.0
    tn = (np.float64(tv - t_base) - t_offset) * (num_bins - 1) / span
    if tn < 0.0:
        tn = 0.0
    b0 = int(tn)
    if b0 >= num_bins - 1:
        return num_bins - 1, 0.0
    return b0, tn - b0


# The kernels index the grid as a flat (B*H*W,) array with an unsigned index (no negative-index
# wrap-around code, one index computation): the scattered accumulation gets ~40 % faster.
@njit(cache=True)
def _accumulate_pixels(x, y, t, p, t_base, t_offset, span, grid, num_bins, height, width):
    """Integer pixels: x, y (N,) int32 in range; t (N,) int64 or float64; p (N,) int8;
    grid (B*H*W,) float64, accumulated in place."""
    plane = np.uint64(height * width)
    for i in range(x.shape[0]):
        b0, frac = _time_weight(t[i], t_base, t_offset, span, num_bins)
        value = 1.0 if p[i] > 0 else -1.0
        c = np.uint64((b0 * height + y[i]) * width + x[i])
        grid[c] += value * (1.0 - frac)
        if frac > 0.0:
            grid[c + plane] += value * frac


@njit(cache=True)
def _accumulate_rectified(x, y, t, p, t_base, t_offset, span, grid, num_bins, height, width):
    """Float pixels, bilinear: x, y (N,) float32 or float64; t (N,) int64 or float64; p (N,) int8;
    grid (B*H*W,) float64, accumulated in place."""
    plane = np.uint64(height * width)
    for i in range(x.shape[0]):
        xv = np.float64(x[i])
        yv = np.float64(y[i])
        # No corner inside the grid; also keeps int() below away from huge values.
        if not (xv > -1.0 and xv < width and yv > -1.0 and yv < height):
            continue
        b0, frac = _time_weight(t[i], t_base, t_offset, span, num_bins)
        value = 1.0 if p[i] > 0 else -1.0
        # floor, not truncation: DSEC's int() takes corners 0 and 1 for x = -0.5 and gives
        # corner 1 the weight -0.5; the true corners are -1 (dropped) and 0.
        fx = math.floor(xv)
        fy = math.floor(yv)
        x0 = int(fx)
        y0 = int(fy)
        wx1 = xv - fx
        wy1 = yv - fy
        for dy in range(2):
            yc = y0 + dy
            wy = wy1 if dy else 1.0 - wy1
            if yc < 0 or yc >= height or wy == 0.0:
                continue
            for dx in range(2):
                xc = x0 + dx
                wx = wx1 if dx else 1.0 - wx1
                if xc < 0 or xc >= width or wx == 0.0:
                    continue
                w = value * wy * wx
                c = np.uint64((b0 * height + yc) * width + xc)
                grid[c] += w * (1.0 - frac)
                if frac > 0.0:
                    grid[c + plane] += w * frac


# Reassociation lets LLVM vectorise the two float64 reductions (about 2x faster); it only
# changes the summation order.
@njit(cache=True, fastmath={"reassoc"})
def _nonzero_stats(grid):
    """grid (M,) float64 -> (count, mean, sum of squared deviations) over its non-zero cells."""
    count = 0
    total = 0.0
    for c in range(grid.shape[0]):
        v = grid[c]
        count += 1 if v != 0.0 else 0
        total += v  # zero cells add nothing
    mean = total / max(count, 1)
    squares = 0.0
    for c in range(grid.shape[0]):
        v = grid[c]
        d = v - mean if v != 0.0 else 0.0
        squares += d * d
    return count, mean, squares


@njit(cache=True)
def _normalize_nonzero(grid, out):
    """grid (M,) float64 -> out (M,) float32: (v - mean) / std on non-zero cells, 0 elsewhere."""
    count, mean, squares = _nonzero_stats(grid)
    std = math.sqrt(squares / (count - 1)) if count >= 2 else 0.0
    inv_std = 1.0 / std if std > 0.0 else 1.0
    for c in range(grid.shape[0]):
        v = grid[c]
        out[c] = (v - mean) * inv_std if v != 0.0 else 0.0


def _polarity_int8(p: np.ndarray) -> np.ndarray:
    """Validated p -> (N,) int8 whose sign is the polarity (a view where the bytes allow it)."""
    if p.dtype == np.int8:
        return p
    if p.dtype in (np.bool_, np.uint8):
        return p.view(np.int8)  # values 0 / 1
    return p.astype(np.int8)


def events_to_voxel_grid(
    x: ArrayLike,
    y: ArrayLike,
    t: ArrayLike,
    p: ArrayLike,
    num_bins: int,
    height: int,
    width: int,
    normalize: bool = True,
    t_start: Number | None = None,
    t_end: Number | None = None,
) -> ArrayLike:
    """Event voxel grid -> (num_bins, height, width) float32, numpy or torch like `t`.

    x, y: (N,) integer pixels or float rectified coordinates; t: (N,) integer (us) or float;
    p: (N,) bool / {0, 1} / {-1, +1}. Time is normalised over [t_start, t_end], by default
    [min(t), max(t)]; with an explicit window an event outside it is a ValueError.
    """
    num_bins = _size(num_bins, "num_bins")
    height = _size(height, "height")
    width = _size(width, "width")
    xs, ys, ts, ps, (t_min, t_max) = _checked_events(x, y, t, p, height, width, "events")
    t0 = t_min if t_start is None else _time_value(t_start, "t_start")
    t1 = t_max if t_end is None else _time_value(t_end, "t_end")
    if t0 is not None and t1 is not None and t0 > t1:
        raise ValueError(f"t_start, t_end: expected t_start <= t_end, got [{t0}, {t1}]")
    shape = (num_bins, height, width)
    if ts.shape[0] == 0:
        return like(np.zeros(shape, np.float32), t)
    if t_min < t0 or t_max > t1:
        outside = int(np.count_nonzero((ts < t0) | (ts > t1)))
        raise ValueError(
            f"events: t: {_count_message(outside, f'outside [t_start, t_end] = [{t0}, {t1}]')}"
        )

    if ts.dtype.kind in "iu":
        # Subtract the window start in int64 before anything becomes a float: float64 holds
        # integers exactly only up to 2^53 (~9e15; ns timestamps ~1.6e18 would move by up to
        # 128), and the short differences are exact. A fractional start is kept apart.
        t0_whole, t0_frac = _split(t0)
        t1_whole, t1_frac = _split(t1)
        if t0_whole < _INT64_MIN or t1_whole - t0_whole >= _INT64_MAX:
            raise ValueError(f"t_start, t_end: window [{t0}, {t1}] is beyond int64")
        ts = ts.astype(np.int64, copy=False)
        t_base, t_offset = np.int64(t0_whole), t0_frac
        span = float(t1_whole - t0_whole) + (t1_frac - t0_frac)
    else:
        ts = ts.astype(np.float64, copy=False)
        t_base, t_offset = float(t0), 0.0
        span = float(t1) - float(t0)
    # t1 == t0 (one event, or one timestamp): every event at t* = 0 (span 0), not NaN as in DSEC.

    grid = np.zeros(num_bins * height * width, np.float64)
    ps = _polarity_int8(ps)
    if xs.dtype.kind in "iu" and ys.dtype.kind in "iu":
        kernel, coord_dtype = _accumulate_pixels, np.int32
    else:
        # float32 stays float32 (a rectify map's dtype): converting 2 x N values costs ~5 ms per
        # 1M events, more than the extra kernel specialisation costs to compile once.
        both_32 = xs.dtype == np.float32 and ys.dtype == np.float32
        kernel, coord_dtype = _accumulate_rectified, np.float32 if both_32 else np.float64
    xs = xs.astype(coord_dtype, copy=False)
    ys = ys.astype(coord_dtype, copy=False)
    kernel(xs, ys, ts, ps, t_base, t_offset, span, grid, num_bins, height, width)

    if normalize:
        out = np.empty(grid.shape[0], np.float32)
        _normalize_nonzero(grid, out)
    else:
        out = grid.astype(np.float32)
    return like(out.reshape(shape), t)


@dataclass(frozen=True)
class EventVoxelGrid:
    """The voxel-grid representation behind the small event-representation interface (as RVT)."""

    num_bins: int
    height: int
    width: int
    normalize: bool = True

    def __post_init__(self) -> None:
        for name in ("num_bins", "height", "width"):
            object.__setattr__(self, name, _size(getattr(self, name), name))
        object.__setattr__(self, "normalize", bool(self.normalize))

    def construct(
        self,
        x: ArrayLike,
        y: ArrayLike,
        t: ArrayLike,
        p: ArrayLike,
        t_start: Number | None = None,
        t_end: Number | None = None,
    ) -> ArrayLike:
        """Events x, y, t, p (N,) -> (num_bins, height, width) float32, like `t`."""
        return events_to_voxel_grid(
            x, y, t, p, self.num_bins, self.height, self.width, self.normalize, t_start, t_end
        )

    def get_shape(self) -> Tuple[int, int, int]:
        return (self.num_bins, self.height, self.width)
