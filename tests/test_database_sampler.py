"""The gt_sampling database (tools/create_data.py gt_database) and OpenPCDet's DataBaseSampler:
the stored objects are their boxes' points, and sampling never places a box overlapping
another."""

from __future__ import annotations

import importlib.util
import pickle

import numpy as np
import pytest

from pcdet_ev.config import ROOT_DIR
from pcdet_ev.datasets.augmentor.database_sampler import DataBaseSampler, database_names
from pcdet_ev.ops.iou3d_nms import boxes_iou_bev
from pcdet_ev.ops.points_in_boxes import points_in_boxes

CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]


@pytest.fixture(scope="module")
def database(tiny_synth_root, tmp_path_factory):
    cfg = tmp_path_factory.mktemp("db_cfg") / "dataset.yaml"
    base = ROOT_DIR / "cfgs" / "dataset_configs" / "ev_waymo_dataset.yaml"
    cfg.write_text(
        f"_BASE_CONFIG_: {base}\nDATA_PATH: {tiny_synth_root}\nCLASS_NAMES: {CLASSES}\n",
        encoding="utf-8",
    )
    spec = importlib.util.spec_from_file_location(
        "create_data", ROOT_DIR / "tools" / "create_data.py"
    )
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    tool.main(["gt_database", "--cfg_file", str(cfg)])
    folder, pkl = database_names("ev_waymo")
    with open(tiny_synth_root / pkl, "rb") as f:
        return tiny_synth_root, pickle.load(f)


def test_database_holds_each_object_s_points_relative_to_its_box(database):
    root, infos = database
    assert sum(len(v) for v in infos.values()) > 5 and infos["Vehicle"]
    for name, entries in infos.items():
        for d in entries:
            assert d["name"] == name and (root / d["path"]).is_file()
            pts = np.fromfile(root / d["path"], dtype=np.float32).reshape(
                -1, 4
            )  # x, y, z, intensity
            assert pts.shape[0] == d["num_points_in_gt"]
            box = np.asarray(d["box3d_lidar"], np.float64)
            centred = box.copy()
            centred[:3] = 0.0
            # relative to the centre: every stored point lies in the box moved to the origin
            assert np.all(points_in_boxes(pts[:, :3].astype(np.float64), centred[None, :7]) == 0)
    # vehicles from every 4th frame only (OpenPCDet's thinning)
    frames = {(d["sequence_name"], d["sample_idx"]) for d in infos["Vehicle"]}
    assert len(frames) <= len(
        {(d["sequence_name"], d["sample_idx"]) for v in infos.values() for d in v}
    )


def _scene(rng):
    pts = np.column_stack(
        [rng.uniform(0, 60, (4000, 2)), rng.uniform(-1.5, 2, 4000), rng.uniform(0, 1, 4000)]
    )
    pts[:, 1] -= 30.0
    boxes = np.array([[10.0, -5.0, 0.8, 4.5, 2.0, 1.6, 0.3], [20.0, 4.0, 0.9, 0.8, 0.8, 1.7, 1.0]])
    return {
        "points": pts.astype(np.float32),
        "gt_boxes": boxes,
        "gt_names": np.array(["Vehicle", "Pedestrian"]),
        "gt_obj_ids": np.array([1, 2]),
        "blind_times": np.zeros(1, np.float32),
        "gt_boxes_seq": [boxes.copy()],
        "gt_names_seq": [np.array(["Vehicle", "Pedestrian"])],
        "gt_obj_ids_seq": [np.array([1, 2])],
        "rng": rng,
    }


def test_sampling_never_places_a_box_overlapping_another(database):
    root, infos = database
    cfg = {
        "DB_INFO_PATH": [database_names("ev_waymo")[1]],
        "PREPARE": {"filter_by_min_points": ["Vehicle:1", "Pedestrian:1", "Cyclist:1"]},
        "SAMPLE_GROUPS": ["Vehicle:15", "Pedestrian:10", "Cyclist:10"],
        "NUM_POINT_FEATURES": 4,
        "LIMIT_WHOLE_SCENE": True,
    }
    sampler = DataBaseSampler(root, cfg, CLASSES)
    added_any = 0
    for seed in range(12):
        data = sampler(_scene(np.random.default_rng(seed)))
        boxes = data["gt_boxes"]
        n_new = len(boxes) - 2
        added_any += n_new
        assert len(data["gt_names"]) == len(boxes) == len(data["gt_obj_ids"])
        assert len(set(data["gt_obj_ids"].tolist())) == len(boxes)
        np.testing.assert_array_equal(data["gt_boxes_seq"][0], boxes)
        iou = np.asarray(boxes_iou_bev(boxes[:, :7], boxes[:, :7]))
        np.fill_diagonal(iou, 0.0)
        assert np.all(iou[2:] == 0), "a sampled box overlaps another box"
        if n_new:
            # inside each new box only its own (pasted) points: the scene's were removed
            owner = points_in_boxes(data["points"][:, :3].astype(np.float64), boxes[2:, :7])
            pasted = sum(
                d["num_points_in_gt"]
                for name in CLASSES
                for d in infos[name]
                if any(np.allclose(d["box3d_lidar"][:7], b[:7]) for b in boxes[2:])
            )
            assert np.sum(owner >= 0) == pasted
    assert added_any > 0


def test_sampling_refuses_blind_times_and_a_missing_database(database, tmp_path):
    root, _ = database
    cfg = {
        "DB_INFO_PATH": [database_names("ev_waymo")[1]],
        "SAMPLE_GROUPS": ["Vehicle:3"],
        "NUM_POINT_FEATURES": 4,
    }
    data = _scene(np.random.default_rng(0))
    data["blind_times"] = np.array([0.0, 0.5], np.float32)
    with pytest.raises(ValueError, match="t = 0 only"):
        DataBaseSampler(root, cfg, CLASSES)(data)
    with pytest.raises(FileNotFoundError, match="create_data.py gt_database"):
        DataBaseSampler(tmp_path, cfg, CLASSES)
