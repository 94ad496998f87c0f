"""Every YAML under cfgs/ loads with its bases resolved, from any working directory."""

from pathlib import Path

import pytest

from pcdet_ev.config import ROOT_DIR, cfg_from_yaml_file

CONFIGS = sorted((ROOT_DIR / "cfgs").rglob("*.yaml"))


def test_there_are_shipped_configs():
    assert CONFIGS, "cfgs/ holds no YAML file"


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: str(p.relative_to(ROOT_DIR)))
def test_shipped_config_loads(path: Path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = cfg_from_yaml_file(path)
    assert cfg, f"{path} is empty"
    assert "_BASE_CONFIG_" not in str(cfg)


def test_print_config_tool_from_another_cwd(tmp_path):
    import subprocess
    import sys

    tool = ROOT_DIR / "tools" / "print_config.py"
    cfg = "cfgs/dataset_configs/ev_waymo_dataset.yaml"
    ok = subprocess.run(
        [sys.executable, str(tool), cfg, "--set", "EVENTS.NUM_BINS", "3"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert ok.returncode == 0, ok.stderr
    assert "NUM_BINS: 3" in ok.stdout
    bad = subprocess.run(
        [sys.executable, str(tool), cfg, "--set", "EVENTS.NUM_BIN", "3"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and "NUM_BIN" in bad.stderr
    assert "allowed: NORMALIZE, NUM_BINS" in bad.stderr
