"""World augmentations applied to points, boxes at every t and the LiDAR->camera transform."""

from .data_augmentor import DataAugmentor, apply_world_transform

__all__ = ["DataAugmentor", "apply_world_transform"]
