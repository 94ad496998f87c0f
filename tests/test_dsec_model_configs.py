"""The DSEC-3DOD model configs (cfgs/dsec_models/) on a fixture in the official DSEC-3DOD
layout: build, one training iteration, one eval forward (the synthetic configs run train.py /
test.py end to end and share every module and key)."""

from __future__ import annotations

import pytest
import torch
from helpers import dsec_model_cfg, small_training_step, write_dsec_fixture

from pcdet_ev.config import ROOT_DIR
from pcdet_ev.datasets import DatasetTemplate
from pcdet_ev.datasets.dsec3dod import DSEC3DODDataset
from pcdet_ev.models import build_network, load_data_to_gpu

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
    train_set = DSEC3DODDataset(
        dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES, training=True
    )
    torch.manual_seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), train_set)
    batch = load_data_to_gpu(DatasetTemplate.collate_batch([train_set[0]]), "cpu")
    ret, _, _ = model(batch)
    ret["loss"].backward()
    assert torch.isfinite(ret["loss"])
    model.eval()
    test_set = DSEC3DODDataset(
        dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES, training=False
    )
    batch = load_data_to_gpu(DatasetTemplate.collate_batch([test_set[0]]), "cpu")
    with torch.no_grad():
        preds, _ = model(batch)
    first = preds[0][0] if isinstance(preds[0], list) else preds[0]
    assert first["pred_boxes"].shape[1] == 7
    if isinstance(preds[0], list):
        assert len(preds[0]) == batch["blind_times"].shape[1] == 10
