"""Sparsity patterns built once: COO contributions -> unique CSC entries and their data positions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sps

from .._typing import FloatArray, IntArray

__all__ = ["CSCPattern", "build_csc_pattern", "build_coo_pattern"]


@dataclass(frozen=True)
class CSCPattern:
    """A CSC structure ``(indptr, indices)`` of shape ``(n_rows, n_cols)`` and its entries' coordinates."""

    n_rows: int
    n_cols: int
    indptr: IntArray
    indices: IntArray
    rows: IntArray  # row of every stored entry
    cols: IntArray  # column of every stored entry

    @property
    def nnz(self) -> int:
        return int(self.indices.shape[0])

    def matrix(self, data: FloatArray) -> sps.csc_matrix:
        """A scipy CSC matrix sharing ``data`` (for setup and checks; never in the loop)."""
        return sps.csc_matrix((data, self.indices, self.indptr), shape=(self.n_rows, self.n_cols))


def build_csc_pattern(n_rows: int, n_cols: int, rows: IntArray, cols: IntArray) -> tuple[CSCPattern, IntArray]:
    """Unique CSC pattern of the given coordinates; returns it and the data position of each coordinate."""
    r = np.asarray(rows, dtype=np.int64)
    c = np.asarray(cols, dtype=np.int64)
    key = c * n_rows + r  # column-major order = CSC order
    uniq, inverse = np.unique(key, return_inverse=True)
    ucols = uniq // n_rows
    urows = uniq % n_rows
    indptr = np.zeros(n_cols + 1, dtype=np.int64)
    np.add.at(indptr, ucols + 1, 1)
    indptr = np.cumsum(indptr)
    pat = CSCPattern(n_rows, n_cols, indptr, urows.astype(np.int64), urows.astype(np.int64), ucols.astype(np.int64))
    return pat, inverse.astype(np.int64).reshape(r.shape)


def build_coo_pattern(rows: IntArray, cols: IntArray, n_cols: int) -> tuple[IntArray, IntArray, IntArray]:
    """Unique COO entries ``(urows, ucols)`` of the coordinates and the position of each coordinate."""
    r = np.asarray(rows, dtype=np.int64)
    c = np.asarray(cols, dtype=np.int64)
    key = r * n_cols + c
    uniq, inverse = np.unique(key, return_inverse=True)
    return (uniq // n_cols).astype(np.int64), (uniq % n_cols).astype(np.int64), inverse.astype(np.int64).reshape(r.shape)
