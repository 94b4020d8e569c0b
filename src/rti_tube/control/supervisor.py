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

A controller you can leave running (docs/robustness.md, R1-R7)
---------------------------------------------------------------
:meth:`Supervisor.step` is the tick, top to bottom: the clock, the gate, the observer and the
width, Algorithm 1's switch and policy, the fallback, the recovery bound and the actuator limit.
The parts it calls are modules of their own:

* **Time (R2)**, :mod:`~rti_tube.control.tick_clock`. The supervisor keeps its own tick count; a
  timestamp that is not the next tick is snapped, not trusted (``TIME_REJECTED``) or, confirmed
  by the following ones, adopted (``TIME_RESYNC``).
* **Measurements (R1).** Every sample passes the :mod:`~rti_tube.control.gate`: a non-finite,
  implausible (outside the envelope), inconsistent or stale sample is replaced by the model's
  prediction, and the observer is not updated from it; the sensor is re-acquired from its own
  history (``REACQUIRED``).
* **Iterates (R3).** ``alpha`` read from a plan is clamped to ``alpha_min`` when it is below it by
  more than the QP's tolerance; the width is the supervisor's own state, kept in ``[0, c_cap]`` by
  an update that never raises (:func:`tube_width_step`).
* **Fallback (R4)**, :mod:`~rti_tube.control.fallback`. The input of a tick whose MPC result
  cannot be used (an exception inside the tick, a non-finite policy, ``max_failures`` consecutive
  failed QPs, and, through :meth:`Supervisor.fallback_law`, a missed deadline) is by default the
  *shifted plan's* input while the plan lasts, then the *ancillary law alone* -- but the law only
  where it is stable under the zero-order hold at ``h`` (:attr:`Supervisor.ancillary_radius`);
  :attr:`Supervisor.fallback_kind` says which.
* **Recovery inputs (R4).** Every input that does not come from an accepted solve (the fallback,
  the shifted plan of a failed QP, ``PLAN_SHIFTED``, and the ticks after a re-acquisition) stays within the recovery bound of :mod:`~rti_tube.control.recovery`.
* **Actuator (R5).** The returned input is saturated to ``u_max`` (the settings' or the
  problem's, the smaller); ``SATURATED`` marks the ticks where it bites.
* **Settings (R7)**, :mod:`~rti_tube.control.supervisor_settings` and
  :mod:`~rti_tube.control.supervisor_state`. :attr:`Supervisor.settings` is read-only;
  :meth:`Supervisor.reconfigure` validates a change as the constructor does.
* **Transactions (R6)**, :mod:`~rti_tube.control.supervisor_state`. :meth:`Supervisor.step`
  either completes, or restores its state (tube width, rate, observer, gate, activation) and
  returns the fallback (``FAULT``); the controller is then re-initialized at the next MPC tick.
  Only a :class:`~rti_tube.errors.UsageError` (a state of the wrong length, a non-numeric
  argument) leaves it.
* **Two phases**, :mod:`~rti_tube.control.preparation`. :meth:`Supervisor.prepare_next` prepares
  the next tick after the input is out (and runs a deferred shadow tick); :meth:`Supervisor.prime`
  starts the controller converged.

Every tick's :class:`TickEvent` flags are in ``log.events``.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._validate import is_real, real
from ..errors import ModelError, UsageError
from .fastlaw import midpoint_into
from .._vector import all_finite
from .gate_settings import GateStatus
from .preparation import TwoPhases
from .rti_log import RTIStatus
from .supervisor_settings import FALLBACKS, SupervisorSettings
from .tick_clock import TickClock
from .tick_log import (_MODEL_MISMATCH, _PLAN_SHIFTED, _REACQUIRED, _RECOVERY_LIMITED, _TIME_EVENTS, SupervisorLog,
                       TickEvent)

# the settings (supervisor_settings) and the log (tick_log) are importable from here as before
__all__ = ["SupervisorSettings", "Supervisor", "SupervisorLog", "TickEvent", "tube_width_step", "FALLBACKS"]

_LOG = logging.getLogger("rti_tube")

#: A plan's ``alpha`` below ``alpha_min`` by more than this fraction (the QP's own tolerance is far
#: smaller) is clamped to ``alpha_min`` (R3); within it, it is used as planned (``alpha > 0`` and
#: ``alpha c <= k_v`` still hold, which is all the law and the width update need).
ALPHA_TOL = 1e-2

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


class Supervisor(TwoPhases, TickClock):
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

    # ------------------------------------------------------------ the tick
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
