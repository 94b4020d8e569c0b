"""Run a scenario in closed loop: build the model, design, plant, feed-forward and controller; log; measure.

:func:`run_scenario` returns a :class:`RunResult` with every per-tick record and the metrics
of issue "reproduce the paper" (maximum absolute/relative and RMS output error, MPC windows
and ticks, input effort, tube width range, per-tick solve times).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from collections.abc import Callable
from typing import Any, cast

import numpy as np

from .._typing import FloatArray
from .._validate import one_of, optional_real
from ..ancillary.ida_pbc import IdaPbcDesign
from ..ancillary.dynamic_tube import TubeGain
from ..qp.osqp_backend import OSQPSettings
from ..qp.settings import PATHS
from ..ancillary.sampled_tube import TubeBounds
from ..ancillary.observer import DisturbanceObserver, observer_gain
from ..control.feedforward import Feedforward, policy_input_reference, solve_feedforward
from ..control.gate import GateSettings
from ..control.recovery import RecoverySettings
from ..control.rti import RTIController, RTISettings, RTIStatus, SolverSettings
from ..control.supervisor import Supervisor, SupervisorSettings
from ..control.switching import TubeSwitch
from ..errors import SettingsError
from ..models.base import MechanicalModel
from ..models.symbolic import SymbolicModel
from ..sim.plant import Plant
from ..transcription.transcribe import transcribe
from ..transcription.problems import (BaselineMPCProblem, FeedforwardProblem, Horizon, Reference, Scaling,
                                     TubeMPCProblem)
from .catalog import CONTROLLERS as _CONTROLLERS
from .scenarios import Scenario
from .system import SCALE_KINDS, System, Units, derive_scale

__all__ = ["CONTROLLERS", "Setup", "RunResult", "Loop", "build", "make_controller", "wire", "run_scenario",
           "compute_metrics", "default_controller", "check_controller", "verdict_line",
           "unactuated_coordinates", "diverged", "output_trajectory",
           "PlantInputObserver"]

#: The controller kinds (:data:`~rti_tube.studies.catalog.CONTROLLER_HELP` says what each is).
CONTROLLERS = _CONTROLLERS
#: The P3 variants (an IDA-PBC ancillary law in the policy).
P3_KINDS = ("p3", "p3_fixed_alpha", "p3_coupled", "p3_tube", "p3_dynamic")
#: The P3 variants with the sampled tube about the plan (static and dynamic).
SAMPLED_KINDS = ("p3_tube", "p3_dynamic")
#: A callable told the name of each setup phase as it begins (``phase("feed-forward P1")``), for progress output.
Phase = Callable[[str], None]


def default_controller(sc: Scenario) -> str:
    """The controller a scenario runs when none is named: the one place that decides it.

    ``rti-tube run``, ``rti-tube realtime``, a campaign spec without ``controllers`` and the
    Python entry points (:func:`run_scenario`, :func:`wire`,
    :func:`~rti_tube.studies.realtime.run_realtime` with ``controller=None``) all ask this
    function: the sampled dynamic tube-MPC (``"p3_dynamic"``, docs/decisions.md D1-D4) for every
    scenario, shipped or a user's. Every kind of :data:`CONTROLLERS` stays selectable by name,
    the paper's literal P3 as ``"p3"``.
    """
    return "p3_dynamic"


def check_controller(sc: Scenario, kind: str) -> None:
    """Refuse a controller kind the scenario cannot run (``SettingsError``), before any setup is built.

    ``kind`` must be one of :data:`CONTROLLERS`. (A sampled tube never has zero width: a scenario
    that declares no prediction bound gets the derived one, :func:`derived_prediction_bound`.)
    """
    one_of(kind, "controller", CONTROLLERS)


def _tell(phase: Phase | None, what: str) -> None:
    if phase is not None:
        phase(what)


@dataclass
class Setup:
    """Everything a scenario builds before the loop."""

    scenario: Scenario
    system: System
    model: SymbolicModel
    design: IdaPbcDesign
    plant_model: MechanicalModel
    delta: FloatArray
    reference: Reference
    scaling: Scaling
    feedforward: Feedforward
    #: integrator steps per period of every transcription (``Scenario.substeps``, else :func:`integration_steps`)
    substeps: int = 1


def build(sc: Scenario, *, phase: Phase | None = None) -> Setup:
    """Model, design, plant model, reference and the P1 feed-forward of a scenario.

    ``phase``, when given, is called with the name of each setup phase as it begins (the model's
    and design's code generation, the P1 solve), for progress output.
    """
    system = sc.system_def
    # the model itself is SymPy expressions (fast); its bad inputs are refused before the first phase
    model = system.build_model(**dict(sc.model_options))
    n = model.n
    if len(sc.x0) != 2 * n:
        raise SettingsError(f"scenario {sc.name!r}: `x0` has {len(sc.x0)} values, the state of system "
                            f"{system.name!r} has 2 n = {2 * n}.")
    delta = np.zeros(n) if not sc.disturbance else np.asarray(sc.disturbance, dtype=np.float64)
    if delta.shape != (n,):
        raise SettingsError(f"scenario {sc.name!r}: `disturbance` has {delta.shape[0]} values for n = {n} coordinates.")
    try:
        plant_model = model.with_params(**dict(sc.plant_params)) if sc.plant_params else model
    except (KeyError, ValueError) as exc:
        raise SettingsError(f"scenario {sc.name!r}: bad `plant_params`: {exc}") from None
    _tell(phase, f"IDA-PBC design of {system.name} and the compiled kernels (SymPy, numba)")
    design = system.build_design(model, **dict(sc.design_options))
    tune: dict[str, Any] = {}
    if sc.k_v is not None:
        if "k_v" not in design.params:
            raise SettingsError(f"scenario {sc.name!r} sets `k_v`, but the design of {system.name!r} has no "
                                "parameter named 'k_v'.")
        tune["k_v"] = float(sc.k_v)
    if sc.tube_bound is not None:
        tune["tube_bound"] = float(sc.tube_bound)
    if tune:
        design = design.with_params(**tune)
    ref = sc.sampled_reference()
    if ref.ny != model.ny:
        raise SettingsError(f"scenario {sc.name!r}: the reference has {ref.ny} outputs, the model {model.ny}.")
    x0 = np.asarray(sc.x0, dtype=np.float64)
    substeps = int(sc.substeps) if sc.substeps is not None else integration_steps(design, x0, ref.values[0], sc.h,
                                                                                  k_a=sc.k_a)
    scale = dict(system.scale or {})
    if any(k not in scale for k in SCALE_KINDS):
        _tell(phase, "typical magnitudes of the QP variables (derived from the ancillary closed loop)")
        scale = derive_scale(design, x0, ref.values, sc.h, given=scale)
    scaling = Scaling(variables=scale)
    p1 = FeedforwardProblem(model=model, reference=ref, Q=sc.ff_Q, R=sc.ff_R, ic=sc.ff_ic,
                            x0=x0 if sc.ff_ic == "fixed" else None, scaling=scaling, input_hold=sc.input_hold,
                            substeps=substeps)
    _tell(phase, "feed-forward P1 (the offline optimal control problem on the nominal model)")
    ff = solve_feedforward(p1)
    return Setup(sc, system, model, design, plant_model, delta, ref, scaling, ff, substeps)


#: The largest angle [rad] the fastest mode may turn over one integrator step of a transcription.
STEP_ANGLE = 1.0
#: The most integrator steps per period :func:`integration_steps` derives.
MAX_DERIVED_STEPS = 16


def integration_steps(design: IdaPbcDesign, x0: FloatArray, r0: FloatArray, h: float, *, k_a: float = 1.0) -> int:
    """Integrator steps per period for the transcriptions: ``ceil(h rho / STEP_ANGLE)`` (1 to ``MAX_DERIVED_STEPS``),
    ``rho`` the largest modulus of the eigenvalues of the model linearized at the law's target for ``r0``, open
    loop or under the ancillary law at gain ``k_a`` (docs/decisions.md D5). 1 where the linearization fails."""
    from ..ancillary.conditions import linearize_closed_loop

    try:
        Acl, A, _, _ = linearize_closed_loop(design, None, r=np.asarray(r0, dtype=np.float64), k_a=float(k_a))
        rho = max(float(np.max(np.abs(np.linalg.eigvals(Acl)))), float(np.max(np.abs(np.linalg.eigvals(A)))))
    except (ValueError, ArithmeticError, np.linalg.LinAlgError, SettingsError):
        return 1
    if not np.isfinite(rho):
        return 1
    return int(min(max(int(np.ceil(h * rho / STEP_ANGLE - 1e-9)), 1), MAX_DERIVED_STEPS))


@dataclass
class RunResult:
    """Records and metrics of one closed-loop run."""

    scenario: str
    controller: str
    t: FloatArray          # tick times, length K
    x: FloatArray          # plant states at t_0 .. t_K, shape (K + 1, 2n)
    y_ref: FloatArray      # (K + 1, ny)
    log: dict[str, FloatArray]
    plans_c: list[tuple[float, FloatArray]]  # (tick time, planned c over the window) per MPC tick
    t_prepare: FloatArray
    t_feedback: FloatArray
    qp_iter: FloatArray
    metrics: dict[str, Any] = field(default_factory=dict)
    y: FloatArray = field(default_factory=lambda: np.zeros(0))   # tracked output h(q) at t_0 .. t_K, (K + 1, ny)
    units: Units = field(default_factory=Units)
    #: the sampled tubes: per MPC tick ``(t, y_plan (iT + 1, ny), beta (iT + 1, ny), kappa (iT + 1,))``, the plan's
    #: output, the tube's promised half-width about it (the tightening, D2/F3) and the gains (empty: static tube)
    tube_plans: list[tuple[float, FloatArray, FloatArray, FloatArray]] = field(default_factory=list)


def _windows(t: FloatArray, used: FloatArray, h: float) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    start = None
    for ti, u in zip(t, used):
        if u and start is None:
            start = ti
        if not u and start is not None:
            out.append((float(start), float(ti - h)))
            start = None
    if start is not None:
        out.append((float(start), float(t[-1])))
    return out


#: The derived one-step prediction bound is this multiple of the largest error measured along the feed-forward.
PREDICTION_MARGIN = 1.5


def derived_prediction_bound(setup: Setup) -> tuple[float, ...]:
    """A bound on the plan's one-step prediction error, per state component, derived from the scenario (D3).

    From every state of the feed-forward trajectory, one period under its input is marched with the
    transcription's integrator (generalized-alpha, the scenario's sub-steps, the input held) and
    integrated exactly (the plant's integrator) on the model; the bound is
    :data:`PREDICTION_MARGIN` times the largest difference of each component. It is what a tube
    must hold for even when the model is exact (the integrator is not). Allocates; cached on the setup.
    """
    cached = getattr(setup, "_prediction_bound", None)
    if cached is not None:
        return cached
    sc = setup.scenario
    ff, model = setup.feedforward, setup.model
    from ..integrators.generalized_alpha import GeneralizedAlphaStepper

    stepper = GeneralizedAlphaStepper(model, 0.9)
    exact = Plant(model, integrator="DOP853" if sc.plant_integrator == "genalpha" else sc.plant_integrator)
    n = model.n
    worst = np.zeros(2 * n)
    for k in range(ff.x.shape[0] - 1):
        u = ff.u[min(k, ff.u.shape[0] - 1)]
        g = stepper.march_grid(ff.x[k], np.stack([u, u]), sc.h, float(ff.t[k]), hold="zoh", substeps=setup.substeps)
        xg = np.concatenate([g.q[1], g.dq[1]])
        exact.reset(ff.x[k], float(ff.t[k]))
        xe = exact.step(u, sc.h)
        worst = np.maximum(worst, np.abs(xg - xe))
    bound = tuple(float(PREDICTION_MARGIN * v) for v in worst)
    object.__setattr__(setup, "_prediction_bound", bound)
    return bound


def tube_bounds(setup: Setup, *, predicted: bool = False) -> tuple[TubeBounds, tuple[MechanicalModel, ...]]:
    """What a scenario's tube holds for: ``(TubeBounds, plants)`` from its ``tube_*`` fields (D3).

    ``tube_force`` bounds the unknown forces on the true plant. A plan that predicts with the
    disturbance observer's estimate (``predicted``) leaves the force minus its estimate unknown; the
    estimate is kept inside the same bound (:class:`PlantInputObserver` clips it), so that part is
    bounded by twice ``tube_force``: a force that flips its sign leaves the lagging estimate on the
    wrong side. A scenario that declares no ``tube_prediction`` gets the derived one
    (:func:`derived_prediction_bound`): the transcription's integrator is never exact.
    """
    sc = setup.scenario
    n = setup.model.n
    force = tuple(float(v) for v in (sc.tube_force or (0.0,) * n))
    if predicted:
        force = tuple(2.0 * v for v in force)
    pred = sc.tube_prediction if sc.tube_prediction else derived_prediction_bound(setup)
    bounds = TubeBounds(force=force, measurement=sc.tube_measurement, prediction=pred)
    try:
        plants = tuple(setup.model.with_params(**dict(pp)) for pp in sc.tube_plant_params)
    except (KeyError, ValueError) as exc:
        raise SettingsError(f"scenario {sc.name!r}: bad `tube_plant_params`: {exc}") from None
    return bounds, plants


def make_controller(setup: Setup, kind: str, km: float | None = None, ka: float | None = None,
                    settings: RTISettings | None = None, qp_path: str | None = None) -> RTIController | None:
    """The RTI controller of a scenario (``None`` for ``"ff"``): P2, P3, P3 with a fixed alpha, the coupled P3
    or P3 with the sampled tube.

    The scenario's limits go into every MPC (plain in P2, tube-tightened in P3, C1, F3); the
    continuous tube's width is capped by the system's
    :attr:`~rti_tube.studies.system.System.tube_width_limit`. ``"p3_tube"`` (F3): the sampled
    tube with the scenario's ``tube_force``, ``tube_measurement``, ``tube_prediction`` and
    ``tube_plant_params``, the policy prediction, a tracking term (:meth:`Scenario.tracking_weight`),
    a soft terminal, and the observer's estimate
    in the prediction when the scenario has an observer. A scenario that bounds none of these is
    refused for ``"p3_tube"`` (``SettingsError``): its tube would have zero width.
    ``qp_path``, when given, replaces :attr:`OSQPSettings.path` in the settings used (given or built
    here): how the QP backend calls OSQP, with the same results on either path.
    """
    sc = setup.scenario
    check_controller(sc, kind)
    N = sc.n_intervals + 1 if sc.horizon == "shrinking" else sc.N_receding
    if N > sc.n_intervals + 1:
        raise SettingsError(f"scenario {sc.name!r}: a receding horizon of N = {N} nodes exceeds the reference's "
                            f"{sc.n_intervals + 1} samples.")
    hz = Horizon(N=N, h=sc.h, mode=sc.horizon)
    if kind == "ff":
        return None
    limits: dict[str, Any] = dict(u_max=sc.u_max, y_limits=sc.y_limits,
                                  limit_weight=sc.limit_weight if sc.y_limits is not None else None,
                                  input_hold=sc.input_hold, substeps=setup.substeps)
    k_m0, k_a0 = sc.policy_gains(kind)
    k_m, k_a = (k_m0 if km is None else km), (k_a0 if ka is None else ka)
    prob: BaselineMPCProblem | TubeMPCProblem
    if kind == "p2":
        prob = BaselineMPCProblem(model=setup.model, reference=setup.reference, horizon=hz, Q=sc.p2_Q, R=sc.p2_R,
                                  scaling=setup.scaling, terminal=sc.terminal, **limits)
    elif kind in SAMPLED_KINDS:
        n = setup.model.n
        if limits["limit_weight"] is not None:
            # the tube's promise holds where the plan meets the tightened limits: an exact penalty keeps
            # the slack at zero wherever it can (the quadratic one alone lets an active limit be exceeded)
            limits["limit_l1"] = limits["limit_weight"]
            if sc.tube_limit_penalty == "derived" and sc.y_limits is not None:
                # weights on the tracking's scale (D6): the quadratic one the tracking weight, the exact one the
                # tracking cost of an output a whole limit span off at every node of the window
                w = float(sc.tracking_weight())
                limits["limit_weight"] = w
                limits["limit_l1"] = 2.0 * w * (float(sc.y_limits[1]) - float(sc.y_limits[0])) * N
        gain = TubeGain(weight=sc.tube_gain_weight, step_weight=sc.tube_gain_step) if kind == "p3_dynamic" else None
        # the plan pays for departing from the feed-forward, not for following it (D7)
        uref = (policy_input_reference(setup.design, setup.feedforward, k_m, k_a)
                if sc.effort_reference == "feedforward" else None)

        def tube_problem(predicted: bool) -> TubeMPCProblem:
            bounds, plants = tube_bounds(setup, predicted=predicted)
            return TubeMPCProblem(design=setup.design, reference=setup.reference, horizon=hz, R=sc.R,
                                  scaling=setup.scaling, tube="sampled", prediction="policy", terminal="soft",
                                  tracking_Q=sc.tracking_weight(), tube_bounds=bounds, tube_plants=plants,
                                  predict_disturbance=predicted, tube_gain=gain, k_m=k_m, k_a=k_a,
                                  input_reference=uref, **limits)

        prob = tube_problem(sc.observer_gamma > 0.0)
        if kind == "p3_dynamic" and sc.observer_gamma > 0.0 and (sc.u_max is not None or sc.y_limits is not None):
            # the estimate in the plan doubles the force the tube must hold for (tube_bounds); where that tube no
            # longer fits the limits, the plan does without the estimate and its tube holds for the force itself
            try:
                tr_ = transcribe(prob)
                if tr_.tube_fits_nodes < tr_.N:
                    raise SettingsError("the doubled tube does not fit")
            except SettingsError:
                prob = tube_problem(False)
    else:
        lim = setup.system.tube_width_limit
        c_max = lim(setup.design) if lim is not None else None
        coupled: dict[str, Any] = dict(terminal=sc.terminal)
        if kind == "p3_coupled":
            # the prediction is driven by the applied policy pi = k_m u + k_a u_aux, with the
            # P2 tracking term and a soft terminal (with k_m = k_a the MPC input has no authority)
            coupled = dict(prediction="policy", tracking_Q=sc.p2_Q, terminal="soft")
        prob = TubeMPCProblem(design=setup.design, reference=setup.reference, horizon=hz, R=sc.R,
                              gamma_obj=sc.gamma_obj, alpha_min=sc.alpha_min, scaling=setup.scaling,
                              fixed_alpha=sc.fixed_alpha if kind == "p3_fixed_alpha" else None, c_max=c_max,
                              k_m=k_m, k_a=k_a, **coupled, **limits)
    if settings is None and kind in SAMPLED_KINDS:
        # the exact KKT refinement (T5) re-factorizes many times per tick on the sampled tube's
        # degenerate |dq| rows at the same closed loop (docs/decisions.md F3 has the numbers);
        # the sampled tube has no alpha for ADMM's error to bias
        # (sampled tubes: OSQP's relative tolerance at 1e-6, its absolute one at the default 1e-4: with the default
        # 1e-4 the inexact dynamics rows of the last ticks of a shrinking horizon moved the plan's next node by
        # up to 3.8x the tube's one-step bound, at no measurable cost)
        # (and on a short window, 12 nodes or fewer, the exact KKT refinement, T5: there the one-step tube is of the
        # order of ADMM's own error, 35 micro-rad on the inertia wheel's 8 nodes, whose plan was off by up to 4 % of it
        # without; on longer windows the refinement's factorizations cost 3-5x the tick at the same closed loop, and
        # the tube is wider: 20-node flexible-joint and elastic-drive windows keep their promise with ADMM alone)
        settings = RTISettings(solver=SolverSettings(exact_kkt=N <= 12, osqp=OSQPSettings(eps_rel=1e-6)))
    settings = settings or RTISettings()
    if qp_path is not None:
        sv = settings.solver
        path = cast(Any, one_of(qp_path, "qp_path", PATHS))
        settings = replace(settings, solver=replace(sv, osqp=replace(sv.osqp, path=path)))
    return RTIController(prob, settings)


@dataclass
class Loop:
    """A scenario's closed loop, wired once and shared by the offline and the paced run."""

    setup: Setup
    controller: str
    supervisor: Supervisor
    plant: Plant
    observer: PlantInputObserver | None


def wire(setup: Setup, controller: str | None = None, *, mpc_always: bool = False, k_m: float | None = None,
         k_a: float | None = None, rti_settings: RTISettings | None = None, capacity: int | None = None,
         gate: GateSettings | None = None, fallback: str = "auto", shadow: bool = False,
         qp_path: str | None = None) -> Loop:
    """The supervisor (Algorithm 1 around the controller), the true plant and the observer of a scenario.

    The supervisor's measurement gate takes the system's :class:`~rti_tube.studies.system.Envelope`
    as its physical envelope, without the held-input consistency check when the scenario has an
    inner ancillary loop (``gate``, when given, replaces all of it); its actuator limit is the
    scenario's ``u_max``, ``fallback`` is :attr:`SupervisorSettings.fallback`
    (docs/robustness.md) and ``shadow`` :attr:`SupervisorSettings.shadow`. ``controller=None`` is
    the scenario's own (:func:`default_controller`). ``qp_path``: :func:`make_controller`'s.
    """
    sc = setup.scenario
    controller = default_controller(sc) if controller is None else controller
    k_m0, k_a0 = sc.policy_gains(controller)
    km = k_m0 if k_m is None else float(k_m)
    ka = k_a0 if k_a is None else float(k_a)
    ctrl = make_controller(setup, controller, km, ka, rti_settings, qp_path)
    if controller == "p2":
        km, ka = 1.0, 0.0  # P2 has no ancillary law: pi = u
    obs = None
    if sc.observer_gamma > 0.0 and controller in P3_KINDS:
        obs = PlantInputObserver(setup.model, observer_gain(setup.model, sc.observer_gamma))
        if controller in SAMPLED_KINDS and sc.tube_force:
            obs.clip = np.asarray(sc.tube_force, dtype=np.float64)   # the estimate inside the declared bound
    switch = None
    if controller != "ff" and controller in (*SAMPLED_KINDS, "p2") and not mpc_always:
        # Algorithm 1 with the tube (D3): the MPC off only while the feed-forward keeps the limits (P2 too: it has
        # limits, no tube; the same switch makes the comparison about what each MPC does when it is on)
        bounds, plants = tube_bounds(setup)
        N = ctrl.tr.N if ctrl is not None else sc.N_receding
        L = sc.switch_lookahead if sc.switch_lookahead is not None else min(N - 1, 40)
        switch = TubeSwitch(setup.feedforward, sc.y_limits, bounds, plants=plants, lookahead=max(1, int(L)),
                            tolerance=sc.tolerance)
    if gate is None:
        # with an inner ancillary loop the plant's input is not held over the period: no
        # held-input consistency check there (docs/robustness.md R1)
        env = setup.system.envelope
        # the bounds the scenario declares for its true plant (the sampled tube's): the gate never rejects
        # a sample they make possible (docs/robustness.md R1)
        force = sc.tube_force if any(float(v) > 0.0 for v in sc.tube_force) else None
        gate = GateSettings(q_max=env.q_max, dq_max=env.dq_max, consistency=sc.inner_substeps == 1, force=force,
                            measurement=sc.tube_measurement or None, plant_params=sc.tube_plant_params)
    recovery = RecoverySettings(input_range=setup.system.input_range)   # recovery inputs never beyond it (R4)
    sup = Supervisor(setup.feedforward, ctrl, SupervisorSettings(tolerance=sc.tolerance, k_m=km, k_a=ka,
                                                                 mpc_always=mpc_always, u_max=sc.u_max, gate=gate,
                                                                 fallback=fallback, shadow=shadow,  # type: ignore[arg-type]
                                                                 recovery=recovery),
                     observer=obs, capacity=capacity or sc.n_intervals + 1, switch=switch)
    plant = Plant(setup.plant_model, delta=setup.delta, integrator=sc.plant_integrator)
    return Loop(setup, controller, sup, plant, obs)


def run_scenario(sc: Scenario, controller: str | None = None, *,
                 setup: Setup | None = None, mpc_always: bool = False, k_m: float | None = None,
                 k_a: float | None = None, progress: Any = None,
                 measure: Callable[[FloatArray], FloatArray] | None = None, phase: Phase | None = None) -> RunResult:
    """Run Algorithm 1 (or the feed-forward alone) on the scenario's plant.

    Parameters
    ----------
    sc : Scenario
    controller : {"p3", "p3_fixed_alpha", "p2", "ff", "p3_coupled", "p3_tube"}, optional
        ``"p3_coupled"``: P3 with the policy-driven prediction, tracking term and soft terminal (C1-C5).
        ``"p3_tube"``: the same with the sampled tube instead of the tube ODE (F3).
        ``None`` (the default): the scenario's own, :func:`default_controller`.
    setup : Setup, optional
        Reuse a built setup (same scenario) to skip P1.
    mpc_always : bool
        Keep the MPC on at every tick (not Algorithm 1).
    k_m, k_a : float, optional
        Override the policy gains.
    progress : callable, optional
        Called as ``progress(k, K)`` after each tick.
    measure : callable, optional
        The sensor: ``measure(x_true) -> x_measured``, called once per sample the controller sees
        (each tick, and each inner-loop evaluation with ``inner_substeps > 1``); e.g. additive
        noise. The recorded trajectory and the metrics are the true plant's. Default: exact.
    phase : callable, optional
        Told the name of each setup phase as it begins (:func:`build`'s, then the controller's
        construction), for progress output.
    """
    controller = default_controller(sc) if controller is None else controller
    check_controller(sc, controller)
    for name, v in (("k_m", k_m), ("k_a", k_a)):   # refused before any setup, as the scenario's own gains
        optional_real(v, name, lo=-1e6, hi=1e6)
    st = setup or build(sc, phase=phase)
    _tell(phase, f"controller {controller} (transcription, QP structure, first linearization)")
    loop = wire(st, controller, mpc_always=mpc_always, k_m=k_m, k_a=k_a)
    ctrl, sup, plant, obs = loop.supervisor.ctrl, loop.supervisor, loop.plant, loop.observer
    sense = measure if measure is not None else _exact
    x = plant.reset(np.asarray(sc.x0, dtype=np.float64))
    x_meas = sense(x)   # one measurement per sample
    sup.reset(x_meas)
    K = sc.n_intervals
    m = st.model.m
    xs = np.full((K + 1, x.shape[0]), np.nan)
    xs[0] = x
    u_mean = np.full((K, m), np.nan)   # input the plant received, averaged over each tick
    u_peak = np.full((K, m), np.nan)   # largest |input| within each tick (inner loop)
    plans: list[tuple[float, FloatArray]] = []
    tube_plans: list[tuple[float, FloatArray, FloatArray, FloatArray]] = []
    diverged_at: float | None = None
    for k in range(K):
        t = k * sc.h
        u = sup.step(x_meas, t)
        if ctrl is not None and sup.active and ctrl.tr.kind == "P3":
            if ctrl.tr.has_tube_state:
                plans.append((t, ctrl.tr.node_values(ctrl.plan, "c")[: ctrl.tr.terminal_node + 1, 0].copy()))
            else:   # the sampled tube (F3): squared widths about the targets, as c
                tr = ctrl.tr
                iT = tr.terminal_node
                plans.append((t, tr.planned_widths(ctrl.plan, sup.log.dtil[sup.log.n - 1])[: iT + 1] ** 2))
                q = tr.node_values(ctrl.plan, "q")[: iT + 1]
                y_plan = np.array([st.model.output(qi) for qi in q])
                beta = tr.promise_at(ctrl.plan)[0][: iT + 1]
                kap = tr.node_values(ctrl.plan, "kappa")[: iT + 1, 0].copy() if "kappa" in tr.var else np.zeros(0)
                tube_plans.append((t, y_plan, beta.copy(), kap))
        try:
            if sc.inner_substeps > 1 and sup.active:
                acc: list[FloatArray] = []

                def law(tt: float, xx: FloatArray) -> FloatArray:
                    v = sup.inner_law(tt, sense(xx))
                    acc.append(np.asarray(v, dtype=np.float64))
                    return v

                x = plant.step_inner(law, sc.h, sc.inner_substeps)
                ua = np.array(acc)
                u_mean[k], u_peak[k] = ua.mean(axis=0), np.abs(ua).max(axis=0)
            else:
                if sc.input_hold == "foh":   # the plant applies what the transcription assumes (T1)
                    x = plant.step(u, sc.h, u_end=sup.u_end)
                    u_mean[k], u_peak[k] = 0.5 * (u + sup.u_end), np.maximum(np.abs(u), np.abs(sup.u_end))
                else:
                    x = plant.step(u, sc.h)
                    u_mean[k], u_peak[k] = u, np.abs(u)
        except Exception:  # noqa: BLE001 - a diverging plant (the printed IWP tuning) ends the run, recorded
            diverged_at = (k + 1) * sc.h
            break
        if obs is not None:
            obs.applied = u_mean[k].copy()
        sup.input_applied(u_mean[k])   # with an inner loop, the tick average (the gate's prediction uses it)
        xs[k + 1] = x
        if diverged(x, st):
            diverged_at = (k + 1) * sc.h
            break
        x_meas = sense(x)
        if progress is not None:
            progress(k + 1, K)
    if progress is not None and diverged_at is not None:
        progress(K, K)
    log = sup.log.view()
    nt = log["t"].shape[0]
    log["u_plant"] = u_mean[:nt]
    log["u_peak"] = u_peak[:nt]
    res = RunResult(sc.name, controller, log["t"], xs, st.reference.values[: K + 1], log, plans,
                    ctrl.log.t_prepare.copy() if ctrl else np.zeros(0),
                    ctrl.log.t_feedback.copy() if ctrl else np.zeros(0),
                    ctrl.log.qp_iter.copy() if ctrl else np.zeros(0), units=st.system.units, tube_plans=tube_plans)
    res.y = output_trajectory(xs, st.model)
    _tube_along_run(res, st, ctrl)
    res.metrics = compute_metrics(res, st, diverged_at=diverged_at)
    return res


def _tube_along_run(res: RunResult, st: Setup, ctrl: RTIController | None) -> None:
    """The plant's own tube function at the grid times, for the tube panel of the figure.

    ``log["H_d_true"]``: ``H_d(x_k; y_d(t_k), dtil_k)`` (P3). With the sampled tube (F3) also
    ``log["W_true"]``: ``W(x_k - x*_k)`` with ``W`` the tube's ``P`` (the squared width about the target).
    """
    if ctrl is None or ctrl.tr.kind != "P3":
        return
    d, K = st.design, res.x.shape[0]
    dt = res.log["dtil"]
    Hd = np.full(K, np.nan)
    W = np.full(K, np.nan)
    samp = ctrl.tr.sampled
    for k in range(K):
        xk = res.x[k]
        if not np.all(np.isfinite(xk)):
            break
        dk = dt[min(k, dt.shape[0] - 1)] if dt.shape[0] else None
        Hd[k] = d.H_d(xk, r=res.y_ref[k], dtil=dk)
        if samp is not None:
            xs = np.concatenate([d.q_star(res.y_ref[k], dk), np.zeros(st.model.n)])
            W[k] = samp.tube.width(xk, xs) ** 2
    res.log["H_d_true"] = Hd
    if samp is not None:
        res.log["W_true"] = W


def _exact(x: FloatArray) -> FloatArray:
    return x


class PlantInputObserver(DisturbanceObserver):
    """The I&I observer fed with the input the plant actually received over the last tick.

    Under a zero-order hold that is the held input the supervisor passes. With an inner
    ancillary loop (``Scenario.inner_substeps > 1``) the input varies within the tick; the
    observer's force is linear in ``u``, so the tick average is the exact quantity to use
    (set in :attr:`applied` by the loop before the next :meth:`update`).
    """

    applied: FloatArray | None = None
    #: ``|estimate_j| <= clip[j]``: the estimate kept inside a declared bound of the true force (None: not)
    clip: FloatArray | None = None

    def update(self, x_prev: FloatArray, u_applied: FloatArray, x_next: FloatArray, h: float) -> FloatArray:
        u = u_applied if self.applied is None else self.applied
        self.applied = None
        d = super().update(x_prev, u, x_next, h)
        if self.clip is not None:
            # the projection onto the box moves the estimate towards any force inside it (componentwise)
            d = np.clip(d, -self.clip, self.clip)
        return d


def diverged(x: FloatArray, setup: Setup) -> bool:
    """Non-finite, beyond the scenario's ``blowup_bound``, or outside the system's envelope (the IWP: fallen)."""
    if not np.all(np.isfinite(x)) or float(np.max(np.abs(x))) > setup.scenario.blowup_bound:
        return True
    return not setup.system.envelope.contains(x)


def output_trajectory(x: FloatArray, model: MechanicalModel) -> FloatArray:
    """The tracked output ``y = h(q)`` of each state in ``x`` (NaN where the state is not finite), shape (K, ny)."""
    n = model.n
    y = np.full((x.shape[0], model.ny), np.nan)
    for k, xk in enumerate(x):
        if np.all(np.isfinite(xk[:n])):
            y[k] = model.output(xk[:n])
    return y


def compute_metrics(res: RunResult, setup: Setup, *, diverged_at: float | None = None) -> dict[str, Any]:
    """The metrics of one run (JSON-serialisable).

    Errors are ``e_k = y_d(t_k) - y(x_k)`` at the grid times; the relative error divides by
    ``max |y_d|`` (``max_rel_error_pointwise``: by ``|y_d(t_k)|``; the paper does not say which).
    "After the MPC phase" means after the last tick at which the MPC was on
    (``None`` when it is still on at the end). Input effort is ``sum |u_k|^2 h`` of the input
    the plant received (tick average with an inner loop); ``max_abs_input`` is its peak.

    The verdict's facts: ``within_tolerance_after_mpc`` is true when the run finished, the MPC
    is off at the end and ``|e| <= tolerance`` at every grid time after its last tick (with no
    MPC tick: over the whole run). With the scenario's output limits ``y_limits``,
    ``output_limit_violations`` counts the grid times at which the true output lies beyond them
    and ``output_limit_worst`` is the largest excess [the output's unit]; with its input limit
    ``u_max``, ``input_limit_violations`` counts the ticks whose peak ``|u|`` exceeds it and
    ``input_limit_worst`` the largest excess [the input's unit]. A sample counts as beyond a
    limit only by more than round-off (``1e-9`` of the limit's magnitude, at least ``1e-12``);
    without the limit these are ``None``. ``verdict`` is ``"diverged"``, ``"failed"`` (not
    within the tolerance after the MPC phase, or a limit violated) or ``"ok"``.
    ``coordinate_ranges`` gives the range of every position coordinate (named as in the figures,
    ``Units.coordinate`` and the index), ``unactuated_coordinates`` the coordinates no input acts
    on (the rows of the model's input matrix that are identically zero) and ``unactuated_range``
    the range of the first of them (``None`` when no row is zero, e.g. an input matrix that
    acts on a combination of coordinates).
    """
    sc = setup.scenario
    n = setup.model.n
    y = (res.y if res.y.shape[0] == res.x.shape[0] else output_trajectory(res.x, setup.model))[:, 0]
    yd = res.y_ref[:, 0]
    e = yd - y
    finite = np.isfinite(e)
    e_f = e[finite]
    scale = float(np.max(np.abs(yd))) if np.max(np.abs(yd)) > 0 else 1.0
    pw = finite & (np.abs(yd) > 1e-12)
    used = np.asarray(res.log["used_mpc"], dtype=bool)
    tk = res.log["t"]
    windows = _windows(tk, used, sc.h)
    tgrid = np.arange(e.shape[0]) * sc.h
    on_at_end = bool(used.shape[0] == sc.n_intervals and used.size and used[-1])
    last_mpc = float(tk[used].max()) if used.any() else None
    if last_mpc is None:
        after_mask = np.ones(e.shape[0], dtype=bool)
    else:
        after_mask = tgrid > last_mpc + 0.5 * sc.h
    after = e[after_mask & finite]
    if (last_mpc is not None and on_at_end) or diverged_at is not None:
        after = np.zeros(0)
    u = res.log["u_plant"][:, 0]
    up = res.log["u_peak"][:, 0]
    uf = u[np.isfinite(u)]
    tc = res.log["c"][np.isfinite(res.log["c"])]
    al = res.log["alpha"][np.isfinite(res.log["alpha"])]
    sym = setup.system.units.coordinate
    ranges: dict[str, list[float] | None] = {}
    for i in range(n):
        qi = res.x[:, i][np.isfinite(res.x[:, i])]
        ranges[f"{sym}{i + 1}"] = [float(qi.min()), float(qi.max())] if qi.size else None
    unact = unactuated_coordinates(setup.model)
    y_viol, y_worst = _limit_excess(y, sc.y_limits)
    u_all = np.asarray(res.log["u_peak"], dtype=np.float64)
    u_viol, u_worst = _limit_excess(u_all.ravel(), None if sc.u_max is None else (-sc.u_max, sc.u_max))
    finished = bool(diverged_at is None and np.all(finite))
    settled = bool(finished and not on_at_end and after.size and float(np.max(np.abs(after))) <= sc.tolerance)
    m: dict[str, Any] = {
        "scenario": sc.name,
        "controller": res.controller,
        "finished": finished,
        "diverged_at_s": diverged_at,
        "max_abs_error": float(np.max(np.abs(e_f))) if e_f.size else None,
        "max_rel_error": float(np.max(np.abs(e_f)) / scale) if e_f.size else None,
        "max_rel_error_pointwise": float(np.max(np.abs(e[pw]) / np.abs(yd[pw]))) if np.any(pw) else None,
        "rms_error": float(np.sqrt(np.mean(e_f**2))) if e_f.size else None,
        "final_abs_error": float(abs(e[-1])) if finite[-1] else None,
        "tolerance": sc.tolerance,
        "samples_above_tolerance": int(np.sum(np.abs(e_f) > sc.tolerance)),
        "mpc_ticks": int(used.sum()),
        "mpc_windows_s": windows,
        "mpc_on_at_end": on_at_end,
        "max_abs_error_after_mpc": float(np.max(np.abs(after))) if after.size else None,
        "input_effort": float(np.sum(uf**2) * sc.h),
        "max_abs_input": float(np.nanmax(np.abs(up))) if np.any(np.isfinite(up)) else None,
        "tube_width_range": [float(tc.min()), float(tc.max())] if tc.size else None,
        "alpha_range": [float(al.min()), float(al.max())] if al.size else None,
        "coordinate_ranges": ranges,
        "unactuated_coordinates": [f"{sym}{i + 1}" for i in unact],
        "unactuated_range": ranges[f"{sym}{unact[0] + 1}"] if unact else None,
        "n_states": int(2 * n),
        "within_tolerance_after_mpc": settled,
        "output_limits": list(sc.y_limits) if sc.y_limits is not None else None,
        "output_limit_violations": y_viol,
        "output_limit_worst": y_worst,
        "input_limit": sc.u_max,
        "input_limit_violations": u_viol,
        "input_limit_worst": u_worst,
        "verdict": "diverged" if not finished else ("ok" if settled and not (y_viol or u_viol) else "failed"),
    }
    if res.t_feedback.size:
        tick = res.t_prepare + res.t_feedback
        m["solve_time_ms"] = {
            "prepare_median": float(1e3 * np.median(res.t_prepare)), "prepare_max": float(1e3 * np.max(res.t_prepare)),
            "feedback_median": float(1e3 * np.median(res.t_feedback)), "feedback_max": float(1e3 * np.max(res.t_feedback)),
            "tick_median": float(1e3 * np.median(tick)), "tick_p99": float(1e3 * np.percentile(tick, 99)),
            "qp_iter_median": float(np.median(res.qp_iter)), "qp_iter_max": int(np.max(res.qp_iter)),
        }
        m["qp_failures"] = int(np.sum(res.log["status"] == RTIStatus.FAILED))
    return m


def unactuated_coordinates(model: SymbolicModel) -> list[int]:
    """The coordinates no input acts on: the rows of the input matrix ``A(q)`` (eq. 8) that are identically zero.

    Two-mass: ``[1]`` (the force acts on ``x1``, the output is ``x2``); inertia wheel and the
    flexible joint: ``[0]``. Empty when every row has an input, e.g. an input that acts on a
    combination of coordinates (the unactuated direction is then not a coordinate).
    """
    A = model.A_sym
    return [i for i in range(model.n) if all(a == 0 for a in A.row(i))]


def _limit_excess(v: FloatArray, limits: tuple[float, float] | None) -> tuple[int | None, float | None]:
    """Samples of ``v`` beyond ``[lo, hi]`` by more than round-off, and the largest excess (``None``: no limits)."""
    if limits is None:
        return None, None
    lo, hi = limits
    f = v[np.isfinite(v)]
    excess = np.maximum(f - hi, lo - f)
    slack = max(1e-9 * max(abs(lo), abs(hi)), 1e-12)
    return int(np.sum(excess > slack)), float(max(0.0, float(excess.max()))) if excess.size else 0.0


def verdict_line(m: dict[str, Any], units: Units | None = None) -> str:
    """One line that says how a run went, from its :func:`compute_metrics`: the verdict in capitals,
    the MPC ticks, the largest output error against the tolerance, the limits' violations and
    whether the error ends inside the tolerance band after the MPC phase (units: ``units``)."""
    pu = units.position if units is not None else ""
    iu = units.input if units is not None else ""

    def q(v: float, unit: str) -> str:
        return f"{v:.4g} {unit}".rstrip()

    head = f"{m['scenario']} / {m['controller']}: "
    parts: list[str] = []
    if m["verdict"] == "diverged":
        head += "DIVERGED" + (f" at t = {m['diverged_at_s']:.4g} s" if m.get("diverged_at_s") is not None else "")
        parts.append("the plant left the system's envelope or the blow-up bound")
    else:
        head += "OK" if m["verdict"] == "ok" else "FAILED"
    parts.append(f"{m['mpc_ticks']} MPC ticks")
    if m.get("max_abs_error") is not None:
        parts.append(f"max |e| {q(m['max_abs_error'], pu)} against the tolerance {q(m['tolerance'], pu)} "
                     f"({m['max_abs_error'] / m['tolerance']:.2g}x)")
    if m.get("output_limits") is not None:
        lo, hi = m["output_limits"]
        n = m["output_limit_violations"]
        parts.append(f"output limits [{lo:g}, {hi:g}] {pu}: " + (
            "no violation" if not n else f"{n} samples beyond, by up to {q(m['output_limit_worst'], pu)}"))
    if m.get("input_limit") is not None:
        n = m["input_limit_violations"]
        parts.append(f"input limit |u| <= {q(m['input_limit'], iu)}: " + (
            "no violation" if not n else f"{n} ticks beyond, by up to {q(m['input_limit_worst'], iu)}"))
    if m["verdict"] != "diverged":
        if m["within_tolerance_after_mpc"]:
            what = ("within the tolerance over the whole run (the MPC never switched on)" if m["mpc_ticks"] == 0
                    else f"within the tolerance after the MPC phase (max |e| {q(m['max_abs_error_after_mpc'], pu)})")
        elif m.get("mpc_on_at_end"):
            what = "the MPC is still on at the end: the error did not return inside the tolerance"
        else:
            after = m.get("max_abs_error_after_mpc")
            what = "outside the tolerance after the MPC phase" + (
                f" (max |e| {q(after, pu)})" if after is not None else "")
        parts.append(what)
    return head + " -- " + "; ".join(parts)


def wall_clock(fn: Any, *args: Any, **kw: Any) -> tuple[Any, float]:
    """Call ``fn`` and return ``(result, seconds)``."""
    t0 = time.perf_counter()
    r = fn(*args, **kw)
    return r, time.perf_counter() - t0
