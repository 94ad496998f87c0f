"""Point feature encoder and the data processor queue (mask, shuffle, voxelize)."""

from .data_processor import DataProcessor, mask_points_by_range, mode_value
from .point_feature_encoder import PointFeatureEncoder

__all__ = ["DataProcessor", "PointFeatureEncoder", "mask_points_by_range", "mode_value"]
