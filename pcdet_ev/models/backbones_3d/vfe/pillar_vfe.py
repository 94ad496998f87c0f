"""PillarVFE: a small PointNet over the points of each pillar (OpenPCDet's PillarVFE).

Per point the encoder sees its raw features, its offset from the mean of its pillar's points
(``f_cluster``) and its offset from the pillar centre (``f_center``); a stack of PFN layers
(Linear, BatchNorm, ReLU, max over the points) turns them into one vector per pillar. Parameter
names (``pfn_layers.{i}.linear`` / ``.norm``) and the feature order are OpenPCDet's, so its
checkpoints load.
"""

from __future__ import annotations

from typing import Any, List, Mapping, NamedTuple, Sequence

import torch
from torch import nn

from ....config import values
from ....config.keys import Key, read
from ....registry import VFE

__all__ = ["PFNLayer", "PillarOptions", "PillarVFE", "pillar_options"]


class PillarOptions(NamedTuple):
    """PillarVFE's keys, read and checked, and the PFN input width they give."""

    use_norm: bool
    with_distance: bool
    use_absolute_xyz: bool
    num_filters: List[int]
    in_channels: int


def pillar_options(model_cfg: Mapping[str, Any], num_point_features: int) -> PillarOptions:
    """The VFE section's PillarVFE keys (PillarVFE.CONFIG_KEYS) for points of
    num_point_features (xyz first)."""
    keys = PillarVFE.CONFIG_KEYS

    def flag(key: str) -> bool:
        return values.flag(read(model_cfg, keys, key), f"VFE.{key}")

    use_absolute_xyz, with_distance = flag("USE_ABSLOTE_XYZ"), flag("WITH_DISTANCE")
    num_filters = values.int_list(
        read(model_cfg, keys, "NUM_FILTERS"), "VFE.NUM_FILTERS", min_length=1, low=1, numpy=False
    )
    # +3 for f_cluster and +3 for f_center; the raw xyz (3 of the point features) are dropped
    # without USE_ABSLOTE_XYZ.
    in_channels = int(num_point_features) + (6 if use_absolute_xyz else 3) + int(with_distance)
    return PillarOptions(
        flag("USE_NORM"), with_distance, use_absolute_xyz, num_filters, in_channels
    )


class PFNLayer(nn.Module):
    """One PointNet layer of PillarVFE: Linear -> BatchNorm1d -> ReLU, then max over the points.

    ``out_channels`` is the width this layer contributes: a non-last layer computes
    ``out_channels // 2`` per point and appends the pillar's max, so it also returns
    ``out_channels`` (for even widths); the last layer returns only the max.
    """

    def __init__(
        self, *, in_channels: int, out_channels: int, use_norm: bool = True, last_layer: bool
    ) -> None:
        super().__init__()
        self.last_layer = bool(last_layer)
        self.use_norm = bool(use_norm)
        width = out_channels if self.last_layer else out_channels // 2
        # With a norm the bias is redundant (BN's shift replaces it), as in OpenPCDet.
        self.linear = nn.Linear(in_channels, width, bias=not self.use_norm)
        if self.use_norm:
            self.norm = nn.BatchNorm1d(width, eps=1e-3, momentum=0.01)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """(M, T, C_in) float -> (M, 1, out) if last layer, else (M, T, 2 * (out // 2))."""
        x = self.linear(inputs)
        if self.use_norm:
            # BatchNorm1d normalises dim 1: statistics over all M * T point slots (OpenPCDet).
            x = self.norm(x.permute(0, 2, 1)).permute(0, 2, 1)
        x = torch.relu(x)
        x_max = x.max(dim=1, keepdim=True)[0]
        if self.last_layer:
            return x_max
        return torch.cat([x, x_max.expand(-1, x.shape[1], -1)], dim=2)


@VFE.register
class PillarVFE(nn.Module):
    """OpenPCDet's PillarVFE (PointPillars' pillar feature net).

    Point features, in this order: ``[x, y, z, <extra>]`` raw (only ``<extra>`` when
    ``USE_ABSLOTE_XYZ`` is false), ``f_cluster`` (xyz - mean xyz of the pillar's valid points),
    ``f_center`` (xyz - the voxel centre ``coord * voxel_size + voxel_size / 2 + pc_min`` per
    axis), then ``||xyz||`` with ``WITH_DISTANCE``. Padding slots (index >= voxel_num_points)
    become all-zero feature vectors before the PFN layers, as in OpenPCDet; unlike OpenPCDet the
    raw padding values are masked first, so garbage (even NaN) in them cannot leak into the mean.
    As in OpenPCDet the zero slots still go through the PFN layers: they count in the BatchNorm
    statistics and in the max (checkpoint parity depends on this).

    batch_dict keys:
        required: ``voxels`` (M, T, C) float (C = num_point_features, xyz first),
        ``voxel_num_points`` (M,) int, ``voxel_coords`` (M, 4) [b, z, y, x] (int or float).
        added: ``pillar_features`` (M, NUM_FILTERS[-1]) float, ``voxel_features`` (the same
        tensor, for modules that read OpenPCDet's generic VFE output key).
    """

    # the batch_dict keys forward reads / adds or replaces (docs/BATCH_DICT.md)
    BATCH_READS = ("voxels", "voxel_num_points", "voxel_coords")
    BATCH_WRITES = ("voxel_features", "pillar_features")

    CONFIG_KEYS = {
        "WITH_DISTANCE": Key("bool", False, "append each point's distance ||xyz|| to the origin"),
        "USE_ABSLOTE_XYZ": Key(
            "bool",
            True,
            "keep the raw xyz as features (false: only the extra point features besides the "
            "offsets)",
            "OpenPCDet's spelling of the key",
        ),
        "USE_NORM": Key(
            "bool",
            True,
            "BatchNorm1d (eps 1e-3, momentum 0.01) after each bias-free Linear (false: Linear "
            "with bias, no norm)",
        ),
        "NUM_FILTERS": Key(
            "list of int >= 1",
            [64, 64],
            "PFN layer widths; the last is the output dim (a non-last layer computes half its "
            "width per point and appends the max)",
        ),
    }

    def __init__(
        self,
        model_cfg: Mapping[str, Any],
        num_point_features: int,
        voxel_size: Sequence[float],
        point_cloud_range: Sequence[float],
        **kwargs: Any,
    ) -> None:
        super().__init__()
        model_cfg = {} if model_cfg is None else model_cfg
        if isinstance(num_point_features, bool) or int(num_point_features) != num_point_features:
            raise ValueError(f"num_point_features: expected an int, got {num_point_features!r}")
        if num_point_features < 3:
            raise ValueError(
                f"num_point_features: expected >= 3 (x, y, z first), got {num_point_features}"
            )
        if len(voxel_size) != 3 or len(point_cloud_range) != 6:
            raise ValueError(
                f"voxel_size / point_cloud_range: expected 3 and 6 floats, got "
                f"{list(voxel_size)} and {list(point_cloud_range)}"
            )
        self.model_cfg = model_cfg
        self.num_point_features = int(num_point_features)
        opts = pillar_options(model_cfg, self.num_point_features)
        self.use_norm, self.with_distance = opts.use_norm, opts.with_distance
        self.use_absolute_xyz, self.num_filters = opts.use_absolute_xyz, opts.num_filters
        in_channels = self.in_channels = opts.in_channels
        widths = [in_channels, *self.num_filters]
        self.pfn_layers = nn.ModuleList(
            PFNLayer(
                in_channels=widths[i],
                out_channels=widths[i + 1],
                use_norm=self.use_norm,
                last_layer=i == len(self.num_filters) - 1,
            )
            for i in range(len(self.num_filters))
        )
        # Each non-last layer emits 2 * (width // 2) channels: the next layer's input.
        for i, layer in enumerate(self.pfn_layers[1:], start=1):
            expected = 2 * (self.num_filters[i - 1] // 2)
            if layer.linear.in_features != expected:
                raise ValueError(
                    f"VFE.NUM_FILTERS: width {self.num_filters[i - 1]} of a non-last layer must "
                    f"be even (it is split into per-point and max halves), got {self.num_filters}"
                )

        # Float buffers (not persistent: OpenPCDet keeps them as plain floats, so its state
        # dicts have no such keys) that follow the module's device.
        size = torch.tensor([float(v) for v in voxel_size])
        offset = size / 2 + torch.tensor([float(v) for v in point_cloud_range[:3]])
        self.register_buffer("voxel_size_xyz", size, persistent=False)
        self.register_buffer("voxel_offset_xyz", offset, persistent=False)

    def get_output_feature_dim(self) -> int:
        """Width of ``pillar_features``: NUM_FILTERS[-1]."""
        return self.num_filters[-1]

    def forward(self, batch_dict: dict) -> dict:
        """voxels (M, T, C), voxel_num_points (M,), voxel_coords (M, 4) [b, z, y, x] -> adds
        pillar_features and voxel_features, both (M, NUM_FILTERS[-1]) in voxels' dtype."""
        voxels = batch_dict["voxels"]
        num_points = batch_dict["voxel_num_points"]
        coords = batch_dict["voxel_coords"]
        if voxels.dim() != 3 or voxels.shape[2] != self.num_point_features:
            raise ValueError(
                f"voxels: expected shape (M, T, {self.num_point_features}), "
                f"got {tuple(voxels.shape)}"
            )
        if num_points.shape != voxels.shape[:1] or coords.shape != (voxels.shape[0], 4):
            raise ValueError(
                f"voxel_num_points / voxel_coords: expected shapes ({voxels.shape[0]},) and "
                f"({voxels.shape[0]}, 4) to match voxels, got {tuple(num_points.shape)} and "
                f"{tuple(coords.shape)}"
            )
        num_points = num_points.to(device=voxels.device)
        slot = torch.arange(voxels.shape[1], device=voxels.device)
        valid = (slot[None, :] < num_points[:, None])[:, :, None]  # (M, T, 1)
        # where, not a multiply: a NaN or inf in a padding slot would survive 0 * x.
        voxels = torch.where(valid, voxels, voxels.new_zeros(()))
        xyz = voxels[:, :, :3]

        # Clamped count: a voxel without points (never produced by the voxelizer) gets a zero
        # mean instead of NaN.
        count = torch.clamp_min(num_points, 1).to(voxels.dtype).view(-1, 1, 1)
        f_cluster = xyz - xyz.sum(dim=1, keepdim=True) / count
        # coords are [b, z, y, x]: reverse the last three for x, y, z.
        coords_xyz = coords[:, [3, 2, 1]].to(voxels.dtype)
        centers = coords_xyz * self.voxel_size_xyz.to(voxels.dtype)
        centers = centers + self.voxel_offset_xyz.to(voxels.dtype)
        f_center = xyz - centers[:, None, :]

        raw = voxels if self.use_absolute_xyz else voxels[:, :, 3:]
        features = [raw, f_cluster, f_center]
        if self.with_distance:
            features.append(torch.linalg.vector_norm(xyz, dim=2, keepdim=True))
        # The offsets of padding slots are not zero yet (-mean, -centre): zero whole slots.
        x = torch.cat(features, dim=2) * valid.to(voxels.dtype)
        for pfn in self.pfn_layers:
            x = pfn(x)
        # squeeze(1), not OpenPCDet's squeeze(): M = 1 must keep its (1, C) shape.
        pillar_features = x.squeeze(1)
        batch_dict["pillar_features"] = pillar_features
        batch_dict["voxel_features"] = pillar_features
        return batch_dict
