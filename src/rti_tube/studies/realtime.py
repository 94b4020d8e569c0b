"""The scenarios' Algorithm 1 loop in the fixed-rate runner: wiring, the inner ancillary loop, warm-up.

:func:`run_realtime` builds a scenario's loop as :func:`~rti_tube.studies.experiment.run_scenario`
does and hands it to :class:`~rti_tube.sim.runner.FixedRateRunner`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from .._typing import FloatArray
from .._validate import integer, one_of, optional_real
from ..control.rti import RTISettings
from ..control.supervisor import Supervisor
from ..errors import SettingsError, SolveError
from ..sim.runner import FixedRateRunner, FixedRateSettings, RealtimeResult
from . import experiment as _experiment
from .experiment import CONTROLLERS, Phase, Setup, build, check_controller, default_controller, diverged, wire
from .scenarios import Scenario

# default_controller lives in experiment (the one function that decides it); kept importable from here
__all__ = ["run_realtime", "realtime_settings", "default_controller"]


def realtime_settings(sc: Scenario) -> RTISettings:
    """The real-time controller settings of a scenario: :meth:`RTISettings.realtime` at its period ``h``."""
    return RTISettings.realtime(sc.h)


class _ScenarioPlant:
    """The scenario's plant as the runner sees it: ZOH, or the inner ancillary loop of ``Scenario.inner_substeps``.

    On a tick that met its deadline with the MPC on, ``inner_substeps > 1`` runs
    ``sup.inner_law`` every ``h / inner_substeps`` as :func:`~rti_tube.experiment.run_scenario`
    does; a missed tick holds the fallback over the period (the inner loop belongs to the late
    tick). The observer is told the tick-average input the plant received.
    """

    def __init__(self, plant: Any, sup: Supervisor, n_sub: int, observer: Any) -> None:
        self.plant, self.sup, self.n_sub, self.observer = plant, sup, int(n_sub), observer
        self.model = plant.model
        self._missed = False
        self._acc = np.zeros(plant.model.m)
        self._cnt = 0

    def on_applied(self, k: int, u: FloatArray, missed: bool) -> None:
        self._missed = missed

    def _law(self, t: float, x: FloatArray) -> FloatArray:
        v = self.sup.inner_law(t, x)
        self._acc += v
        self._cnt += 1
        return v

    def step(self, u: FloatArray, h: float) -> FloatArray:
        if self.n_sub > 1 and self.sup.active and not self._missed:
            self._acc[:] = 0.0
            self._cnt = 0
            x = self.plant.step_inner(self._law, h, self.n_sub)
            applied = self._acc / max(self._cnt, 1)
        else:
            x = self.plant.step(u, h)
            applied = np.array(u, dtype=np.float64)
        if self.observer is not None:
            self.observer.applied = applied
        return x


def run_realtime(sc: Scenario, controller: str | None = None, *, settings: FixedRateSettings | None = None,
                 ticks: int | None = None, mpc_always: bool = False, k_m: float | None = None,
                 k_a: float | None = None, warmup_ticks: int = 20, setup: Setup | None = None, rti_settings: RTISettings | None = None,
                 clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep,
                 progress: Callable[[int, int], None] | None = None,
                 prime: bool = False, shadow: bool = False, phase: Phase | None = None
                 ) -> tuple[RealtimeResult, Supervisor]:
    """Run a scenario's Algorithm 1 loop in the fixed-rate runner (wired as :func:`run_scenario`).

    Before the paced run, ``warmup_ticks`` unpaced ticks of the same loop with the MPC on compile
    the numba kernels and set OSQP up; then the plant and supervisor are reset, so the paced run starts
    from the scenario's ``x0`` with a ready controller (OSQP ``setup`` is not repeated; the tick
    at which the MPC switches on still pays ``RTIController.reset``: guess and value writes).

    ``settings.period`` defaults to the scenario's ``h``; a different period would desynchronize
    the controller's grid, so it must equal ``h`` (a deadline other than ``h`` is
    ``rate_scale = deadline / h``). ``rti_settings`` (an ``RTISettings``) replaces the
    scenario controller's default settings. The input "held" before tick 0 (the hold fallback
    of a miss there) is ``u_ff(0)``. Returns the result and the supervisor (its log).

    ``prime=True`` also activates the controller at ``(x0, t0)`` before the paced loop starts
    (``RTIController.reset`` with the feed-forward window, and one feedback solve, as the
    supervisor's activation tick does), so that tick 0 is an ordinary RTI tick. Without it the
    activation tick costs tens of milliseconds (the marched guess and a cold QP) and, with
    ``overrun="catch_up"``, its backlog makes every later tick late unless the controller has
    that much slack; a real controller is initialized before the loop closes.

    With ``settings.overrun == "skip"`` the supervisor's ``max_time_skip`` is raised to the run's
    length: the runner's skipped ticks make its timestamps jump, and the supervisor serves the
    tick they name (its plan shifted by the ticks elapsed, the gate's prediction and the tube width
    over the elapsed periods) instead of distrusting them.

    ``shadow=True`` keeps the RTI running (not applied) while Algorithm 1 has the MPC off
    (:attr:`SupervisorSettings.shadow`): a switch-on is then an ordinary warm tick, with no
    re-initialization inside the loop. With ``settings.prepare_ahead`` the runner calls
    :meth:`Supervisor.prepare_next` after each input (the RTI preparation of the next tick).
    :func:`realtime_settings` gives the controller settings derived from the scenario's period.
    ``controller=None`` is the scenario's own (:func:`~rti_tube.studies.experiment.default_controller`);
    ``phase``, when given, is told the name of each setup phase as it begins (progress output).
    """
    # looked up on the module at call time: the one function that decides, wherever it is changed
    controller = _experiment.default_controller(sc) if controller is None else controller
    one_of(controller, "controller", tuple(c for c in CONTROLLERS if c != "ff"))
    check_controller(sc, controller)
    for name, v in (("k_m", k_m), ("k_a", k_a)):   # refused before any setup, as the scenario's own gains
        optional_real(v, name, lo=-1e6, hi=1e6)
    if sc.input_hold != "zoh":
        raise SettingsError("the fixed-rate runner holds each input over its period: run the scenario with "
                            "input_hold='zoh' (the input held over the period, not ramped to the next node's).")
    st = settings or FixedRateSettings(period=sc.h)
    if not isinstance(st, FixedRateSettings):
        raise SettingsError(f"`settings` must be a FixedRateSettings, got {type(st).__name__}.")
    if st.u_max is None and sc.u_max is not None:
        st = replace(st, u_max=sc.u_max)   # the actuator limit of the scenario holds for every input applied
    if abs(st.period - sc.h) > 1e-12 * sc.h:
        raise SettingsError(f"`period` {st.period} s must equal the scenario's h = {sc.h} s (use `rate_scale` "
                            "for another deadline).")
    K = sc.n_intervals if ticks is None else integer(ticks, "ticks")
    if not 1 <= K <= sc.n_intervals:
        raise SettingsError(f"`ticks` must lie in [1, {sc.n_intervals}] (the scenario's grid), got {ticks}.")
    warmup_ticks = integer(warmup_ticks, "warmup_ticks", lo=0, hi=10**6)
    setup = setup or build(sc, phase=phase)
    if phase is not None:
        phase(f"controller {controller} (transcription, QP structure, first linearization)")
    loop = wire(setup, controller, mpc_always=mpc_always, k_m=k_m, k_a=k_a, rti_settings=rti_settings,
                capacity=max(K, warmup_ticks) + 1, shadow=shadow)
    sup, plant, obs, ctrl = loop.supervisor, loop.plant, loop.observer, loop.supervisor.ctrl
    if st.overrun == "skip":
        # the runner skips the ticks it cannot compute in time, so its timestamps jump, and they are the
        # loop's own clock: the supervisor trusts a jump of any length in the run at once (R2)
        sup.reconfigure(max_time_skip=max(sup.settings.max_time_skip, K))
    wrapped = _ScenarioPlant(plant, sup, sc.inner_substeps, obs)
    x0 = np.asarray(sc.x0, dtype=np.float64)

    def reason(x: FloatArray) -> str | None:
        return "the plant diverged (left the system's envelope or the blow-up bound)" if diverged(x, setup) else None

    # unpaced warm-up with the MPC on (numba compilation, OSQP setup), then a fresh start
    if phase is not None:
        phase(f"warm-up: {min(warmup_ticks, K)} unpaced ticks with the MPC on (compiled kernels, QP setup)")
    paced_settings = sup.settings
    sup.reconfigure(mpc_always=True)
    x = plant.reset(x0)
    sup.reset(x)
    for k in range(min(warmup_ticks, K)):
        try:
            u = sup.step(x, k * sc.h)
            if st.prepare_ahead:
                sup.prepare_next()   # the two phases' own paths compile here too, not in the paced loop
            x = wrapped.step(u, sc.h)
        except SolveError:
            break
        if diverged(x, setup):
            break
    sup.reconfigure(paced_settings)
    x = plant.reset(x0)
    sup.reset(x)
    if obs is not None:
        obs.applied = None
    def warm_up() -> None:
        # the controller's last preparation, right before the first release (after the runner's GC pass)
        if prime and ctrl is not None:
            sup.prime(x, 0.0)
        if ctrl is not None:   # the tangential predictor's counts of the paced run alone (not the warm-up's)
            ctrl.predictor_ticks = ctrl.predictor_stale = 0

    laws: dict[str, Callable[[], Callable[[float, FloatArray, int], FloatArray]]] = {
        "ancillary": sup.ancillary_fallback, "fallback": sup.fallback_law}
    law = laws.get(st.miss_policy)
    runner = FixedRateRunner(sup, wrapped, st, ancillary=law() if law is not None else None, clock=clock, sleep=sleep)
    res = runner.run(x, K, t0=0.0, u0=setup.feedforward.input_at(0.0), on_applied=wrapped.on_applied, stop=reason,
                     progress=progress, warm_up=warm_up)
    return res, sup
