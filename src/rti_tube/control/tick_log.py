"""The supervisor's record of every tick: what happened besides Algorithm 1 (:class:`TickEvent`) and the log.

:class:`TickEvent` flags the safety layer's actions at a tick (docs/robustness.md): a sample the
gate replaced (R1), a timestamp it did not trust (R2), a clamped iterate (R3), the fallback, the
shifted plan and the recovery bound (R4), the actuator limit (R5), a caught fault (R6), and the
tube criterion's reasons to keep the MPC on (D3). :class:`SupervisorLog` holds one row per tick:
the error, the inputs (applied, feed-forward, MPC, ancillary), the tube's rate and width
(paper-errata 4.4; F3's measured and promised widths), the estimate, the RTI status, the events,
the state used and the shifted plan's inputs the ``"plan"`` fallback reads.
"""

from __future__ import annotations

import enum

import numpy as np
import numpy.typing as npt

from .._typing import FloatArray
from .rti_log import RTIStatus

__all__ = ["TickEvent", "SupervisorLog", "PLAN_KEEP"]

#: Inputs of the shifted plan kept per MPC tick for the ``"plan"`` fallback.
PLAN_KEEP = 16


class TickEvent(enum.IntFlag):
    """What happened at a tick besides Algorithm 1 itself (``log.events``; ``TickEvent(code)`` decodes)."""

    NONE = 0
    #: the sample was not finite / outside the envelope / inconsistent: the prediction was used (R1)
    SAMPLE_NONFINITE = 1
    SAMPLE_OUTSIDE_ENVELOPE = 2
    SAMPLE_INCONSISTENT = 4
    #: more than ``gate.max_rejections`` consecutive samples rejected (R1)
    SENSOR_LOST = 8
    #: the timestamp was more than ``time_tol h`` off the grid (snapped) (R2)
    TIME_OFF_GRID = 16
    #: the timestamp skipped up to ``max_time_skip`` ticks (accepted) (R2)
    TIME_SKIPPED = 32
    #: the timestamp was not trusted: the tick was served as the next one (R2)
    TIME_REJECTED = 64
    #: the supervisor adopted the caller's clock (R2)
    TIME_RESYNC = 128
    #: the input was clipped to ``u_max`` (R5)
    SATURATED = 256
    #: the fallback input was applied (R4)
    FALLBACK = 512
    #: an exception inside the tick was caught; the state was restored (R6)
    FAULT = 1024
    #: the plan's ``alpha`` was below ``alpha_min`` (beyond :data:`ALPHA_TOL`) or NaN and was clamped (R3)
    ITERATE_CLAMPED = 2048
    #: an MPC tick applied the shifted previous plan: its QP failed or did not run (RTI status FAILED,
    #: BAD_STATE or BAD_TIME); the input was held to the recovery bound (R4)
    PLAN_SHIFTED = 4096
    #: the gate re-acquired the sensor after a rejection streak, the used state jumping beyond one period's
    #: threshold of the prediction; the next inputs are held to the recovery bound (R1, R4)
    REACQUIRED = 8192
    #: the sample disagreed with the model's prediction but agreed with the sensor's own history (a smooth
    #: model error, not a sensor fault): used (R1)
    MODEL_MISMATCH = 16384
    #: the recovery bound or the blend after a re-acquisition changed the input (R4)
    RECOVERY_LIMITED = 32768
    #: the timestamp (or the supervisor's own count) was past the reference's last sample: served as the last tick (R2)
    TIME_PAST_END = 65536
    #: the sample was identical to the previous one while the model predicts motion (a stale sensor) (R1)
    SAMPLE_STALE = 131072
    #: the error was inside the tolerance but the feed-forward alone could leave the output limits within the
    #: look-ahead of :class:`~rti_tube.control.switching.TubeSwitch`: the MPC was kept on (D3)
    LIMITS_AT_RISK = 1 << 20
    #: the error was inside the tolerance but the feed-forward's own prediction leaves the tolerance band within
    #: the switch's look-ahead: the MPC was kept on instead of chattering off and on (D3)
    DRIFT_PREDICTED = 1 << 21

    @classmethod
    def rejected_sample(cls) -> TickEvent:
        """The flags of a rejected sample."""
        return cls.SAMPLE_NONFINITE | cls.SAMPLE_OUTSIDE_ENVELOPE | cls.SAMPLE_INCONSISTENT | cls.SAMPLE_STALE


#: the time events of R2 and the fault flags, as plain ints (TickEvent's ``|`` costs a call per tick)
_TIME_EVENTS = int(TickEvent.TIME_OFF_GRID | TickEvent.TIME_SKIPPED | TickEvent.TIME_REJECTED | TickEvent.TIME_RESYNC)
_FAULT_FALLBACK = int(TickEvent.FAULT | TickEvent.FALLBACK)
_REACQUIRED = int(TickEvent.REACQUIRED)
_MODEL_MISMATCH = int(TickEvent.MODEL_MISMATCH)
_PLAN_SHIFTED = int(TickEvent.PLAN_SHIFTED)
_RECOVERY_LIMITED = int(TickEvent.RECOVERY_LIMITED)
_PAST_END = int(TickEvent.TIME_PAST_END)


class SupervisorLog:
    """Per-tick records (preallocated, doubled when full; ``n`` valid rows).

    ``x`` is the state the tick used (the sample, or the prediction that replaced it);
    ``events`` the :class:`TickEvent` flags; ``gate_ratio`` the gate's innovation ratio (> 1
    rejects); ``k`` the tick served; ``u_plan[i, j]`` the shifted plan's applied input ``j``
    ticks after tick ``i`` (``plan_len[i]`` valid), for the ``"plan"`` fallback.
    """

    NAMES = ("t", "e", "used_mpc", "u_applied", "u_ff", "u_mpc", "u_aux", "alpha", "c", "c_plan", "dtil", "status",
             "events", "x", "gate_ratio", "k")

    # the records, set by _alloc (annotations for type checkers, as TickLog does)
    t: FloatArray
    e: FloatArray
    used_mpc: npt.NDArray[np.bool_]
    u_applied: FloatArray
    u_ff: FloatArray
    u_mpc: FloatArray
    u_aux: FloatArray
    alpha: FloatArray
    c: FloatArray
    c_plan: FloatArray
    dtil: FloatArray
    status: npt.NDArray[np.int64]
    events: npt.NDArray[np.int64]
    x: FloatArray
    gate_ratio: FloatArray
    k: npt.NDArray[np.int64]
    u_plan: FloatArray
    plan_len: npt.NDArray[np.int64]
    capacity: int

    def __init__(self, capacity: int, m: int, n: int) -> None:
        self.n = 0
        self._m, self._nq = m, n
        self._alloc(max(int(capacity), 1))

    def _alloc(self, cap: int) -> None:
        m, n = self._m, self._nq
        new = {
            "t": np.zeros(cap), "e": np.zeros(cap), "used_mpc": np.zeros(cap, dtype=bool),
            "u_applied": np.zeros((cap, m)), "u_ff": np.zeros((cap, m)), "u_mpc": np.full((cap, m), np.nan),
            "u_aux": np.full((cap, m), np.nan), "alpha": np.full(cap, np.nan), "c": np.full(cap, np.nan),
            "c_plan": np.full(cap, np.nan), "dtil": np.zeros((cap, n)),
            "status": np.full(cap, int(RTIStatus.NO_QP), dtype=np.int64),   # RTIStatus codes
            "events": np.zeros(cap, dtype=np.int64), "x": np.full((cap, 2 * n), np.nan),
            "gate_ratio": np.zeros(cap), "k": np.zeros(cap, dtype=np.int64),
            "u_plan": np.full((cap, PLAN_KEEP, m), np.nan), "plan_len": np.zeros(cap, dtype=np.int64),
        }
        k = self.n
        for name, arr in new.items():
            old = getattr(self, name, None)
            if old is not None and k:
                arr[:k] = old[:k]
            setattr(self, name, arr)
        self.capacity = cap

    def next_row(self) -> int:
        """Index of the row the next tick writes (grows the arrays when full)."""
        if self.n >= self.capacity:
            self._alloc(2 * self.capacity)
        return self.n

    def clear_row(self, i: int) -> None:
        """Reset row ``i`` to its empty values (before a tick writes it)."""
        self.u_mpc[i] = np.nan
        self.u_aux[i] = np.nan
        self.alpha[i] = np.nan
        self.c[i] = np.nan
        self.c_plan[i] = np.nan
        self.status[i] = int(RTIStatus.NO_QP)
        self.events[i] = 0
        self.gate_ratio[i] = 0.0
        self.plan_len[i] = 0

    def view(self) -> dict[str, FloatArray]:
        """The valid part of every record, by name (copies)."""
        k = self.n
        return {name: getattr(self, name)[:k].copy() for name in self.NAMES}
