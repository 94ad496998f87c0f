"""HeightCompression: a stride-8 sparse volume -> a dense BEV map, z folded into channels."""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

from torch import nn

from ....config import values
from ....config.keys import REQUIRED, Key, read
from ....registry import MAP_TO_BEV


@MAP_TO_BEV.register
class HeightCompression(nn.Module):
    """OpenPCDet's HeightCompression: ``dense().view(B, C * D, H, W)``.

    The BEV channel of feature c at height d is ``c * D + d`` (OpenPCDet's order, which trained
    checkpoints depend on). ``NUM_BEV_FEATURES`` (model_cfg) must equal C * D; a mismatch
    raises ValueError at the first forward instead of failing later inside the BEV backbone.

    batch_dict keys:
        required: ``encoded_spconv_tensor`` (SparseConvTensor, C channels, spatial [D, H, W]).
        added: ``spatial_features`` (B, C * D, H, W), the features' dtype.
    """

    # the batch_dict keys forward reads / adds or replaces (docs/BATCH_DICT.md)
    BATCH_READS = ("encoded_spconv_tensor",)
    BATCH_WRITES = ("spatial_features",)

    CONFIG_KEYS = {
        "NUM_BEV_FEATURES": Key(
            "int >= 1",
            REQUIRED,
            "BEV channels = the 3D backbone's output channels x its output depth (e.g. 128 * 2 "
            "= 256); checked at the first forward",
        ),
    }

    def __init__(
        self,
        model_cfg: Mapping[str, Any],
        grid_size: Optional[Sequence[int]] = None,
        **kwargs: Any,
    ) -> None:
        super().__init__()
        num = read(model_cfg, self.CONFIG_KEYS, "NUM_BEV_FEATURES")
        if num is None:
            raise ValueError(
                "MAP_TO_BEV.NUM_BEV_FEATURES: required by HeightCompression (the 3D backbone's "
                "output channels x its output depth, e.g. 128 * 2 = 256)"
            )
        num = values.integer(num, "MAP_TO_BEV.NUM_BEV_FEATURES", low=1, numpy=False)
        self.model_cfg = model_cfg
        self.num_bev_features = num

    def forward(self, batch_dict: dict) -> dict:
        """batch_dict with encoded_spconv_tensor -> adds spatial_features (B, C * D, H, W)."""
        encoded = batch_dict["encoded_spconv_tensor"]
        dense = encoded.dense()
        n, c, d, h, w = dense.shape
        if c * d != self.num_bev_features:
            raise ValueError(
                f"MAP_TO_BEV.NUM_BEV_FEATURES: is {self.num_bev_features}, but the 3D backbone "
                f"gives {c} channels x depth {d} = {c * d}"
            )
        batch_dict["spatial_features"] = dense.view(n, c * d, h, w)
        return batch_dict
