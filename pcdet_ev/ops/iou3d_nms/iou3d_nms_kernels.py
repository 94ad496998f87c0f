"""numba kernels for rotated BEV / 3D IoU and greedy NMS.

All kernels take C-contiguous `(N, 7) float64` boxes `[x, y, z, dx, dy, dz, heading]`; the
wrappers in `iou3d_nms_utils` validate, slice and cast before calling, so each kernel has one
type specialisation. Semantics are documented in `iou3d_nms_utils`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Boxes whose footprint (volume) is at or below these are degenerate and get IoU 0. They are far
# below any physical object (a 1e-10 m square), so tiny but real boxes (1 mm) keep exact IoUs.
AREA_EPS = 1e-20
VOLUME_EPS = 1e-30

# Per-box geometry columns, computed once per call.
_CX, _CY, _COS, _SIN, _HX, _HY, _RAD, _AREA, _Z, _HZ, _VOL = range(11)
_GEO_COLS = 11

# Clipping a quad by 4 half-planes: each clip outputs at most 2 vertices per input vertex, so
# 4 * 2**4 bounds the polygon even when rounding makes it slightly non-convex.
_MAX_VERTS = 64

MODE_OVERLAP = 0
MODE_IOU_BEV = 1
MODE_IOU_3D = 2


@njit(cache=True)
def box_geometry(boxes):
    """(N, 7) float64 boxes -> (N, 11) float64 geometry; area / volume 0 marks a degenerate box."""
    n = boxes.shape[0]
    geo = np.zeros((n, _GEO_COLS))
    for i in range(n):
        dx = boxes[i, 3]
        dy = boxes[i, 4]
        dz = boxes[i, 5]
        geo[i, _CX] = boxes[i, 0]
        geo[i, _CY] = boxes[i, 1]
        geo[i, _COS] = np.cos(boxes[i, 6])
        geo[i, _SIN] = np.sin(boxes[i, 6])
        geo[i, _Z] = boxes[i, 2]
        if dx > 0.0 and dy > 0.0 and dx * dy > AREA_EPS:
            geo[i, _HX] = 0.5 * dx
            geo[i, _HY] = 0.5 * dy
            geo[i, _RAD] = 0.5 * np.sqrt(dx * dx + dy * dy)
            geo[i, _AREA] = dx * dy
            if dz > 0.0 and dx * dy * dz > VOLUME_EPS:
                geo[i, _HZ] = 0.5 * dz
                geo[i, _VOL] = dx * dy * dz
    return geo


@njit(cache=True)
def _clip(in_u, in_v, n, out_u, out_v, axis, sign, h):
    """Clips polygon (in_u, in_v)[:n] to the half-plane sign * coord[axis] <= h; returns count."""
    m = 0
    for k in range(n):
        k2 = k + 1 if k + 1 < n else 0
        pu = in_u[k]
        pv = in_v[k]
        qu = in_u[k2]
        qv = in_v[k2]
        if axis == 0:
            dp = sign * pu - h
            dq = sign * qu - h
        else:
            dp = sign * pv - h
            dq = sign * qv - h
        p_in = dp <= 0.0
        if p_in:
            out_u[m] = pu
            out_v[m] = pv
            m += 1
        if p_in != (dq <= 0.0):
            # One end strictly outside, so dp != dq and t lies in [0, 1].
            t = dp / (dp - dq)
            iu = pu + t * (qu - pu)
            iv = pv + t * (qv - pv)
            # Snap the clipped coordinate onto the boundary so it does not drift by rounding.
            if axis == 0:
                iu = sign * h
            else:
                iv = sign * h
            out_u[m] = iu
            out_v[m] = iv
            m += 1
    return m


@njit(cache=True)
def may_overlap(ga, i, gb, j):
    """False when boxes ga[i], gb[j] cannot overlap: degenerate, or centres farther apart than the
    sum of the half-diagonals (exact, no false negatives)."""
    if ga[i, _AREA] <= 0.0 or gb[j, _AREA] <= 0.0:
        return False
    ddx = gb[j, _CX] - ga[i, _CX]
    ddy = gb[j, _CY] - ga[i, _CY]
    rr = ga[i, _RAD] + gb[j, _RAD]
    return ddx * ddx + ddy * ddy <= rr * rr


@njit(cache=True)
def bev_intersection(ga, i, gb, j, pu, pv, qu, qv):
    """Rotated BEV intersection area of boxes ga[i], gb[j] that passed `may_overlap`.

    pu, pv, qu, qv are (_MAX_VERTS,) float64 scratch. The reject test lives in its own function,
    called first by the loops: with this body inlined in the same loop it ran ~40x slower.
    """
    # Everything happens in box a's frame (centre at the origin, axes along its heading): far-away
    # boxes lose no precision and box a becomes the axis-aligned rectangle |u| <= hx, |v| <= hy.
    ddx = gb[j, _CX] - ga[i, _CX]
    ddy = gb[j, _CY] - ga[i, _CY]
    ca = ga[i, _COS]
    sa = ga[i, _SIN]
    tu = ca * ddx + sa * ddy
    tv = ca * ddy - sa * ddx
    # cos / sin of the relative heading (b - a): exactly 1 / 0 for equal headings.
    c = gb[j, _COS] * ca + gb[j, _SIN] * sa
    s = gb[j, _SIN] * ca - gb[j, _COS] * sa
    hxb = gb[j, _HX]
    hyb = gb[j, _HY]
    eu = c * hxb
    ev = s * hxb
    fu = -s * hyb
    fv = c * hyb
    # Box b's corners, counter-clockwise.
    pu[0] = tu + eu + fu
    pv[0] = tv + ev + fv
    pu[1] = tu - eu + fu
    pv[1] = tv - ev + fv
    pu[2] = tu - eu - fu
    pv[2] = tv - ev - fv
    pu[3] = tu + eu - fu
    pv[3] = tv + ev - fv
    hxa = ga[i, _HX]
    hya = ga[i, _HY]
    n = _clip(pu, pv, 4, qu, qv, 0, 1.0, hxa)
    if n == 0:
        return 0.0
    n = _clip(qu, qv, n, pu, pv, 0, -1.0, hxa)
    if n == 0:
        return 0.0
    n = _clip(pu, pv, n, qu, qv, 1, 1.0, hya)
    if n == 0:
        return 0.0
    n = _clip(qu, qv, n, pu, pv, 1, -1.0, hya)
    if n < 3:
        return 0.0
    twice = 0.0
    for k in range(n):
        k2 = k + 1 if k + 1 < n else 0
        twice += pu[k] * pv[k2] - pu[k2] * pv[k]
    area = 0.5 * abs(twice)
    return min(area, ga[i, _AREA], gb[j, _AREA])


@njit(cache=True)
def iou_from_intersection(inter, area_a, area_b):
    """IoU in [0, 1]; both areas exceed AREA_EPS whenever inter > 0, so union > 0."""
    if inter <= 0.0:
        return 0.0
    return min(inter / (area_a + area_b - inter), 1.0)


@njit(cache=True)
def iou_normal_pair(ga, i, gb, j):
    """Axis-aligned BEV IoU (x +- dx/2, y +- dy/2, heading ignored) of ga[i], gb[j] that passed
    `may_overlap` (its radius test holds for any heading, so it is exact here too)."""
    du = gb[j, _CX] - ga[i, _CX]
    dv = gb[j, _CY] - ga[i, _CY]
    w = min(ga[i, _HX], du + gb[j, _HX]) - max(-ga[i, _HX], du - gb[j, _HX])
    h = min(ga[i, _HY], dv + gb[j, _HY]) - max(-ga[i, _HY], dv - gb[j, _HY])
    if w <= 0.0 or h <= 0.0:
        return 0.0
    inter = min(w * h, ga[i, _AREA], gb[j, _AREA])
    return iou_from_intersection(inter, ga[i, _AREA], gb[j, _AREA])


# Single-threaded on purpose: a parallel numba kernel starts numba's OpenMP pool, which resets
# the thread count torch was given (set_num_threads(1) became 2) and then spins against torch's
# own pool; training and evaluation steps that call it ran 5-15x slower (see ops/sparse/rulebook).
@njit(cache=True)
def pairwise_kernel(boxes_a, boxes_b, mode):
    """(N, 7), (M, 7) float64 -> (N, M) float64 overlap area, BEV IoU or 3D IoU (see MODE_*)."""
    ga = box_geometry(boxes_a)
    gb = box_geometry(boxes_b)
    n = ga.shape[0]
    m = gb.shape[0]
    out = np.zeros((n, m))
    for i in range(n):
        if ga[i, _AREA] <= 0.0 or (mode == MODE_IOU_3D and ga[i, _VOL] <= 0.0):
            continue
        pu = np.empty(_MAX_VERTS)
        pv = np.empty(_MAX_VERTS)
        qu = np.empty(_MAX_VERTS)
        qv = np.empty(_MAX_VERTS)
        for j in range(m):
            if not may_overlap(ga, i, gb, j):
                continue
            hz = 0.0
            if mode == MODE_IOU_3D:
                if gb[j, _VOL] <= 0.0:
                    continue
                dz = gb[j, _Z] - ga[i, _Z]
                hz = min(ga[i, _HZ], dz + gb[j, _HZ]) - max(-ga[i, _HZ], dz - gb[j, _HZ])
                if hz <= 0.0:
                    continue
            inter = bev_intersection(ga, i, gb, j, pu, pv, qu, qv)
            if mode == MODE_OVERLAP:
                out[i, j] = inter
            elif mode == MODE_IOU_BEV:
                out[i, j] = iou_from_intersection(inter, ga[i, _AREA], gb[j, _AREA])
            else:
                inter3 = min(inter * hz, ga[i, _VOL], gb[j, _VOL])
                out[i, j] = iou_from_intersection(inter3, ga[i, _VOL], gb[j, _VOL])
    return out


@njit(cache=True)
def nms_kernel(boxes, thresh, max_keep, rotated):
    """Greedy NMS over (N, 7) float64 boxes already in score order -> kept positions (K,) int64.

    Suppresses a later box when its BEV IoU with a kept box is > thresh; stops after `max_keep`
    kept boxes (-1: no limit). rotated=False uses the axis-aligned IoU. The rotated IoU is the
    same sequence of float64 operations as pairwise_kernel's MODE_IOU_BEV, kept box as `a`.
    """
    n = boxes.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    g = box_geometry(boxes)
    # Candidates of a kept box lie within (its radius + the largest radius) along the axis with
    # the larger spread; a sorted copy of that coordinate turns the scan of all later boxes into
    # a window. Which boxes a kept box suppresses does not depend on the visiting order.
    span_x = g[:, _CX].max() - g[:, _CX].min()
    span_y = g[:, _CY].max() - g[:, _CY].min()
    coord = np.ascontiguousarray(g[:, _CX] if span_x >= span_y else g[:, _CY])
    by_coord = np.argsort(coord, kind="mergesort")
    coord_sorted = coord[by_coord]
    rad_max = g[:, _RAD].max()
    suppressed = np.zeros(n, dtype=np.bool_)
    keep = np.empty(n, dtype=np.int64)
    pu = np.empty(_MAX_VERTS)
    pv = np.empty(_MAX_VERTS)
    qu = np.empty(_MAX_VERTS)
    qv = np.empty(_MAX_VERTS)
    k = 0
    for i in range(n):
        if suppressed[i]:
            continue
        keep[k] = i
        k += 1
        if k == max_keep:
            break
        if g[i, _AREA] <= 0.0:
            continue
        # Padded so that rounding in the window bounds can never drop a true candidate.
        reach = (g[i, _RAD] + rad_max) * (1.0 + 1e-9) + 1e-9
        lo = np.searchsorted(coord_sorted, coord[i] - reach)
        hi = np.searchsorted(coord_sorted, coord[i] + reach, side="right")
        for t in range(lo, hi):
            j = by_coord[t]
            if j <= i or suppressed[j] or not may_overlap(g, i, g, j):
                continue
            if rotated:
                inter = bev_intersection(g, i, g, j, pu, pv, qu, qv)
                iou = iou_from_intersection(inter, g[i, _AREA], g[j, _AREA])
            else:
                iou = iou_normal_pair(g, i, g, j)
            if iou > thresh:
                suppressed[j] = True
    return keep[:k]
