"""Strict MODEL and OPTIMIZATION keys at load (pcdet_ev.config.check_loaded_config).

A misspelled key in a model section, at its top or nested (a head's LOSS_CONFIG, TARGET_CONFIG,
ROI_GRID_POOL ...), or in OPTIMIZATION fails when a tool or `tools/print_config.py` loads the
config, in one line naming the file, the key path and the allowed keys: before any dataset or
tensor is built. Every shipped config passes.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from pcdet_ev.config import ROOT_DIR, ConfigError, cfg_from_yaml_file, check_loaded_config

MODELS = ROOT_DIR / "cfgs" / "ev_synth_models"
PRINT_CONFIG = ROOT_DIR / "tools" / "print_config.py"
SHIPPED = sorted((ROOT_DIR / "cfgs").rglob("*.yaml"))

# (config, where the typo goes, text the message starts with after the file, an allowed key)
TYPOS = {
    "MODEL": (
        "centerpoint_res.yaml",
        lambda m: m.update(DENSE_HAED={"NAME": "CenterHead"}),
        "MODEL: unknown key 'DENSE_HAED'",
        "DENSE_HEAD",
    ),
    "BACKBONE_3D": (
        "centerpoint_res.yaml",
        lambda m: m.BACKBONE_3D.update(CHANNEL=[8]),
        "MODEL.BACKBONE_3D: unknown key 'CHANNEL'",
        "CHANNELS",
    ),
    "BACKBONE_2D": (
        "centerpoint_res.yaml",
        lambda m: m.BACKBONE_2D.update(LAYER_NUM=[1]),
        "MODEL.BACKBONE_2D: unknown key 'LAYER_NUM'",
        "LAYER_NUMS",
    ),
    "DENSE_HEAD.LOSS_CONFIG": (
        "centerpoint_res.yaml",
        lambda m: m.DENSE_HEAD.LOSS_CONFIG.LOSS_WEIGHTS.update(cls_wieght=1.0),
        "MODEL.DENSE_HEAD.LOSS_CONFIG.LOSS_WEIGHTS: unknown key 'cls_wieght'",
        "cls_weight",
    ),
    "POST_PROCESSING": (
        "centerpoint_res.yaml",
        lambda m: m.POST_PROCESSING.update(RECALL_THRESH=[0.5]),
        "MODEL.POST_PROCESSING: unknown key 'RECALL_THRESH'",
        "RECALL_THRESH_LIST",
    ),
    "DENSE_HEAD.POST_PROCESSING.NMS_CONFIG": (
        "centerpoint_res.yaml",
        lambda m: m.DENSE_HEAD.POST_PROCESSING.NMS_CONFIG.update(NMS_THRES=0.1),
        "MODEL.DENSE_HEAD.POST_PROCESSING.NMS_CONFIG: unknown key 'NMS_THRES'",
        "NMS_THRESH",
    ),
    "ROI_HEAD.ROI_GRID_POOL": (
        "stage1_rcnn.yaml",
        lambda m: m.ROI_HEAD.ROI_GRID_POOL.update(GRID_SIZES=6),
        "MODEL.ROI_HEAD.ROI_GRID_POOL: unknown key 'GRID_SIZES'",
        "GRID_SIZE",
    ),
    "EVENT_ROI_HEAD": (
        "ev3dod.yaml",
        lambda m: m.EVENT_ROI_HEAD.update(MOTION_CONFIDENCES=True),
        "MODEL.EVENT_ROI_HEAD: unknown key 'MOTION_CONFIDENCES'",
        "MOTION_CONFIDENCE",
    ),
    "EVENT_ROI_HEAD.TARGET_CONFIG.GT_JITTER": (
        "ev3dod.yaml",
        lambda m: m.EVENT_ROI_HEAD.TARGET_CONFIG.GT_JITTER.update(COPY=2),
        "MODEL.EVENT_ROI_HEAD.TARGET_CONFIG.GT_JITTER: unknown key 'COPY'",
        "COPIES",
    ),
    "EVENT_ROI_HEAD.ROI_GRID_POOL.POOL_LAYERS": (
        "ev3dod.yaml",
        lambda m: m.EVENT_ROI_HEAD.ROI_GRID_POOL.POOL_LAYERS.x_conv3.update(NSAMPLES=[8, 8]),
        "MODEL.EVENT_ROI_HEAD.ROI_GRID_POOL.POOL_LAYERS.x_conv3: unknown key 'NSAMPLES'",
        "NSAMPLE",
    ),
    "EVENT_BACKBONE": (
        "ev3dod_small.yaml",
        lambda m: m.EVENT_BACKBONE.update(NUM_FILTER=[8]),
        "MODEL.EVENT_BACKBONE: unknown key 'NUM_FILTER'",
        "NUM_FILTERS",
    ),
}


@pytest.mark.parametrize("level", list(TYPOS))
def test_model_typo_at_each_level_fails_at_load_naming_the_file(level):
    name, typo, start, allowed = TYPOS[level]
    path = MODELS / name
    cfg = cfg_from_yaml_file(path)
    typo(cfg.MODEL)
    with pytest.raises(ConfigError) as err:
        check_loaded_config(cfg, where=str(path))
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: {start}"), message
    assert allowed in message.split("allowed", 1)[-1], message


def test_optimization_typo_fails_at_load():
    path = MODELS / "centerpoint_res.yaml"
    cfg = cfg_from_yaml_file(path)
    cfg.OPTIMIZATION.WEIGHT_DECAI = 0.01
    with pytest.raises(ConfigError, match=r"OPTIMIZATION: unknown key 'WEIGHT_DECAI' \(allowed: "):
        check_loaded_config(cfg, where=str(path))


@pytest.mark.parametrize("path", SHIPPED, ids=[str(p.relative_to(ROOT_DIR)) for p in SHIPPED])
def test_every_shipped_config_passes_the_load_check(path):
    check_loaded_config(cfg_from_yaml_file(path), where=str(path))


def test_unknown_model_names_load_and_fail_only_when_built(tmp_path):
    cfg = cfg_from_yaml_file(MODELS / "centerpoint_res.yaml")
    cfg.MODEL.NAME = "PVRCNNPlusPlus"
    cfg.MODEL.ANY_KEY = 1
    check_loaded_config(cfg)  # a DETECTOR pcdet_ev does not have: left to the builder
    cfg = cfg_from_yaml_file(MODELS / "centerpoint_res.yaml")
    cfg.MODEL.DENSE_HEAD.NAME = "AnchorHeadMulti"
    cfg.MODEL.DENSE_HEAD.ANCHOR_GENERATOR_CONFIG = []
    check_loaded_config(cfg)


def test_cli_rejects_a_nested_head_typo_in_one_line(tmp_path):
    path = tmp_path / "typo.yaml"
    path.write_text(
        textwrap.dedent(
            f"""
            _BASE_CONFIG_: {MODELS / "ev3dod.yaml"}
            MODEL:
              EVENT_ROI_HEAD:
                LOSS_CONFIG: {{SCORE_WEIGT: 2.0}}
            """
        ),
        encoding="utf-8",
    )
    res = subprocess.run(
        [sys.executable, str(PRINT_CONFIG), str(path)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
    assert f"{path}: MODEL.EVENT_ROI_HEAD.LOSS_CONFIG: unknown key 'SCORE_WEIGT'" in res.stderr
    assert "SCORE_WEIGHT" in res.stderr
