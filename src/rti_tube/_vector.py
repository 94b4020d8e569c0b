"""Allocation-free vector helpers shared by the layers (numba, ``cache=True``)."""

from __future__ import annotations

from numba import njit


@njit(cache=True, nogil=True)
def same_values(a, b):  # type: ignore[no-untyped-def]  # pragma: no cover - numba
    """Whether two float vectors of equal length hold the same values (no allocation)."""
    if a.shape[0] != b.shape[0]:
        return False
    for i in range(a.shape[0]):
        if a[i] != b[i]:
            return False
    return True
