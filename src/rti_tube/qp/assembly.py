"""QPAssembler: the RTI quadratic program of a SparseNLP, written in place every tick.

At a linearization point ``xbar`` the (scaled) QP in the step ``dx = D dxt`` is::

    min  1/2 dxt^T (s D P D) dxt + (s D grad J)^T dxt
    s.t. E (lo - g(xbar)) <= E J_g(xbar) D dxt <= E (hi - g(xbar))

with the Gauss-Newton Hessian ``P = 2 J_rho^T J_rho`` of the cost ``J = |w rho|^2``, the
variable scale ``D`` (typical magnitudes per variable kind), a row scale ``E`` (one factor per
constraint kind, fixed at setup) and an objective factor ``s``. The CSC patterns of ``P`` and
``A = E J_g D`` are built once; :meth:`QPAssembler.linearize` evaluates every kernel block and
writes values straight into the preallocated ``P.data``, ``A.data``, ``q``, ``l``, ``u`` through
precomputed positions. No scipy.sparse object is built and nothing is allocated per tick.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sps

from .._typing import FloatArray, IntArray
from ..transcription import kernels as TK
from . import kernels as K
from ..transcription.nlp import INF, KernelBlock, SparseNLP
from .pattern import CSCPattern, build_coo_pattern, build_csc_pattern

__all__ = ["QPAssembler"]


def _coordinates(lin: tuple[IntArray, IntArray, FloatArray], blocks: list[KernelBlock]
                 ) -> tuple[IntArray, IntArray, list[tuple[KernelBlock, IntArray, FloatArray]]]:
    """All ``(row, col)`` of a linear part and its blocks' Jacobian contributions, in that order."""
    rows, cols = [lin[0]], [lin[1]]
    per_block = []
    for b in blocks:
        br, bc, bcoef = _block_coords(b)
        ok = br >= 0
        rows.append(br[ok])
        cols.append(bc[ok])
        per_block.append((b, br, bcoef))
    return np.concatenate(rows), np.concatenate(cols), per_block


def _assign_positions(per_block: list[tuple[KernelBlock, IntArray, FloatArray]], positions: IntArray,
                      offset: int) -> None:
    """Give each block the data position of each of its contributions (``-1``: no target)."""
    for b, br, _ in per_block:
        ok = br >= 0
        cnt = int(ok.sum())
        pos = np.full(br.shape, -1, dtype=np.int64)
        pos[ok] = positions[offset:offset + cnt]
        offset += cnt
        b.set_targets(pos=pos)


def _block_coords(b: KernelBlock) -> tuple[IntArray, IntArray, FloatArray]:
    """Row, column and coefficient of each Jacobian contribution of a block, shape (K, nnz, T)."""
    jr, jc = b.kernel.jac_rows, b.kernel.jac_cols
    rows = b.rows[:, jr][:, :, None] * np.ones(b.zidx.shape[2], dtype=np.int64)[None, None, :]
    cols = b.zidx[:, jc, :]
    coef = b.rcoef[:, jr][:, :, None] * b.zcoef[:, jc, :]
    valid = (rows >= 0) & (cols >= 0)
    return np.where(valid, rows, -1), np.where(valid, cols, -1), np.where(valid, coef, 0.0)


class QPAssembler:
    """Builds the QP patterns of ``nlp`` once and rewrites the values at each linearization.

    Parameters
    ----------
    nlp : SparseNLP
    reg : float
        Proximal regularization added to the scaled Hessian diagonal (keeps the KKT matrix
        well conditioned; it damps the step but leaves the SQP fixed points unchanged).

    Attributes (read by the QP backend; written in place)
    ----------
    P : scipy.sparse.csc_matrix (upper triangle), A : scipy.sparse.csc_matrix
    q, l, u : ndarray
    g : ndarray
        Unscaled constraint values at the last linearization.
    rho : ndarray
        Weighted residuals at the last linearization (cost = rho @ rho).
    P_changed : bool
        Whether the last linearization changed ``P``'s values.
    """

    def __setstate__(self, state: dict[str, object]) -> None:
        """Unpickling (and ``copy.deepcopy``): the CSC matrices ``A`` and ``P`` write through to ``A_data`` and
        ``P_data`` again. Pickle stores a view as an array of its own, so without this the kernels would
        fill ``A_data`` while the backend reads a stale copy in ``A.data``."""
        self.__dict__.update(state)
        self.A.data = self.A_data
        self.P.data = self.P_data

    def __init__(self, nlp: SparseNLP, *, reg: float = 0.0) -> None:
        self.nlp = nlp
        self.reg = float(reg)
        nv, nc, nr = nlp.n_var, nlp.n_con, nlp.n_res
        self.D = nlp.var_scale.copy()
        # ---------------- constraint pattern (CSC)
        lin = nlp.con_lin.arrays()
        rows, cols, per_block = _coordinates(lin, nlp.con_blocks)
        pat, pos_all = build_csc_pattern(nc, nv, rows, cols)
        self.A_pattern: CSCPattern = pat
        self._lin_rows, self._lin_cols, self._lin_vals = lin
        self._lin_pos = pos_all[: lin[0].shape[0]]
        #: per linear entry: 1, or 0 for the entries of rows switched off (set_rows_on): the entry stays in
        #: the pattern with the value 0, so the QP is the one without the row (the Ruiz passes see nothing)
        self._lin_gain = np.ones(lin[0].shape[0])
        _assign_positions(per_block, pos_all, lin[0].shape[0])
        self._con_blocks: list[tuple[KernelBlock, FloatArray]] = [(b, coef) for b, _, coef in per_block]
        self._con_block_list: list[KernelBlock] = [b for b, _, _ in per_block]
        # ---------------- residual (cost) Jacobian pattern (COO)
        self._res_lin = nlp.res_lin.arrays()
        rows, cols, per_block = _coordinates(self._res_lin, nlp.res_blocks)
        ur, uc, rpos_all = build_coo_pattern(rows, cols, nv)
        self._J_rows, self._J_cols = ur, uc
        self._J_const = np.zeros(ur.shape[0])
        np.add.at(self._J_const, rpos_all[: self._res_lin[0].shape[0]], self._res_lin[2])
        _assign_positions(per_block, rpos_all, self._res_lin[0].shape[0])
        for b, _, coef in per_block:
            b.set_targets(mult=coef)  # residual weights and D are applied per tick / in the pair scales
        self._res_blocks: list[KernelBlock] = [b for b, _, _ in per_block]
        self._J = np.zeros(ur.shape[0])
        # ---------------- Hessian pattern: pairs of residual-Jacobian entries in the same row
        order = np.lexsort((uc, ur))
        pa_l, pb_l = [], []
        starts = np.searchsorted(ur[order], np.arange(nr + 1))
        for row in range(nr):
            ents = order[starts[row]:starts[row + 1]]
            for i1 in range(len(ents)):
                for i2 in range(i1, len(ents)):
                    pa_l.append(ents[i1])
                    pb_l.append(ents[i2])
        pa = np.asarray(pa_l, dtype=np.int64)
        pb = np.asarray(pb_l, dtype=np.int64)
        ca, cb = uc[pa], uc[pb]
        prow, pcol = np.minimum(ca, cb), np.maximum(ca, cb)
        diag = np.arange(nv, dtype=np.int64)
        Ppat, ppos_all = build_csc_pattern(nv, nv, np.concatenate([prow, diag]), np.concatenate([pcol, diag]))
        self.P_pattern = Ppat
        self._pa, self._pb = pa, pb
        self._ppos = ppos_all[: pa.shape[0]]
        self._reg_pos = ppos_all[pa.shape[0]:]
        self._pscale_unit = self.D[ca] * self.D[cb]
        # ---------------- buffers
        self.A_data = np.zeros(pat.nnz)
        self._A_const = np.zeros(pat.nnz)
        self.P_data = np.zeros(Ppat.nnz)
        self._P_new = np.zeros(Ppat.nnz)
        self.q = np.zeros(nv)
        self.l = np.zeros(nc)
        self.u = np.zeros(nc)
        self.g = np.zeros(nc)
        self.rho = np.zeros(nr)
        self._ones_res = np.ones(nr)
        self.E = np.ones(nc)
        self.obj_scale = 1.0
        self._qscale = self.D.copy()
        self._pscale = self._pscale_unit.copy()
        self._prox = np.ascontiguousarray(2.0 * nlp.var_prox * self.D**2)
        ok = np.isfinite(nlp.row_step)
        self._step_rows = np.ascontiguousarray(np.flatnonzero(ok), dtype=np.int64)
        self._step_size = np.ascontiguousarray(nlp.row_step[ok], dtype=np.float64)
        self._lin_q = np.ascontiguousarray(nlp.lin_cost * self.D)
        self._has_lin = bool(np.any(nlp.lin_cost))
        self._lin_value = 0.0
        self.P_changed = True
        self._scaled = False
        self.A = pat.matrix(self.A_data)
        self.P = Ppat.matrix(self.P_data)
        #: The constraint matrix the backend holds (for the inexact-Jacobian RTI).
        self.A_ref = np.zeros(pat.nnz)
        self._A_ref_max = 0.0
        self.q_corrected = np.zeros(nv)
        self.entry_drift = 0.0          # the entry measure of the last drift_and_adjoint
        self._r_err = np.zeros(nc)      # (A - A_ref) step and A_ref step, rows (drift along a step)
        self._r_ref = np.zeros(nc)

    # ------------------------------------------------------------- scaling
    def _apply_scales(self) -> None:
        """Fold ``E`` and ``D`` into the constant data and the block multipliers."""
        pat = self.A_pattern
        self._A_const[:] = 0.0
        np.add.at(self._A_const, self._lin_pos,
                  self._lin_vals * self._lin_gain * self.E[self._lin_rows] * self.D[self._lin_cols])
        for b, coef in self._con_blocks:
            br = np.where(b.pos >= 0, pat.rows[np.maximum(b.pos, 0)], 0)
            bc = np.where(b.pos >= 0, pat.cols[np.maximum(b.pos, 0)], 0)
            b.set_targets(mult=np.where(b.pos >= 0, coef * self.E[br] * self.D[bc], 0.0))
        self._pscale = self.obj_scale * self._pscale_unit
        self._qscale = self.obj_scale * self.D
        # the NLP's proximal weights (mu |dx_j|^2 in its own units) on the scaled diagonal
        self._prox = np.ascontiguousarray(2.0 * self.obj_scale * self.nlp.var_prox * self.D**2)
        # the NLP's linear cost c^T x: its gradient in the scaled step
        self._lin_q = np.ascontiguousarray(self.obj_scale * self.nlp.lin_cost * self.D)
        self._has_lin = bool(np.any(self.nlp.lin_cost))

    def equilibrate(self, iterations: int, *, min_scaling: float = 1e-4, max_scaling: float = 1e4) -> None:
        """Modified Ruiz equilibration of the current QP, folded into ``D``, ``E`` and the objective factor.

        The same iteration as OSQP's own ``scaling`` (the infinity norms of the KKT columns
        ``[P; A]`` and of the rows of ``A`` driven to 1, then the cost normalised), computed once
        here at the calibration point instead of inside OSQP at every matrix update, where the
        Ruiz passes are most of the cost of a matrix update (bench/README.md). Run it with the backend's own scaling off
        (``OSQPSettings(scaling=0)``). Allocates (setup only).
        """
        if iterations <= 0:
            return
        Pu = self.P.tocsc().copy()
        A = self.A.tocsc().copy()
        q = self.q.copy()
        n = q.shape[0]
        dv = np.ones(n)
        er = np.ones(A.shape[0])
        cs = 1.0

        def lim(v: FloatArray) -> FloatArray:
            v = np.where(v < min_scaling, 1.0, v)
            return np.minimum(v, max_scaling)

        for _ in range(int(iterations)):
            Pf = Pu + sps.triu(Pu, 1).T
            colP = np.asarray(abs(Pf).max(axis=0).toarray()).ravel()
            colA = np.asarray(abs(A).max(axis=0).toarray()).ravel()
            rowA = np.asarray(abs(A).max(axis=1).toarray()).ravel()
            d = 1.0 / np.sqrt(lim(np.maximum(colP, colA)))
            e = 1.0 / np.sqrt(lim(rowA))
            Dd, Ee = sps.diags(d), sps.diags(e)
            Pu = sps.triu(Dd @ Pu @ Dd).tocsc()
            A = (Ee @ A @ Dd).tocsc()
            q = d * q
            dv *= d
            er *= e
            Pf = Pu + sps.triu(Pu, 1).T
            colP = np.asarray(abs(Pf).max(axis=0).toarray()).ravel()
            c = float(np.mean(colP)) if colP.size else 1.0
            c = max(c, float(np.max(np.abs(q))) if q.size else 0.0)
            c = 1.0 / float(lim(np.array([c]))[0])
            Pu = Pu * c
            q = q * c
            cs *= c
        self.D = self.D * dv
        self.E = self.E * er
        self.obj_scale *= cs
        self._pscale_unit = self.D[self._J_cols[self._pa]] * self.D[self._J_cols[self._pb]]
        self._apply_scales()

    def calibrate(self, xbar: FloatArray, *, equilibrate: int = 0) -> None:
        """Fix the row and objective scales from a linearization at ``xbar`` (called once at setup).

        Per constraint kind, ``E`` divides by the largest ``|J_ij D_j|`` of the kind's rows (unless
        the NLP fixes the kind's factor); the objective factor makes the largest Hessian entry 1
        (unless fixed by the problem's ``Scaling.objective``). ``equilibrate > 0`` then runs that
        many Ruiz passes on top (:meth:`equilibrate`).
        """
        self.E[:] = 1.0
        self.obj_scale = 1.0
        self._apply_scales()
        self.linearize(xbar)
        absA = np.abs(self.A_data)
        rowmax = np.zeros(self.nlp.n_con)
        np.maximum.at(rowmax, self.A_pattern.rows, absA)
        off = self._lin_gain == 0.0    # rows switched off: scaled as if on, so switching is a value change
        if off.any():
            np.maximum.at(rowmax, self._lin_rows[off], np.abs(self._lin_vals[off] * self.D[self._lin_cols[off]]))
        rows_layout = self.nlp.rows
        for kind, fixed in self.nlp.row_kind_scale.items():
            idx = rows_layout.index(kind).ravel()
            if fixed is not None:
                self.E[idx] = fixed
            else:
                mx = float(rowmax[idx].max()) if idx.size else 0.0
                self.E[idx] = 1.0 / mx if mx > 0.0 else 1.0
        obj = getattr(self.nlp, "objective_scale", None)
        if obj is None:
            pmax = float(np.max(np.abs(self.P_data))) if self.P_data.size else 0.0
            self.obj_scale = 1.0 / pmax if pmax > 0.0 else 1.0
        else:
            self.obj_scale = float(obj)
        self._apply_scales()
        self._scaled = True
        self.linearize(xbar)
        if equilibrate > 0:
            self.equilibrate(equilibrate)
            self.linearize(xbar)

    # ------------------------------------------------------------- the tick
    @staticmethod
    def _evaluate(blocks: list[KernelBlock], xbar: FloatArray, values: FloatArray, data: FloatArray) -> None:
        """Gather, evaluate and scatter every block: values into ``values``, Jacobians into ``data``."""
        for b in blocks:
            TK.gather_points_compact(xbar, b.zdata, b.gk, b.ge, b.gj, b.gc, b.Z)
            b.kernel.value_nodes_into(b.Z, b.theta, b.OUT)
            TK.accumulate_rows(values, b.rows, b.rcoef, b.OUT)
            if b.kernel.nnz:
                b.kernel.jac_nodes_into(b.Z, b.theta, b.JOUT)
                TK.accumulate_entries_compact(data, b.ek, b.ee, b.ep, b.em, b.JOUT)

    def linearize(self, xbar: FloatArray) -> None:
        """Evaluate all kernel blocks at ``xbar`` and write ``P, q, A, l, u`` in place."""
        nlp = self.nlp
        g = self.g
        g[:] = 0.0
        TK.coo_matvec_add(self._lin_rows, self._lin_cols, self._lin_vals, xbar, g)
        np.copyto(self.A_data, self._A_const)
        self._evaluate(self._con_block_list, xbar, g, self.A_data)
        K.bounds_delta(nlp.lo, nlp.hi, g, self.E, INF, self.l, self.u)
        if self._step_rows.shape[0]:
            K.step_limits_into(self._step_rows, self._step_size, self.E, self.l, self.u)
        # cost: weighted residuals, their Jacobian, the Gauss-Newton Hessian and the gradient
        rho = self.rho
        np.copyto(rho, nlp.res_offset)
        rr, rc, rv = self._res_lin
        TK.coo_matvec_add(rr, rc, rv, xbar, rho)
        np.copyto(self._J, self._J_const)
        self._evaluate(self._res_blocks, xbar, rho, self._J)
        rho *= nlp.res_weight
        K.weight_entries(self._J, self._J_rows, nlp.res_weight)
        K.gauss_newton_hessian(self._J, self._pa, self._pb, self._ppos, self._pscale, self._reg_pos, self.reg,
                               self._P_new, self._prox)
        self.P_changed = bool(K.copy_if_changed(self._P_new, self.P_data))
        K.gauss_newton_gradient(self._J_rows, self._J_cols, self._J, rho, self._qscale, self.q)
        if self._has_lin:   # the linear cost term (exact penalties): a constant gradient
            self.q += self._lin_q
            self._lin_value = float(nlp.lin_cost @ xbar)

    def freeze_matrix(self) -> None:
        """Record the current ``A`` as the matrix the backend holds."""
        self._A_ref_max = float(K.copy_abs_max(self.A_data, self.A_ref))

    def drift_and_adjoint(self, y: FloatArray, step: FloatArray | None = None) -> float:
        """The drift of the exact Jacobian from the one the backend holds (returned), and
        ``q + (A - A_ref)^T y`` into :attr:`q_corrected`, in one pass over ``A``.

        The gradient correction of the inexact-Jacobian RTI (Bock, Diehl, Wirsching): with the backend
        holding ``A_ref``, the QP ``min 1/2 dx^T P dx + q_c^T dx, l <= A_ref dx <= u`` has the exact
        KKT point of the NLP as its fixed point (at ``dx = 0`` and ``y = y_bar`` stationarity reads
        ``q + A^T y = 0``).

        The drift: without ``step``, the entry measure ``max |A - A_ref| / max |A_ref|``. With
        ``step`` (a step in the scaled QP variables, e.g. the last one shifted to this linearization),
        the error of the held linear model along it, ``max |(A - A_ref) step| / max |A_ref step|``
        (:class:`~rti_tube.control.rti_settings.FrozenJacobian`, ``measure = "step"``): entries of
        variables that the step does not move do not count (decision T7). A step with no effect (``A_ref step = 0``: the first tick, a converged plan) falls back to the
        entry measure; a step that is not finite returns ``inf``. Either way the entry measure is left
        in :attr:`entry_drift` (the step measure's safety net, ``FrozenJacobian.entry_cap``).
        """
        ip, ix = self.A_pattern.indptr, self.A_pattern.indices
        den = self._A_ref_max
        if step is not None:
            r, num = K.drift_along_step(ip, ix, self.A_data, self.A_ref, y, self.q, self.q_corrected, step,
                                        self._r_err, self._r_ref)
            self.entry_drift = float(num) / den if den > 0.0 else float(num)
            if r != r:
                return math.inf
            return float(r) if r >= 0.0 else self.entry_drift
        num = float(K.drift_and_adjoint(ip, ix, self.A_data, self.A_ref, y, self.q, self.q_corrected))
        self.entry_drift = num / den if den > 0.0 else num
        return self.entry_drift

    # ------------------------------------------------------------- helpers
    def set_rows_on(self, rows: IntArray, on: bool) -> bool:
        """Switch the linear rows ``rows`` on (their coefficients) or off (zeros), in place; whether any changed.

        For rows of constant linear entries only (no kernel block writes into them). The pattern is
        unchanged; the entries change in ``A_data``, the constant part and ``A_ref``, and a backend
        holding the old matrix must be given ``A_ref`` again (a refactorization).
        """
        ent = np.flatnonzero(np.isin(self._lin_rows, rows))
        g = 1.0 if on else 0.0
        if ent.size == 0 or np.all(self._lin_gain[ent] == g):
            return False
        self._lin_gain[ent] = g
        pos = self._lin_pos[ent]
        val = g * self._lin_vals[ent] * self.E[self._lin_rows[ent]] * self.D[self._lin_cols[ent]]
        self._A_const[pos] = val
        self.A_data[pos] = val
        self.A_ref[pos] = val     # what the backend will hold once given A_ref (QPIteration.set_input_window)
        self._A_ref_max = float(np.max(np.abs(self.A_ref))) if self.A_ref.size else 0.0
        return True

    def update_bounds(self) -> None:
        """Rewrite ``l, u`` from the NLP bounds and the stored ``g`` (after a change of data only)."""
        K.bounds_delta(self.nlp.lo, self.nlp.hi, self.g, self.E, INF, self.l, self.u)
        if self._step_rows.shape[0]:
            K.step_limits_into(self._step_rows, self._step_size, self.E, self.l, self.u)

    def unscale_step(self, dxt: FloatArray, out: FloatArray) -> None:
        """``out = D dxt``."""
        K.scale_into(dxt, self.D, out)

    def cost(self) -> float:
        """Cost at the last linearization point."""
        return float(self.rho @ self.rho) + (self._lin_value if self._has_lin else 0.0)

    def dense_qp(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(P_full, q, A, l, u)`` as dense arrays (for checks; allocates)."""
        Pu = self.P.toarray()
        Pf = Pu + np.triu(Pu, 1).T
        return Pf, self.q.copy(), self.A.toarray(), self.l.copy(), self.u.copy()

    def multipliers(self, y: FloatArray) -> FloatArray:
        """NLP multipliers ``lambda = E y / s`` of ``g`` from the scaled QP dual ``y``."""
        return self.E * y / self.obj_scale

    def scaled_matrices(self) -> tuple[sps.csc_matrix, sps.csc_matrix]:
        return self.P, self.A
