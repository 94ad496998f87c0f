"""The benchmarks still run (tiny sizes): a benchmark that rots is worse than none."""

import importlib.util
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "ops_benchmark.py"


def test_ops_benchmark_quick(capsys):
    spec = importlib.util.spec_from_file_location("ops_benchmark", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    results = module.main(["--quick"])
    out = capsys.readouterr().out
    for section in ("voxelization", "rotated IoU", "rotated NMS", "event voxel grid"):
        assert section in results and results[section], section
        assert f"[{section}]" in out
    assert " ms" in out


def test_data_benchmark_quick(capsys):
    """Generates a tiny dataset, loads training batches: both sections print their figures."""
    path = BENCH.parent / "data_benchmark.py"
    spec = importlib.util.spec_from_file_location("data_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(["--quick", "--workers", "1"])
    out = capsys.readouterr().out
    assert "[generation]" in out and "[loading]" in out
    assert "10 blind times" in out and "training batch: median" in out


def _motion_recovery():
    """benchmarks/motion_recovery.py as a module (benchmarks/ is not a package)."""
    spec = importlib.util.spec_from_file_location(
        "motion_recovery", BENCH.parent / "motion_recovery.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_motion_recovery_slope_is_one_for_the_true_motion_and_zero_for_holding():
    import numpy as np

    module = _motion_recovery()
    rng = np.random.default_rng(0)
    boxes0 = np.concatenate([rng.uniform(5, 40, (4, 2)), np.ones((4, 5))], axis=1)
    velocity = rng.normal(0, 5, (4, 2))
    annos, right, held = [], [], []
    for k in range(10):
        moved = boxes0.copy()
        moved[:, :2] += velocity * k * 0.01
        annos.append({"gt_boxes_lidar": moved, "name": np.array(["Vehicle"] * 4),
                      "obj_ids": np.arange(1, 5)})  # fmt: skip
        common = {"frame_id": "seq_000", "time_index": k, "score": np.ones(4),
                  "name": np.array(["Vehicle"] * 4)}  # fmt: skip
        right.append({**common, "boxes_lidar": moved})
        held.append({**common, "boxes_lidar": boxes0})
    labels = {"seq_000": annos}
    for preds, slope in ((right, 1.0), (held, 0.0)):
        acc = module.motion_recovery(preds, labels, score=0.3)
        for k in range(1, 10):
            a = acc[("Vehicle", k)]
            true, pred = np.array(a["true"]), np.array(a["pred"])
            assert len(true) == 4
            assert abs((pred * true).sum() / (true * true).sum() - slope) < 1e-9


def test_motion_recovery_splits_moving_from_static_objects():
    import numpy as np

    module = _motion_recovery()
    boxes0 = np.array([[10.0, 0, 0, 4, 2, 1.5, 0, 8.0, 0], [20.0, 5, 0, 4, 2, 1.5, 0, 0.0, 0]])
    annos = []
    for k in range(10):
        moved = boxes0.copy()
        moved[:, 0] += moved[:, 7] * k * 0.01
        annos.append({"gt_boxes_lidar": moved, "name": np.array(["Vehicle"] * 2),
                      "obj_ids": np.array([1, 2])})  # fmt: skip
    preds = [{"frame_id": "seq_000", "time_index": k, "score": np.ones(2),
              "name": np.array(["Vehicle"] * 2), "boxes_lidar": a["gt_boxes_lidar"][:, :7]}
             for k, a in enumerate(annos)]  # fmt: skip
    acc = module.motion_recovery(preds, {"seq_000": annos}, score=0.3, by_motion=True)
    assert {key for key, _ in acc} == {"Vehicle moving", "Vehicle static"}
    assert np.allclose(acc[("Vehicle moving", 9)]["true"], [[0.72, 0.0]])
    assert np.allclose(acc[("Vehicle static", 9)]["true"], [[0.0, 0.0]])


def test_true_motion_ceiling_moves_matched_boxes_onto_their_objects():
    import numpy as np

    module = _motion_recovery()
    rng = np.random.default_rng(1)
    gt0 = np.concatenate(
        [rng.uniform(5, 40, (3, 3)), np.full((3, 3), 2.0), rng.uniform(-3, 3, (3, 1))], 1
    )
    annos = []
    for k in range(10):
        at_k = gt0.copy()
        at_k[:, :2] += k * 0.1 * np.array([1.0, -0.5])
        at_k[:, 6] += k * 0.02  # turning
        annos.append({"gt_boxes_lidar": at_k, "name": np.array(["Vehicle"] * 3),
                      "obj_ids": np.array([7, 8, 9])})  # fmt: skip
    # two boxes on objects 7 and 8 (one exact, one 0.4 m off), one far from any object
    boxes = np.stack([gt0[0], gt0[1] + np.array([0.4, 0, 0, 0, 0, 0, 0]), gt0[2] + 50.0])
    pred0 = {"frame_id": "seq_000", "time_index": 0, "score": np.ones(3),
             "name": np.array(["Vehicle"] * 3), "boxes_lidar": boxes}  # fmt: skip
    out = module.true_motion_predictions([pred0], {"seq_000": {"annos": annos}})
    assert [p["time_index"] for p in out] == list(range(10))
    for k, p in enumerate(out):
        assert np.allclose(p["boxes_lidar"][0], annos[k]["gt_boxes_lidar"][0])
        # the offset box keeps its 0.4 m offset in the object's turning frame
        dth = k * 0.02
        off = 0.4 * np.array([np.cos(dth), np.sin(dth)])
        assert np.allclose(p["boxes_lidar"][1][:2], annos[k]["gt_boxes_lidar"][1][:2] + off)
        assert np.allclose(p["boxes_lidar"][2], boxes[2])  # unmatched: held


def _benchmark(name: str, monkeypatch):
    """benchmarks/<name>.py as a module, benchmarks/ on sys.path (they import each other)."""
    monkeypatch.syspath_prepend(str(BENCH.parent))
    spec = importlib.util.spec_from_file_location(name, BENCH.parent / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_tracker_slices_benchmark_prints_every_bin(tiny_synth_root, capsys, monkeypatch):
    """benchmarks/tracker_slices.py on the tiny synthetic root: one row per bin of its three
    slices, the box counts adding up to the same total in each."""
    module = _benchmark("tracker_slices", monkeypatch)
    module.main(["--root", str(tiny_synth_root), "--split", "train"])
    rows = [r.split("|") for r in capsys.readouterr().out.splitlines() if r.startswith("| ")]
    totals = {}
    for r in rows[1:]:  # the header, then one row per bin (the |---| line starts otherwise)
        totals[r[1].strip()] = totals.get(r[1].strip(), 0) + int(r[3])
    assert set(totals) == {"track_age", "motion", "ego"} and len(set(totals.values())) == 1
    assert next(iter(totals.values())) > 0


def test_label_frame_hold_benchmark(tiny_synth_root, capsys, monkeypatch):
    """Held perfect boxes: with the ego's odometry the sensor-frame labels score what the
    active-frame ones do; without it, less (the tiny root's ego drives)."""
    module = _benchmark("label_frame_hold", monkeypatch)
    module.main(["--root", str(tiny_synth_root), "--split", "train"])
    lines = capsys.readouterr().out.splitlines()
    cells = [r.split("|") for r in lines if r.startswith("| ") and "mAPH" not in r]
    rows = {c[1].strip(): float(c[2]) for c in cells}
    assert rows["sensor-frame labels, hold + odometry"] == rows["active labels, hold"]
    assert rows["sensor-frame labels, hold"] < rows["active labels, hold"]
