"""Fixtures shared by several test files (one place, not imported from other test files)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from pcdet_ev.datasets.synthetic.generate import GeneratorConfig


@pytest.fixture(scope="session")
def tiny_synth_root(tmp_path_factory) -> Path:
    """A tiny synthetic Ev-Waymo dataset: 2 train + 1 val sequences x 4 frames, 60 x 80 px,
    with the oracle/ sensors at every blind time, written once per test session (about 15 s)."""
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
