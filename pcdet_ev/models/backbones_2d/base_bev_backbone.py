"""BaseBEVBackbone: a multi-level 2D CNN on the BEV map (OpenPCDet's BaseBEVBackbone).

Level i downsamples by ``LAYER_STRIDES[i]`` and refines with ``LAYER_NUMS[i]`` 3x3 convs; each
level is brought back to a common resolution by its deblock and the results are concatenated.
Submodule names (``blocks.{i}.{j}``, ``deblocks.{i}.{j}``) and layer order are OpenPCDet's, so
its checkpoints load.
"""

from __future__ import annotations

from typing import Any, List, Mapping

import torch
from torch import nn

from ...config import values
from ...config.keys import OPTIONAL, REQUIRED, Key, read
from ...registry import BACKBONE_2D

__all__ = ["BaseBEVBackbone"]


def _bn(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=1e-3, momentum=0.01)


def _down_factor(stride: float) -> int:
    """A fractional upsample stride s < 1 means a strided conv by 1 / s (0.5 -> 2)."""
    factor = round(1.0 / stride)
    if abs(factor * stride - 1.0) > 1e-6:
        raise ValueError(
            f"BACKBONE_2D.UPSAMPLE_STRIDES: a stride below 1 must be 1 / integer, got {stride}"
        )
    return factor


@BACKBONE_2D.register
class BaseBEVBackbone(nn.Module):
    """OpenPCDet's BaseBEVBackbone.

    Level i (``blocks[i]``): ZeroPad2d(1), Conv3x3 stride ``LAYER_STRIDES[i]`` padding 0, BN,
    ReLU, then ``LAYER_NUMS[i]`` x (Conv3x3 padding 1, BN, ReLU); all convs bias-free, BN eps
    1e-3 momentum 0.01. Deblock i: for an upsample stride s >= 1 a ConvTranspose2d (kernel =
    stride = s), for s < 1 a Conv2d (kernel = stride = 1 / s), then BN, ReLU. The deblocked
    levels are concatenated along channels: ``num_bev_features = sum(NUM_UPSAMPLE_FILTERS)``.

    Differences from OpenPCDet: without UPSAMPLE_STRIDES the output is the last level's map
    (``num_bev_features = NUM_FILTERS[-1]``; OpenPCDet reports 0 and concatenates maps of
    different sizes); an extra final deblock (more upsample strides than levels) is refused
    (OpenPCDet sizes it with a channel count the concatenation does not have); list-length and
    map-size problems raise ValueError instead of failing an assert or torch.cat.

    batch_dict keys:
        required: ``spatial_features`` (B, input_channels, H, W) float, H and W divisible by the
        product of LAYER_STRIDES when levels of different strides are concatenated.
        added: ``spatial_features_2d`` (B, num_bev_features, H * u / s, W * u / s) for the
        cumulative layer stride s and upsample stride u of each level (equal over levels).
    """

    # the batch_dict keys forward reads / adds or replaces (docs/BATCH_DICT.md)
    BATCH_READS = ("spatial_features",)
    BATCH_WRITES = ("spatial_features_2d",)

    CONFIG_KEYS = {
        "LAYER_NUMS": Key(
            "list of int >= 0", REQUIRED, "extra 3x3 convs per level after its first conv"
        ),
        "LAYER_STRIDES": Key(
            "list of int >= 1",
            REQUIRED,
            "stride of each level's first conv, relative to the previous level",
        ),
        "NUM_FILTERS": Key("list of int >= 1", REQUIRED, "channels of each level"),
        "UPSAMPLE_STRIDES": Key(
            "list of number > 0",
            OPTIONAL,
            "per level, the deblock's upsampling (>= 1: ConvTranspose2d; 1/k: Conv2d with stride "
            "k)",
            "none (the output is the last level's map)",
        ),
        "NUM_UPSAMPLE_FILTERS": Key(
            "list of int >= 1",
            OPTIONAL,
            "output channels of each deblock (required with UPSAMPLE_STRIDES, same length)",
            "none",
        ),
        "USE_CONV_FOR_NO_STRIDE": Key(
            "bool",
            False,
            "an upsample stride of 1 uses a 1x1 Conv2d instead of a 1x1 ConvTranspose2d "
            "(OpenPCDet's key)",
        ),
    }

    def __init__(self, model_cfg: Mapping[str, Any], input_channels: int) -> None:
        super().__init__()
        if model_cfg is None:
            raise ValueError(
                "BACKBONE_2D: BaseBEVBackbone needs LAYER_NUMS, LAYER_STRIDES, NUM_FILTERS"
            )
        # Integral: the builder may hand over a numpy int.
        if not values.is_int(input_channels) or input_channels < 1:
            raise ValueError(f"input_channels: expected a positive int, got {input_channels!r}")
        input_channels = int(input_channels)
        self.model_cfg = model_cfg
        self.input_channels = input_channels
        # Absent (or null) lists are empty; LAYER_NUMS may hold 0 (no extra conv), the others
        # are positive; ints may be written 2.0 except in LAYER_NUMS (OpenPCDet's checks).
        layer_nums = self._list(model_cfg, "LAYER_NUMS", low=0)
        strides = self._list(model_cfg, "LAYER_STRIDES", low=1, whole_float=True)
        filters = self._list(model_cfg, "NUM_FILTERS", low=1, whole_float=True)
        up_strides = self._list(model_cfg, "UPSAMPLE_STRIDES", integer=False)
        up_filters = self._list(model_cfg, "NUM_UPSAMPLE_FILTERS", low=1, whole_float=True)
        use_conv_for_one = values.flag(
            read(model_cfg, self.CONFIG_KEYS, "USE_CONV_FOR_NO_STRIDE"),
            "BACKBONE_2D.USE_CONV_FOR_NO_STRIDE",
        )

        num_levels = len(layer_nums)
        if num_levels == 0:
            raise ValueError("BACKBONE_2D.LAYER_NUMS: required, a non-empty list of ints")
        if len(strides) != num_levels:
            raise ValueError(
                f"BACKBONE_2D.LAYER_STRIDES: expected {num_levels} values (one per LAYER_NUMS "
                f"level), got {strides}"
            )
        if len(filters) != num_levels:
            raise ValueError(
                f"BACKBONE_2D.NUM_FILTERS: expected {num_levels} values (one per LAYER_NUMS "
                f"level), got {filters}"
            )
        if len(up_strides) not in (0, num_levels):
            raise ValueError(
                f"BACKBONE_2D.UPSAMPLE_STRIDES: expected {num_levels} values (one per level) or "
                f"none, got {up_strides}"
            )
        if len(up_filters) != len(up_strides):
            raise ValueError(
                f"BACKBONE_2D.NUM_UPSAMPLE_FILTERS: expected {len(up_strides)} values (one per "
                f"UPSAMPLE_STRIDES entry), got {up_filters}"
            )
        self.layer_strides = strides
        self.upsample_strides = up_strides

        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        c_in = input_channels
        for idx in range(num_levels):
            c = filters[idx]
            # ZeroPad2d + padding-0 conv: OpenPCDet's layer indices (blocks.i.1 is the conv).
            layers: List[nn.Module] = [
                nn.ZeroPad2d(1),
                nn.Conv2d(c_in, c, kernel_size=3, stride=strides[idx], padding=0, bias=False),
                _bn(c),
                nn.ReLU(),
            ]
            for _ in range(layer_nums[idx]):
                layers += [nn.Conv2d(c, c, kernel_size=3, padding=1, bias=False), _bn(c), nn.ReLU()]
            self.blocks.append(nn.Sequential(*layers))
            c_in = c
            if up_strides:
                self.deblocks.append(
                    self._deblock(c, up_filters[idx], up_strides[idx], use_conv_for_one)
                )
        self.num_bev_features = sum(up_filters) if up_strides else filters[-1]

    @classmethod
    def _list(
        cls,
        model_cfg: Mapping[str, Any],
        key: str,
        *,
        integer: bool = True,
        low: int = 0,
        whole_float: bool = False,
    ) -> List[Any]:
        """BACKBONE_2D.<key> as a list ([] when absent or null): ints >= low, or numbers > 0."""
        value = read(model_cfg, cls.CONFIG_KEYS, key)
        path = f"BACKBONE_2D.{key}"
        if value is None:
            return []
        if not integer:
            return values.number_list(value, path, low=0, low_open=True, numpy=False)
        return values.int_list(value, path, low=low, numpy=False, whole_float=whole_float)

    @staticmethod
    def _deblock(c_in: int, c_out: int, stride: float, use_conv_for_one: bool) -> nn.Sequential:
        if stride > 1 or (stride == 1 and not use_conv_for_one):
            s = int(round(stride))
            if s != stride:
                raise ValueError(
                    f"BACKBONE_2D.UPSAMPLE_STRIDES: a stride above 1 must be an integer, "
                    f"got {stride}"
                )
            conv: nn.Module = nn.ConvTranspose2d(c_in, c_out, s, stride=s, bias=False)
        else:
            k = _down_factor(stride)
            conv = nn.Conv2d(c_in, c_out, k, stride=k, bias=False)
        return nn.Sequential(conv, _bn(c_out), nn.ReLU())

    def forward(self, batch_dict: dict) -> dict:
        """spatial_features (B, C_in, H, W) -> adds spatial_features_2d (B, num_bev_features,
        H', W'), the features' dtype."""
        x = batch_dict["spatial_features"]
        if x.dim() != 4 or x.shape[1] != self.input_channels:
            raise ValueError(
                f"spatial_features: expected shape (B, {self.input_channels}, H, W), "
                f"got {tuple(x.shape)}"
            )
        ups: List[torch.Tensor] = []
        for i, block in enumerate(self.blocks):
            x = block(x)
            ups.append(self.deblocks[i](x) if len(self.deblocks) > 0 else x)
        if len(self.deblocks) == 0:
            out = ups[-1]
        else:
            sizes = {tuple(u.shape[2:]) for u in ups}
            if len(sizes) > 1:
                raise ValueError(
                    f"spatial_features: a {tuple(batch_dict['spatial_features'].shape[2:])} map "
                    f"gives levels of sizes {[tuple(u.shape[2:]) for u in ups]} after "
                    f"UPSAMPLE_STRIDES {self.upsample_strides}, which cannot be concatenated "
                    f"(make H and W divisible by the product of LAYER_STRIDES "
                    f"{self.layer_strides})"
                )
            out = ups[0] if len(ups) == 1 else torch.cat(ups, dim=1)
        batch_dict["spatial_features_2d"] = out
        return batch_dict
