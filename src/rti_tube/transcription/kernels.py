"""In-place numba kernels of the per-tick linearization (gather, scatter, sparse products).

These loops are the whole per-tick work outside the model kernels and the QP solver. They
write into preallocated arrays through index maps computed once at setup and allocate
nothing. Index value ``-1`` means "no target".
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["gather_points", "accumulate_rows", "accumulate_entries", "coo_matvec_add", "bounds_delta",
           "gauss_newton_hessian", "gauss_newton_gradient", "take_into", "scale_into", "weight_entries",
           "copy_if_changed", "adjoint_correction", "relative_drift"]


@njit(cache=True, nogil=True)
def gather_points(xbar, zidx, zcoef, zdata, Z):  # pragma: no cover - numba
    """``Z[k, e] = zdata[k, e] + sum_T zcoef[k, e, T] * xbar[zidx[k, e, T]]`` (node points of a block)."""
    K, nz, T = zidx.shape
    for k in range(K):
        for e in range(nz):
            v = zdata[k, e]
            for t in range(T):
                j = zidx[k, e, t]
                if j >= 0:
                    v += zcoef[k, e, t] * xbar[j]
            Z[k, e] = v


@njit(cache=True, nogil=True)
def accumulate_rows(g, rows, rcoef, OUT):  # pragma: no cover - numba
    """``g[rows[k, j]] += rcoef[k, j] * OUT[k, j]`` (kernel values into constraint/residual rows)."""
    K, r = rows.shape
    for k in range(K):
        for j in range(r):
            i = rows[k, j]
            if i >= 0:
                g[i] += rcoef[k, j] * OUT[k, j]


@njit(cache=True, nogil=True)
def accumulate_entries(data, pos, mult, JOUT):  # pragma: no cover - numba
    """``data[pos[k, e, t]] += mult[k, e, t] * JOUT[k, e]`` (kernel Jacobians into CSC/COO data)."""
    K, ne, T = pos.shape
    for k in range(K):
        for e in range(ne):
            v = JOUT[k, e]
            for t in range(T):
                p = pos[k, e, t]
                if p >= 0:
                    data[p] += mult[k, e, t] * v


@njit(cache=True, nogil=True)
def coo_matvec_add(rows, cols, vals, x, out):  # pragma: no cover - numba
    """``out[rows] += vals * x[cols]``."""
    for k in range(rows.shape[0]):
        out[rows[k]] += vals[k] * x[cols[k]]


@njit(cache=True, nogil=True)
def bounds_delta(lo, hi, g, row_scale, big, l, u):  # pragma: no cover - numba
    """Bounds of the delta QP: ``l = E (lo - g)``, ``u = E (hi - g)``; infinite bounds stay at ``-+big``."""
    for i in range(g.shape[0]):
        if lo[i] <= -big:
            l[i] = -big
        else:
            l[i] = row_scale[i] * (lo[i] - g[i])
        if hi[i] >= big:
            u[i] = big
        else:
            u[i] = row_scale[i] * (hi[i] - g[i])


@njit(cache=True, nogil=True)
def gauss_newton_hessian(Jdata, pa, pb, ppos, pscale, reg_pos, reg, Pdata):  # pragma: no cover - numba
    """``P = 2 J^T J`` on a fixed pattern (``P[ppos[k]] += 2 pscale[k] J[pa[k]] J[pb[k]]``) plus ``reg`` on the diagonal."""
    for k in range(Pdata.shape[0]):
        Pdata[k] = 0.0
    for k in range(ppos.shape[0]):
        Pdata[ppos[k]] += 2.0 * pscale[k] * Jdata[pa[k]] * Jdata[pb[k]]
    for k in range(reg_pos.shape[0]):
        Pdata[reg_pos[k]] += reg


@njit(cache=True, nogil=True)
def weight_entries(Jdata, rows, w):  # pragma: no cover - numba
    """``Jdata[k] *= w[rows[k]]`` (square-root weights of the residual rows)."""
    for k in range(Jdata.shape[0]):
        Jdata[k] *= w[rows[k]]


@njit(cache=True, nogil=True)
def copy_if_changed(src, dst):  # pragma: no cover - numba
    """Copy ``src`` into ``dst``; return True if any entry differed."""
    changed = False
    for k in range(src.shape[0]):
        if dst[k] != src[k]:
            dst[k] = src[k]
            changed = True
    return changed


@njit(cache=True, nogil=True)
def gauss_newton_gradient(rows, cols, Jdata, rho, col_scale, q):  # pragma: no cover - numba
    """``q = D 2 J^T rho`` for a residual Jacobian in COO form."""
    for k in range(q.shape[0]):
        q[k] = 0.0
    for k in range(rows.shape[0]):
        q[cols[k]] += 2.0 * Jdata[k] * rho[rows[k]]
    for k in range(q.shape[0]):
        q[k] *= col_scale[k]


@njit(cache=True, nogil=True)
def take_into(src, idx, out):  # pragma: no cover - numba
    """``out[i] = src[idx[i]]``, or 0 where ``idx[i] < 0`` (shifts of primal and dual plans)."""
    for i in range(idx.shape[0]):
        j = idx[i]
        out[i] = src[j] if j >= 0 else 0.0


@njit(cache=True, nogil=True)
def scale_into(x, s, out):  # pragma: no cover - numba
    """``out = s * x`` elementwise."""
    for i in range(x.shape[0]):
        out[i] = s[i] * x[i]


@njit(cache=True, nogil=True)
def adjoint_correction(indptr, indices, A_exact, A_ref, y, q):  # pragma: no cover - numba
    """``q += (A_exact - A_ref)^T y`` for CSC data on one pattern (inexact-Jacobian RTI gradient)."""
    for j in range(indptr.shape[0] - 1):
        acc = 0.0
        for p in range(indptr[j], indptr[j + 1]):
            acc += (A_exact[p] - A_ref[p]) * y[indices[p]]
        q[j] += acc


@njit(cache=True, nogil=True)
def relative_drift(A_exact, A_ref):  # pragma: no cover - numba
    """``max |A_exact - A_ref| / max |A_ref|``."""
    num = 0.0
    den = 0.0
    for p in range(A_ref.shape[0]):
        d = abs(A_exact[p] - A_ref[p])
        if d > num:
            num = d
        a = abs(A_ref[p])
        if a > den:
            den = a
    return num / den if den > 0.0 else num
