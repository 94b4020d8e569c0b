"""The public front door: the README example needs `import rti_tube as rt` alone; examples and bench
import no private names; control/ never imports osqp (tests/unit/test_package_structure.py: no import cycle)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

import rti_tube as rt

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "src" / "rti_tube"


def _readme_python() -> str:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "the README has a Python example"
    return blocks[0]


def test_readme_example_uses_only_the_root_namespace() -> None:
    """The README's example imports ``rti_tube`` and numpy alone (``tests/integration/test_docs_pages.py`` runs it,
    in a fresh interpreter, and checks that it prints what the README shows and writes its figure)."""
    code = _readme_python()
    imports = [n for n in ast.walk(ast.parse(code)) if isinstance(n, (ast.Import, ast.ImportFrom))]
    names = sorted({a.name for n in imports for a in n.names} | {n.module for n in imports
                                                                   if isinstance(n, ast.ImportFrom) and n.module})
    assert names == ["numpy", "rti_tube"] and all(isinstance(n, ast.Import) for n in imports)


def test_every_public_name_resolves() -> None:
    for name in rt.__all__:
        assert getattr(rt, name) is not None, name
    for name in rt.studies.__all__:
        assert getattr(rt.studies, name) is not None, name


@pytest.mark.parametrize("folder", ["examples", "bench"])
def test_no_private_names_are_imported_outside_the_package(folder: str) -> None:
    bad = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("rti_tube"):
                bad += [f"{path.name}: {node.module}.{a.name}" for a in node.names if a.name.startswith("_")]
                bad += [f"{path.name}: {node.module}" for part in node.module.split(".") if part.startswith("_")]
    assert not bad


@pytest.mark.parametrize("folder", ["examples", "bench"])
def test_examples_and_bench_use_only_the_root_namespace(folder: str) -> None:
    """Every file of examples/ and bench/ reaches the library through ``import rti_tube as rt`` alone."""
    bad = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("rti_tube"):
                bad.append(f"{path.relative_to(ROOT)}: from {node.module} import ...")
            elif isinstance(node, ast.Import):
                bad += [f"{path.relative_to(ROOT)}: import {a.name}" for a in node.names
                        if a.name.startswith("rti_tube") and (a.name != "rti_tube" or a.asname != "rt")]
    assert not bad


def _imports(path: Path) -> set[str]:  # every import of a file, lazy ones included
    """Modules of rti_tube imported by a source file (absolute names)."""
    pkg = ".".join(path.relative_to(SRC.parent).with_suffix("").parts)
    if path.name == "__init__.py":
        pkg = pkg.rsplit(".", 1)[0] + ".__init__"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: -node.level]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.startswith("rti_tube"):
                out.add(mod)
                out.update(f"{mod}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("rti_tube"))
    return out


def test_control_layer_never_imports_osqp() -> None:
    for path in (SRC / "control").glob("*.py"):
        mods = _imports(path)
        src = path.read_text()
        assert not re.search(r"^\s*(import osqp|from osqp)", src, flags=re.M), path.name
        assert not any("osqp_backend" in m for m in mods), (path.name, mods)
