"""Dynamic voxel encoders (OpenPCDet's DynMeanVFE / DynPillarVFE): voxels from the raw points
inside the model, no per-voxel point cap and no voxel cap.

Both read ``points`` (N, 1 + C) [b, x, y, z, ...] and bin them by ``floor((p - pc_min) /
voxel_size)``. DynMeanVFE keeps the points inside the grid on all three axes and gives each
non-empty voxel the mean of its points' C features; DynPillarVFE keeps those inside in x and
y (a pillar spans all z) and runs PillarVFE's PointNet on every point: features ``[x, y, z,
<extra>]`` (only ``<extra>`` without USE_ABSLOTE_XYZ), the offset from the pillar's point mean,
the offset from the pillar centre (z from the range's mid-height of the first voxel layer:
``z - (pc_min_z + voxel_z / 2)``), ``||xyz||`` with WITH_DISTANCE; each non-last PFN layer
appends the pillar's max to every point, the last one keeps only the max. Voxels come out in
ascending (b, x, y, z) key order, as OpenPCDet's ``torch.unique``; ``voxel_coords`` are
``[b, z, y, x]`` int32 (z = 0 for pillars). Unlike PillarVFE no zero padding slot enters the
BatchNorm statistics or the max (there is none).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence, Tuple

import torch
from torch import nn

from ....registry import VFE
from .pillar_vfe import PillarVFE, pillar_options

__all__ = ["DynamicMeanVFE", "DynamicPillarVFE"]


def _grid(
    voxel_size: Sequence[float], grid_size: Sequence[int], point_cloud_range: Sequence[float]
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    vs = torch.tensor([float(v) for v in voxel_size], dtype=torch.float32)
    gs = torch.tensor([int(v) for v in grid_size], dtype=torch.int64)
    lo = torch.tensor([float(v) for v in point_cloud_range[:3]], dtype=torch.float32)
    if vs.shape != (3,) or gs.shape != (3,) or lo.shape != (3,):
        raise ValueError(
            "voxel_size / grid_size / point_cloud_range: expected 3, 3 and 6 values, got "
            f"{list(voxel_size)}, {list(grid_size)}, {list(point_cloud_range)}"
        )
    return vs, gs, lo


def _point_features(num_point_features: Any) -> int:
    if isinstance(num_point_features, bool) or int(num_point_features) < 3:
        raise ValueError(
            f"num_point_features: expected an int >= 3 (x, y, z first), got {num_point_features!r}"
        )
    return int(num_point_features)


def _check_points(points: torch.Tensor, num_point_features: int) -> None:
    if points.dim() != 2 or points.shape[1] != 1 + num_point_features:
        raise ValueError(
            f"points: expected shape (N, {1 + num_point_features}) [b, x, y, z, ...], got "
            f"{tuple(points.shape)}"
        )


class _DynamicVFE(nn.Module):
    """What both dynamic VFEs share: the grid (buffers) and the binning of the points."""

    def __init__(
        self,
        num_point_features: int,
        voxel_size: Sequence[float],
        grid_size: Sequence[int],
        point_cloud_range: Sequence[float],
    ) -> None:
        super().__init__()
        self.num_point_features = _point_features(num_point_features)
        vs, gs, lo = _grid(voxel_size, grid_size, point_cloud_range)
        self.register_buffer("voxel_size_xyz", vs, persistent=False)
        self.register_buffer("pc_min_xyz", lo, persistent=False)
        self.grid_size_xyz = gs

    def _binned(self, points: torch.Tensor, axes: int) -> Tuple[torch.Tensor, torch.Tensor]:
        """points (N, 1 + C) -> (the points inside the grid on the first `axes` of x, y, z,
        their cells (N', axes) int64)."""
        _check_points(points, self.num_point_features)
        lo, vs = self.pc_min_xyz[:axes], self.voxel_size_xyz[:axes]
        cell = torch.floor((points[:, 1 : 1 + axes] - lo) / vs).long()
        gs = self.grid_size_xyz[:axes].to(cell.device)
        inside = torch.all((cell >= 0) & (cell < gs), dim=1)
        return points[inside], cell[inside]


def _scatter_mean(values: torch.Tensor, inverse: torch.Tensor, n: int) -> torch.Tensor:
    """(n, C) mean of values (N, C) per group inverse (N,) int64 in [0, n)."""
    total = values.new_zeros((n, values.shape[1])).index_add_(0, inverse, values)
    count = torch.bincount(inverse, minlength=n).clamp_min(1).to(values.dtype)
    return total / count[:, None]


def _scatter_max(values: torch.Tensor, inverse: torch.Tensor, n: int) -> torch.Tensor:
    """(n, C) max of values (N, C) per group inverse (N,) int64 (every group non-empty)."""
    out = values.new_full((n, values.shape[1]), float("-inf"))
    index = inverse[:, None].expand_as(values)
    return out.scatter_reduce(0, index, values, reduce="amax", include_self=True)


@VFE.register(name="DynMeanVFE")
class DynamicMeanVFE(_DynamicVFE):
    """Mean of the points of each non-empty voxel, binned in the model (see the module
    docstring).

    batch_dict keys:
        required: ``points`` (N, 1 + C) float [b, x, y, z, ...].
        added: ``voxel_features`` (M, C) float, ``voxel_coords`` (M, 4) int32 [b, z, y, x].
    """

    BATCH_READS = ("points",)
    BATCH_WRITES = ("voxel_features", "voxel_coords")
    CONFIG_KEYS: dict = {}

    def __init__(
        self,
        model_cfg: Mapping[str, Any],
        num_point_features: int,
        voxel_size: Sequence[float],
        grid_size: Sequence[int],
        point_cloud_range: Sequence[float],
        **kwargs: Any,
    ) -> None:
        super().__init__(num_point_features, voxel_size, grid_size, point_cloud_range)

    def get_output_feature_dim(self) -> int:
        return self.num_point_features

    def forward(self, batch_dict: dict, **kwargs: Any) -> dict:
        """points (N, 1 + C) -> adds voxel_features (M, C), voxel_coords (M, 4) [b, z, y, x]
        (the mean carries the points' gradient, where OpenPCDet's runs under no_grad)."""
        points, cell = self._binned(batch_dict["points"], 3)
        nx, ny, nz = (int(v) for v in self.grid_size_xyz)
        key = ((points[:, 0].long() * nx + cell[:, 0]) * ny + cell[:, 1]) * nz + cell[:, 2]
        unique, inverse = torch.unique(key, return_inverse=True)
        batch_dict["voxel_features"] = _scatter_mean(points[:, 1:], inverse, unique.shape[0])
        coords = torch.stack(
            [
                unique // (nx * ny * nz),
                unique % nz,
                (unique // nz) % ny,
                (unique // (ny * nz)) % nx,
            ],
            dim=1,
        )
        batch_dict["voxel_coords"] = coords.to(torch.int32)
        return batch_dict


@VFE.register(name="DynPillarVFE")
class DynamicPillarVFE(_DynamicVFE):
    """PillarVFE on pillars binned in the model (see the module docstring). Parameter names
    (``pfn_layers.{i}.linear`` / ``.norm``) are OpenPCDet's.

    batch_dict keys:
        required: ``points`` (N, 1 + C) float [b, x, y, z, ...].
        added: ``pillar_features`` and ``voxel_features`` (the same (M, NUM_FILTERS[-1])
        tensor), ``voxel_coords`` (M, 4) int32 [b, 0, y, x].
    """

    BATCH_READS = ("points",)
    BATCH_WRITES = ("voxel_features", "pillar_features", "voxel_coords")
    CONFIG_KEYS = PillarVFE.CONFIG_KEYS

    def __init__(
        self,
        model_cfg: Mapping[str, Any],
        num_point_features: int,
        voxel_size: Sequence[float],
        grid_size: Sequence[int],
        point_cloud_range: Sequence[float],
        **kwargs: Any,
    ) -> None:
        super().__init__(num_point_features, voxel_size, grid_size, point_cloud_range)
        model_cfg = {} if model_cfg is None else model_cfg
        opts = pillar_options(model_cfg, self.num_point_features)
        self.use_norm, self.with_distance = opts.use_norm, opts.with_distance
        self.use_absolute_xyz, self.num_filters = opts.use_absolute_xyz, opts.num_filters
        widths = [opts.in_channels]
        self.pfn_layers = nn.ModuleList()
        for i, width in enumerate(self.num_filters):
            last = i == len(self.num_filters) - 1
            self.pfn_layers.append(_DynamicPFNLayer(widths[-1], width, self.use_norm, last))
            widths.append(width if last else 2 * (width // 2))

    def get_output_feature_dim(self) -> int:
        return self.num_filters[-1]

    def forward(self, batch_dict: dict, **kwargs: Any) -> dict:
        """points (N, 1 + C) -> adds pillar_features / voxel_features (M, NUM_FILTERS[-1]),
        voxel_coords (M, 4) [b, 0, y, x]."""
        points, cell = self._binned(batch_dict["points"], 2)
        vs, lo = self.voxel_size_xyz, self.pc_min_xyz
        nx, ny = int(self.grid_size_xyz[0]), int(self.grid_size_xyz[1])
        key = (points[:, 0].long() * nx + cell[:, 0]) * ny + cell[:, 1]
        unique, inverse = torch.unique(key, return_inverse=True)
        m = unique.shape[0]
        xyz = points[:, 1:4]
        f_cluster = xyz - _scatter_mean(xyz, inverse, m)[inverse]
        centre_xy = cell.to(xyz.dtype) * vs[:2] + vs[:2] / 2 + lo[:2]
        f_center = torch.cat([xyz[:, :2] - centre_xy, xyz[:, 2:3] - (vs[2] / 2 + lo[2])], dim=1)
        raw = points[:, 1:] if self.use_absolute_xyz else points[:, 4:]
        parts = [raw, f_cluster, f_center]
        if self.with_distance:
            parts.append(torch.linalg.norm(xyz, dim=1, keepdim=True))
        x = torch.cat(parts, dim=1)
        for layer in self.pfn_layers:
            x = layer(x, inverse, m)
        batch_dict["pillar_features"] = x
        batch_dict["voxel_features"] = x
        zeros = torch.zeros_like(unique)
        coords = torch.stack([unique // (nx * ny), zeros, unique % ny, (unique // ny) % nx], dim=1)
        batch_dict["voxel_coords"] = coords.to(torch.int32)
        return batch_dict


class _DynamicPFNLayer(nn.Module):
    """Linear -> BatchNorm1d -> ReLU per point, then the pillar max appended (or, last, only
    the max per pillar)."""

    def __init__(self, in_channels: int, out_channels: int, use_norm: bool, last: bool) -> None:
        super().__init__()
        self.last = bool(last)
        width = out_channels if self.last else out_channels // 2
        self.linear = nn.Linear(in_channels, width, bias=not use_norm)
        self.norm = nn.BatchNorm1d(width, eps=1e-3, momentum=0.01) if use_norm else None

    def forward(self, x: torch.Tensor, inverse: torch.Tensor, m: int) -> torch.Tensor:
        """x (N, C_in) per point, inverse (N,) pillar of each point -> (N, 2 * (out // 2)) or,
        last, (m, out)."""
        x = self.linear(x)
        if self.norm is not None:
            x = self.norm(x)
        x = torch.relu(x)
        x_max = _scatter_max(x, inverse, m)
        if self.last:
            return x_max
        return torch.cat([x, x_max[inverse]], dim=1)
