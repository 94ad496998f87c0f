"""Ev-Waymo IMAGE_SCALE (image, K and event grids resized as the official loader) and the
pad_image processor step."""

from __future__ import annotations

import numpy as np
import pytest

from pcdet_ev.config import ROOT_DIR, cfg_from_list, cfg_from_yaml_file
from pcdet_ev.datasets import EvWaymoDataset
from pcdet_ev.datasets.image_resize import resize_bilinear, resize_nearest


def _dataset(root, **overrides) -> EvWaymoDataset:
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / "ev_synth_dataset.yaml")
    cfg_from_list(["DATA_PATH", str(root)], cfg)
    cfg.BLIND_TIMES = {"train": [0.0, 0.5], "test": [0.0, 0.5]}
    cfg.update(overrides)
    return EvWaymoDataset(
        dataset_cfg=cfg, class_names=["Vehicle", "Pedestrian", "Cyclist"], training=False
    )


def test_image_scale_resizes_image_calibration_and_event_grids(tiny_synth_root):
    full = _dataset(tiny_synth_root)[0]
    half = _dataset(tiny_synth_root, IMAGE_SCALE=0.5)[0]
    assert full["images"].shape == (3, 60, 80) and half["images"].shape == (3, 30, 40)
    np.testing.assert_allclose(half["images"], resize_bilinear(full["images"], 30, 40))
    assert tuple(half["image_shape"]) == (30, 40)
    np.testing.assert_allclose(half["calib_K"][:2], full["calib_K"][:2] * 0.5, rtol=1e-6)
    np.testing.assert_array_equal(half["T_cam_lidar"], full["T_cam_lidar"])
    assert half["event_voxels"].shape == (2, 5, 30, 40)
    np.testing.assert_array_equal(
        half["event_voxels"], resize_nearest(full["event_voxels"], 30, 40)
    )
    assert np.abs(half["event_voxels"][1]).sum() > 0


def test_pad_image_zero_pads_bottom_right(tiny_synth_root):
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / "ev_synth_dataset.yaml")
    steps = [{"NAME": "pad_image", "TARGET_SHAPE": [96, 64]}] + list(cfg.DATA_PROCESSOR)
    plain = _dataset(tiny_synth_root)[0]
    padded = _dataset(tiny_synth_root, DATA_PROCESSOR=steps)[0]
    assert padded["images"].shape == (3, 64, 96) and tuple(padded["image_shape"]) == (60, 80)
    np.testing.assert_array_equal(padded["images"][:, :60, :80], plain["images"])
    assert not padded["images"][:, 60:].any() and not padded["images"][:, :, 80:].any()
    assert padded["event_voxels"].shape == (2, 5, 64, 96)
    np.testing.assert_array_equal(padded["calib_K"], plain["calib_K"])
    with pytest.raises(ValueError, match="larger than TARGET_SHAPE"):
        _dataset(tiny_synth_root, DATA_PROCESSOR=[{"NAME": "pad_image", "TARGET_SHAPE": [40, 30]}])[
            0
        ]
    with pytest.raises(ValueError, match=r"TARGET_SHAPE: expected \[W, H\]"):
        _dataset(tiny_synth_root, DATA_PROCESSOR=[{"NAME": "pad_image", "TARGET_SHAPE": [40]}])


def test_bad_image_scale_names_the_key(tiny_synth_root):
    with pytest.raises(ValueError, match="IMAGE_SCALE: expected a positive number"):
        _dataset(tiny_synth_root, IMAGE_SCALE=0)
