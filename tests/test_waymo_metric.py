"""Waymo AP/APH without TensorFlow: kernels against slow references, and hand-made known answers.

The references below are plain Python: shapely for the box IoU, a line-by-line transcription of
the official `hungarian.cc` (OrderedSet / Matching / the same loops) for the matching. The
comparison with the official op itself lives in test_waymo_oracle.py.
"""

from __future__ import annotations

import itertools
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely.geometry as sg
import torch

from pcdet_ev.evaluation import compute_waymo_measurements, compute_waymo_metrics
from pcdet_ev.evaluation.waymo_metric import (
    SCORE_CUTOFFS,
    mean_average_precision,
    precision_recall,
)
from pcdet_ev.ops.waymo_eval import heading_accuracy, hungarian, iou3d_matrix, normalize_angle

SIZES = {"Vehicle": (4.5, 2.0, 1.6), "Pedestrian": (0.8, 0.8, 1.8), "Cyclist": (1.8, 0.7, 1.7)}
KEYS = [
    f"OBJECT_TYPE_TYPE_{c}_LEVEL_{lv}/{m}"
    for c in ("VEHICLE", "PEDESTRIAN", "CYCLIST")
    for lv in (1, 2)
    for m in ("AP", "APH")
]


# ----------------------------------------------------------------------------- references


def polygon(box):
    c, s = math.cos(box[6]), math.sin(box[6])
    hl, hw = box[3] / 2, box[4] / 2
    pts = [(-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw)]
    return sg.Polygon([(box[0] + c * x - s * y, box[1] + s * x + c * y) for x, y in pts])


def iou3d_reference(a, b):
    """Rules of iou.cc, geometry by shapely."""
    dims = list(a[3:6]) + list(b[3:6])
    if max(dims) >= 1e6 or min(dims) <= 1e-2:
        return 0.0
    lo = max(a[2] - a[5] / 2, b[2] - b[5] / 2)
    hi = min(a[2] + a[5] / 2, b[2] + b[5] / 2)
    if lo > hi:
        return 0.0
    inter = polygon(a).intersection(polygon(b)).area * (hi - lo)
    union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    return 0.0 if union <= 1e-6 else min(max(inter / union, 0.0), 1.0)


def hungarian_reference(edge):
    """hungarian.cc transcribed line by line (eager neighbour lists, scans from the start)."""
    n = len(edge)
    w = [[int(v) for v in row] for row in edge]
    lx = [max([0] + w[i]) for i in range(n)]
    ly = [0] * n
    p = [-1] * n
    ip = [-1] * n

    def add_neighbours(i, parent_index, big_n, n_set, parent_n):
        num = len(big_n)
        for j in range(n):
            if lx[i] + ly[j] == w[i][j] and j not in n_set:
                big_n.append(j)
                n_set.add(j)
        parent_n.extend([parent_index] * (len(big_n) - num))

    def find_neighbours(s_list, big_n, n_set, parent_n):
        big_n.clear()
        n_set.clear()
        parent_n.clear()
        for ii, s in enumerate(s_list):
            add_neighbours(s, ii, big_n, n_set, parent_n)

    while True:
        i = next((r for r in range(n) if p[r] == -1), n)
        if i == n:
            return p
        s_list = [i]
        t_list, t_set, parent_t = [], set(), []
        big_n, n_set, parent_n = [], set(), []
        find_neighbours(s_list, big_n, n_set, parent_n)
        while True:
            if len(big_n) == len(t_list) and all(x in t_set for x in big_n):
                a = min(lx[s] + ly[j] - w[s][j] for s in s_list for j in range(n) if j not in t_set)
                for s in s_list:
                    lx[s] -= a
                for t in t_list:
                    ly[t] += a
                find_neighbours(s_list, big_n, n_set, parent_n)
            jj = next(k for k in range(len(big_n)) if big_n[k] not in t_set)
            j = big_n[jj]
            t_list.append(j)
            t_set.add(j)
            parent_t.append(parent_n[jj])
            z = ip[j]
            if z == -1:
                j = t_list[-1]
                for k in range(len(t_list) - 1, -1, -1):
                    if t_list[k] == j:
                        ii = parent_t[k]
                        r = s_list[ii]
                        p[r], ip[j], j = j, r, p[r]
                        if ii == 0:
                            break
                break
            s_list.append(z)
            add_neighbours(z, len(s_list) - 1, big_n, n_set, parent_n)


def counts_reference(gt_annos, det_annos, cls, thr):
    """TP / FP / FN (L1, L2) per cut-off for one class: shapely IoU + the reference solver."""
    n_cut = len(SCORE_CUTOFFS)
    tp, fp, fn1, fn2 = (np.zeros(n_cut, np.int64) for _ in range(4))
    for gt, det in zip(gt_annos, det_annos):
        keep = (gt["name"] == cls) & (gt["num_points_in_gt"] > 0)
        gboxes = gt["gt_boxes_lidar"][keep].astype(np.float32).astype(np.float64)
        level = np.where(gt["num_points_in_gt"][keep] > 5, 1, 2)
        pmask = det["name"] == cls
        pboxes = det["boxes_lidar"][pmask].astype(np.float32).astype(np.float64)
        scores = det["score"][pmask].astype(np.float32)
        iou = np.array([[np.float32(iou3d_reference(p, g)) for g in gboxes] for p in pboxes])
        iou = iou.reshape(len(pboxes), len(gboxes))
        for k, cut in enumerate(SCORE_CUTOFFS):
            sub = [i for i in range(len(pboxes)) if scores[i] >= cut]
            matched = np.zeros(len(gboxes), bool)
            n_tp = 0
            if sub and len(gboxes):
                n = max(len(sub), len(gboxes))
                edge = np.zeros((n, n), np.int64)
                for r, i in enumerate(sub):
                    for j in range(len(gboxes)):
                        if iou[i, j] >= thr:
                            edge[r, j] = int(math.floor(float(np.float32(iou[i, j] * 1e6)) + 0.5))
                perm = hungarian_reference(edge)
                for r, i in enumerate(sub):
                    j = perm[r]
                    if j < len(gboxes) and iou[i, j] >= thr:
                        n_tp += 1
                        matched[j] = True
            tp[k] += n_tp
            fp[k] += len(sub) - n_tp
            fn1[k] += int(np.sum(~matched & (level == 1)))
            fn2[k] += int(np.sum(~matched))
    return tp, fp, fn1, fn2


# ----------------------------------------------------------------------------- helpers


def make_box(cls, x, y, heading=0.0, z=0.0):
    return [x, y, z, *SIZES[cls], heading]


def gt_frame(names, boxes, points=None, difficulty=None):
    anno = {
        "name": np.array(names, dtype="<U10").reshape(-1),
        "gt_boxes_lidar": np.array(boxes, np.float64).reshape(-1, 7),
        "num_points_in_gt": np.array(
            points if points is not None else [100] * len(names), np.int64
        ).reshape(-1),
    }
    if difficulty is not None:
        anno["difficulty"] = np.array(difficulty, np.int64)
    return anno


def det_frame(names, boxes, scores):
    return {
        "name": np.array(names, dtype="<U10").reshape(-1),
        "score": np.array(scores, np.float64).reshape(-1),
        "boxes_lidar": np.array(boxes, np.float64).reshape(-1, 7),
    }


def random_scene(rng, n_frames=4, max_gt=12):
    gts, dets = [], []
    for _ in range(n_frames):
        g = int(rng.integers(0, max_gt))
        names = rng.choice(list(SIZES), g)
        boxes = [make_box(n, *rng.uniform(-20, 20, 2), rng.uniform(-4, 4)) for n in names]
        points = rng.choice([0, 2, 5, 6, 80], g)
        gts.append(gt_frame(list(names), boxes, points))
        pn, pb = [], []
        for n, b in zip(names, boxes):
            for _ in range(int(rng.integers(0, 3))):
                q = np.array(b, float)
                q[:3] += rng.normal(0, 0.15, 3)
                q[6] += rng.normal(0, 0.2)
                pb.append(q)
                pn.append(n)
        for _ in range(int(rng.integers(0, 4))):
            n = rng.choice(list(SIZES))
            pn.append(n)
            pb.append(make_box(n, *rng.uniform(-20, 20, 2), rng.uniform(-4, 4)))
        dets.append(det_frame(pn, pb, rng.random(len(pn))))
    return gts, dets


def perfect(gt):
    return det_frame(gt["name"], gt["gt_boxes_lidar"], np.full(len(gt["name"]), 0.9))


@pytest.fixture(scope="module")
def scene3():
    """Two frames with all three classes, well apart."""
    f0 = gt_frame(
        ["Vehicle", "Vehicle", "Pedestrian", "Cyclist"],
        [
            make_box("Vehicle", 0, 0, 0.3),
            make_box("Vehicle", 10, 0, -1.0),
            make_box("Pedestrian", 0, 10),
            make_box("Cyclist", 10, 10, 2.0),
        ],
    )
    f1 = gt_frame(
        ["Vehicle", "Pedestrian", "Cyclist", "Pedestrian"],
        [
            make_box("Vehicle", -10, 0, 1.2),
            make_box("Pedestrian", 0, -10),
            make_box("Cyclist", -10, -10, -2.5),
            make_box("Pedestrian", 5, 5, 0.7),
        ],
    )
    return [f0, f1]


# ----------------------------------------------------------------------------- IoU kernel


def test_iou_matches_shapely_on_random_boxes():
    rng = np.random.default_rng(0)
    a = np.c_[rng.uniform(-2, 2, (60, 3)), rng.uniform(0.3, 3, (60, 3)), rng.uniform(-4, 4, 60)]
    b = a[rng.integers(0, 60, 40)] + rng.normal(0, 0.4, (40, 7))
    b[:, 3:6] = np.abs(b[:, 3:6]) + 0.05
    ours = iou3d_matrix(a, b)
    ref = np.array([[iou3d_reference(p, q) for q in b] for p in a])
    assert (ref > 0.1).sum() > 100
    np.testing.assert_allclose(ours, ref, atol=1e-12)


@pytest.mark.parametrize(
    "b, expected",
    [
        ([0, 0, 0, 4, 2, 1.5, 0.3], 1.0),  # identical
        ([0, 0, 0, 4, 2, 1.5, 0.3 + math.pi], 1.0),  # heading flipped: same box
        ([4, 0, 0, 4, 2, 1.5, 0.0], 0.0),  # shares an edge
        ([4, 2, 0, 4, 2, 1.5, 0.0], 0.0),  # shares a corner
        ([0, 0, 1.5, 4, 2, 1.5, 0.0], 0.0),  # z ranges touch: zero volume
        ([0, 0, 0, 2, 1, 0.75, 0.0], 0.125),  # contained, 1/8 of the volume
        ([2, 0, 0, 4, 2, 1.5, 0.0], 1 / 3),  # half overlap in x
        ([0, 0, 0, 4, 2, 0.01, 0.0], 0.0),  # a dimension <= 1e-2
        ([0, 0, 0, 4, 2, 1e6, 0.0], 0.0),  # a dimension >= 1e6
        ([0, 0, 0, 4, -2, 1.5, 0.0], 0.0),  # negative width
    ],
)
def test_iou_edge_cases(b, expected):
    a = np.array([[0, 0, 0, 4, 2, 1.5, 0.0 if expected != 1.0 else 0.3]])
    got = iou3d_matrix(a, np.array([b], np.float64))[0, 0]
    assert got == pytest.approx(expected, abs=1e-12)


def test_iou_rotated_square_and_empty_inputs():
    sq = np.array([[1, 1, 0, 2, 2, 2, 0.0]])
    rot = np.array([[1, 1, 0, 2, 2, 2, math.pi / 2]])
    assert iou3d_matrix(sq, rot)[0, 0] == pytest.approx(1.0, abs=1e-12)
    diamond = np.array([[1, 1, 0, 2, 2, 2, math.pi / 4]])
    # Square vs the same square turned 45 degrees: octagon area 8 (sqrt 2 - 1).
    inter = 8 * (math.sqrt(2) - 1)
    assert iou3d_matrix(sq, diamond)[0, 0] == pytest.approx(inter / (8 - inter), abs=1e-12)
    assert iou3d_matrix(np.zeros((0, 7)), sq).shape == (0, 1)


# ----------------------------------------------------------------------------- Hungarian


def test_hungarian_equals_the_transcribed_official_solver():
    rng = np.random.default_rng(1)
    for trial in range(1500):
        n = int(rng.integers(1, 11))
        kind = trial % 3
        if kind == 0:  # heavy ties
            edge = rng.choice([0, 0, 0, 5, 7], (n, n))
        elif kind == 1:  # matcher-like: sparse quantised IoUs, padding rows
            edge = np.where(rng.random((n, n)) < 0.25, rng.integers(500000, 1000001, (n, n)), 0)
            edge[int(rng.integers(0, n + 1)) :] = 0
        else:  # duplicates: repeated rows
            edge = rng.integers(0, 3, (n, n))[rng.integers(0, n, n)]
        edge = np.ascontiguousarray(edge, np.int64)
        perm = np.empty(n, np.int64)
        hungarian(edge, perm)
        assert perm.tolist() == hungarian_reference(edge), edge
        if n <= 6:
            best = max(
                sum(edge[i, q[i]] for i in range(n)) for q in itertools.permutations(range(n))
            )
            assert edge[np.arange(n), perm].sum() == best


def test_hungarian_tie_goes_to_the_first_row():
    # Two identical predictions of one GT: the first row keeps it (the op's choice; scipy's
    # linear_sum_assignment is free to pick either).
    edge = np.array([[900000, 0], [900000, 0]], np.int64)
    perm = np.empty(2, np.int64)
    hungarian(edge, perm)
    assert perm.tolist() == [0, 1]
    edge = np.zeros((3, 3), np.int64)
    hungarian(edge, perm := np.empty(3, np.int64))
    assert sorted(perm.tolist()) == [0, 1, 2]


# ----------------------------------------------------------------------------- heading, P/R, AP


def test_heading_accuracy():
    assert heading_accuracy(0.3, 0.3) == 1.0
    assert heading_accuracy(0.0, math.pi / 2) == pytest.approx(0.5, abs=1e-7)
    assert heading_accuracy(0.2, 0.2 + math.pi) < 1e-6
    # 3.1 and -3.1 are 0.083 rad apart across the wrap
    assert heading_accuracy(3.1, -3.1) == pytest.approx(1 - (2 * math.pi - 6.2) / math.pi, abs=1e-6)
    assert heading_accuracy(0.5, 0.5 + 4 * math.pi) == pytest.approx(1.0, abs=1e-6)
    assert normalize_angle(math.pi) == pytest.approx(-math.pi)
    assert normalize_angle(-math.pi) == pytest.approx(-math.pi)
    assert normalize_angle(7.0) == pytest.approx(7.0 - 2 * math.pi)
    v = heading_accuracy(0.1, 0.2)  # a float32 value (numba returns it as a Python float)
    assert float(np.float32(v)) == v


def test_mean_average_precision_known_curves():
    k = len(SCORE_CUTOFFS)
    ones = np.ones(k, np.float32)
    assert mean_average_precision(ones, ones) == pytest.approx(1.0, abs=1e-6)
    # One point P = 0.5 at R = 0.5: the curve is flat at 0.5 up to R = 0.5, nothing above.
    assert mean_average_precision(ones * 0.5, ones * 0.5) == pytest.approx(0.25, abs=1e-6)
    # P = 0.5 at R = 1 (every GT found twice): 0.5
    assert mean_average_precision(ones * 0.5, ones) == pytest.approx(0.5, abs=1e-6)
    # No recall anywhere: 0 (the fake (P=1, R=0) point carries no area)
    assert mean_average_precision(ones, np.zeros(k, np.float32)) == 0.0
    # P = 1 up to R = 0.5, P = 0.5 at R = 1: the fill points 0.95 ... 0.55 carry 0.5, the
    # trapezoid from 0.55 to 0.5 ramps to 1: 0.45 * 0.5 + 0.05 * 0.75 + 0.5 * 1 = 0.7625
    p = np.r_[np.full(50, 0.5), np.full(51, 1.0)].astype(np.float32)
    r = np.r_[np.full(50, 1.0), np.full(51, 0.5)].astype(np.float32)
    assert mean_average_precision(p, r) == pytest.approx(0.7625, abs=1e-6)


def test_precision_recall_rules():
    prec, prec_h, rec = precision_recall(
        np.array([2, 0, 0]), np.array([2, 3, 0]), np.array([2, 1, 0]), np.float32([1.5, 0, 0])
    )
    assert prec.tolist() == [0.5, 1.0, 1.0]  # R = 0 sets P = 1, TP + FP = 0 too
    assert prec_h.tolist() == [0.375, 1.0, 1.0]
    assert rec.tolist() == [0.5, 0.0, 0.0]
    assert prec.dtype == np.float32 and rec.dtype == np.float32


# ----------------------------------------------------------------------------- whole metric


def test_counts_equal_the_reference_pipeline():
    rng = np.random.default_rng(2)
    gts, dets = random_scene(rng, n_frames=6)
    meas = compute_waymo_measurements(gts, dets)
    assert meas["tp"].sum() > 0 and meas["fp"].sum() > 0
    for c, (cls, thr) in enumerate(zip(("Vehicle", "Pedestrian", "Cyclist"), (0.7, 0.5, 0.5))):
        tp, fp, fn1, fn2 = counts_reference(gts, dets, cls, np.float32(thr))
        assert meas["tp"][c].tolist() == tp.tolist()
        assert meas["fp"][c].tolist() == fp.tolist()
        assert meas["fn"][c, 0].tolist() == fn1.tolist()
        assert meas["fn"][c, 1].tolist() == fn2.tolist()


def test_perfect_predictions_give_one(scene3):
    m = compute_waymo_metrics(scene3, [perfect(g) for g in scene3])
    assert set(m) == set(KEYS) | {"mAP_L1", "mAPH_L1", "mAP_L2", "mAPH_L2"}
    for key in KEYS + ["mAP_L1", "mAPH_L1", "mAP_L2", "mAPH_L2"]:
        # the op's AP can be one float32 step above 1; so is ours
        assert m[key] == pytest.approx(1.0, abs=2e-7), key


def test_heading_flipped_by_pi(scene3):
    dets = [perfect(g) for g in scene3]
    for d in dets:
        d["boxes_lidar"][:, 6] += math.pi
    m = compute_waymo_metrics(scene3, dets)
    for key in KEYS:
        expected = 0.0 if key.endswith("APH") else 1.0
        assert m[key] == pytest.approx(expected, abs=1e-6), key


def test_half_of_the_boxes_missed():
    gt = gt_frame(["Vehicle"] * 4, [make_box("Vehicle", 10 * i, 0, 0.1 * i) for i in range(4)])
    det = det_frame(["Vehicle"] * 2, gt["gt_boxes_lidar"][:2], [0.8, 0.6])
    m = compute_waymo_metrics([gt], [det], ["Vehicle"])
    assert m["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1/AP"] == pytest.approx(0.5, abs=1e-6)
    assert m["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2/APH"] == pytest.approx(0.5, abs=1e-6)
    assert m["mAP_L1"] == m["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1/AP"]


def test_duplicates():
    gt = gt_frame(["Pedestrian"] * 2, [make_box("Pedestrian", 0, 0), make_box("Pedestrian", 5, 0)])
    boxes = gt["gt_boxes_lidar"]
    key = "OBJECT_TYPE_TYPE_PEDESTRIAN_LEVEL_1/AP"
    # each GT found twice with the same score: P = 0.5 at R = 1
    det = det_frame(["Pedestrian"] * 4, np.r_[boxes, boxes], [0.7] * 4)
    assert compute_waymo_metrics([gt], [det])[key] == pytest.approx(0.5, abs=1e-6)
    # the duplicates scored lower: above their score P = 1 at R = 1
    det = det_frame(["Pedestrian"] * 4, np.r_[boxes, boxes], [0.7, 0.7, 0.3, 0.3])
    assert compute_waymo_metrics([gt], [det])[key] == pytest.approx(1.0, abs=2e-7)


def test_duplicate_differing_in_heading_first_one_wins():
    # Two predictions with the same box, one heading flipped, same score: equally good
    # matchings; the official solver matches the first, so APH follows the order.
    box = make_box("Vehicle", 0, 0, 0.4)
    flipped = make_box("Vehicle", 0, 0, 0.4 + math.pi)
    gt = gt_frame(["Vehicle"], [box])
    good_first = det_frame(["Vehicle"] * 2, [box, flipped], [0.5, 0.5])
    flipped_first = det_frame(["Vehicle"] * 2, [flipped, box], [0.5, 0.5])
    key = "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1/APH"
    assert compute_waymo_metrics([gt], [good_first])[key] == pytest.approx(0.5, abs=1e-6)
    assert compute_waymo_metrics([gt], [flipped_first])[key] == pytest.approx(0.0, abs=1e-6)


def test_level_1_and_level_2_with_a_three_point_box():
    boxes = [make_box("Vehicle", 0, 0), make_box("Vehicle", 10, 0), make_box("Vehicle", 20, 0)]
    gt = gt_frame(["Vehicle"] * 3, boxes, points=[100, 3, 0])
    l1, l2 = "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1/AP", "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2/AP"
    # only the 100-point box found: the 3-point box is ignored at L1, a miss at L2
    m = compute_waymo_metrics([gt], [det_frame(["Vehicle"], boxes[:1], [0.9])])
    assert m[l1] == pytest.approx(1.0, abs=2e-7) and m[l2] == pytest.approx(0.5, abs=1e-6)
    # only the 3-point box found: a TP at L1 too, the 100-point box a miss at both levels
    m = compute_waymo_metrics([gt], [det_frame(["Vehicle"], boxes[1:2], [0.9])])
    assert m[l1] == pytest.approx(0.5, abs=1e-6) and m[l2] == pytest.approx(0.5, abs=1e-6)
    # the 0-point box is dropped: a prediction on it is a false positive
    m = compute_waymo_metrics([gt], [det_frame(["Vehicle"] * 2, boxes[::2], [0.9, 0.9])])
    assert m[l1] == pytest.approx(0.5, abs=1e-6)
    # an annotated difficulty is kept: the 100-point box marked LEVEL_2 is ignored at L1
    gt2 = gt_frame(["Vehicle"] * 2, boxes[:2], points=[100, 100], difficulty=[2, 0])
    m = compute_waymo_metrics([gt2], [det_frame(["Vehicle"], boxes[1:2], [0.9])])
    assert m[l1] == pytest.approx(1.0, abs=2e-7) and m[l2] == pytest.approx(0.5, abs=1e-6)


def test_score_cutoffs_compare_in_float32():
    # A TP scored 0.57 and an FP scored 0.565. In float32 the TP passes the 0.57 cut-off
    # (57 * 0.01 > 0.57 in float64 only), so the top of the curve has P = 1: AP = 1.
    gt = gt_frame(["Cyclist"], [make_box("Cyclist", 0, 0)])
    det = det_frame(
        ["Cyclist"] * 2, [make_box("Cyclist", 0, 0), make_box("Cyclist", 9, 9)], [0.57, 0.565]
    )
    assert 0.57 < 57 * 0.01 and np.float32(0.57) >= SCORE_CUTOFFS[57]
    m = compute_waymo_metrics([gt], [det], ["Cyclist"])
    assert m["OBJECT_TYPE_TYPE_CYCLIST_LEVEL_1/AP"] == pytest.approx(1.0, abs=2e-7)
    meas = compute_waymo_measurements([gt], [det], ["Cyclist"])
    assert meas["tp"][0, 57] == 1 and meas["fp"][0, 57] == 0 and meas["fp"][0, 56] == 1
    assert meas["tp"][0, 58] == 0 and meas["fn"][0, 0, 58] == 1
    # a score of exactly 1.0 survives the last cut-off, 0.999 does not
    det = det_frame(["Cyclist", "Cyclist"], [make_box("Cyclist", 0, 0)] * 2, [1.0, 0.999])
    meas = compute_waymo_measurements([gt], [det], ["Cyclist"])
    assert meas["tp"][0, 100] == 1 and meas["fp"][0, 100] == 0 and meas["fp"][0, 99] == 1


def test_empty_frames_change_nothing(scene3):
    dets = [perfect(g) for g in scene3]
    dets[1]["score"] = np.linspace(0.2, 0.8, len(dets[1]["score"]))
    base = compute_waymo_metrics(scene3, dets)
    empty_gt = gt_frame([], [])
    empty_det = det_frame([], [], [])
    gts = [empty_gt, scene3[0], empty_gt, scene3[1], empty_gt]
    padded = compute_waymo_metrics(gts, [empty_det, dets[0], empty_det, dets[1], empty_det])
    assert padded == base
    only_empty = compute_waymo_metrics([empty_gt] * 3, [empty_det] * 3)
    assert all(v == 0.0 for v in only_empty.values())
    assert all(v == 0.0 for v in compute_waymo_metrics([], []).values())


def test_no_predictions(scene3):
    m = compute_waymo_metrics(scene3, [det_frame([], [], [])] * 2)
    assert all(v == 0.0 for v in m.values())


def test_class_absent(scene3):
    gts = []
    for g in scene3:
        keep = g["name"] != "Cyclist"
        gts.append({k: v[keep] for k, v in g.items()})
    dets = [perfect(g) for g in scene3]  # the cyclist predictions are all FPs now
    m = compute_waymo_metrics(gts, dets)
    for key in KEYS:
        if "CYCLIST" in key:
            assert m[key] == 0.0
        else:
            assert m[key] == pytest.approx(1.0, abs=2e-7)
    assert m["mAP_L1"] == pytest.approx(2 / 3, abs=1e-6)


def test_class_names_subset_and_other_names_ignored(scene3):
    gts = [dict(g) for g in scene3]
    gts[0] = gt_frame(
        list(scene3[0]["name"]) + ["Sign", "Truck"],
        np.r_[scene3[0]["gt_boxes_lidar"], [make_box("Vehicle", 40, 40)] * 2],
    )
    dets = [perfect(g) for g in scene3]
    m = compute_waymo_metrics(gts, dets, class_names=["Pedestrian"])
    assert set(m) == {
        "OBJECT_TYPE_TYPE_PEDESTRIAN_LEVEL_1/AP",
        "OBJECT_TYPE_TYPE_PEDESTRIAN_LEVEL_1/APH",
        "OBJECT_TYPE_TYPE_PEDESTRIAN_LEVEL_2/AP",
        "OBJECT_TYPE_TYPE_PEDESTRIAN_LEVEL_2/APH",
        "mAP_L1",
        "mAPH_L1",
        "mAP_L2",
        "mAPH_L2",
    }
    assert m["mAP_L2"] == pytest.approx(1.0, abs=2e-7)
    # a Sign class is scored like the op's TYPE_SIGN shard (IoU 0.5)
    sign = compute_waymo_metrics(gts, dets, class_names=["Sign"])
    assert sign["OBJECT_TYPE_TYPE_SIGN_LEVEL_1/AP"] == 0.0  # one GT sign, no prediction


def test_torch_inputs_and_extra_gt_columns(scene3):
    dets = [perfect(g) for g in scene3]
    base = compute_waymo_metrics(scene3, dets)
    gts = []
    for g in scene3:
        t = {k: v for k, v in g.items()}
        t["gt_boxes_lidar"] = torch.from_numpy(
            np.c_[g["gt_boxes_lidar"], np.ones((len(g["name"]), 2))]
        )
        t["num_points_in_gt"] = torch.from_numpy(g["num_points_in_gt"])
        gts.append(t)
    tdets = [
        {
            "name": d["name"],
            "score": torch.from_numpy(d["score"]).float(),
            "boxes_lidar": torch.from_numpy(d["boxes_lidar"]),
        }
        for d in dets
    ]
    assert compute_waymo_metrics(gts, tdets) == base


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda g, d: g.pop(), r"same number of frames"),
        (
            lambda g, d: g[1].pop("num_points_in_gt"),
            r"gt_annos\[1\]: missing field 'num_points_in_gt'",
        ),
        (
            lambda g, d: g[0].__setitem__("gt_boxes_lidar", np.zeros((4, 6))),
            r"gt_annos\[0\]\['gt_boxes_lidar'\]",
        ),
        (
            lambda g, d: d[1]["boxes_lidar"].__setitem__((0, 0), np.nan),
            r"det_annos\[1\]\['boxes_lidar'\]: .*finite",
        ),
        (lambda g, d: d[0]["score"].__setitem__(0, np.inf), r"det_annos\[0\]\['score'\]: .*finite"),
        (
            lambda g, d: d[0].__setitem__("score", np.ones(2)),
            r"det_annos\[0\]\['score'\]: expected 4 values",
        ),
        (
            lambda g, d: g[1].__setitem__("difficulty", np.array([0, 1, 3, 2])),
            r"gt_annos\[1\]\['difficulty'\]",
        ),
        (lambda g, d: d.__setitem__(0, "frame"), r"det_annos\[0\]: expected a dict"),
        (
            lambda g, d: g[0].__setitem__("name", np.arange(4)),
            r"gt_annos\[0\]\['name'\]: expected strings",
        ),
    ],
)
def test_invalid_input_names_frame_and_field(scene3, mutate, match):
    gts = [{k: np.array(v) for k, v in g.items()} for g in scene3]
    dets = [perfect(g) for g in scene3]
    mutate(gts, dets)
    with pytest.raises(ValueError, match=match):
        compute_waymo_metrics(gts, dets)


def test_invalid_class_names(scene3):
    with pytest.raises(ValueError, match="unknown class 'Car'"):
        compute_waymo_metrics(scene3, scene3, class_names=["Car"])
    with pytest.raises(ValueError, match="duplicate"):
        compute_waymo_metrics(scene3, scene3, class_names=["Vehicle", "Vehicle"])


def test_benchmark_script_runs():
    env = {k: v for k, v in os.environ.items() if k != "WAYMO_ORACLE_PYTHON"}
    repo = Path(__file__).resolve().parents[1]
    res = subprocess.run(
        [
            sys.executable,
            str(repo / "benchmarks" / "eval_benchmark.py"),
            "--frames",
            "5",
            "--runs",
            "1",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        check=False,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert "5 frames" in res.stdout and "compute_waymo_metrics" in res.stdout
