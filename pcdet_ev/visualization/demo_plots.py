"""Demo figures: a snapshot strip over blind time, a time-coloured BEV, a BEV GIF, AP vs time.

Pure functions: each writes one file (parent folders created, an existing file overwritten) and
returns its Path. matplotlib (the `viz` extra) is used through its Agg canvas only, via
sample_plots' helpers; the GIF is drawn with Pillow's ImageDraw in palette mode (100 frames of
320 px: ~0.4 s on one core, ~1.5 s with 150k points per frame). Boxes are
[x, y, z, dx, dy, dz, heading] in the LiDAR frame; BEV views put x (forward) up and y (left) to
the left, as plot_bev does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ..evaluation.reports import LINESTYLES, MARKERS, mean_key
from ..utils.box_utils import boxes_to_corners_3d
from ..utils.calibration import Calibration
from .sample_plots import boxes7, new_figure, project_box_edges

__all__ = [
    "GT_COLOR",
    "PRED_COLOR",
    "StripPanel",
    "ap_vs_time_plot",
    "bev_plot",
    "boxes_gif",
    "curves_from_results",
    "snapshot_strip",
]

PathLike = Union[str, Path]
PRED_COLOR = "#00ff00"  # predictions: solid green (exact colour, no antialiasing)
GT_COLOR = "#ff0000"  # ground truth: dashed red
HIGHLIGHT = "ev3dod"  # ap_vs_time_plot draws methods whose name contains this in bold


@dataclass(frozen=True)
class StripPanel:
    """One row of snapshot_strip: t (elapsed fraction), image (3, H, W) in [0, 1], event_grid
    (bins, H', W') of [0, t) or None, pred_boxes (K, 7), pred_scores (K,), gt_boxes (G, 7),
    calib_K (3, 3), T_cam_lidar (4, 4) and an optional title."""

    t: float
    image: Any
    event_grid: Any = None
    pred_boxes: Any = None
    pred_scores: Any = None
    gt_boxes: Any = None
    calib_K: Any = None
    T_cam_lidar: Any = None
    title: Optional[str] = None


def _record(item: Any, allowed: Sequence[str], name: str) -> Dict[str, Any]:
    """A dict of a Mapping or dataclass-like item; unknown mapping keys raise ValueError."""
    if isinstance(item, Mapping):
        unknown = sorted(set(item) - set(allowed))
        if unknown:
            raise ValueError(f"{name}: unknown keys {unknown}, expected some of {list(allowed)}")
        return dict(item)
    return {k: getattr(item, k) for k in allowed if hasattr(item, k)}


def _boxes(boxes: Any, name: str) -> np.ndarray:
    """Boxes (G, 7 + C) or None -> (G, 7) float64."""
    return np.zeros((0, 7)) if boxes is None else boxes7(boxes, name)


def _out(path: PathLike) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


# -- snapshot strip ----------------------------------------------------------------------------
def _visible_boxes(boxes: np.ndarray, calib: Calibration, hw: Tuple[int, int]):
    """Edge segments (M, 12, 2, 2) and indices (M,) of boxes fully in front of the camera whose
    projected bounding rectangle overlaps the (H, W) image."""
    segments, front = project_box_edges(boxes, calib)
    idx = np.flatnonzero(front)
    if len(idx) == 0:
        return segments, idx
    pts = segments.reshape(len(idx), -1, 2)
    lo, hi = pts.min(axis=1), pts.max(axis=1)
    h, w = hw
    keep = (hi[:, 0] >= 0) & (lo[:, 0] < w) & (hi[:, 1] >= 0) & (lo[:, 1] < h)
    return segments[keep], idx[keep]


def _draw_projected(ax, p: Dict[str, Any], calib: Calibration, hw: Tuple[int, int]) -> None:
    from matplotlib.collections import LineCollection

    pred = _boxes(p.get("pred_boxes"), "pred_boxes")
    scores = p.get("pred_scores")
    scores = None if scores is None else np.asarray(scores, dtype=np.float64).reshape(-1)
    if scores is not None and len(scores) != len(pred):
        raise ValueError(f"pred_scores: expected ({len(pred)},), got ({len(scores)},)")
    for boxes, color, style in (
        (_boxes(p.get("gt_boxes"), "gt_boxes"), GT_COLOR, (0, (3, 2))),
        (pred, PRED_COLOR, "solid"),
    ):
        segments, idx = _visible_boxes(boxes, calib, hw)
        if len(idx) == 0:
            continue
        lines = LineCollection(segments.reshape(-1, 2, 2), colors=color, linewidths=1.2)
        lines.set_linestyle(style)
        lines.set_antialiased(False)  # keeps the exact colour (tests find boxes by colour)
        ax.add_collection(lines)
        if color != PRED_COLOR or scores is None:
            continue
        for seg, i in zip(segments, idx):
            u, v = np.clip(seg.reshape(-1, 2).min(axis=0), 0, None)
            ax.text(u, v - 1, f"{scores[i]:.2f}", color=PRED_COLOR, fontsize=6, va="bottom",
                    bbox=dict(facecolor="black", pad=0.5, linewidth=0))  # fmt: skip


def _event_image(grid: Any, hw: Tuple[int, int], mode: str) -> Tuple[np.ndarray, dict]:
    """(H', W') image of an event grid (bins, H', W') and its imshow colour arguments."""
    if grid is None:
        return np.zeros(hw), dict(cmap="bwr", vmin=-1.0, vmax=1.0)
    ev = np.asarray(grid, dtype=np.float64)
    if ev.ndim != 3:
        raise ValueError(f"event_grid: expected (bins, H, W), got shape {ev.shape}")
    if mode == "count":
        img = np.abs(ev).sum(axis=0)
        top = np.percentile(img[img > 0], 99) if (img > 0).any() else 1.0
        return img, dict(cmap="gray_r", vmin=0.0, vmax=top)
    img = ev.sum(axis=0)
    nz = np.abs(img[img != 0])
    top = np.percentile(nz, 99) if len(nz) else 1.0
    return img, dict(cmap="bwr", vmin=-top, vmax=top)  # blue negative, white 0, red positive


def snapshot_strip(
    path: PathLike,
    panels: Sequence[Union[StripPanel, Mapping[str, Any]]],
    col_width_px: int = 480,
    event_mode: str = "signed",
) -> Path:
    """Writes a PNG, one row per panel (StripPanel or dict): image (3, H, W) with projected
    pred (K, 7) green + scores and GT (G, 7) red dashed boxes | event grid (bins, H', W') of
    [0, t) (event_mode "signed": bin sum, red +/blue -; "count": |sum| greys) with the same."""
    if event_mode not in ("signed", "count"):
        raise ValueError(f"event_mode: expected 'signed' or 'count', got {event_mode!r}")
    names = [f.name for f in fields(StripPanel)]
    rows = [_record(p, names, f"panels[{i}]") for i, p in enumerate(panels)]
    if not rows:
        raise ValueError("panels: expected at least one panel")
    images = []
    for i, p in enumerate(rows):
        img = np.asarray(p.get("image"), dtype=np.float64)
        if img.ndim != 3 or img.shape[0] != 3:
            raise ValueError(f"panels[{i}].image: expected (3, H, W), got shape {img.shape}")
        images.append(np.clip(img.transpose(1, 2, 0), 0.0, 1.0))
    head_px, pad_px = 16, 4
    heights = [round(col_width_px * im.shape[0] / im.shape[1]) for im in images]
    total_w, total_h = 2 * col_width_px + pad_px, sum(heights) + len(rows) * head_px
    fig, canvas = new_figure(total_w, total_h)
    fig.patch.set_facecolor("white")
    top = total_h
    for p, img, row_h in zip(rows, images, heights):
        h, w = img.shape[:2]
        calib = Calibration(p.get("calib_K"), p.get("T_cam_lidar"), (h, w))
        ev_img, ev_kw = _event_image(p.get("event_grid"), (h, w), event_mode)
        eh, ew = ev_img.shape
        ev_calib = calib if (eh, ew) == (h, w) else calib.scaled(ew / w, eh / h)
        top -= head_px + row_h
        t = float(p["t"])
        label = p.get("title") or f"t = {t:.2f}"
        for col, (shown, kw, cal, what) in enumerate(
            [(img, {}, calib, "image"), (ev_img, ev_kw, ev_calib, f"events [0, {t:.2f})")]
        ):
            box = (col * (col_width_px + pad_px) / total_w, top / total_h,
                   col_width_px / total_w, row_h / total_h)  # fmt: skip
            ax = fig.add_axes(box)
            sh, sw = shown.shape[:2]
            ax.imshow(shown, interpolation="nearest", extent=(-0.5, sw - 0.5, sh - 0.5, -0.5),
                      **kw)  # fmt: skip
            _draw_projected(ax, p, cal, (sh, sw))
            ax.set_xlim(-0.5, sw - 0.5)
            ax.set_ylim(sh - 0.5, -0.5)
            ax.set_xticks([])
            ax.set_yticks([])
            for spine in ax.spines.values():  # a thin frame: white event pixels != background
                spine.set_color("#b0b0b0")
            fig.text(box[0] + 2 / total_w, (top + row_h + 2) / total_h, f"{label}: {what}",
                     fontsize=8, va="bottom", ha="left")  # fmt: skip
    out = _out(path)
    canvas.print_png(str(out))
    return out


# -- BEV ---------------------------------------------------------------------------------------
def _bev_lines(boxes: np.ndarray) -> np.ndarray:
    """Boxes (G, 7) -> BEV segments (G, 5, 2, 2) in display coordinates (-y, x): the 4 footprint
    edges and a heading tick from the centre to the front face."""
    if len(boxes) == 0:
        return np.zeros((0, 5, 2, 2))
    c = boxes_to_corners_3d(boxes)[:, :4, :2]  # bottom face, corners 0, 1 on the +dx face
    tick = np.stack([boxes[:, :2], c[:, :2].mean(axis=1)], axis=1)[:, None]
    seg = np.concatenate([np.stack([c, np.roll(c, -1, axis=1)], axis=2), tick], axis=1)
    return np.stack([-seg[..., 1], seg[..., 0]], axis=-1)


def _points2(points: Any) -> np.ndarray:
    if points is None:
        return np.zeros((0, 2))
    pts = np.asarray(points, dtype=np.float64)
    if pts.size == 0:
        return np.zeros((0, 2))
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points: expected (N, >= 2), got shape {pts.shape}")
    return pts[:, :2]


def _bev_range(pc_range: Optional[Sequence[float]], boxes: Sequence[np.ndarray], pts: np.ndarray):
    """(x0, x1, y0, y1) in metres: point_cloud_range (6,), else boxes (+ 3 m), else points."""
    if pc_range is not None:
        r = np.asarray(pc_range, dtype=np.float64).reshape(-1)
        if r.shape != (6,) or not (r[3] > r[0] and r[4] > r[1]):
            raise ValueError(f"point_cloud_range: expected [x0, y0, z0, x1, y1, z1], got {r}")
        return float(r[0]), float(r[3]), float(r[1]), float(r[4])
    xy = [boxes_to_corners_3d(b)[:, :4, :2].reshape(-1, 2) for b in boxes if len(b)]
    margin = 3.0
    if not xy:
        xy, margin = [pts] if len(pts) else [np.zeros((1, 2))], 1.0
    allxy = np.vstack(xy)
    lo, hi = allxy.min(axis=0) - margin, allxy.max(axis=0) + margin
    half = max(float((hi - lo).max()) / 2.0, 5.0)
    cx, cy = (lo + hi) / 2.0
    return cx - half, cx + half, cy - half, cy + half


_FRAME_KEYS = ("t", "t_us", "label", "pred_boxes", "gt_boxes", "points")


def bev_plot(
    path: PathLike,
    frames: Sequence[Mapping[str, Any]],
    points: Any = None,
    point_cloud_range: Optional[Sequence[float]] = None,
    size_px: int = 800,
    t_label: str = "elapsed time t (fraction of the frame period)",
    cmap: str = "viridis",
    title: Optional[str] = None,
) -> Path:
    """Writes a PNG: points (N, >= 2) in grey and each frame's {t, pred_boxes (K, 7) solid,
    gt_boxes (G, 7) dashed} coloured by t (colorbar), equal axes over point_cloud_range (6,)
    or the boxes."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize
    from matplotlib.lines import Line2D

    recs = [_record(f, _FRAME_KEYS, f"frames[{i}]") for i, f in enumerate(frames)]
    times = [float(r["t"]) if "t" in r else float(r.get("t_us", i)) for i, r in enumerate(recs)]
    preds = [_boxes(r.get("pred_boxes"), f"frames[{i}].pred_boxes") for i, r in enumerate(recs)]
    gts = [_boxes(r.get("gt_boxes"), f"frames[{i}].gt_boxes") for i, r in enumerate(recs)]
    pts = _points2(points)
    x0, x1, y0, y1 = _bev_range(point_cloud_range, preds + gts, pts)
    fig, canvas = new_figure(size_px, int(size_px * 0.9))
    ax = fig.add_axes((0.09, 0.08, 0.72, 0.86))
    cax = fig.add_axes((0.84, 0.08, 0.03, 0.86))
    if len(pts):
        ax.scatter(-pts[:, 1], pts[:, 0], s=0.3, c="#a0a0a0", linewidths=0, rasterized=True)
    lo, hi = (min(times), max(times)) if times else (0.0, 1.0)
    norm = Normalize(lo, hi if hi > lo else lo + 1.0)
    colors = colormaps[cmap]
    for t, pred, gt in zip(times, preds, gts):
        for boxes, style, lw in ((gt, (0, (4, 2)), 1.0), (pred, "solid", 1.4)):
            if len(boxes):
                segments = _bev_lines(boxes).reshape(-1, 2, 2)
                lines = LineCollection(segments, colors=[colors(norm(t))], linewidths=lw)
                lines.set_linestyle(style)
                ax.add_collection(lines)
    ax.plot([0], [0], marker="^", color="black", markersize=6, linestyle="none")  # the ego
    ax.set_xlim(-y1, -y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("-y [m] (left of the ego on the left)")
    ax.set_ylabel("x [m] (forward)")
    ax.grid(True, alpha=0.25)
    handles = [
        Line2D([], [], color="black", lw=1.4, label="prediction"),
        Line2D([], [], color="black", lw=1.0, ls=(0, (4, 2)), label="ground truth"),
    ]
    ax.legend(handles=handles, loc="upper right", fontsize=8)
    fig.colorbar(ScalarMappable(norm=norm, cmap=colors), cax=cax, label=t_label)
    if title:
        ax.set_title(title, fontsize=10)
    out = _out(path)
    canvas.print_png(str(out))
    return out


# -- GIF ---------------------------------------------------------------------------------------
# Palette indices of the GIF (one palette for every frame: no flicker, no quantisation cost).
_BG, _GRID, _POINT, _PRED, _GT, _TEXT, _EGO = range(7)
_PALETTE = [(16, 16, 16), (55, 55, 55), (150, 150, 150), (0, 255, 0), (255, 60, 60),
            (255, 255, 255), (0, 170, 255)]  # fmt: skip


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)  # FreeType build of Pillow >= 10.1
    except (TypeError, OSError, ImportError):
        return ImageFont.load_default()


def _dashed(draw, seg: np.ndarray, fill: int, dash: float = 4.0) -> None:
    (u0, v0), (u1, v1) = seg
    n = max(1, int(math.hypot(u1 - u0, v1 - v0) / dash))
    for k in range(0, n, 2):
        a, b = k / n, min(k + 1, n) / n
        draw.line([(u0 + a * (u1 - u0), v0 + a * (v1 - v0)),
                   (u0 + b * (u1 - u0), v0 + b * (v1 - v0))], fill=fill)  # fmt: skip


def boxes_gif(
    path: PathLike,
    frames: Sequence[Mapping[str, Any]],
    fps: float = 10.0,
    point_cloud_range: Optional[Sequence[float]] = None,
    size_px: int = 320,
    max_frames: int = 120,
) -> Path:
    """Writes an animated GIF (size_px square, one frame per entry, evenly subsampled to at most
    max_frames): BEV of each {t_us or label, pred_boxes (K, 7) green, gt_boxes (G, 7) red dashed
    or None, points (N, >= 2)} on axes fixed over all frames, titled with the time in ms."""
    from PIL import Image, ImageDraw

    if fps <= 0:
        raise ValueError(f"fps: expected > 0, got {fps}")
    recs = [_record(f, _FRAME_KEYS, f"frames[{i}]") for i, f in enumerate(frames)]
    if not recs:
        raise ValueError("frames: expected at least one frame")
    if len(recs) > max_frames:
        recs = [recs[i] for i in np.linspace(0, len(recs) - 1, max_frames).round().astype(int)]
    preds = [_boxes(r.get("pred_boxes"), "pred_boxes") for r in recs]
    gts = [_boxes(r.get("gt_boxes"), "gt_boxes") for r in recs]
    pts = [_points2(r.get("points")) for r in recs]
    x0, x1, y0, y1 = _bev_range(point_cloud_range, preds + gts, np.vstack(pts))
    s = size_px
    scale = s / max(x1 - x0, y1 - y0)  # pixels per metre, equal on both axes
    cu, cv = s / 2 + scale * (y0 + y1) / 2, s / 2 + scale * (x0 + x1) / 2

    def to_px(xy: np.ndarray) -> np.ndarray:  # (..., 2) display (-y, x) -> pixel (u, v)
        return np.stack([cu + scale * xy[..., 0], cv - scale * xy[..., 1]], axis=-1)

    base = np.full((s, s), _BG, dtype=np.uint8)
    step = 10.0 if (x1 - x0) > 30 else 5.0  # grid every step metres
    for g in np.arange(math.ceil(min(x0, y0) / step) * step, max(x1, y1), step):
        u, v = int(round(cu - scale * g)), int(round(cv - scale * g))
        if 0 <= u < s:
            base[:, u] = _GRID
        if 0 <= v < s:
            base[v, :] = _GRID
    palette = [c for rgb in _PALETTE for c in rgb]
    font = _font(12)
    grid = f"grid {step:.0f} m"
    images = []
    for k, (r, pred, gt, p) in enumerate(zip(recs, preds, gts, pts)):
        arr = base.copy()
        if len(p):
            uv = to_px(np.stack([-p[:, 1], p[:, 0]], axis=1)).astype(np.int64)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < s) & (uv[:, 1] >= 0) & (uv[:, 1] < s)
            arr[uv[ok, 1], uv[ok, 0]] = _POINT
        im = Image.fromarray(arr)  # "L", made "P" by putpalette
        im.putpalette(palette)
        draw = ImageDraw.Draw(im)
        for seg in to_px(_bev_lines(gt)).reshape(-1, 2, 2):
            _dashed(draw, seg, _GT)
        for seg in to_px(_bev_lines(pred)).reshape(-1, 2, 2):
            draw.line([tuple(seg[0]), tuple(seg[1])], fill=_PRED, width=2)
        eu, ev = to_px(np.zeros(2))
        draw.polygon([(eu, ev - 5), (eu - 4, ev + 4), (eu + 4, ev + 4)], fill=_EGO)
        if r.get("label") is not None:
            head = str(r["label"])
        elif r.get("t_us") is not None:
            head = f"t = {float(r['t_us']) / 1000.0:.1f} ms"
        else:
            head = f"frame {k}"
        labels = [((4, 4), head, _TEXT), ((4, s - 16), "pred", _PRED)]
        labels += [((40, s - 16), "GT", _GT), ((s - 60, s - 16), grid, _TEXT)]
        for xy, text, fill in labels:
            x_lo, y_lo, x_hi, y_hi = draw.textbbox(xy, text, font=font)
            draw.rectangle((x_lo - 2, y_lo - 2, x_hi + 2, y_hi + 2), fill=_BG)  # readable plate
            draw.text(xy, text, fill=fill, font=font)
        bar = int(round((s - 1) * (k + 1) / len(recs)))  # progress bar: no two frames alike
        draw.line([(0, 0), (bar, 0)], fill=_EGO, width=2)
        images.append(im)
    out = _out(path)
    images[0].save(out, format="GIF", save_all=True, append_images=images[1:], loop=0,
                   duration=max(20, int(round(1000.0 / fps))), optimize=False)  # fmt: skip
    return out


# -- AP vs time --------------------------------------------------------------------------------
def curves_from_results(
    results: Mapping[str, Mapping[str, Any]],
    level: str = "LEVEL_2",
    kind: str = "APH",
    period_ms: float = 100.0,
) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
    """{method: evaluate_blind_time result} -> {method: (times_ms (T,), class-mean values (T,))}
    for ap_vs_time_plot; a missing metric is NaN."""
    key = mean_key(level, kind)
    curves = {}
    for method, res in results.items():
        per_time = sorted((float(t), m) for t, m in res["per_time"].items())
        vals = [m.get(key) for _, m in per_time]
        curves[str(method)] = (
            np.array([t * period_ms for t, _ in per_time]),
            np.array([math.nan if v is None else float(v) for v in vals]),
        )
    return curves


def ap_vs_time_plot(
    path: PathLike,
    curves: Mapping[str, Tuple[Any, Any]],
    ylabel: str = "mAPH L2 (%)",
    scale: float = 100.0,
    highlight: str = HIGHLIGHT,
    title: Optional[str] = None,
) -> Path:
    """Writes a PNG: one line per method of {name: (times_ms (T,), values (T,))}, values times
    scale (100 for fractions, 1 for %); names containing highlight (case, '-' and '_' ignored)
    are drawn bold on top."""
    fig, canvas = new_figure(720, 480, dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    key = highlight.lower().replace("-", "").replace("_", "")
    for m, (name, (times, values)) in enumerate(curves.items()):
        xs = np.asarray(times, dtype=np.float64).reshape(-1)
        ys = np.asarray(values, dtype=np.float64).reshape(-1) * scale
        if xs.shape != ys.shape:
            raise ValueError(f"curves['{name}']: times {xs.shape} and values {ys.shape} differ")
        bold = bool(key) and key in str(name).lower().replace("-", "").replace("_", "")
        style = dict(lw=2.8, color="#d62728", zorder=5, markersize=6) if bold else dict(
            lw=1.3, color=f"C{m % 10 if m % 10 != 3 else 9}", alpha=0.85, markersize=4)  # fmt: skip
        ax.plot(xs, ys, linestyle="-" if bold else LINESTYLES[m % len(LINESTYLES)],
                marker=MARKERS[m % len(MARKERS)], label=str(name), **style)  # fmt: skip
    ax.set_xlabel("elapsed blind time since the last LiDAR frame (ms)")
    ax.set_ylabel(ylabel)
    ax.set_title(title or f"{ylabel} vs elapsed blind time", fontsize=10)
    ax.grid(True, alpha=0.3)
    if curves:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no curves", transform=ax.transAxes, ha="center", va="center")
    fig.tight_layout()
    out = _out(path)
    canvas.print_png(str(out))
    return out
