"""The node point ``z``: the layout of every per-node quantity a kernel may depend on."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import sympy as sp

from ._typing import ArrayLike, FloatArray
from ._validate import as_vector
from .errors import ModelError

__all__ = ["PointLayout", "PointSymbols"]


@dataclass(frozen=True)
class PointSymbols:
    """SymPy symbols of one node point, to write models and designs with.

    Attributes
    ----------
    q, dq, ddq : tuple of Symbol, each of length n
        Positions [rad or m], velocities and accelerations.
    u : tuple of Symbol, length m
        Inputs [N or N m].
    alpha : Symbol
        Tube rate parameter alpha (eq. 25) [1/(energy s)].
    c : Symbol
        Tube width c (eq. 23) [energy, J].
    r : tuple of Symbol, length ny
        Reference output y* at the node, e.g. ``x2*`` (the checked mathematics (docs/paper-errata.md) A13).
    dtil : tuple of Symbol, length n
        Disturbance generalized force: the estimate delta-tilde in the IDA-PBC law
        (eq. 32-35), or the disturbance delta acting on the model residual (eq. 8).
    t : Symbol
        Time [s].
    """

    q: tuple[sp.Symbol, ...]
    dq: tuple[sp.Symbol, ...]
    ddq: tuple[sp.Symbol, ...]
    u: tuple[sp.Symbol, ...]
    alpha: sp.Symbol
    c: sp.Symbol
    r: tuple[sp.Symbol, ...]
    dtil: tuple[sp.Symbol, ...]
    t: sp.Symbol

    def decision(self) -> tuple[sp.Symbol, ...]:
        """Symbols that are decision variables of a transcription (Jacobians are taken in these)."""
        return (*self.q, *self.dq, *self.ddq, *self.u, self.alpha, self.c)

    def flat(self) -> tuple[sp.Symbol, ...]:
        """All symbols in the order of :class:`PointLayout`."""
        return (*self.q, *self.dq, *self.ddq, *self.u, self.alpha, self.c, *self.r, *self.dtil, self.t)


@dataclass(frozen=True)
class PointLayout:
    """Offsets of the node point ``z = (q, dq, ddq, u, alpha, c, r, dtil, t)``.

    Parameters
    ----------
    n : int
        Number of generalized coordinates.
    m : int
        Number of inputs.
    ny : int
        Number of tracked outputs (length of the reference ``r``).
    """

    n: int
    m: int
    ny: int
    q: slice = field(init=False)
    dq: slice = field(init=False)
    ddq: slice = field(init=False)
    u: slice = field(init=False)
    alpha: int = field(init=False)
    c: int = field(init=False)
    r: slice = field(init=False)
    dtil: slice = field(init=False)
    t: int = field(init=False)
    size: int = field(init=False)

    def __post_init__(self) -> None:
        if self.n < 1 or self.m < 1 or self.ny < 1:
            raise ModelError(f"need n, m, ny >= 1, got n={self.n}, m={self.m}, ny={self.ny}.")
        n, m, ny = self.n, self.m, self.ny
        o = 0
        for name, size in (("q", n), ("dq", n), ("ddq", n), ("u", m)):
            object.__setattr__(self, name, slice(o, o + size))
            o += size
        object.__setattr__(self, "alpha", o)
        object.__setattr__(self, "c", o + 1)
        o += 2
        object.__setattr__(self, "r", slice(o, o + ny))
        o += ny
        object.__setattr__(self, "dtil", slice(o, o + n))
        o += n
        object.__setattr__(self, "t", o)
        object.__setattr__(self, "size", o + 1)

    def symbols(self) -> PointSymbols:
        """Fresh real SymPy symbols with the canonical names (``q1``, ``dq1``, ...)."""
        n, m, ny = self.n, self.m, self.ny

        def vec(prefix: str, k: int) -> tuple[sp.Symbol, ...]:
            return tuple(sp.Symbol(f"{prefix}{i + 1}", real=True) for i in range(k))

        return PointSymbols(q=vec("q", n), dq=vec("dq", n), ddq=vec("ddq", n), u=vec("u", m),
                            alpha=sp.Symbol("alpha", real=True), c=sp.Symbol("c", real=True),
                            r=vec("r", ny), dtil=vec("dtil", n), t=sp.Symbol("t", real=True))

    def pack(self, *, q: ArrayLike | None = None, dq: ArrayLike | None = None, ddq: ArrayLike | None = None,
             u: ArrayLike | None = None, alpha: float = 0.0, c: float = 0.0, r: ArrayLike | None = None,
             dtil: ArrayLike | None = None, t: float = 0.0) -> FloatArray:
        """Build a node point from named parts (missing parts are zero). Allocates."""
        z = np.zeros(self.size)
        for name, val, k in (("q", q, self.n), ("dq", dq, self.n), ("ddq", ddq, self.n), ("u", u, self.m),
                             ("r", r, self.ny), ("dtil", dtil, self.n)):
            if val is not None:
                z[getattr(self, name)] = as_vector(val, name, k)
        z[self.alpha] = alpha
        z[self.c] = c
        z[self.t] = t
        return z
