"""Fault injection on the two examples' closed loops, and the fault table of docs/robustness.md.

:func:`fault_table` runs, for each example (two-mass, inertia wheel), each configuration
(:data:`MODES`: Algorithm 1, the MPC always on, Algorithm 1 with an input limit ``u_max``) and each
fault case (:data:`CASES`), ``runs`` randomized closed loops on a short grid of the example's
scenario, each with a fresh loop (a fault cannot leak into the next run), and reports per case:

* ``survived``: the run reached its end without the plant leaving the system's envelope;
* ``finite``: every applied input was finite;
* ``within_u_max``: every applied input was inside ``u_max`` (configuration ``"umax"``; the others
  have no limit);
* ``recovered``: from ``RECOVERY_TICKS`` ticks after the fault on, the output error stays within
  the fault-free run's error at the same tick plus the scenario's tolerance;
* ``escaped``: exceptions that left ``Supervisor.step`` or ``FixedRateRunner.run``.

The cases (each fault's tick, component, size and kind drawn from the run's seed):

``outlier``
    one sample: a random subset of the state components offset by ``10^U(log10 0.5, 6)`` times the
    gate's threshold of that component (a fifth of the runs: the whole state ``1e6``);
``nan``
    one sample with random components NaN or +-inf;
``burst``
    five consecutive bad samples (outliers or non-finite);
``solver``
    one to five consecutive ticks at which the QP backend fails: a failed status, an exception,
    a NaN or a wild "solved" solution;
``negative_alpha``
    one to five ticks at which the backend returns ``SOLVED`` with ``alpha < 0`` (and ``c < 0``)
    at every node;
``time``
    one bad timestamp (``J`` ticks ahead or behind, off the grid, NaN, inf), or a stall: the plant
    runs ``J`` periods with the held input, and the timestamps continue after it;
``overrun``
    the fixed-rate runner on a fake clock: one tick computes for ``U(1.2, 6)`` periods (the
    following ticks miss while the backlog clears), with the ``"fallback"`` miss policy (the
    supervisor's fallback: the shifted plan, then the ancillary law where it is ZOH-stable).

The after-fault cases (:data:`AFTER_CASES`; what happens once a fault ends, :func:`after_fault`):

``stuck``
    the sensor repeats one sample for ``stuck_ticks`` ticks (the table: 5 to 15; the
    re-acquisition test: 50), then reads the plant again;
``bias``
    a bias on one random position coordinate (an encoder offset) drifts linearly over 8 to 15
    ticks to ``U(1.5, 4)`` times the gate's one-period threshold (each tick's step is inside it,
    so the gate follows), then vanishes at once;
``mismatch``
    for 3 ticks the actuator applies another input than the supervisor returned and assumes (the
    input held before, or zero), and nobody tells the supervisor;
``friction``
    the plant's damping parameters are 10 times the model's for the whole run (a plant far
    outside its declared set).

Besides the columns above every run reports the longest streak of rejected samples after the
fault ended (``reacquire_ticks``; the whole run for ``friction``), its largest input against the
fault-free run's (``peak_ratio``), whether every recovery input (a fallback, a shifted plan, the
ticks after a re-acquisition, a missed deadline's input) stayed inside the supervisor's recovery
bound (``recovery_within``), and the ticks whose input did not come from an accepted solve but
carry no :class:`~rti_tube.control.supervisor.TickEvent` flag (``unflagged``, always 0).

The QP faults are injected at ticks where the fault-free run uses the MPC (Algorithm 1 switches
it on only for a few ticks).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._typing import FloatArray
from ..control.rti import RTISettings, RTIStatus
from ..control.supervisor import TickEvent
from ..qp.backend import QPResult, QPStatus
from ..sim.plant import Plant
from ..sim.runner import FixedRateRunner, FixedRateSettings, VirtualClock
from .experiment import Loop, Setup, build, diverged, wire
from .scenarios import get_scenario

__all__ = ["CASES", "AFTER_CASES", "MODES", "EXAMPLES", "RECOVERY_TICKS", "FaultRun", "CaseSummary", "FaultyBackend",
           "run_fault", "after_fault", "fault_free", "fault_table", "summarize_runs", "format_table", "write_table",
           "damping_parameters"]

#: The cases that test what happens after a fault ends (module docstring).
AFTER_CASES = ("stuck", "bias", "mismatch", "friction")
CASES = ("outlier", "nan", "burst", "solver", "negative_alpha", "time", "overrun", *AFTER_CASES)
MODES = ("alg1", "mpc", "umax")
EXAMPLES = ("two_mass", "inertia_wheel")
#: Ticks after the end of a fault within which the run must be back within the fault-free envelope.
RECOVERY_TICKS = 20
#: The short grids (same period as the shipped scenarios) and the input limits of configuration "umax".
GRIDS = {("two_mass", "alg1"): dict(tf=12.0, n_intervals=48), ("two_mass", "mpc"): dict(tf=12.0, n_intervals=48),
         ("two_mass", "umax"): dict(tf=12.0, n_intervals=48),
         # Algorithm 1 first switches the inertia wheel's MPC on at tick 42: the QP faults need it
         ("inertia_wheel", "alg1"): dict(tf=0.09, n_intervals=72), ("inertia_wheel", "umax"): dict(tf=0.09, n_intervals=72),
         ("inertia_wheel", "mpc"): dict(tf=0.06, n_intervals=48)}
U_MAX = {"two_mass": 15.0, "inertia_wheel": 0.2}
MODE_LABELS = {"alg1": "Algorithm 1", "mpc": "MPC always on", "umax": "Algorithm 1, u_max"}


# ------------------------------------------------------------------------------------------ the faulty backend
class FaultyBackend:
    """A :class:`~rti_tube.qp.backend.QPBackend` that wraps another and corrupts its solves while :attr:`fault` is set.

    ``fault`` is ``None`` (pass through) or one of ``"status"`` (a failed status, ``x`` unchanged),
    ``"raise"`` (``solve`` raises), ``"nan"`` (``SOLVED`` with NaN entries), ``"wild"`` (``SOLVED``
    with entries of 1e8), ``"negative_alpha"`` (``SOLVED`` with ``alpha = -value`` and ``c = -value``
    at every node; needs :meth:`attach`).
    """

    def __init__(self, inner: Any, rng: np.random.Generator) -> None:
        self.inner = inner
        self.rng = rng
        self.fault: str | None = None
        self.value = 0.05
        self.injected = 0
        self._ctrl: Any = None

    def attach(self, ctrl: Any) -> None:
        """The controller whose plan the ``"negative_alpha"`` solution is written for."""
        self._ctrl = ctrl

    @property
    def setups(self) -> int:
        return int(self.inner.setups)

    def setup(self, *a: Any, **k: Any) -> None:
        self.inner.setup(*a, **k)

    def update(self, **k: Any) -> None:
        self.inner.update(**k)

    def warm_start(self, x: FloatArray, y: FloatArray) -> None:
        self.inner.warm_start(x, y)

    def set_max_iter(self, it: int) -> None:
        self.inner.set_max_iter(it)

    def set_exclusive_rows(self, rows: Any) -> None:
        self.inner.set_exclusive_rows(rows)

    def set_stable_rows(self, rows: Any, band: float) -> None:
        self.inner.set_stable_rows(rows, band)

    def solve(self) -> QPResult:
        f = self.fault
        if f is None:
            return self.inner.solve()
        self.injected += 1
        if f == "raise":
            raise RuntimeError("injected backend failure")
        res = self.inner.solve()
        if f == "status":
            st = (QPStatus.MAX_ITER, QPStatus.PRIMAL_INFEASIBLE, QPStatus.ERROR, QPStatus.NOT_SOLVED)[
                int(self.rng.integers(4))]
            return QPResult(st, res.iterations, res.x, res.y, res.objective, res.solve_time, res.update_time)
        x = res.x.copy()
        if f == "nan":
            x[self.rng.random(x.shape[0]) < 0.3] = np.nan
        elif f == "wild":
            x[:] = 1e8 * self.rng.standard_normal(x.shape[0])
        elif f == "negative_alpha":
            ctrl = self._ctrl
            tr = ctrl.tr
            D = ctrl.engine.asm.D
            for kind in ("alpha", "c"):
                idx = tr.var.index(kind).ravel()
                x[idx] = (-self.value - ctrl._xbar[idx]) / D[idx]
        return QPResult(QPStatus.SOLVED, res.iterations, x, res.y, res.objective, res.solve_time, res.update_time)


# ------------------------------------------------------------------------------------------ the runs
@dataclass
class FaultRun:
    """One randomized run of a fault case."""

    example: str
    mode: str
    case: str
    seed: int
    kind: str
    k_fault: int
    k_end: int
    escaped: str | None = None
    finite: bool = True
    within_u_max: bool = True
    survived: bool = True
    recovered: bool = True
    recovery_tick: int | None = None
    max_abs_u: float = 0.0
    #: the longest streak of rejected samples after the fault ended (the whole run for ``friction``)
    reacquire_ticks: int = 0
    #: ``max |u|`` of the run over the fault-free run's
    peak_ratio: float = math.nan
    #: every recovery input inside the supervisor's recovery bound; the largest ``|u| / bound`` among them
    recovery_within: bool = True
    recovery_max: float = 0.0
    #: ticks whose input did not come from an accepted solve and that carry no event flag
    unflagged: int = 0
    u: FloatArray = field(default_factory=lambda: np.zeros(0))
    error: FloatArray = field(default_factory=lambda: np.zeros(0))
    events: FloatArray = field(default_factory=lambda: np.zeros(0))


#: The scenario of each example: the paper's settings (the two-mass example without its output limit).
SCENARIO_OF = {"two_mass": "two_mass_paper", "inertia_wheel": "inertia_wheel"}


@functools.lru_cache(maxsize=8)
def _setup(example: str, mode: str) -> Setup:
    sc = get_scenario(SCENARIO_OF[example]).with_(**GRIDS[(example, mode)])
    if mode == "umax":
        sc = sc.with_(u_max=U_MAX[example], terminal="soft")
    return build(sc)


def _loop(setup: Setup, mode: str, rng: np.random.Generator, value: float = 0.05,
          options: dict[str, Any] | None = None, *, controller: str = "p3",
          plant_model: Any = None) -> tuple[Loop, FaultyBackend]:
    """A fresh loop of the configuration, its QP backend wrapped in a :class:`FaultyBackend`."""
    opts = dict(options or {})
    rti = opts.pop("rti_settings", RTISettings() if controller != "p3_tube" else None)
    loop = wire(setup, controller, mpc_always=(mode == "mpc"), rti_settings=rti, **opts)
    # the plant to 1e-8 (the scenarios integrate to 1e-10): ample for fault injection, and the
    # fault-free reference run uses the same plant
    loop.plant = Plant(setup.plant_model if plant_model is None else plant_model, delta=setup.delta,
                       integrator=setup.scenario.plant_integrator, rtol=1e-8, atol=1e-10)
    ctrl = loop.supervisor.ctrl
    assert ctrl is not None
    fb = FaultyBackend(ctrl.engine.backend, rng)
    fb.value = value
    fb.attach(ctrl)
    ctrl.engine.backend = fb  # type: ignore[assignment]
    return loop, fb


@functools.lru_cache(maxsize=8)
def fault_free(example: str, mode: str) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(output error per tick, used_mpc per tick, the fault-free states)`` of a configuration."""
    setup = _setup(example, mode)
    rec = _closed_loop(setup, mode, np.random.default_rng(0), lambda k, x, t: (x, t, None, 0))
    return rec["error"], rec["used_mpc"], rec["x"]


def _closed_loop(setup: Setup, mode: str, rng: np.random.Generator,
                 inject: Callable[[int, FloatArray, float], tuple[FloatArray, float, str | None, int]], *,
                 value: float = 0.05, options: dict[str, Any] | None = None, controller: str = "p3",
                 plant_model: Any = None,
                 actuator: Callable[[int, FloatArray], FloatArray] | None = None) -> dict[str, Any]:
    """The offline loop of :func:`run_scenario` with fault hooks: ``inject(k, x, t) -> (x_meas, t_meas, qp_fault,
    stall)`` for the sensor, the clock and the QP; ``actuator(k, u) -> u_plant`` for what the plant receives
    (the supervisor is not told); ``plant_model`` replaces the setup's plant."""
    sc = setup.scenario
    loop, fb = _loop(setup, mode, rng, value, options, controller=controller, plant_model=plant_model)
    sup, plant, obs = loop.supervisor, loop.plant, loop.observer
    K = sc.n_intervals
    x = plant.reset(np.asarray(sc.x0, dtype=np.float64))
    sup.reset(x)
    m = setup.model.m
    us = np.full((K, m), np.nan)
    xs = np.full((K + 1, x.shape[0]), np.nan)
    xs[0] = x
    escaped: str | None = None
    alive = True
    ref = setup.reference.values
    u_hold = np.asarray(setup.feedforward.input_at(0.0), dtype=np.float64).copy()
    k = 0   # the physical tick
    while k < K and alive:
        t = k * sc.h
        xm, tm, qpf, stall = inject(k, x, t)
        if stall:
            # the controller hangs for `stall` periods: the plant runs on with the held input
            for _ in range(min(stall, K - k)):
                us[k] = u_hold
                try:
                    x = plant.step(u_hold, sc.h)
                except Exception:  # noqa: BLE001 - a plant that cannot integrate counts as diverged
                    alive = False
                    k += 1
                    break
                xs[k + 1] = x
                k += 1
                if diverged(x, setup):
                    alive = False
                    break
            continue
        fb.fault = qpf
        try:
            u = sup.step(xm, tm)
        except Exception as exc:  # noqa: BLE001 - recorded: nothing may escape
            escaped = f"{type(exc).__name__}: {exc}"
            break
        finally:
            fb.fault = None
        us[k] = u
        u_plant = u if actuator is None else actuator(k, np.asarray(u, dtype=np.float64))
        try:
            if not np.all(np.isfinite(u_plant)):
                raise ValueError("non-finite input")
            x = plant.step(u_plant, sc.h)
        except Exception:  # noqa: BLE001 - a plant that cannot integrate counts as diverged
            alive = False
            k += 1
            break
        u_hold = np.asarray(u_plant, dtype=np.float64).copy()
        if obs is not None:
            obs.applied = np.asarray(u, dtype=np.float64).copy()   # what the supervisor assumes the plant received
        xs[k + 1] = x
        if diverged(x, setup):
            alive = False
        k += 1
    n = setup.model.n
    err = np.full(K + 1, np.inf)
    for j in range(K + 1):
        if np.all(np.isfinite(xs[j])):
            r = ref[min(j, ref.shape[0] - 1)]
            err[j] = float(np.max(np.abs(r - setup.model.output(xs[j, :n]))))
    lg = sup.log
    used = np.zeros(K, dtype=bool)
    used[: min(lg.n, K)] = lg.used_mpc[: min(lg.n, K)]
    ev = np.zeros(K, dtype=np.int64)
    ev[: min(lg.n, K)] = lg.events[: min(lg.n, K)]
    return {"u": us[:k], "x": xs, "error": err, "used_mpc": used, "escaped": escaped, "alive": alive, "events": ev,
            "sup": sup}


@functools.lru_cache(maxsize=8)
def _threshold_of(example: str, mode: str) -> FloatArray:
    return _threshold(_setup(example, mode))


def _threshold(setup: Setup) -> FloatArray:
    """The gate's consistency threshold of each state component at one period (noise + a h^2/2, noise + a h)."""
    loop = wire(setup, "p3")
    g = loop.supervisor.gate
    n = setup.model.n
    h = setup.scenario.h
    return np.concatenate([g.noise[:n] + g.accel * h * h / 2, g.noise[n:] + g.accel * h])


def _bad_sample(rng: np.random.Generator, x: FloatArray, thr: FloatArray, *, allow_nan: bool = True) -> tuple[FloatArray, str]:
    y = x.copy()
    if allow_nan and rng.random() < 0.5:
        comp: NDArray[np.bool_] = np.asarray(rng.random(y.shape[0]) < 0.5)
        comp[int(rng.integers(y.shape[0]))] = True
        y[comp] = rng.choice([np.nan, np.inf, -np.inf], size=int(comp.sum()))
        return y, "non-finite"
    if rng.random() < 0.2:
        return np.full_like(y, 1e6), "x = 1e6"
    comp = np.asarray(rng.random(y.shape[0]) < 0.5)
    comp[int(rng.integers(y.shape[0]))] = True
    mag = 10.0 ** rng.uniform(math.log10(0.5), 6.0, size=y.shape[0])
    y[comp] += (rng.choice([-1.0, 1.0], size=y.shape[0]) * mag * thr)[comp]
    return y, f"outlier x{float(np.max(mag[comp])):.3g} thr"


def run_fault(example: str, mode: str, case: str, seed: int, *, miss_policy: str = "fallback",
              **options: Any) -> FaultRun:
    """One randomized run of ``case`` on ``example`` in configuration ``mode`` (module docstring).

    ``options`` go to :func:`~rti_tube.studies.experiment.wire` (``gate``, ``fallback``), e.g. to
    show what a disabled gate lets through; ``miss_policy`` is the runner's (case ``overrun``).
    """
    if case not in CASES or mode not in MODES or example not in EXAMPLES:
        raise ValueError(f"unknown fault case/mode/example {case!r}/{mode!r}/{example!r}.")
    setup = _setup(example, mode)
    if case in AFTER_CASES:
        return after_fault(setup, case, seed, mode=mode, stuck_ticks=None, example=example,
                           rng=np.random.default_rng([seed, CASES.index(case), MODES.index(mode),
                                                      EXAMPLES.index(example)]), **options)
    sc = setup.scenario
    K = sc.n_intervals
    rng = np.random.default_rng([seed, CASES.index(case), MODES.index(mode), EXAMPLES.index(example)])
    e_ff, used_ff, _ = fault_free(example, mode)
    thr = _threshold_of(example, mode)
    last_start = K - RECOVERY_TICKS - 8
    mpc_ticks = [int(k) for k in np.nonzero(used_ff)[0] if 2 <= k <= last_start]
    if case in ("solver", "negative_alpha") and mpc_ticks:
        k_f = int(rng.choice(mpc_ticks))
    else:
        k_f = int(rng.integers(3, last_start + 1))
    length = 1
    kinds: dict[int, Any] = {}
    label = ""
    if case == "outlier":
        kinds[k_f] = "outlier"
    elif case == "nan":
        kinds[k_f] = "nan"
    elif case == "burst":
        length = 5
        for j in range(5):
            kinds[k_f + j] = "bad"
        label = "5 bad samples"
    elif case in ("solver", "negative_alpha"):
        length = int(rng.integers(1, 6))
        for j in range(length):
            kinds[k_f + j] = case if case == "negative_alpha" else \
                ("status", "raise", "nan", "wild")[int(rng.integers(4))]
        label = f"{length} ticks: " + ",".join(sorted({str(v) for v in kinds.values()}))
    elif case == "time":
        kinds[k_f] = ("ahead", "behind", "off_grid", "nan", "inf", "stall")[int(rng.integers(6))]
    run = FaultRun(example, mode, case, seed, label, k_f, k_f + length - 1)
    free_u = _fault_free_of(setup, mode, "p3")["u"]
    if case == "overrun":
        rec = _overrun(setup, mode, rng, k_f, run, miss_policy, options)
    else:
        fb_value = float(10.0 ** rng.uniform(-3, 0))
        jumps = int(rng.integers(2, 51))

        def inject(k: int, x: FloatArray, t: float) -> tuple[FloatArray, float, str | None, int]:
            kind = kinds.get(k)
            if kind is None:
                return x, t, None, 0
            if kind == "outlier":
                y, run.kind = _bad_sample(rng, x, thr, allow_nan=False)
                return y, t, None, 0
            if kind == "nan":
                y = x.copy()
                comp: NDArray[np.bool_] = np.asarray(rng.random(y.shape[0]) < 0.5)
                comp[int(rng.integers(y.shape[0]))] = True
                y[comp] = rng.choice([np.nan, np.inf, -np.inf], size=int(comp.sum()))
                run.kind = "x = " + "(" + ", ".join("." if c else f"{v}" for c, v in zip(~comp, y)) + ")"
                return y, t, None, 0
            if kind == "bad":
                return _bad_sample(rng, x, thr)[0], t, None, 0
            if kind in ("status", "raise", "nan", "wild"):
                return x, t, kind, 0
            if kind == "negative_alpha":
                return x, t, "negative_alpha", 0
            run.kind = f"{kind}" + (f" {jumps} ticks" if kind in ("ahead", "behind") else "")
            if kind == "ahead":
                return x, t + jumps * sc.h, None, 0
            if kind == "behind":
                return x, t - jumps * sc.h, None, 0
            if kind == "off_grid":
                return x, t + float(rng.uniform(0.05, 0.49)) * sc.h * float(rng.choice([-1.0, 1.0])), None, 0
            if kind == "nan":
                return x, math.nan, None, 0
            if kind == "inf":
                return x, math.inf, None, 0
            stall = int(rng.integers(2, 11))
            run.kind = f"stall {stall} ticks"
            run.k_end = k + stall
            return x, t, None, stall

        if case == "negative_alpha":
            run.kind = f"{length} ticks, alpha = c = -{fb_value:.3g}"
        rec = _closed_loop(setup, mode, rng, inject, value=fb_value, options=options)
    _assess(run, rec, setup, e_ff, mode)
    peak = float(np.max(np.abs(free_u))) if free_u.size else math.nan
    run.peak_ratio = run.max_abs_u / peak if peak > 0 else math.nan
    return run


def damping_parameters(model: Any) -> tuple[str, ...]:
    """The model parameters that enter its damping matrix ``D`` (the ``friction`` case scales them)."""
    names = {str(v) for v in model.D_sym.free_symbols}
    return tuple(p for p in model.params if p in names)


_FREE: dict[tuple[int, str, str], dict[str, Any]] = {}


def _fault_free_of(setup: Setup, mode: str, controller: str) -> dict[str, Any]:
    """The fault-free run of a setup, configuration and controller (kept per setup object)."""
    key = (id(setup), mode, controller)
    rec = _FREE.get(key)
    if rec is None or rec["setup"] is not setup:
        rec = _closed_loop(setup, mode, np.random.default_rng(0), lambda k, x, t: (x, t, None, 0), controller=controller)
        rec["setup"] = setup
        g = rec["sup"].gate
        n, h = setup.model.n, setup.scenario.h
        # the gate's heuristic one-period threshold per component (the bias case's unit)
        rec["threshold"] = np.concatenate([g.noise[:n] + g.accel * h * h / 2, g.noise[n:] + g.accel * h])
        if len(_FREE) > 16:
            _FREE.clear()
        _FREE[key] = rec
    return rec


def after_fault(setup: Setup, case: str, seed: int, *, mode: str = "alg1", controller: str = "p3",
                stuck_ticks: int | None = 50, example: str = "", rng: np.random.Generator | None = None,
                **options: Any) -> FaultRun:
    """One randomized run of an after-fault case (:data:`AFTER_CASES`, module docstring) on any setup.

    ``setup`` is a built scenario (:func:`~rti_tube.studies.experiment.build`: a shipped example, the
    flexible-joint arm, a user's system); ``mode`` one of :data:`MODES` (``"alg1"``: Algorithm 1,
    ``"mpc"``: the MPC always on; the input limit of ``"umax"`` is the scenario's); ``stuck_ticks``
    the length of a ``stuck`` fault (``None``: 5 to 15 ticks, drawn). The fault starts at a random
    tick in the first quarter of the grid (at least tick 3). ``options`` go to
    :func:`~rti_tube.studies.experiment.wire`.
    """
    if case not in AFTER_CASES or mode not in MODES:
        raise ValueError(f"unknown after-fault case/mode {case!r}/{mode!r}.")
    sc = setup.scenario
    K = sc.n_intervals
    rng = np.random.default_rng([seed, CASES.index(case), MODES.index(mode)]) if rng is None else rng
    free = _fault_free_of(setup, mode, controller)
    e_ff = free["error"]
    n = setup.model.n
    thr = free["threshold"]
    k_f = int(rng.integers(3, max(4, K // 4)))
    run = FaultRun(example or setup.system.name, mode, case, seed, "", k_f, k_f)
    stuck = int(rng.integers(5, 16)) if stuck_ticks is None else int(stuck_ticks)
    comp = int(rng.integers(n))                 # a position coordinate (a drifting encoder offset)
    drift = int(rng.integers(8, 16))
    rate = float(rng.uniform(1.5, 4.0)) / drift  # the bias ends at 1.5 to 4 one-period thresholds
    zero = bool(rng.random() < 0.5)
    held: list[FloatArray] = []
    plant_model = None
    actuator = None
    if case == "stuck":
        run.k_end = min(k_f + stuck - 1, K - 1)
        run.kind = f"stuck {stuck} ticks"
    elif case == "bias":
        run.k_end = min(k_f + drift - 1, K - 1)
        run.kind = f"bias on q[{comp}] to {rate * drift:.2f} thresholds over {drift} ticks"
    elif case == "mismatch":
        run.k_end = min(k_f + 2, K - 1)
        run.kind = "3 ticks of " + ("zero input" if zero else "the input held before")
    else:
        names = damping_parameters(setup.model)
        plant_model = setup.model.with_params(**{p: 10.0 * setup.model.params[p] for p in names})
        run.k_fault, run.k_end = 0, -1
        run.kind = "damping x10: " + ", ".join(names)
    stuck_x: list[FloatArray] = []

    def inject(k: int, x: FloatArray, t: float) -> tuple[FloatArray, float, str | None, int]:
        if case == "stuck" and k_f <= k <= run.k_end:
            if not stuck_x:
                stuck_x.append(x.copy())
            return stuck_x[0].copy(), t, None, 0
        if case == "bias" and k_f <= k <= run.k_end:
            y = x.copy()
            y[comp] += rate * thr[comp] * (k - k_f + 1)
            return y, t, None, 0
        return x, t, None, 0

    if case == "mismatch":
        def act(k: int, u: FloatArray) -> FloatArray:
            if k == k_f - 1:
                held.append(u.copy())
            if k_f <= k <= run.k_end:
                return np.zeros_like(u) if zero or not held else held[0].copy()
            return u
        actuator = act
    rec = _closed_loop(setup, mode, rng, inject, options=options, controller=controller, plant_model=plant_model,
                       actuator=actuator)
    _assess(run, rec, setup, e_ff, mode)
    peak = float(np.max(np.abs(free["u"]))) if free["u"].size else math.nan
    run.peak_ratio = run.max_abs_u / peak if peak > 0 else math.nan
    return run


def _overrun(setup: Setup, mode: str, rng: np.random.Generator, k_f: int, run: FaultRun, policy: str,
             options: dict[str, Any]) -> dict[str, Any]:
    """The fixed-rate runner on a fake clock: tick ``k_f`` computes for ``U(1.2, 6)`` periods."""
    from .realtime import _ScenarioPlant

    sc = setup.scenario
    K = sc.n_intervals
    loop, _ = _loop(setup, mode, rng, options=options)
    sup, plant, obs = loop.supervisor, loop.plant, loop.observer
    clock = VirtualClock()
    factor = float(rng.uniform(1.2, 6.0))
    run.kind = f"one tick of {factor:.2g} periods"
    P = sc.h

    class Timed:
        """The supervisor, with a fake compute time per tick."""

        def __init__(self) -> None:
            self.k = 0
            self.ctrl = sup.ctrl
            self.input_applied = sup.input_applied

        def step(self, x: FloatArray, t: float) -> FloatArray:
            u = sup.step(x, t)
            clock.now += (factor if self.k == k_f else 0.2) * P
            self.k += 1
            return u

    wrapped = _ScenarioPlant(plant, sup, sc.inner_substeps, obs)
    x = plant.reset(np.asarray(sc.x0, dtype=np.float64))
    sup.reset(x)
    st = FixedRateSettings(period=sc.h, miss_policy=policy, spin=0.0, u_max=sc.u_max)  # type: ignore[arg-type]
    laws: dict[str, Callable[[], Callable[[float, FloatArray, int], FloatArray]]] = {
        "ancillary": sup.ancillary_fallback, "fallback": sup.fallback_law}
    law = laws.get(policy)
    runner = FixedRateRunner(Timed(), wrapped, st, ancillary=law() if law else None, clock=clock, sleep=clock.sleep)
    escaped: str | None = None
    try:
        res = runner.run(x, K, t0=0.0, u0=setup.feedforward.input_at(0.0), on_applied=wrapped.on_applied,
                         stop=lambda xx: "diverged" if diverged(xx, setup) else None)
    except Exception as exc:  # noqa: BLE001 - recorded: nothing may escape
        return {"u": np.zeros((0, setup.model.m)), "x": np.zeros((1, 2 * setup.model.n)), "error": np.array([np.inf]),
                "used_mpc": np.zeros(0, dtype=bool), "escaped": f"{type(exc).__name__}: {exc}", "alive": False,
                "events": np.zeros(0, dtype=np.int64), "sup": sup}
    lg = res.log
    missed = np.nonzero(lg.missed[: lg.n])[0]
    run.k_end = int(missed.max()) if missed.size else k_f
    n = setup.model.n
    ref = setup.reference.values
    err = np.full(K + 1, np.inf)
    for j in range(K + 1):
        if np.all(np.isfinite(res.x[j])):
            err[j] = float(np.max(np.abs(ref[min(j, ref.shape[0] - 1)] - setup.model.output(res.x[j, :n]))))
    return {"u": lg.u[: lg.n].copy(), "x": res.x, "error": err, "used_mpc": sup.log.used_mpc[: sup.log.n].copy(),
            "escaped": escaped, "alive": res.stop_reason is None, "events": sup.log.events[: sup.log.n].copy(),
            "sup": sup, "missed_u": lg.u[: lg.n][np.asarray(lg.missed[: lg.n], dtype=bool)].copy()}


def _assess(run: FaultRun, rec: dict[str, Any], setup: Setup, e_ff: FloatArray, mode: str) -> None:
    sc = setup.scenario
    uf = rec["u"]           # the inputs of the ticks that ran
    run.escaped = rec["escaped"]
    run.u = uf
    run.error = rec["error"]
    run.events = rec["events"]
    run.finite = bool(uf.size == 0 or np.all(np.isfinite(uf)))
    run.max_abs_u = float(np.max(np.abs(uf))) if uf.size and run.finite else math.inf
    run.within_u_max = sc.u_max is None or (run.finite and run.max_abs_u <= sc.u_max * (1.0 + 1e-12))
    run.survived = bool(rec["alive"]) and run.escaped is None
    err = rec["error"]
    band = e_ff + sc.tolerance
    start = min(run.k_end + 1 + RECOVERY_TICKS, err.shape[0] - 1)
    run.recovered = run.survived and bool(np.all(err[start:] <= band[start:]))
    # the first tick after the fault from which on the error stays within the band
    bad = np.nonzero(~(err <= band))[0]
    bad = bad[bad > run.k_end]
    run.recovery_tick = (int(bad.max()) + 1 - run.k_end - 1 if bad.size else 0) if run.survived else None
    sup = rec.get("sup")
    if sup is not None:
        _assess_recovery(run, rec, sup)


#: the flags of a tick whose input is a recovery input (R4) and of an MPC tick that used no accepted solve
_RECOVERY_FLAGS = int(TickEvent.FALLBACK | TickEvent.FAULT | TickEvent.PLAN_SHIFTED | TickEvent.REACQUIRED
                      | TickEvent.RECOVERY_LIMITED)
_NOT_SOLVED_FLAGS = int(TickEvent.FALLBACK | TickEvent.FAULT | TickEvent.PLAN_SHIFTED)
_SOLVED = (int(RTIStatus.OK), int(RTIStatus.INACCURATE))


def _assess_recovery(run: FaultRun, rec: dict[str, Any], sup: Any) -> None:
    """The after-fault measures of :class:`FaultRun`: re-acquisition, recovery inputs, unflagged ticks."""
    lg = sup.log
    nrow = lg.n
    ev = lg.events[:nrow]
    rej = (ev & int(TickEvent.rejected_sample())) != 0
    streak = longest = 0
    for k in range(max(run.k_end + 1, 0), nrow):
        streak = streak + 1 if rej[k] else 0
        longest = max(longest, streak)
    run.reacquire_ticks = longest
    bound = sup.recovery.bound
    rows = np.nonzero(ev & _RECOVERY_FLAGS)[0]
    u_rec = [lg.u_applied[rows]] + ([rec["missed_u"]] if rec.get("missed_u") is not None else [])
    U = np.concatenate(u_rec, axis=0) if u_rec else np.zeros((0, bound.shape[0]))
    ratio = np.abs(U) / bound if U.size else np.zeros((0, bound.shape[0]))
    run.recovery_max = float(np.max(ratio)) if ratio.size and np.all(np.isfinite(ratio)) else (
        0.0 if not ratio.size else math.inf)
    run.recovery_within = run.recovery_max <= 1.0 + 1e-12
    used = lg.used_mpc[:nrow]
    st = lg.status[:nrow]
    not_solved = used & ~np.isin(st, _SOLVED)
    run.unflagged = int(np.sum(not_solved & ((ev & _NOT_SOLVED_FLAGS) == 0)))


# ------------------------------------------------------------------------------------------ the table
@dataclass
class CaseSummary:
    """One row of the fault table."""

    example: str
    mode: str
    case: str
    runs: int
    survived: int
    finite: int
    within_u_max: int | None
    recovered: int
    escaped: int
    recovery_p95: float
    #: the longest streak of rejected samples after a fault over the runs; the largest max |u| over the fault-free
    #: run's; runs whose recovery inputs all stayed in the recovery bound; unflagged ticks (summed)
    reacquire_max: int = 0
    peak_ratio_max: float = math.nan
    recovery_within: int = 0
    unflagged: int = 0

    def cells(self) -> list[str]:
        um = "n/a" if self.within_u_max is None else f"{self.within_u_max}/{self.runs}"
        return [self.example, MODE_LABELS[self.mode], self.case, str(self.runs), f"{self.survived}/{self.runs}",
                f"{self.finite}/{self.runs}", um, f"{self.recovered}/{self.runs}", str(self.escaped),
                "-" if not math.isfinite(self.recovery_p95) else f"{self.recovery_p95:.0f}",
                str(self.reacquire_max), "-" if not math.isfinite(self.peak_ratio_max) else f"{self.peak_ratio_max:.2f}",
                f"{self.recovery_within}/{self.runs}", str(self.unflagged)]


def summarize_runs(runs: Sequence[FaultRun]) -> list[CaseSummary]:
    """One :class:`CaseSummary` per (example, mode, case), in the order of first appearance."""
    groups: dict[tuple[str, str, str], list[FaultRun]] = {}
    for r in runs:
        groups.setdefault((r.example, r.mode, r.case), []).append(r)
    out = []
    for (ex, md, case), rs in groups.items():
        rec = [r.recovery_tick for r in rs if r.recovery_tick is not None]
        ratios = [r.peak_ratio for r in rs if math.isfinite(r.peak_ratio)]
        out.append(CaseSummary(ex, md, case, len(rs), sum(r.survived for r in rs), sum(r.finite for r in rs),
                               sum(r.within_u_max for r in rs) if md == "umax" else None,
                               sum(r.recovered for r in rs), sum(r.escaped is not None for r in rs),
                               float(np.percentile(rec, 95)) if rec else math.nan,
                               max(r.reacquire_ticks for r in rs), max(ratios) if ratios else math.nan,
                               sum(r.recovery_within for r in rs), sum(r.unflagged for r in rs)))
    return out


HEADER = ["example", "configuration", "case", "runs", "survived", "finite", "within u_max", "recovered", "escaped",
          "recovery p95 [ticks]", "rejected after [ticks]", "max abs(u) / fault-free", "recovery inputs in bound",
          "unflagged"]


def format_table(rows: Sequence[CaseSummary]) -> str:
    """The fault table in markdown."""
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "|".join("---" for _ in HEADER) + "|"]
    lines += ["| " + " | ".join(r.cells()) + " |" for r in rows]
    tot = len(rows) and sum(r.runs for r in rows)
    rec = sum(r.recovered for r in rows)
    lines.append("")
    lines.append(f"{tot} runs: {sum(r.survived for r in rows)} survived, {sum(r.finite for r in rows)} with finite "
                 f"inputs, {rec} recovered ({100.0 * rec / max(tot, 1):.1f} %), "
                 f"{sum(r.escaped for r in rows)} exceptions escaped; "
                 f"{sum(r.recovery_within for r in rows)} with every recovery input inside the recovery bound, "
                 f"{sum(r.unflagged for r in rows)} unflagged ticks; at most {max((r.reacquire_max for r in rows), default=0)} "
                 "samples rejected in a row after a fault.")
    return "\n".join(lines)


def fault_table(runs: int = 20, *, examples: Sequence[str] = EXAMPLES, modes: Sequence[str] = MODES,
                cases: Sequence[str] = CASES, seed: int = 0,
                progress: Callable[[int, int], None] | None = None) -> tuple[list[FaultRun], list[CaseSummary]]:
    """Run every (example, mode, case) ``runs`` times (seeds ``seed .. seed + runs - 1``); the runs and the table rows."""
    out: list[FaultRun] = []
    total = len(examples) * len(modes) * len(cases) * runs
    for ex in examples:
        for md in modes:
            for case in cases:
                for s in range(seed, seed + runs):
                    out.append(run_fault(ex, md, case, s))
                    if progress is not None:
                        progress(len(out), total)
    return out, summarize_runs(out)


def write_table(path: str, table: str, *, command: str) -> None:
    """Put ``table`` (and the command that made it) into the ``fault-table`` block of the markdown file ``path``.

    The block is ``<!-- BEGIN fault-table -->`` ... ``<!-- END fault-table -->``; a file without it
    gets it appended (a new file holds only the block).
    """
    from pathlib import Path

    from .reproduce import update_markdown_blocks

    p = Path(path)
    body = f"Made by `{command}`:\n\n{table}"
    if not p.exists():
        p.write_text("")
    text = p.read_text()
    if "<!-- BEGIN fault-table -->" not in text:
        p.write_text(text + ("\n" if text and not text.endswith("\n") else "")
                     + "<!-- BEGIN fault-table -->\n\n<!-- END fault-table -->\n")
    update_markdown_blocks(p, {"fault-table": body})
