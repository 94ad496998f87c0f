"""Rotated IoU / NMS kernels vs. a shapely reference written here (corners computed apart)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pcdet_ev.ops import iou3d_nms
from pcdet_ev.ops.iou3d_nms import iou3d_nms_utils

SQRT2 = math.sqrt(2.0)


# ----------------------------------------------------------------------------- reference
def ref_corners(box) -> np.ndarray:
    """BEV corners (4, 2): half-extents along the heading axis and its left normal."""
    x, y, _, dx, dy, _, heading = (float(v) for v in box[:7])
    ax = np.array([math.cos(heading), math.sin(heading)])  # unit vector along dx
    ay = np.array([-math.sin(heading), math.cos(heading)])  # unit vector along dy
    c = np.array([x, y])
    return np.stack(
        [
            c + ax * dx / 2 + ay * dy / 2,
            c - ax * dx / 2 + ay * dy / 2,
            c - ax * dx / 2 - ay * dy / 2,
            c + ax * dx / 2 - ay * dy / 2,
        ]
    )


def ref_overlap(a, b) -> float:
    if a[3] <= 0 or a[4] <= 0 or b[3] <= 0 or b[4] <= 0:
        return 0.0
    pa = shapely.Polygon(ref_corners(a))
    pb = shapely.Polygon(ref_corners(b))
    return float(pa.intersection(pb).area)


def ref_iou_bev(a, b) -> float:
    inter = ref_overlap(a, b)
    if inter <= 0:
        return 0.0
    return inter / (a[3] * a[4] + b[3] * b[4] - inter)


def ref_iou3d(a, b) -> float:
    if a[5] <= 0 or b[5] <= 0:
        return 0.0
    h = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
    inter = ref_overlap(a, b) * h
    if inter <= 0:
        return 0.0
    return inter / (a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter)


def ref_matrix(fn, boxes_a, boxes_b) -> np.ndarray:
    return np.array([[fn(a, b) for b in boxes_b] for a in boxes_a]).reshape(
        len(boxes_a), len(boxes_b)
    )


def ref_iou_matrix_fast(boxes) -> np.ndarray:
    """Same as ref_matrix(ref_iou_bev, boxes, boxes), with shapely's vectorised intersection."""
    polys = np.array([shapely.Polygon(ref_corners(b)) for b in boxes])
    inter = shapely.area(shapely.intersection(polys[:, None], polys[None, :]))
    areas = boxes[:, 3] * boxes[:, 4]
    return inter / (areas[:, None] + areas[None, :] - inter)


def ref_iou_axis_aligned(a, b) -> float:
    w = min(a[0] + a[3] / 2, b[0] + b[3] / 2) - max(a[0] - a[3] / 2, b[0] - b[3] / 2)
    h = min(a[1] + a[4] / 2, b[1] + b[4] / 2) - max(a[1] - a[4] / 2, b[1] - b[4] / 2)
    if w <= 0 or h <= 0:
        return 0.0
    return w * h / (a[3] * a[4] + b[3] * b[4] - w * h)


def ref_greedy_nms(iou, scores, thresh, pre_maxsize=None, post_max_size=None) -> list:
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    if pre_maxsize is not None:
        order = order[:pre_maxsize]
    keep, removed = [], set()
    for pos, i in enumerate(order):
        if i in removed:
            continue
        keep.append(i)
        for j in order[pos + 1 :]:
            if iou[i, j] > thresh:
                removed.add(j)
    if post_max_size is not None:
        keep = keep[:post_max_size]
    return keep


# ----------------------------------------------------------------------------- data
def random_boxes(rng, n, spread=20.0) -> np.ndarray:
    b = np.empty((n, 7))
    b[:, 0:2] = rng.uniform(-spread, spread, (n, 2))
    b[:, 2] = rng.uniform(-1, 1, n)
    b[:, 3:5] = rng.uniform(0.3, 5.0, (n, 2))
    b[:, 5] = rng.uniform(0.5, 3.0, n)
    b[:, 6] = rng.uniform(-math.pi, math.pi, n)
    return b


def random_pairs(rng, n):
    """Pairs with mixed overlaps: b's centre offset from a's by 0 to ~6 m."""
    a = random_boxes(rng, n)
    b = random_boxes(rng, n)
    scale = rng.choice([0.0, 0.3, 1.0, 2.5, 6.0], n)
    b[:, 0:3] = a[:, 0:3] + rng.uniform(-1, 1, (n, 3)) * scale[:, None]
    return a, b


def clustered_boxes(rng, n_objects, per_object, extent=(40.0, 40.0)) -> np.ndarray:
    objs = random_boxes(rng, n_objects)
    objs[:, 0] = rng.uniform(0, extent[0], n_objects)
    objs[:, 1] = rng.uniform(0, extent[1], n_objects)
    b = np.repeat(objs, per_object, axis=0)
    b[:, 0:2] += rng.uniform(-0.3, 0.3, (len(b), 2))
    b[:, 3:5] *= rng.uniform(0.9, 1.1, (len(b), 2))
    b[:, 6] += rng.uniform(-0.2, 0.2, len(b))
    return b[rng.permutation(len(b))]


def box(x=0.0, y=0.0, z=0.0, dx=2.0, dy=2.0, dz=2.0, h=0.0):
    return [x, y, z, dx, dy, dz, h]


def pair_iou(a, b, fn=iou3d_nms_utils.boxes_iou_bev) -> float:
    return float(fn(np.array([a], dtype=np.float64), np.array([b], dtype=np.float64))[0, 0])


# ----------------------------------------------------------------------------- IoU vs reference
def test_random_pairs_match_shapely():
    rng = np.random.default_rng(0)
    a, b = random_pairs(rng, 400)
    bev = np.diag(iou3d_nms_utils.boxes_iou_bev(a, b))
    overlap = np.diag(iou3d_nms_utils.boxes_overlap_bev(a, b))
    iou3 = np.diag(iou3d_nms_utils.boxes_iou3d(a, b))
    ref_bev = np.array([ref_iou_bev(p, q) for p, q in zip(a, b)])
    ref_ov = np.array([ref_overlap(p, q) for p, q in zip(a, b)])
    ref_3 = np.array([ref_iou3d(p, q) for p, q in zip(a, b)])
    # The data must actually exercise partial overlaps, not only 0 or 1.
    assert 100 < np.sum((ref_bev > 0.01) & (ref_bev < 0.99)) and np.sum(ref_bev == 0) > 50
    np.testing.assert_allclose(bev, ref_bev, atol=1e-5, rtol=0)
    np.testing.assert_allclose(overlap, ref_ov, atol=1e-5, rtol=0)
    np.testing.assert_allclose(iou3, ref_3, atol=1e-5, rtol=0)


def test_full_matrix_matches_shapely():
    rng = np.random.default_rng(1)
    a = random_boxes(rng, 30, spread=4.0)
    b = random_boxes(rng, 25, spread=4.0)
    np.testing.assert_allclose(
        iou3d_nms_utils.boxes_iou_bev(a, b), ref_matrix(ref_iou_bev, a, b), atol=1e-5, rtol=0
    )
    np.testing.assert_allclose(
        iou3d_nms_utils.boxes_iou3d(a, b), ref_matrix(ref_iou3d, a, b), atol=1e-5, rtol=0
    )


# ----------------------------------------------------------------------------- edge cases
def test_identical_boxes_give_exactly_one():
    rng = np.random.default_rng(2)
    boxes = random_boxes(rng, 50, spread=70.0)
    for fn in (iou3d_nms_utils.boxes_iou_bev, iou3d_nms_utils.boxes_iou3d):
        np.testing.assert_allclose(np.diag(fn(boxes, boxes)), 1.0, atol=1e-12, rtol=0)


def test_square_vs_its_90_degree_rotation():
    assert pair_iou(box(h=0.3), box(h=0.3 + math.pi / 2)) == pytest.approx(1.0, abs=1e-12)
    assert pair_iou(box(dx=3, dy=3, h=0), box(dx=3, dy=3, h=-math.pi / 2)) == pytest.approx(1.0)
    # A non-square rectangle rotated by 90 degrees is a cross: inter = 1 x 1, union = 2 + 2 - 1.
    assert pair_iou(box(dx=2, dy=1), box(dx=2, dy=1, h=math.pi / 2)) == pytest.approx(1 / 3)


def test_heading_plus_pi_equals_minus_pi():
    a, b = box(x=5, dx=4, dy=1.5, h=math.pi), box(x=5, dx=4, dy=1.5, h=-math.pi)
    assert pair_iou(a, b) == pytest.approx(1.0, abs=1e-12)
    assert pair_iou(a, b, iou3d_nms_utils.boxes_iou3d) == pytest.approx(1.0, abs=1e-12)


def test_containment_gives_area_ratio():
    big = box(x=10, y=-3, dx=6, dy=4, h=0.4)
    small = box(x=10.2, y=-3.1, dx=1, dy=0.5, h=1.3)
    assert pair_iou(big, small) == pytest.approx(0.5 / 24, abs=1e-12)
    assert pair_iou(small, big) == pytest.approx(0.5 / 24, abs=1e-12)
    ov = iou3d_nms_utils.boxes_overlap_bev(np.array([big]), np.array([small]))[0, 0]
    assert ov == pytest.approx(0.5, abs=1e-12)
    # 3D: small box also inside in z.
    big3, small3 = box(dz=4), box(dx=1, dy=1, dz=1, h=0.7)
    expected = 1.0 / 16.0
    assert pair_iou(big3, small3, iou3d_nms_utils.boxes_iou3d) == pytest.approx(expected)


@pytest.mark.parametrize(
    "a,b",
    [
        (box(), box(x=2.0)),  # shared edge
        (box(), box(y=-2.0)),
        (box(), box(x=2.0, y=2.0)),  # shared corner
        (box(), box(x=2.0, y=-2.0)),
        (box(), box(x=1.0 + SQRT2, h=math.pi / 4)),  # a diamond's tip on an edge
        (box(), box(x=100.0)),  # far apart
    ],
)
def test_touching_and_far_apart_give_zero(a, b):
    assert pair_iou(a, b) == pytest.approx(0.0, abs=1e-12)
    assert pair_iou(b, a) == pytest.approx(0.0, abs=1e-12)
    assert pair_iou(a, b, iou3d_nms_utils.boxes_iou3d) == pytest.approx(0.0, abs=1e-12)


def test_rotated_boxes_sharing_an_edge_give_zero():
    h = 0.7
    a = box(x=3, y=4, dx=4, dy=1.5, h=h)
    b = box(x=3 + 4 * math.cos(h), y=4 + 4 * math.sin(h), dx=4, dy=1.5, h=h)
    assert pair_iou(a, b) == pytest.approx(0.0, abs=1e-9)


def test_touching_in_z_gives_zero_3d_but_not_bev():
    a, b = box(z=0, dz=2), box(z=2, dz=2)
    assert pair_iou(a, b, iou3d_nms_utils.boxes_iou3d) == 0.0
    assert pair_iou(a, b) == pytest.approx(1.0)


def test_45_degree_square_closed_form():
    a, b = box(x=7, y=-2), box(x=7, y=-2, h=math.pi / 4)
    ov = iou3d_nms_utils.boxes_overlap_bev(np.array([a]), np.array([b]))[0, 0]
    inter = 8 * (SQRT2 - 1)
    assert ov == pytest.approx(inter, abs=1e-12)
    assert pair_iou(a, b) == pytest.approx(inter / (8 - inter), abs=1e-12)


def test_far_from_origin_keeps_precision():
    a, b = box(dx=4, dy=2, h=0.3), box(x=0.7, y=0.4, dx=3, dy=2.5, h=1.1)
    shift = np.array([1e5, -1e5, 0, 0, 0, 0, 0])
    near = pair_iou(a, b)
    far = pair_iou(list(np.array(a) + shift), list(np.array(b) + shift))
    assert 0.1 < near < 0.9
    assert far == pytest.approx(near, abs=1e-9)


def test_tiny_boxes():
    mm = 1e-3
    a = box(x=70.0, y=-30.0, dx=mm, dy=mm, dz=mm, h=0.5)
    assert pair_iou(a, a) == pytest.approx(1.0, abs=1e-12)
    assert pair_iou(a, a, iou3d_nms_utils.boxes_iou3d) == pytest.approx(1.0, abs=1e-12)
    shifted = list(a)
    shifted[0] += 0.5 * mm * math.cos(0.5)
    shifted[1] += 0.5 * mm * math.sin(0.5)
    assert pair_iou(a, shifted) == pytest.approx(1 / 3, abs=1e-9)
    assert pair_iou(a, shifted) == pytest.approx(ref_iou_bev(a, shifted), abs=1e-9)


@pytest.mark.parametrize("size", [(0, 2, 2), (2, 0, 2), (-1, 2, 2), (2, -3, 2), (0, 0, 0)])
def test_zero_or_negative_size_gives_zero_not_nan(size):
    bad = box(dx=size[0], dy=size[1], dz=size[2])
    for fn in (
        iou3d_nms_utils.boxes_iou_bev,
        iou3d_nms_utils.boxes_iou3d,
        iou3d_nms_utils.boxes_overlap_bev,
    ):
        out = fn(np.array([bad, box()]), np.array([bad, box()]))
        assert np.all(np.isfinite(out))
        assert out[0, 0] == 0 and out[0, 1] == 0 and out[1, 0] == 0


def test_zero_height_is_zero_in_3d_only():
    flat = box(dz=0.0)
    assert pair_iou(flat, box(), iou3d_nms_utils.boxes_iou3d) == 0.0
    assert pair_iou(flat, box()) == pytest.approx(1.0)


@pytest.mark.parametrize("n,m", [(0, 5), (5, 0), (0, 0)])
def test_empty_inputs(n, m):
    rng = np.random.default_rng(3)
    a = random_boxes(rng, n).astype(np.float32)
    b = random_boxes(rng, m).astype(np.float32)
    for fn in (
        iou3d_nms_utils.boxes_iou_bev,
        iou3d_nms_utils.boxes_iou3d,
        iou3d_nms_utils.boxes_overlap_bev,
    ):
        out = fn(a, b)
        assert out.shape == (n, m) and out.dtype == np.float32
        t = fn(torch.from_numpy(a), torch.from_numpy(b))
        assert isinstance(t, torch.Tensor) and tuple(t.shape) == (n, m)


def test_extra_columns_are_ignored():
    rng = np.random.default_rng(4)
    a, b = random_pairs(rng, 20)
    extra_a = np.concatenate([a, np.full((20, 3), np.nan)], axis=1)
    extra_b = np.concatenate([b, rng.normal(size=(20, 2))], axis=1)
    np.testing.assert_array_equal(
        iou3d_nms_utils.boxes_iou3d(extra_a, extra_b), iou3d_nms_utils.boxes_iou3d(a, b)
    )


def test_dtypes_and_torch():
    rng = np.random.default_rng(5)
    a, b = random_pairs(rng, 40)
    ref = iou3d_nms_utils.boxes_iou_bev(a, b)
    assert ref.dtype == np.float64
    out32 = iou3d_nms_utils.boxes_iou_bev(a.astype(np.float32), b.astype(np.float32))
    assert out32.dtype == np.float32
    np.testing.assert_allclose(out32, ref, atol=1e-5)
    assert iou3d_nms_utils.boxes_iou_bev(a.astype(np.float32), b).dtype == np.float64
    t = iou3d_nms_utils.boxes_iou3d(torch.from_numpy(a).float(), torch.from_numpy(b).float())
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32 and t.device.type == "cpu"
    np.testing.assert_allclose(t.numpy(), iou3d_nms_utils.boxes_iou3d(a, b), atol=1e-5)
    t64 = iou3d_nms_utils.boxes_overlap_bev(torch.from_numpy(a), torch.from_numpy(b))
    assert t64.dtype == torch.float64


def test_aliases_and_package_exports():
    assert iou3d_nms_utils.boxes_iou3d_gpu is iou3d_nms_utils.boxes_iou3d
    assert iou3d_nms_utils.boxes_bev_iou_cpu is iou3d_nms_utils.boxes_iou_bev
    for name in ("boxes_iou_bev", "boxes_iou3d", "nms_rotated", "nms_normal", "nms_gpu"):
        assert getattr(iou3d_nms, name) is getattr(iou3d_nms_utils, name)


@pytest.mark.parametrize(
    "a,b,match",
    [
        (np.zeros(7), np.zeros((1, 7)), "boxes_a"),
        (np.zeros((1, 7)), np.zeros((1, 6)), "boxes_b"),
        (np.zeros((2, 6)), np.zeros((1, 7)), "boxes_a"),
        (np.array([[0, 0, 0, 1, np.nan, 1, 0]]), np.zeros((1, 7)), "boxes_a"),
        (np.zeros((1, 7)), np.array([[0, 0, 0, 1, 1, 1, np.inf]]), "boxes_b"),
    ],
)
def test_bad_boxes_raise(a, b, match):
    for fn in (iou3d_nms_utils.boxes_iou_bev, iou3d_nms_utils.boxes_iou3d):
        with pytest.raises(ValueError, match=match):
            fn(a, b)


# ----------------------------------------------------------------------------- properties
coord = st.floats(-20, 20, allow_nan=False)
size = st.floats(0.05, 6.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
box_st = st.tuples(coord, coord, st.floats(-2, 2), size, size, size, angle)
offset_st = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-2, 2))
PROPERTY = settings(max_examples=200, deadline=None, derandomize=True)


def _pair(a, off, b):
    """Box b re-centred near a (so that many examples overlap)."""
    a = np.array([a], dtype=np.float64)
    b = np.array([b], dtype=np.float64)
    b[0, 0:3] = a[0, 0:3] + np.array(off)
    return a, b


@PROPERTY
@given(box_st, offset_st, box_st)
def test_property_symmetric_bounded_and_matches_shapely(a, off, b):
    a, b = _pair(a, off, b)
    for fn in (iou3d_nms_utils.boxes_iou_bev, iou3d_nms_utils.boxes_iou3d):
        ab = fn(a, b)[0, 0]
        ba = fn(b, a)[0, 0]
        assert 0.0 <= ab <= 1.0
        assert abs(ab - ba) <= 1e-9
    assert abs(iou3d_nms_utils.boxes_iou_bev(a, b)[0, 0] - ref_iou_bev(a[0], b[0])) <= 1e-6


@PROPERTY
@given(box_st, offset_st, box_st, angle, st.tuples(*[st.floats(-100, 100)] * 3))
def test_property_invariant_under_common_rotation_and_translation(a, off, b, phi, shift):
    a, b = _pair(a, off, b)
    both = np.concatenate([a, b])
    moved = both.copy()
    c, s = math.cos(phi), math.sin(phi)
    moved[:, 0] = c * both[:, 0] - s * both[:, 1] + shift[0]
    moved[:, 1] = s * both[:, 0] + c * both[:, 1] + shift[1]
    moved[:, 2] = both[:, 2] + shift[2]
    moved[:, 6] = both[:, 6] + phi
    for fn in (iou3d_nms_utils.boxes_iou_bev, iou3d_nms_utils.boxes_iou3d):
        before = fn(both[:1], both[1:])[0, 0]
        after = fn(moved[:1], moved[1:])[0, 0]
        assert abs(before - after) <= 1e-6


# ----------------------------------------------------------------------------- NMS
def _assert_clear_of_threshold(iou, thresh):
    off_diag = iou[~np.eye(len(iou), dtype=bool)]
    assert not np.any(np.abs(off_diag - thresh) < 1e-6), "regenerate: an IoU sits on thresh"


@pytest.mark.parametrize("extent", [(40.0, 40.0), (60.0, 8.0), (8.0, 60.0)])
@pytest.mark.parametrize("thresh", [0.1, 0.3, 0.5, 0.7])
def test_nms_matches_reference(extent, thresh):
    rng = np.random.default_rng(int(thresh * 10) + int(extent[0]))
    boxes = clustered_boxes(rng, 25, 8, extent)
    scores = rng.uniform(0, 1, len(boxes))
    iou = ref_iou_matrix_fast(boxes)
    _assert_clear_of_threshold(iou, thresh)
    keep = iou3d_nms_utils.nms_rotated(boxes, scores, thresh)
    expected = ref_greedy_nms(iou, scores, thresh)
    assert keep.dtype == np.int64
    assert keep.tolist() == expected
    assert 10 <= len(expected) <= len(boxes) - 50  # many, but not all, suppressed
    assert np.all(np.diff(scores[keep]) <= 0)


@pytest.mark.parametrize("pre,post", [(60, None), (None, 10), (100, 15), (0, None), (50, 0)])
def test_nms_pre_and_post_maxsize(pre, post):
    rng = np.random.default_rng(7)
    boxes = clustered_boxes(rng, 30, 6)
    scores = rng.uniform(0, 1, len(boxes))
    iou = ref_iou_matrix_fast(boxes)
    _assert_clear_of_threshold(iou, 0.5)
    keep = iou3d_nms_utils.nms_rotated(boxes, scores, 0.5, pre_maxsize=pre, post_max_size=post)
    assert keep.tolist() == ref_greedy_nms(iou, scores, 0.5, pre, post)


def test_nms_ties_keep_lower_index_first():
    rng = np.random.default_rng(8)
    boxes = clustered_boxes(rng, 20, 6)
    scores = np.round(rng.uniform(0, 1, len(boxes)), 1).astype(np.float32)
    iou = ref_iou_matrix_fast(boxes)
    _assert_clear_of_threshold(iou, 0.3)
    keep = iou3d_nms_utils.nms_rotated(boxes, scores, 0.3)
    assert keep.tolist() == ref_greedy_nms(iou, scores.tolist(), 0.3)
    # All-equal scores: plain index order decides.
    same = np.ones(2)
    assert iou3d_nms_utils.nms_rotated(np.array([box(), box(x=0.1)]), same, 0.5).tolist() == [0]


@pytest.mark.parametrize("along", [0, 1])
def test_nms_small_box_suppresses_long_box_far_centre(along):
    """Small high-score boxes near the ends of long boxes, low threshold: the long box's centre
    is far (~9 m) from the small box's, the case a too-narrow candidate search would miss."""
    rng = np.random.default_rng(13 + along)
    long_boxes = random_boxes(rng, 12)
    long_boxes[:, 3] = rng.uniform(18, 22, 12)
    long_boxes[:, 4] = 2.0
    long_boxes[:, 6] = rng.uniform(-0.1, 0.1, 12) + (math.pi / 2 if along else 0.0)
    long_boxes[:, along] = np.arange(12) * 30.0  # spread along the axis the window uses
    small = long_boxes.copy()
    small[:, 3:5] = 1.0
    small[:, 0] += 9.0 * np.cos(long_boxes[:, 6])
    small[:, 1] += 9.0 * np.sin(long_boxes[:, 6])
    boxes = np.concatenate([small, long_boxes, random_boxes(rng, 30, spread=150.0)])
    scores = np.concatenate([np.full(12, 0.9), np.full(12, 0.8), rng.uniform(0, 0.5, 30)])
    iou = ref_iou_matrix_fast(boxes)
    _assert_clear_of_threshold(iou, 0.01)
    keep = iou3d_nms_utils.nms_rotated(boxes, scores, 0.01)
    expected = ref_greedy_nms(iou, scores, 0.01)
    assert not set(range(12, 24)) & set(expected)  # every long box is suppressed
    assert keep.tolist() == expected


def test_nms_threshold_is_strict_and_equals_thresholded_iou():
    a, b = box(), box(x=1.0)  # IoU exactly 1/3
    boxes = np.array([a, b])
    iou = iou3d_nms_utils.boxes_iou_bev(boxes, boxes)[0, 1]
    assert iou3d_nms_utils.nms_rotated(boxes, np.array([1.0, 0.5]), iou).tolist() == [0, 1]
    below = np.nextafter(iou, 0)
    assert iou3d_nms_utils.nms_rotated(boxes, np.array([1.0, 0.5]), below).tolist() == [0]
    # Greedy over the kernel's own float64 matrix gives the same decisions on random data.
    rng = np.random.default_rng(9)
    many = clustered_boxes(rng, 30, 10)
    scores = rng.uniform(0, 1, len(many))
    mat = iou3d_nms_utils.boxes_iou_bev(many, many)
    for thresh in (0.2, 0.6):
        assert iou3d_nms_utils.nms_rotated(many, scores, thresh).tolist() == ref_greedy_nms(
            mat, scores, thresh
        )


def test_nms_empty_single_and_degenerate():
    empty = iou3d_nms_utils.nms_rotated(np.zeros((0, 7)), np.zeros(0), 0.5)
    assert empty.shape == (0,) and empty.dtype == np.int64
    keep, none = iou3d_nms_utils.nms_gpu(torch.zeros((0, 7)), torch.zeros(0), 0.5)
    assert isinstance(keep, torch.Tensor) and keep.numel() == 0 and none is None
    assert iou3d_nms_utils.nms_rotated(np.array([box()]), np.array([0.3]), 0.5).tolist() == [0]
    # A zero-size box overlaps nothing: it is kept and suppresses nothing.
    boxes = np.array([box(dx=0), box(), box(x=0.1)])
    keep = iou3d_nms_utils.nms_rotated(boxes, np.array([0.9, 0.8, 0.7]), 0.5)
    assert keep.tolist() == [0, 1]


def test_nms_normal_matches_axis_aligned_reference():
    rng = np.random.default_rng(10)
    boxes = clustered_boxes(rng, 25, 8)
    scores = rng.uniform(0, 1, len(boxes))
    iou = ref_matrix(ref_iou_axis_aligned, boxes, boxes)
    _assert_clear_of_threshold(iou, 0.4)
    keep = iou3d_nms_utils.nms_normal(boxes, scores, 0.4)
    assert keep.tolist() == ref_greedy_nms(iou, scores, 0.4)
    # It really ignores the heading: rotating every box changes nothing.
    turned = boxes.copy()
    turned[:, 6] += 1.0
    assert iou3d_nms_utils.nms_normal(turned, scores, 0.4).tolist() == keep.tolist()
    assert iou3d_nms_utils.nms_rotated(boxes, scores, 0.4).tolist() != keep.tolist()


def test_nms_gpu_openpcdet_call_convention():
    rng = np.random.default_rng(11)
    boxes = clustered_boxes(rng, 20, 5)
    scores = rng.uniform(0, 1, len(boxes))
    nms_config = {
        "NMS_TYPE": "nms_gpu",
        "NMS_THRESH": 0.7,
        "NMS_PRE_MAXSIZE": 4096,
        "NMS_POST_MAXSIZE": 500,
    }
    boxes_t = torch.from_numpy(np.concatenate([boxes, np.zeros((len(boxes), 2))], axis=1)).float()
    scores_t = torch.from_numpy(scores).float()
    fn = getattr(iou3d_nms_utils, nms_config["NMS_TYPE"])
    keep, selected_scores = fn(boxes_t[:, 0:7], scores_t, nms_config["NMS_THRESH"], **nms_config)
    assert selected_scores is None
    assert isinstance(keep, torch.Tensor) and keep.dtype == torch.int64
    expected = iou3d_nms_utils.nms_rotated(boxes_t.numpy(), scores_t.numpy(), 0.7)
    assert keep.tolist() == expected.tolist()
    keep_n, _ = iou3d_nms_utils.nms_normal_gpu(boxes_t, scores_t, 0.7, **nms_config)
    assert keep_n.tolist() == iou3d_nms_utils.nms_normal(boxes_t, scores_t, 0.7).tolist()
    short, _ = iou3d_nms_utils.nms_gpu(boxes_t, scores_t, 0.7, pre_maxsize=50, post_max_size=3)
    assert short.tolist() == iou3d_nms_utils.nms_rotated(boxes_t, scores_t, 0.7, 50, 3).tolist()
    assert len(short) == 3


def test_nms_torch_in_torch_out():
    rng = np.random.default_rng(12)
    boxes = clustered_boxes(rng, 15, 6)
    scores = rng.uniform(0, 1, len(boxes))
    keep = iou3d_nms_utils.nms_rotated(torch.from_numpy(boxes), torch.from_numpy(scores), 0.5)
    assert isinstance(keep, torch.Tensor) and keep.dtype == torch.int64
    assert keep.tolist() == iou3d_nms_utils.nms_rotated(boxes, scores, 0.5).tolist()


@pytest.mark.parametrize(
    "boxes,scores,kwargs,match",
    [
        (np.zeros((3, 7)), np.zeros(2), {}, "scores"),
        (np.zeros((3, 7)), np.zeros((3, 1)), {}, "scores"),
        (np.zeros((3, 7)), np.array([0.1, np.nan, 0.2]), {}, "scores"),
        (np.zeros((3, 5)), np.zeros(3), {}, "boxes"),
        (np.full((3, 7), np.nan), np.zeros(3), {}, "boxes"),
        (np.zeros((3, 7)), np.zeros(3), {"pre_maxsize": -1}, "pre_maxsize"),
        (np.zeros((3, 7)), np.zeros(3), {"post_max_size": 2.5}, "post_max_size"),
    ],
)
def test_nms_bad_input_raises(boxes, scores, kwargs, match):
    with pytest.raises(ValueError, match=match):
        iou3d_nms_utils.nms_rotated(boxes, scores, 0.5, **kwargs)


@pytest.mark.parametrize("thresh", [-1.0, 1.5, float("nan")])
def test_nms_refuses_a_threshold_outside_0_1(thresh):
    boxes = np.array([[0, 0, 0, 2, 2, 2, 0], [5, 0, 0, 2, 2, 2, 0]], np.float64)
    for fn in (iou3d_nms_utils.nms_rotated, iou3d_nms_utils.nms_normal):
        with pytest.raises(ValueError, match=r"thresh: expected an IoU threshold in \[0, 1\]"):
            fn(boxes, np.array([0.9, 0.8]), thresh)
    # the bounds themselves are valid: 0 suppresses any overlap, 1 nothing
    assert list(iou3d_nms_utils.nms_rotated(boxes, np.array([0.9, 0.8]), 0.0)) == [0, 1]
