"""Box geometry for ``[x, y, z, dx, dy, dz, heading]`` boxes (LiDAR frame, z = geometric centre,
heading counter-clockwise from +x, dx along the heading). numpy or torch in, the same kind out.

The box-local frame of a box has its origin at the box centre and its x axis along the heading;
``points_to_box_frame`` / ``points_from_box_frame`` and ``boxes_to_box_frame`` /
``boxes_from_box_frame`` move between it and the frame the boxes live in. Ev-3DOD's box-local
motion ``(dx, dy, dz, dalpha)`` of a box B0 is ``boxes_to_box_frame(B_t, B0)`` (before the box
coder's normalisation by the box size).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from .common_utils import ArrayLike, check_numpy_to_torch, limit_period, rotate_points_along_z

# Corner order of OpenPCDet: 0-3 bottom face starting at (+dx, +dy), 4-7 the top face above them.
_CORNER_SIGNS = (
    (1, 1, -1),
    (1, -1, -1),
    (-1, -1, -1),
    (-1, 1, -1),
    (1, 1, 1),
    (1, -1, 1),
    (-1, -1, 1),
    (-1, 1, 1),
)


def _check_boxes(boxes: torch.Tensor, name: str = "boxes") -> None:
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f"{name}: expected shape (N, 7 + C), got {tuple(boxes.shape)}")


def boxes_to_corners_3d(boxes3d: ArrayLike) -> ArrayLike:
    """Corners (N, 8, 3) of boxes (N, 7 + C), in OpenPCDet's corner order."""
    boxes_t, is_numpy = check_numpy_to_torch(boxes3d)
    _check_boxes(boxes_t, "boxes3d")
    template = boxes_t.new_tensor(_CORNER_SIGNS) / 2
    corners = boxes_t[:, None, 3:6] * template[None, :, :]
    corners = rotate_points_along_z(corners, boxes_t[:, 6]) + boxes_t[:, None, 0:3]
    return corners.numpy() if is_numpy else corners


def mask_boxes_outside_range_numpy(
    boxes: np.ndarray,
    limit_range: Sequence[float],
    min_num_corners: int = 1,
    use_center_to_filter: bool = True,
) -> np.ndarray:
    """(N,) bool: boxes (N, 7 + C) to KEEP, i.e. inside limit_range [x0, y0, z0, x1, y1, z1].

    OpenPCDet semantics: with use_center_to_filter the centre must lie in the closed range;
    otherwise at least `min_num_corners` BEV corners must lie in it (x, y only).
    """
    boxes = np.asarray(boxes)
    limit = np.asarray(limit_range, dtype=np.float64)
    if boxes.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    if boxes.shape[1] > 7 and not use_center_to_filter:
        boxes = boxes[:, :7]
    if use_center_to_filter:
        centers = boxes[:, 0:3]
        return np.all((centers >= limit[0:3]) & (centers <= limit[3:6]), axis=-1)
    corners = boxes_to_corners_3d(boxes)[:, :, 0:2]
    inside = np.all((corners >= limit[0:2]) & (corners <= limit[3:5]), axis=2)
    return inside.sum(axis=1) >= min_num_corners


boxes_in_range_mask = mask_boxes_outside_range_numpy


def enlarge_box3d(boxes3d: ArrayLike, extra_width: Sequence[float] = (0.0, 0.0, 0.0)) -> ArrayLike:
    """Boxes (N, 7 + C) with dx, dy, dz grown by extra_width (3,) metres (centre kept)."""
    boxes_t, is_numpy = check_numpy_to_torch(boxes3d)
    _check_boxes(boxes_t, "boxes3d")
    large = boxes_t.clone()
    large[:, 3:6] += boxes_t.new_tensor(extra_width)[None, :]
    return large.numpy() if is_numpy else large


def points_to_box_frame(points: ArrayLike, boxes: ArrayLike) -> ArrayLike:
    """Points (M, N, 3 + C) expressed in the local frame of boxes (M, 7 + C): R(-heading)(p - c)."""
    points_t, is_numpy = check_numpy_to_torch(points)
    boxes_t, _ = check_numpy_to_torch(boxes)
    _check_boxes(boxes_t)
    shifted = torch.cat(
        (points_t[:, :, 0:3] - boxes_t[:, None, 0:3].to(points_t.dtype), points_t[:, :, 3:]), dim=-1
    )
    local = rotate_points_along_z(shifted, -boxes_t[:, 6])
    return local.numpy() if is_numpy else local


def points_from_box_frame(local_points: ArrayLike, boxes: ArrayLike) -> ArrayLike:
    """Inverse of points_to_box_frame: local points (M, N, 3 + C) of boxes (M, 7 + C) -> frame."""
    local_t, is_numpy = check_numpy_to_torch(local_points)
    boxes_t, _ = check_numpy_to_torch(boxes)
    _check_boxes(boxes_t)
    rotated = rotate_points_along_z(local_t, boxes_t[:, 6])
    out = torch.cat(
        (rotated[:, :, 0:3] + boxes_t[:, None, 0:3].to(local_t.dtype), rotated[:, :, 3:]), dim=-1
    )
    return out.numpy() if is_numpy else out


def boxes_to_box_frame(boxes: ArrayLike, ref_boxes: ArrayLike) -> ArrayLike:
    """Boxes (M, 7 + C) in the local frame of ref_boxes (M, 7 + C), row by row.

    Centre -> R(-ref_heading)(c - ref_c), sizes and extra columns kept, heading -> wrapped
    heading - ref_heading in [-pi, pi).
    """
    boxes_t, is_numpy = check_numpy_to_torch(boxes)
    ref_t, _ = check_numpy_to_torch(ref_boxes)
    _check_boxes(boxes_t)
    _check_boxes(ref_t, "ref_boxes")
    local = boxes_t.clone()
    local[:, 0:3] = points_to_box_frame(boxes_t[:, None, 0:3], ref_t)[:, 0, :]
    local[:, 6] = limit_period(boxes_t[:, 6] - ref_t[:, 6], offset=0.5, period=2 * np.pi)
    return local.numpy() if is_numpy else local


def boxes_from_box_frame(local_boxes: ArrayLike, ref_boxes: ArrayLike) -> ArrayLike:
    """Inverse of boxes_to_box_frame: local boxes (M, 7 + C) of ref_boxes (M, 7 + C) -> frame.

    This is Ev-3DOD's motion update g(B0, M): centre += R(heading0) (dx, dy), z += dz,
    heading += dalpha (heading wrapped to [-pi, pi)).
    """
    local_t, is_numpy = check_numpy_to_torch(local_boxes)
    ref_t, _ = check_numpy_to_torch(ref_boxes)
    _check_boxes(local_t)
    _check_boxes(ref_t, "ref_boxes")
    out = local_t.clone()
    out[:, 0:3] = points_from_box_frame(local_t[:, None, 0:3], ref_t)[:, 0, :]
    out[:, 6] = limit_period(local_t[:, 6] + ref_t[:, 6], offset=0.5, period=2 * np.pi)
    return out.numpy() if is_numpy else out


def __getattr__(name: str):
    """OpenPCDet's ``box_utils.remove_points_in_boxes3d`` now lives in ops.points_in_boxes (utils
    sits below ops); the old name resolves on first use, so importing box_utils loads no ops."""
    if name == "remove_points_in_boxes3d":
        from ..ops.points_in_boxes import remove_points_in_boxes3d

        return remove_points_in_boxes3d
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
