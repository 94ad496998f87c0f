"""Dense (BEV) detection heads (DENSE_HEAD registry)."""

from .center_head import CenterHead

__all__ = ["CenterHead"]
