"""The supervisor's per-tick evaluations of the ancillary law and the tube, into preallocated buffers.

:class:`TickLaw` evaluates what Algorithm 1 needs at every tick -- the output error, the IDA-PBC
law ``u_ida`` (eq. 24/34), ``H_d`` (eq. 22), the tube terms of the width update (eq. 25), the
sampled tube's measured width and the width the plan promises for the next node (F3.3) -- with
the generated numba kernels called directly on one preallocated node point. The results equal
those of :meth:`IdaPbcDesign.u_ida`, :meth:`IdaPbcDesign.H_d`,
:meth:`Transcription.measured_width` and :meth:`Transcription.planned_widths` (``[1]``), which
validate their arguments and allocate a point per call; nothing here allocates per tick.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from .._typing import FloatArray

__all__ = ["TickLaw"]


@njit(cache=True, nogil=True)
def pack_state_into(z, x, n, off_q, off_dq, alpha, i_alpha, c, i_c, r, off_r, dtil, off_dtil):  # pragma: no cover
    """The node point of the state ``x = (q, dq)`` with ``alpha, c, r, dtil`` (everything else 0), into ``z``."""
    z[:] = 0.0
    for i in range(n):
        z[off_q + i] = x[i]
        z[off_dq + i] = x[n + i]
    z[i_alpha] = alpha
    z[i_c] = c
    for i in range(r.shape[0]):
        z[off_r + i] = r[i]
    for i in range(dtil.shape[0]):
        z[off_dtil + i] = dtil[i]


@njit(cache=True, nogil=True)
def midpoint_into(a, b, out):  # pragma: no cover - numba
    """``out = (a + b) * 0.5`` (the mean of a first-order hold's ramp over the period)."""
    for i in range(out.shape[0]):
        out[i] = (a[i] + b[i]) * 0.5


@njit(cache=True, nogil=True)
def max_abs_diff(a, b):  # pragma: no cover - numba
    """``max_i |a_i - b_i|`` (NaN if a difference is NaN), without a temporary."""
    m = 0.0
    for i in range(a.shape[0]):
        v = abs(a[i] - b[i])
        if v != v:
            return v
        if v > m:
            m = v
    return m


@njit(cache=True, nogil=True)
def quad_width(x, qs, P):  # pragma: no cover - numba
    """``sqrt(max(e^T P e, 0))`` with ``e = x - (qs, 0)``: the sampled tube's norm (F2)."""
    n2 = x.shape[0]
    n = qs.shape[0]
    s = 0.0
    for i in range(n2):
        ei = x[i] - (qs[i] if i < n else 0.0)
        acc = 0.0
        for j in range(n2):
            ej = x[j] - (qs[j] if j < n else 0.0)
            acc += P[i, j] * ej
        s += ei * acc
    return math.sqrt(s) if s > 0.0 else 0.0


@njit(cache=True, nogil=True)
def node_width(plan, iq, idq, qs, P, width1, b_mis, cols0, cols1):  # pragma: no cover - numba
    """``sqrt(W(x_plan,1 - x*_1)) + width_1 + b_mismatch . zeta_0``: the promised width at node 1 (F3.3, F3.4).

    ``iq``, ``idq``: the plan's indices of ``q`` and ``dq`` at node 1; ``cols0``, ``cols1``: those of the
    mismatch velocities at nodes 0 and 1 (``zeta_0 = max(|dq_0|, |dq_1|)`` on them).
    """
    n = iq.shape[0]
    s = 0.0
    for i in range(2 * n):
        vi = plan[iq[i]] - qs[i] if i < n else plan[idq[i - n]]
        acc = 0.0
        for j in range(2 * n):
            vj = plan[iq[j]] - qs[j] if j < n else plan[idq[j - n]]
            acc += P[i, j] * vj
        s += vi * acc
    w = (math.sqrt(s) if s > 0.0 else 0.0) + width1
    for k in range(cols0.shape[0]):
        a = abs(plan[cols0[k]])
        b = abs(plan[cols1[k]])
        w += b_mis[k] * (a if a > b else b)
    return w


class TickLaw:
    """Fused, allocation-free evaluations of Algorithm 1's law and tube terms for one supervisor.

    Parameters
    ----------
    model : MechanicalModel
    design : IdaPbcDesign, optional
        The ancillary law; without it only :meth:`output_error` is available.
    transcription : Transcription, optional
        The controller's transcription: with the sampled tube (F3) :meth:`measured_width` and
        :meth:`promised_width` use its tube.
    """

    def __init__(self, model: Any, design: Any = None, transcription: Any = None) -> None:
        self.model = model
        self.design = design
        lay = model.layout
        self.n, self.m, self.ny = model.n, model.m, model.ny
        self._z = np.zeros(lay.size)
        self._off_q, self._off_dq = lay.q.start, lay.dq.start
        self._i_alpha, self._i_c = int(lay.alpha), int(lay.c)
        self._off_r, self._off_dtil = lay.r.start, lay.dtil.start
        self._zero_r = np.zeros(self.ny)
        self._zero_d = np.zeros(self.n)
        self._y = np.zeros(self.ny)
        self._H = np.zeros(1)
        self._terms = np.zeros(3)
        self._qs = np.zeros(self.n)
        self.u = np.zeros(self.m)
        self._tr = transcription
        self._sampled = transcription is not None and getattr(transcription, "sampled", None) is not None
        if self._sampled:
            tr = transcription
            st = tr.sampled
            self._P = np.ascontiguousarray(st.tube.P, dtype=np.float64)
            self._width1 = float(st.width[1]) if st.width.shape[0] > 1 else 0.0
            cols = np.asarray(st.mismatch_cols, dtype=np.int64) - self.n
            dq0, dq1 = tr.var.at("dq", 0), tr.var.at("dq", min(1, tr.N - 1))
            self._cols0 = np.ascontiguousarray(dq0[cols], dtype=np.int64)
            self._cols1 = np.ascontiguousarray(dq1[cols], dtype=np.int64)
            self._b_mis = np.ascontiguousarray(st.b_mismatch, dtype=np.float64).reshape(-1)
            node = min(1, tr.N - 1)
            self._iq1 = np.ascontiguousarray(tr.var.at("q", node), dtype=np.int64)
            self._idq1 = np.ascontiguousarray(tr.var.at("dq", node), dtype=np.int64)

    def _pack(self, x: FloatArray, alpha: float, c: float, r: FloatArray | None, dtil: FloatArray | None) -> FloatArray:
        pack_state_into(self._z, x, self.n, self._off_q, self._off_dq, float(alpha), self._i_alpha, float(c),
                        self._i_c, self._zero_r if r is None else r, self._off_r,
                        self._zero_d if dtil is None else dtil, self._off_dtil)
        return self._z

    def output_error(self, x: FloatArray, y_d: FloatArray) -> float:
        """``|y_d - y(q)|_inf`` (Algorithm 1's switching error)."""
        z = self._pack(x, 0.0, 0.0, None, None)
        self.model.kernels.output.value_into(z, self.model.theta, self._y)
        return float(max_abs_diff(y_d, self._y))

    def u_ida(self, x: FloatArray, alpha: float, c: float, r: FloatArray, dtil: FloatArray | None) -> FloatArray:
        """The exact law ``u_ida(x; alpha, c, r, dtil)`` (eq. 24/34) into :attr:`u` (returned; overwritten next call)."""
        d = self.design
        d.kernels.u_ida_exact.value_into(self._pack(x, alpha, c, r, dtil), d.theta, self.u)
        return self.u

    def H_d(self, x: FloatArray, r: FloatArray, dtil: FloatArray | None) -> float:
        """``H_d(x; r, dtil)`` [J] (eq. 22)."""
        d = self.design
        d.kernels.H_d.value_into(self._pack(x, 0.0, 0.0, r, dtil), d.theta, self._H)
        return float(self._H[0])

    def tube_terms(self, x: FloatArray, r: FloatArray, dtil: FloatArray | None) -> FloatArray:
        """The design's ``tube_terms`` at ``x`` (``alpha = c = 0``), shape (3,) (overwritten next call)."""
        d = self.design
        d.kernels.tube_terms.value_into(self._pack(x, 0.0, 0.0, r, dtil), d.theta, self._terms)
        return self._terms

    def _q_star(self, r: FloatArray, dtil: FloatArray | None) -> FloatArray:
        d = self.design
        z = self._pack(self._zero_d_state(), 0.0, 0.0, r, dtil)
        d.kernels.q_star.value_into(z, d.theta, self._qs)
        return self._qs

    def _zero_d_state(self) -> FloatArray:
        zs = getattr(self, "_zx", None)
        if zs is None:
            zs = self._zx = np.zeros(2 * self.n)
        return zs

    def measured_width(self, x: FloatArray, r: FloatArray, dtil: FloatArray | None) -> float:
        """``r_0 = max(sqrt(W(x - x*)), sqrt(max(H_d, 0)))`` (F3.3, :meth:`Transcription.measured_width`)."""
        qs = self._q_star(r, dtil)
        w = quad_width(x, qs, self._P)
        return max(w, math.sqrt(max(self.H_d(x, r, dtil), 0.0)))

    def promised_width(self, plan: FloatArray, r1: FloatArray, dtil: FloatArray | None) -> float:
        """The width the plan promises at node 1 about its target (``Transcription.planned_widths(plan)[1]``, F3.3)."""
        qs = self._q_star(r1, dtil)
        return float(node_width(plan, self._iq1, self._idq1, qs, self._P, self._width1, self._b_mis, self._cols0,
                                self._cols1))
