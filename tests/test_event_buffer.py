"""EventBuffer (the streaming detector's event store) against a slow one-event-at-a-time
reference of its documented rules, on random streams in random chunkings."""

from __future__ import annotations

import bisect

import numpy as np
import pytest

from pcdet_ev.runtime import EventBuffer

H, W = 24, 32


def reference_buffer(chunks, t_start, t_end, tolerance, late_policy, drop_duplicates):
    """The rules applied event by event: late vs the newest accepted so far (a raising chunk
    keeps nothing), before-frame, duplicate, then a stable sorted insert (ties after held)."""
    held, pending, seen = [], [], set()
    counts = dict(late=0, before=0, dup=0)
    newest = None
    for x, y, t, p in chunks:
        events = list(zip(x.tolist(), y.tolist(), t.tolist(), p.tolist()))
        running, late = newest, []
        for e in events:
            if running is None:
                running = e[2]
            late.append(e[2] < running - tolerance)
            if not late[-1]:
                running = max(running, e[2])
        if any(late) and late_policy == "raise":
            continue
        for e, is_late in zip(events, late):
            if is_late:
                counts["late"] += 1
                continue
            newest = e[2] if newest is None else max(newest, e[2])
            if e[2] < t_start:
                counts["before"] += 1
                continue
            if drop_duplicates and e in seen:
                counts["dup"] += 1
                continue
            seen.add(e)
            target = held if e[2] < t_end else pending
            keys = [q[2] for q in target]
            target.insert(bisect.bisect_right(keys, e[2]), e)
    return held, pending, counts


def random_stream(rng, n, t_start, span, jitter):
    """Events sorted in time, then delivered with arrival order jittered by up to `jitter` us
    (and a few exact duplicates); returns the arrival-ordered arrays."""
    t = np.sort(rng.integers(t_start - 2000, t_start + span, n))
    arrival = t + rng.integers(0, jitter + 1, n)
    order = np.argsort(arrival, kind="stable")
    x, y = rng.integers(0, W, n), rng.integers(0, H, n)
    p = rng.choice([-1, 1], n)
    idx = np.repeat(order, 1 + (rng.random(n) < 0.02))  # a few events sent twice
    return x[idx], y[idx], t[idx], p[idx]


def chunks_of(arrays, rng, max_chunk):
    n, i, out = len(arrays[0]), 0, []
    while i < n:
        k = int(rng.integers(1, max_chunk + 1))
        out.append(tuple(a[i : i + k] for a in arrays))
        i += k
    return out


def held_events(buf, store="current"):
    s = getattr(buf, store)
    return list(zip(*(s.column(k).tolist() for k in ("x", "y", "t", "p"))))


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("drop_duplicates", [False, True])
def test_buffer_matches_reference_on_random_streams(seed, drop_duplicates):
    rng = np.random.default_rng(seed)
    t_start, span = 1_000_000, 100_000
    arrays = random_stream(rng, 3000, t_start, span + 20_000, jitter=8000)
    chunks = chunks_of(arrays, rng, max_chunk=int(rng.integers(1, 400)))
    tolerance = int(rng.integers(0, 6000))
    buf = EventBuffer(H, W, tolerance_us=tolerance, late_policy="drop",
                      drop_duplicates=drop_duplicates)  # fmt: skip
    buf.start_interval(t_start, t_start + span)
    for c in chunks:
        buf.push(*c)
    held, pending, counts = reference_buffer(chunks, t_start, t_start + span, tolerance, "drop",
                                             drop_duplicates)  # fmt: skip
    assert held_events(buf) == held
    assert held_events(buf, "pending") == pending
    assert buf.stats.late_dropped == counts["late"]
    assert buf.stats.before_frame_dropped == counts["before"]
    assert buf.stats.duplicates_dropped == counts["dup"]
    assert buf.stats.accepted == len(held) + len(pending)
    assert counts["before"] > 0 and counts["late"] > 0
    assert counts["dup"] > 0 if drop_duplicates else buf.stats.duplicates_dropped == 0


def test_chunked_pushes_equal_one_push():
    rng = np.random.default_rng(7)
    arrays = random_stream(rng, 20000, 0, 100_000, jitter=3000)
    one = EventBuffer(H, W, tolerance_us=5000)
    one.start_interval(0, 100_000)
    one.push(*arrays)
    many = EventBuffer(H, W, tolerance_us=5000)
    many.start_interval(0, 100_000)
    for c in chunks_of(arrays, rng, 50):
        many.push(*c)
    assert held_events(one) == held_events(many)
    assert one.stats.reordered > 0 and one.stats.late_dropped == 0
    assert held_events(one) == sorted(held_events(one), key=lambda e: e[2])


def test_late_chunk_raises_and_keeps_nothing():
    buf = EventBuffer(H, W, tolerance_us=1000, late_policy="raise")
    buf.start_interval(0, 100_000)
    buf.push([1, 2], [1, 2], [5000, 9000], [1, 0])
    before = (held_events(buf), buf.stats.as_dict())
    with pytest.raises(ValueError, match=r"later than the tolerance of 1000 us.*t = 7000"):
        buf.push([3, 4], [3, 4], [9500, 7000], [1, 1])
    assert (held_events(buf), buf.stats.as_dict()) == before
    buf.push([3], [3], [8500], [1])  # within the tolerance: merged in order
    assert [e[2] for e in held_events(buf)] == [5000, 8500, 9000]
    assert buf.stats.reordered == 1


def test_duplicates_kept_by_default_dropped_when_asked():
    for drop in (False, True):
        buf = EventBuffer(H, W, drop_duplicates=drop)
        buf.start_interval(0, 100)
        buf.push([1, 2], [2, 2], [10, 10], [1, 1])
        buf.push([1, 1], [2, 3], [10, 10], [1, 1])  # (1, 2, 10, +1) again
        assert len(buf) == (3 if drop else 4)
        buf.push([1], [3], [10], [0])  # another polarity: a different event
        assert len(buf) == (4 if drop else 5)
        assert buf.stats.duplicates_dropped == (1 if drop else 0)


def test_future_events_wait_and_past_ones_are_counted():
    buf = EventBuffer(H, W, tolerance_us=200_000)
    buf.start_interval(100_000, 200_000)
    buf.push([0, 1, 2], [0, 1, 2], [50_000, 150_000, 250_000], [1, 1, 1])
    assert [e[2] for e in held_events(buf)] == [150_000]
    assert buf.stats.before_frame_dropped == 1
    buf.start_interval(200_000, 300_000)
    assert [e[2] for e in held_events(buf)] == [250_000]
    x, y, t, p = buf.window(260_000)
    assert t.tolist() == [250_000] and buf.count_before(250_000) == 0


def test_memory_is_bounded_over_a_long_stream():
    rng = np.random.default_rng(3)
    buf = EventBuffer(H, W, max_events=5000)
    sizes = []
    for k in range(300):
        t0 = k * 100_000
        buf.start_interval(t0, t0 + 100_000)
        n = int(rng.integers(1000, 4000))
        buf.push(rng.integers(0, W, n), rng.integers(0, H, n),
                 np.sort(rng.integers(t0, t0 + 100_000, n)), rng.choice([0, 1], n))  # fmt: skip
        sizes.append(buf.nbytes)
    assert max(sizes[50:]) == max(sizes[:50])  # no growth after the first intervals
    assert len(buf) <= 4000 and buf.stats.overflow_dropped == 0
    buf.push(np.zeros(6000, int), np.zeros(6000, int), np.full(6000, 299 * 100_000 + 99_999),
             np.ones(6000, int))  # fmt: skip
    assert len(buf) == 5000 and buf.stats.overflow_dropped == 6000 - (5000 - n)


@pytest.mark.parametrize(
    "args, match",
    [
        (([W], [0], [1], [1]), r"push_events: x: 1 event outside \[0, 32\)"),
        (([0], [-1], [1], [1]), r"push_events: y: 1 event outside"),
        (([0], [0], [1], [2]), r"p: expected"),
        (([0.5], [0], [1], [1]), r"x, y: expected integer pixels"),
        (([0, 1], [0], [1], [1]), r"same length"),
        (([0], [0], [1.5], [1]), r"t: expected integer microseconds"),
        ((np.array([2**32 + 5], np.int64), [0], [1], [1]), r"x: pixel 4294967301 is beyond"),
    ],
)
def test_bad_events_are_refused_with_the_field(args, match):
    buf = EventBuffer(H, W)
    buf.start_interval(0, 100)
    with pytest.raises(ValueError, match=match):
        buf.push(*(np.asarray(a) for a in args))
    assert len(buf) == 0 and buf.stats.received == 0


def test_empty_chunk_and_bad_options():
    buf = EventBuffer(H, W)
    assert buf.push([], [], np.zeros(0, np.int64), []) == 0
    with pytest.raises(ValueError, match="late_policy"):
        EventBuffer(H, W, late_policy="ignore")
    with pytest.raises(ValueError, match="tolerance_us"):
        EventBuffer(H, W, tolerance_us=-1)


def test_an_event_far_ahead_never_moves_the_lateness_clock():
    # one glitch 10 s ahead used to make every following real event "late" (all dropped)
    buf = EventBuffer(H, W, tolerance_us=10_000, late_policy="drop")
    buf.start_interval(0, 100_000)
    buf.push([0], [0], [10_000_000], [1])
    assert buf.stats.ahead_dropped == 1 and buf.stats.received == 1 and len(buf) == 0
    assert buf.push([1, 2, 3], [1, 2, 3], [10_000, 20_000, 30_000], [1, 1, 1]) == 3
    assert buf.stats.late_dropped == 0
    # the next interval's events (within max_ahead_us of the end) still wait for it
    assert buf.push([4], [4], [150_000], [1]) == 1
    strict = EventBuffer(H, W)
    strict.start_interval(0, 100_000)
    with pytest.raises(ValueError, match=r"1 event\(s\) more than max_ahead_us = 1000000 us past"):
        strict.push([0, 1], [0, 1], [5_000, 10_000_000], [1, 1])
    assert len(strict) == 0 and strict.stats.received == 0


@pytest.mark.parametrize(
    "option, value",
    [("tolerance_us", 0.5), ("tolerance_us", "10"), ("max_events", 0), ("max_ahead_us", -1)],
)
def test_integer_options_are_not_truncated(option, value):
    with pytest.raises(ValueError, match=rf"{option}: expected an integer >= "):
        EventBuffer(H, W, **{option: value})
    assert EventBuffer(H, W, tolerance_us=5000.0).tolerance_us == 5000
