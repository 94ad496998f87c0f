"""pcdet_ev.config: _BASE_CONFIG_ resolution, --set rules, logging, saving, the CLI."""

from __future__ import annotations

import importlib
import logging
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml
from easydict import EasyDict

import pcdet_ev.config as config_mod
from pcdet_ev.config import (
    ConfigError,
    ConfigFileNotFoundError,
    cfg_from_list,
    cfg_from_yaml_file,
    import_custom_modules,
    log_config_to_file,
    save_config_to_file,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
PRINT_CONFIG = REPO_ROOT / "tools" / "print_config.py"


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text).lstrip("\n"))
    return path


def one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert "\n" not in msg, msg
    return msg


@pytest.fixture
def search_root(tmp_path, monkeypatch):
    """A fake repo root with a cfgs/ folder, used as the fallback lookup instead of the repo."""
    root = tmp_path / "fake_repo"
    (root / "cfgs").mkdir(parents=True)
    monkeypatch.setattr(config_mod.loader, "CONFIG_SEARCH_ROOTS", [root, root / "cfgs"])
    return root


# --------------------------------------------------------------------------- _BASE_CONFIG_


def test_base_relative_to_including_file(tmp_path, monkeypatch):
    write(tmp_path / "cfgs" / "data" / "base.yaml", "A: 1\nB: {x: 1, y: 2}\n")
    top = write(
        tmp_path / "cfgs" / "models" / "top.yaml",
        """
        _BASE_CONFIG_: ../data/base.yaml
        B: {y: 20}
        C: 3
        """,
    )
    monkeypatch.chdir(tmp_path)  # '../data/base.yaml' from cwd would not exist
    cfg = cfg_from_yaml_file(top)
    assert cfg == {"A": 1, "B": {"x": 1, "y": 20}, "C": 3}
    assert isinstance(cfg, EasyDict) and cfg.B.y == 20
    assert "_BASE_CONFIG_" not in cfg


def test_nested_bases_three_deep_each_relative_to_its_own_file(tmp_path):
    write(tmp_path / "a" / "b" / "c" / "base0.yaml", "L0: 0\nV: {k0: 0, k1: 0, k2: 0, k3: 0}\n")
    write(
        tmp_path / "a" / "b" / "base1.yaml",
        "_BASE_CONFIG_: c/base0.yaml\nL1: 1\nV: {k1: 1, k2: 1, k3: 1}\n",
    )
    write(tmp_path / "a" / "base2.yaml", "_BASE_CONFIG_: b/base1.yaml\nL2: 2\nV: {k2: 2, k3: 2}\n")
    top = write(tmp_path / "top.yaml", "_BASE_CONFIG_: a/base2.yaml\nV: {k3: 3}\n")
    cfg = cfg_from_yaml_file(top)
    assert cfg == {"L0": 0, "L1": 1, "L2": 2, "V": {"k0": 0, "k1": 1, "k2": 2, "k3": 3}}


def test_base_inside_nested_key(tmp_path):
    write(
        tmp_path / "dataset_configs" / "ds.yaml",
        """
        DATASET: EvSynthDataset
        POINT_CLOUD_RANGE: [-10, -10, -2, 10, 10, 4]
        DATA_PROCESSOR:
          - {NAME: mask_points_and_boxes_outside_range, REMOVE_OUTSIDE_BOXES: true}
          - {NAME: shuffle_points, SHUFFLE_ENABLED: {train: true, test: false}}
        SAMPLED_INTERVAL: {train: 5, test: 1}
        """,
    )
    top = write(
        tmp_path / "model.yaml",
        """
        CLASS_NAMES: [Vehicle]
        DATA_CONFIG:
          _BASE_CONFIG_: dataset_configs/ds.yaml
          SAMPLED_INTERVAL: {train: 1}
          DATA_PROCESSOR:
            - {NAME: shuffle_points, SHUFFLE_ENABLED: {train: false, test: false}}
        MODEL: {NAME: Ev3DOD}
        """,
    )
    cfg = cfg_from_yaml_file(top)
    dc = cfg.DATA_CONFIG
    assert dc.DATASET == "EvSynthDataset"
    assert dc.SAMPLED_INTERVAL == {"train": 1, "test": 1}
    # Lists replace whole, as in OpenPCDet: the processor list is the including file's only.
    assert [p.NAME for p in dc.DATA_PROCESSOR] == ["shuffle_points"]
    assert dc.DATA_PROCESSOR[0].SHUFFLE_ENABLED.train is False  # list items are EasyDicts
    assert "_BASE_CONFIG_" not in dc
    assert list(cfg) == ["CLASS_NAMES", "DATA_CONFIG", "MODEL"]


def test_lists_replaced_not_merged_and_dicts_merged_deeply(tmp_path):
    write(
        tmp_path / "base.yaml",
        """
        LIST: [1, 2, 3]
        OUTER: {INNER: {a: 1, b: [1, 2]}, keep: x}
        """,
    )
    top = write(
        tmp_path / "top.yaml",
        "_BASE_CONFIG_: base.yaml\nLIST: [9]\nOUTER: {INNER: {b: []}}\n",
    )
    cfg = cfg_from_yaml_file(top)
    assert cfg.LIST == [9]
    assert cfg.OUTER == {"INNER": {"a": 1, "b": []}, "keep": "x"}


def test_base_found_via_repo_root_and_cfgs_fallback(tmp_path, search_root):
    write(search_root / "cfgs" / "dataset_configs" / "ds_unique.yaml", "FROM_ROOT: 1\n")
    write(search_root / "cfgs" / "other_unique.yaml", "FROM_CFGS: 2\n")
    top = write(
        tmp_path / "elsewhere" / "top.yaml",
        """
        DATA_CONFIG: {_BASE_CONFIG_: cfgs/dataset_configs/ds_unique.yaml}
        EXTRA: {_BASE_CONFIG_: other_unique.yaml}
        """,
    )
    cfg = cfg_from_yaml_file(top)
    assert cfg == {"DATA_CONFIG": {"FROM_ROOT": 1}, "EXTRA": {"FROM_CFGS": 2}}


def test_including_dir_wins_over_search_roots(tmp_path, search_root):
    write(search_root / "cfgs" / "same.yaml", "WHO: cfgs\n")
    write(search_root / "same.yaml", "WHO: root\n")
    write(tmp_path / "dir" / "same.yaml", "WHO: local\n")
    top = write(tmp_path / "dir" / "top.yaml", "_BASE_CONFIG_: same.yaml\n")
    assert cfg_from_yaml_file(top).WHO == "local"
    (tmp_path / "dir" / "same.yaml").unlink()
    assert cfg_from_yaml_file(top).WHO == "root"
    (search_root / "same.yaml").unlink()
    assert cfg_from_yaml_file(top).WHO == "cfgs"


def test_default_search_roots_are_the_repo():
    assert config_mod.ROOT_DIR == REPO_ROOT
    assert (config_mod.ROOT_DIR / "pcdet_ev" / "config" / "loader.py").is_file()
    assert config_mod.CONFIG_SEARCH_ROOTS == [REPO_ROOT, REPO_ROOT / "cfgs"]


def test_cwd_is_irrelevant(tmp_path, monkeypatch, search_root):
    write(tmp_path / "cfg_dir" / "base.yaml", "WHO: right\n")
    top = write(tmp_path / "cfg_dir" / "top.yaml", "_BASE_CONFIG_: base.yaml\n")
    decoy = tmp_path / "decoy"
    write(decoy / "base.yaml", "WHO: cwd\n")
    monkeypatch.chdir(decoy)
    assert cfg_from_yaml_file(top).WHO == "right"
    (tmp_path / "cfg_dir" / "base.yaml").unlink()
    # Only in cwd: not found, cwd is never searched for bases.
    with pytest.raises(ConfigError, match="not found"):
        cfg_from_yaml_file(top)


def test_top_level_file_relative_to_cwd_or_search_roots(tmp_path, monkeypatch, search_root):
    write(search_root / "cfgs" / "models" / "m.yaml", "M: 1\n")
    monkeypatch.chdir(tmp_path)
    assert cfg_from_yaml_file("cfgs/models/m.yaml").M == 1  # via the repo root
    assert cfg_from_yaml_file("models/m.yaml").M == 1  # via cfgs/
    write(tmp_path / "models" / "m.yaml", "M: 2\n")
    assert cfg_from_yaml_file("models/m.yaml").M == 2  # a path the user typed: cwd first
    with pytest.raises(ConfigFileNotFoundError) as info:
        cfg_from_yaml_file("models/nope.yaml")
    assert "models/nope.yaml" in one_line(info.value)
    assert isinstance(info.value, FileNotFoundError)


def test_diamond_include_is_not_a_cycle(tmp_path):
    write(tmp_path / "common.yaml", "C: 1\n")
    top = write(
        tmp_path / "top.yaml",
        "A: {_BASE_CONFIG_: common.yaml}\nB: {_BASE_CONFIG_: common.yaml, D: 2}\n",
    )
    cfg = cfg_from_yaml_file(top)
    assert cfg == {"A": {"C": 1}, "B": {"C": 1, "D": 2}}
    cfg.A.C = 5
    assert cfg.B.C == 1  # the two copies are separate objects


def test_yaml_aliases_do_not_share_state_after_merge(tmp_path):
    write(tmp_path / "base.yaml", "A: &anchor {k: 1}\nB: *anchor\n")
    top = write(tmp_path / "top.yaml", "_BASE_CONFIG_: base.yaml\nB: {k: 2}\n")
    cfg = cfg_from_yaml_file(top)
    assert cfg.A.k == 1 and cfg.B.k == 2


def test_none_switches_a_section_off_and_can_be_filled_in(tmp_path):
    write(tmp_path / "base.yaml", "ROI_HEAD: {NAME: X}\nDENSE_HEAD: null\n")
    top = write(
        tmp_path / "top.yaml", "_BASE_CONFIG_: base.yaml\nROI_HEAD: null\nDENSE_HEAD: {NAME: Y}\n"
    )
    cfg = cfg_from_yaml_file(top)
    assert cfg.ROI_HEAD is None and cfg.DENSE_HEAD == {"NAME": "Y"}


def test_scientific_float_without_dot_is_a_float(tmp_path):
    cfg = cfg_from_yaml_file(write(tmp_path / "c.yaml", "LR: 1e-3\nWD: 5E+2\nS: '1e-3'\nT: 1x3\n"))
    assert cfg.LR == pytest.approx(0.001) and isinstance(cfg.LR, float)
    assert cfg.WD == 500.0
    assert cfg.S == "1e-3" and cfg.T == "1x3"


def test_empty_file_is_an_empty_config(tmp_path):
    assert cfg_from_yaml_file(write(tmp_path / "e.yaml", "# only a comment\n")) == {}


# --------------------------------------------------------------------------- load errors


def test_missing_base_names_including_file_value_and_paths_tried(tmp_path, search_root):
    top = write(tmp_path / "top.yaml", "DATA_CONFIG:\n  _BASE_CONFIG_: nowhere/missing_x.yaml\n")
    with pytest.raises(ConfigFileNotFoundError) as info:
        cfg_from_yaml_file(top)
    msg = one_line(info.value)
    assert str(top) in msg
    assert "nowhere/missing_x.yaml" in msg
    assert "DATA_CONFIG._BASE_CONFIG_" in msg
    for tried in (tmp_path, search_root, search_root / "cfgs"):
        assert str(tried / "nowhere" / "missing_x.yaml") in msg
    assert isinstance(info.value, ValueError)


def test_cycle_names_the_chain(tmp_path):
    a = write(tmp_path / "a.yaml", "_BASE_CONFIG_: b.yaml\nA: 1\n")
    b = write(tmp_path / "b.yaml", "_BASE_CONFIG_: a.yaml\nB: 1\n")
    with pytest.raises(ConfigError) as info:
        cfg_from_yaml_file(a)
    msg = one_line(info.value)
    assert "cycle" in msg
    assert f"{a} -> {b} -> {a}" in msg


def test_self_include_in_nested_key_is_a_cycle(tmp_path):
    a = write(tmp_path / "a.yaml", "X:\n  _BASE_CONFIG_: a.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        cfg_from_yaml_file(a)


def test_yaml_syntax_error_names_file_and_line(tmp_path):
    bad = write(tmp_path / "bad.yaml", "A: 1\nB: [1, 2\nC: 3\n")
    top = write(tmp_path / "top.yaml", "_BASE_CONFIG_: bad.yaml\n")
    with pytest.raises(ConfigError) as info:
        cfg_from_yaml_file(top)
    msg = one_line(info.value)
    assert msg.startswith(f"{bad}:3:")  # the error is found where C starts
    assert "invalid YAML" in msg


def test_duplicate_key_is_an_error(tmp_path):
    f = write(tmp_path / "dup.yaml", "MODEL:\n  NAME: a\n  NAME: b\n")
    with pytest.raises(ConfigError, match=r"dup\.yaml:3:.*duplicate key 'NAME'"):
        cfg_from_yaml_file(f)


@pytest.mark.parametrize("text, kind", [("- a\n- b\n", "list"), ("just a string\n", "str")])
def test_top_level_must_be_a_mapping(tmp_path, text, kind):
    f = write(tmp_path / "top.yaml", text)
    with pytest.raises(ConfigError) as info:
        cfg_from_yaml_file(f)
    msg = one_line(info.value)
    assert str(f) in msg and "mapping" in msg and kind in msg


@pytest.mark.parametrize(
    "base, override, expected, actual",
    [
        ("MODEL: {BACKBONE_3D: {NAME: X}}", "MODEL: {BACKBONE_3D: VoxelBackBone8x}", "dict", "str"),
        ("MODEL: {BACKBONE_3D: 3}", "MODEL: {BACKBONE_3D: {NAME: X}}", "int", "dict"),
        ("MODEL: {BACKBONE_3D: [1]}", "MODEL: {BACKBONE_3D: {NAME: X}}", "list", "dict"),
    ],
)
def test_wrong_type_names_file_key_path_and_types(tmp_path, base, override, expected, actual):
    base_file = write(tmp_path / "base.yaml", base + "\n")
    top = write(tmp_path / "top.yaml", "_BASE_CONFIG_: base.yaml\n" + override + "\n")
    with pytest.raises(ConfigError) as info:
        cfg_from_yaml_file(top)
    msg = one_line(info.value)
    assert msg.startswith(f"{top}: wrong type for MODEL.BACKBONE_3D: expected {expected}")
    assert f"got {actual}" in msg and str(base_file) in msg


def test_wrong_type_under_nested_base_has_full_key_path(tmp_path):
    write(tmp_path / "ds.yaml", "DATA_AUGMENTOR: {AUG: {A: 1}}\n")
    top = write(
        tmp_path / "top.yaml",
        "DATA_CONFIG:\n  _BASE_CONFIG_: ds.yaml\n  DATA_AUGMENTOR: {AUG: 5}\n",
    )
    with pytest.raises(ConfigError, match=r"wrong type for DATA_CONFIG\.DATA_AUGMENTOR\.AUG"):
        cfg_from_yaml_file(top)


def test_base_value_must_be_a_path(tmp_path):
    top = write(tmp_path / "top.yaml", "_BASE_CONFIG_: [a.yaml]\n")
    with pytest.raises(ConfigError, match=r"_BASE_CONFIG_ must be a YAML file path, got list"):
        cfg_from_yaml_file(top)


def test_non_string_key_is_an_error(tmp_path):
    top = write(tmp_path / "top.yaml", "A:\n  1: x\n")
    with pytest.raises(ConfigError, match=r"key 1 under A is int"):
        cfg_from_yaml_file(top)


# --------------------------------------------------------------------------- cfg argument


def test_existing_cfg_is_merged_into_and_returned(tmp_path):
    f = write(tmp_path / "c.yaml", "MODEL: {NAME: B, NEW: 1}\nLOCAL_RANK: 3\n")
    given = EasyDict({"ROOT_DIR": Path("/x"), "LOCAL_RANK": 0, "MODEL": {"NAME": "A", "K": 2}})
    model_section = given.MODEL
    out = cfg_from_yaml_file(f, given)
    assert out is given
    assert given.ROOT_DIR == Path("/x") and given.LOCAL_RANK == 3
    assert given.MODEL is model_section  # merged in place, key by key
    assert given.MODEL == {"NAME": "B", "K": 2, "NEW": 1}


def test_existing_cfg_type_clash_is_an_error(tmp_path):
    f = write(tmp_path / "c.yaml", "MODEL: 1\n")
    with pytest.raises(ConfigError, match=r"wrong type for MODEL: expected dict as in the cfg"):
        cfg_from_yaml_file(f, EasyDict({"MODEL": {"NAME": "A"}}))


def test_none_cfg_returns_new_independent_objects(tmp_path):
    write(tmp_path / "base.yaml", "A: {B: [1, 2]}\n")
    f = write(tmp_path / "c.yaml", "_BASE_CONFIG_: base.yaml\n")
    global_before = dict(config_mod.cfg)
    one, two = cfg_from_yaml_file(f), cfg_from_yaml_file(f)
    assert one == two and one is not two
    one.A.B.append(3)
    one.A.C = 1
    assert two == {"A": {"B": [1, 2]}}
    assert cfg_from_yaml_file(f) == {"A": {"B": [1, 2]}}
    assert dict(config_mod.cfg) == global_before
    assert set(config_mod.cfg) == {"ROOT_DIR", "LOCAL_RANK"}


# --------------------------------------------------------------------------- cfg_from_list


def make_cfg() -> EasyDict:
    return EasyDict(
        {
            "INT": 3,
            "FLOAT": 0.5,
            "STR": "adam",
            "BOOL": True,
            "NONE": None,
            "LIST_F": [0.1, 0.2],
            "LIST_S": ["Vehicle", "Pedestrian"],
            "LIST_E": [],
            "DICT": {"train": 5, "test": 1.0},
            "MODEL": {"VFE": {"NAME": "MeanVFE", "NUM": 4}, "POST": {"THRESH": 0.1}},
        }
    )


@pytest.mark.parametrize(
    "key, raw, expected",
    [
        ("INT", "7", 7),
        ("INT", "-2", -2),
        ("FLOAT", "0.25", 0.25),
        ("FLOAT", "3", 3.0),
        ("STR", "sgd", "sgd"),
        ("STR", "'123'", "123"),
        ("STR", "cfgs/x.yaml", "cfgs/x.yaml"),
        ("BOOL", "False", False),
        ("BOOL", "false", False),
        ("BOOL", "True", True),
        ("NONE", "5", 5),
        ("NONE", "[1, 2]", [1, 2]),
        ("NONE", "anything", "anything"),
        ("LIST_F", "1,2.5,3", [1.0, 2.5, 3.0]),
        ("LIST_F", "[0.3, 1]", [0.3, 1.0]),
        ("LIST_F", "(4, 5)", [4.0, 5.0]),
        ("LIST_F", "0.7", [0.7]),
        ("LIST_S", "Cyclist,Vehicle", ["Cyclist", "Vehicle"]),
        ("LIST_S", "Cyclist", ["Cyclist"]),
        ("LIST_E", "1,a,2.5", [1, "a", 2.5]),
        ("LIST_E", "[]", []),
        ("DICT", "train:2", {"train": 2, "test": 1.0}),
        ("DICT", "train:2,test:3", {"train": 2, "test": 3.0}),
        ("DICT", "{'test': 2}", {"train": 5, "test": 2.0}),
        ("MODEL.VFE.NAME", "PillarVFE", "PillarVFE"),
        ("MODEL.POST.THRESH", "0.3", 0.3),
    ],
)
def test_cfg_from_list_type_rules(key, raw, expected):
    cfg = make_cfg()
    cfg_from_list([key, raw], cfg)
    node = cfg
    for part in key.split("."):
        node = node[part]
    assert node == expected
    if isinstance(expected, dict):
        assert isinstance(node, EasyDict)
        assert {k: type(v) for k, v in node.items()} == {k: type(v) for k, v in expected.items()}
    else:
        assert type(node) is type(expected)
    if isinstance(expected, list):
        assert [type(x) for x in node] == [type(x) for x in expected]


def test_cfg_from_list_dict_keeps_the_section_object_and_other_keys():
    cfg = make_cfg()
    section = cfg.DICT
    cfg_from_list(["DICT", "test:4", "INT", "1"], cfg)
    assert cfg.DICT is section and section == {"train": 5, "test": 4.0} and cfg.INT == 1
    cfg_from_list(["MODEL", "{'VFE': {'NUM': 8}}"], cfg)
    assert cfg.MODEL.VFE == {"NAME": "MeanVFE", "NUM": 8}


@pytest.mark.parametrize(
    "key, raw, fragment",
    [
        ("BOOL", "1", "expected bool (current value True), got '1'"),
        ("BOOL", "yes", "expected bool"),
        ("INT", "1.5", "expected int (current value 3), got '1.5'"),
        ("INT", "abc", "expected int"),
        ("INT", "True", "expected int"),
        ("FLOAT", "fast", "expected float (current value 0.5), got 'fast'"),
        ("STR", "12", "expected str (current value 'adam'), got '12'"),
        ("LIST_F", "1,x", "--set LIST_F[1]: expected float"),
        ("DICT", "train", "--set DICT: expected dict"),
        ("DICT", "train:x", "--set DICT.train: expected int"),
        ("MODEL.VFE", "7", "--set MODEL.VFE: expected dict"),
    ],
)
def test_cfg_from_list_type_mismatch(key, raw, fragment):
    cfg = make_cfg()
    with pytest.raises(ConfigError) as info:
        cfg_from_list([key, raw], cfg)
    msg = one_line(info.value)
    assert fragment in msg
    assert msg.startswith(f"--set {key}")
    assert cfg == make_cfg()


def test_cfg_from_list_unknown_key_lists_allowed_keys_sorted():
    cfg = make_cfg()
    with pytest.raises(ConfigError) as info:
        cfg_from_list(["MODEL.VFE.NAMEZ", "X"], cfg)
    assert one_line(info.value) == (
        "--set MODEL.VFE.NAMEZ: unknown key 'NAMEZ' under MODEL.VFE (allowed: NAME, NUM)"
    )
    with pytest.raises(ConfigError) as info:
        cfg_from_list(["MODLE.VFE.NAME", "X"], cfg)
    msg = one_line(info.value)
    assert "unknown key 'MODLE' under the top level" in msg
    assert "(allowed: BOOL, DICT, FLOAT, INT, LIST_E, LIST_F, LIST_S, MODEL, NONE, STR)" in msg
    with pytest.raises(ConfigError, match=r"unknown key 'val' under DICT \(allowed: test, train\)"):
        cfg_from_list(["DICT", "val:1"], cfg)
    with pytest.raises(ConfigError, match=r"MODEL\.VFE\.NAME is a str .* not a section"):
        cfg_from_list(["MODEL.VFE.NAME.X", "1"], cfg)


def test_cfg_from_list_odd_number_of_items():
    with pytest.raises(ConfigError, match=r"KEY VALUE pairs, got 3 items: INT 1 FLOAT"):
        cfg_from_list(["INT", "1", "FLOAT"], make_cfg())


def test_cfg_from_list_changes_nothing_when_a_later_pair_is_bad():
    cfg = make_cfg()
    with pytest.raises(ConfigError):
        cfg_from_list(["INT", "9", "FLOAT", "bad"], cfg)
    assert cfg.INT == 3
    cfg_from_list([], cfg)
    assert cfg == make_cfg()


def test_cfg_from_list_accepts_python_values():
    cfg = make_cfg()
    cfg_from_list(["INT", 5, "FLOAT", 2, "LIST_F", (1, 2)], cfg)
    assert (cfg.INT, cfg.FLOAT, cfg.LIST_F) == (5, 2.0, [1.0, 2.0])


# --------------------------------------------------------------------------- log and save


def test_log_config_to_file_format():
    cfg = EasyDict({"A": 1, "MODEL": {"NAME": "X", "VFE": {"NUM": [1, 2]}}, "B": "s"})
    records = []

    class Collect(logging.Handler):
        def emit(self, record):
            records.append(record.getMessage())

    log = logging.getLogger("test_config.log_config")
    log.propagate = False
    log.setLevel(logging.INFO)
    handler = Collect()
    log.addHandler(handler)
    try:
        log_config_to_file(cfg, logger=log)
        log_config_to_file({"X": {"Y": 1}}, pre="pre", logger=log)
    finally:
        log.removeHandler(handler)
    assert records == [
        "cfg.A: 1",
        "----------- MODEL -----------",
        "cfg.MODEL.NAME: X",
        "----------- VFE -----------",
        "cfg.MODEL.VFE.NUM: [1, 2]",
        "cfg.B: s",
        "----------- X -----------",
        "pre.X.Y: 1",
    ]


def test_log_config_to_file_default_logger(caplog):
    with caplog.at_level(logging.INFO, logger="pcdet_ev.config"):
        log_config_to_file({"K": 2})
    assert "cfg.K: 2" in caplog.messages


def test_save_config_round_trip(tmp_path):
    write(tmp_path / "base.yaml", "DATA: {PROC: [{NAME: a, V: [0.1, 0.2]}, {NAME: b}]}\n")
    f = write(
        tmp_path / "c.yaml",
        """
        _BASE_CONFIG_: base.yaml
        LR: 1e-3
        TINY: 1.0e-12
        S_SCI: '1e-3'
        S_BOOL: 'yes'
        S_NULL: 'null'
        S_NUM: '12'
        S_EMPTY: ''
        NONE: null
        FLAGS: [true, false]
        EMPTY_D: {}
        EMPTY_L: []
        NESTED: {A: {B: {C: [[1, 2], [3]]}}}
        LONG: [aaaaaaaaaaaa, bbbbbbbbbbbbbbb, ccccccccccccccc, ddddddddddddddd, eeeeeeeeee, ffff, g]
        TEXT: "a long sentence with spaces that goes past the dump width of one hundred characters"
        UNI: "Ærø"
        """,
    )
    cfg = cfg_from_yaml_file(f)
    out = save_config_to_file(cfg, tmp_path / "out" / "sub" / "saved.yaml")
    assert out.is_file()
    back = cfg_from_yaml_file(out)
    assert back == cfg
    assert list(back) == list(cfg)  # key order kept
    assert back.S_SCI == "1e-3" and back.S_BOOL == "yes" and back.S_NULL == "null"
    assert back.S_NUM == "12" and back.NONE is None and back.LR == 0.001


def test_save_config_converts_paths_and_tuples(tmp_path):
    cfg = EasyDict({"ROOT_DIR": Path("/a/b"), "T": (1, 2), "D": {"P": Path("x/y")}})
    back = cfg_from_yaml_file(save_config_to_file(cfg, tmp_path / "s.yaml"))
    assert back == {"ROOT_DIR": "/a/b", "T": [1, 2], "D": {"P": "x/y"}}
    with pytest.raises(ConfigError, match=r"cannot write D\.BAD to YAML: unsupported type object"):
        save_config_to_file({"D": {"BAD": object()}}, tmp_path / "bad.yaml")


# --------------------------------------------------------------------------- CLI


def run_cli(args, cwd):
    return subprocess.run(
        [sys.executable, str(PRINT_CONFIG), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_cli_prints_resolved_yaml(tmp_path):
    write(tmp_path / "cfgs" / "base.yaml", "A: {B: 1, C: [1, 2]}\n")
    f = write(tmp_path / "cfgs" / "top.yaml", "_BASE_CONFIG_: base.yaml\nD: x\n")
    res = run_cli([str(f), "--set", "A.B", "5", "A.C", "3,4"], cwd=tmp_path.parent)
    assert res.returncode == 0, res.stderr
    assert yaml.safe_load(res.stdout) == {"A": {"B": 5, "C": [3, 4]}, "D": "x"}
    assert res.stderr == ""


@pytest.mark.parametrize(
    "text, extra, fragment",
    [
        ("_BASE_CONFIG_: missing_base.yaml\n", [], "missing_base.yaml"),
        ("A: [1\n", [], "invalid YAML"),
        ("A: 1\n", ["--set", "B", "2"], "unknown key 'B'"),
    ],
)
def test_cli_error_is_one_stderr_line_and_exit_2(tmp_path, text, extra, fragment):
    f = write(tmp_path / "c.yaml", text)
    res = run_cli([str(f), *extra], cwd=tmp_path)
    assert res.returncode == 2
    lines = res.stderr.splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error: ") and fragment in lines[0]
    assert res.stdout == ""


def test_main_in_process(tmp_path, capsys):
    import importlib.util

    from pcdet_ev.utils.cli import run_cli as run_tool_cli

    spec = importlib.util.spec_from_file_location("print_config", PRINT_CONFIG)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    f = write(tmp_path / "c.yaml", "A: 1\nB: {C: true}\n")
    assert run_tool_cli(tool.main, [str(f), "--set", "B.C", "False"]) == 0
    assert yaml.safe_load(capsys.readouterr().out) == {"A": 1, "B": {"C": False}}
    assert run_tool_cli(tool.main, [str(f), "--set", "A"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: --set needs KEY VALUE pairs")


# --------------------------------------------------------------------------- CUSTOM_IMPORTS


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """Writes `user_cfg_mod_<n>.py` into tmp_path, on sys.path; removed from sys.modules after."""
    names = []

    def make(name, body):
        write(tmp_path / "user_mods" / f"{name}.py", body)
        importlib.invalidate_caches()  # the file is newer than the import system's listing
        names.append(name)
        return name

    monkeypatch.syspath_prepend(str(tmp_path / "user_mods"))
    yield make
    for name in names:
        sys.modules.pop(name, None)


def test_import_custom_modules(tmp_path, user_module):
    name = user_module("user_cfg_mod_ok", "IMPORTED = True\n")
    f = write(tmp_path / "c.yaml", f"CUSTOM_IMPORTS: [{name}]\nMODEL: {{NAME: X}}\n")
    cfg = cfg_from_yaml_file(f)
    assert name not in sys.modules  # loading a config imports nothing
    modules = import_custom_modules(cfg)
    assert [m.__name__ for m in modules] == [name]
    assert sys.modules[name].IMPORTED is True
    assert import_custom_modules(EasyDict({"MODEL": {}})) == []


def test_import_custom_modules_errors(user_module):
    with pytest.raises(ConfigError) as info:
        import_custom_modules({"CUSTOM_IMPORTS": ["no_such_pkg_for_pcdet_ev_test.sub"]})
    msg = one_line(info.value)
    assert "cannot import 'no_such_pkg_for_pcdet_ev_test.sub'" in msg
    assert "ModuleNotFoundError" in msg
    broken = user_module("user_cfg_mod_broken", "raise RuntimeError('boom\\nsecond line')\n")
    with pytest.raises(ConfigError) as info:
        import_custom_modules({"CUSTOM_IMPORTS": [broken]})
    assert f"cannot import '{broken}': RuntimeError: boom second line" in one_line(info.value)
    with pytest.raises(ConfigError, match=r"CUSTOM_IMPORTS must be a list of module names"):
        import_custom_modules({"CUSTOM_IMPORTS": {"a": 1}})
    with pytest.raises(ConfigError, match=r"CUSTOM_IMPORTS\[1\] must be a module name"):
        import_custom_modules({"CUSTOM_IMPORTS": ["os", 3]})


def test_config_error_is_one_line_and_a_value_error():
    err = ConfigError("a\n  b\nc")
    assert str(err) == "a b c" and isinstance(err, ValueError)


def test_describe_prints_a_modules_declared_keys(tmp_path):
    import subprocess
    import sys

    res = subprocess.run(
        [sys.executable, str(PRINT_CONFIG), "--describe", "CenterHead"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("[DENSE_HEAD] CenterHead")
    for key in ("SHARED_CONV_CHANNEL", "TARGET_ASSIGNER_CONFIG", "POST_PROCESSING"):
        assert f"  {key}: " in res.stdout
    bad = subprocess.run(
        [sys.executable, str(PRINT_CONFIG), "--describe", "CenterHeed"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert bad.returncode == 2 and "CenterHead" in bad.stderr and bad.stderr.count("\n") == 1


@pytest.mark.parametrize("typo", ["OPTIMISATION", "MODELS", "Data_Config", "CLASSNAMES"])
def test_a_model_config_with_an_unknown_top_level_key_is_refused(tmp_path, typo):
    # below the top level unknown keys were refused already; a top-level typo used to train
    # silently with the default OPTIMIZATION
    from pcdet_ev.config import load_config

    path = tmp_path / "typo.yaml"
    base = REPO_ROOT / "cfgs" / "ev_synth_models" / "centerpoint_res.yaml"
    path.write_text(f"_BASE_CONFIG_: {base}\n{typo}:\n  LR: 0.1\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: unknown key '{typo}' for a model config's top level")
    assert "OPTIMIZATION" in msg and "\n" not in msg
    ok = tmp_path / "ok.yaml"
    ok.write_text(f"_BASE_CONFIG_: {base}\nOPTIMIZATION:\n  LR: 0.1\n")
    assert load_config(ok).OPTIMIZATION.LR == 0.1


def test_hostile_yaml_is_one_line_in_bounded_time(tmp_path):
    import time

    from pcdet_ev.config import load_config

    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    for i in range(1, 10):  # 9**10 values once expanded, in about 500 bytes
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("\n".join(lines) + "\n")
    deep = tmp_path / "deep.yaml"
    deep.write_text("A: " + "[" * 5000 + "]" * 5000 + "\n")
    for path, match in ((bomb, "alias bomb"), (deep, "nested too deeply")):
        start = time.perf_counter()
        with pytest.raises(ConfigError, match=match) as err:
            load_config(path)
        assert time.perf_counter() - start < 30
        assert str(err.value).startswith(f"{path}: invalid YAML") and "\n" not in str(err.value)
    # a few aliases, as real configs use them, still load
    ok = tmp_path / "ok.yaml"
    ok.write_text("A: &a {B: 1, C: [1, 2]}\nD: *a\n")
    assert load_config(ok).D.C == [1, 2]


@pytest.mark.parametrize("value", ["1e999", "-1e999", "nan"])
def test_no_config_number_is_infinite_or_nan(value):
    # --set OPTIMIZATION.LR 1e999 used to be accepted and fail later on box values
    from pcdet_ev.config import load_config

    cfg = REPO_ROOT / "cfgs" / "ev_synth_models" / "centerpoint_res.yaml"
    with pytest.raises(ConfigError, match=r"OPTIMIZATION.LR: expected (a number > 0|float)"):
        load_config(cfg, ["OPTIMIZATION.LR", value])
