"""Embedded-style fixed-rate loop: a controller and a plant paced in wall-clock time, with deadline bookkeeping.

:class:`FixedRateRunner` calls ``controller.step(x_k, t_k)`` once per period and advances the
plant by one period per tick. It is a periodic task with implicit deadlines, paced like
``vTaskDelayUntil`` (absolute release times), not like ``loop_rate_limiters.RateLimiter``
(which reschedules from "now" and so drifts by the sleep overshoot every tick).

Time, deadlines and misses
--------------------------
``P = period * rate_scale`` is the wall-clock period (``rate_scale > 1`` runs slower than real
time; the simulated plant always advances ``period`` per tick and the controller sees
``t_k = t0 + k * period``). All wall-clock instants are on the *loop clock*
``tau = clock() - (simulator time so far)``: with ``plant_time="excluded"`` (default) the clock
is paused while the simulated plant integrates (``Plant.step`` with Radau costs about one IWP
period by itself, which a real plant does not charge to the controller); with ``"included"`` it
is plain ``clock()``. For tick ``k``, measured from ``tau_0`` (the loop clock when
:meth:`FixedRateRunner.run` starts):

* release ``D_k = k P`` -- absolute, computed from ``k``, never from the previous tick, so neither
  sleep overshoot nor an overrun shifts later releases (no drift);
* the runner sleeps until ``D_k - spin`` and busy-waits the rest (a sleep overshoot smaller than
  ``spin`` never delays a tick);
* start ``s_k = max(D_k, f_{k-1})`` in practice: a tick whose release has passed (the previous
  one overran) starts at once (catch-up, as ``vTaskDelayUntil``); ``start_lateness = s_k - D_k``.
  With ``overrun="skip"``, a tick whose *deadline* ``D_{k+1}`` has passed before it could start is
  not computed at all (see "Overruns" below);
* finish ``f_k`` when ``step`` returns; ``compute = f_k - s_k`` (including the evaluation of the
  ancillary fallback, see below); ``response = f_k - D_k``;
* the deadline of tick ``k`` is the next release ``D_{k+1}``; ``lateness = f_k - D_{k+1}``
  (negative: slack). **Missed** iff ``lateness > 0``: the input was not ready before the next
  sample. Every missed tick is counted in ``log.missed`` and :attr:`RealtimeSummary.misses`.

Which input the plant receives over ``[t_k, t_k + period)``
-----------------------------------------------------------
* On time: ``u_k`` from ``step``, held over the whole period. The computation delay inside the
  period is *not* simulated (the paper's zero-order hold at the sample); it is recorded as
  ``response``.
* Missed: ``u_k`` arrived after the interval it was computed for ended, so it is never applied
  (the next tick computes a fresh input from ``x_{k+1}``). The plant receives the fallback of
  ``miss_policy`` instead:

  - ``"hold"``: the input applied over the previous period (what a D/A converter does when no
    new value is written); ``u0`` before the first applied input;
  - ``"ancillary"``: ``ancillary(t_k, x_k, n_done)``, a law evaluated when tick ``k`` starts,
    *before* the controller runs (it stands for a high-priority ancillary task that an
    overrunning MPC cannot block). ``n_done`` is the number of ticks that had finished by the
    release ``D_k``: the law may use their results only (when the loop is behind, the ticks that
    finished after ``D_k`` were not available at the sample). For Algorithm 1 it is
    :meth:`~rti_tube.control.supervisor.Supervisor.ancillary_fallback`: the IDA-PBC law ``u_ida``
    alone where it is stable under the zero-order hold, the shifted plan's input elsewhere
    (docs/robustness.md R4);
  - ``"fallback"``: the same call, for the controller's own fallback law; for Algorithm 1
    :meth:`~rti_tube.control.supervisor.Supervisor.fallback_law`: by default the shifted plan's
    input while the plan lasts, then the ancillary law where it is ZOH-stable.

  ``"hold"`` is safe for isolated misses only: on an open-loop unstable plant a long run of
  misses holds one input for good.

  The controller's own state still advanced as if ``u_k`` were applied; ``log.u`` and
  ``on_applied`` give what the plant really received (the scenario wiring of
  :func:`run_realtime` passes it to the disturbance observer).

Faults (docs/robustness.md R5)
------------------------------
Nothing the controller or the fallback law raises leaves :meth:`FixedRateRunner.run`, except a
:class:`~rti_tube.errors.UsageError` (a programming error; it carries the run so far as
``exc.partial_result``). A tick whose ``step`` raises, or returns an input that is not finite
or has the wrong size, is counted in ``log.fault`` and gets the miss policy's input (the
fallback law's, when that is finite, else the held input). ``settings.u_max`` saturates every
input the plant receives (``log.saturated``). A controller with an ``input_applied(u)`` method
(the Supervisor) is told what the plant received, so its observer and its measurement gate
know about a fallback. A plant that raises ends the run with a reason, as a
:class:`~rti_tube.errors.SolveError` of the plant does.

Overruns
--------
The plant advances one period per tick whatever happens. What the controller does after an
overrun is ``settings.overrun``:

* ``"catch_up"`` (default): every tick runs the controller, so after an overrun the following
  ticks start late and miss until the backlog is worked off; a loop slower than its period falls
  further behind for good (``start_lateness`` grows). A host stall of several periods is followed
  by as many late ticks, each computing an input that can no longer be applied, while the plant
  gets the miss policy's input.
* ``"skip"``: a tick whose deadline has already passed when it could start (``s_k >= D_{k+1}``) is
  *skipped*: the controller is not called, the plant gets the miss policy's input (the
  ``"ancillary"`` law is still evaluated at the sample: it stands for a task the MPC cannot
  block), the tick counts as missed and is marked in ``log.skipped``. The next tick whose deadline
  is still ahead runs with a fresh sample, so a stall costs the ticks it covers and no backlog.
  The controller sees the timestamps jump: an :class:`~rti_tube.control.rti.RTIController` shifts
  its plan by the ticks elapsed; a :class:`~rti_tube.control.supervisor.Supervisor` accepts the jump
  when its ``max_time_skip`` allows it (:func:`~rti_tube.studies.realtime.run_realtime` sets it).
  A tick that starts late but before its deadline still runs (it may still make it).

:attr:`RealtimeSummary.overruns` counts the ticks whose compute time alone exceeds the wall-clock
period (they would miss even if started on time); :attr:`RealtimeSummary.skipped` the skipped
ticks (included in ``misses``). Compute percentiles are over the ticks that ran.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Literal, Protocol

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._validate import boolean, finite_scalar, integer, one_of, optional_real, real
from ..errors import SettingsError, SolveError, UsageError

__all__ = ["MISS_POLICIES", "OVERRUN_MODES", "VirtualClock", "FixedRateSettings", "TickLog", "RealtimeSummary", "RealtimeResult", "FixedRateRunner",
           "summarize"]

MISS_POLICIES = ("hold", "ancillary", "fallback")
OVERRUN_MODES = ("catch_up", "skip")
#: controller log fields a tick log takes over when the controller has them (RTILog)
_RECORDS = ("t_factor", "t_solve", "factorizations")



class VirtualClock:
    """Simulated time for :class:`FixedRateRunner` (``clock=vc, sleep=vc.sleep``): deterministic paced runs.

    Time advances only by what the runner sleeps, plus ``step`` [s] per reading (so that the
    runner's spin-wait ends); no compute time is seen, so no tick misses its deadline.
    """

    def __init__(self, start: float = 0.0, step: float = 1e-9) -> None:
        self.now = float(start)
        self.step = float(step)

    def __call__(self) -> float:
        self.now += self.step
        return self.now

    def sleep(self, dt: float) -> None:
        self.now += max(float(dt), 0.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class FixedRateSettings:
    """Settings of :class:`FixedRateRunner`.

    Attributes
    ----------
    period : float
        Sampling period [s] of the simulated loop: the plant advances ``period`` per tick.
    miss_policy : {"hold", "ancillary", "fallback"}
        Input applied over a period whose tick missed its deadline (see the module docstring).
    rate_scale : float
        Wall-clock seconds per simulated second (``> 1``: slower than real time); the wall-clock
        period is ``period * rate_scale``.
    spin : float
        Busy-wait window before each release [s, wall clock]: sleep until ``release - spin``, then
        spin. ``0``: sleep only.
    plant_time : {"excluded", "included"}
        Whether the time spent simulating the plant runs on the loop clock (``"included"``) or
        pauses it (``"excluded"``, default: a simulated plant is not part of the controller's budget).
    u_max : float, optional
        Actuator limit: every input the plant receives is clipped to ``|u_i| <= u_max`` [N or N m]
        (``log.saturated`` marks the ticks where it bites). ``None``: no limit.
    prepare_ahead : bool
        The real-time iteration's two phases in the loop (Diehl): after the input of tick ``k`` is
        out, call ``controller.prepare_next()`` (when it has one: :meth:`Supervisor.prepare_next`),
        which shifts and linearizes the QP of tick ``k + 1`` before its sample arrives. ``compute``
        is then the tick's whole work (input plus preparation), ``t_feedback`` the time from the
        sample to the input (the measurement-to-input latency), ``t_prepare`` the preparation that
        followed, and the deadline applies to the input. ``False``: ``step`` does both phases after
        the sample, ``t_prepare`` / ``t_feedback`` are the controller's own phase timers.
    pause_gc : bool
        Keep Python's cyclic garbage collector from running during :meth:`FixedRateRunner.run`
        (``gc.freeze`` of everything built before the loop, ``gc.disable``; restored after): its
        pauses grow with the number of live objects (the models' SymPy expressions) and are not
        the controller's; reference counting still frees what a tick allocates.
    overrun : {"catch_up", "skip"}
        After an overrun: run every tick late until the backlog is worked off (``"catch_up"``), or
        skip the ticks whose deadline passed before they could start (``"skip"``; module docstring).
    """

    period: float
    miss_policy: Literal["hold", "ancillary", "fallback"] = "hold"
    rate_scale: float = 1.0
    spin: float = 5e-4
    plant_time: Literal["excluded", "included"] = "excluded"
    u_max: float | None = None
    prepare_ahead: bool = False
    pause_gc: bool = True
    overrun: Literal["catch_up", "skip"] = "catch_up"

    def __post_init__(self) -> None:
        real(self.period, "period", lo=0.0, lo_open=True, hi=1e6, unit="s")
        boolean(self.prepare_ahead, "prepare_ahead")
        boolean(self.pause_gc, "pause_gc")
        real(self.rate_scale, "rate_scale", lo=0.0, lo_open=True, hi=1e6)
        real(self.spin, "spin", lo=0.0, hi=1.0, unit="s")
        one_of(self.miss_policy, "miss_policy", MISS_POLICIES)
        one_of(self.overrun, "overrun", OVERRUN_MODES)
        one_of(self.plant_time, "plant_time", ("excluded", "included"))
        optional_real(self.u_max, "u_max", lo=0.0, lo_open=True)
        if self.period * self.rate_scale > 1e6:
            raise SettingsError(f"`period` x `rate_scale` must be at most 1e6 s of wall clock, got "
                                f"{self.period * self.rate_scale:g}.")

    @property
    def wall_period(self) -> float:
        """Wall-clock period ``period * rate_scale`` [s]: the spacing of releases and deadlines."""
        return self.period * self.rate_scale


class Controller(Protocol):
    """Anything with ``step(x, t) -> u`` (a :class:`Supervisor`, an :class:`RTIController`)."""

    def step(self, x: FloatArray, t: float) -> ArrayLike: ...


class PlantLike(Protocol):
    """Anything with ``step(u, h) -> x`` (a :class:`~rti_tube.sim.plant.Plant`)."""

    def step(self, u: FloatArray, h: float) -> ArrayLike: ...


#: Status code of a tick without a new record in the controller's log (no MPC ran); the
#: other codes are :class:`~rti_tube.control.rti.RTIStatus` values.
NO_QP = -1
_FAILED = 2  # RTIStatus.FAILED (the runner does not import the control layer)


class TickLog:
    """Per-tick records in arrays preallocated by :meth:`FixedRateRunner.run` (``n`` valid rows).

    Times are seconds. ``release``, ``start`` and ``finish`` are on the loop clock, relative to the
    start of the run. ``t_prepare``, ``t_feedback``, ``qp_iter`` and ``status`` come from the RTI
    controller's log when the tick wrote a record there (``NaN`` / ``-1`` otherwise; ``status`` is
    the RTI code: 0 ok, 1 inaccurate, 2 failed). ``u`` is the input the plant received.
    ``t_factor`` and ``t_solve`` are the backend's wall time in matrix updates (the KKT
    factorization) and in solve calls (the ADMM iterations) within the tick's ``compute`` (the
    feedback and, with ``prepare_ahead``, the preparation after it), ``factorizations`` its KKT
    factorizations. They are read off the controller's cumulative counters around that window
    (:meth:`RTIController.work_counters`); a controller without them gives the record's own
    (:attr:`RTILog.factorizations`: its preparation and feedback).
    """

    FLOAT_FIELDS = ("t", "release", "start", "finish", "compute", "start_lateness", "lateness", "t_ancillary",
                    "t_prepare", "t_feedback", "t_sim", "t_factor", "t_solve")
    INT_FIELDS = ("qp_iter", "status", "factorizations")

    def __init__(self, capacity: int, m: int) -> None:
        self.n = 0
        for f in self.FLOAT_FIELDS:
            setattr(self, f, np.full(capacity, np.nan))
        for f in self.INT_FIELDS:
            setattr(self, f, np.full(capacity, NO_QP, dtype=np.int64))
        self.missed = np.zeros(capacity, dtype=bool)
        #: the controller raised, or returned an input that is not finite or of the wrong size
        self.fault = np.zeros(capacity, dtype=bool)
        #: the input was clipped to ``settings.u_max``
        self.saturated = np.zeros(capacity, dtype=bool)
        #: not computed: its deadline had passed when it could start (``overrun="skip"``; also missed)
        self.skipped = np.zeros(capacity, dtype=bool)
        self.u = np.full((capacity, m), np.nan)

    # annotations for the attributes set above
    t: FloatArray
    release: FloatArray
    start: FloatArray
    finish: FloatArray
    compute: FloatArray
    start_lateness: FloatArray
    lateness: FloatArray
    t_ancillary: FloatArray
    t_prepare: FloatArray
    t_feedback: FloatArray
    t_sim: FloatArray
    t_factor: FloatArray
    t_solve: FloatArray
    factorizations: FloatArray
    qp_iter: FloatArray
    status: FloatArray
    missed: FloatArray
    fault: FloatArray
    saturated: FloatArray
    skipped: FloatArray
    u: FloatArray

    def valid(self, name: str) -> FloatArray:
        """The ``n`` valid entries of a record (a view)."""
        return getattr(self, name)[: self.n]

    @property
    def response(self) -> FloatArray:
        """``finish - release`` [s] of the valid ticks (allocates)."""
        return self.finish[: self.n] - self.release[: self.n]


def _pct(a: FloatArray, q: float) -> float:
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else math.nan


def _fmt_ms(v: float) -> str:
    return "   n/a" if not math.isfinite(v) else f"{1e3 * v:7.3f}"


@dataclass(frozen=True, slots=True)
class RealtimeSummary:
    """Deadline misses and tick-time percentiles of one run (times in seconds).

    ``misses``: ticks that finished after their deadline, or were skipped (``skipped``: not computed,
    their deadline had passed when they could start; ``overrun="skip"``); ``overruns``: ticks whose
    compute time alone exceeds the wall-clock period (a miss can also come from a late start, after an
    overrun). Compute percentiles and maxima are over the ticks that ran.
    Percentiles are ``numpy.percentile`` (linear interpolation) over the ticks run. ``start_jitter``
    is ``start - release``; ``interval_std`` the standard deviation of ``start_{k+1} - start_k``.
    The phase entries are over the ticks whose controller log has a record (``NaN`` if none).
    """

    ticks: int
    misses: int
    overruns: int
    miss_policy: str
    period: float
    wall_period: float
    compute_p50: float
    compute_p99: float
    compute_max: float
    response_p99: float
    lateness_max: float
    start_jitter_p99: float
    start_jitter_max: float
    interval_std: float
    prepare_p50: float
    prepare_p99: float
    feedback_p50: float
    feedback_p99: float
    qp_iter_p50: float
    qp_iter_max: int
    qp_failures: int
    stop_reason: str | None = None
    faults: int = 0
    saturations: int = 0
    factor_p50: float = math.nan
    solve_p50: float = math.nan
    ours_p50: float = math.nan
    ours_p99: float = math.nan
    factorizations_max: int = -1
    factorizations_mean: float = math.nan
    skipped: int = 0
    overrun: str = "catch_up"
    #: ticks whose compute includes a KKT factorization, and their median compute and factorization time [s]
    factor_ticks: int = 0
    factor_tick_compute_p50: float = math.nan
    factor_tick_factor_p50: float = math.nan

    @property
    def miss_rate(self) -> float:
        return self.misses / self.ticks if self.ticks else 0.0

    def __str__(self) -> str:
        rs = self.wall_period / self.period
        lines = [
            f"fixed-rate loop: {self.ticks} ticks, period {1e3 * self.period:.4g} ms x rate_scale {rs:.4g} "
            f"= deadline {1e3 * self.wall_period:.4g} ms wall clock, miss policy {self.miss_policy!r}, "
            f"overrun {self.overrun!r}",
            f"  deadline misses  {self.misses} / {self.ticks} ({100 * self.miss_rate:.1f} %); "
            f"overruns (compute > period) {self.overruns}"
            + (f"; skipped (not computed) {self.skipped}" if self.overrun == "skip" else ""),
            f"  compute [ms]     p50 {_fmt_ms(self.compute_p50)}  p99 {_fmt_ms(self.compute_p99)}  "
            f"max {_fmt_ms(self.compute_max)}",
            f"  response [ms]    p99 {_fmt_ms(self.response_p99)}  lateness max {_fmt_ms(self.lateness_max)}"
            "  (finish - deadline; < 0 is slack)",
            f"  start jitter [ms] p99 {_fmt_ms(self.start_jitter_p99)}  max {_fmt_ms(self.start_jitter_max)}  "
            f"interval std {_fmt_ms(self.interval_std)}",
            f"  prepare [ms]     p50 {_fmt_ms(self.prepare_p50)}  p99 {_fmt_ms(self.prepare_p99)}",
            f"  feedback [ms]    p50 {_fmt_ms(self.feedback_p50)}  p99 {_fmt_ms(self.feedback_p99)}",
        ]
        if math.isfinite(self.qp_iter_p50):
            lines.append(f"  QP iterations    p50 {self.qp_iter_p50:g}  max {self.qp_iter_max}; "
                         f"QP failures {self.qp_failures}")
        if math.isfinite(self.factor_p50):
            lines.append(f"  split [ms] p50   OSQP factorization {_fmt_ms(self.factor_p50).strip()}, OSQP iterations "
                         f"{_fmt_ms(self.solve_p50).strip()}, our code {_fmt_ms(self.ours_p50).strip()} "
                         f"(p99 {_fmt_ms(self.ours_p99).strip()})")
            lines.append(f"  factorizations   per tick max {self.factorizations_max}, mean {self.factorizations_mean:.3g}"
                         + (f"; {self.factor_ticks} ticks with one: compute p50 "
                            f"{_fmt_ms(self.factor_tick_compute_p50).strip()}, of it factorization "
                            f"{_fmt_ms(self.factor_tick_factor_p50).strip()}" if self.factor_ticks else ""))
        if self.faults or self.saturations:
            lines.append(f"  controller faults {self.faults} (fallback applied); input saturated {self.saturations}")
        if self.stop_reason:
            lines.append(f"  stopped early: {self.stop_reason}")
        return "\n".join(lines)


def summarize(log: TickLog, settings: FixedRateSettings, stop_reason: str | None = None) -> RealtimeSummary:
    """The :class:`RealtimeSummary` of the valid ticks of ``log``."""
    n = log.n
    comp = log.compute[:n]
    start = log.start[:n]
    it = log.qp_iter[:n]
    st = log.status[:n]
    has = it >= 0
    fac, sol = log.t_factor[:n], log.t_solve[:n]
    ours = comp - fac - sol
    nf = log.factorizations[:n][has]
    ft = (log.factorizations[:n] > 0) & np.isfinite(comp)
    return RealtimeSummary(
        ticks=n,
        misses=int(np.count_nonzero(log.missed[:n])),
        overruns=int(np.count_nonzero(comp > settings.wall_period)),
        miss_policy=settings.miss_policy,
        period=settings.period,
        wall_period=settings.wall_period,
        compute_p50=_pct(comp, 50), compute_p99=_pct(comp, 99),
        compute_max=float(np.nanmax(comp)) if np.isfinite(comp).any() else math.nan,
        response_p99=_pct(log.response, 99),
        lateness_max=float(np.max(log.lateness[:n])) if n else math.nan,
        start_jitter_p99=_pct(log.start_lateness[:n], 99),
        start_jitter_max=float(np.max(log.start_lateness[:n])) if n else math.nan,
        interval_std=float(np.std(np.diff(start))) if n > 2 else math.nan,
        prepare_p50=_pct(log.t_prepare[:n], 50), prepare_p99=_pct(log.t_prepare[:n], 99),
        feedback_p50=_pct(log.t_feedback[:n], 50), feedback_p99=_pct(log.t_feedback[:n], 99),
        qp_iter_p50=float(np.median(it[has])) if has.any() else math.nan,
        qp_iter_max=int(np.max(it[has])) if has.any() else -1,
        qp_failures=int(np.count_nonzero(st == _FAILED)),
        stop_reason=stop_reason,
        faults=int(np.count_nonzero(log.fault[:n])),
        saturations=int(np.count_nonzero(log.saturated[:n])),
        factor_p50=_pct(fac[has], 50) if has.any() else math.nan,
        solve_p50=_pct(sol[has], 50) if has.any() else math.nan,
        ours_p50=_pct(ours[has], 50) if has.any() else math.nan,
        ours_p99=_pct(ours[has], 99) if has.any() else math.nan,
        factorizations_max=int(np.max(nf)) if nf.size else -1,
        factorizations_mean=float(np.mean(nf)) if nf.size else math.nan,
        skipped=int(np.count_nonzero(log.skipped[:n])),
        overrun=settings.overrun,
        factor_ticks=int(np.count_nonzero(ft)),
        factor_tick_compute_p50=_pct(comp[ft], 50) if ft.any() else math.nan,
        factor_tick_factor_p50=_pct(fac[ft], 50) if ft.any() else math.nan,
    )


@dataclass
class RealtimeResult:
    """What :meth:`FixedRateRunner.run` returns: the tick log, its summary and the plant states.

    ``x`` has shape ``(n_ticks + 1, 2n)``: ``x[k]`` is the state measured at tick ``k`` (rows after
    an early stop stay ``NaN``).
    """

    log: TickLog
    summary: RealtimeSummary
    settings: FixedRateSettings
    x: FloatArray
    stop_reason: str | None = None


def _own_or_ctrl(controller: object, name: str, ok: Callable[[Any], bool]) -> Any:
    """Attribute ``name`` of ``controller`` (an RTIController) or of ``controller.ctrl`` (a Supervisor) that
    passes ``ok``, else None."""
    for obj in (controller, getattr(controller, "ctrl", None)):
        v = getattr(obj, name, None)
        if v is not None and ok(v):
            return v
    return None


def _work_counters(controller: object) -> Callable[[], tuple[int, float, float]] | None:
    """``work_counters`` of the controller (:func:`_own_or_ctrl`), else None."""
    return _own_or_ctrl(controller, "work_counters", callable)  # type: ignore[no-any-return]


def _rti_log(controller: object) -> Any:
    """The RTI log of the controller (:func:`_own_or_ctrl`), else None."""
    return _own_or_ctrl(controller, "log", lambda log: all(
        hasattr(log, f) for f in ("n", "t_prepare", "t_feedback", "qp_iter", "status")))


class FixedRateRunner:
    """Run ``controller`` and ``plant`` at a fixed period in wall-clock time (module docstring: semantics).

    Parameters
    ----------
    controller : Controller
        ``step(x, t) -> u``. If it (or its ``ctrl`` attribute, as in a Supervisor) has an RTI log
        (``log.n``, ``log.t_prepare``, ``log.t_feedback``, ``log.qp_iter``, ``log.status``), each
        tick copies the record the step appended into the tick log.
    plant : PlantLike
        ``step(u, h) -> x``, advanced by ``settings.period`` each tick, already reset to ``x0``.
    settings : FixedRateSettings
    ancillary : callable, optional
        ``ancillary(t, x, n_done) -> u``: the fallback of ``miss_policy="ancillary"`` or
        ``"fallback"`` (required then); ``n_done`` is the number of ticks finished by this tick's release.
    clock, sleep : callable
        The wall clock [s] and the sleep function; injectable (tests use a fake clock).
    """

    def __init__(self, controller: Controller, plant: PlantLike, settings: FixedRateSettings, *,
                 ancillary: Callable[[float, FloatArray, int], ArrayLike] | None = None,
                 clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep) -> None:
        if not isinstance(settings, FixedRateSettings):
            raise SettingsError(f"`settings` must be a FixedRateSettings, got {type(settings).__name__}.")
        if settings.miss_policy != "hold" and ancillary is None:
            raise SettingsError(f"`miss_policy` {settings.miss_policy!r} needs an `ancillary(t, x, n_done)` law "
                                "(for Algorithm 1: sup.ancillary_fallback() or sup.fallback_law()).")
        if ancillary is not None and not callable(ancillary):
            raise SettingsError("`ancillary` must be a function law(t, x, n_done) -> u.")
        if not callable(getattr(controller, "step", None)):
            raise SettingsError("`controller` must have a step(x, t) method.")
        if not callable(getattr(plant, "step", None)):
            raise SettingsError("`plant` must have a step(u, h) method.")
        self.controller = controller
        self.plant = plant
        self.settings = settings
        self.ancillary = ancillary
        self.clock = clock
        self.sleep = sleep

    def run(self, x0: ArrayLike, n_ticks: int, *, t0: float = 0.0, u0: ArrayLike | None = None,
            on_applied: Callable[[int, FloatArray, bool], None] | None = None,
            stop: Callable[[FloatArray], str | None] | None = None,
            progress: Callable[[int, int], None] | None = None,
            warm_up: Callable[[], None] | None = None) -> RealtimeResult:
        """Run ``n_ticks`` ticks from the measured state ``x0`` at simulated time ``t0``.

        Parameters
        ----------
        x0 : array_like, shape (2n,)
            State of the (already reset) plant at ``t0``.
        n_ticks : int
        t0 : float
            Simulated time of tick 0 [s].
        u0 : array_like, shape (m,), optional
            Input "held" before the first tick (the ``"hold"`` fallback of a miss at tick 0).
            Default zeros of ``plant.model.m``.
        on_applied : callable, optional
            ``on_applied(k, u, missed)`` just before the plant advances with ``u``.
        stop : callable, optional
            ``stop(x) -> reason or None`` after each plant step; a reason ends the run. A
            :class:`SolveError` of the plant ends it too (reason: its message).
        progress : callable, optional
            ``progress(k, n_ticks)`` after each tick.

        warm_up : callable, optional
            ``warm_up()`` right before the first release, after the garbage collector's last pass: the
            controller's own last preparation (:meth:`Supervisor.prime`). Done earlier, the
            collection's walk over every live object evicts what it warmed from the caches, and the
            first tick pays for it (about 0.4 ms on the 121-node inertia wheel).

        ``on_applied``, ``stop``, ``progress`` and the plant step form the simulator section of a
        tick: with ``plant_time="excluded"`` the loop clock is paused over it. With
        ``settings.pause_gc`` Python's cyclic garbage collector does not run during the loop.
        """
        if not self.settings.pause_gc:
            if warm_up is not None:
                warm_up()
            return self._run(x0, n_ticks, t0=t0, u0=u0, on_applied=on_applied, stop=stop, progress=progress)
        was = gc.isenabled()
        gc.collect()
        gc.freeze()      # what exists now (models, kernels, the problem) is never traced again
        gc.disable()
        try:
            if warm_up is not None:
                warm_up()
            return self._run(x0, n_ticks, t0=t0, u0=u0, on_applied=on_applied, stop=stop, progress=progress)
        finally:
            gc.unfreeze()
            if was:
                gc.enable()

    def _run(self, x0: ArrayLike, n_ticks: int, *, t0: float, u0: ArrayLike | None,
             on_applied: Callable[[int, FloatArray, bool], None] | None, stop: Callable[[FloatArray], str | None] | None,
             progress: Callable[[int, int], None] | None) -> RealtimeResult:
        K = integer(n_ticks, "n_ticks", lo=1, hi=10**8)
        t0 = finite_scalar(t0, "t0")
        try:
            x = np.array(x0, dtype=np.float64)
        except (TypeError, ValueError):
            raise SettingsError(f"`x0` must be a finite state vector, got {x0!r}.") from None
        if x.ndim != 1 or not np.all(np.isfinite(x)):
            raise SettingsError(f"`x0` must be a finite state vector, got {x0!r}.")
        if u0 is None:
            model = getattr(self.plant, "model", None)
            if model is None or not hasattr(model, "m"):
                raise SettingsError("give `u0` (the plant has no `model.m` to size the input).")
            u_hold = np.zeros(int(model.m))
        else:
            try:
                u_hold = np.array(u0, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise SettingsError(f"`u0` must be a finite input vector, got {u0!r}.") from None
            if not np.all(np.isfinite(u_hold)):
                raise SettingsError(f"`u0` must be finite, got {u0!r}.")
        m = u_hold.shape[0]
        s = self.settings
        P = s.wall_period
        h = s.period
        spin = s.spin
        excl = s.plant_time == "excluded"
        use_anc = s.miss_policy != "hold"
        skip_late = s.overrun == "skip"
        u_max = s.u_max
        log = TickLog(K, m)
        xs = np.full((K + 1, x.shape[0]), np.nan)
        xs[0] = x
        u_anc = np.zeros(m)
        u_apply = np.zeros(m)
        u_clip = np.zeros(m)
        rlog = _rti_log(self.controller)
        # the controller's per-tick records copied into the tick log (those its log has; its arrays are read
        # at every tick, since a growing log reallocates them)
        # the backend's work within each tick's compute window, from cumulative counters; without them, from the
        # records (which cover a preparation and the feedback after it: half a tick off with prepare_ahead)
        counters = _work_counters(self.controller)
        rec = [(f, getattr(log, f)) for f in _RECORDS if hasattr(rlog, f)] if rlog is not None and counters is None \
            else []
        c0 = (0, 0.0, 0.0)
        clock, sleep, ctrl, plant = self.clock, self.sleep, self.controller, self.plant
        told = getattr(ctrl, "input_applied", None)
        told = told if callable(told) else None
        ahead = getattr(ctrl, "prepare_next", None) if s.prepare_ahead else None
        ahead = ahead if callable(ahead) else None
        paused = 0.0            # simulator time excluded from the loop clock so far [s]
        n_done = 0              # ticks finished by the current release
        stop_reason: str | None = None
        tau0 = clock()
        for k in range(K):
            release = k * P
            target = tau0 + release
            # ---- wait: sleep until (release - spin), then spin until the release
            now = clock() - paused
            if now < target - spin:
                sleep(target - spin - now)
            while clock() - paused < target:
                pass
            start = clock() - paused
            tk = t0 + k * h
            # ---- compute: the ancillary fallback at the sample (before the MPC), then the controller
            anc_ok = False
            if use_anc:
                while n_done < k and log.finish[n_done] <= release:
                    n_done += 1
                a0 = clock()
                anc_ok = self._fallback(tk, x, n_done, u_anc)
                log.t_ancillary[k] = clock() - a0
            n_before = rlog.n if rlog is not None else 0
            fault = False
            # overrun="skip": the input of a tick whose deadline has passed could never be applied
            skipped = skip_late and clock() - paused >= target + P
            if not skipped:
                if counters is not None:
                    c0 = counters()
                try:
                    u = ctrl.step(x, tk)
                    uv = np.asarray(u, dtype=np.float64).reshape(-1)
                    fault = uv.shape != (m,) or not bool(np.isfinite(uv).all())
                except UsageError as exc:
                    log.n = k
                    exc.partial_result = RealtimeResult(log, summarize(log, s, "usage error"), s, xs,  # type: ignore[attr-defined]
                                                        "usage error")
                    raise
                except Exception:  # noqa: BLE001 - R5: a fault of the controller is a tick without its input
                    fault = True
            finish = clock() - paused
            lateness = finish - (target + P)
            missed = skipped or lateness > 0.0
            if missed or fault:
                np.copyto(u_apply, u_anc if (use_anc and anc_ok) else u_hold)
            else:
                np.copyto(u_apply, uv)
            sat = False
            if u_max is not None:
                np.clip(u_apply, -u_max, u_max, out=u_clip)
                sat = bool(np.any(u_clip != u_apply))
                np.copyto(u_apply, u_clip)
            log.t[k] = tk
            log.release[k] = release
            log.start[k] = start - tau0
            log.finish[k] = finish - tau0
            log.compute[k] = math.nan if skipped else finish - start
            log.start_lateness[k] = start - target
            log.lateness[k] = lateness
            log.missed[k] = missed
            log.fault[k] = fault
            log.saturated[k] = sat
            log.skipped[k] = skipped
            log.u[k] = u_apply
            if rlog is not None and rlog.n > n_before:
                j = rlog.n - 1
                log.t_prepare[k] = rlog.t_prepare[j]
                log.t_feedback[k] = rlog.t_feedback[j]
                log.qp_iter[k] = rlog.qp_iter[j]
                log.status[k] = rlog.status[j]
                for f, dst in rec:
                    dst[k] = getattr(rlog, f)[j]
            if counters is not None and not skipped:
                # the step's own work (with prepare_ahead completed after the preparation below; a run that
                # stops at this tick keeps this)
                self._work_into(log, k, counters(), c0)
            log.n = k + 1
            np.copyto(u_hold, u_apply)
            if told is not None:
                told(u_apply)
            if ahead is not None and not skipped:
                log.t_feedback[k] = finish - start    # measurement to input
            # ---- simulator section (the loop clock is paused over it with plant_time="excluded")
            p0 = clock()
            if on_applied is not None:
                on_applied(k, u_apply, missed)
            try:
                x = np.asarray(plant.step(u_apply, h), dtype=np.float64)
            except Exception as exc:  # noqa: BLE001 - a failing plant ends the run, recorded (its log is kept)
                stop_reason = f"plant failed after tick {k}: {exc}" if isinstance(exc, SolveError) else \
                    f"plant failed after tick {k}: {type(exc).__name__}: {exc}"
            else:
                xs[k + 1] = x
                if stop is not None:
                    stop_reason = stop(x)
            if progress is not None:
                progress(k + 1, K)
            dt_sim = clock() - p0
            log.t_sim[k] = dt_sim
            if excl:
                paused += dt_sim
            if stop_reason:
                break
            if ahead is not None and not skipped:
                # the preparation of tick k + 1 (RTI's two phases), on the loop clock after the input of tick
                # k is out; the simulated plant's period was integrated first (paused clock), so that the
                # next sample's feedback, not the preparation, runs right after the plant's own computation
                n_mid = rlog.n if rlog is not None else 0
                p0 = clock()
                try:
                    ahead()
                except UsageError:
                    raise
                except Exception:  # noqa: BLE001 - R5: the next tick prepares again
                    pass
                t_ahead = clock() - p0
                log.t_prepare[k] = t_ahead
                log.compute[k] += t_ahead
                if rlog is not None and rlog.n > n_mid:
                    # a QP solved after the input (a shadow tick): its record belongs to this tick
                    j = rlog.n - 1
                    if log.qp_iter[k] < 0:
                        log.qp_iter[k] = rlog.qp_iter[j]
                        log.status[k] = rlog.status[j]
                    for f, dst in rec:   # added to what the tick's own QP recorded (unset: NaN, or -1 for counts)
                        v = getattr(rlog, f)[j]
                        unset = dst[k] < 0 if dst.dtype.kind == "i" else not math.isfinite(dst[k])
                        dst[k] = v if unset else dst[k] + v
                if counters is not None:
                    self._work_into(log, k, counters(), c0)
        return RealtimeResult(log, summarize(log, s, stop_reason), s, xs, stop_reason)

    @staticmethod
    def _work_into(log: TickLog, k: int, now: tuple[int, float, float], c0: tuple[int, float, float]) -> None:
        """The backend's work since ``c0`` as tick ``k``'s ``factorizations``, ``t_factor`` and ``t_solve``."""
        log.factorizations[k] = now[0] - c0[0]
        log.t_factor[k] = now[1] - c0[1]
        log.t_solve[k] = now[2] - c0[2]

    def _fallback(self, t: float, x: FloatArray, n_done: int, out: FloatArray) -> bool:
        """``out = ancillary(t, x, n_done)``; False (``out`` untouched) if it raises or is not a finite input."""
        try:
            v = np.asarray(self.ancillary(t, x, n_done), dtype=np.float64).reshape(-1)  # type: ignore[misc]
        except Exception:  # noqa: BLE001 - R5: the fallback's own fault leaves the held input
            return False
        if v.shape != out.shape or not bool(np.isfinite(v).all()):
            return False
        np.copyto(out, v)
        return True
