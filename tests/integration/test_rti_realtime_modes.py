"""Issue 5 ("make it fast"): the opt-in real-time modes of the RTI controller, checked by behaviour.

No wall-clock time is asserted. What is checked: the backend refactorization counters (zero matrix
updates and rho updates with a frozen matrix, a frozen Hessian and a fixed rho), that iteration caps
and the time budget's floor are respected, that a capped iterate is projected onto the
single-variable bound rows, that the one-time equilibration leaves the RTI fixed point unchanged,
that the type-stable rows never change OSQP constraint class, that the presolve prediction uses the
last prediction error, and that the real-time preset tracks the inertia-wheel pendulum as the
converged RTI does (bound measured, see the test).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.sparse as sps
import pytest

import rti_tube as rt
from rti_tube.control.rti import (BudgetSettings, FrozenJacobian, IterationSettings, PresolveSettings, RowSettings,
                                  RTIController, RTISettings, RTIStatus, SolverSettings, StableRows)
from rti_tube.control.sqp import solve_sqp
from rti_tube.errors import SettingsError
from rti_tube.qp.osqp_backend import OSQPBackend, OSQPSettings
from rti_tube.transcription.transcribe import transcribe

from engine_problems import H_TM, X0_TM, heap_growth_over_ticks, rti_at_a_frozen_state, two_mass_p3

FIXED = OSQPSettings(adaptive_rho=False, rho=3.0)


def _tiny_budget(st: RTISettings) -> RTISettings:
    """``st`` with a tick budget of 1 ns: every solve runs exactly the floor of iterations, on any machine."""
    assert st.budget is not None
    return dataclasses.replace(st, budget=dataclasses.replace(st.budget, tick=1e-9))


def _loop(ctrl: RTIController, plant_model, ticks: int, x0=X0_TM):  # type: ignore[no-untyped-def]
    plant = rt.Plant(plant_model)
    x = plant.reset(x0)
    ctrl.reset(x, 0.0, U=np.full((ctrl.tr.N, 1), 7.0))
    us = []
    for k in range(ticks):
        u = ctrl.step(x, k * H_TM)
        assert np.all(np.isfinite(u))
        us.append(float(u[0]))
        x = plant.step(u, H_TM)
    return np.array(us)


def test_frozen_matrix_frozen_hessian_fixed_rho_never_refactorizes(two_mass):
    st = RTISettings(iteration=IterationSettings(frozen_jacobian=FrozenJacobian(hessian="frozen", refresh_tol=1e30)), solver=SolverSettings(osqp=FIXED))
    ctrl = RTIController(two_mass_p3(two_mass.design, N=20), st)
    _loop(ctrl, two_mass.plant_model, 40)
    b = ctrl.engine.backend
    assert isinstance(b, OSQPBackend) and b.setups == 1
    assert b.matrix_updates == 0          # no P or A push after setup
    assert b.rho_updates == 0             # no step-size update inside any solve
    assert np.all(ctrl.log.refreshed == 0) and np.all(ctrl.log.rho_updates == 0)
    # the stale matrix costs some QPs here (as on the inertia wheel): counted, with a safe input
    assert ctrl.failures == int(np.count_nonzero(ctrl.log.status == RTIStatus.FAILED))


def test_exact_jacobian_pushes_the_matrix_every_tick(two_mass):
    """The counter works: the default mode updates the matrix (a refactorization) once per prepare."""
    ctrl = RTIController(two_mass_p3(two_mass.design, N=20), RTISettings(solver=SolverSettings(osqp=FIXED)))
    _loop(ctrl, two_mass.plant_model, 12)
    assert ctrl.engine.backend.matrix_updates == 11   # tick 0 runs feedback only (after reset)


def test_frozen_hessian_refresh_schedule(two_mass):
    st = RTISettings(iteration=IterationSettings(frozen_jacobian=FrozenJacobian(hessian="frozen", refresh_tol=1e30, refresh_every=4)), solver=SolverSettings(osqp=FIXED))
    ctrl = RTIController(two_mass_p3(two_mass.design, N=20), st)
    _loop(ctrl, two_mass.plant_model, 21)
    refreshed = ctrl.log.refreshed
    assert refreshed.sum() == 5 and ctrl.engine.backend.matrix_updates == 5
    assert np.all(np.nonzero(refreshed)[0] % 4 == 0)


def test_settings_validation():
    with pytest.raises(SettingsError, match="hessian"):
        FrozenJacobian(hessian="fixed")
    with pytest.raises(TypeError):
        RTISettings(hessian="frozen")            # an option without effect cannot be set: it lives in FrozenJacobian
    with pytest.raises(TypeError):
        RTISettings(time_budget=1e-3)            # ... and a budget in BudgetSettings
    with pytest.raises(SettingsError, match="tick"):
        BudgetSettings(tick=0.0)
    with pytest.raises(SettingsError, match="min_iter"):
        BudgetSettings(tick=1e-3, min_iter=0)
    with pytest.raises(SettingsError, match="eq_band"):
        StableRows(eq_band=1e-5)
    with pytest.raises(SettingsError, match="refresh_every"):
        FrozenJacobian(refresh_every=-1)
    with pytest.raises(SettingsError, match="budget"):
        RTISettings(budget=1e-3)                 # type: ignore[arg-type]
    with pytest.raises(SettingsError, match="period"):
        RTISettings.realtime(0.0)
    st = RTISettings.realtime(1.25e-3)
    assert st.budget is not None
    assert st.budget.tick == pytest.approx(0.6 * 1.25e-3) and st.budget.feedback == pytest.approx(0.2 * 1.25e-3)
    assert st.osqp.scaling == 0 and not st.osqp.adaptive_rho and st.rows.equilibrate == 10
    assert st.solver.rho_from_estimate and st.budget.iterations_per_factorization == 2.0 and st.budget.min_iter == 3
    assert not st.solver.exact_kkt
    # the tangential predictor (T8): the presolve at the gate's prediction with the floor of iterations
    assert st.presolve is not None and st.presolve.feedback == "predictor" and st.presolve.max_iter == 3
    fj = st.iteration.frozen_jacobian
    assert fj is not None and fj.refresh_tol == 1.0 and fj.measure == "step" and fj.entry_cap == 1.0   # T7
    with pytest.raises(SettingsError, match="rho_from_estimate"):
        SolverSettings(rho_from_estimate=True)            # needs a fixed rho
    with pytest.raises(SettingsError, match="feedback_share"):
        RTISettings.realtime(1e-3, feedback_share=0.7)    # more than the tick's share


def test_feedback_iteration_cap_is_respected_and_inexact_plans_are_projected(two_mass):
    # three ADMM iterations per tick do not keep up here: the capped steps grow to 1e10 typical
    # magnitudes, which the default `max_step` (1e6) refuses as failed QPs (checked below)
    st = RTISettings(iteration=IterationSettings(feedback_max_iter=3), solver=SolverSettings(osqp=FIXED, max_step=math.inf))
    ctrl = RTIController(two_mass_p3(two_mass.design, N=20), st)
    plant = rt.Plant(two_mass.plant_model)
    x = plant.reset(X0_TM)
    ctrl.reset(x, 0.0, U=np.full((20, 1), 7.0))
    alpha_min = float(ctrl.tr.nlp.lo[ctrl.tr.nlp.rows.index("alpha_bound").ravel()].min())
    for k in range(15):
        u = ctrl.step(x, k * H_TM)
        assert ctrl.log.qp_iter[-1] <= 3
        assert ctrl.status in (RTIStatus.OK, RTIStatus.INACCURATE)
        # a capped plan satisfies its single-variable rows: first node = measurement, alpha >= alpha_min
        np.testing.assert_array_equal(ctrl.first("q"), x[:2])
        np.testing.assert_array_equal(ctrl.first("dq"), x[2:])
        assert ctrl.tr.node_values(ctrl.plan, "alpha").min() >= alpha_min
        x = plant.step(u, H_TM)
    assert ctrl.engine.backend._max_iter == 3   # kept between ticks (no OSQP settings update per tick)
    # with the default max_step the same loop refuses the wild steps: failed QPs, finite inputs
    ctrl = RTIController(two_mass_p3(two_mass.design, N=20), RTISettings(iteration=IterationSettings(feedback_max_iter=3), solver=SolverSettings(osqp=FIXED)))
    x = plant.reset(X0_TM)
    ctrl.reset(x, 0.0, U=np.full((20, 1), 7.0))
    statuses = []
    for k in range(15):
        u = ctrl.step(x, k * H_TM)
        statuses.append(ctrl.status)
        assert np.all(np.isfinite(u))
        x = plant.step(u, H_TM)
    assert RTIStatus.FAILED in statuses and statuses[0] is RTIStatus.INACCURATE


def test_time_budget_floor_and_ceiling(two_mass):
    """A spent budget runs exactly the floor of iterations; a generous one is bounded by feedback_max_iter."""
    spent = RTIController(two_mass_p3(two_mass.design, N=20),
                          RTISettings(budget=BudgetSettings(tick=1e-9, min_iter=4), solver=SolverSettings(osqp=FIXED)))
    _loop(spent, two_mass.plant_model, 10)
    assert np.all(spent.log.qp_iter <= 4) and spent.log.qp_iter.max() == 4
    assert spent.iteration_time > 0.0
    roomy = RTIController(two_mass_p3(two_mass.design, N=20),
                          RTISettings(budget=BudgetSettings(tick=10.0), iteration=IterationSettings(feedback_max_iter=7), solver=SolverSettings(osqp=FIXED)))
    _loop(roomy, two_mass.plant_model, 10)
    assert np.all(roomy.log.qp_iter <= 7)


def test_equilibration_keeps_the_fixed_point(two_mass):
    """RTI at a frozen state with the one-time Ruiz scaling (OSQP scaling off) converges to the SQP solution."""
    prob = two_mass_p3(two_mass.design, N=10)
    tr_ref = transcribe(prob)
    tr_ref.set_state(X0_TM)
    from test_engine_correctness import start
    x_ref = solve_sqp(tr_ref, start(tr_ref, X0_TM, np.full((10, 1), 7.0))).x
    st = RTISettings(rows=RowSettings(equilibrate=10), solver=SolverSettings(osqp=OSQPSettings(scaling=0, adaptive_rho=False, rho=3.0)))
    ctrl = RTIController(prob, st)
    u_rti = rti_at_a_frozen_state(ctrl, X0_TM)
    a = ctrl.engine.asm
    assert not np.allclose(a.D, tr_ref.nlp.var_scale)   # the equilibration changed the scaling
    u_sqp = tr_ref.node_values(x_ref, "u")
    np.testing.assert_allclose(u_rti, u_sqp, atol=1e-4 * np.max(np.abs(u_sqp)))


def test_stable_rows_keep_their_osqp_class():
    b = OSQPBackend(OSQPSettings())
    b.set_stable_rows(np.array([0, 1, 2]), 1e-4)
    l = np.array([-1e30, 0.1, -1e30, 0.0])
    u = np.array([1e30, 0.1, 0.5, 0.0])
    lo, hi = b._bounds(l, u)
    # free -> finite inequality, equality -> band of width 2e-4 (>= OSQP's 1e-4), one-sided stays;
    # an unlisted row is passed through
    np.testing.assert_allclose(lo, [-1e20, 0.1 - 1e-4, -1e20, 0.0])
    np.testing.assert_allclose(hi, [1e20, 0.1 + 1e-4, 0.5, 0.0])
    assert np.all(hi[:3] - lo[:3] >= 1e-4) and np.all(np.abs(lo[:3]) < 1e26) and np.all(np.abs(hi[:3]) < 1e26)


def test_presolve_correction_predicts_the_measurement_better(two_mass):
    """The plant's damping differs from the model's: the last prediction error predicts the next one.

    Measured (ticks 3..19): mean prediction error 0.0371 without and 0.0189 with the correction
    (ratio 0.51). With the earlier first-order-hold transcription the hold added a nearly constant
    bias per tick, which the correction removed well: 0.0876 and 0.0249 (ratio 0.28; T1).
    """
    errs = {}
    for corr in (False, True):
        ctrl = RTIController(two_mass_p3(two_mass.design, N=20),
                             RTISettings(presolve=PresolveSettings(correction=corr), solver=SolverSettings(osqp=FIXED)))
        plant = rt.Plant(two_mass.plant_model)
        x = plant.reset(X0_TM)
        ctrl.reset(x, 0.0, U=np.full((20, 1), 7.0))
        e = []
        for k in range(20):
            if k > 0:
                ctrl.prepare(k * H_TM)
                e.append(float(np.max(np.abs(x - ctrl._x_pred))))
            u = ctrl.feedback(x, k * H_TM)
            x = plant.step(u, H_TM)
        errs[corr] = np.array(e[2:])
    assert np.mean(errs[True]) < 0.6 * np.mean(errs[False])


@pytest.mark.slow
def test_realtime_preset_tracks_the_inertia_wheel_like_the_converged_rti():
    """IWP P3 (121 nodes, h = 1.25 ms, k_m = 1, k_a = 0), MPC at every tick, on a virtual clock (no misses).

    Measured with the held-input transcription (T1): converged RTI (eps 1e-6 and the exact KKT
    refinement of every QP, T5) max |e| = 0.018501 rad; the preset at its floor of 3 iterations per
    tick (rho 10, which OSQP's estimate does not lower here, alpha 1, one-time equilibration, merged
    terminal rows, no refinement) 0.019544 (+1.04e-3 rad, +5.6 %; at 5 iterations it was 0.018996,
    +2.7 %). Earlier notes on this test: With the first-order-hold transcription the same pair was 0.030638 and 0.033071 (+2.4e-3 rad,
    +7.9 %; +0.9 % against the ADMM-only reference 0.032766). Bounds: the maximum errors agree within
    6.5e-4 rad (the 2 % of 0.0328 rad that this test allowed first), the trajectories within 10 % of
    the maximum error. A time budget of 1 ns makes the run use exactly the floor of iterations,
    independent of the machine's speed. With the stable terminal rows and ``refresh_tol = 0.2`` of the second
    issue-13 session (0.44 refactorizations per tick instead of one): 0.019573 (+1.07e-3 rad, +5.8 %), the
    trajectories within 1.5e-3 rad, and OSQP's estimate lowers rho to 4.03 (with the merged row it stayed at 10).
    With the drift measured along the step and the entry cap (T7, third issue-13 session: 0.13 refactorizations
    per tick): 0.019808 (+1.31e-3 rad, +7.1 %) and the trajectories within 1.90e-3 rad (10.2 % of the maximum
    error). The bounds were loosened with that change, from 1.3e-3 to 1.5e-3 rad and from 10 % to 12 %: the
    staler matrix contracts a little less per tick (decision T7 gives the trade).
    """
    from rti_tube.studies.experiment import build
    from rti_tube.sim.runner import FixedRateSettings
    from rti_tube.studies.realtime import run_realtime
    from rti_tube.studies.scenarios import get_scenario

    sc = get_scenario("inertia_wheel_printed")
    setup = build(sc)

    def run(st: RTISettings):  # type: ignore[no-untyped-def]
        c = rt.VirtualClock(step=1e-6)
        res, sup = run_realtime(sc, "p3", settings=FixedRateSettings(period=sc.h), mpc_always=True, k_m=1.0,
                                k_a=0.0, setup=setup, rti_settings=st, clock=c, sleep=c.sleep)
        assert res.stop_reason is None and res.summary.misses == 0
        return res.x[:, 1], sup

    ref_q2, _ = run(RTISettings(solver=SolverSettings(osqp=OSQPSettings(eps_abs=1e-6, eps_rel=1e-6, max_iter=20000))))
    q2, sup = run(_tiny_budget(RTISettings.realtime(sc.h)))
    yd = setup.reference.values[: q2.shape[0], 0]
    e_ref, e = np.max(np.abs(yd - ref_q2)), np.max(np.abs(yd - q2))
    assert abs(e - e_ref) <= 1.5e-3
    assert np.max(np.abs(q2 - ref_q2)) <= 0.12 * e_ref
    lg = sup.ctrl.log
    assert np.all(lg.qp_iter[-sc.n_intervals:] == 3)
    assert sup.ctrl.rho <= 10.0 and np.all(lg.rho_updates == 0)   # OSQP's estimate, at most 10; none in the loop
    assert np.all(lg.factorizations[-sc.n_intervals:] <= 1)        # at most one KKT factorization per tick


def _small_qp(rng):  # type: ignore[no-untyped-def]
    """A strictly convex QP with 3 'terminal' rows (one entry each, distinct columns) and some general rows."""
    import scipy.sparse as sps

    n = 8
    M = rng.standard_normal((n, n))
    P = sps.triu(sps.csc_matrix(M @ M.T + n * np.eye(n))).tocsc()
    q = rng.standard_normal(n)
    G = rng.standard_normal((4, n))
    T = np.zeros((3, n))
    T[0, 5], T[1, 6], T[2, 7] = 1.0, 1.0, 1.0
    A = sps.csc_matrix(np.vstack([G, T, np.eye(n)]))
    l = np.concatenate([-np.ones(4), -1e30 * np.ones(3), -2 * np.ones(n)])
    u = np.concatenate([np.ones(4), 1e30 * np.ones(3), 2 * np.ones(n)])
    return P, q, A, l, u


@pytest.mark.parametrize("scaling", [0, 10])
def test_merged_exclusive_rows_solve_the_same_qp(rng, scaling):
    P, q, A, l, u = _small_qp(rng)
    st = OSQPSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=100000, scaling=scaling)
    full, merged = OSQPBackend(st), OSQPBackend(st)
    merged.set_exclusive_rows(np.array([4, 5, 6]))
    for active in (6, 5, 4, -1):     # the "terminal" equality moves up one row per step, then goes
        lk, uk = l.copy(), u.copy()
        if active >= 0:
            lk[active] = uk[active] = 0.3
        for b in (full, merged):
            if b.setups == 0:
                b.setup(P, q, A, lk, uk)
            else:
                b.update(Ax=A.data * 1.0, l=lk, u=uk)
        rf, rm = full.solve(), merged.solve()
        assert rf.status.ok and rm.status.ok
        np.testing.assert_allclose(rm.x, rf.x, atol=1e-6)
        # the dual comes back in full size: zero on the inactive exclusive rows, stationarity holds
        assert rm.y.shape == rf.y.shape
        inactive = [r for r in (4, 5, 6) if r != active]
        assert np.all(rm.y[inactive] == 0.0)
        Pf = (P + sps_triu_T(P)).toarray()
        np.testing.assert_allclose(Pf @ rm.x + q + A.T @ rm.y, 0.0, atol=1e-5)
    # a merged backend warm-starts from a full-size dual without error
    merged.warm_start(np.zeros(8), rf.y)
    assert merged.solve().status.ok


def sps_triu_T(P):  # type: ignore[no-untyped-def]
    import scipy.sparse as sps

    return sps.triu(P, 1).T


def test_merged_rows_validation(rng):
    P, q, A, l, u = _small_qp(rng)
    b = OSQPBackend(OSQPSettings())
    b.set_exclusive_rows(np.array([0, 1]))   # general rows share columns: cannot be merged
    with pytest.raises(SettingsError, match="share a column"):
        b.setup(P, q, A, l, u)
    both = RowSettings(merge_terminal=True, stable_types=StableRows())
    assert both.terminal_rows("shrinking") == "stable" and both.terminal_rows("receding") == "merged"
    assert RowSettings().terminal_rows("shrinking") == "plain"
    assert RowSettings(stable_types=StableRows()).terminal_rows("receding") == "plain"
    assert RTISettings.realtime(1.25e-3).rows == dataclasses.replace(both, equilibrate=10)


def test_stable_terminal_rows_push_no_matrix_when_the_terminal_node_moves(two_mass):
    """Shrinking horizon, a frozen Jacobian and Hessian that never refresh: with the stable terminal rows the
    moving terminal equality is a change of bounds (no matrix push, no class change); with the merged row its
    coefficients move, one matrix push per tick."""
    import dataclasses as dc

    from engine_problems import two_mass_reference
    from rti_tube.transcription.problems import Horizon, Reference

    ref = Reference(two_mass_reference().values[:12], h=H_TM)
    prob = dc.replace(two_mass_p3(two_mass.design, N=12), horizon=Horizon(N=12, h=H_TM, mode="shrinking"), reference=ref)
    frozen = IterationSettings(frozen_jacobian=FrozenJacobian(refresh_tol=1e30, hessian="frozen"))
    pushes = {}
    for rows in ("stable", "merged"):
        st = RTISettings(solver=SolverSettings(osqp=FIXED), iteration=frozen,
                         rows=RowSettings(equilibrate=10, stable_types=StableRows()) if rows == "stable"
                         else RowSettings(equilibrate=10, merge_terminal=True))
        ctrl = RTIController(prob, st)
        ctrl.reset(X0_TM, 0.0, U=np.full((12, 1), 7.0))
        b = ctrl.engine.backend
        n0 = b.matrix_updates
        for k in range(1, 9):        # the terminal node moves from node 11 down to node 3
            ctrl.step(X0_TM, k * H_TM)
        assert b.class_changes == 0 and np.all(ctrl.log.refreshed[1:] == 0)
        pushes[rows] = b.matrix_updates - n0
    assert pushes["stable"] == 0
    assert pushes["merged"] >= 7


def test_realtime_preset_does_not_allocate_per_tick(two_mass):
    """The preset's hot path (budget, projection, merged rows, fixed rho) keeps memory flat over 90 ticks."""
    prob = two_mass_p3(two_mass.design, N=20)   # receding window
    ctrl = RTIController(prob, _tiny_budget(RTISettings.realtime(H_TM)))
    ctrl.reset(X0_TM, 0.0, U=np.full((20, 1), 7.0))
    growth = heap_growth_over_ticks(ctrl, H_TM)
    assert growth < 2048, f"memory grew by {growth} bytes over 90 ticks"
    assert np.all(ctrl.log.qp_iter[30:] <= 5)


def test_supervisor_prime_activates_once_and_the_first_tick_steps_the_warm_controller(two_mass):
    from engine_problems import two_mass_feedforward
    from rti_tube.control.supervisor import Supervisor, SupervisorSettings

    ff = two_mass_feedforward(two_mass.model)
    settings = SupervisorSettings(tolerance=0.12, k_m=1.0, k_a=1.0, mpc_always=True)
    cold = Supervisor(ff, RTIController(two_mass_p3(two_mass.design, N=8)), settings)
    cold.reset(X0_TM)
    u_cold = cold.step(X0_TM, 0.0)
    warm_ctrl = RTIController(two_mass_p3(two_mass.design, N=8))
    warm = Supervisor(ff, warm_ctrl, settings)
    warm.reset(X0_TM)
    warm.prime(X0_TM, 0.0, iterations=0)
    assert warm_ctrl.log.n == 1 and warm_ctrl.engine.backend.setups == 1
    u_warm = warm.step(X0_TM, 0.0)
    assert warm_ctrl.log.n == 2 and warm_ctrl.engine.backend.setups == 1   # stepped, not reset again
    assert warm.log.used_mpc[0]
    np.testing.assert_allclose(u_warm, u_cold, atol=1e-2 * max(1.0, float(np.abs(u_cold).max())))
    with pytest.raises(SettingsError):
        Supervisor(ff, None, SupervisorSettings(tolerance=0.12)).prime(X0_TM)
    with pytest.raises(SettingsError, match="iterations"):
        warm.prime(X0_TM, 0.0, iterations=-1)


def test_prime_iterates_at_the_first_state_until_the_plan_stops_moving(two_mass):
    """By default the priming runs real-time iterations at (x0, t0) until the plan is converged: one more
    iteration at the same state then moves it by no more than the stopping rule's 1e-9."""
    from engine_problems import two_mass_feedforward
    from rti_tube.control.supervisor import Supervisor, SupervisorSettings

    ff = two_mass_feedforward(two_mass.model)
    settings = SupervisorSettings(tolerance=0.12, k_m=1.0, k_a=1.0, mpc_always=True)
    ctrl = RTIController(two_mass_p3(two_mass.design, N=8))
    sup = Supervisor(ff, ctrl, settings)
    sup.reset(X0_TM)
    sup.prime(X0_TM, 0.0, iterations=50)
    assert 2 <= ctrl.log.n < 51 and ctrl.engine.backend.setups == 1     # stopped early, converged
    plan = np.array(ctrl.plan)
    ctrl.prepare(0.0)
    ctrl.feedback(X0_TM, 0.0)
    assert float(np.max(np.abs(ctrl.plan - plan))) <= 1e-9 * (1.0 + float(np.max(np.abs(plan))))


@pytest.mark.parametrize("mode", ["plain", "merged", "stable"])
def test_fused_vector_push_equals_the_full_update(rng, mode):
    """``update_vectors`` gives the solver the same QP as ``update(q, l, u)``; a class change, another active
    exclusive row and a NaN go through ``update`` (counted, refactorized or refused as there)."""
    from rti_tube.errors import SolveError

    P, q, A, l, u = _small_qp(rng)
    st = OSQPSettings(eps_abs=1e-10, eps_rel=1e-10, max_iter=100000)
    fused, full = OSQPBackend(st), OSQPBackend(st)
    merge = mode == "merged"
    for b in (fused, full):
        if merge:
            b.set_exclusive_rows(np.array([4, 5, 6]))
        elif mode == "stable":
            b.set_stable_rows(np.array([4, 5, 6]), 1e-4)
        l0, u0 = l.copy(), u.copy()
        l0[6] = u0[6] = 0.3
        b.setup(P, q, A, l0, u0)
    for step in range(4):
        qk = q + 0.1 * rng.standard_normal(q.shape)
        lk, uk = l.copy(), u.copy()
        lk[:4] -= 0.2 * step
        uk[:4] += 0.1 * step
        lk[6] = uk[6] = 0.3                   # the same active exclusive row and classes: the fused path
        if step == 2:
            lk[7] = uk[7] = 0.5               # a row moves to the equality class: through update, counted
        if step == 3 and mode != "plain":
            lk[6], uk[6] = -1e30, 1e30        # the terminal equality moves (another active exclusive row:
            lk[5] = uk[5] = 0.1               # through update), while row 7 leaves the equality class
        fused.update_vectors(qk, lk, uk)
        full.update(q=qk, l=lk, u=uk)
        rf, rg = fused.solve(), full.solve()
        assert rf.status.ok and rg.status.ok
        np.testing.assert_allclose(rf.x, rg.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rf.y, rg.y, rtol=0, atol=1e-12)
        assert fused.class_changes == full.class_changes and fused.factorizations == full.factorizations
    assert fused.class_changes >= 1
    # steps 0 and 1 took the fused pass (with the stable rows: the band and the +-1e20 of the free rows in it)
    assert fused.fused_updates == 2 and full.fused_updates == 0
    bad = lk.copy()
    bad[0] = np.nan
    with pytest.raises(SolveError, match="NaN"):
        fused.update_vectors(None, bad, uk)


def test_fused_vector_push_with_every_row_exclusive():
    """A QP whose rows are all exclusive (nothing kept): the fused pass handles the one merged row only."""
    import scipy.sparse as sps

    P = sps.csc_matrix(np.eye(2))
    A = sps.csc_matrix(np.eye(2))
    q = np.array([1.0, -1.0])
    st = OSQPSettings(eps_abs=1e-10, eps_rel=1e-10, max_iter=100000)
    fused, full = OSQPBackend(st), OSQPBackend(st)
    for b in (fused, full):
        b.set_exclusive_rows(np.array([0, 1]))
        b.setup(P, q, A, np.array([-1e30, -0.5]), np.array([1e30, -0.5]))
    for lo, hi in (([-1e30, -0.4], [1e30, -0.4]), ([0.3, -1e30], [0.3, 1e30])):
        fused.update_vectors(q, np.array(lo), np.array(hi))
        full.update(q=q, l=np.array(lo), u=np.array(hi))
        rf, rg = fused.solve(), full.solve()
        np.testing.assert_allclose(rf.x, rg.x, rtol=0, atol=1e-12)
        if lo[1] == -0.4:                    # row 1 held at -0.4 (the merged row carries row 1's bounds)
            np.testing.assert_allclose(rf.x, [-1.0, -0.4], atol=1e-8)
    assert fused.fused_updates == 1          # the same active row: fused; the other active row: through update
    np.testing.assert_allclose(rf.x, [0.3, 1.0], atol=1e-8)


def test_the_smallest_stable_band_keeps_a_row_an_inequality():
    """An equality widened by the smallest allowed band stays in OSQP's inequality class at any level; the
    band below it is refused (at 5e-5 the widened width rounds below OSQP's 1e-4 at some levels)."""
    from rti_tube.qp.osqp_backend import _row_class, _stable_band

    band = 7.5e-5
    StableRows(eq_band=band)
    with pytest.raises(SettingsError, match="eq_band"):
        StableRows(eq_band=5e-5)
    for v in (0.0, 0.3, 12.5, 1000.0, -3.7e4, 1e6):
        a, b = _stable_band(v, v, band)
        assert _row_class(a, b) == 1, v
    assert any(_row_class(*_stable_band(v, v, 5e-5)) == 2 for v in (0.3, 12.5, 1000.0))


def _reference_acceptance(xbar, dx, xs, ys, max_step, y_old, lo, hi, rows, cols, coef, D, tol):  # type: ignore[no-untyped-def]
    """The acceptance step as separate numpy operations (what RTIController.feedback did before the fused pass,
    with the fixed ``max_abs``: the old one missed a NaN followed by finite entries)."""
    from rti_tube.control.gate import all_finite, max_abs
    from rti_tube.qp import kernels as K

    x = xbar + dx
    ok = all_finite(x) and all_finite(ys) and max_abs(xs) <= max_step
    y = ys.copy() if ok else y_old.copy()
    if ok:
        K.project_bounds(x, lo, hi, rows, cols, coef, D, tol)
    return ok, x, y


@pytest.mark.parametrize("case", ["ok", "nan_x", "nan_y", "big_step", "nan_step", "clip_tol", "clip_always"])
def test_fused_acceptance_equals_the_separate_steps(rng, case):
    from rti_tube.qp import kernels as K

    n, m = 12, 9
    xbar, dx, ys = rng.standard_normal(n), rng.standard_normal(n), rng.standard_normal(m)
    xs = dx / 2.0
    rows = np.array([0, 3, 5], dtype=np.int64)
    cols = np.array([1, 4, 7], dtype=np.int64)
    coef = np.array([1.0, -2.0, 0.5])
    lo, hi = np.full(m, -0.2), np.full(m, 0.2)
    D = np.full(n, 2.0)
    tol = -1.0 if case == "clip_always" else 1e-3
    if case == "nan_x":
        dx[3] = math.nan
    elif case == "nan_y":
        ys[2] = math.inf
    elif case == "big_step":
        xs[5] = 1e7
    elif case == "nan_step":
        xs[0] = math.nan
    elif case == "ok":
        xbar[cols] = 0.0            # inside its bounds: nothing to project
        dx[cols] = 0.0
    x, y = np.zeros(n), np.full(m, 7.0)
    ok = K.accept_step(xbar, dx, xs, ys, 1e6, x, y, lo, hi, rows, cols, coef, D, tol)
    ok_ref, x_ref, y_ref = _reference_acceptance(xbar, dx, xs, ys, 1e6, np.full(m, 7.0), lo, hi, rows, cols, coef, D,
                                                 tol)
    assert ok is ok_ref and ok == (case in ("ok", "clip_tol", "clip_always"))
    np.testing.assert_array_equal(y, y_ref)
    np.testing.assert_array_equal(x, x_ref)        # bit for bit, also where the step was refused (x = xbar + dx)
    if case.startswith("clip"):
        assert not np.array_equal(x, xbar + dx)     # the projection acted


def test_the_fused_prediction_equals_the_numpy_runge_kutta(inertia_wheel):
    """The gate's RK4 prediction (fused packing and stages) equals classical RK4 written with numpy, bit for bit."""
    from rti_tube.control.gate_kernels import _solve_into

    model = inertia_wheel.model
    n, lay = model.n, model.layout
    g = rt.MeasurementGate(model, rt.GateSettings(substeps=3), 1.25e-3, accel_bound=[1.0], noise=[1e-3])
    x0, u, dtil = np.array([0.3, -0.2, 1.5, 4.0]), np.array([0.7]), np.array([0.05, -0.02])

    def deriv(x, t, d):  # type: ignore[no-untyped-def]
        z = np.zeros(lay.size)
        z[lay.q], z[lay.dq], z[lay.u], z[lay.t] = x[:n], x[n:], u, t
        z[lay.dtil] = 0.0 if d is None else d
        bias, mass, acc = np.zeros(n), np.zeros(n * n), np.zeros(n)
        model.kernels.res.value_into(z, model.theta, bias)
        model.kernels.mass.value_into(z, model.theta, mass)
        np.negative(bias, out=bias)
        assert _solve_into(mass, bias, n, np.zeros(n * n + n), acc)
        return np.concatenate([x[n:], acc])

    for d in (dtil, None):
        T, steps = 2.5e-3, 6
        dt = T / steps
        x, t = x0.copy(), 0.1
        for _ in range(steps):
            k0 = deriv(x, t, d)
            k1 = deriv(k0 * (0.5 * dt) + x, t + 0.5 * dt, d)
            k2 = deriv(k1 * (0.5 * dt) + x, t + 0.5 * dt, d)
            k3 = deriv(k2 * dt + x, t + dt, d)
            x = x + ((k0 + (k1 + k2) * 2.0) + k3) * (dt / 6.0)
            t += dt
        out = np.zeros(2 * n)
        assert g.predict_into(x0, u, d, 0.1, T, out)
        np.testing.assert_array_equal(out, x)
        assert not np.array_equal(out, x0)


def test_max_abs_is_nan_wherever_the_nan_is():
    from rti_tube.control.gate import max_abs

    for i in range(4):
        x = np.array([1.0, -3.0, 2.0, 0.5])
        x[i] = math.nan
        assert math.isnan(max_abs(x)), i
    assert max_abs(np.array([1.0, -3.0, 2.0])) == 3.0


def test_drift_along_the_step_ignores_a_column_the_step_does_not_move(two_mass, rng):
    """The step measure (FrozenJacobian(measure="step")) is the held linear model's error along the step,
    ``max |(A - A_ref) s| / max |A_ref s|``: a Jacobian column that the step leaves alone does not count,
    the entry measure counts it. The gradient correction is the same in both."""
    from rti_tube.qp import kernels as K

    ctrl = RTIController(two_mass_p3(two_mass.design, N=8), RTISettings(solver=SolverSettings(osqp=FIXED)))
    ctrl.reset(X0_TM, 0.0, U=np.full((8, 1), 7.0))
    a = ctrl.engine.asm
    a.linearize(ctrl.plan)
    a.freeze_matrix()
    ip = a.A_pattern.indptr
    j = int(np.argmax(np.diff(ip)))             # the column with most entries
    a.A_data[ip[j]:ip[j + 1]] *= 1.5            # the exact Jacobian moved in column j only
    y = rng.standard_normal(a.l.shape[0])
    s = rng.standard_normal(a.q.shape[0])
    s[j] = 0.0
    assert a.drift_and_adjoint(y, s) == 0.0
    q_step = a.q_corrected.copy()
    entry = a.drift_and_adjoint(y)
    assert entry > 0.1
    np.testing.assert_array_equal(a.q_corrected, q_step)
    # along a step that moves column j: the dense formula
    s[j] = 0.7
    A = sps.csc_matrix((a.A_data, a.A_pattern.indices, ip), shape=(a.l.shape[0], a.q.shape[0])).toarray()
    A_ref = sps.csc_matrix((a.A_ref, a.A_pattern.indices, ip), shape=A.shape).toarray()
    want = np.max(np.abs((A - A_ref) @ s)) / np.max(np.abs(A_ref @ s))
    assert a.drift_and_adjoint(y, s) == pytest.approx(want, rel=1e-12)
    np.testing.assert_allclose(a.q_corrected, a.q + (A - A_ref).T @ y, rtol=0, atol=1e-12)
    # no step to measure along: the entry measure; a step that is not finite: refresh
    assert a.drift_and_adjoint(y, np.zeros_like(s)) == entry
    s[0] = math.nan
    assert a.drift_and_adjoint(y, s) == math.inf
    for v in (math.inf, -math.inf):
        s[0] = v
        assert a.drift_and_adjoint(y, s) == math.inf
    out = np.zeros_like(s)
    K.shifted_scaled_step(np.arange(4.0), np.array([1, 2, 3, 3]), np.array([1.0, 2.0, 4.0, 0.5]), out[:4])
    np.testing.assert_array_equal(out[:4], [1.0, 1.0, 0.75, 6.0])


def test_the_step_measure_is_validated():
    with pytest.raises(SettingsError, match="measure"):
        FrozenJacobian(measure="rows")
    with pytest.raises(SettingsError, match="entry_cap"):
        FrozenJacobian(measure="step", entry_cap=-1.0)
    with pytest.raises(SettingsError, match="entry_cap"):
        RTISettings.realtime(1e-3, entry_cap=math.nan)
    assert FrozenJacobian().measure == "entry"


def test_the_entry_cap_refreshes_what_the_step_measure_does_not_see(two_mass, rng):
    """A held matrix wrong in a column the last step left alone: the step measure keeps it, the entry cap
    (the safety net for a step whose direction changes, T7) refreshes it."""
    outcomes = {}
    for cap in (math.inf, 0.1):
        ctrl = RTIController(two_mass_p3(two_mass.design, N=8), RTISettings(solver=SolverSettings(osqp=FIXED)))
        ctrl.reset(X0_TM, 0.0, U=np.full((8, 1), 7.0))
        eng, a = ctrl.engine, ctrl.engine.asm
        ip = a.A_pattern.indptr
        j = int(np.argmax(np.diff(ip)))
        a.A_ref[ip[j]:ip[j + 1]] *= 2.0              # the held matrix is off in column j
        s = rng.standard_normal(a.q.shape[0])
        s[j] = 0.0
        before = eng.backend.matrix_updates
        refreshed = eng.linearize(ctrl.plan, y_bar=np.zeros(a.l.shape[0]), refresh_tol=1.0, step=s, entry_cap=cap)
        outcomes[cap] = (refreshed, eng.backend.matrix_updates - before, a.entry_drift)
    assert outcomes[math.inf][:2] == (False, 0) and outcomes[math.inf][2] > 0.1
    assert outcomes[0.1][:2] == (True, 1)


def test_a_frozen_jacobian_measured_along_the_step_refreshes_less_and_tracks_the_same(two_mass):
    """The same frozen-Jacobian loop with the entry and the step measure at one tolerance: the step measure
    refreshes less often here, and the plans stay within the solver's accuracy of each other."""
    runs = {}
    for measure in ("entry", "step"):
        st = RTISettings(iteration=IterationSettings(frozen_jacobian=FrozenJacobian(refresh_tol=0.05, measure=measure)),
                         solver=SolverSettings(osqp=FIXED))
        ctrl = RTIController(two_mass_p3(two_mass.design, N=20), st)
        us = _loop(ctrl, two_mass.plant_model, 30)
        runs[measure] = (int(ctrl.log.refreshed.sum()), np.asarray(us), ctrl.failures)
    assert runs["step"][0] < runs["entry"][0]          # 21 against 29 when written
    assert runs["entry"][2] == runs["step"][2] == 0
    np.testing.assert_allclose(runs["step"][1], runs["entry"][1], rtol=0, atol=1e-3 * np.max(np.abs(runs["entry"][1])))


def test_the_output_error_kernel_equals_numpy():
    from rti_tube.control.fastlaw import max_abs_diff

    a, b = np.array([0.3, -2.0, 1.25]), np.array([0.1, 0.5, 1.0])
    assert max_abs_diff(a, b) == np.max(np.abs(a - b)) == 2.5
    for i in range(3):
        c = b.copy()
        c[i] = math.nan
        assert math.isnan(max_abs_diff(a, c))


def test_the_entry_cap_may_be_infinite():
    assert FrozenJacobian(measure="step", entry_cap=math.inf).entry_cap == math.inf   # no cap


def test_the_hold_mean_kernel_equals_numpy():
    from rti_tube.control.fastlaw import midpoint_into

    a, b, out = np.array([0.3, -2.0, 1e300]), np.array([0.1, 0.5, 1e300]), np.zeros(3)
    midpoint_into(a, b, out)
    ref = np.add(a, b)
    ref *= 0.5
    np.testing.assert_array_equal(out, ref)          # inf where the sum overflows, as numpy


def test_the_prediction_refuses_an_input_or_estimate_of_the_wrong_length(inertia_wheel):
    from rti_tube.errors import UsageError

    g = rt.MeasurementGate(inertia_wheel.model, rt.GateSettings(substeps=2), 1.25e-3, accel_bound=[1.0], noise=[1e-3])
    x0, out = np.array([0.3, -0.2, 1.5, 4.0]), np.zeros(4)
    assert g.predict_into(x0, [0.7], None, 0.0, 1.25e-3, out)          # a list is an input
    for u, d in (([0.7, 0.1], None), ([0.7], [0.05]), ([0.7], [0.05, 0.0, 1.0])):
        with pytest.raises(UsageError, match="length"):
            g.predict_into(x0, u, d, 0.0, 1.25e-3, out)


def test_the_step_measure_after_a_reset_an_unused_state_and_a_failed_step(two_mass):
    """Without a usable step the entry cap decides; a failed QP step refreshes the matrix at the next prepare."""
    st = RTISettings(iteration=IterationSettings(frozen_jacobian=FrozenJacobian(refresh_tol=1e30, measure="step",
                                                                                entry_cap=1e30)),
                     solver=SolverSettings(osqp=FIXED))
    ctrl = RTIController(two_mass_p3(two_mass.design, N=8), st)
    plant = rt.Plant(two_mass.plant_model)
    x = plant.reset(X0_TM)
    ctrl.reset(x, 0.0, U=np.full((8, 1), 7.0))
    assert not ctrl._step_valid                       # reset: no step yet
    for k in range(3):
        u = ctrl.step(x, k * H_TM)
        x = plant.step(u, H_TM)
    assert ctrl._step_valid and ctrl.log.refreshed[-1] == 0
    ctrl.step(np.full(4, np.nan), 3 * H_TM)           # BAD_STATE: the shifted plan, no step
    assert ctrl.status is RTIStatus.BAD_STATE and not ctrl._step_valid
    ctrl.step(x, 4 * H_TM)                            # entry cap 1e30: kept
    assert ctrl.log.refreshed[-1] == 0
    ctrl.status = RTIStatus.FAILED                    # as after a refused step
    ctrl._step_valid = False
    ctrl.step(x, 5 * H_TM)
    assert ctrl.log.refreshed[-1] == 1                # refreshed after the failure


@pytest.mark.parametrize("times", [0, 1, 3])
def test_the_fused_shift_equals_repeated_shifts(rng, times):
    """The preparation's shift in one call (kernels.shift_plan) equals take_into once per elapsed tick."""
    from rti_tube.qp import kernels as K

    x, y = rng.standard_normal(20), rng.standard_normal(13)
    sx = np.minimum(np.arange(20) + 4, 19).astype(np.int64)
    sy = np.where(np.arange(13) + 3 < 13, np.arange(13) + 3, -1).astype(np.int64)   # -1: a row without successor
    xr, yr = x.copy(), y.copy()
    for _ in range(times):
        t = np.zeros(20)
        K.take_into(xr, sx, t)
        xr = t
        t = np.zeros(13)
        K.take_into(yr, sy, t)
        yr = t
    xbar, ybar = np.full(20, 9.0), np.full(13, 9.0)
    K.shift_plan(x, y, sx, sy, times, xbar, ybar, np.zeros(20), np.zeros(13))
    np.testing.assert_array_equal(xbar, xr)
    np.testing.assert_array_equal(ybar, yr)
    if times:
        assert np.all(ybar[-3:] == 0.0) and not np.array_equal(xbar, x)


def test_the_fused_predictor_feedback_equals_the_numpy_steps(rng):
    """The tangential predictor's feedback kernels (predictor_offset, predictor_place) equal the numpy steps."""
    from rti_tube.qp import kernels as K

    n, m, nu = 14, 9, 2
    xv, x_pred = rng.standard_normal(4), rng.standard_normal(4)
    x_pre, y_pre = rng.standard_normal(n), rng.standard_normal(m)
    G, du = rng.standard_normal((nu, 5)), rng.standard_normal(nu)
    u_idx, x0_idx = np.array([10, 11], dtype=np.int64), np.array([0, 1, 2, 3], dtype=np.int64)
    rows, cols, coef = np.array([2, 5], dtype=np.int64), u_idx.copy(), np.array([1.0, -0.5])
    lo, hi, D = np.full(m, -0.3), np.full(m, 0.3), np.full(n, 1.5)
    # numpy reference (the code before the fusion)
    d_ref = np.zeros(5)
    np.subtract(xv, x_pred, out=d_ref[:4])
    d_ref[4] = 0.25
    x_ref = x_pre.copy()
    corr_ref = G @ d_ref + du
    x_ref[u_idx] = corr_ref
    x_ref[x0_idx] = xv
    K.project_bounds(x_ref, lo, hi, rows, cols, coef, D, -1.0)
    # fused
    x, y, d, u = np.zeros(n), np.zeros(m), np.zeros(5), np.zeros(nu)
    K.predictor_offset(xv, x_pred, x_pre, y_pre, x, y, d)
    d[4] = 0.25
    np.testing.assert_array_equal(d, d_ref)
    np.testing.assert_array_equal(y, y_pre)
    corr = np.zeros(nu)
    np.dot(G, d, out=corr)
    K.predictor_place(corr, du, u_idx, x0_idx, xv, x, lo, hi, rows, cols, coef, D, u)
    np.testing.assert_array_equal(x, x_ref)
    np.testing.assert_array_equal(u, x_ref[u_idx])
    assert np.any(x_ref[u_idx] != corr_ref)        # the clip acted on at least one input


@pytest.mark.parametrize("aux", [False, True])
def test_the_fused_plan_inputs_equal_the_numpy_policy(rng, aux):
    """Supervisor._keep_plan's kernel (keep_plan_inputs): k_m u + k_a u_aux per row, and its finiteness."""
    from rti_tube.qp import kernels as K

    plan = rng.standard_normal(30)
    iu = np.arange(0, 12, 2, dtype=np.int64)
    ia = np.arange(1, 13, 2, dtype=np.int64) if aux else np.zeros(0, dtype=np.int64)
    out = np.zeros((3, 2))
    assert K.keep_plan_inputs(plan, iu, ia, 1.5, -0.25, out)
    ref = plan[iu] * 1.5 + plan[ia] * -0.25 if aux else plan[iu]
    np.testing.assert_array_equal(out, ref.reshape(3, 2))
    plan[iu[4]] = math.nan
    assert not K.keep_plan_inputs(plan, iu, ia, 1.5, -0.25, out)


def test_copy_abs_max_equals_numpy():
    from rti_tube.qp import kernels as K

    a = np.array([0.5, -3.0, 2.0])
    b = np.zeros(3)
    assert K.copy_abs_max(a, b) == 3.0
    np.testing.assert_array_equal(b, a)
    assert K.copy_abs_max(np.zeros(0), np.zeros(0)) == 0.0
    for i in range(3):
        c = a.copy()
        c[i] = math.nan
        assert math.isnan(K.copy_abs_max(c, b)), i
