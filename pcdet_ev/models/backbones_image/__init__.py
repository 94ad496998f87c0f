"""Image and event encoders (IMAGE_BACKBONE / EVENT_BACKBONE registries)."""

from .event_backbones import EventResNetFPN, EventSmallConv
from .resnet_fpn import BasicBlock, ResNetFPN

__all__ = ["BasicBlock", "EventResNetFPN", "EventSmallConv", "ResNetFPN"]
