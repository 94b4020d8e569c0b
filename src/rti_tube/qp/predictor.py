"""TangentialPredictor: the first input of a QP's solution to first order in its measured initial state.

The real-time iteration's feedback phase embeds the measured state ``x`` into a QP prepared before
the sample arrived (Diehl's initial-value embedding). Where that QP was already solved for a
prediction ``x_p`` of the sample (:class:`~rti_tube.control.rti_settings.PresolveSettings`), its
solution moves with the initial state along the *tangent* of the solution map: on a fixed active
set the QP is a linear KKT system in which the initial state enters only as the right-hand side of
its equality rows, so::

    u_0(x) = u_0(x_p) + G (x - x_p),        G = d u_0 / d x_init

exactly while the active set does not change (the QP's solution is piecewise affine in ``x``).
``G`` is one adjoint solve per input component with the KKT matrix of the held QP::

    [ P        A_S^T ] [w]   [e_u]
    [ A_S   -delta I ] [v] = [ 0 ]         G[i, j] = D_u[i] v[s_j] E[r_j]

(``S`` the equality rows and the active inequality rows, ``r_j`` the initial-state row of state
component ``j`` at position ``s_j`` in ``S``, ``D`` and ``E`` the variable and row scalings of the
QP, :class:`~rti_tube.qp.assembly.QPAssembler`). The factorization is an ``L D L^T`` of the
regularized matrix over all rows on a pattern fixed once (:class:`~rti_tube.qp.ldl.QuasiDefiniteLDL`,
decision T9), refined against the unregularized one, with a sparse LU of the active rows' matrix as
the fallback; it costs about a millisecond on a 121-node horizon, so it is computed when the held
matrices or the active set change and the time allows it, not per tick
(:class:`~rti_tube.control.rti.RTIController`, decision T8 in docs/decisions.md). A gain of other
matrices or another active set is *stale*; the controller then holds it or solves the feedback QP.
"""

from __future__ import annotations

import math
import time

import numpy as np
import scipy.sparse as sps
import scipy.sparse.linalg as spla
from numba import njit

from .._typing import FloatArray, IntArray
from .ldl import QuasiDefiniteLDL, positions, symmetric_matvec

__all__ = ["TangentialPredictor"]

#: the adjoint solves' residual (unit right-hand side) that ends the refinement, and the largest accepted
_REFINED = 1e-12
_ACCEPTED = 1e-9


@njit(cache=True, nogil=True)
def _kkt_values(vals, P_data, posP, posPd, sigma, A_data, posA, rowA, posD, active, delta):  # pragma: no cover - numba
    """The upper triangle of ``[[P + sigma I, A_S^T], [A_S, -delta I]]`` on the fixed pattern of all rows: an
    inactive row keeps its place with zero coefficients and the diagonal ``-1`` (decoupled, dual zero)."""
    for p in range(vals.shape[0]):
        vals[p] = 0.0
    for p in range(posP.shape[0]):
        vals[posP[p]] = P_data[p]
    for j in range(posPd.shape[0]):
        vals[posPd[j]] += sigma
    for p in range(posA.shape[0]):
        vals[posA[p]] = A_data[p] if active[rowA[p]] else 0.0
    for i in range(posD.shape[0]):
        vals[posD[i]] = -delta if active[i] else -1.0


@njit(cache=True, nogil=True)
def _active_rows_into(l, u, y, big, ref, out):  # pragma: no cover - numba
    """``out``: the equality rows (``l == u``, finite) and the rows whose dual is not zero on a finite bound
    (OSQP's dual is exactly zero on a row strictly inside its bounds). Returns whether ``out == ref``."""
    same = True
    for i in range(l.shape[0]):
        a = (l[i] == u[i] and abs(l[i]) < big) or (y[i] > 0.0 and u[i] < big) or (y[i] < 0.0 and l[i] > -big)
        out[i] = a
        if a != ref[i]:
            same = False
    return same


class TangentialPredictor:
    """The gain ``G = d u_0 / d b`` of a QP's first input to the right-hand sides ``b`` of chosen equality rows.

    Parameters
    ----------
    P : scipy.sparse.csc_matrix
        Pattern of the QP's Hessian (upper triangle, as OSQP takes it); values come with :meth:`compute`.
    A : scipy.sparse.csc_matrix
        Pattern of the QP's constraint matrix.
    u_cols : array of int
        QP variables whose sensitivity is wanted (the first input's components).
    rows : array of int
        Equality rows whose right-hand side the feedback changes (the initial state, the tube width).
    u_scale, row_scale : array of float
        ``D[u_cols]`` and ``E[rows]``: the physical input is ``D z`` and the physical bound of row ``r``
        enters the QP as ``E_r`` times it, so ``G`` maps physical state changes to physical inputs.
    delta : float
        Regularization of the dual block of the sparse LU's KKT matrix (the fallback), relative to the
        largest entry of ``P``. The ``L D L^T`` regularizes both blocks by ``1e-8`` (else ``1e-6``) of it
        and refines that away (T9).
    """

    def __init__(self, P: sps.csc_matrix, A: sps.csc_matrix, u_cols: IntArray, rows: IntArray,
                 u_scale: FloatArray, row_scale: FloatArray, *, delta: float = 1e-10) -> None:
        self._P = sps.csc_matrix(P, copy=True)
        self._A = sps.csc_matrix(A, copy=True)
        self.n = int(P.shape[0])
        self.m = int(A.shape[0])
        self.u_cols = np.asarray(u_cols, dtype=np.int64).copy()
        self.rows = np.asarray(rows, dtype=np.int64).copy()
        self.u_scale = np.asarray(u_scale, dtype=np.float64).copy()
        self.row_scale = np.asarray(row_scale, dtype=np.float64).copy()
        self.delta = float(delta)
        #: ``d u_0 / d (x_init, ...)``: shape ``(len(u_cols), len(rows))``
        self.G = np.zeros((self.u_cols.shape[0], self.rows.shape[0]))
        #: the active set the gain was computed on (a boolean mask over the rows); None: no gain yet
        self.active: np.ndarray | None = None
        #: the active set of the last :meth:`observe`
        self.observed = np.zeros(self.m, dtype=np.bool_)
        self._none = np.zeros(self.m, dtype=np.bool_)
        #: the matrix version the gain was computed for (the caller's counter)
        self.version = -1
        #: wall time of the last :meth:`compute` [s]
        self.t_compute = 0.0
        #: :meth:`compute` calls
        self.computations = 0
        #: largest relative residual of the refined adjoint solves (a check of the factorization)
        self.residual = 0.0
        #: the factorization of the last :meth:`compute`: ``"ldl"`` (the fixed-pattern LDL^T) or ``"lu"``
        self.method = ""
        #: wall time [s] of a usual :meth:`compute` (the last one by the first-choice factorization, after the
        #: one that built its pattern): what a caller on a deadline should expect
        self.t_expected = 0.0
        self._ldl: QuasiDefiniteLDL | None = None
        self._ldl_failed = False

    def observe(self, l: FloatArray, u: FloatArray, y: FloatArray, big: float, version: int) -> bool:
        """Record the active set of the QP with bounds ``(l, u)`` and dual ``y`` (:attr:`observed`, one
        compiled pass, no allocation) and return whether the gain was computed for it and for the
        matrix ``version``. Active: the equality rows (``l == u``, finite) and the rows whose dual is
        not zero on a finite bound (OSQP's dual is exactly zero on a row strictly inside its bounds)."""
        ref = self.active if self.active is not None else self._none
        same = bool(_active_rows_into(l, u, y, big, ref, self.observed))
        return same and self.active is not None and self.version == version

    def compute(self, P_data: FloatArray, A_data: FloatArray, active: np.ndarray, version: int, *,
                lu_fallback: bool = True) -> bool:
        """The gain for the matrices ``(P_data, A_data)`` on the pattern and the active rows ``active``
        (e.g. :attr:`observed`).

        Factorizes the regularized KKT matrix with :class:`~rti_tube.qp.ldl.QuasiDefiniteLDL` on the
        pattern of all rows (its ordering and elimination tree computed at the first call) and refines
        each adjoint solve against the unregularized matrix (to a residual of ``1e-12``, or until it
        stalls); where that factorization fails or the refined residual stays above ``1e-9``, a sparse LU of the active rows' matrix (the first
        implementation) computes it, unless ``lu_fallback`` is off (a caller on a deadline: the LU
        costs about ten times more). Returns False (the gain left as it was, :attr:`active` None)
        when a row of :attr:`rows` is not active or no factorization gives it.
        """
        t0 = time.perf_counter()
        self.computations += 1
        if not active[self.rows].all() or not (np.all(np.isfinite(P_data)) and np.all(np.isfinite(A_data))):
            self.active = None
            return False
        t1 = time.perf_counter()
        built = self._ldl is not None
        G = self._compute_ldl(P_data, A_data, active) if not self._ldl_failed else None
        if not built and not self._ldl_failed:
            # the call that built the pattern is not a usual one: time a usual one now (success or not)
            t1 = time.perf_counter()
            G = self._compute_ldl(P_data, A_data, active)
        self.t_expected = time.perf_counter() - t1   # what a retry would cost (a failed one included)
        self.method = "ldl" if G is not None else ""
        if G is None and lu_fallback:
            G = self._compute_lu(P_data, A_data, active)
            self.method = "lu" if G is not None else ""
            if self._ldl_failed:
                self.t_expected = time.perf_counter() - t1
        if G is None or not np.all(np.isfinite(G)):
            self.active = None
            self.method = ""
            self.t_compute = time.perf_counter() - t0
            return False
        self.G[:] = G
        self.active = active.copy()
        self.version = int(version)
        self.t_compute = time.perf_counter() - t0
        return True

    def _build_ldl(self) -> QuasiDefiniteLDL:
        """The fixed pattern of the KKT matrix over all rows and where each value goes (once)."""
        n, m = self.n, self.m
        N = n + m
        # the QP's own data orders: P's upper triangle (CSC data order) and A (CSC data order)
        Pc, A = self._P, self._A
        P_col = np.repeat(np.arange(n), np.diff(Pc.indptr))
        upper = Pc.indices <= P_col
        self._P_upper = np.flatnonzero(upper).astype(np.int64)
        P_row, P_col = Pc.indices[upper], P_col[upper]
        A_col = np.repeat(np.arange(n), np.diff(A.indptr))
        diag_n, diag_m = np.arange(n), n + np.arange(m)
        rr = np.r_[P_row, diag_n, A_col, diag_m]
        cc = np.r_[P_col, diag_n, n + A.indices, diag_m]
        ldl = QuasiDefiniteLDL(sps.csc_matrix((np.ones(rr.shape[0]), (rr, cc)), shape=(N, N)))
        U = ldl.upper
        self._posP = positions(U, P_row, P_col)
        self._posPd = positions(U, diag_n, diag_n)
        self._posA = positions(U, A_col, n + A.indices)
        self._rowA = A.indices.astype(np.int64)
        self._posD = positions(U, diag_m, diag_m)
        self._vals = np.zeros(U.nnz)
        self._true = np.zeros(U.nnz)
        self._Up = U.indptr.astype(np.int64)
        self._Ui = U.indices.astype(np.int64)
        self._w = np.zeros(N)
        self._r = np.zeros(N)
        self._d = np.zeros(N)
        self._e = np.zeros(N)
        return ldl

    def _compute_ldl(self, P_data: FloatArray, A_data: FloatArray, active: np.ndarray) -> FloatArray | None:
        if self._ldl is None:
            try:
                self._ldl = self._build_ldl()
            except Exception:  # noqa: BLE001 - the LU path still computes the gain
                self._ldl_failed = True
                return None
        ldl = self._ldl
        n = self.n
        scale = max(float(np.max(np.abs(P_data))) if P_data.size else 1.0, 1.0)
        Pv = P_data[self._P_upper] if self._P_upper.shape[0] != P_data.shape[0] else P_data
        act = np.ascontiguousarray(active, dtype=np.bool_)
        _kkt_values(self._true, Pv, self._posP, self._posPd, 0.0, A_data, self._posA, self._rowA, self._posD, act, 0.0)
        e, w, r, d = self._e, self._w, self._r, self._d
        # the regularization (primal sigma = dual delta, relative to P) is refined away: small enough that a few
        # refinement steps remove it, large enough for the pivots without pivoting (1e-10 failed both examples)
        for reg in (1e-8, 1e-6):
            _kkt_values(self._vals, Pv, self._posP, self._posPd, reg * scale, A_data, self._posA, self._rowA,
                        self._posD, act, reg * scale)
            if not ldl.factor(self._vals) or ldl.positive != n:
                continue     # the inertia of a quasi-definite KKT matrix: n positive pivots
            G = np.zeros_like(self.G)
            worst = 0.0
            for i, c in enumerate(self.u_cols):
                e[:] = 0.0
                e[c] = 1.0
                ldl.solve(e, w)
                res = self._residual(e, w, r)
                for _ in range(10):   # iterative refinement against the unregularized matrix
                    if res <= _REFINED:
                        break
                    ldl.solve(r, d)
                    w += d
                    last, res = res, self._residual(e, w, r)
                    if res > 0.5 * last:
                        break         # stalled (a nearly singular active set): not worth more solves
                worst = max(worst, res)
                G[i] = self.u_scale[i] * w[n + self.rows] * self.row_scale
            if worst <= _ACCEPTED:
                self.residual = worst
                return G
        return None

    def _residual(self, e: FloatArray, w: FloatArray, r: FloatArray) -> float:
        """``r = e - K w`` with the unregularized matrix; its largest entry."""
        symmetric_matvec(self._Up, self._Ui, self._true, w, r)
        np.subtract(e, r, out=r)
        return float(np.max(np.abs(r)))

    def _compute_lu(self, P_data: FloatArray, A_data: FloatArray, active: np.ndarray) -> FloatArray | None:
        S = np.flatnonzero(active)
        pos = np.full(self.m, -1, dtype=np.int64)
        pos[S] = np.arange(S.shape[0])
        sr = pos[self.rows]        # the feedback rows among the active ones (all active: checked by compute)
        Pu = sps.triu(sps.csc_matrix((P_data, self._P.indices, self._P.indptr), shape=self._P.shape), format="csc")
        Pf = (Pu + sps.triu(Pu, 1).T).tocsc()
        As = sps.csc_matrix((A_data, self._A.indices, self._A.indptr), shape=self._A.shape).tocsr()[S].tocsc()
        ns = S.shape[0]
        scale = max(float(np.max(np.abs(P_data))) if P_data.size else 1.0, 1.0)
        dreg = self.delta * scale
        K0 = sps.bmat([[Pf, As.T], [As, sps.csc_matrix((ns, ns))]], format="csc")
        Kd = (K0 - sps.diags(np.r_[np.zeros(self.n), np.full(ns, dreg)])).tocsc()
        try:
            lu = spla.splu(Kd)
        except RuntimeError:   # exactly singular even with the regularization
            return None
        G = np.zeros_like(self.G)
        worst = 0.0
        for i, c in enumerate(self.u_cols):
            e = np.zeros(self.n + ns)
            e[c] = 1.0
            w = lu.solve(e)
            for _ in range(2):   # iterative refinement against the unregularized system
                w += lu.solve(e - K0 @ w)
            worst = max(worst, float(np.max(np.abs(e - K0 @ w))))
            G[i] = self.u_scale[i] * w[self.n + sr] * self.row_scale
        self.residual = worst
        return G if worst <= _ACCEPTED else None   # a nearly singular active set: no gain rather than a wrong one
