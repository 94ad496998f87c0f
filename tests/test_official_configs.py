"""The official Ev-3DOD Stage-2 configs, unmodified, build as pcdet_ev models on roots in the
official layouts (the config translation of pcdet_ev.config.official).

With OFFICIAL_EV3DOD_TOOLS set to the official `Stage2/detection/tools` folder, the last test
builds every config of its `cfgs/det_model_cfgs/` too and prints the count (not run in CI: the
official repository is not part of this one)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import torch
from helpers import small_training_step, train_step_and_predict
from official_configs import (
    fixture_set_cfgs,
    write_official_configs,
    write_official_dsec_root,
    write_official_ev_waymo_root,
)

from pcdet_ev.config import ConfigError, ConfigFileNotFoundError, load_config
from pcdet_ev.config.official import MODULE_ALIASES, translate_official_config
from pcdet_ev.models import build_network
from pcdet_ev.registry import DATASET


@pytest.fixture(scope="module")
def official(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("official")
    return {
        "configs": write_official_configs(base / "Ev3DOD" / "Stage2" / "detection" / "tools"),
        "waymo": write_official_ev_waymo_root(base / "waymo"),
        "dsec": write_official_dsec_root(base / "dsec_data"),
    }


def build_and_run(path: Path, root: Path, dataset: str) -> tuple:
    """load_config with the fixture's --set pairs, one training step, one eval forward ->
    (config, printed lines)."""
    lines: list = []
    cfg = load_config(path, fixture_set_cfgs(dataset, root), report=lines.append)
    small_training_step(cfg)
    first, _, _ = train_step_and_predict(cfg, DATASET.get(cfg.DATA_CONFIG.DATASET))
    assert first["pred_boxes"].shape[1] == 7
    return cfg, lines


@pytest.mark.parametrize(
    "name, detector",
    [
        ("waymo/only-position.yaml", "Ev3DOD"),
        ("waymo/only-position-time.yaml", "Ev3DOD"),
        ("waymo/backbone-grid-roi-param-cls.yaml", "Ev3DOD"),
        ("waymo/1f.yaml", "Ev3DOD"),
        ("waymo/3f.yaml", "Ev3DOD"),
        ("waymo/1stage-nomm.yaml", "CenterPoint"),
        ("dsec/only-position-image0.5-event0.5.yaml", "Ev3DOD"),
    ],
)
def test_official_configs_build_train_and_predict(official, name, detector):
    dataset = name.split("/")[0]
    cfg, lines = build_and_run(official["configs"][name], official[dataset], dataset)
    assert cfg.MODEL.NAME == detector
    assert lines[0].startswith(f"{official['configs'][name]}: an official Ev-3DOD config, built")
    subs = [line for line in lines if line.startswith("  substituted: ")]
    assert subs and all("->" in line or "dropped" in line for line in subs)
    text = "\n".join(lines)
    if detector == "Ev3DOD":
        assert "MODEL.IMAGE_BACKBONE.NAME: MMDETFPN -> ResNetFPN" in text
        assert "the official weights will not fit this part" in text
        assert cfg.DATA_CONFIG.EVENTS.SOURCE == "voxel"  # the official loader's files
        assert cfg.MODEL.EVENT_ROI_HEAD.SCORE_FUSION == "sqrt"
    assert "note: DATA_CONFIG.DATA_PROCESSOR.pad_image: not needed" in text or name.endswith(
        ("3f.yaml", "nomm.yaml")
    )


def test_official_values_carried_onto_the_pcdet_ev_model(official):
    """The keys of the key map reach the modules: classes, range, point features, the official
    event head's losses and targets, TIME_INPUT from CenterPointMM_TIME, the dropped heads."""
    configs = official["configs"]
    cfg = load_config(configs["waymo/only-position.yaml"], report=lambda _: None)
    assert cfg.DATA_CONFIG.DATASET == "EvWaymoDataset"
    assert cfg.DATA_CONFIG.PROCESSED_DATA_TAG == "waymo_processed_data_v4"
    assert cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list == ["x", "y", "z"]
    assert [s.NAME for s in cfg.DATA_CONFIG.DATA_PROCESSOR] == [
        "mask_points_and_boxes_outside_range", "shuffle_points", "transform_points_to_voxels"
    ]  # fmt: skip
    assert [s.NAME for s in cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST][0] == (
        "random_world_flip"
    )
    head = cfg.MODEL.EVENT_ROI_HEAD
    assert head.NAME == "V3DEFHead" and head.get("TIME_INPUT", False) is False
    assert head.LOSS_CONFIG.SCORE_WEIGHT == 0.1 and head.LOSS_CONFIG.CODE_WEIGHTS == [1, 1, 1, 1]
    assert head.TARGET_CONFIG.ROI_PER_IMAGE == 128 and head.TARGET_CONFIG.CONF_IOU_HIGH == 0.75
    timed = load_config(configs["waymo/only-position-time.yaml"], report=lambda _: None)
    assert timed.MODEL.EVENT_ROI_HEAD.TIME_INPUT is True
    down = load_config(configs["waymo/backbone-grid-roi-param-cls.yaml"], report=lambda _: None)
    assert down.MODEL.EVENT_ROI_HEAD.TARGET_CONFIG.CONF_IOU_HIGH == 0.5
    multi = load_config(configs["waymo/3f.yaml"], report=lambda _: None)
    sep = multi.MODEL.DENSE_HEAD.SEPARATE_HEAD_CFG
    assert sep.HEAD_ORDER == ["center", "center_z", "dim", "rot"] and "iou" not in sep.HEAD_DICT
    dsec = load_config(configs["dsec/only-position-image0.5-event0.5.yaml"], report=lambda _: None)
    assert dsec.DATA_CONFIG.DATASET == "DSEC3DODDataset" and dsec.CLASS_NAMES == [
        "Vehicle", "Pedestrian"
    ]  # fmt: skip
    assert dsec.DATA_CONFIG.EVENT_SCALE == 0.5
    # --set applies to the translated config, in pcdet_ev's key names.
    got = load_config(configs["waymo/1f.yaml"], ["MODEL.EVENT_ROI_HEAD.FUSION", "lidar_only"],
                      report=lambda _: None)  # fmt: skip
    assert got.MODEL.EVENT_ROI_HEAD.FUSION == "lidar_only"


def test_strict_official_makes_each_substitution_an_error(official):
    path = official["configs"]["waymo/only-position.yaml"]
    with pytest.raises(ConfigError, match=r"--strict_official: \d+ substitution\(s\): .*MMDETFPN"):
        load_config(path, strict_official=True, report=lambda _: None)
    # A config with nothing substituted passes: the dataset config alone substitutes nothing
    # when gt_sampling is disabled and GT_POINT_NUM absent.
    data = official["configs"]["waymo/only-position.yaml"].parents[2] / "det_dataset_cfgs"
    cfg = load_config(data / "waymo_one_sweep_mm.yaml", strict_official=True,
                      report=lambda _: None)  # fmt: skip
    assert cfg.DATASET == "EvWaymoDataset" and "MODEL" not in cfg


def test_bad_official_configs_fail_in_one_line(official, tmp_path):
    import yaml

    src = official["configs"]["waymo/only-position.yaml"]
    raw = yaml.safe_load(src.read_text())
    tools = src.parents[3]
    bad = tools / "cfgs" / "det_model_cfgs" / "waymo" / "bad.yaml"
    raw["MODEL"]["ROI_HEAD"]["NAME"] = "LoGoHeadV9"
    bad.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match=r"MODEL.ROI_HEAD.NAME: 'LoGoHeadV9' is not an official"):
        load_config(bad, report=lambda _: None)
    raw["DATA_CONFIG"]["_BASE_CONFIG_"] = "cfgs/det_dataset_cfgs/dsec_five_sweep_mm.yaml"
    bad.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigFileNotFoundError, match=r"dsec_five_sweep_mm.yaml' not found"):
        load_config(bad, report=lambda _: None)
    with pytest.raises(ConfigError, match=r"MODEL.NAME: expected an official detector"):
        translate_official_config({"MODEL": {"NAME": "PVRCNN"},
                                   "DATA_CONFIG": {"DATASET": "WaymoTrainingDataset"}})  # fmt: skip


def test_alias_table_names_pcdet_ev_modules():
    """Every alias names a registered pcdet_ev module (or None: dropped)."""
    from pcdet_ev.models import detectors  # noqa: F401 (registers)
    from pcdet_ev.registry import REGISTRIES

    names = {n for reg in REGISTRIES.values() for n in reg.names()}
    for (section, official_name), alias in MODULE_ALIASES.items():
        assert alias.ours is None or alias.ours in names, (section, official_name, alias.ours)


@pytest.mark.skipif(
    not os.environ.get("OFFICIAL_EV3DOD_TOOLS"),
    reason="OFFICIAL_EV3DOD_TOOLS: the official Stage2/detection/tools folder",
)
def test_every_official_config(official, capsys):
    """Builds every official Stage-2 model config (one training step, one eval forward) and
    prints the count and each failure's line."""
    tools = Path(os.environ["OFFICIAL_EV3DOD_TOOLS"])
    paths = sorted((tools / "cfgs" / "det_model_cfgs").glob("*/*.yaml"))
    built, failed = [], []
    for path in paths:
        raw = path.read_text()
        dataset = "dsec" if "DSECTrainingDataset" in raw or "dsec_one" in raw else "waymo"
        try:
            cfg, lines = build_and_run(path, official[dataset], dataset)
            subs = sum(1 for line in lines if line.startswith("  substituted: "))
            built.append(f"{path.parent.name}/{path.name}: {cfg.MODEL.NAME}, {subs} substitutions")
        except Exception as err:  # noqa: BLE001 (the line is the result)
            failed.append(f"{path.parent.name}/{path.name}: {type(err).__name__}: {err}")
    with capsys.disabled():
        print(f"\nbuilt {len(built)} of {len(paths)} official configs")
        for line in built + failed:
            print("  " + line)
    assert len(built) >= 0.8 * len(paths)


def test_train_and_test_tools_run_an_official_config(official, tmp_path):
    """tools/train.py then tools/test.py --cfg_file <official config>, from another folder,
    with only the fixture's --set pairs; --strict_official stops train.py in one line."""
    from helpers import run_tool

    cfg = official["configs"]["waymo/only-position.yaml"]
    sets = fixture_set_cfgs("waymo", official["waymo"])
    sets += ["MODEL.EVENT_ROI_HEAD.TARGET_CONFIG.ROI_PER_IMAGE", "32"]
    common = ["--cfg_file", str(cfg), "--batch_size", "1", "--workers", "0", "--output_dir",
              str(tmp_path / "out"), "--no_progress", "--threads", "1"]  # fmt: skip
    train = run_tool("train.py", [*common, "--epochs", "2", "--set", *sets], tmp_path)
    assert train.returncode == 0, train.stderr[-2000:]
    assert "an official Ev-3DOD config, built as pcdet_ev's Ev3DOD" in train.stderr
    assert "substituted: MODEL.IMAGE_BACKBONE.NAME: MMDETFPN -> ResNetFPN" in train.stderr
    ckpt = tmp_path / "out" / "ckpt" / "checkpoint_epoch_2.pth"
    test = run_tool("test.py", [*common, "--ckpt", str(ckpt), "--set", *sets], tmp_path)
    assert test.returncode == 0, test.stderr[-2000:]
    assert "| ev3dod |" in test.stdout + test.stderr
    strict = run_tool("train.py", [*common, "--strict_official", "--set", *sets], tmp_path)
    assert strict.returncode != 0
    last = strict.stderr.strip().splitlines()[-1]
    assert re.search(
        r"--strict_official: \d+ substitution\(s\): MODEL.NAME: CenterPointMM -> Ev3DOD", last
    )


def test_the_alias_table_is_in_the_docs():
    """docs/CONFIGS.md "Official Ev-3DOD configs" lists every alias as MODULE_ALIASES has it."""
    from helpers import REPO

    text = (REPO / "docs" / "CONFIGS.md").read_text()
    for (section, name), alias in MODULE_ALIASES.items():
        ours = f"`{alias.ours}`" if alias.ours else "none"
        kind = "alias (note)" if alias.same else "substitution"
        fit = "yes" if alias.weights_fit else "no"
        row = f"| `{section}` | `{name}` | {ours} | {kind} | {fit} | {alias.what} |"
        assert row in text, row


def official_lidar_keys() -> list:
    """(key, shape, dtype) of an official CenterPointMM's LiDAR modules (tests/fixtures)."""
    from helpers import REPO

    rows = []
    path = REPO / "tests" / "fixtures" / "official_ev3dod_lidar_keys.txt"
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        key, shape, dtype = line.split("\t")
        dims = tuple(int(d) for d in shape.strip("()").split(",") if d.strip())
        rows.append((key, dims, getattr(torch, dtype.replace("torch.", ""))))
    return rows


def test_an_official_checkpoint_loads_the_modules_that_match(official, tmp_path):
    """A checkpoint with the official model's parameter names and shapes (built from the
    official code): the 3D / 2D backbones and the dense head load by renaming, every tensor
    where it belongs; the substituted modules' tensors are reported, never loaded."""
    sets = fixture_set_cfgs("waymo", official["waymo"])
    cfg = load_config(official["configs"]["waymo/only-position.yaml"], sets, report=print)
    ds = DATASET.get(cfg.DATA_CONFIG.DATASET)(
        dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES, training=False
    )
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds)
    gen = torch.Generator().manual_seed(0)
    state = {}
    for key, shape, dtype in official_lidar_keys():
        state[key] = (torch.randint(0, 9, shape, generator=gen) if dtype == torch.int64
                      else torch.randn(shape, generator=gen, dtype=dtype))  # fmt: skip
    state["camera.img_backbone.img_backbone.patch_embed.proj.weight"] = torch.randn(32, 3, 4, 4)
    state["lidar.roi_head_ev.shared_fc_layer.0.weight"] = torch.randn(128, 96)
    ckpt = tmp_path / "official.pth"
    torch.save({"epoch": 15, "it": 0, "model_state": state, "version": "al3d"}, ckpt)
    report = model.load_params_from_file(str(ckpt))
    own = model.state_dict()
    assert len(report["loaded"]) == 279 and not report["mismatched"]
    for key, _, _ in official_lidar_keys():
        ours = "global_step" if key == "lidar.global_step" else key
        for theirs, mine in (("lidar.backbone3d.", "backbone_3d."),
                             ("lidar.backbone2d.", "backbone_2d."),
                             ("lidar.dense_head.", "dense_head.")):  # fmt: skip
            ours = ours.replace(theirs, mine)
        assert torch.equal(own[ours], state[key]), key
    assert "camera.img_backbone.* (1 tensors)" in report["unexpected"]
    assert "lidar.roi_head_ev.* (1 tensors)" in report["unexpected"]
    assert any(k.startswith("image_backbone.") for k in report["missing"])
    assert not any(k.startswith(("backbone_3d.", "backbone_2d.", "dense_head.")) for k in
                   report["missing"])  # fmt: skip
    # For evaluation a partial load is refused: the substituted modules have no weights.
    with pytest.raises(ValueError, match="does not match the model"):
        model.load_params_for_eval(str(ckpt))
