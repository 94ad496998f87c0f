"""DSEC raw files: events.h5 slicing, ms_to_idx, rectify_map.h5 and cam_to_cam.yaml.

The fixtures are written here with h5py in the DSEC layout (Blosc/zstd where hdf5plugin is
installed; x, y uint16, p uint8, t uint32 as third-party DSEC writers use).
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import yaml
from helpers import reference_ms_to_idx

from pcdet_ev.datasets.dsec3dod import (
    DSECEventSlicer,
    compute_ms_to_idx,
    read_cam_to_cam,
    read_rectify_map,
    rectify_events,
)

h5py = pytest.importorskip("h5py")
try:
    import hdf5plugin
except ImportError:  # uncompressed fixtures then
    hdf5plugin = None

H, W = 480, 640


def compression():
    if hdf5plugin is None:
        return {}
    return dict(hdf5plugin.Blosc(cname="zstd", clevel=3, shuffle=hdf5plugin.Blosc.SHUFFLE))


def write_events_h5(path, x, y, t, p, t_offset=0, ms_to_idx=None, skip=(), compress=True):
    """events.h5 in the DSEC layout; `skip` names datasets to leave out."""
    kwargs = dict(compression(), chunks=(min(64, max(len(t), 1)),)) if compress else {}
    if ms_to_idx is None:
        ms_to_idx = reference_ms_to_idx(np.asarray(t).tolist())
    with h5py.File(path, "w") as f:
        for name, arr, dtype in (
            ("p", p, np.uint8),
            ("t", t, np.uint32),
            ("x", x, np.uint16),
            ("y", y, np.uint16),
        ):
            if f"events/{name}" not in skip:
                data = np.asarray(arr, dtype)
                f.create_dataset(f"events/{name}", data=data, **(kwargs if len(data) else {}))
        if "ms_to_idx" not in skip:
            f.create_dataset("ms_to_idx", data=np.asarray(ms_to_idx, np.uint64))
        if "t_offset" not in skip:
            f.create_dataset("t_offset", data=np.int64(t_offset))
    return path


def random_stream(rng, n, t_max, dup_at=()):
    t = np.sort(np.concatenate([rng.integers(0, t_max, n), np.repeat(dup_at, 4)])).astype(np.int64)
    m = t.shape[0]
    return rng.integers(0, W, m), rng.integers(0, H, m), t, rng.integers(0, 2, m)


def brute_force(x, y, t_abs, p, t0, t1):
    keep = [i for i, ti in enumerate(t_abs.tolist()) if t0 <= ti < t1]
    return x[keep], y[keep], t_abs[keep], np.where(p[keep] > 0, 1, -1)


# --------------------------------------------------------------------------------------------
# ms_to_idx


def test_compute_ms_to_idx_unit_vector():
    t = np.array([0, 500, 2100, 5000, 5000, 7100, 7200, 7200, 8100, 9000])
    np.testing.assert_array_equal(compute_ms_to_idx(t), [0, 2, 2, 3, 3, 3, 5, 5, 8, 9])
    assert compute_ms_to_idx(np.zeros(0, np.int64)).shape == (0,)
    with pytest.raises(ValueError, match="non-decreasing"):
        compute_ms_to_idx(np.array([5, 1]))
    with pytest.raises(ValueError, match="integer"):
        compute_ms_to_idx(np.array([0.5]))


def test_compute_ms_to_idx_matches_definition():
    rng = np.random.default_rng(0)
    t = np.sort(rng.integers(0, 40_000, 600))
    table = compute_ms_to_idx(t)
    assert table.tolist() == reference_ms_to_idx(t.tolist())
    for ms, idx in enumerate(table):
        assert t[idx] >= 1000 * ms and (idx == 0 or t[idx - 1] < 1000 * ms)


def test_slicer_on_the_unit_vector(tmp_path):
    t = np.array([0, 500, 2100, 5000, 5000, 7100, 7200, 7200, 8100, 9000])
    n = t.shape[0]
    path = write_events_h5(tmp_path / "events.h5", np.arange(n), np.zeros(n), t, np.ones(n))
    with DSECEventSlicer(path) as slicer:
        assert slicer.ms_to_idx.tolist() == [0, 2, 2, 3, 3, 3, 5, 5, 8, 9]
        assert slicer.get_events(5000, 7200).x.tolist() == [3, 4, 5]
        assert slicer.get_events(7200, 9001).x.tolist() == [6, 7, 8, 9]
        assert slicer.get_events(9001, 20_000).x.tolist() == []
        assert slicer.time_range_us() == (0, 9000)


# --------------------------------------------------------------------------------------------
# events.h5 slicing


@pytest.mark.parametrize("t_offset", [0, 1_650_000_123_457])
def test_slicing_matches_brute_force(tmp_path, t_offset):
    rng = np.random.default_rng(1)
    bounds = [3000, 3500, 12_000, 49_999]
    x, y, t, p = random_stream(rng, 2000, 50_000, dup_at=bounds)
    path = write_events_h5(tmp_path / "events.h5", x, y, t, p, t_offset=t_offset)
    t_abs = t + t_offset
    windows = [
        (3000, 12_000),
        (3500, 3500),
        (3499, 3501),
        (-10_000, -1),
        (-500, 2000),
        (49_999, 50_000),
        (50_000, 90_000),
        (10**7, 10**7 + 5),
        (0, 10**6),
    ]
    windows += [tuple(sorted(rng.integers(-2000, 52_000, 2).tolist())) for _ in range(60)]
    with DSECEventSlicer(path) as slicer:
        assert slicer.t_offset == t_offset and slicer.num_events == t.shape[0]
        for r0, r1 in windows:
            t0, t1 = r0 + t_offset, r1 + t_offset
            got = slicer.get_events(t0, t1)
            ex, ey, et, ep = brute_force(x, y, t_abs, p, t0, t1)
            np.testing.assert_array_equal(got.t, et)
            np.testing.assert_array_equal(got.x, ex)
            np.testing.assert_array_equal(got.y, ey)
            np.testing.assert_array_equal(got.p, ep)
            assert got.t.dtype == np.int64 and got.x.dtype == np.int32
        # Duplicates at a bound go to the window starting there, not the one ending there.
        assert (
            np.count_nonzero(
                slicer.get_events(12_000 + t_offset, 12_001 + t_offset).t == 12_000 + t_offset
            )
            >= 4
        )
        assert np.all(slicer.get_events(t_offset, 12_000 + t_offset).t < 12_000 + t_offset)
        with pytest.raises(ValueError, match="t0_us <= t1_us"):
            slicer.get_events(t_offset + 10, t_offset)
        with pytest.raises(ValueError, match="integer timestamp"):
            slicer.get_events(0.5, 10)


@pytest.mark.parametrize("variant", ["short", "extra"])
def test_slicing_is_exact_whatever_the_table_length(tmp_path, variant):
    """A table that stops early, or has one entry past the last event, still slices exactly."""
    rng = np.random.default_rng(2)
    x, y, t, p = random_stream(rng, 800, 20_000)
    table = compute_ms_to_idx(t)
    table = table[:7] if variant == "short" else np.append(table, t.shape[0])
    path = write_events_h5(tmp_path / "events.h5", x, y, t, p, t_offset=77, ms_to_idx=table)
    slicer = DSECEventSlicer(path)
    for _ in range(40):
        t0, t1 = sorted(rng.integers(-1000, 22_000, 2).tolist())
        got = slicer.get_events(t0, t1)
        np.testing.assert_array_equal(got.t, brute_force(x, y, t + 77, p, t0, t1)[2])
    slicer.close()
    # Reopens after close, and after pickling (spawned DataLoader workers).
    assert len(slicer.get_events(0, 10**6)) == t.shape[0]
    clone = pickle.loads(pickle.dumps(slicer))
    np.testing.assert_array_equal(clone.get_events(500, 9000).t, slicer.get_events(500, 9000).t)
    slicer.close()
    clone.close()


def test_round_trip_and_uncompressed(tmp_path):
    rng = np.random.default_rng(3)
    x, y, t, p = random_stream(rng, 300, 10_000)
    for compress in (True, False):
        path = write_events_h5(tmp_path / f"e{compress}.h5", x, y, t, p, 5, compress=compress)
        with DSECEventSlicer(path) as slicer:
            ev = slicer.get_events(0, 10**9)
            np.testing.assert_array_equal(ev.x, x)
            np.testing.assert_array_equal(ev.y, y)
            np.testing.assert_array_equal(ev.t, t + 5)
            np.testing.assert_array_equal(ev.p, 2 * p - 1)
            assert slicer.time_range_us() == (int(t[0]) + 5, int(t[-1]) + 5)
    empty = write_events_h5(tmp_path / "empty.h5", [], [], [], [])
    with DSECEventSlicer(empty) as slicer:
        assert len(slicer.get_events(0, 10**6)) == 0
    no_offset = write_events_h5(tmp_path / "no_offset.h5", x, y, t, p, skip=("t_offset",))
    with DSECEventSlicer(no_offset) as slicer:
        assert slicer.t_offset == 0 and len(slicer.get_events(0, 10**6)) == t.shape[0]


def test_errors_name_file_and_dataset(tmp_path):
    rng = np.random.default_rng(4)
    x, y, t, p = random_stream(rng, 3000, 30_000)
    with pytest.raises(FileNotFoundError, match="nothing.h5"):
        DSECEventSlicer(tmp_path / "nothing.h5")
    for missing in ("events/x", "events/t", "ms_to_idx"):
        path = write_events_h5(tmp_path / "m.h5", x, y, t, p, skip=(missing,))
        with pytest.raises(ValueError, match=f"m.h5: missing dataset '{missing}'"):
            DSECEventSlicer(path)
    good = write_events_h5(tmp_path / "good.h5", x, y, t, p, compress=False)
    cut = tmp_path / "cut.h5"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="cut.h5.*truncated or corrupt"):
        DSECEventSlicer(cut).get_events(0, 30_000)
    if hdf5plugin is not None:
        # Overwrite one compressed chunk of events/t: the read error names file and dataset.
        path = write_events_h5(tmp_path / "chunk.h5", x, y, t, p)
        with h5py.File(path, "r") as f:
            info = f["events/t"].id.get_chunk_info(5)
        raw = bytearray(path.read_bytes())
        raw[info.byte_offset : info.byte_offset + info.size] = b"\xff" * info.size
        path.write_bytes(bytes(raw))
        with pytest.raises(ValueError, match="chunk.h5: cannot read dataset 'events/t'"):
            DSECEventSlicer(path).get_events(0, 30_000)
    (tmp_path / "text.h5").write_text("hello")
    with pytest.raises(ValueError, match="text.h5: not a readable HDF5"):
        DSECEventSlicer(tmp_path / "text.h5")

    # A table shifted by 1 ms either way (another clock) is caught at the chunk bounds: one
    # event after the start bound (too early), one before it (too late).
    table = compute_ms_to_idx(t)
    early = np.concatenate([[0], table[:-1]])
    late = np.concatenate([table[1:], [t.shape[0]]])
    for wrong in (early, late):
        path = write_events_h5(tmp_path / "table.h5", x, y, t, p, ms_to_idx=wrong)
        with pytest.raises(ValueError, match=r"table.h5: 'ms_to_idx'\[10\].*does not match"):
            DSECEventSlicer(path).get_events(10_000, 10_500)
    wrong = early
    path = write_events_h5(tmp_path / "dec.h5", x, y, t, p, ms_to_idx=wrong[::-1])
    with pytest.raises(ValueError, match="dec.h5: 'ms_to_idx' must be non-decreasing"):
        DSECEventSlicer(path)

    t_bad = t.copy()
    t_bad[1500], t_bad[1501] = t[1501] + 1, t[1500]
    path = write_events_h5(tmp_path / "order.h5", x, y, t_bad, p, ms_to_idx=compute_ms_to_idx(t))
    with pytest.raises(ValueError, match="order.h5.*(non-decreasing|ms_to_idx)"):
        DSECEventSlicer(path).get_events(0, 30_000)
    x_bad = x.copy()
    x_bad[10] = W
    path = write_events_h5(tmp_path / "outside.h5", x_bad, y, t, p)
    with pytest.raises(ValueError, match=r"outside.h5.*x: 1 event outside \[0, 640\)"):
        DSECEventSlicer(path).get_events(0, 30_000)
    with h5py.File(tmp_path / "len.h5", "w") as f:
        for key, n in (("p", 3), ("t", 3), ("x", 2), ("y", 3)):
            f.create_dataset(f"events/{key}", data=np.zeros(n, np.uint16))
        f.create_dataset("ms_to_idx", data=np.zeros(1, np.uint64))
    with pytest.raises(ValueError, match="len.h5: events/p, t, x, y differ in length"):
        DSECEventSlicer(tmp_path / "len.h5")


# --------------------------------------------------------------------------------------------
# rectify_map.h5


def write_rectify_map(path, rmap, name="rectify_map"):
    with h5py.File(path, "w") as f:
        f.create_dataset(name, data=rmap, **compression())
    return path


def test_rectify_map_round_trip_and_rectify_events(tmp_path):
    rng = np.random.default_rng(5)
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    rmap = np.stack([cols + 0.5 * np.sin(rows / 50.0), rows - 0.25 * np.cos(cols / 40.0)], -1)
    rmap = rmap.astype(np.float32)
    path = write_rectify_map(tmp_path / "rectify_map.h5", rmap)
    got = read_rectify_map(path)
    assert got.shape == (H, W, 2) and got.dtype == np.float32
    np.testing.assert_array_equal(got, rmap)
    x = rng.integers(0, W, 200).astype(np.uint16)
    y = rng.integers(0, H, 200).astype(np.uint16)
    xr, yr = rectify_events(x, y, got)
    for i in range(200):
        assert xr[i] == rmap[y[i], x[i], 0] and yr[i] == rmap[y[i], x[i], 1]
    with pytest.raises(ValueError, match="x: pixels outside"):
        rectify_events(np.array([W]), np.array([0]), got)
    with pytest.raises(ValueError, match="rectify_map: expected shape"):
        rectify_events(x, y, got[..., 0])

    with pytest.raises(FileNotFoundError, match="none.h5"):
        read_rectify_map(tmp_path / "none.h5")
    wrong = write_rectify_map(tmp_path / "name.h5", rmap, name="map")
    with pytest.raises(ValueError, match="name.h5: missing dataset 'rectify_map'"):
        read_rectify_map(wrong)
    small = write_rectify_map(tmp_path / "small.h5", rmap[:10])
    with pytest.raises(ValueError, match=r"small.h5: 'rectify_map' expected float \(480, 640, 2\)"):
        read_rectify_map(small)


# --------------------------------------------------------------------------------------------
# cam_to_cam.yaml


def rotation_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def cam_to_cam_doc():
    """The DSEC layout with the interlaken/thun values of REFERENCE_NOTES where known."""
    t_10 = np.eye(4)
    t_10[:3, :3] = rotation_z(0.01)
    t_10[:3, 3] = [-0.0441, 0.0005, -0.0123]
    q_12 = np.array(
        [[1, 0, 0, -713.579], [0, 1, 0, -570.935], [0, 0, 0, 1164.624], [0, 0, 1 / 0.5995, 0]]
    )
    intrinsics = {
        f"cam{i}": {
            "camera_matrix": [555.0 + i, 556.0 + i, 330.0, 230.0],
            "distortion_coeffs": [-0.0909, 0.1834, -0.0007, 0.0004],
            "distortion_model": "radtan",
            "resolution": [640, 480] if i in (0, 3) else [1440, 1080],
        }
        for i in range(4)
    }
    intrinsics["camRect0"] = {
        "camera_matrix": [569.763, 569.763, 335.100, 221.237],
        "resolution": [640, 480],
    }
    intrinsics["camRect1"] = {
        "camera_matrix": [1164.624, 1164.624, 713.579, 570.935],
        "resolution": [1440, 1080],
    }
    extrinsics = {"T_10": t_10.tolist(), "T_21": np.eye(4).tolist(), "T_32": np.eye(4).tolist()}
    for i in range(4):
        extrinsics[f"R_rect{i}"] = rotation_z(0.002 * (i + 1)).tolist()
    return {
        "intrinsics": intrinsics,
        "extrinsics": extrinsics,
        "disparity_to_depth": {"cams_03": q_12.tolist(), "cams_12": q_12.tolist()},
    }


def test_cam_to_cam_round_trip(tmp_path):
    doc = cam_to_cam_doc()
    path = tmp_path / "cam_to_cam.yaml"
    path.write_text(yaml.safe_dump(doc))
    calib = read_cam_to_cam(path)
    assert set(calib.intrinsics) == {"cam0", "cam1", "cam2", "cam3", "camRect0", "camRect1"}
    rect0 = calib.intrinsics["camRect0"]
    np.testing.assert_array_equal(rect0.K, [[569.763, 0, 335.1], [0, 569.763, 221.237], [0, 0, 1]])
    assert rect0.resolution == (640, 480) and rect0.distortion_coeffs is None
    cam0 = calib.intrinsics["cam0"]
    np.testing.assert_array_equal(cam0.distortion_coeffs, [-0.0909, 0.1834, -0.0007, 0.0004])
    assert cam0.distortion_model == "radtan" and calib.intrinsics["cam1"].resolution == (1440, 1080)
    np.testing.assert_array_equal(calib.extrinsics["T_10"], doc["extrinsics"]["T_10"])
    assert calib.extrinsics["R_rect2"].shape == (3, 3)
    np.testing.assert_allclose(calib.baseline_m("cams_12"), 0.5995)
    # Homography vs mapping one pixel by hand: back-project, rotate, project.
    u, v = 100.0, 200.0
    ray = np.linalg.solve(rect0.K, [u, v, 1.0])
    ray = np.asarray(doc["extrinsics"]["R_rect0"]).T @ ray  # camRect0 -> cam0
    ray = np.asarray(doc["extrinsics"]["T_10"])[:3, :3] @ ray  # cam0 -> cam1 (rotation)
    ray = np.asarray(doc["extrinsics"]["R_rect1"]) @ ray  # cam1 -> camRect1
    pixel = calib.intrinsics["camRect1"].K @ ray
    mapped = calib.event_to_frame_homography() @ [u, v, 1.0]
    np.testing.assert_allclose(mapped[:2] / mapped[2], pixel[:2] / pixel[2], rtol=1e-10)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d.pop("extrinsics"), "missing section 'extrinsics'"),
        (lambda d: d["extrinsics"].update(T_10=[[1, 0], [0, 1]]), r"'extrinsics.T_10' expected"),
        (lambda d: d["intrinsics"]["cam0"].pop("camera_matrix"), "'intrinsics.cam0' needs"),
        (
            lambda d: d["intrinsics"]["cam0"].update(camera_matrix=[1, 2, 3]),
            "'intrinsics.cam0.camera_matrix' expected",
        ),
        (
            lambda d: d["disparity_to_depth"].update(cams_03="x"),
            "'disparity_to_depth.cams_03' expected",
        ),
    ],
)
def test_cam_to_cam_errors(tmp_path, edit, match):
    doc = cam_to_cam_doc()
    edit(doc)
    path = tmp_path / "calib.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ValueError, match=f"calib.yaml: {match}"):
        read_cam_to_cam(path)


def test_cam_to_cam_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="absent.yaml"):
        read_cam_to_cam(tmp_path / "absent.yaml")
    (tmp_path / "broken.yaml").write_text("intrinsics: [unclosed\n")
    with pytest.raises(ValueError, match="broken.yaml: not a readable YAML"):
        read_cam_to_cam(tmp_path / "broken.yaml")
