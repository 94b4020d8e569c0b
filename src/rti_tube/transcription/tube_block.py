"""The dynamic tube's tightening as one block of the transcription (docs/decisions.md D2).

The output limits of the plan are tightened by ``beta_i(kappa, zeta)``, the input limits by
``beta^u_i(kappa, zeta)`` (:mod:`rti_tube.ancillary.dynamic_tube`): row ``y_j(q_i) + beta_ij <= y_hi``
and ``y_j(q_i) - beta_ij >= y_lo``, and likewise ``pi_ij +- beta^u_ij`` within ``+-u_max``. The
tightening of node ``i`` depends on the gains and damper bounds of every earlier interval, so it
is not a per-node kernel: :class:`TighteningKernel` has the interface of a compiled
:class:`~rti_tube.codegen.Kernel` with a single instance whose point ``z`` is every ``kappa`` and
``zeta`` of the window, and a lower-triangular Jacobian pattern. The assembler evaluates it
like any other block (values into the rows, the Jacobian into ``A``'s data in place).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from collections.abc import Callable

from .._typing import FloatArray, IntArray
from ..ancillary.dynamic_tube import TubeWindow, tightening_into

__all__ = ["TighteningKernel", "TighteningPoint"]


class TighteningPoint:
    """The point layout of the tightening block: ``z = (kappa of each gain block, zeta_0 .. zeta_{N-2}, the plan's
    states x_0 .. x_{N-1}, t)``; the states are data of the linearization (no derivative is taken in them)."""

    def __init__(self, nb: int, N: int, nz: int, nx: int = 0) -> None:
        self.kappa = slice(0, nb)
        self.zeta = slice(nb, nb + (N - 1) * nz)
        self.x = slice(self.zeta.stop, self.zeta.stop + N * nx)
        self.t = self.x.stop
        self.size = self.t + 1


@njit(cache=True, nogil=True)
def _reduce_blocks(jk, blk, out):  # pragma: no cover - numba
    """``out[i, j, b] = sum_{l: blk[l] = b} jk[i, j, l]``: the derivative in a block's gain (tied nodes)."""
    out[:] = 0.0
    N, r, L = jk.shape
    for i in range(N):
        for j in range(r):
            for l in range(L):
                out[i, j, blk[l]] += jk[i, j, l]


@njit(cache=True, nogil=True)
def _expand_blocks(z, blk, kappa):  # pragma: no cover - numba
    """``kappa[l] = z[blk[l]]``."""
    for l in range(kappa.shape[0]):
        kappa[l] = z[blk[l]]


@njit(cache=True, nogil=True)
def _scatter_values(beta_y, beta_u, out_y, out_u, out):  # pragma: no cover - numba
    """``out[out_y[i, j, s]] = beta_y[i, j]`` (s: upper and lower row) and the same for the input rows."""
    N, ny = beta_y.shape
    m = beta_u.shape[1]
    for i in range(N):
        for j in range(ny):
            for s in range(2):
                k = out_y[i, j, s]
                if k >= 0:
                    out[k] = beta_y[i, j]
        for j in range(m):
            for s in range(2):
                k = out_u[i, j, s]
                if k >= 0:
                    out[k] = beta_u[i, j]


@njit(cache=True, nogil=True)
def _scatter_jacobian(jy_k, jy_z, ju_k, ju_z, pos_yk, pos_yz, pos_uk, pos_uz, out):  # pragma: no cover - numba
    """The derivatives into the block's Jacobian values ``out`` at the positions of the pattern (-1: none)."""
    N, ny, Nk = jy_k.shape
    m = ju_k.shape[1]
    nz = jy_z.shape[3]   # jy_k, ju_k: per gain block
    for i in range(N):
        for s in range(2):
            for j in range(ny):
                for l in range(Nk):
                    k = pos_yk[i, j, s, l]
                    if k >= 0:
                        out[k] = jy_k[i, j, l]
                for l in range(N - 1):
                    for c in range(nz):
                        k = pos_yz[i, j, s, l, c]
                        if k >= 0:
                            out[k] = jy_z[i, j, l, c]
            for j in range(m):
                for l in range(Nk):
                    k = pos_uk[i, j, s, l]
                    if k >= 0:
                        out[k] = ju_k[i, j, l]
                for l in range(N - 1):
                    for c in range(nz):
                        k = pos_uz[i, j, s, l, c]
                        if k >= 0:
                            out[k] = ju_z[i, j, l, c]


class TighteningKernel:
    """The exact tightening of the output (and input) rows of a window, as a one-instance kernel.

    Parameters
    ----------
    window : TubeWindow
        The loop data (kept by reference: :meth:`set_window_data` replaces it).
    outputs, inputs : bool
        Whether the block tightens the output rows (``y_limits``) and the input rows (``u_max``).

    Attributes
    ----------
    out_y, out_u : ndarray of int, shape (N, ny, 2) and (N, m, 2)
        Output index of the upper (0) and lower (1) row of each node and component (-1: none).
    i_last : int
        Last node whose rows are evaluated (the terminal node of a shrinking window).
    beta_y, beta_u : ndarray
        The tightening of the last evaluation, shapes (N, ny) and (N, m).
    """

    name = "dynamic_tightening"
    has_jacobian = True

    def __init__(self, window: TubeWindow, *, outputs: bool, inputs: bool, blocks: IntArray | None = None,
                 relinearize: Callable[[FloatArray], TubeWindow | None] | None = None) -> None:
        self.window = window
        N, ny, nx = window.Cy.shape
        m, nz = window.Ku0.shape[1], window.nz
        self.N, self.ny, self.m, self.nz = N, ny, m, nz
        blk = np.arange(N, dtype=np.int64) if blocks is None else np.ascontiguousarray(blocks, dtype=np.int64)
        if blk.shape != (N,) or blk[0] != 0 or np.any(np.diff(blk) < 0) or np.any(np.diff(blk) > 1):
            raise ValueError("TighteningKernel: `blocks` must number the nodes' gain blocks 0, 0, .., 1, 1, ...")
        self.blocks = blk
        nb = int(blk[-1]) + 1
        self.nb = nb
        #: the first node of each block (whose kappa variable the block reads)
        self.block_starts = np.ascontiguousarray(np.searchsorted(blk, np.arange(nb)), dtype=np.int64)
        #: ``relinearize(states (N, 2n)) -> TubeWindow | None``: the window linearized along the plan's states
        #: (called when they moved; ``None`` back: the current one still holds). ``None``: a window that does not
        #: depend on the plan (a linear model).
        self.relinearize = relinearize
        self.point = TighteningPoint(nb, N, nz, nx if relinearize is not None else 0)
        self.n_z = self.point.size
        k = 0
        self.out_y = np.full((N, ny, 2), -1, dtype=np.int64)
        self.out_u = np.full((N, m, 2), -1, dtype=np.int64)
        for i in range(1, N):
            for s in range(2):
                if outputs:
                    for j in range(ny):
                        self.out_y[i, j, s] = k
                        k += 1
                if inputs:
                    for j in range(m):
                        self.out_u[i, j, s] = k
                        k += 1
        self.n_out = k
        rows, cols = [], []
        pos_yk = np.full((N, ny, 2, nb), -1, dtype=np.int64)
        pos_yz = np.full((N, ny, 2, N - 1, max(nz, 1)), -1, dtype=np.int64)
        pos_uk = np.full((N, m, 2, nb), -1, dtype=np.int64)
        pos_uz = np.full((N, m, 2, N - 1, max(nz, 1)), -1, dtype=np.int64)
        e = 0
        zeta0 = self.point.zeta.start
        for i in range(1, N):
            for s in range(2):
                for j in range(ny):
                    o = self.out_y[i, j, s]
                    if o < 0:
                        continue
                    for b in range(int(blk[i - 1]) + 1):   # the gains of intervals 0 .. i-1
                        rows.append(o)
                        cols.append(b)
                        pos_yk[i, j, s, b] = e
                        e += 1
                    for l in range(i):
                        for c in range(nz):
                            rows.append(o)
                            cols.append(zeta0 + l * nz + c)
                            pos_yz[i, j, s, l, c] = e
                            e += 1
                for j in range(m):
                    o = self.out_u[i, j, s]
                    if o < 0:
                        continue
                    for b in range(int(blk[i]) + 1):       # intervals 0 .. i-1 and the node's own gain
                        rows.append(o)
                        cols.append(b)
                        pos_uk[i, j, s, b] = e
                        e += 1
                    for l in range(i):
                        for c in range(nz):
                            rows.append(o)
                            cols.append(zeta0 + l * nz + c)
                            pos_uz[i, j, s, l, c] = e
                            e += 1
        self.jac_rows: IntArray = np.asarray(rows, dtype=np.int64)
        self.jac_cols: IntArray = np.asarray(cols, dtype=np.int64)
        self._pos = (pos_yk, pos_yz[..., :nz], pos_uk, pos_uz[..., :nz])
        self._pos = tuple(np.ascontiguousarray(a) for a in self._pos)   # type: ignore[assignment]
        self._i_last = N - 1
        # buffers of tightening_into
        self.beta_y = np.zeros((N, ny))
        self.beta_u = np.zeros((N, m))
        self._jy_k = np.zeros((N, ny, N))
        self._jy_z = np.zeros((N, ny, N - 1, nz))
        self._ju_k = np.zeros((N, m, N))
        self._ju_z = np.zeros((N, m, N - 1, nz))
        self._psi = np.zeros((N, nx))
        self._v = np.zeros((N, nx))
        self._dk = np.zeros(N)
        self._dz = np.zeros((N, nz))
        self._work = np.zeros((5, nx))
        self._kappa = np.zeros(N)
        self._zeta = np.zeros((N - 1, nz))
        self._jy_b = np.zeros((N, ny, nb))
        self._ju_b = np.zeros((N, m, nb))
        self._z_last = np.full(self.n_z, np.nan)

    @property
    def i_last(self) -> int:
        return self._i_last

    @i_last.setter
    def i_last(self, value: int) -> None:
        if int(value) != self._i_last:
            self._i_last = int(value)
            self._z_last[:] = np.nan

    @property
    def nnz(self) -> int:
        return int(self.jac_rows.shape[0])

    def set_window_data(self, window: TubeWindow) -> None:
        """Replace the loop data (same shapes: a new linearization of the same window)."""
        w = self.window
        for name in ("Fa", "Fb", "Zf", "Zm", "Cy", "Ku0", "Ku1"):
            if getattr(window, name).shape != getattr(w, name).shape:
                raise ValueError(f"TighteningKernel.set_window_data: `{name}` changed shape.")
        self.window = window
        self._z_last[:] = np.nan

    def _evaluate(self, z: FloatArray) -> None:
        if np.array_equal(z, self._z_last):
            return
        N, nz, nb = self.N, self.nz, self.nb
        if self.relinearize is not None:
            pt = self.point
            win = self.relinearize(z[pt.x].reshape(N, -1))
            if win is not None:
                self.window = win
        _expand_blocks(z, self.blocks, self._kappa)
        self._zeta.reshape(-1)[:] = z[nb:nb + (N - 1) * nz]
        w = self.window
        tightening_into(self._kappa, self._zeta, w.Fa, w.Fb, w.Zf, w.Zm, w.pred, w.meas, w.Cy, w.Ku0, w.Ku1,
                        self._i_last, self.beta_y, self.beta_u, self._jy_k, self._jy_z, self._ju_k, self._ju_z,
                        self._psi, self._v, self._dk, self._dz, self._work)
        _reduce_blocks(self._jy_k, self.blocks, self._jy_b)
        _reduce_blocks(self._ju_k, self.blocks, self._ju_b)
        self._z_last[:] = z

    def value_nodes_into(self, Z: FloatArray, theta: FloatArray, OUT: FloatArray) -> None:
        """Values at the single instance: ``OUT[0, k]`` the tightening of output row ``k``."""
        self._evaluate(Z[0])
        _scatter_values(self.beta_y, self.beta_u, self.out_y, self.out_u, OUT[0])

    def jac_nodes_into(self, Z: FloatArray, theta: FloatArray, JOUT: FloatArray) -> None:
        """The Jacobian values at the pattern ``(jac_rows, jac_cols)``."""
        self._evaluate(Z[0])
        _scatter_jacobian(self._jy_b, self._jy_z, self._ju_b, self._ju_z, *self._pos, JOUT[0])

    # single-point forms (checks)
    def value(self, z: FloatArray, theta: FloatArray | None = None) -> FloatArray:
        out = np.zeros((1, self.n_out))
        self.value_nodes_into(np.asarray(z, dtype=np.float64).reshape(1, -1), np.zeros(0), out)
        return out[0]

    def value_into(self, z: FloatArray, theta: FloatArray, out: FloatArray) -> None:
        out[:] = self.value(z)
