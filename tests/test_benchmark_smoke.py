"""The ops benchmark still runs (tiny sizes): a benchmark that rots is worse than none."""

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
