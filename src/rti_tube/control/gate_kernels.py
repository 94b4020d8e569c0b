"""The measurement gate's compiled kernels (numba, ``cache=True``; allocation-free per tick).

The checks of :mod:`rti_tube.control.gate` (docs/robustness.md R1) on preallocated buffers: the
envelope (test 2), the consistency thresholds (test 3, with the declared bounds of
:mod:`rti_tube.control.gate_bounds`), the innovation ratios of the sensor's history (test 4), the
stale-sample test (5), and the model's prediction: the node point packed for the model's kernels, a
small dense solve for the acceleration and the classical Runge-Kutta stages.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__: list[str] = []


@njit(cache=True, nogil=True)
def _inside(x, q_max, dq_max, n, on):  # pragma: no cover - numba
    """``x`` finite and, with ``on``, ``|q_i| <= q_max_i`` and ``|dq_i| <= dq_max_i``."""
    for i in range(n):
        a = x[i]
        b = x[n + i]
        if not (np.isfinite(a) and np.isfinite(b)):
            return False
        if on and (abs(a) > q_max[i] or abs(b) > dq_max[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def _thresholds_into(thr, accel, noise, T, h, n, decl, meas1, Gf, force, dtil, has_d, Gm, xa, xb, margin):  # pragma: no cover - numba
    """The consistency threshold of each state component after ``T`` seconds of prediction, into ``thr``.

    The larger of the heuristic (positions ``accel T^2 / 2 + noise``, velocities ``accel T + noise``)
    and, with ``decl``, ``margin`` times the declared bound: ``meas1 + g (Gf (force + |dtil|) + Gm
    max(|xa|, |xb|))``, ``g = (T/h)^2`` for positions and ``T/h`` for velocities (the one-period
    response of a force grown as a double integrator's over a longer prediction).
    """
    g = T / h
    for i in range(2 * n):
        a = accel[i if i < n else i - n]
        t_h = (0.5 * T * T * a if i < n else T * a) + noise[i]
        if decl:
            s = 0.0
            for c in range(n):
                f = force[c]
                if has_d:
                    f += abs(dtil[c])
                s += Gf[i, c] * f
            for k in range(2 * n):
                v = abs(xa[k])
                w = abs(xb[k])
                s += Gm[i, k] * (v if v > w else w)
            d = margin * (meas1[i] + s * (g * g if i < n else g))
            thr[i] = d if d > t_h else t_h
        else:
            thr[i] = t_h


@njit(cache=True, nogil=True)
def _ratio_to(x, ref, thr):  # pragma: no cover - numba
    """``max_i |x_i - ref_i| / thr_i`` (NaN counts as above every bound)."""
    r = 0.0
    for i in range(x.shape[0]):
        v = abs(x[i] - ref[i]) / thr[i]
        if not v <= r:
            r = v
    return r


@njit(cache=True, nogil=True)
def _diff_ratio(a, b, thr):  # pragma: no cover - numba
    """``max_i |a_i - b_i| / thr_i``: how much an innovation changed over one period, in thresholds."""
    r = 0.0
    for i in range(a.shape[0]):
        v = abs(a[i] - b[i]) / thr[i]
        if not v <= r:
            r = v
    return r


@njit(cache=True, nogil=True)
def _moved(x, y, noise):  # pragma: no cover - numba
    """Whether ``|x_i - y_i| > noise_i`` for some component (the prediction moved beyond the noise)."""
    for i in range(x.shape[0]):
        if abs(x[i] - y[i]) > noise[i]:
            return True
    return False


@njit(cache=True, nogil=True)
def _sub_into(out, a, b):  # pragma: no cover - numba
    for i in range(out.shape[0]):
        out[i] = a[i] - b[i]


@njit(cache=True, nogil=True)
def _solve_into(A, b, n, work, out):  # pragma: no cover - numba
    """``out = A^-1 b`` for a small dense ``A`` (row-major, flat, length n*n) by Gaussian elimination
    with partial pivoting on a copy in ``work`` (length n*n + n). Returns False if ``A`` is singular."""
    for i in range(n * n):
        work[i] = A[i]
    for i in range(n):
        work[n * n + i] = b[i]
    for c in range(n):
        p = c
        best = abs(work[c * n + c])
        for r in range(c + 1, n):
            v = abs(work[r * n + c])
            if v > best:
                best = v
                p = r
        if not best > 0.0:
            return False
        if p != c:
            for j in range(n):
                t = work[c * n + j]
                work[c * n + j] = work[p * n + j]
                work[p * n + j] = t
            t = work[n * n + c]
            work[n * n + c] = work[n * n + p]
            work[n * n + p] = t
        for r in range(c + 1, n):
            f = work[r * n + c] / work[c * n + c]
            if f != 0.0:
                for j in range(c, n):
                    work[r * n + j] -= f * work[c * n + j]
                work[n * n + r] -= f * work[n * n + c]
    for r in range(n - 1, -1, -1):
        s = work[n * n + r]
        for j in range(r + 1, n):
            s -= work[r * n + j] * out[j]
        out[r] = s / work[r * n + r]
    return True


@njit(cache=True, nogil=True)
def _model_point_into(z, x, n, q0, dq0, ddq0, u0, u, d0, dtil, it, t):  # pragma: no cover - numba
    """The model's node point of the state ``x = (q, dq)``, ``ddq = 0``, input ``u``, estimate ``dtil`` and time
    ``t`` into ``z`` (the other slots are left as they are)."""
    for i in range(n):
        z[q0 + i] = x[i]
        z[dq0 + i] = x[n + i]
        z[ddq0 + i] = 0.0
        z[d0 + i] = dtil[i]
    for i in range(u.shape[0]):
        z[u0 + i] = u[i]
    z[it] = t


@njit(cache=True, nogil=True)
def _state_rate_into(mass, bias, n, work, acc, x, out):  # pragma: no cover - numba
    """``out = (dq, M^-1 (-bias))`` from the evaluated mass matrix and ``bias = res(q, dq, ddq = 0)``."""
    for i in range(n):
        bias[i] = -bias[i]
    ok = _solve_into(mass, bias, n, work, acc)
    for i in range(n):
        out[i] = x[n + i]
        out[n + i] = acc[i]
    return ok


@njit(cache=True, nogil=True)
def _rk4_stage_into(xs, x, k, c):  # pragma: no cover - numba
    """``xs = k * c + x`` (the point of the next Runge-Kutta stage)."""
    for i in range(xs.shape[0]):
        xs[i] = k[i] * c + x[i]


@njit(cache=True, nogil=True)
def _rk4_combine(k, c6, x):  # pragma: no cover - numba
    """``x += ((k0 + 2 (k1 + k2)) + k3) * c6`` (``c6 = dt / 6``), in the order of the original in-place steps."""
    for i in range(x.shape[0]):
        k1 = (k[1, i] + k[2, i]) * 2.0
        x[i] += ((k[0, i] + k1) + k[3, i]) * c6
