"""Per-frame Hungarian matching and TP / FP / FN / heading counting at every score cut-off (numba).

Rules, from waymo-research/waymo-open-dataset src/waymo_open_dataset/metrics/:
- `metrics_utils.cc::BuildSubsets`: per frame and object type (the OBJECT_TYPE breakdown shard),
  the predictions kept at cut-off c are those with `score >= c`, compared in float32, in input
  order; the ground truths of that type, in input order.
- `matcher.cc::Matcher::IoU` / `CanMatch` / `MatchingWeight`, `matcher.h::QuantizedWeight`: the
  IoU is stored as float32; a pair can match if IoU >= the type's float32 threshold; the edge
  weight is round(IoU * 1e6) in float32 (round half away from zero), 0 for pairs that cannot match.
- `matcher.cc::HungarianMatcher::Match`: an n x n matrix, n = max(#pred, #gt), rows =
  predictions, padded with zeros; after `Hungarian` an assigned pair that fails CanMatch (or a
  padding column) is unmatched.
- `detection_metrics.cc::ComputeDetectionMeasurementFromMatchingResult`: TP = matched
  prediction (whatever the GT's difficulty), its heading accuracy summed in float32 in
  prediction order (none dropped: min_heading_accuracy = -1); FP = unmatched prediction (no
  prediction overlaps a no-label zone here); FN at level L = unmatched GT with difficulty <= L.
- `metrics_utils.cc::ComputeHeadingAccuracy`: both headings wrapped to [-pi, pi) in double
  (`NormalizeAngle` / `PositiveModulo`) then stored as float32; d = |a - b| in float32, 2 pi - d
  if d > pi; accuracy = clamp(1 - d / pi, 0, 1) in double, returned as float32.
- `detection_metrics.cc::ComputeDetectionMetrics` / `MergeDetectionMeasurement`: per-frame counts
  are added over frames in frame order (sum_ha as float32, frame by frame).

A cut-off that keeps the same predictions as the previous one gives the same matching, so it is
computed once; a subset without any matchable pair has no TP without running the solver. Both
shortcuts return exactly what the full computation returns.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .box_iou import MAX_INTER, box_corners, box_prefilter, corner_bboxes, iou3d_pair, may_overlap
from .hungarian import hungarian_into

KMAX_IOU = np.float32(1000000.0)  # iou.cc kMaxIoU
_PI = math.pi
_TWO_PI = math.pi - (-math.pi)  # WrapToRange's max_val - min_val


@njit(cache=True)
def normalize_angle(rad):
    """metrics_utils.cc NormalizeAngle: a float64 angle wrapped to [-pi, pi), C++ arithmetic."""
    x = rad - (-_PI)
    x_div_y = x * (1.0 / _TWO_PI)
    truncated = np.trunc(x_div_y)
    modulo = x - truncated * _TWO_PI
    shifted = _TWO_PI + modulo
    if modulo >= 0.0:
        r = modulo
    elif shifted >= _TWO_PI:
        r = 0.0
    else:
        r = shifted
    return r + (-_PI)


@njit(cache=True)
def heading_accuracy(pd_heading, gt_heading):
    """float64 headings (float32 values) -> float32 accuracy (ComputeHeadingAccuracy)."""
    a = np.float32(normalize_angle(pd_heading))
    b = np.float32(normalize_angle(gt_heading))
    diff = np.float32(abs(a - b))
    if np.float64(diff) > _PI:
        diff = np.float32(2.0 * _PI - np.float64(diff))
    acc = 1.0 - np.float64(diff) / _PI
    acc = max(0.0, acc)
    acc = min(1.0, acc)
    return np.float32(acc)


@njit(cache=True)
def match_weights(pd_boxes, gt_boxes, thr):
    """(P, 7), (G, 7) float64 -> (P, G) float32 IoU and (P, G) int64 Hungarian edge weights."""
    n_pd = pd_boxes.shape[0]
    n_gt = gt_boxes.shape[0]
    iou = np.zeros((n_pd, n_gt), np.float32)
    weight = np.zeros((n_pd, n_gt), np.int64)
    if n_pd == 0 or n_gt == 0:
        return iou, weight
    cp = box_corners(pd_boxes)
    cg = box_corners(gt_boxes)
    bp = corner_bboxes(cp)
    bg = corner_bboxes(cg)
    fp = box_prefilter(pd_boxes, cp)
    fg = box_prefilter(gt_boxes, cg)
    buf = np.empty((MAX_INTER, 2))
    for i in range(n_pd):
        for j in range(n_gt):
            if not may_overlap(fp, i, fg, j):
                continue
            v = np.float32(iou3d_pair(pd_boxes, cp, bp, i, gt_boxes, cg, bg, j, buf))
            iou[i, j] = v
            if v >= thr:
                q = np.float32(v * KMAX_IOU)
                weight[i, j] = np.int64(math.floor(np.float64(q) + 0.5))  # round half away (q > 0)
    return iou, weight


@njit(cache=True)
def count_frame_class(pd_boxes, pd_scores, gt_boxes, gt_diff, thr, cutoffs, tp, fp, fn1, fn2, sha):
    """Counts one frame and one object type at every cut-off into tp/fp/fn1/fn2 (K,) int64 and
    sha (K,) float32.

    pd_boxes (P, 7) float64, pd_scores (P,) float32, gt_boxes (G, 7) float64, gt_diff (G,) int64
    in {1, 2}, thr float32, cutoffs (K,) float32 ascending.
    """
    n_pd = pd_boxes.shape[0]
    n_gt = gt_boxes.shape[0]
    n_l1 = 0
    for j in range(n_gt):
        if gt_diff[j] <= 1:
            n_l1 += 1
    iou, weight = match_weights(pd_boxes, gt_boxes, thr)
    row_has_edge = np.zeros(n_pd, np.bool_)
    for i in range(n_pd):
        for j in range(n_gt):
            if weight[i, j] > 0:
                row_has_edge[i] = True
    sub = np.empty(n_pd, np.int64)
    gt_matched = np.zeros(n_gt, np.bool_)
    n_max = max(n_pd, n_gt, 1)
    edge = np.zeros((n_max, n_max), np.int64)
    perm = np.empty(n_max, np.int64)
    ws_int = np.empty((7, n_max), np.int64)
    ws_bool = np.empty((2, n_max), np.bool_)
    prev_m = -1
    for k in range(cutoffs.shape[0]):
        m = 0
        any_edge = False
        for i in range(n_pd):
            if pd_scores[i] >= cutoffs[k]:
                sub[m] = i
                m += 1
                any_edge = any_edge or row_has_edge[i]
        if m == prev_m:
            # Subsets are nested, so the same size is the same subset and the same matching.
            tp[k] = tp[k - 1]
            fp[k] = fp[k - 1]
            fn1[k] = fn1[k - 1]
            fn2[k] = fn2[k - 1]
            sha[k] = sha[k - 1]
            continue
        prev_m = m
        if not any_edge:
            tp[k] = 0
            fp[k] = m
            fn1[k] = n_l1
            fn2[k] = n_gt
            sha[k] = np.float32(0.0)
            continue
        n = max(m, n_gt)
        # edge is all zeros between calls: only rows with a matchable pair are written (and
        # cleared again below); padding and zero rows stay 0 as HungarianMatcher::Match sets.
        for r in range(m):
            if row_has_edge[sub[r]]:
                for j in range(n_gt):
                    edge[r, j] = weight[sub[r], j]
        hungarian_into(n, edge, perm, ws_int, ws_bool)
        for r in range(m):
            if row_has_edge[sub[r]]:
                for j in range(n_gt):
                    edge[r, j] = 0
        n_tp = 0
        n_fp = 0
        s = np.float32(0.0)
        gt_matched[:] = False
        for r in range(m):
            j = perm[r]
            i = sub[r]
            if j < n_gt and iou[i, j] >= thr:
                n_tp += 1
                s = np.float32(s + heading_accuracy(pd_boxes[i, 6], gt_boxes[j, 6]))
                gt_matched[j] = True
            else:
                n_fp += 1
        c1 = 0
        c2 = 0
        for j in range(n_gt):
            if not gt_matched[j]:
                c2 += 1
                if gt_diff[j] <= 1:
                    c1 += 1
        tp[k] = n_tp
        fp[k] = n_fp
        fn1[k] = c1
        fn2[k] = c2
        sha[k] = s


@njit(cache=True)
def evaluate_frames(gt_boxes, gt_diff, gt_off, pd_boxes, pd_scores, pd_off, thr, cutoffs):
    """Sums the per-frame counts over frames, in frame order (single-threaded).

    Rows are grouped by (frame, class): gt_off / pd_off (F, C + 1) int64 give each group's row
    range. gt_boxes (NG, 7) float64, gt_diff (NG,) int64, pd_boxes (NP, 7) float64, pd_scores
    (NP,) float32, thr (C,) float32, cutoffs (K,) float32. Returns tp, fp, fn_l1, fn_l2 (C, K)
    int64 and sum_ha (C, K) float32.
    """
    n_frames = gt_off.shape[0]
    n_cls = thr.shape[0]
    n_cut = cutoffs.shape[0]
    tp = np.zeros((n_cls, n_cut), np.int64)
    fp = np.zeros((n_cls, n_cut), np.int64)
    fn1 = np.zeros((n_cls, n_cut), np.int64)
    fn2 = np.zeros((n_cls, n_cut), np.int64)
    sha = np.zeros((n_cls, n_cut), np.float32)
    f_tp = np.zeros(n_cut, np.int64)
    f_fp = np.zeros(n_cut, np.int64)
    f_fn1 = np.zeros(n_cut, np.int64)
    f_fn2 = np.zeros(n_cut, np.int64)
    f_sha = np.zeros(n_cut, np.float32)
    for f in range(n_frames):
        for c in range(n_cls):
            g0 = gt_off[f, c]
            g1 = gt_off[f, c + 1]
            p0 = pd_off[f, c]
            p1 = pd_off[f, c + 1]
            if g0 == g1 and p0 == p1:
                continue
            count_frame_class(
                pd_boxes[p0:p1],
                pd_scores[p0:p1],
                gt_boxes[g0:g1],
                gt_diff[g0:g1],
                thr[c],
                cutoffs,
                f_tp,
                f_fp,
                f_fn1,
                f_fn2,
                f_sha,
            )
            for k in range(n_cut):
                tp[c, k] += f_tp[k]
                fp[c, k] += f_fp[k]
                fn1[c, k] += f_fn1[k]
                fn2[c, k] += f_fn2[k]
                # MergeDetectionMeasurement: float32 sums, frame after frame
                sha[c, k] = np.float32(sha[c, k] + f_sha[k])
    return tp, fp, fn1, fn2, sha
