"""Image and event encoders (IMAGE_BACKBONE / EVENT_BACKBONE registries)."""

from .resnet_fpn import BasicBlock, ResNetFPN

__all__ = ["BasicBlock", "ResNetFPN"]
