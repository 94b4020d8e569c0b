"""Hypothesis fuzzing of the public constructors and settings objects (docs/robustness.md R7).

For each constructor, hypothesis draws a random subset of its arguments from a mix of plausible
values and junk (NaN, inf, huge and negative numbers, bools where numbers are expected, floats
where integers are, strings, None, lists). Two properties:

* **named refusal**: every refusal is a ``ValueError`` or ``TypeError`` whose message names one
  of the arguments given (any other exception fails the test);
* **no late failure**: an accepted value does not fail later -- each accepted object is used
  the way the library uses it (an OSQP setup and solve, a few RTI or Algorithm 1 ticks, a few
  fixed-rate ticks on a fake clock, a plant step...), and that use must not raise.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.sparse as sps
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rti_tube as rt
from engine_problems import H_TM, X0_TM, tm_scaling, two_mass_feedforward, two_mass_p2, two_mass_p3, two_mass_reference
from rti_tube.control.gate import MeasurementGate
from rti_tube.errors import SolveError
from rti_tube.qp.osqp_backend import OSQPBackend
from rti_tube.sim.runner import FixedRateRunner
from rti_tube.studies.scenarios import ReferenceSpec, get_scenario

FUZZ = settings(max_examples=100, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
FEW = settings(max_examples=30, deadline=None, database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

JUNK = st.one_of(
    st.none(), st.booleans(), st.integers(-10**12, 10**12), st.sampled_from([2**31, 10**9, -1, 0, 1]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300,
                                                                     2.5, 0.0, -0.0, 1e-300]),
    st.text(max_size=4), st.sampled_from(["1.0", "abc", ""]), st.lists(st.floats(-10, 10), max_size=3),
)


class Mixed:
    """A field's plausible values (``plausible``) and the same mixed with junk (``any``)."""

    def __init__(self, plausible: st.SearchStrategy) -> None:
        self.plausible = plausible
        self.any = st.one_of(plausible, plausible, JUNK)


def mixed(plausible: st.SearchStrategy) -> Mixed:
    return Mixed(plausible)


POS = st.floats(1e-6, 1e3)
NONNEG = st.floats(0.0, 1e3)
SMALL_INT = st.integers(0, 50)
BOOL = st.booleans()


@st.composite
def kwargs_of(draw, fields: dict[str, Mixed]) -> dict:  # type: ignore[no-untyped-def]
    """A random subset of the fields with plausible values; half of the time one of them is junk instead."""
    names = draw(st.lists(st.sampled_from(sorted(fields)), unique=True, max_size=len(fields)))
    kw = {n: draw(fields[n].plausible) for n in names}
    if names and draw(st.booleans()):
        bad = draw(st.sampled_from(names))
        kw[bad] = draw(JUNK)
    return kw


def construct(make, kwargs: dict):  # type: ignore[no-untyped-def]
    """``make(**kwargs)``, or None after a refusal that is a ValueError/TypeError naming one of the arguments."""
    try:
        return make(**kwargs)
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        assert any(name in msg for name in kwargs) or not kwargs, (kwargs, msg)
        return None


# ------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def ff(two_mass):  # type: ignore[no-untyped-def]
    return two_mass_feedforward(two_mass.model)


@pytest.fixture(scope="module")
def small_qp():  # type: ignore[no-untyped-def]
    P = sps.csc_matrix(np.array([[2.0, 0.0], [0.0, 1.0]]))
    A = sps.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0]]))
    return P, np.array([-1.0, 1.0]), A, np.array([-1.0, -2.0]), np.array([1.0, 2.0])


# ------------------------------------------------------------------------------------------ QP settings
OSQP_FIELDS = {
    **{k: mixed(st.floats(1e-9, 1e2)) for k in ("eps_abs", "eps_rel", "eps_prim_inf", "eps_dual_inf", "sigma")},
    "rho": mixed(st.floats(1e-7, 1e7)), "alpha": mixed(st.floats(0.01, 2.5)),
    "max_iter": mixed(st.integers(-5, 5000)), "adaptive_rho": mixed(BOOL),
    "adaptive_rho_interval": mixed(SMALL_INT), "check_termination": mixed(SMALL_INT), "scaling": mixed(st.integers(-2, 200)),
    "polishing": mixed(BOOL), "warm_starting": mixed(BOOL), "time_limit": mixed(NONNEG), "verbose": mixed(st.just(False)),
    "rho_is_vec": mixed(BOOL), "check_dualgap": mixed(BOOL),
}


@FUZZ
@given(kwargs_of(OSQP_FIELDS))
def test_osqp_settings(small_qp, kw: dict) -> None:
    s = construct(rt.OSQPSettings, kw)
    if s is None:
        return
    b = OSQPBackend(s)
    b.setup(*small_qp)            # must not raise: OSQP accepts every accepted setting
    res = b.solve()
    assert res.status in tuple(rt.QPStatus)


SQP_FIELDS = {"max_iter": mixed(st.integers(-2, 40)), "tol": mixed(st.floats(1e-12, 1.5)), "line_search": mixed(BOOL),
              "min_step": mixed(st.floats(1e-9, 1.5)), "reg": mixed(NONNEG), "exact_kkt": mixed(BOOL),
              "restore_tube": mixed(BOOL)}


@FEW
@given(kwargs_of(SQP_FIELDS))
def test_sqp_settings(two_mass, kw: dict) -> None:
    s = construct(rt.SQPSettings, kw)
    if s is None:
        return
    from rti_tube.transcription.transcribe import transcribe

    tr = transcribe(two_mass_p2(two_mass.model, N=5))
    tr.set_state(X0_TM)
    x0 = tr.guess(X0_TM, np.full((5, 1), 7.0))
    s = dataclasses.replace(s, max_iter=min(s.max_iter, 3))
    rt.solve_sqp(tr, x0, s, raise_on_failure=False)     # no exception (a failed solve is a status)


SOLVER_FIELDS = {"reg": mixed(NONNEG), "accept_inaccurate": mixed(BOOL), "exact_kkt": mixed(BOOL),
                 "max_step": mixed(st.floats(1e-3, 1e6)), "reinit_on_failure": mixed(BOOL),
                 "rho_from_estimate": mixed(BOOL)}
FROZEN_FIELDS = {"refresh_tol": mixed(NONNEG), "refresh_every": mixed(SMALL_INT),
                 "hessian": mixed(st.sampled_from(["exact", "frozen"]))}
ITER_FIELDS = {"sqp_iterations": mixed(st.integers(0, 3)), "feedback_max_iter": mixed(st.one_of(st.none(), st.integers(0, 50)))}
PRESOLVE_FIELDS = {"max_iter": mixed(st.one_of(st.none(), st.integers(0, 50))), "correction": mixed(BOOL)}
BUDGET_FIELDS = {"tick": mixed(st.floats(1e-9, 1.0)), "feedback": mixed(st.one_of(st.none(), st.floats(1e-9, 1.0))),
                 "min_iter": mixed(st.integers(0, 10)),
                 "iterations_per_factorization": mixed(st.one_of(st.none(), st.floats(0.1, 10.0)))}
ROW_FIELDS = {"equilibrate": mixed(st.integers(-1, 20)), "merge_terminal": mixed(BOOL)}
STABLE_FIELDS = {"eq_band": mixed(st.floats(1e-6, 1e-2))}


@st.composite
def rti_settings(draw):  # type: ignore[no-untyped-def]
    """RTISettings from fuzzed groups (``None`` when a group refused its arguments, as it must, naming one)."""
    fixed_rho = draw(BOOL)
    solver = construct(rt.SolverSettings, {**draw(kwargs_of(SOLVER_FIELDS)),
                                           "osqp": rt.OSQPSettings(adaptive_rho=not fixed_rho)})
    fj = construct(rt.FrozenJacobian, draw(kwargs_of(FROZEN_FIELDS))) if draw(BOOL) else None
    it = construct(rt.IterationSettings, {**draw(kwargs_of(ITER_FIELDS)), "frozen_jacobian": fj})
    pre = construct(rt.PresolveSettings, draw(kwargs_of(PRESOLVE_FIELDS))) if draw(BOOL) else None
    bud = None
    if draw(BOOL):
        kw = draw(kwargs_of(BUDGET_FIELDS))
        kw.setdefault("tick", 1e-3)
        bud = construct(rt.BudgetSettings, kw)
    stable = construct(rt.StableRows, draw(kwargs_of(STABLE_FIELDS))) if draw(BOOL) else None
    rows = construct(rt.RowSettings, {**draw(kwargs_of(ROW_FIELDS)), "stable_types": stable})
    if solver is None or it is None or rows is None:
        return None
    return construct(rt.RTISettings, {"solver": solver, "iteration": it, "presolve": pre, "budget": bud, "rows": rows,
                                      "capacity": draw(st.integers(1, 8))})


@FUZZ
@given(rti_settings(), st.sampled_from(["p2", "p3"]))
def test_rti_settings(two_mass, s, kind: str) -> None:
    if s is None:
        return
    prob = two_mass_p3(two_mass.design, N=6) if kind == "p3" else two_mass_p2(two_mass.model, N=6)
    ctrl = rt.RTIController(prob, s)
    ctrl.reset(X0_TM, 0.0, U=np.full((6, 1), 7.0))
    for k in range(3):
        u = ctrl.step(X0_TM, k * H_TM)
        assert np.all(np.isfinite(u))


# ------------------------------------------------------------------------------------------ the supervisor
GATE_FIELDS = {"enabled": mixed(BOOL), "q_max": mixed(st.lists(st.floats(0.1, 10.0), min_size=2, max_size=2)),
               "dq_max": mixed(st.lists(st.floats(0.1, 10.0), min_size=2, max_size=2)),
               "accel_bound": mixed(st.one_of(st.none(), POS)), "noise": mixed(st.one_of(st.none(), POS)),
               "max_rejections": mixed(st.integers(0, 20)), "substeps": mixed(st.integers(0, 4))}
SUP_FIELDS = {"tolerance": mixed(POS), "k_m": mixed(st.floats(-3, 3)), "k_a": mixed(st.floats(-3, 3)),
              "c_min": mixed(NONNEG), "mpc_always": mixed(BOOL), "shadow": mixed(BOOL),
              "u_max": mixed(st.one_of(st.none(), POS)), "fallback": mixed(st.sampled_from(["auto", "plan", "ancillary"])),
              "max_failures": mixed(st.integers(0, 5)), "time_tol": mixed(st.floats(0.0, 0.6)),
              "max_time_skip": mixed(st.integers(-1, 3)), "time_confirm": mixed(st.integers(0, 3))}


@FUZZ
@given(kwargs_of(GATE_FIELDS), kwargs_of(SUP_FIELDS), st.lists(st.sampled_from(["ok", "nan", "far", "late"]),
                                                                min_size=4, max_size=4))
def test_supervisor_and_gate_settings(two_mass, ff, gkw: dict, kw: dict, samples: list[str]) -> None:
    g = construct(rt.GateSettings, gkw)
    if g is None:
        return
    kw = {**kw, "gate": g}
    kw.setdefault("tolerance", 0.12)
    s = construct(rt.SupervisorSettings, kw)
    if s is None:
        return
    ctrl = rt.RTIController(two_mass_p3(two_mass.design, N=6))
    # the gate's envelope is sized against the model when the supervisor is built
    sup = _supervisor(ff, ctrl, s, gkw)
    if sup is None:
        return
    sup.reset(X0_TM)
    x = X0_TM.copy()
    for k, what in enumerate(samples):
        xm = {"ok": x, "nan": np.full(4, np.nan), "far": x + 1e6, "late": x}[what]
        t = (k - 3 if what == "late" else k) * H_TM
        u = sup.step(xm, t)
        assert np.all(np.isfinite(u))
        if s.u_max is not None:
            assert np.all(np.abs(u) <= s.u_max)


def _supervisor(ff, ctrl, s, gkw):  # type: ignore[no-untyped-def]
    """The Supervisor, or None after a refusal that names a gate field (an envelope of the wrong size)."""
    try:
        return rt.Supervisor(ff, ctrl, s)
    except ValueError as exc:
        assert any(f"`{k}`" in str(exc) for k in gkw) or "`fallback`" in str(exc), str(exc)
        return None


@FEW
@given(kwargs_of(GATE_FIELDS))
def test_gate_settings_in_a_gate(two_mass, gkw: dict) -> None:
    g = construct(rt.GateSettings, gkw)
    if g is None:
        return
    try:   # the sizes are checked against the model when the gate is built
        gate = MeasurementGate(two_mass.model, g, H_TM, accel_bound=[1.0], noise=[0.01])
    except ValueError as exc:
        assert any(f"`{k}`" in str(exc) for k in gkw), str(exc)
        return
    gate.reset(X0_TM)
    for x in (X0_TM, X0_TM + 1e6, np.full(4, np.nan), X0_TM):
        gate.check(x, np.zeros(1), None, 0.0, 1)
        assert np.all(np.isfinite(gate.x))


RUN_FIELDS = {"period": mixed(st.floats(1e-4, 1.0)), "miss_policy": mixed(st.sampled_from(["hold", "ancillary", "fallback"])),
              "rate_scale": mixed(st.floats(0.01, 10.0)), "spin": mixed(st.floats(0.0, 1e-3)),
              "plant_time": mixed(st.sampled_from(["excluded", "included"])), "u_max": mixed(st.one_of(st.none(), POS))}


class _Ctrl:
    def step(self, x, t):  # type: ignore[no-untyped-def]
        return np.array([math.nan]) if t > 0 else np.array([3.0])


class _Plant:
    class model:  # noqa: N801
        m = 1

    def step(self, u, h):  # type: ignore[no-untyped-def]
        return np.array([float(u[0]), 0.0])


@FEW   # each accepted example runs the fixed-rate runner, whose full garbage collection before the loop costs ~60 ms here
@given(kwargs_of(RUN_FIELDS))
def test_fixed_rate_settings(kw: dict) -> None:
    kw.setdefault("period", 1e-3)
    s = construct(rt.FixedRateSettings, kw)
    if s is None:
        return
    clock = rt.VirtualClock(step=1e-6)
    law = (lambda t, x, n: np.array([1.0])) if s.miss_policy != "hold" else None
    res = FixedRateRunner(_Ctrl(), _Plant(), s, ancillary=law, clock=clock, sleep=clock.sleep).run([0.0, 0.0], 3)
    assert res.log.n == 3 and np.all(np.isfinite(res.log.u[:3]))
    if s.u_max is not None:
        assert np.all(np.abs(res.log.u[:3]) <= s.u_max)


# ------------------------------------------------------------------------------------------ problems
@FUZZ
@given(kwargs_of({"N": mixed(st.integers(0, 12)), "h": mixed(POS), "mode": mixed(st.sampled_from(["receding", "shrinking"]))}))
def test_horizon(kw: dict) -> None:
    construct(rt.Horizon, {**{"N": 5, "h": 0.1}, **kw})


@FUZZ
@given(kwargs_of({"values": mixed(st.lists(st.floats(-5, 5), min_size=2, max_size=6)), "h": mixed(POS),
                  "t0": mixed(st.floats(-10, 10))}))
def test_reference(kw: dict) -> None:
    ref = construct(rt.Reference, {"values": [0.0, 1.0], "h": 0.1, **kw})
    if ref is None:
        return
    out = np.zeros((3, ref.ny))
    ref.window_into(ref.index_of(ref.t0 + ref.h), out)
    assert np.all(np.isfinite(ref(ref.t0 + 0.5 * ref.h)))


@FUZZ
@given(kwargs_of({"variables": mixed(st.dictionaries(st.sampled_from(["q", "dq", "u", 1]), mixed(POS).any, max_size=3)),
                  "default": mixed(POS), "rows": mixed(st.sampled_from(["auto", "none"])),
                  "objective": mixed(st.one_of(st.none(), POS))}))
def test_scaling(kw: dict) -> None:
    sc = construct(rt.Scaling, kw)
    if sc is not None:
        assert sc.of("q") > 0.0


P3_FIELDS = {"R": mixed(NONNEG), "gamma_obj": mixed(NONNEG), "alpha_min": mixed(st.floats(1e-6, 0.1)),
             "kv_margin": mixed(st.floats(0.0, 0.5)), "c_max": mixed(st.one_of(st.none(), POS)),
             "fixed_alpha": mixed(st.one_of(st.none(), st.floats(1e-4, 1.0))),
             "terminal": mixed(st.sampled_from(["hard", "soft"])), "terminal_weight": mixed(NONNEG),
             "min_hard_nodes": mixed(st.integers(0, 8)), "predict_disturbance": mixed(BOOL),
             "pseudo_acceleration": mixed(st.sampled_from(["reset", "carry"])),
             "prediction": mixed(st.sampled_from(["nominal", "policy"])), "k_m": mixed(st.floats(-2, 2)),
             "k_a": mixed(st.floats(-2, 2)), "tracking_Q": mixed(NONNEG), "u_max": mixed(st.one_of(st.none(), POS)),
             "y_limits": mixed(st.one_of(st.none(), st.tuples(st.floats(-3, 1), st.floats(1.2, 3)))),
             "limit_weight": mixed(st.one_of(st.none(), POS)), "tightening_eta": mixed(POS),
             "rho_inf": mixed(st.floats(-0.5, 1.5))}


@FEW
@given(kwargs_of(P3_FIELDS))
def test_tube_mpc_problem(two_mass, kw: dict) -> None:
    base = dict(design=two_mass.design, reference=two_mass_reference(), horizon=rt.Horizon(N=6, h=H_TM),
                scaling=tm_scaling())
    prob = construct(rt.TubeMPCProblem, {**base, **kw})
    if prob is None:
        return
    ctrl = rt.RTIController(prob)
    ctrl.reset(X0_TM, 0.0, U=np.full((6, 1), 7.0))
    for k in range(2):
        assert np.all(np.isfinite(ctrl.step(X0_TM, k * H_TM)))


P2_FIELDS = {"Q": mixed(NONNEG), "R": mixed(NONNEG), "terminal": mixed(st.sampled_from(["hard", "soft"])),
             "terminal_weight": mixed(NONNEG), "min_hard_nodes": mixed(st.integers(0, 8)),
             "input_cost": mixed(st.sampled_from(["rate", "level"])), "u_max": mixed(st.one_of(st.none(), POS)),
             "pseudo_acceleration": mixed(st.sampled_from(["reset", "carry"])), "rho_inf": mixed(st.floats(-0.5, 1.5))}


@FEW
@given(kwargs_of(P2_FIELDS))
def test_baseline_mpc_problem(two_mass, kw: dict) -> None:
    base = dict(model=two_mass.model, reference=two_mass_reference(), horizon=rt.Horizon(N=6, h=H_TM),
                scaling=tm_scaling())
    prob = construct(rt.BaselineMPCProblem, {**base, **kw})
    if prob is None:
        return
    ctrl = rt.RTIController(prob)
    ctrl.reset(X0_TM, 0.0, U=np.full((6, 1), 7.0))
    assert np.all(np.isfinite(ctrl.step(X0_TM, 0.0)))


@FEW
@given(kwargs_of({"Q": mixed(POS), "R": mixed(POS), "ic": mixed(st.sampled_from(["fixed", "free"])),
                  "x0": mixed(st.lists(st.floats(-2, 2), min_size=4, max_size=4)), "rho_inf": mixed(st.floats(-0.5, 1.5))}))
def test_feedforward_problem(two_mass, kw: dict) -> None:
    kw.setdefault("x0", X0_TM)
    prob = construct(rt.FeedforwardProblem, {"model": two_mass.model, "reference": rt.Reference(
        two_mass_reference().values[:9], H_TM), "scaling": tm_scaling(), **kw})
    if prob is None:
        return
    try:
        ff = rt.solve_feedforward(prob)
    except SolveError:   # an offline solve that does not converge says so (documented), it does not crash
        return
    assert np.all(np.isfinite(ff.u))


@FUZZ
@given(kwargs_of({"kind": mixed(st.sampled_from(["matched", "adaptive"])), "bound": mixed(POS), "eta": mixed(POS),
                  "tau": mixed(POS)}))
def test_tube_settings(two_mass, kw: dict) -> None:
    ts = construct(rt.TubeSettings, kw)
    if ts is None:
        return
    d = two_mass.design.with_params(tube_bound=ts.bound, tube_eta=ts.eta, tube_tau=ts.tau)
    d.u_ida(X0_TM, alpha=0.1, c=0.5)


# ------------------------------------------------------------------------------------------ models, plant, observer
@FUZZ
@given(kwargs_of({k: mixed(st.floats(0.1, 10.0)) for k in ("m1", "m2", "k1", "k2", "k3", "b")}))
def test_model_parameters(two_mass, kw: dict) -> None:
    m = construct(two_mass.model.with_params, kw)
    if m is not None:
        assert np.all(np.isfinite(m.acceleration(X0_TM[:2], X0_TM[2:], [1.0])))


@FUZZ
@given(kwargs_of({"k_v": mixed(st.floats(0.01, 5.0)), "tube_bound": mixed(POS)}))
def test_design_parameters(two_mass, kw: dict) -> None:
    d = construct(two_mass.design.with_params, kw)
    if d is not None:
        d.u_ida(X0_TM)


@FUZZ
@given(kwargs_of({"delta": mixed(st.lists(st.floats(-1, 1), min_size=2, max_size=2)),
                  "integrator": mixed(st.sampled_from(["Radau", "DOP853", "genalpha"])), "rtol": mixed(st.floats(1e-10, 1e-3)),
                  "atol": mixed(st.floats(1e-12, 1e-3)), "rho_inf": mixed(st.floats(-0.5, 1.5)),
                  "substeps": mixed(st.integers(0, 5))}))
def test_plant(two_mass, kw: dict) -> None:
    plant = construct(lambda **k: rt.Plant(two_mass.plant_model, **k), kw)
    if plant is None:
        return
    plant.reset(X0_TM)
    assert np.all(np.isfinite(plant.step([1.0], 0.05)))


@FUZZ
@given(kwargs_of({"gamma": mixed(st.floats(0.1, 10.0)), "kind": mixed(st.sampled_from(["identity", "adjugate"]))}),
       kwargs_of({"include_damping": mixed(BOOL)}))
def test_observer(two_mass, gkw: dict, okw: dict) -> None:
    G = construct(lambda **k: rt.observer_gain(two_mass.model, **k), {"gamma": 1.0, **gkw})
    if G is None:
        return
    obs = construct(lambda **k: rt.DisturbanceObserver(two_mass.model, G, **k), okw)
    if obs is None:
        return
    obs.reset(X0_TM)
    assert np.all(np.isfinite(obs.update(X0_TM, np.zeros(1), X0_TM, H_TM)))


# ------------------------------------------------------------------------------------------ scenarios, systems
SCENARIO_FIELDS = {
    "tf": mixed(st.floats(1.0, 30.0)), "n_intervals": mixed(st.integers(0, 60)), "tolerance": mixed(POS),
    "k_v": mixed(st.one_of(st.none(), POS)), "tube_bound": mixed(st.one_of(st.none(), POS)),
    "disturbance": mixed(st.lists(st.floats(-1, 1), max_size=3)), "k_m": mixed(st.floats(-2, 2)),
    "k_a": mixed(st.floats(-2, 2)), "R": mixed(NONNEG), "gamma_obj": mixed(NONNEG), "alpha_min": mixed(st.floats(1e-5, 0.1)),
    "ff_Q": mixed(NONNEG), "ff_R": mixed(NONNEG), "ff_ic": mixed(st.sampled_from(["fixed", "free"])),
    "p2_Q": mixed(NONNEG), "p2_R": mixed(NONNEG), "fixed_alpha": mixed(st.floats(1e-5, 1.0)),
    "observer_gamma": mixed(NONNEG), "inner_substeps": mixed(st.integers(0, 5)),
    "horizon": mixed(st.sampled_from(["shrinking", "receding"])), "N_receding": mixed(st.integers(0, 80)),
    "blowup_bound": mixed(POS), "plant_integrator": mixed(st.sampled_from(["Radau", "DOP853"])),
    "u_max": mixed(st.one_of(st.none(), POS)), "terminal": mixed(st.sampled_from(["hard", "soft"])),
    "x0": mixed(st.lists(st.floats(-2, 2), min_size=4, max_size=4)), "name": mixed(st.text(max_size=4)),
    "notes": mixed(st.tuples(st.text(max_size=3))),
}


@FUZZ
@given(kwargs_of(SCENARIO_FIELDS))
def test_scenario(kw: dict) -> None:
    sc = construct(get_scenario("two_mass").with_, kw)
    if sc is None:
        return
    ref = sc.sampled_reference()
    assert ref.K == sc.n_intervals + 1 and sc.h > 0.0
    if sc.horizon == "receding":
        assert sc.N_receding <= sc.n_intervals + 1


@pytest.mark.slow
@settings(max_examples=8, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(kwargs_of({k: SCENARIO_FIELDS[k] for k in ("k_m", "k_a", "R", "gamma_obj", "alpha_min", "fixed_alpha",
                                                   "observer_gamma", "u_max", "horizon", "N_receding", "terminal",
                                                   "tolerance", "k_v")}))
def test_an_accepted_scenario_builds_and_runs(kw: dict) -> None:
    """No accepted Scenario fails when it is built, wired and stepped (a short grid keeps P1 cheap)."""
    from rti_tube.studies.experiment import build, wire

    sc = construct(get_scenario("two_mass").with_(tf=3.0, n_intervals=12).with_, kw)
    if sc is None:
        return
    st_ = build(sc)
    for controller in ("p3", "p3_fixed_alpha", "p2"):
        loop = wire(st_, controller, mpc_always=True)
        x = loop.plant.reset(np.asarray(sc.x0))
        loop.supervisor.reset(x)
        for k in range(3):
            u = loop.supervisor.step(x, k * sc.h)
            assert np.all(np.isfinite(u))
            x = loop.plant.step(u, sc.h)


@FUZZ
@given(kwargs_of({"kind": mixed(st.sampled_from(["pchip", "linear", "pulse", "smoothstep"])),
                  "times": mixed(st.lists(st.floats(-5, 40), min_size=2, max_size=4).map(sorted)),
                  "values": mixed(st.lists(st.floats(-2, 2), min_size=2, max_size=4))}))
def test_reference_spec(kw: dict) -> None:
    kw.setdefault("times", (0.0, 1.0))
    kw.setdefault("values", (0.0, 1.0))
    kw.setdefault("kind", "linear")
    spec = construct(ReferenceSpec, kw)
    if spec is not None:
        spec.covers(0.0, 1.0)
        assert np.all(np.isfinite(spec(np.asarray(spec.times))))


@FUZZ
@given(mixed(st.lists(st.floats(0.1, 10.0), max_size=2)).any, mixed(st.lists(st.floats(0.1, 10.0), max_size=2)).any,
       kwargs_of({k: mixed(st.text(max_size=3)) for k in ("position", "velocity", "input", "coordinate", "output")}))
def test_envelope_units_and_system(q_max, dq_max, units: dict) -> None:  # type: ignore[no-untyped-def]
    env = construct(rt.Envelope, {"q_max": q_max, "dq_max": dq_max})
    u = construct(rt.Units, units)
    if env is None or u is None:
        return
    env.contains(np.zeros(2 * (len(env.q_max) or len(env.dq_max) or 1)))
    base = get_scenario("two_mass").system_def
    construct(lambda **k: rt.System(name="s", model=base.model, design=base.design, **k),
              {"envelope": env, "units": u})


@FUZZ
@given(kwargs_of({"capacity": mixed(st.integers(1, 100))}), mixed(st.sampled_from(["p3"])).any)
def test_controller_and_supervisor_constructors(two_mass, ff, skw: dict, problem) -> None:  # type: ignore[no-untyped-def]
    prob = two_mass_p3(two_mass.design, N=6) if problem == "p3" else problem
    ctrl = construct(lambda **k: rt.RTIController(**k), {"problem": prob})
    if ctrl is None:
        return
    sup = construct(lambda **k: rt.Supervisor(ff, ctrl, rt.SupervisorSettings(tolerance=0.1), **k), skw)
    if sup is None:
        return
    sup.reset(X0_TM)
    for k in range(3):      # a log that is full grows
        assert np.all(np.isfinite(sup.step(X0_TM, k * H_TM)))
