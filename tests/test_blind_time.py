"""The blind-time protocol: pairing of 100 FPS labels with predictions, pooling, validation.

A recording metric checks exactly which GT and detections reach the metric for the pooled and
the per-time evaluation; the real Waymo metric checks known answers end to end.
"""

import warnings

import numpy as np
import pytest
import torch

from pcdet_ev.evaluation.blind_time import (
    BLIND_TIMES,
    build_eval_lists,
    evaluate_blind_time,
    frame_id_of,
    index_to_time,
    make_prediction,
    prediction_from_output,
    time_to_index,
    validate_predictions,
)
from pcdet_ev.evaluation.waymo_metric import compute_waymo_metrics


def make_infos(num_seq=2, num_frames=3, num_boxes=2):
    """Infos whose box x encodes (sequence, frame, t): x = 100 s + 10 f + t_index."""
    infos = []
    for s in range(num_seq):
        for f in range(num_frames):
            annos = []
            for i in range(10):
                boxes = np.zeros((num_boxes, 9))
                boxes[:, 0] = 100 * s + 10 * f + i
                boxes[:, 1] = 5.0 * np.arange(num_boxes)
                boxes[:, 3:6] = (4.5, 1.9, 1.6)
                names = np.array(["Vehicle", "Pedestrian"] * num_boxes, dtype=str)[:num_boxes]
                annos.append(
                    {
                        "name": names,
                        "gt_boxes_lidar": boxes,
                        "obj_ids": np.array([f"o{j}" for j in range(num_boxes)]),
                        "difficulty": np.zeros(num_boxes, dtype=np.int32),
                        "num_points_in_gt": np.full(num_boxes, 50, dtype=np.int32),
                    }
                )
            infos.append(
                {
                    "sequence_name": f"seq{s}",
                    "sample_idx": f,
                    "time_stamp": 100_000 * f,
                    "pose": np.eye(4),
                    "annos": annos,
                }
            )
    return infos


def perfect_predictions(infos, times_idx=range(10)):
    out = []
    for info in infos:
        for i in times_idx:
            anno = info["annos"][i]
            n = len(anno["name"])
            out.append(
                {
                    "frame_id": frame_id_of(info),
                    "time_index": i,
                    "name": anno["name"],
                    "score": np.linspace(0.9, 0.5, n),
                    "boxes_lidar": anno["gt_boxes_lidar"][:, :7],
                }
            )
    return out


class RecordingMetric:
    def __init__(self):
        self.calls = []

    def __call__(self, gt_annos, det_annos, class_names):
        self.calls.append((list(gt_annos), list(det_annos), list(class_names)))
        return {"mAP_L2": float(len(gt_annos))}


@pytest.fixture(scope="module")
def waymo_metric():
    return compute_waymo_metrics


def test_times_and_indices():
    assert BLIND_TIMES == (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
    assert [time_to_index(t) for t in BLIND_TIMES] == list(range(10))
    assert time_to_index(0.30000000000000004) == 3
    assert [index_to_time(i) for i in range(10)] == list(BLIND_TIMES)
    assert time_to_index(0.5, num_steps=4) == 2
    for bad in (0.05, 1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="not a label time"):
            time_to_index(bad)


def test_frame_id():
    assert frame_id_of({"sequence_name": "segment-1", "sample_idx": 7}) == "segment-1_007"
    assert frame_id_of({"frame_id": "abc", "sequence_name": "x", "sample_idx": 1}) == "abc"
    with pytest.raises(ValueError, match="sequence_name"):
        frame_id_of({"sample_idx": 1})


def test_pooled_and_per_time_reach_the_metric_paired_and_sample_major():
    infos = make_infos()
    preds = perfect_predictions(infos)
    # Shuffled input order must not matter.
    preds = [preds[i] for i in np.random.default_rng(0).permutation(len(preds))]
    metric = RecordingMetric()
    res = evaluate_blind_time(infos, preds, ["Vehicle"], metric_fn=metric)
    assert len(metric.calls) == 11
    pooled_gt, pooled_det, classes = metric.calls[0]
    assert classes == ["Vehicle"]
    assert len(pooled_gt) == len(pooled_det) == 6 * 10
    xs = [gt["gt_boxes_lidar"][0, 0] for gt in pooled_gt]
    assert xs == [100 * s + 10 * f + i for s in range(2) for f in range(3) for i in range(10)]
    for gt, det in zip(pooled_gt, pooled_det):
        np.testing.assert_array_equal(det["boxes_lidar"], gt["gt_boxes_lidar"][:, :7])
        assert det["boxes_lidar"].shape[1] == 7
    for j, (gts, dets, _) in enumerate(metric.calls[1:]):
        assert [g["gt_boxes_lidar"][0, 0] % 10 for g in gts] == [j] * 6
        assert [d["boxes_lidar"][0, 0] % 10 for d in dets] == [j] * 6
    assert res["pooled"] == {"mAP_L2": 60.0}
    assert list(res["per_time"]) == list(BLIND_TIMES)
    assert res["per_time"][0.3] == {"mAP_L2": 6.0}
    assert res["counts"] == {
        "frames": 6,
        "times": 10,
        "pairs": 60,
        "missing_predictions": 0,
        "extra_predictions": 0,
        "gt_boxes": {"Vehicle": 60},
        "detections": {"Vehicle": 60},
    }
    assert res["class_names"] == ["Vehicle"] and res["times"] == list(BLIND_TIMES)


def test_time_subset_and_t_field():
    infos = make_infos(1, 2)
    preds = perfect_predictions(infos, [0, 5])
    for p in preds:
        p["t"] = p.pop("time_index") / 10
    metric = RecordingMetric()
    res = evaluate_blind_time(infos, preds, times=(0.0, 0.5), metric_fn=metric)
    assert list(res["per_time"]) == [0.0, 0.5]
    assert res["counts"]["pairs"] == 4 and res["counts"]["missing_predictions"] == 0
    gts = metric.calls[0][0]
    assert [g["gt_boxes_lidar"][0, 0] for g in gts] == [0, 5, 10, 15]
    with pytest.raises(ValueError, match="repeated"):
        evaluate_blind_time(infos, preds, times=(0.5, 0.5), metric_fn=metric)


def test_missing_and_extra_predictions_warn_and_count():
    infos = make_infos(1, 2)
    preds = perfect_predictions(infos)
    dropped = [p for p in preds if not (p["frame_id"] == "seq0_001" and p["time_index"] == 4)]
    extra = dict(preds[0], frame_id="seq9_000")
    metric = RecordingMetric()
    with pytest.warns(UserWarning) as record:
        res = evaluate_blind_time(infos, dropped + [extra], metric_fn=metric)
    messages = " ".join(str(w.message) for w in record)
    assert "1 of 20 (frame, t) pairs have no prediction" in messages
    assert "frame 'seq0_001', time_index 4" in messages
    assert "1 predictions name frames or times that are not evaluated" in messages
    assert res["counts"]["missing_predictions"] == 1 and res["counts"]["extra_predictions"] == 1
    det = metric.calls[0][1][14]  # frame 1, t index 4
    assert det["boxes_lidar"].shape == (0, 7) and det["name"].shape == (0,)
    with pytest.raises(ValueError, match="none of the 20 entries names a GT frame"):
        evaluate_blind_time(
            infos, [dict(p, frame_id="x" + p["frame_id"]) for p in preds], metric_fn=metric
        )
    # No predictions at all is valid: everything is missed.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = evaluate_blind_time(infos, [], metric_fn=metric)
    assert res["counts"]["missing_predictions"] == 20


@pytest.mark.parametrize(
    "change, match",
    [
        (
            {"score": None},
            r"predictions\[3\] \(frame 'seq0_000', time_index 3\): missing field 'score'",
        ),
        ({"score": [1.0]}, r"time_index 3\): field 'score': expected 2 values"),
        ({"score": ["a", "b"]}, r"field 'score': expected finite numbers"),
        ({"score": [np.nan, 1.0]}, r"field 'score': expected finite numbers"),
        ({"boxes_lidar": np.zeros((2, 5))}, r"field 'boxes_lidar': expected shape \(K, >=7\)"),
        ({"boxes_lidar": np.full((2, 7), np.inf)}, r"field 'boxes_lidar': contains non-finite"),
        ({"name": ["Vehicle"]}, r"field 'name': expected 2 values"),
        ({"time_index": 10}, r"predictions\[3\] \(frame 'seq0_000'\): field 'time_index': 10"),
        ({"time_index": 2.0}, r"field 'time_index': expected an int"),
        ({"time_index": None, "t": 0.35}, r"field 't': t = 0.35: not a label time"),
        ({"t": 0.5}, r"field 't' = 0.5 disagrees with 'time_index' = 3"),
        ({"time_index": None}, r"needs a 'time_index'"),
        ({"frame_id": None}, r"predictions\[3\]: missing field 'frame_id'"),
    ],
)
def test_prediction_validation_names_entry_frame_and_field(change, match):
    infos = make_infos(1, 1)
    preds = perfect_predictions(infos)
    entry = dict(preds[3])
    for key, value in change.items():
        if value is None:
            entry.pop(key)
        else:
            entry[key] = value
    preds[3] = entry
    with pytest.raises(ValueError, match=match):
        evaluate_blind_time(infos, preds, metric_fn=RecordingMetric())


def test_prediction_container_errors():
    infos = make_infos(1, 1)
    preds = perfect_predictions(infos)
    with pytest.raises(ValueError, match="a second prediction for this frame and time"):
        validate_predictions(preds + preds[:1])
    with pytest.raises(ValueError, match="expected a list of dicts"):
        validate_predictions({"seq0_000": preds[0]})
    with pytest.raises(ValueError, match=r"predictions\[0\]: expected a dict"):
        validate_predictions([3])


def test_gt_validation_errors():
    infos = make_infos(1, 2)
    preds = perfect_predictions(infos)
    ten_fps = [dict(infos[0], annos=infos[0]["annos"][0])]
    with pytest.raises(ValueError, match=r"gt_infos\[0\].*10 FPS.*interpolate"):
        evaluate_blind_time(ten_fps, preds, metric_fn=RecordingMetric())
    broken = make_infos(1, 2)
    del broken[1]["annos"][6]["num_points_in_gt"]
    with pytest.raises(
        ValueError, match=r"gt_infos\[1\] \(frame 'seq0_001'\): annos\[6\]: missing"
    ):
        evaluate_blind_time(broken, preds, metric_fn=RecordingMetric())
    short = make_infos(1, 2)
    short[1]["annos"] = short[1]["annos"][:5]
    with pytest.raises(ValueError, match="different numbers of label times"):
        evaluate_blind_time(short, preds, metric_fn=RecordingMetric())
    with pytest.raises(ValueError, match="appears twice"):
        evaluate_blind_time(infos + infos[:1], preds, metric_fn=RecordingMetric())
    with pytest.raises(ValueError, match="class_names"):
        evaluate_blind_time(infos, preds, [], metric_fn=RecordingMetric())


def test_torch_inputs_and_detector_output_conversion():
    infos = make_infos(1, 1)
    preds = perfect_predictions(infos)
    for p in preds:
        p["score"] = torch.as_tensor(p["score"])
        p["boxes_lidar"] = torch.as_tensor(p["boxes_lidar"], dtype=torch.float32)
    gts, dets, _ = build_eval_lists(infos, preds)
    assert isinstance(dets[0][0]["boxes_lidar"], np.ndarray)
    np.testing.assert_allclose(dets[2][0]["boxes_lidar"], gts[2][0]["gt_boxes_lidar"][:, :7])
    out = {
        "pred_boxes": torch.ones(3, 7),
        "pred_scores": torch.tensor([0.9, 0.8, 0.7]),
        "pred_labels": torch.tensor([1, 3, 2]),
    }
    entry = prediction_from_output("seq0_000", 4, out, ["Vehicle", "Pedestrian", "Cyclist"])
    assert entry["frame_id"] == "seq0_000" and entry["time_index"] == 4 and entry["t"] == 0.4
    assert list(entry["name"]) == ["Vehicle", "Cyclist", "Pedestrian"]
    empty = {"pred_boxes": np.zeros((0, 7)), "pred_scores": [], "pred_labels": []}
    assert len(prediction_from_output("f", 0, empty, ["Vehicle"])["name"]) == 0
    with pytest.raises(ValueError, match=r"pred_labels': expected 1-based labels in \[1, 2\]"):
        prediction_from_output("f", 0, dict(out), ["Vehicle", "Pedestrian"])
    assert make_prediction("f", 9, [], [], np.zeros((0, 7)))["t"] == 0.9


def test_perfect_predictions_score_one_with_the_waymo_metric(waymo_metric):
    infos = make_infos()
    res = evaluate_blind_time(infos, perfect_predictions(infos), ["Vehicle", "Pedestrian"])
    for metrics in [res["pooled"], *res["per_time"].values()]:
        for key in ("mAP_L1", "mAPH_L1", "mAP_L2", "mAPH_L2"):
            assert metrics[key] == pytest.approx(1.0, abs=1e-6)
    # With the default classes, Cyclist has no GT: AP 0, and the mean over three classes.
    res = evaluate_blind_time(infos, perfect_predictions(infos))
    assert res["pooled"]["OBJECT_TYPE_TYPE_CYCLIST_LEVEL_2/AP"] == 0.0
    assert res["pooled"]["mAP_L2"] == pytest.approx(2 / 3, abs=1e-6)


def test_per_time_separates_what_pooling_mixes(waymo_metric):
    # Perfect predictions for t < 0.5, nothing for t >= 0.5: per-time AP 1 then 0; pooled, half
    # of the GT is found at precision 1.
    infos = make_infos()
    preds = perfect_predictions(infos, range(5))
    with pytest.warns(UserWarning, match="30 of 60"):
        res = evaluate_blind_time(infos, preds, ["Vehicle", "Pedestrian"])
    for t, metrics in res["per_time"].items():
        assert metrics["mAP_L2"] == pytest.approx(1.0 if t < 0.5 else 0.0, abs=1e-6)
    assert res["pooled"]["mAP_L2"] == pytest.approx(0.5, abs=1e-6)
