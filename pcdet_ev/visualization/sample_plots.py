"""Per-sample PNGs: the t = 0 image with events and projected GT boxes, and a BEV plot.

matplotlib (the `viz` extra) is imported lazily and only its Agg canvas is used, so nothing
touches pyplot's global state and no display is needed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Sequence, Tuple, Union

import numpy as np

from ..utils.box_utils import boxes_to_corners_3d
from ..utils.calibration import Calibration

__all__ = [
    "BOX_EDGES",
    "event_overlay",
    "plot_bev",
    "plot_image_overlay",
    "project_box_edges",
]

# The 12 edges of a box in boxes_to_corners_3d's corner order (0-3 bottom, 4-7 top).
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)
EVENT_COLORS = {1: (1.0, 0.0, 0.0), -1: (0.0, 0.0, 1.0)}  # positive red, negative blue
BOX_COLORS = ("#00ff00", "#ffff00")  # t = 0 green, blind time yellow


def new_figure(width_px: int, height_px: int, dpi: int = 100) -> Tuple[Any, Any]:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError(
            "pcdet_ev.visualization needs matplotlib: pip install 'pcdet_ev[viz]'"
        ) from err
    fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    return fig, FigureCanvasAgg(fig)


def boxes7(boxes: Any, name: str) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 7))
    if arr.ndim != 2 or arr.shape[1] < 7:
        raise ValueError(f"{name}: expected boxes (G, >= 7), got shape {arr.shape}")
    return arr[:, :7]


def project_box_edges(boxes: Any, calib: Calibration) -> Tuple[np.ndarray, np.ndarray]:
    """Boxes (G, 7 + C) in the LiDAR frame -> edge segments (M, 12, 2, 2) float64 in pixels
    ((u, v) of both ends) of the M boxes whose 8 corners are all in front of the camera, and
    the (G,) bool mask of those boxes. Boxes partly behind the camera are skipped, not clipped."""
    b = boxes7(boxes, "boxes")
    if len(b) == 0:
        return np.zeros((0, 12, 2, 2)), np.zeros(0, dtype=bool)
    corners = boxes_to_corners_3d(b)  # (G, 8, 3)
    uv, depth = calib.lidar_to_img(corners.reshape(-1, 3))
    uv = np.asarray(uv, dtype=np.float64).reshape(len(b), 8, 2)
    front = (np.asarray(depth).reshape(len(b), 8) > 1e-3).all(axis=1)
    return uv[front][:, BOX_EDGES], front


def event_overlay(image: Any, event_voxel: Optional[Any] = None, eps: float = 1e-3) -> np.ndarray:
    """Image (3, H, W) float in [0, 1] and an optional event grid (bins, H, W) -> (H, W, 3)
    float64 RGB: the image, with pixels whose bin sum is > eps red and < -eps blue (the
    polarity sign of an unnormalised voxel grid; eps hides the rounding residue of events
    that cancel)."""
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 3 or img.shape[0] != 3:
        raise ValueError(f"image: expected (3, H, W), got shape {img.shape}")
    rgb = np.clip(img.transpose(1, 2, 0), 0.0, 1.0).copy()
    if event_voxel is None:
        return rgb
    ev = np.asarray(event_voxel, dtype=np.float64)
    if ev.ndim != 3 or ev.shape[1:] != img.shape[1:]:
        raise ValueError(
            f"event_voxel: expected (bins, {img.shape[1]}, {img.shape[2]}), got {ev.shape}"
        )
    total = ev.sum(axis=0)
    rgb[total > eps] = EVENT_COLORS[1]
    rgb[total < -eps] = EVENT_COLORS[-1]
    return rgb


def plot_image_overlay(
    path: Union[str, Path],
    image: Any,
    calib: Calibration,
    boxes_seq: Sequence[Any],
    event_voxel: Optional[Any] = None,
    scale: int = 2,
    title: Optional[str] = None,
) -> Path:
    """Writes a PNG of exactly (H * scale, W * scale) pixels: image (3, H, W) with the events
    (bins, H, W) overlaid and each boxes_seq[k] (G_k, 7 + C) outlined in BOX_COLORS[k]."""
    img = event_overlay(image, event_voxel)
    h, w = img.shape[:2]
    if scale < 1:
        raise ValueError(f"scale: expected an int >= 1, got {scale}")
    fig, canvas = new_figure(w * scale, h * scale)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.imshow(img, interpolation="nearest", extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    for k, boxes in enumerate(boxes_seq):
        segments, _ = project_box_edges(boxes, calib)
        color = BOX_COLORS[k % len(BOX_COLORS)]
        for seg in segments.reshape(-1, 2, 2):
            # No antialiasing: the outline keeps its exact colour (tests find it by colour).
            ax.plot(
                seg[:, 0],
                seg[:, 1],
                color=color,
                lw=1.0,
                antialiased=False,
                snap=False,
                solid_capstyle="butt",
            )
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    if title:
        ax.text(2, 2, title, color="white", fontsize=7, va="top", ha="left")
    out = Path(path)
    canvas.print_png(str(out))
    return out


def plot_bev(
    path: Union[str, Path],
    points: Any,
    boxes_seq: Sequence[Any],
    labels: Sequence[str] = ("t = 0", "blind time"),
    size_px: int = 800,
    title: Optional[str] = None,
) -> Path:
    """Writes a (size_px, size_px) PNG: points (N, >= 2) from above (x up, y left, as seen
    from behind the ego) and each boxes_seq[k] (G_k, 7 + C) footprint in BOX_COLORS[k] with a
    heading tick."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.size == 0:
        pts = np.zeros((0, 3))
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points: expected (N, >= 2), got shape {pts.shape}")
    fig, canvas = new_figure(size_px, size_px)
    ax = fig.add_subplot(1, 1, 1)
    ax.set_facecolor("black")
    # Lateral y on the horizontal axis, flipped so +y (left of the ego) is drawn on the left.
    ax.scatter(-pts[:, 1], pts[:, 0], s=0.5, c="#b0b0b0", linewidths=0)
    extent = [pts[:, :2]] if len(pts) else []
    for k, boxes in enumerate(boxes_seq):
        b = boxes7(boxes, f"boxes_seq[{k}]")
        color = BOX_COLORS[k % len(BOX_COLORS)]
        label = labels[k] if k < len(labels) else None
        if len(b) == 0:
            continue
        corners = boxes_to_corners_3d(b)[:, :4, :2]  # bottom face, (G, 4, 2)
        extent.append(corners.reshape(-1, 2))
        for i, c in enumerate(corners):
            loop = np.vstack([c, c[:1]])
            ax.plot(-loop[:, 1], loop[:, 0], color=color, lw=1.0, label=label if i == 0 else None)
            front = c[:2].mean(axis=0)  # corners 0, 1 are the +dx face
            ax.plot([-b[i, 1], -front[1]], [b[i, 0], front[0]], color=color, lw=1.0)
    if extent:
        allxy = np.vstack(extent)
        lo, hi = allxy.min(axis=0) - 2.0, allxy.max(axis=0) + 2.0
        ax.set_xlim(-hi[1], -lo[1])
        ax.set_ylim(lo[0], hi[0])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("-y [m]")
    ax.set_ylabel("x [m]")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=7)
    if title:
        ax.set_title(title, fontsize=8)
    out = Path(path)
    canvas.print_png(str(out))
    return out
