"""QuasiDefiniteLDL: ``L D L^T`` of a symmetric quasi-definite matrix on a pattern fixed once.

The tangential predictor (decision T8) solves with the KKT matrix of the QP it was prepared for,
restricted to the active rows. That matrix changes with the held matrices and the active set, but
its *pattern* does not, if the inactive rows stay in it as decoupled rows (their coefficients zero,
their diagonal ``-1``): then the ordering, the elimination tree and the pattern of ``L`` are
computed once, and each new gain costs one numeric factorization on them (decision T9).

A matrix ``[[H, B^T], [B, -C]]`` with ``H`` and ``C`` positive definite is *quasi-definite*: it has
an ``L D L^T`` factorization (``D`` diagonal, with ``n`` positive and ``m`` negative entries) for
*every* symmetric permutation, so no pivoting is needed and the ordering can be chosen for fill
alone (Vanderbei 1995; the same property OSQP's KKT solver relies on). The factorization is the
classic up-looking one: row ``k`` of ``L`` is the sparse triangular solve of column ``k`` of the
matrix against the rows before it, its pattern the reach of that column in the elimination tree.
The fill-reducing ordering is the better of a minimum-degree ordering (computed here, once, at
construction), reverse Cuthill-McKee and the natural order, judged by the size of ``L``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sps
from numba import njit

from .._typing import FloatArray, IntArray

__all__ = ["QuasiDefiniteLDL", "positions", "symmetric_matvec"]


@njit(cache=True, nogil=True)
def _etree(n, Ap, Ai, work, Lnz, etree):  # pragma: no cover - numba
    """Elimination tree and column counts of ``L`` for the upper triangle ``(Ap, Ai)``; total ``nnz(L)``,
    or -1 if an entry lies below the diagonal or a diagonal entry is missing."""
    for i in range(n):
        work[i] = -1
        Lnz[i] = 0
        etree[i] = -1
    for j in range(n):
        work[j] = j
        has_diag = False
        for p in range(Ap[j], Ap[j + 1]):
            i = Ai[p]
            if i > j:
                return -1
            if i == j:
                has_diag = True
                continue
            while work[i] != j:
                if etree[i] == -1:
                    etree[i] = j
                Lnz[i] += 1
                work[i] = j
                i = etree[i]
        if not has_diag:
            return -1
    total = 0
    for i in range(n):
        total += Lnz[i]
    return total


@njit(cache=True, nogil=True)
def _factor(n, Ap, Ai, Ax, Lp, Li, Lx, D, Dinv, etree, y, mark, stack, reach, nxt):  # pragma: no cover - numba
    """Numeric ``L D L^T`` (unit lower ``L`` by columns ``Lp, Li, Lx``); the number of positive pivots, or
    -1 on a zero pivot. The upper triangle ``(Ap, Ai, Ax)`` is sorted by rows within each column."""
    for i in range(n):
        mark[i] = False
        y[i] = 0.0
        nxt[i] = Lp[i]
    pos = 0
    for k in range(n):
        dk = 0.0
        nr = 0
        for p in range(Ap[k], Ap[k + 1]):
            i = Ai[p]
            if i == k:
                dk = Ax[p]
                continue
            y[i] = Ax[p]
            # the nodes of the elimination tree from i up to the first marked one: row k's pattern
            ns = 0
            while not mark[i]:
                mark[i] = True
                stack[ns] = i
                ns += 1
                i = etree[i]
                if i == -1 or i >= k:
                    break
            while ns > 0:      # in topological order: a node after its descendants
                ns -= 1
                reach[nr] = stack[ns]
                nr += 1
        # row k of L, eliminating in the tree's order (ancestors last)
        for r in range(nr - 1, -1, -1):
            c = reach[r]
            yc = y[c]
            for p in range(Lp[c], nxt[c]):
                y[Li[p]] -= Lx[p] * yc
            q = nxt[c]
            Li[q] = k
            lkc = yc * Dinv[c]
            Lx[q] = lkc
            dk -= yc * lkc
            nxt[c] = q + 1
            y[c] = 0.0
            mark[c] = False
        if dk == 0.0 or dk != dk:
            return -1
        D[k] = dk
        Dinv[k] = 1.0 / dk
        if dk > 0.0:
            pos += 1
    return pos


@njit(cache=True, nogil=True)
def _solve(n, Lp, Li, Lx, Dinv, x):  # pragma: no cover - numba
    """``x = (L D L^T)^{-1} x`` in place."""
    for i in range(n):
        xi = x[i]
        for p in range(Lp[i], Lp[i + 1]):
            x[Li[p]] -= Lx[p] * xi
    for i in range(n):
        x[i] *= Dinv[i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for p in range(Lp[i], Lp[i + 1]):
            s -= Lx[p] * x[Li[p]]
        x[i] = s


@njit(cache=True, nogil=True)
def _scatter(dst, pos, src):  # pragma: no cover - numba
    """``dst[pos[p]] = src[p]``."""
    for p in range(pos.shape[0]):
        dst[pos[p]] = src[p]


@njit(cache=True, nogil=True)
def symmetric_matvec(Up, Ui, Ux, x, y):  # pragma: no cover - numba
    """``y = K x`` for the symmetric ``K`` given by its upper triangle ``(Up, Ui, Ux)`` (CSC)."""
    for i in range(y.shape[0]):
        y[i] = 0.0
    for j in range(Up.shape[0] - 1):
        xj = x[j]
        for p in range(Up[j], Up[j + 1]):
            i = Ui[p]
            v = Ux[p]
            y[i] += v * xj
            if i != j:
                y[j] += v * x[i]


def _minimum_degree(sym: sps.spmatrix) -> IntArray:
    """A minimum-degree ordering of the symmetric pattern ``sym``: eliminate a node of least degree in the
    elimination graph, join its neighbours into a clique, repeat (ties: the lowest index; allocates,
    construction only)."""
    import heapq

    S = sps.csr_matrix(sym)
    n = S.shape[0]
    adj = [set(S.indices[S.indptr[i]:S.indptr[i + 1]].tolist()) - {i} for i in range(n)]
    heap = [(len(a), i) for i, a in enumerate(adj)]
    heapq.heapify(heap)
    done = np.zeros(n, dtype=bool)
    order: list[int] = []
    while heap:
        d, i = heapq.heappop(heap)
        if done[i] or d != len(adj[i]):
            continue     # a stale entry: the node was eliminated or its degree changed
        done[i] = True
        order.append(i)
        nb = adj[i]
        for j in nb:
            aj = adj[j]
            aj.discard(i)
            aj |= nb
            aj.discard(j)
            heapq.heappush(heap, (len(aj), j))
        adj[i] = set()
    return np.asarray(order, dtype=np.int64)


def positions(U: sps.csc_matrix, rows: IntArray, cols: IntArray) -> IntArray:
    """Where the entries ``(rows, cols)`` (either triangle: ``(i, j)`` means ``(min, max)``) sit in the data
    of the upper-triangular CSC ``U`` with sorted indices; every entry must be in its pattern."""
    n = U.shape[0]
    key = np.repeat(np.arange(n, dtype=np.int64), np.diff(U.indptr)) * n + U.indices   # sorted: CSC order
    want = np.maximum(rows, cols).astype(np.int64) * n + np.minimum(rows, cols)
    at = np.searchsorted(key, want)
    if not np.array_equal(key[np.minimum(at, key.shape[0] - 1)], want):
        raise ValueError("an entry is not in the pattern of the upper triangle.")
    return at.astype(np.int64)


def _upper_with_diagonal(K: sps.spmatrix) -> sps.csc_matrix:
    U = sps.triu(sps.csc_matrix(K), format="csc")
    U = (U + sps.diags(np.ones(K.shape[0]))).tocsc()   # every diagonal entry present (structurally)
    U.sort_indices()
    return U


class QuasiDefiniteLDL:
    """``L D L^T`` of symmetric matrices sharing the pattern of ``pattern`` (any symmetric sparse matrix).

    Construction chooses the ordering and computes the elimination tree and the size of ``L``
    (allocates); :meth:`factor` takes the values of the upper triangle, in the order of
    :attr:`upper` (the pattern's upper triangle with its diagonal, CSC, sorted), and
    :meth:`solve` solves in place. Neither allocates.
    """

    def __init__(self, pattern: sps.spmatrix) -> None:
        S = sps.csc_matrix(pattern)
        if S.shape[0] != S.shape[1]:
            raise ValueError("the pattern must be square.")
        n = int(S.shape[0])
        self.n = n
        S = S.copy()
        S.data[:] = 1.0       # every stored entry is part of the pattern, an explicit zero included
        sym = (S + S.T).tocsc()
        sym.data[:] = 1.0
        #: the pattern's upper triangle with every diagonal entry: the order of :meth:`factor`'s values
        self.upper = _upper_with_diagonal(sym)
        cands = {"natural": np.arange(n), "minimum degree": _minimum_degree(sym)}
        try:
            from scipy.sparse.csgraph import reverse_cuthill_mckee

            cands["rcm"] = np.asarray(reverse_cuthill_mckee(sym.tocsr(), symmetric_mode=True), dtype=np.int64)
        except Exception:  # noqa: BLE001 - an ordering we could not compute is just not a candidate
            pass
        best = None
        for name, perm in cands.items():
            Up, lnz_total, parts = self._symbolic(perm)
            if lnz_total >= 0 and (best is None or lnz_total < best[1]):
                best = (name, lnz_total, perm, Up, parts)
        assert best is not None
        self.ordering, nnzL, self.perm, Up, (self.etree, Lnz) = best
        self._Ap = Up.indptr.astype(np.int64)
        self._Ai = Up.indices.astype(np.int64)
        self._Ax = np.zeros(Up.nnz)
        # where each value of `upper` lands in the permuted upper triangle
        U = self.upper
        pinv = np.empty(n, dtype=np.int64)
        pinv[self.perm] = np.arange(n)
        cols = np.repeat(np.arange(n), np.diff(U.indptr))
        if Up.nnz != U.nnz:  # pragma: no cover - a permutation keeps the entries of a symmetric pattern
            raise AssertionError("QuasiDefiniteLDL: the permuted pattern has another number of entries.")
        self._pos = positions(Up, pinv[U.indices], pinv[cols])
        self.nnz_L = int(nnzL)
        self._Lp = np.zeros(n + 1, dtype=np.int64)
        self._Lp[1:] = np.cumsum(Lnz)
        self._Li = np.zeros(max(self.nnz_L, 1), dtype=np.int64)
        self._Lx = np.zeros(max(self.nnz_L, 1))
        self.D = np.zeros(n)
        self._Dinv = np.zeros(n)
        self._y = np.zeros(n)
        self._mark = np.zeros(n, dtype=np.bool_)
        self._stack = np.zeros(n, dtype=np.int64)
        self._reach = np.zeros(n, dtype=np.int64)
        self._next = np.zeros(n, dtype=np.int64)
        self._work = np.zeros(n)
        #: positive pivots of the last factorization (``n`` of the primal block for a quasi-definite KKT)
        self.positive = -1

    def _symbolic(self, perm: IntArray) -> tuple[sps.csc_matrix, int, tuple[IntArray, IntArray]]:
        n = self.n
        P = sps.csc_matrix((np.ones(n), (perm, np.arange(n))), shape=(n, n))   # column j of P: e_perm[j]
        Up = _upper_with_diagonal(P.T @ self.upper @ P + (P.T @ self.upper @ P).T)
        work = np.zeros(n, dtype=np.int64)
        Lnz = np.zeros(n, dtype=np.int64)
        etree = np.zeros(n, dtype=np.int64)
        total = int(_etree(n, Up.indptr.astype(np.int64), Up.indices.astype(np.int64), work, Lnz, etree))
        return Up, total, (etree, Lnz)

    def factor(self, values: FloatArray) -> bool:
        """Factorize the matrix whose upper-triangle values (in :attr:`upper`'s order) are ``values``;
        False on a zero pivot (the matrix is not quasi-definite in this ordering)."""
        if values.shape != (self.upper.nnz,):
            raise ValueError(f"`values` must hold the {self.upper.nnz} entries of `upper`, got shape {values.shape}.")
        _scatter(self._Ax, self._pos, values)   # a bijection: the permuted triangle has the same entries
        self.positive = int(_factor(self.n, self._Ap, self._Ai, self._Ax, self._Lp, self._Li, self._Lx, self.D,
                                    self._Dinv, self.etree, self._y, self._mark, self._stack, self._reach, self._next))
        return self.positive >= 0

    def solve(self, b: FloatArray, out: FloatArray) -> FloatArray:
        """``out = K^{-1} b`` with the last factorization (``b`` and ``out`` may be the same array)."""
        w = self._work
        np.take(b, self.perm, out=w)
        _solve(self.n, self._Lp, self._Li, self._Lx, self._Dinv, w)
        out[self.perm] = w
        return out
