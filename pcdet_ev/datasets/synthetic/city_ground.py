"""The city's ground, point by point (numba): road, sidewalk, markings, albedo.

For a ground point (x, y) and each street axis (E-W streets at y = ys[j], N-S at x = xs[i]):
the nearest street of that axis, the point's offset across it, the street's half road
(lanes * LANE_WIDTH + PARKING_WIDTH) and whether the street exists there (its edge between the
two nodes around the point, or, within 9.5 m of a node, the edge on the node's other side, so
a T's stem and a corner reach across the junction). Then:
- road: within the half road of an existing street;
- markings (on the road of street A, crossing street B): lane lines every LANE_WIDTH from the
  centre line (solid at the centre and the lanes' edge, dashed 3 m in 9 m between) outside B's
  road; a zebra (0.6 m stripes every 1.2 m across A's lanes) from 0.5 to 3.5 m beyond B's kerb;
  a 0.4 m stop line 4.5 m beyond B's kerb;
- sidewalk: within SIDEWALK_WIDTH beyond an existing street's kerb, off the road;
- albedo: asphalt 0.16 + 0.10 grain + 0.08 patches; sidewalk slabs 0.36 + 0.08 grain with
  0.30 joints every 1.5 m; grass 0.22 + 0.12 patches; markings 0.75 (grain: value noise of
  0.15 m cells, patches 2 m cells, ``camera.value_noise``'s hash).
``tests/test_synthetic_city.py`` checks the kernel against a vectorised numpy reference.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "CROSSWALK_DEPTH",
    "LANE_WIDTH",
    "MARKING_WIDTH",
    "PARKING_WIDTH",
    "SIDEWALK_WIDTH",
    "STOP_LINE_GAP",
    "ground_kernel",
]

LANE_WIDTH = 3.5
PARKING_WIDTH = 2.4
SIDEWALK_WIDTH = 3.5
MARKING_WIDTH = 0.15
CROSSWALK_DEPTH = 3.0  # zebra length along the approaching street
STOP_LINE_GAP = 1.0  # between the crosswalk and the stop line

_JUNCTION_M = 2 * LANE_WIDTH + PARKING_WIDTH + 0.1
_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xC2B2AE3D27D4EB4F)
_M3 = np.uint64(0x165667B19E3779F9)
_M4 = np.uint64(0xBF58476D1CE4E5B9)


@njit(cache=True)
def _hash01(ix, iy, seed):
    h = np.uint64(ix) * _M1
    h ^= np.uint64(iy) * _M2
    h ^= np.uint64(seed & 0xFFFFFFFF) * _M3
    h ^= h >> np.uint64(31)
    h *= _M4
    h ^= h >> np.uint64(29)
    return float(h >> np.uint64(11)) / float(1 << 53)


@njit(cache=True)
def _value_noise(x, y, cell, seed):
    gx = x / cell
    gy = y / cell
    fx = math.floor(gx)
    fy = math.floor(gy)
    ix = np.int64(fx)
    iy = np.int64(fy)
    tx = gx - fx
    ty = gy - fy
    tx = tx * tx * (3 - 2 * tx)
    ty = ty * ty * (3 - 2 * ty)
    v00 = _hash01(ix, iy, seed)
    v10 = _hash01(ix + 1, iy, seed)
    v01 = _hash01(ix, iy + 1, seed)
    v11 = _hash01(ix + 1, iy + 1, seed)
    return (v00 * (1 - tx) + v10 * tx) * (1 - ty) + (v01 * (1 - tx) + v11 * tx) * ty


@njit(cache=True)
def _first_not_below(values, v):
    """np.searchsorted(values, v) (side 'left') for ascending values, by bisection."""
    lo, hi = 0, values.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if values[mid] < v:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def _street(across, along, lines, nodes, lanes, table):
    """(offset across the nearest street, its half road, whether it exists here, its lanes)."""
    k = _first_not_below(lines, across)  # lines[k - 1] < across <= lines[k]
    k = min(max(k, 1), lines.shape[0] - 1)
    if abs(across - lines[k - 1]) <= abs(across - lines[k]):  # ties: the lower index
        k -= 1
    off = across - lines[k]
    n_lanes = lanes[k]
    half = n_lanes * LANE_WIDTH + PARKING_WIDTH
    m = _first_not_below(nodes, along) - 1  # nodes[m] < along <= nodes[m + 1]
    n_edges = nodes.shape[0] - 1
    exists = False
    if 0 <= m < n_edges:
        if table[k, m]:
            exists = True
        elif min(abs(along - nodes[m]), abs(along - nodes[m + 1])) < _JUNCTION_M:
            if m >= 1 and table[k, m - 1]:
                exists = True
            if m + 1 < n_edges and table[k, m + 1]:
                exists = True
    return off, half, exists, n_lanes


@njit(cache=True)
def ground_kernel(x, y, xs, ys, lanes_ns, lanes_ew, ns_edge, ew_edge, seed, albedo_out, class_out):
    """x, y (N,) float64 ground points -> albedo_out (N,) float64 and class_out (N,) int8
    (0 other, 1 sidewalk, 2 road, 3 road marking)."""
    for q in range(x.shape[0]):
        px = x[q]
        py = y[q]
        off_e, half_e, ex_e, lanes_e = _street(py, px, ys, xs, lanes_ew, ew_edge)
        off_n, half_n, ex_n, lanes_n = _street(px, py, xs, ys, lanes_ns, ns_edge)
        on_e = ex_e and abs(off_e) < half_e
        on_n = ex_n and abs(off_n) < half_n
        road = on_e or on_n
        mark = False
        for axis in range(2):
            if axis == 0:
                off, half, on, lanes, along = off_e, half_e, on_e, lanes_e, px
                o_off, o_half, o_ex, o_on = off_n, half_n, ex_n, on_n
            else:
                off, half, on, lanes, along = off_n, half_n, on_n, lanes_n, py
                o_off, o_half, o_ex, o_on = off_e, half_e, ex_e, on_e
            if not on:
                continue
            a = abs(off)
            kq = round(a / LANE_WIDTH)
            line = abs(a - kq * LANE_WIDTH) <= 0.5 * MARKING_WIDTH and kq <= lanes
            solid = kq == 0 or kq == lanes
            dashed = (along % 9.0) < 3.0
            if line and (solid or dashed) and not o_on:
                mark = True
            dist = abs(o_off) - o_half
            if o_ex and dist > 0 and a < half - PARKING_WIDTH:
                if 0.5 <= dist < 0.5 + CROSSWALK_DEPTH and (a % 1.2) < 0.6:
                    mark = True
                if abs(dist - (0.5 + CROSSWALK_DEPTH + STOP_LINE_GAP)) < 0.2:
                    mark = True
        a_e, a_n = abs(off_e), abs(off_n)
        side = (ex_e and half_e <= a_e < half_e + SIDEWALK_WIDTH) or (
            ex_n and half_n <= a_n < half_n + SIDEWALK_WIDTH
        )
        # the noise only where the surface uses it (half the kernel's time)
        if road and mark:
            albedo_out[q] = 0.75
            class_out[q] = 3
        elif road:
            grain = _value_noise(px, py, 0.15, seed)
            patch = _value_noise(px, py, 2.0, seed + 1)
            albedo_out[q] = 0.16 + 0.10 * grain + 0.08 * patch
            class_out[q] = 2
        elif side:
            slab = (px % 1.5) < 0.04 or (py % 1.5) < 0.04
            if slab:
                albedo_out[q] = 0.30
            else:
                albedo_out[q] = 0.36 + 0.08 * _value_noise(px, py, 0.15, seed)
            class_out[q] = 1
        else:
            albedo_out[q] = 0.22 + 0.12 * _value_noise(px, py, 2.0, seed + 1)
            class_out[q] = 0
