"""Blind-time labels between the active LiDAR frame and the LiDAR frame at t
(pcdet_ev.utils.label_frame): the round trip, and the geometry of a static object."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import ego_pose, linear_motion, make_scene_infos

from pcdet_ev.utils.label_frame import annos_in_frame, frame_transform, transform_boxes


def scene():
    objects = [
        ("Vehicle", linear_motion((120.0, -40.0, 1.0), (1.2, 0.3), 0.2)),
        ("Pedestrian", linear_motion((110.0, -47.0, 1.0), (0.0, 0.0), -2.0)),  # static
    ]
    infos = make_scene_infos(objects, 3, ego=ego_pose)  # the ego turns at 0.4 rad/s
    for k, info in enumerate(infos):
        info["pose_at_t"] = np.stack([ego_pose(k + i / 10) for i in range(10)])
        for anno in info["annos"]:
            anno["gt_boxes_lidar"][:, 7:9] = [[3.0, -1.0], [0.0, 0.0]]
    return infos


def test_round_trip_is_exact():
    for info in scene():
        there = annos_in_frame(info, "active", "sensor_at_t")
        back = annos_in_frame({**info, "annos": there}, "sensor_at_t", "active")
        for a, b in zip(info["annos"], back):
            np.testing.assert_allclose(b["gt_boxes_lidar"], a["gt_boxes_lidar"], rtol=0, atol=1e-9)
        # t = 0: the two frames are one (pose_at_t[0] is pose), up to float rounding
        np.testing.assert_allclose(
            there[0]["gt_boxes_lidar"], info["annos"][0]["gt_boxes_lidar"], rtol=0, atol=1e-9
        )


def test_a_static_object_moves_against_the_ego_in_the_sensor_frame():
    """In the active frame a static object's box is the same at every t; in the frame at t it
    is where the ego at t sees it: the world point through inv(pose_at_t)."""
    info = scene()[1]
    ped = [a["gt_boxes_lidar"][1] for a in info["annos"]]
    np.testing.assert_allclose(ped[9][:3], ped[0][:3], atol=1e-9)
    moved = annos_in_frame(info, "active", "sensor_at_t")
    world = info["pose"] @ np.append(ped[0][:3], 1.0)
    for j, anno in enumerate(moved):
        want = np.linalg.inv(info["pose_at_t"][j]) @ world
        np.testing.assert_allclose(anno["gt_boxes_lidar"][1, :3], want[:3], atol=1e-9)
    yaw_ego = math.atan2(info["pose_at_t"][9][1, 0], info["pose_at_t"][9][0, 0]) - math.atan2(
        info["pose"][1, 0], info["pose"][0, 0]
    )
    assert moved[9]["gt_boxes_lidar"][1, 6] == pytest.approx(ped[9][6] - yaw_ego)
    # velocities are rotated, sizes kept
    np.testing.assert_allclose(np.linalg.norm(moved[9]["gt_boxes_lidar"][0, 7:9]),
                               math.hypot(3.0, -1.0))  # fmt: skip
    np.testing.assert_array_equal(
        moved[9]["gt_boxes_lidar"][:, 3:6], info["annos"][9]["gt_boxes_lidar"][:, 3:6]
    )


def test_bad_input_names_the_problem():
    info = scene()[0]
    with pytest.raises(ValueError, match="target: expected one of"):
        annos_in_frame(info, "active", "world")
    with pytest.raises(ValueError, match="needs its 'pose' and 'pose_at_t'"):
        annos_in_frame({**info, "pose_at_t": None}, "active", "sensor_at_t")
    with pytest.raises(ValueError, match=r"expected \(4, 4\) matrices"):
        frame_transform(np.eye(3), np.eye(4))
    assert transform_boxes(np.zeros((0, 7)), np.eye(4)).shape == (0, 7)
    assert (
        annos_in_frame(info, "active", "active")[3]["gt_boxes_lidar"]
        is info["annos"][3]["gt_boxes_lidar"]
    )
