"""Import layering (docs/ARCHITECTURE.md, Layers): utils/ is the bottom layer, datasets/ sits below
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
    config.values, ...) are imported by their public names, in every package."""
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


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _import_graph() -> dict:
    """{module: {pcdet_ev modules it imports}} from every import statement of the package,
    those inside functions included (a lazy import still closes a circle: it only hides it
    until the function runs). `from pkg import name` counts as importing pkg.name when that is
    a module, else pkg."""
    import ast

    files = {_module_name(p): p for p in sorted((ROOT / "pcdet_ev").rglob("*.py"))}
    graph = {}
    for name, path in files.items():
        is_package = path.name == "__init__.py"
        package = name if is_package else name.rsplit(".", 1)[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    module = ".".join(base + ([node.module] if node.module else []))
                else:
                    module = node.module or ""
                for alias in node.names:
                    sub = f"{module}.{alias.name}"
                    targets.append(sub if sub in files else module)
            for target in targets:
                while target and target not in files:  # `import a.b.c` of a package path
                    target = target.rpartition(".")[0]
                if target.startswith("pcdet_ev") and target != name:
                    edges.add(target)
        graph[name] = edges
    return graph


def _cycles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circle_anywhere_in_the_package():
    """Every module's imports, lazy ones included, form no circle: each module can be read
    (and imported) without the modules that import it."""
    cycles = _cycles(_import_graph())
    assert not cycles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_import_graph_sees_relative_and_lazy_imports():
    """The walker itself: a known relative import and a known lazy (in-function) import."""
    graph = _import_graph()
    assert "pcdet_ev.tracking.kalman" in graph["pcdet_ev.evaluation.baselines"]
    assert "pcdet_ev.tracking.association" in graph["pcdet_ev.tracking.kalman"]
    assert "pcdet_ev.datasets" in graph["pcdet_ev.training.track_prior"]  # inside a function
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_every_config_is_loaded_through_the_one_door():
    """Outside pcdet_ev/config/, the package, the tools and the benchmarks load configs with
    `pcdet_ev.config.load_config` (CUSTOM_IMPORTS and the key checks included), never the
    bare YAML reader."""
    import ast

    calls = []
    for folder in ("pcdet_ev", "tools", "benchmarks"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if (ROOT / "pcdet_ev" / "config") in path.parents:
                continue
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Call):
                    func = node.func
                    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
                    if name == "cfg_from_yaml_file":
                        calls.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not calls, "cfg_from_yaml_file outside the config layer:\n" + "\n".join(calls)


# torch's own private names that its documented extension points use
TORCH_PRIVATE_NAMES = {"_modules", "_BatchNorm"}
NAMEDTUPLE_METHODS = {"_replace", "_asdict", "_fields", "_make"}


def test_no_module_uses_another_modules_private_attributes():
    """`obj._name` is used only in the module that defines `_name` (a def, a class or an
    assignment there): a subclass in another module, the runtime or a tool reaches a dataset or
    a tensor through its public hooks, never through `_file`, `_to_image_grid`, ..."""
    import ast

    leaks = []
    for path in sorted((ROOT / "pcdet_ev").rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        defined = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                defined.add(node.name)
            elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
                defined.add(node.attr)
            elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                defined.add(node.id)
        allowed = defined | TORCH_PRIVATE_NAMES | NAMEDTUPLE_METHODS
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
                and node.attr not in allowed
            ):
                where = f"{path.relative_to(ROOT)}:{node.lineno}"
                leaks.append(f"{where} uses {ast.unparse(node.value)}.{node.attr}")
    assert not leaks, "\n".join(leaks)


def test_the_event_datasets_are_siblings_on_one_base():
    """DSEC-3DOD does not inherit Ev-Waymo's layout: an override in one cannot change the
    other, nor what the streaming detector (the pipeline) computes."""
    from pcdet_ev.datasets import DSEC3DODDataset, EvWaymoDataset
    from pcdet_ev.datasets.event_dataset import EventDataset

    assert not issubclass(DSEC3DODDataset, EvWaymoDataset)
    assert EventDataset in DSEC3DODDataset.__bases__ and EventDataset in EvWaymoDataset.__bases__
    assert DSEC3DODDataset.CONFIG_KEYS.keys() >= EventDataset.CONFIG_KEYS.keys()


# docs/ARCHITECTURE.md's layer table: the pcdet_ev parts each part may import (lazy imports
# included). `config.base` is pcdet_ev/config/'s submodules (errors, loader, values, keys);
# `config` is the door, pcdet_ev.config.load_config, which runs the checks of the layers above.
ALLOWED_IMPORTS = {
    "version": set(),
    "config.base": set(),
    "utils": {"config.base", "ops"},  # ops: box_utils' lazy alias of an OpenPCDet name only
    "ops": {"utils"},
    "registry": {"config.base"},
    "tracking": {"utils"},
    "datasets": {"config", "config.base", "ops", "registry", "tracking", "utils"},
    "models": {"config.base", "ops", "registry", "utils"},
    "evaluation": {"ops", "tracking", "utils", "version"},
    "visualization": {"evaluation", "utils"},
    "training": {
        "config",
        "config.base",
        "datasets",
        "evaluation",
        "models",
        "tracking",
        "utils",
        "version",
    },
    "runtime": {
        "config",
        "config.base",
        "datasets",
        "evaluation",
        "models",
        "ops",
        "registry",
        "tracking",
        "utils",
    },
    "config": {"config.base", "datasets", "models", "training"},
    "pcdet_ev": {"version"},
}


def _part(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "pcdet_ev"
    if parts[1] == "config":
        return "config" if len(parts) == 2 else "config.base"
    return parts[1]


def test_every_import_follows_the_layer_table():
    graph = _import_graph()
    assert {_part(m) for m in graph} == set(ALLOWED_IMPORTS), "a part missing from the table"
    leaks = sorted(
        f"{module} ({_part(module)}) imports {target} ({_part(target)})"
        for module, targets in graph.items()
        for target in targets
        if _part(target) != _part(module) and _part(target) not in ALLOWED_IMPORTS[_part(module)]
    )
    assert not leaks, "\n".join(leaks)
    if "ops" in ALLOWED_IMPORTS["utils"]:  # the one upward exception stays the one it is
        users = sorted(m for m, ts in graph.items() if _part(m) == "utils" and any(
            _part(t) == "ops" for t in ts))  # fmt: skip
        assert users == ["pcdet_ev.utils.box_utils"], users


def test_no_library_file_grows_past_700_lines():
    """Small modules with one job (docs/ARCHITECTURE.md, Conventions): a file past 700 lines is
    doing several; split it by job, as V3DEFHead was."""
    long = sorted(
        f"{p.relative_to(ROOT)}: {n} lines"
        for p in (ROOT / "pcdet_ev").rglob("*.py")
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > 700
    )
    assert not long, "\n".join(long)


def test_the_typed_config_reads_sit_at_the_bottom():
    """config.values and config.keys (what every layer checks its config values with) import
    nothing of pcdet_ev but config.errors."""
    graph = _import_graph()
    for module in ("pcdet_ev.config.values", "pcdet_ev.config.keys"):
        assert graph[module] <= {"pcdet_ev.config.errors"}, (module, graph[module])
