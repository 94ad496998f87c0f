"""Point feature encoding (OpenPCDet `PointFeatureEncoder`): selects the used point features.

Requires `points (N, len(src_feature_list))`; modifies `points` to
`(N, len(used_feature_list))` float32 (x, y, z first); adds `use_lead_xyz` (bool).
"""

from __future__ import annotations

from typing import Any, Dict, Mapping

import numpy as np

from ...config.keys import REQUIRED, Key, read

__all__ = ["PointFeatureEncoder"]


class PointFeatureEncoder:
    """`absolute_coordinates_encoding`: keeps the used features in `used_feature_list` order."""

    # POINT_FEATURE_ENCODING keys (checked by pcdet_ev.datasets.dataset_config).
    CONFIG_KEYS = {
        "encoding_type": Key("str", "absolute_coordinates_encoding", "the only one"),
        "src_feature_list": Key("list of str", REQUIRED, "the raw point columns, x, y, z first"),
        "used_feature_list": Key("list of str", REQUIRED, "the columns kept, x, y, z first"),
    }

    def __init__(self, config: Mapping, point_cloud_range: Any = None) -> None:
        self.src_feature_list = list(config["src_feature_list"])
        self.used_feature_list = list(config["used_feature_list"])
        encoding = read(config, self.CONFIG_KEYS, "encoding_type")
        if encoding != "absolute_coordinates_encoding":
            raise ValueError(
                f"POINT_FEATURE_ENCODING.encoding_type: only 'absolute_coordinates_encoding' "
                f"is implemented, got {encoding!r}"
            )
        if self.src_feature_list[:3] != ["x", "y", "z"]:
            raise ValueError(
                f"POINT_FEATURE_ENCODING.src_feature_list must start with x, y, z, got "
                f"{self.src_feature_list}"
            )
        missing = [f for f in self.used_feature_list if f not in self.src_feature_list]
        if missing or self.used_feature_list[:3] != ["x", "y", "z"]:
            raise ValueError(
                f"POINT_FEATURE_ENCODING.used_feature_list: expected x, y, z first and only "
                f"names of src_feature_list {self.src_feature_list}, got {self.used_feature_list}"
            )
        self._index = np.array([self.src_feature_list.index(f) for f in self.used_feature_list])
        self.point_cloud_range = point_cloud_range

    @property
    def num_point_features(self) -> int:
        return len(self.used_feature_list)

    def forward(self, data_dict: Dict[str, Any]) -> Dict[str, Any]:
        """points (N, len(src_feature_list)) -> (N, num_point_features) float32."""
        points = np.asarray(data_dict["points"])
        if points.ndim != 2 or points.shape[1] != len(self.src_feature_list):
            raise ValueError(
                f"points: expected shape (N, {len(self.src_feature_list)}) "
                f"({self.src_feature_list}), got {points.shape}"
            )
        data_dict["points"] = np.ascontiguousarray(points[:, self._index], dtype=np.float32)
        data_dict["use_lead_xyz"] = True
        return data_dict

    __call__ = forward
