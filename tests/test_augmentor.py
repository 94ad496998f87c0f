"""DataAugmentor: translation (an affine aug_matrix) and velocity columns stay consistent with the
points, the boxes at every t and the camera."""

import numpy as np
import pytest
from helpers import assert_same_corner_pixels, box_front, project_corners

from pcdet_ev.datasets.augmentor import DataAugmentor
from pcdet_ev.utils.calibration import Calibration

CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]
FULL_AUG = {
    "AUG_CONFIG_LIST": [
        {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x", "y"]},
        {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-0.78, 0.78]},
        {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.9, 1.1]},
        {"NAME": "random_world_translation", "NOISE_TRANSLATE_STD": [0.5, 0.5, 0.2]},
    ]
}
DT = 0.01  # label step (s)


def _calib() -> Calibration:
    return Calibration(
        np.array([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]]),
        np.array([[0, -1, 0, 0.1], [0, 0, -1, 1.6], [1, 0, 0, -1.2], [0, 0, 0, 1.0]]),
        (240, 320),
    )


def _moving_sample(rng: np.random.Generator, seed: int) -> dict:
    """Boxes (G, 9) [box 7, vx, vy] moving with their velocity over 10 label steps, with their
    object ids (G,) int64 beside them (the dataset layout)."""
    g = 6
    boxes = np.column_stack(
        [
            rng.uniform(12, 30, g),
            rng.uniform(-4, 4, g),
            rng.uniform(0.5, 1.0, g),
            rng.uniform(1, 4.5, g),
            rng.uniform(0.8, 2, g),
            rng.uniform(1.5, 1.8, g),
            rng.uniform(-np.pi, np.pi, g),
            rng.uniform(-15, 15, (g, 2)),
        ]
    )
    seq = []
    for t in range(10):
        b = boxes.copy()
        b[:, :2] += boxes[:, 7:9] * DT * t
        seq.append(b)
    return {
        "points": np.column_stack([rng.uniform(5, 40, (40, 3)), rng.uniform(0, 1, 40)]),
        "gt_boxes": boxes.copy(),
        "gt_boxes_seq": [b.copy() for b in seq],
        "gt_obj_ids": np.arange(1, g + 1),
        "gt_obj_ids_seq": [np.arange(1, g + 1) for _ in seq],
        "gt_boxes_with_velocity": True,
        "rng": np.random.default_rng(seed),
    }


def test_translation_is_affine_and_keeps_projections():
    """p' = A p with a translation part; projections with calib.transformed(A) are unchanged."""
    calib = _calib()
    aug = DataAugmentor(FULL_AUG, CLASSES)
    rng = np.random.default_rng(0)
    shifts = []
    for trial in range(20):
        d = _moving_sample(rng, trial)
        before = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in d.items()}
        before["gt_boxes_seq"] = [b.copy() for b in d["gt_boxes_seq"]]
        before["gt_obj_ids_seq"] = [b.copy() for b in d["gt_obj_ids_seq"]]
        d = aug.forward(d)
        A = d["aug_matrix"]
        np.testing.assert_array_equal(A[3], [0, 0, 0, 1])
        shifts.append(A[:3, 3])
        pts_h = np.column_stack([before["points"][:, :3], np.ones(len(before["points"]))])
        np.testing.assert_allclose(d["points"][:, :3], (pts_h @ A.T)[:, :3], atol=1e-9)
        aug_calib = calib.transformed(A)
        uvp0, _ = calib.lidar_to_img(before["points"])
        uvp1, _ = aug_calib.lidar_to_img(d["points"])
        np.testing.assert_allclose(uvp1, uvp0, atol=1e-6, rtol=0)
        for b0, b1 in zip(
            [before["gt_boxes"]] + before["gt_boxes_seq"], [d["gt_boxes"]] + d["gt_boxes_seq"]
        ):
            assert_same_corner_pixels(
                project_corners(aug_calib, b1), project_corners(calib, b0), 1e-6
            )
            front0 = np.column_stack([box_front(b0), np.ones(len(b0))]) @ A.T
            np.testing.assert_allclose(box_front(b1), front0[:, :3], atol=1e-9)
        # no row dropped or reordered: the ids still name the rows of their boxes
        for t in range(10):
            np.testing.assert_array_equal(d["gt_obj_ids_seq"][t], before["gt_obj_ids_seq"][t])
    shifts = np.array(shifts)
    # The translation really is drawn: spread near the configured std, z smaller than x / y.
    assert shifts[:, 0].std() > 0.2 and shifts[:, 2].std() < shifts[:, 0].std()


def test_velocity_follows_the_augmented_motion():
    """After any augmentation the velocity columns are still d(centre)/dt of the boxes."""
    aug = DataAugmentor(FULL_AUG, CLASSES)
    rng = np.random.default_rng(1)
    for trial in range(20):
        d = aug.forward(_moving_sample(rng, 100 + trial))
        seq = d["gt_boxes_seq"]
        for t in range(9):
            finite_diff = (seq[t + 1][:, :2] - seq[t][:, :2]) / DT
            np.testing.assert_allclose(finite_diff, seq[t][:, 7:9], atol=1e-6)
        np.testing.assert_allclose(d["gt_boxes"][:, 7:9], seq[0][:, 7:9], atol=1e-12)


def test_without_velocity_flag_extra_columns_are_kept():
    """Boxes without gt_boxes_with_velocity keep their extra columns 7: unchanged."""
    aug = DataAugmentor(FULL_AUG, CLASSES)
    d = _moving_sample(np.random.default_rng(2), 5)
    del d["gt_boxes_with_velocity"]
    extra = d["gt_boxes"][:, 7:].copy()
    d = aug.forward(d)
    np.testing.assert_array_equal(d["gt_boxes"][:, 7:], extra)


def test_translation_config_names_and_errors():
    """STD (the official Ev-3DOD key) equals NOISE_TRANSLATE_STD; bad values fail at build."""
    out = []
    for cfg in ({"STD": 0.5}, {"NOISE_TRANSLATE_STD": 0.5}, {"NOISE_TRANSLATE_STD": [0.5] * 3}):
        aug = DataAugmentor(
            {"AUG_CONFIG_LIST": [{"NAME": "random_world_translation", **cfg}]}, CLASSES
        )
        d = aug.forward(_moving_sample(np.random.default_rng(3), 7))
        out.append(d["aug_matrix"])
    np.testing.assert_array_equal(out[0], out[1])
    np.testing.assert_array_equal(out[0], out[2])
    for bad in ({}, {"STD": -1.0}, {"NOISE_TRANSLATE_STD": [0.5, 0.5]}, {"STD": "wide"}):
        with pytest.raises(ValueError, match="random_world_translation"):
            DataAugmentor({"AUG_CONFIG_LIST": [{"NAME": "random_world_translation", **bad}]}, [])
