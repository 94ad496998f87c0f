"""`compute_waymo_metrics` against the OFFICIAL Waymo op, bit for bit (float32).

Skipped unless WAYMO_ORACLE_PYTHON names a Python with `waymo_open_dataset` and TensorFlow
(tensorflow-cpu==2.13.0, numpy==1.23.5, waymo-open-dataset-tf-2-12-0==1.6.7 --no-deps): the
scenes are written to JSON and `tools/waymo_oracle.py` scores them with
`py_metrics_ops.detection_metrics` in a subprocess.

The scenes are built to hit every rule: duplicates, heading flips by pi and 2 pi, boxes sharing
an edge or a corner (axis-aligned grids), jittered and resized predictions, class confusions,
0-point and <= 5-point ground truth, annotated difficulties, scores exactly on cut-offs
(k * 0.01 in float64, 0.57, 0.29, 0 and 1), classes absent, empty frames and frames without
predictions or without ground truth.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pcdet_ev.evaluation import compute_waymo_measurements, compute_waymo_metrics

ORACLE = os.environ.get("WAYMO_ORACLE_PYTHON")
pytestmark = pytest.mark.skipif(
    not ORACLE, reason="set WAYMO_ORACLE_PYTHON to a Python with the official waymo_open_dataset"
)
TOOL = Path(__file__).resolve().parents[1] / "tools" / "waymo_oracle.py"
CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]
SIZES = {
    "Vehicle": (4.5, 2.0, 1.6),
    "Pedestrian": (0.8, 0.8, 1.8),
    "Cyclist": (1.8, 0.7, 1.7),
    "Sign": (0.5, 0.5, 1.0),
}
TYPE_KEY = {"Vehicle": "VEHICLE", "Pedestrian": "PEDESTRIAN", "Cyclist": "CYCLIST", "Sign": "SIGN"}


def _frame(rng):
    mode = int(rng.integers(10))  # 0: no GT, 1: no predictions, 2: empty
    g = 0 if mode in (0, 2) else int(rng.integers(0, 20))
    names = rng.choice(CLASSES + ["Sign"], g, p=[0.5, 0.25, 0.2, 0.05])
    boxes = np.zeros((g, 7))
    grid = rng.random() < 0.5  # axis-aligned boxes on a grid share edges and corners exactly
    for i, n in enumerate(names):
        length, width, height = SIZES[n]
        if grid:
            heading = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2])
            cx, cy = rng.integers(-5, 5) * length, rng.integers(-5, 5) * width
            boxes[i] = [cx, cy, 0.0, length, width, height, heading]
        else:
            size = np.array([length, width]) * rng.uniform(0.8, 1.2, 2)
            centre = [*rng.uniform(-30, 30, 2), rng.uniform(-1, 1)]
            boxes[i] = [*centre, *size, height, rng.uniform(-4, 4)]
    gt = {
        "name": [str(n) for n in names],
        "gt_boxes_lidar": boxes.astype(np.float32).tolist(),
        "num_points_in_gt": rng.choice([0, 1, 3, 5, 6, 50], g).tolist(),
    }
    if rng.random() < 0.3:
        gt["difficulty"] = rng.choice([0, 1, 2], g).tolist()
    pred_names, pred_boxes = [], []
    if mode not in (1, 2):
        for i in range(g):
            for _ in range(int(rng.choice([0, 1, 1, 2, 3]))):
                b = boxes[i].copy()
                kind = int(rng.integers(8))
                if kind == 1:
                    b[6] += np.pi
                elif kind == 2:
                    b[6] += 2 * np.pi
                elif kind == 3:
                    b[:3] += rng.normal(0, 0.2, 3)
                    b[6] += rng.normal(0, 0.3)
                elif kind == 4:  # shifted by its length: shares an edge
                    b[0] += b[3] * np.cos(b[6])
                    b[1] += b[3] * np.sin(b[6])
                elif kind == 5:
                    b[3:6] *= rng.uniform(0.7, 1.3, 3)
                elif kind == 6:
                    b[0] += rng.choice([0.5, 1.0, 2.0])
                pred_boxes.append(b)
                pred_names.append(str(names[i]) if rng.random() < 0.9 else str(rng.choice(CLASSES)))
        for _ in range(int(rng.integers(0, 8))):
            n = str(rng.choice(CLASSES))
            length, width, height = SIZES[n]
            pred_boxes.append(
                [*rng.uniform(-30, 30, 2), 0, length, width, height, rng.uniform(-4, 4)]
            )
            pred_names.append(n)
    k = len(pred_names)
    on_cutoff = np.array([int(rng.integers(0, 101)) * 0.01 for _ in range(k)])
    scores = np.where(rng.random(k) < 0.5, on_cutoff, rng.random(k))
    scores = np.where(rng.random(k) < 0.1, rng.choice([0.0, 1.0, 0.57, 0.29], k), scores)
    det = {
        "name": pred_names,
        "score": np.asarray(scores, np.float32).tolist(),
        "boxes_lidar": np.asarray(pred_boxes, np.float32).reshape(k, 7).tolist(),
    }
    return gt, det


def _scene(rng, class_names):
    frames = [_frame(rng) for _ in range(int(rng.integers(1, 8)))]
    return {
        "gt_annos": [f[0] for f in frames],
        "det_annos": [f[1] for f in frames],
        "class_names": class_names,
    }


def _as_arrays(annos):
    return [{k: np.asarray(v) for k, v in a.items()} for a in annos]


def test_equal_to_the_official_op(tmp_path):
    rng = np.random.default_rng(20241214)
    scenes = [_scene(rng, CLASSES) for _ in range(300)]
    scenes += [_scene(rng, ["Cyclist", "Sign"]) for _ in range(10)]
    path = tmp_path / "scenes.json"
    path.write_text(json.dumps({"scenes": scenes}))
    res = subprocess.run(
        [ORACLE, str(TOOL), str(path), "--details"],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    official = json.loads(res.stdout)["results"]
    assert len(official) == len(scenes)

    max_diff = 0.0
    n_values = 0
    mismatches = []
    for s, (scene, off) in enumerate(zip(scenes, official)):
        gts, dets = _as_arrays(scene["gt_annos"]), _as_arrays(scene["det_annos"])
        ours = compute_waymo_metrics(gts, dets, scene["class_names"])
        assert set(ours) == set(off["metrics"])
        for key, val in off["metrics"].items():
            n_values += 1
            max_diff = max(max_diff, abs(ours[key] - val))
            if not key.startswith("mAP") and np.float32(ours[key]) != np.float32(val):
                mismatches.append((s, key, ours[key], val))
        meas = compute_waymo_measurements(gts, dets, scene["class_names"])
        for c, cls in enumerate(scene["class_names"]):
            for li in range(2):
                pr = np.asarray(
                    off["details"][f"OBJECT_TYPE_TYPE_{TYPE_KEY[cls]}_LEVEL_{li + 1}"]["pr"]
                )
                counts = np.stack([meas["tp"][c], meas["fp"][c], meas["fn"][c, li]], axis=1)
                if not np.array_equal(pr[:, 2:5], counts):
                    mismatches.append((s, cls, li + 1, "TP/FP/FN"))
    print(
        f"\n{len(scenes)} scenes, {n_values} AP/APH values: max |ours - op| = {max_diff:.3g}, "
        f"{len(mismatches)} mismatches",
        file=sys.stderr,
    )
    assert not mismatches, mismatches[:10]
    assert max_diff == 0.0


def _pair(rng):
    """An adversarial (prediction, ground truth) pair for the IoU kernel."""

    def box():
        kind = int(rng.integers(3))
        if kind == 0:  # exact grid values: shared edges, corners, containment
            return [
                rng.integers(-4, 5) * 0.5,
                rng.integers(-4, 5) * 0.5,
                rng.integers(-2, 3) * 0.25,
                rng.choice([0.5, 1.0, 2.0, 4.0]),
                rng.choice([0.5, 1.0, 2.0]),
                rng.choice([0.5, 1.0, 2.0]),
                rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2, np.pi / 4, 1e-9]),
            ]
        if kind == 1:  # dimensions at the 1e-2 / 1e6 limits
            limit = rng.choice([0.01, 0.0100001, 0.011, 1e6, 999999.9])
            return [*rng.normal(0, 0.5, 3), limit, *rng.uniform(0.5, 2, 2), rng.uniform(-4, 4)]
        return [*rng.normal(0, 1, 3), *rng.uniform(0.2, 3, 3), rng.uniform(-4, 4)]

    a = box()
    c, s = np.cos(a[6]), np.sin(a[6])
    mode = int(rng.integers(6))
    b = list(a)
    if mode == 0:
        b = box()
    elif mode == 1:
        b[6] += rng.choice([np.pi, np.pi / 2, 2 * np.pi])
    elif mode == 2:  # shifted by its length: shares an edge
        b[0] += a[3] * c
        b[1] += a[3] * s
    elif mode == 3:  # same centre, half the footprint
        b[3] *= 0.5
        b[4] *= 0.5
    elif mode == 4:  # a hair apart
        b = list(np.asarray(a) + rng.normal(0, 1e-7, 7))
    else:  # a corner on the other's centre
        b[0] += a[3] / 2 * c - a[4] / 2 * s
        b[1] += a[3] / 2 * s + a[4] / 2 * c
    return a, b


def test_iou_equal_to_the_official_op(tmp_path):
    from pcdet_ev.ops.waymo_eval import iou3d_matrix

    rng = np.random.default_rng(7)
    pairs = [_pair(rng) for _ in range(5000)]
    pred = np.asarray([p[0] for p in pairs], np.float32)
    gt = np.asarray([p[1] for p in pairs], np.float32)
    path = tmp_path / "pairs.json"
    path.write_text(json.dumps({"pairs": {"pred": pred.tolist(), "gt": gt.tolist()}}))
    res = subprocess.run(
        [ORACLE, str(TOOL), str(path)], capture_output=True, text=True, timeout=600, check=False
    )
    assert res.returncode == 0, res.stderr[-3000:]
    official = json.loads(res.stdout)
    pd, gd = pred.astype(np.float64), gt.astype(np.float64)
    pd[:, 2] = official["pred_center_z"]  # the centre z the op used (it takes the bottom z)
    gd[:, 2] = official["gt_center_z"]
    ours = np.array([iou3d_matrix(pd[i : i + 1], gd[i : i + 1])[0, 0] for i in range(len(pd))])
    theirs = np.array([0.0 if v is None else v for v in official["ious"]], np.float32)
    assert (theirs > 0).sum() > 2500 and (theirs == 0).sum() > 500
    bad = np.nonzero(ours.astype(np.float32) != theirs)[0]
    assert bad.size == 0, [(i, ours[i], theirs[i], pred[i], gt[i]) for i in bad[:5]]
