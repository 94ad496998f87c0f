"""ResNetFPN: a small configurable ResNet + FPN that gives one stride-4 image feature map.

The official Ev-3DOD image branch (Swin + FPN, 128 channels, then a 1x1 conv to 32 at stride
4) is replaced by a ResNet of BasicBlocks: the RoI head only samples the stride-4 map, so the
FPN here builds that level alone (top-down sum over all stages, one 3x3 output conv) and the
same 1x1 Conv + BN + ReLU reduce gives OUT_CHANNELS. Randomly initialised unless PRETRAINED
names a local state dict of this module (nothing is downloaded).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, List, Mapping, Optional

import torch
import torch.nn.functional as F
from torch import nn

from ...config import values
from ...config.keys import OPTIONAL, Key, read, render_value
from ...config.loader import ROOT_DIR
from ...registry import IMAGE_BACKBONE

__all__ = ["BasicBlock", "ResNetFPN"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
OUTPUT_STRIDE = 4
MAX_STAGES = 4  # strides 4, 8, 16, 32


def _bn(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels)


def _conv3x3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    # padding 1: an odd size halves to ceil(size / 2), so any H, W works (no /32 constraint).
    return nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """ResNet BasicBlock: two 3x3 conv + BN, identity (or 1x1 conv + BN) shortcut, ReLU."""

    def __init__(self, *, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = _conv3x3(in_channels, out_channels, stride)
        self.bn1 = _bn(out_channels)
        self.conv2 = _conv3x3(out_channels, out_channels)
        self.bn2 = _bn(out_channels)
        self.downsample: Optional[nn.Sequential] = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                _bn(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C_in, H, W) -> (B, C_out, ceil(H / stride), ceil(W / stride))."""
        identity = x if self.downsample is None else self.downsample(x)
        out = torch.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return torch.relu(out + identity)


def _float_list(value: Any, path: str, length: int) -> Optional[List[float]]:
    """NORMALIZE_MEAN / NORMALIZE_STD: null, or one number per input channel."""
    if value is None:
        return None
    expected = f"{length} numbers (one per input channel) or null"
    return values.number_list(value, path, length=length, numpy=False, expected=expected)


def resolve_pretrained_path(path: str) -> Path:
    """An absolute path as is; a relative one against the repository root (never the working
    directory: docs/ARCHITECTURE.md, Conventions)."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else ROOT_DIR / p


@IMAGE_BACKBONE.register
class ResNetFPN(nn.Module):
    """ResNet (BasicBlocks) + FPN -> one stride-4 map with OUT_CHANNELS channels.

    Layout: ``stem`` (two 3x3 stride-2 conv + BN + ReLU: stride 4), ``stages[i]`` (LAYER_NUMS[i]
    BasicBlocks of width NUM_FILTERS[i]; stage 0 keeps stride 4, each later one halves: strides
    4, 8, 16, 32 for up to 4 stages), ``lateral_convs[i]`` (1x1 conv to FPN_CHANNELS),
    ``fpn_conv`` (3x3 on the stride-4 sum), ``reduce`` (1x1 conv + BN + ReLU to OUT_CHANNELS).
    The top-down path upsamples (nearest) to each finer stage's exact size, so H and W need not
    be divisible by 32: the output is (ceil(H / 4), ceil(W / 4)). Images are normalised inside
    (``(x - NORMALIZE_MEAN) / NORMALIZE_STD``), so the input is RGB in [0, 1].

    batch_dict keys:
        required: ``images`` (B, input_channels, H, W) float.
        added: ``image_features`` (B, OUT_CHANNELS, ceil(H / 4), ceil(W / 4)), the images'
        dtype; ``image_features_stride`` 4.

    Attributes: ``num_image_features`` (= OUT_CHANNELS), ``feature_stride`` (4).
    """

    # the batch_dict keys forward reads / adds or replaces (docs/BATCH_DICT.md)
    BATCH_READS = ("images",)
    BATCH_WRITES = ("image_features", "image_features_stride")

    SECTION = "IMAGE_BACKBONE"  # the MODEL section named in config errors
    CONFIG_KEYS = {
        "STEM_CHANNELS": Key("int >= 1", 16, "width of the stride-4 stem (two 3x3 stride-2 convs)"),
        "LAYER_NUMS": Key(
            "list of int >= 1",
            [1, 1, 1, 1],
            "BasicBlocks per stage; 1 to 4 stages at strides 4, 8, 16, 32",
        ),
        "NUM_FILTERS": Key(
            "list of int >= 1",
            [16, 32, 64, 128],
            "width of each stage (same length as LAYER_NUMS)",
        ),
        "FPN_CHANNELS": Key("int >= 1", 32, "width of the FPN lateral convs and its output conv"),
        "OUT_CHANNELS": Key(
            "int >= 1",
            32,
            "channels of image_features (the official 1x1 reduce conv's 128 -> 32)",
        ),
        "NORMALIZE_MEAN": Key(
            "list of float or null",
            OPTIONAL,
            "subtracted from images in [0, 1]; null: no normalisation",
            f"ImageNet {render_value(IMAGENET_MEAN)} for 3 input channels, else null",
        ),
        "NORMALIZE_STD": Key(
            "list of float > 0 or null",
            OPTIONAL,
            "divides after the mean; null: 1",
            f"ImageNet {render_value(IMAGENET_STD)} for 3 input channels, else null",
        ),
        "PRETRAINED": Key(
            "str or null",
            None,
            "a local state dict (torch.save of this module's state_dict()), absolute or "
            "relative to the repo root; keys must match exactly",
        ),
    }

    def __init__(self, *, model_cfg: Optional[Mapping[str, Any]], input_channels: int = 3) -> None:
        super().__init__()
        model_cfg = {} if model_cfg is None else model_cfg
        # Integral: the builder may hand over a numpy int.
        if not values.is_int(input_channels) or input_channels < 1:
            raise ValueError(f"input_channels: expected a positive int, got {input_channels!r}")
        input_channels = int(input_channels)
        self.model_cfg = model_cfg
        self.input_channels = input_channels
        # ResNetFPN's table (a subclass may declare fewer keys, e.g. EventResNetFPN).
        keys, at = ResNetFPN.CONFIG_KEYS, f"{self.SECTION}."

        def count(key: str) -> int:
            return values.integer(read(model_cfg, keys, key), at + key, low=1)

        def counts(key: str) -> List[int]:
            return values.int_list(read(model_cfg, keys, key), at + key, min_length=1, low=1)

        stem = count("STEM_CHANNELS")
        layer_nums = counts("LAYER_NUMS")
        filters = counts("NUM_FILTERS")
        if len(layer_nums) > MAX_STAGES:
            raise ValueError(
                f"{self.SECTION}.LAYER_NUMS: at most {MAX_STAGES} stages (strides 4..32), "
                f"got {layer_nums}"
            )
        if len(filters) != len(layer_nums):
            raise ValueError(
                f"{self.SECTION}.NUM_FILTERS: expected {len(layer_nums)} values (one per "
                f"LAYER_NUMS stage), got {filters}"
            )
        fpn = count("FPN_CHANNELS")
        out = count("OUT_CHANNELS")
        rgb = input_channels == 3
        mean = read(model_cfg, keys, "NORMALIZE_MEAN", default=IMAGENET_MEAN if rgb else None)
        std = read(model_cfg, keys, "NORMALIZE_STD", default=IMAGENET_STD if rgb else None)
        mean = _float_list(mean, at + "NORMALIZE_MEAN", input_channels)
        std = _float_list(std, at + "NORMALIZE_STD", input_channels)
        if std is not None and any(s <= 0 for s in std):
            raise ValueError(f"IMAGE_BACKBONE.NORMALIZE_STD: expected positive values, got {std}")
        # Not persistent: normalisation is config, not a learnt weight, so it stays out of
        # state dicts (and a PRETRAINED file does not fix it).
        self.register_buffer(
            "pixel_mean",
            torch.tensor(mean or [0.0] * input_channels).view(1, -1, 1, 1),
            persistent=False,
        )
        self.register_buffer(
            "pixel_std",
            torch.tensor(std or [1.0] * input_channels).view(1, -1, 1, 1),
            persistent=False,
        )

        self.stem = nn.Sequential(
            _conv3x3(input_channels, stem, stride=2),
            _bn(stem),
            nn.ReLU(),
            _conv3x3(stem, stem, stride=2),
            _bn(stem),
            nn.ReLU(),
        )
        self.stages = nn.ModuleList()
        c_in = stem
        for i, (num, width) in enumerate(zip(layer_nums, filters)):
            blocks = [
                BasicBlock(
                    in_channels=c_in if j == 0 else width,
                    out_channels=width,
                    stride=(1 if i == 0 else 2) if j == 0 else 1,
                )
                for j in range(num)
            ]
            self.stages.append(nn.Sequential(*blocks))
            c_in = width
        self.lateral_convs = nn.ModuleList(nn.Conv2d(w, fpn, 1) for w in filters)
        self.fpn_conv = nn.Conv2d(fpn, fpn, 3, padding=1)
        self.reduce = nn.Sequential(nn.Conv2d(fpn, out, 1, bias=False), _bn(out), nn.ReLU())
        self.num_image_features = out
        self.feature_stride = OUTPUT_STRIDE
        self._init_weights()

        pretrained = read(model_cfg, keys, "PRETRAINED")
        if pretrained is not None:
            if not isinstance(pretrained, (str, Path)):
                raise ValueError(
                    f"{self.SECTION}.PRETRAINED: expected a path or null, got {pretrained!r}"
                )
            self.load_pretrained(resolve_pretrained_path(str(pretrained)))

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                # He init for the ReLU convs (torchvision's ResNet choice).
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def load_pretrained(self, path: Path) -> None:
        """Loads a state dict saved from a ResNetFPN of the same config; FileNotFoundError if
        `path` is missing, ValueError listing missing / unexpected / mis-shaped keys."""
        if not path.is_file():
            raise FileNotFoundError(f"{self.SECTION}.PRETRAINED: no such file: {path}")
        state = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(state, Mapping):
            raise ValueError(
                f"{self.SECTION}.PRETRAINED: {path} holds a {type(state).__name__}, expected a "
                f"state dict (torch.save(module.state_dict(), path))"
            )
        own = self.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        shapes = sorted(
            f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
            for k in set(own) & set(state)
            if not torch.is_tensor(state[k]) or state[k].shape != own[k].shape
        )
        if missing or unexpected or shapes:
            parts = [
                f"{label} ({len(keys)}): {', '.join(keys[:10])}{' ...' if len(keys) > 10 else ''}"
                for label, keys in (
                    ("missing", missing),
                    ("unexpected", unexpected),
                    ("shape mismatch", shapes),
                )
                if keys
            ]
            raise ValueError(
                f"{self.SECTION}.PRETRAINED: {path} does not match this ResNetFPN config: "
                + "; ".join(parts)
            )
        self.load_state_dict(state, strict=True)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) float -> (B, OUT_CHANNELS, ceil(H / 4), ceil(W / 4)) stride-4 features."""
        x = (images - self.pixel_mean.to(images.dtype)) / self.pixel_std.to(images.dtype)
        x = self.stem(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        # Top-down: coarse to fine, upsampled to the finer level's exact size (ceil halving
        # makes 2x nearest overshoot by one cell for odd sizes).
        top = self.lateral_convs[-1](feats[-1])
        for i in range(len(feats) - 2, -1, -1):
            lateral = self.lateral_convs[i](feats[i])
            top = lateral + F.interpolate(top, size=lateral.shape[-2:], mode="nearest")
        return self.reduce(self.fpn_conv(top))

    def forward(self, batch_dict: dict) -> dict:
        """images (B, C, H, W) float in [0, 1] -> adds image_features (B, OUT_CHANNELS,
        ceil(H / 4), ceil(W / 4)) and image_features_stride = 4."""
        images = batch_dict["images"]
        if images.dim() != 4 or images.shape[1] != self.input_channels:
            raise ValueError(
                f"images: expected shape (B, {self.input_channels}, H, W), "
                f"got {tuple(images.shape)}"
            )
        if not images.is_floating_point():
            raise ValueError(f"images: expected a float tensor in [0, 1], got {images.dtype}")
        batch_dict["image_features"] = self.encode(images)
        batch_dict["image_features_stride"] = OUTPUT_STRIDE
        return batch_dict
