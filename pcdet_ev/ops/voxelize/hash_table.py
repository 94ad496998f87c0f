"""An insert-only open-addressing hash table for non-negative int64 keys, for numba kernels.

The voxel kernels must not allocate a dense table of the whole grid (spconv's CPU PointToVoxel
allocates ~362 MB for the Ev-Waymo grid); the table here is O(number of points). Key and value
share one int64 slot (key in the high bits) so that a probe touches one cache line.
"""

import numpy as np
from numba import njit

from ..numba_utils import prefetch

EMPTY = np.int64(-1)
VALUE_BITS = 26  # value (a voxel id) < 2**26 = 67M voxels
VALUE_MASK = np.int64((1 << VALUE_BITS) - 1)
KEY_BITS = 63 - VALUE_BITS  # keys < 2**37 (packed voxel coordinates, see voxelize.kernels)
_MULT = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: spreads consecutive keys


@njit(cache=True)
def table_capacity(num_items):
    """Power of two >= 2 * num_items + 16 (load factor <= 0.5)."""
    cap = 16
    while cap < 2 * num_items + 16:
        cap *= 2
    return cap


@njit(cache=True)
def new_table(num_items):
    return np.full(table_capacity(num_items), EMPTY, dtype=np.int64)


@njit(cache=True)
def _slot_of(key, mask_u):
    return np.int64((np.uint64(key) * _MULT >> np.uint64(20)) & mask_u)


@njit(cache=True)
def lookup(table, key):
    """Value stored for `key`, or -1."""
    mask_u = np.uint64(table.shape[0] - 1)
    s = _slot_of(key, mask_u)
    while True:
        entry = table[s]
        if entry == EMPTY:
            return np.int64(-1)
        if (entry >> VALUE_BITS) == key:
            return entry & VALUE_MASK
        s = (s + 1) & np.int64(mask_u)


@njit(cache=True)
def lookup_or_insert(table, key, new_value):
    """Value stored for `key`; if absent and new_value >= 0, stores new_value and returns it.

    Returns -1 when the key is absent and new_value < 0 (the caller's "table is full" case).
    """
    mask_u = np.uint64(table.shape[0] - 1)
    s = _slot_of(key, mask_u)
    while True:
        entry = table[s]
        if entry == EMPTY:
            if new_value < 0:
                return np.int64(-1)
            table[s] = (key << VALUE_BITS) | new_value
            return new_value
        if (entry >> VALUE_BITS) == key:
            return entry & VALUE_MASK
        s = (s + 1) & np.int64(mask_u)


@njit(cache=True)
def prefetch_key(table, key):
    """Hints the CPU to load the first slot `key` probes (issue it some lookups ahead)."""
    prefetch(table, _slot_of(key, np.uint64(table.shape[0] - 1)))
