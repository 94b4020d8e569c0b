"""BLAS and LAPACK on one thread: the matrices of a controller's tick are tiny.

OpenBLAS's thread pool makes a LAPACK call on a 4 x 4 matrix (``scipy.linalg.expm``, a solve)
slower by two orders of magnitude on a busy 2-core machine (threads that spin for work a single
core does in microseconds). :func:`limit_blas_threads` sets the process's BLAS pools to one thread
(threadpoolctl); the ``rti-tube`` command calls it at start, a user's own process may call it too.
It is not done on ``import rti_tube``: it changes the whole process.
"""

from __future__ import annotations

from typing import Any

__all__ = ["limit_blas_threads"]

_LIMITER: Any = None


#: The environment variables the BLAS libraries read when they load (a library loaded later, scipy's, follows them).
_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def limit_blas_threads(threads: int = 1) -> bool:
    """Limit this process's BLAS/LAPACK thread pools to ``threads``: those loaded now (threadpoolctl) and, unless the
    environment already says otherwise, those loaded later (their environment variables). Returns whether
    threadpoolctl was available."""
    global _LIMITER
    import os

    for name in _ENV:
        os.environ.setdefault(name, str(int(threads)))
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a core dependency
        return False
    _LIMITER = threadpool_limits(limits=int(threads), user_api="blas")
    return True
