"""tools/visualize_data.py and pcdet_ev.visualization.sample_plots on a tiny synthetic dataset."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")
from PIL import Image  # noqa: E402

from pcdet_ev.config import cfg_from_yaml_file  # noqa: E402
from pcdet_ev.datasets.synthetic.generate import GeneratorConfig  # noqa: E402
from pcdet_ev.datasets.synthetic.writer import write_dataset  # noqa: E402
from pcdet_ev.registry import DATASET  # noqa: E402
from pcdet_ev.utils.calibration import Calibration  # noqa: E402
from pcdet_ev.visualization import event_overlay, project_box_edges  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CFG = REPO / "cfgs" / "dataset_configs" / "ev_synth_dataset.yaml"
SHAPE = (60, 80)  # (H, W)
SCALE = 2
GREEN = (0, 255, 0)
YELLOW = (255, 255, 0)


def _tool():
    spec = importlib.util.spec_from_file_location(
        "visualize_data", REPO / "tools" / "visualize_data.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("viz")
    data = root / "data"
    write_dataset(
        str(data), sequences=1, frames=3, seed=0, workers=1, val=1, progress=False,
        config=GeneratorConfig(image_shape=SHAPE),
    )  # fmt: skip
    out = root / "out"
    argv = ["--cfg", str(CFG), "--data-path", str(data), "--split", "val", "--samples", "3"]
    argv += ["--out", str(out), "--blind-time", "0.5", "--scale", str(SCALE)]
    written = _tool().main(argv)
    return data, out, written


def _reference_sample(data: Path, index: int = 0) -> dict:
    cfg = cfg_from_yaml_file(CFG)
    cfg.DATA_SPLIT = {"train": "val", "test": "val"}
    cfg.BLIND_TIMES = {"train": [0.0, 0.5], "test": [0.0, 0.5]}
    cfg.EVENTS.NORMALIZE = False
    ds = DATASET.build(cfg, class_names=cfg.CLASS_NAMES, training=False, root_path=data)
    return ds.get_raw_sample(index, ds.sample_rng(index))


def _ref_corners(box) -> list:
    x, y, z, dx, dy, dz, yaw = (float(v) for v in box[:7])
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for sz in (-1, 1):
        for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            lx, ly, lz = sx * dx / 2, sy * dy / 2, sz * dz / 2
            out.append((x + c * lx - s * ly, y + s * lx + c * ly, z + lz))
    return out


def _ref_project(calib: Calibration, p) -> tuple:
    cam = [sum(calib.T_cam_lidar[r][k] * p[k] for k in range(3)) + calib.T_cam_lidar[r][3]
           for r in range(3)]  # fmt: skip
    u = (calib.K[0][0] * cam[0] + calib.K[0][1] * cam[1] + calib.K[0][2] * cam[2]) / cam[2]
    v = (calib.K[1][1] * cam[1] + calib.K[1][2] * cam[2]) / cam[2]
    return u, v, cam[2]


EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4)]
EDGES += [(0, 4), (1, 5), (2, 6), (3, 7)]


def _ref_segments(boxes, calib) -> list:
    """Plain-Python reference: the pixel edges of boxes with all 8 corners in front."""
    segs = []
    for box in boxes:
        proj = [_ref_project(calib, p) for p in _ref_corners(box)]
        if all(d > 1e-3 for _, _, d in proj):
            segs.append([((proj[a][0], proj[a][1]), (proj[b][0], proj[b][1])) for a, b in EDGES])
    return segs


def _dist_to_segment(p, a, b) -> float:
    ax, ay = a
    bx, by = b
    vx, vy = bx - ax, by - ay
    den = vx * vx + vy * vy
    t = 0.0 if den == 0 else max(0.0, min(1.0, ((p[0] - ax) * vx + (p[1] - ay) * vy) / den))
    return math.hypot(p[0] - ax - t * vx, p[1] - ay - t * vy)


def _mask(rgb: np.ndarray, color) -> np.ndarray:
    return np.all(rgb == np.array(color, np.uint8), axis=-1)


def _to_src(rows, cols) -> list:
    """Output pixel centres -> source-image pixel coordinates (u, v)."""
    return [((c + 0.5) / SCALE - 0.5, (r + 0.5) / SCALE - 0.5) for r, c in zip(rows, cols)]


def test_writes_two_valid_pngs_per_sample(run):
    _, out, written = run
    # 3 frames, the last dropped (DROP_LAST_FRAME): 2 samples, fewer than --samples 3.
    assert len(written) == 4
    pngs = [p.name for p in out.iterdir() if p.name != ".pcdet_ev-visualize_data"]  # the marker
    assert sorted(pngs) == sorted(p.name for p in written)
    h, w = SHAPE
    for path in written:
        with Image.open(path) as img:
            assert img.format == "PNG"
            size = img.size
            arr = np.asarray(img.convert("RGB"))
        if path.name.endswith("_image.png"):
            assert size == (w * SCALE, h * SCALE)
        else:
            assert path.name.endswith("_bev.png") and size == (800, 800)
        assert arr.std() > 5  # not a blank canvas


def test_box_outlines_match_reference_projection(run):
    data, out, _ = run
    sample = _reference_sample(data)
    calib = sample["calib"]
    image_path = out / f"{sample['frame_id']}_image.png"
    rgb = np.asarray(Image.open(image_path).convert("RGB"))
    green, yellow = _mask(rgb, GREEN), _mask(rgb, YELLOW)
    assert green.any() and yellow.any()

    segs0 = _ref_segments(sample["gt_boxes"], calib)
    segs_t = _ref_segments(sample["gt_boxes_seq"][1], calib)
    assert segs0, "the fixture should have a box in front of the camera"
    # Every green pixel lies on a reference edge of a t = 0 box (within a line's width).
    flat0 = [s for box in segs0 for s in box]
    rows, cols = np.nonzero(green)
    for p in _to_src(rows, cols):
        assert min(_dist_to_segment(p, a, b) for a, b in flat0) < 1.0
    flat_t = [s for box in segs_t for s in box]
    rows, cols = np.nonzero(yellow)
    for p in _to_src(rows[::7], cols[::7]):
        assert min(_dist_to_segment(p, a, b) for a, b in flat_t) < 1.0

    # Conversely the visible parts of every t = 0 edge are drawn (green, or yellow on top).
    drawn = green | yellow
    drawn_rc = np.argwhere(drawn)
    h, w = SHAPE
    checked = 0
    for a, b in flat0:
        for f in np.linspace(0.1, 0.9, 5):
            u, v = a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])
            if not (1 <= u <= w - 2 and 12 / SCALE <= v <= h - 2):  # off-image or under title
                continue
            r, c = (v + 0.5) * SCALE - 0.5, (u + 0.5) * SCALE - 0.5
            assert np.min(np.hypot(drawn_rc[:, 0] - r, drawn_rc[:, 1] - c)) <= 2.0
            checked += 1
    assert checked > 10


def test_events_overlaid_with_polarity_colours(run):
    data, out, _ = run
    sample = _reference_sample(data)
    total = sample["event_voxels"][1].sum(axis=0)  # events of [0, 0.5), unnormalised
    assert (total > 0).any() and (total < 0).any()
    rgb = np.asarray(Image.open(out / f"{sample['frame_id']}_image.png").convert("RGB"))
    src = rgb[SCALE // 2 :: SCALE, SCALE // 2 :: SCALE]  # one output pixel per source pixel
    lines = _mask(src, GREEN) | _mask(src, YELLOW)
    title = np.zeros_like(lines)
    title[: 14 // SCALE] = True
    free = ~(lines | title)
    # Events that cancel leave a float residue: the tool's threshold is 1e-3 events.
    assert np.all(_mask(src, (255, 0, 0))[(total > 2e-3) & free])
    assert np.all(_mask(src, (0, 0, 255))[(total < -2e-3) & free])
    quiet = (np.abs(total) < 5e-4) & free
    grey = sample["images"].transpose(1, 2, 0)[quiet]
    np.testing.assert_allclose(src[quiet] / 255.0, grey, atol=1 / 255 + 1e-6)


def test_project_box_edges_skips_boxes_behind_the_camera():
    calib = Calibration(np.array([[50.0, 0, 40], [0, 50, 30], [0, 0, 1]]), np.eye(4), (60, 80))
    # The identity T_cam_lidar makes camera z = LiDAR z: box 0 in front, box 1 straddles z = 0.
    boxes = np.array([[0.0, 0.0, 10.0, 1, 1, 1, 0.3], [0.0, 0.0, 0.2, 1, 1, 1, 0.0]])
    segs, front = project_box_edges(boxes, calib)
    assert front.tolist() == [True, False] and segs.shape == (1, 12, 2, 2)
    ref = _ref_segments(boxes, calib)
    np.testing.assert_allclose(segs[0], np.array(ref[0]), atol=1e-9)
    segs, front = project_box_edges(np.zeros((0, 7)), calib)
    assert segs.shape == (0, 12, 2, 2) and front.shape == (0,)
    with pytest.raises(ValueError, match="boxes"):
        project_box_edges(np.zeros((2, 5)), calib)


def test_event_overlay_colours_and_shape_errors():
    image = np.full((3, 2, 3), 0.5, np.float32)
    grid = np.zeros((2, 2, 3), np.float32)
    grid[0, 0, 0], grid[1, 1, 2] = 0.7, -0.2
    grid[0, 0, 1], grid[1, 0, 1] = 0.5, -0.5  # cancels out: no event colour
    rgb = event_overlay(image, grid)
    assert rgb.shape == (2, 3, 3)
    assert rgb[0, 0].tolist() == [1, 0, 0] and rgb[1, 2].tolist() == [0, 0, 1]
    assert rgb[0, 1].tolist() == [0.5, 0.5, 0.5]
    with pytest.raises(ValueError, match="event_voxel"):
        event_overlay(image, np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="image"):
        event_overlay(np.zeros((2, 3)))


def test_bad_blind_time_exits_with_message(run, tmp_path):
    data, _, _ = run
    argv = ["--cfg", str(CFG), "--data-path", str(data), "--out", str(tmp_path)]
    with pytest.raises(ValueError, match="not a label time"):
        _tool().main(argv + ["--blind-time", "0.55"])
    with pytest.raises(ValueError, match="blind-time"):
        _tool().main(argv + ["--blind-time", "1.5"])
