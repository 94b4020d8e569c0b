"""The public front door: the README example needs `import rti_tube as rt` alone; examples and bench
import no private names; the layering holds (no import cycles, control/ never imports osqp)."""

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


def _top_level_graph() -> dict[str, set[str]]:
    """Module -> the rti_tube modules it imports at module level (imports inside functions are lazy)."""
    modules = {".".join(p.relative_to(SRC.parent).with_suffix("").parts): p for p in SRC.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps: set[str] = set()
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("rti_tube")):
                for m in _imports_of_node(node, name):
                    cand = m if m in modules else m.rsplit(".", 1)[0]
                    # a package's __init__ only re-exports: an edge to it is not a dependency on its modules
                    if cand in modules and cand != name and not cand.endswith("__init__"):
                        deps.add(cand)
        graph[name] = deps
    return graph


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (c := visit(d)):
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n)):
            return c
    return None


def test_no_import_cycles_between_modules() -> None:
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]   # the check can fail
    graph = _top_level_graph()
    assert "rti_tube.studies.experiment" in graph["rti_tube.studies.realtime"]             # and sees edges
    assert _find_cycle(graph) is None


def _imports_of_node(node: ast.ImportFrom, module: str) -> set[str]:
    parts = module.split(".")
    is_pkg_init = parts[-1] == "__init__"
    pkg = parts[:-1]
    if node.level:
        base = pkg[: len(pkg) - (node.level - 1)] if not is_pkg_init else pkg[: len(pkg) - (node.level - 1)]
        mod = ".".join(base + ([node.module] if node.module else []))
    else:
        mod = node.module or ""
    return {mod} | {f"{mod}.{a.name}" for a in node.names}
