"""Settings that cannot drift, time past the reference and clock jitter, bounded recovery inputs (R2, R4).

* ``Supervisor.settings`` is read-only; :meth:`Supervisor.reconfigure` validates a change as the
  constructor does and puts it in force from the next tick (the five cases of the issue: a new
  ``u_max``, a ``k_m`` the constructor refuses, the ancillary fallback on a ZOH-unstable design, a
  disabled gate, a settings object that is not one).
* A timestamp past the reference's last sample is never adopted; the supervisor's own count stops at
  the last sample; both are flagged ``TIME_PAST_END``.
* Timestamps within ``time_jitter`` periods of the next tick are that tick: jitter up to 0.75 h
  changes nothing, where it used to re-sync the clock and restart the MPC cold.
* A failed QP's tick is flagged ``PLAN_SHIFTED`` and its input stays in the recovery bound.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import rti_tube as rt
from engine_problems import H_TM, X0_TM, two_mass_feedforward, two_mass_p3
from rti_tube.control.recovery import RecoveryLimiter, RecoverySettings
from rti_tube.control.supervisor import TickEvent


@pytest.fixture(scope="module")
def ff(two_mass):  # type: ignore[no-untyped-def]
    return two_mass_feedforward(two_mass.model)


def supervisor(two_mass, ff, **kw):  # type: ignore[no-untyped-def]
    kw.setdefault("tolerance", 1e-9)
    kw.setdefault("mpc_always", True)
    return rt.Supervisor(ff, rt.RTIController(two_mass_p3(two_mass.design, N=8)), rt.SupervisorSettings(**kw))


def run(sup, plant, n, *, sample=None, time=None, on_tick=None):  # type: ignore[no-untyped-def]
    x = plant.reset(X0_TM)
    sup.reset(x)
    us = []
    for k in range(n):
        if on_tick is not None:
            on_tick(k, sup)
        t = k * H_TM
        u = sup.step(sample(k, x) if sample else x, time(k, t) if time else t)
        us.append(u.copy())
        x = plant.step(u, H_TM)
    return np.array(us)


# ------------------------------------------------------------------------------------------ settings
def test_settings_cannot_be_replaced_under_a_running_supervisor(two_mass, ff) -> None:
    sup = supervisor(two_mass, ff)
    before = sup.settings
    for value in ("garbage", dataclasses.replace(before, u_max=1.0)):
        with pytest.raises(rt.UsageError, match="reconfigure"):
            sup.settings = value  # type: ignore[misc]
    assert sup.settings is before
    with pytest.raises(rt.SettingsError, match="SupervisorSettings"):
        sup.reconfigure("garbage")  # type: ignore[arg-type]
    with pytest.raises(rt.SettingsError):
        sup.reconfigure(no_such_field=1)
    assert sup.settings is before
    u = run(sup, rt.Plant(two_mass.plant_model), 3)          # the supervisor still runs, unharmed
    assert np.all(np.isfinite(u)) and sup.faults == 0


def test_a_new_u_max_takes_effect_at_the_next_tick(two_mass, ff) -> None:
    plant = rt.Plant(two_mass.plant_model)
    free = run(supervisor(two_mass, ff), plant, 6)
    limit = 0.5 * float(np.max(np.abs(free[3:])))
    sup = supervisor(two_mass, ff)
    u = run(sup, plant, 6, on_tick=lambda k, s: s.reconfigure(u_max=limit) if k == 3 else None)
    np.testing.assert_allclose(u[:3], free[:3])
    assert np.max(np.abs(u[3:])) <= limit * (1 + 1e-12) and sup.u_max == limit
    assert all(sup.log.events[k] & TickEvent.SATURATED for k in range(3, 6) if abs(free[k, 0]) > limit)


def test_a_k_m_the_constructor_refuses_is_refused(two_mass, ff) -> None:
    prob = two_mass_p3(two_mass.design, N=8, prediction="policy", tracking_Q=100.0, terminal="soft")
    settings = rt.SupervisorSettings(tolerance=1e-9, mpc_always=True)
    sup = rt.Supervisor(ff, rt.RTIController(prob), settings)
    with pytest.raises(rt.SettingsError, match=r"predicts with \(k_m, k_a\)"):
        rt.Supervisor(ff, rt.RTIController(prob), dataclasses.replace(settings, k_m=2.0))
    with pytest.raises(rt.SettingsError, match=r"predicts with \(k_m, k_a\)"):
        sup.reconfigure(k_m=2.0)
    with pytest.raises(rt.SettingsError, match="`k_m`"):
        sup.reconfigure(k_m=math.nan)
    assert sup.settings is settings


def test_the_ancillary_fallback_is_refused_where_the_law_is_not_zoh_stable() -> None:
    from rti_tube.studies.experiment import build, wire
    from rti_tube.studies.scenarios import get_scenario

    sc = get_scenario("inertia_wheel_printed").with_(tf=0.02, n_intervals=16)
    sup = wire(build(sc), "p3").supervisor
    assert sup.ancillary_radius > 1.0
    before = sup.settings
    with pytest.raises(rt.SettingsError, match="not stable under the zero-order hold"):
        sup.reconfigure(fallback="ancillary")
    assert sup.settings is before and sup.fallback_kind == "plan"
    sup.reconfigure(fallback="plan")
    assert sup.settings.fallback == "plan" and sup.fallback_kind == "plan"


def test_a_disabled_gate_takes_effect(two_mass, ff) -> None:
    """With the gate on, an outlier is rejected; after reconfigure(gate=disabled) the same outlier is used."""
    plant = rt.Plant(two_mass.plant_model)

    def outlier(k, x):  # type: ignore[no-untyped-def]
        return x + np.array([5.0, 0.0, 0.0, 0.0]) if k == 5 else x

    sup = supervisor(two_mass, ff)
    run(sup, plant, 7, sample=outlier)
    assert sup.log.events[5] & TickEvent.SAMPLE_INCONSISTENT
    sup = supervisor(two_mass, ff)
    gate0 = sup.gate
    run(sup, plant, 7, sample=outlier, on_tick=lambda k, s: s.reconfigure(gate=rt.GateSettings.disabled())
        if k == 3 else None)
    assert sup.gate is not gate0 and not sup.gate.settings.enabled
    assert not sup.log.events[5] & int(TickEvent.rejected_sample())
    assert sup.log.x[5, 0] > 4.0      # the outlier was the state used


def test_run_realtime_changes_its_supervisor_through_reconfigure(monkeypatch: pytest.MonkeyPatch) -> None:
    """The library's own fixed-rate run changes the settings through the validated path (and restores them)."""
    from rti_tube.studies.realtime import run_realtime
    from rti_tube.studies.scenarios import get_scenario

    calls: list[dict] = []
    orig = rt.Supervisor.reconfigure

    def spy(self, settings=None, /, **changes):  # type: ignore[no-untyped-def]
        calls.append(dict(changes, whole=settings is not None))
        return orig(self, settings, **changes)

    monkeypatch.setattr(rt.Supervisor, "reconfigure", spy)
    sc = get_scenario("two_mass").with_(tf=3.0, n_intervals=12)
    clock = rt.VirtualClock()
    st = rt.FixedRateSettings(period=sc.h, overrun="skip", spin=0.0)
    res, sup = run_realtime(sc, "p3", settings=st, warmup_ticks=2, clock=clock, sleep=clock.sleep)
    assert {"max_time_skip": 12, "whole": False} in calls and {"mpc_always": True, "whole": False} in calls
    assert sup.settings.max_time_skip == 12 and not sup.settings.mpc_always


# ------------------------------------------------------------------------------------------ time
def test_a_clock_past_the_reference_is_never_adopted(two_mass, ff) -> None:
    """Timestamps 1000 periods ahead from tick 4 on: served on the supervisor's own count, flagged, no re-sync."""
    plant = rt.Plant(two_mass.plant_model)
    ref = run(supervisor(two_mass, ff), plant, 10)
    sup = supervisor(two_mass, ff)
    u = run(sup, plant, 10, time=lambda k, t: t + 1000 * H_TM if k >= 4 else t)
    assert list(sup.log.k[:10]) == list(range(10))
    assert all(sup.log.events[k] & TickEvent.TIME_PAST_END for k in range(4, 10))
    assert not any(sup.log.events[k] & TickEvent.TIME_RESYNC for k in range(10))
    np.testing.assert_allclose(u, ref, rtol=1e-6, atol=1e-9)


def test_the_own_count_stops_at_the_last_sample(two_mass, ff) -> None:
    """Stepped beyond the reference's end, the supervisor serves its last sample again (flagged), never beyond."""
    last = ff.t.shape[0] - 1
    sup = supervisor(two_mass, ff, mpc_always=False, tolerance=10.0)   # the feed-forward: cheap ticks
    plant = rt.Plant(two_mass.plant_model)
    x = plant.reset(X0_TM)
    sup.reset(x)
    for k in range(last + 5):
        u = sup.step(x, k * H_TM)
        assert np.all(np.isfinite(u))
    ks = sup.log.k[: sup.log.n]
    assert int(ks.max()) == last and list(ks[-5:]) == [last] * 5
    assert all(sup.log.events[i] & TickEvent.TIME_PAST_END for i in range(last + 1, last + 5))
    assert not sup.log.events[last] & TickEvent.TIME_PAST_END


@pytest.mark.parametrize("amplitude", [0.45, 0.74])
def test_jitter_within_the_documented_range_changes_nothing(two_mass, ff, amplitude: float) -> None:
    """Timestamps jittered by up to ``amplitude`` periods: the same ticks served and the same inputs, no restart."""
    plant = rt.Plant(two_mass.plant_model)
    ref = run(supervisor(two_mass, ff), plant, 16)
    jitter = amplitude * np.random.default_rng(3).choice([-1.0, 1.0], size=16) * np.random.default_rng(4).uniform(
        0.6, 1.0, size=16)
    sup = supervisor(two_mass, ff)
    u = run(sup, plant, 16, time=lambda k, t: t + jitter[k] * H_TM)
    assert list(sup.log.k[:16]) == list(range(16))
    ev = sup.log.events[:16]
    assert not np.any(ev & int(TickEvent.TIME_RESYNC | TickEvent.TIME_REJECTED | TickEvent.TIME_SKIPPED))
    np.testing.assert_array_equal(u, ref)


def test_jitter_beyond_the_range_is_what_the_setting_says(two_mass, ff) -> None:
    """The checks can fail: with ``time_jitter = 0.5`` (snapping only) the same 0.74 h jitter re-syncs the clock."""
    plant = rt.Plant(two_mass.plant_model)
    jitter = 0.74 * np.array([(-1.0) ** (k // 2) for k in range(16)])   # two late, two early, ...
    sup = supervisor(two_mass, ff, time_jitter=0.5)
    run(sup, plant, 16, time=lambda k, t: t + jitter[k] * H_TM)
    assert np.any(sup.log.events[:16] & int(TickEvent.TIME_RESYNC | TickEvent.TIME_REJECTED))


# ------------------------------------------------------------------------------------------ recovery inputs
def test_a_failed_qp_tick_is_flagged_and_bounded(two_mass, ff) -> None:
    """One QP that fails: the shifted plan's tick carries PLAN_SHIFTED and stays inside the recovery bound."""
    from rti_tube.qp.backend import QPResult, QPStatus

    plant = rt.Plant(two_mass.plant_model)
    sup = supervisor(two_mass, ff)
    ctrl = sup.ctrl
    inner = ctrl.engine.backend

    class Failing:
        def __getattr__(self, name):  # type: ignore[no-untyped-def]
            return getattr(inner, name)

        def solve(self):  # type: ignore[no-untyped-def]
            r = inner.solve()
            return QPResult(QPStatus.PRIMAL_INFEASIBLE, r.iterations, r.x, r.y, r.objective, r.solve_time, r.update_time)

    def fail_at_5(k, s):  # type: ignore[no-untyped-def]
        ctrl.engine.backend = Failing() if k == 5 else inner

    run(sup, plant, 8, on_tick=fail_at_5)
    assert sup.log.status[5] == int(rt.RTIStatus.FAILED)
    assert sup.log.events[5] & TickEvent.PLAN_SHIFTED
    assert np.all(np.abs(sup.log.u_applied[5]) <= sup.recovery.bound)
    assert not any(sup.log.events[k] & TickEvent.PLAN_SHIFTED for k in (4, 6, 7))


def test_the_recovery_bound_and_blend() -> None:
    u_ff = np.array([[0.5], [-2.0], [1.0]])
    lim = RecoveryLimiter(RecoverySettings(input_scale=3.0, ramp_ticks=3, window_ticks=5), u_ff)
    np.testing.assert_allclose(lim.bound, [6.0])
    assert not lim.shape(np.array([100.0]), recovery=False)          # a normal tick is not touched
    u = np.array([100.0])
    assert lim.shape(u, recovery=True) and u[0] == 6.0               # a recovery input is clipped
    lim.start(np.array([1.0]))                                        # a re-acquisition, the plant held 1.0
    seen = []
    for _ in range(6):
        u = np.array([4.0])
        lim.shape(u, recovery=False)
        seen.append(float(u[0]))
    # 1/3 and 2/3 of the way from the held 1.0 to the policy's 4.0, then the policy, bounded, then free again
    np.testing.assert_allclose(seen, [2.0, 3.0, 4.0, 4.0, 4.0, 4.0])
    lim.start(np.array([0.0]))
    u = np.array([-30.0])
    lim.shape(u, recovery=False)
    assert u[0] == -6.0
    declared = RecoveryLimiter(RecoverySettings(input_range=(2.5,)), u_ff, u_max=10.0)
    np.testing.assert_allclose(declared.bound, [2.5])
    unused = RecoveryLimiter(RecoverySettings(), np.zeros((3, 1)))
    assert unused.bound[0] == math.inf
    for bad in (dict(input_scale=0.5), dict(input_scale=math.nan), dict(ramp_ticks=0), dict(window_ticks=2, ramp_ticks=3),
                dict(input_range=(-1.0,)), dict(input_range=())):
        with pytest.raises(rt.SettingsError):
            RecoverySettings(**bad)  # type: ignore[arg-type]
