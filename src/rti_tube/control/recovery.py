"""Bounded recovery inputs: the input of a tick that did not come from an accepted solve (docs/robustness.md R4).

Algorithm 1 normally applies the policy of an accepted QP (eq. 52) or the feed-forward ``u_ff``.
Every other input is a *recovery* input, and each is bounded, with or without ``u_max``:

* the fallback (the shifted plan, the ancillary law alone, ``u_ff``), the fixed-rate runner's
  miss policies built on it, and the tick that caught an exception;
* an MPC tick whose QP failed or did not run and that applies the shifted previous plan
  (``TickEvent.PLAN_SHIFTED``);
* the ticks after the measurement gate **re-acquired** the sensor (``TickEvent.REACQUIRED``): the
  used state jumps from the dead-reckoned prediction to the sample, and the policy's response to
  the jump is not a response to a physical change over one period.

The bound is a multiple of the nominal input envelope, ``|u_i| <= U_i`` with::

    U_i = min(input_scale * max_k |u_ff,i(t_k)|, input_range_i)

``max_k |u_ff|`` the largest feed-forward input of P1 over the reference (the motion the
design was made for) and ``input_range`` the actuator range a system declares
(:attr:`RecoverySettings.input_range`; ``System.input_range``). An input the feed-forward
never uses (``max |u_ff,i| = 0``) is bounded by the declared range only.

After a re-acquisition the next ``window_ticks`` inputs stay within ``U``; optionally the first
``ramp_ticks`` of them blend from the input the plant held before the jump, ``u_0``, to the
policy ``pi``::

    u_(k_r + j) = u_0 + (j + 1) / ramp_ticks (pi - u_0),   j = 0 .. ramp_ticks - 1

so that the re-acquiring tick moves the input by at most ``1 / ramp_ticks`` of what the policy
asks (the default ``ramp_ticks = 1`` applies the policy clipped to ``U``). The supervisor's
actuator limit ``u_max`` (R5) applies on top.
:class:`RecoveryLimiter` does the bookkeeping without allocating.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._validate import integer, is_real, real
from ..errors import SettingsError

__all__ = ["RecoverySettings", "RecoveryLimiter", "nominal_envelope"]


@dataclass(frozen=True, slots=True, kw_only=True)
class RecoverySettings:
    """How recovery inputs are bounded (module docstring; docs/robustness.md R4).

    Attributes
    ----------
    input_scale : float
        ``U = input_scale * max |u_ff|`` per input: the recovery bound as a multiple of the
        nominal envelope (>= 1; ``inf``: no bound but the declared range and ``u_max``).
    input_range : tuple of float, optional
        The actuator's range ``|u_i| <= input_range[i]`` [N or N m], one value or one per input
        (``System.input_range``); the recovery bound never exceeds it. ``None``: not declared.
    ramp_ticks : int
        Ticks over which the input blends from the held input to the policy after a
        re-acquisition (1, the default: no blend, the policy clipped to ``U``; on the inertia wheel
        under Algorithm 1 a blend over 3 ticks delays the correction after a burst of bad samples
        and 5 of 20 runs recover only after 54 to 64 ticks instead of at once).
    window_ticks : int
        Ticks after a re-acquisition whose input stays within ``U`` (>= ``ramp_ticks``).
    """

    input_scale: float = 3.0
    input_range: tuple[float, ...] | None = None
    ramp_ticks: int = 1
    window_ticks: int = 20

    def __post_init__(self) -> None:
        v = self.input_scale
        if not (is_real(v) and (float(v) >= 1.0)):  # type: ignore[arg-type]
            raise SettingsError(f"`input_scale` must be a number >= 1 (inf: unbounded), got {v!r}.")
        object.__setattr__(self, "input_scale", float(v))  # type: ignore[arg-type]
        if self.input_range is not None:
            r = (self.input_range,) if is_real(self.input_range) else self.input_range
            if not isinstance(r, (tuple, list)) or not r:
                raise SettingsError(f"`input_range` must be a number or a sequence of numbers > 0, got {r!r}.")
            vals = tuple(real(x, "input_range", lo=0.0, lo_open=True, hi=1e12) for x in r)
            object.__setattr__(self, "input_range", vals)
        integer(self.ramp_ticks, "ramp_ticks", lo=1, hi=10**4)
        integer(self.window_ticks, "window_ticks", lo=1, hi=10**6)
        if self.window_ticks < self.ramp_ticks:
            raise SettingsError(f"`window_ticks` ({self.window_ticks}) must be >= `ramp_ticks` ({self.ramp_ticks}).")


def nominal_envelope(u_ff: ArrayLike) -> FloatArray:
    """``max_k |u_ff,i(t_k)|`` per input over a feed-forward of shape ``(K, m)`` (non-finite rows ignored)."""
    U = np.asarray(u_ff, dtype=np.float64)
    if U.ndim != 2:
        raise SettingsError(f"`u_ff` must have shape (K, m), got {U.shape}.")
    rows = np.all(np.isfinite(U), axis=1)
    return np.max(np.abs(U[rows]), axis=0) if rows.any() else np.zeros(U.shape[1])


class RecoveryLimiter:
    """The recovery bound ``U`` and the blend after a re-acquisition (module docstring), allocation-free.

    Parameters
    ----------
    settings : RecoverySettings
    u_ff : array_like, shape (K, m)
        The feed-forward on the grid (its envelope scales the bound).
    u_max : float, optional
        The actuator limit of the supervisor (the bound never exceeds it).

    Attributes
    ----------
    bound : ndarray, shape (m,)
        ``U`` per input (``inf`` where nothing bounds it).
    """

    def __init__(self, settings: RecoverySettings, u_ff: ArrayLike, u_max: float | None = None) -> None:
        if not isinstance(settings, RecoverySettings):
            raise SettingsError(f"`recovery` must be a RecoverySettings, got {type(settings).__name__}.")
        self.settings = settings
        env = nominal_envelope(u_ff)
        m = env.shape[0]
        with np.errstate(invalid="ignore"):
            b = np.where(env > 0.0, settings.input_scale * env, np.inf)
        if settings.input_range is not None:
            r = settings.input_range
            if len(r) not in (1, m):
                raise SettingsError(f"`input_range` has {len(r)} values for a system with m = {m} inputs (give 1 or {m}).")
            b = np.minimum(b, np.broadcast_to(np.asarray(r, dtype=np.float64), (m,)))
        if u_max is not None and math.isfinite(float(u_max)):
            b = np.minimum(b, float(u_max))
        self.bound = np.ascontiguousarray(b, dtype=np.float64)
        self._neg = -self.bound
        self._u0 = np.zeros(m)
        self._tmp = np.zeros(m)
        self._left = 0          # ticks of the window left
        self._done = 0          # ticks of the window served
        self._saved = (0, 0)
        self._saved_u0 = np.zeros(m)
        #: re-acquisition windows started, and ticks whose input this limiter changed
        self.windows = 0
        self.limited = 0

    @property
    def active(self) -> bool:
        """Whether a re-acquisition window is open."""
        return self._left > 0

    def reset(self) -> None:
        self._left = 0
        self._done = 0

    def save(self) -> None:
        self._saved = (self._left, self._done)
        np.copyto(self._saved_u0, self._u0)

    def restore(self) -> None:
        self._left, self._done = self._saved
        np.copyto(self._u0, self._saved_u0)

    def start(self, u_held: FloatArray) -> None:
        """Open a window after a re-acquisition; ``u_held`` is the input the plant held before the jump."""
        if np.all(np.isfinite(u_held)):
            np.copyto(self._u0, u_held)
        else:
            self._u0[:] = 0.0
        np.clip(self._u0, self._neg, self.bound, out=self._u0)
        self._left = self.settings.window_ticks
        self._done = 0
        self.windows += 1

    def clip(self, u: FloatArray) -> bool:
        """Clip ``u`` in place to ``U``; whether it changed."""
        np.clip(u, self._neg, self.bound, out=self._tmp)
        if np.array_equal(self._tmp, u):
            return False
        np.copyto(u, self._tmp)
        self.limited += 1
        return True

    def shape(self, u: FloatArray, recovery: bool) -> bool:
        """Shape this tick's input ``u`` in place: the blend and ``U`` inside a window, ``U`` for a recovery
        input (``recovery``: a fallback or a shifted plan) outside one. Whether the input changed."""
        if self._left > 0:
            j = self._done
            self._done += 1
            self._left -= 1
            changed = False
            B = self.settings.ramp_ticks
            if j < B - 1:
                w = (j + 1) / B
                np.subtract(u, self._u0, out=self._tmp)
                self._tmp *= w
                self._tmp += self._u0
                changed = not np.array_equal(self._tmp, u)
                np.copyto(u, self._tmp)
            clipped = self.clip(u)
            if changed and not clipped:
                self.limited += 1
            return changed or clipped
        if recovery:
            return self.clip(u)
        return False
