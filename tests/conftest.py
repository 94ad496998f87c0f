"""Fixtures shared by several test files (one place, not imported from other test files)."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import pytest

# One OpenMP / torch thread for the whole session and for the tools it starts (set here, before
# any test module imports torch). The suite's tensors are tiny: on a 2-core machine a second
# intra-op thread only adds contention (the tiny dataset below takes 20 s with two threads, 6 s
# with one), and no result depends on it. Several test files set one thread for themselves and
# leave it so, which made a test's thread count depend on the files run before it; an inherited
# empty OMP_NUM_THREADS also made libgomp print a warning into every tool's stderr.
os.environ["OMP_NUM_THREADS"] = "1"


def pytest_configure(config) -> None:
    import torch

    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_synth_root(tmp_path_factory) -> Path:
    """A tiny synthetic Ev-Waymo dataset: 2 train + 1 val sequences x 4 frames, 60 x 80 px,
    with the oracle/ sensors at every blind time and the voxel/ files, written once per test
    session (about 6 s)."""
    from pcdet_ev.datasets.synthetic.generate import GeneratorConfig
    from pcdet_ev.datasets.synthetic.writer import write_dataset

    root = tmp_path_factory.mktemp("tiny_synth")
    config = replace(GeneratorConfig(image_shape=(60, 80)), max_substeps=2)
    write_dataset(
        str(root),
        3,
        frames=4,
        seed=11,
        workers=1,
        val=1,
        oracle=True,
        voxels=True,  # the official voxel/ files (cfgs/ev_waymo_models read them)
        config=config,
        progress=False,
    )
    return Path(root)


@pytest.fixture(scope="session")
def oracle_cache(tmp_path_factory) -> Path:
    """One --oracle_cache folder for the session's tool tests (never the repo's output/):
    entries are keyed by the stage-1 weights and the data, so runs evaluating the same stage 1
    on the same data (train.py's evaluation and test.py of one checkpoint, or two Ev3DOD configs
    on the frozen stage1_rcnn) compute oracle_sensor once, as a user's runs do."""
    return tmp_path_factory.mktemp("oracle_cache")


@pytest.fixture(scope="session")
def tiny_ev3dod_run(tiny_synth_root, tmp_path_factory):
    """The session's tiny trained Ev-3DOD checkpoint: one epoch (3 steps) of train.py on
    ev3dod_small.yaml from the shipped frozen stage 1, made once and shared by the end-to-end
    tests (test.py on it, the track-fusion config on it, ablate's `after` variant, which only
    sets FUSION to its default on a view of the same data). A helpers.TrainedRun."""
    from helpers import TrainedRun, data_path_args, run_tool, tiny_tool_args

    from pcdet_ev.config import ROOT_DIR

    models = ROOT_DIR / "cfgs" / "ev_synth_models"
    stage1 = ROOT_DIR / "checkpoints" / "ev_synth_models" / "stage1_rcnn.pth"
    out = tmp_path_factory.mktemp("train_ev3dod_small") / "exp"
    args = tiny_tool_args(models / "ev3dod_small.yaml", tiny_synth_root, out)
    args += ["--epochs", "1", "--pretrained_model", str(stage1), "--skip_eval"]
    args += data_path_args(tiny_synth_root) + ["OPTIMIZATION.PCT_START", "0.4"]  # 3 steps
    return TrainedRun(out, run_tool("train.py", args, cwd=out.parent))
