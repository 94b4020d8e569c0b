"""Algorithm 1: apply the feed-forward, switch the MPC on while the output error exceeds a tolerance.

Per tick ``k`` with the measured state ``x_k``:

1. ``e = y_d(t_k) - y(x_k)``; the MPC is active while ``|e|_inf > tolerance`` (step ii/e; the
   paper writes ``e > tolerance``, paper-errata 7 uses the absolute value).
2. Active: run one RTI tick of P2/P3 (re-initialised from the feed-forward when it switches
   on) and apply the policy ``pi = k_m u + k_a u_aux`` (eq. 52), which **replaces** ``u_ff``
   (A6). For P3, ``u_aux = u_ida(x_k; alpha_1, c_1) - u_1`` (the ``c_aux`` constraint at the
   measured state), so ``pi = (k_m - k_a) u_1 + k_a u_ida`` (A8). For P2, ``pi = u_1``.
3. Inactive: apply ``u_ff(t_k)`` (step iii).

The input is held over the period (``u_k`` on ``[t_k, t_{k+1})``), as the default transcription
(``input_hold="zoh"``, T1) predicts it. With ``input_hold="foh"`` (P1 and the MPC alike) the plant
must ramp from :meth:`Supervisor.step`'s value to :attr:`Supervisor.u_end` (``Plant.step(u, h,
u_end=sup.u_end)``): the plan's input at the next node (``u_ff(t_{k+1})`` with the MPC off).

The tube width is a controller state: at activation ``c = max(H_d(x), c_min)`` (the state starts
in the closed tube), then it is propagated along the measured trajectory with the applied
``alpha`` by backward Euler (paper-errata 7, 4.4). With the sampled tube (P3 ``tube="sampled"``,
docs/decisions.md F3) nothing is propagated: every MPC tick logs the measured width about the
target, ``c = r_0^2`` with ``r_0 = max(sqrt(W(x - x*)), sqrt(max(H_d, 0)))``, ``alpha = 0`` (the law
is applied without its tube action) and, as ``c_plan``, the square of the width the plan promises
for the next tick (:meth:`Transcription.planned_widths`). The disturbance estimate, when an observer is
given, is updated every tick with the input actually applied (paper-errata 5.1).

A controller you can leave running (docs/robustness.md, R1-R6)
---------------------------------------------------------------
* **Time (R2).** The supervisor keeps its own tick count. A timestamp within ``time_jitter h`` of
  the next tick is that tick; otherwise it is snapped to the nearest
  grid point (``TIME_OFF_GRID`` when it is more than ``time_tol h`` off); one past the reference's
  end is never adopted (``TIME_PAST_END``); one that is not the next
  tick (behind, repeated, non-finite, or more than ``1 + max_time_skip`` ticks ahead) is not
  trusted: the tick is served as the next one (``TIME_REJECTED``). ``time_confirm`` consecutive
  timestamps that agree with each other (one tick apart) but not with the count make the
  supervisor adopt the caller's clock (``TIME_RESYNC``; a backward move restarts the MPC).
* **Measurements (R1).** Every sample passes the :mod:`~rti_tube.control.gate`: a non-finite,
  implausible (outside the envelope), inconsistent or stale sample is replaced by the model's
  prediction, and the observer is not updated from it; the sensor is re-acquired from its own
  history (``REACQUIRED``).
* **Iterates (R3).** ``alpha`` read from a plan is clamped to ``alpha_min`` when it is below it by
  more than the QP's tolerance; the width is the supervisor's own state, kept in ``[0, c_cap]`` by
  an update that never raises (:func:`tube_width_step`).
* **Fallback (R4).** The input of a tick whose MPC result cannot be used (an exception inside the
  tick, a non-finite policy, ``max_failures`` consecutive failed QPs, and, through
  :meth:`Supervisor.fallback_law`, a missed deadline) is by default the *shifted plan's* input
  while the plan lasts, then the *ancillary law alone* -- but the law only where it is stable
  under the zero-order hold at ``h`` (decided at construction from the linearization,
  :attr:`Supervisor.ancillary_radius`); :attr:`Supervisor.fallback_kind` says which.
* **Recovery inputs (R4).** Every input that does not come from an accepted solve (the fallback,
  the shifted plan of a failed QP, ``PLAN_SHIFTED``, and the ticks after a re-acquisition) stays within the recovery bound of :mod:`~rti_tube.control.recovery`.
* **Actuator (R5).** The returned input is saturated to ``u_max`` (the settings' or the
  problem's, the smaller); ``SATURATED`` marks the ticks where it bites.
* **Settings (R7).** :attr:`Supervisor.settings` is read-only; :meth:`Supervisor.reconfigure`
  validates a change as the constructor does.
* **Transactions (R6).** :meth:`Supervisor.step` either completes, or restores its state (tube
  width, rate, observer, gate, activation) and returns the fallback (``FAULT``); the controller
  is then re-initialized at the next MPC tick. Only a :class:`~rti_tube.errors.UsageError` (a
  state of the wrong length, a non-numeric argument) leaves it.

Every tick's :class:`TickEvent` flags are in ``log.events``.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from .._typing import ArrayLike, FloatArray
from .._validate import boolean, integer, is_real, one_of, optional_real, real
from ..ancillary.observer import DisturbanceObserver
from ..errors import ModelError, SettingsError, UsageError
from ..qp import kernels as K
from .fastlaw import TickLaw, midpoint_into
from .feedforward import Feedforward
from .gate import GateSettings, GateStatus, MeasurementGate, all_finite, default_gate_bounds, default_substeps
from .recovery import RecoveryLimiter, RecoverySettings
from .rti import RTIController, RTIStatus
from .switching import TubeSwitch

__all__ = ["SupervisorSettings", "Supervisor", "SupervisorLog", "TickEvent", "tube_width_step", "FALLBACKS"]

_LOG = logging.getLogger("rti_tube")

#: The fallback choices of :class:`SupervisorSettings`.
FALLBACKS = ("auto", "plan", "ancillary")

#: Inputs of the shifted plan kept per MPC tick for the ``"plan"`` fallback.
PLAN_KEEP = 16

#: A plan's ``alpha`` below ``alpha_min`` by more than this fraction (the QP's own tolerance is far
#: smaller) is clamped to ``alpha_min`` (R3); within it, it is used as planned (``alpha > 0`` and
#: ``alpha c <= k_v`` still hold, which is all the law and the width update need).
ALPHA_TOL = 1e-2


class TickEvent(enum.IntFlag):
    """What happened at a tick besides Algorithm 1 itself (``log.events``; ``TickEvent(code)`` decodes)."""

    NONE = 0
    #: the sample was not finite / outside the envelope / inconsistent: the prediction was used (R1)
    SAMPLE_NONFINITE = 1
    SAMPLE_OUTSIDE_ENVELOPE = 2
    SAMPLE_INCONSISTENT = 4
    #: more than ``gate.max_rejections`` consecutive samples rejected (R1)
    SENSOR_LOST = 8
    #: the timestamp was more than ``time_tol h`` off the grid (snapped) (R2)
    TIME_OFF_GRID = 16
    #: the timestamp skipped up to ``max_time_skip`` ticks (accepted) (R2)
    TIME_SKIPPED = 32
    #: the timestamp was not trusted: the tick was served as the next one (R2)
    TIME_REJECTED = 64
    #: the supervisor adopted the caller's clock (R2)
    TIME_RESYNC = 128
    #: the input was clipped to ``u_max`` (R5)
    SATURATED = 256
    #: the fallback input was applied (R4)
    FALLBACK = 512
    #: an exception inside the tick was caught; the state was restored (R6)
    FAULT = 1024
    #: the plan's ``alpha`` was below ``alpha_min`` (beyond :data:`ALPHA_TOL`) or NaN and was clamped (R3)
    ITERATE_CLAMPED = 2048
    #: an MPC tick applied the shifted previous plan: its QP failed or did not run (RTI status FAILED,
    #: BAD_STATE or BAD_TIME); the input was held to the recovery bound (R4)
    PLAN_SHIFTED = 4096
    #: the gate re-acquired the sensor after a rejection streak, the used state jumping beyond one period's
    #: threshold of the prediction; the next inputs are held to the recovery bound (R1, R4)
    REACQUIRED = 8192
    #: the sample disagreed with the model's prediction but agreed with the sensor's own history (a smooth
    #: model error, not a sensor fault): used (R1)
    MODEL_MISMATCH = 16384
    #: the recovery bound or the blend after a re-acquisition changed the input (R4)
    RECOVERY_LIMITED = 32768
    #: the timestamp (or the supervisor's own count) was past the reference's last sample: served as the last tick (R2)
    TIME_PAST_END = 65536
    #: the sample was identical to the previous one while the model predicts motion (a stale sensor) (R1)
    SAMPLE_STALE = 131072
    #: the error was inside the tolerance but the feed-forward alone could leave the output limits within the
    #: look-ahead of :class:`~rti_tube.control.switching.TubeSwitch`: the MPC was kept on (D3)
    LIMITS_AT_RISK = 1 << 20
    #: the error was inside the tolerance but the feed-forward's own prediction leaves the tolerance band within
    #: the switch's look-ahead: the MPC was kept on instead of chattering off and on (D3)
    DRIFT_PREDICTED = 1 << 21

    @classmethod
    def rejected_sample(cls) -> TickEvent:
        """The flags of a rejected sample."""
        return cls.SAMPLE_NONFINITE | cls.SAMPLE_OUTSIDE_ENVELOPE | cls.SAMPLE_INCONSISTENT | cls.SAMPLE_STALE


#: the time events of R2 and the fault flags, as plain ints (TickEvent's ``|`` costs a call per tick)
_TIME_EVENTS = int(TickEvent.TIME_OFF_GRID | TickEvent.TIME_SKIPPED | TickEvent.TIME_REJECTED | TickEvent.TIME_RESYNC)
_FAULT_FALLBACK = int(TickEvent.FAULT | TickEvent.FALLBACK)
_REACQUIRED = int(TickEvent.REACQUIRED)
_MODEL_MISMATCH = int(TickEvent.MODEL_MISMATCH)
_PLAN_SHIFTED = int(TickEvent.PLAN_SHIFTED)
_RECOVERY_LIMITED = int(TickEvent.RECOVERY_LIMITED)
_PAST_END = int(TickEvent.TIME_PAST_END)
#: the RTI statuses of an accepted solve (its policy is applied as computed)
_SOLVED = (RTIStatus.OK, RTIStatus.INACCURATE)

_GATE_EVENT = {GateStatus.ACCEPTED: 0, GateStatus.NONFINITE: int(TickEvent.SAMPLE_NONFINITE),
               GateStatus.OUTSIDE_ENVELOPE: int(TickEvent.SAMPLE_OUTSIDE_ENVELOPE),
               GateStatus.INCONSISTENT: int(TickEvent.SAMPLE_INCONSISTENT), GateStatus.STALE: int(TickEvent.SAMPLE_STALE)}


def tube_width_step(c: float, h: float, drive: float, alpha: float, w2: float, c_cap: float = math.inf) -> float:
    """One backward-Euler step of the tube width that never raises (paper-errata 4.4; R3).

    ``min((c + h drive) / (1 + h alpha w2), c_cap)`` with ``c, drive, alpha, w2`` clamped to
    ``>= 0`` first (a NaN counts as 0); a non-finite result keeps ``min(c, c_cap)``. The
    validating form, for offline use, is :func:`~rti_tube.ancillary.tube.backward_euler_width`.
    """
    c0 = c if c > 0.0 else 0.0
    dr = drive if drive > 0.0 else 0.0
    al = alpha if alpha > 0.0 else 0.0
    ww = w2 if w2 > 0.0 else 0.0
    hh = h if h > 0.0 else 0.0
    out = (c0 + hh * dr) / (1.0 + hh * al * ww)
    if not math.isfinite(out):
        out = c0 if math.isfinite(c0) else 0.0
    return out if out <= c_cap else c_cap


@dataclass(frozen=True, slots=True, kw_only=True)
class SupervisorSettings:
    """Settings of Algorithm 1 and of its safety layer (module docstring, docs/robustness.md).

    Attributes
    ----------
    tolerance : float
        Output error that switches the MPC on [m or rad] (> 0).
    k_m, k_a : float
        Policy gains of eq. (52) (``|k| <= 1e6``).
    c_min : float
        Lower bound of the tube width at activation [J].
    mpc_always : bool
        Keep the MPC on at every tick (for comparisons; not Algorithm 1).
    shadow : bool
        Keep the RTI running (not applied) while the MPC is off, so that switching it on costs
        a warm-started tick instead of a cold start (the applied input is Algorithm 1's either
        way; the compute is spent every tick).
    u_max : float, optional
        Actuator limit ``|u_i| <= u_max`` of the returned input [N or N m] (R5). With a problem
        that has its own ``u_max`` the smaller applies; ``None``: the problem's, if any.
    gate : GateSettings
        The measurement gate (R1): envelope, consistency threshold, rejections before the
        sensor counts as lost.
    fallback : {"auto", "plan", "ancillary"}
        The safe input (R4): ``"ancillary"``, the IDA-PBC law alone (refused at construction
        where it is not stable under the zero-order hold); ``"plan"``, the shifted plan's input
        while it lasts, then ``u_ff``; ``"auto"``: the plan while it lasts, then the ancillary law
        where it is ZOH-stable (``u_ff`` where it is not).
    max_failures : int
        Consecutive failed QPs after which the fallback replaces the policy computed from the
        shifted plan (>= 1).
    time_tol : float
        Offset from the grid, in periods, above which a timestamp is flagged ``TIME_OFF_GRID``
        (it is snapped to the nearest grid point either way), in ``[0, 0.5]``.
    max_time_skip : int
        Ticks a timestamp may skip and still be trusted at once (0: only the next tick is).
    time_confirm : int
        Consecutive untrusted timestamps, one tick apart, after which the caller's clock is
        adopted (>= 1).
    time_jitter : float
        Clock jitter tolerated, in periods, in ``[0, 1)``: a timestamp less than ``time_jitter h``
        from the next tick's time is that tick (never a skip, never a re-sync, never a cold
        restart), whichever grid point it is nearest to (R2).
    recovery : RecoverySettings
        The bound of every input that does not come from an accepted solve, and the blend after a
        re-acquisition of the sensor (R4, :mod:`rti_tube.control.recovery`).
    """

    tolerance: float
    k_m: float = 1.0
    k_a: float = 1.0
    c_min: float = 0.0
    mpc_always: bool = False
    shadow: bool = False
    u_max: float | None = None
    gate: GateSettings = field(default_factory=GateSettings)
    fallback: Literal["auto", "plan", "ancillary"] = "auto"
    max_failures: int = 3
    time_tol: float = 0.01
    max_time_skip: int = 0
    time_confirm: int = 2
    time_jitter: float = 0.75
    recovery: RecoverySettings = field(default_factory=RecoverySettings)

    def __post_init__(self) -> None:
        real(self.tolerance, "tolerance", lo=0.0, lo_open=True)
        real(self.k_m, "k_m", lo=-1e6, hi=1e6)
        real(self.k_a, "k_a", lo=-1e6, hi=1e6)
        real(self.c_min, "c_min", lo=0.0, hi=1e12, unit="J")
        boolean(self.mpc_always, "mpc_always")
        boolean(self.shadow, "shadow")
        optional_real(self.u_max, "u_max", lo=0.0, lo_open=True)
        if not isinstance(self.gate, GateSettings):
            raise SettingsError(f"`gate` must be a GateSettings, got {type(self.gate).__name__}.")
        one_of(self.fallback, "fallback", FALLBACKS)
        integer(self.max_failures, "max_failures", lo=1, hi=10**6)
        real(self.time_tol, "time_tol", lo=0.0, hi=0.5)
        integer(self.max_time_skip, "max_time_skip", lo=0, hi=10**6)
        integer(self.time_confirm, "time_confirm", lo=1, hi=10**6)
        real(self.time_jitter, "time_jitter", lo=0.0, hi=1.0, hi_open=True)
        if not isinstance(self.recovery, RecoverySettings):
            raise SettingsError(f"`recovery` must be a RecoverySettings, got {type(self.recovery).__name__}.")


class SupervisorLog:
    """Per-tick records (preallocated, doubled when full; ``n`` valid rows).

    ``x`` is the state the tick used (the sample, or the prediction that replaced it);
    ``events`` the :class:`TickEvent` flags; ``gate_ratio`` the gate's innovation ratio (> 1
    rejects); ``k`` the tick served; ``u_plan[i, j]`` the shifted plan's applied input ``j``
    ticks after tick ``i`` (``plan_len[i]`` valid), for the ``"plan"`` fallback.
    """

    NAMES = ("t", "e", "used_mpc", "u_applied", "u_ff", "u_mpc", "u_aux", "alpha", "c", "c_plan", "dtil", "status",
             "events", "x", "gate_ratio", "k")

    # the records, set by _alloc (annotations for type checkers, as TickLog does)
    t: FloatArray
    e: FloatArray
    used_mpc: npt.NDArray[np.bool_]
    u_applied: FloatArray
    u_ff: FloatArray
    u_mpc: FloatArray
    u_aux: FloatArray
    alpha: FloatArray
    c: FloatArray
    c_plan: FloatArray
    dtil: FloatArray
    status: npt.NDArray[np.int64]
    events: npt.NDArray[np.int64]
    x: FloatArray
    gate_ratio: FloatArray
    k: npt.NDArray[np.int64]
    u_plan: FloatArray
    plan_len: npt.NDArray[np.int64]
    capacity: int

    def __init__(self, capacity: int, m: int, n: int) -> None:
        self.n = 0
        self._m, self._nq = m, n
        self._alloc(max(int(capacity), 1))

    def _alloc(self, cap: int) -> None:
        m, n = self._m, self._nq
        new = {
            "t": np.zeros(cap), "e": np.zeros(cap), "used_mpc": np.zeros(cap, dtype=bool),
            "u_applied": np.zeros((cap, m)), "u_ff": np.zeros((cap, m)), "u_mpc": np.full((cap, m), np.nan),
            "u_aux": np.full((cap, m), np.nan), "alpha": np.full(cap, np.nan), "c": np.full(cap, np.nan),
            "c_plan": np.full(cap, np.nan), "dtil": np.zeros((cap, n)),
            "status": np.full(cap, int(RTIStatus.NO_QP), dtype=np.int64),   # RTIStatus codes
            "events": np.zeros(cap, dtype=np.int64), "x": np.full((cap, 2 * n), np.nan),
            "gate_ratio": np.zeros(cap), "k": np.zeros(cap, dtype=np.int64),
            "u_plan": np.full((cap, PLAN_KEEP, m), np.nan), "plan_len": np.zeros(cap, dtype=np.int64),
        }
        k = self.n
        for name, arr in new.items():
            old = getattr(self, name, None)
            if old is not None and k:
                arr[:k] = old[:k]
            setattr(self, name, arr)
        self.capacity = cap

    def next_row(self) -> int:
        """Index of the row the next tick writes (grows the arrays when full)."""
        if self.n >= self.capacity:
            self._alloc(2 * self.capacity)
        return self.n

    def clear_row(self, i: int) -> None:
        """Reset row ``i`` to its empty values (before a tick writes it)."""
        self.u_mpc[i] = np.nan
        self.u_aux[i] = np.nan
        self.alpha[i] = np.nan
        self.c[i] = np.nan
        self.c_plan[i] = np.nan
        self.status[i] = int(RTIStatus.NO_QP)
        self.events[i] = 0
        self.gate_ratio[i] = 0.0
        self.plan_len[i] = 0

    def view(self) -> dict[str, FloatArray]:
        """The valid part of every record, by name (copies)."""
        k = self.n
        return {name: getattr(self, name)[:k].copy() for name in self.NAMES}


class Supervisor:
    """Algorithm 1 around an :class:`RTIController` (or feed-forward only when ``controller`` is None).

    Parameters
    ----------
    feedforward : Feedforward
        ``u_ff`` on the grid (P1).
    controller : RTIController, optional
        P2 or P3 real-time iteration; ``None`` applies the feed-forward only.
    settings : SupervisorSettings
    observer : DisturbanceObserver, optional
        Updated every tick from accepted samples; its estimate feeds the ancillary law.
    capacity : int
        Ticks the log holds before it grows.

    Attributes
    ----------
    ancillary_radius : float
        Spectral radius of the IDA-PBC law alone under the zero-order hold at ``h``, at the
        targets of the first, middle and last reference samples (the largest; ``inf`` without
        a design or when the linearization fails).
    fallback_kind : {"plan_then_ancillary", "plan", "ancillary"}
        The fallback in use (R4), decided at construction from ``settings.fallback`` and
        :attr:`ancillary_radius` (``"auto"``: the shifted plan while it lasts, then the ancillary
        law where it is ZOH-stable; only the plan where it is not).
    faults, saturations, fallbacks, time_faults : int
        Counters of the ticks with ``FAULT``, ``SATURATED``, ``FALLBACK`` and a time event.
    last_fault : str or None
        The last exception caught inside :meth:`step`.
    """

    def __init__(self, feedforward: Feedforward, controller: RTIController | None, settings: SupervisorSettings, *,
                 observer: DisturbanceObserver | None = None, capacity: int = 4096,
                 switch: TubeSwitch | None = None) -> None:
        self.ff = feedforward
        self.ctrl = controller
        self.observer = observer
        if switch is not None and not isinstance(switch, TubeSwitch):
            raise SettingsError(f"`switch` must be a TubeSwitch or None, got {type(switch).__name__}.")
        #: Algorithm 1's tube criterion (docs/decisions.md D3): the MPC stays on while the feed-forward alone
        #: could leave the output limits within its look-ahead, whatever the error
        self.switch = switch
        if not isinstance(feedforward, Feedforward):
            raise SettingsError(f"`feedforward` must be a Feedforward (solve_feedforward), got {type(feedforward).__name__}.")
        if not isinstance(settings, SupervisorSettings):
            raise SettingsError(f"`settings` must be a SupervisorSettings, got {type(settings).__name__}.")
        self.hold = str(getattr(feedforward, "hold", "zoh"))
        if observer is not None and not isinstance(observer, DisturbanceObserver):
            raise SettingsError(f"`observer` must be a DisturbanceObserver or None, got {type(observer).__name__}.")
        capacity = integer(capacity, "capacity", lo=1, hi=10**8)
        self.design = None
        prob = None
        if controller is not None:
            if not isinstance(controller, RTIController):
                raise SettingsError(f"`controller` must be an RTIController or None, got {type(controller).__name__}.")
            if abs(controller.h - feedforward.h) > 1e-12 * controller.h:
                raise SettingsError(f"the controller step {controller.h} differs from the feed-forward step {feedforward.h}.")
            ref = controller.tr.reference
            if ref.K != feedforward.t.shape[0] or abs(ref.t0 - float(feedforward.t[0])) > 1e-9 * max(1.0, ref.h):
                raise SettingsError(f"the controller's reference ({ref.K} samples from t = {ref.t0:g} s) and the "
                                    f"feed-forward's ({feedforward.t.shape[0]} samples from t = {feedforward.t[0]:g} s) "
                                    "differ: build both from the same Reference.")
            if controller.tr.hold != self.hold:
                raise SettingsError(f"the controller models the input with input_hold={controller.tr.hold!r}, the "
                                    f"feed-forward with {self.hold!r}: the plant can apply only one.")
            self.design = controller.tr.design
            prob = controller.tr.problem
        self.model = feedforward.model
        m = feedforward.u.shape[1]
        n = feedforward.x.shape[1] // 2
        self._n, self._m = n, m
        self.log = SupervisorLog(capacity, m, n)
        self._u = np.zeros(m)
        self._u_end = np.zeros(m)
        self._u_end_view = self._u_end.view()
        self._u_end_view.setflags(write=False)
        self._u_end_prev = np.zeros(m)
        self._u_end_prev_saved = np.zeros(m)
        self._u_obs = np.zeros(m)
        self._active = False
        self._c = 0.0
        self._alpha = 0.0
        self._u1 = np.zeros(m)
        self._x_prev: FloatArray | None = None
        self._xg = np.zeros(2 * n)          # the state used at this tick (gated)
        self._u_prev = np.zeros(m)
        self._dtil = np.zeros(n)
        self._shadow_warm = False
        self._ref = feedforward.y_ref
        self._c_cap = np.inf
        self._a_low = 0.0
        #: the sampled tube (F3): no tube state to propagate, the width is measured every tick
        self._sampled = controller is not None and controller.tr.tube_mode == "sampled"
        self._prob = prob
        if controller is not None and self.design is not None:
            kv = float(np.min(np.linalg.eigvalsh(self.design.k_v_matrix())))
            a_low = prob.fixed_alpha if prob.fixed_alpha is not None else prob.alpha_min  # type: ignore[union-attr]
            # the sampled tube (F3) has no alpha: its law and the fallback run without the tube action
            self._a_low = 0.0 if self._sampled else float(a_low)
            self._c_cap = (kv - prob.kv_margin) / a_low if not self._sampled else np.inf  # type: ignore[union-attr]
            if prob.c_max is not None:  # type: ignore[union-attr]
                self._c_cap = min(self._c_cap, prob.c_max)  # type: ignore[union-attr]
        #: the law, energy, width and error evaluations of a tick, allocation-free (fused kernels)
        self._law = TickLaw(self.model, self.design, controller.tr if controller is not None else None)
        # the fallback (R4): the ancillary law alone only where the zero-order hold keeps it stable
        self.ancillary_radius = self._ancillary_radius()
        # the settings-dependent parts (the actuator limit R5, the gate R1, the fallback R4, the recovery
        # bound), validated as reconfigure() validates them
        self.u_max: float | None = None
        self.fallback_kind: str = "plan"
        self.gate: MeasurementGate
        self.recovery: RecoveryLimiter
        self._settings = settings
        self._adopt(settings, initial=True)
        # the plan inputs kept per tick (R4, "plan")
        self._plan_idx_u = np.zeros(0, dtype=np.int64)
        self._plan_idx_aux = np.zeros(0, dtype=np.int64)
        self._no_idx = np.zeros(0, dtype=np.int64)
        if controller is not None:
            L = min(PLAN_KEEP, controller.tr.N)
            self._plan_idx_u = np.ascontiguousarray(controller.tr.var.index("u")[:L].ravel(), dtype=np.int64)
            if controller.tr.kind == "P3":
                self._plan_idx_aux = np.ascontiguousarray(controller.tr.var.index("u_aux")[:L].ravel(), dtype=np.int64)
        # time bookkeeping (R2)
        self._k_last: int | None = None      # tick served last
        self._k_state = 0                    # tick of the last state update (gate, observer, width)
        self._k_reset = 0
        self._t_cand = 0
        self._t_streak = 0
        self._restart = False                # cold restart of the MPC at its next tick
        self._fail_streak = 0
        self._obs_ok = False                 # the observer's last update came from an accepted sample
        self._dhat_saved = np.zeros(n)
        self._dtil_saved = np.zeros(n)
        self._u_prev_saved = np.zeros(m)
        self._u1_saved = np.zeros(m)
        self._xprev_saved = np.zeros(2 * n)
        self._ulim = np.zeros(m)
        self.faults = 0
        self.saturations = 0
        self.fallbacks = 0
        self.time_faults = 0
        self.last_fault: str | None = None
        self._reset_done = False
        # the two phases of a tick (prepare_next): a shadow tick deferred until after the input
        self._two_phase = False
        self._defer = False
        self._pending_shadow = False
        self._pending_warm = False
        self._pending_x = np.zeros(2 * n)
        self._pending_t = 0.0
        #: shadow ticks run after the input (in :meth:`prepare_next`) instead of before it
        self.deferred_shadows = 0
        self._pending_row = -1             # an MPC tick whose plan bookkeeping runs after the input
        self._pending_row_t = 0.0

    # --------------------------------------------------------------- settings
    @property
    def settings(self) -> SupervisorSettings:
        """The settings in force (read-only: :meth:`reconfigure` changes them, validated as the constructor does)."""
        return self._settings

    @settings.setter
    def settings(self, value: object) -> None:
        raise UsageError("Supervisor.settings cannot be replaced: use sup.reconfigure(new_settings) or "
                         "sup.reconfigure(field=value, ...), which validates the change as the constructor does.")

    def reconfigure(self, settings: SupervisorSettings | None = None, /, **changes: object) -> SupervisorSettings:
        """Replace the settings, validated as the constructor validates them; in force from the next :meth:`step`.

        ``settings`` replaces them whole, ``changes`` replace fields (``dataclasses.replace``,
        whose ``__post_init__`` checks each field); both at once apply the changes to
        ``settings``. Everything the constructor checks is checked again: the policy gains against
        the controller's prediction, the ancillary fallback against the ZOH stability of the law,
        the gate's envelope and bounds. What depends on the settings is rebuilt: the actuator limit
        (``u_max``), the fallback kind, the recovery bound and, when ``gate`` changed, the
        measurement gate (it starts from the last state used, without a history). Turning
        ``shadow`` off leaves the controller cold (its next MPC tick re-initializes it). Not for
        use while another thread runs :meth:`step`.

        Returns
        -------
        SupervisorSettings
            The settings now in force.

        Raises
        ------
        SettingsError
            The new settings are refused (nothing changes).
        """
        import dataclasses

        base = self._settings if settings is None else settings
        if not isinstance(base, SupervisorSettings):
            raise SettingsError(f"`settings` must be a SupervisorSettings, got {type(base).__name__}.")
        if changes:
            try:
                base = dataclasses.replace(base, **changes)  # type: ignore[arg-type]
            except TypeError as exc:
                raise SettingsError(f"reconfigure: {exc}") from None
        self._adopt(base, initial=False)
        return self._settings

    def _adopt(self, settings: SupervisorSettings, *, initial: bool) -> None:
        """Validate ``settings`` against this supervisor and put them in force (the constructor and reconfigure)."""
        if not isinstance(settings, SupervisorSettings):
            raise SettingsError(f"`settings` must be a SupervisorSettings, got {type(settings).__name__}.")
        prob = self._prob
        ff = self.ff
        if self.ctrl is not None and self.design is not None:
            # the policy prediction and the applied-input limit both model pi = k_m u + k_a u_aux
            uses_gains = prob.prediction == "policy" or prob.u_max is not None  # type: ignore[union-attr]
            if uses_gains and (prob.k_m, prob.k_a) != (settings.k_m, settings.k_a):  # type: ignore[union-attr]
                raise SettingsError(f"the controller predicts with (k_m, k_a) = ({prob.k_m}, {prob.k_a}) "  # type: ignore[union-attr]
                                    f"but the supervisor applies ({settings.k_m}, {settings.k_a}).")
        stable = self.ancillary_radius < 1.0
        if settings.fallback == "ancillary" and not stable:
            raise SettingsError(f"`fallback` 'ancillary': the IDA-PBC law alone is not stable under the zero-order hold "
                                f"at h = {ff.h:g} s (spectral radius {self.ancillary_radius:.4g}); "
                                "use 'plan' or 'auto'.")
        # the actuator limit (R5)
        limits = [v for v in (settings.u_max, getattr(prob, "u_max", None)) if v is not None]
        u_max = float(min(limits)) if limits else None
        gate = None
        if initial or settings.gate != self._settings.gate:
            # the measurement gate (R1), its default bounds from the nominal motion of P1
            accel, noise = default_gate_bounds(ff.x, ff.h)
            sub = settings.gate.substeps or default_substeps(self.model, ff.x[0], ff.u[0], ff.h)
            gate = MeasurementGate(self.model, settings.gate, ff.h, accel_bound=accel, noise=noise, substeps=sub,
                                   x_nominal=ff.x, u_nominal=ff.u)
        recovery = RecoveryLimiter(settings.recovery, ff.u, u_max)
        # everything validated: put it in force
        if gate is not None:
            if not initial:
                gate.reset(np.asarray(self.gate.last))
                gate.save()
            self.gate = gate
        self.recovery = recovery
        self.recovery.save()
        self.u_max = u_max
        self.fallback_kind = {"ancillary": "ancillary", "plan": "plan",
                              "auto": "plan_then_ancillary" if stable else "plan"}[settings.fallback]
        if not initial and self._settings.shadow and not settings.shadow:
            self._shadow_warm = False
            self._pending_shadow = False
        self._settings = settings

    def _ancillary_radius(self) -> float:
        """ZOH spectral radius of ``u = u_ida`` alone (no tube action) at h, worst over three reference samples."""
        if self.design is None:
            return math.inf
        from ..ancillary.conditions import linearize_closed_loop, zoh_spectral_radius

        ref = self._ref
        worst = 0.0
        try:
            for j in sorted({0, ref.shape[0] // 2, ref.shape[0] - 1}):
                _, A_ol, B, Kl = linearize_closed_loop(self.design, self.model, r=ref[j], k_a=1.0)
                rho = zoh_spectral_radius(A_ol, B, Kl, self.ff.h)
                worst = max(worst, rho) if math.isfinite(rho) else math.inf
        except Exception:  # noqa: BLE001 - a design that cannot be linearized is not trusted as a fallback
            return math.inf
        return worst

    def __setstate__(self, state: dict[str, object]) -> None:
        """Unpickling (and ``copy.deepcopy``): the read-only view of :attr:`u_end` is a view again.

        A pickled supervisor (configured, reset, primed or mid-loop) runs the same closed loop as the
        original from the point where it was pickled, bit for bit, in another process too (its
        controller's QP solver is set up again from the data it holds, in both: ``OSQPBackend``).
        """
        self.__dict__.update(state)
        self._u_end_view = self._u_end.view()
        self._u_end_view.setflags(write=False)

    # --------------------------------------------------------------- API
    def reset(self, x0: ArrayLike, t0: float = 0.0) -> None:
        """Forget the past; the observer (if any) starts with ``dtil = 0``; ``x0`` seeds the gate.

        ``t0`` [s] is the time a first timestamp that is not finite stands for; the first
        :meth:`step` after a reset otherwise sets the time base from its own ``t``.
        """
        x = self.model.check_state(x0, "x0")
        t0v = real(t0, "t0", error=ModelError)
        self._reset_done = True
        self._active = False
        self._shadow_warm = False
        self._x_prev = None
        self.log.n = 0
        self._k_last = None
        self._k_reset = max(self.ff.index(t0v), 0)
        self._k_state = self._k_reset
        self._t_streak = 0
        self._restart = False
        self._fail_streak = 0
        self._obs_ok = False
        self._u_prev[:] = self.ff.input_at(t0v)
        self.gate.reset(x)
        self.recovery.reset()
        np.copyto(self._xg, x)
        if self.observer is not None:
            self._dtil[:] = self.observer.reset(x)
            self._obs_ok = True
        else:
            self._dtil[:] = 0.0

    @property
    def active(self) -> bool:
        """Whether the MPC produced the last input."""
        return self._active

    @property
    def sensor_lost(self) -> bool:
        """Whether the gate rejected more than ``gate.max_rejections`` consecutive samples (R1)."""
        return self.gate.lost

    def y_ref(self, t: float) -> FloatArray:
        k = min(max(self.ff.index(t), 0), self._ref.shape[0] - 1)
        return self._ref[k]

    def input_applied(self, u: ArrayLike) -> None:
        """Tell the supervisor the input the actuator really held over the last period.

        For a loop that applies something else than :meth:`step` returned (a missed deadline's
        fallback, an inner loop): the observer and the gate's prediction then use it. A
        non-finite or wrongly sized ``u`` is ignored.
        """
        uv = np.asarray(u, dtype=np.float64).reshape(-1)
        if uv.shape == (self._m,) and all_finite(uv):
            np.copyto(self._u_prev, uv)
            np.copyto(self._u_end_prev, uv)   # held (or its mean over the period)

    def step(self, x: ArrayLike, t: float, *, u_applied_prev: ArrayLike | None = None) -> FloatArray:
        """One tick of Algorithm 1: returns the input to hold over ``[t, t + h)`` (never raises for bad data).

        ``u_applied_prev``: the input the plant actually received over the last period, when it
        differs from what this supervisor returned (an inner ancillary loop, a missed deadline;
        its mean over the period for a varying input); the observer and the gate are updated with it
        (as :meth:`input_applied`).

        Raises
        ------
        UsageError
            ``x`` is not a numeric vector of length ``2n``, ``t`` is not a number, or
            :meth:`reset` was never called. Data and solver faults never raise (module docstring).
        """
        try:
            xv = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise UsageError(f"`x` must be a numeric state vector, got {x!r}.") from None
        if xv.shape != (2 * self._n,):
            raise UsageError(f"`x` must be a state of length {2 * self._n}, got shape {xv.shape}.")
        if not (is_real(t) or (isinstance(t, np.ndarray) and t.ndim == 0)):
            raise UsageError(f"`t` must be a real number [s], got {t!r}.")
        if not self._reset_done:
            raise UsageError("call reset(x0) before step().")
        if u_applied_prev is not None:
            self.input_applied(u_applied_prev)
        self._flush_row()                  # the last MPC tick's plan bookkeeping, if prepare_next did not run it
        self._defer = self._two_phase      # prepare_next() followed the last tick: it will follow this one
        self._two_phase = False
        if self._pending_shadow:           # a deferred shadow tick that never ran: the controller is as it was
            self._pending_shadow = False
            self._shadow_warm = self._pending_warm
        self._save()
        try:
            return self._step(xv, float(t))
        except UsageError:
            self._restore()
            raise
        except Exception as exc:  # noqa: BLE001 - R6: nothing of the data or the solver escapes the loop
            self._restore()
            return self._fault(exc, xv, float(t))

    # ------------------------------------------------------------ transactions (R6)
    def _save(self) -> None:
        self._saved = (self._active, self._shadow_warm, self._c, self._alpha, self._x_prev is not None, self._k_last,
                       self._k_state, self._t_cand, self._t_streak, self._restart, self._fail_streak, self._obs_ok,
                       self.log.n, self.faults, self.saturations, self.fallbacks, self.time_faults)
        np.copyto(self._dtil_saved, self._dtil)
        np.copyto(self._u_prev_saved, self._u_prev)
        np.copyto(self._u_end_prev_saved, self._u_end_prev)
        np.copyto(self._u1_saved, self._u1)
        if self._x_prev is not None:
            np.copyto(self._xprev_saved, self._x_prev)
        if self.observer is not None:
            np.copyto(self._dhat_saved, self.observer.delta_hat)
        self.gate.save()
        self.recovery.save()

    def _restore(self) -> None:
        self._pending_row = -1      # the tick's row is given back
        (self._active, self._shadow_warm, self._c, self._alpha, had_prev, self._k_last, self._k_state, self._t_cand,
         self._t_streak, self._restart, self._fail_streak, self._obs_ok, self.log.n, self.faults, self.saturations,
         self.fallbacks, self.time_faults) = self._saved
        np.copyto(self._dtil, self._dtil_saved)
        np.copyto(self._u_prev, self._u_prev_saved)
        np.copyto(self._u_end_prev, self._u_end_prev_saved)
        np.copyto(self._u1, self._u1_saved)
        if had_prev:
            if self._x_prev is None:
                self._x_prev = self._xprev_saved.copy()
            else:
                np.copyto(self._x_prev, self._xprev_saved)
        else:
            self._x_prev = None
        if self.observer is not None:
            np.copyto(self.observer.delta_hat, self._dhat_saved)
        self.gate.restore()
        self.recovery.restore()

    def _fault(self, exc: BaseException, xv: FloatArray, t: float) -> FloatArray:
        """The tick failed and the state was restored: log it, apply the fallback (R4, R6)."""
        self.faults += 1
        self.fallbacks += 1
        self._pending_shadow = False
        msg = f"{type(exc).__name__}: {exc}"
        if self.last_fault is None or self.faults % 1000 == 1:
            _LOG.warning("Supervisor.step caught %s; the state was restored and the fallback applied", msg)
        self.last_fault = msg
        k = min((self._k_last + 1) if self._k_last is not None else self._k_reset, self.ff.t.shape[0] - 1)
        tk = float(self.ff.t[0]) + k * self.ff.h
        # the controller's own state may be half-updated: it is re-initialized at its next tick
        self._active = False
        self._shadow_warm = False
        self._restart = True
        xs = xv if self.gate.inside_envelope(xv) else np.asarray(self.gate.last)
        try:
            u = self.fallback_input(tk, xs)
        except Exception:  # noqa: BLE001 - the last resort is the feed-forward
            u = np.array(self.ff.input_at(tk), dtype=np.float64)
            self.recovery.clip(u)
        ev = _FAULT_FALLBACK
        if self._saturate(u):
            ev |= int(TickEvent.SATURATED)
            self.saturations += 1
        np.copyto(self._u, u)
        i = self.log.next_row()
        lg = self.log
        lg.clear_row(i)
        lg.t[i] = tk
        lg.k[i] = k
        lg.e[i] = np.nan
        lg.used_mpc[i] = False
        lg.u_applied[i] = self._u
        lg.u_ff[i] = self.ff.input_at(tk)
        lg.dtil[i] = self._dtil
        lg.x[i] = np.nan
        lg.events[i] = ev
        lg.n += 1
        self._k_last = k
        np.copyto(self._u_prev, self._u)
        return self._u.copy()

    # ------------------------------------------------------------ the tick
    def _serve_tick(self, t: float) -> tuple[int, int, int]:
        """The tick to serve for the timestamp ``t`` (R2): ``(k, J, events)``, ``J`` the periods since the last state."""
        s = self.settings
        ff = self.ff
        h = ff.h
        ev = 0
        kc: int | None = None
        last = ff.t.shape[0] - 1                  # the reference's last sample: no tick beyond it
        r = (t - float(ff.t[0])) / h if math.isfinite(t) else math.nan
        if math.isfinite(r) and abs(r) < 1e15:
            kc = int(round(r))
            # the next tick (after reset: the tick of reset's t0); within time_jitter of it, a timestamp
            # is that tick, whichever grid point is nearer (clock jitter, R2)
            expected = (self._k_last + 1) if self._k_last is not None else self._k_reset
            if abs(r - expected) < s.time_jitter:
                kc = expected
            if abs(r - kc) > s.time_tol:
                ev |= int(TickEvent.TIME_OFF_GRID)
            if kc > last:
                ev |= _PAST_END                   # past the reference: never trusted, never adopted
                kc = None
        if self._k_last is None:                  # the first tick after reset sets the time base
            if kc is None or kc < 0:
                ev |= int(TickEvent.TIME_REJECTED)
                kc = min(self._k_reset, last) if kc is None else 0
            return kc, 1, ev
        expected = self._k_last + 1
        if expected > last:
            # the supervisor's own count reached the reference's end: the last tick is served again
            ev |= _PAST_END
            self._t_streak = 0
            return last, max(last - self._k_state, 1), ev
        if kc is not None and 1 <= kc - self._k_last <= 1 + s.max_time_skip:
            self._t_streak = 0
            if kc > expected:
                ev |= int(TickEvent.TIME_SKIPPED)
            return kc, kc - self._k_state, ev
        # an untrusted timestamp: the tick is the next one, unless the caller's clock is confirmed
        if kc is not None and self._t_streak > 0 and kc == self._t_cand + 1:
            self._t_streak += 1
        else:
            self._t_streak = 1 if kc is not None else 0
        if kc is not None:
            self._t_cand = kc
        if kc is not None and kc >= 0 and self._t_streak >= s.time_confirm:
            self._t_streak = 0
            ev |= int(TickEvent.TIME_RESYNC)
            if kc <= self._k_last:
                self._restart = True          # a plan for a later time cannot be shifted back
                return kc, 1, ev
            return kc, kc - self._k_state, ev  # the caller's clock is trusted now: it says how long it was
        ev |= int(TickEvent.TIME_REJECTED)
        return expected, expected - self._k_state, ev

    def _step(self, xv: FloatArray, t_in: float) -> FloatArray:
        s = self.settings
        n = self._n
        ff = self.ff
        k, J, ev = self._serve_tick(t_in)
        J = max(J, 1)
        if ev & _TIME_EVENTS:
            self.time_faults += 1
        t = float(ff.t[0]) + k * ff.h
        first = self._x_prev is None
        t_prev = float(ff.t[0]) + self._k_state * ff.h
        # ---- the measurement gate (R1)
        was_lost = self.gate.lost
        status = self.gate.check(xv, self._u_prev, self._dtil if self.observer is not None else None, t_prev, J)
        ev |= _GATE_EVENT[status]
        if self.gate.by_history:
            ev |= _REACQUIRED if self.gate.since == 0 and self.gate.reacquired else _MODEL_MISMATCH
        elif self.gate.reacquired:
            ev |= _REACQUIRED
        np.copyto(self._xg, self.gate.x)
        xg = self._xg
        if self.gate.lost:
            ev |= int(TickEvent.SENSOR_LOST)
            if not was_lost:
                _LOG.warning("measurement gate: %d consecutive samples rejected at t = %.6g s: sensor lost; "
                             "controlling the model's prediction until a sample passes the gate", self.gate.streak, t)
        elif was_lost and not status.rejected:
            _LOG.warning("measurement gate: a sample passed at t = %.6g s; sensor re-synchronized", t)
        accepted = not status.rejected
        # ---- observer and tube width along the used trajectory (with the input held since)
        if not first:
            if self.observer is not None:
                if accepted and J == 1 and self._obs_ok:
                    # under a first-order hold the ramp's mean is exact for the observer's force (linear in u)
                    midpoint_into(self._u_prev, self._u_end_prev, self._u_obs)
                    self._dtil[:] = self.observer.update(self._x_prev, self._u_obs, xg, ff.h)  # type: ignore[arg-type]
                elif accepted:
                    # after a gap or a rejected sample: re-anchor at this sample, keeping the estimate
                    self._dtil[:] = self.observer.reset(xg, self._dtil)
                if not all_finite(self._dtil):
                    self._dtil[:] = self.observer.reset(xg)
                self._obs_ok = accepted
            if self._active and self.design is not None and not self._sampled:
                terms = self._law.tube_terms(xg, self.y_ref(t), self._dtil)
                self._c = tube_width_step(self._c, J * ff.h, float(terms[0]), self._alpha, float(terms[2]), self._c_cap)
        yd = self.y_ref(t)
        e = self._law.output_error(xg, yd)
        u_ff = ff.input_at(t)
        ctrl = self.ctrl
        if self._restart:
            self._active = False
            self._shadow_warm = False
            self._restart = False
        # Algorithm 1 (step ii): the error beyond the tolerance, or (D3) the feed-forward's tube at the limits
        at_risk = (ctrl is not None and not s.mpc_always and e <= s.tolerance and self.switch is not None
                   and self.switch.at_risk(t, xg))
        if at_risk:
            assert self.switch is not None
            ev |= int(TickEvent.LIMITS_AT_RISK if self.switch.reason == 1 else TickEvent.DRIFT_PREDICTED)
        use_mpc = (ctrl is not None and (s.mpc_always or e > s.tolerance or at_risk) and ctrl.can_run(t))
        if ctrl is not None:
            # the recovery window (R4) is an input bound of the QP too: the plan is the input the plant
            # receives, and the real-time iteration does not wind up on inputs the clip takes away
            ctrl.set_input_window(self.recovery.bound if (self.recovery.active or ev & _REACQUIRED) else None)
        i = self.log.next_row()
        lg = self.log
        lg.clear_row(i)
        status_rti = RTIStatus.NO_QP
        if use_mpc:
            assert ctrl is not None
            kk = ctrl.tick_index(t)
            if self._sampled:   # the measured width r_0 about this tick's target (F3), nothing propagated
                self._c = self._law.measured_width(xg, yd, self._dtil) ** 2
            elif not self._active:
                if self.design is not None:
                    # the tube starts at the state's energy; it cannot exceed what alpha c <= k_v
                    # (and c <= c_max) allows, in which case the state starts outside the tube
                    # and the outside-tube part of Proposition 1 (u0 on) applies
                    c_start = self._law.H_d(xg, yd, self._dtil)
                    self._c = min(max(c_start if math.isfinite(c_start) else s.c_min, s.c_min), self._c_cap)
            if not self._active and not self._shadow_warm:
                ctrl.reset(xg, t, U=ff.window(kk, ctrl.tr.N), c0=self._c if self.design is not None else None,
                           dtil=self._dtil if self.design is not None else None)
                u1 = ctrl.feedback(xg, t, c0=self._c if self.design is not None else None)
            else:
                u1 = ctrl.step(xg, t, c0=self._c if self.design is not None else None,
                               dtil=self._dtil if self.design is not None else None)
            status_rti = ctrl.status
            np.copyto(self._u1, u1)
            if self.design is not None:
                if self._sampled:   # the sampled tube (F3) applies the law without its tube action (alpha = 0)
                    a = 0.0
                    # promised for the next tick (Transcription.planned_widths(plan)[1], fused); a log
                    # entry only, so in two phases it is computed after the input (prepare_next)
                    c_plan = math.nan if self._defer else \
                        self._law.promised_width(ctrl.plan, self.y_ref(t + ff.h), self._dtil) ** 2
                else:
                    a = float(ctrl.first("alpha")[0])
                    c_plan = float(ctrl.first("c")[0])
                    if not a >= (1.0 - ALPHA_TOL) * self._a_low:   # R3: below alpha_min beyond the QP's tolerance, or NaN
                        ev |= int(TickEvent.ITERATE_CLAMPED)
                        a = self._a_low
                self._alpha = a
                u_ida = self._law.u_ida(xg, self._alpha, self._c, yd, self._dtil)
                lg.u_aux[i] = u_ida - self._u1
                self._u[:] = s.k_m * self._u1 + s.k_a * lg.u_aux[i]
                lg.alpha[i] = self._alpha
                lg.c[i] = self._c
                lg.c_plan[i] = c_plan
            else:
                self._u[:] = self._u1
            lg.u_mpc[i] = self._u1
            if self._defer:             # the plan's inputs for the fallback of later ticks: after the input
                self._pending_row = i
                self._pending_row_t = t
            else:
                self._keep_plan(i)
            self._fail_streak = self._fail_streak + 1 if status_rti is RTIStatus.FAILED else 0
        else:
            self._u[:] = u_ff
            self._fail_streak = 0
            if s.shadow and ctrl is not None and ctrl.can_run(t):
                if self._defer:            # after the input, in prepare_next (it is not applied)
                    self._pending_shadow = True
                    self._pending_warm = self._shadow_warm
                    np.copyto(self._pending_x, xg)
                    self._pending_t = t
                else:
                    self._shadow_tick(xg, t, yd)
        self._shadow_warm = bool(s.shadow and ctrl is not None and (use_mpc or self._shadow_warm))
        self._active = bool(use_mpc)
        # ---- the fallback (R4) and the actuator limit (R5)
        recovery = False
        if not all_finite(self._u) or self._fail_streak >= s.max_failures:
            if self._fail_streak < s.max_failures:
                self._restart = True              # a non-finite policy: start the MPC afresh next time
            self._u[:] = self._fallback_now(t, xg, i)
            ev |= int(TickEvent.FALLBACK)
            self.fallbacks += 1
            recovery = True
        elif use_mpc and status_rti not in _SOLVED:
            ev |= _PLAN_SHIFTED                   # the shifted previous plan, not an accepted solve
            recovery = True
        # ---- recovery inputs bounded, also the ticks after a re-acquisition (R4)
        if ev & _REACQUIRED:
            self.recovery.start(self._u_prev)
        if self.recovery.shape(self._u, recovery):
            ev |= _RECOVERY_LIMITED
        if self._saturate(self._u):
            ev |= int(TickEvent.SATURATED)
            self.saturations += 1
        self._set_end(t, use_mpc and not ev & int(TickEvent.FALLBACK))
        lg.t[i] = t
        lg.k[i] = k
        lg.e[i] = e
        lg.used_mpc[i] = use_mpc
        lg.u_applied[i] = self._u
        lg.u_ff[i] = u_ff
        lg.dtil[i] = self._dtil
        lg.status[i] = int(status_rti)
        lg.events[i] = ev
        lg.x[i] = xg
        lg.gate_ratio[i] = self.gate.ratio
        lg.n += 1
        if self._x_prev is None:
            self._x_prev = xg.copy()
        else:
            np.copyto(self._x_prev, xg)
        self._k_last = k
        self._k_state = k
        self._u_prev[:] = self._u
        self._u_end_prev[:] = self._u_end
        return self._u.copy()

    def _set_end(self, t: float, use_mpc: bool) -> None:
        """The input at the end of the period: ``u`` itself (ZOH) or the next node's (FOH, T1)."""
        if self.hold == "zoh":
            self._u_end[:] = self._u
            return
        if use_mpc:
            assert self.ctrl is not None
            tr, plan = self.ctrl.tr, self.ctrl.plan
            u1 = plan[tr.var.at("u", 1)]
            if self.design is not None:
                s = self.settings
                self._u_end[:] = s.k_m * u1 + s.k_a * plan[tr.var.at("u_aux", 1)]
            else:
                self._u_end[:] = u1
        else:
            self._u_end[:] = self.ff.input_at(t + self.ff.h)
        if not all_finite(self._u_end):
            self._u_end[:] = self._u
        self._saturate(self._u_end)

    @property
    def u_end(self) -> FloatArray:
        """Input at the end of the period of the last :meth:`step` (read-only): equal to the held input
        under ``input_hold="zoh"``; the end of the ramp under ``"foh"`` (``Plant.step(u, h, u_end=...)``)."""
        return self._u_end_view


    def _saturate(self, u: FloatArray) -> bool:
        """Clip ``u`` in place to ``u_max``; whether it bit (R5)."""
        um = self.u_max
        if um is None:
            return False
        np.clip(u, -um, um, out=self._ulim)
        bit = bool(np.any(self._ulim != u))
        if bit:
            np.copyto(u, self._ulim)
        return bit

    def _keep_plan(self, i: int) -> None:
        """Store the shifted plan's applied inputs of this tick for the ``"plan"`` fallback (allocation-free)."""
        ctrl = self.ctrl
        if ctrl is None or self._plan_idx_u.shape[0] == 0:
            return
        L = self._plan_idx_u.shape[0] // self._m
        s = self.settings
        aux = self._plan_idx_aux if self.design is not None else self._no_idx
        finite = K.keep_plan_inputs(ctrl.plan, self._plan_idx_u, aux, s.k_m, s.k_a, self.log.u_plan[i, :L])
        self.log.plan_len[i] = min(L, ctrl.tr.terminal_node + 1) if finite else 0

    # ------------------------------------------------------------ the fallback (R4)
    def _fallback_now(self, t: float, x: FloatArray, i_now: int) -> FloatArray:
        """The fallback at the current tick: from the previous rows (this tick's plan is not trusted)."""
        return self.fallback_input(t, x, n_done=i_now)

    def fallback_input(self, t: float, x: ArrayLike | None = None, n_done: int | None = None, *,
                       kind: str | None = None) -> FloatArray:
        """The safe input at ``(t, x)`` from the log rows before ``n_done`` (default: all), saturated (R4).

        With ``j`` the last of those rows and ``kind`` (default :attr:`fallback_kind`):

        * the MPC was off at row ``j`` (or there is no row): ``u_ff(t)``, what Algorithm 1 applies
          without the MPC (step iii);
        * ``"ancillary"``: the IDA-PBC law alone ``u_ida(x; alpha_j, c_j, y_d(t), dtil_j)`` (eq. 24/34)
          with that row's tube rate, width and estimate -- the policy (52) without the MPC input;
        * ``"plan"``: the input row ``j``'s plan applies at ``t``, ``k_m u_i + k_a u_aux_i`` (P3) or
          ``u_i`` (P2), ``i`` the ticks since that row, while the kept plan lasts; ``u_ff(t)`` after;
        * ``"plan_then_ancillary"``: the plan while it lasts, then the ancillary law.

        The ancillary law is used only where :attr:`ancillary_radius` < 1 (the plan otherwise). A
        sample ``x`` that is not finite or is outside the envelope is replaced by the last state
        the supervisor used. Never raises for bad data.
        """
        lg = self.log
        kind = self.fallback_kind if kind is None else kind
        stable = self.ancillary_radius < 1.0 and self.design is not None
        j = (lg.n if n_done is None else min(int(n_done), lg.n)) - 1
        tt = float(t) if is_real(t) and math.isfinite(float(t)) else float(self.ff.t[0])
        u = np.array(self.ff.input_at(tt), dtype=np.float64)
        if j >= 0 and lg.used_mpc[j]:
            d = self.ff.index(tt) - int(lg.k[j])
            in_plan = 0 <= d < int(lg.plan_len[j])
            if kind != "ancillary" and in_plan:
                u = lg.u_plan[j, d].copy()
            elif kind != "plan" and stable and math.isfinite(lg.alpha[j]):
                xv = np.asarray(x, dtype=np.float64) if x is not None else None
                if xv is None or xv.shape != (2 * self._n,) or not self.gate.inside_envelope(xv):
                    xv = np.array(self.gate.last)
                c = float(lg.c[j]) if math.isfinite(lg.c[j]) else 0.0
                cand = self.design.u_ida(xv, alpha=max(float(lg.alpha[j]), self._a_low), c=max(c, 0.0),  # type: ignore[union-attr]
                                         r=self.y_ref(tt), dtil=lg.dtil[j])
                if all_finite(cand):
                    u = np.asarray(cand, dtype=np.float64)
            elif in_plan:
                u = lg.u_plan[j, d].copy()
        self.recovery.clip(u)      # every recovery input within the recovery bound (R4)
        self._saturate(u)
        return u

    def fallback_law(self, kind: str | None = None) -> Callable[[float, FloatArray, int], FloatArray]:
        """:meth:`fallback_input` as ``law(t, x, n_done)``, the fallback of a missed deadline (never raises).

        For :class:`~rti_tube.sim.runner.FixedRateRunner` (``miss_policy="fallback"``): evaluated
        at the sample ``(t_k, x_k)`` *before* :meth:`step` of tick ``k``, it uses only the rows
        ``j < n_done`` of this supervisor's log, the ticks finished by the release of tick ``k``.
        """
        def law(t: float, x: FloatArray, n_done: int) -> FloatArray:
            try:
                return self.fallback_input(t, x, n_done, kind=kind)
            except Exception:  # noqa: BLE001 - R4: the fallback never raises
                u = np.array(self.ff.input_at(0.0 if not math.isfinite(float(t)) else float(t)), dtype=np.float64)
                self.recovery.clip(u)
                self._saturate(u)
                return u

        return law

    def ancillary_fallback(self) -> Callable[[float, FloatArray, int], FloatArray]:
        """The ancillary law alone of Algorithm 1 as ``law(t, x, n_done)``, where it is ZOH-stable (R4).

        Where the IDA-PBC law alone is stable under the zero-order hold at ``h``
        (:attr:`ancillary_radius` < 1), a missed tick ``k`` gets ``u_ida(x_k; alpha_j, c_j,
        r = y_d(t_k), dtil_j)`` (eq. 24/34) with ``j = n_done - 1`` the last tick finished by its
        release -- the policy (52) without the MPC input ``u_1``, i.e. ``k_m = k_a = 1``;
        ``u_ff(t_k)`` when the MPC was off at tick ``j`` or no tick is done yet. Elsewhere (the
        paper's inertia-wheel tuning: spectral radius 18.3 at 1.25 ms) it is the shifted plan's
        input of tick ``j`` (``u_ff`` when that is used up): the law is never applied where it is
        not stable. For ``miss_policy="ancillary"``.

        The value differs from :meth:`inner_law`, which keeps the MPC term ``(k_m - k_a) u_1`` and
        so is the policy with a stale ``u_1``, not the ancillary law alone.
        """
        return self.fallback_law("ancillary" if self.ancillary_radius < 1.0 else "plan")

    # ------------------------------------------------------------ the rest of the API
    def _shadow_tick(self, x: FloatArray, t: float, yd: FloatArray) -> None:
        """One RTI tick that is not applied (``shadow=True``), keeping the controller warm."""
        ctrl = self.ctrl
        assert ctrl is not None
        c0 = None
        if self.design is not None and not self._sampled:   # the sampled tube has no width variable (F3)
            c0 = min(max(self._law.H_d(x, yd, self._dtil), self.settings.c_min), self._c_cap)
        if not self._shadow_warm:
            ctrl.reset(x, t, U=self.ff.window(ctrl.tick_index(t), ctrl.tr.N), c0=c0,
                       dtil=self._dtil if self.design is not None else None)
            ctrl.feedback(x, t, c0=c0)
        else:
            ctrl.step(x, t, c0=c0, dtil=self._dtil if self.design is not None else None)
        self._shadow_warm = True

    def prepare_next(self) -> None:
        """The preparation phase of the next tick, before its sample arrives (RTI's two phases, Diehl).

        After :meth:`step` of tick ``k`` has returned its input, shift and linearize the QP of
        tick ``k + 1`` (:meth:`RTIController.prepare`) if the controller is warm (the MPC was on,
        or runs as a shadow); the next :meth:`step` then only embeds the measurement and solves
        (:meth:`RTIController.step` skips a prepared tick). The linearization uses the
        disturbance estimate of tick ``k`` (the estimate of ``k + 1`` needs its sample). Nothing
        happens when the controller is cold (its next MPC tick re-initializes it anyway), at
        the end of a shrinking horizon, or before the first tick. Never raises for a fault of
        the controller: the next tick prepares again.

        Two more parts of the next tick move here, out of the time from its sample to its input:
        the measurement gate's prediction of the next sample (:meth:`MeasurementGate.predict_ahead`,
        from the input the plant now holds), and, with ``shadow=True`` and the MPC off, the shadow
        tick of the tick just served (its input is ``u_ff`` and its QP result is not applied, so it
        runs after the input). A supervisor whose :meth:`step` is not followed by ``prepare_next``
        runs the shadow tick inside :meth:`step`, as without it.
        """
        if self._k_last is None or not self._reset_done:
            return
        self._flush_row()
        self._two_phase = True
        # the gate's prediction of the next sample: the last state and the input the plant holds now
        t_now = float(self.ff.t[0]) + self._k_state * self.ff.h
        try:
            self.gate.predict_ahead(self._u_prev, self._dtil if self.observer is not None else None, t_now)
            if self.observer is not None and self._x_prev is not None and self.hold == "zoh":
                # the observer's half of the next update that needs no sample (the input held now)
                self.observer.prepare_update(self._x_prev, self._u_prev)
        except Exception as exc:  # noqa: BLE001 - the check at the sample predicts (and updates) again
            self.last_fault = f"{type(exc).__name__}: {exc}"
        ctrl = self.ctrl
        if ctrl is None:
            return
        if self._pending_shadow:
            self._pending_shadow = False
            warm = self._shadow_warm
            self._shadow_warm = self._pending_warm
            try:
                self._shadow_tick(self._pending_x, self._pending_t, self.y_ref(self._pending_t))
                self.deferred_shadows += 1
            except Exception as exc:  # noqa: BLE001 - R6: a failed shadow leaves the controller cold
                self.last_fault = f"{type(exc).__name__}: {exc}"
                self._shadow_warm = False
                return
            self._shadow_warm = warm or self._shadow_warm
        if self._restart or not (self._active or self._shadow_warm):
            return
        t = float(self.ff.t[0]) + (self._k_last + 1) * self.ff.h
        if not ctrl.can_run(t) or ctrl.tick_index(t) <= ctrl.tick:
            return
        try:
            ctrl.prepare(t, dtil=self._dtil if self.design is not None else None, x_pred=self.gate.prediction)
        except Exception as exc:  # noqa: BLE001 - R6: the tick itself prepares again
            self.last_fault = f"{type(exc).__name__}: {exc}"

    def _flush_row(self) -> None:
        """The bookkeeping of the last MPC tick that does not shape its input: the plan's inputs kept for the
        ``"plan"`` fallback and, with the sampled tube, the width the plan promises (log only)."""
        i = self._pending_row
        if i < 0:
            return
        self._pending_row = -1
        try:
            self._keep_plan(i)
            if self._sampled and self.ctrl is not None and self.design is not None:
                w = self._law.promised_width(self.ctrl.plan, self.y_ref(self._pending_row_t + self.ff.h),
                                              self.log.dtil[i])
                self.log.c_plan[i] = w * w
        except Exception as exc:  # noqa: BLE001 - bookkeeping: the row keeps no plan (plan_len 0)
            self.log.plan_len[i] = 0
            self.last_fault = f"{type(exc).__name__}: {exc}"

    def prime(self, x: ArrayLike, t: float = 0.0, *, iterations: int = 10) -> None:
        """Activate the controller at ``(x, t)`` as this supervisor's first MPC tick would (reset,
        one feedback), ahead of a paced loop; the first MPC tick then steps the warm controller.

        Then up to ``iterations`` more real-time iterations at the same ``(x, t)`` (a preparation and a
        feedback each), until the plan stops moving: the loop starts from the converged solution of
        its first QP sequence rather than from one iteration away from the feed-forward guess, as a
        controller initialized before the loop closes would (``0``: the single feedback). With the
        tangential predictor (T8) the tick is then prepared again with ``x`` as the prediction of its
        sample, so the first paced tick solves no QP."""
        if self.ctrl is None:
            raise SettingsError("prime() needs a controller (feed-forward only has nothing to prime).")
        iterations = integer(iterations, "iterations", lo=0, hi=1000)
        xv = self.model.check_state(x, "x")
        ctrl = self.ctrl
        yd = self.y_ref(t)
        dtil = self._dtil if self.design is not None else None
        c0 = None
        if self.design is not None:
            c0 = min(max(self.design.H_d(xv, r=yd, dtil=dtil), self.settings.c_min), self._c_cap)
        ctrl.reset(xv, t, U=self.ff.window(ctrl.tick_index(t), ctrl.tr.N), c0=c0, dtil=dtil)
        ctrl.feedback(xv, t, c0=c0)
        ps = ctrl.settings.presolve
        pred = ps is not None and ps.feedback == "predictor"
        last = np.array(ctrl.plan)
        for _ in range(iterations):
            ctrl.prepare(t, dtil=dtil, x_pred=xv if pred else None)
            ctrl.feedback(xv, t, c0=c0)
            plan = ctrl.plan
            moved = float(np.max(np.abs(plan - last))) if plan.size else 0.0
            if not moved > 1e-9 * (1.0 + float(np.max(np.abs(last)))):
                break     # converged (or not finite: the paced loop's own checks take over)
            np.copyto(last, plan)
        if pred:
            # the same tick prepared again, for the sample the loop will measure at it (predicted: x itself),
            # so that the first paced tick's feedback is the tangential predictor's (T8), not a second solve
            ctrl.prepare(t, dtil=dtil, x_pred=xv)
        self._shadow_warm = True

    def inner_law(self, t: float, x: FloatArray) -> FloatArray:
        """The policy as a function of the state within the current tick (for an inner loop).

        With the MPC on and an ancillary design: ``(k_m - k_a) u_1 + k_a u_ida(x; alpha_1, c)``;
        otherwise the held input. Saturated to ``u_max``; a state that is not finite or is
        outside the envelope gives the held input.
        """
        if not (self._active and self.design is not None):
            return self._u.copy()
        xv = np.asarray(x, dtype=np.float64)
        if xv.shape != (2 * self._n,) or not self.gate.inside_envelope(xv):
            return self._u.copy()
        s = self.settings
        u_ida = self.design.u_ida(xv, alpha=self._alpha, c=self._c, r=self.y_ref(t), dtil=self._dtil)
        u = (s.k_m - s.k_a) * self._u1 + s.k_a * u_ida
        if not all_finite(u):
            return self._u.copy()
        self._saturate(u)
        return u
