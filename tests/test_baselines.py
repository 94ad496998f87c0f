"""Blind-time baselines and box association, on synthetic scenes with known kinematics.

Scenes are built (tests/helpers.py) from closed-form world motion (constant velocity, constant
turn rate) and an ego that drives and turns, then expressed in each active frame's LiDAR frame as
the 100 FPS infos do. Fed with GT boxes as detections, each baseline has a known answer.
"""

import itertools
import math

import numpy as np
import pytest
from helpers import (
    MOVING_LINEAR,
    MOVING_TURNING,
    ego_pose,
    linear_motion,
    make_scene_infos,
    max_box_error,
    planar_pose,
    turning_motion,
)

from pcdet_ev.evaluation.baselines import (
    detections_at_time,
    gt_detections,
    offline_box_interp,
    online_const_velocity,
    online_hold,
    oracle_sensor,
)
from pcdet_ev.evaluation.blind_time import BLIND_TIMES, evaluate_blind_time
from pcdet_ev.evaluation.waymo_metric import compute_waymo_metrics
from pcdet_ev.tracking.association import (
    associate_boxes,
    nearest_same_class,
    relative_transform,
    transform_boxes,
    wrap_angle,
    wrap_half_turn,
)
from pcdet_ev.tracking.motion import extrapolate_ctrv, interpolate_boxes


def assert_boxes_close(pred, gt, atol=1e-9):
    np.testing.assert_allclose(pred[:, :6], gt[:, :6], atol=atol, rtol=0)
    np.testing.assert_allclose(wrap_angle(pred[:, 6] - gt[:, 6]), 0.0, atol=atol)


@pytest.fixture(scope="module")
def waymo_metric():
    return compute_waymo_metrics


# ---------------------------------------------------------------- geometry helpers


def test_wrap_angle_and_half_turn():
    a = np.array([0.0, math.pi, -math.pi, 3 * math.pi + 0.1, -0.5, 7.0])
    w = wrap_angle(a)
    assert np.all((w >= -math.pi) & (w < math.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    h = wrap_half_turn(np.array([0.1, math.pi - 0.1, -math.pi + 0.2, math.pi / 2 + 0.01]))
    np.testing.assert_allclose(h, [0.1, -0.1, 0.2, -math.pi / 2 + 0.01], atol=1e-12)


def test_transform_boxes_matches_points_and_round_trips():
    rng = np.random.default_rng(0)
    pose_a = ego_pose(0.0)
    pose_b = ego_pose(3.0)
    boxes = np.column_stack(
        [rng.uniform(-30, 30, (6, 3)), rng.uniform(0.5, 4, (6, 3)), rng.uniform(-4, 4, 6)]
    )
    a_to_b = relative_transform(pose_a, pose_b)
    moved = transform_boxes(boxes, a_to_b)
    # The centre and a point one metre along the heading, moved as points, give the new box.
    tip = boxes[:, :3] + np.column_stack(
        [np.cos(boxes[:, 6]), np.sin(boxes[:, 6]), 0 * boxes[:, 6]]
    )
    for i in range(len(boxes)):
        c = np.linalg.inv(pose_b) @ pose_a @ np.append(boxes[i, :3], 1.0)
        t = np.linalg.inv(pose_b) @ pose_a @ np.append(tip[i], 1.0)
        np.testing.assert_allclose(moved[i, :3], c[:3], atol=1e-9)
        assert abs(wrap_angle(moved[i, 6] - math.atan2(t[1] - c[1], t[0] - c[0]))) < 1e-9
    np.testing.assert_allclose(moved[:, 3:6], boxes[:, 3:6])
    back = transform_boxes(moved, relative_transform(pose_b, pose_a))
    assert_boxes_close(back, boxes)
    assert transform_boxes(np.zeros((0, 9)), a_to_b).shape == (0, 7)
    with pytest.raises(ValueError, match="transform"):
        transform_boxes(boxes, np.eye(3))


# ---------------------------------------------------------------- association


def _brute_force_association(a, na, b, nb, limit):
    """Max number of feasible pairs, then min total distance, by enumeration."""
    best = (0, 0.0, [])
    n = len(a)
    for k in range(min(len(a), len(b)), 0, -1):
        for rows in itertools.combinations(range(n), k):
            for cols in itertools.permutations(range(len(b)), k):
                total = 0.0
                ok = True
                for r, c in zip(rows, cols):
                    d = math.hypot(a[r, 0] - b[c, 0], a[r, 1] - b[c, 1])
                    if na[r] != nb[c] or d > limit:
                        ok = False
                        break
                    total += d
                if ok and (k > best[0] or (k == best[0] and total < best[1] - 1e-12)):
                    best = (k, total, sorted(zip(rows, cols)))
        if best[0] == k:
            break
    return best


def test_association_matches_brute_force_on_random_scenes():
    rng = np.random.default_rng(1)
    for _ in range(60):
        na_, nb_ = rng.integers(0, 5, 2)
        a = rng.uniform(0, 6, (na_, 7))
        b = rng.uniform(0, 6, (nb_, 7))
        names_a = rng.choice(["Vehicle", "Cyclist"], na_)
        names_b = rng.choice(["Vehicle", "Cyclist"], nb_)
        ia, ib = associate_boxes(a, names_a, b, names_b, 2.5)
        count, total, pairs = _brute_force_association(a, names_a, b, names_b, 2.5)
        assert len(ia) == count
        got = sum(math.hypot(*(a[i, :2] - b[j, :2])) for i, j in zip(ia, ib))
        assert got == pytest.approx(total, abs=1e-9)
        assert np.all(names_a[ia] == names_b[ib])
        assert list(ia) == sorted(ia) and len(set(ib)) == len(ib)


def test_association_is_optimal_not_greedy_and_gated():
    # Greedy nearest-first would take a0-b0 (0.9) and leave a1 unmatched (a1-b1 is 3.0 > 2).
    a = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    b = np.array([[0.9, 0, 0], [-1.0, 0, 0]])
    ia, ib = associate_boxes(a, ["Vehicle"] * 2, b, ["Vehicle"] * 2, 2.0)
    assert list(zip(ia, ib)) == [(0, 1), (1, 0)]
    # Different classes never associate; farther than the class's limit neither.
    ia, ib = associate_boxes(a, ["Vehicle", "Pedestrian"], b, ["Pedestrian", "Vehicle"], 5.0)
    assert list(zip(ia, ib)) == [(0, 1), (1, 0)]
    limits = {"Vehicle": 0.5, "Pedestrian": 5.0}
    ia, ib = associate_boxes(a, ["Vehicle", "Pedestrian"], b, ["Vehicle", "Pedestrian"], limits)
    assert list(zip(ia, ib)) == [(1, 1)]
    empty = np.zeros((0, 7))
    assert [len(x) for x in associate_boxes(empty, [], b, ["Vehicle"] * 2, 1.0)] == [0, 0]
    with pytest.raises(ValueError, match="no entry for class 'Cyclist'"):
        associate_boxes(a, ["Cyclist"] * 2, b, ["Cyclist"] * 2, {"Vehicle": 1.0})
    with pytest.raises(ValueError, match="names_b"):
        associate_boxes(a, ["Vehicle"] * 2, b, ["Vehicle"], 1.0)


# ---------------------------------------------------------------- motion models


def test_interpolate_heading_slerp_across_the_wrap():
    b0 = np.array([[0, 0, 0, 4, 2, 1.5, math.pi - 0.1]])
    b1 = np.array([[2, 4, 1, 5, 2, 1.5, -math.pi + 0.1]])
    out = interpolate_boxes(b0, b1, [0.0, 0.25, 0.5, 0.75, 1.0])
    expected = wrap_angle(math.pi - 0.1 + 0.2 * np.array([0, 0.25, 0.5, 0.75, 1.0]))
    np.testing.assert_allclose(wrap_angle(out[:, 0, 6] - expected), 0.0, atol=1e-12)
    assert abs(abs(out[2, 0, 6]) - math.pi) < 1e-12  # through pi, not through 0
    np.testing.assert_allclose(out[2, 0, :6], [1, 2, 0.5, 4.5, 2, 1.5])
    # The short way the other side of zero, and a heading flip read as no turn.
    out = interpolate_boxes([[0, 0, 0, 1, 1, 1, 0.1]], [[0, 0, 0, 1, 1, 1, -0.1]], [0.5])
    assert out[0, 0, 6] == pytest.approx(0.0, abs=1e-12)
    out = interpolate_boxes([[0, 0, 0, 1, 1, 1, 0.2]], [[0, 0, 0, 1, 1, 1, 0.3 - math.pi]], [0.5])
    assert out[0, 0, 6] == pytest.approx(0.25, abs=1e-12)


def test_extrapolate_ctrv_straight_turning_and_static():
    ts = np.array([0.0, 0.3, 0.9])
    # Straight: linear extrapolation, z too.
    out = extrapolate_ctrv([[0, 0, 1, 4, 2, 1.5, 0.5]], [[1, 2, 1.5, 4, 2, 1.5, 0.5]], 1, ts)
    np.testing.assert_allclose(out[:, 0, :3], [[1, 2, 1.5], [1.3, 2.6, 1.65], [1.9, 3.8, 1.95]])

    # Turning on a circle of radius 10 about the origin, 0.2 rad per period.
    def on_circle(a):
        return [10 * math.cos(a), 10 * math.sin(a), 0, 4, 2, 1.5, a + math.pi / 2]

    out = extrapolate_ctrv([on_circle(-0.2)], [on_circle(0.0)], 1, ts)
    for j, t in enumerate(ts):
        assert_boxes_close(out[j], np.array([on_circle(0.2 * t)]))
    # A gap of two periods.
    out = extrapolate_ctrv([on_circle(-0.4)], [on_circle(0.0)], 2, ts)
    assert_boxes_close(out[2], np.array([on_circle(0.18)]))
    # Not moving, turning in place.
    out = extrapolate_ctrv([[3, 3, 0, 1, 1, 1, 0.0]], [[3, 3, 0, 1, 1, 1, 0.1]], 1, ts)
    np.testing.assert_allclose(out[:, 0, :2], 3.0)
    np.testing.assert_allclose(out[:, 0, 6], 0.1 + 0.1 * ts)


# ---------------------------------------------------------------- baselines on scenes


def test_hold_is_perfect_for_static_objects_with_a_moving_ego():
    static = [
        ("Vehicle", linear_motion((125.0, -40.0, 1.0), (0.0, 0.0), 0.4)),
        ("Pedestrian", linear_motion((115.0, -45.0, 0.9), (0.0, 0.0), -2.0)),
    ]
    infos = make_scene_infos(static, 3)
    preds = online_hold(infos, gt_detections(infos))
    assert len(preds) == 30
    assert max_box_error(preds, infos) < 1e-9
    # And all of it is the t = 0 box, whatever t.
    for p in preds:
        assert p["t"] == BLIND_TIMES[p["time_index"]]
        np.testing.assert_array_equal(p["name"], ["Vehicle", "Pedestrian"])


def test_hold_degrades_with_motion_known_numbers(waymo_metric):
    # A vehicle (4.5 m long) driving 1 m per period along its heading: the held box's IoU is
    # (4.5 - t) / (4.5 + t) >= 0.7 up to t = 0.7 and below it from t = 0.8.
    objects = [("Vehicle", linear_motion((130.0, -40.0, 1.0), (math.cos(0.3), math.sin(0.3)), 0.3))]
    ego_static = lambda tau: planar_pose(100.0, -50.0, 2.0, 0.3)  # noqa: E731
    infos = make_scene_infos(objects, 1, ego=ego_static)
    preds = online_hold(infos, gt_detections(infos))
    res = evaluate_blind_time(infos, preds, ["Vehicle"], metric_fn=waymo_metric)
    aps = [res["per_time"][t]["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2/AP"] for t in BLIND_TIMES]
    np.testing.assert_allclose(aps, [1.0] * 8 + [0.0] * 2, atol=1e-6)
    # Pooled: 8 TP, 2 FP, 2 FN at one score: P = R = 0.8 and AP = P * R.
    assert res["pooled"]["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2/AP"] == pytest.approx(0.64, abs=1e-5)


def test_const_velocity_is_perfect_for_constant_velocity_motion(waymo_metric):
    infos = make_scene_infos(MOVING_LINEAR, 4)
    preds = online_const_velocity(infos, gt_detections(infos))
    later = {f"seq_a_{k:03d}" for k in (1, 2, 3)}
    assert max_box_error(preds, infos, later) < 1e-9
    # The first frame has no previous frame: held.
    hold = online_hold(infos, gt_detections(infos))
    for p, h in zip(preds, hold):
        if p["frame_id"] == "seq_a_000":
            np.testing.assert_array_equal(p["boxes_lidar"], h["boxes_lidar"])
    assert max_box_error(preds, infos, {"seq_a_000"}) > 0.5
    res = evaluate_blind_time(
        infos[1:], [p for p in preds if p["frame_id"] in later], metric_fn=waymo_metric
    )
    for key in ("mAP_L1", "mAPH_L1", "mAP_L2", "mAPH_L2"):
        assert res["pooled"][key] == pytest.approx(1.0, abs=1e-6)


def test_const_velocity_is_perfect_for_constant_turn_rate_motion():
    infos = make_scene_infos(MOVING_TURNING, 3)
    preds = online_const_velocity(infos, gt_detections(infos))
    assert max_box_error(preds, infos, {"seq_a_001", "seq_a_002"}) < 1e-8
    # A detector flipping the heading in the previous frame does not change the extrapolation.
    dets = gt_detections(infos)
    flipped = {k: dict(v) for k, v in dets.items()}
    boxes = flipped["seq_a_001"]["boxes_lidar"].copy()
    boxes[:, 6] = wrap_angle(boxes[:, 6] + math.pi)
    flipped["seq_a_001"]["boxes_lidar"] = boxes
    preds_flipped = online_const_velocity(infos, flipped)
    assert max_box_error(preds_flipped, infos, {"seq_a_002"}) < 1e-8


def test_const_velocity_across_a_missing_frame_uses_the_gap():
    infos = make_scene_infos(MOVING_TURNING, 4)
    kept = [infos[0], infos[2], infos[3]]  # frame 1 is missing
    dets = gt_detections(kept)
    preds = online_const_velocity(kept, dets, max_frame_gap=2)
    assert max_box_error(preds, kept, {"seq_a_002", "seq_a_003"}) < 1e-8
    held = online_const_velocity(kept, dets)  # max_frame_gap = 1: frame 2 has no previous
    assert max_box_error(held, kept, {"seq_a_002"}) > 0.1
    # context_infos give neighbours without predictions of their own.
    preds = online_const_velocity(infos[2:], gt_detections(infos), context_infos=infos)
    assert {p["frame_id"] for p in preds} == {"seq_a_002", "seq_a_003"}
    assert max_box_error(preds, infos) < 1e-8


def test_offline_interp_is_perfect_for_constant_velocity_motion():
    infos = make_scene_infos(MOVING_LINEAR, 3)
    preds = offline_box_interp(infos, gt_detections(infos))
    assert max_box_error(preds, infos, {"seq_a_000", "seq_a_001"}) < 1e-9
    # The last frame has no next frame: held.
    assert max_box_error(preds, infos, {"seq_a_002"}) > 0.5
    for p in preds:
        if p["frame_id"] == "seq_a_002":
            np.testing.assert_array_equal(
                p["boxes_lidar"], infos[2]["annos"][0]["gt_boxes_lidar"][:, :7]
            )


def test_offline_interp_of_a_turn_cuts_the_chord():
    # On a circle the interpolated centre runs along the chord: at mid-interval it is the
    # sagitta R (1 - cos(theta / 2)) inside the arc, while the heading (SLERP) stays exact.
    radius, omega = 10.0, 0.2  # 2 m per period
    objects = [("Vehicle", turning_motion((130.0, -40.0), radius, 0.2, omega))]
    infos = make_scene_infos(objects, 2)
    preds = offline_box_interp(infos, gt_detections(infos), times=[0.5])
    gt = infos[0]["annos"][5]["gt_boxes_lidar"][0]
    box = preds[0]["boxes_lidar"][0]
    sagitta = radius * (1 - math.cos(omega / 2))
    assert math.hypot(*(box[:2] - gt[:2])) == pytest.approx(sagitta, rel=1e-9)
    assert wrap_angle(box[6] - gt[6]) == pytest.approx(0.0, abs=1e-12)


def test_unassociated_boxes_are_held():
    objects = [
        ("Vehicle", linear_motion((130.0, -40.0, 1.0), (1.0, 0.0), 0.0)),
        ("Vehicle", linear_motion((110.0, -40.0, 1.0), (6.0, 0.0), 0.0)),  # too fast to match
    ]
    infos = make_scene_infos(objects, 2, ego=lambda tau: planar_pose(100.0, -50.0, 2.0, 0.0))
    dets = gt_detections(infos)
    interp = offline_box_interp(infos, dets, times=[0.5])
    np.testing.assert_allclose(interp[0]["boxes_lidar"][0, 0], 30.5)
    np.testing.assert_allclose(interp[0]["boxes_lidar"][1, 0], 10.0)
    # A class mismatch blocks the association too.
    dets["seq_a_001"]["name"] = np.array(["Cyclist", "Cyclist"])
    interp = offline_box_interp(infos, dets, times=[0.5])
    np.testing.assert_allclose(interp[0]["boxes_lidar"][:, 0], [30.0, 10.0])
    # A frame without detections: a warning, and no boxes.
    del dets["seq_a_000"]
    with pytest.warns(UserWarning, match="1 frames have no entry"):
        preds = online_hold(infos, dets)
    assert [len(p["name"]) for p in preds[:10]] == [0] * 10


def test_oracle_sensor_with_true_boxes_is_perfect(waymo_metric):
    infos = make_scene_infos(MOVING_TURNING, 2)

    def detect(info, t):
        anno = info["annos"][int(round(t * 10))]
        n = len(anno["name"])
        return {"name": anno["name"], "score": np.ones(n), "boxes_lidar": anno["gt_boxes_lidar"]}

    preds = oracle_sensor(detect, infos)
    assert max_box_error(preds, infos) == 0.0
    res = evaluate_blind_time(infos, preds, ["Vehicle", "Cyclist"], metric_fn=waymo_metric)
    assert res["pooled"]["mAPH_L2"] == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError, match=r"detect_fn\(frame 'seq_a_000', t = 0.0\).*score"):
        oracle_sensor(lambda info, t: {"name": [], "boxes_lidar": np.zeros((0, 7))}, infos)


def test_detections_at_time_round_trip():
    infos = make_scene_infos(MOVING_LINEAR, 2)
    dets = gt_detections(infos)
    preds = online_hold(infos, dets)
    back = detections_at_time(preds, 0)
    assert set(back) == set(dets)
    for k in dets:
        np.testing.assert_array_equal(back[k]["boxes_lidar"], dets[k]["boxes_lidar"])
    # min_points and class filters of the perfect detector
    infos[0]["annos"][0]["num_points_in_gt"][0] = 0
    dets = gt_detections(infos, class_names=["Vehicle"])
    assert len(dets["seq_a_000"]["name"]) == 1 and len(dets["seq_a_001"]["name"]) == 2


def test_baseline_input_errors():
    infos = make_scene_infos(MOVING_LINEAR, 2)
    dets = gt_detections(infos)
    bad = [dict(i) for i in infos]
    bad[0]["pose"] = np.eye(3)
    with pytest.raises(ValueError, match="frame 'seq_a_000'.*pose"):
        online_const_velocity(bad, dets)
    with pytest.raises(ValueError, match="appears twice"):
        online_hold(infos + infos[:1], dets)
    with pytest.raises(ValueError, match="not a label time"):
        online_hold(infos, dets, times=[0.05])
    dets["seq_a_001"] = {"name": ["Vehicle"], "score": [1.0], "boxes_lidar": np.ones((2, 7))}
    with pytest.raises(ValueError, match=r"detections\['seq_a_001'\].*name"):
        offline_box_interp(infos, dets)
    dets["seq_a_001"] = {"name": ["Vehicle"], "score": [1.0], "boxes_lidar": np.zeros((1, 7))}
    with pytest.raises(ValueError, match=r"detections\['seq_a_001'\].*size .* > 0"):
        offline_box_interp(infos, dets)


@pytest.mark.parametrize("seed", range(3))
def test_nearest_same_class_matches_a_loop(seed):
    rng = np.random.default_rng(seed)
    classes = np.array(["Vehicle", "Pedestrian", "Cyclist"])
    boxes, gt = rng.uniform(-5, 5, (12, 7)), rng.uniform(-5, 5, (9, 7))
    names, gt_names = rng.choice(classes, 12), rng.choice(classes, 9)
    got = nearest_same_class(boxes, names, gt, gt_names, 2.0)
    for i in range(len(boxes)):  # the slow reference
        best, want = np.inf, -1
        for j in range(len(gt)):
            d = float(np.hypot(*(boxes[i, 0:2] - gt[j, 0:2])))
            if gt_names[j] == names[i] and d < best:
                best, want = d, j
        assert got[i] == (want if best <= 2.0 else -1)
    assert nearest_same_class(boxes[:0], names[:0], gt, gt_names, 2.0).shape == (0,)
    assert np.all(nearest_same_class(boxes, names, gt[:0], gt_names[:0], 2.0) == -1)


def test_frames_without_boxes_stored_as_empty_arrays_of_any_shape():
    """A frame with no labels may store gt_boxes_lidar as (0, 9), (0,) or []; the baselines,
    the trackers and box_rows take each as no boxes (world v2 writes (0, 9))."""
    from pcdet_ev.evaluation.baselines import BASELINES, gt_detections
    from pcdet_ev.utils.array_utils import box_rows

    for empty in (np.zeros((0, 9), np.float32), np.zeros(0), []):
        assert box_rows(empty, 0).shape == (0, 9 if np.ndim(empty) == 2 else 7)
    assert box_rows(np.arange(14.0), 2).shape == (2, 7)
    infos = []
    for k in range(3):
        anno = {"name": np.array([], dtype="<U10"), "gt_boxes_lidar": np.zeros((0, 9), np.float32),
                "obj_ids": np.array([], dtype="<U64"), "difficulty": np.zeros(0, np.int32),
                "num_points_in_gt": np.zeros(0, np.int32)}  # fmt: skip
        infos.append({"sequence_name": "s", "sample_idx": k, "pose": np.eye(4),
                      "annos": [dict(anno) for _ in range(10)]})  # fmt: skip
    dets = gt_detections(infos)
    assert all(len(d["name"]) == 0 for d in dets.values())
    for name in ("online_hold", "online_kalman_motion", "offline_box_interp"):
        preds = BASELINES[name](infos, dets)
        assert len(preds) == 30 and all(len(p["name"]) == 0 for p in preds)
