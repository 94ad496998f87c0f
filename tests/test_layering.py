"""Import layering (DESIGN.md section 2): utils/ is the bottom layer, datasets/ sits below
evaluation/. Each check imports a package and every one of its submodules in a fresh interpreter
and lists the pcdet_ev modules that ended up in sys.modules."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_PROBE = """
import importlib, json, pkgutil, sys
package = importlib.import_module(sys.argv[1])
names = [sys.argv[1]]
for info in pkgutil.walk_packages(package.__path__, sys.argv[1] + "."):
    if info.name.rsplit(".", 1)[-1] != "__main__":  # a CLI entry point runs on import
        importlib.import_module(info.name)
        names.append(info.name)
loaded = sorted(m for m in sys.modules if m.startswith("pcdet_ev"))
print(json.dumps({"imported": names, "loaded": loaded}))
"""


def _loaded_by(package: str) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE, package],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, f"importing {package} failed:\n{proc.stderr}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _under(modules: list, layer: str) -> list:
    return [m for m in modules if m == layer or m.startswith(layer + ".")]


@pytest.mark.parametrize(
    "package, forbidden",
    [
        ("pcdet_ev.datasets", ["pcdet_ev.evaluation", "pcdet_ev.models", "pcdet_ev.runtime"]),
        (
            "pcdet_ev.utils",
            ["pcdet_ev.ops", "pcdet_ev.evaluation", "pcdet_ev.datasets", "pcdet_ev.models"],
        ),
    ],
)
def test_package_and_submodules_do_not_import_higher_layers(package, forbidden):
    result = _loaded_by(package)
    assert len(result["imported"]) > 1, f"{package}: found no submodules to import"
    for layer in forbidden:
        leaked = _under(result["loaded"], layer)
        assert not leaked, f"importing {package} (and its submodules) loaded {layer}: {leaked}"


def test_frame_helpers_are_one_implementation():
    """The frame-id / label-time helpers live in utils.frames; evaluation re-exports them."""
    from pcdet_ev.evaluation import blind_time
    from pcdet_ev.utils import frames

    for name in ("BLIND_TIMES", "frame_id_of", "time_to_index", "index_to_time"):
        assert getattr(blind_time, name) is getattr(frames, name), name


def test_no_module_imports_a_private_name_from_another_module():
    """A leading underscore means "this module only": shared helpers (datasets.sensor_io,
    models.model_utils.cfg_values, ...) are imported by their public names, in every package."""
    import ast

    leaks = []
    for path in sorted((ROOT / "pcdet_ev").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module != "__future__":
                for alias in node.names:
                    if alias.name.startswith("_") and not alias.name.startswith("__"):
                        where = f"{path.relative_to(ROOT)}:{node.lineno}"
                        leaks.append(f"{where} imports {alias.name} from {node.module}")
    assert not leaks, "\n".join(leaks)
