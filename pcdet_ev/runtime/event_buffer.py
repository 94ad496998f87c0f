"""The event store of a live stream: events of the current active interval, kept sorted by time
as chunks of any size arrive, with bounded memory.

Rules (what `EventBuffer.push` does with each event, in this order):

1. **late**: t older than the newest event received so far by more than `tolerance_us` (the
   newest counted over everything accepted before it, this chunk's earlier events included):
   `late_policy` "raise" refuses the whole chunk with one ValueError (nothing of it is kept),
   "drop" drops those events and counts them (`stats.late_dropped`);
2. **before the frame**: t before the current interval's start belongs to a closed interval:
   dropped and counted (`stats.before_frame_dropped`);
3. **duplicate** (only with `drop_duplicates`): an event equal in (x, y, t, p) to one already
   held or earlier in the chunk: dropped and counted (`stats.duplicates_dropped`). Off by
   default, because a sensor can fire twice at a pixel within one microsecond;
4. **future**: t at or past the interval's end waits (pending) for the next interval; t at or
   past the end + `max_ahead_us` (default 1 s) is a glitch, checked before rule 1 so that it
   never moves the lateness clock: "raise" refuses the chunk, "drop" drops and counts it
   (`stats.ahead_dropped`);
5. otherwise the event is merged into the interval **in time order** (an out-of-order event
   within the tolerance is inserted where it belongs; `stats.reordered` counts the events that
   arrived behind the newest one, whatever the chunking).

Memory: the interval holds at most `max_events` events and the pending store as many; beyond
that events are dropped and counted (`stats.overflow_dropped`). `start_interval` frees the
closed interval, so memory does not grow however long the stream runs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np

from pcdet_ev.datasets.events import Events

__all__ = ["EventBuffer", "EventStreamStats", "LATE_POLICIES", "integer_option", "read_chunk"]

LATE_POLICIES = ("raise", "drop")
_FIELDS = (("x", np.int32), ("y", np.int32), ("t", np.int64), ("p", np.int8))


@dataclass
class EventStreamStats:
    """Counts of what happened to the events pushed (see the module docstring)."""

    received: int = 0
    accepted: int = 0
    reordered: int = 0
    late_dropped: int = 0
    before_frame_dropped: int = 0
    duplicates_dropped: int = 0
    overflow_dropped: int = 0
    ahead_dropped: int = 0

    def as_dict(self) -> Dict[str, int]:
        return asdict(self)


class _SortedStore:
    """Growable, time-sorted columns x, y (int32), t (int64), p (int8) with a capacity cap."""

    def __init__(self, max_events: int) -> None:
        self.max_events = int(max_events)
        self.cols = {name: np.zeros(1024, dtype) for name, dtype in _FIELDS}
        self.n = 0

    def clear(self) -> None:
        self.n = 0
        if self.cols["t"].shape[0] > 1 << 20:  # give a burst's memory back
            self.cols = {name: np.zeros(1024, dtype) for name, dtype in _FIELDS}

    def column(self, name: str) -> np.ndarray:
        return self.cols[name][: self.n]

    def _reserve(self, n: int) -> None:
        cap = self.cols["t"].shape[0]
        if n <= cap:
            return
        new_cap = max(n, 2 * cap)
        for name, arr in self.cols.items():
            grown = np.zeros(new_cap, arr.dtype)
            grown[: self.n] = arr[: self.n]
            self.cols[name] = grown

    def insert(self, chunk: Dict[str, np.ndarray]) -> Tuple[int, int]:
        """Merges sorted chunk columns in time order (ties: held events first); returns (kept,
        overflow) counts, dropping the newest events past `max_events`."""
        m = int(chunk["t"].shape[0])
        room = max(self.max_events - self.n, 0)
        overflow = max(m - room, 0)
        if overflow:
            chunk = {k: v[:room] for k, v in chunk.items()}
            m = room
        if m == 0:
            return 0, overflow
        self._reserve(self.n + m)
        t = self.cols["t"]
        start = self.n
        if self.n and chunk["t"][0] < t[self.n - 1]:
            # Out-of-order: re-sort only the tail from the first held event the chunk precedes.
            start = int(np.searchsorted(t[: self.n], chunk["t"][0], side="right"))
        merged = {k: np.concatenate([self.cols[k][start : self.n], chunk[k]]) for k in chunk}
        if start < self.n:
            order = np.argsort(merged["t"], kind="stable")
            merged = {k: v[order] for k, v in merged.items()}
        end = start + merged["t"].shape[0]
        for k, v in merged.items():
            self.cols[k][start:end] = v
        self.n = end
        return m, overflow

    def take_all(self) -> Dict[str, np.ndarray]:
        """Removes and returns every held event (sorted columns)."""
        out = {k: self.cols[k][: self.n].copy() for k, _ in _FIELDS}
        self.clear()
        return out


def read_chunk(x: Any, y: Any, t: Any, p: Any) -> Events:
    """A pushed chunk as Events with integer pixels (no sensor bounds yet), else ValueError
    "push_events: ..." naming the field."""
    try:
        events = Events(x, y, t, p)
    except ValueError as err:
        raise ValueError(f"push_events: {err}") from None
    if len(events) and (events.x.dtype.kind != "i" or events.y.dtype.kind != "i"):
        raise ValueError("push_events: x, y: expected integer pixels of the event sensor")
    return events


def integer_option(value: Any, name: str, minimum: int) -> int:
    """An integer option >= minimum (an int-valued float too), else ValueError naming it."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    number = float(value)
    if not number.is_integer() or number < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(number)


def _duplicate_mask(held: Dict[str, np.ndarray], chunk: Dict[str, np.ndarray]) -> np.ndarray:
    """(M,) bool: chunk events equal in (x, y, t, p) to a held one or an earlier chunk event."""
    n_held = held["t"].shape[0]
    key_dtype = [("t", np.int64), ("x", np.int32), ("y", np.int32), ("p", np.int8)]
    keys = np.empty(n_held + chunk["t"].shape[0], dtype=key_dtype)
    for name in ("t", "x", "y", "p"):
        keys[name][:n_held] = held[name]
        keys[name][n_held:] = chunk[name]
    _, first = np.unique(keys, return_index=True)
    is_first = np.zeros(keys.shape[0], bool)
    is_first[first] = True  # np.unique returns the first occurrence of each key
    return ~is_first[n_held:]


class EventBuffer:
    """Events of the current interval [t_start, t_end) for a `height` x `width` sensor.

    Not thread-safe on its own: `StreamingDetector` serialises the calls to it.
    """

    def __init__(
        self,
        height: int,
        width: int,
        *,
        tolerance_us: int = 10000,
        late_policy: str = "raise",
        drop_duplicates: bool = False,
        max_events: int = 10_000_000,
        max_ahead_us: int = 1_000_000,
    ) -> None:
        if late_policy not in LATE_POLICIES:
            raise ValueError(f"late_policy: expected one of {LATE_POLICIES}, got {late_policy!r}")
        tolerance_us = integer_option(tolerance_us, "tolerance_us", 0)
        max_events = integer_option(max_events, "max_events", 1)
        self.max_ahead_us = integer_option(max_ahead_us, "max_ahead_us", 0)
        self.height, self.width = int(height), int(width)
        self.tolerance_us = int(tolerance_us)
        self.late_policy = late_policy
        self.drop_duplicates = bool(drop_duplicates)
        self.current = _SortedStore(max_events)
        self.pending = _SortedStore(max_events)
        self.t_start: Optional[int] = None
        self.t_end: Optional[int] = None
        self.newest: Optional[int] = None
        self.stats = EventStreamStats()

    def __len__(self) -> int:
        return self.current.n

    @property
    def nbytes(self) -> int:
        """Bytes allocated by both stores (bounded by 2 * max_events * 17)."""
        return sum(a.nbytes for s in (self.current, self.pending) for a in s.cols.values())

    def start_interval(self, t_start: int, t_end: int) -> None:
        """A new active frame: drops the closed interval, moves the pending events of
        [t_start, t_end) in (earlier ones are counted as before_frame_dropped)."""
        self.current.clear()
        self.t_start, self.t_end = int(t_start), int(t_end)
        waiting = self.pending.take_all()
        keep = waiting["t"] >= self.t_start
        self.stats.before_frame_dropped += int(np.count_nonzero(~keep))
        if not keep.all():
            waiting = {k: v[keep] for k, v in waiting.items()}
        self._store(waiting)

    def push(self, x: Any, y: Any, t: Any, p: Any) -> int:
        """Adds a chunk x, y (M,) pixels, t (M,) int us, p (M,) polarity (any order, any M)
        under the rules of the module docstring; returns the number of events kept."""
        events = read_chunk(x, y, t, p)
        m = len(events)
        if m == 0:
            return 0
        chunk = {"x": events.x, "y": events.y, "t": events.t, "p": events.p}
        # Bounds and polarity once per chunk (sortedness is handled here, not required).
        Events(chunk["x"], chunk["y"], np.sort(chunk["t"]), chunk["p"]).validate(
            self.height, self.width, "push_events"
        )
        if self.t_end is not None:
            # an event implausibly far ahead (a glitch) would move the lateness clock and make
            # every real event after it late: quarantined, never clocked
            ahead = chunk["t"] >= self.t_end + self.max_ahead_us
            n_ahead = self._refused(
                ahead,
                lambda n, i: (
                    f"push_events: {n} event(s) more than max_ahead_us = "
                    f"{self.max_ahead_us} us past the interval's end {self.t_end} (the first, "
                    f"t = {int(chunk['t'][i])}); nothing of this chunk was kept"
                ),
            )
            if n_ahead:
                self.stats.received += n_ahead
                self.stats.ahead_dropped += n_ahead
                chunk = {k: v[~ahead] for k, v in chunk.items()}
                m -= n_ahead
                if m == 0:
                    return 0
        previous = int(chunk["t"][0]) if self.newest is None else self.newest
        running = np.maximum.accumulate(np.concatenate([[previous], chunk["t"]]))[:-1]
        late = chunk["t"] < running - self.tolerance_us
        n_late = self._refused(
            late,
            lambda n, i: (
                f"push_events: {n} event(s) later than the tolerance of "
                f"{self.tolerance_us} us (the first, t = {int(chunk['t'][i])}, arrived after t = "
                f"{int(running[i])}); nothing of this chunk was kept (late_policy 'drop' drops "
                "them instead)"
            ),
        )
        self.stats.received += m
        self.stats.late_dropped += n_late
        self.stats.reordered += int(np.count_nonzero((chunk["t"] < running) & ~late))
        if n_late:
            chunk = {k: v[~late] for k, v in chunk.items()}
        if chunk["t"].shape[0]:
            self.newest = max(previous, int(chunk["t"].max()))
        if self.t_start is not None:
            early = chunk["t"] < self.t_start
            self.stats.before_frame_dropped += int(np.count_nonzero(early))
            chunk = {k: v[~early] for k, v in chunk.items()}
        order = np.argsort(chunk["t"], kind="stable")
        if np.any(order != np.arange(order.shape[0])):
            chunk = {k: v[order] for k, v in chunk.items()}
        return self._store(chunk)

    def _refused(self, mask: np.ndarray, message: Callable[[int, int], str]) -> int:
        """The number of events of (M,) bool `mask`; under late_policy 'raise', a ValueError
        `message(count, first index)` for any."""
        n = int(np.count_nonzero(mask))
        if n and self.late_policy == "raise":
            raise ValueError(message(n, int(np.argmax(mask))))
        return n

    def _store(self, chunk: Dict[str, np.ndarray]) -> int:
        """Sorted chunk -> duplicates dropped, current / pending split, merged; kept count."""
        if chunk["t"].shape[0] == 0:
            return 0
        end = self.t_end
        split = chunk["t"].shape[0] if end is None else int(np.searchsorted(chunk["t"], end))
        kept = 0
        # Before the first frame every event waits in `pending`.
        for store, part in (
            (self.current if end is not None else self.pending, slice(0, split)),
            (self.pending, slice(split, None)),
        ):
            piece = {k: v[part] for k, v in chunk.items()}
            if piece["t"].shape[0] == 0:
                continue
            if self.drop_duplicates:
                tail = int(np.searchsorted(store.column("t"), piece["t"][0], side="left"))
                held = {k: store.column(k)[tail:] for k, _ in _FIELDS}
                dup = _duplicate_mask(held, piece)
                self.stats.duplicates_dropped += int(np.count_nonzero(dup))
                piece = {k: v[~dup] for k, v in piece.items()}
            n_before = store.n
            _, overflow = store.insert(piece)
            self.stats.overflow_dropped += overflow
            kept += store.n - n_before
        self.stats.accepted += kept
        return kept

    def window(self, t1: int) -> Tuple[np.ndarray, ...]:
        """The held events of [t_start, t1): x, y, t, p arrays (views, no copy)."""
        i1 = self.count_before(t1)
        return tuple(self.current.column(k)[:i1] for k in ("x", "y", "t", "p"))

    def count_before(self, t1: int) -> int:
        """Number of held events with t < t1."""
        return int(np.searchsorted(self.current.column("t"), t1, side="left"))
