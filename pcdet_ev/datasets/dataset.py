"""DatasetTemplate (OpenPCDet semantics) extended to the blind-time samples of Ev-3DOD.

A subclass implements `__len__` and `__getitem__`, builds the raw sample and calls
`prepare_data`. Raw sample keys (required unless marked optional):
    points        (N, len(src_feature_list)) float32, LiDAR frame at t = 0
    frame_id      str
    gt_names      (G,) str, gt_boxes (G, 7 + C) float32 at t = 0 (C extra columns: velocity)
    gt_obj_ids    optional (G,) int object id of each gt_boxes row (1, 2, ... per sample)
    gt_names_seq / gt_boxes_seq / gt_obj_ids_seq  optional, list over the sample's blind times
                  of (G_t,) str, (G_t, 7 + C) float32 and (G_t,) int
    calib         optional Calibration (LiDAR -> image_0 / event camera)
    images        optional (3, H, W) float32; event_voxels optional (T, bins, H, W) float32;
    events        optional (E, 4) float32 [x, y, t, p] with event_counts (T,) int64;
    blind_times   optional (T,) float32; ego_motion optional (T, 3) float32 [dx, dy, dyaw] of
                  the LiDAR at each blind time in the t = 0 LiDAR frame (odometry);
                  anything else is passed through. With a `track_prior` table set (a dict
                  frame_id -> (K, 10) float32, pcdet_ev.tracking.track_prior), `prepare_data`
                  adds the frame's rows as `track_prior`.

`prepare_data` (in this order): augmentor (training; adds `aug_matrix (4, 4)` float64 and
replaces `calib` by `calib.transformed(aug_matrix)`, `ego_motion` by its augmented displacement
and yaw change and `track_prior` by its augmented positions and motion), heading wrap to [-pi,
pi), class filter (boxes of other classes dropped at every t) and 1-based class appended as the
LAST column of `gt_boxes` / every `gt_boxes_seq[t]`, point feature encoder, data processor.
Every step that drops box rows (class filter, range mask) drops the same rows of `gt_names*`
and `gt_obj_ids*`, so ids stay row-aligned; no step reorders rows. With training and no GT box
left at t = 0 it returns None and `__getitem__` should draw another index (`resample_index`).
`collate_batch` batches samples by the key -> rule table COLLATE_RULES (see its docstring).
"""

from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch

from ..tracking.track_prior import TRACK_PRIOR_WIDTH
from ..utils.common_utils import limit_period
from .augmentor import DataAugmentor
from .collate import COLLATE_RULES
from .dataset_config import OPENPCDET_DATASET_KEYS, Section, StepList, check_dataset_cfg
from .processor import DataProcessor, PointFeatureEncoder

__all__ = ["DatasetTemplate", "REPO_ROOT"]

REPO_ROOT = Path(__file__).resolve().parents[2]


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


class DatasetTemplate(torch.utils.data.Dataset):
    """Base dataset: builds the encoder, augmentor (training only) and processor from the cfg.

    CONFIG_KEYS declares the DATA_CONFIG keys it reads (pcdet_ev.datasets.dataset_config); a
    subclass extends it with its own, and the constructor rejects any other key. The
    constructor is keyword-only, OpenPCDet's call `Dataset(dataset_cfg=..., class_names=...,
    training=..., root_path=..., logger=...)`; it reads no sample file.
    """

    CONFIG_KEYS = {
        "DATASET": "str: the registered dataset class (DATASET registry)",
        "DATA_PATH": "str, required unless root_path is given: the dataset root; relative to "
        "the repository root",
        "CLASS_NAMES": "list of str: carried by the dataset configs for the model config's "
        "top-level CLASS_NAMES (the dataset takes class_names from its caller)",
        "POINT_CLOUD_RANGE": "[x0, y0, z0, x1, y1, z1] float, required (m)",
        "POINT_FEATURE_ENCODING": Section(
            "mapping, required: the point columns", PointFeatureEncoder.CONFIG_KEYS
        ),
        "DATA_AUGMENTOR": Section(
            "mapping or null, default none: training augmentations, in order",
            {
                "DISABLE_AUG_LIST": "list of str, default []: step NAMEs skipped",
                "AUG_CONFIG_LIST": StepList(
                    "list of {NAME: step, ...}, default []",
                    DataAugmentor.STEP_KEYS,
                    disabled_key="DISABLE_AUG_LIST",
                ),
            },
        ),
        "DATA_PROCESSOR": StepList(
            "list of {NAME: step, ...}, default []: processing steps, in order",
            DataProcessor.STEP_KEYS,
        ),
        "SEED": "int, default 0: per-sample random streams (SEED, epoch, index)",
        **OPENPCDET_DATASET_KEYS,
    }

    def __init__(
        self,
        *,
        dataset_cfg: Mapping,
        class_names: Sequence[str],
        training: bool = True,
        root_path: Optional[Path] = None,
        logger: Optional[logging.Logger] = None,
    ) -> None:
        super().__init__()
        check_dataset_cfg(type(self), dataset_cfg)
        self.dataset_cfg = dataset_cfg
        self.training = bool(training)
        self.class_names = list(class_names)
        self.logger = logger or logging.getLogger(__name__)
        # A relative DATA_PATH resolves against the repository root, never the working directory
        # (DESIGN.md section 2); an explicit root_path is used as given.
        if root_path is not None:
            self.root_path = Path(root_path)
        else:
            root = Path(dataset_cfg["DATA_PATH"])
            self.root_path = root if root.is_absolute() else REPO_ROOT / root
        self.point_cloud_range = np.asarray(dataset_cfg["POINT_CLOUD_RANGE"], dtype=np.float32)
        self.point_feature_encoder = PointFeatureEncoder(
            dataset_cfg["POINT_FEATURE_ENCODING"], point_cloud_range=self.point_cloud_range
        )
        aug_cfg = dataset_cfg.get("DATA_AUGMENTOR")
        self.data_augmentor = (
            DataAugmentor(aug_cfg, self.class_names) if self.training and aug_cfg else None
        )
        self.data_processor = DataProcessor(
            dataset_cfg.get("DATA_PROCESSOR", []),
            point_cloud_range=self.point_cloud_range,
            training=self.training,
            num_point_features=self.point_feature_encoder.num_point_features,
        )
        self.grid_size = self.data_processor.grid_size
        self.voxel_size = self.data_processor.voxel_size
        self.seed = int(dataset_cfg.get("SEED", 0))
        self.epoch = 0
        # frame_id -> (K, 10) float32, set by pcdet_ev.training.track_prior (MOTION_PRIOR heads and
        # TRACK_FUSION detectors)
        self.track_prior: Optional[Dict[str, np.ndarray]] = None

    @property
    def mode(self) -> str:
        return "train" if self.training else "test"

    def set_epoch(self, epoch: int) -> None:
        """Changes the per-sample random streams (augmentation, blind-time subsets) per epoch."""
        self.epoch = int(epoch)

    def sample_rng(self, index: int, attempt: int = 0) -> np.random.Generator:
        """The seeded Generator of (seed, epoch, index, attempt): the same sample every run."""
        return np.random.default_rng([self.seed, self.epoch, int(index), int(attempt)])

    def resample_index(self, rng: np.random.Generator) -> int:
        return int(rng.integers(len(self)))

    def __len__(self) -> int:
        raise NotImplementedError

    def __getitem__(self, index: int) -> Dict[str, Any]:
        raise NotImplementedError

    # ------------------------------------------------------------------------------------------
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

    def prepare_data(self, data_dict: Dict[str, Any]) -> Optional[Dict[str, Any]]:
        """Raw sample -> model sample (keys in the module docstring); None when a training
        sample has no GT at t = 0 (the caller draws another index).

        Adds `gt_boxes (G, 8 + C)` float32 (class last), `gt_boxes_seq` likewise per t,
        `voxels`, `voxel_coords`, `voxel_num_points` (processor), `aug_matrix` (training);
        `gt_obj_ids (G,)` / `gt_obj_ids_seq[t] (G_t,)` become int64 with their boxes' rows.
        Removes `rng`.
        """
        if "rng" not in data_dict:
            data_dict["rng"] = np.random.default_rng(self.seed)
        if self.track_prior is not None:
            data_dict["track_prior"] = self._track_prior_rows(str(data_dict["frame_id"]))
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
        if self.training and "gt_boxes" in data_dict and len(data_dict["gt_boxes"]) == 0:
            return None
        return data_dict

    def _track_prior_rows(self, frame_id: str) -> np.ndarray:
        assert self.track_prior is not None
        if frame_id not in self.track_prior:
            raise ValueError(
                f"track_prior: no rows for frame '{frame_id}' (the table was built for another "
                "split or dataset; pcdet_ev.training.track_prior builds one per split)"
            )
        rows = np.asarray(self.track_prior[frame_id], dtype=np.float32)
        if rows.ndim != 2 or rows.shape[1] != TRACK_PRIOR_WIDTH:
            raise ValueError(
                f"track_prior['{frame_id}']: expected (K, {TRACK_PRIOR_WIDTH}) rows [x, y, z, "
                f"vx, vy, vz, yaw_rate, confirmed, label, hits], got {rows.shape}"
            )
        return rows.copy()

    # ------------------------------------------------------------------------------------------
    @staticmethod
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

    # ------------------------------------------------------------------------------------------
    @staticmethod
    def generate_prediction_dicts(
        batch_dict: Mapping[str, Any],
        pred_dicts: Sequence[Mapping[str, Any]],
        class_names: Sequence[str],
        output_path: Optional[Path] = None,
        time_index: int = 0,
        num_steps: int = 10,
    ) -> List[Dict[str, Any]]:
        """Detector outputs -> the prediction entries the evaluation takes (OpenPCDet's name).

        pred_dicts: one per sample {pred_boxes (K, 7), pred_scores (K,), pred_labels (K,)
        1-based}, tensors or arrays. Returns one dict per sample {frame_id, time_index, t, name
        (K,) str, score (K,), boxes_lidar (K, 7), pred_labels (K,), metadata}, the format of
        `evaluation.blind_time` (frame ids as `frame_id_of` gives them, carried by the batch).
        `time_index` is the label index of the outputs (0: the active time) among `num_steps`
        label times per interval (Ev-Waymo's 100 FPS labels: 10).
        """
        names_table = np.asarray(list(class_names), dtype=str)
        annos = []

        def arr(pred: Mapping[str, Any], key: str) -> np.ndarray:
            val = pred[key]
            return val.detach().cpu().numpy() if isinstance(val, torch.Tensor) else np.asarray(val)

        for k, pred in enumerate(pred_dicts):
            boxes = arr(pred, "pred_boxes").astype(np.float64).reshape(-1, 7)
            scores = arr(pred, "pred_scores").astype(np.float64).reshape(-1)
            labels = arr(pred, "pred_labels").astype(np.int64).reshape(-1)
            if len(labels) and (labels.min() < 1 or labels.max() > len(names_table)):
                raise ValueError(
                    f"pred_labels: expected 1-based labels in [1, {len(names_table)}], got "
                    f"[{labels.min()}, {labels.max()}]"
                )
            metadata = batch_dict["metadata"][k] if "metadata" in batch_dict else {}
            annos.append(
                {
                    "frame_id": str(batch_dict["frame_id"][k]),
                    "time_index": int(time_index),
                    "t": round(int(time_index) / num_steps, 6),
                    "name": names_table[labels - 1] if len(labels) else np.zeros(0, dtype=str),
                    "score": scores,
                    "boxes_lidar": boxes,
                    "pred_labels": labels,
                    "metadata": metadata,
                }
            )
        if output_path is not None:
            import pickle

            Path(output_path).parent.mkdir(parents=True, exist_ok=True)
            with open(output_path, "wb") as f:
                pickle.dump(annos, f)
        return annos
