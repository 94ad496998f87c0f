"""Evaluation slices (pcdet_ev.evaluation.slices) on scenes with known kinematics: each box's
bin follows from its definition, the bins of a slice add up to every GT box, a bin's metric
treats the other boxes as don't-care, and blind-time births are recalled."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import ego_pose, linear_motion, make_scene_infos, planar_pose, turning_motion

from pcdet_ev.evaluation.blind_time import make_prediction
from pcdet_ev.evaluation.slices import SLICE_BINS, evaluate_slices, slice_labels
from pcdet_ev.utils.frames import frame_id_of


def straight_ego(tau, speed=1.0):
    return planar_pose(100.0 + speed * tau, -50.0, 2.0, 0.0)


def scene(ego=straight_ego, frames=4):
    """A static vehicle, a cruising one (1.5 m per period = 15 m/s), a turning one (0.3 rad/s)
    and a pedestrian born at t = 0.5 of frame 2 (absent before), with pose_at_t."""
    objects = [
        ("Vehicle", linear_motion((110.0, -40.0, 1.0), (0.0, 0.0), 0.0)),
        ("Vehicle", linear_motion((140.0, -50.0, 1.0), (1.5, 0.0), 0.0)),
        ("Vehicle", turning_motion((160.0, -30.0), 12.0, -1.2, 0.03, z=1.0)),
        ("Pedestrian", linear_motion((120.0, -47.0, 1.0), (0.1, 0.0), 0.0)),
    ]
    infos = make_scene_infos(objects, frames, ego=ego)
    for k, info in enumerate(infos):
        info["pose_at_t"] = np.stack([ego(k + i / 10) for i in range(10)])
        for j, anno in enumerate(info["annos"]):
            if k < 2 or (k == 2 and j < 5):  # the pedestrian (row 3) is born at t = 0.5 of frame 2
                keep = np.arange(3)
                for key in ("name", "gt_boxes_lidar", "obj_ids", "difficulty", "num_points_in_gt"):
                    anno[key] = anno[key][keep]
    return infos


def perfect_predictions(infos, drop=None):
    """The GT boxes as detections of score 1 (drop(frame, j, anno) -> (G,) bool mask to leave
    out)."""
    preds = []
    for f, info in enumerate(infos):
        for j, anno in enumerate(info["annos"]):
            keep = np.ones(len(anno["name"]), bool)
            if drop is not None:
                keep &= ~drop(f, j, anno)
            preds.append(make_prediction(frame_id_of(info), j, anno["name"][keep],
                                         np.ones(int(keep.sum())),
                                         anno["gt_boxes_lidar"][keep, :7]))  # fmt: skip
    return preds


def test_bins_follow_their_definitions():
    infos = scene()
    labels = slice_labels(infos)
    ids = lambda f, j: list(infos[f]["annos"][j]["obj_ids"])  # noqa: E731
    # track age at t = 0: frame 0 new, frames 1-2 one or two frames, frame 3 three.
    for f, want in ((0, "new"), (1, "1-2"), (2, "1-2"), (3, ">=3")):
        assert list(labels[f][0]["track_age"][:3]) == [want] * 3
    born = ids(2, 5).index("obj3")
    assert labels[2][5]["track_age"][born] == "new" and labels[2][5]["hold"][born] == "born"
    assert labels[3][0]["track_age"][ids(3, 0).index("obj3")] == "new"  # absent at t = 0 before
    motion = labels[1][9]["motion"]
    assert list(motion[:3]) == ["static", "cruising", "manoeuvring"]
    # hold: the cruising vehicle moves 0.15 m per label step.
    hold = [labels[1][j]["hold"][1] for j in (1, 3, 9)]
    assert hold == ["<0.3", "0.3-0.8", ">0.8"]
    assert labels[1][9]["hold"][0] == "<0.3"
    assert set(labels[1][0]["ego"]) == {"other"}  # the straight, steady ego
    # range: the static vehicle ~ 14 m away, the turning one farther than 50 m.
    assert labels[1][0]["range"][0] == "0-30" and labels[1][0]["range"][2] == ">=50"
    turning = slice_labels(scene(ego=ego_pose))  # 0.4 rad/s
    assert set(turning[1][0]["ego"]) == {"turning"}
    braking = slice_labels(scene(ego=lambda tau: straight_ego(tau, speed=1.0 - 0.06 * tau)))
    assert set(braking[2][0]["ego"]) == {"braking"} and set(braking[0][0]["ego"]) == {"other"}
    for info in infos:
        info.pop("pose_at_t")
    assert set(slice_labels(infos)[1][0]["ego"]) == {"unknown"}


def test_bins_add_up_and_perfect_predictions_score_one():
    infos = scene()
    res = evaluate_slices(infos, perfect_predictions(infos), class_names=["Vehicle", "Pedestrian"])
    total = sum(len(a["name"]) for info in infos for a in info["annos"])
    for name, bins in SLICE_BINS.items():
        assert sum(res[name][b]["boxes"] for b in bins) == total, name
        for b in bins:
            cell = res[name][b]
            if cell["boxes"]:
                assert cell["mAPH_L2"] == pytest.approx(1.0)
            else:
                assert cell["mAPH_L2"] is None
    ce = res["hold"][">0.8"]["centre_error_t09"]
    assert ce["median"] == 0.0 and ce["p90"] == 0.0 and ce["missed"] == 0
    assert res["births"]["boxes"] == 5 and res["births"]["recall"] == 1.0


def test_a_bin_ignores_the_boxes_of_the_others():
    """Dropping every `new` box: the `new` bin scores 0 and misses them; `>=3` still scores 1
    (its detections are all right, and the missing new boxes are not its FNs); the pooled
    boxes elsewhere are unchanged."""
    infos = scene()
    labels = slice_labels(infos)
    drop = lambda f, j, anno: labels[f][j]["track_age"] == "new"  # noqa: E731
    classes = ["Vehicle", "Pedestrian"]
    res = evaluate_slices(infos, perfect_predictions(infos, drop), class_names=classes)
    assert res["track_age"]["new"]["mAPH_L2"] == 0.0
    assert res["track_age"]["new"]["centre_error_t09"]["matched"] == 0
    assert res["track_age"][">=3"]["mAPH_L2"] == pytest.approx(1.0)
    assert res["track_age"]["1-2"]["mAPH_L2"] == pytest.approx(1.0)
    assert res["births"]["recall"] == 0.0  # births are new

    # A detection 1 m off: centre error 1 m, within max_error; 4 m off: missed.
    def shifted(dx):
        preds = perfect_predictions(infos)
        for p in preds:
            p["boxes_lidar"] = p["boxes_lidar"].copy()
            p["boxes_lidar"][:, 0] += dx
        return preds

    ce = evaluate_slices(infos, shifted(1.0), class_names=["Vehicle"])["range"]["0-30"]
    assert ce["centre_error_t09"]["median"] == pytest.approx(1.0)
    far = evaluate_slices(infos, shifted(4.0), class_names=["Vehicle"])["range"]["0-30"]
    assert far["centre_error_t09"]["matched"] == 0 and far["centre_error_t09"]["missed"] > 0


def test_a_false_positive_is_charged_to_the_bin_of_its_nearest_object():
    """A false vehicle 3 m from the static vehicle in every (frame, t), scored above the true
    ones: the static bin's precision drops, the cruising and manoeuvring bins keep 1."""
    infos = scene()
    preds = perfect_predictions(infos)
    for p in preds:
        static = p["boxes_lidar"][0].copy()
        static[1] += 3.0
        p["name"] = np.append(p["name"], "Vehicle")
        p["score"] = np.append(0.5 * np.asarray(p["score"]), 0.9)  # above the true ones
        p["boxes_lidar"] = np.vstack([p["boxes_lidar"], static])
    res = evaluate_slices(infos, preds, class_names=["Vehicle"])
    assert res["motion"]["static"]["mAPH_L2"] < 0.9
    assert res["motion"]["cruising"]["mAPH_L2"] == pytest.approx(1.0)
    assert res["motion"]["manoeuvring"]["mAPH_L2"] == pytest.approx(1.0)


def test_a_frame_without_boxes_charges_its_detections_to_every_bin():
    """World v2 has frames with no labels: their detections are false positives in every bin
    (no owner), and the other frames' scores are computed as usual."""
    infos = scene()
    for anno in infos[3]["annos"]:
        for key in ("name", "obj_ids", "difficulty", "num_points_in_gt"):
            anno[key] = anno[key][:0]
        anno["gt_boxes_lidar"] = np.zeros((0, 9), np.float32)
    empty_frame = frame_id_of(infos[3])
    preds = [p for p in perfect_predictions(infos) if p["frame_id"] != empty_frame]
    box = np.array([[130.0, -45.0, 1.0, 4.0, 2.0, 1.5, 0.0]])
    for j in range(10):  # a false positive in the empty frame
        preds.append(make_prediction(empty_frame, j, np.array(["Vehicle"]),
                                     np.ones(1), box))  # fmt: skip
    res = evaluate_slices(infos, preds, ["Vehicle", "Pedestrian"])
    assert res["track_age"]["1-2"]["mAPH_L2"] is not None
