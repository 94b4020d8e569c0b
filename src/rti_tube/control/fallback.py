"""The inputs the supervisor gives without an accepted solve: the fallback (R4) and the laws between ticks.

docs/robustness.md R4: the input of a tick whose MPC result cannot be used (an exception inside the
tick, R6; a non-finite policy; ``max_failures`` consecutive failed QPs; a missed deadline through
:meth:`~FallbackLaws.fallback_law`) is by default the *shifted plan's* input while the plan lasts
(the inputs every MPC tick keeps in the log, ``u_plan``), then the *ancillary law alone*
``u_ida(x; alpha_j, c_j, y_d, dtil_j)`` (eq. 24/34, the policy (52) without the MPC input) -- the
law only where it is stable under the zero-order hold at ``h`` (decided at construction from the
linearization, :attr:`Supervisor.ancillary_radius`); ``u_ff`` where the MPC was off, as Algorithm
1 applies it (step iii). Every such input stays within the recovery bound of
:mod:`~rti_tube.control.recovery` and the actuator limit ``u_max`` (R5).

:meth:`~FallbackLaws.inner_law` is the policy within a tick, for an inner loop: the MPC's ``u_1``
of the tick with the ancillary law evaluated at the current state.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._validate import is_real
from .._vector import all_finite
from ..qp import kernels as K
from .supervisor_state import SupervisorState
from .tick_log import _FAULT_FALLBACK, TickEvent

__all__ = ["FallbackLaws"]

_LOG = logging.getLogger("rti_tube")


class FallbackLaws(SupervisorState):
    """The fallback of a tick, of a failed tick and of a missed deadline, and the inner law (module docstring)."""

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
