"""CenterNet / CenterPoint helpers (OpenPCDet `model_utils/centernet_utils.py` semantics).

Target side: `gaussian_radius`, `gaussian2D`, `draw_gaussian_to_heatmap` and
`assign_target_of_single_head` (one sample, one head; numpy on the CPU). Decoding side: `_topk`
and `decode_bbox_from_heatmap`. Feature-map cells: x is the column (W), y the row (H); a cell
(x, y) has flat index y * W + x.
"""

from __future__ import annotations

import functools
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from ...utils.loss_utils import transpose_and_gather_feat

__all__ = [
    "assign_target_of_single_head",
    "decode_bbox_from_heatmap",
    "draw_gaussian_to_heatmap",
    "gaussian2D",
    "gaussian_radius",
    "_topk",
]

ArrayOrTensor = Union[np.ndarray, torch.Tensor, float]

# Regression target layout: [off_x, off_y, z, log dx, log dy, log dz, cos h, sin h].
NUM_REG_CODES = 8


def gaussian_radius(
    height: ArrayOrTensor, width: ArrayOrTensor, min_overlap: float = 0.5
) -> ArrayOrTensor:
    """CornerNet's gaussian radius for box sizes in cells; numpy, torch or float, any shape.

    The minimum over CornerNet's three quadratics a r^2 - b r + c = 0 (two corners inside, both
    outside, one in one out), each root taken as (b + sqrt(b^2 - 4ac)) / 2, i.e. without
    dividing by a: the quirk CenterPoint and OpenPCDet inherit, kept so targets match.
    """
    o = float(min_overlap)
    b1 = height + width
    c1 = width * height * (1 - o) / (1 + o)
    r1 = (b1 + (b1**2 - 4 * c1) ** 0.5) / 2
    b2 = 2 * (height + width)
    c2 = (1 - o) * width * height
    r2 = (b2 + (b2**2 - 16 * c2) ** 0.5) / 2
    a3 = 4 * o
    b3 = -2 * o * (height + width)
    c3 = (o - 1) * width * height
    r3 = (b3 + (b3**2 - 4 * a3 * c3) ** 0.5) / 2
    if isinstance(r1, torch.Tensor):
        return torch.minimum(torch.minimum(r1, r2), r3)
    return np.minimum(np.minimum(r1, r2), r3)


def gaussian2D(shape: Sequence[int], sigma: float = 1.0) -> np.ndarray:
    """Unnormalised 2D gaussian of `shape` (rows, cols) centred in the array, (rows, cols)
    float64; values below float64 eps times the peak are zeroed (CenterNet)."""
    m, n = [(s - 1.0) / 2.0 for s in shape]
    y, x = np.ogrid[-m : m + 1, -n : n + 1]
    h = np.exp(-(x * x + y * y) / (2 * sigma * sigma))
    h[h < np.finfo(h.dtype).eps * h.max()] = 0
    return h


@functools.lru_cache(maxsize=64)
def _gaussian_kernel(radius: int) -> np.ndarray:
    """The (2r+1, 2r+1) float32 kernel draw_gaussian_to_heatmap stamps; cached per radius
    because targets redraw the same few radii for every box."""
    diameter = 2 * radius + 1
    kernel = gaussian2D((diameter, diameter), sigma=diameter / 6).astype(np.float32)
    kernel.flags.writeable = False
    return kernel


def draw_gaussian_to_heatmap(
    heatmap: Union[np.ndarray, torch.Tensor],
    center: Sequence[float],
    radius: int,
    k: float = 1.0,
    valid_mask: Optional[Union[np.ndarray, torch.Tensor]] = None,
) -> Union[np.ndarray, torch.Tensor]:
    """Max-draws a gaussian of `radius` cells (sigma = (2r+1)/6, peak k) into heatmap (H, W) at
    cell (int(center[0]), int(center[1])) = (x, y), in place, clipped at the borders.

    heatmap: (H, W) float numpy array or tensor; valid_mask: optional (H, W), cells outside it
    get nothing. Returns the heatmap.
    """
    radius = int(radius)
    gaussian = _gaussian_kernel(radius)
    x, y = int(center[0]), int(center[1])
    height, width = heatmap.shape[0:2]
    left, right = min(x, radius), min(width - x, radius + 1)
    top, bottom = min(y, radius), min(height - y, radius + 1)
    if min(left + right, top + bottom) <= 0:
        return heatmap
    rows, cols = slice(y - top, y + bottom), slice(x - left, x + right)
    patch = gaussian[radius - top : radius + bottom, radius - left : radius + right] * k
    if valid_mask is not None:
        mask = valid_mask[rows, cols]
        mask = mask.cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
        patch = patch * mask.astype(np.float32)
    target = heatmap[rows, cols]
    if isinstance(heatmap, torch.Tensor):
        patch_t = torch.from_numpy(np.ascontiguousarray(patch)).to(heatmap)
        torch.maximum(target, patch_t, out=target)
    else:
        np.maximum(target, patch.astype(heatmap.dtype, copy=False), out=target)
    return heatmap


def assign_target_of_single_head(
    gt_boxes: np.ndarray,
    num_classes: int,
    feature_map_size: Tuple[int, int],
    feature_map_stride: float,
    point_cloud_range: Sequence[float],
    voxel_size: Sequence[float],
    num_max_objs: int = 500,
    gaussian_overlap: float = 0.1,
    min_radius: int = 2,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """CenterPoint targets of one sample for one head (OpenPCDet semantics), numpy float32.

    gt_boxes: (N, 8 + E) [x, y, z, dx, dy, dz, heading, extras (E), label] with label the
    1-based class index within the head (extras: OpenPCDet's velocity (vx, vy), regressed as
    they are); feature_map_size: (W, H) i.e. (x, y). Returns heatmap (num_classes, H, W)
    float32, target boxes (num_max_objs, 8 + E) float32 [off_x, off_y, z, log dx, log dy,
    log dz, cos, sin, extras], inds (num_max_objs,) int64 = y * W + x and mask (num_max_objs,)
    int64. Box k fills slot k; only the first num_max_objs boxes are used and boxes with
    dx <= 0 or dy <= 0 leave their slot empty (mask 0).
    """
    size_x, size_y = int(feature_map_size[0]), int(feature_map_size[1])
    heatmap = np.zeros((num_classes, size_y, size_x), dtype=np.float32)
    n_extra = max(int(np.shape(gt_boxes)[1]) - 8, 0) if np.ndim(gt_boxes) == 2 else 0
    ret_boxes = np.zeros((num_max_objs, NUM_REG_CODES + n_extra), dtype=np.float32)
    inds = np.zeros(num_max_objs, dtype=np.int64)
    mask = np.zeros(num_max_objs, dtype=np.int64)
    boxes = np.asarray(gt_boxes, dtype=np.float32)[:num_max_objs]
    if boxes.shape[0] == 0:
        return heatmap, ret_boxes, inds, mask

    # float32 step by step, as OpenPCDet's torch code, so cell borders round the same way.
    stride = float(feature_map_stride)
    vx, vy = float(voxel_size[0]), float(voxel_size[1])
    coord_x = (boxes[:, 0] - float(point_cloud_range[0])) / vx / stride
    coord_y = (boxes[:, 1] - float(point_cloud_range[1])) / vy / stride
    # Clamped below W - 0.5 (not W - 1e-6): float32 rounding would make int() reach W.
    coord_x = np.clip(coord_x, 0, size_x - 0.5).astype(np.float32)
    coord_y = np.clip(coord_y, 0, size_y - 0.5).astype(np.float32)
    center_int_x = coord_x.astype(np.int64)
    center_int_y = coord_y.astype(np.int64)
    dx_cells = boxes[:, 3] / vx / stride
    dy_cells = boxes[:, 4] / vy / stride
    # A degenerate box (skipped below) may give a NaN radius: no warning, and 0 before int().
    with np.errstate(invalid="ignore"):
        radius = gaussian_radius(dx_cells, dy_cells, min_overlap=gaussian_overlap)
    radius = np.maximum(np.nan_to_num(radius, nan=0.0).astype(np.int64), int(min_radius))
    labels = boxes[:, -1].astype(np.int64) - 1

    valid = (dx_cells > 0) & (dy_cells > 0)
    for k in np.flatnonzero(valid):
        draw_gaussian_to_heatmap(
            heatmap[labels[k]], (center_int_x[k], center_int_y[k]), int(radius[k])
        )
    n = boxes.shape[0]
    mask[:n][valid] = 1
    inds[:n][valid] = (center_int_y * size_x + center_int_x)[valid]
    with np.errstate(divide="ignore", invalid="ignore"):
        log_dims = np.log(boxes[:, 3:6])
    codes = np.stack(
        [
            coord_x - center_int_x.astype(np.float32),
            coord_y - center_int_y.astype(np.float32),
            boxes[:, 2],
            log_dims[:, 0],
            log_dims[:, 1],
            log_dims[:, 2],
            np.cos(boxes[:, 6]),
            np.sin(boxes[:, 6]),
            *(boxes[:, 7 + e] for e in range(n_extra)),
        ],
        axis=1,
    )
    ret_boxes[:n][valid] = codes[valid]
    return heatmap, ret_boxes, inds, mask


def _topk(
    scores: torch.Tensor, K: int = 40
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Best K cells over all classes: scores (B, C, H, W) -> (score, flat cell index, class,
    y, x), each (B, K') with K' = min(K, C * min(K, H*W)); class int32 (0-based), y / x float.

    As OpenPCDet: the top K per class first, then the top K of those, so a cell can appear
    once per class.
    """
    batch, num_class, height, width = scores.shape
    k_cls = min(int(K), height * width)
    topk_scores, topk_inds = torch.topk(scores.flatten(2, 3), k_cls)  # (B, C, k_cls)
    k_all = min(int(K), num_class * k_cls)
    topk_score, topk_ind = torch.topk(topk_scores.view(batch, -1), k_all)
    topk_classes = (topk_ind // k_cls).int()
    topk_inds = topk_inds.view(batch, -1).gather(1, topk_ind)
    topk_ys = (topk_inds // width).float()
    topk_xs = (topk_inds % width).float()
    return topk_score, topk_inds, topk_classes, topk_ys, topk_xs


def decode_bbox_from_heatmap(
    heatmap: torch.Tensor,
    rot_cos: torch.Tensor,
    rot_sin: torch.Tensor,
    center: torch.Tensor,
    center_z: torch.Tensor,
    dim: torch.Tensor,
    point_cloud_range: Sequence[float],
    voxel_size: Sequence[float],
    feature_map_stride: float,
    K: int = 100,
    score_thresh: Optional[float] = None,
    post_center_limit_range: Optional[Union[Sequence[float], torch.Tensor]] = None,
    vel: Optional[torch.Tensor] = None,
) -> List[Dict[str, torch.Tensor]]:
    """Top-K boxes per sample from one head's maps, before NMS.

    heatmap: (B, C, H, W) probabilities; rot_cos, rot_sin, center_z: (B, 1, H, W); center:
    (B, 2, H, W) cell offsets; dim: (B, 3, H, W) sizes in metres (already exp'ed); vel: None
    or (B, 2, H, W), appended to the boxes as they are (OpenPCDet). Returns B dicts
    {pred_boxes (k, 7) (k, 9 with vel), pred_scores (k,), pred_labels (k,) int32 0-based within
    the head}, keeping boxes whose centre lies in post_center_limit_range [x0, y0, z0, x1, y1,
    z1] (closed) and whose score is > score_thresh.
    """
    batch_size = heatmap.shape[0]
    scores, inds, class_ids, ys, xs = _topk(heatmap, K=K)
    k = scores.shape[1]
    offsets = transpose_and_gather_feat(center, inds)
    sin_k = transpose_and_gather_feat(rot_sin, inds)
    cos_k = transpose_and_gather_feat(rot_cos, inds)
    z_k = transpose_and_gather_feat(center_z, inds)
    dim_k = transpose_and_gather_feat(dim, inds)

    angle = torch.atan2(sin_k, cos_k)
    xs = (xs.view(batch_size, k, 1) + offsets[:, :, 0:1]) * feature_map_stride
    ys = (ys.view(batch_size, k, 1) + offsets[:, :, 1:2]) * feature_map_stride
    xs = xs * float(voxel_size[0]) + float(point_cloud_range[0])
    ys = ys * float(voxel_size[1]) + float(point_cloud_range[1])
    parts = [xs, ys, z_k, dim_k, angle]
    if vel is not None:
        parts.append(transpose_and_gather_feat(vel, inds))
    boxes = torch.cat(parts, dim=-1)  # (B, k, 7) or (B, k, 9)

    keep = torch.ones(scores.shape, dtype=torch.bool, device=scores.device)
    if post_center_limit_range is not None:
        limit = torch.as_tensor(post_center_limit_range, dtype=boxes.dtype, device=boxes.device)
        keep &= (boxes[..., :3] >= limit[:3]).all(2)
        keep &= (boxes[..., :3] <= limit[3:]).all(2)
    if score_thresh is not None:
        keep &= scores > score_thresh
    return [
        {
            "pred_boxes": boxes[b, keep[b]],
            "pred_scores": scores[b, keep[b]],
            "pred_labels": class_ids[b, keep[b]],
        }
        for b in range(batch_size)
    ]
