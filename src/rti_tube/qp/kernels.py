"""In-place numba kernels of the per-tick QP: delta bounds, Gauss-Newton Hessian and gradient, shifts, drift.

They write into preallocated arrays through index maps computed once at setup and allocate
nothing. Index value ``-1`` means "no target".
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["bounds_delta", "step_limits_into", "gauss_newton_hessian", "weight_entries", "copy_if_changed", "gauss_newton_gradient", "take_into", "scale_into", "drift_and_adjoint", "drift_along_step", "shifted_scaled_step", "project_bounds",
           "accept_step"]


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
def step_limits_into(rows, step, row_scale, l, u):  # pragma: no cover - numba
    """A trust region on rows: ``-step_k <= dg_row <= step_k`` on top of their bounds (``l, u`` of the delta QP)."""
    for k in range(rows.shape[0]):
        i = rows[k]
        s = row_scale[i] * step[k]
        if l[i] < -s:
            l[i] = -s
        if u[i] > s:
            u[i] = s
        if l[i] > u[i]:        # a linearization point outside the bounds: the bound itself wins
            l[i] = u[i]


@njit(cache=True, nogil=True)
def gauss_newton_hessian(Jdata, pa, pb, ppos, pscale, reg_pos, reg, Pdata, prox):  # pragma: no cover - numba
    """``P = 2 J^T J`` on a fixed pattern (``P[ppos[k]] += 2 pscale[k] J[pa[k]] J[pb[k]]``) plus ``reg + prox[j]`` on
    the diagonal entry ``reg_pos[j]`` of variable ``j``."""
    for k in range(Pdata.shape[0]):
        Pdata[k] = 0.0
    for k in range(ppos.shape[0]):
        Pdata[ppos[k]] += 2.0 * pscale[k] * Jdata[pa[k]] * Jdata[pb[k]]
    for k in range(reg_pos.shape[0]):
        Pdata[reg_pos[k]] += reg + prox[k]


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
def shift_plan(x, y, shift_x, shift_y, times, xbar, ybar, x_tmp, y_tmp):  # pragma: no cover - numba
    """``xbar``, ``ybar`` = the primal and dual plans ``x``, ``y`` shifted ``times`` times by their shift
    maps (:func:`take_into` once per shift; ``times = 0`` copies): the preparation's shift, one call."""
    for i in range(x.shape[0]):
        xbar[i] = x[i]
    for i in range(y.shape[0]):
        ybar[i] = y[i]
    for _ in range(times):
        for i in range(shift_x.shape[0]):
            j = shift_x[i]
            x_tmp[i] = xbar[j] if j >= 0 else 0.0
        for i in range(x_tmp.shape[0]):
            xbar[i] = x_tmp[i]
        for i in range(shift_y.shape[0]):
            j = shift_y[i]
            y_tmp[i] = ybar[j] if j >= 0 else 0.0
        for i in range(y_tmp.shape[0]):
            ybar[i] = y_tmp[i]


@njit(cache=True, nogil=True)
def predictor_offset(xv, x_pred, x_pre, y_pre, x, y, d):  # pragma: no cover - numba
    """The tangential predictor's feedback, before its gain (T8): ``d[:n] = xv - x_pred`` (the prediction
    error), and the presolve's solution ``x_pre, y_pre`` copied into the plan ``x, y``."""
    for i in range(xv.shape[0]):
        d[i] = xv[i] - x_pred[i]
    for i in range(x.shape[0]):
        x[i] = x_pre[i]
    for i in range(y.shape[0]):
        y[i] = y_pre[i]


@njit(cache=True, nogil=True)
def predictor_place(corr, du, u_idx, x0_idx, xv, x, lo, hi, rows, cols, coef, D, u):  # pragma: no cover - numba
    """The tangential predictor's feedback, after its gain (T8): ``corr += du`` (the presolve's first input
    moved by ``G d``) into the plan's first input, the measured ``xv`` into its first node, the input
    clipped to its bound rows (:func:`project_bounds`, always), and that input into ``u``."""
    for i in range(corr.shape[0]):
        corr[i] += du[i]
        x[u_idx[i]] = corr[i]
    for i in range(x0_idx.shape[0]):
        x[x0_idx[i]] = xv[i]
    project_bounds(x, lo, hi, rows, cols, coef, D, -1.0)
    for i in range(u_idx.shape[0]):
        u[i] = x[u_idx[i]]


@njit(cache=True, nogil=True)
def keep_plan_inputs(plan, idx_u, idx_aux, k_m, k_a, out):  # pragma: no cover - numba
    """The plan's applied inputs ``k_m u_i + k_a u_aux_i`` (``u_i`` alone when ``idx_aux`` is empty) into the
    rows of ``out`` (shape ``(L, m)``, ``L m = len(idx_u)``); whether all of them are finite."""
    m = out.shape[1]
    aux = idx_aux.shape[0] > 0
    finite = True
    for k in range(idx_u.shape[0]):
        v = plan[idx_u[k]]
        if aux:
            a = v * k_m
            b = plan[idx_aux[k]] * k_a
            v = a + b
        out[k // m, k % m] = v
        if not math.isfinite(v):
            finite = False
    return finite


@njit(cache=True, nogil=True)
def copy_abs_max(src, dst):  # pragma: no cover - numba
    """``dst = src``; returns ``max |src|`` (0 for an empty array; NaN propagates, as ``np.max``)."""
    mx = 0.0
    for i in range(src.shape[0]):
        v = src[i]
        dst[i] = v
        a = abs(v)
        if a > mx or a != a:
            mx = a
    return mx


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
def drift_along_step(indptr, indices, A_exact, A_ref, y, q, out, s, r_err, r_ref):  # pragma: no cover - numba
    """:func:`drift_and_adjoint` and, in the same pass, the linear-model error along the step ``s``:
    ``r_err = (A_exact - A_ref) s`` and ``r_ref = A_ref s`` (row vectors, overwritten). Returns
    ``(ratio, num)``: ``ratio = max |r_err| / max |r_ref|`` (``-1.0`` when ``A_ref s = 0``, no step to
    measure along; ``inf`` when a product is not finite: a step or a matrix that is not) and
    ``num = max |A_exact - A_ref|`` (the entry measure's numerator).
    """
    for i in range(r_err.shape[0]):
        r_err[i] = 0.0
        r_ref[i] = 0.0
    num_entry = 0.0
    for j in range(indptr.shape[0] - 1):
        acc = 0.0
        sj = s[j]
        for p in range(indptr[j], indptr[j + 1]):
            ar = A_ref[p]
            d = A_exact[p] - ar
            i = indices[p]
            acc += d * y[i]
            r_ref[i] += ar * sj
            if d != 0.0:        # the constant entries (most of them) add nothing to the error
                r_err[i] += d * sj
                if abs(d) > num_entry:
                    num_entry = abs(d)
        out[j] = q[j] + acc
    num = 0.0
    den = 0.0
    for i in range(r_err.shape[0]):
        a = abs(r_err[i])
        b = abs(r_ref[i])
        if not (math.isfinite(a) and math.isfinite(b)):
            return math.inf, num_entry
        if a > num:
            num = a
        if b > den:
            den = b
    if not den > 0.0:
        return -1.0, num_entry
    return num / den, num_entry


@njit(cache=True, nogil=True)
def shifted_scaled_step(dx, shift, D, out):  # pragma: no cover - numba
    """``out[i] = dx[shift[i]] / D[i]``: the last QP step moved to the shifted plan's nodes, in the scaled
    QP variables (``shift`` the plan's shift map, ``VariableLayout.shift_map``: every entry a valid index)."""
    for i in range(out.shape[0]):
        out[i] = dx[shift[i]] / D[i]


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
def accept_step(xbar, dx, xs, ys, max_step, x, y, lo, hi, rows, cols, coef, D, tol):  # pragma: no cover - numba
    """The acceptance of a QP step in one pass (R3): ``x = xbar + dx``; accepted when ``x`` and the dual
    ``ys`` are finite and ``max |xs| <= max_step`` (``xs`` the scaled step; NaN is not accepted). An
    accepted step copies ``ys`` into ``y`` and projects ``x`` onto its single-variable bound rows
    (:func:`project_bounds` with ``tol``). Returns whether the step was accepted; ``x`` holds
    ``xbar + dx`` either way.
    """
    ok = True
    for i in range(x.shape[0]):
        v = xbar[i] + dx[i]
        x[i] = v
        if not math.isfinite(v):
            ok = False
    for i in range(ys.shape[0]):
        if not math.isfinite(ys[i]):
            ok = False
    for i in range(xs.shape[0]):
        a = abs(xs[i])
        if not a <= max_step:
            ok = False
            break
    if not ok:
        return False
    for i in range(ys.shape[0]):
        y[i] = ys[i]
    project_bounds(x, lo, hi, rows, cols, coef, D, tol)
    return True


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
