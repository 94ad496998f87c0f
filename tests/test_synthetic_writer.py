"""Synthetic Ev-Waymo writer: layout, fields, geometry, events, label continuity, determinism."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import shapely
from PIL import Image

from pcdet_ev.datasets.synthetic.camera import render_intensity, to_uint8
from pcdet_ev.datasets.synthetic.generate import GeneratorConfig, build_sequence, camera_model
from pcdet_ev.datasets.synthetic.lidar import count_points_in_boxes
from pcdet_ev.datasets.synthetic.writer import (
    sequence_names,
    sequence_seed,
    write_dataset,
    write_sequence,
)
from pcdet_ev.utils.calibration import Calibration

SHAPE = (60, 80)
FRAMES = 3
SEED = 7
CONFIG = GeneratorConfig(image_shape=SHAPE)
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("ev_synth"))
    stats = write_dataset(
        root, 2, FRAMES, SEED, workers=1, val=1, oracle=True, voxels=True, config=CONFIG,
        progress=False,
    )  # fmt: skip
    return root, stats


def load_infos(root, seq, interpolate=False):
    mid = "interpolate_fov_bbox" if interpolate else "fov_bbox"
    with open(os.path.join(root, seq, f"{seq}_{mid}_lidar_check.pkl"), "rb") as f:
        return pickle.load(f)


def calib_of(info):
    img = info["image"]
    return Calibration.from_waymo(img["image_0_intrinsic"], img["image_0_extrinsic"], SHAPE)


def box_corners(boxes):
    signs = np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5])).reshape(3, -1).T
    out = []
    for x, y, z, dx, dy, dz, yaw in boxes[:, :7]:
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        out.append(signs * [dx, dy, dz] @ rot.T + [x, y, z])
    return np.array(out).reshape(-1, 8, 3)


def boxes_to_frame(boxes, transform):
    """(G, 9) boxes -> the frame given by transform (4, 4) (plain numpy, per box)."""
    out = np.array(boxes, dtype=np.float64, copy=True)
    out[:, :3] = boxes[:, :3] @ transform[:3, :3].T + transform[:3, 3]
    yaw = np.arctan2(transform[1, 0], transform[0, 0])
    out[:, 6] = boxes[:, 6] + yaw
    out[:, 7:9] = boxes[:, 7:9] @ transform[:2, :2].T
    return out


def seq_seed(index):
    return sequence_seed(SEED, index)


def test_layout_files_and_fields(dataset):
    root, stats = dataset
    names = sequence_names(SEED, 2)
    assert list(stats) == names
    for split, members in (("train", names[:1]), ("val", names[1:])):
        with open(os.path.join(root, "ImageSets", f"{split}_sample.txt")) as f:
            assert f.read().split() == members
    h, w = SHAPE
    for seq in names:
        infos, infos100 = load_infos(root, seq), load_infos(root, seq, True)
        assert len(infos) == len(infos100) == FRAMES
        for n, (info, info100) in enumerate(zip(infos, infos100)):
            assert info["sample_idx"] == n and info["sequence_name"] == seq
            assert info["time_stamp"] == n * 100_000
            assert info["pose"].shape == (4, 4)
            img = info["image"]
            assert tuple(img["image_shape_0"]) == SHAPE
            assert img["image_0_intrinsic"].shape == (3, 4)
            assert img["image_0_extrinsic"].shape == (4, 4)
            assert img["image_0_path"] == f"{seq}/image_0/{n:04d}.png"
            pts = np.load(os.path.join(root, seq, "lidar_fov", f"{n:04d}.npy"))
            assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 4
            assert pts.shape[0] > 100
            png = np.asarray(Image.open(os.path.join(root, img["image_0_path"])))
            assert png.shape == (h, w, 3) and png.dtype == np.uint8
            with np.load(os.path.join(root, seq, "raw_events", f"{n:04d}.npz")) as z:
                ev = z["data"]
            assert ev.dtype == np.float64 and ev.shape[1] == 4 and ev.shape[0] > 0
            x, y, p, t = ev.T
            assert np.all((x >= 0) & (x < w) & (y >= 0) & (y < h))
            assert set(np.unique(p)) <= {0.0, 1.0}
            assert np.array_equal(t, np.round(t)) and np.all(np.diff(t) >= 0)
            assert t.min() >= n * 100_000 and t.max() < (n + 1) * 100_000
            for j in range(1, 10):
                with np.load(os.path.join(root, seq, "voxel", f"{n + 1:04d}_{j}.npz")) as z:
                    vox = z["voxel"]
                assert vox.shape == (5, h, w) and vox.dtype == np.float32
                p_img = os.path.join(root, seq, "oracle", "image_0", f"{n:04d}_{j}.png")
                assert np.asarray(Image.open(p_img)).shape == (h, w, 3)
            assert isinstance(info["annos"], dict)
            assert isinstance(info100["annos"], list) and len(info100["annos"]) == 10
            assert info100["pose_at_t"].shape == (10, 4, 4)
            np.testing.assert_allclose(info100["pose_at_t"][0], info["pose"])
            for a in [info["annos"]] + info100["annos"]:
                g = a["gt_boxes_lidar"].shape[0]
                assert a["gt_boxes_lidar"].shape == (g, 9)
                assert a["gt_boxes_lidar"].dtype == np.float32
                assert a["name"].shape == a["obj_ids"].shape == (g,)
                assert a["difficulty"].shape == a["num_points_in_gt"].shape == (g,)
                assert set(a["name"]) <= {"Vehicle", "Pedestrian", "Cyclist"}
                np.testing.assert_array_equal(
                    a["difficulty"], np.where(a["num_points_in_gt"] <= 5, 2, 1)
                )
            for key in ("name", "obj_ids", "num_points_in_gt"):
                np.testing.assert_array_equal(info["annos"][key], info100["annos"][0][key])
    all_ids = [set(load_infos(root, s)[0]["annos"]["obj_ids"]) for s in names]
    assert not all_ids[0] & all_ids[1], "object ids must be unique across sequences"


def test_calibration_roundtrip_and_points_in_fov(dataset):
    root, _ = dataset
    _, _, calib = camera_model(CONFIG)
    for seq in sequence_names(SEED, 2):
        for info in load_infos(root, seq):
            c = calib_of(info)
            np.testing.assert_allclose(c.T_cam_lidar, calib.T_cam_lidar, atol=1e-12)
            pts = np.load(os.path.join(root, info["lidar_path"]))
            _, depth, inside = c.project(pts[:, :3].astype(np.float64))
            assert np.all(inside) and np.all(depth > 0)


def test_num_points_equal_count_of_the_sweep_at_t(dataset):
    root, _ = dataset
    seq = sequence_names(SEED, 2)[0]
    checked = 0
    for n, info in enumerate(load_infos(root, seq, True)):
        pts0 = np.load(os.path.join(root, info["lidar_path"]))
        a0 = info["annos"][0]
        np.testing.assert_array_equal(
            count_points_in_boxes(pts0, a0["gt_boxes_lidar"][:, :7]), a0["num_points_in_gt"]
        )
        for j in range(1, 10):
            a = info["annos"][j]
            # boxes live in the LiDAR frame of the active frame; the oracle sweep at t in its own
            to_t = np.linalg.inv(info["pose_at_t"][j]) @ info["pose"]
            boxes_t = boxes_to_frame(a["gt_boxes_lidar"].astype(np.float64), to_t)
            pts = np.load(os.path.join(root, seq, "oracle", "lidar_fov", f"{n:04d}_{j}.npy"))
            np.testing.assert_array_equal(
                count_points_in_boxes(pts, boxes_t[:, :7]), a["num_points_in_gt"]
            )
            checked += int(np.sum(a["num_points_in_gt"] > 0))
    assert checked > 10


def test_projected_boxes_land_on_rendered_objects(dataset):
    root, _ = dataset
    seq = sequence_names(SEED, 2)[0]
    scene, sensors, _ = build_sequence(seq_seed(0), replace(CONFIG, frames=FRAMES))
    rows, cols = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    centres = shapely.points(cols.ravel() + 0.5, rows.ravel() + 0.5)
    n_checked = 0
    for info in load_infos(root, seq):
        t = info["time_stamp"] * 1e-6
        c = calib_of(info)
        boxes, refl = scene.raycast_boxes_world(t)
        world_from_cam = info["pose"] @ np.linalg.inv(c.T_cam_lidar)
        img, hit = render_intensity(
            c.K, world_from_cam, boxes, refl, SHAPE, scene.ground_texture_seed,
            sensors.brightness, ground_style=sensors.style, return_hits=True,
        )  # fmt: skip
        png = np.asarray(Image.open(os.path.join(root, info["image"]["image_0_path"])))
        np.testing.assert_array_equal(png[..., 0], to_uint8(img))  # the PNG is this render
        a = info["annos"]
        for box, oid in zip(a["gt_boxes_lidar"], a["obj_ids"]):
            k = int(oid.rsplit("_", 1)[1]) - 1  # actor index
            mask = (hit == k).ravel()
            if mask.sum() < 5:
                continue
            uv, depth, _ = c.project(box_corners(box[None])[0])
            if np.any(depth <= 0):
                continue
            hull = shapely.MultiPoint(uv).convex_hull.buffer(0.75)
            inside = shapely.contains(hull, centres[mask])
            assert inside.mean() == 1.0, f"{oid}: rendered pixels outside its projected box"
            n_checked += 1
    assert n_checked >= 3


def test_labels_are_continuous_and_follow_the_velocities(dataset):
    root, _ = dataset
    seq = sequence_names(SEED, 2)[0]
    track = {}  # obj id -> list of (t_s, world centre, world velocity)
    for info in load_infos(root, seq, True):
        for j, a in enumerate(info["annos"]):
            t = info["time_stamp"] * 1e-6 + 0.01 * j
            world = boxes_to_frame(a["gt_boxes_lidar"].astype(np.float64), info["pose"])
            for oid, box in zip(a["obj_ids"], world):
                track.setdefault(oid, []).append((t, box[:3], box[7:9]))
    n_steps = 0
    for samples in track.values():
        for (t0, c0, v0), (t1, c1, v1) in zip(samples[:-1], samples[1:]):
            if not np.isclose(t1 - t0, 0.01):
                continue  # the object left the view in between
            step = c1[:2] - c0[:2]
            assert np.linalg.norm(step) <= 20.0 * 0.01 + 1e-3
            # trapezoid rule of the velocity; accelerations <= 8 m/s^2 leave < 1 mm in 10 ms
            np.testing.assert_allclose(step, 0.5 * (v0 + v1) * 0.01, atol=2e-3)
            n_steps += 1
    assert n_steps > 100  # includes steps across the active-frame boundaries (pose conversion)


def test_events_concentrate_on_moving_objects_when_the_ego_stands_still(tmp_path):
    config = replace(CONFIG, image_shape=(90, 120), static_ego=True, frames=2)
    seq = "static_ego"
    write_sequence(str(tmp_path), seq, 3, config)
    _, _, calib = camera_model(config)
    h, w = config.image_shape
    rows, cols = np.mgrid[0:h, 0:w]
    centres = shapely.points(cols.ravel() + 0.5, rows.ravel() + 0.5)
    infos = load_infos(str(tmp_path), seq, True)
    inside_total = outside_total = area_in = 0
    for n, info in enumerate(infos):
        moving = np.zeros(h * w, bool)
        for a in info["annos"]:
            speed = np.linalg.norm(a["gt_boxes_lidar"][:, 7:9], axis=1)
            for box in a["gt_boxes_lidar"][speed > 0.3]:
                uv, depth, _ = calib.project(box_corners(box[None])[0])
                if np.all(depth > 0):
                    hull = shapely.MultiPoint(uv).convex_hull.buffer(1.0)
                    moving |= shapely.contains(hull, centres)
        with np.load(os.path.join(tmp_path, seq, "raw_events", f"{n:04d}.npz")) as z:
            ev = z["data"]
        pix = ev[:, 1].astype(np.int64) * w + ev[:, 0].astype(np.int64)
        on = moving[pix]
        inside_total += int(on.sum())
        outside_total += int((~on).sum())
        area_in += int(moving.sum())
    assert area_in > 0 and inside_total > 200
    density_in = inside_total / area_in
    density_out = outside_total / (len(infos) * h * w - area_in)
    assert density_in > 20 * max(density_out, 1e-9)  # measured ~35x (unlabelled actors)


def test_deterministic_per_seed_and_cli_matches(dataset, tmp_path):
    root, _ = dataset
    out = str(tmp_path / "cli")
    cmd = [sys.executable, "-m", "pcdet_ev.datasets.synthetic", "--out", out, "--sequences", "2",
           "--frames", str(FRAMES), "--seed", str(SEED), "--workers", "2", "--val", "1",
           "--height", str(SHAPE[0]), "--width", str(SHAPE[1]), "--quiet"]  # fmt: skip
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    for seq in sequence_names(SEED, 2):
        for n in range(FRAMES):
            for sub, name in (("lidar_fov", f"{n:04d}.npy"), ("image_0", f"{n:04d}.png")):
                with open(os.path.join(root, seq, sub, name), "rb") as f1:
                    with open(os.path.join(out, seq, sub, name), "rb") as f2:
                        assert f1.read() == f2.read(), f"{seq}/{sub}/{name} differs"
            ev = f"{seq}/raw_events/{n:04d}.npz"
            with np.load(os.path.join(root, ev)) as a, np.load(os.path.join(out, ev)) as b:
                np.testing.assert_array_equal(a["data"], b["data"])
        for i1, i2 in zip(load_infos(root, seq, True), load_infos(out, seq, True)):
            for j in range(10):
                for key, value in i1["annos"][j].items():
                    np.testing.assert_array_equal(value, i2["annos"][j][key])
    other = str(tmp_path / "other")
    write_dataset(other, 1, 1, SEED + 1, config=CONFIG, progress=False)
    seq_other = sequence_names(SEED + 1, 1)[0]
    a = np.load(os.path.join(root, sequence_names(SEED, 1)[0], "lidar_fov", "0000.npy"))
    b = np.load(os.path.join(other, seq_other, "lidar_fov", "0000.npy"))
    assert a.shape != b.shape or not np.array_equal(a, b)


def test_bad_arguments():
    with pytest.raises(ValueError, match="frames"):
        GeneratorConfig(frames=0)
    with pytest.raises(ValueError, match="sequences"):
        write_dataset("/nonexistent", 0)
    with pytest.raises(ValueError, match="val"):
        write_dataset("/nonexistent", 2, val=3)


def test_the_ev_waymo_loader_reads_the_output(dataset):
    from pcdet_ev.config import cfg_from_yaml_file
    from pcdet_ev.datasets.ev_waymo import ev_waymo_dataset as loader

    root, _ = dataset
    cfg = cfg_from_yaml_file(os.path.join(REPO, "cfgs/dataset_configs/ev_synth_dataset.yaml"))
    cfg.DATA_PATH = root
    ds = loader.EvWaymoDataset(
        dataset_cfg=cfg, class_names=["Vehicle", "Pedestrian", "Cyclist"], training=False
    )
    assert len(ds) == FRAMES - 1  # the val sequence, last frame dropped as the official loader
    seq = sequence_names(SEED, 2)[1]
    sample = ds[0]
    assert sample["event_voxels"].shape == (10, 5, *SHAPE)
    for j in range(1, 10):
        with np.load(os.path.join(root, seq, "voxel", f"0001_{j}.npz")) as z:
            np.testing.assert_allclose(sample["event_voxels"][j], z["voxel"], atol=1e-5)
    boxes = load_infos(root, seq)[0]["annos"]["gt_boxes_lidar"]
    assert sample["gt_boxes"].shape[0] <= boxes.shape[0]  # range mask may drop boxes
    assert sample["gt_boxes"].shape[0] > 0


def test_create_data_forwards_to_the_generator(tmp_path):
    tool = os.path.join(REPO, "tools", "create_data.py")
    out = str(tmp_path / "d")
    cmd = [sys.executable, tool, "ev_synth", "--out", out, "--sequences", "1", "--frames", "1",
           "--height", "30", "--width", "40", "--workers", "1", "--quiet"]  # fmt: skip
    done = subprocess.run(cmd, cwd=str(tmp_path), capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    seq = sequence_names(0, 1)[0]
    assert np.load(os.path.join(out, seq, "lidar_fov", "0000.npy")).shape[1] == 4
    bad = subprocess.run([sys.executable, tool, "nope"], capture_output=True, text=True)
    assert bad.returncode != 0 and "ev_synth" in bad.stderr
