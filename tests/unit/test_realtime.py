"""Bookkeeping of the fixed-rate loop on a fake clock: absolute deadlines, miss counting, miss policies, summary.

Every time here is fake: the clock advances only when the fake sleep, the fake controller or the fake
plant says so (plus a 1 ns quantum per read, so that the runner's spin loop terminates). No test
depends on the wall clock.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rti_tube.errors import SettingsError, SolveError
from rti_tube.sim.runner import FixedRateRunner, FixedRateSettings, TickLog, summarize

P = 1e-3          # simulated period [s]
EPS = 1e-9        # fake clock quantum per read [s]
TOL = 1e-7        # comparisons of fake times [s] (many quanta, far below any margin used)


class FakeClock:
    """A clock that advances only when told to (and by ``EPS`` per read)."""

    def __init__(self, start: float = 100.0) -> None:
        self.now = start
        self.sleeps: list[float] = []
        self.overshoot = 0.0

    def __call__(self) -> float:
        self.now += EPS
        return self.now

    def sleep(self, dt: float) -> None:
        assert dt > 0.0, "the runner must not sleep for a non-positive duration"
        self.sleeps.append(dt)
        self.now += dt + self.overshoot


class FakeLog:
    """The fields of an RTI log that the runner reads."""

    def __init__(self) -> None:
        self.n = 0
        self.t_prepare = np.zeros(100)
        self.t_feedback = np.zeros(100)
        self.qp_iter = np.zeros(100, dtype=np.int64)
        self.status = np.zeros(100, dtype=np.int64)


class FakeController:
    """``step`` takes ``compute[k]`` fake seconds and returns ``u = [10 + k]``; records what it saw."""

    def __init__(self, clock: FakeClock, compute: list[float], *, with_log: bool = False) -> None:
        self.clock = clock
        self.compute = compute
        self.calls: list[tuple[float, np.ndarray]] = []
        self.log = FakeLog() if with_log else None

    def step(self, x: np.ndarray, t: float) -> np.ndarray:
        k = len(self.calls)
        self.calls.append((t, np.array(x)))
        self.clock.now += self.compute[k]
        if self.log is not None and k % 2 == 0:  # a log record on even ticks only (odd: "MPC off")
            i = self.log.n
            self.log.t_prepare[i] = 0.25 * self.compute[k]
            self.log.t_feedback[i] = 0.5 * self.compute[k]
            self.log.qp_iter[i] = 7 + k
            self.log.status[i] = 1 if k == 2 else 0
            self.log.n += 1
        return np.array([10.0 + k])


class FakeModel:
    m = 1


class FakePlant:
    """``x`` counts ticks; ``step`` records ``(u, h)`` and costs ``cost`` fake seconds."""

    model = FakeModel()

    def __init__(self, clock: FakeClock, cost: float = 0.0, fail_at: int | None = None) -> None:
        self.clock = clock
        self.cost = cost
        self.fail_at = fail_at
        self.inputs: list[float] = []
        self.steps: list[float] = []
        self.x = np.array([0.0, 0.0])

    def step(self, u: np.ndarray, h: float) -> np.ndarray:
        if self.fail_at is not None and len(self.inputs) == self.fail_at:
            raise SolveError("integration failed (injected)")
        self.inputs.append(float(u[0]))
        self.steps.append(h)
        self.clock.now += self.cost
        self.x = self.x + np.array([1.0, float(u[0])])
        return self.x.copy()


def make(compute: list[float], *, clock: FakeClock | None = None, plant_cost: float = 0.0, with_log: bool = False,
         ancillary=None, fail_at: int | None = None, **settings):
    clock = clock or FakeClock()
    ctrl = FakeController(clock, compute, with_log=with_log)
    plant = FakePlant(clock, plant_cost, fail_at)
    settings.setdefault("period", P)
    settings.setdefault("spin", 0.0)
    runner = FixedRateRunner(ctrl, plant, FixedRateSettings(**settings), ancillary=ancillary, clock=clock,
                             sleep=clock.sleep)
    return runner, ctrl, plant, clock


# ------------------------------------------------------------------------------- deadlines
def test_releases_are_absolute_and_ticks_start_on_them() -> None:
    compute = [0.1 * P, 0.7 * P, 0.33 * P, 0.05 * P, 0.9 * P, 0.2 * P]
    runner, ctrl, _, clock = make(compute)
    res = runner.run([0.0, 0.0], len(compute))
    lg = res.log
    np.testing.assert_allclose(lg.release[: lg.n], P * np.arange(6), rtol=0, atol=1e-15)
    np.testing.assert_allclose(lg.start[: lg.n], P * np.arange(6), rtol=0, atol=TOL)
    np.testing.assert_allclose(lg.compute[: lg.n], compute, rtol=0, atol=TOL)
    # the sleep before tick k lasts exactly what is left of the previous period
    np.testing.assert_allclose(clock.sleeps, [P - c for c in compute[:-1]], rtol=0, atol=TOL)
    assert res.summary.misses == 0


def test_sleep_overshoot_does_not_accumulate() -> None:
    """A 0.3 P oversleep delays each tick by 0.3 P, not by k * 0.3 P (relative rescheduling would drift)."""
    clock = FakeClock()
    clock.overshoot = 0.3 * P
    runner, *_ = make([0.2 * P] * 8, clock=clock)
    lg = runner.run([0.0, 0.0], 8).log
    expected = np.r_[0.0, np.full(7, 0.3 * P)]
    np.testing.assert_allclose(lg.start_lateness[: lg.n], expected, rtol=0, atol=TOL)
    np.testing.assert_allclose(lg.start[: lg.n] - lg.release[: lg.n], expected, rtol=0, atol=TOL)


def test_spin_window_absorbs_oversleep() -> None:
    """Sleep ends ``spin`` before the release; an oversleep shorter than ``spin`` is absorbed by spinning."""
    clock = FakeClock()
    clock.overshoot = 0.1 * P
    runner, *_ = make([0.2 * P] * 5, clock=clock, spin=0.25 * P)
    lg = runner.run([0.0, 0.0], 5).log
    np.testing.assert_allclose(clock.sleeps, [P - 0.2 * P - 0.25 * P] * 4, rtol=0, atol=TOL)
    assert np.all(lg.start_lateness[: lg.n] >= 0.0)
    assert np.all(lg.start_lateness[: lg.n] < TOL)


def test_rate_scale_stretches_wall_clock_not_simulated_time() -> None:
    runner, ctrl, plant, _ = make([0.5 * P] * 4, rate_scale=3.0)
    res = runner.run([0.0, 0.0], 4, t0=2.0)
    lg = res.log
    np.testing.assert_allclose(lg.release[: lg.n], 3.0 * P * np.arange(4), rtol=0, atol=1e-15)
    np.testing.assert_allclose(lg.start[: lg.n], 3.0 * P * np.arange(4), rtol=0, atol=TOL)
    assert [t for t, _ in ctrl.calls] == pytest.approx(2.0 + P * np.arange(4), abs=1e-15)
    assert plant.steps == [P] * 4
    # 2.5 P of compute fits the 3 P wall-clock deadline: no miss
    runner, *_ = make([2.5 * P] * 4, rate_scale=3.0)
    assert runner.run([0.0, 0.0], 4).summary.misses == 0


def test_plant_time_is_excluded_from_the_loop_clock_by_default() -> None:
    """A plant that costs 5 P per step pauses the loop clock: releases keep their spacing, nothing misses."""
    runner, *_ = make([0.5 * P] * 5, plant_cost=5.0 * P)
    res = runner.run([0.0, 0.0], 5)
    lg = res.log
    assert res.summary.misses == 0
    np.testing.assert_allclose(lg.start[: lg.n], P * np.arange(5), rtol=0, atol=TOL)
    np.testing.assert_allclose(lg.t_sim[: lg.n], 5.0 * P, rtol=0, atol=TOL)
    # included: every tick after the first starts late (catch-up) and misses
    runner, *_ = make([0.5 * P] * 5, plant_cost=5.0 * P, plant_time="included")
    res = runner.run([0.0, 0.0], 5)
    assert res.log.missed[:5].tolist() == [False, True, True, True, True]
    # tick k starts when tick k-1 and its plant step are done: 5.5 P later each time
    np.testing.assert_allclose(res.log.start[:5], 5.5 * P * np.arange(5), rtol=0, atol=TOL)


# ------------------------------------------------------------------------------- misses and lateness
def test_misses_are_counted_exactly_with_catch_up() -> None:
    """Overruns: tick 1 (1.2 P) and tick 3 (1.5 P) miss; tick 4 starts late (catch-up) and misses with 0.8 P;
    tick 5 starts late too but meets its deadline."""
    compute = [0.5 * P, 1.2 * P, 0.3 * P, 1.5 * P, 0.8 * P, 0.1 * P, 0.95 * P]
    runner, *_ = make(compute)
    res = runner.run([0.0, 0.0], len(compute))
    lg = res.log
    # by hand: start_k = max(k P, finish_{k-1}); finish = start + compute; lateness = finish - (k + 1) P
    start = [0.0, 1.0, 2.2, 3.0, 4.5, 5.3, 6.0]
    finish = [0.5, 2.2, 2.5, 4.5, 5.3, 5.4, 6.95]
    lateness = [f - (k + 1) for k, f in enumerate(finish)]
    np.testing.assert_allclose(lg.start[: lg.n] / P, start, rtol=0, atol=TOL / P)
    np.testing.assert_allclose(lg.finish[: lg.n] / P, finish, rtol=0, atol=TOL / P)
    np.testing.assert_allclose(lg.lateness[: lg.n] / P, lateness, rtol=0, atol=TOL / P)
    np.testing.assert_allclose(lg.start_lateness[: lg.n] / P, [0, 0, 0.2, 0, 0.5, 0.3, 0], rtol=0, atol=TOL / P)
    assert lg.missed[: lg.n].tolist() == [False, True, False, True, True, False, False]
    assert res.summary.misses == 3
    assert res.summary.overruns == 2          # ticks 1 and 3; tick 4 missed only because it started late
    np.testing.assert_allclose(lg.response / P, np.array(finish) - np.arange(7), rtol=0, atol=TOL / P)


STALL = [0.5 * P, 3.4 * P, 0.5 * P, 0.5 * P, 0.5 * P, 0.5 * P]   # compute per controller call: a 3.4 P stall at call 1


def test_skip_drops_the_ticks_whose_deadline_passed_and_resumes_on_time() -> None:
    """overrun="skip": tick 1 stalls to 4.4 P; ticks 2 and 3 (deadlines 3 P, 4 P) are not computed; tick 4
    (deadline 5 P) starts late at 4.4 P, still in time, and meets it; nothing after it is late."""
    runner, ctrl, plant, _ = make(list(STALL), overrun="skip")
    res = runner.run([0.0, 0.0], 6, u0=[-3.0])
    lg = res.log
    assert [t for t, _ in ctrl.calls] == pytest.approx([0.0, P, 4 * P, 5 * P], abs=1e-15)
    assert lg.skipped[:6].tolist() == [False, False, True, True, False, False]
    assert lg.missed[:6].tolist() == [False, True, True, True, False, False]
    np.testing.assert_allclose(lg.start[:6] / P, [0, 1, 4.4, 4.4, 4.4, 5], rtol=0, atol=TOL / P)
    # a skipped tick computes nothing; the plant holds the last input applied (u0, then the input of tick 0)
    assert np.isnan(lg.compute[2]) and np.isnan(lg.compute[3])
    np.testing.assert_allclose(lg.compute[[0, 1, 4, 5]] / P, [0.5, 3.4, 0.5, 0.5], rtol=0, atol=TOL / P)
    assert plant.inputs == [10.0, 10.0, 10.0, 10.0, 12.0, 13.0]
    sm = res.summary
    assert (sm.misses, sm.skipped, sm.overruns, sm.overrun) == (3, 2, 1, "skip")
    assert sm.compute_max == pytest.approx(3.4 * P, abs=TOL)
    assert "skipped (not computed) 2" in str(sm) and "overrun 'skip'" in str(sm)


def test_catch_up_runs_every_late_tick_after_the_same_stall() -> None:
    """The same stall under the default overrun="catch_up": every tick runs, late; the backlog is worked off
    at 0.5 P per tick, and five of the six ticks miss."""
    runner, ctrl, plant, _ = make(list(STALL))
    res = runner.run([0.0, 0.0], 6, u0=[-3.0])
    assert len(ctrl.calls) == 6 and not res.log.skipped[:6].any()
    np.testing.assert_allclose(res.log.start[:6] / P, [0, 1, 4.4, 4.9, 5.4, 5.9], rtol=0, atol=TOL / P)
    assert res.log.missed[:6].tolist() == [False, True, True, True, True, True]
    assert (res.summary.misses, res.summary.skipped) == (5, 0)
    assert "skipped" not in str(res.summary).splitlines()[1]


def test_skipped_ticks_get_the_ancillary_law_at_their_sample() -> None:
    seen: list[float] = []

    def law(t: float, x: np.ndarray, n_done: int) -> np.ndarray:
        seen.append(t)
        return np.array([-100.0 - x[0]])

    runner, ctrl, plant, _ = make(list(STALL), overrun="skip", miss_policy="ancillary", ancillary=law)
    res = runner.run([0.0, 0.0], 6)
    assert seen == pytest.approx(P * np.arange(6), abs=1e-15)    # at every sample, skipped ones included
    assert plant.inputs == [10.0, -101.0, -102.0, -103.0, 12.0, 13.0]
    assert res.summary.skipped == 2


def test_no_preparation_follows_a_skipped_tick() -> None:
    """prepare_ahead: the preparation runs after each computed input, never after a skipped tick."""
    clock = FakeClock()

    class Preparing(FakeController):
        def __init__(self) -> None:
            super().__init__(clock, list(STALL))
            self.prepared: list[int] = []

        def prepare_next(self) -> None:
            self.prepared.append(len(self.calls))

    ctrl = Preparing()
    plant = FakePlant(clock)
    st = FixedRateSettings(period=P, spin=0.0, overrun="skip", prepare_ahead=True)
    res = FixedRateRunner(ctrl, plant, st, clock=clock, sleep=clock.sleep).run([0.0, 0.0], 6)
    assert ctrl.prepared == [1, 2, 3, 4]              # after each of the four calls
    assert np.isnan(res.log.t_feedback[2]) and np.isnan(res.log.t_feedback[3])


def test_a_tick_just_inside_its_deadline_is_not_a_miss() -> None:
    runner, *_ = make([P - 1e-5, P + 1e-5, 0.1 * P])
    lg = runner.run([0.0, 0.0], 3).log
    assert lg.missed[:3].tolist() == [False, True, False]
    assert lg.lateness[0] == pytest.approx(-1e-5, abs=TOL)
    assert lg.lateness[1] == pytest.approx(1e-5, abs=TOL)


# ------------------------------------------------------------------------------- miss policies
def test_hold_policy_applies_the_last_applied_input() -> None:
    """Controller returns 10 + k. Misses at ticks 0, 2, 3: the plant gets u0, then u_1 twice more (held)."""
    compute = [1.5 * P, 0.2 * P, 1.8 * P, 0.5 * P, 0.2 * P]
    runner, ctrl, plant, _ = make(compute, miss_policy="hold")
    res = runner.run([0.0, 0.0], 5, u0=[-3.0])
    assert res.log.missed[:5].tolist() == [True, False, True, True, False]
    assert plant.inputs == [-3.0, 11.0, 11.0, 11.0, 14.0]
    np.testing.assert_array_equal(res.log.u[:5, 0], plant.inputs)


def test_ancillary_policy_applies_the_law_at_the_sample() -> None:
    """The fallback is ``ancillary(t_k, x_k)``, evaluated before the controller: never the late input."""
    seen: list[tuple[float, float]] = []

    def law(t: float, x: np.ndarray, n_done: int) -> np.ndarray:
        seen.append((t, float(x[0]), n_done))
        return np.array([-100.0 - x[0]])

    compute = [0.2 * P, 1.4 * P, 0.2 * P, 2.2 * P]
    runner, ctrl, plant, clock = make(compute, miss_policy="ancillary", ancillary=law)
    res = runner.run([0.0, 0.0], 4)
    assert res.log.missed[:4].tolist() == [False, True, False, True]
    # x[0] counts plant steps, so x_k[0] = k
    assert plant.inputs == [10.0, -101.0, 12.0, -103.0]
    # n_done: ticks finished by the release; tick 1 finished at 2.4 P, after the release of tick 2
    assert seen == [(pytest.approx(k * P), float(k), n) for k, n in zip(range(4), [0, 1, 1, 3])]
    # the law is evaluated on the loop clock before the step: its time is part of the compute time
    assert np.all(np.isfinite(res.log.t_ancillary[:4]))


def test_ancillary_policy_without_a_law_is_rejected() -> None:
    clock = FakeClock()
    with pytest.raises(ValueError, match="`miss_policy`"):
        FixedRateRunner(FakeController(clock, [0.0]), FakePlant(clock),
                        FixedRateSettings(period=P, miss_policy="ancillary"), clock=clock, sleep=clock.sleep)


def test_on_applied_reports_the_input_the_plant_gets() -> None:
    got: list[tuple[int, float, bool]] = []
    runner, *_ = make([0.2 * P, 1.3 * P, 0.2 * P])
    runner.run([0.0, 0.0], 3, u0=[5.0], on_applied=lambda k, u, missed: got.append((k, float(u[0]), missed)))
    assert got == [(0, 10.0, False), (1, 10.0, True), (2, 12.0, False)]


# ------------------------------------------------------------------------------- phase split, summary
def test_phase_split_is_copied_from_the_controller_log() -> None:
    compute = [0.4 * P, 0.2 * P, 0.8 * P, 0.6 * P]
    runner, *_ = make(compute, with_log=True)
    lg = runner.run([0.0, 0.0], 4).log
    # even ticks wrote a log record, odd ticks did not (NaN / -1)
    np.testing.assert_allclose(lg.t_prepare[:4], [0.1 * P, np.nan, 0.2 * P, np.nan], rtol=1e-12)
    np.testing.assert_allclose(lg.t_feedback[:4], [0.2 * P, np.nan, 0.4 * P, np.nan], rtol=1e-12)
    assert lg.qp_iter[:4].tolist() == [7, -1, 9, -1]
    assert lg.status[:4].tolist() == [0, -1, 1, -1]


class _Counting(FakeController):
    """A two-phase controller with cumulative backend counters: each feedback solves (0.1 P), each
    preparation after it refactorizes (once, 0.3 P) and solves (0.2 P); its log records the preparation
    that came *before* the feedback, as the RTI log does."""

    def __init__(self, clock: FakeClock, n: int) -> None:
        super().__init__(clock, [0.5 * P] * n, with_log=True)
        self.work = [0, 0.0, 0.0]

    def work_counters(self) -> tuple[int, float, float]:
        return self.work[0], self.work[1], self.work[2]

    def step(self, x: np.ndarray, t: float) -> np.ndarray:
        self.work[2] += 0.1 * P
        return super().step(x, t)

    def prepare_next(self) -> None:
        self.clock.now += 0.5 * P
        self.work[0] += 1
        self.work[1] += 0.3 * P
        self.work[2] += 0.2 * P


def test_split_is_the_backend_work_within_each_ticks_compute() -> None:
    """With prepare_ahead a tick's compute is its feedback plus the next preparation: the factorization of that
    preparation belongs to it (read off the controller's counters), not to the next tick's record."""
    clock = FakeClock()
    ctrl = _Counting(clock, 4)
    st = FixedRateSettings(period=P, spin=0.0, prepare_ahead=True, rate_scale=3.0)
    res = FixedRateRunner(ctrl, FakePlant(clock), st, clock=clock, sleep=clock.sleep).run([0.0, 0.0], 4)
    lg = res.log
    assert lg.factorizations[:4].tolist() == [1, 1, 1, 1]
    np.testing.assert_allclose(lg.t_factor[:4], 0.3 * P, rtol=1e-12)
    np.testing.assert_allclose(lg.t_solve[:4], 0.3 * P, rtol=1e-12)
    np.testing.assert_allclose(lg.compute[:4], 1.0 * P, atol=TOL)
    sm = res.summary
    assert sm.factor_ticks == 4
    assert abs(sm.factor_tick_factor_p50 - 0.3 * P) < TOL
    assert abs(sm.ours_p50 - 0.4 * P) < 10 * TOL   # compute - factorization - solves
    assert "4 ticks with one: compute p50" in str(sm)


def test_split_without_preparation_covers_the_step_alone() -> None:
    clock = FakeClock()
    ctrl = _Counting(clock, 3)
    res = FixedRateRunner(ctrl, FakePlant(clock), FixedRateSettings(period=P, spin=0.0), clock=clock,
                          sleep=clock.sleep).run([0.0, 0.0], 3)
    assert res.log.factorizations[:3].tolist() == [0, 0, 0]
    np.testing.assert_allclose(res.log.t_solve[:3], 0.1 * P, rtol=1e-12)


def test_summary_numbers() -> None:
    compute = [0.1 * P * (k + 1) for k in range(9)] + [1.5 * P]   # 0.1 P .. 0.9 P, then one overrun
    runner, *_ = make(compute, with_log=True)
    res = runner.run([0.0, 0.0], 10)
    s = res.summary
    c = np.array(compute)
    assert s.ticks == 10 and s.misses == 1 and s.overruns == 1 and s.miss_rate == pytest.approx(0.1)
    assert s.compute_p50 == pytest.approx(np.percentile(c, 50), abs=TOL)
    assert s.compute_p50 == pytest.approx(0.55 * P, abs=TOL)       # linear interpolation of 0.5 P and 0.6 P
    assert s.compute_p99 == pytest.approx(0.9 * P + 0.91 * 0.6 * P, abs=TOL)
    assert s.compute_max == pytest.approx(1.5 * P, abs=TOL)
    assert s.lateness_max == pytest.approx(0.5 * P, abs=TOL)
    assert s.start_jitter_max == pytest.approx(0.0, abs=TOL)
    assert s.interval_std == pytest.approx(0.0, abs=TOL)
    # the log recorded even ticks: iterations 7, 9, ..., 15; tick 2 was "inaccurate" (1), none failed
    assert s.qp_iter_p50 == pytest.approx(11.0) and s.qp_iter_max == 15 and s.qp_failures == 0
    assert s.prepare_p50 == pytest.approx(0.25 * np.median(c[::2]), abs=TOL)
    text = str(s)
    assert "deadline misses  1 / 10" in text and "overruns (compute > period) 1" in text
    assert f"{1e3 * 1.5 * P:7.3f}" in text


def test_summary_of_start_jitter() -> None:
    clock = FakeClock()
    clock.overshoot = 0.2 * P
    runner, *_ = make([0.1 * P] * 5, clock=clock)
    s = runner.run([0.0, 0.0], 5).summary
    assert s.start_jitter_max == pytest.approx(0.2 * P, abs=TOL)
    # intervals between starts: 1.2 P, then P, P, P
    assert s.interval_std == pytest.approx(np.std([1.2 * P, P, P, P]), abs=TOL)


def test_summarize_of_an_empty_log_is_defined() -> None:
    s = summarize(TickLog(3, 1), FixedRateSettings(period=P))
    assert s.ticks == 0 and s.misses == 0 and math.isnan(s.compute_p50)
    assert "0 / 0" in str(s)


# ------------------------------------------------------------------------------- stopping, settings
def test_plant_failure_and_stop_predicate_end_the_run_with_a_reason() -> None:
    runner, *_ = make([0.1 * P] * 6, fail_at=3)
    res = runner.run([0.0, 0.0], 6)
    assert res.log.n == 4 and res.summary.ticks == 4
    assert "plant failed after tick 3" in (res.stop_reason or "")
    assert np.isnan(res.x[4:]).all() and np.isfinite(res.x[:4]).all()
    runner, *_ = make([0.1 * P] * 6)
    res = runner.run([0.0, 0.0], 6, stop=lambda x: "fell" if x[0] >= 2 else None)
    assert res.log.n == 2 and res.stop_reason == "fell" and "stopped early: fell" in str(res.summary)


@pytest.mark.parametrize("kwargs, name", [
    ({"period": 0.0}, "period"), ({"period": -1e-3}, "period"), ({"period": math.nan}, "period"),
    ({"period": P, "rate_scale": 0.0}, "rate_scale"), ({"period": P, "rate_scale": -2.0}, "rate_scale"),
    ({"period": P, "rate_scale": math.inf}, "rate_scale"),
    ({"period": P, "miss_policy": "skip"}, "miss_policy"),
    ({"period": P, "spin": -1e-4}, "spin"),
    ({"period": P, "plant_time": "sometimes"}, "plant_time"),
    ({"period": P, "overrun": "drop"}, "overrun"),
])
def test_bad_settings_name_the_field(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=f"`{name}`"):
        FixedRateSettings(**kwargs)


def test_bad_run_arguments() -> None:
    runner, *_ = make([0.1 * P])
    with pytest.raises(SettingsError, match="`n_ticks`"):
        runner.run([0.0, 0.0], 0)
    with pytest.raises(SettingsError, match="`x0`"):
        runner.run([0.0, math.nan], 1)


# ------------------------------------------------------------------------------- Algorithm 1 wiring
class JumpClock:
    """Every read advances one second: every tick of a 0.25 s period misses, whatever the real compute time."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        self.now += 1.0
        return self.now

    def sleep(self, dt: float) -> None:  # never needed: the clock is always past the release
        raise AssertionError("no sleep expected")


@pytest.fixture(scope="module")
def two_mass_setup():
    from rti_tube.studies.experiment import build
    from rti_tube.studies.scenarios import get_scenario

    sc = get_scenario("two_mass_paper")
    return sc, build(sc)


def test_ancillary_fallback_of_algorithm_1_is_the_ida_pbc_law_alone(two_mass_setup, monkeypatch) -> None:
    """Compute times [1.5, 0.2, 1.5, 1.2, 0.2, 0.2] P: ticks 0, 2, 3 miss.

    A missed tick k gets ``u_ida(x_k; alpha_j, c_j, y_d(t_k), dtil_j)`` with ``j`` the last tick finished by its
    release: j = 1 for tick 2, and j = 1 again for tick 3 (tick 2 finished at 3.5 P, after the release 3 P);
    tick 0 (no tick done) gets ``u_ff(0)``; on-time ticks get the supervisor's policy.
    """
    from rti_tube.control.supervisor import Supervisor
    from rti_tube.studies.realtime import run_realtime

    sc, setup = two_mass_setup
    clock = FakeClock()
    original = Supervisor.step
    count = {"n": 0}

    def timed_step(self, x, t):  # the real step, then a fake compute time on the fake clock
        u = original(self, x, t)
        clock.now += (1.5, 0.2, 1.5, 1.2, 0.2, 0.2)[count["n"]] * sc.h
        count["n"] += 1
        return u

    monkeypatch.setattr(Supervisor, "step", timed_step)
    first = {"seen": False}

    def read() -> float:  # the unpaced warm-up calls step too: count ticks from the runner's first clock read
        if not first["seen"]:
            first["seen"] = True
            count["n"] = 0
        return clock()

    res, sup = run_realtime(sc, "p3", settings=FixedRateSettings(period=sc.h, miss_policy="ancillary", spin=0.0),
                            ticks=6, mpc_always=True, k_m=2.0, k_a=0.5, warmup_ticks=2, setup=setup, clock=read,
                            sleep=clock.sleep)
    lg, sl = res.log, sup.log
    assert lg.missed[:6].tolist() == [True, False, True, True, False, False]
    np.testing.assert_allclose(lg.u[0], sup.ff.input_at(0.0), rtol=1e-12)
    for k, j in ((2, 1), (3, 1)):
        u_ida = sup.design.u_ida(res.x[k], alpha=sl.alpha[j], c=sl.c[j], r=sup.y_ref(k * sc.h), dtil=sl.dtil[j])
        np.testing.assert_allclose(lg.u[k], u_ida, rtol=1e-12)
        # not the policy (52) that the late tick computed: k_m u_1 + k_a (u_ida - u_1) with this tick's plan
        assert not np.allclose(lg.u[k], sl.u_applied[k], rtol=1e-6)
    for k in (1, 4, 5):
        np.testing.assert_allclose(lg.u[k], sl.u_applied[k], rtol=1e-12)
    # the plant received the fallback: one period of u_ff(0) from x0 gives the second measured state
    from rti_tube.sim.plant import Plant

    plant = Plant(setup.plant_model, delta=setup.delta)
    plant.reset(np.asarray(sc.x0))
    np.testing.assert_allclose(res.x[1], plant.step(sup.ff.input_at(0.0), sc.h), rtol=1e-9, atol=1e-12)


def test_supervisor_ancillary_reads_the_row_of_the_last_finished_tick(two_mass_setup) -> None:
    """``law(t, x, n_done)`` uses alpha, c, dtil of log row ``n_done - 1``; u_ff when that row had no MPC."""
    from rti_tube.studies.experiment import wire

    sc, setup = two_mass_setup
    sup = wire(setup, "p3").supervisor
    assert sup.fallback_kind == "plan_then_ancillary" and sup.ancillary_radius < 1.0   # the 2MSD law is ZOH-stable at 0.25 s
    lg = sup.log
    lg.n = 4
    lg.used_mpc[:4] = [True, False, True, True]
    lg.alpha[:4] = [0.1, np.nan, 0.3, 0.4]
    lg.c[:4] = [0.01, np.nan, 0.03, 0.04]
    lg.dtil[:4] = [[0.01, 0.0], [0.02, 0.0], [0.03, 0.0], [0.04, 0.0]]
    law = sup.ancillary_fallback()
    x = np.asarray(sc.x0) + 0.01
    t = 2.0

    def u_ida(j: int) -> np.ndarray:
        return sup.design.u_ida(x, alpha=lg.alpha[j], c=lg.c[j], r=sup.y_ref(t), dtil=lg.dtil[j])

    np.testing.assert_allclose(law(t, x, 0), sup.ff.input_at(t))     # nothing finished: u_ff(t)
    np.testing.assert_allclose(law(t, x, 1), u_ida(0))               # row 0
    np.testing.assert_allclose(law(t, x, 2), sup.ff.input_at(t))     # row 1: MPC off -> u_ff
    np.testing.assert_allclose(law(t, x, 3), u_ida(2))               # row 2, not the newest row 3
    np.testing.assert_allclose(law(t, x, 9), u_ida(3))               # never beyond the log
    # a sample that is not finite is replaced by the last state the supervisor used
    sup.reset(x)
    lg.n = 4
    np.testing.assert_allclose(law(t, np.full(4, np.nan), 3), u_ida(2))


def test_hold_fallback_of_algorithm_1_holds_the_first_input(two_mass_setup) -> None:
    from rti_tube.studies.realtime import run_realtime

    sc, setup = two_mass_setup
    clock = JumpClock()
    res, sup = run_realtime(sc, "p3", settings=FixedRateSettings(period=sc.h), ticks=4, mpc_always=True,
                            warmup_ticks=2, setup=setup, clock=clock, sleep=clock.sleep)
    assert res.summary.misses == 4
    np.testing.assert_allclose(res.log.u[:4], np.repeat(sup.ff.input_at(0.0)[None, :], 4, axis=0), rtol=1e-12)
    assert res.summary.qp_iter_p50 > 0     # the supervisor's RTI log was read through `sup.ctrl`


def test_algorithm_1_resumes_after_skipped_ticks_at_the_tick_the_clock_names(two_mass_setup, monkeypatch) -> None:
    """overrun="skip" through run_realtime: a 3.4 h stall in tick 3 skips ticks 4 and 5; the supervisor trusts the
    jump (TIME_SKIPPED, not TIME_REJECTED), serves tick 6 with its own feed-forward time, and the ticks after it
    run on time with the MPC (the plan shifted by the ticks elapsed, no failed QP)."""
    from rti_tube.control.supervisor import Supervisor, TickEvent
    from rti_tube.sim.runner import VirtualClock
    from rti_tube.studies.realtime import realtime_settings, run_realtime

    sc, setup = two_mass_setup
    clock = VirtualClock()
    calls = [0]
    step = Supervisor.step

    def stalling(self, x, t, **kw):
        calls[0] += 1
        if calls[0] == 4:                 # the fourth paced tick (tick 3)
            clock.now += 3.4 * sc.h
        return step(self, x, t, **kw)

    monkeypatch.setattr(Supervisor, "step", stalling)
    st = FixedRateSettings(period=sc.h, spin=0.0, overrun="skip", prepare_ahead=True)
    res, sup = run_realtime(sc, "p3", settings=st, ticks=10, mpc_always=True, warmup_ticks=0, setup=setup,
                            rti_settings=realtime_settings(sc), prime=True, clock=clock, sleep=clock.sleep)
    lg = res.log
    assert lg.skipped[:10].tolist() == [False] * 4 + [True, True] + [False] * 4
    assert lg.missed[:10].tolist() == [False, False, False, True, True, True, False, False, False, False]
    sl = sup.log
    assert sl.k[: sl.n].tolist() == [0, 1, 2, 3, 6, 7, 8, 9]
    ev = sl.events[: sl.n]
    assert ev[4] & int(TickEvent.TIME_SKIPPED) and not ev[4] & int(TickEvent.TIME_REJECTED)
    assert not np.any(ev[5:] & int(TickEvent.TIME_SKIPPED | TickEvent.TIME_REJECTED))
    assert sl.used_mpc[: sl.n].all() and res.summary.qp_failures == 0
    assert sup.ctrl.log.n >= 8 and np.all(np.isfinite(lg.u[:10]))


def test_run_realtime_rejects_a_period_other_than_the_grid_step(two_mass_setup) -> None:
    from rti_tube.studies.realtime import run_realtime

    sc, setup = two_mass_setup
    with pytest.raises(ValueError, match="`period`"):
        run_realtime(sc, settings=FixedRateSettings(period=1.04 * sc.h), setup=setup)
    with pytest.raises(ValueError, match="`ticks`"):
        run_realtime(sc, ticks=sc.n_intervals + 1, setup=setup)


def test_tick_histogram_is_written(tmp_path) -> None:
    from rti_tube.studies.plots import plot_tick_histogram

    runner, *_ = make([0.5 * P, 1.5 * P, 0.2 * P, 0.9 * P], with_log=True)
    res = runner.run([0.0, 0.0], 4)
    out = plot_tick_histogram(res, tmp_path / "sub" / "ticks.png", title="fake")
    assert out.is_file() and out.stat().st_size > 10_000


def test_realtime_command_runs_the_preset_with_set_and_a_sparse_progress(capsys) -> None:
    """``rti-tube realtime``: the real-time preset of the scenario's period, ``--set`` as ``run``, the split line,
    and a sparse progress on a stream that is not a terminal."""
    from rti_tube.studies.cli import main

    rc = main(["realtime", "two_mass_paper", "--controller", "p3", "--ticks", "12", "--rate-scale", "0.004",
               "--mpc-always", "--k-m", "1", "--k-a", "0", "--set", "N_receding=10", "--set", 'horizon="receding"'])
    out, err = capsys.readouterr()
    assert rc == 0
    assert "RTISettings.realtime(0.25)" in out and "receding N = 10" in out and "two_mass_paper / p3 " in out
    assert "deadline misses" in out and "compute [ms]" in out and "feedback [ms]" in out
    assert "OSQP factorization" in out and "our code" in out
    progress = [ln for ln in err.splitlines() if "realtime [" in ln]
    assert 1 <= len(progress) <= 11                  # about one line per tenth of the run, not one per tick
    assert progress[-1].split("]")[1].split()[0] == "12/12"


def test_realtime_command_picks_the_scenarios_controller() -> None:
    from rti_tube.studies.realtime import default_controller
    from rti_tube.studies.scenarios import get_scenario

    for name in ("inertia_wheel", "inertia_wheel_printed", "two_mass", "two_mass_paper"):   # the product, everywhere
        assert default_controller(get_scenario(name)) == "p3_dynamic"


def test_run_realtime_primes_right_before_the_first_tick(two_mass_setup, monkeypatch) -> None:
    """The priming runs inside the runner's collector pause, after its last collection (whose walk over the
    heap would evict what the priming warmed)."""
    import gc

    import rti_tube as rt

    sc, setup = two_mass_setup
    seen: list[bool] = []
    orig = rt.Supervisor.prime

    def prime(self, *a, **k):  # type: ignore[no-untyped-def]
        seen.append(gc.isenabled())
        return orig(self, *a, **k)

    monkeypatch.setattr(rt.Supervisor, "prime", prime)
    vc = rt.VirtualClock(step=1e-6)
    res, _ = rt.studies.run_realtime(sc, "p3", settings=rt.FixedRateSettings(period=sc.h, prepare_ahead=True),
                                     setup=setup, ticks=3, warmup_ticks=2, prime=True, mpc_always=True, clock=vc,
                                     sleep=vc.sleep)
    assert seen == [False] and res.log.n == 3
