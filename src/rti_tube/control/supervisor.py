"""Algorithm 1: apply the feed-forward, switch the MPC on while the output error exceeds a tolerance.

Per tick ``k`` with the measured state ``x_k``:

1. ``e = y_d(t_k) - y(x_k)``; the MPC is active while ``|e|_inf > tolerance`` (step ii/e; the
   paper writes ``e > tolerance``, seed-math 7 uses the absolute value).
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
``alpha`` by backward Euler (seed-math 7, 4.4). With the sampled tube (P3 ``tube="sampled"``,
docs/decisions.md F3) nothing is propagated: every MPC tick logs the measured width about the
target, ``c = r_0^2`` with ``r_0 = max(sqrt(W(x - x*)), sqrt(max(H_d, 0)))``, ``alpha = 0`` (the law
is applied without its tube action) and, as ``c_plan``, the square of the width the plan promises
for the next tick (:meth:`Transcription.planned_widths`). The disturbance estimate, when an observer is
given, is updated every tick with the input actually applied (seed-math 5.1).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._validate import finite_scalar, positive
from ..ancillary.observer import DisturbanceObserver
from ..ancillary.tube import backward_euler_width
from ..errors import SettingsError
from .feedforward import Feedforward
from .rti import RTIController, RTIStatus

__all__ = ["SupervisorSettings", "Supervisor", "SupervisorLog"]


@dataclass(frozen=True, slots=True, kw_only=True)
class SupervisorSettings:
    """Settings of Algorithm 1.

    Attributes
    ----------
    tolerance : float
        Output error that switches the MPC on [m or rad] (> 0).
    k_m, k_a : float
        Policy gains of eq. (52).
    c_min : float
        Lower bound of the tube width at activation [J].
    mpc_always : bool
        Keep the MPC on at every tick (for comparisons; not Algorithm 1).
    shadow : bool
        Keep the RTI running (not applied) while the MPC is off, so that switching it on costs
        a warm-started tick instead of a cold start (the applied input is Algorithm 1's either
        way; the compute is spent every tick).
    """

    tolerance: float
    k_m: float = 1.0
    k_a: float = 1.0
    c_min: float = 0.0
    mpc_always: bool = False
    shadow: bool = False

    def __post_init__(self) -> None:
        positive(self.tolerance, "tolerance")
        finite_scalar(self.k_m, "k_m")
        finite_scalar(self.k_a, "k_a")
        if not (np.isfinite(self.c_min) and self.c_min >= 0.0):
            raise SettingsError(f"`c_min` must be >= 0 [J], got {self.c_min}.")


class SupervisorLog:
    """Per-tick records (preallocated; ``n`` valid rows)."""

    def __init__(self, capacity: int, m: int, n: int) -> None:
        self.n = 0
        self.t = np.zeros(capacity)
        self.e = np.zeros(capacity)
        self.used_mpc = np.zeros(capacity, dtype=bool)
        self.u_applied = np.zeros((capacity, m))
        self.u_ff = np.zeros((capacity, m))
        self.u_mpc = np.full((capacity, m), np.nan)
        self.u_aux = np.full((capacity, m), np.nan)
        self.alpha = np.full(capacity, np.nan)
        self.c = np.full(capacity, np.nan)
        self.c_plan = np.full(capacity, np.nan)
        self.dtil = np.zeros((capacity, n))
        self.status = np.full(capacity, int(RTIStatus.NO_QP), dtype=np.int64)  # RTIStatus codes

    def view(self) -> dict[str, FloatArray]:
        """The valid part of every record, by name (copies)."""
        k = self.n
        return {name: getattr(self, name)[:k].copy() for name in
                ("t", "e", "used_mpc", "u_applied", "u_ff", "u_mpc", "u_aux", "alpha", "c", "c_plan", "dtil", "status")}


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
        Updated every tick; its estimate feeds the ancillary law.
    capacity : int
        Ticks the log holds.
    """

    def __init__(self, feedforward: Feedforward, controller: RTIController | None, settings: SupervisorSettings, *,
                 observer: DisturbanceObserver | None = None, capacity: int = 4096) -> None:
        self.ff = feedforward
        self.ctrl = controller
        self.settings = settings
        self.observer = observer
        if not isinstance(feedforward, Feedforward):
            raise SettingsError(f"`feedforward` must be a Feedforward (solve_feedforward), got {type(feedforward).__name__}.")
        if not isinstance(settings, SupervisorSettings):
            raise SettingsError(f"`settings` must be a SupervisorSettings, got {type(settings).__name__}.")
        self.hold = str(getattr(feedforward, "hold", "zoh"))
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
        else:
            self.design = None
        self.model = feedforward.model
        m = feedforward.u.shape[1]
        n = feedforward.x.shape[1] // 2
        self.log = SupervisorLog(capacity, m, n)
        self._u = np.zeros(m)
        self._u_end = np.zeros(m)
        self._u_end_view = self._u_end.view()
        self._u_end_view.setflags(write=False)
        self._u_end_prev = np.zeros(m)
        self._u_obs = np.zeros(m)
        self._active = False
        self._c = 0.0
        self._alpha = 0.0
        self._u1 = np.zeros(m)
        self._x_prev: FloatArray | None = None
        self._u_prev = np.zeros(m)
        self._dtil = np.zeros(n)
        self._shadow_warm = False
        self._ref = feedforward.y_ref
        self._c_cap = np.inf
        #: the sampled tube (F3): no tube state to propagate, the width is measured every tick
        self._sampled = controller is not None and controller.tr.tube_mode == "sampled"
        if controller is not None and self.design is not None:
            prob = controller.tr.problem
            # the policy prediction and the applied-input limit both model pi = k_m u + k_a u_aux
            uses_gains = prob.prediction == "policy" or prob.u_max is not None  # type: ignore[union-attr]
            if uses_gains and (prob.k_m, prob.k_a) != (settings.k_m, settings.k_a):  # type: ignore[union-attr]
                raise SettingsError(f"the controller predicts with (k_m, k_a) = ({prob.k_m}, {prob.k_a}) "  # type: ignore[union-attr]
                                    f"but the supervisor applies ({settings.k_m}, {settings.k_a}).")
            kv = float(np.min(np.linalg.eigvalsh(self.design.k_v_matrix())))
            a_low = prob.fixed_alpha if prob.fixed_alpha is not None else prob.alpha_min  # type: ignore[union-attr]
            self._c_cap = (kv - prob.kv_margin) / a_low  # type: ignore[union-attr]
            if prob.c_max is not None:  # type: ignore[union-attr]
                self._c_cap = min(self._c_cap, prob.c_max)  # type: ignore[union-attr]

    # --------------------------------------------------------------- API
    def reset(self, x0: ArrayLike, t0: float = 0.0) -> None:
        """Forget the past; the observer (if any) starts with ``dtil = 0``."""
        x = np.asarray(x0, dtype=np.float64)
        self._active = False
        self._shadow_warm = False
        self._x_prev = None
        self.log.n = 0
        if self.observer is not None:
            self._dtil[:] = self.observer.reset(x)

    @property
    def active(self) -> bool:
        """Whether the MPC produced the last input."""
        return self._active

    def y_ref(self, t: float) -> FloatArray:
        k = min(max(self.ff.index(t), 0), self._ref.shape[0] - 1)
        return self._ref[k]

    def step(self, x: ArrayLike, t: float, *, u_applied_prev: ArrayLike | None = None) -> FloatArray:
        """One tick of Algorithm 1: returns the input to hold over ``[t, t + h)``.

        ``u_applied_prev``: the input the plant actually received over the last period, when it
        differs from what this supervisor returned (an inner ancillary loop, a missed deadline;
        its mean over the period for a varying input); the observer is updated with it.
        """
        xv = np.asarray(x, dtype=np.float64)
        if not np.all(np.isfinite(xv)):
            raise SettingsError(f"the measured state must be finite, got {xv}.")
        s = self.settings
        n = xv.shape[0] // 2
        # observer and tube width along the measured trajectory (with last tick's input)
        if u_applied_prev is not None:
            self._u_prev[:] = np.asarray(u_applied_prev, dtype=np.float64)
            self._u_end_prev[:] = self._u_prev
        if self._x_prev is not None:
            if self.observer is not None:
                # a ramp's mean is exact for the observer's trapezoidal force (linear in u)
                np.add(self._u_prev, self._u_end_prev, out=self._u_obs)
                self._u_obs *= 0.5
                self._dtil[:] = self.observer.update(self._x_prev, self._u_obs, xv, self.ff.h)
            if self._active and self.design is not None and not self._sampled:
                terms = self.design.kernels.tube_terms.value(
                    self.design.point(xv, r=self.y_ref(t), dtil=self._dtil), self.design.theta)
                self._c = min(backward_euler_width(self._c, self.ff.h, float(terms[0]), self._alpha, float(terms[2])),
                              self._c_cap)
        yd = self.y_ref(t)
        e = float(np.max(np.abs(yd - self.model.output(xv[:n]))))
        u_ff = self.ff.input_at(t)
        use_mpc = (self.ctrl is not None and (s.mpc_always or e > s.tolerance)
                   and self.ctrl.can_run(t))  # a shrinking window needs >= 2 nodes left
        i = self.log.n
        status = RTIStatus.NO_QP
        if use_mpc:
            assert self.ctrl is not None
            ctrl = self.ctrl
            k = ctrl.tick_index(t)
            if self._sampled:   # the measured width r_0 about this tick's target (F3), nothing propagated
                self._c = ctrl.tr.measured_width(xv, yd, self._dtil) ** 2
            elif not self._active:
                if self.design is not None:
                    # the tube starts at the state's energy; it cannot exceed what alpha c <= k_v
                    # (and c <= c_max) allows, in which case the state starts outside the tube
                    # and the outside-tube part of Proposition 1 (u0 on) applies
                    self._c = min(max(self.design.H_d(xv, r=yd, dtil=self._dtil), s.c_min), self._c_cap)
            if not self._active and not self._shadow_warm:
                ctrl.reset(xv, t, U=self.ff.window(k, ctrl.tr.N), c0=self._c if self.design is not None else None,
                           dtil=self._dtil if self.design is not None else None)
                u1 = ctrl.feedback(xv, t, c0=self._c if self.design is not None else None)
            else:
                u1 = ctrl.step(xv, t, c0=self._c if self.design is not None else None,
                               dtil=self._dtil if self.design is not None else None)
            status = ctrl.status
            np.copyto(self._u1, u1)
            if self.design is not None:
                # the sampled tube (F3) applies the law without its tube action (alpha = 0)
                self._alpha = 0.0 if self._sampled else float(ctrl.first("alpha")[0])
                u_ida = self.design.u_ida(xv, alpha=self._alpha, c=self._c, r=yd, dtil=self._dtil)
                u_aux = u_ida - self._u1
                self._u[:] = s.k_m * self._u1 + s.k_a * u_aux
                self.log.u_aux[i] = u_aux
                self.log.alpha[i] = self._alpha
                self.log.c[i] = self._c
                if self._sampled:   # the width promised for the next tick, squared (F3)
                    self.log.c_plan[i] = float(ctrl.tr.planned_widths(ctrl.plan, self._dtil)[1]) ** 2
                else:
                    self.log.c_plan[i] = float(ctrl.first("c")[0])
            else:
                self._u[:] = self._u1
            self.log.u_mpc[i] = self._u1
        else:
            self._u[:] = u_ff
            if s.shadow and self.ctrl is not None and self.ctrl.can_run(t):
                self._shadow_tick(xv, t, yd)
        self._set_end(t, use_mpc)
        self._shadow_warm = bool(s.shadow and self.ctrl is not None and (use_mpc or self._shadow_warm))
        self._active = bool(use_mpc)
        self.log.t[i] = t
        self.log.e[i] = e
        self.log.used_mpc[i] = use_mpc
        self.log.u_applied[i] = self._u
        self.log.u_ff[i] = u_ff
        self.log.dtil[i] = self._dtil
        self.log.status[i] = int(status)
        self.log.n += 1
        self._x_prev = xv.copy()
        self._u_prev[:] = self._u
        self._u_end_prev[:] = self._u_end
        return self._u.copy()

    def _set_end(self, t: float, use_mpc: bool) -> None:
        """The input at the end of the period: ``u`` itself (ZOH) or the next node's (FOH, T1)."""
        if self.hold == "zoh":
            self._u_end[:] = self._u
        elif use_mpc:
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

    @property
    def u_end(self) -> FloatArray:
        """Input at the end of the period of the last :meth:`step` (read-only): equal to the held input
        under ``input_hold="zoh"``; the end of the ramp under ``"foh"`` (``Plant.step(u, h, u_end=...)``)."""
        return self._u_end_view

    def _shadow_tick(self, x: FloatArray, t: float, yd: FloatArray) -> None:
        """One RTI tick that is not applied (``shadow=True``), keeping the controller warm."""
        ctrl = self.ctrl
        assert ctrl is not None
        c0 = None
        if self.design is not None:
            c0 = min(max(self.design.H_d(x, r=yd, dtil=self._dtil), self.settings.c_min), self._c_cap)
        if not self._shadow_warm:
            ctrl.reset(x, t, U=self.ff.window(ctrl.tick_index(t), ctrl.tr.N), c0=c0,
                       dtil=self._dtil if self.design is not None else None)
            ctrl.feedback(x, t, c0=c0)
        else:
            ctrl.step(x, t, c0=c0, dtil=self._dtil if self.design is not None else None)
        self._shadow_warm = True

    def prime(self, x: ArrayLike, t: float = 0.0) -> None:
        """Activate the controller at ``(x, t)`` as this supervisor's first MPC tick would (reset,
        one feedback), ahead of a paced loop; the first MPC tick then steps the warm controller."""
        if self.ctrl is None:
            raise SettingsError("prime() needs a controller (feed-forward only has nothing to prime).")
        xv = np.asarray(x, dtype=np.float64)
        ctrl = self.ctrl
        yd = self.y_ref(t)
        dtil = self._dtil if self.design is not None else None
        c0 = None
        if self.design is not None:
            c0 = min(max(self.design.H_d(xv, r=yd, dtil=dtil), self.settings.c_min), self._c_cap)
        ctrl.reset(xv, t, U=self.ff.window(ctrl.tick_index(t), ctrl.tr.N), c0=c0, dtil=dtil)
        ctrl.feedback(xv, t, c0=c0)
        self._shadow_warm = True

    def inner_law(self, t: float, x: FloatArray) -> FloatArray:
        """The policy as a function of the state within the current tick (for an inner loop).

        With the MPC on and an ancillary design: ``(k_m - k_a) u_1 + k_a u_ida(x; alpha_1, c)``;
        otherwise the held input.
        """
        if not (self._active and self.design is not None):
            return self._u.copy()
        s = self.settings
        u_ida = self.design.u_ida(x, alpha=self._alpha, c=self._c, r=self.y_ref(t), dtil=self._dtil)
        return (s.k_m - s.k_a) * self._u1 + s.k_a * u_ida

    def ancillary_fallback(self) -> Callable[[float, FloatArray, int], FloatArray]:
        """The ancillary law alone of Algorithm 1, as a fallback ``law(t, x, n_done)``.

        For :class:`~rti_tube.sim.runner.FixedRateRunner` with ``miss_policy="ancillary"``.
        Evaluated at the sample ``(t_k, x_k)`` *before* :meth:`step` of tick ``k``, it uses only
        this supervisor's log row ``j = n_done - 1``: the last tick finished by the release of
        tick ``k`` (``j = k - 1`` while the loop keeps up):

        * MPC on at tick ``j`` and the controller has an IDA-PBC design (P3): the IDA-PBC law alone,
          ``u_ida(x_k; alpha_j, c_j, r = y_d(t_k), dtil_j)`` (eq. 24/34) -- the policy (52) without
          the MPC input ``u_1``, i.e. ``k_m = k_a = 1``, with the tube rate ``alpha`` of that MPC plan
          and the tube width and disturbance estimate of that tick;
        * otherwise (the MPC was off, no tick done yet, or P2 without an ancillary design):
          ``u_ff(t_k)``, what Algorithm 1 applies without the MPC (step iii).

        The value differs from :meth:`inner_law`, which keeps the MPC term ``(k_m - k_a) u_1`` and
        so is the policy with a stale ``u_1``, not the ancillary law alone.
        """
        design = self.design
        lg = self.log

        def law(t: float, x: FloatArray, n_done: int) -> FloatArray:
            i = min(n_done, lg.n) - 1
            if design is None or i < 0 or not lg.used_mpc[i] or not np.isfinite(lg.alpha[i]):
                return self.ff.input_at(t)
            return design.u_ida(x, alpha=float(lg.alpha[i]), c=float(lg.c[i]), r=self.y_ref(t), dtil=lg.dtil[i])

        return law
