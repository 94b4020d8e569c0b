"""The real-time path: fused kernels against the reference path, factorization counters, iteration caps,
rho from OSQP's estimate, the RTI's two phases (prepare_next), shadow activation, the runner's split.

No wall-clock assert: the runner runs on a virtual clock, and every cap is checked through the
iteration counts it produces.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import rti_tube as rt
from engine_problems import H_TM, X0_TM, two_mass_feedforward, two_mass_p3, two_mass_reference
from rti_tube.ancillary.sampled_tube import TubeBounds
from rti_tube.control.fastlaw import TickLaw
from rti_tube.qp.osqp_backend import OSQPBackend
from rti_tube.transcription.problems import Horizon, TubeMPCProblem


def _p3s(design, model, N: int = 6, **kw):  # type: ignore[no-untyped-def]
    base = dict(design=design, reference=two_mass_reference(), horizon=Horizon(N=N, h=H_TM), R=0.5, tube="sampled",
                prediction="policy", k_m=2.0, k_a=1.0, tracking_Q=100.0, terminal="soft",
                tube_bounds=TubeBounds(force=(0.2, 0.1)), tube_plants=(model.with_params(b=11.0),))
    base.update(kw)
    return TubeMPCProblem(**base)


# ------------------------------------------------------------------ fused kernels vs the reference path
def test_tick_law_equals_the_design_and_the_transcription(two_mass, rng) -> None:
    """u_ida, H_d, the tube terms, the output error, the measured width and the promised width (with a damper
    mismatch, F3.4) equal the validated reference methods."""
    d, m = two_mass.design, two_mass.model
    ctrl = rt.RTIController(_p3s(d, m))
    ctrl.reset(X0_TM, 0.0, U=np.full((6, 1), 7.0))
    ctrl.feedback(X0_TM, 0.0)
    tr = ctrl.tr
    law = TickLaw(m, d, tr)
    for _ in range(5):
        x = X0_TM + 0.1 * rng.normal(size=4)
        r, dt = np.array([1.0 + 0.1 * rng.normal()]), 0.1 * rng.normal(size=2)
        a, c = abs(rng.normal()), abs(rng.normal())
        np.testing.assert_allclose(law.u_ida(x, a, c, r, dt), d.u_ida(x, alpha=a, c=c, r=r, dtil=dt), rtol=1e-14)
        assert law.H_d(x, r, dt) == pytest.approx(d.H_d(x, r=r, dtil=dt), rel=1e-14)
        ref_terms = d.kernels.tube_terms.value(d.point(x, r=r, dtil=dt), d.theta)
        np.testing.assert_allclose(law.tube_terms(x, r, dt), ref_terms, rtol=1e-14)
        assert law.output_error(x, r) == pytest.approx(float(np.max(np.abs(r - m.output(x[:2])))), rel=1e-14)
        assert law.measured_width(x, r, dt) == pytest.approx(tr.measured_width(x, r, dt), rel=1e-12)
    assert tr.sampled.mismatch_cols.size     # the zeta term of the promise is exercised
    dt = 0.05 * rng.normal(size=2)
    ref = tr.planned_widths(ctrl.plan, dt)[1]
    assert law.promised_width(ctrl.plan, tr.reference_window[1], dt) == pytest.approx(ref, rel=1e-12)


def _tube_loop(two_mass):  # type: ignore[no-untyped-def]
    """The sampled-tube P3 (8 nodes) under Algorithm 1 with the MPC at every tick, its plant, reset at X0_TM."""
    ff = two_mass_feedforward(two_mass.model)
    ctrl = rt.RTIController(_p3s(two_mass.design, two_mass.model, N=8))
    sup = rt.Supervisor(ff, ctrl, rt.SupervisorSettings(tolerance=0.05, k_m=2.0, k_a=1.0, mpc_always=True))
    plant = rt.Plant(two_mass.plant_model, integrator="DOP853")
    x = plant.reset(X0_TM)
    sup.reset(x)
    return sup, ctrl, plant, x


def test_supervisor_logs_the_same_widths_as_the_reference_path(two_mass) -> None:
    sup, ctrl, plant, x = _tube_loop(two_mass)
    for k in range(4):
        u = sup.step(x, k * H_TM)
        lg = sup.log
        i = lg.n - 1
        assert lg.c[i] == pytest.approx(ctrl.tr.measured_width(lg.x[i], sup.y_ref(k * H_TM),
                                                               lg.dtil[i]) ** 2, rel=1e-12)
        assert lg.c_plan[i] == pytest.approx(ctrl.tr.planned_widths(ctrl.plan, lg.dtil[i])[1] ** 2, rel=1e-12)
        x = plant.step(u, H_TM)


# ------------------------------------------------------------------ factorizations
def test_factorizations_are_counted_per_tick_and_a_class_change_counts(two_mass) -> None:
    ctrl = rt.RTIController(two_mass_p3(two_mass.design, N=8))
    ctrl.reset(X0_TM, 0.0, U=np.full((8, 1), 7.0))
    for k in range(5):
        ctrl.step(X0_TM, k * H_TM)
    lg = ctrl.log
    assert lg.factorizations[0] >= 1                  # the setup
    assert np.all(lg.factorizations[1:] >= 1)         # one matrix push per tick, plus the adaptive rho updates
    assert np.all(lg.factorizations[1:] == 1 + lg.rho_updates[1:])
    assert np.all(lg.t_factor[1:] > 0.0) and np.all(lg.t_solve[1:] > 0.0)
    # a bounds update that moves a row between free, inequality and equality refactorizes in OSQP: counted
    b = ctrl.engine.backend
    assert isinstance(b, OSQPBackend)
    a = ctrl.engine.asm
    n0 = b.factorizations
    lo, hi = a.l.copy(), a.u.copy()
    i = int(np.flatnonzero((hi - lo) > 1.0)[0])
    lo[i] = hi[i]
    b.update(l=lo, u=hi)
    assert b.class_changes == 1 and b.factorizations == n0 + 1
    b.update(l=lo, u=hi)                              # the same classes: no refactorization
    assert b.factorizations == n0 + 1


def test_the_preset_factorizes_once_per_tick_on_a_shrinking_horizon(two_mass) -> None:
    """The merged terminal rows: the moving terminal equality never changes a row's class (one factorization)."""
    prob = dataclasses.replace(two_mass_p3(two_mass.design, N=12), horizon=Horizon(N=12, h=H_TM, mode="shrinking"),
                               reference=rt.Reference(two_mass_reference().values[:12], h=H_TM))
    ctrl = rt.RTIController(prob, rt.RTISettings.realtime(H_TM))
    ctrl.reset(X0_TM, 0.0, U=np.full((12, 1), 7.0))
    for k in range(1, 8):
        ctrl.step(X0_TM, k * H_TM)
    assert np.all(ctrl.log.factorizations[1:] <= 1)     # a refresh of the (frozen) matrix, or none
    assert ctrl.engine.backend.class_changes == 0
    exact = dataclasses.replace(rt.RTISettings.realtime(H_TM), iteration=rt.IterationSettings())
    c2 = rt.RTIController(prob, exact)
    c2.reset(X0_TM, 0.0, U=np.full((12, 1), 7.0))
    for k in range(1, 8):
        c2.step(X0_TM, k * H_TM)
    assert np.all(c2.log.factorizations[1:] == 1)       # the exact Jacobian: exactly one per tick, never two


# ------------------------------------------------------------------ caps and rho
def test_iterations_are_capped_by_the_measured_factorization_time(two_mass) -> None:
    """The cap is ``max(min_iter, floor(f t_factorization / t_iteration))`` (not max_iter), whatever the machine's speed.

    The formula is checked on given times; the closed loop with a factor so small that the cap is
    ``min_iter`` on any machine runs exactly ``min_iter`` iterations per tick, and without the cap more.
    """
    st = rt.RTISettings.realtime(H_TM)
    bud = dataclasses.replace(st.budget, tick=10.0, feedback=None)
    ctrl = rt.RTIController(two_mass_p3(two_mass.design, N=20), dataclasses.replace(st, budget=bud))
    ctrl.reset(X0_TM, 0.0, U=np.full((20, 1), 7.0))
    assert ctrl._t_fact > 0.0          # timed at setup (a frozen Jacobian may never refactorize in the loop)
    # the formula, on times given rather than measured
    ctrl._t_fact, ctrl._t_iter = 1e-3, 1e-5
    f = bud.iterations_per_factorization
    assert ctrl._iteration_cap(bud, left=1.0) == max(bud.min_iter, int(f * 1e-3 / 1e-5))
    assert ctrl._iteration_cap(bud, left=5.5e-5) == max(bud.min_iter, 5)               # the budget binds first
    assert ctrl._iteration_cap(bud, left=-1.0) == bud.min_iter                        # nothing left: the floor
    # closed loop: a factor that makes the cap min_iter on any machine (t_factorization / t_iteration < 1e9)
    tiny = dataclasses.replace(st, budget=dataclasses.replace(bud, iterations_per_factorization=1e-9, min_iter=3))
    c1 = rt.RTIController(two_mass_p3(two_mass.design, N=20), tiny)
    c1.reset(X0_TM, 0.0, U=np.full((20, 1), 7.0))
    for k in range(1, 12):
        c1.step(X0_TM, k * H_TM)
    assert np.all(c1.log.qp_iter[1:12] == 3)
    uncapped = dataclasses.replace(st, budget=dataclasses.replace(bud, iterations_per_factorization=None, min_iter=3))
    c2 = rt.RTIController(two_mass_p3(two_mass.design, N=20), uncapped)
    c2.reset(X0_TM, 0.0, U=np.full((20, 1), 7.0))
    for k in range(1, 12):
        c2.step(X0_TM, k * H_TM)
    it2 = c2.log.qp_iter[1:12]
    assert np.all(it2 >= 3) and it2.max() > 3 and it2.max() < st.osqp.max_iter


def test_a_feedback_budget_of_nothing_runs_the_floor(two_mass) -> None:
    st = rt.RTISettings.realtime(H_TM)
    st = dataclasses.replace(st, budget=dataclasses.replace(st.budget, tick=10.0, feedback=1e-12, min_iter=2))
    ctrl = rt.RTIController(two_mass_p3(two_mass.design, N=10), st)
    ctrl.reset(X0_TM, 0.0, U=np.full((10, 1), 7.0))
    for k in range(1, 6):
        ctrl.step(X0_TM, k * H_TM)
    assert np.all(ctrl.log.qp_iter[1:] == 2)


def test_rho_from_estimate_lowers_rho_for_the_two_mass_and_only_lowers(two_mass) -> None:
    st = rt.RTISettings.realtime(H_TM)
    ctrl = rt.RTIController(two_mass_p3(two_mass.design, N=20), st)
    ctrl.reset(X0_TM, 0.0, U=np.full((20, 1), 7.0))
    assert ctrl.rho < st.osqp.rho                      # the two-mass QP wants a far smaller step than 10
    n = ctrl.engine.backend.rho_updates
    ctrl.reset(X0_TM, 0.0, U=np.full((20, 1), 7.0))    # a later reset does not calibrate again
    assert ctrl.engine.backend.rho_updates == n
    low = dataclasses.replace(st, solver=dataclasses.replace(st.solver, osqp=dataclasses.replace(st.osqp, rho=1e-3)))
    c2 = rt.RTIController(two_mass_p3(two_mass.design, N=20), low)
    c2.reset(X0_TM, 0.0, U=np.full((20, 1), 7.0))
    assert c2.rho <= 1e-3                              # osqp.rho bounds the estimate from above


# ------------------------------------------------------------------ two phases, shadow activation, runner
def _loop(two_mass, shadow: bool, mpc_always: bool = False, tol: float = 0.05):  # type: ignore[no-untyped-def]
    ff = two_mass_feedforward(two_mass.model)
    ctrl = rt.RTIController(two_mass_p3(two_mass.design, N=8))
    sup = rt.Supervisor(ff, ctrl, rt.SupervisorSettings(tolerance=tol, k_m=1.0, k_a=0.0, mpc_always=mpc_always,
                                                        shadow=shadow))
    return sup, rt.Plant(two_mass.plant_model, integrator="DOP853")


def test_prepare_next_gives_the_same_loop_as_one_phase_ticks(two_mass) -> None:
    """Without an observer the two phases compute the same ticks: prepare_next only moves work before the sample."""
    xs = {}
    for two in (False, True):
        sup, plant = _loop(two_mass, shadow=True, mpc_always=True)
        x = plant.reset(X0_TM)
        sup.reset(x)
        X = []
        for k in range(8):
            u = sup.step(x, k * H_TM)
            if two:
                sup.prepare_next()
            x = plant.step(u, H_TM)
            X.append(x)
        xs[two] = np.array(X)
        if two:
            assert sup.gate.predicted_ahead >= 6          # the gate's prediction was made ahead of the sample
            assert sup.ctrl.log.t_prepare[1:].min() > 0.0  # the prepare time is kept with the tick it served
    np.testing.assert_allclose(xs[True], xs[False], rtol=0, atol=1e-9)


def test_shadow_ticks_make_the_switch_on_a_warm_tick(two_mass) -> None:
    """With shadow ticks (run after the input, in prepare_next) the MPC is never reset inside the loop."""
    sup, plant = _loop(two_mass, shadow=True, tol=0.02)
    x = plant.reset(X0_TM)
    sup.reset(x)
    sup.prime(x, 0.0)
    resets = []
    real = sup.ctrl.reset

    def counted(*a, **k):  # type: ignore[no-untyped-def]
        resets.append(1)
        return real(*a, **k)

    sup.ctrl.reset = counted  # type: ignore[method-assign]
    for k in range(30):
        u = sup.step(x, k * H_TM)
        sup.prepare_next()
        x = plant.step(u, H_TM)
    used = sup.log.used_mpc[: sup.log.n]
    assert used.any() and not used.all()              # Algorithm 1 switched
    assert not resets and sup.deferred_shadows > 0
    assert sup.ctrl.engine.backend.setups == 1


def test_a_deferred_shadow_tick_that_never_runs_is_dropped(two_mass) -> None:
    sup, plant = _loop(two_mass, shadow=True, tol=10.0)   # the MPC stays off: every tick is a shadow tick
    x = plant.reset(X0_TM)
    sup.reset(x)
    u = sup.step(x, 0.0)
    sup.prepare_next()                                    # tick 0's shadow ran inline; from now on deferred
    x = plant.step(u, H_TM)
    u = sup.step(x, H_TM)
    assert sup._pending_shadow
    x = plant.step(u, H_TM)
    u = sup.step(x, 2 * H_TM)                             # no prepare_next in between: dropped, inline again
    assert not sup._pending_shadow and np.all(np.isfinite(u))


def test_runner_two_phases_split_the_tick(two_mass) -> None:
    sup, plant = _loop(two_mass, shadow=False, mpc_always=True)
    x = plant.reset(X0_TM)
    sup.reset(x)
    sup.prime(x, 0.0)
    c = rt.VirtualClock(step=1e-6)
    st = rt.FixedRateSettings(period=H_TM, prepare_ahead=True)
    b = sup.ctrl.engine.backend
    f0, tf0, ts0 = b.factorizations, b.t_factor, b.t_solve
    res = rt.FixedRateRunner(sup, plant, st, clock=c, sleep=c.sleep).run(x, 6, t0=0.0, u0=np.zeros(1))
    lg = res.log
    assert res.summary.misses == 0
    np.testing.assert_allclose(lg.compute[:6], lg.t_feedback[:6] + lg.t_prepare[:6], rtol=1e-12)
    assert np.all(lg.factorizations[:5] >= 1) and np.all(np.isfinite(lg.t_factor[:6]))
    # every factorization and solve of the run is in exactly one tick's split (the backend's own wall times:
    # the loop clock here is virtual)
    assert int(np.sum(lg.factorizations[:6])) == b.factorizations - f0
    assert abs(float(np.sum(lg.t_factor[:6])) - (b.t_factor - tf0)) < 1e-12
    assert abs(float(np.sum(lg.t_solve[:6])) - (b.t_solve - ts0)) < 1e-12
    s = str(res.summary)
    assert "OSQP factorization" in s and "our code" in s and "factorizations" in s
    assert math.isfinite(res.summary.ours_p50)


def test_the_observers_half_update_ahead_is_the_same_update(two_mass) -> None:
    """With an observer, prepare_next computes the half of its next update that needs no sample: same estimates."""
    d = {}
    for two in (False, True):
        ff = two_mass_feedforward(two_mass.model)
        obs = rt.DisturbanceObserver(two_mass.model, rt.observer_gain(two_mass.model, 1.0))
        sup = rt.Supervisor(ff, None, rt.SupervisorSettings(tolerance=0.05), observer=obs)
        plant = rt.Plant(two_mass.plant_model, integrator="DOP853")
        x = plant.reset(X0_TM)
        sup.reset(x)
        for k in range(6):
            u = sup.step(x, k * H_TM)
            if two:
                sup.prepare_next()
                assert obs._ahead
            x = plant.step(u, H_TM)
        d[two] = sup.log.dtil[: sup.log.n].copy()
    np.testing.assert_array_equal(d[True], d[False])


class _TinyPlant:
    class model:
        m = 1

    def step(self, u, h):  # type: ignore[no-untyped-def]
        return np.zeros(2)


class _GcRecorder:
    """A controller that records, per step, whether the collector runs and whether the heap is frozen."""

    def __init__(self, events: list[tuple[str, bool, bool]]) -> None:
        self.events = events

    def note(self, what: str) -> None:
        import gc

        self.events.append((what, gc.isenabled(), gc.get_freeze_count() > 0))

    def step(self, x, t):  # type: ignore[no-untyped-def]
        self.note("step")
        return np.zeros(1)


def test_the_runner_pauses_the_garbage_collector_and_restores_it() -> None:
    import gc

    events: list[tuple[str, bool, bool]] = []
    c = rt.VirtualClock(step=1e-6)
    for pause in (True, False):
        events.clear()
        assert gc.isenabled()
        rt.FixedRateRunner(_GcRecorder(events), _TinyPlant(), rt.FixedRateSettings(period=1e-3, pause_gc=pause),
                           clock=c, sleep=c.sleep).run(np.zeros(2), 3)
        assert [e[1] for e in events] == [not pause] * 3 and gc.isenabled()


def test_warm_up_runs_after_the_collection_and_before_the_first_tick() -> None:
    events: list[tuple[str, bool, bool]] = []
    ctrl = _GcRecorder(events)
    c = rt.VirtualClock(step=1e-6)
    for pause in (True, False):
        events.clear()
        rt.FixedRateRunner(ctrl, _TinyPlant(), rt.FixedRateSettings(period=1e-3, pause_gc=pause), clock=c,
                           sleep=c.sleep).run(np.zeros(2), 2, warm_up=lambda: ctrl.note("warm_up"))
        # once, first; with the pause inside it (collector off, the heap frozen), as the ticks
        assert [e[0] for e in events] == ["warm_up", "step", "step"]
        assert events[0][1:] == events[1][1:] == ((False, True) if pause else (True, False))


def test_two_phase_bookkeeping_after_the_input_logs_the_same(two_mass) -> None:
    """The plan's fallback inputs and the promised width are written after the input in two phases: same log."""
    logs = {}
    for two in (False, True):
        sup, _, plant, x = _tube_loop(two_mass)
        for k in range(6):
            u = sup.step(x, k * H_TM)
            if two:
                sup.prepare_next()
            x = plant.step(u, H_TM)
        lg = sup.log
        logs[two] = (lg.c_plan[: lg.n].copy(), lg.u_plan[: lg.n].copy(), lg.plan_len[: lg.n].copy())
    for a, b in zip(logs[True], logs[False]):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0.0)
    assert np.all(np.isfinite(logs[True][0]))


def test_presolve_in_prepare_next_uses_the_gates_prediction(two_mass) -> None:
    """In two phases the presolve of tick k + 1 solves for the gate's prediction of its sample (the last state
    and the input the plant now holds), not for the shifted plan's first node; a controller stepped on its
    own (no prediction given) keeps the plan's node."""
    ff = two_mass_feedforward(two_mass.model)
    st = rt.RTISettings(presolve=rt.PresolveSettings(max_iter=20))
    ctrl = rt.RTIController(two_mass_p3(two_mass.design, N=8), st)
    sup = rt.Supervisor(ff, ctrl, rt.SupervisorSettings(tolerance=0.05, k_m=1.0, k_a=0.0, mpc_always=True))
    plant = rt.Plant(two_mass.plant_model, integrator="DOP853")
    x = plant.reset(X0_TM)
    sup.reset(x)
    rx = ctrl.tr.nlp.rows.index("x_init")[0]
    used = 0
    for k in range(6):
        u = sup.step(x, k * H_TM)
        sup.prepare_next()
        pred = sup.gate.prediction
        if pred is not None and ctrl._presolved:
            used += 1
            np.testing.assert_array_equal(ctrl._x_pred, pred)
            np.testing.assert_array_equal(ctrl.tr.nlp.lo[rx], pred)   # the presolved QP's initial state
            plan_node = ctrl._xbar[ctrl._x0_idx]
            assert np.max(np.abs(plan_node - pred)) > 0.0               # a different point than the plan's node
        x = plant.step(u, H_TM)
    assert used >= 4
    # the controller alone: prepare without a prediction presolves at the shifted plan's first node,
    # a non-finite prediction is not used, a prediction of the wrong length is refused
    ctrl.prepare(6 * H_TM)
    np.testing.assert_array_equal(ctrl._x_pred, ctrl._xbar[ctrl._x0_idx])
    ctrl.feedback(x, 6 * H_TM)
    ctrl.prepare(7 * H_TM, x_pred=np.full(4, np.nan))
    np.testing.assert_array_equal(ctrl._x_pred, ctrl._xbar[ctrl._x0_idx])
    ctrl.feedback(x, 7 * H_TM)
    with pytest.raises(rt.UsageError, match="length 4"):
        ctrl.prepare(8 * H_TM, x_pred=np.zeros(3))


def test_the_feedbacks_warm_start_is_made_in_prepare(two_mass) -> None:
    """prepare() warm-starts the backend (zero step, shifted dual); the feedback after it only solves. A
    feedback that no prepare preceded (after reset, or the same tick again) warm-starts itself."""
    ctrl = rt.RTIController(two_mass_p3(two_mass.design, N=8), rt.RTISettings.realtime(H_TM))
    ctrl.reset(X0_TM, 0.0, U=np.full((8, 1), 7.0))
    b = ctrl.engine.backend
    calls: list[str] = []
    real_ws, real_solve = b.warm_start, b.solve

    def ws(x, y):  # type: ignore[no-untyped-def]
        calls.append("warm")
        np.testing.assert_array_equal(x, 0.0)
        return real_ws(x, y)

    def solve():  # type: ignore[no-untyped-def]
        calls.append("solve")
        return real_solve()

    b.warm_start, b.solve = ws, solve  # type: ignore[method-assign]
    ctrl.feedback(X0_TM, 0.0)                 # after reset: its own warm start
    assert calls == ["warm", "solve"]
    calls.clear()
    ctrl.prepare(H_TM)
    assert calls == ["warm"]                   # made ahead of the sample
    ctrl.feedback(X0_TM, H_TM)
    assert calls == ["warm", "solve"]          # the feedback only solved
    calls.clear()
    ctrl.step(X0_TM, H_TM)                     # the same tick again: nothing prepared, so it warm-starts
    assert calls == ["warm", "solve"]
