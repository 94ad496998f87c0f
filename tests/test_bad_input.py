"""Bad input, by kind, against the loaders, ops, configs and command-line tools (issue 10).

Every case asserts the error type, that the message names the file or the field, and for the
tools that write, that nothing already on disk changed. Kinds: truncated, wrong dtype, wrong
shape, non-finite, out of range, empty, duplicated, wrong encoding, wrong units, wrong count,
existing output. (Malicious pickles and checkpoints: tests/test_untrusted_input.py.)
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import pickle
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pcdet_ev.config import ConfigError, cfg_from_list, cfg_from_yaml_file
from pcdet_ev.datasets.dsec3dod import DSEC3DODDataset
from pcdet_ev.datasets.ev_waymo.ev_waymo_dataset import EvWaymoDataset
from pcdet_ev.datasets.synthetic import writer
from pcdet_ev.datasets.synthetic.__main__ import main as synth_main
from pcdet_ev.datasets.synthetic.generate import GeneratorConfig
from pcdet_ev.evaluation.blind_time import frame_id_of
from pcdet_ev.ops.event_voxel import events_to_voxel_grid
from pcdet_ev.ops.iou3d_nms import boxes_iou_bev, nms_rotated
from pcdet_ev.ops.points_in_boxes import points_in_boxes
from pcdet_ev.ops.voxelize import points_to_voxels
from pcdet_ev.utils.cli import check_output_dir, error_line, mark_output_dir, run_cli

REPO = Path(__file__).resolve().parents[1]
CFG = REPO / "cfgs" / "dataset_configs" / "ev_synth_dataset.yaml"
CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]
SEED = 5
SHAPE = (48, 64)
VAL_SEQ = writer.sequence_names(SEED, 2)[1]
INFO = f"{VAL_SEQ}/{VAL_SEQ}_interpolate_fov_bbox_lidar_check.pkl"
GEN_ARGS = ["--sequences", "1", "--frames", "1", "--height", "16", "--width", "24",
            "--workers", "1", "--max-substeps", "1", "--quiet"]  # fmt: skip


def _tool(name: str):
    spec = importlib.util.spec_from_file_location(f"tool_{name}", REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def snapshot(root: Path) -> dict:
    """relative path -> sha256 of every file under root (byte-for-byte comparison)."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """1 train + 1 val synthetic sequence x 3 frames, 48 x 64 px (written once, read-only)."""
    root = tmp_path_factory.mktemp("bad_input") / "ds"
    config = replace(GeneratorConfig(image_shape=SHAPE), max_substeps=1)
    writer.write_dataset(str(root), 2, 3, SEED, workers=1, val=1, config=config, progress=False)
    return root


@pytest.fixture()
def copy(dataset, tmp_path) -> Path:
    """A private copy of the dataset, to corrupt."""
    return Path(shutil.copytree(dataset, tmp_path / "ds"))


def make_cfg(root: Path, **overrides):
    cfg = cfg_from_yaml_file(CFG)
    cfg.DATA_PATH = str(root)
    cfg.update(overrides)
    return cfg


def build(root: Path, **overrides) -> EvWaymoDataset:
    return EvWaymoDataset(
        dataset_cfg=make_cfg(root, **overrides), class_names=CLASSES, training=False
    )


def edit_infos(root: Path, fn) -> Path:
    path = root / INFO
    infos = pickle.loads(path.read_bytes())
    infos = fn(infos)
    path.write_bytes(pickle.dumps(infos))
    return path


def set_box(infos, j, col, value):
    boxes = np.array(infos[0]["annos"][j]["gt_boxes_lidar"], dtype=np.float64)
    boxes[0, col] = value
    infos[0]["annos"][j]["gt_boxes_lidar"] = boxes
    return infos


# --------------------------------------------------------------------------- split files


def test_split_file_missing(copy):
    (copy / "ImageSets" / "val_sample.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"val_sample\.txt: split file not found"):
        build(copy)


def test_split_file_empty_names_split_and_data_path(copy):
    split = copy / "ImageSets" / "val_sample.txt"
    split.write_text("\n  \n")
    with pytest.raises(ValueError) as info:
        build(copy)
    assert str(split) in str(info.value) and f"DATA_PATH {copy}" in str(info.value)


def test_split_file_duplicated_sequence(copy):
    (copy / "ImageSets" / "val_sample.txt").write_text(f"{VAL_SEQ}\n{VAL_SEQ}.tfrecord\n")
    with pytest.raises(ValueError, match=rf"val_sample\.txt: sequence '{VAL_SEQ}' listed twice"):
        build(copy)


def test_split_file_wrong_encoding(copy):
    (copy / "ImageSets" / "val_sample.txt").write_bytes("séquence\n".encode("latin-1"))
    with pytest.raises(ValueError, match=r"val_sample\.txt: split file is not UTF-8"):
        build(copy)


def test_split_of_zero_samples_names_split_and_data_path(tmp_path):
    # One-frame sequences: DROP_LAST_FRAME leaves nothing (the silent empty dataset of issue 10).
    root = tmp_path / "one"
    config = replace(GeneratorConfig(image_shape=(16, 24)), max_substeps=1)
    writer.write_dataset(str(root), 1, 1, SEED, val=1, config=config, progress=False)
    with pytest.raises(ValueError, match=r"val_sample\.txt: the split has 0 samples") as info:
        build(root)
    assert f"DATA_PATH {root}" in str(info.value) and "DROP_LAST_FRAME" in str(info.value)


def test_dsec_split_file_empty(tmp_path):
    cfg = cfg_from_yaml_file(REPO / "cfgs" / "dataset_configs" / "dsec3dod_dataset.yaml")
    cfg.DATA_PATH = str(tmp_path)
    split = tmp_path / "detection_val_sample_new.txt"
    split.write_text("")
    with pytest.raises(ValueError, match=rf"{split}: split file lists no sequences"):
        DSEC3DODDataset(dataset_cfg=cfg, class_names=["Vehicle", "Pedestrian"], training=False)


# --------------------------------------------------------------------------- info pickles


def test_info_pkl_holding_an_empty_list(copy):
    path = edit_infos(copy, lambda infos: [])
    with pytest.raises(ValueError, match=rf"{path}: the info list is empty"):
        build(copy)


def test_info_pkl_wrong_type(copy):
    path = edit_infos(copy, lambda infos: {"infos": infos})
    with pytest.raises(ValueError, match=rf"{path}: expected a list of info dicts, got dict"):
        build(copy)


def test_info_pkl_truncated(copy):
    path = copy / INFO
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match=rf"{path}: .*truncated"):
        build(copy)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_gt_box_non_finite_names_file_sample_and_field(copy, value):
    path = edit_infos(copy, lambda infos: set_box(infos, 5, 3, value))
    with pytest.raises(ValueError) as info:
        build(copy)
    msg = str(info.value)
    assert str(path) in msg and "(sample_idx 0)" in msg and "annos[5]" in msg, msg
    assert "gt_boxes_lidar[0, 3] (dx): non-finite" in msg


def test_gt_box_non_finite_heading(copy):
    edit_infos(copy, lambda infos: set_box(infos, 0, 6, np.nan))
    with pytest.raises(ValueError, match=r"annos\[0\]\.gt_boxes_lidar\[0, 6\] \(heading\)"):
        build(copy)


@pytest.mark.parametrize("col, name", [(3, "dx"), (5, "dz")])
def test_gt_box_size_out_of_range(copy, col, name):
    path = edit_infos(copy, lambda infos: set_box(infos, 2, col, -1.5))
    with pytest.raises(ValueError, match=rf"annos\[2\]\.gt_boxes_lidar\[0, {col}\] \({name}\)"):
        build(copy)
    with pytest.raises(ValueError, match=str(path)):
        build(copy)


def test_gt_boxes_wrong_shape(copy):
    def cut(infos):
        infos[1]["annos"][4]["gt_boxes_lidar"] = np.zeros((2, 5))
        return infos

    edit_infos(copy, cut)
    with pytest.raises(ValueError, match=r"info \[1\] .*annos\[4\]\.gt_boxes_lidar: expected"):
        build(copy)


def test_gt_boxes_wrong_dtype(copy):
    def text(infos):
        infos[0]["annos"][0]["gt_boxes_lidar"] = np.array([["a"] * 9])
        return infos

    edit_infos(copy, text)
    with pytest.raises(ValueError, match=r"gt_boxes_lidar: expected numeric boxes"):
        build(copy)


def test_anno_names_of_wrong_length(copy):
    def drop(infos):
        infos[0]["annos"][3]["name"] = np.asarray(infos[0]["annos"][3]["name"])[:-1]
        return infos

    edit_infos(copy, drop)
    with pytest.raises(ValueError, match=r"annos\[3\]\.name: \d+ entries for \d+ gt_boxes"):
        build(copy)


@pytest.mark.parametrize("count", [3, 11])
def test_wrong_number_of_label_times(copy, count):
    def resize(infos):
        for info in infos:
            info["annos"] = (info["annos"] * 2)[:count]
            info.pop("time_stamp_at_t")
        return infos

    path = edit_infos(copy, resize)
    with pytest.raises(ValueError, match=rf"{path}: info \[0\].*{count} label times, expected 10"):
        build(copy)


def test_label_count_checked_against_time_stamp_at_t(copy):
    # 3 labels at 0 / 10 / 20 ms: read as t = 0, 1/3, 2/3 they would be silently wrong.
    def three(infos):
        for info in infos:
            info["annos"] = info["annos"][:3]
            info["time_stamp_at_t"] = info["time_stamp_at_t"][:3]
        return infos

    edit_infos(copy, three)
    with pytest.raises(ValueError, match=r"time_stamp_at_t\[1\].*do not match"):
        build(copy, LABEL_STEPS=3)


def test_time_stamp_at_t_in_wrong_units(copy):
    def millis(infos):
        for info in infos:
            ts = np.asarray(info["time_stamp_at_t"])
            info["time_stamp_at_t"] = ts[0] + (ts - ts[0]) // 1000  # ms offsets, not us
        return infos

    path = edit_infos(copy, millis)
    with pytest.raises(ValueError, match=rf"{path}: info \[0\].*time_stamp_at_t\[1\]"):
        build(copy)


def test_time_stamp_at_t_of_wrong_length(copy):
    def short(infos):
        infos[1]["time_stamp_at_t"] = infos[1]["time_stamp_at_t"][:9]
        return infos

    edit_infos(copy, short)
    with pytest.raises(ValueError, match=r"info \[1\].*time_stamp_at_t has 9 times"):
        build(copy)


@pytest.mark.parametrize("value", [0, "ten", True])
def test_label_steps_config_out_of_range(dataset, value):
    with pytest.raises(ValueError, match=r"LABEL_STEPS: expected an int >= 1"):
        build(dataset, LABEL_STEPS=value)


# --------------------------------------------------------------------------- frame files


def test_lidar_wrong_dtype(copy):
    npy = copy / VAL_SEQ / "lidar_fov" / "0000.npy"
    np.save(npy, np.zeros((5, 4), np.complex64))
    with pytest.raises(ValueError, match=rf"{npy}: expected a numeric"):
        build(copy).get_raw_sample(0, np.random.default_rng(0))


def test_lidar_wrong_shape(copy):
    npy = copy / VAL_SEQ / "lidar_fov" / "0000.npy"
    np.save(npy, np.zeros((5, 2), np.float32))
    with pytest.raises(ValueError, match=rf"{npy}: expected a numeric \(N, >= 4\)"):
        build(copy).get_raw_sample(0, np.random.default_rng(0))


def test_lidar_non_finite(copy):
    npy = copy / VAL_SEQ / "lidar_fov" / "0000.npy"
    pts = np.load(npy)
    pts[0, 0] = np.nan
    np.save(npy, pts)
    with pytest.raises(ValueError, match=rf"{npy}: non-finite point values"):
        build(copy).get_raw_sample(0, np.random.default_rng(0))


def test_image_truncated(copy):
    png = copy / VAL_SEQ / "image_0" / "0000.png"
    png.write_bytes(png.read_bytes()[:60])
    with pytest.raises(ValueError, match=rf"{png}: cannot read the image"):
        build(copy).get_raw_sample(0, np.random.default_rng(0))


def test_events_out_of_range(copy):
    npz = copy / VAL_SEQ / "raw_events" / "0000.npz"
    with np.load(npz) as z:
        ev = z["data"].copy()
    ev[0, 0] = SHAPE[1] + 5  # x beyond the sensor width
    np.savez(npz, data=ev)
    with pytest.raises(ValueError, match=rf"{npz}.*x"):
        build(copy).get_raw_sample(0, np.random.default_rng(0))


def test_events_in_wrong_units(copy):
    npz = copy / VAL_SEQ / "raw_events" / "0001.npz"  # frame 1: its interval starts at 100 ms
    with np.load(npz) as z:
        ev = z["data"].copy()
    ev[:, 3] = np.floor(ev[:, 3] / 1000)  # milliseconds, not microseconds
    np.savez(npz, data=ev)
    with pytest.raises(ValueError, match=rf"{npz}: event timestamps .*TIME_REFERENCE"):
        build(copy).get_raw_sample(1, np.random.default_rng(0))


# --------------------------------------------------------------------------- ops


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: events_to_voxel_grid([1], [1], [0], [1], 0, 4, 4), "num_bins"),
        (lambda: events_to_voxel_grid([9], [1], [0], [1], 5, 4, 4), "x: 1 event outside"),
        (lambda: events_to_voxel_grid([1], [1], [np.nan], [1], 5, 4, 4), "t: 1 event"),
        (lambda: events_to_voxel_grid([1], [1], [0], [2], 5, 4, 4), "p: expected"),
        (lambda: events_to_voxel_grid([1, 2], [1], [0, 1], [1, 1], 5, 4, 4), "same length"),
        (lambda: points_to_voxels(np.zeros((3, 4)), [-0.1, 0.1, 0.1], [0, 0, 0, 1, 1, 1], 5, 9),
         "voxel_size"),
        (lambda: points_to_voxels(np.zeros((3, 4)), [0.1] * 3, [1, 0, 0, 0, 1, 1], 5, 9),
         "point_cloud_range"),
        (lambda: points_to_voxels(np.zeros((3, 2)), [0.1] * 3, [0, 0, 0, 1, 1, 1], 5, 9),
         r"points: expected shape"),
        (lambda: boxes_iou_bev(np.zeros((1, 5)), np.zeros((1, 7))), "boxes_a"),
        (lambda: boxes_iou_bev(np.full((1, 7), np.nan), np.ones((1, 7))), "boxes_a.*finite"),
        (lambda: nms_rotated(np.ones((1, 7)), np.array([np.nan]), 0.5), "scores: NaN"),
        (lambda: nms_rotated(np.ones((1, 7)), np.ones(2), 0.5), "scores: expected shape"),
        (lambda: points_in_boxes(np.zeros((4, 3)), np.zeros((1, 6))), "boxes: expected shape"),
    ],
)  # fmt: skip
def test_ops_reject_bad_arrays(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# --------------------------------------------------------------------------- configs


def test_set_accepts_the_shipped_point_cloud_range():
    cfg = cfg_from_yaml_file(CFG)
    cfg_from_list(["POINT_CLOUD_RANGE", "0,-75.2,-2,75.2,75.2,4"], cfg)
    assert cfg.POINT_CLOUD_RANGE == [0.0, -75.2, -2.0, 75.2, 75.2, 4.0]
    assert all(type(v) is float for v in cfg.POINT_CLOUD_RANGE)


def test_set_int_list_widens_to_float_and_stays_int_otherwise():
    cfg = {"L": [1, 2, 3]}
    cfg_from_list(["L", "4,5.5"], cfg)
    assert cfg["L"] == [4.0, 5.5] and type(cfg["L"][0]) is float
    cfg = {"L": [1, 2, 3]}
    cfg_from_list(["L", "[7, 8]"], cfg)
    assert cfg["L"] == [7, 8] and type(cfg["L"][0]) is int


@pytest.mark.parametrize("raw, bad", [("0,-75.2,x", "'x'"), ("0,True,1", "'True'")])
def test_set_numeric_list_names_the_element_and_the_real_current_value(raw, bad):
    cfg = cfg_from_yaml_file(CFG)
    with pytest.raises(ConfigError) as info:
        cfg_from_list(["POINT_CLOUD_RANGE", raw], cfg)
    msg = str(info.value)
    assert msg.startswith("--set POINT_CLOUD_RANGE[") and bad in msg
    assert "current value of POINT_CLOUD_RANGE: [0, -75.2, -2, 75.2, 75.2, 4]" in msg


def test_yaml_duplicated_key(tmp_path):
    f = tmp_path / "dup.yaml"
    f.write_text("A: 1\nB: 2\nA: 3\n")
    with pytest.raises(ConfigError, match=rf"{f}.*A"):
        cfg_from_yaml_file(f)


def test_yaml_truncated(tmp_path):
    f = tmp_path / "cut.yaml"
    f.write_text("A: [1, 2,\nB: {C: ")
    with pytest.raises(ConfigError, match=str(f)):
        cfg_from_yaml_file(f)


def test_yaml_wrong_encoding(tmp_path):
    f = tmp_path / "latin.yaml"
    f.write_bytes("NAME: caf\xe9\n".encode("latin-1"))
    with pytest.raises(ConfigError, match=str(f)):
        cfg_from_yaml_file(f)


# --------------------------------------------------------------------------- the shared helper


def test_run_cli_one_line_exit_2_and_debug_traceback(capsys, monkeypatch):
    def fails(argv):
        raise ValueError("some.pkl: field 'x'\n  spread over lines")

    assert run_cli(fails, []) == 2
    err = capsys.readouterr().err
    assert err == "error: some.pkl: field 'x' spread over lines\n"
    assert run_cli(fails, ["--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.splitlines()[-1].startswith("error: some.pkl")
    monkeypatch.setenv("PCDET_EV_DEBUG", "1")
    assert run_cli(fails, []) == 2 and "Traceback" in capsys.readouterr().err
    monkeypatch.delenv("PCDET_EV_DEBUG")
    seen = []
    assert run_cli(seen.append, ["--set", "K", "--debug"]) == 0  # --set values kept verbatim
    assert seen == [["--set", "K", "--debug"]]
    with pytest.raises(KeyError):  # a bug, not a user mistake: keeps its traceback
        run_cli(lambda argv: {}["x"], [])
    worker = ValueError(  # as torch re-raises an error of a DataLoader worker
        "Caught ValueError in DataLoader worker process 0.\nOriginal Traceback (most recent "
        'call last):\n  File "x.py", line 1, in f\nValueError: a.pkl: info [3] bad\n'
    )
    assert error_line(worker) == "a.pkl: info [3] bad"


def test_check_output_dir_rule(tmp_path):
    assert check_output_dir(tmp_path / "new", marker="t") == tmp_path / "new"
    assert not (tmp_path / "new").exists()  # checking writes nothing
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError, match="is not a folder"):
        check_output_dir(tmp_path / "file", overwrite=True, marker="t")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=rf"--out {foreign}: .*--overwrite"):
        check_output_dir(foreign, marker="t")
    assert check_output_dir(foreign, overwrite=True, marker="t") == foreign
    own = mark_output_dir(tmp_path / "own", "t")
    (own / "result.json").write_text("{}")
    assert check_output_dir(own, marker="t") == own
    with pytest.raises(FileExistsError):  # another tool's output is foreign
        check_output_dir(own, marker="other")


# --------------------------------------------------------------------------- generator CLI


def test_generator_refuses_an_existing_dataset_byte_for_byte(copy, capsys):
    before = snapshot(copy)
    rc = run_cli(synth_main, ["--out", str(copy), "--seed", "3", *GEN_ARGS])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0].startswith(f"error: --out {copy}: folder exists") and "--overwrite" in err[0]
    assert snapshot(copy) == before
    assert not [p for p in copy.parent.iterdir() if ".partial" in p.name]


def test_generator_overwrite_replaces_the_whole_dataset(copy, capsys):
    rc = run_cli(synth_main, ["--out", str(copy), "--seed", "3", "--overwrite", *GEN_ARGS])
    assert rc == 0, capsys.readouterr().err
    new_seq = writer.sequence_names(3, 1)[0]
    assert sorted(p.name for p in copy.iterdir()) == sorted(["ImageSets", new_seq, "stats.json"])
    assert not [p for p in copy.parent.iterdir() if p.name.startswith(".ds.")]


def test_generator_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "out.txt"
    f.write_text("keep me")
    assert run_cli(synth_main, ["--out", str(f), *GEN_ARGS]) == 2
    assert f"--out {f}: exists and is not a folder" in capsys.readouterr().err
    assert f.read_text() == "keep me"


def test_generator_failing_midway_leaves_no_half_dataset(copy, monkeypatch):
    before = snapshot(copy)
    calls = []

    def dies(root, seq, *args, **kwargs):
        calls.append(root)
        os.makedirs(os.path.join(root, seq, "lidar_fov"))
        raise RuntimeError("killed")

    monkeypatch.setattr(writer, "write_sequence", dies)
    with pytest.raises(RuntimeError, match="killed"):
        writer.write_dataset(str(copy), 1, 1, 3, overwrite=True, progress=False)
    assert calls and snapshot(copy) == before  # the old dataset is still whole
    assert not os.path.exists(calls[0])  # the partial folder is removed


def test_generator_bad_argument_is_one_line(tmp_path, capsys):
    assert run_cli(synth_main, ["--out", str(tmp_path / "x"), "--sequences", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: sequences: expected >= 1, got 0"]
    assert not (tmp_path / "x").exists()


def test_create_data_unknown_dataset(capsys):
    assert run_cli(_tool("create_data").main, ["kitti"]) == 2
    assert capsys.readouterr().err == (
        "error: create_data.py: unknown dataset 'kitti' (known: ev_synth, gt_database)\n"
    )


# --------------------------------------------------------------------------- eval_predictions


def hold_predictions(infos) -> list:
    preds = []
    for info in infos:
        a0 = info["annos"][0]
        for i in range(len(info["annos"])):
            preds.append({"frame_id": frame_id_of(info), "time_index": i, "name": a0["name"],
                          "score": np.ones(len(a0["name"])),
                          "boxes_lidar": np.asarray(a0["gt_boxes_lidar"])[:, :7]})  # fmt: skip
    return preds


@pytest.fixture()
def eval_files(dataset, tmp_path):
    gt = tmp_path / "gt.pkl"
    shutil.copy(dataset / INFO, gt)
    pred = tmp_path / "pred.pkl"
    pred.write_bytes(pickle.dumps(hold_predictions(pickle.loads(gt.read_bytes()))))
    return gt, pred


def run_eval(gt, pred, out, *extra) -> int:
    argv = ["--gt", str(gt), "--pred", str(pred), "--out", str(out), "--no-plots", *extra]
    return _tool("eval_predictions").main(argv)


def test_eval_empty_prediction_list(eval_files, tmp_path, capsys):
    gt, pred = eval_files
    pred.write_bytes(pickle.dumps([]))
    assert run_eval(gt, pred, tmp_path / "o") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith(f"error: --pred {pred}: the prediction list is empty")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("count", [3, 11])
def test_eval_wrong_number_of_label_times(eval_files, tmp_path, capsys, count):
    gt, pred = eval_files
    infos = pickle.loads(gt.read_bytes())
    for info in infos:
        info["annos"] = (info["annos"] * 2)[:count]
        info.pop("time_stamp_at_t")
    gt.write_bytes(pickle.dumps(infos))
    assert run_eval(gt, pred, tmp_path / "o") == 2
    err = capsys.readouterr().err
    assert f"error: --gt {gt}: gt_infos[0]" in err and f"{count} label times, expected 10" in err


def test_eval_time_stamp_at_t_disagrees(eval_files, tmp_path, capsys):
    gt, pred = eval_files
    infos = pickle.loads(gt.read_bytes())
    for info in infos:  # 3 labels at 0 / 10 / 20 ms, read with --label-steps 3
        info["annos"], info["time_stamp_at_t"] = info["annos"][:3], info["time_stamp_at_t"][:3]
    gt.write_bytes(pickle.dumps(infos))
    assert run_eval(gt, pred, tmp_path / "o", "--label-steps", "3") == 2
    assert "time_stamp_at_t[1]" in capsys.readouterr().err


def test_eval_out_refuses_a_foreign_folder_and_reuses_its_own(eval_files, tmp_path, capsys):
    gt, pred = eval_files
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "metrics.json").write_text("precious")
    before = snapshot(foreign)
    assert run_eval(gt, pred, foreign) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--out {foreign}: folder exists" in err[0] and "--overwrite" in err[0]
    assert snapshot(foreign) == before
    assert run_eval(gt, pred, foreign, "--overwrite") == 0
    assert (foreign / "metrics.json").read_text() != "precious"
    own = tmp_path / "own"
    assert run_eval(gt, pred, own) == 0
    assert run_eval(gt, pred, own) == 0  # its own earlier output: no flag needed


# --------------------------------------------------------------------------- visualize_data


def run_viz(data, out, *extra) -> int:
    argv = ["--cfg", str(CFG), "--data-path", str(data), "--split", "val", "--samples", "1",
            "--out", str(out), "--scale", "1", *extra]  # fmt: skip
    return run_cli(_tool("visualize_data").main, argv)


def test_visualize_refuses_a_foreign_out_folder(dataset, tmp_path, capsys):
    out = tmp_path / "viz"
    out.mkdir()
    (out / "figure.png").write_bytes(b"not mine")
    before = snapshot(out)
    assert run_viz(dataset, out) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: --out {out}: folder exists")
    assert snapshot(out) == before


def test_visualize_empty_split_is_an_error(copy, tmp_path, capsys):
    split = copy / "ImageSets" / "val_sample.txt"
    split.write_text("")
    assert run_viz(copy, tmp_path / "viz") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(split) in err[0] and "no sequences" in err[0]
    assert not (tmp_path / "viz").exists()


def test_visualize_nan_box_is_one_error_line(copy, tmp_path, capsys):
    path = edit_infos(copy, lambda infos: set_box(infos, 5, 3, np.nan))
    assert run_viz(copy, tmp_path / "viz") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and "(dx): non-finite" in err[0]
    assert not (tmp_path / "viz").exists()


def test_visualize_bad_argument(dataset, tmp_path, capsys):
    assert run_viz(dataset, tmp_path / "viz", "--samples", "0") == 2
    assert capsys.readouterr().err == "error: --samples: expected >= 1, got 0\n"


# --------------------------------------------------------------------------- other tools


def test_print_config_bad_set_value(capsys):
    from pcdet_ev.utils.cli import run_cli

    code = run_cli(_tool("print_config").main, [str(CFG), "--set", "POINT_CLOUD_RANGE", "0,a"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "error: --set POINT_CLOUD_RANGE[1]: expected float (current value of POINT_CLOUD_RANGE: "
        "[0, -75.2, -2, 75.2, 75.2, 4]), got 'a'"
    ]


def test_train_with_an_empty_split_names_it(copy, tmp_path, capsys):
    split = copy / "ImageSets" / "train_sample.txt"
    split.write_text("")
    argv = ["--cfg_file", str(REPO / "cfgs/ev_synth_models/centerpoint_res.yaml"),
            "--output_dir", str(tmp_path / "exp"), "--workers", "0", "--no_progress",
            "--set", "DATA_CONFIG.DATA_PATH", str(copy)]  # fmt: skip
    assert run_cli(_tool("train").main, argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"error: {split}: split file lists no sequences"), err[-1]


def test_test_tool_missing_config(tmp_path, capsys):
    assert run_cli(_tool("test").main, ["--cfg_file", str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml" in capsys.readouterr().err


def test_ship_checkpoint_missing_source(tmp_path, capsys):
    dst = tmp_path / "out.pth"
    assert run_cli(_tool("ship_checkpoint").main, [str(tmp_path / "in.pth"), str(dst)]) == 2
    assert capsys.readouterr().err == f"error: {tmp_path / 'in.pth'}: checkpoint not found\n"
    assert not dst.exists()


def test_ship_checkpoint_and_benchmark_do_not_replace_a_file_unasked(tmp_path, capsys):
    from pcdet_ev.training.checkpoint import save_checkpoint

    src = save_checkpoint({"model_state": {"w": __import__("torch").zeros(2)}}, tmp_path / "a.pth")
    dst = tmp_path / "shipped.pth"
    dst.write_bytes(b"someone else's file")
    assert run_cli(_tool("ship_checkpoint").main, [str(src), str(dst)]) == 2
    assert "shipped.pth: exists (pass --overwrite" in capsys.readouterr().err
    assert dst.read_bytes() == b"someone else's file"
    assert run_cli(_tool("ship_checkpoint").main, [str(src), str(dst), "--overwrite"]) == 0
    notes = tmp_path / "notes.json"
    notes.write_text('{"mine": 1}\n')
    argv = ["--cfg_file", "a.yaml", "--ckpt", "a.pth", "--out", str(notes)]
    assert run_cli(_tool("benchmark").main, argv) == 2
    assert "notes.json: exists and was not written by tools/benchmark.py" in capsys.readouterr().err
    assert notes.read_text() == '{"mine": 1}\n'


def test_ablate_missing_split_file(tmp_path, capsys):
    argv = ["--cfg_file", str(REPO / "cfgs/ev_synth_models/ev3dod_small.yaml"),
            "--pretrained_model", "x.pth", "--data", str(tmp_path / "nodata"),
            "--out_dir", str(tmp_path / "abl"), "--out", str(tmp_path / "t.md")]  # fmt: skip
    assert run_cli(_tool("ablate").main, argv) == 2
    assert "train_sample.txt: split file not found" in capsys.readouterr().err


def test_ablate_does_not_replace_a_file_it_did_not_write(tmp_path, capsys):
    notes = tmp_path / "notes.md"
    notes.write_text("# my notes\nkeep me\n")
    argv = ["--cfg_file", str(REPO / "cfgs/ev_synth_models/ev3dod_small.yaml"),
            "--pretrained_model", "x.pth", "--data", str(tmp_path / "nodata"),
            "--out_dir", str(tmp_path / "abl"), "--out", str(notes)]  # fmt: skip
    assert run_cli(_tool("ablate").main, argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "notes.md: exists and was not written by tools/ablate.py" in err
    assert "--overwrite" in err and notes.read_text() == "# my notes\nkeep me\n"
    assert not (tmp_path / "abl").exists()  # refused before any work
    # its own earlier output, or --overwrite, passes the check (the run then fails on the data)
    own = tmp_path / "ABLATIONS.md"
    own.write_text("# Ev-3DOD ablations\n\nold table\n")
    for out, extra in ((own, []), (notes, ["--overwrite"])):
        argv[-1] = str(out)
        assert run_cli(_tool("ablate").main, argv + extra) == 2
        assert "split file not found" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flag, value, why",
    [
        ("--max_ckpt_save_num", "0", "would delete every checkpoint"),
        ("--max_ckpt_save_num", "-1", "would delete every checkpoint"),
        ("--ckpt_save_interval", "0", "save no epoch"),
    ],
)
def test_train_refuses_bounds_that_would_keep_no_checkpoint(tmp_path, capsys, flag, value, why):
    argv = ["--cfg_file", str(REPO / "cfgs/ev_synth_models/ev3dod_small.yaml"),
            "--output_dir", str(tmp_path / "run"), flag, value]  # fmt: skip
    with pytest.raises(SystemExit) as exit_:
        _tool("train").main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}: expected >= 1" in err and why in err and f"got {value}" in err
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------- issue 13's matrix


def test_events_truncated(copy):
    npz = copy / VAL_SEQ / "raw_events" / "0000.npz"
    npz.write_bytes(npz.read_bytes()[:100])
    with pytest.raises(ValueError, match=rf"{npz}: cannot read the event archive"):
        build(copy).get_raw_sample(0, np.random.default_rng(0))


def test_events_with_decreasing_time(copy):
    npz = copy / VAL_SEQ / "raw_events" / "0000.npz"
    with np.load(npz) as z:
        ev = z["data"].copy()
    ev[4, 3] = ev[3, 3] - 1000  # one event 1 ms before its predecessor
    np.savez(npz, data=ev)
    with pytest.raises(ValueError, match=rf"{npz}: t: timestamps must be non-decreasing"):
        build(copy).get_raw_sample(0, np.random.default_rng(0))


@pytest.mark.parametrize(
    "field, value",
    [("image_0_intrinsic", [100.0, 100.0]), ("image_0_extrinsic", np.eye(3))],
)
def test_calibration_of_wrong_shape(copy, field, value):
    def corrupt(infos):
        infos[0]["image"][field] = value
        return infos

    path = edit_infos(copy, corrupt)
    with pytest.raises(ValueError, match=rf"{path} \(sample_idx 0\): bad camera calibration"):
        build(copy).get_raw_sample(0, np.random.default_rng(0))


def test_empty_lidar_frame_is_a_valid_sample(copy):
    npy = copy / VAL_SEQ / "lidar_fov" / "0000.npy"
    np.save(npy, np.zeros((0, 4), np.float32))
    with pytest.warns(UserWarning, match=rf"{npy}: empty LiDAR frame"):
        sample = build(copy)[0]
    assert sample["points"].shape == (0, 4) and sample["voxels"].shape[0] == 0


def test_test_tool_refuses_a_checkpoint_of_another_architecture(dataset, tmp_path, capsys):
    ckpt = REPO / "checkpoints" / "ev_synth_models" / "centerpoint_res.pth"
    argv = ["--cfg_file", str(REPO / "cfgs/ev_synth_models/stage1_rcnn.yaml"),
            "--ckpt", str(ckpt), "--workers", "0", "--no_progress", "--output_dir",
            str(tmp_path / "exp"), "--set", "DATA_CONFIG.DATA_PATH", str(dataset)]  # fmt: skip
    assert run_cli(_tool("test").main, argv) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"error: {ckpt}: does not match the model") and "missing" in err


def test_config_of_another_dataset_is_one_error_line(dataset, tmp_path, capsys):
    argv = ["--cfg_file", str(REPO / "cfgs/dsec_models/stage1_rcnn.yaml"), "--ckpt",
            str(REPO / "checkpoints/ev_synth_models/stage1_rcnn.pth"), "--workers", "0",
            "--no_progress", "--output_dir", str(tmp_path / "exp"),
            "--set", "DATA_CONFIG.DATA_PATH", str(dataset)]  # fmt: skip
    assert run_cli(_tool("test").main, argv) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: ") and str(dataset) in err


def test_sixteen_bit_grey_image_keeps_its_range(tmp_path):
    from PIL import Image

    from pcdet_ev.datasets.ev_waymo.ev_waymo_dataset import read_png

    path = tmp_path / "grey16.png"
    Image.fromarray(np.array([[0, 32768], [65535, 1000]], np.uint16)).save(path)
    img = read_png(path)
    assert img.shape == (3, 2, 2)
    np.testing.assert_allclose(img[0], [[0, 32768 / 65535], [1.0, 1000 / 65535]], rtol=1e-6)
    rgb = tmp_path / "rgb8.png"
    Image.fromarray(np.full((2, 2, 3), 255, np.uint8)).save(rgb)
    assert read_png(rgb).max() == 1.0
    bad = tmp_path / "float.tif"
    Image.fromarray(np.zeros((2, 2), np.float32)).save(bad)
    with pytest.raises(ValueError, match=rf"{bad}: .*mode 'F'"):
        read_png(bad)


@pytest.mark.parametrize(
    "tool, argv, flag, why",
    [
        ("demo", ["--max_frames", "0"], "--max_frames", "expected >= 1"),
        ("demo", ["--frames", "1"], "--frames", "expected >= 2"),
        ("benchmark", ["--frames", "0"], "--frames", "expected >= 1"),
        ("benchmark", ["--threads", "0"], "--threads", "expected >= 1"),
        ("benchmark", ["--device", "tpu"], "--device", "invalid choice: 'tpu'"),
        ("eval_predictions", ["--gt", "g", "--pred", "p", "--out", "o", "--period-ms", "0"],
         "--period-ms", "expected a finite number > 0"),
        ("eval_predictions", ["--gt", "g", "--pred", "p", "--out", "o", "--label-steps", "-1"],
         "--label-steps", "expected >= 0"),
        ("ablate", ["--cfg_file", "c", "--pretrained_model", "m", "--train_sequences", "0"],
         "--train_sequences", "expected >= 1"),
    ],
)  # fmt: skip
def test_numeric_flags_that_would_do_nothing_are_refused_at_parsing(
    tmp_path, capsys, tool, argv, flag, why
):
    with pytest.raises(SystemExit) as exit_:
        _tool(tool).main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}: {why}" in err, err


@pytest.mark.parametrize(
    "events, match",
    [
        ({"PERIOD_US": 0}, r"EVENTS.PERIOD_US: expected the active period in us \(>= 1"),
        ({"PERIOD_US": -100000}, r"EVENTS.PERIOD_US: expected"),
        ({"PERIOD_US": float("nan")}, r"EVENTS.PERIOD_US: expected"),
        ({"NUM_BINS": 0}, r"EVENTS.NUM_BINS: expected >= 1, got 0"),
    ],
)
def test_an_event_period_or_bin_count_no_query_could_use_is_refused(dataset, events, match):
    # PERIOD_US 0 used to build a detector whose push_frame divided by zero
    cfg = make_cfg(dataset)
    cfg.EVENTS = {**dict(cfg.EVENTS), **events}
    with pytest.raises(ValueError, match=match):
        EvWaymoDataset(dataset_cfg=cfg, class_names=CLASSES, training=False)


def test_benchmark_reports_a_user_error_of_its_child_as_one_line(tmp_path, capsys):
    text = tmp_path / "notes.pth"
    text.write_text("not weights\n")
    cfg = str(REPO / "cfgs/ev_synth_models/ev3dod_small.yaml")
    argv = ["--cfg_file", cfg, "--ckpt", str(text), "--threads", "1", "--frames", "1",
            "--warmup", "0", "--data", str(tmp_path / "nodata")]  # fmt: skip
    assert run_cli(_tool("benchmark").main, argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: benchmark of ev3dod_small: ") and "Traceback" not in "".join(
        err
    )


def test_train_does_not_write_into_a_folder_that_is_not_an_experiment(tmp_path, capsys):
    # train.py writes, resumes from and prunes checkpoints in --output_dir
    folder = tmp_path / "documents"
    folder.mkdir()
    (folder / "thesis.tex").write_text("keep me\n")
    argv = ["--cfg_file", str(REPO / "cfgs/ev_synth_models/centerpoint_res.yaml"),
            "--output_dir", str(folder), "--epochs", "1"]  # fmt: skip
    assert run_cli(_tool("train").main, argv) == 2
    err = capsys.readouterr().err
    assert "--output_dir" in err and "not written by train" in err and "--overwrite" in err
    assert sorted(p.name for p in folder.iterdir()) == ["thesis.tex"]
