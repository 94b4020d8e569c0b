"""The supervisor's own clock: which tick a timestamp is served as (docs/robustness.md R2).

The supervisor keeps its own tick count. A timestamp within ``time_jitter h`` of the next tick is
that tick; otherwise it is snapped to the nearest grid point (``TIME_OFF_GRID`` when it is more
than ``time_tol h`` off); one past the reference's end is never adopted (``TIME_PAST_END``); one
that is not the next tick (behind, repeated, non-finite, or more than ``1 + max_time_skip`` ticks
ahead) is not trusted: the tick is served as the next one (``TIME_REJECTED``). ``time_confirm``
consecutive timestamps that agree with each other (one tick apart) but not with the count make
the supervisor adopt the caller's clock (``TIME_RESYNC``; a backward move restarts the MPC).
"""

from __future__ import annotations

import math

from .supervisor_state import SupervisorState
from .tick_log import _PAST_END, TickEvent

__all__ = ["TickClock"]


class TickClock(SupervisorState):
    """The tick a timestamp is served as, and the periods since the last state (module docstring)."""

    def _serve_tick(self, t: float) -> tuple[int, int, int]:
        """The tick to serve for the timestamp ``t`` (R2): ``(k, J, events)``, ``J`` the periods since the last state."""
        s = self.settings
        ff = self.ff
        h = ff.h
        ev = 0
        kc: int | None = None
        last = ff.t.shape[0] - 1                  # the reference's last sample: no tick beyond it
        r = (t - float(ff.t[0])) / h if math.isfinite(t) else math.nan
        if math.isfinite(r) and abs(r) < 1e15:
            kc = int(round(r))
            # the next tick (after reset: the tick of reset's t0); within time_jitter of it, a timestamp
            # is that tick, whichever grid point is nearer (clock jitter, R2)
            expected = (self._k_last + 1) if self._k_last is not None else self._k_reset
            if abs(r - expected) < s.time_jitter:
                kc = expected
            if abs(r - kc) > s.time_tol:
                ev |= int(TickEvent.TIME_OFF_GRID)
            if kc > last:
                ev |= _PAST_END                   # past the reference: never trusted, never adopted
                kc = None
        if self._k_last is None:                  # the first tick after reset sets the time base
            if kc is None or kc < 0:
                ev |= int(TickEvent.TIME_REJECTED)
                kc = min(self._k_reset, last) if kc is None else 0
            return kc, 1, ev
        expected = self._k_last + 1
        if expected > last:
            # the supervisor's own count reached the reference's end: the last tick is served again
            ev |= _PAST_END
            self._t_streak = 0
            return last, max(last - self._k_state, 1), ev
        if kc is not None and 1 <= kc - self._k_last <= 1 + s.max_time_skip:
            self._t_streak = 0
            if kc > expected:
                ev |= int(TickEvent.TIME_SKIPPED)
            return kc, kc - self._k_state, ev
        # an untrusted timestamp: the tick is the next one, unless the caller's clock is confirmed
        if kc is not None and self._t_streak > 0 and kc == self._t_cand + 1:
            self._t_streak += 1
        else:
            self._t_streak = 1 if kc is not None else 0
        if kc is not None:
            self._t_cand = kc
        if kc is not None and kc >= 0 and self._t_streak >= s.time_confirm:
            self._t_streak = 0
            ev |= int(TickEvent.TIME_RESYNC)
            if kc <= self._k_last:
                self._restart = True          # a plan for a later time cannot be shifted back
                return kc, 1, ev
            return kc, kc - self._k_state, ev  # the caller's clock is trusted now: it says how long it was
        ev |= int(TickEvent.TIME_REJECTED)
        return expected, expected - self._k_state, ev
