"""Dense (BEV) detection heads (DENSE_HEAD registry)."""

from .anchor_head_single import AnchorHeadSingle
from .center_head import CenterHead

__all__ = ["AnchorHeadSingle", "CenterHead"]
