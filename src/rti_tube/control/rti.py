"""RTIController: one QP per control tick, in the two phases of Diehl's real-time iteration.

* :meth:`RTIController.prepare` (before the measurement arrives): shift the previous primal and
  dual solution by one node, place the window at the new tick, linearize around the shifted
  plan and push the new values into OSQP (which refactorizes here).
* :meth:`RTIController.feedback` (when ``x`` is measured): write the state into the bounds of the
  first node, solve the prepared QP warm-started from the shifted dual, and return the first
  input at once.
* :meth:`RTIController.step` does both.

OSQP ``setup`` runs once, in :meth:`RTIController.reset`. A failed or inaccurate QP never
raises: the controller keeps the shifted previous plan (a safe, dynamically consistent input),
sets :attr:`status` and counts the failure. ``sqp_iterations > 1`` re-linearizes and solves
again within the feedback phase (converging towards the SQP solution; the lag of one
iteration per tick is measured by the tests).

The tick reads top to bottom here (:meth:`RTIController.reset`, :meth:`~RTIController.prepare`,
:meth:`~RTIController.feedback`, :meth:`~RTIController.step`); the rest of the controller is in
modules of its own: its construction and buffers (:mod:`rti_tube.control.rti_state`), the
tangential predictor's preparation (T8, :mod:`rti_tube.control.rti_predictor`), the time budget
and the backend's work (:mod:`rti_tube.control.rti_budget`), the status and the log
(:mod:`rti_tube.control.rti_log`) and the settings (:mod:`rti_tube.control.rti_settings`).
"""

from __future__ import annotations

import math
import time

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._validate import as_vector, is_real
from .._vector import all_finite
from ..errors import SettingsError, UsageError
from ..qp.backend import QPStatus
from ..qp import kernels as K
from .rti_budget import IterationBudget
from .rti_log import RTILog, RTIStatus
from .rti_predictor import PredictorPreparation
from .rti_settings import (BudgetSettings, FrozenJacobian, IterationSettings, PresolveSettings, RowSettings,
                           RTISettings, SolverSettings, StableRows)

# the status and the log (rti_log) and the settings (rti_settings) are importable from here as before
__all__ = ["RTISettings", "RTIStatus", "RTILog", "RTIController", "SolverSettings", "IterationSettings",
           "FrozenJacobian", "PresolveSettings", "BudgetSettings", "RowSettings", "StableRows"]


class RTIController(PredictorPreparation, IterationBudget):
    """Real-time iteration for P2 or P3 (or any transcription with a measured first node).

    Parameters
    ----------
    problem : BaselineMPCProblem or TubeMPCProblem or Transcription
    settings : RTISettings
    backend : QPBackend, optional
        Default OSQP with ``settings.solver.osqp``.
    """

    # ------------------------------------------------------------- start
    @property
    def h(self) -> float:
        return self.tr.h

    def can_run(self, t: float) -> bool:
        """Whether a window starting at ``t`` has at least 2 nodes (always, for a receding horizon)."""
        if self.tr.mode != "shrinking":
            return True
        return self.tick_index(t) <= self.tr.reference.K - 2

    def tick_index(self, t: float) -> int:
        """Grid index of time ``t`` on the reference grid."""
        return self.tr.reference.index_of(t)

    def reset(self, x0: ArrayLike, t0: float, *, guess: FloatArray | None = None, U: ArrayLike | None = None,
              c0: float | None = None, dtil: ArrayLike | None = None) -> None:
        """(Re)start at state ``x0`` and time ``t0`` from a guess (default: the model marched with ``U``).

        The first call sets OSQP up; later calls (e.g. when Algorithm 1 re-activates the MPC)
        only rewrite values.
        """
        tr = self.tr
        x = tr.model.check_state(x0, "x0")
        k = self.tick_index(t0)
        tr.set_window(k)
        if dtil is not None:
            tr.set_estimate(as_vector(dtil, "dtil", tr.model.n))
        if tr.has_tube_state:
            c = c0 if c0 is not None else tr.design.H_d(x, r=tr.reference_window[0],  # type: ignore[union-attr]
                                                            dtil=dtil)
            self._c0 = max(float(c), 0.0)
            tr.set_tube_width(self._c0)
        tr.set_state(x)
        xg = guess if guess is not None else tr.guess(x, U, c0=self._c0 if tr.has_tube_state else None, dtil=dtil)
        xg = np.asarray(xg, dtype=np.float64)
        if xg.shape != (tr.nlp.n_var,) or not np.all(np.isfinite(xg)):
            raise SettingsError(f"`guess` must be a finite vector of length {tr.nlp.n_var}.")
        tr.reset_pseudo_acceleration()
        self._step_valid = False    # no last step (FrozenJacobian measure "step": the entry cap decides first)
        np.copyto(self._x, xg)
        np.copyto(self._xbar, xg)
        self._y[:] = 0.0
        self._ybar[:] = 0.0
        first = not self.engine.ready
        self.engine.setup(self._xbar)
        self._lin_cost = self.engine.asm.cost()
        if first and self.settings.solver.rho_from_estimate:
            self._calibrate_rho()
        bud = self.settings.budget
        if first and bud is not None and bud.iterations_per_factorization is not None:
            # time one matrix push (the KKT refactorization) now, for the iteration cap: with a frozen
            # Jacobian that never drifts the loop itself may never refactorize
            b = self.engine.backend
            tf0 = float(getattr(b, "t_factor", 0.0))
            self.engine.linearize(self._xbar)
            dtf = float(getattr(b, "t_factor", 0.0)) - tf0
            if dtf > 0.0 and math.isfinite(dtf):
                self._t_fact = dtf
        self._pred_valid = False
        self._iterate_ready = False
        self._pred_ready = False
        ps = self.settings.presolve
        if ps is not None and ps.feedback == "predictor" and (self.predictor is None or self.predictor.active is None):
            # the first start: the equality rows' gain, until the first solve gives an active set. A restart
            # (Algorithm 1 switching the MPC on again) keeps the gain it has: a factorization costs milliseconds
            self._compute_gain(None)
            self._gain_pending = True
        self._k = k
        self._prepared_k = k
        self._ahead = False
        self.status = RTIStatus.OK

    # ------------------------------------------------------------- phases
    def prepare(self, t: float, *, dtil: ArrayLike | None = None, x_pred: FloatArray | None = None) -> None:
        """Preparation phase for the tick at time ``t`` (shift, linearize, update the QP).

        The plan is shifted by one node per tick elapsed since the current plan (a controller
        that skipped ticks, e.g. after a missed deadline, continues from its stale plan).

        ``x_pred``: a prediction of the state at ``t`` (shape ``(2 n,)``; another shape is a
        :class:`UsageError`), used by the presolve (:class:`PresolveSettings`) instead of the shifted
        plan's first node when the plan moves by one tick and the prediction is finite. The state
        prediction then replaces ``PresolveSettings.correction``, which still corrects a tube width
        (P3 with the continuous tube). :meth:`Supervisor.prepare_next` passes the measurement gate's prediction of the
        next sample (from the last state and the input the plant now holds), which the plan's node
        misses by whatever the applied input, the policy and the disturbance changed.
        """
        if self.status is RTIStatus.NOT_STARTED:
            raise UsageError("call reset() before prepare().")
        t_start = time.perf_counter()
        k = self.tick_index(t)
        jump = k - self._k
        if jump < 0:
            raise UsageError(f"prepare() for tick {k} after a plan for tick {self._k}: time went back; call reset() "
                             "(step() serves such a time with status BAD_TIME instead).")
        st = self.settings
        fj = st.iteration.frozen_jacobian
        step = None
        force_step = False      # measure "step": refresh after a failed QP step (the held matrix may be why)
        by_step = fj is not None and fj.measure == "step"
        cap = fj.entry_cap if fj is not None and by_step else math.inf
        if by_step and self._step_valid and jump == 1:
            # the last QP step as the QP computed it (before the acceptance and the projection onto the
            # bounds: variables the QP pushes against a bound count), moved one node like the plan
            K.shifted_scaled_step(self.engine.dx, self._shift_x, self.engine.asm.D, self._step_s)
            step = self._step_s
        elif by_step:
            # after a reset, a failed or refused step, a state that was not used, or skipped ticks: the entry
            # drift against refresh_tol and entry_cap
            force_step = self.status is RTIStatus.FAILED
        # one node per elapsed tick (skipped ticks included)
        K.shift_plan(self._x, self._y, self._shift_x, self._shift_y, min(jump, self.tr.N - 1), self._xbar,
                     self._ybar, self._x_tmp, self._y_tmp)
        tr = self.tr
        tr.set_window(k)
        if dtil is not None:
            tr.set_estimate(dtil)
        ps = st.presolve
        xp = self._check_x(x_pred) if x_pred is not None else None
        has_pred = xp is not None and jump <= 1 and all_finite(xp)
        if ps is not None and ps.feedback == "predictor" and not has_pred:
            # the tangential predictor needs a prediction of the sample (T8): the shifted plan's node is not
            # one under a policy, Algorithm 1 or a disturbance, and a gain held for other matrices would then
            # scale a large error. Without one, the feedback solves the QP at the measured state.
            ps = None
        if ps is not None:
            # the presolve's state (the prediction, else the shifted plan's first node): set before the
            # linearization, whose vector push then carries the bounds of x_init the presolve solves for
            if xp is not None and has_pred:
                np.copyto(self._x_pred, xp)
            else:
                K.take_into(self._xbar, self._x0_idx, self._x_pred)
                if ps.correction and self._pred_valid and jump == 1:
                    self._x_pred += self._pred_err
            tr.set_state(self._x_pred)
            if tr.has_tube_state:
                c_pred = float(self._xbar[self._c0_idx])
                if ps.correction and self._pred_valid and jump == 1:
                    c_pred += self._c_err
                tr.set_tube_width(c_pred)
        frozen = fj is not None
        self._since_refresh += 1
        force = (fj is not None and fj.refresh_every > 0 and self._since_refresh >= fj.refresh_every) or force_step
        b = self.engine.backend
        tf0 = float(getattr(b, "t_factor", 0.0))
        self._refreshed = int(self.engine.linearize(self._xbar, y_bar=self._ybar if frozen else None,
                                                    refresh_tol=fj.refresh_tol if fj is not None else 0.0,
                                                    freeze_hessian=fj is not None and fj.hessian == "frozen",
                                                    force_refresh=force, step=step,
                                                    entry_cap=cap))
        dtf = float(getattr(b, "t_factor", 0.0)) - tf0
        if self._refreshed and dtf > 0.0 and math.isfinite(dtf):
            # running wall time of one matrix update (the KKT refactorization), for `iterations_per_factorization`
            self._t_fact = dtf if self._t_fact <= 0.0 else self._t_fact + 0.3 * (dtf - self._t_fact)
        if self._refreshed:
            self._since_refresh = 0
        self._lin_cost = self.engine.asm.cost()   # at the linearization point (logged with the tick)
        if self._carry:
            tr.carry_pseudo_acceleration(self.engine.asm.g)
        self._presolved = False
        self._pred_ready = False      # a preparation replaces whatever an earlier one left for the predictor
        self._presolve_iter = 0
        self._rho_updates = 0
        if ps is not None:
            # every capped solve sets its own cap (a no-op when unchanged: OSQP's update_settings
            # costs ~15 us), so nothing is restored after a solve
            if ps.max_iter is not None:
                self.engine.backend.set_max_iter(ps.max_iter)
            elif st.iteration.feedback_max_iter is not None or st.budget is not None:
                self.engine.backend.set_max_iter(st.solver.osqp.max_iter)
            t_s = time.perf_counter()
            res = self.engine.solve(self._ybar)
            self._learn_iter_time(time.perf_counter() - t_s, res.iterations)
            self._presolve_iter = res.iterations
            self._rho_updates = res.rho_updates
            self._presolved = res.status is QPStatus.SOLVED or res.status is QPStatus.SOLVED_INACCURATE or (
                ps.max_iter is not None and res.status is QPStatus.MAX_ITER)
            if ps.feedback == "predictor" and self._presolved:
                self._prepare_predictor(res, t_start)
        if not self._presolved:
            # the feedback's warm start (a zero step, the shifted dual) needs no sample: made here, and the
            # bounds update of the feedback leaves OSQP's iterate alone
            self.engine.warm_start(self._ybar)
        self._iterate_ready = True
        self._prepared_k = k
        self._ahead = k != self._k
        self._t_prepare = time.perf_counter() - t_start

    def _predictor_feedback(self, k: int, t: float, xv: FloatArray, t_start: float) -> FloatArray:
        """The feedback of the tangential predictor: ``u = u_pred + G (x - x_pred)``, no QP solve (T8)."""
        pred = self.predictor
        assert pred is not None
        d = self._pred_d
        # the presolve's solution becomes the plan; d = the prediction's error (and the width's)
        K.predictor_offset(xv, self._x_pred, self._x_pre, self._y_pre, self._x, self._y, d)
        if self.tr.has_tube_state:
            d[self._x0_idx.shape[0]] = self._c0 - self._pred_c
        np.dot(pred.G, d, out=self._pred_corr)
        # the plan's first node is the measured state (its bounds), and its input is clipped to its bounds:
        # the rest of the plan is the presolve's, already projected by its acceptance
        nlp = self.tr.nlp
        K.predictor_place(self._pred_corr, self._pred_du, self._u_idx, self._x0_idx, xv, self._x, nlp.lo, nlp.hi,
                          self._bnd_u_rows, self._bnd_u_cols, self._bnd_u_coef, self.engine.asm.D, self._u)
        self._step_valid = True    # the presolve's step is the plan's last accepted QP step
        self.predictor_ticks += 1
        self._k = k
        self.status = self._pred_status
        return self._close_feedback(t, t_start, 0, self._pred_status, 0.0, 0.0)

    def _close_feedback(self, t: float, t_start: float, qp_iter: int, status: RTIStatus, solve_t: float,
                        upd_t: float) -> FloatArray:
        """The feedback's record in the log; the tick's preparation is used up."""
        t_fb = time.perf_counter() - t_start
        self.log.record(t, self._t_prepare, t_fb, qp_iter, int(status), solve_t, upd_t,
                        self._lin_cost, self._refreshed, self._presolve_iter, self._rho_updates, *self._since_mark())
        self._refreshed = 0
        self._presolved = False
        self._pred_ready = False
        self._iterate_ready = False
        self._presolve_iter = 0
        self._rho_updates = 0
        self._ahead = False
        return self._u_view

    def feedback(self, x: ArrayLike, t: float, *, c0: float | None = None) -> FloatArray:
        """Feedback phase: embed the measured ``x`` (and tube width ``c0``), solve, return ``u`` (read-only).

        Never raises for a solver failure: :attr:`status` tells, and the shifted plan is used.
        """
        t_start = time.perf_counter()
        k = self.tick_index(t)
        if k != self._prepared_k:
            raise UsageError(f"feedback() at tick {k} but the QP is prepared for tick {self._prepared_k}.")
        xv = self._check_x(x)
        if not all_finite(np.ascontiguousarray(xv)):
            return self._keep_shifted_plan(k, t, t_start, RTIStatus.BAD_STATE)
        if self.settings.presolve is not None:
            # prediction error of the plan: measured state minus the shifted plan's first node
            K.take_into(self._xbar, self._x0_idx, self._pred_err)
            np.subtract(xv, self._pred_err, out=self._pred_err)
            self._pred_valid = k == self._k + 1
        tr = self.tr
        tr.set_state(xv)
        if tr.has_tube_state:   # the sampled tube (F3) has no width variable: c0 is ignored
            if c0 is not None:
                self._c0 = float(c0)
            tr.set_tube_width(self._c0)
            if self.settings.presolve is not None:
                self._c_err = self._c0 - float(self._xbar[self._c0_idx])
        if self._pred_ready:
            return self._predictor_feedback(k, t, xv, t_start)
        eng = self.engine
        eng.refresh_bounds()
        qp_iter = 0
        solve_t = upd_t = 0.0
        status = RTIStatus.OK
        st = self.settings
        bud = st.budget
        fb_cap = st.iteration.feedback_max_iter
        sv = st.solver
        capped = fb_cap is not None or bud is not None
        if fb_cap is not None and bud is None:
            eng.backend.set_max_iter(fb_cap)
        elif not capped and st.presolve is not None and st.presolve.max_iter is not None:
            eng.backend.set_max_iter(sv.osqp.max_iter)  # after a capped presolve
        for j in range(st.iteration.sqp_iterations):
            if j > 0:
                np.copyto(self._xbar, self._x)
                np.copyto(self._ybar, self._y)
                eng.linearize(self._xbar)
                self._lin_cost = eng.asm.cost()
            if bud is not None:
                el = time.perf_counter() - t_start
                left = bud.tick - self._t_prepare - el
                if bud.feedback is not None:
                    left = min(left, bud.feedback - el)
                cap = self._iteration_cap(bud, left)
                if fb_cap is not None:
                    cap = min(cap, fb_cap)
                eng.backend.set_max_iter(cap)
            # after a presolve the backend continues from that solution (its own warm start)
            t_s = time.perf_counter()
            y_warm = None if (j == 0 and self._iterate_ready) else self._ybar
            res = eng.solve_exact(y_warm)[0] if sv.exact_kkt else eng.solve(y_warm)
            if bud is not None:
                self._learn_iter_time(time.perf_counter() - t_s, res.iterations)
            qp_iter += res.iterations
            self._rho_updates += res.rho_updates
            solve_t += res.solve_time
            upd_t += res.update_time
            # an iterate stopped by the controller's own cap, or by the configured limit after all of its
            # iterations, is applied like an inaccurate solution (SolverSettings.accept_inaccurate, D6)
            good = res.status is QPStatus.SOLVED or (sv.accept_inaccurate and (
                res.status is QPStatus.SOLVED_INACCURATE or (res.status is QPStatus.MAX_ITER and (
                    capped or res.iterations >= sv.osqp.max_iter))))
            if good:
                # a "solution" that is not finite, or a step of more than `max_step` typical magnitudes
                # of the scaled variables, is a failure, whatever the backend says (R3). Every iterate
                # used satisfies its simple bounds (alpha >= alpha_min, c >= 0, the measured first
                # node): an inexact one is projected; a "solved" one when it violates them by more
                # than 1e-3 typical magnitudes (beyond any solver tolerance). One fused pass.
                solved = res.status is QPStatus.SOLVED
                nlp = tr.nlp
                # (a backend's vectors of another length are refused here: the kernel does not check)
                good = res.x.shape == self._x.shape and res.y.shape == self._y.shape and bool(K.accept_step(
                    self._xbar, eng.dx, res.x, res.y, sv.max_step, self._x, self._y, nlp.lo, nlp.hi, self._bnd_rows,
                    self._bnd_cols, self._bnd_coef, eng.asm.D, 1e-3 if solved else -1.0))
                if good and not solved:
                    status = RTIStatus.INACCURATE
            self._step_valid = good
            if not good:
                np.copyto(self._x, self._xbar)
                np.copyto(self._y, self._ybar)
                status = RTIStatus.FAILED
                self.failures += 1
                if sv.reinit_on_failure:
                    self._reinitialize(xv)
                break
        self._k = k
        self.status = status
        K.take_into(self._x, self._u_idx, self._u)
        if self._gain_pending and status is not RTIStatus.FAILED:
            # the first solve after a reset (outside the loop when primed, else the activation tick that
            # pays the reset anyway): the gain of its active set
            self._gain_pending = False
            self._compute_gain(self._y)
        return self._close_feedback(t, t_start, qp_iter, status, solve_t, upd_t)

    def _reinitialize(self, x: FloatArray) -> None:
        """Replace the plan by the model marched from ``x`` with the plan's inputs (after a failure)."""
        tr = self.tr
        U = tr.node_values(self._xbar, "u").copy()
        dtil = tr.aux_block.zdata[0, tr.model.layout.dtil].copy() if tr.kind == "P3" else None
        try:
            guess = tr.guess(x, U, c0=self._c0 if tr.has_tube_state else None, dtil=dtil)
        except Exception:  # noqa: BLE001 - a diverging march keeps the shifted plan
            return
        if np.all(np.isfinite(guess)):
            np.copyto(self._x, guess)
            self._y[:] = 0.0

    def step(self, x: ArrayLike, t: float, *, c0: float | None = None, dtil: ArrayLike | None = None) -> FloatArray:
        """``prepare(t)`` then ``feedback(x, t)``; the first call after ``reset`` skips the shift.

        Never raises for a fault of the data or of the solver (docs/robustness.md R2, R3); the
        time contract, with ``k`` the grid index nearest to ``t`` (``t`` off the grid is snapped):

        * ``k`` after the plan's tick: the plan is shifted by the ticks elapsed (skipped ticks
          included), then solved;
        * ``k`` equal to it: the same tick is solved again with the new measurement;
        * ``k`` before it, ``t`` not finite, or ``k`` past the last tick a shrinking horizon can
          run: nothing is prepared or solved, :attr:`status` is ``BAD_TIME`` and the current
          plan's first input is returned;
        * a state that is not finite: ``BAD_STATE``, the shifted plan's input;
        * an exception inside the phases (a backend or kernel that raises): ``FAILED``, the
          shifted plan's input, and the next tick prepares afresh.

        Raises
        ------
        UsageError
            Before :meth:`reset`, or for a state of the wrong length or a non-numeric ``t``.
        """
        if self.status is RTIStatus.NOT_STARTED:
            raise UsageError("call reset() before step().")
        xv = self._check_x(x)
        if not is_real(t):
            raise UsageError(f"`t` must be a real number [s], got {t!r}.")
        tf = float(t)
        r = (tf - self.tr.reference.t0) / self.tr.h if math.isfinite(tf) else math.nan
        if not (math.isfinite(r) and abs(r) < 1e15):
            return self._stale(tf)
        k = int(round(r))
        if k < self._k or not self.can_run(tf):
            return self._stale(tf)
        t_start = time.perf_counter()
        try:
            if self._prepared_k != k:
                self.prepare(tf, dtil=dtil)
            elif not self._ahead:
                self._t_prepare = 0.0   # the same tick again: nothing prepared for it
            return self.feedback(xv, tf, c0=c0)
        except UsageError:
            raise
        except Exception:  # noqa: BLE001 - R3: a raising backend or kernel is a failed tick, not a crash
            self.failures += 1
            self._prepared_k = -1   # the next tick prepares (and linearizes) afresh
            return self._keep_shifted_plan(k, tf, t_start, RTIStatus.FAILED)

    def set_input_window(self, bound: ArrayLike | None) -> None:
        """Bound the plan's applied input by ``bound`` per input from the next feedback on (``None``: free).

        The supervisor's recovery window (docs/robustness.md R4) calls this so that the QP plans the
        input the plant will receive (:meth:`Transcription.set_input_window`). The tangential predictor
        is not used while a bound is set: its feedback projects single-variable rows only.
        """
        if self.tr.set_input_window(bound) or bound is not None:
            self._pred_ready = False

    def _check_x(self, x: ArrayLike) -> FloatArray:
        """``x`` as a float vector of length 2n (a wrong length or type is a :class:`UsageError`)."""
        try:
            xv = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise UsageError(f"`x` must be a numeric state vector, got {x!r}.") from None
        if xv.shape != (2 * self.tr.model.n,):
            raise UsageError(f"`x` must be a state of length {2 * self.tr.model.n}, got shape {xv.shape}.")
        return xv

    def _keep_shifted_plan(self, k: int, t: float, t_start: float, status: RTIStatus) -> FloatArray:
        """Apply the shifted plan (``_xbar``, when finite) at tick ``k`` without a solve; record the tick."""
        if all_finite(self._xbar):
            np.copyto(self._x, self._xbar)
            np.copyto(self._y, self._ybar)
        self._step_valid = False
        self._k = max(k, self._k)
        self.status = status
        K.take_into(self._x, self._u_idx, self._u)
        self.log.record(t, self._t_prepare, time.perf_counter() - t_start, 0, int(status), 0.0, 0.0, math.nan,
                        self._refreshed, self._presolve_iter, self._rho_updates, *self._since_mark())
        self._refreshed = 0
        self._presolved = False
        self._iterate_ready = False
        self._presolve_iter = 0
        self._rho_updates = 0
        return self._u_view

    def _stale(self, t: float) -> FloatArray:
        """A time the plan cannot serve: keep everything, return the current plan's first input (``BAD_TIME``)."""
        self.status = RTIStatus.BAD_TIME
        self.log.record(t, 0.0, 0.0, 0, int(RTIStatus.BAD_TIME), 0.0, 0.0, math.nan, 0, 0, 0, *self._since_mark())
        return self._u_view

    # ------------------------------------------------------------- reading
    @property
    def u(self) -> FloatArray:
        """First input of the current plan (read-only view)."""
        return self._u_view

    @property
    def plan(self) -> FloatArray:
        """The current plan (primal solution), a read-only view."""
        v = self._x.view()
        v.setflags(write=False)
        return v

    def first(self, kind: str) -> FloatArray:
        """Values of a variable kind at the first node of the plan (allocates a small array)."""
        return self._x[self.tr.var.at(kind, 0)].copy()

    @property
    def tick(self) -> int:
        """Grid index of the current plan's first node."""
        return self._k
