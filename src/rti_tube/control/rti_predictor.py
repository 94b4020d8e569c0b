"""The tangential predictor's part of the preparation phase (docs/decisions.md T8).

With ``PresolveSettings(feedback="predictor")`` the preparation of a tick solves its QP at the
predicted state (the presolve) and the feedback applies ``u = u_pred + G (x - x_pred)`` without a
solve (:meth:`RTIController._predictor_feedback` in :mod:`rti_tube.control.rti`).
:class:`PredictorPreparation` keeps the gain ``G``
(:class:`~rti_tube.qp.predictor.TangentialPredictor`) valid for the held matrices and the active
set of the presolve, and accepts the presolve's solution into buffers of its own, so that the plan
stays the last feedback's until the feedback of the tick uses it.
"""

from __future__ import annotations

import time

import numpy as np

from .._typing import FloatArray
from ..qp import kernels as K
from ..qp.backend import QPResult, QPStatus
from ..qp.predictor import TangentialPredictor
from ..transcription.nlp import INF_THRESHOLD
from .rti_log import RTIStatus
from .rti_state import RTIState

__all__ = ["PredictorPreparation"]


class PredictorPreparation(RTIState):
    """The gain and the presolve of the tangential predictor (module docstring)."""

    def _compute_gain(self, y: FloatArray | None, *, lu_fallback: bool = True) -> bool:
        """The tangential predictor's gain for the held matrices and the active set of the dual ``y``
        (``None``: the equality rows alone), T8. ``lu_fallback=False`` inside a tick's budget
        (:meth:`TangentialPredictor.compute`)."""
        eng, tr = self.engine, self.tr
        asm = eng.asm
        if self.predictor is None:
            rows = tr.nlp.rows.index("x_init")[0]
            if tr.has_tube_state:
                rows = np.r_[rows, tr.nlp.rows.index("c_init")[0, 0]]
            rows = np.asarray(rows, dtype=np.int64)
            self.predictor = TangentialPredictor(asm.P, asm.A, self._u_idx, rows, asm.D[self._u_idx], asm.E[rows])
        pred = self.predictor
        pred.observe(asm.l, asm.u, self._zero_y if y is None else y, INF_THRESHOLD, eng.refreshes)
        return pred.compute(eng.P_held, asm.A_ref, pred.observed, eng.refreshes, lu_fallback=lu_fallback)

    def _prepare_predictor(self, res: QPResult, t_start: float) -> None:
        """Accept the presolve's solution (into buffers of its own: the predictor's feedback makes it the plan)
        and make sure the gain fits its QP (T8)."""
        eng, tr = self.engine, self.tr
        nlp = tr.nlp
        sv = self.settings.solver
        solved = res.status is QPStatus.SOLVED
        xs, ys = res.x, res.y
        # into buffers of its own: the plan stays the last feedback's until the feedback of this tick (a
        # tick that is skipped leaves it as it was, for the next preparation to shift)
        good = xs.shape == self._x.shape and ys.shape == self._y.shape and bool(K.accept_step(
            self._xbar, eng.dx, xs, ys, sv.max_step, self._x_pre, self._y_pre, nlp.lo, nlp.hi, self._bnd_rows,
            self._bnd_cols, self._bnd_coef, eng.asm.D, 1e-3 if solved else -1.0))
        if not good:
            return   # the feedback solves (and decides on the step itself)
        pred = self.predictor
        asm = eng.asm
        if pred is None or not pred.observe(asm.l, asm.u, self._y_pre, INF_THRESHOLD, eng.refreshes):
            bud = self.settings.budget
            fits = bud is None or (pred is not None and
                                   time.perf_counter() - t_start + pred.t_expected <= bud.tick)
            if not (fits and self._compute_gain(self._y_pre, lu_fallback=bud is None)):
                # a gain of other matrices or another active set: held (the presolve solved the QP at
                # the prediction; only the response to the prediction error is approximate), or no
                # predictor at this tick
                self.predictor_stale += 1
                assert self.settings.presolve is not None
                if self.settings.presolve.stale_gain != "hold":
                    return
        pred = self.predictor
        if pred is None or pred.active is None:
            return
        K.take_into(self._x_pre, self._u_idx, self._pred_du)   # the presolve's first input
        # the tick's status is the presolve's: a capped solve is inexact, as a capped feedback solve
        self._pred_status = RTIStatus.OK if solved else RTIStatus.INACCURATE
        if tr.has_tube_state:   # the width the presolve used (the bound of its c_init row)
            self._pred_c = float(nlp.lo[pred.rows[-1]])
        self._pred_ready = True
