"""SymPy expressions -> cached numba kernels for values and exact sparse Jacobians.

Every quantity that the optimizer or the simulator evaluates per node (the dynamics
residual, the IDA-PBC law, the tube rate, the closed-loop energy, ...) is declared as a
vector of SymPy expressions in the symbols of one *node point* ``z`` and one parameter
vector ``theta``. This module writes, for each such vector ``F(z; theta)`` of length
``r``, a small Python source file of ``@njit(cache=True)`` functions:

``<name>_into(z, theta, out)``
    ``out[:] = F(z; theta)``; ``out`` has shape ``(r,)``.
``<name>_nodes_into(Z, theta, OUT)``
    the same at every row of ``Z`` (shape ``(N, nz)``) into ``OUT`` (shape ``(N, r)``).
``<name>_jac_into(z, theta, out)`` and ``<name>_jac_nodes_into(Z, theta, OUT)``
    the *structural non-zeros* of ``dF/dz``, in the fixed order given by the
    module constants ``<name>_JAC_ROWS`` / ``<name>_JAC_COLS``.

The structural pattern is decided symbolically (a derivative that simplifies to 0 is not
a non-zero), so the sparse QP layer can build its CSC pattern once from these lists and
write values straight into the CSC data array. None of the generated functions allocates.

The file is written under a cache directory (``$RTI_TUBE_CACHE_DIR``, else
``$XDG_CACHE_HOME/rti_tube`` or ``~/.cache/rti_tube``) and named after a hash of the
declaration, so that numba's ``cache=True`` works (it needs a real source file) and a
second start skips both SymPy and LLVM.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

from ._typing import FloatArray, IntArray
from .errors import ModelError

__all__ = ["Kernel", "KernelModule", "KernelSpec", "compile_kernels", "cache_dir"]

#: Bump when the generated code changes shape, so old cache files are not reused.
CODEGEN_VERSION = "3"


def cache_dir() -> Path:
    """Directory where generated kernel modules (and numba's cache) live."""
    env = os.environ.get("RTI_TUBE_CACHE_DIR")
    if env:
        base = Path(env)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = (Path(xdg) if xdg else Path.home() / ".cache") / "rti_tube"
    path = base / f"kernels-v{CODEGEN_VERSION}"
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-probe"
        probe.write_text("ok")
        probe.unlink()
    except OSError:
        path = Path(tempfile.gettempdir()) / "rti_tube" / f"kernels-v{CODEGEN_VERSION}"
        path.mkdir(parents=True, exist_ok=True)
    return path


@dataclass(frozen=True)
class KernelSpec:
    """One vector-valued function ``F(z; theta)`` to compile.

    Parameters
    ----------
    name : str
        Python identifier of the kernel (``res``, ``u_ida``, ...).
    exprs : sequence of sympy expressions
        The ``r`` components of ``F``.
    jacobian : bool
        Also generate the sparse Jacobian ``dF/dz``.
    wrt : tuple of Symbol, optional
        Differentiate only with respect to these node-point symbols (default: all). Entries of
        ``z`` that are data, not decision variables (reference, time, estimates), are left out
        so that no derivative of a non-smooth data map is ever generated.
    """

    name: str
    exprs: tuple[sp.Expr, ...]
    jacobian: bool = True
    wrt: tuple[sp.Symbol, ...] | None = None

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ModelError(f"kernel name {self.name!r} is not a Python identifier.")
        if len(self.exprs) == 0:
            raise ModelError(f"kernel {self.name!r} has no expressions.")


class _Printer(PythonCodePrinter):
    """Python printer whose output numba compiles (``math`` functions, no numpy)."""

    def _print_Heaviside(self, expr: sp.Heaviside) -> str:
        arg = self._print(expr.args[0])
        return f"(1.0 if ({arg}) >= 0.0 else 0.0)"

    def _print_sign(self, expr: sp.sign) -> str:
        arg = self._print(expr.args[0])
        return f"(1.0 if ({arg}) > 0.0 else (-1.0 if ({arg}) < 0.0 else 0.0))"

    def _print_Max(self, expr: sp.Max) -> str:
        return "max(" + ", ".join(self._print(a) for a in expr.args) + ")"

    def _print_Min(self, expr: sp.Min) -> str:
        return "min(" + ", ".join(self._print(a) for a in expr.args) + ")"

    def _print_Rational(self, expr: sp.Rational) -> str:
        return f"({float(expr)!r})"

    def _print_Integer(self, expr: sp.Integer) -> str:
        return f"{float(expr)!r}"

    def _print_Float(self, expr: sp.Float) -> str:
        return f"{float(expr)!r}"

    def _print_Pi(self, expr: Any) -> str:
        return "math.pi"


def _body(exprs: Sequence[sp.Expr], targets: Sequence[str], z_syms: Sequence[sp.Symbol],
          th_syms: Sequence[sp.Symbol], indent: str = "    ") -> list[str]:
    """Lines that compute ``targets[j] = exprs[j]`` with common subexpressions shared."""
    printer = _Printer({"fully_qualified_modules": True, "inline": True, "allow_unknown_functions": False})
    replacements, reduced = sp.cse(list(exprs), symbols=sp.numbered_symbols("_x"), optimizations=None, order="none")
    used: set[sp.Symbol] = set()
    for _, e in replacements:
        used |= e.free_symbols
    for e in reduced:
        used |= e.free_symbols
    lines: list[str] = []
    for i, s in enumerate(z_syms):
        if s in used:
            lines.append(f"{indent}{_name(s)} = z[{i}]")
    for i, s in enumerate(th_syms):
        if s in used:
            lines.append(f"{indent}{_name(s)} = th[{i}]")
    known = set(z_syms) | set(th_syms) | {s for s, _ in replacements}
    unknown = {s for s in used if s not in known}
    if unknown:
        raise ModelError(f"expressions use undeclared symbols {sorted(map(str, unknown))}.")
    for sym, e in replacements:
        lines.append(f"{indent}{_name(sym)} = {printer.doprint(_rename(e, known))}")
    for tgt, e in zip(targets, reduced):
        lines.append(f"{indent}{tgt} = {printer.doprint(_rename(e, known))}")
    return lines


def _name(s: sp.Symbol) -> str:
    return "v_" + "".join(ch if ch.isalnum() else "_" for ch in s.name)


def _rename(e: sp.Expr, known: set[sp.Symbol]) -> sp.Expr:
    return e.xreplace({s: sp.Symbol(_name(s)) for s in e.free_symbols if s in known})


def _generate_source(specs: Sequence[KernelSpec], z_syms: Sequence[sp.Symbol],
                     th_syms: Sequence[sp.Symbol], title: str) -> str:
    nz = len(z_syms)
    out: list[str] = [
        f'"""Generated by rti_tube.codegen (v{CODEGEN_VERSION}) for {title}. Do not edit."""',
        "import math",
        "from numba import njit",
        "",
        f"NZ = {nz}",
        f"NTHETA = {len(th_syms)}",
        "",
    ]
    for spec in specs:
        exprs = [sp.sympify(e) for e in spec.exprs]
        r = len(exprs)
        out += [f"{spec.name}_NOUT = {r}", "", "@njit(cache=True, nogil=True)",
                f"def {spec.name}_into(z, th, out):"]
        out += _body(exprs, [f"out[{j}]" for j in range(r)], z_syms, th_syms)
        out += ["", "", "@njit(cache=True, nogil=True)", f"def {spec.name}_nodes_into(Z, th, OUT):",
                "    for k in range(Z.shape[0]):", f"        {spec.name}_into(Z[k], th, OUT[k])", "", ""]
        if spec.jacobian:
            rows: list[int] = []
            cols: list[int] = []
            vals: list[sp.Expr] = []
            wrt = set(z_syms) if spec.wrt is None else set(spec.wrt)
            for j, e in enumerate(exprs):
                for i, s in enumerate(z_syms):
                    if s not in wrt:
                        continue
                    d = sp.diff(e, s)
                    if d != 0:
                        rows.append(j)
                        cols.append(i)
                        vals.append(d)
            out += [f"{spec.name}_JAC_ROWS = {tuple(rows)!r}", f"{spec.name}_JAC_COLS = {tuple(cols)!r}", "",
                    "@njit(cache=True, nogil=True)", f"def {spec.name}_jac_into(z, th, out):"]
            if vals:
                out += _body(vals, [f"out[{k}]" for k in range(len(vals))], z_syms, th_syms)
            else:
                out += ["    return"]
            out += ["", "", "@njit(cache=True, nogil=True)", f"def {spec.name}_jac_nodes_into(Z, th, OUT):",
                    "    for k in range(Z.shape[0]):", f"        {spec.name}_jac_into(Z[k], th, OUT[k])", "", ""]
    return "\n".join(out) + "\n"


class Kernel:
    """A compiled vector function ``F(z; theta)`` and its sparse Jacobian.

    Attributes
    ----------
    name : str
    n_out : int
        Length of ``F``.
    n_z : int
        Length of the node point ``z``.
    jac_rows, jac_cols : ndarray of int64
        Structural non-zeros of ``dF/dz`` (empty when no Jacobian was generated).
    value_into, value_nodes_into, jac_into, jac_nodes_into
        The numba functions (see the module docstring). They allocate nothing.
    """

    def __init__(self, module: ModuleType, name: str, n_z: int) -> None:
        self.name = name
        self.n_out: int = getattr(module, f"{name}_NOUT")
        self.n_z = n_z
        self.value_into = getattr(module, f"{name}_into")
        self.value_nodes_into = getattr(module, f"{name}_nodes_into")
        self.has_jacobian = hasattr(module, f"{name}_jac_into")
        if self.has_jacobian:
            self.jac_rows: IntArray = np.asarray(getattr(module, f"{name}_JAC_ROWS"), dtype=np.int64)
            self.jac_cols: IntArray = np.asarray(getattr(module, f"{name}_JAC_COLS"), dtype=np.int64)
            self.jac_into = getattr(module, f"{name}_jac_into")
            self.jac_nodes_into = getattr(module, f"{name}_jac_nodes_into")
        else:
            self.jac_rows = np.zeros(0, dtype=np.int64)
            self.jac_cols = np.zeros(0, dtype=np.int64)

    @classmethod
    def from_functions(cls, name: str, n_out: int, n_z: int, value_into: Any, value_nodes_into: Any,
                       jac_rows: Sequence[int] | None = None, jac_cols: Sequence[int] | None = None,
                       jac_into: Any = None, jac_nodes_into: Any = None) -> Kernel:
        """Wrap hand-written ``@njit`` functions with the signatures of the generated ones.

        ``jac_rows``/``jac_cols`` list the structural non-zeros that ``jac_into`` writes, in order.
        """
        self = object.__new__(cls)
        self.name, self.n_out, self.n_z = name, int(n_out), int(n_z)
        self.value_into, self.value_nodes_into = value_into, value_nodes_into
        self.has_jacobian = jac_into is not None
        if self.has_jacobian:
            if jac_rows is None or jac_cols is None or jac_nodes_into is None or len(jac_rows) != len(jac_cols):
                raise ModelError(f"kernel {name!r}: a Jacobian needs jac_rows, jac_cols and jac_nodes_into of equal length.")
            self.jac_into, self.jac_nodes_into = jac_into, jac_nodes_into
        self.jac_rows = np.asarray(jac_rows if jac_rows is not None else [], dtype=np.int64)
        self.jac_cols = np.asarray(jac_cols if jac_cols is not None else [], dtype=np.int64)
        return self

    @property
    def nnz(self) -> int:
        """Number of structural non-zeros of the Jacobian."""
        return int(self.jac_rows.shape[0])

    def value(self, z: FloatArray, theta: FloatArray) -> FloatArray:
        """``F(z; theta)`` as a new array (convenience; allocates)."""
        out = np.empty(self.n_out)
        self.value_into(np.ascontiguousarray(z, dtype=np.float64), theta, out)
        return out

    def jacobian(self, z: FloatArray, theta: FloatArray) -> FloatArray:
        """Dense ``dF/dz``, shape ``(n_out, n_z)`` (convenience; allocates)."""
        if not self.has_jacobian:
            raise ModelError(f"kernel {self.name!r} was compiled without a Jacobian.")
        nzv = np.empty(self.nnz)
        self.jac_into(np.ascontiguousarray(z, dtype=np.float64), theta, nzv)
        dense = np.zeros((self.n_out, self.n_z))
        dense[self.jac_rows, self.jac_cols] = nzv
        return dense


@dataclass(frozen=True)
class KernelModule:
    """All kernels generated for one declaration, by name."""

    kernels: dict[str, Kernel]
    path: Path
    n_z: int
    n_theta: int

    def __getitem__(self, name: str) -> Kernel:
        return self.kernels[name]


_LOADED: dict[str, KernelModule] = {}


def compile_kernels(title: str, z_syms: Sequence[sp.Symbol], th_syms: Sequence[sp.Symbol],
                    specs: Sequence[KernelSpec]) -> KernelModule:
    """Generate (or load from cache) the numba kernels of ``specs``.

    Parameters
    ----------
    title : str
        Human-readable name, used in the file name and docstring.
    z_syms : sequence of sympy.Symbol
        Symbols of the node point ``z``, in order.
    th_syms : sequence of sympy.Symbol
        Symbols of the parameter vector ``theta``, in order.
    specs : sequence of KernelSpec
        The functions to compile.
    """
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ModelError(f"duplicate kernel names in {names}.")
    if len(set(z_syms) | set(th_syms)) != len(z_syms) + len(th_syms):
        clash = sorted({s.name for s in z_syms} & {s.name for s in th_syms})
        if clash:
            raise ModelError(f"parameter name(s) {', '.join(f'`{c}`' for c in clash)} clash with node-point symbols "
                             f"({', '.join(s.name for s in z_syms)}); rename the parameter(s).")
        raise ModelError("the node-point and parameter symbols must be distinct.")
    key_src = "|".join([CODEGEN_VERSION, title, sp.srepr(tuple(z_syms)), sp.srepr(tuple(th_syms))]
                       + [f"{s.name}:{s.jacobian}:{sp.srepr(s.wrt)}:{sp.srepr(tuple(s.exprs))}" for s in specs])
    key = hashlib.sha256(key_src.encode()).hexdigest()[:20]
    if key in _LOADED:
        return _LOADED[key]
    safe = "".join(ch if ch.isalnum() else "_" for ch in title)[:40]
    directory = cache_dir()
    path = directory / f"{safe}_{key}.py"
    if not path.exists():
        source = _generate_source(specs, z_syms, th_syms, title)
        fd, tmp = tempfile.mkstemp(dir=directory, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(source)
        os.replace(tmp, path)  # atomic: parallel workers never see half a file
    modname = f"rti_tube_generated_{safe}_{key}"
    spec = importlib.util.spec_from_file_location(modname, path)
    if spec is None or spec.loader is None:  # pragma: no cover - importlib always finds a .py file
        raise ModelError(f"cannot import generated kernels from {path}.")
    module = importlib.util.module_from_spec(spec)
    sys.modules[modname] = module
    spec.loader.exec_module(module)
    result = KernelModule({n: Kernel(module, n, len(z_syms)) for n in names}, path, len(z_syms), len(th_syms))
    _LOADED[key] = result
    return result
