"""A third-party module written the OpenPCDet way: docs/CONFIGS.md's example (read from the doc,
so the two cannot drift), run from another folder through CUSTOM_IMPORTS; OpenPCDet's positional
constructors; a subclass without CONFIG_KEYS of its own warns for its own keys, never fails."""

from __future__ import annotations

import os
import re
import sys
import warnings
from pathlib import Path

import pytest
import torch
from helpers import REPO, run_tool, tiny_tool_args

from pcdet_ev.config import ConfigError
from pcdet_ev.models.module_config import check_module_cfg


def doc_example(tmp_path: Path) -> tuple:
    """docs/CONFIGS.md "Write your own module": the Python and YAML blocks -> files in tmp_path."""
    text = (REPO / "docs" / "CONFIGS.md").read_text()
    section = text[text.index("## Write your own module") : text.index("## Declared keys")]
    code, config = re.findall(r"```(?:python|yaml)\n(.*?)```", section, flags=re.S)
    (tmp_path / "my_heads.py").write_text(code)
    cfg = tmp_path / "my_centerpoint.yaml"
    cfg.write_text(config)
    return tmp_path / "my_heads.py", cfg


def test_doc_example_trains_from_another_folder(tmp_path, tiny_synth_root):
    module, cfg = doc_example(tmp_path)
    env_path = os.environ.get("PYTHONPATH", "")
    os.environ["PYTHONPATH"] = f"{tmp_path}{os.pathsep}{env_path}"
    try:
        run = run_tool(
            "train.py",
            [
                *tiny_tool_args(cfg, tiny_synth_root, tmp_path / "out"),
                "--epochs",
                "1",
                "--set",
                "DATA_CONFIG.DATA_PATH",
                str(tiny_synth_root),
            ],  # fmt: skip
            tmp_path,
        )
    finally:
        os.environ["PYTHONPATH"] = env_path
    assert run.returncode == 0, run.stderr[-3000:]
    assert "TemperatureCenterHead declares no CONFIG_KEYS of its own; 'TEMPERATURE'" in run.stderr
    assert (tmp_path / "out" / "ckpt" / "checkpoint_epoch_1.pth").is_file()


def test_doc_example_divides_the_heatmap_logits(tmp_path, tiny_synth_root):
    """The example's TEMPERATURE reaches its code: the same weights give sigmoid(hm / 2)."""
    from pcdet_ev.config import load_config
    from pcdet_ev.datasets import DatasetTemplate, EvWaymoDataset
    from pcdet_ev.models import build_network, load_data_to_gpu

    _, cfg_path = doc_example(tmp_path)
    sys.path.insert(0, str(tmp_path))
    try:
        with pytest.warns(UserWarning, match="read by it alone and unchecked"):
            cfg = load_config(cfg_path, ["DATA_CONFIG.DATA_PATH", str(tiny_synth_root)])
        ds = EvWaymoDataset(dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES,
                            training=False)  # fmt: skip
        torch.manual_seed(0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).eval()
        head = model.dense_head
        assert type(head).__name__ == "TemperatureCenterHead" and head.temperature == 2.0
        batch = load_data_to_gpu(DatasetTemplate.collate_batch([ds[0]]), "cpu")
        with torch.no_grad():
            model(batch)
        preds = head.forward_ret_dict["pred_dicts"]
        hot = [dict(p, hm=p["hm"] * 50) for p in preds]  # some cells above SCORE_THRESH
        got = head.generate_predicted_boxes(1, hot)[0]["pred_scores"]
        head.temperature = 1.0
        plain = head.generate_predicted_boxes(1, [dict(p, hm=p["hm"] / 2) for p in hot])[0]
        torch.testing.assert_close(got, plain["pred_scores"])
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("my_heads", None)


def test_openpcdet_positional_constructors():
    """OpenPCDet's argument order, positionally, for the OpenPCDet-named modules."""
    from pcdet_ev.models.backbones_2d.base_bev_backbone import BaseBEVBackbone
    from pcdet_ev.models.backbones_2d.map_to_bev.height_compression import HeightCompression
    from pcdet_ev.models.backbones_2d.map_to_bev.pointpillar_scatter import PointPillarScatter
    from pcdet_ev.models.backbones_3d.vfe.mean_vfe import MeanVFE
    from pcdet_ev.models.backbones_3d.vfe.pillar_vfe import PillarVFE
    from pcdet_ev.models.dense_heads import CenterHead

    assert MeanVFE({}, 4).get_output_feature_dim() == 4
    PillarVFE({"NUM_FILTERS": [16]}, 4, [0.2, 0.2, 6.0], [0, -10, -2, 20, 10, 4])
    HeightCompression({"NUM_BEV_FEATURES": 128})
    PointPillarScatter({"NUM_BEV_FEATURES": 16}, [100, 100, 1])
    BaseBEVBackbone({"LAYER_NUMS": [1], "LAYER_STRIDES": [1], "NUM_FILTERS": [8],
                     "UPSAMPLE_STRIDES": [1], "NUM_UPSAMPLE_FILTERS": [8]}, 16)  # fmt: skip
    from pcdet_ev.config import cfg_from_yaml_file

    head_cfg = cfg_from_yaml_file(
        REPO / "cfgs/ev_synth_models/centerpoint_res.yaml"
    ).MODEL.DENSE_HEAD
    names = ["Vehicle", "Pedestrian", "Cyclist"]
    head = CenterHead(head_cfg, 32, 3, names, [400, 400, 40], [0, -40, -3, 80, 40, 3],
                      [0.2, 0.2, 0.15], True)  # fmt: skip
    assert head.predict_boxes_when_training is True


def test_a_subclass_without_config_keys_keeps_its_parents_checks(tmp_path):
    from pcdet_ev.models.dense_heads import CenterHead

    subclass = type("MyHead", (CenterHead,), {"__module__": "my_project.heads"})
    with pytest.warns(UserWarning, match=r"MODEL.DENSE_HEAD: MyHead declares no CONFIG_KEYS of "
                      r"its own; 'MY_KEY' not in CenterHead's"):  # fmt: skip
        check_module_cfg(subclass, {"NAME": "MyHead", "MY_KEY": 1}, "MODEL.DENSE_HEAD")
    # A key the parent does not have may be the subclass's own: a warning, never an error,
    # that names the parent key it may misspell. Declared keys: checked, no warning.
    with pytest.warns(UserWarning, match=r"'NUM_HM_CONVV' \(did you mean 'NUM_HM_CONV'\?\)"):
        check_module_cfg(subclass, {"NUM_HM_CONVV": 2, "MY_KEY": 1}, "MODEL.DENSE_HEAD")
    from pcdet_ev.config.keys import Key

    declared = type(
        "MyCheckedHead",
        (CenterHead,),
        {"__module__": "my_project.heads",
         "CONFIG_KEYS": {**CenterHead.CONFIG_KEYS, "MY_KEY": Key("int", 1, "mine")}},
    )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_module_cfg(declared, {"MY_KEY": 1}, "MODEL.DENSE_HEAD")
        with pytest.raises(ConfigError, match="unknown key 'OTHER'"):
            check_module_cfg(declared, {"OTHER": 1}, "MODEL.DENSE_HEAD")
    # pcdet_ev's own classes never get the lenient rule.
    with pytest.raises(ConfigError, match="unknown key 'MY_KEY'"):
        check_module_cfg(CenterHead, {"MY_KEY": 1}, "MODEL.DENSE_HEAD")
