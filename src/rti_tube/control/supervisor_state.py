"""What Algorithm 1's supervisor holds from tick to tick, the settings in force, and the transaction of a tick.

:class:`SupervisorState` is the construction of :class:`~rti_tube.control.supervisor.Supervisor`:
it checks that the feed-forward (P1), the controller (P2 or P3) and the observer fit together,
allocates the state a tick reads and writes (the tube's width and rate, paper-errata 4.4; the
estimate, paper-errata 5.1; the gate; the clock of R2; the log) and decides the fallback's
ancillary law from its ZOH spectral radius (R4). Beside it:

* **Settings (R7).** :attr:`~SupervisorState.settings` is read-only;
  :meth:`~SupervisorState.reconfigure` validates a change as the constructor does and rebuilds
  what depends on it (the actuator limit R5, the gate R1, the fallback kind and the recovery
  bound R4).
* **Transactions (R6).** ``_save`` before a tick and ``_restore`` after a fault put back every
  part of the state the tick may have changed (width, rate, observer, gate, recovery, clock,
  counters), so that a failed tick leaves the supervisor as it was.
"""

from __future__ import annotations

import math

import numpy as np

from .._typing import FloatArray
from .._validate import integer
from ..ancillary.observer import DisturbanceObserver
from ..errors import SettingsError, UsageError
from .fastlaw import TickLaw
from .feedforward import Feedforward
from .gate import MeasurementGate
from .gate_bounds import default_gate_bounds, default_substeps
from .recovery import RecoveryLimiter
from .rti import RTIController
from .supervisor_settings import SupervisorSettings
from .switching import TubeSwitch
from .tick_log import PLAN_KEEP, SupervisorLog

__all__ = ["SupervisorState"]


class SupervisorState:
    """The supervisor's construction, state, settings and transactions (module docstring); the tick itself is
    :class:`~rti_tube.control.supervisor.Supervisor`'s."""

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

    def y_ref(self, t: float) -> FloatArray:
        k = min(max(self.ff.index(t), 0), self._ref.shape[0] - 1)
        return self._ref[k]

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
