"""Settings of the RTI controller, grouped by concern: solver, iteration, presolve, real-time budget, rows.

Each group is a frozen, validated dataclass. A group that only matters in one mode exists only in
that mode: the inexact-Jacobian options live in :class:`FrozenJacobian` (``iteration.frozen_jacobian``,
``None`` for the exact Jacobian), the presolve's in :class:`PresolveSettings` (``presolve``, ``None``:
no presolve), the time budget's in :class:`BudgetSettings` (``budget``, ``None``: no budget) and the
equality band in :class:`StableRows` (``rows.stable_types``). So an option without effect cannot be
set. :meth:`RTISettings.realtime` is the preset for a fixed-rate loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from .._validate import boolean, integer, is_real, one_of, optional_integer, optional_real, real
from ..errors import SettingsError
from ..qp.settings import OSQPSettings

__all__ = ["RTISettings", "SolverSettings", "IterationSettings", "FrozenJacobian", "PresolveSettings",
           "BudgetSettings", "RowSettings", "StableRows"]


def _of(value: object, cls: type, name: str, optional: bool = False) -> None:
    if value is None and optional:
        return
    if not isinstance(value, cls):
        raise SettingsError(f"`{name}` must be a {cls.__name__}{' or None' if optional else ''}, "
                            f"got {type(value).__name__}.")


@dataclass(frozen=True, slots=True, kw_only=True)
class SolverSettings:
    """The QP solve of a tick and what is done with its result.

    Attributes
    ----------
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
        ``alpha``, weighted ``gamma_obj h``; T5). If the active set does not check out, the ADMM
        step is kept. The refinement factorizes a sparse KKT matrix per solve (temporaries, freed
        at once) and is not counted in a time budget; :meth:`RTISettings.realtime` turns it off.
    accept_inaccurate : bool
        Apply the step of a QP solved to reduced accuracy, or stopped by its iteration limit (after
        all ``osqp.max_iter`` iterations, or at the controller's own cap: ``feedback_max_iter``, a time
        budget), once it passes the step checks (``max_step``, finiteness, the projection onto the
        simple bounds); else fall back as for a failure (a solve stopped early by anything else, e.g.
        an injected fault). The iterate of a QP
        stopped by its limit is what a capped RTI solve applies anyway, and it is nearer the QP's
        solution than the shifted plan: on the inertia wheel at a binding output limit, under the
        adversary, the shifted plan of a tick whose QP stopped at 4000 iterations applied +0.2 N m
        where the iterate had -0.12 N m, and the pendulum crossed its limit (docs/decisions.md D6).
    max_step : float
        Largest scaled QP step accepted (the QP solves for variables scaled to their typical
        magnitudes, :class:`~rti_tube.transcription.problems.Scaling`); a larger one, like a
        non-finite one, counts as a failed QP whatever the backend's status (docs/robustness.md
        R3). ``inf``: no check.
    reinit_on_failure : bool
        After a failed QP, rebuild the plan by marching the model from the measured state with
        the shifted plan's inputs (a dynamically consistent linearization point, duals reset),
        instead of carrying the failed linearization into the next tick. The input applied at
        the failing tick is the shifted plan's first input either way.
    rho_from_estimate : bool
        With a fixed ADMM step (``osqp.adaptive_rho=False``), set ``rho`` once, at the controller's
        first :meth:`RTIController.reset`, to OSQP's own estimate for the first QP (the value of its
        adaptive rule, from the ratio of the primal and dual residuals), iterated to a factor 2,
        at most ``osqp.rho`` (:attr:`RTIController.rho`). A fixed ``rho`` far from it makes ADMM
        crawl: the two-mass P3 needs a ``rho`` far smaller than the inertia wheel's.
    """

    osqp: OSQPSettings = field(default_factory=OSQPSettings)
    reg: float = 0.0
    exact_kkt: bool = True
    accept_inaccurate: bool = True
    max_step: float = 1e6
    reinit_on_failure: bool = True
    rho_from_estimate: bool = False

    def __post_init__(self) -> None:
        _of(self.osqp, OSQPSettings, "osqp")
        real(self.reg, "reg", lo=0.0, hi=1e6)
        boolean(self.exact_kkt, "exact_kkt")
        boolean(self.accept_inaccurate, "accept_inaccurate")
        if not (is_real(self.max_step) and float(self.max_step) > 0.0):   # inf: no check
            raise SettingsError(f"`max_step` must be > 0 (inf: no check), got {self.max_step!r}.")
        boolean(self.reinit_on_failure, "reinit_on_failure")
        boolean(self.rho_from_estimate, "rho_from_estimate")
        if self.rho_from_estimate and self.osqp.adaptive_rho:
            raise SettingsError("`rho_from_estimate` fixes rho: it needs `osqp.adaptive_rho=False`.")


def _cap(value: object) -> None:
    """``entry_cap``: a number >= 0; ``inf`` means no cap (NaN is refused)."""
    if not (is_real(value) and float(value) >= 0.0):  # type: ignore[arg-type]
        raise SettingsError(f"`entry_cap` must be a number >= 0 (inf: no cap), got {value!r}.")


@dataclass(frozen=True, slots=True, kw_only=True)
class FrozenJacobian:
    """The inexact-Jacobian RTI (Bock, Diehl, Wirsching et al.): the backend keeps a reference matrix.

    The exact Jacobian enters through the gradient correction ``(A - A_ref)^T y`` so the fixed
    point stays exact; the matrix (and its factorization) is refreshed when it drifts.

    Attributes
    ----------
    refresh_tol : float
        Relative drift of the exact Jacobian from the held one that triggers a refresh, in the
        ``measure``.
    measure : {"entry", "step"}
        How the drift is measured (:meth:`QPAssembler.drift_and_adjoint`). ``"entry"``: the
        largest entry change relative to the largest entry, ``max |A - A_ref| / max |A_ref|``.
        ``"step"``: the error of the held linear model along the last QP step (shifted by one
        node to the new linearization, in the scaled variables ``s``),
        ``max |(A - A_ref) s| / max |A_ref s|``. Entries of variables that the steps do not move
        do not count. Without a usable step (after ``reset``, skipped ticks, a state that was not
        used) the entry drift is compared with ``min(refresh_tol, entry_cap)``; after a failed QP
        step the matrix is refreshed. It reacts one tick after the step's direction changes,
        hence ``entry_cap``.
    entry_cap : float
        With ``measure="step"`` (ignored by ``"entry"``): also refresh when the entry drift exceeds
        it (the safety net for a step whose direction changed; without it the step measure failed
        ticks in peer replays where the entry measure did not, decision T7 in docs/decisions.md).
    refresh_every : int
        Also refresh every so many ticks (``0``: only on drift). A refresh costs one KKT
        refactorization; under a time budget the feedback of that tick gets fewer iterations.
    hessian : {"exact", "frozen"}
        ``"exact"``: a change of the Gauss-Newton Hessian ``P`` refreshes the backend's matrices.
        ``"frozen"``: the backend keeps its ``P`` until the next refresh (the gradient stays exact,
        so the RTI fixed point is unchanged; only the contraction rate is). With ``refresh_tol``
        large, ``refresh_every = 0`` and ``osqp.adaptive_rho = False`` the backend then never
        refactorizes in the loop.
    """

    refresh_tol: float = 0.05
    refresh_every: int = 0
    hessian: Literal["exact", "frozen"] = "exact"
    measure: Literal["entry", "step"] = "entry"
    entry_cap: float = 1.0

    def __post_init__(self) -> None:
        real(self.refresh_tol, "refresh_tol", lo=0.0)
        one_of(self.measure, "measure", ("entry", "step"))
        _cap(self.entry_cap)
        integer(self.refresh_every, "refresh_every", lo=0, hi=10**9)
        one_of(self.hessian, "hessian", ("exact", "frozen"))


@dataclass(frozen=True, slots=True, kw_only=True)
class IterationSettings:
    """How a tick iterates and linearizes.

    Attributes
    ----------
    sqp_iterations : int
        SQP iterations per tick (1: the real-time iteration).
    frozen_jacobian : FrozenJacobian, optional
        The inexact-Jacobian RTI; ``None`` (default): the exact Jacobian is pushed every tick (the
        backend refactorizes).
    feedback_max_iter : int, optional
        Iteration cap of the QP solve in ``feedback`` (a capped iterate is applied with status
        ``INACCURATE``); ``None``: the backend's ``max_iter`` (or the budget's cap).
    """

    sqp_iterations: int = 1
    frozen_jacobian: FrozenJacobian | None = None
    feedback_max_iter: int | None = None

    def __post_init__(self) -> None:
        integer(self.sqp_iterations, "sqp_iterations", lo=1, hi=100)
        _of(self.frozen_jacobian, FrozenJacobian, "frozen_jacobian", optional=True)
        optional_integer(self.feedback_max_iter, "feedback_max_iter", lo=1, hi=10**9)


@dataclass(frozen=True, slots=True, kw_only=True)
class PresolveSettings:
    """In ``prepare``, also solve the QP for the *predicted* state.

    The prediction is the one ``prepare`` is given (``x_pred``: in two phases, the measurement gate's
    prediction of the next sample, :meth:`Supervisor.prepare_next`), else the shifted plan's first
    node. ``feedback`` then starts from that solution (the backend's own warm start) and needs few
    iterations. The plan's node is a poor prediction where the applied input differs from the
    plan's (the policy, Algorithm 1, a disturbance): the short feedback then starts far from the
    measured QP (bench/README.md has the measurements). It is not in :meth:`RTISettings.realtime`:
    the second solve's fixed cost lands on the tick's compute.

    Attributes
    ----------
    max_iter : int, optional
        Iteration cap of the presolve (``None``: the backend's ``max_iter``).
    correction : bool
        Predict the state (and, for P3, the tube width) as the shifted plan's first node *plus
        the last prediction error* (measured minus predicted, previous tick): an unmodelled
        disturbance makes the plan's prediction miss the measurement by a nearly constant amount
        per tick, and the presolve's solution for the uncorrected prediction is then a poor start.
    feedback : {"solve", "predictor"}
        What the feedback phase does with the presolved QP. ``"solve"``: solve it again for the
        measured state, starting from the presolve's solution. ``"predictor"``: no QP solve; the
        presolve's solution is the plan, and its first input moves with the measured state along the
        tangent of the QP's solution map, ``u = u_pred + G (x - x_pred)`` (the tangential predictor,
        :class:`~rti_tube.qp.predictor.TangentialPredictor`, decision T8). ``G`` is computed for the
        matrices the backend holds and the presolve's active set, at the controller's reset and when
        either changes and the recomputation fits the tick's time budget (always without a budget).
    stale_gain : {"hold", "solve"}
        A gain computed for other matrices or another active set that cannot be recomputed in time:
        ``"hold"`` uses it (the presolve still solves the QP at the prediction; only the first input's
        response to the prediction error is approximate, as with a frozen Jacobian), ``"solve"``
        solves the feedback QP at that tick instead.
    """

    max_iter: int | None = None
    correction: bool = False
    feedback: Literal["solve", "predictor"] = "solve"
    stale_gain: Literal["hold", "solve"] = "hold"

    def __post_init__(self) -> None:
        optional_integer(self.max_iter, "max_iter", lo=1, hi=10**9)
        boolean(self.correction, "correction")
        one_of(self.feedback, "feedback", ("solve", "predictor"))
        one_of(self.stale_gain, "stale_gain", ("hold", "solve"))


@dataclass(frozen=True, slots=True, kw_only=True)
class BudgetSettings:
    """The real-time budget of a tick: its QP solve is capped at the iterations that fit.

    Attributes
    ----------
    tick : float
        Compute budget [s, wall clock] of ``prepare`` + ``feedback``: the feedback's solve gets at
        most ``floor((tick - t_prepare - t_feedback_so_far) / t_iter)`` iterations, ``t_iter`` a
        running average of the measured wall time per iteration of this controller's solves (it
        includes the fixed cost of a solve call, so a short solve over-estimates it: the cap
        errs on the safe side). A capped iterate is applied with status ``INACCURATE`` and the
        next tick warm-starts from it (real-time iteration with an inexact QP solve).
    feedback : float, optional
        Budget [s] of the feedback phase alone (from the measurement to the input), on top of
        ``tick``. ``None``: only ``tick``.
    min_iter : int
        Fewest feedback iterations (even when the budget is spent).
    iterations_per_factorization : float, optional
        Also cap the feedback's iterations so that they cost at most this multiple of the tick's
        KKT refactorization, both measured by the controller (running averages of the wall time
        of a matrix update and of an iteration): ``max(min_iter, floor(f t_factorization /
        t_iteration))``. Every tick pays one refactorization; ADMM iterations beyond a few times
        its cost buy little in a real-time iteration. The cap follows the size of the QP, not
        the period, so a slow loop (whose period never binds) stops there instead of iterating
        towards ``max_iter``. ``None``: no such cap.
    """

    tick: float
    feedback: float | None = None
    min_iter: int = 1
    iterations_per_factorization: float | None = None

    def __post_init__(self) -> None:
        real(self.tick, "tick", lo=0.0, lo_open=True, hi=1e6, unit="s")
        optional_real(self.feedback, "feedback", lo=0.0, lo_open=True, hi=1e6, unit="s")
        integer(self.min_iter, "min_iter", lo=1, hi=10**9)
        optional_real(self.iterations_per_factorization, "iterations_per_factorization", lo=0.0, lo_open=True,
                      hi=1e6)


@dataclass(frozen=True, slots=True, kw_only=True)
class StableRows:
    """Keep the rows whose bound *type* changes tick to tick in one OSQP constraint class.

    The terminal rows of a shrinking horizon: the terminal equality moves one node per tick, and
    OSQP refactorizes whenever a row changes between free, inequality and equality
    (``OSQPBackend.set_stable_rows``). The terminal equality then holds to ``eq_band``.

    Attributes
    ----------
    eq_band : float
        Half width of the band that replaces such an equality (scaled units). OSQP calls a row an
        equality below a width of 1e-4, and a band of exactly that width can round below it, so
        it must be >= 7.5e-5 (a width of 1.5e-4). The equality then holds to ``eq_band``: keep it
        at or below the solver tolerance ``eps_abs`` (the preset's are both 1e-4).
    """

    eq_band: float = 1e-4

    def __post_init__(self) -> None:
        real(self.eq_band, "eq_band", lo=7.5e-5, hi=1e6)


@dataclass(frozen=True, slots=True, kw_only=True)
class RowSettings:
    """How the QP's rows and scales are handed to the backend.

    Attributes
    ----------
    equilibrate : int
        Ruiz equilibration passes computed once at setup and folded into the QP's own variable,
        row and cost scaling (:meth:`QPAssembler.equilibrate`). Pair it with
        ``OSQPSettings(scaling=0)``: OSQP then does not re-run its equilibration at every matrix
        update, which is most of the cost of that update. The scaling then stays the one of the
        first linearization (OSQP's follows the matrix).
    merge_terminal : bool
        Hand the backend the terminal rows as one row (``OSQPBackend.set_exclusive_rows``): the
        shrinking horizon's moving terminal equality then stays one equality row whose
        coefficients move, pushed with the tick's matrix update, so the bounds update no longer
        refactorizes (exact Jacobian: one KKT refactorization per tick instead of two) and the
        inactive (free) terminal rows leave the KKT system. The QP is the same. With OSQP's own
        scaling on, the changed row set changes OSQP's equilibration: use it with
        ``equilibrate`` and ``OSQPSettings(scaling=0)``. Backends without the method ignore it.
    stable_types : StableRows, optional
        Keep the terminal rows of a *shrinking* horizon in one OSQP constraint class instead; backends
        without the notion ignore it. Each row keeps its own coefficients and the moving terminal
        equality is a change of bounds only: with a frozen Jacobian the tick then pushes no matrix,
        where the merged row's moving coefficients are a matrix push (a refactorization) every tick.
        Given together with ``merge_terminal``, a shrinking horizon gets the stable rows and a
        receding one (whose terminal row never moves) the merged row.
    """

    equilibrate: int = 0
    merge_terminal: bool = False
    stable_types: StableRows | None = None

    def __post_init__(self) -> None:
        integer(self.equilibrate, "equilibrate", lo=0, hi=100)
        boolean(self.merge_terminal, "merge_terminal")
        _of(self.stable_types, StableRows, "stable_types", optional=True)

    def terminal_rows(self, mode: str) -> str:
        """How the terminal rows of a horizon in ``mode`` (``"shrinking"``/``"receding"``) reach the
        backend: ``"stable"``, ``"merged"`` or ``"plain"``."""
        if self.stable_types is not None and mode == "shrinking":
            return "stable"
        return "merged" if self.merge_terminal else "plain"


@dataclass(frozen=True, slots=True, kw_only=True)
class RTISettings:
    """Settings of :class:`RTIController`, one frozen group per concern.

    Attributes
    ----------
    solver : SolverSettings
        The QP solve (OSQP, refinement, acceptance of a step, rho).
    iteration : IterationSettings
        SQP iterations per tick, the (frozen) Jacobian, the feedback's iteration cap.
    presolve : PresolveSettings, optional
        Solve for the predicted state in ``prepare`` (``None``: no presolve).
    budget : BudgetSettings, optional
        The real-time budget of a tick (``None``: no budget).
    rows : RowSettings
        Equilibration once at setup, merged or type-stable terminal rows.
    capacity : int
        Ticks the log holds before it grows.
    """

    solver: SolverSettings = field(default_factory=SolverSettings)
    iteration: IterationSettings = field(default_factory=IterationSettings)
    presolve: PresolveSettings | None = None
    budget: BudgetSettings | None = None
    rows: RowSettings = field(default_factory=RowSettings)
    capacity: int = 4096

    def __post_init__(self) -> None:
        _of(self.solver, SolverSettings, "solver")
        _of(self.iteration, IterationSettings, "iteration")
        _of(self.presolve, PresolveSettings, "presolve", optional=True)
        _of(self.budget, BudgetSettings, "budget", optional=True)
        _of(self.rows, RowSettings, "rows")
        integer(self.capacity, "capacity", lo=1, hi=10**8)

    @property
    def osqp(self) -> OSQPSettings:
        """``solver.osqp`` (read-only shortcut)."""
        return self.solver.osqp

    @classmethod
    def realtime(cls, period: float, *, tick_share: float = 0.6, feedback_share: float = 0.2, min_iter: int = 3,
                 rho: float = 10.0, alpha: float = 1.0, eps: float = 1e-4,
                 iterations_per_factorization: float = 2.0, refresh_tol: float = 1.0,
                 entry_cap: float = 1.0, predictor: bool = True) -> RTISettings:
        """Settings for a fixed-rate loop of ``period`` [s], derived from the period alone (bench/README.md).

        * No OSQP equilibration at every matrix update: ``rows.equilibrate = 10`` Ruiz passes once
          at setup and ``OSQPSettings(scaling=0)`` (OSQP's own passes were most of its matrix
          update); the KKT refactorization of the matrix update is then the only one per tick
          (:attr:`RTILog.factorizations`).
        * Terminal rows that never change their constraint class (a class change refactorizes in
          the bounds update): on a shrinking horizon the stable rows (``rows.stable_types``: the
          moving terminal equality is a change of bounds, no matrix push, so a frozen Jacobian
          keeps its factorization); on a receding one the merged row (``rows.merge_terminal``: the
          free terminal rows leave the KKT system).
        * A fixed ADMM step (``adaptive_rho=False``; the adaptive rule only acts after 25
          iterations, which a capped solve never reaches) at OSQP's own estimate for the first QP
          (``solver.rho_from_estimate``, once at setup, at most ``rho``), and no over-relaxation
          (``alpha = 1``: a capped iterate with OSQP's 1.6 diverged where 1.0 degrades gracefully).
        * A time-budgeted QP solve (:class:`BudgetSettings`): ``tick = tick_share * period`` for
          ``prepare + feedback`` and ``feedback = feedback_share * period`` for the feedback phase
          alone (the measurement-to-input latency), at least ``min_iter`` iterations and at most
          ``iterations_per_factorization`` times the measured refactorization time in iterations;
          the rest of the period is the caller's (Algorithm 1, the loop) and the margin for
          jitter. In a slow loop the period does not bind and the last cap does; a solve that
          converges first stops at OSQP's tolerance ``eps`` (``eps_abs = eps_rel``).

        * Refactorize only when the linearization moved: the inexact-Jacobian RTI
          (:class:`FrozenJacobian`, ``measure="step"``): the backend keeps its matrix (and
          factorization) while the held linear model's error along the last QP step stays within
          ``refresh_tol`` of the step's own effect (``max |(A - A_ref) s| <= refresh_tol max |A_ref
          s|``) and the largest entry change within ``entry_cap`` of the largest entry; the
          gradient correction keeps the fixed point exact. The literal P3's tube rows at its
          terminal node drift entry by entry along columns the steps barely move; the entry cap
          catches a step whose direction changed (decision T7). A matrix that is never refreshed
          diverges on the literal P3; the measures, the tolerances and their tracking are in
          bench/README.md.

        * The feedback phase solves no QP (``predictor=True``, decision T8): the preparation solves
          the QP for the measurement gate's prediction of the next sample (``min_iter`` iterations,
          :class:`PresolveSettings`), and the feedback moves its first input with the measured state
          along the tangent of the QP's solution map, ``u = u_pred + G (x - x_pred)``
          (:class:`~rti_tube.qp.predictor.TangentialPredictor`). The gain ``G`` is computed at the
          controller's reset and after its first solve, and again when the held matrices or the
          active set change and the sparse factorization fits the tick's budget; otherwise it is
          held (``stale_gain="hold"``). ``predictor=False``: the feedback solves the QP at the
          measured state (capped by the budget), as before T8.

        The exact KKT refinement is off (``exact_kkt=False``: a factorization per tick outside the
        budget; a capped ADMM iterate is inexact anyway).
        Change a group with ``dataclasses.replace``.
        """
        period = real(period, "period", lo=0.0, lo_open=True, unit="s")
        tick_share = real(tick_share, "tick_share", lo=0.0, lo_open=True, hi=1.0)
        feedback_share = real(feedback_share, "feedback_share", lo=0.0, lo_open=True, hi=tick_share)
        real(rho, "rho", lo=0.0, lo_open=True)
        real(alpha, "alpha", lo=0.0, lo_open=True, hi=2.0, hi_open=True)
        real(eps, "eps", lo=0.0, lo_open=True, hi=1.0)
        real(refresh_tol, "refresh_tol", lo=0.0)
        _cap(entry_cap)
        boolean(predictor, "predictor")
        osqp = OSQPSettings(scaling=0, adaptive_rho=False, rho=rho, alpha=alpha, eps_abs=eps, eps_rel=eps)
        return cls(solver=SolverSettings(osqp=osqp, exact_kkt=False, rho_from_estimate=True),
                   iteration=IterationSettings(frozen_jacobian=FrozenJacobian(refresh_tol=refresh_tol, measure="step",
                                                                                   entry_cap=entry_cap)),
                   budget=BudgetSettings(tick=tick_share * period, feedback=feedback_share * period, min_iter=min_iter,
                                         iterations_per_factorization=iterations_per_factorization),
                   presolve=PresolveSettings(max_iter=min_iter, feedback="predictor") if predictor else None,
                   rows=RowSettings(equilibrate=10, merge_terminal=True, stable_types=StableRows()))
