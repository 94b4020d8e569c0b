"""RTIController: one QP per control tick, in the two phases of Diehl's real-time iteration.

* :meth:`RTIController.prepare` (before the measurement arrives): shift the previous primal and
  dual solution by one node, place the window at the new tick, linearize around the shifted
  plan and push the new values into OSQP (which refactorizes here).
* :meth:`RTIController.feedback` (when ``x`` is measured): write the state into the bounds of the
  first node, solve the prepared QP warm-started from the shifted dual, and return the first
  input at once.
* :meth:`RTIController.step` does both.

OSQP ``setup`` runs once, in :meth:`RTIController.reset`. A failed or inaccurate QP never
raises: the controller keeps the shifted previous plan (a safe, dynamically consistent input),
sets :attr:`status` and counts the failure. ``sqp_iterations > 1`` re-linearizes and solves
again within the feedback phase (converging towards the SQP solution; the lag of one
iteration per tick is measured by the tests).
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._validate import as_vector, boolean, integer, is_real, one_of, optional_integer, optional_real, real
from ..errors import SettingsError, UsageError
from ..qp.backend import QPBackend, QPStatus
from ..qp.settings import OSQPSettings
from ..qp import kernels as K
from ..transcription.problems import BaselineMPCProblem, FeedforwardProblem, TubeMPCProblem
from ..transcription.transcribe import Transcription, transcribe
from .gate import all_finite, max_abs
from .qp_iteration import QPIteration

__all__ = ["RTISettings", "RTIStatus", "RTILog", "RTIController"]


class RTIStatus(enum.IntEnum):
    """Status of a tick; the integer value is what every log stores (``RTIStatus(code)`` decodes it)."""

    NO_QP = -1
    OK = 0
    INACCURATE = 1
    FAILED = 2
    NOT_STARTED = 3
    BAD_STATE = 4
    BAD_TIME = 5

    @property
    def message(self) -> str:
        return _STATUS_MESSAGES[self]

    @property
    def ok(self) -> bool:
        return self is RTIStatus.OK


_STATUS_MESSAGES = {
    RTIStatus.NO_QP: "no QP ran at this tick (the MPC was off)",
    RTIStatus.OK: "QP solved",
    RTIStatus.INACCURATE: "QP solved to reduced accuracy; its step was applied",
    RTIStatus.FAILED: "QP failed; the shifted previous plan is applied",
    RTIStatus.NOT_STARTED: "reset() has not been called",
    RTIStatus.BAD_STATE: "the measured state was not finite: nothing was solved; the shifted previous plan is applied",
    RTIStatus.BAD_TIME: "the time was behind the plan, not finite or past a shrinking horizon: the current plan's "
                        "first input is applied",
}


@dataclass(frozen=True, slots=True, kw_only=True)
class RTISettings:
    """Settings of :class:`RTIController`.

    Attributes
    ----------
    sqp_iterations : int
        SQP iterations per tick (1: the real-time iteration).
    osqp : OSQPSettings
    reg : float
        Proximal term ``reg |dx|^2 / 2`` on the scaled Hessian. Default 0: a proximal term leaves the
        SQP fixed points unchanged but biases every single step towards ``dx = 0``, so one RTI step
        on a linear-quadratic P2 is not its solution and the literal P3's ``alpha`` drifts from
        ``alpha_min`` (decision T5). Every shipped problem is strictly convex on the null space
        of its equality rows, so ``reg = 0`` is well-posed; OSQP's own ``sigma`` regularizes its
        ADMM steps without moving the converged solution.
    exact_kkt : bool
        Refine each QP solution by an exact KKT solve on the active set that the ADMM iterate
        identifies, with primal-dual corrections of that set (:meth:`QPIteration.solve_exact`):
        the RTI step is then the exact solution of the linearized QP, not an ADMM iterate within
        ``osqp.eps_abs`` (whose error concentrates where the cost is flat: the literal P3's
        ``alpha``, weighted ``gamma_obj h``, stays 0.02-0.06 away from ``alpha_min`` at ``eps
        1e-4``; T5). If the active set does not check out, the ADMM step is kept. The
        refinement factorizes a sparse KKT matrix per solve (it allocates temporaries, freed at
        once) and is not counted in ``time_budget``; :meth:`realtime` turns it off.
    accept_inaccurate : bool
        Apply the step of a QP solved to reduced accuracy (else fall back as for a failure).
    jacobian : {"exact", "frozen"}
        ``"exact"``: push the exact constraint Jacobian every tick (the backend refactorizes).
        ``"frozen"``: inexact-Jacobian RTI (Bock, Diehl, Wirsching et al.): the backend keeps a
        reference matrix and its factorization; the exact Jacobian enters through the gradient
        correction ``(A - A_ref)^T y`` so the fixed point stays exact. The matrix is refreshed
        when it drifts by more than ``refresh_tol`` (relative) or ``P`` changes.
    refresh_tol : float
        Drift that triggers a matrix refresh in ``"frozen"`` mode.
    presolve : bool
        In ``prepare``, also solve the QP for the *predicted* state (the shifted plan's first
        node), so that ``feedback`` starts from that solution and needs few iterations.
    feedback_max_iter : int, optional
        Iteration cap of the QP solve in ``feedback`` (a capped iterate is applied with status
        ``INACCURATE``); ``None``: the backend's ``max_iter``.
    hessian : {"exact", "frozen"}
        With ``jacobian="frozen"`` only. ``"exact"``: a change of the Gauss-Newton Hessian ``P``
        refreshes the backend's matrices (a refactorization). ``"frozen"``: the backend keeps its
        ``P`` until the next matrix refresh (the gradient stays exact, so the RTI fixed point is
        unchanged; only the contraction rate is). With ``refresh_tol`` large, ``refresh_every = 0``
        and ``osqp.adaptive_rho = False`` the backend then never refactorizes in the loop.
    refresh_every : int
        In ``"frozen"`` mode, also refresh the matrices every so many ticks (``0``: only on drift).
        A refresh costs one KKT refactorization (0.6-0.9 ms for the inertia-wheel P3 at 121
        nodes); with ``time_budget`` set, the feedback of that tick gets fewer iterations.
    time_budget : float, optional
        Compute budget [s, wall clock] of one tick (``prepare`` + ``feedback``); ``None``: no
        budget. The feedback's QP solve is capped at the iterations that fit in the time left,
        ``floor((time_budget - t_prepare - t_feedback_so_far) / t_iter)``, at least
        ``budget_min_iter`` and at most ``feedback_max_iter``. ``t_iter`` is a running average of
        the measured wall time per iteration of this controller's solves (it includes the fixed
        cost of a solve call spread over its iterations, so a short solve over-estimates it: the
        cap errs on the safe side and settles at ``(budget - overhead) / t_iter``). A capped
        iterate is applied with status ``INACCURATE`` and the next tick warm-starts from it
        (real-time iteration with an inexact QP solve).
    budget_min_iter : int
        Fewest feedback iterations under ``time_budget`` (even when the budget is spent).
    presolve_max_iter : int, optional
        Iteration cap of the ``presolve`` solve in ``prepare`` (``None``: the backend's ``max_iter``).
    presolve_correction : bool
        Predict the state (and, for P3, the tube width) of the ``presolve`` as the shifted plan's
        first node *plus the last prediction error* (measured minus predicted, previous tick). An unmodelled
        disturbance makes the plan's prediction miss the measurement by a nearly constant
        amount per tick (the inertia-wheel pendulum's printed torque: ``dq1`` off by 0.0215
        rad/s every tick); the presolve's solution for the uncorrected prediction is then a poor
        start for the measured QP, and a feedback with few iterations diverged. ``False``: the
        plain plan prediction.
    equilibrate : int
        Ruiz equilibration passes computed once at setup and folded into the QP's own variable,
        row and cost scaling (:meth:`QPAssembler.equilibrate`). Pair it with
        ``OSQPSettings(scaling=0)``: OSQP then does not re-run its equilibration at every matrix
        update, which is most of the cost of that update (about 0.75 of 1 ms for the
        inertia-wheel P3 at 121 nodes; the KKT refactorization itself is about 0.2 ms). The
        scaling then stays the one of the first linearization (OSQP's follows the matrix).
    stable_row_types : bool
        Keep the rows whose bound *type* changes from tick to tick (the terminal rows of a
        shrinking horizon: the terminal equality moves one node per tick) in one OSQP constraint
        class, so that a bounds update never refactorizes (``OSQPBackend.set_stable_rows``; OSQP
        refactorizes whenever a row changes between free, inequality and equality). The
        terminal equality then holds to ``eq_band`` (scaled). Backends without the notion ignore it.
    merge_terminal_rows : bool
        Hand the backend the terminal rows as one row (``OSQPBackend.set_exclusive_rows``): the
        shrinking horizon's moving terminal equality then stays one equality row whose
        coefficients move, pushed with the tick's matrix update, so the bounds update no longer
        refactorizes (exact Jacobian: one KKT refactorization per tick instead of two) and the
        inactive (free) terminal rows leave the KKT system. The QP is the same (primal solutions
        equal to 1e-6). Measured with ``equilibrate`` and ``OSQPSettings(scaling=0)`` (the
        preset): identical closed loop, prepare 0.63 -> 0.44 ms p50 (inertia wheel). With OSQP's
        own scaling on, the changed row set changes OSQP's equilibration and the inertia-wheel
        loop tracked worse (3 % at eps 1e-6, 2x with 10 iterations per tick; not investigated
        further): use it with the preset's scaling. Backends without the method ignore it. Not
        combinable with ``stable_row_types``.
    eq_band : float
        Half width of the band that replaces such an equality (scaled units; OSQP calls a row
        an equality below a width of 1e-4, so it must be >= 5e-5).
    max_step : float
        Largest scaled QP step accepted (the QP solves for variables scaled to their typical
        magnitudes, :class:`~rti_tube.transcription.problems.Scaling`: a step is O(1-10) on the
        shipped scenarios, up to 2.5e4 on the paper's badly scaled inertia-wheel tuning);
        a larger one, like a non-finite one, counts as a failed QP whatever the backend's status
        (docs/robustness.md R3). ``inf``: no check.
    reinit_on_failure : bool
        After a failed QP, rebuild the plan by marching the model from the measured state with
        the shifted plan's inputs (a dynamically consistent linearization point, duals reset),
        instead of carrying the failed linearization into the next tick. The input applied at
        the failing tick is the shifted plan's first input either way.
    capacity : int
        Ticks the log holds before it grows.
    rho_from_estimate : bool
        With a fixed ADMM step (``osqp.adaptive_rho=False``), set ``rho`` once, at the controller's
        first :meth:`RTIController.reset`, to OSQP's own estimate for the first QP (the value of its
        adaptive rule, from the ratio of the primal and dual residuals), iterated to a factor 2,
        at most ``osqp.rho`` (:attr:`RTIController.rho`). A fixed ``rho`` far from it makes ADMM crawl: the two-mass P3
        needs ``rho`` about 100 times smaller than the inertia wheel's.
    feedback_budget : float, optional
        Budget [s, wall clock] of the feedback phase alone (from the measurement to the input),
        on top of ``time_budget``: the QP solve is capped at the iterations that fit in both (at
        least ``budget_min_iter``). ``None``: only ``time_budget``.
    iterations_per_factorization : float, optional
        Under ``time_budget``, also cap the feedback's QP iterations so that they cost at most this
        multiple of the tick's KKT refactorization, both measured by the controller (running
        averages of the wall time of a matrix update and of an iteration): ``max(budget_min_iter,
        floor(f t_factorization / t_iteration))``. Every tick pays one refactorization; ADMM
        iterations beyond a few times its cost buy little in a real-time iteration. The cap is
        scale-free: it follows the size of the QP, not the period, so a slow loop (where the
        period's budget never binds) stops there instead of iterating towards ``max_iter``.
        ``None``: no such cap.
    """

    sqp_iterations: int = 1
    osqp: OSQPSettings = field(default_factory=OSQPSettings)
    reg: float = 0.0
    exact_kkt: bool = True
    accept_inaccurate: bool = True
    jacobian: Literal["exact", "frozen"] = "exact"
    refresh_tol: float = 0.05
    presolve: bool = False
    feedback_max_iter: int | None = None
    hessian: Literal["exact", "frozen"] = "exact"
    refresh_every: int = 0
    time_budget: float | None = None
    budget_min_iter: int = 1
    presolve_max_iter: int | None = None
    presolve_correction: bool = False
    equilibrate: int = 0
    stable_row_types: bool = False
    eq_band: float = 1e-4
    merge_terminal_rows: bool = False
    max_step: float = 1e6
    reinit_on_failure: bool = True
    capacity: int = 4096
    rho_from_estimate: bool = False
    feedback_budget: float | None = None
    iterations_per_factorization: float | None = None

    @classmethod
    def realtime(cls, period: float, *, tick_share: float = 0.6, feedback_share: float = 0.2, min_iter: int = 3,
                 rho: float = 10.0, alpha: float = 1.0, eps: float = 1e-4, **overrides: object) -> RTISettings:
        """Settings for a fixed-rate loop of ``period`` [s], derived from the period alone (bench/README.md).

        * No OSQP equilibration at every matrix update: ``equilibrate = 10`` Ruiz passes once at
          setup and ``OSQPSettings(scaling=0)`` (OSQP's own passes were most of its matrix update);
          the KKT refactorization of the matrix update is then the only one per tick
          (:attr:`RTILog.factorizations`).
        * The terminal rows merged into one backend row (``merge_terminal_rows``): the shrinking
          horizon's moving terminal equality no longer changes a row's constraint class, which
          refactorized a second time in the bounds update.
        * A fixed ADMM step (``adaptive_rho=False``; the adaptive rule only acts after 25
          iterations, which a capped solve never reaches) at OSQP's own estimate for the first QP
          (``rho_from_estimate``, computed once at setup starting from ``rho``), and no
          over-relaxation (``alpha = 1``: a capped iterate with OSQP's 1.6 diverged where 1.0
          degrades gracefully).
        * A time-budgeted QP solve: ``time_budget = tick_share * period`` for ``prepare +
          feedback`` and ``feedback_budget = feedback_share * period`` for the feedback phase
          alone (the measurement-to-input latency), at least ``min_iter`` iterations; the rest of
          the period is the caller's (Algorithm 1, the loop) and the margin for jitter. In a slow
          loop the budget does not bind and the solve stops at OSQP's tolerance ``eps``
          (``eps_abs = eps_rel``), which the estimated ``rho`` reaches in tens of iterations.

        The exact Jacobian is kept (the frozen Jacobian drifts on the literal P3's tube rows and
        diverged with capped solves, T5), and the exact KKT refinement is off (``exact_kkt=False``:
        a factorization per tick outside the budget; a capped ADMM iterate is inexact anyway).
        Extra keyword arguments override fields.
        """
        period = real(period, "period", lo=0.0, lo_open=True, unit="s")
        tick_share = real(tick_share, "tick_share", lo=0.0, lo_open=True, hi=1.0)
        feedback_share = real(feedback_share, "feedback_share", lo=0.0, lo_open=True, hi=tick_share)
        min_iter = integer(min_iter, "min_iter", lo=1, hi=10**9)
        real(rho, "rho", lo=0.0, lo_open=True)
        real(alpha, "alpha", lo=0.0, lo_open=True, hi=2.0, hi_open=True)
        real(eps, "eps", lo=0.0, lo_open=True, hi=1.0)
        kw: dict[str, object] = dict(equilibrate=10, osqp=OSQPSettings(scaling=0, adaptive_rho=False, rho=rho, alpha=alpha,
                                                                       eps_abs=eps, eps_rel=eps),
                                     time_budget=tick_share * period, feedback_budget=feedback_share * period,
                                     budget_min_iter=min_iter, rho_from_estimate=True, iterations_per_factorization=2.0,
                                     merge_terminal_rows=True, exact_kkt=False)
        kw.update(overrides)
        return cls(**kw)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        integer(self.sqp_iterations, "sqp_iterations", lo=1, hi=100)
        if not isinstance(self.osqp, OSQPSettings):
            raise SettingsError(f"`osqp` must be an OSQPSettings, got {type(self.osqp).__name__}.")
        real(self.reg, "reg", lo=0.0, hi=1e6)
        boolean(self.accept_inaccurate, "accept_inaccurate")
        one_of(self.jacobian, "jacobian", ("exact", "frozen"))
        real(self.refresh_tol, "refresh_tol", lo=0.0)
        boolean(self.presolve, "presolve")
        optional_integer(self.feedback_max_iter, "feedback_max_iter", lo=1, hi=10**9)
        one_of(self.hessian, "hessian", ("exact", "frozen"))
        if self.hessian == "frozen" and self.jacobian != "frozen":
            raise SettingsError("`hessian='frozen'` needs `jacobian='frozen'` (an exact Jacobian refactorizes anyway).")
        integer(self.refresh_every, "refresh_every", lo=0, hi=10**9)
        optional_real(self.time_budget, "time_budget", lo=0.0, lo_open=True, hi=1e6, unit="s")
        integer(self.budget_min_iter, "budget_min_iter", lo=1, hi=10**9)
        optional_integer(self.presolve_max_iter, "presolve_max_iter", lo=1, hi=10**9)
        boolean(self.presolve_correction, "presolve_correction")
        integer(self.equilibrate, "equilibrate", lo=0, hi=100)
        boolean(self.stable_row_types, "stable_row_types")
        real(self.eq_band, "eq_band", lo=5e-5, hi=1e6)
        boolean(self.merge_terminal_rows, "merge_terminal_rows")
        if self.merge_terminal_rows and self.stable_row_types:
            raise SettingsError("`merge_terminal_rows` and `stable_row_types` cannot be combined.")
        if not (is_real(self.max_step) and float(self.max_step) > 0.0):   # inf: no check
            raise SettingsError(f"`max_step` must be > 0 (inf: no check), got {self.max_step!r}.")
        boolean(self.reinit_on_failure, "reinit_on_failure")
        integer(self.capacity, "capacity", lo=1, hi=10**8)
        boolean(self.rho_from_estimate, "rho_from_estimate")
        if self.rho_from_estimate and self.osqp.adaptive_rho:
            raise SettingsError("`rho_from_estimate` fixes rho: it needs `osqp.adaptive_rho=False`.")
        optional_real(self.feedback_budget, "feedback_budget", lo=0.0, lo_open=True, hi=1e6, unit="s")
        optional_real(self.iterations_per_factorization, "iterations_per_factorization", lo=0.0, lo_open=True, hi=1e6)
        if self.iterations_per_factorization is not None and self.time_budget is None:
            raise SettingsError("`iterations_per_factorization` caps the time-budgeted solve: set `time_budget` too.")
        if self.feedback_budget is not None and self.time_budget is None:
            raise SettingsError("`feedback_budget` caps the time-budgeted solve: set `time_budget` too.")


class RTILog:
    """Per-tick records in preallocated arrays (``n`` valid entries)."""

    FIELDS = ("t", "t_prepare", "t_feedback", "qp_iter", "status", "osqp_solve", "osqp_update", "cost", "refreshed",
              "presolve_iter", "rho_updates", "factorizations", "t_factor", "t_solve")
    _INT = ("qp_iter", "status", "refreshed", "presolve_iter", "rho_updates", "factorizations")

    def __init__(self, capacity: int) -> None:
        self.n = 0
        self._alloc(capacity)

    def _alloc(self, cap: int) -> None:
        old = {f: getattr(self, "_" + f, None) for f in self.FIELDS}
        for f in self.FIELDS:
            dtype = np.int64 if f in RTILog._INT else np.float64
            arr = np.zeros(cap, dtype=dtype)
            prev = old[f]
            if prev is not None:
                arr[: self.n] = prev[: self.n]
            setattr(self, "_" + f, arr)

    def record(self, t: float, t_prepare: float, t_feedback: float, qp_iter: int, status: int, osqp_solve: float,
               osqp_update: float, cost: float, refreshed: int, presolve_iter: int, rho_updates: int = 0,
               factorizations: int = 0, t_factor: float = 0.0, t_solve: float = 0.0) -> None:
        """Append one tick. ``factorizations``: KKT factorizations of the tick (matrix pushes, rho updates,
        constraint-class changes; :attr:`OSQPBackend.factorizations`); ``t_factor`` / ``t_solve`` [s]: wall
        time of the backend's matrix updates and solve calls in the tick (``prepare`` and ``feedback``)."""
        if self.n == self._t.shape[0]:
            self._alloc(2 * self.n)
        i = self.n
        self._factorizations[i], self._t_factor[i], self._t_solve[i] = factorizations, t_factor, t_solve
        self._t[i], self._t_prepare[i], self._t_feedback[i] = t, t_prepare, t_feedback
        self._qp_iter[i], self._status[i] = qp_iter, status
        self._osqp_solve[i], self._osqp_update[i], self._cost[i] = osqp_solve, osqp_update, cost
        self._refreshed[i], self._presolve_iter[i] = refreshed, presolve_iter
        self._rho_updates[i] = rho_updates
        self.n += 1

    def clear(self) -> None:
        self.n = 0

    def __getattr__(self, name: str) -> FloatArray:
        if name in RTILog.FIELDS:
            return getattr(self, "_" + name)[: self.n]
        raise AttributeError(name)


class RTIController:
    """Real-time iteration for P2 or P3 (or any transcription with a measured first node).

    Parameters
    ----------
    problem : BaselineMPCProblem or TubeMPCProblem or Transcription
    settings : RTISettings
    backend : QPBackend, optional
        Default OSQP with ``settings.osqp``.
    """

    def __init__(self, problem: BaselineMPCProblem | TubeMPCProblem | Transcription,
                 settings: RTISettings | None = None, *, backend: QPBackend | None = None) -> None:
        if settings is not None and not isinstance(settings, RTISettings):
            raise SettingsError(f"`settings` must be an RTISettings, got {type(settings).__name__}.")
        if not isinstance(problem, (FeedforwardProblem, BaselineMPCProblem, TubeMPCProblem, Transcription)):
            raise SettingsError(f"`problem` must be a BaselineMPCProblem, a TubeMPCProblem or a Transcription, "
                                f"got {type(problem).__name__}.")
        self.settings = settings or RTISettings()
        tr = problem if isinstance(problem, Transcription) else transcribe(problem)
        if tr.kind == "P1":
            raise SettingsError("the RTI controller runs P2 or P3; P1 is solved offline (solve_feedforward).")
        self.tr = tr
        self.engine = QPIteration(tr, backend=backend, osqp=self.settings.osqp, reg=self.settings.reg,
                                  equilibrate=self.settings.equilibrate)
        if self.settings.merge_terminal_rows and tr.N > 1:
            self.engine.backend.set_exclusive_rows(tr.nlp.rows.index("terminal").ravel())
        if self.settings.stable_row_types and tr.mode == "shrinking":
            self.engine.backend.set_stable_rows(tr.nlp.rows.index("terminal").ravel(), self.settings.eq_band)
        nv, nc = tr.nlp.n_var, tr.nlp.n_con
        self._x = np.zeros(nv)        # current plan (solution)
        self._xbar = np.zeros(nv)     # linearization point (shifted plan)
        self._y = np.zeros(nc)        # scaled dual of the current plan
        self._ybar = np.zeros(nc)
        self._x_tmp = np.zeros(nv)
        self._y_tmp = np.zeros(nc)
        self._shift_x = tr.var.shift_map()
        self._shift_y = tr.nlp.rows.shift_map()
        if tr.mode == "receding":
            # the active terminal row stays at the last node: keep its multiplier there
            rt = tr.nlp.rows.index("terminal")
            self._shift_y[rt.ravel()] = rt.ravel()
        self._u_idx = tr.var.at("u", 0)
        self._x0_idx = np.concatenate([tr.var.at("q", 0), tr.var.at("dq", 0)])
        self._x_pred = np.zeros(self._x0_idx.shape[0])
        self._pred_err = np.zeros(self._x0_idx.shape[0])  # last measured - predicted state (presolve_correction)
        self._pred_valid = False
        self._c0_idx = int(tr.var.at("c", 0)[0]) if tr.has_tube_state else -1
        self._refreshed = 0
        self._presolved = False
        self._presolve_iter = 0
        self._rho_updates = 0
        self._since_refresh = 0
        self._init_bound_rows()
        self._t_iter = 1e-4  # running wall time per QP iteration [s] (time_budget); first guess
        self._t_fact = 0.0   # running wall time of a matrix update [s] (iterations_per_factorization)
        self._carry = getattr(tr.problem, "pseudo_acceleration", "reset") == "carry"
        self._u = np.zeros(tr.model.m)
        self._u_view = self._u.view()
        self._u_view.setflags(write=False)
        self.log = RTILog(self.settings.capacity)
        self.status = RTIStatus.NOT_STARTED
        self.failures = 0
        self._k = -1          # window of the current plan
        self._prepared_k = -1  # window the QP is prepared for
        self._t_prepare = 0.0
        self._c0 = 0.0
        self._mark = (0, 0.0, 0.0)
        #: the ADMM step size in use (``osqp.rho``, or OSQP's estimate with ``rho_from_estimate``)
        self.rho = float(self.settings.osqp.rho)
        self._ahead = False   # prepare() ran for the tick after the last feedback (prepared ahead)

    def _init_bound_rows(self) -> None:
        """Rows that bound one variable (a single linear entry ``a x_j``, no kernel): for :meth:`_project_bounds`."""
        nlp = self.tr.nlp
        r, c, v = nlp.con_lin.arrays()
        in_block = np.zeros(nlp.n_con, dtype=bool)
        for b in nlp.con_blocks:
            in_block[b.rows[b.rows >= 0]] = True
        cnt = np.bincount(r, minlength=nlp.n_con)
        ok = (cnt[r] == 1) & ~in_block[r] & (v != 0.0)
        self._bnd_rows = np.ascontiguousarray(r[ok], dtype=np.int64)
        self._bnd_cols = np.ascontiguousarray(c[ok], dtype=np.int64)
        self._bnd_coef = np.ascontiguousarray(v[ok], dtype=np.float64)
        nb = self._bnd_rows.shape[0]
        self._bnd_lo, self._bnd_hi, self._bnd_a, self._bnd_b, self._bnd_x = (np.zeros(nb) for _ in range(5))

    def _project_bounds(self, tol: float | None = None) -> None:
        """Clip the plan to its single-variable bound rows (after every accepted QP step, R3).

        An ADMM iterate satisfies the QP's constraints only approximately; a plan with, say,
        ``alpha < 0`` or a first-node state off the measurement would be handed to the caller
        (Algorithm 1 reads ``alpha`` and ``c`` of the first node). The projection onto these
        rows is what OSQP's own ``z`` iterate does for them; no allocation. With ``tol``, the
        plan is left as it is unless a bound is violated by more than ``tol`` typical magnitudes
        (the scaled units of :class:`~rti_tube.transcription.problems.Scaling`): a solved QP's
        own tolerance is kept, a "solved" plan with ``alpha < 0`` is not.
        """
        nlp = self.tr.nlp
        lo, hi, a, b, xb = self._bnd_lo, self._bnd_hi, self._bnd_a, self._bnd_b, self._bnd_x
        K.take_into(nlp.lo, self._bnd_rows, lo)
        K.take_into(nlp.hi, self._bnd_rows, hi)
        np.divide(lo, self._bnd_coef, out=a)
        np.divide(hi, self._bnd_coef, out=b)
        np.minimum(a, b, out=lo)
        np.maximum(a, b, out=hi)
        K.take_into(self._x, self._bnd_cols, xb)
        if tol is not None:
            np.copyto(a, xb)
        np.clip(xb, lo, hi, out=xb)
        if tol is not None and xb.shape[0]:
            np.subtract(a, xb, out=a)
            np.abs(a, out=a)
            K.take_into(self.engine.asm.D, self._bnd_cols, b)
            np.divide(a, b, out=a)
            if max_abs(a) <= tol:
                return
        self._x[self._bnd_cols] = xb

    # ------------------------------------------------------------- start
    @property
    def h(self) -> float:
        return self.tr.h

    def can_run(self, t: float) -> bool:
        """Whether a window starting at ``t`` has at least 2 nodes (always, for a receding horizon)."""
        if self.tr.mode != "shrinking":
            return True
        return self.tick_index(t) <= self.tr.reference.K - 2

    def tick_index(self, t: float) -> int:
        """Grid index of time ``t`` on the reference grid."""
        return self.tr.reference.index_of(t)

    def reset(self, x0: ArrayLike, t0: float, *, guess: FloatArray | None = None, U: ArrayLike | None = None,
              c0: float | None = None, dtil: ArrayLike | None = None) -> None:
        """(Re)start at state ``x0`` and time ``t0`` from a guess (default: the model marched with ``U``).

        The first call sets OSQP up; later calls (e.g. when Algorithm 1 re-activates the MPC)
        only rewrite values.
        """
        tr = self.tr
        x = tr.model.check_state(x0, "x0")
        k = self.tick_index(t0)
        tr.set_window(k)
        if dtil is not None:
            tr.set_estimate(as_vector(dtil, "dtil", tr.model.n))
        if tr.has_tube_state:
            c = c0 if c0 is not None else tr.design.H_d(x, r=tr.reference_window[0],  # type: ignore[union-attr]
                                                            dtil=dtil)
            self._c0 = max(float(c), 0.0)
            tr.set_tube_width(self._c0)
        tr.set_state(x)
        xg = guess if guess is not None else tr.guess(x, U, c0=self._c0 if tr.has_tube_state else None, dtil=dtil)
        xg = np.asarray(xg, dtype=np.float64)
        if xg.shape != (tr.nlp.n_var,) or not np.all(np.isfinite(xg)):
            raise SettingsError(f"`guess` must be a finite vector of length {tr.nlp.n_var}.")
        tr.reset_pseudo_acceleration()
        np.copyto(self._x, xg)
        np.copyto(self._xbar, xg)
        self._y[:] = 0.0
        self._ybar[:] = 0.0
        first = not self.engine.ready
        self.engine.setup(self._xbar)
        if first and self.settings.rho_from_estimate:
            self._calibrate_rho()
        self._pred_valid = False
        self._k = k
        self._prepared_k = k
        self._ahead = False
        self.status = RTIStatus.OK

    # ------------------------------------------------------------- phases
    def prepare(self, t: float, *, dtil: ArrayLike | None = None) -> None:
        """Preparation phase for the tick at time ``t`` (shift, linearize, update the QP).

        The plan is shifted by one node per tick elapsed since the current plan (a controller
        that skipped ticks, e.g. after a missed deadline, continues from its stale plan).
        """
        if self.status is RTIStatus.NOT_STARTED:
            raise UsageError("call reset() before prepare().")
        t_start = time.perf_counter()
        k = self.tick_index(t)
        jump = k - self._k
        if jump < 0:
            raise UsageError(f"prepare() for tick {k} after a plan for tick {self._k}: time went back; call reset() "
                             "(step() serves such a time with status BAD_TIME instead).")
        np.copyto(self._xbar, self._x)
        np.copyto(self._ybar, self._y)
        for _ in range(min(jump, self.tr.N - 1)):  # one node per elapsed tick (skipped ticks included)
            K.take_into(self._xbar, self._shift_x, self._x_tmp)
            np.copyto(self._xbar, self._x_tmp)
            K.take_into(self._ybar, self._shift_y, self._y_tmp)
            np.copyto(self._ybar, self._y_tmp)
        tr = self.tr
        tr.set_window(k)
        if dtil is not None:
            tr.set_estimate(dtil)
        st = self.settings
        frozen = st.jacobian == "frozen"
        self._since_refresh += 1
        force = frozen and st.refresh_every > 0 and self._since_refresh >= st.refresh_every
        b = self.engine.backend
        tf0 = float(getattr(b, "t_factor", 0.0))
        self._refreshed = int(self.engine.linearize(self._xbar, y_bar=self._ybar if frozen else None,
                                                    refresh_tol=st.refresh_tol,
                                                    freeze_hessian=st.hessian == "frozen", force_refresh=force))
        dtf = float(getattr(b, "t_factor", 0.0)) - tf0
        if self._refreshed and dtf > 0.0 and math.isfinite(dtf):
            # running wall time of one matrix update (the KKT refactorization), for `iterations_per_factorization`
            self._t_fact = dtf if self._t_fact <= 0.0 else self._t_fact + 0.3 * (dtf - self._t_fact)
        if self._refreshed:
            self._since_refresh = 0
        if self._carry:
            tr.carry_pseudo_acceleration(self.engine.asm.g)
        self._presolved = False
        self._presolve_iter = 0
        self._rho_updates = 0
        if st.presolve:
            # solve for the predicted state (the shifted plan's first node): bounds of x_init at 0
            K.take_into(self._xbar, self._x0_idx, self._x_pred)
            if st.presolve_correction and self._pred_valid and jump == 1:
                self._x_pred += self._pred_err
            tr.set_state(self._x_pred)
            if tr.has_tube_state:
                c_pred = float(self._xbar[self._c0_idx])
                if st.presolve_correction and self._pred_valid and jump == 1:
                    c_pred += self._c_err
                tr.set_tube_width(c_pred)
            self.engine.refresh_bounds()
            # every capped solve sets its own cap (a no-op when unchanged: OSQP's update_settings
            # costs ~15 us), so nothing is restored after a solve
            if st.presolve_max_iter is not None:
                self.engine.backend.set_max_iter(st.presolve_max_iter)
            elif st.feedback_max_iter is not None or st.time_budget is not None:
                self.engine.backend.set_max_iter(st.osqp.max_iter)
            t_s = time.perf_counter()
            res = self.engine.solve(self._ybar)
            self._learn_iter_time(time.perf_counter() - t_s, res.iterations)
            self._presolve_iter = res.iterations
            self._rho_updates = res.rho_updates
            self._presolved = res.status is QPStatus.SOLVED or res.status is QPStatus.SOLVED_INACCURATE or (
                st.presolve_max_iter is not None and res.status is QPStatus.MAX_ITER)
        self._prepared_k = k
        self._ahead = k != self._k
        self._t_prepare = time.perf_counter() - t_start

    def feedback(self, x: ArrayLike, t: float, *, c0: float | None = None) -> FloatArray:
        """Feedback phase: embed the measured ``x`` (and tube width ``c0``), solve, return ``u`` (read-only).

        Never raises for a solver failure: :attr:`status` tells, and the shifted plan is used.
        """
        t_start = time.perf_counter()
        k = self.tick_index(t)
        if k != self._prepared_k:
            raise UsageError(f"feedback() at tick {k} but the QP is prepared for tick {self._prepared_k}.")
        xv = self._check_x(x)
        if not all_finite(np.ascontiguousarray(xv)):
            return self._keep_shifted_plan(k, t, t_start, RTIStatus.BAD_STATE)
        if self.settings.presolve:
            # prediction error of the plan: measured state minus the shifted plan's first node
            K.take_into(self._xbar, self._x0_idx, self._pred_err)
            np.subtract(xv, self._pred_err, out=self._pred_err)
            self._pred_valid = k == self._k + 1
        tr = self.tr
        tr.set_state(xv)
        if tr.has_tube_state:   # the sampled tube (F3) has no width variable: c0 is ignored
            if c0 is not None:
                self._c0 = float(c0)
            tr.set_tube_width(self._c0)
            if self.settings.presolve:
                self._c_err = self._c0 - float(self._xbar[self._c0_idx])
        eng = self.engine
        eng.refresh_bounds()
        qp_iter = 0
        solve_t = upd_t = 0.0
        status = RTIStatus.OK
        st = self.settings
        budget = st.time_budget
        capped = st.feedback_max_iter is not None or budget is not None
        if st.feedback_max_iter is not None and budget is None:
            eng.backend.set_max_iter(st.feedback_max_iter)
        elif not capped and st.presolve_max_iter is not None:
            eng.backend.set_max_iter(st.osqp.max_iter)  # after a capped presolve
        for j in range(st.sqp_iterations):
            if j > 0:
                np.copyto(self._xbar, self._x)
                np.copyto(self._ybar, self._y)
                eng.linearize(self._xbar)
            if budget is not None:
                el = time.perf_counter() - t_start
                left = budget - self._t_prepare - el
                if st.feedback_budget is not None:
                    left = min(left, st.feedback_budget - el)
                cap = max(st.budget_min_iter, int(left / self._t_iter)) if left > 0.0 else st.budget_min_iter
                if st.feedback_max_iter is not None:
                    cap = min(cap, st.feedback_max_iter)
                if st.iterations_per_factorization is not None and self._t_fact > 0.0:
                    cap = min(cap, max(st.budget_min_iter,
                                       int(st.iterations_per_factorization * self._t_fact / self._t_iter)))
                eng.backend.set_max_iter(cap)
            # after a presolve the backend continues from that solution (its own warm start)
            t_s = time.perf_counter()
            y_warm = None if (j == 0 and self._presolved) else self._ybar
            res = eng.solve_exact(y_warm)[0] if st.exact_kkt else eng.solve(y_warm)
            if budget is not None:
                self._learn_iter_time(time.perf_counter() - t_s, res.iterations)
            qp_iter += res.iterations
            self._rho_updates += res.rho_updates
            solve_t += res.solve_time
            upd_t += res.update_time
            good = res.status is QPStatus.SOLVED or (st.accept_inaccurate and (
                res.status is QPStatus.SOLVED_INACCURATE or (capped and res.status is QPStatus.MAX_ITER)))
            if good:
                np.add(self._xbar, eng.dx, out=self._x)
                # a "solution" that is not finite, or a step of more than `max_step` typical magnitudes
                # of the scaled variables, is a failure, whatever the backend says (R3)
                good = all_finite(self._x) and all_finite(res.y) and max_abs(res.x) <= st.max_step
            if good:
                np.copyto(self._y, res.y)
                # every iterate used satisfies its simple bounds (alpha >= alpha_min, c >= 0, the
                # measured first node): an inexact one is projected; a "solved" one when it violates
                # them by more than 1e-3 typical magnitudes (beyond any solver tolerance) (R3)
                if res.status is not QPStatus.SOLVED:
                    status = RTIStatus.INACCURATE
                    self._project_bounds()
                else:
                    self._project_bounds(tol=1e-3)
            else:
                np.copyto(self._x, self._xbar)
                np.copyto(self._y, self._ybar)
                status = RTIStatus.FAILED
                self.failures += 1
                if st.reinit_on_failure:
                    self._reinitialize(xv)
                break
        self._k = k
        self.status = status
        K.take_into(self._x, self._u_idx, self._u)
        t_fb = time.perf_counter() - t_start
        self.log.record(t, self._t_prepare, t_fb, qp_iter, int(status), solve_t, upd_t,
                        eng.asm.cost(), self._refreshed, self._presolve_iter, self._rho_updates, *self._since_mark())
        self._refreshed = 0
        self._presolved = False
        self._presolve_iter = 0
        self._rho_updates = 0
        self._ahead = False
        return self._u_view

    def _calibrate_rho(self) -> None:
        """Fix the ADMM step size at OSQP's own estimate for this QP (``rho_from_estimate``; setup only).

        Solves the first QP (at the guess) up to ``osqp.max_iter`` iterations and replaces ``rho`` by
        the estimate OSQP computes from the ratio of its primal and dual residuals (the value its
        adaptive rule would move to), until the estimate agrees with ``rho`` within a factor 2
        (at most 6 rounds; each is one refactorization). ``osqp.rho`` is an upper bound: the
        estimate only lowers it (a QP that the guess already solves has vanishing residuals and
        an estimate without meaning, typically huge). The result of these solves is discarded.
        """
        b = self.engine.backend
        set_rho = getattr(b, "set_rho", None)
        if set_rho is None:
            return
        rho = top = float(self.settings.osqp.rho)
        b.set_max_iter(self.settings.osqp.max_iter)
        for _ in range(6):
            self.engine.solve(self._ybar)
            est = float(getattr(getattr(b, "last_info", None), "rho_estimate", math.nan))
            if not (math.isfinite(est) and est > 0.0):
                break
            est = min(max(est, 1e-6), top)
            if 0.5 <= est / rho <= 2.0:
                break
            rho = est
            set_rho(rho)
        self.rho = rho

    def _since_mark(self) -> tuple[int, float, float]:
        """Backend factorizations and wall times [s] (matrix updates, solves) since the last record; moves the mark."""
        b = self.engine.backend
        now = (int(getattr(b, "factorizations", 0)), float(getattr(b, "t_factor", 0.0)), float(getattr(b, "t_solve", 0.0)))
        m = self._mark
        self._mark = now
        return now[0] - m[0], now[1] - m[1], now[2] - m[2]

    def _learn_iter_time(self, wall: float, iterations: int) -> None:
        """Running average of the wall time per QP iteration (the ``time_budget`` cap)."""
        if iterations > 0 and math.isfinite(wall) and wall > 0.0:
            self._t_iter += 0.3 * (wall / iterations - self._t_iter)

    @property
    def iteration_time(self) -> float:
        """The running estimate of the wall time of one QP iteration [s] used by ``time_budget``."""
        return self._t_iter

    def _reinitialize(self, x: FloatArray) -> None:
        """Replace the plan by the model marched from ``x`` with the plan's inputs (after a failure)."""
        tr = self.tr
        U = tr.node_values(self._xbar, "u").copy()
        dtil = tr.aux_block.zdata[0, tr.model.layout.dtil].copy() if tr.kind == "P3" else None
        try:
            guess = tr.guess(x, U, c0=self._c0 if tr.has_tube_state else None, dtil=dtil)
        except Exception:  # noqa: BLE001 - a diverging march keeps the shifted plan
            return
        if np.all(np.isfinite(guess)):
            np.copyto(self._x, guess)
            self._y[:] = 0.0

    def step(self, x: ArrayLike, t: float, *, c0: float | None = None, dtil: ArrayLike | None = None) -> FloatArray:
        """``prepare(t)`` then ``feedback(x, t)``; the first call after ``reset`` skips the shift.

        Never raises for a fault of the data or of the solver (docs/robustness.md R2, R3); the
        time contract, with ``k`` the grid index nearest to ``t`` (``t`` off the grid is snapped):

        * ``k`` after the plan's tick: the plan is shifted by the ticks elapsed (skipped ticks
          included), then solved;
        * ``k`` equal to it: the same tick is solved again with the new measurement;
        * ``k`` before it, ``t`` not finite, or ``k`` past the last tick a shrinking horizon can
          run: nothing is prepared or solved, :attr:`status` is ``BAD_TIME`` and the current
          plan's first input is returned;
        * a state that is not finite: ``BAD_STATE``, the shifted plan's input;
        * an exception inside the phases (a backend or kernel that raises): ``FAILED``, the
          shifted plan's input, and the next tick prepares afresh.

        Raises
        ------
        UsageError
            Before :meth:`reset`, or for a state of the wrong length or a non-numeric ``t``.
        """
        if self.status is RTIStatus.NOT_STARTED:
            raise UsageError("call reset() before step().")
        xv = self._check_x(x)
        if not is_real(t):
            raise UsageError(f"`t` must be a real number [s], got {t!r}.")
        tf = float(t)
        r = (tf - self.tr.reference.t0) / self.tr.h if math.isfinite(tf) else math.nan
        if not (math.isfinite(r) and abs(r) < 1e15):
            return self._stale(tf)
        k = int(round(r))
        if k < self._k or not self.can_run(tf):
            return self._stale(tf)
        t_start = time.perf_counter()
        try:
            if self._prepared_k != k:
                self.prepare(tf, dtil=dtil)
            elif not self._ahead:
                self._t_prepare = 0.0   # the same tick again: nothing prepared for it
            return self.feedback(xv, tf, c0=c0)
        except UsageError:
            raise
        except Exception:  # noqa: BLE001 - R3: a raising backend or kernel is a failed tick, not a crash
            self.failures += 1
            self._prepared_k = -1   # the next tick prepares (and linearizes) afresh
            return self._keep_shifted_plan(k, tf, t_start, RTIStatus.FAILED)

    def _check_x(self, x: ArrayLike) -> FloatArray:
        """``x`` as a float vector of length 2n (a wrong length or type is a :class:`UsageError`)."""
        try:
            xv = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise UsageError(f"`x` must be a numeric state vector, got {x!r}.") from None
        if xv.shape != (2 * self.tr.model.n,):
            raise UsageError(f"`x` must be a state of length {2 * self.tr.model.n}, got shape {xv.shape}.")
        return xv

    def _keep_shifted_plan(self, k: int, t: float, t_start: float, status: RTIStatus) -> FloatArray:
        """Apply the shifted plan (``_xbar``, when finite) at tick ``k`` without a solve; record the tick."""
        if all_finite(self._xbar):
            np.copyto(self._x, self._xbar)
            np.copyto(self._y, self._ybar)
        self._k = max(k, self._k)
        self.status = status
        K.take_into(self._x, self._u_idx, self._u)
        self.log.record(t, self._t_prepare, time.perf_counter() - t_start, 0, int(status), 0.0, 0.0, math.nan,
                        self._refreshed, self._presolve_iter, self._rho_updates, *self._since_mark())
        self._refreshed = 0
        self._presolved = False
        self._presolve_iter = 0
        self._rho_updates = 0
        return self._u_view

    def _stale(self, t: float) -> FloatArray:
        """A time the plan cannot serve: keep everything, return the current plan's first input (``BAD_TIME``)."""
        self.status = RTIStatus.BAD_TIME
        self.log.record(t, 0.0, 0.0, 0, int(RTIStatus.BAD_TIME), 0.0, 0.0, math.nan, 0, 0, 0, *self._since_mark())
        return self._u_view

    # ------------------------------------------------------------- reading
    @property
    def u(self) -> FloatArray:
        """First input of the current plan (read-only view)."""
        return self._u_view

    @property
    def plan(self) -> FloatArray:
        """The current plan (primal solution), a read-only view."""
        v = self._x.view()
        v.setflags(write=False)
        return v

    def first(self, kind: str) -> FloatArray:
        """Values of a variable kind at the first node of the plan (allocates a small array)."""
        return self._x[self.tr.var.at(kind, 0)].copy()

    @property
    def tick(self) -> int:
        """Grid index of the current plan's first node."""
        return self._k
