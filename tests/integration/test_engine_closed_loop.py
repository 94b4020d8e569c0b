"""The RTI controller in closed loop: one OSQP setup, flat memory, survived failures, Algorithm 1."""

from __future__ import annotations


import numpy as np
import osqp
import pytest

import rti_tube as rt
from engine_problems import (H_IWP, H_TM, X0_IWP, X0_TM, heap_growth_over_ticks, iwp_reference, iwp_scaling,
                             two_mass_feedforward,
                             two_mass_p2, two_mass_p3, two_mass_reference)
from rti_tube.control.feedforward import solve_feedforward
from rti_tube.control.rti import IterationSettings, RTIController, RTISettings, RTIStatus
from rti_tube.control.sqp import solve_sqp
from rti_tube.control.supervisor import Supervisor, SupervisorSettings
from rti_tube.transcription.problems import FeedforwardProblem, Horizon, Reference, TubeMPCProblem
from rti_tube.transcription.transcribe import transcribe


def closed_loop(ctrl, plant, x0, n_ticks, design=None, k_m=1.0, k_a=1.0):  # type: ignore[no-untyped-def]
    """Plain MPC loop (MPC at every tick), policy of eq. (52) for P3."""
    x = plant.reset(x0)
    ref = ctrl.tr.reference
    U = np.full((ctrl.tr.N, 1), 7.0)
    ctrl.reset(x, 0.0, U=U)
    for k in range(n_ticks):
        t = k * ctrl.h
        u = ctrl.step(x, t)
        if design is not None:
            ua = design.u_ida(x, alpha=ctrl.first("alpha")[0], c=ctrl.first("c")[0], r=ref.values[min(k, ref.K - 1)])
            u = k_m * u + k_a * (ua - u)
        x = plant.step(u, ctrl.h)
    return x


def test_one_osqp_setup_per_controller(two_mass, monkeypatch):
    calls = {"setup": 0}
    orig = osqp.OSQP.setup

    def counting(self, *a, **k):  # type: ignore[no-untyped-def]
        calls["setup"] += 1
        return orig(self, *a, **k)

    monkeypatch.setattr(osqp.OSQP, "setup", counting)
    for prob in (two_mass_p3(two_mass.design, N=20), two_mass_p2(two_mass.model, N=20)):
        before = calls["setup"]
        ctrl = RTIController(prob)
        closed_loop(ctrl, rt.Plant(two_mass.plant_model), X0_TM, 100,
                    design=two_mass.design if prob is not None and ctrl.tr.kind == "P3" else None)
        assert ctrl.log.n == 100
        assert calls["setup"] - before == 1
        assert ctrl.engine.backend.setups == 1


def test_no_memory_growth_per_tick(two_mass):
    """After warm-up, 90 more ticks leave no trace in the heap (live solver buffers are replaced, not added)."""
    ctrl = RTIController(two_mass_p3(two_mass.design, N=20), RTISettings(capacity=256))
    ctrl.reset(X0_TM, 0.0, U=np.full((20, 1), 7.0))
    growth = heap_growth_over_ticks(ctrl, H_TM)
    assert growth < 2048, f"memory grew by {growth} bytes over 90 ticks"


def test_injected_solver_failure_is_survived(two_mass):
    ctrl = RTIController(two_mass_p3(two_mass.design, N=20))
    plant = rt.Plant(two_mass.plant_model)
    x = plant.reset(X0_TM)
    ctrl.reset(x, 0.0, U=np.full((20, 1), 7.0))
    statuses = []
    for k in range(12):
        if k == 6:
            ctrl.engine.backend.set_max_iter(1)
        u = ctrl.step(x, k * H_TM)
        statuses.append(ctrl.status)
        if k == 6:
            ctrl.engine.backend.set_max_iter(ctrl.settings.solver.osqp.max_iter)
            expected = ctrl.tr.node_values(ctrl.plan, "u")[0]
            assert ctrl.status is RTIStatus.FAILED
            np.testing.assert_allclose(u, expected)  # the shifted previous plan
        assert np.all(np.isfinite(u))
        x = plant.step(u, H_TM)
    assert statuses[6] is RTIStatus.FAILED and ctrl.failures == 1
    assert statuses[-1] is RTIStatus.OK
    assert ctrl.log.status[6] == RTIStatus.FAILED


def test_policy_identity(two_mass, rng):
    """pi = k_m u + k_a u_aux = (k_m - k_a) u + k_a u_ida (paper-errata 10.16)."""
    ff = two_mass_feedforward(two_mass.model)
    for _ in range(3):
        k_m, k_a = rng.uniform(-2, 2, size=2)
        ctrl = RTIController(two_mass_p3(two_mass.design, N=12))
        sup = Supervisor(ff, ctrl, SupervisorSettings(tolerance=1e-9, k_m=k_m, k_a=k_a, mpc_always=True))
        x = X0_TM + rng.normal(scale=0.1, size=4)
        sup.reset(x)
        u = sup.step(x, 0.0)
        L = sup.log
        u_ida = two_mass.design.u_ida(x, alpha=L.alpha[0], c=L.c[0], r=ff.y_ref[0])
        np.testing.assert_allclose(u, (k_m - k_a) * L.u_mpc[0] + k_a * u_ida, atol=1e-12)
        np.testing.assert_allclose(u, k_m * L.u_mpc[0] + k_a * L.u_aux[0], atol=1e-12)
    # k_m = k_a = 1: the plant receives the plain IDA-PBC law (A8), u_es + u_di + sigma u0
    ctrl = RTIController(two_mass_p3(two_mass.design, N=12))
    sup = Supervisor(ff, ctrl, SupervisorSettings(tolerance=1e-9, k_m=1.0, k_a=1.0, mpc_always=True))
    sup.reset(X0_TM)
    u = sup.step(X0_TM, 0.0)
    terms = two_mass.design.terms(X0_TM, alpha=sup.log.alpha[0], c=sup.log.c[0], r=ff.y_ref[0])
    np.testing.assert_allclose(u, terms["u_es"] + terms["u_di"] + terms["sigma"] * terms["u0"], atol=1e-9)


def test_algorithm_1_two_mass_tracks_after_the_mpc_phase(two_mass):
    ff = two_mass_feedforward(two_mass.model)
    ctrl = RTIController(two_mass_p3(two_mass.design, N=121).__class__(
        design=two_mass.design, reference=two_mass_reference(), horizon=Horizon(N=121, h=H_TM, mode="shrinking"),
        R=0.5, gamma_obj=0.7, scaling=two_mass_p3(two_mass.design).scaling))
    sup = Supervisor(ff, ctrl, SupervisorSettings(tolerance=0.12, k_m=1.0, k_a=1.0))
    plant = rt.Plant(two_mass.plant_model)
    x0 = X0_TM + np.array([0.0, 0.2, 0.0, 0.0])  # the plant starts 0.2 m off the feed-forward's start
    x = plant.reset(x0)
    sup.reset(x)
    ref = two_mass_reference()
    errors = []
    for k in range(120):
        u = sup.step(x, k * H_TM)
        x = plant.step(u, H_TM)
        errors.append(abs(ref.values[k + 1, 0] - x[1]))
    used = sup.log.used_mpc[: sup.log.n]
    assert used[0] and used.sum() >= 2, "the initial error must switch the MPC on"
    last = int(np.nonzero(used)[0].max())
    assert last < 110
    assert max(errors[last + 1:]) < 0.12
    assert np.all(np.isfinite(sup.log.u_applied[: sup.log.n]))


def test_inertia_wheel_runs_the_same_code_path(inertia_wheel):
    model, design = inertia_wheel.model, inertia_wheel.design
    ref = iwp_reference()
    ff = solve_feedforward(FeedforwardProblem(model=model, reference=ref, Q=2e4, R=1.0, x0=X0_IWP,
                                              scaling=iwp_scaling()))
    prob = TubeMPCProblem(design=design, reference=ref, horizon=Horizon(N=121, h=H_IWP, mode="shrinking"),
                          R=5.0, gamma_obj=0.7, scaling=iwp_scaling())
    obs = rt.DisturbanceObserver(model, rt.observer_gain(model, 50.0))
    # pure MPC input (k_a = 0): the printed (20, -4) is unstable under a ZOH (E18)
    sup = Supervisor(ff, RTIController(prob), SupervisorSettings(tolerance=0.0015, k_m=1.0, k_a=0.0), observer=obs)
    plant = rt.Plant(model, delta=rt.systems.paper_disturbance(model))
    x = plant.reset(X0_IWP)
    sup.reset(x)
    for k in range(119):
        x = plant.step(sup.step(x, k * H_IWP), H_IWP)
    log = sup.log
    assert log.n == 119
    assert np.all(np.isfinite(log.u_applied[: log.n])) and np.all(np.isfinite(x))
    assert log.used_mpc[: log.n].sum() > 0
    # the observer estimate approaches the acceleration-level disturbance M (18, 0)
    np.testing.assert_allclose(log.dtil[log.n - 1], rt.systems.paper_disturbance(model), rtol=0.02)


def test_more_sqp_iterations_reduce_the_lag(two_mass):
    """The first RTI input lags the converged SQP input; 3 iterations per tick lag less."""
    lags = {}
    for iters in (1, 3):
        prob = two_mass_p3(two_mass.design, N=16)
        ctrl = RTIController(prob, RTISettings(iteration=IterationSettings(sqp_iterations=iters)))
        tr_ref = transcribe(prob)
        plant = rt.Plant(two_mass.plant_model)
        x = plant.reset(X0_TM)
        ctrl.reset(x, 0.0, U=np.full((16, 1), 7.0))
        lag = []
        for k in range(10):
            t = k * H_TM
            u = ctrl.step(x, t).copy()
            tr_ref.set_window(k)
            tr_ref.set_state(x)
            tr_ref.set_tube_width(ctrl._c0)
            x_sqp = solve_sqp(tr_ref, ctrl.plan.copy()).x
            lag.append(abs(u[0] - tr_ref.node_values(x_sqp, "u")[0, 0]))
            x = plant.step(u, H_TM)
        lags[iters] = np.array(lag)
    assert np.max(lags[3][1:]) < np.max(lags[1][1:])
    assert np.max(lags[3][1:]) < 1e-3


def test_invalid_settings_raise_before_any_solve(two_mass):
    ref = two_mass_reference()
    with pytest.raises(ValueError, match="N"):
        Horizon(N=1, h=0.25)
    with pytest.raises(ValueError, match="h"):
        Horizon(N=5, h=0.0)
    with pytest.raises(ValueError, match="R"):
        TubeMPCProblem(design=two_mass.design, reference=ref, horizon=Horizon(N=5, h=H_TM), R=-1.0)
    with pytest.raises(ValueError, match="gamma_obj"):
        TubeMPCProblem(design=two_mass.design, reference=ref, horizon=Horizon(N=5, h=H_TM), gamma_obj=-0.1)
    with pytest.raises(ValueError, match="tolerance"):
        SupervisorSettings(tolerance=0.0)
    with pytest.raises(ValueError, match="grid step"):
        TubeMPCProblem(design=two_mass.design, reference=ref, horizon=Horizon(N=5, h=0.1))
    short = Reference(np.ones(10), h=H_TM)
    with pytest.raises(ValueError, match="shrinking"):
        RTIController(TubeMPCProblem(design=two_mass.design, reference=short,
                                     horizon=Horizon(N=20, h=H_TM, mode="shrinking")))
    with pytest.raises(ValueError, match="outputs"):
        TubeMPCProblem(design=two_mass.design, reference=Reference(np.ones((10, 2)), h=H_TM),
                       horizon=Horizon(N=5, h=H_TM))
    with pytest.raises(ValueError, match="fixed_alpha"):
        TubeMPCProblem(design=two_mass.design, reference=ref, horizon=Horizon(N=5, h=H_TM), fixed_alpha=1e-5)
    with pytest.raises(ValueError, match="sqp_iterations"):
        IterationSettings(sqp_iterations=0)


def test_failed_qp_reinitializes_a_consistent_plan(two_mass):
    ctrl = RTIController(two_mass_p3(two_mass.design, N=20))
    x = X0_TM.copy()
    ctrl.reset(x, 0.0, U=np.full((20, 1), 7.0))
    ctrl.feedback(x, 0.0)
    x_meas = x + np.array([0.05, -0.05, 0.1, 0.0])
    ctrl.prepare(H_TM)
    ctrl.engine.backend.set_max_iter(1)
    ctrl.feedback(x_meas, H_TM)
    ctrl.engine.backend.set_max_iter(ctrl.settings.solver.osqp.max_iter)
    assert ctrl.status is RTIStatus.FAILED
    tr = ctrl.tr
    viol = tr.nlp.violation(ctrl.plan)
    rows = np.concatenate([tr.nlp.rows.index(k).ravel() for k in ("x_init", "a_init", "c_mot", "gen_alpha", "c_int")])
    assert np.max(viol[rows]) < 1e-8  # the replacement plan starts at the measured state and obeys the model
    u = ctrl.step(x_meas, 2 * H_TM)
    assert ctrl.status is RTIStatus.OK and np.all(np.isfinite(u))


def test_tube_width_at_activation_respects_alpha_c_le_kv(two_mass):
    ff = two_mass_feedforward(two_mass.model)
    prob = two_mass_p3(two_mass.design, N=12, fixed_alpha=0.5)
    sup = Supervisor(ff, RTIController(prob), SupervisorSettings(tolerance=1e-9, mpc_always=True))
    x = X0_TM + np.array([0.0, 0.0, 3.0, 0.0])  # a fast start: H_d far above k_v / alpha = 2 J
    assert two_mass.design.H_d(x, r=ff.y_ref[0]) > 2.0
    sup.reset(x)
    sup.step(x, 0.0)
    assert sup.log.c[0] == pytest.approx(2.0)  # (k_v - margin) / fixed_alpha
    assert sup.ctrl.status is RTIStatus.OK


def test_supervisor_at_the_last_sample_falls_back_to_the_feedforward(two_mass):
    ff = two_mass_feedforward(two_mass.model)
    ref = two_mass_reference()
    prob = TubeMPCProblem(design=two_mass.design, reference=ref, horizon=Horizon(N=121, h=H_TM, mode="shrinking"),
                          R=0.5, gamma_obj=0.7, scaling=two_mass_p3(two_mass.design).scaling)
    sup = Supervisor(ff, RTIController(prob), SupervisorSettings(tolerance=1e-9, mpc_always=True))
    x = X0_TM.copy()
    sup.reset(x)
    t_end = (ref.K - 1) * H_TM
    sup.step(x, t_end - H_TM)  # two nodes left: the MPC runs
    assert sup.active
    u = sup.step(x, t_end)     # one node left: no window, the feed-forward is applied
    assert not sup.active
    np.testing.assert_allclose(u, ff.input_at(t_end))


def test_shadow_mode_removes_the_cold_start_at_activation(two_mass):
    """With shadow=True the RTI runs while the MPC is off; the applied inputs of Algorithm 1 are the
    feed-forward until the MPC switches on, and the activation tick is warm-started."""
    ff = two_mass_feedforward(two_mass.model)
    iters = {}
    for shadow in (False, True):
        ctrl = RTIController(two_mass_p3(two_mass.design, N=20))
        sup = Supervisor(ff, ctrl, SupervisorSettings(tolerance=0.12, shadow=shadow))
        plant = rt.Plant(two_mass.plant_model)
        x = plant.reset(X0_TM)
        sup.reset(x)
        first_mpc_iter = None
        for k in range(30):
            t = k * H_TM
            if k == 12:  # push the plant off the reference: the MPC switches on
                x = x + np.array([0.0, 0.4, 0.0, 0.0])
                plant.reset(x, t)
            u = sup.step(x, t)
            if not sup.active:
                np.testing.assert_allclose(u, ff.input_at(t))
            elif first_mpc_iter is None:
                first_mpc_iter = int(ctrl.log.qp_iter[-1])
            x = plant.step(u, H_TM)
        assert first_mpc_iter is not None
        iters[shadow] = first_mpc_iter
    assert iters[True] < iters[False]


def test_supervisor_first_order_hold_ramps_to_the_next_node(two_mass):
    """T1 option input_hold="foh": the supervisor returns the ramp's start and ``u_end`` its end: the
    feed-forward's next node with the MPC off, the plan's next node (pi for P3) with it on. A controller
    that models another hold than the feed-forward is refused."""
    from rti_tube.errors import SettingsError
    from rti_tube.transcription.problems import FeedforwardProblem

    model = two_mass.model
    ff = solve_feedforward(FeedforwardProblem(model=model, reference=two_mass_reference(), Q=2e4, R=1.0, x0=X0_TM,
                                              scaling=two_mass_p3(two_mass.design).scaling, input_hold="foh"))
    with pytest.raises(SettingsError, match="input_hold"):
        Supervisor(ff, RTIController(two_mass_p3(two_mass.design, N=12)), SupervisorSettings(tolerance=0.12))
    ctrl = RTIController(two_mass_p3(two_mass.design, N=12, input_hold="foh"))
    # the jump of x2 below is a deliberate teleport: without the consistency check the gate lets it through
    sup = Supervisor(ff, ctrl, SupervisorSettings(tolerance=0.12, gate=rt.GateSettings(consistency=False)))
    plant = rt.Plant(model)
    x = plant.reset(X0_TM)
    sup.reset(x)
    for k in range(8):                               # nominal plant: the feed-forward stays within 0.12 m
        u = sup.step(x, k * H_TM)
        assert not sup.active
        np.testing.assert_array_equal(u, ff.u[k])
        np.testing.assert_array_equal(sup.u_end, ff.u[k + 1])
        x = plant.step(u, H_TM, u_end=sup.u_end)
    # the ramp is what P1 planned, to the integrator's error (measured 4.0e-3 at t = 2 s)
    np.testing.assert_allclose(x, ff.x[8], rtol=0, atol=0.01)
    x_off = x + np.array([0.0, 0.3, 0.0, 0.0])       # now far off: the MPC switches on
    u = sup.step(x_off, 8 * H_TM)
    assert sup.active
    plan, var = ctrl.plan, ctrl.tr.var
    np.testing.assert_allclose(sup.u_end, plan[var.at("u", 1)] + plan[var.at("u_aux", 1)], rtol=1e-12)
    with pytest.raises(ValueError, match="u_end"):
        plant.step(u, H_TM, u_end=[np.nan])
