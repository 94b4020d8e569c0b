"""Allocation-free vector helpers shared by the layers (numba, ``cache=True``)."""

from __future__ import annotations

import numpy as np
from numba import njit

from ._typing import FloatArray

__all__ = ["same_values", "all_finite", "max_abs"]


@njit(cache=True, nogil=True)
def same_values(a, b):  # type: ignore[no-untyped-def]  # pragma: no cover - numba
    """Whether two float vectors of equal length hold the same values (no allocation)."""
    if a.shape[0] != b.shape[0]:
        return False
    for i in range(a.shape[0]):
        if a[i] != b[i]:
            return False
    return True


@njit(cache=True, nogil=True)
def _all_finite(x):  # pragma: no cover - numba
    for i in range(x.shape[0]):
        if not np.isfinite(x[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def _max_abs(x):  # pragma: no cover - numba
    m = 0.0
    for i in range(x.shape[0]):
        v = abs(x[i])
        if v != v:          # NaN: the answer (a later finite entry must not replace it)
            return v
        if v > m:
            m = v
    return m


def max_abs(x: FloatArray) -> float:
    """``max |x_i|`` of a float vector (NaN if an entry is NaN), without allocation."""
    return float(_max_abs(x))


def all_finite(x: FloatArray) -> bool:
    """Whether every entry of the float vector ``x`` is finite (no allocation, no floating-point warning)."""
    return bool(_all_finite(x))
