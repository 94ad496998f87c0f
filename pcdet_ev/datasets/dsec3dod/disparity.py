"""DSEC disparity maps -> 3D points (the disparity clouds DSEC-3DOD ships as npy).

DSEC disparity (uzh-rpg/DSEC README): a uint16 PNG, disparity = value / 256, 0 = invalid, the
reference view the left (rectified) camera. The reprojection follows OpenCV's
`reprojectImageTo3D`: [X, Y, Z, W] = Q @ [u, v, d, 1] with u the column and v the row, the
point (X, Y, Z) / W in the rectified camera frame; Q is `disparity_to_depth.cams_12` (frame
cameras) or `cams_03` (event cameras) of `cam_to_cam.yaml` (`read_cam_to_cam`).
"""

from __future__ import annotations

import os
from typing import Any, Optional, Union

import numpy as np

from pcdet_ev.utils.array_utils import as_numpy, like

__all__ = ["disparity_to_points", "read_disparity_png", "DISPARITY_SCALE"]

PathLike = Union[str, os.PathLike]
DISPARITY_SCALE = 256.0


def read_disparity_png(path: PathLike) -> np.ndarray:
    """DSEC disparity PNG (uint16, value / 256, 0 invalid) -> (H, W) float32 disparity (0 invalid).

    FileNotFoundError / ValueError (not a 16-bit single-channel PNG, unreadable) name the file.
    """
    try:
        from PIL import Image
    except ImportError as err:  # pragma: no cover - Pillow ships with matplotlib
        raise ImportError("reading disparity PNGs needs Pillow: pip install pillow") from err
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: disparity PNG not found")
    try:
        with Image.open(path) as img:
            mode = img.mode
            arr = np.asarray(img)
    except (OSError, ValueError, SyntaxError) as err:
        raise ValueError(
            f"{path}: cannot read the disparity PNG (truncated or corrupt?): {err}"
        ) from None
    # Pillow opens 16-bit grey PNGs as I;16 (uint16) or I (int32 holding uint16 values).
    if arr.ndim != 2 or mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise ValueError(
            f"{path}: expected a 16-bit single-channel PNG (uint16 disparity * 256), got mode "
            f"{mode!r} shape {arr.shape}"
        )
    if arr.size and (int(arr.min()) < 0 or int(arr.max()) > 65535):
        raise ValueError(f"{path}: disparity values outside the uint16 range")
    return (arr.astype(np.float32) / np.float32(DISPARITY_SCALE)).astype(np.float32)


def _matrix4(value: Any, name: str) -> np.ndarray:
    m = np.asarray(as_numpy(value, name), dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"{name}: expected a finite (4, 4) matrix, got shape {m.shape}")
    return m


def disparity_to_points(
    disparity: Any,
    Q: Any,  # noqa: N803 - OpenCV's name of the reprojection matrix
    T_lidar_cam: Optional[Any] = None,  # noqa: N803
    max_dist: Optional[float] = None,
) -> Any:
    """disparity (H, W) float (0 / negative / non-finite = invalid), Q (4, 4), T_lidar_cam (4, 4)
    or None -> (N, 3) float32 points, one per valid pixel in row-major pixel order.

    Points are in the rectified camera frame, or in the LiDAR frame with T_lidar_cam (camera ->
    LiDAR). A pixel whose homogeneous W is 0 or whose point is not finite is dropped. max_dist
    keeps points with xy norm <= max_dist in the output frame. numpy in -> numpy out, torch in ->
    torch out (on the disparity's device).
    """
    disp = as_numpy(disparity, "disparity")
    if disp.ndim != 2:
        raise ValueError(f"disparity: expected an (H, W) array, got shape {disp.shape}")
    if disp.dtype.kind not in "iuf":
        raise ValueError(f"disparity: expected a numeric array, got dtype {disp.dtype}")
    q = _matrix4(Q, "Q")
    t_lc = None if T_lidar_cam is None else _matrix4(T_lidar_cam, "T_lidar_cam")
    if max_dist is not None and not (np.isfinite(max_dist) and max_dist > 0):
        raise ValueError(f"max_dist: expected a positive finite distance or None, got {max_dist}")
    d = disp.astype(np.float64, copy=False)
    valid = np.isfinite(d) & (d > 0)
    v, u = np.nonzero(valid)
    hom = np.stack([u.astype(np.float64), v.astype(np.float64), d[v, u], np.ones(u.shape[0])], 1)
    xyzw = hom @ q.T
    w = xyzw[:, 3:4]
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = xyzw[:, :3] / w
    keep = (w[:, 0] != 0) & np.all(np.isfinite(pts), axis=1)
    pts = pts[keep]
    if t_lc is not None:
        pts = pts @ t_lc[:3, :3].T + t_lc[:3, 3]
    if max_dist is not None:
        pts = pts[np.linalg.norm(pts[:, :2], axis=1) <= float(max_dist)]
    return like(np.ascontiguousarray(pts, dtype=np.float32), disparity)
