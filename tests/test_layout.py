"""DESIGN.md's import rule, read from the source: hil imports no node package, nodes never
import each other, and the controller never loads the plant model."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NODES = ("plant_node", "controller_node", "netem")


def _imports(package: str) -> dict[Path, set[str]]:
    found: dict[Path, set[str]] = {}
    for path in (ROOT / package).rglob("*.py"):
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module)
        found[path] = names
    return found


def _top(name: str) -> str:
    return name.split(".")[0]


def test_hil_imports_no_node_package() -> None:
    for path, names in _imports("hil").items():
        bad = {n for n in names if _top(n) in NODES}
        assert not bad, f"{path.relative_to(ROOT)} imports node package(s) {sorted(bad)}"


@pytest.mark.parametrize("node", NODES)
def test_nodes_do_not_import_each_other(node: str) -> None:
    others = set(NODES) - {node}
    for path, names in _imports(node).items():
        bad = {n for n in names if _top(n) in others}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_controller_process_never_loads_the_plant_model() -> None:
    # Transitively, in a fresh interpreter: what the controller's modules pull in at import time.
    code = (
        "import sys, pkgutil, importlib, controller_node\n"
        "for m in pkgutil.walk_packages(controller_node.__path__, 'controller_node.'):\n"
        "    if not m.name.endswith('__main__'):  # that one runs the node\n"
        "        importlib.import_module(m.name)\n"
        "bad = sorted(n for n in sys.modules if n.startswith('hil.plant'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout.strip()
    assert out == "", f"controller_node loads the plant model: {out}"


def test_the_design_package_is_not_called_control() -> None:
    assert not (ROOT / "hil" / "control").exists()
    assert not (ROOT / "control").exists()
