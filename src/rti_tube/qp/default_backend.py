"""The library's QP backend: OSQP behind the :class:`~rti_tube.qp.backend.QPBackend` protocol.

The protocol (:mod:`rti_tube.qp.backend`) is what the control layer solves with; OSQP
(:mod:`rti_tube.qp.osqp_backend`, which implements the protocol) is imported only when the first
default backend is built, so that the control layer never imports it and a controller given its
own backend never loads OSQP.
"""

from __future__ import annotations

from .backend import QPBackend
from .settings import OSQPSettings

__all__ = ["default_backend"]


def default_backend(settings: OSQPSettings | None = None) -> QPBackend:
    """The library's QP backend: OSQP with ``settings`` (imported here, so that the control layer never imports it)."""
    from .osqp_backend import OSQPBackend

    return OSQPBackend(settings or OSQPSettings())
