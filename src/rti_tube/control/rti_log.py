"""What a tick of the real-time iteration reports: its status and the controller's per-tick log.

:class:`RTIStatus` is the outcome of one tick of :class:`~rti_tube.control.rti.RTIController`
(solved, solved inexactly, failed with the shifted previous plan applied, or no solve for a state
or a time it cannot serve: docs/robustness.md R2, R3); its integer is what every log stores.
:class:`RTILog` holds the tick's record: the phases' wall times, the QP iterations, the
backend's factorizations and solve times, the refreshes of a frozen Jacobian and the presolve.
"""

from __future__ import annotations

import enum

import numpy as np

from .._typing import FloatArray

__all__ = ["RTIStatus", "RTILog"]


class RTIStatus(enum.IntEnum):
    """Status of a tick; the integer value is what every log stores (``RTIStatus(code)`` decodes it)."""

    NO_QP = -1
    OK = 0
    INACCURATE = 1
    FAILED = 2
    NOT_STARTED = 3
    BAD_STATE = 4
    BAD_TIME = 5

    @property
    def message(self) -> str:
        return _STATUS_MESSAGES[self]

    @property
    def ok(self) -> bool:
        return self is RTIStatus.OK


_STATUS_MESSAGES = {
    RTIStatus.NO_QP: "no QP ran at this tick (the MPC was off)",
    RTIStatus.OK: "QP solved",
    RTIStatus.INACCURATE: "QP solved to reduced accuracy; its step was applied",
    RTIStatus.FAILED: "QP failed; the shifted previous plan is applied",
    RTIStatus.NOT_STARTED: "reset() has not been called",
    RTIStatus.BAD_STATE: "the measured state was not finite: nothing was solved; the shifted previous plan is applied",
    RTIStatus.BAD_TIME: "the time was behind the plan, not finite or past a shrinking horizon: the current plan's "
                        "first input is applied",
}


class RTILog:
    """Per-tick records in preallocated arrays (``n`` valid entries)."""

    FIELDS = ("t", "t_prepare", "t_feedback", "qp_iter", "status", "osqp_solve", "osqp_update", "cost", "refreshed",
              "presolve_iter", "rho_updates", "factorizations", "t_factor", "t_solve")
    _INT = ("qp_iter", "status", "refreshed", "presolve_iter", "rho_updates", "factorizations")

    def __init__(self, capacity: int) -> None:
        self.n = 0
        self._alloc(capacity)

    def _alloc(self, cap: int) -> None:
        old = {f: getattr(self, "_" + f, None) for f in self.FIELDS}
        for f in self.FIELDS:
            dtype = np.int64 if f in RTILog._INT else np.float64
            arr = np.zeros(cap, dtype=dtype)
            prev = old[f]
            if prev is not None:
                arr[: self.n] = prev[: self.n]
            setattr(self, "_" + f, arr)

    def record(self, t: float, t_prepare: float, t_feedback: float, qp_iter: int, status: int, osqp_solve: float,
               osqp_update: float, cost: float, refreshed: int, presolve_iter: int, rho_updates: int = 0,
               factorizations: int = 0, t_factor: float = 0.0, t_solve: float = 0.0) -> None:
        """Append one tick. ``factorizations``: KKT factorizations of the tick (matrix pushes, rho updates,
        constraint-class changes; :attr:`OSQPBackend.factorizations`); ``t_factor`` / ``t_solve`` [s]: wall
        time of the backend's matrix updates and solve calls in the tick (``prepare`` and ``feedback``)."""
        if self.n == self._t.shape[0]:
            self._alloc(2 * self.n)
        i = self.n
        self._factorizations[i], self._t_factor[i], self._t_solve[i] = factorizations, t_factor, t_solve
        self._t[i], self._t_prepare[i], self._t_feedback[i] = t, t_prepare, t_feedback
        self._qp_iter[i], self._status[i] = qp_iter, status
        self._osqp_solve[i], self._osqp_update[i], self._cost[i] = osqp_solve, osqp_update, cost
        self._refreshed[i], self._presolve_iter[i] = refreshed, presolve_iter
        self._rho_updates[i] = rho_updates
        self.n += 1

    def clear(self) -> None:
        self.n = 0

    def __getattr__(self, name: str) -> FloatArray:
        if name in RTILog.FIELDS:
            return getattr(self, "_" + name)[: self.n]
        raise AttributeError(name)
