"""Detector3DTemplate: model_info_dict wiring, checkpoint loading reports, spconv 1.x weights,
load_data_to_gpu, generate_prediction_dicts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pcdet_ev.config import ROOT_DIR, ConfigError, cfg_from_list, cfg_from_yaml_file
from pcdet_ev.datasets import DatasetTemplate, build_dataloader
from pcdet_ev.models import build_network, load_data_to_gpu
from pcdet_ev.training.checkpoint import checkpoint_state, save_checkpoint

CFG = ROOT_DIR / "cfgs" / "ev_synth_models" / "stage1_rcnn.yaml"


@pytest.fixture(scope="module")
def built(tiny_synth_root):
    torch.set_num_threads(1)
    cfg = cfg_from_yaml_file(CFG)
    cfg_from_list(["DATA_CONFIG.DATA_PATH", str(tiny_synth_root)], cfg)
    dataset, _, _ = build_dataloader(
        cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0, training=False
    )
    torch.manual_seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset).eval()
    return cfg, dataset, model


def test_model_info_flows_from_dataset_and_modules(built):
    cfg, dataset, model = built
    info = model.model_info_dict
    assert list(info["grid_size"]) == list(dataset.grid_size)
    assert info["num_point_features"] == model.backbone_3d.num_point_features == 64
    assert info["num_bev_features"] == 256 == model.backbone_2d.num_bev_features
    assert info["image_channels"] == model.image_backbone.num_image_features == 32
    assert [type(m).__name__ for m in model.module_list] == [
        "MeanVFE",
        "VoxelResBackBone8x",
        "HeightCompression",
        "BaseBEVBackbone",
        "ResNetFPN",
        "CenterHead",
        "RGBLiDARRoIHead",
    ]
    # OpenPCDet's state-dict keys: every module once, under its topology name
    keys = model.state_dict().keys()
    assert not any(k.startswith("module_list.") for k in keys)
    assert any(k.startswith("backbone_3d.conv1.") for k in keys)


def _outputs(model, dataset):
    batch = load_data_to_gpu(DatasetTemplate.collate_batch([dataset[0]]), "cpu")
    with torch.no_grad():
        preds, _ = model(batch)
    return preds[0]


def test_spconv1_checkpoint_loads_with_a_report(built, tmp_path):
    cfg, dataset, model = built
    ref = _outputs(model, dataset)
    state = checkpoint_state(model, None, 3, 30)
    # spconv 1.x layout of every sparse-conv weight: (kD, kH, kW, in, out)
    sparse = [
        k for k, v in state["model_state"].items() if k.startswith("backbone_3d") and v.dim() == 5
    ]
    assert sparse
    for k in sparse:
        state["model_state"][k] = state["model_state"][k].permute(1, 2, 3, 4, 0).contiguous()
    state["model_state"]["roi_head.not_a_layer.weight"] = torch.zeros(3)
    mismatched = "dense_head.heads_list.0.hm.1.weight"
    state["model_state"][mismatched] = torch.zeros(1, 2, 3, 3)
    path = save_checkpoint(state, tmp_path / "openpcdet_style.pth")
    torch.manual_seed(1)
    other = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset).eval()
    report = other.load_params_from_file(str(path), to_cpu=True)
    assert report["unexpected"] == ["roi_head.not_a_layer.weight"]
    assert len(report["mismatched"]) == 1 and report["mismatched"][0].startswith(mismatched)
    assert report["missing"] == []
    with torch.no_grad():
        other.dense_head.heads_list[0].hm[1].weight.copy_(
            model.dense_head.heads_list[0].hm[1].weight
        )
    out = _outputs(other, dataset)
    torch.testing.assert_close(out["pred_boxes"], ref["pred_boxes"])
    torch.testing.assert_close(out["pred_scores"], ref["pred_scores"])


def test_bad_checkpoints_name_the_file(built, tmp_path):
    _, _, model = built
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        model.load_params_from_file(str(tmp_path / "missing.pth"))
    torn = tmp_path / "torn.pth"
    torn.write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(ValueError, match="torn.pth"):
        model.load_params_from_file(str(torn))


def test_generate_prediction_dicts_maps_labels_to_names(built):
    _, dataset, _ = built
    batch = DatasetTemplate.collate_batch([dataset[0], dataset[1]])
    preds = [
        {
            "pred_boxes": torch.ones(2, 7),
            "pred_scores": torch.tensor([0.9, 0.2]),
            "pred_labels": torch.tensor([1, 3]),
        },
        {
            "pred_boxes": torch.zeros(0, 7),
            "pred_scores": torch.zeros(0),
            "pred_labels": torch.zeros(0, dtype=torch.long),
        },
    ]
    annos = dataset.generate_prediction_dicts(batch, preds, dataset.class_names)
    assert [a["frame_id"] for a in annos] == list(batch["frame_id"])
    assert list(annos[0]["name"]) == ["Vehicle", "Cyclist"] and annos[1]["boxes_lidar"].shape == (
        0,
        7,
    )
    assert annos[0]["time_index"] == 0 and annos[0]["t"] == 0.0
    bad = [
        {
            "pred_boxes": torch.ones(1, 7),
            "pred_scores": torch.ones(1),
            "pred_labels": torch.tensor([4]),
        }
    ]
    with pytest.raises(ValueError, match="1-based labels"):
        dataset.generate_prediction_dicts(batch, bad, dataset.class_names)


def test_load_data_to_gpu_types(built):
    _, dataset, _ = built
    batch = load_data_to_gpu(DatasetTemplate.collate_batch([dataset[0]]), "cpu")
    assert batch["voxels"].dtype == torch.float32 and batch["voxel_coords"].dtype == torch.int64
    assert batch["calib_K"].shape == (1, 3, 3) and batch["T_cam_lidar"].shape == (1, 4, 4)
    assert isinstance(batch["frame_id"], np.ndarray) and isinstance(batch["metadata"], list)


def test_a_section_naming_an_unknown_module_lists_the_known(built):
    cfg, dataset, _ = built
    model_cfg = dict(cfg.MODEL)
    model_cfg["BACKBONE_2D"] = {"NAME": "BaseBEVBackbon"}
    with pytest.raises(ConfigError, match=r"MODEL.BACKBONE_2D.NAME: .*BaseBEVBackbone"):
        build_network(model_cfg, 3, dataset)


SHIPPED = sorted((ROOT_DIR / "checkpoints").rglob("*.pth"))


@pytest.mark.parametrize("ckpt", SHIPPED, ids=lambda p: str(p.relative_to(ROOT_DIR)))
def test_shipped_checkpoint_matches_its_config(ckpt, tiny_synth_root):
    """checkpoints/<group>/<name>.pth is named after cfgs/<group>/<name>.yaml and loads into
    that config's model with every key present and none left over."""
    rel = ckpt.relative_to(ROOT_DIR / "checkpoints").with_suffix(".yaml")
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs" / rel)
    cfg_from_list(["DATA_CONFIG.DATA_PATH", str(tiny_synth_root)], cfg)
    dataset, _, _ = build_dataloader(
        cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0, training=False
    )
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    report = model.load_params_from_file(str(ckpt), to_cpu=True)
    assert report["missing"] == [] and report["unexpected"] == [] and report["mismatched"] == []
    assert ckpt.stat().st_size <= 20 * 2**20


def test_oracle_sample_is_the_sensor_data_at_t(built, tiny_synth_root):
    _, dataset, _ = built
    assert dataset.has_oracle()
    active = dataset[0]
    j = 4
    oracle = dataset.oracle_sample(0, j)
    info = dataset.infos[0]
    raw = np.load(
        tiny_synth_root
        / info["sequence_name"]
        / "oracle"
        / "lidar_fov"
        / f"{int(info['sample_idx']):04d}_{j}.npy"
    )
    assert not np.array_equal(oracle["voxels"], active["voxels"])
    # the points inside the range are those of the oracle file (shuffling is off in test mode)
    pts = oracle["points"]
    assert pts.shape[1] == 4 and len(pts) <= len(raw)
    assert np.isin(pts[:, 0], raw[:, 0].astype(np.float32)).all()
    n_t = len(info["annos"][j]["name"])
    assert oracle["gt_boxes"].shape[1] == 8 and len(oracle["gt_boxes"]) <= n_t


# -- checkpoints are verified when loaded (pcdet_ev.utils.checkpoint_check) ----------------------
def _flip_record_bytes(path, n=64):
    """Flips n bytes inside the data of the zip checkpoint's largest record."""
    import zipfile

    with zipfile.ZipFile(path) as z:
        info = max(z.infolist(), key=lambda i: i.compress_size)
    raw = bytearray(path.read_bytes())
    name_len = int.from_bytes(raw[info.header_offset + 26 : info.header_offset + 28], "little")
    extra_len = int.from_bytes(raw[info.header_offset + 28 : info.header_offset + 30], "little")
    start = info.header_offset + 30 + name_len + extra_len + info.compress_size // 2
    for i in range(start, start + n):
        raw[i] ^= 0xFF
    path.write_bytes(bytes(raw))
    return info.filename


def _bad_state(model, kind):
    state = checkpoint_state(model, None, 3, 30)
    ms = state["model_state"]
    key = "dense_head.heads_list.0.center.1.weight"
    if kind == "inf":
        ms[key] = ms[key].clone()
        ms[key].view(-1)[0] = float("inf")
    elif kind == "nan":
        ms[key] = torch.full_like(ms[key], float("nan"))
    elif kind == "int":
        ms[key] = ms[key].to(torch.int32)
    elif kind == "list":
        state["model_state"] = list(ms.values())
    elif kind == "tensor":
        state["model_state"] = torch.zeros(3)
    elif kind == "not_a_tensor":
        ms[key] = "weights"
    return state, key


@pytest.mark.parametrize(
    "kind, match",
    [
        ("inf", r"\['dense_head.heads_list.0.center.1.weight'\] holds 1 non-finite"),
        ("nan", r"\['dense_head.heads_list.0.center.1.weight'\] holds \d+ non-finite"),
        ("int", r"\['dense_head.heads_list.0.center.1.weight'\] is torch.int32, but the model"),
        ("list", r"'model_state' is a list, expected a dict"),
        ("tensor", r"'model_state' is a Tensor, expected a dict"),
        ("not_a_tensor", r"\['dense_head.heads_list.0.center.1.weight'\] is a str"),
    ],
)
def test_a_checkpoint_with_bad_weights_is_refused_naming_file_and_key(built, tmp_path, kind, match):
    from pcdet_ev.training.checkpoint import read_checkpoint

    _, _, model = built
    state, _ = _bad_state(model, kind)
    path = save_checkpoint(state, tmp_path / f"{kind}.pth")
    for load in (model.load_params_for_eval, model.load_params_from_file):
        with pytest.raises(ValueError, match=match) as err:
            load(str(path))
        assert f"{kind}.pth" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ValueError, match=match):
        model.load_params_with_optimizer(str(path))
    if kind != "int":  # resume's reader checks what needs no model (the dtype check does)
        with pytest.raises(ValueError, match=match):
            read_checkpoint(path)


def test_a_damaged_or_foreign_checkpoint_file_is_refused_before_loading(built, tmp_path):
    from pcdet_ev.training.checkpoint import find_resume_checkpoint, read_checkpoint

    _, _, model = built
    good = save_checkpoint(checkpoint_state(model, None, 3, 30), tmp_path / "good.pth")
    model.load_params_for_eval(str(good))  # the untouched copy loads
    flipped = tmp_path / "ckpt" / "checkpoint_epoch_4.pth"
    flipped.parent.mkdir()
    flipped.write_bytes(good.read_bytes())
    record = _flip_record_bytes(flipped)
    for load in (model.load_params_for_eval, model.load_params_with_optimizer, read_checkpoint):
        with pytest.raises(
            ValueError, match=rf"checkpoint_epoch_4.pth: .*'{record}' fails its CRC"
        ):
            load(str(flipped))
    # resume skips it (logged) rather than training on from damaged weights, and a text
    # latest_model.pth does not block resuming from a good epoch checkpoint
    assert find_resume_checkpoint(flipped.parent) is None
    (flipped.parent / "latest_model.pth").write_text("not a checkpoint\n")
    ok = flipped.parent / "checkpoint_epoch_2.pth"
    ok.write_bytes(good.read_bytes())
    assert find_resume_checkpoint(flipped.parent) == ok
    text = tmp_path / "notes.pth"
    text.write_text("epoch 3, lr 0.003\n")
    for load in (model.load_params_for_eval, read_checkpoint):
        with pytest.raises(ValueError, match=r"notes.pth: not a PyTorch checkpoint"):
            load(str(text))
