"""Strict DATA_CONFIG keys (pcdet_ev.datasets.dataset_config) and a real GENERATOR section.

A misspelled key at any level of a dataset config fails with one line naming the file, the key
path and the allowed keys: when the dataset is built, when a tool or `tools/print_config.py`
loads the config, and when the generator reads GENERATOR. Every shipped config passes.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from pcdet_ev.config import ROOT_DIR, ConfigError, cfg_from_yaml_file
from pcdet_ev.datasets import DSEC3DODDataset, EvWaymoDataset
from pcdet_ev.datasets.dataset_config import check_config_keys, check_dataset_cfg
from pcdet_ev.datasets.synthetic.__main__ import main as synth_main
from pcdet_ev.datasets.synthetic.generate import GeneratorConfig
from pcdet_ev.datasets.synthetic.writer import sequence_names, write_dataset
from pcdet_ev.registry import DATASET

EV_SYNTH = ROOT_DIR / "cfgs" / "dataset_configs" / "ev_synth_dataset.yaml"
PRINT_CONFIG = ROOT_DIR / "tools" / "print_config.py"
SHIPPED = sorted((ROOT_DIR / "cfgs").rglob("*.yaml"))


def _data_cfg(cfg):
    return cfg.DATA_CONFIG if "DATA_CONFIG" in cfg else cfg


def _write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


# (where the typo goes, the key path in the message, an allowed key the message lists)
TYPOS = {
    "top level": (lambda dc: dc.update(DATA_PATHS="x"), "DATA_CONFIG.DATA_PATHS", "DATA_PATH"),
    "EVENTS": (lambda dc: dc.EVENTS.update(NUM_BIN=10), "DATA_CONFIG.EVENTS.NUM_BIN", "NUM_BINS"),
    "DATA_PROCESSOR entry": (
        lambda dc: dc.DATA_PROCESSOR[2].update(MAX_POINTS_PER_VOXELS=5),
        "DATA_CONFIG.DATA_PROCESSOR[2].MAX_POINTS_PER_VOXELS",
        "MAX_POINTS_PER_VOXEL",
    ),
    "DATA_AUGMENTOR entry": (
        lambda dc: dc.DATA_AUGMENTOR.AUG_CONFIG_LIST[1].update(WORLD_ROT_ANGEL=[-1, 1]),
        "DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST[1].WORLD_ROT_ANGEL",
        "WORLD_ROT_ANGLE",
    ),
    "DATA_AUGMENTOR": (
        lambda dc: dc.DATA_AUGMENTOR.update(DISABLE_AUG=[]),
        "DATA_CONFIG.DATA_AUGMENTOR.DISABLE_AUG",
        "DISABLE_AUG_LIST",
    ),
    "POINT_FEATURE_ENCODING": (
        lambda dc: dc.POINT_FEATURE_ENCODING.update(used_features=["x"]),
        "DATA_CONFIG.POINT_FEATURE_ENCODING.used_features",
        "used_feature_list",
    ),
    "GENERATOR": (
        lambda dc: dc.GENERATOR.update(FRAME=3),
        "DATA_CONFIG.GENERATOR.FRAME",
        "FRAMES",
    ),
    "mode value": (
        lambda dc: dc.DATA_SPLIT.update(val="val"),
        "DATA_CONFIG.DATA_SPLIT.val",
        "test",
    ),
}


def _assert_one_line(message: str, key_path: str, allowed: str) -> None:
    assert "\n" not in message
    assert f"{key_path}: unknown key" in message, message
    assert "allowed: " in message and allowed in message, message


@pytest.mark.parametrize("level", list(TYPOS))
def test_typo_at_each_level_fails_when_built(level):
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "ev_synth_models" / "centerpoint_voxel.yaml")
    typo, key_path, allowed = TYPOS[level]
    typo(cfg.DATA_CONFIG)
    with pytest.raises(ConfigError) as err:
        EvWaymoDataset(
            dataset_cfg=cfg.DATA_CONFIG,
            class_names=cfg.CLASS_NAMES,
            training=True,
            include_infos=False,
        )
    _assert_one_line(str(err.value), key_path, allowed)


@pytest.mark.parametrize("level", list(TYPOS))
def test_typo_at_each_level_fails_at_load_naming_the_file(level):
    path = ROOT_DIR / "cfgs" / "ev_synth_models" / "centerpoint_voxel.yaml"
    cfg = cfg_from_yaml_file(path)
    typo, key_path, allowed = TYPOS[level]
    typo(cfg.DATA_CONFIG)
    with pytest.raises(ConfigError) as err:
        check_config_keys(cfg, where=str(path))
    assert str(err.value).startswith(f"{path}: {key_path}: ")
    _assert_one_line(str(err.value), key_path, allowed)


def test_dsec_event_keys_are_its_own():
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / "dsec3dod_dataset.yaml")
    check_dataset_cfg(DSEC3DODDataset, cfg)
    cfg.EVENTS.SENSOR_SIZ = [480, 640]
    with pytest.raises(ConfigError, match=r"DATA_CONFIG.EVENTS.SENSOR_SIZ: unknown key .*"):
        DSEC3DODDataset(dataset_cfg=cfg, class_names=["Vehicle"], training=False)
    # Ev-Waymo has no DSEC keys.
    ev = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / "ev_waymo_dataset.yaml")
    ev.EVENTS.SENSOR_SIZE = [480, 640]
    with pytest.raises(ConfigError, match=r"EVENTS.SENSOR_SIZE: unknown key"):
        check_dataset_cfg(EvWaymoDataset, ev)


def test_disabled_augmentation_is_not_checked_and_unknown_step_fails():
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / "ev_waymo_dataset.yaml")
    noise = {"NAME": "random_local_noise", "LOCAL_ROT_RANGE": [-0.1, 0.1]}
    cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST.insert(0, noise)
    with pytest.raises(
        ConfigError, match=r"AUG_CONFIG_LIST\[0\].NAME: unknown step 'random_local_noise'"
    ):
        check_dataset_cfg(EvWaymoDataset, cfg)
    cfg.DATA_AUGMENTOR.DISABLE_AUG_LIST = ["random_local_noise"]
    check_dataset_cfg(EvWaymoDataset, cfg)
    # gt_sampling is a step: its keys are checked (a misspelt one fails)
    gt_sampling = {
        "NAME": "gt_sampling",
        "DB_INFO_PATH": ["db.pkl"],
        "SAMPLE_GROUP": ["Vehicle:15"],
    }
    cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST.insert(0, gt_sampling)
    with pytest.raises(ConfigError, match=r"unknown key 'SAMPLE_GROUP'"):
        check_dataset_cfg(EvWaymoDataset, cfg)


def test_openpcdet_dataset_keys_are_accepted():
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / "ev_waymo_dataset.yaml")
    cfg.update(
        PROCESSED_DATA_TAG="waymo_processed_data_v0_5_0",
        SAMPLED_INTERVAL={"train": 5, "test": 1},
        FILTER_EMPTY_BOXES_FOR_TRAIN=True,
        DISABLE_NLZ_FLAG_ON_POINTS=True,
        USE_SHARED_MEMORY=False,
        SHARED_MEMORY_FILE_LIMIT=35000,
    )
    cfg.DATA_PROCESSOR[0].FILTER_Z = False
    EvWaymoDataset(dataset_cfg=cfg, class_names=["Vehicle"], training=True, include_infos=False)


def test_unknown_dataset_class_loads_and_prints_unchecked(tmp_path):
    path = _write(
        tmp_path / "waymo.yaml",
        """
        DATASET: WaymoDataset
        PROCESSED_DATA_TAG: waymo_processed_data_v0_5_0
        ANY_KEY_AT_ALL: 1
        """,
    )
    res = subprocess.run(
        [sys.executable, str(PRINT_CONFIG), str(path)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    assert "ANY_KEY_AT_ALL: 1" in res.stdout
    with pytest.raises(ConfigError, match=r"unknown DATASET 'WaymoDataset' \(known: .*EvWaymo"):
        DATASET.build(cfg_from_yaml_file(path), key_path="DATA_CONFIG", class_names=["Vehicle"])


def test_cli_rejects_a_typo_in_one_line_naming_the_file(tmp_path):
    path = _write(
        tmp_path / "typo.yaml",
        f"""
        DATA_CONFIG:
          _BASE_CONFIG_: {EV_SYNTH}
          EVENTS: {{NUM_BIN: 10}}
        """,
    )
    res = subprocess.run(
        [sys.executable, str(PRINT_CONFIG), str(path)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
    assert f"{path}: DATA_CONFIG.EVENTS.NUM_BIN: unknown key 'NUM_BIN'" in res.stderr
    assert "NUM_BINS" in res.stderr


def test_describe_prints_a_datasets_nested_keys(tmp_path):
    res = subprocess.run(
        [sys.executable, str(PRINT_CONFIG), "--describe", "EvWaymoDataset"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("[DATASET] EvWaymoDataset")
    expected = [
        "  EVENTS: ",
        "    NUM_BINS: ",
        "    - NAME: transform_points_to_voxels",
        "        MAX_POINTS_PER_VOXEL: ",
        "    FRAMES: ",
        "    src_feature_list: ",
    ]
    for line in expected:
        assert f"\n{line}" in res.stdout, line


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(ROOT_DIR)))
def test_every_shipped_config_passes_the_key_check(path):
    cfg = cfg_from_yaml_file(path)
    check_config_keys(cfg, where=str(path))
    data_cfg = _data_cfg(cfg)
    cls = DATASET.get(data_cfg.DATASET)
    check_dataset_cfg(cls, data_cfg)
    if cls is EvWaymoDataset:  # builds without data; DSEC3DODDataset reads its split file
        for training in (True, False):
            EvWaymoDataset(
                dataset_cfg=copy.deepcopy(data_cfg),
                class_names=["Vehicle"],
                training=training,
                include_infos=False,
            )


# --------------------------------------------------------------------------- GENERATOR

TINY = dict(seed=3, frames=1, shape=(16, 24), substeps=1)


def _tiny_cfg(tmp_path: Path, extra: str = "") -> Path:
    return _write(
        tmp_path / "tiny_synth.yaml",
        f"""
        _BASE_CONFIG_: {EV_SYNTH}
        GENERATOR:
          SEQUENCES: {{train: 1, val: 0}}
          FRAMES: {TINY["frames"]}
          SEED: {TINY["seed"]}
          IMAGE_SHAPE: [{TINY["shape"][0]}, {TINY["shape"][1]}]
          MAX_SUBSTEPS: {TINY["substeps"]}
        {extra}
        """,
    )


def _png_size(path: str) -> tuple:
    from PIL import Image

    with Image.open(path) as img:
        return img.size  # (W, H)


def test_generate_from_cfg_uses_generator_and_matches_the_writer(tmp_path):
    cfg = _tiny_cfg(tmp_path)
    out = tmp_path / "from_cfg"
    stats = synth_main(["--cfg", str(cfg), "--out", str(out), "--workers", "1", "--quiet"])
    (seq,) = sequence_names(TINY["seed"], 1)
    assert list(stats) == [seq]
    images = sorted(os.listdir(out / seq / "image_0"))
    assert images == ["0000.png"]
    assert _png_size(str(out / seq / "image_0" / "0000.png")) == (24, 16)
    # The same bytes as the writer called with the same settings.
    ref = tmp_path / "ref"
    config = GeneratorConfig(image_shape=TINY["shape"], max_substeps=TINY["substeps"])
    write_dataset(str(ref), 1, TINY["frames"], TINY["seed"], 1, 0, config=config, progress=False)
    for sub, name in (("lidar_fov", "0000.npy"), ("image_0", "0000.png")):
        assert (out / seq / sub / name).read_bytes() == (ref / seq / sub / name).read_bytes()
    with np.load(out / seq / "raw_events" / "0000.npz") as a:
        with np.load(ref / seq / "raw_events" / "0000.npz") as b:
            np.testing.assert_array_equal(a["data"], b["data"])


def test_flags_override_generator(tmp_path):
    cfg = _tiny_cfg(tmp_path)
    out = tmp_path / "override"
    argv = ["--cfg", str(cfg), "--out", str(out), "--workers", "1", "--quiet",
            "--seed", "4", "--frames", "2", "--width", "32"]  # fmt: skip
    stats = synth_main(argv)
    (seq,) = sequence_names(4, 1)
    assert list(stats) == [seq]
    assert sorted(os.listdir(out / seq / "image_0")) == ["0000.png", "0001.png"]
    assert _png_size(str(out / seq / "image_0" / "0000.png")) == (32, 16)


@pytest.mark.parametrize(
    "extra, fragment",
    [
        ("  FRAME: 2", "GENERATOR.FRAME: unknown key 'FRAME' for EvWaymoDataset (allowed: FRAMES"),
        ("  SEQUENCES: {train: 1, vall: 1}", "GENERATOR.SEQUENCES.vall: unknown key"),
        ("  IMAGE_SHAPE: [16]", "GENERATOR.IMAGE_SHAPE: expected [H, W] ints >= 8"),
        ("  ORACLE: 1", "GENERATOR.ORACLE: expected true or false"),
    ],
)
def test_generator_keys_are_strict(tmp_path, extra, fragment):
    cfg = _tiny_cfg(tmp_path)
    text = cfg.read_text(encoding="utf-8")
    key = extra.split(":")[0].strip()
    lines = [ln for ln in text.splitlines() if not ln.strip().startswith(f"{key}:")]
    cfg.write_text("\n".join(lines) + "\n" + extra + "\n", encoding="utf-8")
    with pytest.raises(ConfigError) as err:
        synth_main(["--cfg", str(cfg), "--out", str(tmp_path / "never"), "--quiet"])
    message = str(err.value)
    assert message.startswith(f"{cfg}: ") and fragment in message and "\n" not in message
    assert not (tmp_path / "never").exists()


def test_generator_without_a_section_is_an_error(tmp_path):
    path = ROOT_DIR / "cfgs" / "dataset_configs" / "ev_waymo_dataset.yaml"
    with pytest.raises(ConfigError, match="no GENERATOR section"):
        synth_main(["--cfg", str(path), "--out", str(tmp_path / "never"), "--quiet"])


def test_generator_defaults_are_the_declared_ones():
    """The CLI's DEFAULTS come from GENERATOR_KEYS; HFOV_DEG and MAX_SUBSTEPS are also
    GeneratorConfig's own defaults (the library's), so the two must agree."""
    from pcdet_ev.config.keys import read
    from pcdet_ev.datasets.dataset_config import GENERATOR_KEYS
    from pcdet_ev.datasets.synthetic.__main__ import DEFAULTS
    from pcdet_ev.datasets.synthetic.generate import GeneratorConfig

    assert read(None, GENERATOR_KEYS, "HFOV_DEG") == GeneratorConfig.hfov_deg
    assert read(None, GENERATOR_KEYS, "MAX_SUBSTEPS") == GeneratorConfig.max_substeps
    assert read(None, GENERATOR_KEYS, "VERSION") == GeneratorConfig.generator
    assert DEFAULTS == {
        "version": 1,
        "label_frame": None,
        "sequences": 64,
        "val": None,
        "frames": 20,
        "seed": 0,
        "height": 240,
        "width": 320,
        "hfov_deg": GeneratorConfig.hfov_deg,
        "max_substeps": GeneratorConfig.max_substeps,
        "oracle": False,
        "voxels": False,
    }
