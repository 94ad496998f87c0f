"""The online Kalman baseline on synthetic scenes with known kinematics (tests/helpers.py).

Exact detections check the motion model, seeded noisy ones check that the filter averages the
noise that the two-frame const-velocity extrapolation amplifies.
"""

import math

import numpy as np
import pytest
from helpers import (
    MOVING_LINEAR,
    MOVING_TURNING,
    linear_motion,
    make_scene_infos,
    max_box_error,
    planar_pose,
)

from pcdet_ev.evaluation.baselines import (
    BASELINES,
    gt_detections,
    online_const_velocity,
    online_hold,
    online_kalman,
    online_kalman_motion,
)
from pcdet_ev.evaluation.blind_time import BLIND_TIMES
from pcdet_ev.tracking.association import wrap_angle
from pcdet_ev.tracking.kalman import turn_matrices


def _centre_errors(preds, infos, frame_id, time_index):
    """BEV centre errors (K,) of the prediction at (frame_id, time_index) against the GT."""
    info = next(i for i in infos if f"{i['sequence_name']}_{i['sample_idx']:03d}" == frame_id)
    gt = info["annos"][time_index]["gt_boxes_lidar"]
    pred = next(p for p in preds if p["frame_id"] == frame_id and p["time_index"] == time_index)
    return np.hypot(*(pred["boxes_lidar"][:, 0:2] - gt[:, 0:2]).T)


HEADING_SIGMA = math.radians(3.0)


def _noisy(dets, rng, sigma=0.1, sigma_heading=HEADING_SIGMA):
    out = {}
    for frame_id, det in dets.items():
        boxes = det["boxes_lidar"].copy()
        boxes[:, 0:3] += rng.normal(0.0, sigma, (len(boxes), 3))
        boxes[:, 6] += rng.normal(0.0, sigma_heading, len(boxes))
        out[frame_id] = {**det, "boxes_lidar": boxes}
    return out


def test_turn_matrices_straight_and_quarter_turn():
    a, rot = turn_matrices(0.0, 2.0)
    np.testing.assert_allclose(a, 2.0 * np.eye(2))
    np.testing.assert_allclose(rot, np.eye(2))
    # A quarter turn at unit speed along x: the velocity ends along y, the chord is (1, 1) / w.
    omega = math.pi / 2
    a, rot = turn_matrices(omega, 1.0)
    np.testing.assert_allclose(a @ [1.0, 0.0], [1 / omega, 1 / omega], atol=1e-12)
    np.testing.assert_allclose(rot @ [1.0, 0.0], [0.0, 1.0], atol=1e-12)
    # The small-angle series joins the closed form.
    np.testing.assert_allclose(turn_matrices(1e-7, 1.0)[0], turn_matrices(1e-4, 1.0)[0], atol=1e-4)


def test_straight_motion_converges_and_beats_hold():
    infos = make_scene_infos(MOVING_LINEAR, 6)
    dets = gt_detections(infos)
    kalman = online_kalman(infos, dets)
    hold = online_hold(infos, dets)
    err_k = _centre_errors(kalman, infos, "seq_a_005", 5)
    err_h = _centre_errors(hold, infos, "seq_a_005", 5)
    assert err_k.max() < 0.05
    assert np.all(err_k < 0.1 * err_h)
    assert max_box_error(kalman, infos, {"seq_a_005"}) < 0.05
    assert max_box_error(hold, infos, {"seq_a_005"}) > 0.5


def test_kalman_motion_keeps_the_detection_and_moves_it_with_the_track():
    infos = make_scene_infos(MOVING_LINEAR, 6)
    rng = np.random.default_rng(3)
    dets = _noisy(gt_detections(infos), rng, sigma=0.05, sigma_heading=0.0)
    moved = online_kalman_motion(infos, dets)
    by = {(p["frame_id"], p["time_index"]): p for p in moved}
    for k in range(10):  # the first frame's tracks are tentative: held
        np.testing.assert_array_equal(by[("seq_a_000", k)]["boxes_lidar"],
                                      dets["seq_a_000"]["boxes_lidar"][:, :7])  # fmt: skip
    det = dets["seq_a_005"]["boxes_lidar"]
    np.testing.assert_array_equal(by[("seq_a_005", 0)]["boxes_lidar"], det[:, :7])  # t = 0
    # t = 0.9: the detection moved by the track's velocity, as the GT moved
    last = next(i for i in infos if i["sample_idx"] == 5)
    gt = last["annos"]
    true = gt[9]["gt_boxes_lidar"][:, 0:2] - gt[0]["gt_boxes_lidar"][:, 0:2]
    got = by[("seq_a_005", 9)]["boxes_lidar"][:, 0:2] - det[:, 0:2]
    assert np.abs(got - true).max() < 0.1
    hold = _centre_errors(online_hold(infos, dets), infos, "seq_a_005", 9)
    assert np.all(_centre_errors(moved, infos, "seq_a_005", 9) < np.maximum(0.5 * hold, 0.15))


def test_constant_turn_rate_beats_hold():
    infos = make_scene_infos(MOVING_TURNING, 8)
    dets = gt_detections(infos)
    kalman = online_kalman(infos, dets)
    hold = online_hold(infos, dets)
    for k in (3, 5, 7):
        frame = f"seq_a_{k:03d}"
        err_k = _centre_errors(kalman, infos, frame, 9)
        err_h = _centre_errors(hold, infos, frame, 9)
        assert np.all(err_k < 0.5 * err_h), (frame, err_k, err_h)
    # Headings too: the filter's turn rate turns the boxes.
    assert max_box_error(kalman, infos, {"seq_a_007"}) < 0.1


def test_noisy_straight_track_beats_const_velocity_at_t09():
    objects = [
        ("Vehicle", linear_motion((130.0, -40.0, 1.0), (1.2, 0.3), math.atan2(0.3, 1.2))),
        ("Cyclist", linear_motion((115.0, -20.0, 0.9), (0.0, -0.5), -math.pi / 2)),
        ("Pedestrian", linear_motion((110.0, -30.0, 0.9), (0.12, 0.05), 0.4)),
    ]
    infos = make_scene_infos(objects, 30)
    frames = [f"seq_a_{k:03d}" for k in range(5, 30)]
    errors = {"kalman": [], "const_velocity": [], "hold": []}
    for seed in range(4):
        dets = _noisy(gt_detections(infos), np.random.default_rng(seed))
        runs = {
            "kalman": online_kalman(infos, dets, times=[0.9]),
            "const_velocity": online_const_velocity(infos, dets, times=[0.9]),
            "hold": online_hold(infos, dets, times=[0.9]),
        }
        for name, preds in runs.items():
            errors[name].extend(np.mean(_centre_errors(preds, infos, f, 9)) for f in frames)
    mean = {name: float(np.mean(v)) for name, v in errors.items()}
    # Two-frame extrapolation amplifies the 10 cm noise ~2x; the filter averages it.
    assert mean["kalman"] < 0.6 * mean["const_velocity"], mean
    assert mean["kalman"] < mean["hold"], mean
    assert mean["kalman"] < 0.12, mean


def test_first_frame_empty_and_missing_frames_are_held():
    infos = make_scene_infos(MOVING_LINEAR, 5)
    dets = gt_detections(infos)
    hold = online_hold(infos, dets)
    kalman = online_kalman(infos, dets)
    for p, h in zip(kalman, hold):
        if p["frame_id"] == "seq_a_000":  # no past: every track is new
            np.testing.assert_array_equal(p["boxes_lidar"], h["boxes_lidar"])
    # A frame with no boxes and a frame missing from detections: no boxes there, no crash,
    # and the tracks live through them (max_age 2), so the frame after is predicted again.
    dets["seq_a_002"] = {"name": [], "score": [], "boxes_lidar": np.zeros((0, 7))}
    del dets["seq_a_003"]
    with pytest.warns(UserWarning, match="1 frames have no entry"):
        preds = online_kalman(infos, dets)
    for p in preds:
        if p["frame_id"] in ("seq_a_002", "seq_a_003"):
            assert p["boxes_lidar"].shape == (0, 7)
    assert _centre_errors(preds, infos, "seq_a_004", 9).max() < 0.1
    # With max_age 1 they end at the second empty frame: frame 4 starts over, held.
    with pytest.warns(UserWarning):
        preds = online_kalman(infos, dets, max_age=1)
    for p, h in zip(preds, hold):
        if p["frame_id"] == "seq_a_004":
            np.testing.assert_array_equal(p["boxes_lidar"], h["boxes_lidar"])
    # No detections anywhere.
    with pytest.warns(UserWarning, match="5 frames"):
        preds = online_kalman(infos, {})
    assert len(preds) == 50 and all(len(p["name"]) == 0 for p in preds)


def test_output_one_entry_per_frame_and_time_with_the_detections_boxes():
    infos = make_scene_infos(MOVING_LINEAR, 4) + make_scene_infos(
        MOVING_TURNING[:2], 3, seq="seq_b"
    )
    dets = gt_detections(infos)
    # A false positive and a duplicate: one output box per detection all the same.
    extra = dets["seq_a_002"]
    dets["seq_a_002"] = {
        "name": np.append(extra["name"], ["Vehicle", "Pedestrian"]),
        "score": np.append(extra["score"], [0.3, 0.2]),
        "boxes_lidar": np.vstack(
            [extra["boxes_lidar"], [[5, 5, 1, 4, 2, 1.5, 0]], extra["boxes_lidar"][2]]
        ),
    }
    preds = online_kalman(infos, dets, times=(0.0, 0.3, 0.9))
    keys = [(p["frame_id"], p["time_index"]) for p in preds]
    assert len(keys) == len(set(keys)) == len(infos) * 3
    for p in preds:
        det = dets[p["frame_id"]]
        assert p["boxes_lidar"].shape == (len(det["name"]), 7)
        np.testing.assert_array_equal(p["name"], det["name"])
        np.testing.assert_array_equal(p["score"], det["score"])
        assert p["t"] == BLIND_TIMES[p["time_index"]]
    assert BASELINES["online_kalman"] is online_kalman


def test_heading_flip_is_not_a_half_turn():
    infos = make_scene_infos(MOVING_TURNING, 6)
    dets = gt_detections(infos)
    flipped = {k: dict(v) for k, v in dets.items()}
    for k in ("seq_a_002", "seq_a_004"):
        boxes = flipped[k]["boxes_lidar"].copy()
        boxes[:, 6] = wrap_angle(boxes[:, 6] + math.pi)
        flipped[k]["boxes_lidar"] = boxes
    ref = online_kalman(infos, dets)
    preds = online_kalman(infos, flipped)
    for p, r in zip(preds, ref):
        np.testing.assert_allclose(p["boxes_lidar"][:, :6], r["boxes_lidar"][:, :6], atol=1e-9)
        # The output keeps each detection's heading branch.
        turn = p["boxes_lidar"][:, 6] - r["boxes_lidar"][:, 6]
        expected = math.pi if p["frame_id"] in ("seq_a_002", "seq_a_004") else 0.0
        np.testing.assert_allclose(wrap_angle(turn - expected), 0.0, atol=1e-9)


def test_gaps_context_and_input_errors():
    infos = make_scene_infos(MOVING_LINEAR, 6)
    kept = [i for i in infos if i["sample_idx"] != 3]
    dets = gt_detections(kept)
    # max_frame_gap 1: the gap ends the tracks and frame 4 is held; 2: predicted across it.
    held = online_kalman(kept, dets)
    assert max_box_error(held, kept, {"seq_a_004"}) > 0.5
    bridged = online_kalman(kept, dets, max_frame_gap=2)
    assert max_box_error(bridged, kept, {"seq_a_004", "seq_a_005"}) < 0.1
    # Context frames feed the tracks but get no predictions.
    preds = online_kalman(infos[4:], gt_detections(infos), context_infos=infos)
    assert {p["frame_id"] for p in preds} == {"seq_a_004", "seq_a_005"}
    assert max_box_error(preds, infos, {"seq_a_005"}) < 0.05
    with pytest.raises(ValueError, match="process_noise: unknown key 'accel'"):
        online_kalman(infos, dets, process_noise={"accel": 0.1})
    with pytest.raises(ValueError, match=r"measurement_noise\['position'\]"):
        online_kalman(infos, dets, measurement_noise={"position": -1.0})
    bad = [dict(i) for i in infos]
    del bad[1]["sample_idx"]
    bad[1]["frame_id"] = "x"
    with pytest.raises(ValueError, match="frame 'x'.*sample_idx"):
        online_kalman(bad, gt_detections(infos))
    static = make_scene_infos(MOVING_LINEAR[:1], 2, ego=lambda tau: planar_pose(0, 0, 0, 0))
    assert len(online_kalman(static, gt_detections(static))) == 20


def test_uses_only_the_past():
    infos = make_scene_infos(MOVING_TURNING, 6)
    dets = _noisy(gt_detections(infos), np.random.default_rng(5))
    full = {(p["frame_id"], p["time_index"]): p["boxes_lidar"] for p in online_kalman(infos, dets)}
    for p in online_kalman(infos[:4], dets):  # the later frames' detections are still given
        np.testing.assert_array_equal(p["boxes_lidar"], full[(p["frame_id"], p["time_index"])])
