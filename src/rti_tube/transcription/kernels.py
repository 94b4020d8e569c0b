"""In-place numba kernels that evaluate a transcription's kernel blocks (gather node points, scatter values).

They write into preallocated arrays through index maps computed once at setup and allocate
nothing. Index value ``-1`` means "no target". The QP arithmetic on top of them (bounds,
Gauss-Newton Hessian and gradient, shifts) is :mod:`rti_tube.qp.kernels`.
"""

from __future__ import annotations

from numba import njit

__all__ = ["gather_points", "accumulate_rows", "coo_matvec_add", "node_times_into", "window_rows_into", "gather_points_compact", "accumulate_entries_compact"]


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
def coo_matvec_add(rows, cols, vals, x, out):  # pragma: no cover - numba
    """``out[rows] += vals * x[cols]``."""
    for k in range(rows.shape[0]):
        out[rows[k]] += vals[k] * x[cols[k]]


@njit(cache=True, nogil=True)
def node_times_into(node_times, nodes, t_offset, zdata, col):  # pragma: no cover - numba
    """``zdata[k, col] = node_times[nodes[k]] + t_offset`` (the time slot of a block's node points)."""
    for k in range(nodes.shape[0]):
        zdata[k, col] = node_times[nodes[k]] + t_offset


@njit(cache=True, nogil=True)
def window_rows_into(values, k0, out):  # pragma: no cover - numba
    """``out[i] = values[clip(k0 + i, 0, K - 1)]`` (a window of samples, held beyond both ends)."""
    K = values.shape[0]
    for i in range(out.shape[0]):
        j = k0 + i
        if j > K - 1:
            j = K - 1
        if j < 0:
            j = 0
        for c in range(out.shape[1]):
            out[i, c] = values[j, c]


@njit(cache=True, nogil=True)
def gather_points_compact(xbar, zdata, gk, ge, gj, gc, Z):  # pragma: no cover - numba
    """:func:`gather_points` over the present terms only: ``Z = zdata``, then ``Z[gk, ge] += gc * xbar[gj]``.

    The terms come in the order of :func:`gather_points` (node, slot, term), so every ``Z[k, e]`` is the
    same sum, in the same order; the slots a kernel has no term for are only copied.
    """
    K, nz = Z.shape
    for k in range(K):
        for e in range(nz):
            Z[k, e] = zdata[k, e]
    for p in range(gk.shape[0]):
        Z[gk[p], ge[p]] += gc[p] * xbar[gj[p]]


@njit(cache=True, nogil=True)
def accumulate_entries_compact(data, ek, ee, ep, em, JOUT):  # pragma: no cover - numba
    """``data[ep[p]] += em[p] * JOUT[ek[p], ee[p]]``: kernel Jacobians into CSC/COO data, over the targets
    that exist (in node, entry, term order, see :meth:`KernelBlock.set_targets`)."""
    for p in range(ep.shape[0]):
        data[ep[p]] += em[p] * JOUT[ek[p], ee[p]]
