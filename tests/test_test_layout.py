"""Test layout: helpers shared by several test files live in tests/helpers.py (fixtures in
tests/conftest.py); no test file, nor helpers.py or conftest.py, imports a test_* module."""

from __future__ import annotations

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def imports_of_test_modules(source: str) -> list:
    """(line, module) of every import of a test_* module in source, nested imports included."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            # `from test_x import y`; `from . import test_x` names the module in the alias
            names = [node.module] if node.module else [alias.name for alias in node.names]
        else:
            continue
        hits = [n for n in names if any(part.startswith("test_") for part in n.split("."))]
        found += [(node.lineno, n) for n in hits]
    return sorted(found)


def test_the_check_sees_every_import_form():
    source = (
        "import test_a\n"
        "import os, test_b.sub as b\n"
        "from test_c import x\n"
        "from . import test_d\n"
        "def f():\n"
        "    from test_e import y\n"
        "from helpers import test_like_name_is_fine\n"
        "import pytest\n"
    )
    found = imports_of_test_modules(source)
    assert [n for _, n in found] == ["test_a", "test_b.sub", "test_c", "test_d", "test_e"]


def test_no_test_file_imports_another_test_module():
    files = sorted(TESTS.glob("test_*.py")) + [TESTS / "helpers.py", TESTS / "conftest.py"]
    bad = [
        f"{path.name}:{line} imports {module}"
        for path in files
        if path.is_file()
        for line, module in imports_of_test_modules(path.read_text())
    ]
    assert not bad, "move the shared helpers into tests/helpers.py:\n" + "\n".join(bad)
