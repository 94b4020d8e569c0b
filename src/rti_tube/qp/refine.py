"""ActiveSetRefinement: the exact solution of a QP on the active set an approximate solution identifies.

For ``min 1/2 x^T P x + q^T x  s.t.  l <= A x <= u`` and an approximate primal-dual point (an
ADMM iterate), the rows that are equalities, whose bound is (nearly) attained with a dual of the
right sign, or whose dual outweighs the distance to the bound (OSQP's polishing rule) form the
active set; the QP restricted to it is the linear KKT system::

    [ P + delta I     A_act^T  ] [x]   [-q   ]
    [ A_act       -delta I     ] [y] = [b_act]

solved by a sparse LU factorization, with iterative refinement against ``delta = 0`` (so the
solution is the exact one of the KKT system), and primal-dual corrections of the set (an
inactive row that the solution violates joins it, an active row whose multiplier has the wrong
sign leaves it) until the set is consistent. This is how the RTI step becomes the exact
solution of the linearized QP (decision T5): the ADMM iterate within ``eps_abs`` is exact only
where the cost is curved enough.

The KKT matrix keeps *every* row of ``A`` in one fixed sparsity pattern, built once: an inactive
row ``i`` has its entries zeroed and the diagonal ``-1``, which gives ``y_i = 0``. Only values
change per solve, written in place by numba kernels into two value arrays on that pattern (the
regularized matrix, a persistent CSC object that SuperLU factorizes, and the exact one, which
only a numba product reads), so no scipy.sparse object is created per solve; the factorization
itself and a few vectors are temporaries.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sps
import scipy.sparse.linalg as spla
from numba import njit

from .._typing import FloatArray
from ..transcription.nlp import INF_THRESHOLD
from .pattern import build_csc_pattern

__all__ = ["ActiveSetRefinement"]


@njit(cache=True, nogil=True)
def _csc_matvec(indptr, indices, data, x, out):  # pragma: no cover - numba
    """``out = M x`` for a CSC matrix ``(indptr, indices, data)`` (no scipy dispatch per call)."""
    for i in range(out.shape[0]):
        out[i] = 0.0
    for j in range(indptr.shape[0] - 1):
        xj = x[j]
        for p in range(indptr[j], indptr[j + 1]):
            out[indices[p]] += data[p] * xj


@njit(cache=True, nogil=True)
def _kkt_values(P_data, p_up, p_lo, p_diag, diag_shift, A_data, A_rows, a_pos, at_pos, d_pos, active, d_active,
                out):  # pragma: no cover - numba
    """Values of ``[[P + diag_shift I, A_act^T], [A_act, -D]]`` on the fixed KKT pattern.

    ``D_ii = d_active`` for an active row, 1 for an inactive one (whose ``A`` entries are zeroed).
    """
    for k in range(out.shape[0]):
        out[k] = 0.0
    for k in range(P_data.shape[0]):
        out[p_up[k]] += P_data[k]
        if p_lo[k] >= 0:
            out[p_lo[k]] += P_data[k]
    for i in range(p_diag.shape[0]):
        out[p_diag[i]] += diag_shift
    for k in range(A_data.shape[0]):
        if active[A_rows[k]]:
            out[a_pos[k]] += A_data[k]
            out[at_pos[k]] += A_data[k]
    for i in range(d_pos.shape[0]):
        out[d_pos[i]] = -d_active if active[i] else -1.0


class ActiveSetRefinement:
    """Exact active-set solve of a QP whose patterns are fixed (:meth:`solve` per QP).

    Parameters
    ----------
    P : scipy.sparse.csc_matrix, shape (n, n)
        Upper triangle of the Hessian; its pattern (not its values) is used.
    A : scipy.sparse.csc_matrix, shape (m, n)
        Constraint matrix; its pattern is used.
    delta : float
        Regularization of the factorized KKT matrix, removed by iterative refinement.
    max_corrections : int
        Active-set corrections tried before giving up.
    tol : float
        Tolerance of the feasibility and multiplier-sign checks (scaled QP units).
    """

    def __setstate__(self, state: dict[str, object]) -> None:
        """Unpickling (and ``copy.deepcopy``): the KKT matrix writes through to ``_data`` again (pickle
        stores a view as an array of its own)."""
        self.__dict__.update(state)
        self._K.data = self._data

    def __init__(self, P: sps.csc_matrix, A: sps.csc_matrix, *, delta: float = 1e-12, max_corrections: int = 10,
                 tol: float = 1e-9) -> None:
        n, m = P.shape[0], A.shape[0]
        self.n, self.m = n, m
        self.delta, self.max_corrections, self.tol = float(delta), int(max_corrections), float(tol)
        Pc, Ac = sps.csc_matrix(P), sps.csc_matrix(A)
        # coordinates of the stored entries (in data order)
        p_cols = np.repeat(np.arange(n), np.diff(Pc.indptr))
        p_rows = Pc.indices.astype(np.int64)
        a_cols = np.repeat(np.arange(n), np.diff(Ac.indptr))
        a_rows = Ac.indices.astype(np.int64)
        off = p_rows != p_cols
        rows = np.concatenate([p_rows, p_cols[off], np.arange(n), a_rows + n, a_cols, np.arange(m) + n])
        cols = np.concatenate([p_cols, p_rows[off], np.arange(n), a_cols, a_rows + n, np.arange(m) + n])
        pat, pos = build_csc_pattern(n + m, n + m, rows, cols)
        nP, nA = p_rows.shape[0], a_rows.shape[0]
        k = 0
        self._p_up = pos[k:k + nP]
        k += nP
        self._p_lo = np.full(nP, -1, dtype=np.int64)
        self._p_lo[np.nonzero(off)[0]] = pos[k:k + int(off.sum())]
        k += int(off.sum())
        self._p_diag = pos[k:k + n]
        k += n
        self._a_pos = pos[k:k + nA]
        k += nA
        self._at_pos = pos[k:k + nA]
        k += nA
        self._d_pos = pos[k:k + m]
        self._a_rows = a_rows
        self._data = np.zeros(pat.nnz)
        self._exact = np.zeros(pat.nnz)
        indices = pat.indices.astype(np.int32)
        indptr = pat.indptr.astype(np.int32)
        self._K = sps.csc_matrix((self._data, indices, indptr), shape=(n + m, n + m))
        self._A_indptr, self._A_indices = Ac.indptr.astype(np.int64), Ac.indices.astype(np.int64)
        self._K_indptr, self._K_indices = pat.indptr.astype(np.int64), pat.indices.astype(np.int64)
        self._active = np.zeros(m, dtype=np.bool_)
        self._rhs = np.zeros(n + m)
        self._Ax = np.zeros(m)
        self._Ksol = np.zeros(n + m)

    def solve(self, P_data: FloatArray, A_data: FloatArray, q: FloatArray, l: FloatArray, u: FloatArray,
              x0: FloatArray, y0: FloatArray, *, diag_shift: float = 0.0) -> tuple[FloatArray, FloatArray] | None:
        """Exact KKT point of the QP on the active set guessed from ``(x0, y0)``, or None.

        ``P_data`` and ``A_data`` are the values on the patterns given at construction;
        ``diag_shift`` is added to the Hessian's diagonal (``-reg`` removes a proximal term).
        Returns ``(x, y)`` (new arrays) when the set checks out (inactive rows feasible,
        multipliers of the right sign, both to ``tol``), else None.
        """
        n, m, tol = self.n, self.m, self.tol
        Ax = self._Ax
        eq = np.abs(u - l) <= 1e-14 * np.maximum(1.0, np.abs(u - l))
        has_up = (u < INF_THRESHOLD) & ~eq
        has_lo = (l > -INF_THRESHOLD) & ~eq
        _csc_matvec(self._A_indptr, self._A_indices, A_data, x0, Ax)
        # a bound is active if (nearly) attained with a dual of the right sign, or if its dual outweighs
        # the distance to it (OSQP's polishing rule: u - Ax < y, Ax - l < -y): the second finds the
        # bounds that an inexact iterate has not reached yet
        at_up = has_up & (((u - Ax <= 1e-5 * np.maximum(1.0, np.abs(u))) & (y0 >= 0.0)) | (u - Ax < y0))
        at_lo = has_lo & (((Ax - l <= 1e-5 * np.maximum(1.0, np.abs(l))) & (y0 <= 0.0)) | (Ax - l < -y0))
        active = self._active
        rhs = self._rhs
        for _ in range(self.max_corrections):
            np.logical_or(eq, at_up, out=active)
            np.logical_or(active, at_lo, out=active)
            _kkt_values(P_data, self._p_up, self._p_lo, self._p_diag, diag_shift + self.delta, A_data, self._a_rows,
                        self._a_pos, self._at_pos, self._d_pos, active, self.delta, self._data)
            _kkt_values(P_data, self._p_up, self._p_lo, self._p_diag, diag_shift, A_data, self._a_rows,
                        self._a_pos, self._at_pos, self._d_pos, active, 0.0, self._exact)
            rhs[:n] = -q
            rhs[n:] = np.where(active, np.where(at_up, u, l), 0.0)
            try:
                lu = spla.splu(self._K)
                sol = lu.solve(rhs)
                for _ in range(3):  # iterative refinement removes the delta regularization
                    _csc_matvec(self._K_indptr, self._K_indices, self._exact, sol, self._Ksol)
                    sol += lu.solve(rhs - self._Ksol)
            except RuntimeError:  # singular KKT matrix: the guessed set is not a solution
                return None
            if not np.all(np.isfinite(sol)):
                return None
            xs, ys = sol[:n], sol[n:]
            _csc_matvec(self._A_indptr, self._A_indices, A_data, xs, Ax)
            Axs = Ax
            viol_up = has_up & ~at_up & (Axs > u + tol * np.maximum(1.0, np.abs(u)))
            viol_lo = has_lo & ~at_lo & (Axs < l - tol * np.maximum(1.0, np.abs(l)))
            wrong_up = at_up & (ys < -tol)
            wrong_lo = at_lo & (ys > tol)
            if not (viol_up.any() or viol_lo.any() or wrong_up.any() or wrong_lo.any()):
                ys[~active] = 0.0
                return xs.copy(), ys.copy()
            at_up = (at_up & ~wrong_up) | viol_up
            at_lo = (at_lo & ~wrong_lo) | viol_lo
        return None
