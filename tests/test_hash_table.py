"""ops.hash_table against a Python dict, the obviously correct reference.

The reference of ``lookup_or_insert(table, k, v)`` is ``ref.setdefault(k, v)`` (v >= 0): the
first value of a key wins. The reference of ``lookup`` is ``ref.get(k, -1)``. The slots of a table
must hold exactly ``(k << VALUE_BITS) | v`` for the reference's items and EMPTY elsewhere.
"""

from __future__ import annotations

import numpy as np
import pytest

from pcdet_ev.ops import hash_table as ht
from pcdet_ev.ops.hash_table import (
    EMPTY,
    KEY_BITS,
    VALUE_BITS,
    lookup,
    lookup_or_insert,
    new_table,
    prefetch_key,
    table_capacity,
)

MAX_KEY = (1 << KEY_BITS) - 1
MAX_VALUE = (1 << VALUE_BITS) - 1


def insert_all(table: np.ndarray, keys, values) -> dict:
    """Inserts keys[i] -> values[i] in order, checking every return against a dict; the dict."""
    ref: dict = {}
    for k, v in zip(keys, values):
        got = lookup_or_insert(table, int(k), int(v))
        assert got == ref.setdefault(int(k), int(v)), (k, v)
    return ref


def check_table(table: np.ndarray, ref: dict, absent=()) -> None:
    """Every key finds its value, every absent key -1, and the slots are exactly ref's items."""
    for k, v in ref.items():
        assert lookup(table, k) == v, k
    for k in absent:
        assert int(k) not in ref
        assert lookup(table, int(k)) == -1, k
    occupied = table[table != EMPTY]
    expected = sorted((k << VALUE_BITS) | v for k, v in ref.items())
    assert sorted(occupied.tolist()) == expected
    assert (occupied >= 0).all()  # the sign bit stays clear, so a pair never reads as EMPTY


@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 100, 1000, 123457])
def test_table_capacity_is_the_smallest_power_of_two_at_half_load(n):
    cap = table_capacity(n)
    assert cap >= 2 * n + 16 and cap & (cap - 1) == 0
    assert cap == 16 or cap // 2 < 2 * n + 16  # no larger than needed
    table = new_table(n)
    assert table.shape == (cap,) and table.dtype == np.int64 and (table == EMPTY).all()


def test_empty_table():
    table = new_table(0)
    before = table.copy()
    for k in (0, 1, 12345, MAX_KEY):
        assert lookup(table, k) == -1
        assert lookup_or_insert(table, k, -1) == -1  # absent, no value: "full", stores nothing
    np.testing.assert_array_equal(table, before)


def test_random_keys_match_dict():
    rng = np.random.default_rng(0)
    keys = rng.integers(0, 1 << KEY_BITS, size=3000, dtype=np.int64)
    table = new_table(len(keys))
    ref = insert_all(table, keys, np.arange(len(keys)))
    absent = [k for k in rng.integers(0, 1 << KEY_BITS, size=500).tolist() if k not in ref]
    check_table(table, ref, absent)


def test_consecutive_keys_match_dict():
    """Runs of consecutive keys, as packed voxel coordinates and site blocks give."""
    keys = np.concatenate([np.arange(0, 500), np.arange(1 << 30, (1 << 30) + 500)])
    table = new_table(len(keys))
    ref = insert_all(table, keys, np.arange(len(keys))[::-1])
    check_table(table, ref, absent=[500, 501, (1 << 30) - 1, (1 << 30) + 500])


def test_colliding_keys_match_dict():
    """Multiples of 2**30 all hash to slot 0 of this table: one probe chain that wraps around."""
    keys = [j << 30 for j in range(100)]
    table = new_table(len(keys))
    slots = {int(ht._slot_of(k, np.uint64(table.shape[0] - 1))) for k in keys}
    assert slots == {0}  # the premise: every key starts probing at the same slot
    ref = insert_all(table, keys, range(100))
    check_table(table, ref, absent=[100 << 30, 1, (1 << 30) + 1])


def test_duplicate_keys_keep_the_first_value():
    rng = np.random.default_rng(1)
    pool = rng.integers(0, 1 << KEY_BITS, size=50, dtype=np.int64)
    keys = rng.choice(pool, size=2000)
    table = new_table(len(keys))
    ref = insert_all(table, keys, np.arange(len(keys)))
    assert len(ref) == len(set(keys.tolist())) and len(ref) <= 50
    first = {int(k): i for i, k in reversed(list(enumerate(keys)))}
    assert ref == first
    check_table(table, ref)
    for k, v in ref.items():  # a present key returns its value whatever new_value says
        assert lookup_or_insert(table, k, -1) == v
        assert lookup_or_insert(table, k, MAX_VALUE) == v
    check_table(table, ref)


def test_table_filled_near_capacity():
    """15 keys in 16 slots (far past the load new_table allows): every probe chain is long and
    a lookup of an absent key must still stop at the one empty slot."""
    rng = np.random.default_rng(2)
    keys = rng.choice(1 << 20, size=15, replace=False)
    table = np.full(16, EMPTY, dtype=np.int64)
    ref = insert_all(table, keys, np.arange(15) * 7)
    assert (table == EMPTY).sum() == 1
    absent = [k for k in range(1 << 20, (1 << 20) + 40)]
    check_table(table, ref, absent)
    before = table.copy()
    for k in absent:
        assert lookup_or_insert(table, k, -1) == -1
    np.testing.assert_array_equal(table, before)


def test_keys_and_values_at_the_bit_width_limits():
    keys = [0, 1, MAX_KEY - 1, MAX_KEY]
    values = [0, MAX_VALUE, MAX_VALUE, 0]
    table = new_table(len(keys))
    ref = insert_all(table, keys, values)
    check_table(table, ref, absent=[2, MAX_KEY - 2, 1 << (KEY_BITS - 1)])
    assert lookup(table, 0) == 0  # key 0 with value 0 is the slot 0, not EMPTY
    # the largest pair fills every bit but the sign: int64 max
    table = new_table(1)
    insert_all(table, [MAX_KEY], [MAX_VALUE])
    assert table.max() == np.iinfo(np.int64).max
    assert lookup(table, MAX_KEY) == MAX_VALUE


def test_prefetch_key_changes_nothing():
    table = new_table(10)
    ref = insert_all(table, range(10), range(10))
    before = table.copy()
    for k in (0, 5, 11, MAX_KEY):
        prefetch_key(table, k)
    np.testing.assert_array_equal(table, before)
    check_table(table, ref)


def test_voxelization_rule_books_and_roi_query_share_this_table():
    from pcdet_ev.ops import roi_query
    from pcdet_ev.ops.sparse import rulebook, sparse_tensor
    from pcdet_ev.ops.voxelize import kernels, voxel_generator

    assert kernels.lookup_or_insert is ht.lookup_or_insert
    assert voxel_generator.KEY_BITS == KEY_BITS
    assert rulebook.lookup is ht.lookup and rulebook.lookup_or_insert is ht.lookup_or_insert
    assert sparse_tensor.VALUE_BITS == VALUE_BITS
    assert roi_query.lookup is ht.lookup and roi_query.new_table is ht.new_table
