"""Reports (table, metrics.json, plots) and tools/eval_predictions.py end to end."""

import importlib.util
import json
import pickle
import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import store_annos_as_object_arrays

from pcdet_ev.evaluation.blind_time import BLIND_TIMES
from pcdet_ev.evaluation.reports import (
    format_results_table,
    metric_key,
    plot_ap_vs_time,
    read_metrics_json,
    write_metrics_json,
)
from pcdet_ev.version import __version__

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "eval_predictions.py"
CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]


def fake_metrics(base):
    """A flat Waymo metrics dict whose values encode (class, level, kind) around `base`."""
    out = {}
    for c, cls in enumerate(CLASSES):
        for level_i, level in enumerate(("LEVEL_1", "LEVEL_2")):
            out[metric_key(cls, level, "AP")] = base - 0.1 * c - 0.01 * level_i
            out[metric_key(cls, level, "APH")] = base - 0.1 * c - 0.01 * level_i - 0.002
    for level, short in (("LEVEL_1", "L1"), ("LEVEL_2", "L2")):
        for kind in ("AP", "APH"):
            out[f"m{kind}_{short}"] = float(
                np.mean([out[metric_key(c, level, kind)] for c in CLASSES])
            )
    return out


def fake_result(base, slope=0.05):
    return {
        "pooled": fake_metrics(base),
        "per_time": {t: fake_metrics(base - slope * t * 10) for t in BLIND_TIMES},
        "counts": {
            "frames": 4,
            "times": 10,
            "pairs": 40,
            "gt_boxes": {c: 40 for c in CLASSES},
            "missing_predictions": 0,
            "extra_predictions": 0,
            "detections": {c: 41 for c in CLASSES},
        },
        "class_names": list(CLASSES),
        "times": list(BLIND_TIMES),
    }


def test_metric_keys():
    assert metric_key("Vehicle", "LEVEL_2", "APH") == "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2/APH"
    with pytest.raises(ValueError, match="level"):
        metric_key("Vehicle", "L2")


def test_table_rows_columns_and_percent():
    results = {"online_hold": fake_result(0.5), "ev3dod": fake_result(0.9)}
    results["ev3dod"]["pooled"][metric_key("Cyclist", "LEVEL_2", "APH")] = float("nan")
    del results["ev3dod"]["pooled"][metric_key("Cyclist", "LEVEL_2", "AP")]
    lines = format_results_table(results).splitlines()
    assert len(lines) == 4
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header == [
        "Method", "mAP L1", "mAPH L1", "mAP L2", "mAPH L2",
        "Vehicle AP L2", "Vehicle APH L2", "Pedestrian AP L2", "Pedestrian APH L2",
        "Cyclist AP L2", "Cyclist APH L2",
    ]  # fmt: skip
    assert lines[1].count("---:") == 10
    hold = [c.strip() for c in lines[2].strip("|").split("|")]
    m = fake_metrics(0.5)
    assert hold[0] == "online_hold"
    assert hold[1] == f"{100 * m['mAP_L1']:.2f}" and hold[4] == f"{100 * m['mAPH_L2']:.2f}"
    assert hold[5:7] == ["49.00", "48.80"]  # Vehicle L2 AP, APH
    assert hold[9:11] == ["29.00", "28.80"]  # Cyclist L2
    ev = [c.strip() for c in lines[3].strip("|").split("|")]
    assert ev[0] == "ev3dod" and ev[9:11] == ["-", "-"]
    both = format_results_table(results, ["Vehicle"], ("LEVEL_1", "LEVEL_2")).splitlines()[0]
    assert "Vehicle AP L1 | Vehicle APH L1 | Vehicle AP L2" in both and "Cyclist" not in both
    with pytest.raises(ValueError, match="results"):
        format_results_table({})


def test_metrics_json_schema_round_trip(tmp_path):
    results = {"online_hold": fake_result(0.5), "ev3dod": fake_result(0.9)}
    results["ev3dod"]["per_time"][0.3]["mAP_L2"] = float("nan")
    path = write_metrics_json(tmp_path / "sub" / "metrics.json", results, {"split": "val"})
    doc = json.loads(path.read_text())
    assert doc["schema"] == "pcdet_ev.blind_time_metrics" and doc["schema_version"] == 1
    meta = doc["meta"]
    assert meta["pcdet_ev_version"] == __version__ and meta["split"] == "val"
    assert meta["class_names"] == CLASSES and meta["times"] == list(BLIND_TIMES)
    assert meta["counts"] == {
        "frames": 4,
        "times": 10,
        "pairs": 40,
        "gt_boxes": {c: 40 for c in CLASSES},
    }
    assert list(doc["methods"]) == ["online_hold", "ev3dod"]
    ev = doc["methods"]["ev3dod"]
    assert list(ev["per_time"]) == [
        "0.0",
        "0.1",
        "0.2",
        "0.3",
        "0.4",
        "0.5",
        "0.6",
        "0.7",
        "0.8",
        "0.9",
    ]
    assert ev["per_time"]["0.3"]["mAP_L2"] is None  # NaN is written as null
    assert ev["pooled"]["mAPH_L2"] == pytest.approx(fake_metrics(0.9)["mAPH_L2"])
    assert ev["counts"]["detections"] == {c: 41 for c in CLASSES}
    back = read_metrics_json(path)
    assert back["results"]["online_hold"]["per_time"][0.9] == pytest.approx(
        results["online_hold"]["per_time"][0.9]
    )
    assert format_results_table(back["results"]) == format_results_table(results)
    other = fake_result(0.7)
    other["counts"]["frames"] = 5
    with pytest.raises(ValueError, match=r"results\['other'\]: evaluated on other GT"):
        write_metrics_json(tmp_path / "m.json", {"a": fake_result(0.5), "other": other})
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not a pcdet_ev metrics.json"):
        read_metrics_json(tmp_path / "bad.json")


def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_plots_one_png_per_class_and_mean(tmp_path):
    pytest.importorskip("matplotlib")
    results = {"online_hold": fake_result(0.5, 0.04), "ev3dod": fake_result(0.9, 0.01)}
    paths = plot_ap_vs_time(results, tmp_path / "plots")
    names = sorted(p.name for p in paths)
    assert names == [
        "AP_vs_time_L2_Cyclist.png",
        "AP_vs_time_L2_Pedestrian.png",
        "AP_vs_time_L2_Vehicle.png",
        "AP_vs_time_L2_mean.png",
    ]
    for p in paths:
        width, height = _png_size(p)
        assert (width, height) == (600, 432)
    aph = plot_ap_vs_time(results, tmp_path / "aph", ["Vehicle"], kind="APH", level="LEVEL_1")
    assert [p.name for p in aph] == ["APH_vs_time_L1_Vehicle.png", "APH_vs_time_L1_mean.png"]


def test_plot_without_matplotlib_names_the_extra(tmp_path, monkeypatch):
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r"pcdet_ev\[viz\]"):
        plot_ap_vs_time({"a": fake_result(0.5)}, tmp_path)


# ---------------------------------------------------------------- tools/eval_predictions.py


def _tool():
    spec = importlib.util.spec_from_file_location("eval_predictions", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_fixture(tmp_path):
    """Two sequences of 3 frames of 100 FPS infos, a vehicle and a pedestrian driving along x,
    and predictions that hold the t = 0 boxes (the pedestrian is slow enough to stay matched)."""
    gt_paths, preds = [], []
    for s in range(2):
        infos = []
        for f in range(3):
            annos = []
            for i in range(10):
                tau = f + i / 10
                boxes = np.array(
                    [
                        [10.0 + 1.0 * tau, 3.0 * s, 0.8, 4.5, 1.9, 1.6, 0.0, 10.0, 0.0],
                        [8.0 + 0.1 * tau, -4.0, 0.9, 0.8, 0.8, 1.75, 0.0, 1.0, 0.0],
                    ]
                )
                annos.append(
                    {
                        "name": np.array(["Vehicle", "Pedestrian"]),
                        "gt_boxes_lidar": boxes,
                        "obj_ids": np.array(["v", "p"]),
                        "difficulty": np.zeros(2, dtype=np.int32),
                        "num_points_in_gt": np.array([80, 30], dtype=np.int32),
                    }
                )
            info = {
                "sequence_name": f"segment-{s}",
                "sample_idx": f,
                "time_stamp": 100_000 * f,
                "pose": np.eye(4),
                "annos": annos,
            }
            infos.append(info)
            for i in range(10):
                preds.append(
                    {
                        "frame_id": f"segment-{s}_{f:03d}",
                        "time_index": i,
                        "name": annos[0]["name"],
                        "score": np.array([0.9, 0.8]),
                        "boxes_lidar": annos[0]["gt_boxes_lidar"][:, :7],
                    }
                )
        path = tmp_path / f"segment-{s}" / f"segment-{s}_interpolate_fov_bbox_lidar_check.pkl"
        path.parent.mkdir()
        path.write_bytes(pickle.dumps(infos))
        gt_paths.append(path)
    pred_path = tmp_path / "hold_preds.pkl"
    pred_path.write_bytes(pickle.dumps(preds))
    return gt_paths, pred_path


def test_cli_end_to_end_in_process(tmp_path, capsys):
    gt_paths, pred_path = write_fixture(tmp_path)
    out = tmp_path / "eval"
    rc = _tool().main(
        ["--gt", str(tmp_path), "--pred", str(pred_path), "--out", str(out),
         "--classes", "Vehicle", "Pedestrian", "--method", "hold_file",
         "--baselines", "online_hold", "online_const_velocity", "offline_box_interp"]
    )  # fmt: skip
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    rows = [line for line in captured.out.splitlines() if line.startswith("| ")]
    methods = [r.split("|")[1].strip() for r in rows[1:]]
    assert methods == ["hold_file", "online_hold", "online_const_velocity", "offline_box_interp"]
    doc = json.loads((out / "metrics.json").read_text())
    # The evaluation slices: in metrics.json per method, in table.md, one plot per slice.
    from pcdet_ev.evaluation.slices import SLICE_BINS

    assert list(doc["slices"]) == methods and set(doc["slices"]["hold_file"]) == {
        *SLICE_BINS, "births"
    }  # fmt: skip
    total = sum(doc["slices"]["hold_file"]["range"][b]["boxes"] for b in SLICE_BINS["range"])
    for name, bins in SLICE_BINS.items():
        assert sum(doc["slices"]["online_hold"][name][b]["boxes"] for b in bins) == total
    assert "### track_age: mAPH L2" in (out / "table.md").read_text()
    assert (out / "plots" / "slices_track_age.png").is_file()
    assert doc["meta"]["class_names"] == ["Vehicle", "Pedestrian"]
    assert doc["meta"]["counts"]["pairs"] == 60
    assert len(doc["meta"]["gt_files"]) == 2
    hold, file_hold = doc["methods"]["online_hold"], doc["methods"]["hold_file"]
    assert hold["pooled"] == file_hold["pooled"]  # the file holds exactly the hold baseline
    veh = metric_key("Vehicle", "LEVEL_2", "AP")
    # Held vehicle boxes fit the label at t = 0 only; interpolation and extrapolation track it.
    assert hold["per_time"]["0.0"][veh] == pytest.approx(1.0, abs=1e-6)
    assert hold["per_time"]["0.9"][veh] == pytest.approx(0.0, abs=1e-6)
    interp = doc["methods"]["offline_box_interp"]
    # The last frame of each sequence has no next frame: 2 of its 3 frames are interpolated.
    assert interp["per_time"]["0.9"][veh] == pytest.approx((2 / 3) ** 2, abs=1e-5)
    cv = doc["methods"]["online_const_velocity"]
    assert cv["per_time"]["0.9"][veh] == pytest.approx((2 / 3) ** 2, abs=1e-5)
    assert (out / "table.md").read_text().startswith("| Method |")
    if importlib.util.find_spec("matplotlib") is not None:
        assert len(list((out / "plots").glob("AP_vs_time_*.png"))) == 3
        assert len(list((out / "plots").glob("slices_*.png"))) == len(SLICE_BINS)


def test_gt_annos_as_an_object_array_read_like_the_list(tmp_path):
    # the official loaders wrap annos with np.array themselves, so GT pkls may hold them so
    gt_paths, _ = write_fixture(tmp_path)
    tool = _tool()
    ref = tool.load_gt_infos([str(p) for p in gt_paths])
    for path in gt_paths:
        store_annos_as_object_arrays(path)
    got = tool.load_gt_infos([str(p) for p in gt_paths])
    assert len(got) == len(ref) == 6 and all(isinstance(i["annos"], list) for i in got)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(
            a["annos"][9]["gt_boxes_lidar"], b["annos"][9]["gt_boxes_lidar"]
        )


def test_label_frame_flag_stamps_real_infos_and_refuses_a_disagreeing_one(tmp_path, capsys):
    # real Ev-Waymo infos do not say their label frame: --label-frame states it, and the
    # _odometry baselines then move the held boxes into the frame at t
    gt_paths, pred_path = write_fixture(tmp_path)
    tool = _tool()
    got = tool.load_gt_infos([str(p) for p in gt_paths], label_frame="sensor_at_t")
    assert {i["label_frame"] for i in got} == {"sensor_at_t"}
    assert all("label_frame" not in i for i in tool.load_gt_infos([str(gt_paths[0])]))
    infos = pickle.loads(gt_paths[0].read_bytes())
    infos[1]["label_frame"] = "active"
    gt_paths[0].write_bytes(pickle.dumps(infos))
    with pytest.raises(ValueError, match=r"gt_infos\[1\].*'label_frame' is 'active'"):
        tool.load_gt_infos([str(p) for p in gt_paths], label_frame="sensor_at_t")
    rc = tool.main(
        ["--gt", *map(str, gt_paths), "--pred", str(pred_path), "--out", str(tmp_path / "e"),
         "--label-frame", "sensor_at_t", "--no-plots", "--no-slices"]
    )  # fmt: skip
    assert rc == 2 and "--label-frame is 'sensor_at_t'" in capsys.readouterr().err


def test_cli_subprocess(tmp_path):
    gt_paths, pred_path = write_fixture(tmp_path)
    proc = subprocess.run(
        [sys.executable, str(TOOL), "--gt", *map(str, gt_paths), "--pred", str(pred_path),
         "--out", str(tmp_path / "eval"), "--no-plots"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "| hold_preds |" in proc.stdout
    assert (tmp_path / "eval" / "metrics.json").is_file()
    assert not (tmp_path / "eval" / "plots").exists()


@pytest.mark.parametrize(
    "case, match",
    [
        ("missing_gt", r"^error: --gt: file not found: .*nope\.pkl$"),
        ("missing_pred", r"^error: --pred: file not found: .*nope\.pkl$"),
        ("garbage_pred", r"^error: --pred .*garbage\.pkl: not a readable pickle"),
        ("dict_pred", r"^error: --pred .*: a dict must hold a 'predictions' list"),
        ("bad_field", r"^error: --pred .*predictions\[7\] \(frame 'segment-0_000', time_index 7\)"),
        ("ten_fps_gt", r"^error: --gt .*ten\.pkl: gt_infos\[0\] \(frame 'segment-0_000'\).*10 FPS"),
        ("method_count", r"^error: --method: 2 names for 1 --pred files$"),
        ("bad_time", r"^error: t = 0.25: not a label time"),
    ],
)
def test_cli_errors_are_one_line_with_exit_code_2(tmp_path, capsys, case, match):
    gt_paths, pred_path = write_fixture(tmp_path)
    gt, pred, extra = [str(p) for p in gt_paths], str(pred_path), []
    if case == "missing_gt":
        gt = [str(tmp_path / "nope.pkl")]
    elif case == "missing_pred":
        pred = str(tmp_path / "nope.pkl")
    elif case == "garbage_pred":
        pred = str(tmp_path / "garbage.pkl")
        Path(pred).write_bytes(b"not a pickle at all")
    elif case == "dict_pred":
        Path(pred).write_bytes(pickle.dumps({"preds": []}))
    elif case == "bad_field":
        preds = pickle.loads(Path(pred).read_bytes())
        preds[7]["boxes_lidar"] = np.zeros((2, 3))
        Path(pred).write_bytes(pickle.dumps(preds))
    elif case == "ten_fps_gt":
        infos = pickle.loads(gt_paths[0].read_bytes())
        for info in infos:
            info["annos"] = info["annos"][0]
        gt = [str(tmp_path / "ten.pkl")]
        Path(gt[0]).write_bytes(pickle.dumps(infos))
    elif case == "method_count":
        extra = ["--method", "a", "b"]
    elif case == "bad_time":
        extra = ["--times", "0.0", "0.25"]
    rc = _tool().main(["--gt", *gt, "--pred", pred, "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("error: ")
    assert re.search(match, err[0]), err[0]


def test_drop_last_frame_scores_the_frames_test_py_scores(tmp_path, capsys):
    """A test.py result.pkl has no predictions for each sequence's last frame (DROP_LAST_FRAME):
    without --drop-last-frame the tool warns, with the hint; with it those frames are left out."""
    gt_paths, pred_path = write_fixture(tmp_path)
    preds = pickle.loads(pred_path.read_bytes())
    last = {p["frame_id"] for p in preds if p["frame_id"].endswith("_002")}
    pred_path.write_bytes(pickle.dumps([p for p in preds if p["frame_id"] not in last]))
    args = ["--gt", str(tmp_path), "--pred", str(pred_path), "--classes", "Vehicle",
            "Pedestrian", "--no-plots", "--no-slices"]  # fmt: skip
    assert _tool().main([*args, "--out", str(tmp_path / "all")]) == 0
    err = capsys.readouterr().err
    assert "have no prediction" in err and "--drop-last-frame" in err
    assert _tool().main([*args, "--out", str(tmp_path / "dropped"), "--drop-last-frame"]) == 0
    assert "have no prediction" not in capsys.readouterr().err
    full = json.loads((tmp_path / "all" / "metrics.json").read_text())["meta"]["counts"]
    kept = json.loads((tmp_path / "dropped" / "metrics.json").read_text())["meta"]["counts"]
    assert kept["frames"] == full["frames"] - len(gt_paths) == len(gt_paths) * 2


@pytest.mark.parametrize(
    "field, change, match",
    [
        ("score", lambda a: a * 10, r"field 'score': expected confidences in \[0, 1\], got 9\.0"),
        ("score", lambda a: a * 0 - 1, r"field 'score': expected confidences in \[0, 1\], got -1"),
        ("score", lambda a: np.log(a / (1 - a)), r"'score': .*logits\? apply a sigmoid"),
        ("name", lambda a: np.array(["Truck", "Pedestrian"]), r"field 'name': 'Truck' is not a"),
        ("name", lambda a: np.array(["vehicle", "Pedestrian"]), r"did you mean 'Vehicle'\?"),
        ("boxes_lidar", lambda a: a * np.array([1, 1, 1, 0, 1, 1, 1.0]), r"size .* > 0"),
        ("boxes_lidar", lambda a: a * np.array([1, 1, 1, 1, -1, 1, 1.0]), r"size .* > 0"),
    ],
)
def test_predictions_that_cannot_be_scored_are_refused_naming_frame_field_value(
    tmp_path, capsys, field, change, match
):
    gt_paths, pred_path = write_fixture(tmp_path)
    preds = pickle.loads(pred_path.read_bytes())
    preds[13] = dict(
        preds[13],
        **{
            field: change(
                np.asarray(preds[13][field], np.float64) if field != "name" else preds[13][field]
            )
        },
    )
    pred_path.write_bytes(pickle.dumps(preds))
    rc = _tool().main(["--gt", str(tmp_path), "--pred", str(pred_path), "--out",
                       str(tmp_path / "e"), "--no-plots"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert re.search(match, err), err
    assert "frame 'segment-0_001'" in err
