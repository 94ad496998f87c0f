"""3D box IoU with the Waymo Open Dataset's semantics and floating-point operation order (numba).

Ported from waymo-research/waymo-open-dataset (src/waymo_open_dataset/), rule by rule:
- `metrics/iou.cc::ComputeIoU`: any length, width or height >= 1e6 gives 0.
- `metrics/iou.cc::ComputeIoU3d`: any length, width or height <= 1e-2 gives 0; the z extents
  `cz -/+ h * 0.5` must overlap as closed intervals; IoU = area * dz / (v1 + v2 - area * dz),
  0 if that union is <= 1e-6, clamped to [0, 1]. Box 1 is the prediction, box 2 the ground truth
  (`metrics/matcher.cc::Matcher::IoU`), which matters for the polygon code's rounding.
- `math/segment2d.h::Segment2d(center, heading, len)` and `math/box2d.cc::Box2d::GetCorners` /
  `GetCornersInVectorCounterClockwise`: the corner arithmetic, including the division by the
  cached length in `Segment2d::PerpUnit` (done as a multiplication by 1 / len, `math/vec2d.h`).
- `math/polygon2d.cc`: `MaybeHasIntersectionWith` (bounding boxes), O'Rourke's edge chasing in
  `ComputeIntersectionVertices` with `ExactIntersection` and `CrossMaybeExact` (exact sign via
  Rump-Ogita-Oishi `AccSum` over fma error terms when |cross| <= 2^-50), the empty result when
  the chase collects points but never closes (shared vertex or edge), containment by
  `PointInside`, and the fan area of `AreaInternal` (|2 * area| <= 1e-10 gives 0).

The op builds boxes from float32 tensors into double protos, so the caller passes float64
copies of float32 values; all arithmetic here is float64 like the C++ (no fma contraction:
the official `metrics_ops.so` contains no fused multiply-add instructions).
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

KMIN_BOX_DIM = 1e-2  # iou.cc kMinBoxDim
KMAX_BOX_DIM = 1e6  # iou.cc kMaxBoxDim
KIOU_EPS = 1e-6  # iou.cc kEpsilon
KPOLY_EPS = 1e-10  # polygon2d.h Polygon2d::kEpsilon
KCROSS_EXACT_EPS = 2.0**-50  # polygon2d.cc kCrossExactEpsilon
KACC_SUM = 2.0**-53  # polygon2d.cc AccSum kAccSum
DBL_MIN = np.finfo(np.float64).tiny

# The chase visits at most 2 * 8 edge pairs and appends at most 2 points per step.
MAX_INTER = 40


@intrinsic
def _fma(typingctx, a, b, c):
    """fma(a, b, c) in one rounding (LLVM's llvm.fma: a CPU instruction or libm's exact fma)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        f64 = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [f64, f64, f64])
        return builder.call(fn, args)

    return sig, codegen


@njit(cache=True)
def _acc_sum(p):
    """Faithfully rounded sum of the 16 float64 in `p` (polygon2d.cc AccSum; `p` is consumed)."""
    n = p.shape[0]
    while True:  # the C++ restarts by recursion when t == 0
        mu = abs(p[0])
        for i in range(n):
            mu = max(mu, abs(p[i]))
        if mu == 0.0:
            return 0.0
        ms = 32.0
        phi = KACC_SUM * ms
        factor = KACC_SUM * ms * ms
        sigma = ms * math.pow(2.0, float(int(math.ceil(math.log2(mu)))))
        t = 0.0
        while True:
            tau = 0.0
            sum_p = 0.0
            for i in range(n):
                q = (sigma + p[i]) - sigma
                tau += q
                p[i] -= q
                sum_p += p[i]
            tau1 = t + tau
            if abs(tau1) >= factor * sigma or sigma <= DBL_MIN:
                tau2 = tau - (tau1 - t)
                return tau1 + (tau2 + sum_p)
            t = tau1
            if t == 0.0:
                break
            sigma = phi * sigma


@njit(cache=True)
def _cross_maybe_exact(v0x, v0y, v1x, v1y, v2x, v2y, v3x, v3y):
    """(v1 - v0) x (v3 - v2) with an exact sign near 0 (polygon2d.cc CrossMaybeExact)."""
    if (v0x == v1x and v0y == v1y) or (v2x == v3x and v2y == v3y):
        return 0.0
    c = (v1x - v0x) * (v3y - v2y) - (v1y - v0y) * (v3x - v2x)
    if abs(c) > KCROSS_EXACT_EPS:
        return c
    term = np.empty(16)
    term[0] = v1x * v3y
    term[1] = -v0x * v3y
    term[2] = -v1x * v2y
    term[3] = v0x * v2y
    term[4] = -v1y * v3x
    term[5] = v0y * v3x
    term[6] = v1y * v2x
    term[7] = -v0y * v2x
    term[8] = _fma(v1x, v3y, -term[0])
    term[9] = _fma(-v0x, v3y, -term[1])
    term[10] = _fma(-v1x, v2y, -term[2])
    term[11] = _fma(v0x, v2y, -term[3])
    term[12] = _fma(-v1y, v3x, -term[4])
    term[13] = _fma(v0y, v3x, -term[5])
    term[14] = _fma(v1y, v2x, -term[6])
    term[15] = _fma(-v0y, v2x, -term[7])
    return _acc_sum(term)


@njit(cache=True)
def _colinear_point(p0x, p0y, p1x, p1y, qx, qy):
    """True if q lies in the bounding box of segment p0-p1 (ColinearSegmentPointIntersection)."""
    return min(p0x, p1x) <= qx <= max(p0x, p1x) and min(p0y, p1y) <= qy <= max(p0y, p1y)


@njit(cache=True)
def _exact_intersection(p0x, p0y, p1x, p1y, q0x, q0y, q1x, q1y, det):
    """Segment p0-p1 against q0-q1 (polygon2d.cc ExactIntersection) -> (found, x, y)."""
    if det == 0.0:
        if _cross_maybe_exact(p0x, p0y, p1x, p1y, p0x, p0y, q0x, q0y) != 0.0:
            return False, 0.0, 0.0
        if _colinear_point(q0x, q0y, q1x, q1y, p0x, p0y):
            return True, p0x, p0y
        if _colinear_point(q0x, q0y, q1x, q1y, p1x, p1y):
            return True, p1x, p1y
        if _colinear_point(p0x, p0y, p1x, p1y, q0x, q0y):
            return True, q0x, q0y
        if _colinear_point(p0x, p0y, p1x, p1y, q1x, q1y):
            return True, q1x, q1y
        return False, 0.0, 0.0
    detsign = math.copysign(1.0, det)
    adet = abs(det)
    eps = max(adet, 1.0) * KCROSS_EXACT_EPS
    t1 = _cross_maybe_exact(p0x, p0y, q0x, q0y, q1x, q1y, q0x, q0y)
    if t1 * detsign < 0.0 or t1 * detsign > adet + eps:
        return False, 0.0, 0.0
    if t1 * detsign > adet - eps:
        # Close to the segment end: recompute from the other end for full precision.
        rt1 = _cross_maybe_exact(p1x, p1y, q1x, q1y, q0x, q0y, q1x, q1y)
        if rt1 * detsign < 0.0:
            return False, 0.0, 0.0
    t2 = _cross_maybe_exact(p0x, p0y, p1x, p1y, p0x, p0y, q0x, q0y)
    if t2 * detsign < 0.0 or t2 * detsign > adet + eps:
        return False, 0.0, 0.0
    if t2 * detsign > adet - eps:
        rt2 = _cross_maybe_exact(p1x, p1y, p0x, p0y, p1x, p1y, q1x, q1y)
        if rt2 * detsign < 0.0:
            return False, 0.0, 0.0
    s = t1 / det
    # math_util.h BoundToRange(0, 1, s) = Max(0, Min(1, s))
    s = 1.0 if 1.0 < s else s
    s = 0.0 if 0.0 > s else s
    return True, (p1x - p0x) * s + p0x, (p1y - p0y) * s + p0y


@njit(cache=True)
def box_corners(boxes):
    """(N, 7) float64 boxes -> (N, 4, 2) counter-clockwise corners as `Polygon2d(Box2d)` makes."""
    n = boxes.shape[0]
    out = np.empty((n, 4, 2))
    for i in range(n):
        cx = boxes[i, 0]
        cy = boxes[i, 1]
        length = boxes[i, 3]
        width = boxes[i, 4]
        heading = boxes[i, 6]
        # Segment2d(center, heading, len): offset = unit(heading) * (len / 2)
        half = length / 2.0
        ox = math.cos(heading) * half
        oy = math.sin(heading) * half
        sx = cx - ox
        sy = cy - oy
        ex = cx + ox
        ey = cy + oy
        # Box2d::GetCorners: w2 = PerpUnit() * (width / 2), PerpUnit = (end - start).Perp() / len
        if length == 0.0:
            w2x = 0.0
            w2y = 0.0
        else:
            inv = 1.0 / length
            hw = width / 2.0
            w2x = (-(ey - sy) * inv) * hw
            w2y = ((ex - sx) * inv) * hw
        # GetCornersInVectorCounterClockwise: corners 0, 3, 2, 1 of GetCorners
        out[i, 0, 0] = sx + w2x
        out[i, 0, 1] = sy + w2y
        out[i, 1, 0] = sx - w2x
        out[i, 1, 1] = sy - w2y
        out[i, 2, 0] = ex - w2x
        out[i, 2, 1] = ey - w2y
        out[i, 3, 0] = ex + w2x
        out[i, 3, 1] = ey + w2y
    return out


@njit(cache=True, inline="always")
def _point_inside(poly, bb, b, px, py):
    """Polygon2d::PointInside for the 4-point convex polygon poly[b] (boundary is inside)."""
    if px < bb[b, 0] or py < bb[b, 1] or px > bb[b, 2] or py > bb[b, 3]:
        return False
    for ii in range(3):
        sx = poly[b, ii + 1, 0] - poly[b, ii, 0]
        sy = poly[b, ii + 1, 1] - poly[b, ii, 1]
        if sx * (py - poly[b, ii, 1]) - sy * (px - poly[b, ii, 0]) < 0.0:
            return False
    sx = poly[b, 0, 0] - poly[b, 3, 0]
    sy = poly[b, 0, 1] - poly[b, 3, 1]
    if sx * (py - poly[b, 3, 1]) - sy * (px - poly[b, 3, 0]) < 0.0:
        return False
    return True


@njit(cache=True)
def _area(pts, n):
    """polygon2d.cc AreaInternal: fan of cross products around pts[0] (pts (>=n, 2))."""
    area = 0.0
    x0 = pts[0, 0]
    y0 = pts[0, 1]
    for i in range(1, n - 1):
        area += (pts[i, 0] - x0) * (pts[i + 1, 1] - y0) - (pts[i, 1] - y0) * (pts[i + 1, 0] - x0)
    if abs(area) <= KPOLY_EPS:
        area = 0.0
    return area * 0.5


@njit(cache=True)
def _box_area(poly, b):
    """AreaInternal of the 4-point polygon poly[b]."""
    area = 0.0
    x0 = poly[b, 0, 0]
    y0 = poly[b, 0, 1]
    for i in range(1, 3):
        area += (poly[b, i, 0] - x0) * (poly[b, i + 1, 1] - y0) - (poly[b, i, 1] - y0) * (
            poly[b, i + 1, 0] - x0
        )
    if abs(area) <= KPOLY_EPS:
        area = 0.0
    return area * 0.5


@njit(cache=True, inline="always")
def _append(buf, cnt, x, y):
    """append_convex_point: skip a point equal to the first or the last one collected."""
    if cnt == 0 or (
        not (x == buf[0, 0] and y == buf[0, 1])
        and not (x == buf[cnt - 1, 0] and y == buf[cnt - 1, 1])
    ):
        buf[cnt, 0] = x
        buf[cnt, 1] = y
        return cnt + 1
    return cnt


@njit(cache=True)
def intersection_area(pp, pbb, a, qq, qbb, b, buf):
    """Area of polygons pp[a] and qq[b] as Polygon2d::ComputeIntersectionArea(p, q) computes it.

    pp, qq: (N, 4, 2) float64 CCW corners; pbb, qbb: (N, 4) float64 [xmin, ymin, xmax, ymax];
    buf (MAX_INTER, 2) float64 is scratch.
    """
    if (
        pbb[a, 0] > qbb[b, 2]
        or qbb[b, 0] > pbb[a, 2]
        or pbb[a, 1] > qbb[b, 3]
        or qbb[b, 1] > pbb[a, 3]
    ):
        return 0.0
    total = 8
    p_inside = False
    q_inside = False
    cnt = 0
    p_next = 1
    q_next = 1
    p0x = pp[a, 0, 0]
    p0y = pp[a, 0, 1]
    p1x = pp[a, 1, 0]
    p1y = pp[a, 1, 1]
    q0x = qq[b, 0, 0]
    q0y = qq[b, 0, 1]
    q1x = qq[b, 1, 0]
    q1y = qq[b, 1, 1]
    i = 0
    while i < total * 2:
        det = _cross_maybe_exact(p0x, p0y, p1x, p1y, q1x, q1y, q0x, q0y)
        found, ix, iy = _exact_intersection(p0x, p0y, p1x, p1y, q0x, q0y, q1x, q1y, det)
        if found:
            if cnt > 2 and ix == buf[0, 0] and iy == buf[0, 1]:
                return _area(buf, cnt)
            if cnt == 0:
                # From the first intersection, total + 1 more steps close the loop.
                i = total - 1
            cnt = _append(buf, cnt, ix, iy)
            if _cross_maybe_exact(q1x, q1y, q0x, q0y, p1x, p1y, q0x, q0y) >= 0.0:
                p_inside = True
                q_inside = False
            else:
                p_inside = False
                q_inside = True
        if det >= 0.0:
            advance_p = _cross_maybe_exact(q1x, q1y, q0x, q0y, p1x, p1y, q0x, q0y) < 0.0
        else:
            advance_p = _cross_maybe_exact(p1x, p1y, p0x, p0y, q1x, q1y, p0x, p0y) >= 0.0
        if advance_p:
            if p_inside:
                cnt = _append(buf, cnt, p1x, p1y)
            p0x = p1x
            p0y = p1y
            p_next = 0 if p_next == 3 else p_next + 1
            p1x = pp[a, p_next, 0]
            p1y = pp[a, p_next, 1]
        else:
            if q_inside:
                cnt = _append(buf, cnt, q1x, q1y)
            q0x = q1x
            q0y = q1y
            q_next = 0 if q_next == 3 else q_next + 1
            q1x = qq[b, q_next, 0]
            q1y = qq[b, q_next, 1]
        i += 1
    if cnt > 0:
        # The chase collected points but never closed: a shared vertex or edge only.
        return 0.0
    p_in_q = True
    for k in range(4):
        if not _point_inside(qq, qbb, b, pp[a, k, 0], pp[a, k, 1]):
            p_in_q = False
            break
    if p_in_q:
        return _box_area(pp, a)
    q_in_p = True
    for k in range(4):
        if not _point_inside(pp, pbb, a, qq[b, k, 0], qq[b, k, 1]):
            q_in_p = False
            break
    if q_in_p:
        return _box_area(qq, b)
    return 0.0


@njit(cache=True)
def corner_bboxes(corners):
    """(N, 4, 2) corners -> (N, 4) [xmin, ymin, xmax, ymax] (Polygon2d::AxisAlignedBoundingBox)."""
    n = corners.shape[0]
    out = np.empty((n, 4))
    for i in range(n):
        out[i, 0] = corners[i, 0, 0]
        out[i, 1] = corners[i, 0, 1]
        out[i, 2] = corners[i, 0, 0]
        out[i, 3] = corners[i, 0, 1]
        for k in range(1, 4):
            out[i, 0] = min(out[i, 0], corners[i, k, 0])
            out[i, 1] = min(out[i, 1], corners[i, k, 1])
            out[i, 2] = max(out[i, 2], corners[i, k, 0])
            out[i, 3] = max(out[i, 3], corners[i, k, 1])
    return out


@njit(cache=True)
def iou3d_pair(b1, c1, bb1, i, b2, c2, bb2, j, buf):
    """3D IoU (float64) of box b1[i] (prediction) and b2[j] (ground truth) as iou.cc computes it.

    b1, b2: (N, 7) float64 boxes; c1, c2: (N, 4, 2) corners; bb1, bb2: (N, 4) corner bounding
    boxes (indices instead of row views: views cost reference counting in the inner loop).
    """
    l1 = b1[i, 3]
    w1 = b1[i, 4]
    h1 = b1[i, 5]
    l2 = b2[j, 3]
    w2 = b2[j, 4]
    h2 = b2[j, 5]
    if (
        l1 >= KMAX_BOX_DIM
        or w1 >= KMAX_BOX_DIM
        or h1 >= KMAX_BOX_DIM
        or l2 >= KMAX_BOX_DIM
        or w2 >= KMAX_BOX_DIM
        or h2 >= KMAX_BOX_DIM
    ):
        return 0.0
    if (
        l1 <= KMIN_BOX_DIM
        or w1 <= KMIN_BOX_DIM
        or h1 <= KMIN_BOX_DIM
        or l2 <= KMIN_BOX_DIM
        or w2 <= KMIN_BOX_DIM
        or h2 <= KMIN_BOX_DIM
    ):
        return 0.0
    zmin = max(b1[i, 2] - h1 * 0.5, b2[j, 2] - h2 * 0.5)
    zmax = min(b1[i, 2] + h1 * 0.5, b2[j, 2] + h2 * 0.5)
    if not zmin <= zmax:
        return 0.0
    inter_vol = intersection_area(c1, bb1, i, c2, bb2, j, buf) * (zmax - zmin)
    union = l1 * w1 * h1 + l2 * w2 * h2 - inter_vol
    if union <= KIOU_EPS:
        return 0.0
    iou = inter_vol / union
    iou = 1.0 if 1.0 < iou else iou
    return 0.0 if iou < 0.0 else iou


@njit(cache=True)
def box_prefilter(boxes, corners):
    """(N, 7) boxes, (N, 4, 2) corners -> (N, 7) [xmin, ymin, xmax, ymax, zmin, zmax, ok].

    ok = 1 where every dimension is in (1e-2, 1e6); a pair can only have a non-zero IoU if both
    are ok, their z ranges overlap and their corner bounding boxes overlap: the same early exits
    as `iou3d_pair`, evaluated in the caller's loop because a call costs more than the test.
    """
    n = boxes.shape[0]
    bb = corner_bboxes(corners)
    out = np.empty((n, 7))
    for i in range(n):
        out[i, :4] = bb[i]
        out[i, 4] = boxes[i, 2] - boxes[i, 5] * 0.5
        out[i, 5] = boxes[i, 2] + boxes[i, 5] * 0.5
        ok = True
        for d in range(3, 6):
            if not (KMIN_BOX_DIM < boxes[i, d] < KMAX_BOX_DIM):
                ok = False
        out[i, 6] = 1.0 if ok else 0.0
    return out


@njit(cache=True, inline="always")
def may_overlap(fa, i, fb, j):
    """True unless the prefilter rows fa[i], fb[j] prove a zero IoU."""
    return (
        fa[i, 6] != 0.0
        and fb[j, 6] != 0.0
        and max(fa[i, 4], fb[j, 4]) <= min(fa[i, 5], fb[j, 5])
        and not (
            fa[i, 0] > fb[j, 2] or fb[j, 0] > fa[i, 2] or fa[i, 1] > fb[j, 3] or fb[j, 1] > fa[i, 3]
        )
    )


@njit(cache=True)
def iou3d_matrix(boxes_a, boxes_b):
    """(N, 7), (M, 7) float64 -> (N, M) float64 official IoU with a = prediction, b = GT."""
    ca = box_corners(boxes_a)
    cb = box_corners(boxes_b)
    ba = corner_bboxes(ca)
    bb = corner_bboxes(cb)
    fa = box_prefilter(boxes_a, ca)
    fb = box_prefilter(boxes_b, cb)
    out = np.zeros((boxes_a.shape[0], boxes_b.shape[0]))
    buf = np.empty((MAX_INTER, 2))
    for i in range(boxes_a.shape[0]):
        for j in range(boxes_b.shape[0]):
            if may_overlap(fa, i, fb, j):
                out[i, j] = iou3d_pair(boxes_a, ca, ba, i, boxes_b, cb, bb, j, buf)
    return out
