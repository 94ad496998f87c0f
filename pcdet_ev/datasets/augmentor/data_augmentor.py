"""World augmentations (OpenPCDet `DataAugmentor`) that keep every time step and the camera
consistent: flip, rotation about z, scaling and translation move the points, the boxes at t = 0,
the boxes at every blind time, and are accumulated into one 4 x 4 affine matrix A (p' = A p) per
sample, so `calib.transformed(A)` projects augmented points to the same pixels as the original
ones.

Each step is `step(data_dict=None, config=None)` (called without data it returns the configured
partial) and draws from `data_dict["rng"]` (a numpy Generator; the dataset seeds it per sample).

Keys of every step: requires `points (N, 3 + C)`, `gt_boxes (G, 7 + C)`, `rng`; optional
`gt_boxes_seq` (list over t of (G_t, 7 + C)) and `gt_boxes_with_velocity` (bool: columns 7:9 of
every box array are the ground velocity (vx, vy), OpenPCDet's TRAIN_WITH_SPEED layout; they are
rotated, mirrored and scaled with the world, never translated); modifies `points` (xyz),
`gt_boxes` and every `gt_boxes_seq[t]` (centre, size, heading, velocity; any other extra column
is kept); adds or modifies `aug_matrix (4, 4) float64` (the accumulated A, identity before the
first step). No step drops, adds or reorders box rows, so the row-aligned `gt_names`,
`gt_obj_ids (G,)` and every `gt_names_seq[t]`, `gt_obj_ids_seq[t] (G_t,)` stay valid untouched
(a step that drops rows must drop the same rows of those keys). `gt_sampling` (first, as in
OpenPCDet) adds rows to all of them (``database_sampler``).
"""

from __future__ import annotations

import math
from functools import partial
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np

from ...config.keys import OPTIONAL, REQUIRED, Key, StepList, read
from .database_sampler import DataBaseSampler

__all__ = ["DataAugmentor", "apply_world_transform"]


def apply_world_transform(
    data_dict: Dict[str, Any],
    linear: np.ndarray,
    heading_fn: Callable,
    size_scale: float,
    translation: Optional[np.ndarray] = None,
) -> None:
    """Applies p -> linear p + translation (linear (3, 3), translation (3,) or None) to points and
    box centres, heading_fn to headings (radians), size_scale to box sizes, linear's xy block to
    box velocities (when `gt_boxes_with_velocity`), and left-multiplies the step into
    data_dict["aug_matrix"] (4, 4)."""
    lin = np.asarray(linear, dtype=np.float64)
    shift = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
    with_velocity = bool(data_dict.get("gt_boxes_with_velocity", False))
    pts = data_dict["points"]
    if pts.shape[0]:
        pts[:, :3] = (pts[:, :3].astype(np.float64) @ lin.T + shift).astype(pts.dtype)

    def boxes_op(boxes: np.ndarray) -> np.ndarray:
        boxes = boxes.copy()
        if boxes.shape[0]:
            boxes[:, :3] = (boxes[:, :3].astype(np.float64) @ lin.T + shift).astype(boxes.dtype)
            boxes[:, 3:6] *= size_scale
            boxes[:, 6] = heading_fn(boxes[:, 6])
            if with_velocity:
                vel = boxes[:, 7:9].astype(np.float64) @ lin[:2, :2].T
                boxes[:, 7:9] = vel.astype(boxes.dtype)
        return boxes

    if "gt_boxes" in data_dict:
        data_dict["gt_boxes"] = boxes_op(data_dict["gt_boxes"])
    if "gt_boxes_seq" in data_dict:
        data_dict["gt_boxes_seq"] = [boxes_op(b) for b in data_dict["gt_boxes_seq"]]
    step = np.eye(4)
    step[:3, :3] = lin
    step[:3, 3] = shift
    data_dict["aug_matrix"] = step @ data_dict.get("aug_matrix", np.eye(4))


class DataAugmentor:
    """Runs the DATA_AUGMENTOR.AUG_CONFIG_LIST steps (skipping DISABLE_AUG_LIST) in order."""

    # The keys of each step besides NAME and of DATA_AUGMENTOR (pcdet_ev.datasets.dataset_config
    # checks them; entries named in DISABLE_AUG_LIST are skipped unchecked).
    STEP_KEYS = {
        "random_world_flip": {
            "ALONG_AXIS_LIST": Key("list of 'x' / 'y'", ["x"], "mirror axes (each p = 0.5)"),
        },
        "random_world_rotation": {
            "WORLD_ROT_ANGLE": Key(
                "[lo, hi] or a number a (= [-a, a]) rad",
                [-math.pi / 4, math.pi / 4],
                "the rotation is uniform in it",
                "[-pi/4, pi/4]",
            ),
        },
        "random_world_scaling": {
            "WORLD_SCALE_RANGE": Key(
                "[lo, hi] float", [0.95, 1.05], "the scale is uniform in it (none below 1e-3 wide)"
            ),
        },
        "gt_sampling": {
            "DB_INFO_PATH": Key(
                "list of str", REQUIRED, "database pickles, relative to DATA_PATH (create_data.py)"
            ),
            "PREPARE": Key(
                "{filter_by_min_points: ['Class:N'], filter_by_difficulty: [..]}",
                {},
                "database filters",
            ),
            "SAMPLE_GROUPS": Key("list of 'Class:N'", REQUIRED, "objects wanted per class"),
            "NUM_POINT_FEATURES": Key("int", 5, "floats per stored point"),
            "DATABASE_WITH_FAKELIDAR": Key("bool", False, "only false"),
            "REMOVE_EXTRA_WIDTH": Key("[3] float", [0.0, 0.0, 0.0], "box growth for the removal"),
            "LIMIT_WHOLE_SCENE": Key("bool", False, "count the scene's own objects"),
            "USE_ROAD_PLANE": Key("bool", False, "only false (KITTI)"),
            "USE_SHARED_MEMORY": Key("bool", False, "only false"),
            "DB_DATA_PATH": Key("list of str", OPTIONAL, "shared-memory arrays; not read"),
            "BACKUP_DB_INFO": Key(
                "mapping", OPTIONAL, "OpenPCDet's multi-frame fallback; not read"
            ),
        },
        "random_world_translation": {
            "NOISE_TRANSLATE_STD": Key(
                "number or [sx, sy, sz] m",
                OPTIONAL,
                "N(0, std) shift per axis (OpenPCDet)",
                "STD's value",
            ),
            "STD": Key("number m", OPTIONAL, "the official Ev-3DOD name of NOISE_TRANSLATE_STD"),
        },
    }
    CONFIG_KEYS = {
        "DISABLE_AUG_LIST": Key("list of str", [], "step NAMEs skipped"),
        "AUG_CONFIG_LIST": StepList(
            Key("list of {NAME: step, ...}", [], "the augmentations, in order"),
            STEP_KEYS,
            disabled_key="DISABLE_AUG_LIST",
        ),
    }

    def __init__(
        self,
        augmentor_configs: Mapping,
        class_names: Sequence[str],
        root_path: Optional[Path] = None,
    ) -> None:
        self.class_names = list(class_names)
        self.root_path = root_path
        disabled = set(read(augmentor_configs, self.CONFIG_KEYS, "DISABLE_AUG_LIST") or [])
        self.data_augmentor_queue: List[Callable] = []
        steps = read(augmentor_configs, self.CONFIG_KEYS, "AUG_CONFIG_LIST") or []
        for i, cur_cfg in enumerate(steps):
            name = cur_cfg.get("NAME")
            if name in disabled:
                continue
            if name not in _STEPS:
                raise ValueError(
                    f"DATA_AUGMENTOR.AUG_CONFIG_LIST[{i}].NAME: unknown augmentation {name!r} "
                    f"(known: {sorted(_STEPS)})"
                )
            self.data_augmentor_queue.append(getattr(self, name)(config=cur_cfg))

    @classmethod
    def _step(cls, config: Mapping, step: str, key: str) -> Any:
        """A key of a step's config, or its declared default (STEP_KEYS)."""
        return read(config, cls.STEP_KEYS[step], key)

    @staticmethod
    def _rng(data_dict: Dict[str, Any]) -> np.random.Generator:
        rng = data_dict.get("rng")
        if rng is None:
            raise ValueError("data_dict['rng']: the augmentor needs a seeded numpy Generator")
        return rng

    def random_world_flip(
        self, data_dict: Optional[Dict] = None, config: Optional[Mapping] = None
    ) -> Any:
        if data_dict is None:
            axes = list(self._step(config, "random_world_flip", "ALONG_AXIS_LIST"))
            if not set(axes) <= {"x", "y"}:
                raise ValueError(f"random_world_flip.ALONG_AXIS_LIST: x and/or y, got {axes}")
            return partial(self.random_world_flip, config=config)
        rng = self._rng(data_dict)
        for axis in self._step(config, "random_world_flip", "ALONG_AXIS_LIST"):
            if rng.random() >= 0.5:
                continue
            if axis == "x":  # mirror across the x axis: y -> -y
                apply_world_transform(data_dict, np.diag([1.0, -1.0, 1.0]), np.negative, 1.0)
            else:  # mirror across the y axis: x -> -x
                apply_world_transform(
                    data_dict, np.diag([-1.0, 1.0, 1.0]), lambda h: np.pi - h, 1.0
                )
        return data_dict

    def random_world_rotation(
        self, data_dict: Optional[Dict] = None, config: Optional[Mapping] = None
    ) -> Any:
        if data_dict is None:
            return partial(self.random_world_rotation, config=config)
        rot = self._step(config, "random_world_rotation", "WORLD_ROT_ANGLE")
        if not isinstance(rot, (list, tuple)):
            rot = [-rot, rot]
        angle = float(self._rng(data_dict).uniform(rot[0], rot[1]))
        c, s = np.cos(angle), np.sin(angle)
        lin = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        apply_world_transform(data_dict, lin, lambda h: h + angle, 1.0)
        return data_dict

    def random_world_scaling(
        self, data_dict: Optional[Dict] = None, config: Optional[Mapping] = None
    ) -> Any:
        if data_dict is None:
            return partial(self.random_world_scaling, config=config)
        lo, hi = self._step(config, "random_world_scaling", "WORLD_SCALE_RANGE")
        if hi - lo < 1e-3:
            return data_dict
        scale = float(self._rng(data_dict).uniform(lo, hi))
        apply_world_transform(data_dict, np.eye(3) * scale, lambda h: h, scale)
        return data_dict

    def gt_sampling(
        self,
        data_dict: Optional[Dict] = None,
        config: Optional[Mapping] = None,
        sampler: Optional[DataBaseSampler] = None,
    ) -> Any:
        """Pastes database objects into the scene (``database_sampler``)."""
        if data_dict is None:
            if self.root_path is None:
                raise ValueError("gt_sampling: needs the data root (DATA_PATH) of DB_INFO_PATH")
            sampler = DataBaseSampler(self.root_path, config, self.class_names)
            return partial(self.gt_sampling, config=config, sampler=sampler)
        return sampler(data_dict)

    def random_world_translation(
        self, data_dict: Optional[Dict] = None, config: Optional[Mapping] = None
    ) -> Any:
        """Shifts the world by N(0, std) per axis: NOISE_TRANSLATE_STD (OpenPCDet; a number or
        [sx, sy, sz]) or STD (the official Ev-3DOD config's name; a number for all axes)."""
        if data_dict is None:
            self._translation_std(config)  # fail at construction, not in a worker
            return partial(self.random_world_translation, config=config)
        std = self._translation_std(config)
        shift = self._rng(data_dict).normal(0.0, 1.0, 3) * std
        apply_world_transform(data_dict, np.eye(3), lambda h: h, 1.0, translation=shift)
        return data_dict

    @staticmethod
    def _translation_std(config: Mapping) -> np.ndarray:
        """(3,) float64 standard deviations of the x, y, z shift."""
        value = config.get("NOISE_TRANSLATE_STD", config.get("STD"))
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            arr = np.full(1, np.nan)
        std = np.full(3, float(arr)) if arr.ndim == 0 else arr
        if std.shape != (3,) or not np.all(np.isfinite(std)) or np.any(std < 0):
            raise ValueError(
                "random_world_translation.NOISE_TRANSLATE_STD (or STD): expected a number or "
                f"3 numbers >= 0, got {value!r}"
            )
        return std

    def forward(self, data_dict: Dict[str, Any]) -> Dict[str, Any]:
        """Runs the configured steps (keys: see the module docstring)."""
        data_dict.setdefault("aug_matrix", np.eye(4))
        for step in self.data_augmentor_queue:
            data_dict = step(data_dict=data_dict)
        return data_dict

    __call__ = forward


_STEPS = {
    "gt_sampling",
    "random_world_flip",
    "random_world_rotation",
    "random_world_scaling",
    "random_world_translation",
}
