"""The batch_dict contract (docs/BATCH_DICT.md) on real collated batches of both loaders.

Every registered module that takes a batch_dict declares `BATCH_READS` / `BATCH_WRITES` (the
detectors declare what they read themselves, beside their modules). Real batches of the
Ev-Waymo and DSEC-3DOD loaders run, in training and in eval, through every shipped model
chain; each module reads and writes only what it declares, and over all runs every declared key
is used. Every key a loader produces and every declared key is a row of the BATCH_DICT.md
table. The training steps backpropagate into every trainable parameter: these runs are the
input recipe of the DENSE_HEAD, ROI_HEAD, DETECTOR and DATASET registry kinds
(helpers.WHOLE_BATCH_KINDS; test_backbones_3d covers the other kinds module by module, the
event encoders included: they map a tensor to a tensor and declare no batch keys).
"""

from __future__ import annotations

import re
from collections import defaultdict
from typing import Any, Dict, Set

import numpy as np
import pytest
import torch
from easydict import EasyDict
from helpers import WHOLE_BATCH_KINDS, dsec_model_cfg, small_training_step, write_dsec_fixture

from pcdet_ev.config import ROOT_DIR, cfg_from_yaml_file
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.models import build_network, load_data_to_gpu
from pcdet_ev.registry import REGISTRIES
from pcdet_ev.utils.frames import frame_id_of

SYNTH = ROOT_DIR / "cfgs" / "ev_synth_models"
DSEC = ROOT_DIR / "cfgs" / "dsec_models"
DETECTOR_OWNER = "<detector>"


class RecordingDict(dict):
    """A batch_dict that records, per owner (the module running), the keys read and written."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.owner = DETECTOR_OWNER
        self.reads: Dict[str, Set[str]] = defaultdict(set)
        self.writes: Dict[str, Set[str]] = defaultdict(set)

    def __getitem__(self, key):
        self.reads[self.owner].add(key)
        return super().__getitem__(key)

    def get(self, key, default=None):
        self.reads[self.owner].add(key)
        return super().get(key, default)

    def __contains__(self, key):
        self.reads[self.owner].add(key)
        return super().__contains__(key)

    def __setitem__(self, key, value):
        self.writes[self.owner].add(key)
        super().__setitem__(key, value)

    def pop(self, key, *default):
        self.reads[self.owner].add(key)
        self.writes[self.owner].add(key)
        return super().pop(key, *default)

    def setdefault(self, key, default=None):
        self.reads[self.owner].add(key)
        if not super().__contains__(key):
            self.writes[self.owner].add(key)
        return super().setdefault(key, default)

    def update(self, *args, **kwargs):
        new = dict(*args, **kwargs)
        self.writes[self.owner].update(new)
        super().update(new)


def _attribute_calls(obj: Any, method: str, owner: str, holder: list) -> None:
    """obj.method runs with the recording batch's owner set to `owner`."""
    inner = getattr(obj, method)

    def wrapped(*args, **kwargs):
        batch = holder[0]
        previous, batch.owner = batch.owner, owner
        try:
            return inner(*args, **kwargs)
        finally:
            batch.owner = previous

    setattr(obj, method, wrapped)


def _synth_cfg(name: str, root, **names):
    cfg = cfg_from_yaml_file(SYNTH / name)
    cfg.DATA_CONFIG.DATA_PATH = str(root)
    cfg.MODEL.POST_PROCESSING.SCORE_THRESH = 0.0  # untrained: keep the boxes
    for section, new in names.items():
        if section == "MODEL":
            cfg.MODEL.NAME = new
        else:
            cfg.MODEL[section].NAME = new
    return cfg


def _cases(synth_root, dsec_root):
    """case id -> (config, modes): every registered batch module, detector and dataset class
    runs at least once, and the full chains of both loaders in training and in eval."""
    both, train = ("train", "eval"), ("train",)
    voxel_rcnn = {
        "MODEL": "VoxelRCNN",
        "ROI_HEAD": "VoxelRCNNHead",
        "BACKBONE_3D": "VoxelBackBone8x",
    }
    rcnn = _synth_cfg("stage1_rcnn.yaml", synth_root, **voxel_rcnn)
    rcnn.MODEL.BACKBONE_3D.NUM_OUT_FEATURES = 64  # HeightCompression's 128 = 64 x depth 2
    dsec = dsec_model_cfg(DSEC / "ev3dod_small.yaml", dsec_root)
    small_training_step(dsec)  # the paper's 10 training blind times x 128 RoIs cost 30 s here
    prior = _synth_cfg("ev3dod_small.yaml", synth_root)
    prior.MODEL.EVENT_ROI_HEAD.MOTION_PRIOR = True  # _run gives its dataset a track prior table
    fusion = _synth_cfg("ev3dod_small_track_fusion.yaml", synth_root)  # Ev3DOD reads the table
    anchor = _synth_cfg(
        "centerpoint_pillar.yaml", synth_root, MODEL="PointPillar", VFE="DynPillarVFE"
    )
    stride = anchor.MODEL.DENSE_HEAD.TARGET_ASSIGNER_CONFIG.FEATURE_MAP_STRIDE
    anchor.MODEL.DENSE_HEAD = EasyDict(
        NAME="AnchorHeadSingle",
        USE_DIRECTION_CLASSIFIER=True,
        ANCHOR_GENERATOR_CONFIG=[
            dict(
                class_name=name,
                anchor_sizes=[size],
                anchor_rotations=[0, 1.57],
                anchor_bottom_heights=[0],
                feature_map_stride=stride,
                matched_threshold=0.5,
                unmatched_threshold=0.35,
            )
            for name, size in zip(
                anchor.CLASS_NAMES, [[4.7, 2.1, 1.7], [0.91, 0.86, 1.73], [1.78, 0.84, 1.78]]
            )
        ],
        TARGET_ASSIGNER_CONFIG={"NAME": "AxisAlignedTargetAssigner"},
        LOSS_CONFIG={"LOSS_WEIGHTS": {"code_weights": [1.0] * 7}},
    )
    return {
        "synth/pointpillar_anchor_head": (anchor, both),
        "synth/centerpoint_pillar": (_synth_cfg("centerpoint_pillar.yaml", synth_root), train),
        "synth/centerpoint_res": (_synth_cfg("centerpoint_res.yaml", synth_root), ("eval",)),
        "synth/centerpoint_res_dyn_voxel": (
            _synth_cfg("centerpoint_res.yaml", synth_root, VFE="DynMeanVFE"),
            train,
        ),
        "synth/stage1_rcnn": (_synth_cfg("stage1_rcnn.yaml", synth_root), both),
        "synth/voxel_rcnn": (rcnn, train),
        "synth/ev3dod_small": (_synth_cfg("ev3dod_small.yaml", synth_root), both),
        "synth/ev3dod_small_prior": (prior, train),
        "synth/ev3dod_small_track_fusion": (fusion, ("eval",)),
        "dsec/ev3dod_small": (dsec, both),
    }


def _built_classes(cfg) -> Dict[str, Set[type]]:
    """Registry kind -> the classes the config builds (by their sections' NAMEs)."""
    model = cfg.MODEL
    built: Dict[str, Set[type]] = defaultdict(set)
    built["DETECTOR"].add(REGISTRIES["DETECTOR"].get(model.NAME))
    built["DATASET"].add(REGISTRIES["DATASET"].get(cfg.DATA_CONFIG.DATASET))
    sections = {"EVENT_ROI_HEAD": "ROI_HEAD", "EVENT_BACKBONE": "EVENT_BACKBONE"}
    for kind in ("VFE", "BACKBONE_3D", "MAP_TO_BEV", "BACKBONE_2D", "IMAGE_BACKBONE"):
        sections[kind] = kind
    sections.update(DENSE_HEAD="DENSE_HEAD", ROI_HEAD="ROI_HEAD")
    for section, kind in sections.items():
        if model.get(section) is not None:
            built[kind].add(REGISTRIES[kind].get(model[section].NAME))
    return built


def _run(cfg, training: bool):
    """One real batch through the model with every module's reads and writes recorded."""
    torch.manual_seed(0)
    ds, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, dist=False,
                                     workers=0, training=training, seed=0)  # fmt: skip
    if cfg.MODEL.get("EVENT_ROI_HEAD", {}).get("MOTION_PRIOR") or cfg.MODEL.get("TRACK_FUSION"):
        row = np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 3.0]], np.float32)
        ds.track_prior = {frame_id_of(info): row for info in ds.infos}
    batch = next(iter(loader))
    load_data_to_gpu(batch, torch.device("cpu"))
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).train(training)
    holder: list = [None]
    owners = {DETECTOR_OWNER: type(model)}
    for module in model.module_list:
        _attribute_calls(module, "forward", type(module).__name__, holder)
        owners[type(module).__name__] = type(module)
    head = getattr(model, "event_roi_head", None)
    if head is not None:
        _attribute_calls(head, "prepare", type(head).__name__, holder)
        owners[type(head).__name__] = type(head)
    recording = RecordingDict(batch)
    holder[0] = recording
    out = model(recording)
    grads = {}
    if training:
        out[0]["loss"].backward()
        grads = {n: p.grad for n, p in model.named_parameters() if p.requires_grad}
    return {
        "batch_keys": set(batch),
        "reads": dict(recording.reads),
        "writes": dict(recording.writes),
        "owners": owners,
        "grads": grads,
        "built": _built_classes(cfg),
    }


def _run_proposal_layer(cfg):
    """The RoI head's other input: no rois, proposals from batch_box_preds / batch_cls_preds."""
    torch.manual_seed(0)
    ds, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, dist=False,
                                     workers=0, training=False, seed=0)  # fmt: skip
    batch = next(iter(loader))
    load_data_to_gpu(batch, torch.device("cpu"))
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).eval()
    with torch.no_grad():
        for module in model.module_list[:-2]:  # up to the BEV features
            batch = module(batch)
    boxes = torch.tensor([[5.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.1]]).repeat(2, 6, 1)
    boxes[:, :, 0] += torch.arange(6.0)[None] * 5
    batch["batch_box_preds"] = boxes
    batch["batch_cls_preds"] = torch.rand(2, 6, len(cfg.CLASS_NAMES))
    recording = RecordingDict(batch)
    recording.owner = type(model.roi_head).__name__
    with torch.no_grad():
        model.roi_head(recording)
    assert recording["rois"].shape[0] == 2
    return {
        "batch_keys": set(),
        "reads": dict(recording.reads),
        "writes": dict(recording.writes),
        "owners": {recording.owner: type(model.roi_head)},
        "grads": {},
        "built": {},
    }


@pytest.fixture(scope="module")
def runs(tiny_synth_root, tmp_path_factory):
    dsec_root = tmp_path_factory.mktemp("dsec_contract")
    write_dsec_fixture(dsec_root)
    cases = _cases(tiny_synth_root, dsec_root)
    out = {}
    for case, (cfg, modes) in cases.items():
        for mode in modes:
            out[(case, mode)] = _run(cfg, mode == "train")
    stage1 = cases["synth/stage1_rcnn"][0]
    out[("synth/stage1_rcnn", "proposal_layer")] = _run_proposal_layer(stage1)
    return out


def _declared(cls, attr: str) -> Set[str]:
    value = getattr(cls, attr, None)
    assert value is not None, f"{cls.__name__} declares no {attr} (docs/BATCH_DICT.md)"
    return set(value)


def test_each_module_reads_and_writes_only_what_it_declares(runs):
    for (case, mode), run in runs.items():
        for owner, cls in run["owners"].items():
            reads = run["reads"].get(owner, set())
            writes = run["writes"].get(owner, set())
            extra_reads = reads - _declared(cls, "BATCH_READS")
            extra_writes = writes - _declared(cls, "BATCH_WRITES")
            assert not extra_reads, f"{case} {mode}: {cls.__name__} reads undeclared {extra_reads}"
            assert not extra_writes, (
                f"{case} {mode}: {cls.__name__} writes undeclared {extra_writes}"
            )


def _declaring_class(cls: type, attr: str) -> type:
    """The class whose body declares `attr` (a subclass inheriting it shares its usage)."""
    return next(c for c in cls.__mro__ if attr in vars(c))


def test_every_declared_key_is_used(runs):
    used: Dict[tuple, Set[str]] = defaultdict(set)
    for run in runs.values():
        for owner, cls in run["owners"].items():
            for attr, seen in (("BATCH_READS", run["reads"]), ("BATCH_WRITES", run["writes"])):
                used[_declaring_class(cls, attr), attr] |= seen.get(owner, set())
    for (cls, attr), keys in used.items():
        stale = _declared(cls, attr) - keys
        assert not stale, f"{cls.__name__}.{attr}: declared, never used in any run: {stale}"


def test_every_registered_batch_module_detector_and_dataset_ran(runs):
    ran: Dict[str, Set[type]] = defaultdict(set)
    for run in runs.values():
        for kind, classes in run["built"].items():
            ran[kind] |= classes
    kinds = WHOLE_BATCH_KINDS | {"VFE", "BACKBONE_3D", "MAP_TO_BEV", "BACKBONE_2D"}
    for kind in sorted(kinds | {"IMAGE_BACKBONE"}):
        missing = sorted(n for n, cls in REGISTRIES[kind].items() if cls not in ran[kind])
        assert not missing, f"{kind}: no contract run builds {missing}; add a case"


def test_training_steps_reach_every_trainable_parameter(runs):
    for (case, mode), run in runs.items():
        if mode != "train":
            continue
        assert run["grads"], f"{case}: nothing trainable"
        missing = sorted(n for n, g in run["grads"].items() if g is None)
        assert not missing, f"{case}: no gradient for {missing[:5]} ({len(missing)} params)"
        for name, grad in run["grads"].items():
            assert torch.isfinite(grad).all(), f"{case}: {name}"
        assert any(g.abs().sum() > 0 for g in run["grads"].values()), case


def _documented_keys() -> Set[str]:
    """The keys named in the first column of docs/BATCH_DICT.md's tables."""
    keys = set()
    for line in (ROOT_DIR / "docs" / "BATCH_DICT.md").read_text(encoding="utf-8").splitlines():
        if line.startswith("| `"):
            first = line.split("|")[1]
            keys |= set(re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)`", first))
    return keys


def test_every_loader_key_and_declared_key_is_a_row_of_batch_dict_md(runs):
    documented = _documented_keys()
    for (case, mode), run in runs.items():
        missing = run["batch_keys"] - documented
        assert not missing, f"{case} {mode}: loader keys not in docs/BATCH_DICT.md: {missing}"
    classes = {cls for run in runs.values() for cls in run["owners"].values()}
    for cls in classes:
        for attr in ("BATCH_READS", "BATCH_WRITES"):
            missing = _declared(cls, attr) - documented
            assert not missing, f"{cls.__name__}.{attr} not in docs/BATCH_DICT.md: {missing}"


def test_both_loaders_give_the_same_keys(runs):
    for mode in ("train", "eval"):
        synth = runs[("synth/ev3dod_small", mode)]["batch_keys"]
        dsec = runs[("dsec/ev3dod_small", mode)]["batch_keys"]
        assert synth == dsec, (mode, synth ^ dsec)
