"""docs/CONFIGS.md's generated key tables are what the declarations generate
(tools/gen_config_docs.py), so the doc cannot drift from CONFIG_KEYS / OPTIMIZATION_KEYS."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

from pcdet_ev.config import ROOT_DIR

TOOL = ROOT_DIR / "tools" / "gen_config_docs.py"


def _tool():
    spec = importlib.util.spec_from_file_location("gen_config_docs", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_configs_md_key_tables_are_current():
    tool = _tool()
    text = tool.DOC.read_text(encoding="utf-8")
    assert tool.BEGIN_MARKER in text and tool.END_MARKER in text
    assert tool.rewrite(text) == text, (
        "docs/CONFIGS.md's generated key tables are not what the declarations give: run "
        "python tools/gen_config_docs.py"
    )


def test_every_registered_module_has_a_table():
    from pcdet_ev.registry import REGISTRIES

    section = _tool().render_section()
    for registry in REGISTRIES.values():
        for _, cls in registry.items():
            if cls.__module__.startswith("pcdet_ev."):
                assert f"#### `{cls.__name__}` (" in section, cls.__name__
    assert "### OPTIMIZATION" in section and "| `LR` | number > 0 | required |" in section
    assert "| `EVENTS.NUM_BINS` | int | `5` | time bins of the event voxel grid |" in section


def test_check_flag_from_another_cwd(tmp_path):
    res = subprocess.run(
        [sys.executable, str(TOOL), "--check"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0, res.stderr
