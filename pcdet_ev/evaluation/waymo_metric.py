"""Waymo Open Dataset detection AP / APH (LEVEL_1 / LEVEL_2), equal to the official TF op.

`compute_waymo_metrics` returns what `waymo_open_dataset`'s `py_metrics_ops.detection_metrics`
returns (to the float32 bit) under the configuration OpenPCDet and Ev-3DOD use: OBJECT_TYPE
breakdown, difficulty levels 1 and 2, TYPE_HUNGARIAN matcher, TYPE_3D boxes, iou_thresholds
[0, 0.7, 0.5, 0.5, 0.5] (unknown, vehicle, pedestrian, sign, cyclist), score cut-offs
0.00, 0.01, ..., 0.99, 1.0, desired_recall_delta 0.05. No TensorFlow is needed.

Where each rule comes from (waymo-research/waymo-open-dataset, src/waymo_open_dataset/):
- Ground truth preparation, `metrics/tools/compute_detection_metrics_main.cc::main` (OpenPCDet's
  `waymo_eval.py` does the same): boxes with `num_points_in_gt <= 0` are dropped; a difficulty of
  0 (unknown / absent) becomes LEVEL_2 if the box has <= 5 points, else LEVEL_1; an annotated
  level (1 or 2) is kept. Objects whose name is not in `class_names` are left out, as OpenPCDet
  does (the OBJECT_TYPE breakdown keeps types apart anyway).
- Inputs, `metrics/ops/utils.cc::ParseObjectFromTensors`: boxes and scores are float32 tensors,
  boxes widened to double; frames are processed per frame id (`detection_metrics_ops.cc`), here
  the index in the list, and merged in that order.
- IoU: `metrics/iou.cc`, `math/polygon2d.cc`, `math/box2d.cc` (see `ops/waymo_eval/box_iou.py`).
- Matching and counting: `metrics/matcher.cc`, `metrics/hungarian.cc`, `metrics/metrics_utils.cc`
  (`BuildSubsets`, `ComputeHeadingAccuracy`, `IsDetectionFN`), `metrics/detection_metrics.cc`
  (`ComputeDetectionMeasurementFromMatchingResult`) (see `ops/waymo_eval/matching.py`).
- Precision / recall, `metrics/detection_metrics.cc::ToDetectionMetrics`, float32: P = TP / (TP +
  FP) (0 if TP + FP = 0), heading-weighted P_H = sum_ha / (TP + FP), R = TP / (TP + FN) (0 if
  TP + FN = 0), the same R for APH; where R = 0, P = P_H = 1.
- AP, `metrics/metrics_utils.cc::ComputeMeanAveragePrecision`: the recall -> max precision map
  seeded with {0: 1}; walked from high to low recall with a running max precision; gaps wider
  than delta + 1e-6 are filled every delta from the previous (higher) recall; the walk starts at
  the smallest recall, so nothing is added above the largest recall reached; the recall-0 entry
  takes the precision of the next one; trapezoid integration (each step in double, stored in
  float32). A class without any ground truth therefore gets AP = APH = 0, and AP may come out
  one float32 step above 1, as the op's does.

Not reproduced: OpenPCDet's wrapper quirks that change the inputs before the op (sigmoid of
scores when max > 1, `limit_period` on headings, the 1000 m distance mask): pass the boxes and
scores you want scored.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Sequence, Tuple

import numpy as np

from ..ops.waymo_eval import evaluate_frames
from ..utils.array_utils import as_numpy

# label.proto Label::Type; the OBJECT_TYPE breakdown has one shard per type 1..4.
WAYMO_TYPES = {"Vehicle": 1, "Pedestrian": 2, "Sign": 3, "Cyclist": 4}
_TYPE_KEYS = {1: "VEHICLE", 2: "PEDESTRIAN", 3: "SIGN", 4: "CYCLIST"}
IOU_THRESHOLDS = np.array([0.0, 0.7, 0.5, 0.5, 0.5], np.float32)  # indexed by type
# OpenPCDet's config: x * 0.01 in double, stored in the proto as float.
SCORE_CUTOFFS = np.array([x * 0.01 for x in range(100)] + [1.0], np.float32)
DESIRED_RECALL_DELTA = np.float32(0.05)
_K_ERROR = np.float32(1e-6)
LEVEL_2_MAX_POINTS = 5  # compute_detection_metrics_main.cc kDetectionLevel2NumPointsThreshold


def breakdown_name(class_name: str, level: int) -> str:
    """'Vehicle', 1 -> 'OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1' (the op's breakdown naming)."""
    return f"OBJECT_TYPE_TYPE_{_TYPE_KEYS[WAYMO_TYPES[class_name]]}_LEVEL_{level}"


def _check_class_names(class_names: Sequence[str]) -> List[str]:
    names = [str(c) for c in class_names]
    if not names:
        raise ValueError("class_names: expected at least one class")
    for c in names:
        if c not in WAYMO_TYPES:
            raise ValueError(
                f"class_names: unknown class {c!r}; expected some of {list(WAYMO_TYPES)}"
            )
    if len(set(names)) != len(names):
        raise ValueError(f"class_names: duplicate entries in {names}")
    return names


def _field(anno: Any, key: str, where: str) -> Any:
    if not isinstance(anno, Mapping):
        raise ValueError(f"{where}: expected a dict, got {type(anno).__name__}")
    if key not in anno:
        raise ValueError(f"{where}: missing field {key!r}")
    return anno[key]


def _names(anno: Mapping, where: str) -> np.ndarray:
    names = np.asarray(_field(anno, "name", where))
    if names.ndim != 1:
        raise ValueError(f"{where}['name']: expected shape (N,), got {names.shape}")
    if names.size == 0:
        return np.zeros(0, "<U1")
    if names.dtype.kind not in "USO":
        raise ValueError(f"{where}['name']: expected strings, got dtype {names.dtype}")
    return names.astype(str) if names.dtype.kind != "U" else names


def _boxes(anno: Mapping, key: str, where: str, n: int) -> np.ndarray:
    name = f"{where}[{key!r}]"
    boxes = as_numpy(_field(anno, key, where), name)
    if n == 0 and boxes.size == 0:
        return np.zeros((0, 7), np.float32)
    if boxes.ndim != 2 or boxes.shape[1] < 7 or boxes.shape[0] != n:
        raise ValueError(f"{name}: expected shape ({n}, >=7), got {tuple(boxes.shape)}")
    if boxes.dtype.kind not in "fiu":
        raise ValueError(f"{name}: expected numbers, got dtype {boxes.dtype}")
    return boxes[:, :7]


def _vector(anno: Mapping, key: str, where: str, n: int) -> np.ndarray:
    name = f"{where}[{key!r}]"
    arr = as_numpy(_field(anno, key, where), name).reshape(-1)
    if arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} values, got {arr.shape[0]}")
    if n and arr.dtype.kind not in "fiub":
        raise ValueError(f"{name}: expected numbers, got dtype {arr.dtype}")
    return arr


def _first_bad_frame(bad: np.ndarray, frame: np.ndarray) -> int:
    return int(frame[np.argmax(bad)])


def _collect(
    annos: Sequence[Mapping], arg: str, box_key: str, vec_keys: Tuple[str, ...]
) -> Dict[str, np.ndarray]:
    """Checks each frame's fields and concatenates them; 'frame' holds each row's frame index."""
    names, boxes, counts = [], [], []
    vecs: Dict[str, list] = {k: [] for k in vec_keys}
    for f, anno in enumerate(annos):
        where = f"{arg}[{f}]"
        nm = _names(anno, where)
        n = nm.shape[0]
        names.append(nm)
        boxes.append(_boxes(anno, box_key, where, n))
        for key in vec_keys:
            if key == "difficulty" and anno.get("difficulty") is None:
                vecs[key].append(np.zeros(n, np.int64))
            else:
                vecs[key].append(_vector(anno, key, where, n))
        counts.append(n)
    out = {
        "name": np.concatenate(names) if names else np.zeros(0, "<U1"),
        "box": np.concatenate(boxes).astype(np.float32) if boxes else np.zeros((0, 7), np.float32),
        "frame": np.repeat(np.arange(len(counts)), counts),
    }
    for key in vec_keys:
        out[key] = np.concatenate(vecs[key]) if vecs[key] else np.zeros(0)
    bad = ~np.isfinite(out["box"]).all(axis=1)
    if bad.any():
        f = _first_bad_frame(bad, out["frame"])
        raise ValueError(f"{arg}[{f}][{box_key!r}]: boxes must be finite (as float32)")
    return out


def _group(
    frame: np.ndarray, cls: np.ndarray, n_frames: int, n_cls: int
) -> Tuple[np.ndarray, np.ndarray]:
    """Stable order of the rows by (frame, class) and the (F, C + 1) row offsets of each group."""
    key = frame * n_cls + cls
    order = np.argsort(key, kind="stable")
    bounds = np.searchsorted(key[order], np.arange(n_frames * n_cls + 1))
    off = np.empty((n_frames, n_cls + 1), np.int64)
    off[:, :n_cls] = bounds[:-1].reshape(n_frames, n_cls)
    off[:, n_cls] = bounds[n_cls::n_cls]
    return order, off


def _class_index(names: np.ndarray, class_names: List[str]) -> np.ndarray:
    cls = np.full(names.shape[0], -1, np.int64)
    for i, c in enumerate(class_names):
        cls[names == c] = i
    return cls


def _prepare(
    gt_annos: Sequence[Mapping], det_annos: Sequence[Mapping], class_names: List[str]
) -> Tuple[Dict[str, np.ndarray], Dict[str, np.ndarray]]:
    """Validates and flattens the annotations; rows are grouped by (frame, class), stably."""
    if len(gt_annos) != len(det_annos):
        raise ValueError(
            f"gt_annos / det_annos: expected the same number of frames, "
            f"got {len(gt_annos)} and {len(det_annos)}"
        )
    n_frames = len(gt_annos)
    n_cls = len(class_names)
    gt = _collect(gt_annos, "gt_annos", "gt_boxes_lidar", ("num_points_in_gt", "difficulty"))
    det = _collect(det_annos, "det_annos", "boxes_lidar", ("score",))

    diff = gt["difficulty"]
    bad = ~np.isin(diff, (0, 1, 2))
    if bad.any():
        f = _first_bad_frame(bad, gt["frame"])
        raise ValueError(
            f"gt_annos[{f}]['difficulty']: expected 0 (unknown), 1 or 2, got {diff[bad][0]}"
        )
    diff = diff.astype(np.int64)
    points = gt["num_points_in_gt"]
    unknown = diff == 0
    diff = np.where(unknown & (points <= LEVEL_2_MAX_POINTS), 2, diff)
    diff = np.where(unknown & (points > LEVEL_2_MAX_POINTS), 1, diff)
    cls = _class_index(gt["name"], class_names)
    keep = (cls >= 0) & (points > 0)
    order, gt_off = _group(gt["frame"][keep], cls[keep], n_frames, n_cls)
    gt_out = {
        "box": np.ascontiguousarray(gt["box"][keep][order], dtype=np.float64),
        "diff": np.ascontiguousarray(diff[keep][order], dtype=np.int64),
        "off": gt_off,
    }

    scores = det["score"].astype(np.float32)
    bad = ~np.isfinite(scores)
    if bad.any():
        f = _first_bad_frame(bad, det["frame"])
        raise ValueError(f"det_annos[{f}]['score']: scores must be finite (as float32)")
    cls = _class_index(det["name"], class_names)
    keep = cls >= 0
    order, pd_off = _group(det["frame"][keep], cls[keep], n_frames, n_cls)
    pd_out = {
        "box": np.ascontiguousarray(det["box"][keep][order], dtype=np.float64),
        "score": np.ascontiguousarray(scores[keep][order]),
        "off": pd_off,
    }
    return gt_out, pd_out


def compute_waymo_measurements(
    gt_annos: Sequence[Mapping[str, Any]],
    det_annos: Sequence[Mapping[str, Any]],
    class_names: Sequence[str] = ("Vehicle", "Pedestrian", "Cyclist"),
) -> Dict[str, Any]:
    """Counts summed over frames at every score cut-off, the op's `precision_recall` inputs.

    gt_annos / det_annos: as `compute_waymo_metrics`. Returns {"class_names", "score_cutoffs"
    (K,) float32, "tp", "fp" (C, K) int64, "fn" (C, 2, K) int64 for LEVEL_1 / LEVEL_2, "sum_ha"
    (C, K) float32}.
    """
    names = _check_class_names(class_names)
    gt, pd = _prepare(gt_annos, det_annos, names)
    thr = np.array([IOU_THRESHOLDS[WAYMO_TYPES[c]] for c in names], np.float32)
    n_cut = SCORE_CUTOFFS.shape[0]
    if gt["off"].shape[0] == 0:
        zeros = np.zeros((len(names), n_cut), np.int64)
        tp, fp, fn1, fn2, sha = zeros, zeros, zeros, zeros, np.zeros_like(zeros, np.float32)
    else:
        tp, fp, fn1, fn2, sha = evaluate_frames(
            gt["box"], gt["diff"], gt["off"], pd["box"], pd["score"], pd["off"], thr, SCORE_CUTOFFS
        )
    return {
        "class_names": names,
        "score_cutoffs": SCORE_CUTOFFS.copy(),
        "tp": tp,
        "fp": fp,
        "fn": np.stack([fn1, fn2], axis=1),
        "sum_ha": sha,
    }


def precision_recall(
    tp: np.ndarray, fp: np.ndarray, fn: np.ndarray, sum_ha: np.ndarray
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K,) counts, sum_ha (K,) float32 -> precision, heading precision, recall (K,) float32."""
    tp = np.asarray(tp, np.int64)
    tp_fp = tp + np.asarray(fp, np.int64)
    tp_fn = tp + np.asarray(fn, np.int64)
    den_p = np.maximum(tp_fp, 1).astype(np.float32)
    den_r = np.maximum(tp_fn, 1).astype(np.float32)
    tp32 = tp.astype(np.float32)
    prec = np.where(tp_fp > 0, tp32 / den_p, np.float32(0.0)).astype(np.float32)
    prec_h = np.where(tp_fp > 0, np.asarray(sum_ha, np.float32) / den_p, np.float32(0.0))
    prec_h = prec_h.astype(np.float32)
    rec = np.where(tp_fn > 0, tp32 / den_r, np.float32(0.0)).astype(np.float32)
    zero_recall = rec == 0.0
    prec[zero_recall] = 1.0
    prec_h[zero_recall] = 1.0
    return prec, prec_h, rec


def mean_average_precision(
    precisions: np.ndarray, recalls: np.ndarray, delta: np.float32 = DESIRED_RECALL_DELTA
) -> np.float32:
    """(K,) float32 precisions and recalls -> float32 AP (ComputeMeanAveragePrecision)."""
    f32 = np.float32
    if len(precisions) == 0:
        return f32(0.0)
    best: Dict[float, np.float32] = {0.0: f32(1.0)}
    for p, r in zip(np.asarray(precisions, f32), np.asarray(recalls, f32)):
        key = float(r)
        best[key] = max(best.get(key, f32(0.0)), p)
    keys = sorted(best)
    gap = f32(f32(delta) + _K_ERROR)
    last_recall = f32(keys[0])
    max_precision = f32(0.0)
    curve: List[List[np.float32]] = []  # [precision, recall], recall descending
    for key in reversed(keys):
        r = f32(key)
        while f32(last_recall - r) > gap:
            last_recall = f32(last_recall - f32(delta))
            curve.append([max_precision, last_recall])
        max_precision = max(best[key], max_precision)
        curve.append([max_precision, r])
        last_recall = r
    if len(curve) >= 2:
        curve[-1][0] = curve[-2][0]
    ap = f32(0.0)
    for i in range(1, len(curve)):
        dr = float(f32(curve[i - 1][1] - curve[i][1]))
        sp = float(f32(curve[i - 1][0] + curve[i][0]))
        ap = f32(float(ap) + 0.5 * dr * sp)
    return ap


def metrics_from_measurements(meas: Mapping[str, Any]) -> Dict[str, float]:
    """`compute_waymo_measurements` output -> the flat AP / APH dict of `compute_waymo_metrics`."""
    out: Dict[str, float] = {}
    means: Dict[str, List[float]] = {"mAP_L1": [], "mAPH_L1": [], "mAP_L2": [], "mAPH_L2": []}
    for c, name in enumerate(meas["class_names"]):
        for li, level in enumerate((1, 2)):
            prec, prec_h, rec = precision_recall(
                meas["tp"][c], meas["fp"][c], meas["fn"][c, li], meas["sum_ha"][c]
            )
            ap = float(mean_average_precision(prec, rec))
            aph = float(mean_average_precision(prec_h, rec))
            key = breakdown_name(name, level)
            out[f"{key}/AP"] = ap
            out[f"{key}/APH"] = aph
            means[f"mAP_L{level}"].append(ap)
            means[f"mAPH_L{level}"].append(aph)
    for key, vals in means.items():
        out[key] = float(np.mean(vals))
    return out


def compute_waymo_metrics(
    gt_annos: Sequence[Mapping[str, Any]],
    det_annos: Sequence[Mapping[str, Any]],
    class_names: Sequence[str] = ("Vehicle", "Pedestrian", "Cyclist"),
) -> Dict[str, float]:
    """Waymo AP / APH at LEVEL_1 and LEVEL_2 per class, plus their means over class_names.

    gt_annos: one dict per frame with `name (G,) str`, `gt_boxes_lidar (G, >=7)` [x, y, z, dx,
    dy, dz, heading], `num_points_in_gt (G,)` and optionally `difficulty (G,) int` (0 = by point
    count, 1, 2). det_annos: as many dicts with `name (K,) str`, `score (K,)` and `boxes_lidar
    (K, 7)`. Boxes and scores are used as float32. Returns {'OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1/AP':
    ..., '.../APH', ..._LEVEL_2/..., 'mAP_L1', 'mAPH_L1', 'mAP_L2', 'mAPH_L2'}; invalid input
    raises ValueError naming the frame and the field.
    """
    return metrics_from_measurements(compute_waymo_measurements(gt_annos, det_annos, class_names))
