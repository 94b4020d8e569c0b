"""The safety layer, piece by piece (docs/robustness.md R1-R7): gate, time contract, transactions, fallback, limits.

Each test states the behaviour the issue asked for and checks it on a small loop; the randomized
campaign over both examples is ``tests/faults``.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rti_tube as rt
from engine_problems import H_TM, X0_TM, two_mass_feedforward, two_mass_p3
from rti_tube.control.supervisor import TickEvent
from rti_tube.sim.runner import FixedRateRunner, FixedRateSettings


@pytest.fixture(scope="module")
def ff(two_mass):  # type: ignore[no-untyped-def]
    return two_mass_feedforward(two_mass.model)


def supervisor(two_mass, ff, **kw):  # type: ignore[no-untyped-def]
    kw.setdefault("tolerance", 1e-9)
    kw.setdefault("mpc_always", True)
    return rt.Supervisor(ff, rt.RTIController(two_mass_p3(two_mass.design, N=8)), rt.SupervisorSettings(**kw))


def run(sup, plant, n, *, sample=None, time=None):  # type: ignore[no-untyped-def]
    """``n`` ticks; ``sample(k, x)`` / ``time(k, t)`` may corrupt what the supervisor sees."""
    x = plant.reset(X0_TM)
    sup.reset(x)
    us = []
    for k in range(n):
        t = k * H_TM
        u = sup.step(sample(k, x) if sample else x, time(k, t) if time else t)
        us.append(u.copy())
        x = plant.step(u, H_TM)
    return np.array(us)


# ------------------------------------------------------------------------------------------ the issue's settings
@pytest.mark.parametrize("make, name", [
    (lambda: rt.IterationSettings(sqp_iterations=math.nan), "sqp_iterations"),
    (lambda: rt.SolverSettings(reg=math.nan), "reg"),
    (lambda: rt.RowSettings(equilibrate=10**9), "equilibrate"),
    (lambda: rt.RTISettings(capacity=True), "capacity"),
    (lambda: rt.OSQPSettings(max_iter=math.inf), "max_iter"),
    (lambda: rt.OSQPSettings(polishing=0.5), "polishing"),
    (lambda: rt.OSQPSettings(scaling=10**9), "scaling"),
    (lambda: rt.Horizon(N=5, h="1.0"), "h"),
    (lambda: rt.Horizon(N=True, h=0.1), "N"),
    (lambda: rt.Reference([0.0, 1.0], h=0.1, t0=math.nan), "t0"),
    (lambda: rt.SQPSettings(max_iter=2.5), "max_iter"),
    (lambda: rt.SupervisorSettings(tolerance=0.1, mpc_always=1), "mpc_always"),
    (lambda: rt.FixedRateSettings(period=1e-3, spin=math.inf), "spin"),
])
def test_the_issues_settings_are_refused_naming_the_field(make, name: str) -> None:
    with pytest.raises(rt.SettingsError, match=f"`{name}`"):
        make()


def test_the_issues_scenario_fields_are_refused_naming_the_field() -> None:
    from rti_tube.studies.scenarios import get_scenario

    sc = get_scenario("two_mass")
    with pytest.raises(rt.SettingsError, match="`observer_gamma` must be finite"):
        sc.with_(observer_gamma=math.nan)
    with pytest.raises(rt.SettingsError, match=r"`n_intervals` must be an integer, got 2\.5"):
        sc.with_(n_intervals=2.5)
    with pytest.raises(rt.SettingsError, match="`disturbance` must have length 2"):
        sc.with_(disturbance=(1.0, 0.0, 0.0))


# ------------------------------------------------------------------------------------------ usage errors
def test_a_wrong_call_order_is_a_usage_error(two_mass, ff) -> None:
    assert issubclass(rt.UsageError, rt.RtiTubeError) and not issubclass(rt.UsageError, ValueError)
    ctrl = rt.RTIController(two_mass_p3(two_mass.design, N=8))
    with pytest.raises(rt.UsageError, match="reset"):
        ctrl.step(X0_TM, 0.0)
    sup = rt.Supervisor(ff, ctrl, rt.SupervisorSettings(tolerance=0.1))
    with pytest.raises(rt.UsageError, match="reset"):
        sup.step(X0_TM, 0.0)
    sup.reset(X0_TM)
    with pytest.raises(rt.UsageError, match="length 4"):
        sup.step(np.zeros(3), 0.0)
    with pytest.raises(rt.UsageError, match="`t`"):
        sup.step(X0_TM, "now")
    assert sup.log.n == 0        # a usage error leaves no trace


# ------------------------------------------------------------------------------------------ the measurement gate (R1)
def test_gate_threshold_is_noise_plus_what_an_unmodelled_acceleration_explains(two_mass) -> None:
    g = rt.MeasurementGate(two_mass.model, rt.GateSettings(), H_TM, accel_bound=[2.0], noise=[0.01])
    x1 = np.zeros(4)
    thr = np.r_[np.full(2, 0.01 + 2.0 * H_TM**2 / 2), np.full(2, 0.01 + 2.0 * H_TM)]
    for i in range(4):
        for f, ok in ((0.99, True), (1.01, False)):
            g.reset(X0_TM)
            g.check(X0_TM, np.zeros(1), None, 0.0, 1)
            g.predict_into(X0_TM, np.zeros(1), None, 0.0, H_TM, x1)
            e = np.zeros(4)
            e[i] = f * thr[i]
            status = g.check(x1 + e, np.zeros(1), None, 0.0, 1)
            assert (status is rt.GateStatus.ACCEPTED) is ok, (i, f, g.ratio)
            assert g.ratio == pytest.approx(f, rel=1e-6)
            np.testing.assert_allclose(g.x, x1 + e if ok else x1, atol=1e-12)   # rejected: the prediction


def test_a_rejected_sample_leaves_the_observer_alone_and_the_input_unmoved(two_mass, ff) -> None:
    """The prediction replaces the sample; the estimate is not updated from it; the input stays where it was."""
    plant = rt.Plant(two_mass.plant_model)
    obs = rt.DisturbanceObserver(two_mass.model, rt.observer_gain(two_mass.model, 1.0))
    ref = supervisor(two_mass, ff)
    u_ref = run(ref, plant, 8)
    sup = rt.Supervisor(ff, rt.RTIController(two_mass_p3(two_mass.design, N=8)),
                        rt.SupervisorSettings(tolerance=1e-9, mpc_always=True), observer=obs)
    seen = {}

    def sample(k, x):  # type: ignore[no-untyped-def]
        if k == 5:
            seen["dtil"] = sup.log.dtil[4].copy()
            seen["x"] = x.copy()
            return x + np.array([0.0, 50.0, 0.0, 0.0])
        return x

    run(sup, plant, 8, sample=sample)
    assert sup.log.events[5] & TickEvent.SAMPLE_INCONSISTENT
    np.testing.assert_array_equal(sup.log.dtil[5], seen["dtil"])      # not updated from the rejected sample
    np.testing.assert_allclose(sup.log.x[5], seen["x"], atol=0.05)      # the prediction, not the 50 m outlier
    # without an observer: the input at the rejected tick is the fault-free one to within the prediction error
    sup2 = supervisor(two_mass, ff)
    u = run(sup2, plant, 8, sample=lambda k, x: x + np.array([0.0, 50.0, 0.0, 0.0]) if k == 5 else x)
    assert abs(u[5, 0] - u_ref[5, 0]) < 1e-2 * max(1.0, abs(u_ref[5, 0]))


def test_an_accepted_sample_moves_the_input_by_at_most_the_law_times_the_threshold(two_mass, ff) -> None:
    """k_m = k_a = 1: the policy is the IDA-PBC law, gain K; a sample just inside the gate moves u by <= |K_i| thr_i."""
    plant = rt.Plant(two_mass.plant_model)
    u_ref = run(supervisor(two_mass, ff), plant, 6)
    _, _, _, K = rt.linearize_closed_loop(two_mass.design, two_mass.model)
    g = supervisor(two_mass, ff).gate
    thr = np.r_[g.noise[:2] + g.accel * H_TM**2 / 2, g.noise[2:] + g.accel * H_TM]
    for i in range(4):
        e = np.zeros(4)
        e[i] = 0.98 * thr[i]
        sup = supervisor(two_mass, ff)
        u = run(sup, plant, 6, sample=lambda k, x, e=e: x + e if k == 4 else x)
        assert not sup.log.events[4] & TickEvent.rejected_sample()
        assert abs(u[4, 0] - u_ref[4, 0]) <= 1.1 * abs(K[0, i]) * thr[i] + 1e-9, (i, u[4, 0] - u_ref[4, 0])


def test_a_burst_of_outliers_is_not_let_in_one_by_one(two_mass, ff) -> None:
    """Dead reckoning widens the threshold; a sample it admits must also agree with the sample before it."""
    plant = rt.Plant(two_mass.plant_model)
    rng = np.random.default_rng(3)
    offsets = {k: rng.choice([-1, 1], 4) * rng.uniform(0.3, 2.0, 4) for k in range(6, 11)}
    sup = supervisor(two_mass, ff)
    run(sup, plant, 16, sample=lambda k, x: x + offsets[k] if k in offsets else x)
    ev = sup.log.events[: sup.log.n]
    assert all(ev[k] & TickEvent.rejected_sample() for k in offsets), [str(TickEvent(int(e))) for e in ev]
    assert not any(ev[k] & TickEvent.rejected_sample() for k in range(12, 16))


def test_a_long_run_of_rejections_is_reported_loudly(two_mass, ff, caplog) -> None:
    plant = rt.Plant(two_mass.plant_model)
    sup = supervisor(two_mass, ff, gate=rt.GateSettings(max_rejections=3))
    with caplog.at_level(logging.WARNING, logger="rti_tube"):
        run(sup, plant, 12, sample=lambda k, x: np.full(4, np.nan) if 2 <= k < 8 else x)
    ev = sup.log.events[: sup.log.n]
    lost = [k for k in range(12) if ev[k] & TickEvent.SENSOR_LOST]
    assert lost == [5, 6, 7]                       # the 4th, 5th and 6th rejection in a row
    assert sup.gate.lost_events == 1 and not sup.sensor_lost
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("sensor lost" in m for m in msgs) == 1 and sum("re-synchronized" in m for m in msgs) == 1
    assert np.all(np.isfinite(sup.log.u_applied[: sup.log.n]))


def test_the_envelope_comes_from_the_system(inertia_wheel) -> None:
    from rti_tube.studies.experiment import build, wire
    from rti_tube.studies.scenarios import get_scenario

    sc = get_scenario("inertia_wheel").with_(tf=0.02, n_intervals=16)
    sup = wire(build(sc), "p3").supervisor
    assert sup.gate.q_max[0] == pytest.approx(math.pi / 2) and math.isinf(sup.gate.q_max[1])
    x = np.asarray(sc.x0)
    sup.reset(x)
    sup.step(x, 0.0)
    sup.step(np.array([2.0, 0.01, 0.0, 0.0]), sc.h)   # q1 beyond pi/2: implausible
    assert sup.log.events[1] & TickEvent.SAMPLE_OUTSIDE_ENVELOPE


# ------------------------------------------------------------------------------------------ the time contract (R2)
def test_time_contract(two_mass, ff) -> None:
    plant = rt.Plant(two_mass.plant_model)
    u_ref = run(supervisor(two_mass, ff), plant, 12)
    cases = {
        "off_grid": (lambda k, t: t + 0.3 * H_TM if k == 4 else t, TickEvent.TIME_OFF_GRID),
        "ahead": (lambda k, t: t + 10 * H_TM if k == 4 else t, TickEvent.TIME_REJECTED),
        "behind": (lambda k, t: t - 3 * H_TM if k == 4 else t, TickEvent.TIME_REJECTED),
        "nan": (lambda k, t: math.nan if k == 4 else t, TickEvent.TIME_REJECTED),
        "inf": (lambda k, t: math.inf if k == 4 else t, TickEvent.TIME_REJECTED),
    }
    for name, (time, event) in cases.items():
        sup = supervisor(two_mass, ff)
        u = run(sup, plant, 12, time=time)
        assert sup.log.events[4] & event, name
        assert list(sup.log.k[:12]) == list(range(12)), name          # served on the supervisor's own count
        np.testing.assert_allclose(u, u_ref, rtol=1e-6, atol=1e-9, err_msg=name)   # no 11x input, nothing raised


def test_a_clock_that_stays_ahead_is_adopted(two_mass, ff) -> None:
    """From tick 4 on the caller's clock is 10 ticks ahead: tick 4 is served as 4, tick 5 confirms the new clock."""
    plant = rt.Plant(two_mass.plant_model)
    sup = supervisor(two_mass, ff)
    run(sup, plant, 8, time=lambda k, t: t + 10 * H_TM if k >= 4 else t)
    assert list(sup.log.k[:8]) == [0, 1, 2, 3, 4, 15, 16, 17]
    assert sup.log.events[4] & TickEvent.TIME_REJECTED and sup.log.events[5] & TickEvent.TIME_RESYNC
    sup = supervisor(two_mass, ff, max_time_skip=2)
    run(sup, plant, 6, time=lambda k, t: t + 2 * H_TM if k >= 3 else t)
    assert list(sup.log.k[:6]) == [0, 1, 2, 5, 6, 7] and sup.log.events[3] & TickEvent.TIME_SKIPPED


def test_rti_controller_time_and_state_faults_do_not_raise(two_mass) -> None:
    ctrl = rt.RTIController(two_mass_p3(two_mass.design, N=8))
    ctrl.reset(X0_TM, 0.0, U=np.full((8, 1), 7.0))
    ctrl.step(X0_TM, 0.0)
    ctrl.step(X0_TM, H_TM)
    u = ctrl.u.copy()
    for t in (0.0, math.nan, math.inf):
        np.testing.assert_array_equal(ctrl.step(X0_TM, t), u)
        assert ctrl.status is rt.RTIStatus.BAD_TIME
    u2 = ctrl.step(np.full(4, np.nan), 2 * H_TM)
    assert ctrl.status is rt.RTIStatus.BAD_STATE and np.all(np.isfinite(u2))
    ctrl.step(X0_TM, 3 * H_TM)
    assert ctrl.status in (rt.RTIStatus.OK, rt.RTIStatus.INACCURATE)


# ------------------------------------------------------------------------------------------ iterates, transactions (R3, R6)
def test_a_negative_alpha_ok_solution_does_not_brick_the_supervisor(two_mass, ff) -> None:
    from rti_tube.studies.faults import FaultyBackend

    sup = supervisor(two_mass, ff)
    ctrl = sup.ctrl
    fb = FaultyBackend(ctrl.engine.backend, np.random.default_rng(0))
    fb.attach(ctrl)
    fb.value = 0.045
    ctrl.engine.backend = fb
    plant = rt.Plant(two_mass.plant_model)
    x = plant.reset(X0_TM)
    sup.reset(x)
    a_min = ctrl.tr.problem.alpha_min
    for k in range(10):
        fb.fault = "negative_alpha" if k in (3, 4) else None
        u = sup.step(x, k * H_TM)
        assert np.all(np.isfinite(u))
        # the injected plans are projected exactly; solved ones hold the bounds to the QP's tolerance (R3)
        tol = 0.0 if k in (3, 4) else 1e-3
        assert ctrl.tr.node_values(ctrl.plan, "alpha").min() >= a_min * (1 - tol)
        assert ctrl.tr.node_values(ctrl.plan, "c").min() >= -tol
        assert sup.log.alpha[k] >= a_min * (1 - tol) and sup.log.c[k] >= 0.0
        x = plant.step(u, H_TM)
    assert fb.injected >= 2 and sup.faults == 0


@settings(max_examples=300, deadline=None)
@given(*(st.floats(allow_nan=True, allow_infinity=True) for _ in range(5)),
       st.one_of(st.just(math.inf), st.floats(0.0, 1e6)))
def test_the_width_update_never_raises(c, h, drive, alpha, w2, cap) -> None:  # type: ignore[no-untyped-def]
    out = rt.tube_width_step(c, h, drive, alpha, w2, cap)
    assert out >= 0.0 and out <= cap
    if math.isfinite(c):
        assert math.isfinite(out)


def test_step_is_transactional(two_mass, ff, monkeypatch) -> None:
    """An exception inside the tick restores the state and returns the fallback; the next tick carries on."""
    obs = rt.DisturbanceObserver(two_mass.model, rt.observer_gain(two_mass.model, 1.0))
    sup = rt.Supervisor(ff, rt.RTIController(two_mass_p3(two_mass.design, N=8)),
                        rt.SupervisorSettings(tolerance=1e-9, mpc_always=True), observer=obs)
    plant = rt.Plant(two_mass.plant_model)
    x = plant.reset(X0_TM)
    sup.reset(x)
    for k in range(4):
        x = plant.step(sup.step(x, k * H_TM), H_TM)
    before = (sup._c, sup._alpha, sup._k_last, sup.gate.since, sup.log.n - 1,
              obs.delta_hat.copy(), sup._dtil.copy(), np.array(sup.gate.last))
    real = sup._law.u_ida      # the law of the tick (fused kernels, control/fastlaw.py)

    def boom(*a, **k):  # type: ignore[no-untyped-def]
        raise FloatingPointError("injected")

    monkeypatch.setattr(sup._law, "u_ida", boom)
    u = sup.step(x, 4 * H_TM)
    monkeypatch.setattr(sup._law, "u_ida", real)
    after = (sup._c, sup._alpha, sup._k_last - 1, sup.gate.since, sup.log.n - 2,
             obs.delta_hat.copy(), sup._dtil.copy(), np.array(sup.gate.last))
    for a, b in zip(before, after):
        np.testing.assert_array_equal(a, b)        # the same state (the tick counts as served)
    assert not sup.active                          # the controller is re-initialized at its next tick
    assert sup.log.events[4] & TickEvent.FAULT and sup.log.events[4] & TickEvent.FALLBACK
    assert "injected" in (sup.last_fault or "") and sup.faults == 1
    assert np.all(np.isfinite(u))
    x = plant.step(u, H_TM)
    for k in range(5, 8):
        x = plant.step(sup.step(x, k * H_TM), H_TM)
        assert not sup.log.events[k] & TickEvent.FAULT
    assert sup.log.used_mpc[5]


# ------------------------------------------------------------------------------------------ the actuator (R5)
def test_the_returned_input_is_always_inside_u_max_and_saturation_is_logged(two_mass, ff) -> None:
    plant = rt.Plant(two_mass.plant_model)
    sup = supervisor(two_mass, ff, u_max=4.0)
    u = run(sup, plant, 10)
    assert np.max(np.abs(u)) <= 4.0
    sat = sup.log.events[: sup.log.n] & TickEvent.SATURATED
    assert sat.any() and sup.saturations == int(np.count_nonzero(sat))
    # the controller's own limit applies too (the smaller of the two)
    prob = two_mass_p3(two_mass.design, N=8, u_max=6.0, terminal="soft")
    s2 = rt.Supervisor(ff, rt.RTIController(prob), rt.SupervisorSettings(tolerance=1e-9, mpc_always=True))
    assert s2.u_max == 6.0


def test_the_log_grows_past_its_capacity(two_mass, ff) -> None:
    sup = rt.Supervisor(ff, None, rt.SupervisorSettings(tolerance=0.1), capacity=2)
    sup.reset(X0_TM)
    for k in range(7):
        sup.step(X0_TM, k * H_TM)
    assert sup.log.n == 7 and list(sup.log.k[:7]) == list(range(7))


# ------------------------------------------------------------------------------------------ the runner (R5)
class _Plant:
    class model:  # noqa: N801
        m = 1

    def __init__(self) -> None:
        self.inputs: list[float] = []

    def step(self, u, h):  # type: ignore[no-untyped-def]
        self.inputs.append(float(u[0]))
        return np.array([len(self.inputs), 0.0])


class _Ctrl:
    def __init__(self, fail: dict[int, object]) -> None:
        self.fail = fail
        self.k = 0
        self.applied: list[float] = []

    def step(self, x, t):  # type: ignore[no-untyped-def]
        k = self.k
        self.k += 1
        f = self.fail.get(k)
        if isinstance(f, BaseException):
            raise f
        return np.array([math.nan]) if f == "nan" else np.array([10.0 + k])

    def input_applied(self, u):  # type: ignore[no-untyped-def]
        self.applied.append(float(u[0]))


def test_the_runner_keeps_its_log_through_controller_faults() -> None:
    clock = rt.VirtualClock()
    ctrl = _Ctrl({2: RuntimeError("boom"), 4: "nan"})
    plant = _Plant()
    res = FixedRateRunner(ctrl, plant, FixedRateSettings(period=1e-3, spin=0.0, u_max=12.5), clock=clock,
                          sleep=clock.sleep).run([0.0, 0.0], 6, u0=[-1.0])
    assert res.log.n == 6 and res.stop_reason is None
    assert res.log.fault[:6].tolist() == [False, False, True, False, True, False]
    # the hold policy: a faulty tick holds the last input; u_max clips 13 and 15 to 12.5
    assert plant.inputs == [10.0, 11.0, 11.0, 12.5, 12.5, 12.5]
    assert res.log.saturated[:6].tolist() == [False, False, False, True, False, True]
    assert ctrl.applied == plant.inputs          # the controller is told what the plant received
    assert res.summary.faults == 2 and res.summary.saturations == 2


def test_a_usage_error_leaves_the_runner_with_the_run_so_far() -> None:
    clock = rt.VirtualClock()
    runner = FixedRateRunner(_Ctrl({3: rt.UsageError("wrong order")}), _Plant(), FixedRateSettings(period=1e-3, spin=0.0),
                             clock=clock, sleep=clock.sleep)
    with pytest.raises(rt.UsageError) as info:
        runner.run([0.0, 0.0], 6, u0=[0.0])
    assert info.value.partial_result.log.n == 3


def test_a_raising_fallback_law_holds_the_input() -> None:
    clock = rt.VirtualClock()

    def law(t, x, n):  # type: ignore[no-untyped-def]
        raise RuntimeError("the law failed too")

    plant = _Plant()
    res = FixedRateRunner(_Ctrl({1: RuntimeError("boom")}), plant,
                          FixedRateSettings(period=1e-3, spin=0.0, miss_policy="ancillary"), ancillary=law, clock=clock,
                          sleep=clock.sleep).run([0.0, 0.0], 3, u0=[0.0])
    assert plant.inputs == [10.0, 10.0, 12.0] and res.log.fault[1]


# ------------------------------------------------------------------------------------------ the QP backend
def test_bad_qp_data_never_reaches_osqp(capfd) -> None:
    import scipy.sparse as sps

    from rti_tube.qp.osqp_backend import OSQPBackend

    b = OSQPBackend()
    P = sps.csc_matrix(np.eye(2))
    A = sps.csc_matrix(np.eye(2))
    b.setup(P, np.zeros(2), A, -np.ones(2), np.ones(2))
    with pytest.raises(rt.SolveError, match="`q` has a NaN"):
        b.update(q=np.array([0.0, math.nan]))
    with pytest.raises(rt.SolveError, match="`Ax`"):
        b.update(Ax=np.array([1.0, math.inf]))
    with pytest.raises(rt.SolveError, match="`P`"):
        OSQPBackend().setup(sps.csc_matrix(np.diag([1.0, math.nan])), np.zeros(2), A, -np.ones(2), np.ones(2))
    assert b.solve().status.ok
    out, err = capfd.readouterr()
    assert "ERROR" not in out + err          # OSQP printed nothing


@pytest.mark.parametrize("make, name", [
    (lambda m, mi: rt.systems.two_mass_spring_damper(m1="abc"), "m1"),
    (lambda m, mi: rt.systems.two_mass_spring_damper(b=True), "b"),
    (lambda m, mi: rt.systems.inertia_wheel_pendulum(b1=math.inf), "b1"),
    (lambda m, mi: rt.systems.two_mass_design(m, eps="1"), "eps"),
    (lambda m, mi: rt.systems.two_mass_design(m, a=(1.0, 1.0)), "a"),
    (lambda m, mi: rt.systems.inertia_wheel_design(mi, psi="x"), "psi"),
    (lambda m, mi: rt.systems.inertia_wheel_design(mi, mu=-1.0), "mu"),
    (lambda m, mi: rt.systems.inertia_wheel_design(mi, normalize=0.5), "normalize"),
    (lambda m, mi: rt.systems.inertia_wheel_design(mi, q1_star_clip=5.0), "q1_star_clip"),
])
def test_the_system_factories_name_a_bad_argument(two_mass, inertia_wheel, make, name: str) -> None:
    with pytest.raises(ValueError, match=f"`{name}`"):
        make(two_mass.model, inertia_wheel.model)
