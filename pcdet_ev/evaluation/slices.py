"""Evaluation slices of the blind-time protocol: which GT boxes a method gets right, by the
situations that make blind-time detection hard (docs/EVALUATION.md, "Slices").

Every GT box of every evaluated (frame, t) pair falls in exactly one bin of each slice, defined
from the GT alone (the 100 FPS infos of the split, their `obj_ids` and the LiDAR poses):

- ``track_age``: frames in a row before this one in which the object was labelled at t = 0:
  ``new`` (none: a tracker has no history; also an object absent at t = 0 of this interval),
  ``1-2`` or ``>=3``;
- ``motion``: the object's motion over the interval in the fixed active LiDAR frame:
  ``manoeuvring`` (|acceleration| >= 1.5 m/s^2, from the change of its interval velocity, in
  world axes by the frames' `pose`, since the previous frame, or |yaw rate| >= 0.15 rad/s over
  the interval), else ``static`` (speed
  < 0.5 m/s) or ``cruising``; an object seen at one label time only is ``static`` at speed 0;
- ``hold``: how far the box centre moved in xy since t = 0 (what holding the t = 0 box misses):
  ``<0.3``, ``0.3-0.8``, ``>0.8`` m, or ``born`` (absent at t = 0);
- ``ego``: the LiDAR's motion over the interval from ``pose_at_t``: ``turning`` (|yaw rate| >
  0.1 rad/s), ``braking`` (speed change since the previous interval < -1 m/s^2), ``other``, or
  ``unknown`` (no poses);
- ``range``: xy distance of the box centre from the LiDAR: ``0-30``, ``30-50``, ``>=50`` m.

Labels stored in the sensor frame at t (an info's ``label_frame`` 'sensor_at_t') are read in
the active frame for these definitions, so a bin means the same in both label frames (the
ego's own motion has its own slice); the scores compare with the labels as stored.

Per bin: mAPH L2 over the bin's boxes, the other boxes "don't care": they are no FNs, and the
detections that belong to them are dropped, neither TP nor FP. A detection belongs to the box
of its best same-class 3D IoU at the class's Waymo threshold, or, matching none (a false
positive), to the same-class box with the nearest centre, so each bin is charged the false
positives around its own objects (with no same-class box in the frame: every bin). Waymo's own
difficulty levels would instead count a detection on a box outside the bin as a TP, which lets
a bin whose boxes are all missed score above 0. The mean is over the classes with boxes in
the bin. Also the median / p90
centre error at t = 0.9 of the bin's boxes (distance to the nearest same-class detection of
score >= ``score_thresh`` within ``max_error`` m; farther or none: missed, counted). ``births``
gives the recall of blind-time births (boxes of objects absent at t = 0): a same-class detection
of score >= ``score_thresh`` with 3D IoU >= the class's Waymo threshold.
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..utils.common_utils import limit_period
from ..utils.frames import BLIND_TIMES
from ..utils.label_frame import in_active_frame
from .blind_time import DEFAULT_CLASSES, build_eval_lists, num_label_steps
from .waymo_metric import IOU_THRESHOLDS as WAYMO_IOU_THRESHOLDS
from .waymo_metric import WAYMO_TYPES

__all__ = ["SLICE_BINS", "slice_labels", "evaluate_slices"]

SLICE_BINS: Dict[str, Tuple[str, ...]] = {
    "track_age": ("new", "1-2", ">=3"),
    "motion": ("static", "cruising", "manoeuvring"),
    "hold": ("<0.3", "0.3-0.8", ">0.8", "born"),
    "ego": ("turning", "braking", "other", "unknown"),
    "range": ("0-30", "30-50", ">=50"),
}
STATIC_SPEED = 0.5  # m/s
MANOEUVRE_ACCEL = 1.5  # m/s^2
MANOEUVRE_YAW_RATE = 0.15  # rad/s
EGO_TURN_YAW_RATE = 0.1  # rad/s
EGO_BRAKE_ACCEL = -1.0  # m/s^2


def _iou_threshold(name: Any) -> float:
    """The Waymo metric's 3D IoU threshold of a class (0.5 for a name it does not know)."""
    kind = WAYMO_TYPES.get(str(name))
    return 0.5 if kind is None else float(WAYMO_IOU_THRESHOLDS[kind])


def _obj_ids(anno: Mapping[str, Any], n: int) -> List[Any]:
    ids = anno.get("obj_ids")
    if ids is None:
        return [None] * n
    return [i.item() if hasattr(i, "item") else i for i in np.asarray(ids).reshape(-1)]


def _boxes7(anno: Mapping[str, Any]) -> np.ndarray:
    """(G, 7) float64 [x, y, z, dx, dy, dz, heading] of an anno's gt_boxes_lidar (G, >= 7)."""
    boxes = np.asarray(anno["gt_boxes_lidar"], dtype=np.float64)
    return boxes.reshape(len(boxes), -1)[:, :7] if boxes.size else np.zeros((0, 7))


def _object_tracks(info: Mapping[str, Any], period_s: float) -> Dict[Any, Dict[str, Any]]:
    """obj_id -> {times (k,), centres (k, 3), headings (k,)} over the interval's label times."""
    annos = info["annos"]
    steps = len(annos)
    tracks: Dict[Any, Dict[str, list]] = defaultdict(lambda: {"t": [], "c": [], "h": []})
    for j, anno in enumerate(annos):
        boxes = _boxes7(anno)
        for oid, box in zip(_obj_ids(anno, len(boxes)), boxes):
            if oid is None:
                continue
            tr = tracks[oid]
            tr["t"].append(j * period_s / steps)
            tr["c"].append(box[:3])
            tr["h"].append(box[6])
    return {
        k: {"t": np.array(v["t"]), "c": np.array(v["c"]), "h": np.array(v["h"])}
        for k, v in tracks.items()
    }


def _velocity(track: Mapping[str, np.ndarray]) -> Optional[np.ndarray]:
    if len(track["t"]) < 2 or track["t"][-1] <= track["t"][0]:
        return None
    return (track["c"][-1, :2] - track["c"][0, :2]) / (track["t"][-1] - track["t"][0])


def _yaw_rate(track: Mapping[str, np.ndarray]) -> float:
    if len(track["t"]) < 2 or track["t"][-1] <= track["t"][0]:
        return 0.0
    turn = float(limit_period(np.asarray(track["h"][-1] - track["h"][0]), 0.5, 2.0 * math.pi))
    return turn / float(track["t"][-1] - track["t"][0])


def _ego_motion(info: Mapping[str, Any], period_s: float) -> Optional[Tuple[float, float]]:
    """(yaw rate rad/s, speed m/s) of the LiDAR over the interval, from pose_at_t."""
    poses = info.get("pose_at_t")
    if poses is None:
        return None
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[0] < 2 or poses.shape[1:] != (4, 4):
        return None
    span = (poses.shape[0] - 1) * period_s / poses.shape[0]
    rel = np.linalg.inv(poses[0]) @ poses[-1]
    yaw = math.atan2(rel[1, 0], rel[0, 0])
    return yaw / span, float(np.hypot(rel[0, 3], rel[1, 3])) / span


def slice_labels(
    gt_infos: Sequence[Mapping[str, Any]],
    times: Sequence[float] = BLIND_TIMES,
    period_us: float = 100000.0,
) -> List[List[Dict[str, np.ndarray]]]:
    """labels[f][j][slice] -> (G,) str bin of every GT box of frame f at times[j], in the box
    order of its anno (module docstring for the definitions)."""
    period = float(period_us) * 1e-6
    steps = num_label_steps(gt_infos)
    indices = [int(round(float(t) * steps)) for t in times]
    # the slices describe each object's own motion: labels stored in the sensor frame at t are
    # read in the active frame (the box order is kept)
    gt_infos = [in_active_frame(i) for i in gt_infos]
    by_seq: Dict[str, List[int]] = defaultdict(list)
    for f, info in enumerate(gt_infos):
        by_seq[str(info.get("sequence_name", ""))].append(f)
    age: Dict[int, Dict[Any, int]] = {}
    accel: Dict[int, Dict[Any, float]] = {}
    ego: Dict[int, str] = {}
    tracks_of: Dict[int, Dict[Any, Dict[str, np.ndarray]]] = {}
    for frames in by_seq.values():
        frames.sort(key=lambda f: int(gt_infos[f]["sample_idx"]))
        prev_ids: Dict[Any, int] = {}
        prev_idx, prev_vel, prev_ego_speed = None, {}, None
        for f in frames:
            info = gt_infos[f]
            idx = int(info["sample_idx"])
            consecutive = prev_idx is not None and idx == prev_idx + 1
            anno0 = info["annos"][0]
            ids0 = _obj_ids(anno0, len(np.asarray(anno0["name"])))
            age[f] = {o: (prev_ids.get(o, -1) + 1 if consecutive else 0) for o in ids0}
            tracks = _object_tracks(info, period)
            tracks_of[f] = tracks
            # World axes (the frame's pose), so consecutive frames compare while the ego turns.
            rot = np.asarray(info["pose"], np.float64)[:2, :2] if "pose" in info else np.eye(2)
            vel = {o: (None if v is None else rot @ v) for o, v in
                   ((o, _velocity(tr)) for o, tr in tracks.items())}  # fmt: skip
            accel[f] = {
                o: (float(np.linalg.norm(v - prev_vel[o])) / period
                    if consecutive and v is not None and prev_vel.get(o) is not None else 0.0)
                for o, v in vel.items()
            }  # fmt: skip
            motion = _ego_motion(info, period)
            if motion is None:
                ego[f], prev_ego_speed = "unknown", None
            else:
                yaw_rate, speed = motion
                dv = (
                    (speed - prev_ego_speed) / period
                    if consecutive and prev_ego_speed is not None
                    else 0.0
                )
                ego[f] = ("turning" if abs(yaw_rate) > EGO_TURN_YAW_RATE
                          else "braking" if dv < EGO_BRAKE_ACCEL else "other")  # fmt: skip
                prev_ego_speed = speed
            prev_ids, prev_idx, prev_vel = age[f], idx, vel
    out: List[List[Dict[str, np.ndarray]]] = []
    for f, info in enumerate(gt_infos):
        anno0 = info["annos"][0]
        ids0 = set(_obj_ids(anno0, len(np.asarray(anno0["name"]))))
        b0 = _boxes7(anno0)
        centre0 = {oid: box[:2] for oid, box in zip(_obj_ids(anno0, len(b0)), b0)}
        per_time = []
        for j in indices:
            anno = info["annos"][j]
            boxes = _boxes7(anno)
            ids = _obj_ids(anno, len(boxes))
            labels: Dict[str, List[str]] = {k: [] for k in SLICE_BINS}
            for oid, box in zip(ids, boxes):
                born = oid not in ids0
                a = age[f].get(oid, 0) if not born else 0
                labels["track_age"].append("new" if a == 0 else "1-2" if a <= 2 else ">=3")
                tr = tracks_of[f].get(oid)
                v = _velocity(tr) if tr is not None else None
                speed = float(np.linalg.norm(v)) if v is not None else 0.0
                yaw_rate = _yaw_rate(tr) if tr is not None else 0.0
                acc = accel[f].get(oid, 0.0)
                if acc >= MANOEUVRE_ACCEL or abs(yaw_rate) >= MANOEUVRE_YAW_RATE:
                    labels["motion"].append("manoeuvring")
                else:
                    labels["motion"].append("static" if speed < STATIC_SPEED else "cruising")
                if born:
                    labels["hold"].append("born")
                else:
                    d = float(np.linalg.norm(box[:2] - centre0[oid]))
                    labels["hold"].append("<0.3" if d < 0.3 else "0.3-0.8" if d <= 0.8 else ">0.8")
                labels["ego"].append(ego[f])
                r = float(np.hypot(box[0], box[1]))
                labels["range"].append("0-30" if r < 30 else "30-50" if r < 50 else ">=50")
            per_time.append({k: np.array(v, dtype=object).astype(str) if v else np.zeros(0, str)
                             for k, v in labels.items()})  # fmt: skip
        out.append(per_time)
    return out


def _owners(gt: Mapping[str, Any], det: Mapping[str, Any]) -> np.ndarray:
    """(K,) int: the GT box each detection belongs to: its best same-class 3D IoU at the
    class's Waymo threshold, or, matching none, the same-class box with the nearest centre (a
    false positive is charged to the object it is nearest to); -1 with no same-class box in
    the frame (it belongs to every bin)."""
    from ..ops.iou3d_nms import boxes_iou3d

    boxes = np.asarray(det["boxes_lidar"], np.float64)
    gboxes = _boxes7(gt)
    if len(boxes) == 0 or len(gboxes) == 0:
        return np.full(len(boxes), -1, np.int64)
    boxes = boxes.reshape(len(boxes), -1)[:, :7]
    iou = np.asarray(boxes_iou3d(boxes, gboxes), np.float64)
    same = np.asarray(det["name"])[:, None] == np.asarray(gt["name"])[None, :]
    thresh = np.array([_iou_threshold(n) for n in gt["name"]])[None, :]
    iou = np.where(same & (iou >= thresh), iou, 0.0)
    dist = np.linalg.norm(boxes[:, None, :3] - gboxes[None, :, :3], axis=2)
    nearest = np.argmin(np.where(same, dist, np.inf), axis=1)
    owner = np.where(iou.max(axis=1) > 0, np.argmax(iou, axis=1), nearest)
    return np.where(same.any(axis=1), owner, -1)


def _bin_metric(
    gts, dets, owners, masks, class_names, metric
) -> Tuple[Optional[float], Dict[str, int]]:
    """mAPH L2 of the bin's boxes, the others don't-care (no FNs; the detections they own,
    `_owners`, dropped), averaged over the classes with boxes in the bin; and {class: boxes}
    of the bin."""
    kept_gt, kept_det = [], []
    present: Dict[str, int] = {}
    for gt, det, owner, mask in zip(gts, dets, owners, masks):
        g = {k: np.asarray(v)[mask] for k, v in gt.items()}
        # a frame without GT boxes has no owners: its detections count in every bin
        keep = (owner < 0) | (mask[np.maximum(owner, 0)] if mask.size else False)
        kept_gt.append(g)
        kept_det.append({k: np.asarray(v)[keep] for k, v in det.items()})
        for name in np.asarray(g["name"])[np.asarray(g["num_points_in_gt"]) > 0]:
            present[str(name)] = present.get(str(name), 0) + 1
    classes = [c for c in class_names if present.get(c)]
    if not classes:
        return None, present
    result = metric(kept_gt, kept_det, classes)
    values = [result[f"OBJECT_TYPE_TYPE_{c.upper()}_LEVEL_2/APH"] for c in classes]
    return float(np.mean(values)), present


def _centre_errors(gt, det, mask, score_thresh: float, max_error: float) -> Tuple[List[float], int]:
    errors, missed = [], 0
    boxes = np.asarray(gt["gt_boxes_lidar"], dtype=np.float64)
    keep = np.asarray(det["score"]) >= score_thresh
    dnames = np.asarray(det["name"])[keep]
    dboxes = np.asarray(det["boxes_lidar"], dtype=np.float64)
    dcent = dboxes.reshape(len(dboxes), -1)[keep][:, :3] if len(dboxes) else np.zeros((0, 3))
    for k in np.flatnonzero(mask):
        same = dcent[dnames == gt["name"][k]]
        if len(same) == 0:
            missed += 1
            continue
        d = float(np.min(np.linalg.norm(same - boxes[k, :3], axis=1)))
        if d > max_error:
            missed += 1
        else:
            errors.append(d)
    return errors, missed


def evaluate_slices(
    gt_infos: Sequence[Mapping[str, Any]],
    predictions: Sequence[Mapping[str, Any]],
    class_names: Sequence[str] = DEFAULT_CLASSES,
    times: Sequence[float] = BLIND_TIMES,
    *,
    score_thresh: float = 0.3,
    max_error: float = 3.0,
    period_us: float = 100000.0,
    metric_fn=None,
    warn: bool = False,
) -> Dict[str, Any]:
    """{slice: {bin: {boxes, boxes_per_class, mAPH_L2, centre_error_t09: {median, p90,
    matched, missed}}}, "births": {boxes, recalled, recall}} (module docstring)."""
    from ..ops.iou3d_nms import boxes_iou3d
    from .waymo_metric import compute_waymo_metrics

    metric = metric_fn or compute_waymo_metrics
    class_names = [str(c) for c in class_names]
    gt_by_time, det_by_time, counts = build_eval_lists(
        gt_infos, predictions, times, warn=warn, class_names=class_names
    )
    labels = slice_labels(gt_infos, times, period_us)
    frames = counts["frames"]
    last = int(np.argmax([float(t) for t in times]))
    all_gt = [gt_by_time[j][f] for f in range(frames) for j in range(len(times))]
    all_det = [det_by_time[j][f] for f in range(frames) for j in range(len(times))]
    all_lab = [labels[f][j] for f in range(frames) for j in range(len(times))]
    owners = [_owners(gt, det) for gt, det in zip(all_gt, all_det)]
    out: Dict[str, Any] = {}
    for name, bins in SLICE_BINS.items():
        out[name] = {}
        for b in bins:
            masks = [lab[name] == b for lab in all_lab]
            value, present = _bin_metric(all_gt, all_det, owners, masks, class_names, metric)
            errors, missed = [], 0
            for f in range(frames):
                mask = labels[f][last][name] == b
                e, m = _centre_errors(gt_by_time[last][f], det_by_time[last][f], mask,
                                      score_thresh, max_error)  # fmt: skip
                errors += e
                missed += m
            out[name][b] = {
                "boxes": int(sum(int(m.sum()) for m in masks)),
                "boxes_per_class": present,
                "mAPH_L2": value,
                "centre_error_t09": {
                    "median": float(np.median(errors)) if errors else None,
                    "p90": float(np.percentile(errors, 90)) if errors else None,
                    "matched": len(errors),
                    "missed": missed,
                },
            }
    born_total = recalled = 0
    for gt, det, lab in zip(all_gt, all_det, all_lab):
        mask = (lab["hold"] == "born") & (np.asarray(gt["num_points_in_gt"]) > 0)
        if not mask.any():
            continue
        keep = np.asarray(det["score"]) >= score_thresh
        for k in np.flatnonzero(mask):
            born_total += 1
            same = keep & (np.asarray(det["name"]) == gt["name"][k])
            if not same.any():
                continue
            dboxes = np.asarray(det["boxes_lidar"], np.float32)
            iou = np.asarray(
                boxes_iou3d(
                    dboxes.reshape(len(dboxes), -1)[same][:, :7],
                    np.asarray(gt["gt_boxes_lidar"], np.float32)[k : k + 1, :7],
                )
            )
            if iou.max() >= _iou_threshold(gt["name"][k]):
                recalled += 1
    out["births"] = {
        "boxes": born_total,
        "recalled": recalled,
        "recall": recalled / born_total if born_total else None,
    }
    return out
