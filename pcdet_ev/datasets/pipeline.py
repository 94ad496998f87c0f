"""The sample pipeline: what turns one frame's raw sensor data into the model's input, shared
by the datasets (`DatasetTemplate.prepare_data`), `StreamingDetector` and the replay tools.

In order: the image at DATA_CONFIG.IMAGE_SCALE (`scale_image`, K scaled alike: the official
loaders leave K and multiply the projected pixels by the scale, the same map), the event grids
of the event sensor at the image's size (`event_grid_to_image`), `prepare` (augmentor in
training, class filter and 1-based class column, point feature encoder, data processor: the
rules in DatasetTemplate's docstring), `to_model_sample` (calibration as arrays) and
`collate_batch` (COLLATE_RULES). A `SamplePipeline` is built from a DATA_CONFIG alone: no file
of the dataset is read.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from ..config import values
from ..config.keys import REQUIRED, Key, Section, StepList, read
from ..utils.calibration import Calibration
from ..utils.common_utils import limit_period
from .augmentor import DataAugmentor
from .collate import COLLATE_RULES
from .image_resize import resize_bilinear, resize_nearest, scaled_shape
from .processor import DataProcessor, PointFeatureEncoder

__all__ = [
    "SamplePipeline",
    "augmented_ego_motion",
    "augmented_track_prior",
    "collate_batch",
    "event_grid_to_image",
    "to_model_sample",
]


def augmented_ego_motion(ego_motion: np.ndarray, aug_matrix: np.ndarray) -> np.ndarray:
    """ego_motion (T, 3) [dx, dy, dyaw] of the LiDAR in the t = 0 frame -> the same motion in
    the world augmented by aug_matrix (4, 4): the displacement takes A's xy block (rotation,
    mirror, scale; a translation moves both ends alike), a mirror reverses the yaw change."""
    lin = np.asarray(aug_matrix, dtype=np.float64)[:2, :2]
    ego = np.asarray(ego_motion, dtype=np.float64)
    out = np.empty_like(ego)
    out[:, :2] = ego[:, :2] @ lin.T
    out[:, 2] = ego[:, 2] * np.sign(np.linalg.det(lin))
    return out.astype(np.float32)


def augmented_track_prior(prior: np.ndarray, aug_matrix: np.ndarray) -> np.ndarray:
    """track_prior (K, 10) [x, y, z, vx, vy, vz, yaw_rate, confirmed, label, hits] in the t = 0
    LiDAR frame -> the same rows in the world augmented by aug_matrix (4, 4): the position takes
    A, the velocity A's linear block, a mirror reverses the yaw rate."""
    a = np.asarray(aug_matrix, dtype=np.float64)
    rows = np.asarray(prior, dtype=np.float64).copy()
    rows[:, 0:3] = rows[:, 0:3] @ a[:3, :3].T + a[:3, 3]
    rows[:, 3:6] = rows[:, 3:6] @ a[:3, :3].T
    rows[:, 6] *= np.sign(np.linalg.det(a[:2, :2]))
    return rows.astype(np.float32)


def event_grid_to_image(grids: np.ndarray, image_shape: Sequence[int]) -> np.ndarray:
    """Event-sensor grids (T, bins, h, w) -> the image's size (T, bins, H, W), nearest (as the
    official loaders' F.interpolate); a no-op copy when the sizes agree."""
    return resize_nearest(grids, *image_shape)


def to_model_sample(data: Dict[str, Any]) -> Dict[str, Any]:
    """A prepared sample -> the model's: the layout flag `gt_boxes_with_velocity` dropped
    (collate has no rule for it), the (augmented) calibration as arrays `calib_K (3, 3)`,
    `T_cam_lidar (4, 4)` float32 so a batch carries tensors."""
    data.pop("gt_boxes_with_velocity", None)
    calib = data.get("calib")
    if calib is not None:
        data["calib_K"] = calib.K.astype(np.float32)
        data["T_cam_lidar"] = calib.T_cam_lidar.astype(np.float32)
    return data


def collate_batch(batch_list: List[Dict[str, Any]], _unused: bool = False) -> Dict[str, Any]:
    """Batches samples (numpy out, OpenPCDet layout), each key by its rule in
    COLLATE_RULES: points (sum N, 1 + F), voxel_coords (sum M, 4) [b, z, y, x] and events
    (sum E, 5) [b, x, y, t, p] with the batch index left-padded; voxels / voxel_num_points
    concatenated; gt_boxes (B, maxG, 8 + C) float32 and gt_obj_ids (B, maxG) int64, and per
    blind time gt_boxes_seq[t] (B, maxG_t, 8 + C) and gt_obj_ids_seq[t] (B, maxG_t), zero
    padded (0 = padding); images, event_voxels, event_counts, blind_times, image_shape,
    calib_K, T_cam_lidar, aug_matrix stacked; calib, gt_names, gt_names_seq, metadata kept
    as lists; frame_id as a str array; use_lead_xyz one bool; adds batch_size. A key with no
    rule, or one that some samples lack, is a ValueError naming it.
    """
    data_dict: Dict[str, List[Any]] = defaultdict(list)
    for sample in batch_list:
        for key, val in sample.items():
            data_dict[key].append(val)
    batch_size = len(batch_list)
    ret: Dict[str, Any] = {}
    for key, val in data_dict.items():
        if len(val) != batch_size:
            raise ValueError(f"collate_batch: key {key!r} is missing from some samples")
        rule = COLLATE_RULES.get(key)
        if rule is None:
            raise ValueError(
                f"collate_batch: no rule for key {key!r} (known keys: "
                f"{', '.join(sorted(COLLATE_RULES))}); a dataset that adds a sample key adds "
                "its rule to pcdet_ev.datasets.collate.COLLATE_RULES"
            )
        ret[key] = rule(val, key)
    ret["batch_size"] = batch_size
    return ret


class SamplePipeline:
    """The processing a DATA_CONFIG states: point cloud range, point feature encoder,
    augmentor (training only), data processor, class names, SEED and the image scale."""

    # The DATA_CONFIG keys the pipeline reads (DatasetTemplate.CONFIG_KEYS declares them).
    CONFIG_KEYS = {
        "POINT_CLOUD_RANGE": Key(
            "[x0, y0, z0, x1, y1, z1] float", REQUIRED, "the point and box range (m)"
        ),
        "POINT_FEATURE_ENCODING": Section(
            Key("mapping", REQUIRED, "the point columns"), PointFeatureEncoder.CONFIG_KEYS
        ),
        "DATA_AUGMENTOR": Section(
            Key("mapping or null", None, "training augmentations, in order"),
            DataAugmentor.CONFIG_KEYS,
        ),
        "DATA_PROCESSOR": StepList(
            Key("list of {NAME: step, ...}", [], "processing steps, in order"),
            DataProcessor.STEP_KEYS,
        ),
        "SEED": Key("int", 0, "per-sample random streams (SEED, epoch, index)"),
        "IMAGE_CHANNEL_ORDER": Key(
            "str",
            "RGB",
            "RGB or BGR: the channel order of the model's `images` (the official Ev-3DOD "
            "loaders read images with cv2, so weights trained there expect BGR; the image "
            "encoder's NORMALIZE_MEAN / NORMALIZE_STD are per channel in the same order). Files, "
            "pushed frames and pictures stay RGB",
        ),
    }

    def __init__(
        self,
        dataset_cfg: Mapping,
        class_names: Sequence[str],
        training: bool,
        image_scale: float = 1.0,
        root_path: Optional[Path] = None,
    ) -> None:
        self.class_names = list(class_names)
        self.training = bool(training)
        self.image_scale = float(image_scale)
        keys = self.CONFIG_KEYS
        self.seed = int(read(dataset_cfg, keys, "SEED"))
        order = read(dataset_cfg, keys, "IMAGE_CHANNEL_ORDER")
        if order not in ("RGB", "BGR"):
            raise values.fail("DATA_CONFIG.IMAGE_CHANNEL_ORDER", "RGB or BGR", order)
        self.bgr_images = order == "BGR"
        self.point_cloud_range = np.asarray(dataset_cfg["POINT_CLOUD_RANGE"], dtype=np.float32)
        self.point_feature_encoder = PointFeatureEncoder(
            dataset_cfg["POINT_FEATURE_ENCODING"], point_cloud_range=self.point_cloud_range
        )
        aug_cfg = read(dataset_cfg, keys, "DATA_AUGMENTOR")
        self.data_augmentor = (
            DataAugmentor(aug_cfg, self.class_names, root_path=root_path)
            if self.training and aug_cfg
            else None
        )
        self.data_processor = DataProcessor(
            read(dataset_cfg, keys, "DATA_PROCESSOR"),
            point_cloud_range=self.point_cloud_range,
            training=self.training,
            num_point_features=self.point_feature_encoder.num_point_features,
        )
        self.grid_size = self.data_processor.grid_size
        self.voxel_size = self.data_processor.voxel_size

    def scale_image(self, image: np.ndarray, calib: Calibration) -> tuple:
        """image (3, H, W) float32 at file resolution and its Calibration -> both at IMAGE_SCALE
        (the official Ev-Waymo loader halves the 1920 x 1280 image)."""
        if self.image_scale != 1.0:
            h, w = image.shape[1:]
            image = resize_bilinear(image, *scaled_shape(h, w, self.image_scale))
            calib = calib.scaled(self.image_scale)
        return image, calib

    def _filter_and_label(self, boxes: np.ndarray, names: np.ndarray) -> tuple:
        """boxes (G, 7 + C) float, names (G,) str -> (the boxes of class_names as (G', 8 + C)
        float32, heading wrapped, 1-based class last; their names; keep (G,) bool)."""
        keep = np.array([n in self.class_names for n in names], dtype=bool)
        boxes, names = boxes[keep], names[keep]
        classes = np.array([self.class_names.index(n) + 1 for n in names], dtype=np.float32)
        boxes = boxes.astype(np.float32, copy=True)
        if boxes.shape[0]:
            boxes[:, 6] = limit_period(boxes[:, 6].astype(np.float64), 0.5, 2 * np.pi)
        return np.concatenate([boxes, classes[:, None]], axis=1), names, keep

    @staticmethod
    def _row_ids(ids: Any, rows: int, key: str) -> np.ndarray:
        """ids: (G,) integer object ids of `rows` box rows -> (G,) int64 (ValueError naming
        `key` when they are not one integer per row)."""
        arr = np.asarray(ids)
        if arr.size == 0 and rows == 0:
            return np.zeros(0, np.int64)
        if arr.ndim != 1 or len(arr) != rows or arr.dtype.kind not in "iu":
            raise ValueError(
                f"{key}: expected ({rows},) integer object ids, one per box row, got "
                f"{arr.dtype} {arr.shape}"
            )
        return arr.astype(np.int64)

    def prepare(self, data_dict: Dict[str, Any]) -> Optional[Dict[str, Any]]:
        """Raw sample -> prepared sample (keys in DatasetTemplate's docstring); None when a
        training sample has no GT at t = 0 (the caller draws another index).

        Adds `gt_boxes (G, 8 + C)` float32 (class last), `gt_boxes_seq` likewise per t,
        `voxels`, `voxel_coords`, `voxel_num_points` (processor), `aug_matrix` (training);
        `gt_obj_ids (G,)` / `gt_obj_ids_seq[t] (G_t,)` become int64 with their boxes' rows.
        Removes `rng`. `images (3, H, W)` come in RGB and leave in IMAGE_CHANNEL_ORDER.
        """
        if "rng" not in data_dict:
            data_dict["rng"] = np.random.default_rng(self.seed)
        if self.data_augmentor is not None:
            data_dict = self.data_augmentor.forward(data_dict)
            if data_dict.get("calib") is not None:
                data_dict["calib"] = data_dict["calib"].transformed(data_dict["aug_matrix"])
            if "ego_motion" in data_dict:
                data_dict["ego_motion"] = augmented_ego_motion(
                    data_dict["ego_motion"], data_dict["aug_matrix"]
                )
            if "track_prior" in data_dict:
                data_dict["track_prior"] = augmented_track_prior(
                    data_dict["track_prior"], data_dict["aug_matrix"]
                )
        if "gt_boxes" in data_dict:
            boxes, names, keep = self._filter_and_label(
                data_dict["gt_boxes"], np.asarray(data_dict["gt_names"])
            )
            data_dict["gt_boxes"], data_dict["gt_names"] = boxes, names
            if "gt_obj_ids" in data_dict:
                ids = self._row_ids(data_dict["gt_obj_ids"], len(keep), "gt_obj_ids")
                data_dict["gt_obj_ids"] = ids[keep]
        if "gt_boxes_seq" in data_dict:
            seq = [
                self._filter_and_label(b, np.asarray(n))
                for b, n in zip(data_dict["gt_boxes_seq"], data_dict["gt_names_seq"])
            ]
            data_dict["gt_boxes_seq"] = [b for b, _, _ in seq]
            data_dict["gt_names_seq"] = [n for _, n, _ in seq]
            if "gt_obj_ids_seq" in data_dict:
                ids_seq = data_dict["gt_obj_ids_seq"]
                if len(ids_seq) != len(seq):
                    raise ValueError(
                        f"gt_obj_ids_seq: {len(ids_seq)} blind times, gt_boxes_seq has {len(seq)}"
                    )
                data_dict["gt_obj_ids_seq"] = [
                    self._row_ids(ids, len(keep), f"gt_obj_ids_seq[{t}]")[keep]
                    for t, (ids, (_, _, keep)) in enumerate(zip(ids_seq, seq))
                ]
        data_dict = self.point_feature_encoder.forward(data_dict)
        data_dict = self.data_processor.forward(data_dict)
        data_dict.pop("rng", None)
        if self.bgr_images and data_dict.get("images") is not None:
            data_dict["images"] = np.ascontiguousarray(data_dict["images"][::-1])
        if self.training and "gt_boxes" in data_dict and len(data_dict["gt_boxes"]) == 0:
            return None
        return data_dict

    def model_sample(self, raw: Dict[str, Any]) -> Optional[Dict[str, Any]]:
        """`to_model_sample(prepare(raw))`; None where `prepare` gives None."""
        data = self.prepare(raw)
        return None if data is None else to_model_sample(data)
