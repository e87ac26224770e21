"""docs/architecture.md's rules, read from the page and held against the source: the layers of
hil/ and what each may import, the programs' imports, where flags are parsed, and the names
the data path cites."""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"
PROGRAMS = ("plant_node", "controller_node", "netem")
FLAG_PARSERS = ("hil/commands/", "hil/session/", "plant_node/cli.py", "controller_node/cli.py",
                "netem/cli.py")


def _table(marker: str) -> list[list[str]]:
    """The rows of the markdown table that follows `<!-- marker ...-->` in the page."""
    text = DOC.read_text()
    at = text.index(f"<!-- {marker}")
    rows = []
    for line in text[at:].splitlines()[1:]:
        if not line.startswith("|"):
            if rows:
                break
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if set(cells[0]) <= {"-", " "}:
            continue
        rows.append(cells)
    return rows[1:]  # without the header


def _layers() -> dict[str, tuple[int, set[str]]]:
    """folder name under hil -> (layer, the folders it may import)."""
    out = {}
    for layer, folder, _holds, allowed in _table("layers"):
        name = folder.strip("`").removeprefix("hil/").strip("/")
        may = set() if allowed in ("–", "-") else {a.strip() for a in allowed.split(",")}
        out[name] = (int(layer), may)
    return out


def _imports(path: Path) -> set[str]:
    """Every absolute import in a file, function-level ones included."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            if node.module == "hil":  # `from hil import x` imports the folder x
                names.update(f"hil.{a.name}" for a in node.names
                             if (ROOT / "hil" / a.name).is_dir())
    return names


def _folder(module: str) -> str | None:
    """The hil folder a module name lies in (None for `hil` itself or another package)."""
    parts = module.split(".")
    return parts[1] if parts[0] == "hil" and len(parts) > 1 else None


def test_every_folder_of_hil_has_a_row_and_every_row_a_folder() -> None:
    folders = {p.name for p in (ROOT / "hil").iterdir()
               if p.is_dir() and (p / "__init__.py").exists()} - {"data"}
    modules = {p.stem for p in (ROOT / "hil").glob("*.py")} - {"__init__", "__main__"}
    assert not modules, f"modules straight under hil/ belong in a layer folder: {modules}"
    assert folders == set(_layers())


def test_each_layer_may_import_only_layers_below_it() -> None:
    layers = _layers()
    for name, (layer, may) in layers.items():
        if name == "commands":
            continue
        for other in may:
            assert other in layers, f"{name} may import {other!r}, which is no layer"
            assert layers[other][0] < layer, f"{name} (layer {layer}) may import {other} " \
                                             f"(layer {layers[other][0]}): not below it"


@pytest.mark.parametrize("folder", sorted(_layers()))
def test_a_layer_imports_only_what_its_row_allows(folder: str) -> None:
    layer, may = _layers()[folder]
    for path in (ROOT / "hil" / folder).rglob("*.py"):
        for name in _imports(path):
            top = name.split(".")[0]
            assert top not in PROGRAMS, f"{path.relative_to(ROOT)} imports program {name}"
            other = _folder(name)
            if other is None or other == folder or folder == "commands":
                continue
            assert other in may, (f"{path.relative_to(ROOT)} imports {name}: layer {folder} "
                                  f"may import {sorted(may)} (docs/architecture.md)")


@pytest.mark.parametrize("row", _table("nodes"), ids=lambda r: r[0])
def test_a_program_imports_no_other_program(row: list[str]) -> None:
    _program, folder, _may, never = row
    package = folder.strip("`/")
    banned = {n for n in PROGRAMS if n in never}
    banned |= set(re.findall(r"`(hil\.\w+)`", never))
    assert package in PROGRAMS and package not in banned
    for path in (ROOT / package).rglob("*.py"):
        for name in _imports(path):
            hit = {b for b in banned if name == b or name.startswith(b + ".")}
            assert not hit, f"{path.relative_to(ROOT)} imports {name}"


def test_the_controller_process_never_loads_the_plant_model() -> None:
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


def test_flags_are_parsed_only_where_the_page_says() -> None:
    for root in ("hil", *PROGRAMS):
        for path in (ROOT / root).rglob("*.py"):
            rel = path.relative_to(ROOT).as_posix()
            if rel.startswith(FLAG_PARSERS):
                continue
            names = _imports(path)
            assert "argparse" not in names, f"{rel} parses flags (argparse)"
            assert ".add_argument(" not in path.read_text(), f"{rel} declares flags"


def _data_path_names() -> list[str]:
    text = DOC.read_text()
    section = text[text.index("<!-- data path"):]
    return re.findall(r"`((?:hil|plant_node|controller_node|netem)\.[\w.]+)`", section)


@pytest.mark.parametrize("dotted", _data_path_names())
def test_every_name_on_the_data_path_exists(dotted: str) -> None:
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):  # the longest importable module prefix
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for attr in parts[cut:]:
            assert hasattr(obj, attr), f"docs/architecture.md names {dotted}: no {attr!r}"
            obj = getattr(obj, attr)
        assert callable(obj), f"{dotted} is not a function or class"
        return
    pytest.fail(f"docs/architecture.md names {dotted}, which does not import")


def test_the_data_path_names_every_program() -> None:
    tops = {n.split(".")[0] for n in _data_path_names()}
    assert set(PROGRAMS) | {"hil"} <= tops


def test_the_design_package_is_not_called_control() -> None:
    assert not (ROOT / "hil" / "control").exists()
    assert not (ROOT / "control").exists()
