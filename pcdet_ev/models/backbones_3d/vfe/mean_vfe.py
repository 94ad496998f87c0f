"""MeanVFE: the feature of a voxel is the mean of its points (OpenPCDet's MeanVFE)."""

from __future__ import annotations

from typing import Any, Mapping, Optional

import torch
from torch import nn

from ....registry import VFE


@VFE.register
class MeanVFE(nn.Module):
    """Mean of the points of each voxel; no parameters, output dim = input point dim.

    batch_dict keys:
        required: ``voxels`` (M, T, C) float, ``voxel_num_points`` (M,) int (points per voxel,
        the first ``voxel_num_points[i]`` rows of ``voxels[i]`` are valid).
        added: ``voxel_features`` (M, C), the dtype of ``voxels``.

    Only the valid rows are summed, so padding rows need not be zero (OpenPCDet sums all T rows
    and relies on the voxelizer's zero padding: the results are equal on zero-padded input). A
    voxel with 0 points gets a zero feature (the count is clamped to 1, as in OpenPCDet).
    """

    # the batch_dict keys forward reads / adds or replaces (docs/BATCH_DICT.md)
    BATCH_READS = ("voxels", "voxel_num_points")
    BATCH_WRITES = ("voxel_features",)

    # MeanVFE reads no key besides NAME (explicitly empty: any other key is an error).
    CONFIG_KEYS: dict = {}

    def __init__(
        self, model_cfg: Optional[Mapping[str, Any]], num_point_features: int, **kwargs: Any
    ) -> None:
        super().__init__()
        if isinstance(num_point_features, bool) or int(num_point_features) != num_point_features:
            raise ValueError(f"num_point_features: expected an int, got {num_point_features!r}")
        if num_point_features < 1:
            raise ValueError(f"num_point_features: expected >= 1, got {num_point_features}")
        self.model_cfg = {} if model_cfg is None else model_cfg
        self.num_point_features = int(num_point_features)

    def get_output_feature_dim(self) -> int:
        return self.num_point_features

    def forward(self, batch_dict: dict, **kwargs: Any) -> dict:
        """batch_dict with voxels (M, T, C), voxel_num_points (M,) -> adds voxel_features (M, C)."""
        voxels = batch_dict["voxels"]
        num_points = batch_dict["voxel_num_points"]
        if voxels.dim() != 3 or voxels.shape[2] != self.num_point_features:
            raise ValueError(
                f"voxels: expected shape (M, T, {self.num_point_features}), "
                f"got {tuple(voxels.shape)}"
            )
        if num_points.shape != voxels.shape[:1]:
            raise ValueError(
                f"voxel_num_points: expected shape ({voxels.shape[0]},) to match voxels, "
                f"got {tuple(num_points.shape)}"
            )
        num_points = num_points.to(device=voxels.device)
        slot = torch.arange(voxels.shape[1], device=voxels.device)
        valid = slot[None, :] < num_points[:, None]
        # where, not a multiply by the mask: a NaN in a padding row must not leak into the mean
        summed = torch.where(valid[:, :, None], voxels, voxels.new_zeros(())).sum(dim=1)
        normalizer = torch.clamp_min(num_points.view(-1, 1), 1).to(voxels.dtype)
        batch_dict["voxel_features"] = (summed / normalizer).contiguous()
        return batch_dict
