"""The 100 FPS blind-time evaluation protocol of Ev-3DOD, pooled and per elapsed time.

Every (active frame, t) pair with t in BLIND_TIMES = 0.0, 0.1, ..., 0.9 (fractions of the active
period) is one evaluation frame. GT comes from the 100 FPS infos (Ev-Waymo
``{seq}_interpolate_fov_bbox_lidar_check.pkl``): ``info["annos"]`` is a list with one anno dict per
label time, and the boxes at every t are in the LiDAR frame of the active timestamp.

``evaluate_blind_time`` returns the Waymo AP/APH (L1/L2) pooled over all pairs (what the paper's
tables report; the official Ev-3DOD code pools the same way) and for each t on its own (the paper's
Fig. 7; the official code has no such breakdown).

Prediction format (a list of dicts, one per (frame, t); docs/EVALUATION.md):
    frame_id    str, ``frame_id_of(info)`` of the active frame
    time_index  int in [0, len(annos)), or ``t`` float (the label time); either or both
    name        (K,) str class names
    score       (K,) float scores
    boxes_lidar (K, 7 + C) float [x, y, z, dx, dy, dz, heading] in the active LiDAR frame
A (frame, t) without a prediction counts as "no detections" (warned, counted); predictions for
frames or times that are not evaluated are ignored (warned, counted).
"""

from __future__ import annotations

import warnings
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..tracking.detections import check_box_array, check_detections, check_field_1d

# frame ids / label times live in utils.frames (datasets use them too); re-exported here
from ..utils.frames import BLIND_TIMES, frame_id_of, index_to_time, time_to_index

DEFAULT_CLASSES: Tuple[str, ...] = ("Vehicle", "Pedestrian", "Cyclist")

MetricFn = Callable[[List[dict], List[dict], Sequence[str]], Dict[str, float]]
PredKey = Tuple[str, int]


def prediction_time_index(pred: Mapping[str, Any], where: str, num_steps: int = 10) -> int:
    """The label index of one prediction entry, from `time_index` and/or `t` (they must agree)."""
    index = None
    if "time_index" in pred:
        raw = pred["time_index"]
        if isinstance(raw, (bool, np.bool_)) or not isinstance(raw, (int, np.integer)):
            raise ValueError(f"{where}: field 'time_index': expected an int, got {raw!r}")
        index = int(raw)
        if not 0 <= index < num_steps:
            raise ValueError(f"{where}: field 'time_index': {index} outside [0, {num_steps - 1}]")
    if "t" in pred:
        try:
            from_t = time_to_index(float(pred["t"]), num_steps)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: field 't': {err}") from err
        if index is not None and from_t != index:
            raise ValueError(
                f"{where}: field 't' = {pred['t']} disagrees with 'time_index' = {index}"
            )
        index = from_t
    if index is None:
        raise ValueError(f"{where}: needs a 'time_index' (0..{num_steps - 1}) or a 't' field")
    return index


def validate_predictions(
    predictions: Sequence[Mapping[str, Any]], num_steps: int = 10
) -> Dict[PredKey, Dict[str, np.ndarray]]:
    """Checks a prediction list (module docstring) and indexes it by (frame_id, time_index).

    Raises ValueError naming the entry, its frame and the field; a repeated (frame, t) is an error.
    """
    if isinstance(predictions, Mapping) or not isinstance(predictions, (list, tuple)):
        raise ValueError(
            f"predictions: expected a list of dicts (one per frame and time), "
            f"got {type(predictions).__name__}"
        )
    out: Dict[PredKey, Dict[str, np.ndarray]] = {}
    for i, pred in enumerate(predictions):
        where = f"predictions[{i}]"
        if not isinstance(pred, Mapping):
            raise ValueError(f"{where}: expected a dict, got {type(pred).__name__}")
        if "frame_id" not in pred:
            raise ValueError(f"{where}: missing field 'frame_id'")
        frame_id = str(pred["frame_id"])
        where = f"predictions[{i}] (frame '{frame_id}')"
        index = prediction_time_index(pred, where, num_steps)
        where = f"predictions[{i}] (frame '{frame_id}', time_index {index})"
        key = (frame_id, index)
        if key in out:
            raise ValueError(f"{where}: a second prediction for this frame and time")
        out[key] = check_detections(pred, where)
    return out


def make_prediction(
    frame_id: str, time_index: int, name: Any, score: Any, boxes_lidar: Any, num_steps: int = 10
) -> Dict[str, Any]:
    """One prediction entry; name (K,) str, score (K,) float, boxes_lidar (K, 7 + C) float."""
    det = check_detections(
        {"name": name, "score": score, "boxes_lidar": boxes_lidar},
        f"prediction (frame '{frame_id}', time_index {time_index})",
    )
    return {
        "frame_id": str(frame_id),
        "time_index": int(time_index),
        "t": index_to_time(int(time_index), num_steps),
        **det,
    }


def prediction_from_output(
    frame_id: str,
    time_index: int,
    output: Mapping[str, Any],
    class_names: Sequence[str],
    num_steps: int = 10,
) -> Dict[str, Any]:
    """A prediction entry from one detector output {pred_boxes (K, 7), pred_scores (K,),
    pred_labels (K,) int, 1-based indices into class_names}."""
    where = f"output (frame '{frame_id}', time_index {time_index})"
    for field in ("pred_boxes", "pred_scores", "pred_labels"):
        if field not in output:
            raise ValueError(f"{where}: missing field '{field}'")
    labels = check_field_1d(output["pred_labels"], where, "pred_labels", None).astype(np.int64)
    if len(labels) and (labels.min() < 1 or labels.max() > len(class_names)):
        raise ValueError(
            f"{where}: field 'pred_labels': expected 1-based labels in [1, {len(class_names)}] "
            f"({list(class_names)}), got range [{labels.min()}, {labels.max()}]"
        )
    names = np.asarray(list(class_names), dtype=str)[labels - 1] if len(labels) else []
    return make_prediction(
        frame_id,
        time_index,
        np.asarray(names, dtype=str),
        output["pred_scores"],
        output["pred_boxes"],
        num_steps,
    )


def _gt_anno(info: Mapping[str, Any], index: int, where: str) -> Dict[str, np.ndarray]:
    annos = info.get("annos")
    if isinstance(annos, Mapping):
        raise ValueError(
            f"{where}: 'annos' is one dict, as in the 10 FPS infos; blind-time evaluation needs "
            "the 100 FPS infos ({seq}_interpolate_fov_bbox_lidar_check.pkl: a list of anno dicts)"
        )
    if not isinstance(annos, (list, tuple)):
        raise ValueError(f"{where}: missing field 'annos' (a list of anno dicts, one per t)")
    if index >= len(annos):
        raise ValueError(f"{where}: 'annos' has {len(annos)} entries, time_index {index} needed")
    anno = annos[index]
    where = f"{where}: annos[{index}]"
    if not isinstance(anno, Mapping):
        raise ValueError(f"{where}: expected a dict, got {type(anno).__name__}")
    for field in ("name", "gt_boxes_lidar", "num_points_in_gt"):
        if field not in anno:
            raise ValueError(f"{where}: missing field '{field}' (has {sorted(map(str, anno))})")
    boxes = check_box_array(anno["gt_boxes_lidar"], where, "gt_boxes_lidar")
    out = {
        "name": check_field_1d(anno["name"], where, "name", len(boxes)).astype(str),
        "gt_boxes_lidar": boxes,
        "num_points_in_gt": check_field_1d(
            anno["num_points_in_gt"], where, "num_points_in_gt", len(boxes)
        ).astype(np.int64),
    }
    if "difficulty" in anno and anno["difficulty"] is not None:
        out["difficulty"] = check_field_1d(
            anno["difficulty"], where, "difficulty", len(boxes)
        ).astype(np.int64)
    return out


def _empty_detections() -> Dict[str, np.ndarray]:
    return {
        "name": np.zeros(0, dtype=str),
        "score": np.zeros(0, dtype=np.float64),
        "boxes_lidar": np.zeros((0, 7), dtype=np.float64),
    }


def num_label_steps(gt_infos: Sequence[Mapping[str, Any]]) -> int:
    """Labels per interval of the 100 FPS infos (10 for Ev-Waymo); all infos must agree."""
    steps = set()
    for i, info in enumerate(gt_infos):
        where = f"gt_infos[{i}]"
        if not isinstance(info, Mapping):
            raise ValueError(f"{where}: expected an info dict, got {type(info).__name__}")
        annos = info.get("annos")
        if not isinstance(annos, (list, tuple)):
            _gt_anno(info, 0, f"{where} (frame '{frame_id_of(info)}')")  # says what is wrong
        if len(annos) == 0:
            raise ValueError(f"{where}: 'annos' is an empty list (one anno dict per t expected)")
        steps.add(len(annos))
    if len(steps) > 1:
        raise ValueError(f"gt_infos: infos have different numbers of label times {sorted(steps)}")
    return steps.pop() if steps else len(BLIND_TIMES)


def build_eval_lists(
    gt_infos: Sequence[Mapping[str, Any]],
    predictions: Sequence[Mapping[str, Any]],
    times: Sequence[float] = BLIND_TIMES,
    *,
    warn: bool = True,
    class_names: Sequence[str] = (),
) -> Tuple[List[List[dict]], List[List[dict]], Dict[str, Any]]:
    """GT and detection lists per time for the metric, sample-major as the official code.
    A detection named neither as a GT box of the split nor as one of `class_names` is refused
    (ValueError naming the entry, the field and the name: 'vehicle', 'Truck' would score 0).

    Returns (gt_by_time, det_by_time, counts): gt_by_time[j][f] is the GT of frame f at times[j]
    {name, gt_boxes_lidar, num_points_in_gt[, difficulty]}, det_by_time[j][f] its detections
    {name, score, boxes_lidar (K, 7)}; counts has frames, times, pairs, missing_predictions,
    extra_predictions.
    """
    if not isinstance(gt_infos, (list, tuple)):
        raise ValueError(f"gt_infos: expected a list of info dicts, got {type(gt_infos).__name__}")
    num_steps = num_label_steps(gt_infos)
    indices = [time_to_index(t, num_steps) for t in times]
    if len(set(indices)) != len(indices):
        raise ValueError(f"times: repeated label times in {list(times)}")
    preds = validate_predictions(predictions, num_steps)
    frame_ids = []
    seen = set()
    for i, info in enumerate(gt_infos):
        frame_id = frame_id_of(info)
        if frame_id in seen:
            raise ValueError(f"gt_infos[{i}]: frame '{frame_id}' appears twice")
        seen.add(frame_id)
        frame_ids.append(frame_id)
    if preds and not any(key[0] in seen for key in preds):
        example = next(iter(preds))[0]
        raise ValueError(
            f"predictions: none of the {len(preds)} entries names a GT frame "
            f"(e.g. prediction frame '{example}' vs GT frame '{frame_ids[0] if frame_ids else ''}')"
        )
    gt_by_time: List[List[dict]] = [[] for _ in indices]
    det_by_time: List[List[dict]] = [[] for _ in indices]
    used = set()
    missing = []
    for i, (info, frame_id) in enumerate(zip(gt_infos, frame_ids)):
        for j, index in enumerate(indices):
            gt_by_time[j].append(_gt_anno(info, index, f"gt_infos[{i}] (frame '{frame_id}')"))
            det = preds.get((frame_id, index))
            if det is None:
                missing.append((frame_id, index))
                det = _empty_detections()
            else:
                used.add((frame_id, index))
            det_by_time[j].append(det)
    _check_names(gt_by_time, det_by_time, frame_ids, indices, class_names)
    extra = len(preds) - len(used)
    if warn and missing:
        warnings.warn(
            f"blind-time evaluation: {len(missing)} of {len(frame_ids) * len(indices)} (frame, t) "
            f"pairs have no prediction and count as no detections (first: frame "
            f"'{missing[0][0]}', time_index {missing[0][1]})",
            stacklevel=3,
        )
    if warn and extra:
        warnings.warn(
            f"blind-time evaluation: {extra} predictions name frames or times that are not "
            "evaluated and are ignored",
            stacklevel=3,
        )
    counts = {
        "frames": len(frame_ids),
        "times": len(indices),
        "pairs": len(frame_ids) * len(indices),
        "missing_predictions": len(missing),
        "extra_predictions": extra,
    }
    return gt_by_time, det_by_time, counts


def _check_names(gt_by_time, det_by_time, frame_ids, indices, class_names) -> None:
    """Every detection's name is a GT class of the split or one of class_names."""
    known = {str(c) for c in class_names}
    for gts in gt_by_time:
        for gt in gts:
            known.update(np.asarray(gt["name"]).astype(str).tolist())
    for j, dets in enumerate(det_by_time):
        for f, det in enumerate(dets):
            names = np.asarray(det["name"]).astype(str)
            unknown = sorted(set(names.tolist()) - known)
            if not unknown:
                continue
            name = unknown[0]
            near = [k for k in sorted(known) if k.lower() == name.lower()]
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise ValueError(
                f"predictions (frame '{frame_ids[f]}', time_index {indices[j]}): field 'name': "
                f"{name!r} is not a class of the GT or the evaluation ({sorted(known)}){hint}"
            )


def _class_counts(annos: Sequence[dict], key: str, class_names: Sequence[str]) -> Dict[str, int]:
    out = {}
    for cls in class_names:
        total = 0
        for anno in annos:
            mask = anno["name"] == cls
            if key == "gt_boxes_lidar":
                # The metric drops GT without LiDAR points; count what it scores.
                mask &= anno["num_points_in_gt"] > 0
            total += int(mask.sum())
        out[cls] = total
    return out


def _default_metric_fn() -> MetricFn:
    from .waymo_metric import compute_waymo_metrics

    return compute_waymo_metrics


def evaluate_blind_time(
    gt_infos: Sequence[Mapping[str, Any]],
    predictions: Sequence[Mapping[str, Any]],
    class_names: Sequence[str] = DEFAULT_CLASSES,
    times: Sequence[float] = BLIND_TIMES,
    *,
    metric_fn: Optional[MetricFn] = None,
    warn: bool = True,
) -> Dict[str, Any]:
    """Waymo AP/APH (L1/L2) of predictions against the 100 FPS labels, pooled and per time.

    gt_infos: 100 FPS info dicts; predictions: the list format of the module docstring.
    metric_fn(gt_annos, det_annos, class_names) -> flat metrics dict; default
    ``waymo_metric.compute_waymo_metrics``. Returns {"pooled": metrics over all (frame, t),
    "per_time": {t: metrics}, "counts": {...}, "class_names": [...], "times": [...]}.
    """
    class_names = [str(c) for c in class_names]
    if not class_names:
        raise ValueError("class_names: expected at least one class")
    times = [float(t) for t in times]
    if not times:
        raise ValueError("times: expected at least one blind time")
    gt_by_time, det_by_time, counts = build_eval_lists(
        gt_infos, predictions, times, warn=warn, class_names=class_names
    )
    metric = metric_fn if metric_fn is not None else _default_metric_fn()
    all_gt = [gt for f in range(counts["frames"]) for gt in (g[f] for g in gt_by_time)]
    all_det = [det for f in range(counts["frames"]) for det in (d[f] for d in det_by_time)]
    pooled = dict(metric(all_gt, all_det, class_names))
    num_steps = num_label_steps(gt_infos)
    per_time = {}
    for t, gts, dets in zip(times, gt_by_time, det_by_time):
        per_time[index_to_time(time_to_index(t, num_steps), num_steps)] = dict(
            metric(gts, dets, class_names)
        )
    counts["gt_boxes"] = _class_counts(all_gt, "gt_boxes_lidar", class_names)
    counts["detections"] = _class_counts(all_det, "boxes_lidar", class_names)
    return {
        "pooled": pooled,
        "per_time": per_time,
        "counts": counts,
        "class_names": class_names,
        "times": list(per_time),
    }
