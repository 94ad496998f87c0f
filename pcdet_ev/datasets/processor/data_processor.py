"""Data processor queue (OpenPCDet `DataProcessor`): range masking, shuffling, voxelization.

Each step is `step(data_dict=None, config=None)`: called without data it returns the configured
step (a partial), which the queue then runs in config order. Mode-dependent values are written
`{train: ..., test: ...}`.

Steps and their keys:
- `mask_points_and_boxes_outside_range`: requires `points (N, 3 + C)`; modifies `points` (rows
  with x, y outside POINT_CLOUD_RANGE dropped, OpenPCDet checks x and y only) and, with
  REMOVE_OUTSIDE_BOXES (training only, as OpenPCDet), `gt_boxes (G, 7 + C)` / `gt_names (G,)` /
  `gt_obj_ids (G,)` and every `gt_boxes_seq[t] (G_t, 7 + C)` / `gt_names_seq[t]` /
  `gt_obj_ids_seq[t]` (boxes whose centre leaves the range are dropped, with their names and
  ids).
- `shuffle_points`: modifies `points` (row order; uses `data_dict["rng"]` when present).
- `pad_image` (TARGET_SHAPE [W, H], the official loaders' step): zero-pads `images` (3, H, W)
  and `event_voxels` (T, bins, H, W) at the bottom and right to (H_t, W_t), so pixel
  coordinates and K are unchanged; `image_shape` keeps the true size (projection bounds).
- `transform_points_to_voxels`: requires `points (N, 3 + C)` float32; adds `voxels (M, T, 3 + C)`
  float32, `voxel_coords (M, 3)` int32 `[z, y, x]`, `voxel_num_points (M,)` int32.
- `transform_points_to_voxels_placeholder` (VOXEL_SIZE): sets the grid only; a dynamic VFE
  voxelises `points` in the model.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np

from ...config import values
from ...config.keys import REQUIRED, Key, read
from ...ops.voxelize import VoxelGenerator, compute_grid_size
from ...utils.box_utils import mask_boxes_outside_range_numpy
from ..dataset_config import mode_section

__all__ = ["DataProcessor", "mode_value"]


def mode_value(value: Any, training: bool) -> Any:
    """`{train: a, test: b}` -> a or b by mode; any other value is returned as is."""
    if isinstance(value, Mapping) and set(value) >= {"train", "test"}:
        return value["train" if training else "test"]
    return value


def mask_points_by_range(points: np.ndarray, limit_range: Sequence[float]) -> np.ndarray:
    """(N,) bool: points (N, 3 + C) with x, y inside the closed range [x0, y0, _, x1, y1, _]."""
    r = np.asarray(limit_range, dtype=np.float64)
    return (
        (points[:, 0] >= r[0])
        & (points[:, 0] <= r[3])
        & (points[:, 1] >= r[1])
        & (points[:, 1] <= r[4])
    )


class DataProcessor:
    """Runs the DATA_PROCESSOR steps; exposes `grid_size` (3,) int64 xyz and `voxel_size`."""

    # The keys each step reads besides NAME (checked by pcdet_ev.datasets.dataset_config).
    STEP_KEYS = {
        "mask_points_and_boxes_outside_range": {
            "REMOVE_OUTSIDE_BOXES": Key(
                "bool", True, "drop boxes whose centre is outside the range (training only)"
            ),
            "min_num_corners": Key(
                "int", 1, "corners inside the range to keep a box (USE_CENTER_TO_FILTER false)"
            ),
            "USE_CENTER_TO_FILTER": Key("bool", True, "keep a box by its centre"),
            "FILTER_Z": Key(
                "bool", False, "OpenPCDet key; only false (x, y masking) is implemented"
            ),
            "STRICT_MASK": Key(
                "bool",
                False,
                "set by OpenPCDet's voxel_rcnn_with_centerhead_dyn_voxel.yaml, read by no "
                "OpenPCDet code (8cacccec): accepted, no effect",
            ),
        },
        "shuffle_points": {
            "SHUFFLE_ENABLED": mode_section(
                Key("bool or {train, test}", False, "shuffle the point order")
            ),
        },
        "transform_points_to_voxels": {
            "VOXEL_SIZE": Key("[3] float", REQUIRED, "voxel size (m)"),
            "MAX_POINTS_PER_VOXEL": Key("int", REQUIRED, "points kept per voxel"),
            "MAX_NUMBER_OF_VOXELS": mode_section(
                Key("int or {train, test}", REQUIRED, "voxels kept per sample")
            ),
        },
        "transform_points_to_voxels_placeholder": {
            "VOXEL_SIZE": Key("[3] float", REQUIRED, "voxel size (m): the grid of a dynamic VFE"),
        },
        "pad_image": {
            "TARGET_SHAPE": Key(
                "[W, H] int >= 1", REQUIRED, "zero-pad images / event grids to this size"
            ),
        },
    }

    def __init__(
        self,
        processor_configs: Sequence[Mapping],
        point_cloud_range: Sequence[float],
        training: bool,
        num_point_features: int,
    ) -> None:
        self.point_cloud_range = np.asarray(point_cloud_range, dtype=np.float32)
        self.training = training
        self.num_point_features = int(num_point_features)
        self.grid_size: Optional[np.ndarray] = None
        self.voxel_size: Optional[np.ndarray] = None
        self.voxel_generator: Optional[VoxelGenerator] = None
        self.data_processor_queue: List[Callable] = []
        for i, cur_cfg in enumerate(processor_configs or []):
            name = cur_cfg.get("NAME")
            if name not in _STEPS:
                raise ValueError(
                    f"DATA_PROCESSOR[{i}].NAME: unknown step {name!r} (known: {sorted(_STEPS)})"
                )
            self.data_processor_queue.append(getattr(self, name)(config=cur_cfg))

    @classmethod
    def _step(cls, config: Optional[Mapping], step: str, key: str) -> Any:
        """A key of a step's config, or its declared default (STEP_KEYS)."""
        return read(config, cls.STEP_KEYS[step], key)

    def mask_points_and_boxes_outside_range(
        self, data_dict: Optional[Dict] = None, config: Optional[Mapping] = None
    ) -> Any:
        if data_dict is None:
            if self._step(config, "mask_points_and_boxes_outside_range", "FILTER_Z"):
                raise ValueError(
                    "DATA_PROCESSOR mask_points_and_boxes_outside_range.FILTER_Z: only False "
                    "(x, y masking, OpenPCDet's default) is implemented"
                )
            return partial(self.mask_points_and_boxes_outside_range, config=config)
        pcr = self.point_cloud_range
        points = data_dict["points"]
        data_dict["points"] = points[mask_points_by_range(points, pcr)]
        step = "mask_points_and_boxes_outside_range"
        if self._step(config, step, "REMOVE_OUTSIDE_BOXES") and self.training:
            min_corners = self._step(config, step, "min_num_corners")
            use_center = self._step(config, step, "USE_CENTER_TO_FILTER")
            if "gt_boxes" in data_dict:
                keep = mask_boxes_outside_range_numpy(
                    data_dict["gt_boxes"], pcr, min_corners, use_center
                )
                data_dict["gt_boxes"] = data_dict["gt_boxes"][keep]
                for key in ("gt_names", "gt_obj_ids"):  # row-aligned with gt_boxes
                    if key in data_dict:
                        data_dict[key] = np.asarray(data_dict[key])[keep]
            for t, boxes in enumerate(data_dict.get("gt_boxes_seq", [])):
                keep = mask_boxes_outside_range_numpy(boxes, pcr, min_corners, use_center)
                data_dict["gt_boxes_seq"][t] = boxes[keep]
                for key in ("gt_names_seq", "gt_obj_ids_seq"):
                    if key in data_dict:
                        data_dict[key][t] = np.asarray(data_dict[key][t])[keep]
        return data_dict

    def shuffle_points(
        self, data_dict: Optional[Dict] = None, config: Optional[Mapping] = None
    ) -> Any:
        if data_dict is None:
            return partial(self.shuffle_points, config=config)
        if mode_value(self._step(config, "shuffle_points", "SHUFFLE_ENABLED"), self.training):
            rng = data_dict.get("rng") or np.random.default_rng()
            points = data_dict["points"]
            data_dict["points"] = points[rng.permutation(points.shape[0])]
        return data_dict

    def transform_points_to_voxels(
        self, data_dict: Optional[Dict] = None, config: Optional[Mapping] = None
    ) -> Any:
        if data_dict is None:
            self.voxel_size = np.asarray(config["VOXEL_SIZE"], dtype=np.float64)
            self.grid_size = compute_grid_size(self.voxel_size, self.point_cloud_range)
            self.voxel_generator = VoxelGenerator(
                voxel_size=self.voxel_size,
                point_cloud_range=self.point_cloud_range,
                max_num_points=int(config["MAX_POINTS_PER_VOXEL"]),
                max_voxels=int(mode_value(config["MAX_NUMBER_OF_VOXELS"], self.training)),
            )
            return partial(self.transform_points_to_voxels, config=config)
        points = np.ascontiguousarray(data_dict["points"], dtype=np.float32)
        voxels, coords, num_points = self.voxel_generator.generate(points)
        if not data_dict.get("use_lead_xyz", True):
            voxels = voxels[..., 3:]
        data_dict["voxels"] = voxels
        data_dict["voxel_coords"] = coords
        data_dict["voxel_num_points"] = num_points
        return data_dict

    def transform_points_to_voxels_placeholder(
        self, data_dict: Optional[Dict] = None, config: Optional[Mapping] = None
    ) -> Any:
        if data_dict is None:
            # only the grid: a dynamic VFE (DynMeanVFE, DynPillarVFE) bins the points itself
            self.voxel_size = np.asarray(config["VOXEL_SIZE"], dtype=np.float64)
            self.grid_size = compute_grid_size(self.voxel_size, self.point_cloud_range)
            return partial(self.transform_points_to_voxels_placeholder, config=config)
        return data_dict

    def pad_image(self, data_dict: Optional[Dict] = None, config: Optional[Mapping] = None) -> Any:
        if data_dict is None:
            values.int_list(
                self._step(config, "pad_image", "TARGET_SHAPE"),
                "DATA_PROCESSOR pad_image.TARGET_SHAPE",
                length=2,
                low=1,
                numpy=False,
                lists_only=True,
                expected="[W, H] positive ints",
            )
            return partial(self.pad_image, config=config)
        width, height = config["TARGET_SHAPE"]
        for key in ("images", "event_voxels"):
            if key not in data_dict:
                continue
            arr = data_dict[key]
            h, w = arr.shape[-2:]
            if h > height or w > width:
                raise ValueError(
                    f"pad_image: {key} is {w} x {h}, larger than TARGET_SHAPE {width} x {height}"
                )
            pad = [(0, 0)] * (arr.ndim - 2) + [(0, height - h), (0, width - w)]
            data_dict[key] = np.pad(arr, pad)  # zeros at the bottom / right: pixels keep their K
        return data_dict

    def forward(self, data_dict: Dict[str, Any]) -> Dict[str, Any]:
        """Runs every configured step in order (keys: see the module docstring)."""
        for step in self.data_processor_queue:
            data_dict = step(data_dict=data_dict)
        return data_dict

    __call__ = forward


_STEPS = {
    "pad_image",
    "mask_points_and_boxes_outside_range",
    "shuffle_points",
    "transform_points_to_voxels",
    "transform_points_to_voxels_placeholder",
}
