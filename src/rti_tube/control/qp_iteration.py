"""One SQP iteration on a transcription: linearize, update the QP in place, solve (shared by SQP and RTI)."""

from __future__ import annotations

import math

import numpy as np

from .._typing import FloatArray
from ..qp.assembly import QPAssembler
from ..qp.backend import QPBackend, QPResult, QPStatus
from ..qp.default_backend import default_backend
from ..qp.refine import ActiveSetRefinement
from ..qp.settings import OSQPSettings
from ..qp import kernels as K
from ..transcription.nlp import INF_THRESHOLD
from ..transcription.transcribe import Transcription

__all__ = ["QPIteration"]


class QPIteration:
    """Owns the assembler and the backend of one transcription; OSQP ``setup`` happens once.

    Parameters
    ----------
    transcription : Transcription
    backend : QPBackend, optional
        Default: :func:`~rti_tube.qp.default_backend.default_backend` (OSQP) with ``osqp`` settings.
    osqp : OSQPSettings, optional
    reg : float
        Proximal regularization of the scaled Hessian (see :class:`QPAssembler`; default 0, T5).
    equilibrate : int
        Ruiz passes folded into the QP scaling once at setup (:meth:`QPAssembler.equilibrate`).
    """

    def __init__(self, transcription: Transcription, *, backend: QPBackend | None = None,
                 osqp: OSQPSettings | None = None, reg: float = 0.0, equilibrate: int = 0) -> None:
        self.tr = transcription
        self.equilibrate = int(equilibrate)
        self.asm = QPAssembler(transcription.nlp, reg=reg)
        # the recovery window's input rows follow the transcription's window (Transcription.set_input_window):
        # off (zero entries) while it is free, on while it bounds the input; synced before each QP is written
        self._window_rows = transcription.input_window_rows()
        self._window_on = False
        self.asm.set_rows_on(self._window_rows, False)
        self.backend: QPBackend = backend if backend is not None else default_backend(osqp)
        nv, nc = transcription.nlp.n_var, transcription.nlp.n_con
        self.dx = np.zeros(nv)
        self.zero = np.zeros(nv)
        self.ready = False
        #: matrix pushes to the backend (setup included): the version of the matrices it holds
        self.refreshes = 0
        #: the Hessian values the backend holds (``asm.A_ref`` is the constraint matrix it holds)
        self.P_held = np.zeros(0)
        self._P_pending = False  # P changed while frozen: push it with the next matrix refresh
        self._refiner: ActiveSetRefinement | None = None  # built at the first solve_exact
        #: :meth:`solve_exact` calls whose refinement was accepted / rejected (the ADMM step kept).
        self.refinements = 0
        self.refinements_rejected = 0

    def setup(self, xbar: FloatArray) -> None:
        """Calibrate the scaling at ``xbar`` and set the backend up (once per controller)."""
        if self.ready:
            self.linearize(xbar)
            return
        self._sync_window()
        self.asm.calibrate(xbar, equilibrate=self.equilibrate)
        a = self.asm
        self.backend.setup(a.P, a.q, a.A, a.l, a.u)
        a.freeze_matrix()
        self.P_held = a.P_data.copy()
        self.ready = True
        self.refreshes = 1

    def linearize(self, xbar: FloatArray, *, y_bar: FloatArray | None = None, refresh_tol: float = 0.0,
                  freeze_hessian: bool = False, force_refresh: bool = False, step: FloatArray | None = None,
                  entry_cap: float = math.inf) -> bool:
        """Rewrite the QP at ``xbar`` and push the new values to the backend.

        With ``y_bar`` given (inexact-Jacobian mode), the backend keeps its constraint matrix
        (and factorization) unless ``P`` changed (and ``freeze_hessian`` is off), the exact
        Jacobian drifted from it by more than ``refresh_tol`` (relative; along ``step`` when given,
        :meth:`QPAssembler.drift_and_adjoint`), its entries by more than ``entry_cap`` or
        ``force_refresh``;
        the gradient is corrected by ``(A - A_ref)^T y_bar``. With ``freeze_hessian`` the
        backend also keeps its ``P`` between refreshes (a Hessian approximation: the gradient
        stays exact, so the fixed point does not move; only the contraction rate does).
        Otherwise the exact matrices are pushed (the backend refactorizes). Returns whether the
        matrices were pushed.
        """
        self._sync_window()
        a = self.asm
        a.linearize(xbar)
        if y_bar is not None:
            if freeze_hessian and a.P_changed:
                self._P_pending = True
            p_blocks = a.P_changed and not freeze_hessian
            if not (force_refresh or p_blocks) and a.drift_and_adjoint(y_bar, step) <= refresh_tol and \
                    a.entry_drift <= entry_cap:
                self._push_vectors(a.q_corrected, a.l, a.u)
                return False
        push_P = a.P_changed or self._P_pending
        # the vectors through the tick's fused push, then the matrices (the refactorization): the same
        # calls reach the solver in the same order as one update(P, A, q, l, u)
        self._push_vectors(a.q, a.l, a.u)
        self.backend.update(Px=a.P_data if push_P else None, Ax=a.A_data)
        self._P_pending = False
        a.freeze_matrix()
        if push_P:
            np.copyto(self.P_held, a.P_data)
        self.refreshes += 1
        return True

    def _sync_window(self) -> None:
        """Switch the recovery window's input rows on or off as the transcription's window says (the matrix
        values; the bounds are the transcription's). A change is pushed to the backend with the matrix it
        holds: one refactorization, at a window's start and end only."""
        on = self.tr.input_window is not None
        if on == self._window_on:
            return
        self._window_on = on
        if self.asm.set_rows_on(self._window_rows, on) and self.ready:
            # the matrix the backend holds with only the switched entries changed (asm.A_ref): the gradient
            # correction of an inexact Jacobian pushed with this tick's vectors stays valid
            self.backend.update(Ax=self.asm.A_ref)
            self.refreshes += 1

    def refresh_bounds(self) -> None:
        """Push bounds after a change of data (measured state, tube width) only."""
        self._sync_window()
        a = self.asm
        a.update_bounds()
        self._push_vectors(None, a.l, a.u)

    def _push_vectors(self, q: FloatArray | None, l: FloatArray, u: FloatArray) -> None:
        """The tick's vector update: one fused call where the backend has it (``update_vectors``)."""
        fused = getattr(self.backend, "update_vectors", None)
        if fused is not None:
            fused(q, l, u)
        elif q is None:
            self.backend.update(l=l, u=u)
        else:
            self.backend.update(q=q, l=l, u=u)

    def warm_start(self, y: FloatArray) -> None:
        """Start the backend's next solve from ``dx = 0`` and the dual ``y`` (what :meth:`solve` does first)."""
        self.backend.warm_start(self.zero, y)

    def solve(self, y_warm: FloatArray | None) -> QPResult:
        """Solve from ``dx = 0`` and the given dual warm start; the unscaled step lands in ``self.dx``."""
        if y_warm is not None:
            self.backend.warm_start(self.zero, y_warm)
        res = self.backend.solve()
        K.scale_into(res.x, self.asm.D, self.dx)
        return res

    def solve_exact(self, y_warm: FloatArray | None, *, tol: float = 1e-9) -> tuple[QPResult, bool]:
        """Solve, then refine the solution by an exact KKT solve on the detected active set.

        The ADMM solution identifies the active set; the equality-constrained QP on that set is
        then solved exactly, *without* the proximal ``reg``, by :class:`ActiveSetRefinement`
        (fixed KKT pattern built at the first call, sparse LU per solve), with primal-dual
        corrections of the set. Returns the result and whether the refinement was accepted
        (active set consistent: inactive rows feasible, multipliers of the right sign);
        otherwise the ADMM step is kept (decision T5).
        """
        res = self.solve(y_warm)
        a = self.asm
        if not res.status.ok and res.status is not QPStatus.SOLVED_INACCURATE:
            return res, False
        if self._refiner is None or self._refiner.tol != tol:
            self._refiner = ActiveSetRefinement(a.P, a.A, tol=tol)
        out = self._refiner.solve(a.P_data, a.A_data, a.q, a.l, a.u, res.x, res.y, diag_shift=-a.reg)
        if out is None:
            self.refinements_rejected += 1
            return res, False
        self.refinements += 1
        np.copyto(res.x, out[0])
        np.copyto(res.y, out[1])
        K.scale_into(res.x, a.D, self.dx)
        return QPResult(QPStatus.SOLVED, res.iterations, res.x, res.y, res.objective, res.solve_time, res.update_time,
                        res.rho_updates), True

    def kkt_residuals(self, y: FloatArray) -> tuple[float, float, float]:
        """Scaled KKT residuals at the current linearization with dual ``y``: stationarity, feasibility,
        complementarity (the step being zero).

        Complementarity is measured on the inequality rows only (``l < u``). An equality row has no
        complementarity condition; its residual is already in the feasibility. Its multiplier times its
        round-off distance to the bound (``|y| 3e4 * 3e-13`` on the inertia wheel's
        generalized-alpha rows) is not a KKT residual, and counting it kept a converged SQP from
        stopping.
        """
        a = self.asm
        stat = a.q + a.A.T @ y
        feas = np.maximum(np.maximum(a.l, -a.u), 0.0)  # the zero step must satisfy l <= 0 <= u
        y_up, y_lo = np.maximum(y, 0.0), np.maximum(-y, 0.0)
        up_inf, lo_inf = a.u >= INF_THRESHOLD, a.l <= -INF_THRESHOLD
        comp = np.maximum(np.where(up_inf, y_up, y_up * np.abs(a.u)), np.where(lo_inf, y_lo, y_lo * np.abs(a.l)))
        comp = np.where(a.l < a.u, comp, 0.0)
        return float(np.max(np.abs(stat))), float(np.max(feas)), float(np.max(comp, initial=0.0))
