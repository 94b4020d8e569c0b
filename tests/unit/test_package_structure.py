"""The shape of the package: no import cycle in ``src/rti_tube``, no file of ``control/`` over 600 lines.

The import graph is read from the source with :mod:`ast` (nothing is imported): every ``import``
and ``from ... import`` anywhere in a module counts, at module level and inside functions and
classes (a lazy import is an edge like any other), ``if TYPE_CHECKING:`` blocks of the modules
included. A relative import is resolved against the module's package; ``from p import x`` is an
edge to the module ``p.x`` where that is a module of the package, and to ``p`` itself (its
``__init__``) otherwise; ``import p.q`` is an edge to ``p.q``. The parent packages a submodule's
import runs first are not edges: every module of the package has them, Python imports them before
the submodule, and counting them would make a cycle of every ``__init__`` that imports its own
submodules.

One exclusion, and why: the *lazy export tables* of ``rti_tube/__init__.py`` and
``rti_tube/studies/__init__.py`` (the package's public face, ``import rti_tube as rt``). Their
``if TYPE_CHECKING:`` block only tells type checkers what the PEP 562 ``__getattr__`` loads on
first use, through ``importlib`` and the ``_EXPORTS`` table; nothing in it runs at import time,
and an edge from the package to every public module would close a cycle with any module below it
that imports a sibling through the package. The exclusion cannot be used to hide an import: no
other module may name one of these two packages in an import (``import rti_tube``, ``from rti_tube
import X`` or ``from .. import X`` for an ``X`` that is not a module), nor load a module of this
package through ``importlib`` or ``__import__`` (:func:`test_no_import_through_the_lazy_tables`).

Run as a script (``python tests/unit/test_package_structure.py [src]``) it prints the cycles and
the long files of another checkout.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "src"
PACKAGE = "rti_tube"
#: the packages whose ``__init__`` is a lazy export table (PEP 562 ``__getattr__`` over ``_EXPORTS``)
LAZY_TABLES = ("rti_tube", "rti_tube.studies")
#: the longest a file of ``src/rti_tube/control`` may be (docstrings included), issue 23
MAX_CONTROL_LINES = 600


def _modules(src: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every .py of the package (``__init__.py`` is its package)."""
    out = {}
    for path in sorted((src / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(src).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST, *, skip_type_checking: bool) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement of ``tree``, at any depth (optionally not those under ``if TYPE_CHECKING:``)."""
    stack: list[ast.AST] = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        if skip_type_checking and isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        stack.extend(ast.iter_child_nodes(node))


def _base(module: str, is_package: bool, level: int) -> str:
    """The package a relative import of ``level`` dots in ``module`` starts from."""
    parts = module.split(".") if is_package else module.split(".")[:-1]
    if level > 1:
        parts = parts[: len(parts) - (level - 1)]
    return ".".join(parts)


def _targets(node: ast.Import | ast.ImportFrom, module: str, is_package: bool,
             modules: dict[str, Path]) -> list[tuple[str, str]]:
    """``(target module, imported name)`` of one import statement, restricted to this package."""
    out: list[tuple[str, str]] = []
    if isinstance(node, ast.Import):
        for alias in node.names:
            if alias.name == PACKAGE or alias.name.startswith(PACKAGE + "."):
                out.append((alias.name, ""))
        return out
    if node.level:
        base = _base(module, is_package, node.level)
        src_mod = f"{base}.{node.module}" if node.module else base
    else:
        src_mod = node.module or ""
    if not (src_mod == PACKAGE or src_mod.startswith(PACKAGE + ".")):
        return out
    for alias in node.names:
        sub = f"{src_mod}.{alias.name}"
        out.append((sub, "") if sub in modules else (src_mod, alias.name))
    return out


def import_graph(src: Path = SRC) -> dict[str, set[str]]:
    """Module -> the modules of the package it imports (module docstring)."""
    modules = _modules(src)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for mod, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        is_package = path.name == "__init__.py"
        for node in _imports(tree, skip_type_checking=mod in LAZY_TABLES):
            for target, _ in _targets(node, mod, is_package, modules):
                if target in modules and target != mod:
                    graph[mod].add(target)
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle ``[a, b, ..., a]`` in every strongly connected component with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    comps: list[list[str]] = []
    counter = 0

    def strongconnect(v: str) -> None:   # Tarjan (the graph has ~100 nodes: recursion is fine)
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    cycles = []
    for comp in sorted(comps):
        members = set(comp)
        start = comp[0]
        # the shortest way back to the start inside the component (breadth first)
        prev: dict[str, str] = {}
        frontier = [start]
        found = None
        while frontier and found is None:
            nxt = []
            for v in frontier:
                for w in sorted(graph[v] & members):
                    if w == start:
                        found = v
                        break
                    if w not in prev:
                        prev[w] = v
                        nxt.append(w)
                if found is not None:
                    break
            frontier = nxt
        path = [start]
        v = found
        while v is not None and v != start:
            path.append(v)
            v = prev.get(v)
        cycles.append([start, *reversed(path[1:]), start])
    return cycles


def long_control_files(src: Path = SRC, limit: int = MAX_CONTROL_LINES) -> list[tuple[str, int]]:
    """``(file, lines)`` of every file of ``src/rti_tube/control`` over ``limit`` lines."""
    out = []
    for path in sorted((src / PACKAGE / "control").glob("*.py")):
        n = len(path.read_text().splitlines())
        if n > limit:
            out.append((str(path.relative_to(src.parent)), n))
    return out


def lazy_dodges(src: Path = SRC) -> list[str]:
    """Imports of a lazy export table's package (or of this package through importlib) outside those tables."""
    modules = _modules(src)
    bad = []
    for mod, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        is_package = path.name == "__init__.py"
        where = f"{path.relative_to(src)}"
        for node in _imports(tree, skip_type_checking=False):
            for target, name in _targets(node, mod, is_package, modules):
                if target in LAZY_TABLES and mod not in LAZY_TABLES:
                    shown = f"{target} ({name})" if name else target
                    bad.append(f"{where}:{node.lineno}: imports the lazy export table of {shown}")
        if mod in LAZY_TABLES:
            continue
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if fname not in ("import_module", "__import__") or not node.args:
                continue
            arg = node.args[0]
            text = arg.value if isinstance(arg, ast.Constant) and isinstance(arg.value, str) else (
                arg.values[0].value if isinstance(arg, ast.JoinedStr) and arg.values
                and isinstance(arg.values[0], ast.Constant) else None)
            if isinstance(text, str) and (text.startswith(".") or text == PACKAGE or text.startswith(PACKAGE + ".")):
                bad.append(f"{where}:{node.lineno}: loads {text!r} through {fname}()")
    return bad


def _show_cycles(cycles: list[list[str]]) -> str:
    return "\n".join("  " + " -> ".join(c) for c in cycles)


def test_the_graph_is_read() -> None:
    # the checker itself: it sees the package and the kinds of import the test is about
    graph = import_graph()
    assert len(graph) > 50
    assert "rti_tube.control.supervisor" in graph
    assert "rti_tube.control.rti" in graph["rti_tube.studies.experiment"]            # from ..control.rti import ...
    assert "rti_tube.qp.kernels" in graph["rti_tube.control.rti"]                    # from ..qp import kernels
    assert "rti_tube.ancillary.conditions" in graph["rti_tube.ancillary.ida_pbc"]    # an import inside a method


def test_the_kinds_of_import_are_resolved(tmp_path: Path) -> None:
    # a package of its own: every kind of import, and a cycle closed only by a lazy import
    files = {
        "rti_tube/__init__.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .a import f\n",
        "rti_tube/a.py": "from . import b\nfrom .pkg import NAME\n\ndef f():\n    from .pkg.m import g\n",
        "rti_tube/b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .pkg import m\n",
        "rti_tube/pkg/__init__.py": "NAME = 1\n",
        "rti_tube/pkg/m.py": "import rti_tube.b\n\ndef g():\n    from ..a import f\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    graph = import_graph(tmp_path)
    assert graph == {
        "rti_tube": set(),                                         # the lazy export table is not an edge
        "rti_tube.a": {"rti_tube.b", "rti_tube.pkg", "rti_tube.pkg.m"},   # a module, a package __init__, a lazy one
        "rti_tube.b": {"rti_tube.pkg.m"},                          # under TYPE_CHECKING, outside the table: counted
        "rti_tube.pkg": set(),
        "rti_tube.pkg.m": {"rti_tube.b", "rti_tube.a"},
    }
    assert find_cycles(graph) == [["rti_tube.a", "rti_tube.pkg.m", "rti_tube.a"]]
    (tmp_path / "rti_tube/b.py").write_text("import rti_tube\nfrom rti_tube import f\n")
    (tmp_path / "rti_tube/pkg/m.py").write_text("import importlib\nM = importlib.import_module('rti_tube.a')\n")
    assert len(lazy_dodges(tmp_path)) == 2 + 1                      # the table imported twice, importlib once


def test_finds_a_cycle() -> None:
    # the cycle finder on a small graph: a lazy import closing a loop is a cycle like any other
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"f"}, "f": {"e"}}
    assert find_cycles(graph) == [["a", "b", "c", "a"], ["e", "f", "e"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle() -> None:
    cycles = find_cycles(import_graph())
    assert cycles == [], f"import cycles in src/{PACKAGE} (module-level or lazy imports):\n{_show_cycles(cycles)}"


def test_no_import_through_the_lazy_tables() -> None:
    bad = lazy_dodges()
    assert bad == [], "imports that the cycle check does not see:\n" + "\n".join(bad)


def test_control_files_are_short() -> None:
    long = long_control_files()
    assert long == [], (f"files of src/{PACKAGE}/control over {MAX_CONTROL_LINES} lines (split them along the "
                        "method's concepts):\n" + "\n".join(f"  {f}: {n}" for f, n in long))


if __name__ == "__main__":   # python tests/unit/test_package_structure.py [path/to/src]
    src = Path(sys.argv[1]) if len(sys.argv) > 1 else SRC
    cyc = find_cycles(import_graph(src))
    print(f"{len(cyc)} import cycle(s)" + (":\n" + _show_cycles(cyc) if cyc else ""))
    for line in lazy_dodges(src):
        print(line)
    for f, n in long_control_files(src):
        print(f"{f}: {n} lines")
    sys.exit(1 if cyc or long_control_files(src) or lazy_dodges(src) else 0)
