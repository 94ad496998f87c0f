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
