"""ParameterSet: named base parameters plus derived ones, as the vector ``theta`` the kernels read.

Kernels are generated in terms of parameter *symbols*; ``theta`` holds their values. Derived
parameters (the inertia-wheel's ``a1 = m_p l_c1^2 + m_w l^2 + I_p``, ``det M``; a design's
``m2 = m1 I2/I1 + psi``) are symbols of their own, computed from the base values whenever
those change. This keeps the generated expressions short and numerically sound (no
expanded polynomials in the raw physical constants) and lets a perturbed plant or a retuned
design share compiled code.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import sympy as sp

from ._typing import FloatArray
from ._validate import finite_scalar
from .errors import ModelError

__all__ = ["ParameterSet"]


class ParameterSet:
    """Base and derived parameters with their current values.

    Parameters
    ----------
    base : mapping str -> float
        Base parameters and their values, in order.
    derived : mapping str -> sympy expression, optional
        Derived parameters, each an expression of base parameters and of derived parameters
        listed before it (and of ``upstream`` symbols).
    upstream : ParameterSet, optional
        Parameters this set builds on (a design builds on its model); their symbols may be
        used in ``derived`` and their values come first in ``theta``.
    """

    def __init__(self, base: Mapping[str, float], derived: Mapping[str, object] | None = None,
                 upstream: ParameterSet | None = None) -> None:
        self.upstream = upstream
        up_names = upstream.names if upstream is not None else ()
        names = list(base) + list(derived or {})
        dup = set(names) & set(up_names)
        if dup or len(set(names)) != len(names):
            raise ModelError(f"parameter names must be unique, clash: {sorted(dup) or names}.")
        self.base_names: tuple[str, ...] = tuple(base)
        self.derived_names: tuple[str, ...] = tuple(derived or {})
        self.symbols: dict[str, sp.Symbol] = {k: sp.Symbol(k, real=True) for k in (*up_names, *names)}
        known = {self.symbols[k] for k in (*up_names, *self.base_names)}
        funcs: list[Any] = []
        self._derived_exprs: dict[str, sp.Expr] = {}
        arg_syms = [self.symbols[k] for k in (*up_names, *self.base_names)]
        for k, e in (derived or {}).items():
            expr = sp.sympify(e).xreplace({s: self.symbols[s.name] for s in sp.sympify(e).free_symbols
                                           if s.name in self.symbols})
            extra = expr.free_symbols - known
            if extra:
                raise ModelError(f"derived parameter `{k}` uses unknown symbols {sorted(map(str, extra))}.")
            self._derived_exprs[k] = expr
            funcs.append(sp.lambdify(list(arg_syms), expr, modules="math"))
            known.add(self.symbols[k])
            arg_syms.append(self.symbols[k])
        self._derived_funcs: list[Any] | None = funcs
        self._base = np.array([self._checked(k, v) for k, v in base.items()], dtype=np.float64)
        self.theta = self._compute(self._base)

    def __getstate__(self) -> dict[str, Any]:
        """Pickling: without the lambdified functions of the derived parameters (they cannot be
        pickled); :meth:`_funcs` makes them again from their expressions when first needed."""
        state = self.__dict__.copy()
        state["_derived_funcs"] = None
        return state

    def _funcs(self) -> list[Any]:
        """The derived parameters' functions of the values before them (made again after unpickling)."""
        if self._derived_funcs is None:
            up = self.upstream.names if self.upstream is not None else ()
            args = [self.symbols[k] for k in (*up, *self.base_names)]
            funcs = []
            for k in self.derived_names:
                funcs.append(sp.lambdify(list(args), self._derived_exprs[k], modules="math"))
                args.append(self.symbols[k])
            self._derived_funcs = funcs
        return self._derived_funcs

    @staticmethod
    def _checked(name: str, value: object) -> float:
        """A base value: a finite real number of at most 1e12 in magnitude, named in the error otherwise."""
        x = finite_scalar(value, name, error=ModelError)
        if abs(x) > 1e12:
            raise ModelError(f"parameter `{name}` must be at most 1e12 in magnitude, got {x:g}.")
        return x

    # ------------------------------------------------------------------ names
    @property
    def names(self) -> tuple[str, ...]:
        """All names in ``theta`` order (upstream, base, derived)."""
        up = self.upstream.names if self.upstream is not None else ()
        return (*up, *self.base_names, *self.derived_names)

    @property
    def own_names(self) -> tuple[str, ...]:
        """Names of this set (not upstream), base then derived."""
        return (*self.base_names, *self.derived_names)

    def symbol_list(self) -> tuple[sp.Symbol, ...]:
        """Symbols in ``theta`` order."""
        return tuple(self.symbols[k] for k in self.names)

    def derived_expr(self, name: str) -> sp.Expr:
        """The defining expression of a derived parameter."""
        return self._derived_exprs[name]

    # ----------------------------------------------------------------- values
    def _compute(self, base: FloatArray) -> FloatArray:
        up = self.upstream.theta if self.upstream is not None else np.zeros(0)
        vals = [*up, *base]
        for k, f in zip(self.derived_names, self._funcs()):
            try:
                v = float(f(*vals))
            except (ZeroDivisionError, ValueError) as exc:
                raise ModelError(f"derived parameter `{k}` cannot be evaluated: {exc}.") from exc
            if not math.isfinite(v):
                raise ModelError(f"derived parameter `{k}` is not finite ({v}).")
            vals.append(v)
        return np.array(vals, dtype=np.float64)

    def value(self, name: str) -> float:
        """Current value of any parameter (upstream, base or derived)."""
        try:
            return float(self.theta[self.names.index(name)])
        except ValueError:
            raise ModelError(f"no parameter `{name}`; known: {self.names}.") from None

    def replaced(self, values: Mapping[str, float], upstream: ParameterSet | None = None) -> ParameterSet:
        """A copy with some *base* values changed (and, optionally, a new upstream set)."""
        base = self._base.copy()
        for k, v in values.items():
            if k in self.derived_names:
                raise ModelError(f"`{k}` is derived from other parameters and cannot be set directly.")
            if k not in self.base_names:
                raise ModelError(f"no parameter `{k}`; settable: {self.base_names}.")
            base[self.base_names.index(k)] = self._checked(k, v)
        clone = object.__new__(ParameterSet)
        clone.__dict__.update(self.__dict__)
        if upstream is not None:
            clone.upstream = upstream
        clone._base = base
        clone.theta = clone._compute(base)
        return clone

    def as_dict(self) -> dict[str, float]:
        """All values by name."""
        return {k: float(v) for k, v in zip(self.names, self.theta)}
