"""tools/demo.py, tools/stream_eval.py and tools/benchmark.py end to end, as a user runs them
(another working directory, the Small model, a 3-frame generated sequence)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from pcdet_ev.config import ROOT_DIR

SMALL = ["--cfg_file", "cfgs/ev_synth_models/ev3dod_small.yaml",
         "--ckpt", "checkpoints/ev_synth_models/ev3dod_small.pth"]  # fmt: skip
METHODS = ("ev3dod", "online_hold", "online_const_velocity", "online_kalman",
           "online_kalman_motion", "offline_box_interp", "oracle_sensor")  # fmt: skip


def tool(name: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(ROOT_DIR / "tools" / name), *args]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    res = tool("demo.py", *SMALL, "--frames", "3", "--seed", "4", "--threads", "1",
               "--out_dir", str(out), cwd=tmp_path_factory.mktemp("elsewhere"))  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    return out


def test_demo_writes_the_table_and_the_pictures(demo_dir):
    table = (demo_dir / "table.md").read_text()
    for method in METHODS:
        assert f"| {method} |" in table
    with Image.open(demo_dir / "strip.png") as im:
        assert im.size[0] > 400 and im.size[1] > 4 * 200
    with Image.open(demo_dir / "boxes.gif") as im:
        assert im.n_frames == 2 * 10  # 2 intervals x 10 answers (the last frame has no labels)
    for name in ("bev.png", "ap_vs_time.png"):
        with Image.open(demo_dir / name) as im:
            im.verify()
    timing = json.loads((demo_dir / "timings.json").read_text())
    assert timing["frames"] == 2 and timing["query_ms_median"] > 0
    metrics = json.loads((demo_dir / "metrics.json").read_text())
    assert set(METHODS) <= set(metrics["methods"])


def test_demo_refuses_a_foreign_folder_and_a_missing_checkpoint(demo_dir, tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("mine")
    res = tool("demo.py", *SMALL, "--frames", "3", "--out_dir", str(foreign), cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.startswith("error: --out_dir")
    assert "--overwrite" in res.stderr and "Traceback" not in res.stderr
    assert [p.name for p in foreign.iterdir()] == ["keep.txt"]
    res = tool("demo.py", *SMALL, "--ckpt", str(tmp_path / "none.pth"), "--out_dir",
               str(tmp_path / "new"), cwd=tmp_path)  # fmt: skip
    assert res.returncode == 2 and "none.pth" in res.stderr.splitlines()[-1]


def test_stream_eval_and_benchmark_on_the_demo_sequence(demo_dir, tmp_path):
    data = next(demo_dir.glob("data_seed4_frames3"))
    out = tmp_path / "se"
    res = tool("stream_eval.py", *SMALL, "--data", str(data), "--speedup", "1000",
               "--threads", "1", "--out_dir", str(out), cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    text = (out / "stream_table.md").read_text()
    for row in ("ev3dod_small (streaming)", "online_hold (streaming)",
                "online_const_velocity (streaming)"):  # fmt: skip
        assert f"| {row} |" in text
    latency = json.loads((out / "latency.json").read_text())
    assert latency["ev3dod_small"]["frames_processed"] == 2  # 1000x faster: every frame
    res = tool("benchmark.py", *SMALL, "--data", str(data), "--frames", "1", "--warmup", "0",
               "--threads", "1", "--out", str(tmp_path / "b.json"), cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    (row,) = json.loads((tmp_path / "b.json").read_text())
    assert row["cfg"] == "ev3dod_small" and row["threads"] == 1
    assert 0 < row["grid_ms"] < row["blind_ms"] and row["cached_query_ms"] < row["blind_ms"]
    assert row["peak_rss_mb"] > 100 and "| ev3dod_small | 1 |" in res.stdout
