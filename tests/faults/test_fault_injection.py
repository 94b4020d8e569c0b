"""Fault injection on both examples: nothing escapes, inputs stay finite and inside u_max, no run falls, runs recover.

Each case of :mod:`rti_tube.studies.faults` (an outlier sample, NaN, a burst of 5 bad samples,
solver failures, a negative-alpha "OK" solution, time jumps, a deadline overrun) runs ``RUNS`` times
with random fault ticks, sizes and kinds, on both examples, in the three configurations
(Algorithm 1, the MPC always on, Algorithm 1 with ``u_max``; the after-fault cases under Algorithm 1),
each with a fresh loop. The table of
``docs/robustness.md`` is the same code with 20 runs per case (``rti-tube faults --runs 20``); the
suite runs fewer (the first seeds of the same sequence) to stay fast.

The last tests show that the checks can fail: with the measurement gate disabled, one outlier
drives the two-mass input to 1e5 N and the run does not recover.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import rti_tube as rt
from rti_tube.studies import faults as F

#: randomized runs per example, configuration and case (the documented table has 20): three, the fewest at
#: which the randomization check below saw distinct fault ticks in every case (at two, the after-fault cases'
#: ticks coincided); tests/faults/test_after_the_fault.py runs the after-fault cases on longer grids and four systems
RUNS = 3
RUNS_AFTER = 3
BEFORE = tuple(c for c in F.CASES if c not in F.AFTER_CASES)
#: the after-fault cases here under Algorithm 1 only: tests/faults/test_after_the_fault.py runs them with the MPC
#: on at every tick, with the default controller, on four systems (the documented table has every configuration)
AFTER_MODES = ("alg1",)


@pytest.fixture(scope="module", params=F.EXAMPLES)
def table(request: pytest.FixtureRequest) -> tuple[str, list[F.FaultRun], list[F.CaseSummary]]:
    runs, _ = F.fault_table(RUNS, examples=(request.param,), cases=BEFORE)
    after, _ = F.fault_table(RUNS_AFTER, examples=(request.param,), modes=AFTER_MODES, cases=F.AFTER_CASES)
    runs = runs + after
    return request.param, runs, F.summarize_runs(runs)


@pytest.mark.slow
def test_every_case_ran_the_randomized_runs_per_configuration(table) -> None:  # type: ignore[no-untyped-def]
    example, runs, rows = table
    assert {(r.mode, r.case) for r in rows} == ({(m, c) for m in F.MODES for c in BEFORE}
                                                | {(m, c) for m in AFTER_MODES for c in F.AFTER_CASES})
    for row in rows:
        assert row.runs == (RUNS_AFTER if row.case in F.AFTER_CASES else RUNS)
        mine = [r for r in runs if (r.mode, r.case) == (row.mode, row.case)]
        # randomized: the fault ticks (and, for the sample faults, their kinds or sizes) differ between runs;
        # the friction case is one plant for the whole run
        assert len({r.k_fault for r in mine}) > 1 or row.case in ("solver", "negative_alpha", "friction")
        assert len({r.kind for r in mine}) > 1 or row.case in ("burst", "friction", "mismatch")


@pytest.mark.slow
def test_no_exception_escapes(table) -> None:  # type: ignore[no-untyped-def]
    _, runs, _ = table
    escaped = [(r.mode, r.case, r.seed, r.escaped) for r in runs if r.escaped]
    assert not escaped


@pytest.mark.slow
def test_every_applied_input_is_finite_and_within_u_max(table) -> None:  # type: ignore[no-untyped-def]
    example, runs, _ = table
    for r in runs:
        u = r.u
        assert u.shape[0] >= 1 and np.all(np.isfinite(u)), (r.mode, r.case, r.seed)
        if r.mode == "umax":
            assert np.max(np.abs(u)) <= F.U_MAX[example] * (1 + 1e-12), (r.case, r.seed, np.max(np.abs(u)))
        assert r.finite and r.within_u_max


@pytest.mark.slow
def test_no_run_falls_or_diverges(table) -> None:  # type: ignore[no-untyped-def]
    _, runs, _ = table
    fell = [(r.mode, r.case, r.seed, r.kind) for r in runs if not r.survived]
    assert not fell


@pytest.mark.slow
def test_every_recovery_input_is_bounded_and_every_unsolved_tick_flagged(table) -> None:  # type: ignore[no-untyped-def]
    """Without u_max too: every fallback, shifted plan, re-acquisition and missed deadline's input is inside the
    recovery bound (3x the feed-forward's envelope), and every tick whose input is not an accepted solve's is flagged."""
    _, runs, _ = table
    assert not [(r.mode, r.case, r.seed, r.recovery_max) for r in runs if not r.recovery_within]
    assert not [(r.mode, r.case, r.seed, r.unflagged) for r in runs if r.unflagged]
    # the recovery paths ran: shifted plans in the solver runs, re-acquisitions after the faults
    ev = np.concatenate([r.events for r in runs if r.case == "solver"])
    assert np.any(ev & int(rt.TickEvent.PLAN_SHIFTED))
    ev = np.concatenate([r.events for r in runs if r.case in ("stuck", "bias")])
    assert np.any(ev & int(rt.TickEvent.REACQUIRED))
    # and the re-acquisition bound holds on the short grids too
    assert max(r.reacquire_ticks for r in runs if r.case in F.AFTER_CASES) <= 3


def test_the_unflagged_count_sees_a_missing_flag() -> None:
    """The flag check can fail: a run with one failed QP (tick 10, MPC always on) has its shifted-plan tick flagged;
    with the flags erased from its log, the same check counts it as unflagged."""
    setup = F._setup("two_mass", "mpc")
    rec = F._closed_loop(setup, "mpc", np.random.default_rng(0),
                         lambda k, x, t: (x, t, "status" if k == 10 else None, 0))
    sup = rec["sup"]
    run = F.FaultRun("two_mass", "mpc", "solver", 0, "one failed QP", 10, 10)
    F._assess_recovery(run, rec, sup)
    assert run.unflagged == 0 and sup.log.events[10] & int(rt.TickEvent.PLAN_SHIFTED)
    sup.log.events[: sup.log.n] &= ~int(rt.TickEvent.PLAN_SHIFTED | rt.TickEvent.FALLBACK)
    F._assess_recovery(run, rec, sup)
    assert run.unflagged == 1


@pytest.mark.slow
def test_at_least_95_percent_recover_within_20_ticks(table) -> None:  # type: ignore[no-untyped-def]
    _, runs, rows = table
    # tracking recovery is the measure of the faults that end; the after-fault cases are measured by their
    # re-acquisition and input bounds (a 10x friction plant does not track as the model's plant does)
    runs = [r for r in runs if r.case in BEFORE]
    rate = sum(r.recovered for r in runs) / len(runs)
    assert rate >= 0.95, F.format_table(rows)
    # and no single-sample fault leaves a run off the fault-free envelope
    single = [r for r in runs if r.case in ("outlier", "nan")]
    assert all(r.recovered for r in single), [(r.mode, r.case, r.seed, r.kind) for r in single if not r.recovered]


# ------------------------------------------------------------------------------------------ the policies
@pytest.mark.parametrize("example", F.EXAMPLES)
@pytest.mark.parametrize("policy", ["hold", "ancillary", "fallback"])
def test_each_miss_policy_survives_overruns(example: str, policy: str) -> None:
    """A deadline overrun of 1.2-6 periods with every miss policy of the runner, MPC always on."""
    runs = [F.run_fault(example, "mpc", "overrun", s, miss_policy=policy) for s in range(5)]
    assert all(r.escaped is None and r.finite and r.survived for r in runs), [(r.seed, r.kind) for r in runs]


@pytest.mark.parametrize("example", F.EXAMPLES)
@pytest.mark.parametrize("fallback", ["auto", "plan", "ancillary"])
def test_each_failure_policy_survives_solver_failures(example: str, fallback: str) -> None:
    """One to five failed QP ticks (statuses, exceptions, NaN and wild solutions) with every fallback setting."""
    runs = [F.run_fault(example, "mpc", "solver", s, fallback=fallback) for s in range(5)]
    assert all(r.escaped is None and r.finite and r.survived for r in runs), [(r.seed, r.kind) for r in runs]
    assert sum(r.recovered for r in runs) >= 4


def test_the_ancillary_law_is_a_fallback_only_where_it_is_zoh_stable() -> None:
    """Decided from the linearization at construction: the default IWP law (0.9953) is, the paper's (18.3) is not."""
    from rti_tube.studies.experiment import build, wire
    from rti_tube.studies.scenarios import get_scenario

    for name, stable in (("inertia_wheel", True), ("inertia_wheel_printed", False), ("two_mass", True)):
        sc = get_scenario(name).with_(tf=0.02 if "inertia" in name else 3.0, n_intervals=16)
        setup = build(sc)
        sup = wire(setup, "p3").supervisor
        assert (sup.ancillary_radius < 1.0) is stable, (name, sup.ancillary_radius)
        assert sup.fallback_kind == ("plan_then_ancillary" if stable else "plan")
        if not stable:
            assert sup.ancillary_radius == pytest.approx(18.31, abs=0.01)
            with pytest.raises(rt.SettingsError, match="not stable under the zero-order hold"):
                wire(setup, "p3", fallback="ancillary")
            # the runner's "ancillary" policy then applies the shifted plan, never the unstable law, and
            # within the recovery bound (3x the feed-forward's envelope: the paper's plan asks for -390 N m)
            x = np.asarray(sc.x0)
            loop = wire(setup, "p3", mpc_always=True)
            s2 = loop.supervisor
            s2.reset(x)
            s2.step(x, 0.0)
            law = s2.ancillary_fallback()
            u = law(sc.h, x, 1)
            b = s2.recovery.bound
            np.testing.assert_allclose(b, 3.0 * np.max(np.abs(setup.feedforward.u), axis=0))
            assert np.all(np.abs(s2.log.u_plan[0, 1]) > b)
            np.testing.assert_allclose(u, np.clip(s2.log.u_plan[0, 1], -b, b))
            u_ida = s2.design.u_ida(x, alpha=s2.log.alpha[0], c=s2.log.c[0], r=s2.y_ref(sc.h), dtil=s2.log.dtil[0])
            assert not np.allclose(u, u_ida)


# ------------------------------------------------------------------------------------------ the checks can fail
def test_without_the_gate_one_outlier_is_not_survived_unharmed() -> None:
    """The same harness with the gate disabled: the two-mass input reaches thousands of newtons (3.9e3 N; the shifted
    plans of the failed QPs that follow are held to the recovery bound) and the run does not recover."""
    runs = [F.run_fault("two_mass", "mpc", "outlier", s, gate=rt.GateSettings.disabled()) for s in range(4, 7)]
    assert any(not r.recovered for r in runs)
    assert max(r.max_abs_u for r in runs) > 1e3
    guarded = [F.run_fault("two_mass", "mpc", "outlier", s) for s in range(4, 7)]
    assert all(r.recovered for r in guarded) and max(r.max_abs_u for r in guarded) < 20.0


def test_the_recovery_check_sees_a_run_that_stays_off() -> None:
    """A run whose error stays above the fault-free band is not counted as recovered."""
    e_ff, _, _ = F.fault_free("two_mass", "mpc")
    setup = F._setup("two_mass", "mpc")
    run = F.FaultRun("two_mass", "mpc", "outlier", 0, "synthetic", 5, 5)
    err = e_ff.copy()
    err[30:] += 2 * setup.scenario.tolerance
    rec = {"u": np.zeros((err.shape[0] - 1, 1)), "error": err, "escaped": None, "alive": True,
           "events": np.zeros(0, dtype=np.int64)}
    F._assess(run, rec, setup, e_ff, "mpc")
    assert run.survived and not run.recovered
    rec["u"][3] = math.nan
    F._assess(run, rec, setup, e_ff, "mpc")
    assert not run.finite
