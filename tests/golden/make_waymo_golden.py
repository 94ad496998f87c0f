"""Regenerates tests/golden/waymo_golden.npz: awkward scenes scored by the OFFICIAL Waymo op.

A script, not a test. It needs numpy only, plus a second Python that has TensorFlow and
`waymo_open_dataset` (the oracle of tests/test_waymo_oracle.py, a venv of its own):

    python3 -m venv /tmp/wod_venv
    /tmp/wod_venv/bin/pip install tensorflow-cpu==2.13.0 numpy==1.23.5
    /tmp/wod_venv/bin/pip install --no-deps waymo-open-dataset-tf-2-12-0==1.6.7
    WAYMO_ORACLE_PYTHON=/tmp/wod_venv/bin/python .venv/bin/python tests/golden/make_waymo_golden.py

The scenes are written to JSON and scored by `tools/waymo_oracle.py --details` (the op
`py_metrics_ops.detection_metrics`, OpenPCDet's config); the scenes and the op's numbers are
stored, so `tests/test_golden_parity.py::test_waymo_metric_golden` needs neither TensorFlow nor
this generator (whose numpy random streams may change between numpy versions).

The generator is the one of tests/test_waymo_oracle.py (duplicates, heading flips by pi and
2 pi, boxes sharing an edge or a corner, jittered and resized predictions, class confusions,
0-point and <= 5-point ground truth, annotated difficulties, scores exactly on cut-offs, empty
frames and frames without predictions or without ground truth) plus: headings a hair from
+-pi (and predictions across the wrap), tiny boxes down to the op's 1 cm limit, overlapping
ground-truth clusters, all four classes and class lists of one, two and four classes.

npz keys (S scenes, F frames, G ground-truth boxes, D detections; NAMES below):
- ``scene_num_frames (S,)``, ``scene_classes (S, 4)`` int8 indices into NAMES (-1 padded), in
  the class_names order the metric was called with;
- ``frame_num_gt (F,)``, ``frame_num_det (F,)``, ``frame_has_difficulty (F,)`` bool;
- ``gt_boxes (G, 7)`` float32, ``gt_name (G,)`` int8, ``gt_points (G,)`` int32,
  ``gt_difficulty (G,)`` int8 (0 where the frame has none);
- ``det_boxes (D, 7)`` float32, ``det_name (D,)`` int8, ``det_score (D,)`` float32;
- ``ap_aph (S, 4, 2, 2)`` float64: [scene, class slot, level - 1, AP / APH] (NaN past the
  scene's classes), ``mean_ap_aph (S, 2, 2)`` float64: mAP / mAPH at L1 / L2, as the op's
  float32 values printed by the oracle;
- ``tp (S, 4, 101)``, ``fp (S, 4, 101)``, ``fn (S, 4, 2, 101)`` int16: the op's counts at each
  score cut-off (TP / FP do not depend on the level);
- ``meta/versions``: TensorFlow's version as the oracle printed it, and numpy's here.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
TOOL = ROOT / "tools" / "waymo_oracle.py"
OUT = Path(__file__).resolve().parent / "waymo_golden.npz"
NAMES = ["Vehicle", "Pedestrian", "Cyclist", "Sign"]
CLASS_LISTS = [
    ["Vehicle", "Pedestrian", "Cyclist"],
    ["Vehicle", "Pedestrian", "Cyclist"],
    ["Vehicle", "Pedestrian", "Cyclist"],
    ["Cyclist", "Sign"],
    ["Sign", "Cyclist", "Pedestrian", "Vehicle"],
    ["Pedestrian"],
]
SIZES = {
    "Vehicle": (4.5, 2.0, 1.6),
    "Pedestrian": (0.8, 0.8, 1.8),
    "Cyclist": (1.8, 0.7, 1.7),
    "Sign": (0.5, 0.5, 1.0),
}
TYPE_KEY = {"Vehicle": "VEHICLE", "Pedestrian": "PEDESTRIAN", "Cyclist": "CYCLIST", "Sign": "SIGN"}
NUM_SCENES = 300


def _gt_box(rng, name, grid):
    length, width, height = SIZES[name]
    if grid:  # axis-aligned boxes on a grid share edges and corners exactly
        heading = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2])
        cx, cy = rng.integers(-5, 5) * length, rng.integers(-5, 5) * width
        return np.array([cx, cy, 0.0, length, width, height, heading])
    kind = int(rng.integers(6))
    size = np.array([length, width]) * rng.uniform(0.8, 1.2, 2)
    if kind == 0:  # tiny, down to the op's 1 cm limit
        size = rng.choice([0.01, 0.0100001, 0.02, 0.05, 0.2], 2)
        height = float(rng.choice([0.01, 0.05, 0.3]))
    centre = [*rng.uniform(-20, 20, 2), rng.uniform(-1, 1)]
    heading = rng.uniform(-4, 4)
    if kind == 1:  # a hair from +-pi
        heading = rng.choice([np.pi, -np.pi]) + rng.choice([-1e-6, 0.0, 1e-6, 1e-3])
    return np.array([*centre, *size, height, heading])


def _pred_of(rng, b):
    b = b.copy()
    kind = int(rng.integers(10))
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
    elif kind == 7:  # across the +-pi wrap: the same box, heading written the other way
        b[6] = -b[6] + rng.choice([-1e-6, 0.0, 1e-6])
    elif kind == 8:
        b[:3] += rng.normal(0, 0.02, 3)
        b[6] += rng.choice([np.pi / 2, np.pi - 1e-3])
    return b


def frame(rng, class_names):
    """One frame: (gt anno, det anno) as JSON-ready lists (boxes and scores float32 values)."""
    mode = int(rng.integers(10))  # 0: no GT, 1: no predictions, 2: empty
    g = 0 if mode in (0, 2) else int(rng.integers(0, 13))
    p = np.array([0.4, 0.25, 0.2, 0.15]) if len(class_names) == 4 else [0.5, 0.25, 0.2, 0.05]
    names = list(rng.choice(NAMES, g, p=p))
    grid = rng.random() < 0.4
    boxes = [_gt_box(rng, n, grid) for n in names]
    if g and rng.random() < 0.3:  # a cluster of overlapping ground truth
        for _ in range(int(rng.integers(1, 4))):
            j = int(rng.integers(g))
            b = boxes[j].copy()
            b[:2] += rng.normal(0, 0.3, 2)
            b[6] += rng.normal(0, 0.5)
            boxes.append(b)
            names.append(names[j])
    g = len(names)
    boxes = np.asarray(boxes, np.float64).reshape(g, 7)
    gt = {
        "name": [str(n) for n in names],
        "gt_boxes_lidar": boxes.astype(np.float32).tolist(),
        "num_points_in_gt": rng.choice([0, 1, 3, 5, 6, 50], g).tolist(),
    }
    if rng.random() < 0.3:
        gt["difficulty"] = rng.choice([0, 1, 2], g).tolist()
    pred_names, pred_boxes = [], []
    pool = [n for n in NAMES if n in class_names] or NAMES
    if mode not in (1, 2):
        for i in range(g):
            for _ in range(int(rng.choice([0, 1, 1, 2, 3]))):
                pred_boxes.append(_pred_of(rng, boxes[i]))
                same = rng.random() < 0.9
                pred_names.append(str(names[i]) if same else str(rng.choice(NAMES)))
        for _ in range(int(rng.integers(0, 6))):
            n = str(rng.choice(pool))
            length, width, height = SIZES[n]
            heading = rng.uniform(-4, 4)
            pred_boxes.append([*rng.uniform(-20, 20, 2), 0, length, width, height, heading])
            pred_names.append(n)
    k = len(pred_names)
    on_cutoff = np.array([int(rng.integers(0, 101)) * 0.01 for _ in range(k)])
    scores = np.where(rng.random(k) < 0.5, on_cutoff, rng.random(k))
    scores = np.where(rng.random(k) < 0.1, rng.choice([0.0, 1.0, 0.57, 0.29], k), scores)
    if k and rng.random() < 0.1:
        scores[:] = scores[0]  # all tied
    det = {
        "name": pred_names,
        "score": np.asarray(scores, np.float32).tolist(),
        "boxes_lidar": np.asarray(pred_boxes, np.float32).reshape(k, 7).tolist(),
    }
    return gt, det


def scene(rng, class_names):
    frames = [frame(rng, class_names) for _ in range(int(rng.integers(1, 6)))]
    return {
        "gt_annos": [f[0] for f in frames],
        "det_annos": [f[1] for f in frames],
        "class_names": list(class_names),
    }


def make_scenes(seed=20251218, n=NUM_SCENES):
    rng = np.random.default_rng(seed)
    return [scene(rng, CLASS_LISTS[i % len(CLASS_LISTS)]) for i in range(n)]


def pack(scenes, official, tf_version):
    """The npz arrays of the module docstring."""
    name_id = {n: i for i, n in enumerate(NAMES)}
    out = {
        k: []
        for k in (
            "scene_num_frames",
            "scene_classes",
            "frame_num_gt",
            "frame_num_det",
            "frame_has_difficulty",
            "gt_boxes",
            "gt_name",
            "gt_points",
            "gt_difficulty",
            "det_boxes",
            "det_name",
            "det_score",
        )
    }
    s_count = len(scenes)
    ap_aph = np.full((s_count, 4, 2, 2), np.nan)
    mean = np.zeros((s_count, 2, 2))
    tp = np.zeros((s_count, 4, 101), np.int16)
    fp = np.zeros((s_count, 4, 101), np.int16)
    fn = np.zeros((s_count, 4, 2, 101), np.int16)
    for s, (sc, off) in enumerate(zip(scenes, official)):
        out["scene_num_frames"].append(len(sc["gt_annos"]))
        out["scene_classes"].append(
            [name_id[c] for c in sc["class_names"]] + [-1] * (4 - len(sc["class_names"]))
        )
        for gt, det in zip(sc["gt_annos"], sc["det_annos"]):
            n_gt, n_det = len(gt["name"]), len(det["name"])
            out["frame_num_gt"].append(n_gt)
            out["frame_num_det"].append(n_det)
            out["frame_has_difficulty"].append("difficulty" in gt)
            out["gt_boxes"].append(np.asarray(gt["gt_boxes_lidar"], np.float32).reshape(n_gt, 7))
            out["gt_name"].append([name_id[n] for n in gt["name"]])
            out["gt_points"].append(gt["num_points_in_gt"])
            out["gt_difficulty"].append(gt.get("difficulty", [0] * n_gt))
            out["det_boxes"].append(np.asarray(det["boxes_lidar"], np.float32).reshape(n_det, 7))
            out["det_name"].append([name_id[n] for n in det["name"]])
            out["det_score"].append(det["score"])
        m = off["metrics"]
        for level in (1, 2):
            mean[s, level - 1] = m[f"mAP_L{level}"], m[f"mAPH_L{level}"]
            for c, cls in enumerate(sc["class_names"]):
                key = f"OBJECT_TYPE_TYPE_{TYPE_KEY[cls]}_LEVEL_{level}"
                ap_aph[s, c, level - 1] = m[key + "/AP"], m[key + "/APH"]
                pr = np.asarray(off["details"][key]["pr"])  # (101, 5): P, R, TP, FP, FN
                tp[s, c], fp[s, c], fn[s, c, level - 1] = pr[:, 2], pr[:, 3], pr[:, 4]
    dtypes = {
        "gt_name": np.int8,
        "det_name": np.int8,
        "gt_points": np.int32,
        "gt_difficulty": np.int8,
        "det_score": np.float32,
    }
    arrays = {}
    for k, v in out.items():
        if k in ("gt_boxes", "det_boxes"):
            arrays[k] = np.concatenate(v).astype(np.float32).reshape(-1, 7)
        elif k in dtypes:
            arrays[k] = np.concatenate([np.asarray(x, dtypes[k]).reshape(-1) for x in v])
        elif k == "frame_has_difficulty":
            arrays[k] = np.asarray(v, bool)
        else:
            arrays[k] = np.asarray(v, np.int8 if k == "scene_classes" else np.int32)
    arrays.update(ap_aph=ap_aph, mean_ap_aph=mean, tp=tp, fp=fp, fn=fn)
    arrays["meta/versions"] = np.asarray(
        f"official op: tensorflow {tf_version}, waymo-open-dataset-tf-2-12-0 (see docstring); "
        f"scenes made with numpy {np.__version__}"
    )
    return arrays


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--oracle",
        default=os.environ.get("WAYMO_ORACLE_PYTHON"),
        help="Python with waymo_open_dataset (default $WAYMO_ORACLE_PYTHON)",
    )
    parser.add_argument("--out", type=Path, default=OUT, help=f"npz to write (default {OUT})")
    parser.add_argument("--scenes", type=int, default=NUM_SCENES, help="number of scenes")
    args = parser.parse_args(argv)
    if not args.oracle:
        parser.error("set WAYMO_ORACLE_PYTHON (or --oracle) to a Python with waymo_open_dataset")
    scenes = make_scenes(n=args.scenes)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scenes.json"
        path.write_text(json.dumps({"scenes": scenes}))
        res = subprocess.run(
            [args.oracle, str(TOOL), str(path), "--details"],
            capture_output=True,
            text=True,
            timeout=1800,
            check=False,
        )
    if res.returncode != 0:
        sys.exit(f"the oracle failed:\n{res.stderr[-3000:]}")
    result = json.loads(res.stdout)
    arrays = pack(scenes, result["results"], result["tensorflow"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **arrays)
    print(
        f"wrote {args.out} ({args.out.stat().st_size / 1024:.1f} KiB): {len(scenes)} scenes, "
        f"{len(arrays['frame_num_gt'])} frames, {len(arrays['gt_name'])} GT, "
        f"{len(arrays['det_name'])} detections; {arrays['meta/versions']}"
    )


if __name__ == "__main__":
    main()
