"""What the real-time iteration holds from tick to tick: the plan, its shift and the QP it is linearized into.

:class:`RTIState` is the construction of :class:`~rti_tube.control.rti.RTIController`: the
transcription of P2 or P3, the QP engine (:class:`~rti_tube.control.qp_iteration.QPIteration`,
OSQP by default) with the row hints of :class:`~rti_tube.control.rti_settings.RowSettings`, and
the preallocated buffers of Diehl's two phases: the plan and its dual, the shifted plan they are
linearized around, the index maps of the shift by one node and of the measured first node, the
single-variable bound rows an accepted step is projected onto, and the buffers of the tangential
predictor (docs/decisions.md T8). The phases themselves are :mod:`rti_tube.control.rti`.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import SettingsError
from ..qp.backend import QPBackend
from ..qp.predictor import TangentialPredictor
from ..transcription.problems import BaselineMPCProblem, FeedforwardProblem, TubeMPCProblem
from ..transcription.transcribe import Transcription, transcribe
from .qp_iteration import QPIteration
from .rti_log import RTILog, RTIStatus
from .rti_settings import RTISettings

__all__ = ["RTIState"]


class RTIState:
    """The controller's construction and buffers (module docstring); :class:`~rti_tube.control.rti.RTIController`
    adds the two phases."""

    def __init__(self, problem: BaselineMPCProblem | TubeMPCProblem | Transcription,
                 settings: RTISettings | None = None, *, backend: QPBackend | None = None) -> None:
        if settings is not None and not isinstance(settings, RTISettings):
            raise SettingsError(f"`settings` must be an RTISettings, got {type(settings).__name__}.")
        if not isinstance(problem, (FeedforwardProblem, BaselineMPCProblem, TubeMPCProblem, Transcription)):
            raise SettingsError(f"`problem` must be a BaselineMPCProblem, a TubeMPCProblem or a Transcription, "
                                f"got {type(problem).__name__}.")
        self.settings = settings or RTISettings()
        tr = problem if isinstance(problem, Transcription) else transcribe(problem)
        if tr.kind == "P1":
            raise SettingsError("the RTI controller runs P2 or P3; P1 is solved offline (solve_feedforward).")
        self.tr = tr
        st = self.settings
        self.engine = QPIteration(tr, backend=backend, osqp=st.solver.osqp, reg=st.solver.reg,
                                  equilibrate=st.rows.equilibrate)
        terminal = st.rows.terminal_rows(tr.mode)
        if terminal == "merged" and tr.N > 1:
            self.engine.backend.set_exclusive_rows(tr.nlp.rows.index("terminal").ravel())
        elif terminal == "stable":
            assert st.rows.stable_types is not None
            self.engine.backend.set_stable_rows(tr.nlp.rows.index("terminal").ravel(), st.rows.stable_types.eq_band)
        nv, nc = tr.nlp.n_var, tr.nlp.n_con
        self._x = np.zeros(nv)        # current plan (solution)
        self._xbar = np.zeros(nv)     # linearization point (shifted plan)
        self._y = np.zeros(nc)        # scaled dual of the current plan
        self._ybar = np.zeros(nc)
        self._x_tmp = np.zeros(nv)
        self._y_tmp = np.zeros(nc)
        self._shift_x = tr.var.shift_map()
        self._step_s = np.zeros(nv)   # the last step, shifted and scaled (FrozenJacobian measure "step")
        self._step_valid = False      # engine.dx is the step of the plan's last accepted QP
        self._shift_y = tr.nlp.rows.shift_map()
        if tr.mode == "receding":
            # the active terminal row stays at the last node: keep its multiplier there
            rt = tr.nlp.rows.index("terminal")
            self._shift_y[rt.ravel()] = rt.ravel()
        self._u_idx = tr.var.at("u", 0)
        self._x0_idx = np.concatenate([tr.var.at("q", 0), tr.var.at("dq", 0)])
        self._x_pred = np.zeros(self._x0_idx.shape[0])
        self._pred_err = np.zeros(self._x0_idx.shape[0])  # last measured - predicted state (presolve_correction)
        self._pred_valid = False
        self._c0_idx = int(tr.var.at("c", 0)[0]) if tr.has_tube_state else -1
        self._refreshed = 0
        self._presolved = False
        self._iterate_ready = False   # prepare() left OSQP's iterate set for the feedback (presolve or warm start)
        self._presolve_iter = 0
        self._rho_updates = 0
        self._since_refresh = 0
        self._init_bound_rows()
        self._t_iter = 1e-4  # running wall time per QP iteration [s] (time_budget); first guess
        self._t_fact = 0.0   # running wall time of a matrix update [s] (iterations_per_factorization)
        self._carry = getattr(tr.problem, "pseudo_acceleration", "reset") == "carry"
        self._u = np.zeros(tr.model.m)
        self._u_view = self._u.view()
        self._u_view.setflags(write=False)
        self.log = RTILog(self.settings.capacity)
        self.status = RTIStatus.NOT_STARTED
        self.failures = 0
        self._k = -1          # window of the current plan
        self._prepared_k = -1  # window the QP is prepared for
        self._t_prepare = 0.0
        self._c0 = 0.0
        self._mark = (0, 0.0, 0.0)
        self._lin_cost = math.nan
        #: the ADMM step size in use (``osqp.rho``, or OSQP's estimate with ``rho_from_estimate``)
        self.rho = float(self.settings.solver.osqp.rho)
        self._ahead = False   # prepare() ran for the tick after the last feedback (prepared ahead)
        # the tangential predictor (PresolveSettings(feedback="predictor"), T8): built at the first reset
        self.predictor: TangentialPredictor | None = None
        self._pred_ready = False      # prepare() accepted a presolve and the gain is valid for its QP
        self._pred_c = 0.0            # the tube width the presolve used (P3 with the continuous tube)
        self._pred_d = np.zeros(self._x0_idx.shape[0] + (1 if tr.has_tube_state else 0))
        self._pred_du = np.zeros(tr.model.m)
        self._pred_corr = np.zeros(tr.model.m)
        self._pred_status = RTIStatus.OK
        #: ticks whose input came from the tangential predictor / whose gain was stale (a feedback solve)
        self.predictor_ticks = 0
        self.predictor_stale = 0
        self._gain_pending = False    # the gain of the active set of the first solve after reset is due
        self._x_pre = np.zeros(nv)    # the presolve's accepted solution (the plan once the feedback uses it)
        self._y_pre = np.zeros(nc)
        self._zero_y = np.zeros(nc)

    def __setstate__(self, state: dict[str, object]) -> None:
        """Unpickling (and ``copy.deepcopy``): the read-only view of the returned input is a view again.

        Pickling a controller is supported (the README's "Save and load"): its QP backend carries the
        data and the iterate it holds and sets its solver up again from them (in the pickled
        controller too, :meth:`OSQPBackend.__getstate__`), so the copy runs the same closed loop, bit
        for bit, in this or another process.
        """
        self.__dict__.update(state)
        self._u_view = self._u.view()
        self._u_view.setflags(write=False)

    def _init_bound_rows(self) -> None:
        """Rows that bound one variable (a single linear entry ``a x_j``, no kernel): the projection of
        :func:`~rti_tube.qp.kernels.accept_step`."""
        nlp = self.tr.nlp
        r, c, v = nlp.con_lin.arrays()
        in_block = np.zeros(nlp.n_con, dtype=bool)
        for b in nlp.con_blocks:
            in_block[b.rows[b.rows >= 0]] = True
        cnt = np.bincount(r, minlength=nlp.n_con)
        ok = (cnt[r] == 1) & ~in_block[r] & (v != 0.0)
        self._bnd_rows = np.ascontiguousarray(r[ok], dtype=np.int64)
        self._bnd_cols = np.ascontiguousarray(c[ok], dtype=np.int64)
        self._bnd_coef = np.ascontiguousarray(v[ok], dtype=np.float64)
        nb = self._bnd_rows.shape[0]
        self._bnd_lo, self._bnd_hi, self._bnd_a, self._bnd_b, self._bnd_x = (np.zeros(nb) for _ in range(5))
        # the bound rows of the first input: all the tangential predictor's feedback may leave violated
        u0 = np.isin(self._bnd_cols, self.tr.var.at("u", 0))
        self._bnd_u_rows, self._bnd_u_cols, self._bnd_u_coef = (np.ascontiguousarray(a[u0]) for a in (
            self._bnd_rows, self._bnd_cols, self._bnd_coef))
