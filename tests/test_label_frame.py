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


def test_odometry_baselines_move_their_boxes_into_the_sensor_frame_at_t():
    from pcdet_ev.evaluation.baselines import BASELINES, to_label_frame
    from pcdet_ev.evaluation.blind_time import frame_id_of

    infos = scene()
    dets = {}
    for info in infos:
        a0 = info["annos"][0]
        dets[frame_id_of(info)] = {
            "name": np.asarray(a0["name"]),
            "score": np.full(len(a0["name"]), 0.9),
            "boxes_lidar": np.asarray(a0["gt_boxes_lidar"], np.float64)[:, :7],
        }
    active = BASELINES["online_hold"](infos, dets)
    # active labels: with or without odometry the same predictions
    same = BASELINES["online_hold_odometry"](infos, dets)
    for a, b in zip(active, same):
        np.testing.assert_array_equal(a["boxes_lidar"], b["boxes_lidar"])
    sensor = [dict(info, label_frame="sensor_at_t") for info in infos]
    plain = BASELINES["online_hold"](sensor, dets)
    moved = BASELINES["online_hold_odometry"](sensor, dets)
    by_id = {frame_id_of(i): i for i in sensor}
    turned = 0
    for p, m in zip(plain, moved):
        np.testing.assert_array_equal(p["boxes_lidar"], dets[p["frame_id"]]["boxes_lidar"])
        info = by_id[m["frame_id"]]
        j = int(m["time_index"])
        want = transform_boxes(
            p["boxes_lidar"], frame_transform(info["pose"], info["pose_at_t"][j])
        )
        np.testing.assert_allclose(m["boxes_lidar"], want, atol=1e-12)
        turned += j > 0 and not np.allclose(m["boxes_lidar"], p["boxes_lidar"])
    assert turned > 0
    with pytest.raises(ValueError, match="label_frame"):
        to_label_frame(plain, [dict(sensor[0], label_frame="world")])


def test_generated_sensor_frame_labels_move_back_onto_the_active_frame_ones(tmp_path):
    """The same v2 sequence written with both label frames: moving the sensor-frame labels
    back with pose / pose_at_t gives the active-frame labels (float32 storage)."""
    import pickle
    from dataclasses import replace

    from pcdet_ev.datasets.synthetic.generate import generator_preset
    from pcdet_ev.datasets.synthetic.writer import write_dataset

    base = replace(generator_preset(2), image_shape=(48, 64), night_probability=0.0,
                   scene_kwargs={"radius_m": 40.0, "warmup_s": 0.5})  # fmt: skip
    roots = {}
    for frame in ("active", "sensor_at_t"):
        roots[frame] = tmp_path / frame
        write_dataset(str(roots[frame]), 1, frames=2, seed=4, workers=1, val=0,
                      config=replace(base, label_frame=frame), progress=False)  # fmt: skip
    seq = next(p.name for p in roots["active"].iterdir() if p.name.startswith("segment"))
    name = f"{seq}/{seq}_interpolate_fov_bbox_lidar_check.pkl"
    with open(roots["active"] / name, "rb") as f:
        act = pickle.load(f)
    with open(roots["sensor_at_t"] / name, "rb") as f:
        sen = pickle.load(f)
    compared = 0
    for a, s in zip(act, sen):
        assert "label_frame" not in a and s["label_frame"] == "sensor_at_t"
        back = annos_in_frame(s, "sensor_at_t", "active")
        for j, (x, y) in enumerate(zip(a["annos"], back)):
            assert list(x["obj_ids"]) == list(y["obj_ids"])
            got, want = y["gt_boxes_lidar"], x["gt_boxes_lidar"]
            np.testing.assert_allclose(got[:, :6], want[:, :6], atol=2e-4)
            turn = (got[:, 6] - want[:, 6] + math.pi) % (2 * math.pi) - math.pi  # +-pi agree
            np.testing.assert_allclose(turn, 0.0, atol=2e-5)
            compared += len(x["obj_ids"]) * (j > 0)
    assert compared > 0


def test_the_loader_refuses_labels_of_another_frame(tiny_synth_root):
    import os

    from pcdet_ev.config import cfg_from_yaml_file
    from pcdet_ev.datasets.ev_waymo import ev_waymo_dataset as loader

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg = cfg_from_yaml_file(os.path.join(repo, "cfgs/dataset_configs/ev_synth_dataset.yaml"))
    cfg.DATA_PATH = str(tiny_synth_root)
    names = ["Vehicle", "Pedestrian", "Cyclist"]
    ds = loader.EvWaymoDataset(dataset_cfg=cfg, class_names=names, training=False)
    assert {info["label_frame"] for info in ds.infos} == {"active"}  # stamped for baselines
    cfg.LABEL_FRAME = "sensor_at_t"  # v1 infos do not state one: taken as configured
    ds = loader.EvWaymoDataset(dataset_cfg=cfg, class_names=names, training=False)
    assert {info["label_frame"] for info in ds.infos} == {"sensor_at_t"}
    cfg.LABEL_FRAME = "world"
    with pytest.raises(ValueError, match="LABEL_FRAME"):
        loader.EvWaymoDataset(dataset_cfg=cfg, class_names=names, training=False)


def test_the_loader_refuses_an_info_stating_another_label_frame(tmp_path, tiny_synth_root):
    import os
    import pickle
    import shutil

    from pcdet_ev.config import cfg_from_yaml_file
    from pcdet_ev.datasets.ev_waymo import ev_waymo_dataset as loader

    root = tmp_path / "root"
    shutil.copytree(tiny_synth_root, root)
    seq = (root / "ImageSets" / "val_sample.txt").read_text().split()[0]
    pkl = root / seq / f"{seq}_interpolate_fov_bbox_lidar_check.pkl"
    infos = pickle.loads(pkl.read_bytes())
    infos[1]["label_frame"] = "sensor_at_t"
    pkl.write_bytes(pickle.dumps(infos))
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg = cfg_from_yaml_file(os.path.join(repo, "cfgs/dataset_configs/ev_synth_dataset.yaml"))
    cfg.DATA_PATH = str(root)
    with pytest.raises(ValueError, match=r"info \[1\].*'label_frame'.*LABEL_FRAME"):
        loader.EvWaymoDataset(dataset_cfg=cfg, class_names=["Vehicle"], training=False)


def test_converting_twice_is_converting_once():
    # the converted copy says which frame it is in, so a second in_active_frame (the slices of
    # a benchmark that converted its infos already) does not move the labels again
    from pcdet_ev.utils.label_frame import in_active_frame, info_in_frame

    for info in scene():
        stored = info_in_frame(info, "active", "sensor_at_t")
        assert stored["label_frame"] == "sensor_at_t" and "label_frame" not in info
        once = in_active_frame(stored)
        twice = in_active_frame(once)
        assert once["label_frame"] == twice["label_frame"] == "active"
        for a, b, c in zip(info["annos"], once["annos"], twice["annos"]):
            np.testing.assert_allclose(b["gt_boxes_lidar"], a["gt_boxes_lidar"], atol=1e-9)
            np.testing.assert_array_equal(c["gt_boxes_lidar"], b["gt_boxes_lidar"])
