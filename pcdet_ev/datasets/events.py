"""Event I/O shared by the dataset loaders: one event container, half-open time windows, voxel
grids of windows, and readers of the official Ev-Waymo / DSEC-3DOD raw-event files.

Format (docs/ARCHITECTURE.md, Conventions): four 1-D arrays, x (column) and y (row) pixels
(int32, or float for rectified coordinates), t int64 microseconds, p int8 in {-1, +1} (inputs in
{0, 1} or bool are mapped). Every window is half-open [t0, t1).

Blind-time windows are cumulative from the active frame: the window of blind time t (a fraction
of the active period) is [t_start, t_start + t * period). The official Ev-3DOD DSEC script
(`data/voxel_generate_dsec.py`) instead keeps 0 <= t - t[0] <= (t.max() + 1) * t_frac, i.e. it
starts at the first event of the file and includes its end point; a loader that wants to
reproduce the official grids passes t_start = t[0] and its own period.
"""

from __future__ import annotations

import math
import operator
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from typing import Any, List, Sequence, Tuple, Union

import numpy as np

from pcdet_ev.ops.event_voxel import events_to_voxel_grid, validate_events
from pcdet_ev.utils.array_utils import as_numpy

__all__ = [
    "Events",
    "cumulative_windows",
    "history_periods",
    "window_voxel_grids",
    "window_event_array",
    "read_ev_waymo_events",
    "read_dsec3dod_events",
    "EV_WAYMO_COLUMNS",
    "DSEC3DOD_COLUMNS",
]

PathLike = Union[str, os.PathLike]
Window = Tuple[int, int]

# Column order of the official raw-event files (REFERENCE_NOTES "Events").
EV_WAYMO_COLUMNS = ("x", "y", "p", "t")
DSEC3DOD_COLUMNS = ("t", "x", "y", "p")

_TIME_UNITS_TO_US = {"s": 1e6, "ms": 1e3, "us": 1.0, "ns": 1e-3}


def _coordinate(value: Any, name: str) -> np.ndarray:
    arr = as_numpy(value, name)
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {tuple(arr.shape)}")
    if arr.size == 0 and arr.dtype.kind == "f":
        return np.zeros(0, np.int32)  # [] is float64 to numpy: no events, of any type
    if arr.dtype.kind in "iub":
        if arr.dtype.itemsize > 4 or arr.dtype == np.uint32:
            lo, hi = (int(arr.min()), int(arr.max())) if arr.size else (0, 0)
            if lo < -(2**31) or hi >= 2**31:  # int32 would wrap (2**32 + 5 -> 5)
                bad = lo if lo < -(2**31) else hi
                raise ValueError(f"{name}: pixel {bad} is beyond any sensor (and int32)")
        # int32 avoids uint16 wrap-around in arithmetic downstream (x - 1, x * stride).
        return arr.astype(np.int32, copy=False)
    if arr.dtype.kind == "f":
        return arr
    raise ValueError(f"{name}: expected integer or float pixels, got dtype {arr.dtype}")


def _polarity(value: Any) -> np.ndarray:
    """p (N,) bool / {0, 1} / {-1, +1} -> (N,) int8 in {-1, +1}."""
    arr = as_numpy(value, "p")
    if arr.ndim != 1:
        raise ValueError(f"p: expected a 1-D array, got shape {tuple(arr.shape)}")
    if arr.dtype.kind == "b":
        return arr.astype(np.int8) * 2 - 1
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"p: expected bool, {{0, 1}} or {{-1, +1}}, got dtype {arr.dtype}")
    if arr.shape[0] == 0:
        return np.zeros(0, np.int8)
    is_one = arr == 1
    if np.all(is_one | (arr == 0)):
        return is_one.astype(np.int8) * 2 - 1
    if np.all(is_one | (arr == -1)):
        return arr.astype(np.int8)
    raise ValueError(
        "p: expected bool, {0, 1} or {-1, +1} (never 0 and -1 mixed), got values "
        f"{np.unique(arr)[:6].tolist()}"
    )


@dataclass(frozen=True, eq=False)
class Events:
    """Events x, y (N,) int32 pixels (or float rectified), t (N,) int64 us, p (N,) int8 +-1.

    The constructor converts (numpy or torch in) and checks shapes; `validate` checks the values
    against a sensor. Slicing needs t sorted (non-decreasing), which is what the files hold.
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray
    is_sorted: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        x = _coordinate(self.x, "x")
        y = _coordinate(self.y, "y")
        t = as_numpy(self.t, "t")
        if t.ndim != 1:
            raise ValueError(f"t: expected a 1-D array, got shape {tuple(t.shape)}")
        if t.shape[0] == 0 and t.dtype.kind == "f":
            t = t.astype(np.int64)  # [] is float64 to numpy: no events, of any type
        if t.dtype.kind not in "iu":
            raise ValueError(
                f"t: expected integer microseconds, got dtype {t.dtype} (the readers convert "
                "float timestamps with their time_unit argument)"
            )
        if t.dtype == np.uint64 and t.shape[0] and int(t.max()) > np.iinfo(np.int64).max:
            raise ValueError("t: timestamps beyond int64")
        t = t.astype(np.int64, copy=False)
        p = _polarity(self.p)
        lengths = {"x": x.shape[0], "y": y.shape[0], "t": t.shape[0], "p": p.shape[0]}
        if len(set(lengths.values())) != 1:
            listed = ", ".join(f"{k}: {n}" for k, n in lengths.items())
            raise ValueError(f"x, y, t, p must have the same length, got {listed}")
        for name, arr in (("x", x), ("y", y), ("t", t), ("p", p)):
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "is_sorted", bool(t.shape[0] < 2 or np.all(t[1:] >= t[:-1])))

    @classmethod
    def empty(cls) -> Events:
        """No events (integer pixels)."""
        return cls(np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.int64), np.zeros(0))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def validate(self, height: int, width: int, source: str = "events") -> Events:
        """Checks the format (validate_events) and non-decreasing t; ValueError naming `source`.

        Returns self, so a reader can write `return Events(...).validate(h, w, path)`.
        """
        validate_events(self.x, self.y, self.t, self.p, height, width, source)
        if not self.is_sorted:
            bad = int(np.count_nonzero(self.t[1:] < self.t[:-1]))
            first = int(np.argmax(self.t[1:] < self.t[:-1])) + 1
            raise ValueError(
                f"{source}: t: timestamps must be non-decreasing; {bad} decrease(s), the first at "
                f"index {first} ({int(self.t[first - 1])} -> {int(self.t[first])})"
            )
        return self

    def slice_time(self, t0_us: int, t1_us: int) -> Events:
        """Events with t in the half-open window [t0_us, t1_us) (views, no copy)."""
        t0, t1 = as_timestamp_us(t0_us, "t0_us"), as_timestamp_us(t1_us, "t1_us")
        if t1 < t0:
            raise ValueError(f"t0_us, t1_us: expected t0_us <= t1_us, got [{t0}, {t1})")
        if not self.is_sorted:
            raise ValueError("slice_time: t must be non-decreasing (see Events.validate)")
        # 'left' on both ends: the first index with t >= bound, so [t0, t1) exactly.
        i0, i1 = np.searchsorted(self.t, [t0, t1], side="left")
        return self[int(i0) : int(i1)]

    def __getitem__(self, index: slice) -> Events:
        if not isinstance(index, slice):
            raise TypeError("Events: only slices are supported (use slice_time for windows)")
        # The slice of checked arrays is checked (and sorted when step > 0): skip __post_init__,
        # whose O(N) polarity and order checks would dominate slicing many windows.
        out = object.__new__(Events)
        for name in ("x", "y", "t", "p"):
            object.__setattr__(out, name, getattr(self, name)[index])
        step = 1 if index.step is None else index.step
        sorted_ = (self.is_sorted and step > 0) or len(out.t) < 2
        object.__setattr__(out, "is_sorted", bool(sorted_))
        return out

    @staticmethod
    def concatenate(parts: Sequence[Events]) -> Events:
        """Joins event sets in the given order (sortedness is re-checked, not enforced)."""
        parts = list(parts)
        if not parts:
            return Events.empty()
        for i, part in enumerate(parts):
            if not isinstance(part, Events):
                raise TypeError(f"parts[{i}]: expected Events, got {type(part)}")
        return Events(*(np.concatenate([getattr(e, k) for e in parts]) for k in "xytp"))


def as_timestamp_us(value: Any, name: str) -> int:
    """An integer microsecond timestamp (numpy or Python int; bool rejected), else ValueError."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}: expected an integer timestamp (us), got {value!r}")
    try:
        t = operator.index(value)
    except TypeError:
        raise ValueError(f"{name}: expected an integer timestamp (us), got {value!r}") from None
    if not -(2**63) <= t < 2**63:
        raise ValueError(f"{name}: timestamp {t} us is beyond int64 (the event clock's range)")
    return t


def history_periods(value: Any, name: str = "history") -> float:
    """A window's history (periods before the active frame): a finite number >= 0, else
    ValueError naming `name`."""
    if isinstance(value, (bool, np.bool_)) or not (
        isinstance(value, (int, float, np.integer, np.floating))
        and math.isfinite(value)
        and value >= 0
    ):
        raise ValueError(f"{name}: expected a finite number of periods >= 0, got {value!r}")
    return float(value)


def cumulative_windows(
    t_start_us: int, period_us: float, times: Sequence[float], history: float = 0.0
) -> List[Window]:
    """Half-open windows [t_start - round(history * period), t_start + round(t * period)) for
    blind times t (fractions of the period).

    With no history, t = 0 gives the empty window [t_start, t_start); rounding to whole
    microseconds absorbs the float error of t * period (0.1 * 100000 = 10000.000000000002).
    """
    t_start = as_timestamp_us(t_start_us, "t_start_us")
    if isinstance(period_us, (bool, np.bool_)) or not isinstance(
        period_us, (int, float, np.integer, np.floating)
    ):
        raise ValueError(f"period_us: expected a positive number, got {period_us!r}")
    if not (math.isfinite(period_us) and period_us > 0):
        raise ValueError(f"period_us: expected a positive finite number, got {period_us}")
    begin = t_start - int(round(history_periods(history) * float(period_us)))
    windows = []
    for i, t in enumerate(times):
        t = float(t)
        if not (math.isfinite(t) and t >= 0.0):
            raise ValueError(f"times[{i}]: expected a finite blind time >= 0, got {t}")
        windows.append((begin, t_start + int(round(t * float(period_us)))))
    return windows


def window_voxel_grids(
    events: Events,
    windows: Sequence[Window],
    num_bins: int,
    height: int,
    width: int,
    normalize: bool = True,
) -> np.ndarray:
    """Voxel grids of the events in each window -> (T, num_bins, height, width) float32.

    Time is normalised over the window bounds [t0, t1] (not the events' own min/max), so a bin
    covers the same time span whatever the events. A window with no events (t = 0, or a quiet
    scene) gives an all-zero grid; normalisation leaves zero cells at 0.
    """
    if not isinstance(events, Events):
        raise TypeError(f"events: expected Events, got {type(events)}")
    grids = np.zeros((len(windows), num_bins, height, width), np.float32)
    for i, window in enumerate(windows):
        if len(window) != 2:
            raise ValueError(f"windows[{i}]: expected (t0_us, t1_us), got {window!r}")
        t0, t1 = window
        part = events.slice_time(t0, t1)
        grids[i] = events_to_voxel_grid(
            part.x, part.y, part.t, part.p, num_bins, height, width, normalize, t0, t1
        )
    return grids


def window_event_array(
    events: Events, windows: Sequence[Window], coord_scale: float = 1.0
) -> Tuple[np.ndarray, np.ndarray]:
    """The raw events of cumulative windows (all starting at the same t0) as one array.

    Returns ``events (E, 4)`` float32 ``[x, y, t, p]`` (x, y times coord_scale, t in us since
    t0, exact below 2**24 us; p +-1) of the widest window, and ``counts (T,)`` int64: the events
    of window k are ``events[:counts[k]]`` (t sorted). No windows give (0, 4) and (0,).
    """
    if not windows:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.int64)
    starts = {int(w[0]) for w in windows}
    if len(starts) != 1:
        raise ValueError(
            f"windows: expected cumulative windows with one start, got {sorted(starts)}"
        )
    t0 = starts.pop()
    t_end = max(int(w[1]) for w in windows)
    part = events.slice_time(t0, t_end)
    counts = np.searchsorted(part.t, [int(w[1]) for w in windows], side="left").astype(np.int64)
    out = np.empty((len(part), 4), np.float32)
    out[:, 0] = part.x * coord_scale
    out[:, 1] = part.y * coord_scale
    out[:, 2] = part.t - t0
    out[:, 3] = part.p
    return out, counts


# --------------------------------------------------------------------------------------------
# Readers of the official raw-event files.

# np.load's failure modes on a truncated / corrupt file, which all become one ValueError.
NPY_LOAD_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError)


def _check_file(path: PathLike) -> str:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: event file not found")
    return path


def _time_to_us(t: np.ndarray, time_unit: str, path: str) -> np.ndarray:
    if time_unit not in _TIME_UNITS_TO_US:
        raise ValueError(
            f"time_unit: expected one of {sorted(_TIME_UNITS_TO_US)}, got {time_unit!r}"
        )
    if t.dtype.kind in "iu" and time_unit == "us":
        return t.astype(np.int64, copy=False)
    t = t.astype(np.float64)
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{path}: t: {int(np.count_nonzero(~np.isfinite(t)))} non-finite values")
    scaled = t * _TIME_UNITS_TO_US[time_unit]
    rounded = np.round(scaled)
    if time_unit == "us" and not np.array_equal(rounded, scaled):
        # Microseconds stored as floats are whole numbers; fractions mean another unit (v2e
        # writes seconds), and rounding them would collapse the events onto a few timestamps.
        raise ValueError(
            f"{path}: t: fractional microsecond timestamps (range [{t.min()}, {t.max()}]); "
            "pass time_unit='s' or 'ms' if the file is not in microseconds"
        )
    return rounded.astype(np.int64)


def _pixel_column(values: np.ndarray) -> np.ndarray:
    """Integral values (floats from a mixed (N, 4) array) -> int32; rectified floats stay float."""
    if values.dtype.kind in "iu":
        return values.astype(np.int32)
    if np.all(np.isfinite(values)) and np.array_equal(values, np.floor(values)):
        return values.astype(np.int32)
    return values


def _events_from_columns(
    data: Any, columns: Sequence[str], path: str, height: int, width: int, time_unit: str
) -> Events:
    if not isinstance(data, np.ndarray) or data.dtype.kind not in "biuf":
        what = getattr(data, "dtype", type(data))
        raise ValueError(f"{path}: expected a numeric (N, 4) array {tuple(columns)}, got {what}")
    if data.ndim != 2 or data.shape[1] != 4:
        raise ValueError(
            f"{path}: expected shape (N, 4) with columns {tuple(columns)}, got {data.shape}"
        )
    col = {name: data[:, i] for i, name in enumerate(columns)}
    try:
        events = Events(
            _pixel_column(col["x"]),
            _pixel_column(col["y"]),
            _time_to_us(col["t"], time_unit, path),
            col["p"],
        )
    except ValueError as err:
        message = str(err)
        raise ValueError(message if message.startswith(path) else f"{path}: {message}") from None
    return events.validate(height, width, path)


def read_ev_waymo_events(
    path: PathLike, *, height: int, width: int, time_unit: str = "us"
) -> Events:
    """Ev-Waymo `raw_events/*.npz`, key `data`, (N, 4) columns (x, y, p, t) -> Events.

    height, width: the event sensor, checked against integral x, y (x, y with fractions are
    rectified coordinates, kept as float and only checked finite). time_unit: unit of the t
    column ('s', 'ms', 'us', 'ns'). Errors (missing / truncated file, missing key, wrong shape,
    bad values, decreasing t) are ValueError / FileNotFoundError naming the file.
    """
    path = _check_file(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except NPY_LOAD_ERRORS as err:
        raise ValueError(
            f"{path}: cannot read the event archive (truncated or corrupt?): {err}"
        ) from None
    if isinstance(archive, np.ndarray):
        raise ValueError(f"{path}: expected an .npz archive with key 'data', got an .npy array")
    with archive:
        if "data" not in archive.files:
            raise ValueError(f"{path}: no key 'data' in the archive (keys: {archive.files})")
        try:
            data = archive["data"]
        except NPY_LOAD_ERRORS as err:
            raise ValueError(
                f"{path}: cannot read key 'data' (truncated or corrupt?): {err}"
            ) from None
    return _events_from_columns(data, EV_WAYMO_COLUMNS, path, height, width, time_unit)


def read_dsec3dod_events(
    path: PathLike, *, height: int, width: int, time_unit: str = "us"
) -> Events:
    """DSEC-3DOD `raw_events/*.npy`, (N, 4) columns (t, x, y, p) -> Events.

    height, width, time_unit and errors as `read_ev_waymo_events`.
    """
    path = _check_file(path)
    try:
        data = np.load(path, allow_pickle=False)
    except NPY_LOAD_ERRORS as err:
        raise ValueError(
            f"{path}: cannot read the event array (truncated or corrupt?): {err}"
        ) from None
    if not isinstance(data, np.ndarray):
        data.close()
        raise ValueError(f"{path}: expected an .npy array, got an .npz archive")
    return _events_from_columns(data, DSEC3DOD_COLUMNS, path, height, width, time_unit)
