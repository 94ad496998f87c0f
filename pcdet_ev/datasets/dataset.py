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
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch

from ..config.keys import OPTIONAL, REQUIRED, Key
from ..tracking.track_prior import TRACK_PRIOR_WIDTH
from .dataset_config import OPENPCDET_DATASET_KEYS, check_dataset_cfg
from .pipeline import SamplePipeline, collate_batch

__all__ = ["DatasetTemplate", "REPO_ROOT"]

REPO_ROOT = Path(__file__).resolve().parents[2]


class DatasetTemplate(torch.utils.data.Dataset):
    """Base dataset: its sample pipeline (encoder, augmentor in training, processor) from the cfg.

    CONFIG_KEYS declares the DATA_CONFIG keys it reads (pcdet_ev.datasets.dataset_config); a
    subclass extends it with its own, and the constructor rejects any other key. The
    constructor is keyword-only, OpenPCDet's call `Dataset(dataset_cfg=..., class_names=...,
    training=..., root_path=..., logger=...)`; it reads no sample file.
    """

    CONFIG_KEYS = {
        "DATASET": Key("str", REQUIRED, "the registered dataset class (DATASET registry)"),
        "DATA_PATH": Key(
            "str",
            OPTIONAL,
            "the dataset root; relative to the repository root",
            "none (root_path must be given)",
        ),
        "CLASS_NAMES": Key(
            "list of str",
            OPTIONAL,
            "carried by the dataset configs for the model config's top-level CLASS_NAMES (the "
            "dataset takes class_names from its caller)",
        ),
        **SamplePipeline.CONFIG_KEYS,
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
        # (docs/ARCHITECTURE.md, Conventions); an explicit root_path is used as given.
        if root_path is not None:
            self.root_path = Path(root_path)
        else:
            root = Path(dataset_cfg["DATA_PATH"])
            self.root_path = root if root.is_absolute() else REPO_ROOT / root
        self.pipeline = SamplePipeline(
            dataset_cfg, self.class_names, self.training, root_path=self.root_path
        )
        # OpenPCDet's attribute names, the pipeline's objects (the model builder reads them)
        self.point_cloud_range = self.pipeline.point_cloud_range
        self.point_feature_encoder = self.pipeline.point_feature_encoder
        self.data_augmentor = self.pipeline.data_augmentor
        self.data_processor = self.pipeline.data_processor
        self.grid_size = self.pipeline.grid_size
        self.voxel_size = self.pipeline.voxel_size
        self.seed = self.pipeline.seed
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
    def prepare_data(self, data_dict: Dict[str, Any]) -> Optional[Dict[str, Any]]:
        """Raw sample -> model sample (module docstring): the frame's `track_prior` rows added
        when a table is set, then the pipeline's `prepare`; None when a training sample has no
        GT at t = 0 (the caller draws another index)."""
        if self.track_prior is not None:
            data_dict["track_prior"] = self._track_prior_rows(str(data_dict["frame_id"]))
        return self.pipeline.prepare(data_dict)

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
    # OpenPCDet's DataLoader hook: `pipeline.collate_batch` (COLLATE_RULES).
    collate_batch = staticmethod(collate_batch)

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
