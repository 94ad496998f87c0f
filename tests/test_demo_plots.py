"""pcdet_ev.visualization.demo_plots: each figure is written, readable, and shows the boxes."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("matplotlib")
from PIL import Image  # noqa: E402

from pcdet_ev.utils.calibration import WAYMO_TO_OPENCV_AXES  # noqa: E402
from pcdet_ev.visualization.demo_plots import (  # noqa: E402
    StripPanel,
    ap_vs_time_plot,
    bev_plot,
    boxes_gif,
    curves_from_results,
    snapshot_strip,
)

H, W = 60, 80
COL = 160  # strip column width in px: 2 output px per image px
K = np.array([[50.0, 0.0, W / 2], [0.0, 50.0, H / 2], [0.0, 0.0, 1.0]])
GREEN = (0, 255, 0)
RED = (255, 0, 0)
# 12 m ahead, 3 m to the left: projects left of the image centre (u ~ 27 of 80).
LEFT_BOX = np.array([[12.0, 3.0, 0.0, 4.0, 2.0, 1.6, 0.1]])
BEHIND = np.array([[-6.0, 0.0, 0.0, 4.0, 2.0, 1.6, 0.0]])
OUTSIDE = np.array([[3.0, 40.0, 0.0, 4.0, 2.0, 1.6, 0.0]])  # in front, far out of the view


def _panel(t=0.3, pred=LEFT_BOX, scores=(0.9,), gt=LEFT_BOX + [0.5, 0, 0, 0, 0, 0, 0], ev=True):
    grid = None
    if ev is not None:
        grid = np.zeros((5, H, W), np.float32)
        if ev:
            grid[:, 10:20, 50:70] = np.random.default_rng(0).normal(size=(5, 10, 20))
    return dict(t=t, image=np.full((3, H, W), 0.4, np.float32), event_grid=grid,
                pred_boxes=pred, pred_scores=scores, gt_boxes=gt, calib_K=K,
                T_cam_lidar=WAYMO_TO_OPENCV_AXES, title=None)  # fmt: skip


def _mask(path, color, image_column=False):
    rgb = np.asarray(Image.open(path).convert("RGB"))
    if image_column:  # not the event column, whose positive events are red too
        rgb = rgb[:, :COL]
    return (rgb == np.array(color, np.uint8)).all(axis=-1)


def test_snapshot_strip_draws_pred_green_where_the_box_projects(tmp_path):
    panels = [_panel(t) for t in (0.0, 0.3, 0.6, 0.9)]
    out = snapshot_strip(tmp_path / "sub" / "strip.png", panels, col_width_px=COL)
    assert out.exists()
    with Image.open(out) as im:
        assert im.size == (2 * COL + 4, 4 * (COL * H // W + 16))
    green = _mask(out, GREEN)
    assert _mask(out, RED, image_column=True).any()  # GT dashed red
    cols = np.flatnonzero(green.any(axis=0))
    rows = np.flatnonzero(green.any(axis=1))
    row_h = COL * H // W + 16
    assert len(np.unique(rows // row_h)) == 4  # every row has the box
    left, right = cols[cols < COL], cols[cols > COL + 4] - (COL + 4)
    # Both columns: in the left half of the picture, where LEFT_BOX projects.
    for c in (left, right):
        assert len(c) and c.max() < COL / 2
    none = snapshot_strip(tmp_path / "none.png", [_panel(pred=None, scores=None)], COL)
    assert not _mask(none, GREEN).any() and _mask(none, RED, image_column=True).any()


def test_snapshot_strip_empty_inputs_and_dataclass(tmp_path):
    empty = np.zeros((0, 7))
    panels = [
        _panel(pred=empty, scores=np.zeros(0), gt=empty, ev=False),  # all-zero event grid
        _panel(pred=None, scores=None, gt=None, ev=None),  # no event grid at all
        StripPanel(**_panel(t=0.6)),
    ]
    out = snapshot_strip(tmp_path / "empty.png", panels, col_width_px=COL, event_mode="count")
    with Image.open(out) as im:
        im.verify()
    green_rows = np.flatnonzero(_mask(out, GREEN).any(axis=1))
    assert green_rows.min() >= 2 * (COL * H // W + 16)  # only the dataclass row has boxes


def test_snapshot_strip_skips_boxes_behind_or_outside_the_camera(tmp_path):
    boxes = np.vstack([BEHIND, OUTSIDE])
    panel = _panel(pred=boxes, scores=(0.5, 0.6), gt=boxes, ev=False)
    out = snapshot_strip(tmp_path / "s.png", [panel], col_width_px=COL)
    assert not _mask(out, GREEN).any() and not _mask(out, RED).any()


def test_snapshot_strip_event_grid_of_another_resolution(tmp_path):
    p = _panel()
    p["event_grid"] = np.ones((3, H // 2, W // 2), np.float32)
    out = snapshot_strip(tmp_path / "half.png", [p], col_width_px=COL)
    green = _mask(out, GREEN)
    right = np.flatnonzero(green[:, COL + 4 :].any(axis=0))
    assert len(right) and right.max() < COL / 2  # the box still lands left in the event column


def test_snapshot_strip_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown keys"):
        snapshot_strip(tmp_path / "x.png", [{**_panel(), "scores": [1.0]}])
    with pytest.raises(ValueError, match="pred_scores"):
        snapshot_strip(tmp_path / "x.png", [_panel(scores=(0.1, 0.2))])
    with pytest.raises(ValueError, match="image"):
        snapshot_strip(tmp_path / "x.png", [{**_panel(), "image": np.zeros((H, W))}])


def _moving(t):
    return np.array([[10.0 + 10.0 * t, 2.0, 0.0, 4.0, 2.0, 1.6, 0.3 * t]])


def test_bev_plot(tmp_path):
    frames = [dict(t=t, pred_boxes=_moving(t) + 0.3, gt_boxes=_moving(t)) for t in (0, 0.5, 0.9)]
    pts = np.random.default_rng(1).uniform(-20, 40, (2000, 4))
    out = bev_plot(tmp_path / "a" / "bev.png", frames, points=pts, size_px=400,
                   point_cloud_range=[-10, -20, -2, 40, 20, 4])  # fmt: skip
    with Image.open(out) as im:
        assert im.size == (400, 360)
    # Empty: no frames, no points; frames without boxes; auto range from the boxes.
    bev_plot(tmp_path / "empty.png", [], size_px=300)
    bev_plot(tmp_path / "none.png", [dict(t=0.0, pred_boxes=None, gt_boxes=np.zeros((0, 7)))])
    auto = bev_plot(tmp_path / "auto.png", frames[:1], size_px=300)
    with Image.open(auto) as im:
        im.verify()


def test_boxes_gif_frames_fixed_axes_and_speed(tmp_path):
    pts = np.random.default_rng(2).uniform(-30, 30, (20000, 3))
    frames = [dict(t_us=10_000 * k, pred_boxes=_moving(k / 99), gt_boxes=_moving(k / 99) + 0.5,
                   points=pts) for k in range(100)]  # fmt: skip
    start = time.perf_counter()
    out = boxes_gif(tmp_path / "g" / "boxes.gif", frames, fps=20)
    elapsed = time.perf_counter() - start
    assert elapsed < 10.0, f"100 GIF frames took {elapsed:.1f} s"
    with Image.open(out) as im:
        assert im.n_frames == 100 and im.size == (320, 320)
        centres = []
        for k in (0, 99):
            im.seek(k)
            green = (np.asarray(im.convert("RGB")) == GREEN).all(axis=-1)
            green[300:] = False  # the "pred" legend text
            centres.append(np.argwhere(green).mean(axis=0))
    # x forward is up: the box moves 10 m forward, so its pixel row decreases (axes fixed).
    assert centres[1][0] < centres[0][0] - 20


def test_boxes_gif_empty_labels_and_subsampling(tmp_path):
    frames = [dict(label=f"frame {k}", pred_boxes=np.zeros((0, 7)), gt_boxes=None)
              for k in range(5)]  # fmt: skip
    out = boxes_gif(tmp_path / "empty.gif", frames, fps=5, size_px=160)
    with Image.open(out) as im:
        assert im.n_frames == 5 and im.size == (160, 160)
    many = [dict(t_us=k * 1000, pred_boxes=_moving(k / 300)) for k in range(300)]
    with Image.open(boxes_gif(tmp_path / "many.gif", many, max_frames=40)) as im:
        assert im.n_frames == 40
    with pytest.raises(ValueError, match="frames"):
        boxes_gif(tmp_path / "none.gif", [])


def test_ap_vs_time_plot(tmp_path):
    ts = np.arange(10) * 10.0
    curves = {"Ev-3DOD": (ts, 0.6 - 0.01 * ts / 10), "nearest": (ts, 0.6 - 0.04 * ts / 10)}
    out = ap_vs_time_plot(tmp_path / "p" / "ap.png", curves)
    with Image.open(out) as im:
        assert im.size == (720, 480)
        rgb = np.asarray(im.convert("RGB"))
    assert (np.abs(rgb.astype(int) - (214, 39, 40)).sum(axis=-1) < 10).sum() > 200  # bold red
    ap_vs_time_plot(tmp_path / "empty.png", {})
    with pytest.raises(ValueError, match="differ"):
        ap_vs_time_plot(tmp_path / "bad.png", {"a": (ts, ts[:3])})


def test_curves_from_results():
    results = {"m": {"per_time": {0.5: {"mAPH_L2": 0.4}, 0.0: {"mAPH_L2": 0.5}, 0.9: {}}}}
    times, values = curves_from_results(results)["m"]
    np.testing.assert_allclose(times, [0.0, 50.0, 90.0])
    np.testing.assert_allclose(values[:2], [0.5, 0.4])
    assert np.isnan(values[2])
