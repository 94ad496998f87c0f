"""pcdet_ev.datasets.synthetic.stats on scenes with known kinematics, and the stats.json the
generator writes beside a dataset."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from helpers import ego_pose, linear_motion, make_scene_infos, planar_pose, turning_motion

from pcdet_ev.datasets.synthetic.stats import dataset_stats, format_stats, main


def straight_ego(tau):
    return planar_pose(100.0 + 1.0 * tau, -50.0, 2.0, 0.0)


def braking(p0, v, a):
    """x = x0 + v tau + a tau^2 / 2 (metres and periods), heading 0."""
    return lambda tau: (p0[0] + v * tau + 0.5 * a * tau * tau, p0[1], p0[2], 0.0)


def with_camera(infos, f=100.0):
    """image_0 at the LiDAR origin looking along +x (Waymo camera axes), 200 x 100 px."""
    for info in infos:
        info["image"] = {
            "image_shape_0": (100, 200),
            "image_0_intrinsic": np.array([[f, 0, 100, 0], [0, f, 50, 0], [0, 0, 1, 0]], float),
            "image_0_extrinsic": np.eye(4),
        }
        info["pose_at_t"] = None
    return infos


def test_figures_follow_their_definitions():
    objects = [
        ("Vehicle", turning_motion((130.0, -40.0), 20.0, -1.0, 0.03, z=1.0)),  # 0.3 rad/s
        ("Vehicle", braking((120.0, -46.0, 1.0), 1.2, -0.04)),  # 12 m/s, -4 m/s^2
        ("Vehicle", linear_motion((125.0, -50.0, 1.0), (0.0, 1.0), math.pi / 2)),  # 10 m/s, y
        ("Pedestrian", linear_motion((110.0, -45.0, 1.0), (0.15, 0.0), 0.0)),  # born later
    ]
    infos = make_scene_infos(objects, 5, ego=straight_ego)
    for k, info in enumerate(infos):
        info["pose_at_t"] = np.stack([straight_ego(k + i / 10) for i in range(10)])
        for j, anno in enumerate(info["annos"]):
            if k < 2 or (k == 2 and j < 4):  # the pedestrian first appears at t = 0.4 of frame 2
                for key in ("name", "gt_boxes_lidar", "obj_ids", "difficulty", "num_points_in_gt"):
                    anno[key] = anno[key][:3]
    s = dataset_stats(infos)
    assert s["frames"] == 5 and s["boxes_t0"] == 3 * 5 + 2
    assert s["moving_vehicle_boxes"] == 15
    assert s["vehicle_yaw_rate_gt_0.15"] == pytest.approx(5 / 15)  # the turning vehicle
    # -4 m/s^2 from frame 1 on, for the braking vehicle only (frame 0 has no previous one)
    assert s["vehicle_accel_gt_2"] == pytest.approx(4 / 12)
    assert s["blind_time_births"] == 1  # the pedestrian in frame 2
    assert s["first_sightings"] == 1  # ... then at t = 0 of frame 3, 1.5 m/s, ~ 12 m away
    assert s["first_sightings_within_30m"] == 1.0
    assert s["sequence_start_boxes"] == pytest.approx(3 / 17)
    assert s["ego_yaw_rate_gt_0.1"] == 0.0
    turning = make_scene_infos(objects[:1], 3, ego=ego_pose)  # 0.4 rad/s
    for k, info in enumerate(turning):
        info["pose_at_t"] = np.stack([ego_pose(k + i / 10) for i in range(10)])
    assert dataset_stats(turning)["ego_yaw_rate_gt_0.1"] == 1.0
    text = format_stats(s)
    assert "vehicle_yaw_rate_gt_0.15: 0.3333 (v2 target >= 0.15: met)" in text
    assert "sequence_start_boxes: 0.1765 (v2 target < 0.02: not met)" in text


def test_image_motion_of_a_moving_vehicle():
    """10 m/s across the view at 20 m, f = 100 px: 100 * 0.9 / 20 = 4.5 px per 90 ms."""
    objects = [("Vehicle", linear_motion((120.0, -50.0, 2.0), (0.0, 1.0), math.pi / 2))]
    infos = with_camera(make_scene_infos(objects, 2, ego=lambda tau: planar_pose(100, -50, 2, 0)))
    assert dataset_stats(infos)["vehicle_image_motion_px_median"] == pytest.approx(4.5, rel=1e-6)


def test_cli_and_the_generators_stats_file(tiny_synth_root, tmp_path, capsys):
    doc = json.loads((tiny_synth_root / "stats.json").read_text())
    assert set(doc) == {"train", "val"} and doc["val"]["sequences"] == 1
    assert main([str(tiny_synth_root), "--split", "train", "--out", str(tmp_path / "s.json")]) == 0
    assert json.loads((tmp_path / "s.json").read_text()) == doc["train"]
    assert "first_sightings_per_moving_box" in capsys.readouterr().out
