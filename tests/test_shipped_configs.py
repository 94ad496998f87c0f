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
