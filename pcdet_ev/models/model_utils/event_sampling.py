"""Event sampling: virtual 3D event features, the event feature maps read at LiDAR points.

Points (the non-empty voxels' centroids, or RoI grid points) are projected with the sample's
``calib_K`` and ``T_cam_lidar`` into the event feature maps of T windows and sampled bilinearly
(Ev-3DOD's Sec. 3.3). The projection does not depend on the features, so ``project_to_features``
works it out once per active frame and ``sample_projected`` reuses it for every blind time;
``sample_at_points`` does both at once. ``repeat_group`` stacks a ball query over the points T
times, so that the T windows' sampled features pool in one call.
"""

from __future__ import annotations

from typing import List, NamedTuple, Sequence, Tuple

import torch
import torch.nn.functional as F

__all__ = [
    "PointProjection",
    "project_to_features",
    "repeat_group",
    "sample_at_points",
    "sample_projected",
]


def repeat_group(
    idx: torch.Tensor, empty: torch.Tensor, copies: int, num_src: int
) -> Tuple[torch.Tensor, torch.Tensor]:
    """A ball query of P queries over M sources, for `copies` stacked copies of both: copy c's
    rows index copy c's sources; the empty marker M becomes copies * M."""
    offsets = torch.arange(copies, device=idx.device, dtype=idx.dtype) * num_src
    rep = idx[None] + offsets[:, None, None]
    rep = torch.where(idx[None] == num_src, torch.full_like(rep, copies * num_src), rep)
    return rep.reshape(-1, idx.shape[1]), empty.repeat(copies)


def sample_at_points(
    xyz: torch.Tensor,
    batch: torch.Tensor,
    features: torch.Tensor,
    stride: float,
    calib_K: torch.Tensor,
    T_cam_lidar: torch.Tensor,
    image_shape: torch.Tensor,
    min_depth: float = 1e-3,
) -> torch.Tensor:
    """Bilinear samples (T, M, C) of features (B, T, C, Hf, Wf) at the projections of LiDAR
    points xyz (M, 3) of samples batch (M,) long with calib_K (B, 3, 3), T_cam_lidar (B, 4, 4),
    image_shape (B, 2) (H, W); points behind the camera or off the image get zeros (pixel
    centres at +0.5, as ``roi_grid_pool.sample_image_features``)."""
    projection = project_to_features(xyz, batch, features.shape, stride, calib_K, T_cam_lidar,
                                     image_shape, min_depth, features.dtype)  # fmt: skip
    return sample_projected(projection, features)


class PointProjection(NamedTuple):
    """Where M points fall in a feature map: per sample with points (b, rows (M_b,) long,
    grid_sample coordinates (M_b, 2), valid (M_b,) bool)."""

    num_points: int
    parts: List[Tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]]


def project_to_features(
    xyz: torch.Tensor,
    batch: torch.Tensor,
    feature_shape: Sequence[int],
    stride: float,
    calib_K: torch.Tensor,
    T_cam_lidar: torch.Tensor,
    image_shape: torch.Tensor,
    min_depth: float = 1e-3,
    dtype: torch.dtype = torch.float32,
) -> PointProjection:
    """Where ``sample_at_points`` samples points xyz (M, 3) of samples batch (M,) in feature
    maps of shape feature_shape (B, T, C, Hf, Wf), computed in dtype. It does not depend on
    the features, so the blind steps of one active frame share it."""
    hf, wf = int(feature_shape[3]), int(feature_shape[4])
    out = []
    for b in range(int(feature_shape[0])):
        rows = torch.nonzero(batch == b, as_tuple=True)[0]
        if rows.numel() == 0:
            continue
        pts = xyz[rows].detach().to(dtype)
        T = T_cam_lidar[b].to(dtype)
        cam = pts @ T[:3, :3].T + T[:3, 3]
        depth = cam[:, 2]
        uvw = cam @ calib_K[b].to(dtype).T
        safe = torch.where(depth > min_depth, depth, torch.ones_like(depth))
        u, v = uvw[:, 0] / safe, uvw[:, 1] / safe
        h, w = float(image_shape[b, 0]), float(image_shape[b, 1])
        valid = (depth > min_depth) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        grid = torch.stack((2.0 * u / (stride * wf) - 1.0, 2.0 * v / (stride * hf) - 1.0), -1)
        out.append((b, rows, torch.where(valid[:, None], grid, torch.zeros_like(grid)), valid))
    return PointProjection(int(xyz.shape[0]), out)


def sample_projected(projection: PointProjection, features: torch.Tensor) -> torch.Tensor:
    """``sample_at_points``'s samples (T, M, C) of features (B, T, C, Hf, Wf) at a
    ``project_to_features`` projection of M points."""
    num_t, channels = features.shape[1], features.shape[2]
    dtype = features.dtype

    def sample(b: int, grid: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:  # (T, M_b, C)
        grid = grid.to(dtype).view(1, -1, 1, 2).expand(num_t, -1, -1, -1)
        sampled = F.grid_sample(features[b], grid, mode="bilinear", align_corners=False)
        return sampled[..., 0].transpose(1, 2) * valid[None, :, None].to(dtype)

    parts = projection.parts
    if len(parts) == 1 and parts[0][1].numel() == projection.num_points:
        # One sample holds every point, in order (batch 1): no scatter into rows.
        return sample(parts[0][0], parts[0][2], parts[0][3]).contiguous()
    out = features.new_zeros(num_t, projection.num_points, channels)
    for b, rows, grid, valid in parts:
        out[:, rows] = sample(b, grid, valid)
    return out
