"""EvWaymoDataset, DatasetTemplate (prepare_data / collate_batch), augmentor and processor, on
fixtures in the official Ev-Waymo layout (written by tests/helpers.py)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from helpers import (
    EV_WAYMO_NAMES,
    EV_WAYMO_PERIOD,
    EV_WAYMO_SEQ,
    EV_WAYMO_T0,
    REPO,
    assert_same_corner_pixels,
    assert_same_samples,
    box_front,
    ev_waymo_fixture_cfg,
    ev_waymo_random_box,
    project_corners,
    store_annos_as_object_arrays,
    write_ev_waymo_fixture,
)
from official_configs import write_blind_time_event_files
from PIL import Image

from pcdet_ev.datasets import DatasetTemplate, EvWaymoDataset
from pcdet_ev.datasets.augmentor import DataAugmentor
from pcdet_ev.ops.event_voxel import events_to_voxel_grid
from pcdet_ev.registry import DATASET
from pcdet_ev.utils.calibration import Calibration

CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory) -> tuple:
    root = tmp_path_factory.mktemp("ev_waymo")
    return root, write_ev_waymo_fixture(root)


def reference_grids(ev: np.ndarray, ts: int, times, h: int, w: int) -> np.ndarray:
    """Window [ts, ts + t * period) of every blind time, masked with plain comparisons."""
    out = []
    for t in times:
        t1 = ts + int(round(t * EV_WAYMO_PERIOD))
        m = (ev[:, 3] >= ts) & (ev[:, 3] < t1)
        p = ev[m, 2] * 2 - 1
        out.append(events_to_voxel_grid(ev[m, 0], ev[m, 1], ev[m, 3], p, 5, h, w, True, ts, t1))
    return np.stack(out)


def test_sample_keys_shapes_and_values(fixture_root):
    root, written = fixture_root
    ds = DATASET.build(ev_waymo_fixture_cfg(root), class_names=CLASSES, training=False)
    assert isinstance(ds, EvWaymoDataset) and len(ds) == 2  # last frame dropped
    s = ds[1]
    h, w = written["h"], written["w"]
    info = written["infos"][1]
    assert s["frame_id"] == f"{EV_WAYMO_SEQ}_001"
    assert s["points"].dtype == np.float32 and s["points"].shape[1] == 4
    assert s["images"].shape == (3, h, w) and s["images"].dtype == np.float32
    png = np.asarray(Image.open(root / EV_WAYMO_SEQ / "image_0" / "0001.png"))
    np.testing.assert_allclose(s["images"], png.transpose(2, 0, 1) / 255.0, atol=1e-7)
    assert s["event_voxels"].shape == (10, 5, h, w) and s["event_voxels"].dtype == np.float32
    np.testing.assert_allclose(s["blind_times"], np.arange(10) / 10, atol=1e-7)
    ref = reference_grids(written["events"][1], info["time_stamp"], np.arange(10) / 10, h, w)
    np.testing.assert_allclose(s["event_voxels"], ref, atol=1e-6)
    assert np.all(s["event_voxels"][0] == 0) and np.any(s["event_voxels"][9] != 0)
    # Classes: Sign (the 4th object) is filtered; gt_boxes (G, 8) with the class last.
    a0 = info["annos"][0]
    assert s["gt_boxes"].shape == (3, 8) and s["gt_boxes"].dtype == np.float32
    np.testing.assert_allclose(s["gt_boxes"][:, :6], a0["gt_boxes_lidar"][:3, :6], rtol=1e-6)
    np.testing.assert_array_equal(s["gt_boxes"][:, 7], [1, 2, 3])
    np.testing.assert_array_equal(s["gt_obj_ids"], [1, 2, 3])
    assert s["gt_obj_ids"].dtype == np.int64
    assert len(s["gt_boxes_seq"]) == len(s["gt_obj_ids_seq"]) == 10
    for i, (boxes, obj_ids) in enumerate(zip(s["gt_boxes_seq"], s["gt_obj_ids_seq"])):
        ann = info["annos"][i]
        keep = [k for k, n in enumerate(ann["name"]) if n != "Sign"]
        assert boxes.shape == (len(keep), 8) and boxes.dtype == np.float32  # as gt_boxes
        np.testing.assert_allclose(boxes[:, :3], ann["gt_boxes_lidar"][keep, :3], rtol=1e-6)
        ids = {"a": 1, "b": 2, "c": 3}
        assert obj_ids.dtype == np.int64
        np.testing.assert_array_equal(obj_ids, [ids[o] for o in ann["obj_ids"][keep]])
        np.testing.assert_array_equal(
            boxes[:, 7], [EV_WAYMO_NAMES.index(n) + 1 for n in ann["name"][keep]]
        )
    assert s["voxels"].ndim == 3 and s["voxel_coords"].shape[1] == 3
    assert s["voxel_num_points"].sum() == len(s["points"])  # all fit: max 5 points per voxel
    assert isinstance(s["calib"], Calibration) and s["calib"].image_shape == (h, w)


def test_collate_two_samples(fixture_root):
    root, written = fixture_root
    ds = EvWaymoDataset(dataset_cfg=ev_waymo_fixture_cfg(root), class_names=CLASSES, training=False)
    s0, s1 = ds[0], ds[1]
    b = DatasetTemplate.collate_batch([s0, s1])
    h, w = written["h"], written["w"]
    assert b["batch_size"] == 2
    n0, n1 = len(s0["points"]), len(s1["points"])
    assert b["points"].shape == (n0 + n1, 5)
    np.testing.assert_array_equal(b["points"][:, 0], [0] * n0 + [1] * n1)
    np.testing.assert_array_equal(b["points"][n0:, 1:], s1["points"])
    m0 = len(s0["voxel_coords"])
    assert b["voxel_coords"].shape == (m0 + len(s1["voxel_coords"]), 4)
    np.testing.assert_array_equal(b["voxel_coords"][m0:, 1:], s1["voxel_coords"])
    assert np.all(b["voxel_coords"][m0:, 0] == 1) and np.all(b["voxel_coords"][:m0, 0] == 0)
    assert b["voxels"].shape[0] == b["voxel_num_points"].shape[0] == b["voxel_coords"].shape[0]
    assert b["gt_boxes"].shape == (2, 3, 8)
    assert len(b["gt_boxes_seq"]) == 10
    assert b["gt_boxes_seq"][7].shape == (2, 2, 8)  # object b has left by t = 0.7
    np.testing.assert_array_equal(b["gt_boxes_seq"][7][1], s1["gt_boxes_seq"][7])
    assert b["gt_obj_ids"].shape == (2, 3)
    assert len(b["gt_obj_ids_seq"]) == 10
    assert b["gt_obj_ids_seq"][7].shape == (2, 2) and b["gt_obj_ids_seq"][7].dtype == np.int64
    np.testing.assert_array_equal(b["gt_obj_ids_seq"][7], [[1, 3], [1, 3]])
    np.testing.assert_array_equal(b["gt_obj_ids_seq"][0], [[1, 2, 3], [1, 2, 3]])
    assert b["images"].shape == (2, 3, h, w)
    assert b["event_voxels"].shape == (2, 10, 5, h, w)
    np.testing.assert_array_equal(b["event_voxels"][1], s1["event_voxels"])
    assert b["blind_times"].shape == (2, 10)
    assert list(b["frame_id"]) == [f"{EV_WAYMO_SEQ}_000", f"{EV_WAYMO_SEQ}_001"]
    assert len(b["calib"]) == 2


def test_paths_resolve_against_the_repo_root(fixture_root):
    root, _ = fixture_root
    cfg = ev_waymo_fixture_cfg(root)
    cfg.DATA_PATH = "no/such/dir"
    with pytest.raises(FileNotFoundError, match=str(REPO / "no/such/dir" / "ImageSets")):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    ds = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False, root_path=root)
    assert len(ds) == 2


def test_collate_pads_unequal_box_counts():
    mk = lambda g: {"gt_boxes": np.ones((g, 8), np.float32), "points": np.zeros((2, 4))}  # noqa: E731
    b = DatasetTemplate.collate_batch([mk(0), mk(3)])
    assert b["gt_boxes"].shape == (2, 3, 8)
    assert np.all(b["gt_boxes"][0] == 0) and np.all(b["gt_boxes"][1] == 1)
    with pytest.raises(ValueError, match="blind times"):
        DatasetTemplate.collate_batch(
            [{"gt_boxes_seq": [np.zeros((1, 9))]}, {"gt_boxes_seq": [np.zeros((1, 9))] * 2}]
        )


AUG = {
    "AUG_CONFIG_LIST": [
        {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x", "y"]},
        {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-0.78, 0.78]},
        {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.9, 1.1]},
    ]
}


def test_augmentor_keeps_projections_exact():
    """float64 boxes and points: augmented corners project to the same pixels within 1e-6."""
    rng = np.random.default_rng(3)
    calib = Calibration(
        np.array([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]]),
        np.array([[0, -1, 0, 0.1], [0, 0, -1, 1.6], [1, 0, 0, -1.2], [0, 0, 0, 1.0]]),
        (240, 320),
    )
    aug = DataAugmentor(AUG, CLASSES)
    for trial in range(20):
        boxes = np.stack([ev_waymo_random_box(rng)[:7] for _ in range(5)])
        seq = [boxes + [0.1 * t, 0, 0, 0, 0, 0, 0.02 * t] for t in range(10)]
        pts = np.column_stack([rng.uniform(5, 40, (50, 3)), rng.uniform(0, 1, 50)])
        d = {
            "points": pts.copy(),
            "gt_boxes": boxes.copy(),
            "gt_boxes_seq": [b.copy() for b in seq],
            "rng": np.random.default_rng(trial),
        }
        d = aug.forward(d)
        A = d["aug_matrix"]
        assert not np.allclose(A, np.eye(4))
        aug_calib = calib.transformed(A)
        np.testing.assert_allclose(d["points"][:, :3], pts[:, :3] @ A[:3, :3].T, atol=1e-9)
        np.testing.assert_array_equal(d["points"][:, 3], pts[:, 3])
        for before, after in zip([boxes] + seq, [d["gt_boxes"]] + d["gt_boxes_seq"]):
            uv0 = project_corners(calib, before)
            uv1 = project_corners(aug_calib, after)
            assert_same_corner_pixels(uv1, uv0, 1e-6)
            # Corners cannot tell heading h from h + pi: the front face centre can.
            np.testing.assert_allclose(box_front(after), box_front(before) @ A[:3, :3].T, atol=1e-9)
            moved = project_corners(calib, after)  # the old calibration is wrong now
            assert not np.isclose(moved, uv0, atol=1.0).all()  # NaN: behind the camera
        uvp0, _ = calib.lidar_to_img(pts)
        uvp1, _ = aug_calib.lidar_to_img(d["points"])
        np.testing.assert_allclose(uvp1, uvp0, atol=1e-6, rtol=0)


def test_dataset_augmentation_consistent_and_seeded(fixture_root):
    root, _ = fixture_root
    cfg = ev_waymo_fixture_cfg(root, DATA_AUGMENTOR=AUG)
    cfg.DATA_PROCESSOR[1].SHUFFLE_ENABLED = {"train": False, "test": False}
    plain = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(root), class_names=CLASSES, training=False
    )[1]
    train = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=True)
    s = train[1]
    assert not np.allclose(s["aug_matrix"], np.eye(4))
    # Same sample, same seed -> same augmentation; another epoch -> another one.
    np.testing.assert_array_equal(train[1]["aug_matrix"], s["aug_matrix"])
    train.set_epoch(1)
    assert not np.allclose(train[1]["aug_matrix"], s["aug_matrix"])
    # float32 boxes: sub-milli-pixel agreement (the exact float64 check is the test above).
    for t in (0, 4, 9):
        uv0 = project_corners(plain["calib"], plain["gt_boxes_seq"][t])
        uv1 = project_corners(s["calib"], s["gt_boxes_seq"][t])
        assert_same_corner_pixels(uv1, uv0, 2e-3)
        np.testing.assert_array_equal(s["gt_boxes_seq"][t][:, 7:], plain["gt_boxes_seq"][t][:, 7:])
        np.testing.assert_array_equal(s["gt_obj_ids_seq"][t], plain["gt_obj_ids_seq"][t])
    # Augmented points mapped back by A^-1 are raw points (the range mask may drop some).
    back = s["points"][:, :3].astype(np.float64) @ np.linalg.inv(s["aug_matrix"][:3, :3]).T
    raw = np.load(root / EV_WAYMO_SEQ / "lidar_fov" / "0001.npy")[:, :3].astype(np.float64)
    d = np.abs(back[:, None, :] - raw[None, :, :]).max(axis=-1).min(axis=1)
    assert d.max() < 1e-4


def test_blind_time_subset(fixture_root):
    root, written = fixture_root
    full = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(root), class_names=CLASSES, training=False
    )[0]
    ds = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(root, BLIND_TIMES={"train": 3, "test": 3}),
        class_names=CLASSES,
        training=True,
    )
    draws = set()
    for epoch in range(4):
        ds.set_epoch(epoch)
        s = ds[0]
        idx = s["metadata"]["label_indices"]
        assert len(idx) == 3 and np.all(np.diff(idx) > 0)
        draws.add(tuple(idx))
        np.testing.assert_allclose(s["blind_times"], idx / 10, atol=1e-7)
        assert s["event_voxels"].shape[0] == 3 and len(s["gt_boxes_seq"]) == 3
        np.testing.assert_allclose(s["event_voxels"], full["event_voxels"][idx], atol=1e-6)
    assert len(draws) > 1  # a random subset, not a fixed one
    ds.set_epoch(3)  # the same (seed, epoch, index) draws the same subset
    np.testing.assert_array_equal(ds[0]["metadata"]["label_indices"], idx)
    listed = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(
            root, BLIND_TIMES={"train": [0.3, 0.7], "test": [0.3, 0.7]}
        ),
        class_names=CLASSES,
        training=False,
    )[0]
    np.testing.assert_allclose(listed["blind_times"], [0.3, 0.7], atol=1e-7)
    np.testing.assert_allclose(listed["event_voxels"], full["event_voxels"][[3, 7]], atol=1e-6)
    np.testing.assert_array_equal(listed["gt_boxes_seq"][1], full["gt_boxes_seq"][7])
    with pytest.raises(ValueError, match="not a label time"):
        EvWaymoDataset(
            dataset_cfg=ev_waymo_fixture_cfg(root, BLIND_TIMES={"train": [0.35], "test": [0.35]}),
            class_names=CLASSES,
            training=False,
        )[0]


def test_voxel_source_matches_raw(tmp_path):
    written = write_ev_waymo_fixture(tmp_path, frames=2)
    raw = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(tmp_path), class_names=CLASSES, training=False
    )[0]
    (tmp_path / EV_WAYMO_SEQ / "voxel").mkdir()
    for j in range(1, 10):
        np.savez(tmp_path / EV_WAYMO_SEQ / "voxel" / f"0001_{j}.npz", voxel=raw["event_voxels"][j])
    cfg = ev_waymo_fixture_cfg(tmp_path)
    cfg.EVENTS.SOURCE = "voxel"
    s = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[0]
    np.testing.assert_array_equal(s["event_voxels"], raw["event_voxels"])
    assert written["h"] == s["images"].shape[1]


def test_bad_inputs_name_the_file(tmp_path):
    root = tmp_path / "a"
    write_ev_waymo_fixture(root)
    pkl = root / EV_WAYMO_SEQ / f"{EV_WAYMO_SEQ}_interpolate_fov_bbox_lidar_check.pkl"
    cfg = ev_waymo_fixture_cfg(root)
    # Truncated pkl.
    data = pkl.read_bytes()
    pkl.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=str(pkl)):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    # Missing pkl: a sequence without labels.
    pkl.unlink()
    with pytest.raises(FileNotFoundError, match=str(pkl)):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    pkl.write_bytes(data)
    ds = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    # Truncated npy.
    npy = root / EV_WAYMO_SEQ / "lidar_fov" / "0000.npy"
    good = npy.read_bytes()
    npy.write_bytes(good[: len(good) - 200])
    with pytest.raises(ValueError, match=str(npy)):
        ds[0]
    npy.unlink()
    with pytest.raises(FileNotFoundError, match=str(npy)):
        ds[0]
    # Empty LiDAR frame: a warning naming the file, a sample without points or voxels.
    np.save(npy, np.zeros((0, 5), np.float32))
    with pytest.warns(UserWarning, match=str(npy)):
        s = ds[0]
    assert s["points"].shape == (0, 4) and s["voxels"].shape[0] == 0
    assert DatasetTemplate.collate_batch([s, ds[1]])["points"].shape[0] == len(ds[1]["points"])
    npy.write_bytes(good)
    # Events outside the sensor.
    evf = root / EV_WAYMO_SEQ / "raw_events" / "0001.npz"  # frame 1's interval
    ev = np.load(evf)["data"].copy()
    ev[5, 0] = 64  # x == width
    np.savez(evf, data=ev)
    with pytest.raises(ValueError, match=str(evf)):
        ds[1]
    # Decreasing timestamps.
    ev = np.load(evf)["data"].copy()
    ev[5, 0] = 0
    ev[11, 3] = ev[10, 3] - 1
    np.savez(evf, data=ev)
    with pytest.raises(ValueError, match=f"{evf}.*non-decreasing"):
        ds[1]
    # Relative timestamps read with TIME_REFERENCE time_stamp: an error, not all-zero grids.
    ev[:, 3] = np.sort(ev[:, 3]) - EV_WAYMO_T0 - EV_WAYMO_PERIOD
    np.savez(evf, data=ev)
    strict = ev_waymo_fixture_cfg(root)
    strict.EVENTS.TIME_REFERENCE = "time_stamp"
    with pytest.raises(ValueError, match=f"{evf}.*TIME_REFERENCE 'time_stamp'"):
        EvWaymoDataset(dataset_cfg=strict, class_names=CLASSES, training=False)[1]
    # Times in neither clock: an error under `auto` too.
    ev[:, 3] += 5 * EV_WAYMO_PERIOD
    np.savez(evf, data=ev)
    with pytest.raises(ValueError, match=f"{evf}.*TIME_REFERENCE 'auto'"):
        ds[1]
    # Truncated png.
    png = root / EV_WAYMO_SEQ / "image_0" / "0000.png"
    png.write_bytes(png.read_bytes()[:60])
    with pytest.raises(ValueError, match=str(png)):
        ds[0]
    # Missing split file.
    (root / "ImageSets" / "val_sample.txt").unlink()
    with pytest.raises(FileNotFoundError, match="val_sample.txt"):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)


def test_interval_time_reference(tmp_path):
    written = write_ev_waymo_fixture(tmp_path, frames=3)
    ds = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(tmp_path), class_names=CLASSES, training=False
    )
    ref = ds[0]["event_voxels"]
    ev = written["events"][0].copy()
    ev[:, 3] -= EV_WAYMO_T0
    np.savez(tmp_path / EV_WAYMO_SEQ / "raw_events" / "0000.npz", data=ev)
    cfg = ev_waymo_fixture_cfg(tmp_path)
    for mode in ("interval", "auto"):
        cfg.EVENTS.TIME_REFERENCE = mode
        s = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[0]
        np.testing.assert_allclose(s["event_voxels"], ref, atol=1e-6)
    # auto reads absolute times too (frame 1 still has them); interval then fails on them.
    absolute = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(
            tmp_path, EVENTS=dict(cfg.EVENTS, TIME_REFERENCE="time_stamp")
        ),
        class_names=CLASSES,
        training=False,
    )[1]
    np.testing.assert_array_equal(
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[1]["event_voxels"],
        absolute["event_voxels"],
    )
    cfg.EVENTS.TIME_REFERENCE = "interval"
    with pytest.raises(ValueError, match="TIME_REFERENCE 'interval'"):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[1]


def test_training_resamples_frames_without_gt(tmp_path):
    write_ev_waymo_fixture(tmp_path, frames=3)
    pkl = tmp_path / EV_WAYMO_SEQ / f"{EV_WAYMO_SEQ}_interpolate_fov_bbox_lidar_check.pkl"
    infos = pickle.loads(pkl.read_bytes())
    for a in infos[0]["annos"]:  # frame 0: only a Sign, no box of the classes
        keep = np.array([3]) if len(a["name"]) == 4 else np.array([2])
        for k in ("name", "gt_boxes_lidar", "obj_ids", "difficulty", "num_points_in_gt"):
            a[k] = a[k][keep]
    pkl.write_bytes(pickle.dumps(infos))
    test_ds = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(tmp_path), class_names=CLASSES, training=False
    )
    assert test_ds[0]["gt_boxes"].shape == (0, 8)  # evaluation keeps the frame
    s = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(tmp_path), class_names=CLASSES, training=True
    )[0]
    assert s["frame_id"] == f"{EV_WAYMO_SEQ}_001" and len(s["gt_boxes"]) > 0


def test_batch_of_four_at_320x240(tmp_path):
    write_ev_waymo_fixture(tmp_path, frames=5, h=240, w=320, n_points=20000, n_events=200_000)
    ds = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(tmp_path), class_names=CLASSES, training=False
    )
    batch = DatasetTemplate.collate_batch([ds[i] for i in range(4)])
    assert batch["event_voxels"].shape == (4, 10, 5, 240, 320)
    assert batch["images"].shape == (4, 3, 240, 320)
    assert len(batch["gt_boxes_seq"]) == 10 and batch["blind_times"].shape == (4, 10)


def test_processor_steps_and_encoder():
    from pcdet_ev.datasets.processor import DataProcessor, PointFeatureEncoder
    from pcdet_ev.ops.voxelize import points_to_voxels

    pcr = [0, -10, -2, 20, 10, 4]
    steps = [
        {"NAME": "mask_points_and_boxes_outside_range", "REMOVE_OUTSIDE_BOXES": True},
        {"NAME": "shuffle_points", "SHUFFLE_ENABLED": {"train": True, "test": False}},
        {
            "NAME": "transform_points_to_voxels",
            "VOXEL_SIZE": [0.5, 0.5, 0.5],
            "MAX_POINTS_PER_VOXEL": 5,
            "MAX_NUMBER_OF_VOXELS": {"train": 1000, "test": 1000},
        },
    ]
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-5, 25, (400, 3)), rng.uniform(0, 1, 400)]).astype(
        np.float32
    )
    boxes = np.array([[5, 0, 0, 1, 1, 1, 0, 1], [-3, 0, 0, 1, 1, 1, 0, 2]], np.float32)
    seq = [boxes.copy(), boxes[:1] + [30, 0, 0, 0, 0, 0, 0, 0]]
    proc = DataProcessor(steps, pcr, training=True, num_point_features=4)
    np.testing.assert_array_equal(proc.grid_size, [40, 40, 12])
    d = proc.forward(
        {
            "points": pts.copy(),
            "gt_boxes": boxes,
            "gt_names": np.array(["a", "b"]),
            "gt_boxes_seq": seq,
            "rng": np.random.default_rng(0),
        }
    )
    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= 20) & (pts[:, 1] >= -10) & (pts[:, 1] <= 10)
    assert len(d["points"]) == inside.sum()
    assert not np.array_equal(d["points"], pts[inside])  # shuffled ...
    key = lambda a: a[np.lexsort(a.T)]  # noqa: E731
    np.testing.assert_array_equal(key(d["points"]), key(pts[inside]))  # ... the same points
    np.testing.assert_array_equal(d["gt_boxes"], boxes[:1])
    assert list(d["gt_names"]) == ["a"]
    assert len(d["gt_boxes_seq"][0]) == 1 and len(d["gt_boxes_seq"][1]) == 0
    ref = points_to_voxels(d["points"], [0.5] * 3, pcr, 5, 1000)
    for got, want in zip((d["voxels"], d["voxel_coords"], d["voxel_num_points"]), ref):
        np.testing.assert_array_equal(got, want)
    test_proc = DataProcessor(steps, pcr, training=False, num_point_features=4)
    d = test_proc.forward({"points": pts.copy(), "gt_boxes": boxes})
    np.testing.assert_array_equal(d["points"], pts[inside])  # no shuffle at test time
    assert len(d["gt_boxes"]) == 2  # OpenPCDet keeps outside boxes at test time
    with pytest.raises(ValueError, match="DATA_PROCESSOR\\[0\\].NAME"):
        DataProcessor([{"NAME": "nope"}], pcr, training=True, num_point_features=4)
    enc = PointFeatureEncoder(
        {
            "src_feature_list": ["x", "y", "z", "intensity", "elongation"],
            "used_feature_list": ["x", "y", "z", "elongation"],
        }
    )
    out = enc.forward({"points": np.arange(10.0).reshape(2, 5)})["points"]
    np.testing.assert_array_equal(out, [[0, 1, 2, 4], [5, 6, 7, 9]])
    with pytest.raises(ValueError, match="expected shape"):
        enc.forward({"points": np.zeros((2, 4))})


def test_info_paths_give_the_file_name_in_the_sequences_own_folder(tmp_path):
    """INFO_PATHS: the stored file name, in the sequence's lidar_fov/ (the stored folder is
    never read, as in the official loader); INFO_PATHS False: NNNN from sample_idx."""
    write_ev_waymo_fixture(tmp_path, frames=2)
    pkl = tmp_path / EV_WAYMO_SEQ / f"{EV_WAYMO_SEQ}_interpolate_fov_bbox_lidar_check.pkl"
    infos = pickle.loads(pkl.read_bytes())
    ref = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(tmp_path), class_names=CLASSES, training=False
    )[0]
    fov = tmp_path / EV_WAYMO_SEQ / "lidar_fov"
    (fov / "0000.npy").rename(fov / "pts.npy")
    (tmp_path / "moved").mkdir()
    np.save(tmp_path / "moved" / "pts.npy", np.zeros((5, 4), np.float32))  # not this one
    infos[0]["lidar_path"] = "moved/pts.npy"
    pkl.write_bytes(pickle.dumps(infos))
    s = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(tmp_path), class_names=CLASSES, training=False
    )[0]
    np.testing.assert_array_equal(s["points"], ref["points"])
    fixed = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(tmp_path, INFO_PATHS=False),
        class_names=CLASSES,
        training=False,
    )
    with pytest.raises(FileNotFoundError, match="lidar_fov/0000.npy"):
        fixed[0]


def test_absolute_preprocessing_paths_never_read_the_sweep(tmp_path):
    """The LoGoNet preprocessing stores absolute paths: `lidar_path` <save>/<seq>/NNNN.npy (the
    360-degree sweep) and `image_NNNN_path` <save>/<seq>/image_0/NNNN.png. Where those files
    exist (the preprocessing ran on this machine) the loader still reads lidar_fov/ and image_0/
    of DATA_PATH, as the official loader does."""
    data = tmp_path / "data"
    write_ev_waymo_fixture(data, frames=2)
    pkl = data / EV_WAYMO_SEQ / f"{EV_WAYMO_SEQ}_interpolate_fov_bbox_lidar_check.pkl"
    infos = pickle.loads(pkl.read_bytes())
    ref = EvWaymoDataset(dataset_cfg=ev_waymo_fixture_cfg(data), class_names=CLASSES,
                         training=False)[0]  # fmt: skip
    save = tmp_path / "authors" / "waymo_processed_data_v4" / EV_WAYMO_SEQ
    (save / "image_0").mkdir(parents=True)
    rng = np.random.default_rng(3)
    for info in infos:
        n = int(info["sample_idx"])
        sweep = rng.uniform(-70, 70, (400, 4)).astype(np.float32)  # behind the camera too
        np.save(save / f"{n:04d}.npy", sweep)
        h, w = info["image"]["image_shape_0"]
        Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(save / "image_0" / f"{n:04d}.png")
        info["lidar_path"] = str(save / f"{n:04d}.npy")
        info["image"]["image_0_path"] = str(save / "image_0" / f"{n:04d}.png")
    pkl.write_bytes(pickle.dumps(infos))
    got = EvWaymoDataset(dataset_cfg=ev_waymo_fixture_cfg(data), class_names=CLASSES,
                         training=False)[0]  # fmt: skip
    np.testing.assert_array_equal(got["points"], ref["points"])
    np.testing.assert_array_equal(got["images"], ref["images"])
    assert got["images"].any()  # image_0/ of DATA_PATH, not the black decoy


def test_annos_stored_as_an_object_array_load_as_a_list(tmp_path):
    """The official loaders wrap `annos` with np.array themselves: a pkl holding it as a 1-D
    object array of anno dicts loads like the list."""
    write_ev_waymo_fixture(tmp_path, frames=2)
    pkl = tmp_path / EV_WAYMO_SEQ / f"{EV_WAYMO_SEQ}_interpolate_fov_bbox_lidar_check.pkl"
    ref = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(tmp_path), class_names=CLASSES, training=False
    )
    store_annos_as_object_arrays(pkl)
    got = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(tmp_path), class_names=CLASSES, training=False
    )
    assert isinstance(got.infos[0]["annos"], list)
    for key in ("gt_boxes", "gt_names", "gt_obj_ids"):
        np.testing.assert_array_equal(got[0][key], ref[0][key])
    for a, b in zip(got[0]["gt_boxes_seq"], ref[0]["gt_boxes_seq"]):
        np.testing.assert_array_equal(a, b)


def test_train_with_speed_keeps_and_rotates_velocities(fixture_root):
    """TRAIN_WITH_SPEED: (vx, vy) after the box, as in the pkl, rotated with the world."""
    root, _ = fixture_root
    infos = pickle.loads(
        (root / EV_WAYMO_SEQ / f"{EV_WAYMO_SEQ}_interpolate_fov_bbox_lidar_check.pkl").read_bytes()
    )
    cfg = ev_waymo_fixture_cfg(root, TRAIN_WITH_SPEED=True)
    cfg.DATA_PROCESSOR[1].SHUFFLE_ENABLED = {"train": False, "test": False}
    plain = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[1]
    assert plain["gt_boxes"].shape[1] == 10
    assert all(b.shape[1] == 10 for b in plain["gt_boxes_seq"])  # [box 7, vx, vy, class]
    for t, boxes in zip(plain["metadata"]["label_indices"], plain["gt_boxes_seq"]):
        raw = np.asarray(infos[1]["annos"][t]["gt_boxes_lidar"], np.float64)
        for box in boxes:
            k = np.argmin(np.abs(raw[:, :3] - box[:3]).sum(axis=1))
            np.testing.assert_allclose(box[:9], raw[k, :9], atol=1e-5)
    # Same object ids and classes as without speed.
    no_speed = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(root), class_names=CLASSES, training=False
    )[1]
    np.testing.assert_array_equal(plain["gt_obj_ids"], no_speed["gt_obj_ids"])
    np.testing.assert_array_equal(plain["gt_boxes"][:, -1], no_speed["gt_boxes"][:, -1])
    for k in range(10):
        np.testing.assert_array_equal(plain["gt_obj_ids_seq"][k], no_speed["gt_obj_ids_seq"][k])
        np.testing.assert_array_equal(
            plain["gt_boxes_seq"][k][:, -1], no_speed["gt_boxes_seq"][k][:, -1]
        )
    cfg_aug = ev_waymo_fixture_cfg(root, TRAIN_WITH_SPEED=True, DATA_AUGMENTOR=AUG)
    cfg_aug.DATA_PROCESSOR[1].SHUFFLE_ENABLED = {"train": False, "test": False}
    cfg_aug.DATA_PROCESSOR[0].REMOVE_OUTSIDE_BOXES = False
    cfg.DATA_PROCESSOR[0].REMOVE_OUTSIDE_BOXES = False
    plain = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[1]
    s = EvWaymoDataset(dataset_cfg=cfg_aug, class_names=CLASSES, training=True)[1]
    lin = s["aug_matrix"][:2, :2]
    for t, (before, after) in enumerate(zip(plain["gt_boxes_seq"], s["gt_boxes_seq"])):
        # same objects, same order
        np.testing.assert_array_equal(s["gt_obj_ids_seq"][t], plain["gt_obj_ids_seq"][t])
        np.testing.assert_array_equal(after[:, 9], before[:, 9])
        np.testing.assert_allclose(after[:, 7:9], before[:, 7:9] @ lin.T, atol=1e-4)
    # A pkl with 7-wide boxes cannot serve TRAIN_WITH_SPEED: a clear error.
    ds = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    ds.infos[1] = dict(ds.infos[1])
    ds.infos[1]["annos"] = [
        dict(a, gt_boxes_lidar=np.asarray(a["gt_boxes_lidar"])[:, :7]) for a in ds.infos[1]["annos"]
    ]
    with pytest.raises(ValueError, match="TRAIN_WITH_SPEED"):
        ds[1]


def test_raw_event_output(fixture_root):
    """EVENTS.OUTPUT events: the raw events of [t0, t0 + 0.9 P) with per-time counts."""
    root, written = fixture_root
    cfg = ev_waymo_fixture_cfg(root)
    cfg.EVENTS.OUTPUT = ["voxels", "events"]
    ds = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    s = ds[1]
    ts = written["infos"][1]["time_stamp"]
    x, y, p, t = written["events"][1].T
    keep = (t >= ts) & (t < ts + 0.9 * EV_WAYMO_PERIOD)
    ref = np.column_stack([x[keep], y[keep], t[keep] - ts, 2 * p[keep] - 1])
    assert s["events"].dtype == np.float32 and s["events"].shape == ref.shape
    np.testing.assert_array_equal(s["events"], ref.astype(np.float32))
    want = [np.count_nonzero(t[keep] < ts + j * EV_WAYMO_PERIOD // 10) for j in range(10)]
    np.testing.assert_array_equal(s["event_counts"], want)
    assert s["event_counts"][0] == 0 and s["event_counts"][-1] == len(ref)
    # The grids of the sample are those of events[:event_counts[k]].
    h, w = written["h"], written["w"]
    for k in (3, 9):
        e = s["events"][: s["event_counts"][k]].astype(np.float64)
        g = events_to_voxel_grid(e[:, 0], e[:, 1], e[:, 2], e[:, 3], 5, h, w, True, 0, k * 10_000)
        np.testing.assert_allclose(s["event_voxels"][k], g, atol=1e-5)
    batch = DatasetTemplate.collate_batch([s, ds[0]])
    assert batch["events"].shape == (len(ref) + len(ds[0]["events"]), 5)
    np.testing.assert_array_equal(batch["events"][: len(ref), 0], 0)
    assert batch["event_counts"].shape == (2, 10)
    # Events only: no grids are computed; a voxel source has no raw events to give.
    cfg.EVENTS.OUTPUT = ["events"]
    only = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[1]
    assert "event_voxels" not in only
    np.testing.assert_array_equal(only["events"], s["events"])
    cfg.EVENTS.SOURCE = "voxel"
    with pytest.raises(ValueError, match="EVENTS.OUTPUT"):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    cfg.EVENTS.SOURCE, cfg.EVENTS.OUTPUT = "raw", ["grids"]
    with pytest.raises(ValueError, match="EVENTS.OUTPUT"):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)


def test_dataloader_workers_give_the_same_batches(fixture_root):
    """Two forked DataLoader workers (numba kernels, per-sample seeds) = the main process."""
    import torch

    root, _ = fixture_root
    cfg = ev_waymo_fixture_cfg(root, DATA_AUGMENTOR=AUG)
    ds = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=True)
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=2,
        num_workers=2,
        collate_fn=DatasetTemplate.collate_batch,
        multiprocessing_context="fork",
    )
    batches = list(loader)
    assert len(batches) == 1
    ref = DatasetTemplate.collate_batch([ds[0], ds[1]])
    for key in ("points", "voxels", "voxel_coords", "gt_boxes", "event_voxels", "aug_matrix"):
        np.testing.assert_array_equal(batches[0][key], ref[key], err_msg=key)


def test_obj_ids_follow_their_boxes_through_augmentation_and_filtering(fixture_root):
    """gt_obj_ids_seq[t] names the object of gt_boxes_seq[t]'s row r, for every r and t, after
    flips, rotation, scaling and the training range mask (which drops boxes that left it)."""
    from pcdet_ev.utils.box_utils import mask_boxes_outside_range_numpy

    root, _ = fixture_root
    pcr = [0, -24, -2, 24, 24, 4]  # boxes lie at x 12..30: the mask drops some, not all
    aug = {
        "AUG_CONFIG_LIST": [
            {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"]},
            {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-0.78, 0.78]},
            {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.9, 1.1]},
        ]
    }
    plain_ds = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(root, POINT_CLOUD_RANGE=pcr),
        class_names=CLASSES,
        training=False,
    )
    plain = {plain_ds[i]["frame_id"]: plain_ds[i] for i in range(len(plain_ds))}
    train = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(root, POINT_CLOUD_RANGE=pcr, DATA_AUGMENTOR=aug),
        class_names=CLASSES,
        training=True,
    )
    dropped = 0
    for epoch in range(4):
        train.set_epoch(epoch)
        for index in range(len(train)):
            s = train[index]
            ref = plain[s["frame_id"]]
            A = s["aug_matrix"]  # noqa: N806
            scale = np.cbrt(abs(np.linalg.det(A[:3, :3])))
            pairs = [(s["gt_boxes"], s["gt_obj_ids"], ref["gt_boxes"], ref["gt_obj_ids"])]
            pairs += zip(
                s["gt_boxes_seq"], s["gt_obj_ids_seq"], ref["gt_boxes_seq"], ref["gt_obj_ids_seq"]
            )
            for boxes, ids, ref_boxes, ref_ids in pairs:
                assert ids.dtype == np.int64 and ids.shape == (len(boxes),)
                # The rows kept are the reference rows whose augmented centre is in range.
                moved = ref_boxes.astype(np.float64).copy()
                moved[:, :3] = moved[:, :3] @ A[:3, :3].T + A[:3, 3]
                inside = mask_boxes_outside_range_numpy(moved, pcr)
                np.testing.assert_array_equal(ids, ref_ids[inside])
                dropped += int((~inside).sum())
                # Row r is that object: centre, size and class match the reference's row.
                matched = ref_boxes[inside]
                np.testing.assert_allclose(boxes[:, :3], moved[inside, :3], atol=2e-3)
                np.testing.assert_allclose(boxes[:, 3:6], matched[:, 3:6] * scale, rtol=1e-4)
                np.testing.assert_array_equal(boxes[:, -1], matched[:, -1])
    assert dropped > 0  # the range mask really dropped rows


def test_collate_pads_obj_ids_with_zero():
    """gt_obj_ids / gt_obj_ids_seq[t] collate to (B, max G) int64 with 0 padding, beside
    gt_boxes / gt_boxes_seq[t] (B, max G, 8) float32 with all-zero padding rows."""
    boxes = np.ones((2, 8), np.float32)

    def mk(g: int, g_t: int) -> dict:  # g boxes at t = 0 and at t_0, g_t of them at t_1
        return {
            "gt_boxes": boxes[:g],
            "gt_obj_ids": np.arange(1, g + 1, dtype=np.int64),
            "gt_boxes_seq": [boxes[:g], boxes[:g_t]],
            "gt_obj_ids_seq": [np.arange(1, g + 1), np.array([g], np.int64)[:g_t]],
        }

    b = DatasetTemplate.collate_batch([mk(2, 1), mk(1, 0)])
    assert b["gt_obj_ids"].dtype == np.int64
    np.testing.assert_array_equal(b["gt_obj_ids"], [[1, 2], [1, 0]])
    assert len(b["gt_obj_ids_seq"]) == 2
    assert all(ids.dtype == np.int64 for ids in b["gt_obj_ids_seq"])
    np.testing.assert_array_equal(b["gt_obj_ids_seq"][0], [[1, 2], [1, 0]])
    np.testing.assert_array_equal(b["gt_obj_ids_seq"][1], [[2], [0]])
    assert b["gt_boxes_seq"][1].shape == (2, 1, 8) and b["gt_boxes_seq"][1].dtype == np.float32
    assert np.all(b["gt_boxes_seq"][1][1] == 0)
    # No box at t for any sample: one all-padding column, as gt_boxes.
    empty = DatasetTemplate.collate_batch([mk(1, 0), mk(1, 0)])
    np.testing.assert_array_equal(empty["gt_obj_ids_seq"][1], [[0], [0]])
    with pytest.raises(ValueError, match="blind times"):
        DatasetTemplate.collate_batch(
            [{"gt_obj_ids_seq": [np.ones(1, np.int64)]}, {"gt_obj_ids_seq": []}]
        )


def test_subclass_reads_its_keys_before_the_infos(fixture_root):
    """Construction is a template method: a subclass's configure runs after the base keys are
    read and before any info is loaded through its hooks; constructors are keyword-only."""
    root, _ = fixture_root
    seen = []

    class Renamed(EvWaymoDataset):
        def configure(self, dataset_cfg) -> None:
            super().configure(dataset_cfg)
            seen.append(self.split)  # the base attributes exist here
            self.split_name = "val_sample.txt"

        def split_file(self, split: str) -> Path:
            return self.root_path / "ImageSets" / self.split_name  # set in configure

    ds = Renamed(dataset_cfg=ev_waymo_fixture_cfg(root), class_names=CLASSES, training=False)
    assert seen == ["val"] and len(ds) == 2
    with pytest.raises(TypeError):  # positional: OpenPCDet uses kw
        EvWaymoDataset(ev_waymo_fixture_cfg(root), CLASSES, training=False)


def test_official_root_with_the_processed_data_tag(tmp_path):
    """The official Ev-Waymo root: DATA_PATH/ImageSets/{split}_sample.txt (lines end in
    .tfrecord) beside DATA_PATH/waymo_processed_data_v4/<seq>/; DATA_PATH may also be the tag
    folder itself (the split file then in its parent: the official Stage-1 place)."""
    flat = tmp_path / "flat"
    write_ev_waymo_fixture(flat, frames=3)
    flat_ds = EvWaymoDataset(dataset_cfg=ev_waymo_fixture_cfg(flat), class_names=CLASSES,
                             training=False)  # fmt: skip
    ref = [flat_ds[k] for k in range(len(flat_ds))]  # read before the files move
    root = tmp_path / "waymo"
    tag = root / "waymo_processed_data_v4"
    tag.mkdir(parents=True)
    (flat / "ImageSets").rename(root / "ImageSets")
    (flat / EV_WAYMO_SEQ).rename(tag / EV_WAYMO_SEQ)
    assert (root / "ImageSets" / "val_sample.txt").read_text().strip().endswith(".tfrecord")
    cfg = ev_waymo_fixture_cfg(root, PROCESSED_DATA_TAG="waymo_processed_data_v4")
    assert_same_samples(EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False),
                         ref)  # fmt: skip
    in_tag = ev_waymo_fixture_cfg(tag, PROCESSED_DATA_TAG="waymo_processed_data_v4")
    assert_same_samples(EvWaymoDataset(dataset_cfg=in_tag, class_names=CLASSES,
                                        training=False), ref)  # fmt: skip
    # Without the tag the sequences are looked for in DATA_PATH: the info pkl is not there.
    with pytest.raises(FileNotFoundError, match="info pkl"):
        EvWaymoDataset(dataset_cfg=ev_waymo_fixture_cfg(root), class_names=CLASSES,
                       training=False)  # fmt: skip
    (root / "ImageSets" / "val_sample.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"val_sample\.txt: split file not found \(also "
                       r"tried: .*waymo_processed_data_v4/ImageSets/val_sample\.txt"):  # fmt: skip
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    for bad in ("", "/abs/tag", 3):
        with pytest.raises(ValueError, match="PROCESSED_DATA_TAG: expected a folder name"):
            EvWaymoDataset(dataset_cfg=ev_waymo_fixture_cfg(root, PROCESSED_DATA_TAG=bad),
                           class_names=CLASSES, training=False)  # fmt: skip


def test_image_channel_order_bgr_reverses_the_models_images(tmp_path):
    """IMAGE_CHANNEL_ORDER BGR (the official loaders' cv2 order): the model sample's images are
    the RGB ones with the channels reversed, through the dataset and through the pipeline that
    StreamingDetector runs; the raw sample (pictures) stays RGB."""
    from pcdet_ev.config import ConfigError
    from pcdet_ev.datasets.pipeline import SamplePipeline

    write_ev_waymo_fixture(tmp_path, frames=2)
    rgb = EvWaymoDataset(dataset_cfg=ev_waymo_fixture_cfg(tmp_path), class_names=CLASSES,
                         training=False)  # fmt: skip
    cfg = ev_waymo_fixture_cfg(tmp_path, IMAGE_CHANNEL_ORDER="BGR")
    bgr = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    want = rgb[0]["images"]
    assert want.shape[0] == 3 and not np.array_equal(want[0], want[2])
    np.testing.assert_array_equal(bgr[0]["images"], want[::-1])
    raw = bgr.get_raw_sample(0, bgr.sample_rng(0))
    np.testing.assert_array_equal(raw["images"], rgb.get_raw_sample(0, rgb.sample_rng(0))["images"])
    pipeline = SamplePipeline(cfg, CLASSES, training=False)
    sample = {"points": np.zeros((0, 4), np.float32), "images": want.copy(), "frame_id": "f"}
    np.testing.assert_array_equal(pipeline.model_sample(sample)["images"], want[::-1])
    with pytest.raises(ConfigError, match="IMAGE_CHANNEL_ORDER: expected RGB or BGR, got 'bgr'"):
        SamplePipeline(ev_waymo_fixture_cfg(tmp_path, IMAGE_CHANNEL_ORDER="bgr"), CLASSES, False)


def official_voxel_grid(ev: np.ndarray, bins: int, h: int, w: int) -> np.ndarray:
    """The official `data/voxel_generate_waymo.py` formula, one event at a time: the file's
    (x, y, p, t) rows gridded whole, t normalised over its first and last event, then the
    non-zero cells normalised by their mean and unbiased std."""
    grid = np.zeros((bins, h, w), np.float64)
    if len(ev) == 0:
        return grid.astype(np.float32)
    t = ev[:, 3].astype(np.float64) - ev[0, 3]
    span = t[-1] - t[0]
    for (x, y, p, _), ti in zip(ev, t):
        tn = (bins - 1) * (ti - t[0]) / span if span > 0 else 0.0
        value = 2.0 * p - 1.0
        for b in (int(tn), int(tn) + 1):
            if 0 <= b < bins:
                grid[b, int(y), int(x)] += value * (1.0 - abs(b - tn))
    nz = grid != 0
    if nz.any():
        mean, std = grid[nz].mean(), grid[nz].std(ddof=1) if nz.sum() > 1 else 0.0
        grid[nz] = (grid[nz] - mean) / std if std > 0 else grid[nz] - mean
    return grid.astype(np.float32)


def test_blind_time_event_files_give_the_official_voxel_grids(tmp_path):
    """Raw events under the official per-blind-time names load with the default config
    (RAW_FILES auto), each grid equal to the official voxel script's; OUTPUT events gives the
    widest file with per-file counts."""
    written = write_ev_waymo_fixture(tmp_path, frames=3, n_events=400)
    write_blind_time_event_files(tmp_path, written)
    cfg = ev_waymo_fixture_cfg(tmp_path)
    cfg.EVENTS.OUTPUT = ["voxels", "events"]
    ds = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    h, w = written["h"], written["w"]
    for n in range(len(ds)):
        s = ds[n]
        raw = tmp_path / EV_WAYMO_SEQ / "raw_events"
        files = [np.load(raw / f"{n + 1:04d}_{j}.npz")["data"] for j in range(1, 10)]
        assert not s["event_voxels"][0].any()  # t = 0: no events
        for j, ev in enumerate(files, start=1):
            np.testing.assert_allclose(
                s["event_voxels"][j], official_voxel_grid(ev, 5, h, w), atol=1e-5
            )
        np.testing.assert_array_equal(s["event_counts"], [0] + [len(f) for f in files])
        widest = files[-1]
        np.testing.assert_array_equal(s["events"][:, 2], widest[:, 3] - widest[0, 3])
        np.testing.assert_array_equal(s["events"][:, 3], 2 * widest[:, 2] - 1)
    # RAW_FILES frame wants the frame's file.
    cfg.EVENTS.RAW_FILES = "frame"
    with pytest.raises(FileNotFoundError, match=r"raw_events/0000.npz: event file not found"):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[0]
    cfg.EVENTS.RAW_FILES = "blind_time"
    cfg.EVENTS.HISTORY = 0.5
    with pytest.raises(ValueError, match="EVENTS.HISTORY 0.5: needs the frames' event files"):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    cfg.EVENTS.HISTORY, cfg.EVENTS.RAW_FILES = 0.0, "sometimes"
    with pytest.raises(ValueError, match="EVENTS.RAW_FILES: expected 'auto'"):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    # Files that are not cumulative windows cannot give one event array.
    cfg.EVENTS.RAW_FILES = "auto"
    raw = tmp_path / EV_WAYMO_SEQ / "raw_events"
    np.savez(raw / "0001_3.npz", data=np.load(raw / "0001_3.npz")["data"][1:])
    with pytest.raises(ValueError, match=r"0001_3.npz: expected the first \d+ events of"):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[0]
    # A missing blind-time file is named.
    (raw / "0001_5.npz").unlink()
    cfg.EVENTS.OUTPUT = ["voxels"]
    with pytest.raises(FileNotFoundError, match=r"0001_5.npz: event file of blind time 5/10"):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[0]


def test_logonet_image_keys_name_the_frame(tmp_path):
    """The LoGoNet preprocessing stores `image['image_<i>_path']` (i the info's position)
    with the authors' absolute folders: the image is read from image_0/ of DATA_PATH and the
    voxel files are numbered from that file name, as the official loader does."""
    written = write_ev_waymo_fixture(tmp_path, frames=2)
    seq_dir = tmp_path / EV_WAYMO_SEQ
    ref_cfg = ev_waymo_fixture_cfg(tmp_path)
    ref = EvWaymoDataset(dataset_cfg=ref_cfg, class_names=CLASSES, training=False)[0]
    (seq_dir / "voxel").mkdir()
    for j in range(1, 10):
        np.savez(seq_dir / "voxel" / f"0001_{j}.npz", voxel=ref["event_voxels"][j])
    pkl = seq_dir / f"{EV_WAYMO_SEQ}_interpolate_fov_bbox_lidar_check.pkl"
    infos = pickle.loads(pkl.read_bytes())
    for i, info in enumerate(infos):
        path = info["image"].pop("image_0_path")
        info["image"][f"image_{i}_path"] = f"/authors/waymo_processed_data_v4/{path}"
        info["lidar_path"] = f"/authors/waymo_processed_data_v4/{EV_WAYMO_SEQ}/{i:04d}.npy"
        info["sample_idx"] = 100 + i  # the file names, not sample_idx, give the frame number
    pkl.write_bytes(pickle.dumps(infos))
    cfg = ev_waymo_fixture_cfg(tmp_path)
    cfg.EVENTS.SOURCE = "voxel"
    got = EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[0]
    np.testing.assert_array_equal(got["images"], ref["images"])
    np.testing.assert_array_equal(got["points"], ref["points"])
    np.testing.assert_array_equal(got["event_voxels"], ref["event_voxels"])
    assert written["h"] == got["images"].shape[1]


def test_sampled_interval_keeps_every_kth_frame_of_the_split(tiny_synth_root):
    """OpenPCDet's SAMPLED_INTERVAL: every k-th info over the split's sequences in order; the
    test split keeps its own interval; 1 (or absent) keeps all."""
    from pcdet_ev.config import ROOT_DIR, cfg_from_yaml_file

    def build(interval, training):
        cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / "ev_waymo_dataset.yaml")
        cfg.DATA_PATH = str(tiny_synth_root)
        if interval is not None:
            cfg.SAMPLED_INTERVAL = interval
        return EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=training)

    full = build(None, True)
    every2 = build({"train": 2, "test": 1}, True)
    assert len(full) > 3
    assert [i["_info_path"] + str(i["sample_idx"]) for i in every2.infos] == [
        i["_info_path"] + str(i["sample_idx"]) for i in full.infos[::2]
    ]
    assert len(build({"train": 2, "test": 1}, False)) == len(build(None, False))
    assert len(build(3, True)) == len(full.infos[::3])
    with pytest.raises(ValueError, match="SAMPLED_INTERVAL: expected an int >= 1, got 0"):
        build({"train": 0, "test": 1}, True)
