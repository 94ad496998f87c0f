"""PointPillarScatter: pillar features -> a dense BEV canvas (OpenPCDet's PointPillarScatter)."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
from torch import nn

from ....config import values
from ....config.keys import REQUIRED, Key, read
from ....registry import MAP_TO_BEV

__all__ = ["PointPillarScatter"]


@MAP_TO_BEV.register
class PointPillarScatter(nn.Module):
    """Writes each pillar's feature vector into a zero ``(B, C, ny, nx)`` canvas at its cell.

    ``grid_size`` is (nx, ny, nz) with nz = 1 (one pillar spans the whole height range).
    Cells without a pillar stay zero. The batch size comes from ``batch_size``, not from the
    largest batch index as in OpenPCDet, so a sample without pillars at the end of the batch
    still gets its (zero) canvas.

    batch_dict keys:
        required: ``pillar_features`` (M, NUM_BEV_FEATURES) float, ``voxel_coords`` (M, 4)
        [b, z, y, x] (int, or float as collated; z must be 0), ``batch_size`` int.
        added: ``spatial_features`` (B, NUM_BEV_FEATURES, ny, nx), pillar_features' dtype.
    """

    # the batch_dict keys forward reads / adds or replaces (docs/BATCH_DICT.md)
    BATCH_READS = ("batch_size", "pillar_features", "voxel_coords")
    BATCH_WRITES = ("spatial_features",)

    CONFIG_KEYS = {
        "NUM_BEV_FEATURES": Key(
            "int >= 1",
            REQUIRED,
            "channels of pillar_features and of the canvas (= the VFE's last NUM_FILTERS)",
        ),
    }

    def __init__(
        self, model_cfg: Mapping[str, Any], grid_size: Sequence[int], **kwargs: Any
    ) -> None:
        super().__init__()
        num = values.integer(
            read(model_cfg, self.CONFIG_KEYS, "NUM_BEV_FEATURES"),
            "MAP_TO_BEV.NUM_BEV_FEATURES",
            low=1,
            numpy=False,
            expected="an int >= 1 (the VFE's output width)",
        )
        if len(grid_size) != 3:
            raise ValueError(f"grid_size: expected 3 ints in x, y, z order, got {grid_size!r}")
        nx, ny, nz = (int(v) for v in grid_size)
        if nz != 1:
            raise ValueError(
                f"grid_size: PointPillarScatter needs one voxel in z (pillars), got grid_size "
                f"{[nx, ny, nz]} (set VOXEL_SIZE z to the full z extent of POINT_CLOUD_RANGE)"
            )
        if nx < 1 or ny < 1:
            raise ValueError(f"grid_size: expected positive sizes, got {[nx, ny, nz]}")
        self.model_cfg = model_cfg
        self.num_bev_features = num
        self.nx, self.ny, self.nz = nx, ny, nz

    def forward(self, batch_dict: dict) -> dict:
        """pillar_features (M, C), voxel_coords (M, 4), batch_size -> adds spatial_features
        (B, C, ny, nx)."""
        features = batch_dict["pillar_features"]
        coords = batch_dict["voxel_coords"]
        batch_size = int(batch_dict["batch_size"])
        if features.dim() != 2 or features.shape[1] != self.num_bev_features:
            raise ValueError(
                f"pillar_features: expected shape (M, {self.num_bev_features}) "
                f"(MAP_TO_BEV.NUM_BEV_FEATURES), got {tuple(features.shape)}"
            )
        if coords.shape != (features.shape[0], 4):
            raise ValueError(
                f"voxel_coords: expected shape ({features.shape[0]}, 4) [b, z, y, x] to match "
                f"pillar_features, got {tuple(coords.shape)}"
            )
        coords = coords.to(device=features.device).long()
        if coords.shape[0] > 0:
            low = coords.min(dim=0)[0]
            high = coords.max(dim=0)[0]
            limits = torch.tensor([batch_size, 1, self.ny, self.nx], device=coords.device)
            if bool((low < 0).any()) or bool((high >= limits).any()):
                raise ValueError(
                    f"voxel_coords: [b, z, y, x] must lie in [0, {limits.tolist()}) for "
                    f"batch_size {batch_size} and grid (nx, ny, nz) = "
                    f"{(self.nx, self.ny, self.nz)}, got min {low.tolist()} max {high.tolist()}"
                )
        cells = self.ny * self.nx
        # One flat index over all samples: b * ny * nx + y * nx + x (z is 0).
        flat = coords[:, 0] * cells + coords[:, 2] * self.nx + coords[:, 3]
        canvas = features.new_zeros(batch_size * cells, self.num_bev_features)
        # index_copy, not in-place index assignment on a view, so autograd sees one clear op;
        # the voxelizer gives each cell at most one pillar, so there are no write races.
        canvas = canvas.index_copy(0, flat, features)
        canvas = canvas.view(batch_size, self.ny, self.nx, self.num_bev_features)
        batch_dict["spatial_features"] = canvas.permute(0, 3, 1, 2).contiguous()
        return batch_dict
