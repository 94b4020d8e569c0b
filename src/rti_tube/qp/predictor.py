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
QP, :class:`~rti_tube.qp.assembly.QPAssembler`). The factorization is a sparse LU of the
regularized matrix with two steps of iterative refinement against ``delta = 0``; it costs
milliseconds on a 121-node horizon, so it is computed when the held matrices or the active set
change and the time allows it, not per tick (:class:`~rti_tube.control.rti.RTIController`, decision
T8 in docs/decisions.md). A gain of other matrices or another active set is *stale*; the controller
then solves the feedback QP as without the predictor.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sps
import scipy.sparse.linalg as spla
from numba import njit

from .._typing import FloatArray, IntArray

__all__ = ["TangentialPredictor"]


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
        Regularization of the KKT matrix's dual block (relative to the largest entry of ``P``).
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

    def observe(self, l: FloatArray, u: FloatArray, y: FloatArray, big: float, version: int) -> bool:
        """Record the active set of the QP with bounds ``(l, u)`` and dual ``y`` (:attr:`observed`, one
        compiled pass, no allocation) and return whether the gain was computed for it and for the
        matrix ``version``. Active: the equality rows (``l == u``, finite) and the rows whose dual is
        not zero on a finite bound (OSQP's dual is exactly zero on a row strictly inside its bounds)."""
        ref = self.active if self.active is not None else self._none
        same = bool(_active_rows_into(l, u, y, big, ref, self.observed))
        return same and self.active is not None and self.version == version

    def compute(self, P_data: FloatArray, A_data: FloatArray, active: np.ndarray, version: int) -> bool:
        """The gain for the matrices ``(P_data, A_data)`` on the pattern and the active rows ``active``
        (e.g. :attr:`observed`).

        Returns False (the gain left as it was, :attr:`active` None) when a row of :attr:`rows` is not
        active or the KKT matrix cannot be factorized.
        """
        t0 = time.perf_counter()
        self.computations += 1
        S = np.flatnonzero(active)
        pos = np.full(self.m, -1, dtype=np.int64)
        pos[S] = np.arange(S.shape[0])
        sr = pos[self.rows]
        if np.any(sr < 0) or not (np.all(np.isfinite(P_data)) and np.all(np.isfinite(A_data))):
            self.active = None
            return False
        Pu = sps.csc_matrix((P_data, self._P.indices, self._P.indptr), shape=self._P.shape)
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
            self.active = None
            return False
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
        if not np.all(np.isfinite(G)):
            self.active = None
            return False
        self.G[:] = G
        self.active = active.copy()
        self.version = int(version)
        self.residual = worst
        self.t_compute = time.perf_counter() - t0
        return True
