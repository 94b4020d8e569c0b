"""In-place numba kernels of the per-tick QP: delta bounds, Gauss-Newton Hessian and gradient, shifts, drift.

They write into preallocated arrays through index maps computed once at setup and allocate
nothing. Index value ``-1`` means "no target".
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["bounds_delta", "gauss_newton_hessian", "weight_entries", "copy_if_changed", "gauss_newton_gradient", "take_into", "scale_into", "drift_and_adjoint", "project_bounds"]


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
def drift_and_adjoint(indptr, indices, A_exact, A_ref, y, q, out):  # pragma: no cover - numba
    """``out = q + (A_exact - A_ref)^T y`` and ``max |A_exact - A_ref|`` for CSC data on one pattern, one pass."""
    num = 0.0
    for j in range(indptr.shape[0] - 1):
        acc = 0.0
        for p in range(indptr[j], indptr[j + 1]):
            d = A_exact[p] - A_ref[p]
            acc += d * y[indices[p]]
            if abs(d) > num:
                num = abs(d)
        out[j] = q[j] + acc
    return num


@njit(cache=True, nogil=True)
def _clipped(x, lo, hi, rows, cols, coef, k):  # pragma: no cover - numba
    """``x[cols[k]]`` clipped to its bound row ``lo <= coef x <= hi`` (either sign of ``coef``)."""
    a = lo[rows[k]] / coef[k]
    b = hi[rows[k]] / coef[k]
    if a > b:
        a, b = b, a
    v = x[cols[k]]
    w = v if v <= b else b
    return w if w >= a else a


@njit(cache=True, nogil=True)
def project_bounds(x, lo, hi, rows, cols, coef, D, tol):  # pragma: no cover - numba
    """Clip ``x[cols]`` to the single-variable bound rows ``lo[rows] <= coef x[cols] <= hi[rows]``, in place.

    With ``tol >= 0``, nothing changes unless some entry violates its bound by more than ``tol``
    typical magnitudes (``|x - clip(x)| / D > tol``); ``tol < 0`` always clips. Returns whether ``x``
    was changed.
    """
    if tol >= 0.0:
        worst = 0.0
        for k in range(rows.shape[0]):
            d = abs(x[cols[k]] - _clipped(x, lo, hi, rows, cols, coef, k)) / D[cols[k]]
            if d > worst:
                worst = d
        if worst <= tol:
            return False
    for k in range(rows.shape[0]):
        x[cols[k]] = _clipped(x, lo, hi, rows, cols, coef, k)
    return True
