"""The sparse-QP backend interface: a small protocol any solver can implement, and its status.

The library's own backend (OSQP) is :func:`~rti_tube.qp.default_backend.default_backend`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol

import scipy.sparse as sps

from .._typing import FloatArray, IntArray

__all__ = ["QPStatus", "QPResult", "QPBackend"]


class QPStatus(enum.Enum):
    """Outcome of one QP solve. ``ok`` is True only for an accurate solution."""

    SOLVED = ("solved", True)
    SOLVED_INACCURATE = ("solved to reduced accuracy", False)
    MAX_ITER = ("iteration limit reached", False)
    TIME_LIMIT = ("time limit reached", False)
    PRIMAL_INFEASIBLE = ("primal infeasible", False)
    DUAL_INFEASIBLE = ("dual infeasible", False)
    NON_CONVEX = ("problem non-convex", False)
    NOT_SOLVED = ("not solved yet", False)
    ERROR = ("solver error", False)

    def __init__(self, message: str, ok: bool) -> None:
        self.message = message
        self.ok = ok


@dataclass
class QPResult:
    """Result of a solve. ``x`` and ``y`` are the backend's own buffers: copy them to keep them."""

    status: QPStatus
    iterations: int
    x: FloatArray
    y: FloatArray
    objective: float
    solve_time: float  # [s], the solver's own timer
    update_time: float  # [s], factorization/update time reported by the solver (0 if unknown)
    #: Internal step-size (rho) updates inside this solve; each one refactorizes the KKT matrix in
    #: OSQP's direct mode (0 if the backend has no such notion).
    rho_updates: int = 0


class QPBackend(Protocol):
    """``min 1/2 x^T P x + q^T x  s.t.  l <= A x <= u`` set up once, then updated in place."""

    #: Number of ``setup`` calls made (one per controller).
    setups: int

    def setup(self, P: sps.csc_matrix, q: FloatArray, A: sps.csc_matrix, l: FloatArray, u: FloatArray) -> None:
        """Factor and store the problem; ``P`` is the upper triangle."""
        ...

    def update(self, *, Px: FloatArray | None = None, Ax: FloatArray | None = None, q: FloatArray | None = None,
               l: FloatArray | None = None, u: FloatArray | None = None) -> None:
        """Replace values (same sparsity pattern as at setup)."""
        ...

    def warm_start(self, x: FloatArray, y: FloatArray) -> None:
        """Initial primal and dual iterates of the next solve."""
        ...

    def set_max_iter(self, max_iter: int) -> None:
        """Iteration cap of the next solves."""
        ...

    def solve(self) -> QPResult:
        """Solve; never raises for a solver failure (the status says it)."""
        ...

    # Row-structure hints, given before ``setup``. They never change the QP, only how the
    # backend holds it; a backend without the notion implements them as no-ops.
    def set_exclusive_rows(self, rows: IntArray) -> None:
        """At most one of ``rows`` is bounded at a time (the shrinking horizon's moving terminal rows)."""
        ...

    def set_stable_rows(self, rows: IntArray, band: float) -> None:
        """Keep the constraint class (free / inequality / equality) of ``rows`` fixed; equalities hold to ``band``."""
        ...
