"""Event encoders (EVENT_BACKBONE): event voxel grids -> stride-4 event features.

The registry contract: ``cls(model_cfg=MODEL.EVENT_BACKBONE, input_channels=NUM_BINS)``;
``forward(event_voxels)`` maps ``(N, NUM_BINS, H, W)`` float grids (any N: the Ev3DOD detector
flattens the blind times of a batch into it) to ``(N, OUT_CHANNELS, ceil(H / 4), ceil(W / 4))``;
attributes ``num_event_features`` (OUT_CHANNELS) and ``feature_stride`` (4). The event pixel
grid is the image's (docs/ARCHITECTURE.md, Conventions), so the V3D-EF head projects with the
image calibration.

- ``EventResNetFPN``: the full encoder, the ResNetFPN image encoder over the bins (the official
  Swin + FPN whose patch embedding is replaced by a 5 -> 32 conv; REFERENCE_NOTES §3).
- ``EventSmallConv``: Ev-3DOD-Small's encoder, a few strided 3x3 convolutions.
"""

from __future__ import annotations

from typing import Any, List, Mapping, Optional

import torch
from torch import nn

from ...config import values
from ...config.keys import Key, read
from ...registry import EVENT_BACKBONE
from .resnet_fpn import OUTPUT_STRIDE, ResNetFPN

__all__ = ["EventResNetFPN", "EventSmallConv", "check_event_voxels"]


def check_event_voxels(event_voxels: torch.Tensor, bins: int) -> None:
    """ValueError unless event_voxels is a float (N, bins, H, W) tensor."""
    if event_voxels.dim() != 4 or event_voxels.shape[1] != bins:
        raise ValueError(
            f"event_voxels: expected shape (N, {bins}, H, W) (NUM_BINS = {bins}), got "
            f"{tuple(event_voxels.shape)}"
        )
    if not event_voxels.is_floating_point():
        raise ValueError(f"event_voxels: expected a float tensor, got {event_voxels.dtype}")


@EVENT_BACKBONE.register
class EventResNetFPN(ResNetFPN):
    """ResNetFPN over the NUM_BINS event bins (no input normalisation: the voxel grid is already
    normalised over its non-zero cells). Keys as IMAGE_BACKBONE ResNetFPN's."""

    SECTION = "EVENT_BACKBONE"
    # forward maps a tensor to a tensor: no batch_dict keys (ResNetFPN's declarations are not
    # this class's; docs/BATCH_DICT.md: the event encoders declare nothing)
    BATCH_READS = None
    BATCH_WRITES = None
    CONFIG_KEYS = {
        k: v
        for k, v in ResNetFPN.CONFIG_KEYS.items()
        if k not in ("NORMALIZE_MEAN", "NORMALIZE_STD")
    }

    def __init__(self, *, model_cfg: Optional[Mapping[str, Any]], input_channels: int = 5) -> None:
        cfg = dict(model_cfg or {})
        cfg.update(NORMALIZE_MEAN=None, NORMALIZE_STD=None)
        super().__init__(model_cfg=cfg, input_channels=input_channels)
        self.model_cfg = model_cfg or {}
        self.num_event_features = self.num_image_features

    def forward(self, event_voxels: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        """event_voxels (N, bins, H, W) -> (N, OUT_CHANNELS, ceil(H / 4), ceil(W / 4))."""
        check_event_voxels(event_voxels, self.input_channels)
        return self.encode(event_voxels)


@EVENT_BACKBONE.register
class EventSmallConv(nn.Module):
    """Strided 3x3 Conv + BN + ReLU blocks: two stride-2 blocks (stride 4), then NUM_FILTERS[2:]
    at stride 1, then a 1x1 Conv + BN + ReLU to OUT_CHANNELS."""

    CONFIG_KEYS = {
        "NUM_FILTERS": Key(
            "list of int >= 1",
            [16, 32, 32],
            "widths of the 3x3 blocks; the first two have stride 2 (at least two entries)",
        ),
        "OUT_CHANNELS": Key("int >= 1", 32, "channels of the event features"),
    }

    def __init__(self, *, model_cfg: Optional[Mapping[str, Any]], input_channels: int = 5) -> None:
        super().__init__()
        model_cfg = model_cfg or {}
        self.model_cfg = model_cfg
        self.input_channels = int(input_channels)
        filters = values.int_list(
            read(model_cfg, self.CONFIG_KEYS, "NUM_FILTERS"),
            "EVENT_BACKBONE.NUM_FILTERS",
            min_length=1,
            low=1,
        )
        if len(filters) < 2:
            raise ValueError(
                f"EVENT_BACKBONE.NUM_FILTERS: expected at least two widths (the two stride-2 "
                f"blocks), got {filters}"
            )
        out = values.integer(
            read(model_cfg, self.CONFIG_KEYS, "OUT_CHANNELS"), "EVENT_BACKBONE.OUT_CHANNELS", low=1
        )
        layers: List[nn.Module] = []
        c_in = self.input_channels
        for i, width in enumerate(filters):
            layers += [
                nn.Conv2d(c_in, width, 3, stride=2 if i < 2 else 1, padding=1, bias=False),
                nn.BatchNorm2d(width),
                nn.ReLU(),
            ]
            c_in = width
        layers += [nn.Conv2d(c_in, out, 1, bias=False), nn.BatchNorm2d(out), nn.ReLU()]
        self.blocks = nn.Sequential(*layers)
        self.num_event_features = out
        self.feature_stride = OUTPUT_STRIDE
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, event_voxels: torch.Tensor) -> torch.Tensor:
        """event_voxels (N, bins, H, W) -> (N, OUT_CHANNELS, ceil(H / 4), ceil(W / 4))."""
        check_event_voxels(event_voxels, self.input_channels)
        return self.blocks(event_voxels)
