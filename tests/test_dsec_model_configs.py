"""The DSEC-3DOD model configs (cfgs/dsec_models/) on a fixture in the official DSEC-3DOD
layout: build, one training iteration, one eval forward (the synthetic configs run train.py /
test.py end to end and share every module and key)."""

from __future__ import annotations

import pytest
import torch
from helpers import (
    dsec_model_cfg,
    small_training_step,
    train_step_and_predict,
    write_dsec_fixture,
)

from pcdet_ev.config import ROOT_DIR
from pcdet_ev.datasets.dsec3dod import DSEC3DODDataset

DSEC_CONFIGS = sorted((ROOT_DIR / "cfgs" / "dsec_models").glob("*.yaml"))


@pytest.fixture(scope="module")
def dsec_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("dsec_models")
    write_dsec_fixture(root)
    return root


@pytest.mark.parametrize(
    "path", [p for p in DSEC_CONFIGS if p.stem != "stage1_dataset"], ids=lambda p: p.stem
)
def test_dsec_model_configs_build_train_and_predict(path, dsec_root):
    torch.set_num_threads(1)
    # The fixture's sensor size, scales 1.0 (why: dsec_model_cfg); the shipped SCORE_THRESH.
    cfg = dsec_model_cfg(path, dsec_root, score_thresh=None)
    small_training_step(cfg)
    first, preds, batch = train_step_and_predict(cfg, DSEC3DODDataset)
    assert first["pred_boxes"].shape[1] == 7
    if isinstance(preds[0], list):
        assert len(preds[0]) == batch["blind_times"].shape[1] == 10
