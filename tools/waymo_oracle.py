"""Scores frames with the OFFICIAL Waymo op, as a reference for `pcdet_ev.evaluation.waymo_metric`.

Run it with a Python that has `waymo_open_dataset` and TensorFlow (a venv of its own, see
docs or issue 5: tensorflow-cpu==2.13.0, numpy==1.23.5, waymo-open-dataset-tf-2-12-0==1.6.7
--no-deps); it does not import pcdet_ev (numpy 1.x there).

    /path/to/waymo_venv/bin/python tools/waymo_oracle.py frames.json [--repeat N] [--details]

With {"pairs": {"pred": [...], "gt": [...]}} instead, it prints the op's 3D IoU of each box
pair (see `pair_ious`).

frames.json: one scene {"gt_annos": [...], "det_annos": [...], "class_names": [...]} with the
fields of `compute_waymo_metrics` as lists, or {"scenes": [scene, ...]} (one TensorFlow import
for all; the output is then {"results": [...]}, one object per scene). The ground truth is
prepared as OpenPCDet's `waymo_eval.py` and `compute_detection_metrics_main.cc` do (0-point
boxes dropped, unknown difficulty -> LEVEL_2 if <= 5 points else LEVEL_1, classes outside
class_names dropped); the op runs with the OBJECT_TYPE / LEVEL_1+2 / TYPE_HUNGARIAN / TYPE_3D
config, iou_thresholds [0, .7, .5, .5, .5] and cut-offs 0.00 ... 0.99, 1.0. Prints one JSON
object: "metrics" (the AP / APH keys for class_names and the means), "breakdowns" (AP / APH of
every breakdown the op returned), "op_time_s" (wall time of each op call, TensorFlow's import
and the JSON parsing excluded) and, with --details, per breakdown the op's (K, 5) precision /
recall / TP / FP / FN and (K, 2) heading-weighted precision / recall.
"""

import argparse
import json
import sys
import time

import numpy as np

TYPES = {"Vehicle": 1, "Pedestrian": 2, "Sign": 3, "Cyclist": 4}
CONFIG_TEXT = """
breakdown_generator_ids: OBJECT_TYPE
difficulties { levels: 1 levels: 2 }
matcher_type: TYPE_HUNGARIAN
iou_thresholds: 0.0
iou_thresholds: 0.7
iou_thresholds: 0.5
iou_thresholds: 0.5
iou_thresholds: 0.5
box_type: TYPE_3D
"""


def build_config():
    from google.protobuf import text_format
    from waymo_open_dataset.protos import metrics_pb2

    config = metrics_pb2.Config()
    text_format.Merge(CONFIG_TEXT, config)
    for x in range(100):
        config.score_cutoffs.append(x * 0.01)
    config.score_cutoffs.append(1.0)
    return config


def flatten(gt_annos, det_annos, class_names):
    """Op input arrays (float32 boxes and scores, uint8 types and difficulties, int64 frame ids)."""
    wanted = set(class_names)
    gt = {"box": [], "type": [], "frame": [], "diff": []}
    pd = {"box": [], "type": [], "frame": [], "score": []}
    for f, (g, d) in enumerate(zip(gt_annos, det_annos)):
        names = list(g["name"])
        points = np.asarray(g["num_points_in_gt"], np.float64).reshape(-1)
        if g.get("difficulty") is not None:
            diff = np.asarray(g["difficulty"], np.int64).reshape(-1)
        else:
            diff = np.zeros(len(names), np.int64)
        boxes = np.asarray(g["gt_boxes_lidar"], np.float64)
        boxes = boxes.reshape(len(names), -1) if len(names) else np.zeros((0, 7))
        for i, name in enumerate(names):
            if name not in wanted or points[i] <= 0:
                continue
            level = diff[i]
            if level == 0:
                level = 2 if points[i] <= 5 else 1
            gt["box"].append(boxes[i, :7])
            gt["type"].append(TYPES[name])
            gt["frame"].append(f)
            gt["diff"].append(level)
        names = list(d["name"])
        boxes = np.asarray(d["boxes_lidar"], np.float64)
        boxes = boxes.reshape(len(names), -1) if len(names) else np.zeros((0, 7))
        scores = np.asarray(d["score"], np.float64).reshape(-1)
        for i, name in enumerate(names):
            if name not in wanted:
                continue
            pd["box"].append(boxes[i, :7])
            pd["type"].append(TYPES[name])
            pd["frame"].append(f)
            pd["score"].append(scores[i])
    return {
        "prediction_bbox": np.asarray(pd["box"], np.float32).reshape(-1, 7),
        "prediction_type": np.asarray(pd["type"], np.uint8),
        "prediction_score": np.asarray(pd["score"], np.float32),
        "prediction_frame_id": np.asarray(pd["frame"], np.int64),
        "prediction_overlap_nlz": np.zeros(len(pd["type"]), bool),
        "ground_truth_bbox": np.asarray(gt["box"], np.float32).reshape(-1, 7),
        "ground_truth_type": np.asarray(gt["type"], np.uint8),
        "ground_truth_frame_id": np.asarray(gt["frame"], np.int64),
        "ground_truth_difficulty": np.asarray(gt["diff"], np.uint8),
    }


def run_scene(scene, repeat, details):
    """Runs the op on one {"gt_annos", "det_annos", "class_names"} object; returns the result."""
    import tensorflow as tf
    from waymo_open_dataset import label_pb2
    from waymo_open_dataset.metrics.ops import py_metrics_ops
    from waymo_open_dataset.protos import breakdown_pb2

    class_names = list(scene.get("class_names", ["Vehicle", "Pedestrian", "Cyclist"]))
    arrays = flatten(scene["gt_annos"], scene["det_annos"], class_names)
    config = build_config().SerializeToString()
    tensors = {k: tf.constant(v) for k, v in arrays.items()}
    times = []
    out = None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = py_metrics_ops.detection_metrics(config=config, **tensors)
        out = [o.numpy() for o in out]
        times.append(time.perf_counter() - t0)
    ap, aph, _apl, pr, pr_ha, _pr_la, breakdown = out

    breakdowns = {}
    per_cutoff = {}
    for i in range(ap.shape[0]):
        gen, shard, level = (int(v) for v in breakdown[i])
        name = "_".join(
            (
                breakdown_pb2.Breakdown.GeneratorId.Name(gen),
                label_pb2.Label.Type.Name(shard + 1),
                label_pb2.Label.DifficultyLevel.Name(level),
            )
        )
        breakdowns[name] = {"AP": float(ap[i]), "APH": float(aph[i])}
        if details:
            per_cutoff[name] = {"pr": pr[i].tolist(), "pr_ha": pr_ha[i].tolist()}

    type_key = {
        "Vehicle": "VEHICLE",
        "Pedestrian": "PEDESTRIAN",
        "Sign": "SIGN",
        "Cyclist": "CYCLIST",
    }
    metrics = {}
    for level in (1, 2):
        aps, aphs = [], []
        for c in class_names:
            name = f"OBJECT_TYPE_TYPE_{type_key[c]}_LEVEL_{level}"
            metrics[name + "/AP"] = breakdowns[name]["AP"]
            metrics[name + "/APH"] = breakdowns[name]["APH"]
            aps.append(breakdowns[name]["AP"])
            aphs.append(breakdowns[name]["APH"])
        metrics[f"mAP_L{level}"] = float(np.mean(aps))
        metrics[f"mAPH_L{level}"] = float(np.mean(aphs))
    result = {
        "metrics": metrics,
        "breakdowns": breakdowns,
        "op_time_s": times,
        "num_frames": len(scene["gt_annos"]),
    }
    if details:
        result["details"] = per_cutoff
    return result


def pair_ious(pairs):
    """Official 3D IoU of each (prediction, ground truth) pair, via the op's `Match` kernel.

    pairs: {"pred": [[x, y, z, l, w, h, heading], ...], "gt": [...]} with centre z. `Match`
    takes the bottom z and adds h / 2 in double, so z is passed as float32(z - h / 2) and the
    centre the op used is returned too. Pairs with a non-positive dimension are skipped by the
    op (IoU reported as null).
    """
    import tensorflow as tf
    from waymo_open_dataset import label_pb2
    from waymo_open_dataset.metrics.ops import py_metrics_ops
    from waymo_open_dataset.protos import metrics_pb2

    config = metrics_pb2.Config()
    config.box_type = label_pb2.Label.Box.TYPE_3D
    config.matcher_type = metrics_pb2.MatcherProto.TYPE_HUNGARIAN
    config.iou_thresholds.extend([0.0] * 5)

    def bottom(boxes):
        boxes = np.asarray(boxes, np.float32).reshape(-1, 7).copy()
        boxes[:, 2] = (boxes[:, 2].astype(np.float64) - boxes[:, 5] / 2.0).astype(np.float32)
        centre = boxes[:, 2].astype(np.float64) + boxes[:, 5].astype(np.float64) / 2.0
        return boxes, centre

    pd, pd_z = bottom(pairs["pred"])
    gt, gt_z = bottom(pairs["gt"])
    t0 = time.perf_counter()
    out = py_metrics_ops.match(
        tf.constant(pd[:, None, :]), tf.constant(gt[:, None, :]), config.SerializeToString()
    )
    elapsed = time.perf_counter() - t0
    ious = [None] * pd.shape[0]
    for idx, iou in zip(out[0].numpy().tolist(), out[2].numpy().tolist()):
        ious[idx] = iou
    return {
        "ious": ious,
        "pred_center_z": pd_z.tolist(),
        "gt_center_z": gt_z.tolist(),
        "op_time_s": [elapsed],
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("frames", help="JSON file: one scene object, or {'scenes': [...]}")
    parser.add_argument("--repeat", type=int, default=1, help="op calls to time (default 1)")
    parser.add_argument("--details", action="store_true", help="add per-cut-off P/R and counts")
    args = parser.parse_args(argv)

    with open(args.frames) as fh:
        data = json.load(fh)
    import tensorflow as tf

    if "pairs" in data:
        result = pair_ious(data["pairs"])
    elif "scenes" in data:
        result = {"results": [run_scene(s, args.repeat, args.details) for s in data["scenes"]]}
    else:
        result = run_scene(data, args.repeat, args.details)
    result["tensorflow"] = tf.__version__
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
