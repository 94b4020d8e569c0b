"""The settings of the measurement gate and its verdict on a sample (docs/robustness.md R1).

:class:`GateSettings` says which of the tests of :mod:`rti_tube.control.gate` run and with which
bounds (the envelope, the consistency threshold's acceleration and noise bounds, the declared
force, measurement and plant bounds, the re-acquisition from the sensor's history, the stale
test); :class:`GateStatus` is the gate's verdict on one sample, the integer the supervisor's log
stores.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from .._validate import boolean, integer, is_real
from ..errors import SettingsError

__all__ = ["GateSettings", "GateStatus"]


def _bound_tuple(value: object, name: str, *, allow_inf: bool) -> tuple[float, ...]:
    """A scalar or a sequence of bounds > 0 (``inf`` allowed where `allow_inf`), as a tuple."""
    if is_real(value):
        vals = (value,)
    elif isinstance(value, (tuple, list, np.ndarray)):
        vals = tuple(np.asarray(value, dtype=object).ravel()) if isinstance(value, np.ndarray) else tuple(value)
    else:
        raise SettingsError(f"`{name}` must be a number or a sequence of numbers, got {value!r}.")
    out = []
    for v in vals:
        if not is_real(v):
            raise SettingsError(f"`{name}` must hold real numbers, got {v!r}.")
        f = float(v)  # type: ignore[arg-type]
        if math.isnan(f) or f <= 0.0 or (math.isinf(f) and not allow_inf):
            kind = "> 0 (inf: unbounded)" if allow_inf else "finite and > 0"
            raise SettingsError(f"`{name}` must hold bounds {kind}, got {f}.")
        out.append(f)
    return tuple(out)


def _nonneg_tuple(value: object, name: str) -> tuple[float, ...]:
    """A sequence of finite bounds >= 0 (at most 1e12), as a tuple."""
    if is_real(value):
        value = (value,)
    if not isinstance(value, (tuple, list, np.ndarray)) or len(value) == 0:
        raise SettingsError(f"`{name}` must be a non-empty sequence of bounds >= 0, got {value!r}.")
    out = []
    for v in (np.asarray(value, dtype=object).ravel() if isinstance(value, np.ndarray) else value):
        if not is_real(v) or not (0.0 <= float(v) <= 1e12):  # type: ignore[arg-type]
            raise SettingsError(f"`{name}` must hold finite bounds >= 0 (at most 1e12), got {v!r}.")
        out.append(float(v))  # type: ignore[arg-type]
    return tuple(out)


def _param_sets(value: object) -> tuple[tuple[tuple[str, float], ...], ...]:
    """``((name, value), ...)`` parameter sets, as nested tuples of (str, float)."""
    if not isinstance(value, (tuple, list)):
        raise SettingsError(f"`plant_params` must be a sequence of parameter sets ((name, value), ...), got {value!r}.")
    sets = []
    for ps in value:
        if not isinstance(ps, (tuple, list)):
            raise SettingsError(f"`plant_params`: a parameter set is a sequence of (name, value) pairs, got {ps!r}.")
        pairs = []
        for pair in ps:
            if not (isinstance(pair, (tuple, list)) and len(pair) == 2 and isinstance(pair[0], str) and is_real(pair[1])
                    and math.isfinite(float(pair[1]))):
                raise SettingsError(f"`plant_params`: expected (name, finite number) pairs, got {pair!r}.")
            pairs.append((pair[0], float(pair[1])))
        sets.append(tuple(pairs))
    return tuple(sets)


@dataclass(frozen=True, slots=True, kw_only=True)
class GateSettings:
    """Settings of the measurement gate (module docstring; docs/robustness.md R1).

    Attributes
    ----------
    enabled : bool
        ``False``: only non-finite samples are replaced (by the prediction); no envelope and no
        consistency check.
    consistency : bool
        Check each sample against the model's prediction (3 of the module docstring). Off where
        the plant's input is not held over the period (an inner ancillary loop): the held-input
        prediction does not describe that plant. The finiteness and envelope checks stay.
    q_max, dq_max : float or tuple of float
        Physical envelope ``|q_i| <= q_max[i]``, ``|dq_i| <= dq_max[i]`` [position, velocity units];
        one bound for all coordinates or one per coordinate; ``()``: unbounded, ``inf`` entries:
        that coordinate unbounded.
    accel_bound : float or tuple of float, optional
        ``a_i``: the largest acceleration the model may miss, per coordinate or one for all
        [position unit / s^2]. ``None``: twice the largest acceleration of the nominal
        (feed-forward) motion, :func:`default_gate_bounds`.
    noise : float or tuple of float, optional
        Bound of the sensor noise per state component ``(q, dq)``, or one for all [state units].
        ``None``: 1 % of the largest position (velocity) of the nominal motion, one number per
        kind, :func:`default_gate_bounds`.
    max_rejections : int
        Consecutive rejections after which the sensor is declared **lost** (``SENSOR_LOST`` in the
        supervisor's events, :attr:`MeasurementGate.lost_events`, one warning in the
        ``rti_tube`` logger). The safe action is the same dead reckoning, reported: the
        supervisor keeps controlling the predicted state, and re-synchronizes on the first
        sample that passes the gate (the model's prediction with its grown threshold, or the
        sensor's own history, ``reacquire``).
    substeps : int, optional
        Runge-Kutta steps of the prediction per period. ``None``: ``ceil(4 h rho)``, ``rho`` the
        spectral radius of the model's open-loop Jacobian at the start of the nominal motion
        (:func:`default_substeps`; RK4's error per step is then below 1e-5 of the state), 1 for
        the inertia wheel at 1.25 ms, 9 for the two-mass system at 0.25 s.
    force : tuple of float, optional
        Declared bound on the unknown generalized force on each coordinate of the true plant
        [N or N m] (``TubeBounds.force``, ``Scenario.tube_force``); with ``measurement`` and
        ``plant_params`` the gate never rejects a sample these bounds make possible
        (:func:`declared_bounds`). ``None``: not declared.
    measurement : tuple of float, optional
        Declared bound on the measurement error of each state component (2n values, state units;
        ``TubeBounds.measurement``, ``Scenario.tube_measurement``). ``None``: not declared.
    plant_params : tuple of parameter sets
        The true plants besides the model the bounds hold for, each as ``(name, value)`` pairs of
        the model's parameters (``Scenario.tube_plant_params``: the ends of a damper range).
    reacquire : int
        ``R``: a sample the model's prediction rejects is used when the raw samples' last ``R``
        one-period innovations are inside the threshold, or changed by less than it over the last
        ``R`` periods (module docstring, 4). A true sensor is then re-acquired at its ``R + 1``-th
        sample (the first has a faulty predecessor) under the declared bounds, and at its
        ``R + 2``-th under a smooth model error beyond them.
    stale : bool
        Reject a sample bit-identical to the previous one while the model predicts motion beyond
        the noise bound (a sensor that stopped updating; module docstring, 5).
    """

    enabled: bool = True
    consistency: bool = True
    q_max: tuple[float, ...] = ()
    dq_max: tuple[float, ...] = ()
    accel_bound: float | tuple[float, ...] | None = None
    noise: float | tuple[float, ...] | None = None
    max_rejections: int = 10
    substeps: int | None = None
    force: tuple[float, ...] | None = None
    measurement: tuple[float, ...] | None = None
    plant_params: tuple[tuple[tuple[str, float], ...], ...] = ()
    reacquire: int = 2
    stale: bool = True

    def __post_init__(self) -> None:
        boolean(self.enabled, "enabled")
        boolean(self.consistency, "consistency")
        object.__setattr__(self, "q_max", _bound_tuple(self.q_max, "q_max", allow_inf=True))
        object.__setattr__(self, "dq_max", _bound_tuple(self.dq_max, "dq_max", allow_inf=True))
        for name in ("accel_bound", "noise"):
            if getattr(self, name) is not None:
                t = _bound_tuple(getattr(self, name), name, allow_inf=False)
                if not t or max(t) > 1e12:
                    raise SettingsError(f"`{name}` must hold one or more bounds of at most 1e12, got {t}.")
                object.__setattr__(self, name, t)
        integer(self.max_rejections, "max_rejections", lo=1, hi=10**6)
        if self.substeps is not None:
            integer(self.substeps, "substeps", lo=1, hi=1000)
        for name in ("force", "measurement"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, _nonneg_tuple(v, name))
        object.__setattr__(self, "plant_params", _param_sets(self.plant_params))
        integer(self.reacquire, "reacquire", lo=1, hi=100)
        boolean(self.stale, "stale")

    @classmethod
    def disabled(cls) -> GateSettings:
        """No envelope and no consistency check (non-finite samples are still replaced)."""
        return cls(enabled=False)


class GateStatus(enum.IntEnum):
    """Verdict of the gate on one sample (the integer is what the supervisor's log stores)."""

    ACCEPTED = 0
    NONFINITE = 1
    OUTSIDE_ENVELOPE = 2
    INCONSISTENT = 3
    STALE = 4

    @property
    def message(self) -> str:
        return _GATE_MESSAGES[self]

    @property
    def rejected(self) -> bool:
        return self is not GateStatus.ACCEPTED


_GATE_MESSAGES = {
    GateStatus.ACCEPTED: "sample used",
    GateStatus.NONFINITE: "sample not finite: the model's prediction was used",
    GateStatus.OUTSIDE_ENVELOPE: "sample outside the physical envelope: the model's prediction was used",
    GateStatus.INCONSISTENT: "sample inconsistent with the model's one-step prediction: the prediction was used",
    GateStatus.STALE: "sample identical to the previous one while the model predicts motion (a sensor that stopped "
                      "updating): the prediction was used",
}
