"""Maximum-weight perfect matching that picks the same matching as the Waymo op's `hungarian.cc`.

A port of waymo-research/waymo-open-dataset src/waymo_open_dataset/metrics/hungarian.cc
(`Hungarian(n, edge, perm)`: Kuhn-Munkres growing an alternating tree from each row in turn).
Any maximum-weight matching has the same total; matching the op also means choosing the same
one among ties, which decides which of two equally good predictions becomes the true positive
and so changes APH. The port keeps every decision of the C++:
- initial labels lx = row maxima (at least 0), ly = 0;
- roots: the first unmatched row (`Matching::FindUnmatchedI`);
- the neighbour list N of the tree: for each tree row in the order it joined S, its
  equality-subgraph columns (lx + ly == w) in ascending order, each column once
  (`AddNeighbours` / `FindNeighbours`), rebuilt from scratch after a label update;
- `PickY`: the first column of N not yet in T; its parent is the S index that added it;
- `ImproveFeasibleLabeling`: a = min over S x (columns not in T) of lx + ly - w, lx[S] -= a,
  ly[T] += a, when N has no column outside T (`N == T`);
- `AugmentMatching`: the walk from the last column of T back to the root through parentT.

One change of bookkeeping, not of decisions: N is scanned lazily. PickY always takes the first
column of N outside T and N only grows at its end between label updates, so every column before
the previous pick is in T; the next pick is found by continuing the scan (S row by S row,
columns ascending) where the last one stopped, instead of listing every neighbour of every
tree row first. `N == T` is the scan running out. Labels only change when it runs out, so the
equality tests see the labels the C++ would. This turns the C++'s O(n) work per tree step into
O(1) amortised for the many rows without any positive weight (unmatched predictions).
Weights are non-negative integers (the matcher quantises IoU to round(IoU * 1e6)).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_INT_MAX = 2147483647  # std::numeric_limits<int>::max(), the start of ImproveFeasibleLabeling


@njit(cache=True)
def hungarian(edge, perm):
    """Fills perm (n,) int64 with the column of each row; edge (n, n) int64 >= 0 weights."""
    n = edge.shape[0]
    ws_int = np.empty((7, max(n, 1)), np.int64)
    ws_bool = np.empty((2, max(n, 1)), np.bool_)
    hungarian_into(n, edge, perm, ws_int, ws_bool)


@njit(cache=True)
def hungarian_into(n, edge, perm, ws_int, ws_bool):
    """`hungarian` on the top-left n x n block of edge, with caller-owned scratch arrays.

    edge (>= n, >= n) int64; perm (>= n,) int64 receives the columns; ws_int (7, >= n) int64
    and ws_bool (2, >= n) bool are scratch: the metric calls this about sixty times per frame,
    and allocating them each time would cost as much as the solver.
    """
    lx = ws_int[0]
    ly = ws_int[1]
    p = ws_int[2]  # Matching::p_ (row -> column)
    ip = ws_int[3]  # Matching::ip_ (column -> row)
    s_list = ws_int[4]
    t_list = ws_int[5]
    parent_t = ws_int[6]
    t_has = ws_bool[0]
    in_n = ws_bool[1]  # membership of N, for the columns scanned so far
    for i in range(n):
        lx[i] = 0
        ly[i] = 0
        p[i] = -1
        ip[i] = -1
        t_has[i] = False
        for j in range(n):
            if edge[i, j] > lx[i]:
                lx[i] = edge[i, j]
    t_size = 0
    root = 0
    while True:
        # Rows never become unmatched again, so the first unmatched row only moves forward.
        while root < n and p[root] != -1:
            root += 1
        if root == n:
            for i in range(n):
                perm[i] = p[i]
            return
        for k in range(t_size):
            t_has[t_list[k]] = False
        t_size = 0
        s_list[0] = root
        s_size = 1
        for c in range(n):
            in_n[c] = False
        scan_s = 0  # the scan of N: S index and next column
        scan_j = 0
        while True:
            j = -1
            parent = -1
            while scan_s < s_size:
                i = s_list[scan_s]
                while scan_j < n:
                    c = scan_j
                    scan_j += 1
                    if not in_n[c] and lx[i] + ly[c] == edge[i, c]:
                        in_n[c] = True
                        if not t_has[c]:
                            j = c
                            parent = scan_s
                            break
                if j >= 0:
                    break
                scan_s += 1
                scan_j = 0
            if j < 0:
                # N == T: ImproveFeasibleLabeling, then FindNeighbours from scratch.
                a = _INT_MAX
                for ii in range(s_size):
                    i = s_list[ii]
                    for c in range(n):
                        if not t_has[c]:
                            d = lx[i] + ly[c] - edge[i, c]
                            if d < a:
                                a = d
                for ii in range(s_size):
                    lx[s_list[ii]] -= a
                for k in range(t_size):
                    ly[t_list[k]] += a
                for c in range(n):
                    in_n[c] = False
                scan_s = 0
                scan_j = 0
                continue
            t_has[j] = True
            t_list[t_size] = j
            parent_t[t_size] = parent
            t_size += 1
            z = ip[j]
            if z == -1:
                # AugmentMatching: walk from the leaf T[-1] back to the root S[0]
                for k in range(t_size - 1, -1, -1):
                    if t_list[k] == j:
                        ii = parent_t[k]
                        i = s_list[ii]
                        tmp_j = p[i]
                        p[i] = j
                        ip[j] = i
                        j = tmp_j
                        if ii == 0:
                            break
                break
            s_list[s_size] = z
            s_size += 1
