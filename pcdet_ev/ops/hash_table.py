"""The one insert-only open-addressing hash table of the ops, for non-negative int64 keys.

Shared by three kernels, each of which maps sparse integer keys to dense ids in O(number of
items) memory instead of a dense table of the whole grid (spconv's CPU PointToVoxel allocates
~362 MB for the Ev-Waymo grid):

- voxelization (``ops/voxelize``): packed voxel coordinates -> voxel id;
- the sparse-conv rule books (``ops/sparse``): a block of 16 consecutive site keys -> block id;
- the RoI ball query's cell index (``ops/roi_query``): a grid-cell key -> cell id, used when the
  cell grid is too large for a direct array.

Layout: the table is a power-of-two int64 array (``table_capacity``: load factor <= 0.5) whose
slots are ``EMPTY`` (-1) or ``(key << VALUE_BITS) | value``:

- bits 0..25 (``VALUE_BITS`` = 26) hold the value, ``0 <= value < 2**26``;
- bits 26..62 (``KEY_BITS`` = 37) hold the key, ``0 <= key < 2**37``;
- bit 63 (the sign) is 0 in an occupied slot, so no key/value pair ever reads as ``EMPTY``.

Key and value share one slot so that a probe touches one cache line. The kernels do not check
the bounds (they run in hot loops): a key >= 2**KEY_BITS or a value >= 2**VALUE_BITS corrupts
the slot silently, so the callers keep them in range (e.g. ``SparseConvTensor`` rejects larger
grids and site counts). Probing is linear from a Fibonacci hash of the key; a lookup stops at the
first empty slot, so a table must never be filled completely.
"""

import numpy as np
from numba import njit

from .numba_utils import prefetch

EMPTY = np.int64(-1)
VALUE_BITS = 26  # value (a voxel / block / cell id) < 2**26 = 67M items
VALUE_MASK = np.int64((1 << VALUE_BITS) - 1)
# keys < 2**37 (packed voxel coordinates, site-block keys, RoI cell keys); the sign bit stays 0
KEY_BITS = 63 - VALUE_BITS
_MULT = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: spreads consecutive keys


@njit(cache=True)
def table_capacity(num_items: int) -> int:
    """Power of two >= 2 * num_items + 16 (load factor <= 0.5)."""
    cap = 16
    while cap < 2 * num_items + 16:
        cap *= 2
    return cap


@njit(cache=True)
def new_table(num_items: int) -> np.ndarray:
    """An empty table (table_capacity(num_items),) int64 of EMPTY slots for num_items keys."""
    return np.full(table_capacity(num_items), EMPTY, dtype=np.int64)


@njit(cache=True)
def _slot_of(key, mask_u):
    return np.int64((np.uint64(key) * _MULT >> np.uint64(20)) & mask_u)


@njit(cache=True)
def lookup(table: np.ndarray, key: int) -> int:
    """Value stored for `key`, or -1.

    table: (capacity,) int64, capacity a power of two, at least one slot EMPTY.
    key: 0 <= key < 2**KEY_BITS.
    """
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
def lookup_or_insert(table: np.ndarray, key: int, new_value: int) -> int:
    """Value stored for `key`; if absent and new_value >= 0, stores new_value and returns it.

    Returns -1 when the key is absent and new_value < 0 (the caller's "table is full" case).
    table: (capacity,) int64, modified in place; key: 0 <= key < 2**KEY_BITS;
    new_value: < 2**VALUE_BITS.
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
def prefetch_key(table: np.ndarray, key: int) -> None:
    """Hints the CPU to load the first slot `key` probes (issue it some lookups ahead)."""
    prefetch(table, _slot_of(key, np.uint64(table.shape[0] - 1)))
