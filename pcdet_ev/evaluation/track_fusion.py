"""Fitting TRACK_FUSION's weights (``models.model_utils.track_fusion``) from predictions.

``fit_track_fusion(infos, predictions, class_names, hits_edges)`` takes an Ev3DOD model's
blind-time predictions over a split (``tools/test.py``'s ``result.pkl``, run **without**
TRACK_FUSION, on the *training* split so that val stays unseen) and its 100 FPS infos. It walks
the ``online_kalman`` tracker over the predictions' t = 0 boxes (stage 1's; the same table
tools/test.py builds), matches each t = 0 box to the GT box of its class whose BEV centre is
nearest (within ``match_distance`` m; the others are left out) and follows that object by its id
to every t > 0. Per class and track-age bucket it then solves, in closed form,

    w = argmin sum || track + w * (events - track) - true ||^2,   clipped to [0, 1]

once for the centre displacement (metres, x y z) and once for the heading change (radians,
folded into [-pi/2, pi/2) as the head's motion code), where ``events`` is the model's motion of
the box at t, ``track`` its track's velocity times t (zero for a tentative track) and ``true``
the matched object's. A bucket with fewer than ``min_samples`` matched boxes keeps w = 1 (the
event head alone).

``fit_score_decay`` then fits SCORE_DECAY for those weights: it rebuilds what the model with
TRACK_FUSION would output from the same predictions (``fused_predictions``, equal to the model's
boxes to float precision) and picks, per class, the rate of a grid whose rescored predictions
give the highest APH L2 on the split (AP, not a squared error: the decay only reorders boxes).
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Sequence, Tuple

import numpy as np

from ..tracking.association import nearest_same_class, wrap_half_turn
from ..tracking.kalman import kalman_motion_prior
from ..utils.array_utils import box_rows
from .blind_time import evaluate_blind_time, frame_id_of
from .reports import metric_key

__all__ = [
    "DECAY_GRID",
    "fit_score_decay",
    "fit_track_fusion",
    "fused_predictions",
    "fusion_samples",
    "least_squares_weight",
]

PARTS = ("TRANSLATION", "HEADING")


def least_squares_weight(events: np.ndarray, track: np.ndarray, true: np.ndarray) -> float:
    """argmin_w ||track + w (events - track) - true||^2 over all rows, clipped to [0, 1]:
    events, track, true (N, D) float (D = 3 for a displacement, 1 for a heading change); 1.0
    where the two estimates agree everywhere."""
    diff = np.asarray(events, np.float64) - np.asarray(track, np.float64)
    denom = float(np.sum(diff * diff))
    if denom <= 1e-12:
        return 1.0
    num = float(np.sum((np.asarray(true, np.float64) - np.asarray(track, np.float64)) * diff))
    return float(np.clip(num / denom, 0.0, 1.0))


def _predictions_by_frame(predictions: Sequence[Mapping[str, Any]]) -> Dict[str, Dict[int, Any]]:
    out: Dict[str, Dict[int, Any]] = {}
    for p in predictions:
        out.setdefault(str(p["frame_id"]), {})[int(p.get("time_index", 0))] = p
    return out


def _frames_and_tracks(
    infos: Sequence[Mapping[str, Any]], predictions: Sequence[Mapping[str, Any]]
) -> Tuple[Dict[str, Dict[int, Any]], List[str], Dict[str, np.ndarray]]:
    """(predictions by frame and time index, the infos' frame ids, the online_kalman track
    motion (K, 6) of each frame's t = 0 boxes, ``baselines.kalman_motion_prior``)."""
    by_frame = _predictions_by_frame(predictions)
    frames = [frame_id_of(info) for info in infos]
    missing = [f for f in frames if 0 not in by_frame.get(f, {})]
    if missing:
        raise ValueError(
            f"predictions: no t = 0 entry for {len(missing)} frame(s) of the infos, e.g. "
            f"'{missing[0]}' (fit on the predictions of the same split)"
        )
    prior = kalman_motion_prior(infos, {f: by_frame[f][0] for f in frames})
    return by_frame, frames, prior


def fusion_samples(
    infos: Sequence[Mapping[str, Any]],
    predictions: Sequence[Mapping[str, Any]],
    class_names: Sequence[str],
    hits_edges: Sequence[int],
    match_distance: float = 1.0,
) -> Dict[str, np.ndarray]:
    """The matched (box, t > 0) pairs of the module docstring: {class (N,) int 0-based, bucket
    (N,) int, time (N,) float, events / track / true (N, 3) displacements, events_heading /
    track_heading / true_heading (N, 1)}."""
    by_frame, frames, prior = _frames_and_tracks(infos, predictions)
    detections = {f: by_frame[f][0] for f in frames}
    edges = np.asarray(list(hits_edges), dtype=np.float64)
    cols: Dict[str, List[np.ndarray]] = {k: [] for k in (
        "class", "bucket", "time", "events", "track", "true", "events_heading", "track_heading",
        "true_heading")}  # fmt: skip
    names = list(class_names)
    for info, frame_id in zip(infos, frames):
        p0 = detections[frame_id]
        names0 = np.asarray(p0["name"]).reshape(-1)
        gt0 = info["annos"][0]
        if len(names0) == 0 or len(gt0["name"]) == 0:
            continue  # no box, or no object to match it to
        boxes0 = box_rows(p0["boxes_lidar"], len(names0))[:, :7]
        motion = prior[frame_id].astype(np.float64)
        annos = info["annos"]
        gt_boxes0 = box_rows(gt0["gt_boxes_lidar"], len(gt0["name"]))
        rows = nearest_same_class(boxes0, names0, gt_boxes0, gt0["name"], match_distance)
        keep = np.nonzero((rows >= 0) & np.isin(names0, names))[0]
        if len(keep) == 0:
            continue
        rows = rows[keep]
        ids0 = np.asarray(gt0["obj_ids"]).reshape(-1)[rows]
        cls = np.array([names.index(n) for n in names0[keep]], dtype=np.int64)
        bucket = np.searchsorted(edges, motion[keep, 5], side="right")
        for k, p in sorted(by_frame[frame_id].items()):
            if k == 0:
                continue
            boxes_t = np.asarray(p["boxes_lidar"], np.float64).reshape(-1, 7)
            if len(boxes_t) != len(boxes0):
                raise ValueError(
                    f"predictions of frame '{frame_id}': {len(boxes_t)} boxes at time index {k} "
                    f"but {len(boxes0)} at t = 0 (a motion model keeps B0's boxes, in order)"
                )
            t = float(p.get("t", k / len(annos)))
            ids_k = np.asarray(annos[k]["obj_ids"]).reshape(-1)
            if len(ids_k) == 0:
                continue  # every object has left the labels by t
            gt_k = box_rows(annos[k]["gt_boxes_lidar"], len(ids_k))
            row_k = {obj: r for r, obj in enumerate(ids_k.tolist())}
            at_k = np.array([row_k.get(obj, -1) for obj in ids0.tolist()], dtype=np.int64)
            present = at_k >= 0  # the object may have left the labels by t
            i, j, end = keep[present], rows[present], gt_k[at_k[present]]
            cols["class"].append(cls[present])
            cols["bucket"].append(bucket[present])
            cols["time"].append(np.full(len(i), t))
            cols["events"].append(boxes_t[i, 0:3] - boxes0[i, 0:3])
            cols["track"].append(motion[i, 0:3] * t)
            cols["true"].append(end[:, 0:3] - gt_boxes0[j, 0:3])
            cols["events_heading"].append(wrap_half_turn(boxes_t[i, 6] - boxes0[i, 6]))
            cols["track_heading"].append(motion[i, 3] * t)
            cols["true_heading"].append(wrap_half_turn(end[:, 6] - gt_boxes0[j, 6]))
    out = {}
    for key, parts in cols.items():
        width = 3 if key in ("events", "track", "true") else 1
        if key in ("class", "bucket"):
            out[key] = np.concatenate(parts or [np.zeros(0)]).astype(np.int64)
        elif key == "time":
            out[key] = np.concatenate(parts or [np.zeros(0)]).astype(np.float64)
        else:
            out[key] = np.concatenate(parts or [np.zeros((0, width))]).reshape(-1, width)
    return out


def fit_track_fusion(
    infos: Sequence[Mapping[str, Any]],
    predictions: Sequence[Mapping[str, Any]],
    class_names: Sequence[str],
    hits_edges: Sequence[int] = (2, 3, 4, 6),
    *,
    match_distance: float = 1.0,
    min_samples: int = 50,
) -> Dict[str, Any]:
    """The TRACK_FUSION section fitted on `predictions` (module docstring) and a report:
    {"config": {HITS_EDGES, EVENT_WEIGHT}, "report": [{class, bucket, samples, translation,
    heading, rmse_events, rmse_track, rmse_fused}]} (rmse of the displacement, metres)."""
    samples = fusion_samples(infos, predictions, class_names, hits_edges, match_distance)
    num_buckets = len(hits_edges) + 1
    weights: Dict[str, Dict[str, List[float]]] = {}
    report = []
    for c, name in enumerate(class_names):
        weights[name] = {part: [1.0] * num_buckets for part in PARTS}
        for b in range(num_buckets):
            sel = (samples["class"] == c) & (samples["bucket"] == b)
            n = int(sel.sum())
            row = {"class": name, "bucket": b, "samples": n}
            if n >= min_samples:
                ev, tr, gt = samples["events"][sel], samples["track"][sel], samples["true"][sel]
                w = least_squares_weight(ev, tr, gt)
                wh = least_squares_weight(samples["events_heading"][sel],
                                          samples["track_heading"][sel],
                                          samples["true_heading"][sel])  # fmt: skip
                weights[name]["TRANSLATION"][b] = round(w, 4)
                weights[name]["HEADING"][b] = round(wh, 4)
                fused = tr + w * (ev - tr)
                row.update(
                    translation=w,
                    heading=wh,
                    rmse_events=_rmse(ev - gt),
                    rmse_track=_rmse(tr - gt),
                    rmse_fused=_rmse(fused - gt),
                )
            report.append(row)
    config = {"HITS_EDGES": [int(e) for e in hits_edges], "EVENT_WEIGHT": weights}
    return {"config": config, "report": report}


def _rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(err * err, axis=1))))


def fused_predictions(
    infos: Sequence[Mapping[str, Any]],
    predictions: Sequence[Mapping[str, Any]],
    config: Mapping[str, Any],
    class_names: Sequence[str],
) -> Tuple[List[Dict[str, Any]], List[np.ndarray]]:
    """What an Ev3DOD model with the TRACK_FUSION section `config` (HITS_EDGES, EVENT_WEIGHT;
    SCORE_DECAY ignored) would output, rebuilt from the predictions of the same model without
    it: (fused predictions, in the order of `predictions`; per prediction the (N,) BEV
    distance, metres, between the event head's displacement of each box and its track's)."""
    by_frame, _, prior = _frames_and_tracks(infos, predictions)
    edges = np.asarray(list(config["HITS_EDGES"]), dtype=np.float64)
    table = np.ones((len(class_names), len(edges) + 1, 2))
    for c, name in enumerate(class_names):
        for j, part in enumerate(PARTS):
            table[c, :, j] = config["EVENT_WEIGHT"][name][part]
    names = list(class_names)
    fused, distance = [], []
    for p in predictions:
        frame_id = str(p["frame_id"])
        p0 = by_frame[frame_id][0]
        names0 = np.asarray(p0["name"]).reshape(-1)
        boxes0 = box_rows(p0["boxes_lidar"], len(names0))[:, :7]
        boxes_t = np.asarray(p["boxes_lidar"], np.float64).reshape(-1, 7)
        if len(boxes_t) != len(boxes0):
            raise ValueError(
                f"predictions of frame '{frame_id}': {len(boxes_t)} boxes at time index "
                f"{p.get('time_index')} but {len(boxes0)} at t = 0 (a motion model keeps B0's "
                "boxes, in order)"
            )
        motion = prior[frame_id].astype(np.float64).reshape(len(boxes0), 6)
        t = float(p.get("t", 0.0))
        cls = np.array([names.index(n) if n in names else -1 for n in names0], dtype=np.int64)
        w = table[cls.clip(0), np.searchsorted(edges, motion[:, 5], side="right")]
        w[cls < 0] = 1.0
        events, track = boxes_t[:, 0:3] - boxes0[:, 0:3], motion[:, 0:3] * t
        out = boxes_t.copy()
        out[:, 0:3] = boxes0[:, 0:3] + w[:, 0:1] * events + (1.0 - w[:, 0:1]) * track
        turn = wrap_half_turn(boxes_t[:, 6] - boxes0[:, 6])
        out[:, 6] = boxes0[:, 6] + w[:, 1] * turn + (1.0 - w[:, 1]) * motion[:, 3] * t
        fused.append({**p, "boxes_lidar": out.astype(np.float32)})
        distance.append(np.linalg.norm(events[:, 0:2] - track[:, 0:2], axis=1))
    return fused, distance


DECAY_GRID = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0)


def fit_score_decay(
    infos: Sequence[Mapping[str, Any]],
    predictions: Sequence[Mapping[str, Any]],
    config: Mapping[str, Any],
    class_names: Sequence[str],
    grid: Sequence[float] = DECAY_GRID,
    *,
    metric_fn: Any = None,
) -> Dict[str, Any]:
    """TRACK_FUSION's SCORE_DECAY for the weights of `config`, fitted on `predictions` (of the
    model without TRACK_FUSION, as ``fit_track_fusion``): per class the rate of `grid` whose
    scores exp(-a * disagreement) * p give the highest APH L2 over the split's (frame, t).
    Returns {"rates": {class: a}, "report": [{rate, class: APH L2}] per grid rate}."""
    if not grid or any(float(a) < 0 for a in grid):
        raise ValueError(f"grid: expected rates >= 0, got {list(grid)}")
    fused, distance = fused_predictions(infos, predictions, config, class_names)
    report, best = [], {}
    for rate in grid:
        scored = [{**p, "score": (np.asarray(p["score"], np.float64) * np.exp(-float(rate) * d))
                   .astype(np.float32)} for p, d in zip(fused, distance)]  # fmt: skip
        pooled = evaluate_blind_time(infos, scored, class_names, metric_fn=metric_fn,
                                     warn=False)["pooled"]  # fmt: skip
        row = {"rate": float(rate)}
        for name in class_names:
            aph = float(pooled.get(metric_key(name, "LEVEL_2", "APH"), 0.0))
            row[name] = aph
            if name not in best or aph > best[name][1] + 1e-9:
                best[name] = (float(rate), aph)
        report.append(row)
    return {"rates": {name: best[name][0] for name in class_names}, "report": report}
