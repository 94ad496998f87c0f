"""Untrusted input: info / prediction pickles and checkpoints that hold code are refused, with
a ValueError naming the file, before the code runs; what those files legitimately hold loads."""

from __future__ import annotations

import builtins
import collections
import importlib.util
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from pcdet_ev.config import cfg_from_yaml_file
from pcdet_ev.datasets import EvWaymoDataset
from pcdet_ev.training.checkpoint import checkpoint_state, read_checkpoint, save_checkpoint
from pcdet_ev.training.optimization import OneCycle
from pcdet_ev.utils.safe_pickle import RefusedInputError, load_pickle, loads, safe_load

REPO = Path(__file__).resolve().parents[1]

SEQ = "segment-evil_with_camera_labels"
DTYPES = [
    "bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
    "float16", "float32", "float64", "complex64", "complex128", "<U7", "S4", "V3",
    "datetime64[ns]", "timedelta64[s]", ">f4", ">i8",
]  # fmt: skip


class _Evil:
    """Unpickling it would run `fn(*args)`."""

    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


def _evil_objects(marker: Path) -> dict:
    code = f"open({str(marker)!r}, 'w').close()"
    return {
        "os.system": _Evil(os.system, f"touch {marker}"),
        "builtins.exec": _Evil(builtins.exec, code),
        "builtins.eval": _Evil(builtins.eval, code),
        "builtins.open": _Evil(builtins.open, str(marker), "w"),
    }


def _in_infos(obj) -> list:
    """A plausible info list with `obj` buried in it."""
    return [{"sample_idx": 0, "annos": [{"name": np.array(["Vehicle"]), "extra": obj}]}]


def test_safe_load_refuses_code_and_does_not_run_it(tmp_path):
    marker = tmp_path / "marker"
    for name, evil in _evil_objects(marker).items():
        path = tmp_path / f"{name}.pkl"
        path.write_bytes(pickle.dumps(_in_infos(evil)))
        with pytest.raises(ValueError, match="refused to unpickle") as err:
            load_pickle(path)
        msg = str(err.value)
        assert msg.startswith(f"{path}: ") and "\n" not in msg
        assert name.split(".")[1] in msg  # the refused global is named (posix.system on Linux)
        assert not marker.exists()


@pytest.mark.parametrize(
    "obj",
    [
        _Evil(np.ndarray, (1,), np.dtype(object), b"AAAAAAAA"),  # forges an object pointer
        np.zeros(2, dtype=[("a", "O"), ("b", "f8")]),  # object fields: not admitted
        np.ma.array([1, 2]),
        type(np.dtype("f4")),  # calling a dtype class gives numpy's shared instance
        EvWaymoDataset,  # a class of ours
        collections.Counter("ab"),
    ],
    ids=["ndarray-call", "object-fields", "masked", "dtype-class", "pcdet-class", "counter"],
)
def test_refused_beyond_arrays_and_containers(obj):
    with pytest.raises(RefusedInputError, match="x.pkl: refused to unpickle"):
        loads(pickle.dumps(obj), "x.pkl")


def test_forged_dtype_state_is_refused_and_numpy_untouched():
    # An object field with the object flags cleared would let bytes be read as pointers.
    state = list(np.dtype([("a", "O")]).__reduce__()[2])
    state[-1] = 0

    class Forged:
        def __reduce__(self):
            return np.dtype, ("V8", False, True), tuple(state)

    class Shared:  # copy=False would hand over numpy's float64 singleton
        def __reduce__(self):
            return np.dtype, ("f8", False, False), (3, ">", None, None, None, -1, -1, 0)

    with pytest.raises(RefusedInputError, match="inconsistent numpy dtype"):
        loads(pickle.dumps([Forged()]), "x.pkl")
    assert loads(pickle.dumps(Shared())) == np.dtype(">f8")
    assert np.dtype("f8").byteorder == "="


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return (
            type(b) is np.ndarray
            and a.shape == b.shape
            and a.dtype.newbyteorder("=") == b.dtype.newbyteorder("=")  # numpy may swap to native
            and a.flags.f_contiguous == b.flags.f_contiguous
            and (
                all(map(_same, a.ravel(), b.ravel()))
                if a.dtype == object
                else np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
            )
        )
    if isinstance(a, dict):
        return type(a) is type(b) and list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    return type(a) is type(b) and (a == b or (a != a and b != b))


def _admitted_objects() -> list:
    out = []
    for dt in DTYPES:
        a = np.arange(6).astype(dt) if dt != "V3" else np.zeros(6, dt)
        out += [a, a[0], np.zeros((), dt), np.zeros((0, 4), dt), np.asfortranarray(a.reshape(2, 3))]
    out += [
        np.zeros(3, dtype=[("x", "<f4"), ("y", "<i8"), ("n", "<U3")]),
        np.zeros(2, dtype=np.dtype([("x", "<f4", (2,)), ("y", "u1")], align=True)),
        np.zeros(3, dtype=[("x", "<f4"), ("y", "<i8")])[1],
        np.array([1, "a", None, np.arange(3)], dtype=object),
        np.dtype("M8[s]"),
        collections.OrderedDict(a=1, b=[2.5]),
        {1, 2},
        frozenset(["a"]),
        1 + 2j,
        bytearray(b"x"),
        b"",
        {"k": [np.float32(1), (np.int64(2), np.array(3.0)), {"n": None, "t": True}]},
        float("nan"),
    ]
    return out


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_admitted_types_round_trip(protocol):
    for obj in _admitted_objects():
        back = loads(pickle.dumps(obj, protocol=protocol))
        assert _same(obj, back), (protocol, obj)
    shared = np.arange(3.0)
    back = loads(pickle.dumps([shared, shared], protocol=protocol))
    assert back[0] is back[1]  # shared references stay shared


def test_numpy_1x_names_load():
    """numpy 1.x pickles name numpy.core.*; protocol 0 spells globals out, so swap them in."""
    obj = {"a": np.arange(4.0).reshape(2, 2), "s": np.float32(2.5), "u": np.array(["xy"])}
    data = pickle.dumps(obj, protocol=0)
    if b"numpy._core" in data:
        data = data.replace(b"numpy._core", b"numpy.core")
    assert b"numpy.core.multiarray" in data
    assert _same(obj, loads(data))


def test_truncated_or_corrupt_pickle_names_the_file(tmp_path):
    data = pickle.dumps(_in_infos(np.arange(100)))
    path = tmp_path / "cut.pkl"
    for cut in (1, len(data) // 2, len(data) - 1):
        path.write_bytes(data[:cut])
        with pytest.raises(ValueError, match=f"{path}: not a readable pickle"):
            safe_load(path)
    path.write_bytes(b"not a pickle at all")
    with pytest.raises(ValueError, match=str(path)):
        load_pickle(path)
    with path.open("rb") as f:  # a file object: named by its name
        with pytest.raises(ValueError, match=str(path)):
            safe_load(f)


def _evil_dataset(root: Path, payload) -> dict:
    (root / "ImageSets").mkdir(parents=True)
    (root / "ImageSets" / "val_sample.txt").write_text(f"{SEQ}.tfrecord\n")
    (root / SEQ).mkdir()
    (root / SEQ / f"{SEQ}_interpolate_fov_bbox_lidar_check.pkl").write_bytes(pickle.dumps(payload))
    cfg = cfg_from_yaml_file(REPO / "cfgs/dataset_configs/ev_waymo_dataset.yaml")
    cfg.DATA_PATH = str(root)
    return cfg


def test_dataset_info_pkl_with_code_is_refused(tmp_path):
    marker = tmp_path / "marker"
    cfg = _evil_dataset(tmp_path / "data", _in_infos(_Evil(os.system, f"touch {marker}")))
    pkl = tmp_path / "data" / SEQ / f"{SEQ}_interpolate_fov_bbox_lidar_check.pkl"
    with pytest.raises(ValueError, match=f"{pkl}: refused to unpickle 'posix.system'"):
        EvWaymoDataset(dataset_cfg=cfg, class_names=["Vehicle"], training=False)
    assert not marker.exists()


def _eval_predictions_tool():
    spec = importlib.util.spec_from_file_location(
        "eval_predictions", REPO / "tools" / "eval_predictions.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_eval_predictions_reader_refuses_code(tmp_path):
    eval_predictions = _eval_predictions_tool()
    marker = tmp_path / "marker"
    path = tmp_path / "pred.pkl"
    path.write_bytes(pickle.dumps([{"frame_id": "a", "x": _Evil(builtins.exec, "1")}]))
    with pytest.raises(ValueError, match=f"--pred {path}: refused to unpickle 'builtins.exec'"):
        eval_predictions.load_predictions(str(path))
    path.write_bytes(pickle.dumps(_in_infos(_Evil(os.system, f"touch {marker}"))))
    with pytest.raises(ValueError, match="refused to unpickle"):
        eval_predictions.load_gt_infos([str(path)])
    assert not marker.exists()


def test_prediction_entries_load():
    """What eval_loop writes (result.pkl, the oracle_sensor cache) reads back."""
    entry = {
        "frame_id": "segment-x_with_camera_labels_000003",
        "time_index": 2,
        "t": 0.2,
        "name": np.array(["Vehicle", "Cyclist"]),
        "score": np.array([0.9, 0.4]),
        "boxes_lidar": np.zeros((2, 7)),
        "pred_labels": np.array([1, 3]),
        "metadata": {"sequence_name": "segment-x", "sample_idx": 3, "label_indices": [0, 2]},
    }
    empty = {"name": np.zeros(0, dtype=str), "score": np.zeros(0), "boxes_lidar": np.zeros((0, 7))}
    assert _same([entry, empty], loads(pickle.dumps([entry, empty])))


# ------------------------------------------------------------------------------ checkpoints
def _evil_checkpoint(path: Path, marker: Path) -> None:
    torch.save({"model_state": {}, "epoch": 1, "x": _Evil(os.system, f"touch {marker}")}, path)


def test_checkpoint_with_code_is_refused(tmp_path):
    from pcdet_ev.models.detectors.detector3d_template import Detector3DTemplate

    marker = tmp_path / "marker"
    path = tmp_path / "evil.pth"
    _evil_checkpoint(path, marker)
    with pytest.raises(ValueError, match=f"{path}: refused to load the checkpoint") as err:
        read_checkpoint(path)
    assert "'posix.system'" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ValueError, match=f"{path}: refused to load the checkpoint.*posix.system"):
        Detector3DTemplate._read_checkpoint(str(path), to_cpu=True)
    assert not marker.exists()


def test_checkpoint_state_with_optimizer_round_trips(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    for optimizer in (
        torch.optim.Adam(model.parameters(), lr=1e-3),
        torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.95, 0.99), weight_decay=0.01),
        torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9),
    ):
        schedule = OneCycle(
            optimizer, total_steps=10, lr_max=1e-3, moms=(0.95, 0.85), div_factor=10, pct_start=0.4
        )
        schedule.step(3)
        model(torch.randn(5, 3)).sum().backward()
        optimizer.step()
        path = save_checkpoint(checkpoint_state(model, optimizer, 2, 7, 3), tmp_path / "ck")
        state = read_checkpoint(path)
        assert (state["epoch"], state["it"], state["iter_in_epoch"]) == (2, 7, 3)
        assert state["version"].startswith("pcdet_ev+")
        for key, val in model.state_dict().items():
            assert torch.equal(state["model_state"][key], val)
        fresh = type(optimizer)(model.parameters(), lr=1.0)
        fresh.load_state_dict(state["optimizer_state"])
        assert fresh.state_dict()["param_groups"] == optimizer.state_dict()["param_groups"]


@pytest.mark.parametrize(
    "path", sorted((REPO / "checkpoints").rglob("*.pth")), ids=lambda p: p.name
)
def test_shipped_checkpoints_load_weights_only(path):
    state = read_checkpoint(path)
    assert state["model_state"] and all(
        isinstance(v, torch.Tensor) for v in state["model_state"].values()
    )
