"""The supervisor's preparation phase: what runs after a tick's input and before the next sample.

Diehl's real-time iteration splits a tick into a preparation (shift and linearize, no sample
needed) and a feedback (embed the sample, solve). :meth:`~TwoPhases.prepare_next` runs the
preparation of the next tick after :meth:`Supervisor.step` has returned its input, with the
measurement gate's prediction of the next sample (R1) and, with ``shadow=True`` and the MPC off,
the shadow tick that keeps the controller warm; :meth:`~TwoPhases.prime` converges the first QP
sequence before a paced loop starts (with the tangential predictor, docs/decisions.md T8, the
first tick then solves no QP).
"""

from __future__ import annotations

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._validate import integer
from ..errors import SettingsError
from .fallback import FallbackLaws

__all__ = ["TwoPhases"]


class TwoPhases(FallbackLaws):
    """The preparation of the next tick, the shadow tick and the priming of the controller (module docstring)."""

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
