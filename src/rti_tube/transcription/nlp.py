"""SparseNLP: a transcribed problem as constant sparse parts plus per-node kernel blocks.

Every constraint row and every cost residual of P1, P2 and P3 has the form::

    g_i(x) = sum_j A_ij x_j + sum_blocks rcoef * F(z_k)[comp]

where ``A`` is constant (generalized-alpha rows, identities, the ``-dc`` of ``c_tube`` ...) and
``F`` is a compiled kernel (the dynamics residual, the IDA-PBC law, the tube rate, the output)
evaluated at node points ``z_k`` gathered from ``x`` (``z = zdata + sum_T zcoef x[zidx]``).
The constraints are ``lo <= g(x) <= hi``; the cost is ``sum_i (w_i rho_i(x))^2`` with
residuals of the same form plus an offset. Everything the linearization needs per tick is
thus a fixed list of index maps, built once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._typing import FloatArray, IntArray
from ..codegen import Kernel
from ..errors import SettingsError
from ..point import PointLayout
from .kernels import node_times_into
from .layout import RowLayout, VariableLayout

__all__ = ["KernelBlock", "LinearPart", "SparseNLP", "INF", "INF_THRESHOLD"]

#: The one infinity of rti_tube: a bound of this magnitude is absent (OSQP's ``OSQP_INFTY`` is 1e30).
INF = 1e30
#: Bounds at least this large count as infinite after scaling (row scales are O(1) factors).
INF_THRESHOLD = 0.1 * INF


@dataclass
class LinearPart:
    """Constant COO entries ``(row, col, val)``; duplicates add up."""

    rows: list[int] = field(default_factory=list)
    cols: list[int] = field(default_factory=list)
    vals: list[float] = field(default_factory=list)

    def add(self, rows: IntArray | list[int], cols: IntArray | list[int], vals: FloatArray | list[float] | float) -> None:
        r = np.asarray(rows, dtype=np.int64).ravel()
        c = np.asarray(cols, dtype=np.int64).ravel()
        v = np.broadcast_to(np.asarray(vals, dtype=np.float64), r.shape).ravel()
        if r.shape != c.shape:
            raise SettingsError("LinearPart.add: rows and cols differ in length.")
        self.rows += r.tolist()
        self.cols += c.tolist()
        self.vals += v.tolist()

    def arrays(self) -> tuple[IntArray, IntArray, FloatArray]:
        return (np.asarray(self.rows, dtype=np.int64), np.asarray(self.cols, dtype=np.int64),
                np.asarray(self.vals, dtype=np.float64))


def _present_terms(idx: IntArray, coef: FloatArray) -> tuple[IntArray, IntArray, IntArray, FloatArray]:
    """The entries ``idx[k, e, t] >= 0`` of an index map (K, E, T), flat in (k, e, t) order: ``k, e, idx, coef``."""
    k_, e_, t_ = np.nonzero(idx >= 0)
    return (np.ascontiguousarray(k_, dtype=np.int64), np.ascontiguousarray(e_, dtype=np.int64),
            np.ascontiguousarray(idx[k_, e_, t_], dtype=np.int64), np.ascontiguousarray(coef[k_, e_, t_], dtype=np.float64))


class KernelBlock:
    """One kernel evaluated at ``K`` node points, its outputs added to rows.

    Parameters
    ----------
    name : str
    kernel : Kernel
    theta : ndarray
        Parameter vector of the kernel (kept by reference: updating it retunes the block).
    point : PointLayout
        Layout of ``z``.
    nodes : int array, shape (K,)
        Node of each instance (for reference/time data).
    sources : dict slot -> list of (var index array of shape (K, slot size), coefficient)
        How each slot of ``z`` (``"q"``, ``"u"``, ``"alpha"``, ...) is gathered from ``x``.
    rows : int array, shape (K, r)
        Target row of each output component (-1: none).
    rcoef : float array, shape (K, r)
    t_offset : float
        Time of each instance's point relative to its node [s] (interior points of an
        interval sit between the nodes); :meth:`set_times` writes the time slot.
    """

    def __init__(self, name: str, kernel: Kernel, theta: FloatArray, point: PointLayout, nodes: IntArray,
                 sources: dict[str, list[tuple[IntArray, float]]], rows: IntArray, rcoef: FloatArray, *,
                 t_offset: float = 0.0) -> None:
        K = int(np.asarray(nodes).shape[0])
        self.name, self.kernel, self.theta, self.point = name, kernel, theta, point
        self.nodes = np.asarray(nodes, dtype=np.int64)
        self.t_offset = float(t_offset)
        nz = point.size
        T = max([len(v) for v in sources.values()] + [1])
        self.zidx = np.full((K, nz, T), -1, dtype=np.int64)
        self.zcoef = np.zeros((K, nz, T))
        for slot, terms in sources.items():
            sl = getattr(point, slot)
            cols = np.arange(sl.start, sl.stop) if isinstance(sl, slice) else np.array([sl])
            for t, (idx, coef) in enumerate(terms):
                idx2 = np.asarray(idx, dtype=np.int64).reshape(K, len(cols))
                self.zidx[:, cols, t] = idx2
                self.zcoef[:, cols, t] = coef
        self.zdata = np.zeros((K, nz))
        self._t_col = int(point.t)
        # the present terms of zidx, flat, in (node, slot, term) order (gather_points_compact)
        self.gk, self.ge, self.gj, self.gc = _present_terms(self.zidx, self.zcoef)
        self.rows = np.asarray(rows, dtype=np.int64).reshape(K, kernel.n_out)
        self.rcoef = np.asarray(rcoef, dtype=np.float64).reshape(K, kernel.n_out)
        self.Z = np.zeros((K, nz))
        self.OUT = np.zeros((K, kernel.n_out))
        self.JOUT = np.zeros((K, kernel.nnz))
        # Filled by the assembler: target positions of each Jacobian contribution.
        self.pos: IntArray = np.full((K, kernel.nnz, T), -1, dtype=np.int64)
        self.mult: FloatArray = np.zeros((K, kernel.nnz, T))
        # the same, flat over the present targets (accumulate_entries_compact)
        self.set_targets()

    def set_targets(self, pos: IntArray | None = None, mult: FloatArray | None = None) -> None:
        """Set :attr:`pos` and/or :attr:`mult` (shape (K, nnz, T)) and their flat form over ``pos >= 0``."""
        if pos is not None:
            self.pos = pos
        if mult is not None:
            self.mult = mult
        self.ek, self.ee, self.ep, self.em = _present_terms(self.pos, self.mult)

    @property
    def K(self) -> int:
        return int(self.nodes.shape[0])

    def set_times(self, node_times: FloatArray) -> None:
        """Write ``node_times[nodes] + t_offset`` into the time slot of every point (no allocation)."""
        node_times_into(node_times, self.nodes, self.t_offset, self.zdata, self._t_col)

    def set_slot(self, slot: str, values: FloatArray) -> None:
        """Write data into a slot of every node point (e.g. the reference ``"r"``), shape (K, size) or (size,)."""
        sl = getattr(self.point, slot)
        self.zdata[:, sl] = values


class SparseNLP:
    """The transcribed NLP: ``min sum (w rho(x))^2  s.t.  lo <= g(x) <= hi``.

    Attributes
    ----------
    var : VariableLayout
    rows : RowLayout
        Constraint rows.
    res_rows : RowLayout
        Cost residual rows.
    con_lin, res_lin : LinearPart
    con_blocks, res_blocks : list of KernelBlock
    lo, hi : ndarray, shape (n_con,)
        Bounds of ``g`` (data; updated per tick). Infinite beyond ``INF``.
    res_offset : ndarray, shape (n_res,)
        Constant added to each residual (data: ``-y_d`` of a tracking term).
    res_weight : ndarray, shape (n_res,)
        Square-root weight of each residual (data).
    var_scale : ndarray, shape (n_var,)
        Typical magnitude of each variable: the QP solves for ``x / var_scale``.
    lin_cost : ndarray, shape (n_var,)
        A linear cost term ``c^T x`` added to the sum of squares (the exact penalty of elastic limits: a
        slack then stays zero wherever the limit can be met; 0: none).
    row_step : ndarray, shape (n_con,)
        A trust region per row: the QP of a linearization keeps ``|g_i(x) - g_i(xbar)| <= row_step_i`` on top
        of the row's bounds (``inf``: none; the dynamic tube's gains move at most this much per iteration).
    var_prox : ndarray, shape (n_var,)
        Proximal weight ``mu_j`` of each variable: the QP of a linearization adds ``mu_j dx_j^2`` to its
        cost (a step penalty that leaves the fixed points of the iteration unchanged; 0: none).
    row_kind_scale : dict kind -> float or None
        Fixed row scale per constraint kind (``None``: automatic at setup).
    objective_scale : float or None
        Fixed objective factor (``None``: automatic at setup).
    """

    def __init__(self, var: VariableLayout, rows: RowLayout, res_rows: RowLayout) -> None:
        self.var = var
        self.rows = rows
        self.res_rows = res_rows
        self.con_lin = LinearPart()
        self.res_lin = LinearPart()
        self.con_blocks: list[KernelBlock] = []
        self.res_blocks: list[KernelBlock] = []
        self.lo = np.zeros(rows.size)
        self.hi = np.zeros(rows.size)
        self.res_offset = np.zeros(res_rows.size)
        self.res_weight = np.ones(res_rows.size)
        self.var_scale = np.ones(var.size)
        self.var_prox = np.zeros(var.size)
        self.lin_cost = np.zeros(var.size)
        self.row_step = np.full(rows.size, np.inf)
        self.row_kind_scale: dict[str, float | None] = {k: None for k in rows.kinds}
        self.objective_scale: float | None = None

    @property
    def n_var(self) -> int:
        return self.var.size

    @property
    def n_con(self) -> int:
        return self.rows.size

    @property
    def n_res(self) -> int:
        return self.res_rows.size

    # ------------------------------------------------ dense reference evaluation
    def _eval(self, x: FloatArray, lin: LinearPart, blocks: list[KernelBlock], m: int,
              jac: bool) -> tuple[FloatArray, FloatArray | None]:
        from .kernels import gather_points

        r, c, v = lin.arrays()
        g = np.zeros(m)
        np.add.at(g, r, v * x[c])
        J = None
        if jac:
            J = np.zeros((m, self.n_var))
            np.add.at(J, (r, c), v)
        for b in blocks:
            gather_points(x, b.zidx, b.zcoef, b.zdata, b.Z)
            b.kernel.value_nodes_into(b.Z, b.theta, b.OUT)
            ok = b.rows >= 0
            np.add.at(g, b.rows[ok], (b.rcoef * b.OUT)[ok])
            if jac and J is not None:
                b.kernel.jac_nodes_into(b.Z, b.theta, b.JOUT)
                K, ne, T = b.pos.shape
                for k in range(K):
                    for e in range(ne):
                        row = b.rows[k, b.kernel.jac_rows[e]]
                        if row < 0:
                            continue
                        for t in range(T):
                            col = b.zidx[k, b.kernel.jac_cols[e], t]
                            if col >= 0:
                                J[row, col] += b.rcoef[k, b.kernel.jac_rows[e]] * b.zcoef[k, b.kernel.jac_cols[e], t] * b.JOUT[k, e]
        return g, J

    def constraints(self, x: FloatArray, jac: bool = False) -> tuple[FloatArray, FloatArray | None]:
        """``g(x)`` and, if asked, its dense Jacobian (reference implementation; allocates)."""
        return self._eval(np.asarray(x, dtype=np.float64), self.con_lin, self.con_blocks, self.n_con, jac)

    def residuals(self, x: FloatArray, jac: bool = False) -> tuple[FloatArray, FloatArray | None]:
        """Weighted cost residuals ``w (rho(x))`` and their dense Jacobian (reference; allocates)."""
        rho, J = self._eval(np.asarray(x, dtype=np.float64), self.res_lin, self.res_blocks, self.n_res, jac)
        rho = self.res_weight * (rho + self.res_offset)
        if J is not None:
            J = self.res_weight[:, None] * J
        return rho, J

    def cost(self, x: FloatArray) -> float:
        """``J(x) = sum (w rho)^2 + c^T x``."""
        rho, _ = self.residuals(x)
        return float(rho @ rho) + float(self.lin_cost @ np.asarray(x, dtype=np.float64))

    def violation(self, x: FloatArray) -> FloatArray:
        """Constraint violation ``max(lo - g, 0, g - hi)`` per row."""
        g, _ = self.constraints(x)
        lo = np.where(self.lo <= -INF, -np.inf, self.lo)
        hi = np.where(self.hi >= INF, np.inf, self.hi)
        return np.maximum(np.maximum(lo - g, g - hi), 0.0)
