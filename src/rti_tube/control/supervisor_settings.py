"""The settings of Algorithm 1 and of its safety layer (docs/robustness.md R1-R7).

:class:`SupervisorSettings` holds the switch's tolerance and the policy gains of eq. (52), the
shadow RTI, the actuator limit (R5), the measurement gate (R1, :mod:`rti_tube.control.gate`), the
fallback (R4, :mod:`rti_tube.control.fallback`), the time contract (R2,
:mod:`rti_tube.control.tick_clock`) and the recovery bound (R4, :mod:`rti_tube.control.recovery`).
A :class:`~rti_tube.control.supervisor.Supervisor` validates them against its controller when it
is built and when they change (R7, :meth:`Supervisor.reconfigure`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from .._validate import boolean, integer, one_of, optional_real, real
from ..errors import SettingsError
from .gate_settings import GateSettings
from .recovery import RecoverySettings

__all__ = ["SupervisorSettings", "FALLBACKS"]

#: The fallback choices of :class:`SupervisorSettings`.
FALLBACKS = ("auto", "plan", "ancillary")


@dataclass(frozen=True, slots=True, kw_only=True)
class SupervisorSettings:
    """Settings of Algorithm 1 and of its safety layer (module docstring, docs/robustness.md).

    Attributes
    ----------
    tolerance : float
        Output error that switches the MPC on [m or rad] (> 0).
    k_m, k_a : float
        Policy gains of eq. (52) (``|k| <= 1e6``).
    c_min : float
        Lower bound of the tube width at activation [J].
    mpc_always : bool
        Keep the MPC on at every tick (for comparisons; not Algorithm 1).
    shadow : bool
        Keep the RTI running (not applied) while the MPC is off, so that switching it on costs
        a warm-started tick instead of a cold start (the applied input is Algorithm 1's either
        way; the compute is spent every tick).
    u_max : float, optional
        Actuator limit ``|u_i| <= u_max`` of the returned input [N or N m] (R5). With a problem
        that has its own ``u_max`` the smaller applies; ``None``: the problem's, if any.
    gate : GateSettings
        The measurement gate (R1): envelope, consistency threshold, rejections before the
        sensor counts as lost.
    fallback : {"auto", "plan", "ancillary"}
        The safe input (R4): ``"ancillary"``, the IDA-PBC law alone (refused at construction
        where it is not stable under the zero-order hold); ``"plan"``, the shifted plan's input
        while it lasts, then ``u_ff``; ``"auto"``: the plan while it lasts, then the ancillary law
        where it is ZOH-stable (``u_ff`` where it is not).
    max_failures : int
        Consecutive failed QPs after which the fallback replaces the policy computed from the
        shifted plan (>= 1).
    time_tol : float
        Offset from the grid, in periods, above which a timestamp is flagged ``TIME_OFF_GRID``
        (it is snapped to the nearest grid point either way), in ``[0, 0.5]``.
    max_time_skip : int
        Ticks a timestamp may skip and still be trusted at once (0: only the next tick is).
    time_confirm : int
        Consecutive untrusted timestamps, one tick apart, after which the caller's clock is
        adopted (>= 1).
    time_jitter : float
        Clock jitter tolerated, in periods, in ``[0, 1)``: a timestamp less than ``time_jitter h``
        from the next tick's time is that tick (never a skip, never a re-sync, never a cold
        restart), whichever grid point it is nearest to (R2).
    recovery : RecoverySettings
        The bound of every input that does not come from an accepted solve, and the blend after a
        re-acquisition of the sensor (R4, :mod:`rti_tube.control.recovery`).
    """

    tolerance: float
    k_m: float = 1.0
    k_a: float = 1.0
    c_min: float = 0.0
    mpc_always: bool = False
    shadow: bool = False
    u_max: float | None = None
    gate: GateSettings = field(default_factory=GateSettings)
    fallback: Literal["auto", "plan", "ancillary"] = "auto"
    max_failures: int = 3
    time_tol: float = 0.01
    max_time_skip: int = 0
    time_confirm: int = 2
    time_jitter: float = 0.75
    recovery: RecoverySettings = field(default_factory=RecoverySettings)

    def __post_init__(self) -> None:
        real(self.tolerance, "tolerance", lo=0.0, lo_open=True)
        real(self.k_m, "k_m", lo=-1e6, hi=1e6)
        real(self.k_a, "k_a", lo=-1e6, hi=1e6)
        real(self.c_min, "c_min", lo=0.0, hi=1e12, unit="J")
        boolean(self.mpc_always, "mpc_always")
        boolean(self.shadow, "shadow")
        optional_real(self.u_max, "u_max", lo=0.0, lo_open=True)
        if not isinstance(self.gate, GateSettings):
            raise SettingsError(f"`gate` must be a GateSettings, got {type(self.gate).__name__}.")
        one_of(self.fallback, "fallback", FALLBACKS)
        integer(self.max_failures, "max_failures", lo=1, hi=10**6)
        real(self.time_tol, "time_tol", lo=0.0, hi=0.5)
        integer(self.max_time_skip, "max_time_skip", lo=0, hi=10**6)
        integer(self.time_confirm, "time_confirm", lo=1, hi=10**6)
        real(self.time_jitter, "time_jitter", lo=0.0, hi=1.0, hi_open=True)
        if not isinstance(self.recovery, RecoverySettings):
            raise SettingsError(f"`recovery` must be a RecoverySettings, got {type(self.recovery).__name__}.")
