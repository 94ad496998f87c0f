"""DSEC3DODDataset and disparity -> points, on fixtures (tests/helpers.py) in the official
DSEC-3DOD layout (split file, pkls, disparity / LiDAR npy, PNG, raw_events npy, voxel npz,
events.h5 + rectify_map.h5)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from helpers import (
    DSEC_CAM_POS,
    DSEC_CX,
    DSEC_CY,
    DSEC_FX,
    DSEC_R_LIDAR_CAM,
    DSEC_SEQS,
    DSEC_SH,
    DSEC_SW,
    DSEC_UNIT_T,
    assert_same_corner_pixels,
    assert_same_samples,
    dsec_extrinsic,
    dsec_fixture_cfg,
    ev_waymo_fixture_cfg,
    project_corners,
    reference_ms_to_idx,
    write_dsec_events_h5,
    write_dsec_fixture,
    write_dsec_rectify_map,
    write_ev_waymo_fixture,
)
from PIL import Image

from pcdet_ev.datasets import DatasetTemplate, DSEC3DODDataset, EvWaymoDataset
from pcdet_ev.datasets.dsec3dod import disparity_to_points, read_disparity_png
from pcdet_ev.datasets.dsec3dod.dsec3dod_dataset import (
    resize_bilinear,
    resize_nearest,
    rigid_inverse,
)
from pcdet_ev.ops.event_voxel import events_to_voxel_grid
from pcdet_ev.registry import DATASET
from pcdet_ev.utils.box_utils import boxes_to_corners_3d

h5py = pytest.importorskip("h5py")

CLASSES = ["Vehicle", "Pedestrian"]
UNIT_MS_TO_IDX = [0, 2, 2, 3, 3, 3, 5, 5, 8, 9]  # eventslicer.py's answer for DSEC_UNIT_T


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("dsec3dod")
    return root, write_dsec_fixture(root)


# --------------------------------------------------------------------------------------------
# sample contract


def test_sample_contract_equals_ev_waymo(fixture_root, tmp_path):
    root, written = fixture_root
    ds = DATASET.build(dsec_fixture_cfg(root), class_names=CLASSES, training=False)
    assert isinstance(ds, DSEC3DODDataset) and len(ds) == 4  # 2 sequences, last frame dropped
    write_ev_waymo_fixture(tmp_path, h=24, w=32)
    wds = EvWaymoDataset(
        dataset_cfg=ev_waymo_fixture_cfg(tmp_path), class_names=CLASSES, training=False
    )
    s, w = ds[1], wds[1]
    assert set(s) == set(w)
    for key in w:
        a, b = s[key], w[key]
        assert type(a) is type(b), key
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and a.ndim == b.ndim, key
            assert a.shape[1:] == b.shape[1:], key
    assert s["gt_boxes"].shape[1] == w["gt_boxes"].shape[1] == 8
    assert s["event_voxels"].shape == w["event_voxels"].shape == (10, 5, 24, 32)
    assert s["images"].shape == (3, 24, 32) and s["calib"].image_shape == (24, 32)
    np.testing.assert_array_equal(s["image_shape"], [24, 32])
    assert set(s["metadata"]) == set(w["metadata"])
    assert s["frame_id"] == f"{DSEC_SEQS[0]}_001"
    # Sample 2 is the second sequence's frame 0: ids remapped per sample to 1, 2 (Cyclist out).
    s2 = ds[2]
    assert s2["metadata"]["sequence_name"] == DSEC_SEQS[1]
    with open(root / DSEC_SEQS[1] / f"{DSEC_SEQS[1]}_interpolate_lidar_check.pkl", "rb") as f:
        annos = pickle.load(f)[0]["annos"]
    np.testing.assert_array_equal(s2["gt_obj_ids"], [1, 2])
    np.testing.assert_array_equal(s2["gt_boxes"][:, 7], [1, 2])  # classes Vehicle, Pedestrian
    np.testing.assert_allclose(s2["gt_boxes"][:, :6], annos[0]["gt_boxes_lidar"][:2, :6], rtol=1e-6)
    assert len(s2["gt_boxes_seq"]) == 10 and s2["gt_boxes_seq"][9].shape == (2, 8)
    np.testing.assert_array_equal(s2["gt_boxes_seq"][9][:, 7], [1, 2])  # class
    np.testing.assert_array_equal(s2["gt_obj_ids_seq"][9], [1, 2])
    np.testing.assert_allclose(
        s2["gt_boxes_seq"][9][:, :3], annos[9]["gt_boxes_lidar"][:2, :3], rtol=1e-6
    )
    np.testing.assert_allclose(s2["blind_times"], np.arange(10) / 10, atol=1e-7)


def test_points_order_flags_and_max_dist(fixture_root):
    root, written = fixture_root
    rng = np.random.default_rng(0)
    ds = DSEC3DODDataset(dataset_cfg=dsec_fixture_cfg(root), class_names=CLASSES, training=False)
    raw = ds.get_raw_sample(1, rng)["points"]
    disp, lidar = written[(0, 1)]["disp"], written[(0, 1)]["lidar"]
    expected = np.concatenate(
        [
            np.column_stack([disp, np.zeros(len(disp))]),
            np.column_stack([lidar, np.ones(len(lidar))]),
        ]
    ).astype(np.float32)
    np.testing.assert_array_equal(raw, expected)
    # After prepare_data (no shuffle at test time): the range mask keeps the order.
    keep = (expected[:, 0] >= 0) & (expected[:, 0] <= 52.8) & (np.abs(expected[:, 1]) <= 52.8)
    np.testing.assert_array_equal(ds[1]["points"], expected[keep])
    cut = DSEC3DODDataset(
        dataset_cfg=dsec_fixture_cfg(root, MAX_DIST=30.0), class_names=CLASSES, training=False
    )
    pts = cut.get_raw_sample(1, rng)["points"]
    ref = [row for row in expected if np.hypot(row[0], row[1]) <= 30.0]
    assert 0 < len(pts) < len(expected)
    np.testing.assert_array_equal(pts, np.array(ref))
    only = DSEC3DODDataset(
        dataset_cfg=dsec_fixture_cfg(root, PCD_SOURCE="lidar"), class_names=CLASSES, training=False
    )
    np.testing.assert_array_equal(only.get_raw_sample(1, rng)["points"], expected[len(disp) :])
    only = DSEC3DODDataset(
        dataset_cfg=dsec_fixture_cfg(root, PCD_SOURCE="disparity"),
        class_names=CLASSES,
        training=False,
    )
    np.testing.assert_array_equal(only.get_raw_sample(1, rng)["points"], expected[: len(disp)])
    with pytest.raises(ValueError, match="PCD_SOURCE"):
        DSEC3DODDataset(
            dataset_cfg=dsec_fixture_cfg(root, PCD_SOURCE="merge"),
            class_names=CLASSES,
            training=False,
        )


def _reference_pixel(p_lidar):
    """Plain arithmetic: LiDAR point -> camera (inverse of the fixture's pose) -> pixel * 0.5."""
    d = [p_lidar[i] - DSEC_CAM_POS[i] for i in range(3)]
    cam = [sum(DSEC_R_LIDAR_CAM[r][c] * d[r] for r in range(3)) for c in range(3)]  # R^T d
    return 0.5 * (DSEC_FX * cam[0] / cam[2] + DSEC_CX), 0.5 * (DSEC_FX * cam[1] / cam[2] + DSEC_CY)


def test_projected_corners_land_where_the_fixture_put_them(fixture_root):
    root, _ = fixture_root
    ds = DSEC3DODDataset(dataset_cfg=dsec_fixture_cfg(root), class_names=CLASSES, training=False)
    s = ds[0]
    corners = boxes_to_corners_3d(s["gt_boxes"][:, :7].astype(np.float64)).reshape(-1, 3)
    uv, _ = s["calib"].lidar_to_img(corners)
    ref = np.array([_reference_pixel(c) for c in corners])
    np.testing.assert_allclose(uv, ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(s["calib"].T_cam_lidar, np.linalg.inv(dsec_extrinsic()), atol=1e-12)
    np.testing.assert_allclose(s["calib"].K, [[20, 0, 16], [0, 20, 12], [0, 0, 1]])
    # The image is the PNG at half size: each pixel the mean of a 2 x 2 block (cv2 linear).
    png = np.asarray(Image.open(root / DSEC_SEQS[0] / "image_0" / "000010.png"), np.float64) / 255
    block = png.reshape(24, 2, 32, 2, 3).mean(axis=(1, 3)).transpose(2, 0, 1)
    np.testing.assert_allclose(s["images"], block, atol=1e-6)


def test_event_sources_give_the_same_grids(fixture_root):
    root, written = fixture_root
    grids = {}
    for source, extra in (
        ("raw", {}),
        ("voxel", {}),
        ("h5", {}),
        ("h5rect", {"EVENTS_RECTIFY_MAP_PATH": "{seq}/events/left/rectify_map.h5"}),
    ):
        cfg = dsec_fixture_cfg(
            root, EVENTS_SOURCE=source[:2] if source == "h5rect" else source, **extra
        )
        ds = DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
        grids[source] = np.stack([ds[i]["event_voxels"] for i in (1, 3)])
    # Reference: full-size grid of each window from the written events, nearest half size.
    ref = []
    for key in ((0, 1), (1, 1)):
        t, x, y, p = written[key]["events"]
        ts = written[key]["ts"]
        per_t = []
        for j in range(10):
            m = (t >= ts) & (t < ts + j * 10_000)
            g = events_to_voxel_grid(
                x[m], y[m], t[m], p[m] * 2 - 1, 5, DSEC_SH, DSEC_SW, True, ts, ts + j * 10_000
            )
            per_t.append(g[:, ::2, ::2])
        ref.append(np.stack(per_t))
    ref = np.stack(ref)
    assert np.any(ref[:, 9] != 0) and np.all(ref[:, 0] == 0)
    np.testing.assert_allclose(grids["raw"], ref, atol=1e-6)
    np.testing.assert_allclose(grids["voxel"], ref, atol=1e-6)
    np.testing.assert_allclose(grids["h5"], ref, atol=1e-6)
    np.testing.assert_allclose(grids["h5rect"], ref, atol=1e-5)  # identity map, bilinear path


def test_rectify_map_moves_events(fixture_root, tmp_path):
    root, _ = fixture_root
    rect = tmp_path / "shift.h5"
    write_dsec_rectify_map(rect, shift_x=2.0)  # two sensor columns = one column at half size
    cfg = dsec_fixture_cfg(root, EVENTS_SOURCE="h5", EVENTS_NORMALIZE=False)
    plain = DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[0]["event_voxels"]
    cfg.EVENTS.RECTIFY_MAP_PATH = str(rect)  # absolute: used as given
    ds = DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    shifted = ds[0]["event_voxels"]
    assert np.any(plain[..., :-1] != 0)
    # Events pushed right by 2 sensor pixels (those beyond the edge dropped).
    np.testing.assert_allclose(shifted[..., 1:], plain[..., :-1], atol=1e-5)
    assert np.all(shifted[..., 0] == 0)


def test_resize_helpers_match_torch_and_cv2_semantics():
    rng = np.random.default_rng(1)
    g = rng.normal(size=(3, 5, 48, 64)).astype(np.float32)
    for size in ((24, 32), (16, 20), (48, 64), (30, 50)):
        ref = F.interpolate(torch.from_numpy(g), size=size).numpy()
        np.testing.assert_array_equal(resize_nearest(g, *size), ref)
    img = rng.uniform(size=(3, 48, 64)).astype(np.float32)
    half = img.astype(np.float64).reshape(3, 24, 2, 32, 2).mean(axis=(2, 4))
    np.testing.assert_allclose(resize_bilinear(img, 24, 32), half, atol=1e-6)
    # Plain loop reference of half-pixel-centre bilinear for a non-integer ratio.
    out = resize_bilinear(img, 20, 27)
    for c, i, j in [(0, 0, 0), (1, 7, 13), (2, 19, 26), (0, 11, 3)]:
        sy = min(max((i + 0.5) * 48 / 20 - 0.5, 0), 47)
        sx = min(max((j + 0.5) * 64 / 27 - 0.5, 0), 63)
        y0, x0 = int(sy), int(sx)
        y1, x1 = min(y0 + 1, 47), min(x0 + 1, 63)
        fy, fx = sy - y0, sx - x0
        v = (
            img[c, y0, x0] * (1 - fy) * (1 - fx)
            + img[c, y0, x1] * (1 - fy) * fx
            + img[c, y1, x0] * fy * (1 - fx)
            + img[c, y1, x1] * fy * fx
        )
        assert abs(out[c, i, j] - v) < 1e-5
    T = np.eye(4)
    T[:3, :3] = DSEC_R_LIDAR_CAM
    T[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(rigid_inverse(T) @ T, np.eye(4), atol=1e-12)


def test_collate_and_augmentation_keep_projections(fixture_root):
    root, _ = fixture_root
    plain_ds = DSEC3DODDataset(
        dataset_cfg=dsec_fixture_cfg(root), class_names=CLASSES, training=False
    )
    s0, s1 = plain_ds[0], plain_ds[1]
    b = DatasetTemplate.collate_batch([s0, s1])
    n0, n1 = len(s0["points"]), len(s1["points"])
    assert b["batch_size"] == 2 and b["points"].shape == (n0 + n1, 5)
    np.testing.assert_array_equal(b["points"][n0:, 1:], s1["points"])
    assert b["images"].shape == (2, 3, 24, 32)
    assert b["event_voxels"].shape == (2, 10, 5, 24, 32)
    np.testing.assert_array_equal(b["event_voxels"][1], s1["event_voxels"])
    assert b["gt_boxes"].shape == (2, 2, 8) and len(b["gt_boxes_seq"]) == 10
    assert b["blind_times"].shape == (2, 10) and len(b["calib"]) == 2
    # The shipped (official) augmentation: x-flip, rotation, scaling.
    cfg = dsec_fixture_cfg(root)
    cfg.DATA_PROCESSOR[1].SHUFFLE_ENABLED = {"train": False, "test": False}
    train = DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES, training=True)
    checked = 0
    for epoch in range(3):
        train.set_epoch(epoch)
        s = train[1]
        assert s["frame_id"] == s1["frame_id"]  # not resampled
        assert not np.allclose(s["aug_matrix"], np.eye(4))
        for t in (0, 5, 9):
            ids = s["gt_obj_ids_seq"][t]
            ref = s1["gt_boxes_seq"][t][np.isin(s1["gt_obj_ids_seq"][t], ids)]
            assert len(ref) == len(ids) > 0
            uv0 = project_corners(s1["calib"], ref)
            uv1 = project_corners(s["calib"], s["gt_boxes_seq"][t])
            assert_same_corner_pixels(uv1, uv0, 2e-3)
            checked += 1
    assert checked == 9


def test_every_sample_key_has_a_collate_rule(fixture_root, tmp_path):
    """Both loaders, test and training (augmented) samples, with events and velocities: every
    key has a COLLATE_RULES entry; a key without one is a ValueError naming it."""
    from pcdet_ev.datasets.collate import COLLATE_RULES

    root, _ = fixture_root
    write_ev_waymo_fixture(tmp_path, h=24, w=32)
    events = {"NUM_BINS": 5, "OUTPUT": ["voxels", "events"]}
    datasets = []
    for training in (False, True):
        dsec_cfg = dsec_fixture_cfg(root, EVENTS_SOURCE="raw", EVENTS_OUTPUT=["voxels", "events"])
        datasets.append(
            DSEC3DODDataset(dataset_cfg=dsec_cfg, class_names=CLASSES, training=training)
        )
        for speed in (False, True):
            cfg = ev_waymo_fixture_cfg(tmp_path, TRAIN_WITH_SPEED=speed)
            cfg.EVENTS.update(events)
            datasets.append(EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=training))
    for ds in datasets:
        sample = ds[1]
        assert "aug_matrix" in sample or not ds.training
        assert {"events", "gt_obj_ids_seq"} <= set(sample)
        missing = sorted(set(sample) - set(COLLATE_RULES))
        assert not missing, f"{type(ds).__name__}: no collate rule for {missing}"
        batch = DatasetTemplate.collate_batch([sample, ds[0]])
        assert set(batch) == set(sample) | {"batch_size"}
    with pytest.raises(ValueError, match="'mystery_key'.*known keys: .*gt_obj_ids_seq"):
        DatasetTemplate.collate_batch([{"points": np.zeros((1, 4)), "mystery_key": 1}])


# --------------------------------------------------------------------------------------------
# bad input


def test_bad_inputs_name_the_file(tmp_path):
    root = tmp_path / "d"
    write_dsec_fixture(root, frames=2, n_events=200)
    seq = DSEC_SEQS[0]
    pkl = root / seq / f"{seq}_interpolate_lidar_check.pkl"
    cfg = dsec_fixture_cfg(root, EVENTS_SOURCE="raw")
    data = pkl.read_bytes()
    pkl.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=str(pkl)):
        DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    pkl.unlink()
    with pytest.raises(FileNotFoundError, match=str(pkl)):
        DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    pkl.write_bytes(data)
    ds = DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    # Disparity npy: truncated, missing; empty is valid (only the LiDAR points, flag 1).
    npy = root / seq / "disparity_pts" / "000010.npy"
    good = npy.read_bytes()
    npy.write_bytes(good[: len(good) - 100])
    with pytest.raises(ValueError, match=str(npy)):
        ds[0]
    npy.unlink()
    with pytest.raises(FileNotFoundError, match=str(npy)):
        ds[0]
    np.save(npy, np.zeros((0, 3), np.float32))
    pts = ds.get_raw_sample(0, np.random.default_rng(0))["points"]
    assert len(pts) == 50 and np.all(pts[:, 3] == 1)
    assert ds[0]["voxels"].shape[0] > 0
    npy.write_bytes(good)
    # Raw events outside the sensor, decreasing timestamps.
    evf = root / seq / "raw_events" / "000012.npy"
    ev = np.load(evf)
    bad = ev.copy()
    bad[5, 1] = DSEC_SW
    np.save(evf, bad)
    with pytest.raises(ValueError, match=str(evf)):
        ds[0]
    bad = ev.copy()
    bad[11, 0] = bad[10, 0] - 1
    np.save(evf, bad)
    with pytest.raises(ValueError, match=f"{evf}.*non-decreasing"):
        ds[0]
    evf.unlink()
    with pytest.raises(FileNotFoundError, match=str(evf)):
        ds[0]
    np.save(evf, ev)
    # events.h5: decreasing t, truncated, missing.
    h5 = root / seq / "events/left/events.h5"
    with h5py.File(h5, "r") as f:
        t_rel, x = f["events/t"][:], f["events/x"][:]
        y, p, table = f["events/y"][:], f["events/p"][:], f["ms_to_idx"][:]
    h5_cfg = dsec_fixture_cfg(root, EVENTS_SOURCE="h5")
    t_bad = t_rel.copy()
    k = 10 + 100  # inside frame 0's interval
    t_bad[k] = t_bad[k - 1] - 1
    write_dsec_events_h5(h5, t_bad, x, y, p, ms_to_idx=table)
    with pytest.raises(ValueError, match=str(h5)):
        DSEC3DODDataset(dataset_cfg=h5_cfg, class_names=CLASSES, training=False)[0]
    x_bad = x.astype(np.int64)
    x_bad[k] = DSEC_SW
    write_dsec_events_h5(h5, t_rel, x_bad, y, p, ms_to_idx=table)
    with pytest.raises(ValueError, match=str(h5)):
        DSEC3DODDataset(dataset_cfg=h5_cfg, class_names=CLASSES, training=False)[0]
    write_dsec_events_h5(h5, t_rel, x, y, p, ms_to_idx=table)
    raw_h5 = h5.read_bytes()
    h5.write_bytes(raw_h5[: len(raw_h5) // 3])
    with pytest.raises(ValueError, match=str(h5)):
        DSEC3DODDataset(dataset_cfg=h5_cfg, class_names=CLASSES, training=False)[0]
    h5.unlink()
    with pytest.raises(FileNotFoundError, match=str(h5)):
        DSEC3DODDataset(dataset_cfg=h5_cfg, class_names=CLASSES, training=False)[0]
    # Voxel file missing; image / event size mismatch; missing split file.
    vox = root / seq / "voxel" / "000012_3.npz"
    vox.unlink()
    with pytest.raises(FileNotFoundError, match=str(vox)):
        DSEC3DODDataset(dataset_cfg=dsec_fixture_cfg(root), class_names=CLASSES, training=False)[0]
    with pytest.raises(ValueError, match="EVENT_SCALE"):
        DSEC3DODDataset(
            dataset_cfg=dsec_fixture_cfg(root, EVENT_SCALE=1.0), class_names=CLASSES, training=False
        )[0]
    split = root / "detection_val_sample_new.txt"
    split.unlink()
    with pytest.raises(FileNotFoundError, match=str(split)):
        DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)


def test_events_outside_the_real_dsec_sensor(tmp_path):
    """The default 640 x 480 sensor: x = 640 in raw_events is rejected, naming the file."""
    root = tmp_path / "r"
    write_dsec_fixture(root, frames=2, n_events=100)
    evf = root / DSEC_SEQS[0] / "raw_events" / "000012.npy"
    ev = np.load(evf)
    ev[3, 1] = 640
    np.save(evf, ev)
    cfg = dsec_fixture_cfg(root, EVENTS_SOURCE="raw", EVENT_SCALE=0.05)
    cfg.EVENTS.SENSOR_SIZE = [480, 640]
    ds = DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)
    with pytest.raises(ValueError, match=f"{evf}.*x"):
        ds[0]
    ev[3, 1] = 639
    np.save(evf, ev)
    assert ds[0]["event_voxels"].shape == (10, 5, 24, 32)


def test_unit_ms_to_idx_vector_in_the_fixture():
    assert reference_ms_to_idx(DSEC_UNIT_T) == UNIT_MS_TO_IDX


# --------------------------------------------------------------------------------------------
# disparity -> points


def reference_points(disp, Q, T=None, max_dist=None):  # noqa: N803
    """Plain loops: every pixel with d > 0, [X Y Z W] = Q [u v d 1], point / W."""
    out = []
    for v in range(disp.shape[0]):
        for u in range(disp.shape[1]):
            d = float(disp[v, u])
            if not d > 0:
                continue
            vec = [u, v, d, 1.0]
            X, Y, Z, W = (sum(Q[r][c] * vec[c] for c in range(4)) for r in range(4))  # noqa: N806
            if W == 0:
                continue
            p = [X / W, Y / W, Z / W]
            if T is not None:
                p = [sum(T[r][c] * p[c] for c in range(3)) + T[r][3] for r in range(3)]
            if max_dist is not None and (p[0] ** 2 + p[1] ** 2) ** 0.5 > max_dist:
                continue
            out.append(p)
    return np.array(out, np.float64).reshape(-1, 3)


def dsec_q(f=500.0, cx=31.5, cy=23.5, baseline=0.6):
    """OpenCV Q of a rectified pair with 1 / Q[3, 2] = baseline (as DSEC's cams_12)."""
    return np.array(
        [[1, 0, 0, -cx], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, 1 / baseline, 0]], np.float64
    )


def test_disparity_to_points_matches_loop_reference():
    rng = np.random.default_rng(2)
    disp = rng.uniform(0.5, 40, (24, 32))
    disp[rng.uniform(size=disp.shape) < 0.3] = 0  # invalid
    disp[0, 0] = np.nan
    q = dsec_q()
    q[3, 3] = 0.01  # a non-zero (cx - cx') term
    T = dsec_extrinsic()  # noqa: N806 - camera -> LiDAR
    for kwargs in ({}, {"T_lidar_cam": T}, {"T_lidar_cam": T, "max_dist": 40.0}):
        got = disparity_to_points(disp, q, **kwargs)
        ref = reference_points(disp, q, kwargs.get("T_lidar_cam"), kwargs.get("max_dist"))
        assert got.dtype == np.float32 and got.shape == ref.shape and len(ref) > 100
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)
    t = disparity_to_points(torch.from_numpy(disp), q)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
    np.testing.assert_array_equal(t.numpy(), disparity_to_points(disp, q))
    assert disparity_to_points(np.zeros((4, 5)), q).shape == (0, 3)
    assert disparity_to_points(np.zeros((0, 0)), q).shape == (0, 3)
    with pytest.raises(ValueError, match="Q"):
        disparity_to_points(disp, np.eye(3))
    with pytest.raises(ValueError, match="disparity"):
        disparity_to_points(disp[None], q)
    with pytest.raises(ValueError, match="max_dist"):
        disparity_to_points(disp, q, max_dist=-1.0)


def test_disparity_png_of_a_plane(tmp_path):
    """A fronto-parallel plane at 10 m: d = f B / Z = 30 px, stored as 30 * 256 in a uint16 PNG."""
    f, b, depth = 500.0, 0.6, 10.0
    q = dsec_q(f=f, baseline=b)
    png = np.full((24, 32), int(f * b / depth * 256), np.uint16)
    png[5, 7] = 0  # invalid pixel
    path = tmp_path / "disp.png"
    Image.fromarray(png).save(path)
    disp = read_disparity_png(path)
    assert disp.dtype == np.float32 and disp.shape == (24, 32) and disp[0, 0] == 30.0
    pts = disparity_to_points(disp, q)
    assert pts.shape == (24 * 32 - 1, 3)
    np.testing.assert_allclose(pts[:, 2], depth, rtol=1e-6)
    v, u = np.nonzero(png)
    np.testing.assert_allclose(pts[:, 0], (u - 31.5) * depth / f, atol=1e-5)
    np.testing.assert_allclose(pts[:, 1], (v - 23.5) * depth / f, atol=1e-5)
    # A ground plane y = 1.5 m below the camera: depth Z = f * 1.5 / (v - cy) per row.
    # d = f B / Z = B (v - cy) / 1.5, quantised to 1/256 px as in a PNG.
    rows = np.arange(24)[:, None] - 11.5
    ground = np.where(rows > 0, np.round(b * rows / 1.5 * 256) / 256, 0) * np.ones((1, 32))
    gp = disparity_to_points(ground, dsec_q(f=f, cx=15.5, cy=11.5, baseline=b))
    assert gp.shape == (12 * 32, 3)
    np.testing.assert_allclose(gp[:, 1], 1.5, rtol=5e-3)
    z_ref = np.repeat(f * 1.5 / rows[12:, 0], 32)
    np.testing.assert_allclose(gp[:, 2], z_ref, rtol=5e-3)
    # Errors name the file.
    with pytest.raises(FileNotFoundError, match="nope.png"):
        read_disparity_png(tmp_path / "nope.png")
    rgb = tmp_path / "rgb.png"
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(rgb)
    with pytest.raises(ValueError, match=str(rgb)):
        read_disparity_png(rgb)
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(ValueError, match=str(path)):
        read_disparity_png(path)


def test_raw_event_output_in_image_pixels(fixture_root):
    """EVENTS.OUTPUT events: sensor pixels scaled by EVENT_SCALE, the same for raw and h5."""
    root, written = fixture_root
    out = {}
    for source in ("raw", "h5"):
        cfg = dsec_fixture_cfg(root, EVENTS_SOURCE=source, EVENTS_OUTPUT=["events"])
        out[source] = DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)[1]
    t, x, y, p = written[(0, 1)]["events"]
    ts = written[(0, 1)]["ts"]
    keep = (t >= ts) & (t < ts + 90_000)
    ref = np.column_stack([x[keep] * 0.5, y[keep] * 0.5, t[keep] - ts, 2 * p[keep] - 1])
    for source, s in out.items():
        np.testing.assert_array_equal(s["events"], ref.astype(np.float32), err_msg=source)
        assert "event_voxels" not in s
    np.testing.assert_array_equal(out["raw"]["event_counts"], out["h5"]["event_counts"])


def test_event_history_is_refused(fixture_root):
    """EVENTS.HISTORY (previous frames' events) is read by the Ev-Waymo layout only."""
    root, _ = fixture_root
    cfg = dsec_fixture_cfg(root, EVENTS_HISTORY=1.0, EVENTS_SOURCE="raw")
    with pytest.raises(ValueError, match="EVENTS.HISTORY.*DSEC-3DOD"):
        DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)


def test_official_root_with_the_processed_data_tag(tmp_path):
    """The official DSEC-3DOD root: DATA_PATH/detection_{split}_sample_new.txt beside
    DATA_PATH/dsec_detection/<seq>/ (PROCESSED_DATA_TAG), the infos' paths relative to the tag
    folder; both event sources read the same files as in the flat layout."""
    flat = tmp_path / "flat"
    write_dsec_fixture(flat)
    refs = {}
    for source in ("raw", "voxel"):
        ds = DSEC3DODDataset(dataset_cfg=dsec_fixture_cfg(flat, EVENTS_SOURCE=source),
                             class_names=CLASSES, training=False)  # fmt: skip
        refs[source] = [ds[k] for k in range(len(ds))]  # read before the files move
    root = tmp_path / "data"
    tag = root / "dsec_detection"
    tag.mkdir(parents=True)
    for split in ("train", "val"):
        (flat / f"detection_{split}_sample_new.txt").rename(
            root / f"detection_{split}_sample_new.txt"
        )
    for seq in DSEC_SEQS:
        (flat / seq).rename(tag / seq)
    for source, ref in refs.items():
        cfg = dsec_fixture_cfg(root, EVENTS_SOURCE=source, PROCESSED_DATA_TAG="dsec_detection")
        assert_same_samples(DSEC3DODDataset(dataset_cfg=cfg, class_names=CLASSES,
                                            training=False), ref)  # fmt: skip
    with pytest.raises(FileNotFoundError, match="info pkl"):  # the tag folder not named
        DSEC3DODDataset(dataset_cfg=dsec_fixture_cfg(root), class_names=CLASSES,
                        training=False)  # fmt: skip


def test_infos_without_time_stamp_load_as_the_official_loader_reads_them(tmp_path):
    """The official DSEC loader never reads `time_stamp`: infos without it load (SOURCE voxel,
    the default); the sources that need it (h5, raw with TIME_REFERENCE time_stamp) say so."""
    write_dsec_fixture(tmp_path)
    ds = DSEC3DODDataset(dataset_cfg=dsec_fixture_cfg(tmp_path), class_names=CLASSES,
                         training=False)  # fmt: skip
    ref = [ds[k] for k in range(len(ds))]
    for seq in DSEC_SEQS:
        pkl = tmp_path / seq / f"{seq}_interpolate_lidar_check.pkl"
        infos = pickle.loads(pkl.read_bytes())
        for info in infos:
            del info["time_stamp"]
        pkl.write_bytes(pickle.dumps(infos))
    got = DSEC3DODDataset(dataset_cfg=dsec_fixture_cfg(tmp_path), class_names=CLASSES,
                          training=False)  # fmt: skip
    assert_same_samples(got, ref)
    assert all(got[k]["metadata"]["time_stamp"] is None for k in range(len(got)))
    raw = dsec_fixture_cfg(tmp_path, EVENTS_SOURCE="raw", EVENTS_TIME_REFERENCE="time_stamp")
    with pytest.raises(ValueError, match="TIME_REFERENCE time_stamp needs the info's 'time_stamp'"):
        DSEC3DODDataset(dataset_cfg=raw, class_names=CLASSES, training=False)[0]
    h5 = dsec_fixture_cfg(tmp_path, EVENTS_SOURCE="h5")
    with pytest.raises(ValueError, match="SOURCE h5 needs the info's 'time_stamp'"):
        DSEC3DODDataset(dataset_cfg=h5, class_names=CLASSES, training=False)[0]
