"""The measurement gate of Algorithm 1: a sample is used only if it is plausible and consistent with the model.

Each sample ``x_k`` the supervisor receives passes these checks before anything uses it
(docs/robustness.md, R1):

1. **finite** -- every entry is a finite number;
2. **envelope** -- inside the physical envelope ``|q_i| <= q_max[i]``, ``|dq_i| <= dq_max[i]``
   (:class:`~rti_tube.studies.system.Envelope` of the system, or bounds given directly);
3. **consistent** -- close to the model's one-step prediction ``xhat_k`` from the last used state
   with the input actually applied since (and the disturbance estimate, when there is one).
   With ``J`` the ticks since the last accepted sample (1 in normal operation),
   component ``i`` of the innovation ``x_k - xhat_k`` must satisfy::

       |q_i - qhat_i|   <= noise_q_i  + a_i (J h)^2 / 2
       |dq_i - dqhat_i| <= noise_dq_i + a_i  J h

   ``a_i`` bounds the acceleration the model may miss (a disturbance, a parameter error) and
   ``noise`` the sensor noise: the threshold is what an unmodelled acceleration of at most ``a``
   and the noise can explain, so it scales with the system's own magnitudes and grows while
   the gate dead-reckons.

   Where the bounds of the true plant are declared (:class:`GateSettings` ``force``,
   ``measurement``, ``plant_params``: the sampled tube's
   :class:`~rti_tube.ancillary.sampled_tube.TubeBounds` and damper range), each component's
   threshold is at least the one-period worst case those bounds allow (:func:`declared_bounds`,
   derived as :func:`~rti_tube.ancillary.sampled_tube.sampled_tightening` derives ``beta_1``)::

       beta_i = mu_i + sum_j |Phi_ij| mu_j + sum_c G_ic (f_c + |dtil_c|) + sum_k Gm_ik |x_k|

   (``mu`` the measurement bound at both ends of the period, ``Phi`` the model's one-period
   transition, ``G`` the integrated response to a force on coordinate ``c`` against which the
   estimate ``dtil`` is also wrong, ``Gm`` the response to the damper range), times
   :data:`DECLARED_MARGIN`: a sample the declared bounds make possible is never rejected.

4. **the sensor's own history** -- a sample the model's prediction rejects is still used when
   the last ``reacquire`` one-period innovations of the *raw* samples (each against the model's
   prediction from the raw sample before it) are inside the one-period threshold (the sensor
   agrees with the model again: a re-acquisition), or when they changed by less than that
   threshold from period to period (a persistent, smooth model error such as a friction far
   outside the model, which a sensor fault does not produce). A burst of independent outliers
   passes neither; a step of the sensor that persists for ``reacquire + 1`` periods is taken as
   the plant's.
5. **not stale** -- a sample bit-identical to the one before, while the model predicts that the
   state moved by more than the noise bound over the period, is a sensor that stopped updating
   (``STALE``).

A rejected sample is replaced by the prediction ``xhat_k`` (dead reckoning); the caller does not
update its disturbance observer from it. A sample the model's prediction admits deviates from it
by at most the threshold, so it moves the input by at most the law's (or the plan's) gain times
the threshold. A re-acquisition (a sample admitted by test 4 after a rejection) can move the
state further: :attr:`MeasurementGate.reacquired` says so, and the supervisor limits the input
of the ticks that follow (:mod:`rti_tube.control.recovery`).

Prediction: ``substeps`` classical Runge-Kutta steps per period of the nominal model with the
held input (as many as the model's fastest open-loop mode needs), in preallocated buffers (a
small dense solve per stage: ``n`` is small).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numba import njit

from .._typing import ArrayLike, FloatArray
from .._validate import boolean, integer, is_real
from ..errors import SettingsError, UsageError
from ..models.base import MechanicalModel
from .._vector import same_values

__all__ = ["GateSettings", "GateStatus", "MeasurementGate", "DeclaredBounds", "declared_bounds", "default_gate_bounds",
           "default_substeps", "all_finite", "max_abs", "DECLARED_MARGIN"]

#: Factor on the threshold derived from the declared bounds: the bound is linearized along the
#: nominal motion (the largest over its samples) and the force's response over one period is the
#: linear one; 1.25 covers the states and input changes the linearization does not see.
DECLARED_MARGIN = 1.25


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


@njit(cache=True, nogil=True)
def _inside(x, q_max, dq_max, n, on):  # pragma: no cover - numba
    """``x`` finite and, with ``on``, ``|q_i| <= q_max_i`` and ``|dq_i| <= dq_max_i``."""
    for i in range(n):
        a = x[i]
        b = x[n + i]
        if not (np.isfinite(a) and np.isfinite(b)):
            return False
        if on and (abs(a) > q_max[i] or abs(b) > dq_max[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def _thresholds_into(thr, accel, noise, T, h, n, decl, meas1, Gf, force, dtil, has_d, Gm, xa, xb, margin):  # pragma: no cover - numba
    """The consistency threshold of each state component after ``T`` seconds of prediction, into ``thr``.

    The larger of the heuristic (positions ``accel T^2 / 2 + noise``, velocities ``accel T + noise``)
    and, with ``decl``, ``margin`` times the declared bound: ``meas1 + g (Gf (force + |dtil|) + Gm
    max(|xa|, |xb|))``, ``g = (T/h)^2`` for positions and ``T/h`` for velocities (the one-period
    response of a force grown as a double integrator's over a longer prediction).
    """
    g = T / h
    for i in range(2 * n):
        a = accel[i if i < n else i - n]
        t_h = (0.5 * T * T * a if i < n else T * a) + noise[i]
        if decl:
            s = 0.0
            for c in range(n):
                f = force[c]
                if has_d:
                    f += abs(dtil[c])
                s += Gf[i, c] * f
            for k in range(2 * n):
                v = abs(xa[k])
                w = abs(xb[k])
                s += Gm[i, k] * (v if v > w else w)
            d = margin * (meas1[i] + s * (g * g if i < n else g))
            thr[i] = d if d > t_h else t_h
        else:
            thr[i] = t_h


@njit(cache=True, nogil=True)
def _ratio_to(x, ref, thr):  # pragma: no cover - numba
    """``max_i |x_i - ref_i| / thr_i`` (NaN counts as above every bound)."""
    r = 0.0
    for i in range(x.shape[0]):
        v = abs(x[i] - ref[i]) / thr[i]
        if not v <= r:
            r = v
    return r


@njit(cache=True, nogil=True)
def _diff_ratio(a, b, thr):  # pragma: no cover - numba
    """``max_i |a_i - b_i| / thr_i``: how much an innovation changed over one period, in thresholds."""
    r = 0.0
    for i in range(a.shape[0]):
        v = abs(a[i] - b[i]) / thr[i]
        if not v <= r:
            r = v
    return r


@njit(cache=True, nogil=True)
def _moved(x, y, noise):  # pragma: no cover - numba
    """Whether ``|x_i - y_i| > noise_i`` for some component (the prediction moved beyond the noise)."""
    for i in range(x.shape[0]):
        if abs(x[i] - y[i]) > noise[i]:
            return True
    return False


@njit(cache=True, nogil=True)
def _sub_into(out, a, b):  # pragma: no cover - numba
    for i in range(out.shape[0]):
        out[i] = a[i] - b[i]


def max_abs(x: FloatArray) -> float:
    """``max |x_i|`` of a float vector (NaN if an entry is NaN), without allocation."""
    return float(_max_abs(x))


def all_finite(x: FloatArray) -> bool:
    """Whether every entry of the float vector ``x`` is finite (no allocation, no floating-point warning)."""
    return bool(_all_finite(x))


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


def default_substeps(model: MechanicalModel, x: ArrayLike, u: ArrayLike, h: float) -> int:
    """``ceil(4 h rho)`` Runge-Kutta steps per period (1 to 50), ``rho`` the spectral radius of the
    model's open-loop Jacobian at ``(x, u)`` (central differences): ``h rho / steps <= 0.25``."""
    n = model.n
    x0 = np.asarray(x, dtype=np.float64).copy()
    uu = np.asarray(u, dtype=np.float64)

    def f(xx: FloatArray) -> FloatArray:
        return np.concatenate([xx[n:], model.acceleration(xx[:n], xx[n:], uu)])

    try:
        J = np.zeros((2 * n, 2 * n))
        for j in range(2 * n):
            d = 1e-6 * max(1.0, abs(x0[j]))
            e = np.zeros(2 * n)
            e[j] = d
            J[:, j] = (f(x0 + e) - f(x0 - e)) / (2 * d)
        rho = float(np.max(np.abs(np.linalg.eigvals(J))))
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        return 4
    if not math.isfinite(rho):
        return 4
    return int(min(max(math.ceil(4.0 * h * rho), 1), 50))


def default_gate_bounds(x_nominal: ArrayLike, h: float) -> tuple[FloatArray, FloatArray]:
    """``(accel_bound, noise)`` from a nominal motion ``x_nominal`` of shape ``(K, 2n)`` sampled at ``h``.

    ``accel_bound = 2 max |ddq|`` over the motion and the coordinates (finite differences of the
    velocities), one number for all coordinates; ``noise`` is 1 % of the largest position (and of
    the largest velocity) of the motion. Floors of ``1e-6`` keep both positive for a motion at rest.
    """
    X = np.asarray(x_nominal, dtype=np.float64)
    n = X.shape[1] // 2
    finite = np.all(np.isfinite(X), axis=1)
    X = X[finite] if finite.any() else np.zeros((2, 2 * n))
    ddq = np.diff(X[:, n:], axis=0) / h if X.shape[0] > 1 else np.zeros((1, n))
    a = max(2.0 * float(np.max(np.abs(ddq))) if ddq.size else 0.0, 1e-6)
    nq = max(1e-2 * float(np.max(np.abs(X[:, :n]))), 1e-6)
    ndq = max(1e-2 * float(np.max(np.abs(X[:, n:]))), 1e-6)
    return np.full(n, a), np.concatenate([np.full(n, nq), np.full(n, ndq)])


@dataclass(frozen=True)
class DeclaredBounds:
    """The one-period threshold the declared bounds give (module docstring, 3; :func:`declared_bounds`).

    Attributes
    ----------
    meas1 : ndarray, shape (2n,)
        ``mu + |Phi| mu``: the measurement error at both ends of a period, the earlier one
        propagated by the model's transition ``Phi`` over the period [state units].
    G_force : ndarray, shape (2n, n)
        ``int_0^h |e^(A s) E|_ic ds``: the worst response of component ``i`` over one period per
        unit force on coordinate ``c``, ``E = (0, M^-1)`` [state units per N or N m].
    G_mismatch : ndarray, shape (2n, 2n)
        ``int_0^h |e^(A_p s) (A_p - A)|_ik ds``: per unit ``|x_k|``, the response to the plants'
        difference from the model (a damper range: velocity columns only).
    force : ndarray, shape (n,)
        The declared force bound (zeros if none) [N or N m].
    """

    meas1: FloatArray
    G_force: FloatArray
    G_mismatch: FloatArray
    force: FloatArray

    def threshold(self, x: ArrayLike, dtil: ArrayLike | None = None, x_next: ArrayLike | None = None) -> FloatArray:
        """``beta``: the one-period bound of the innovation at state ``x`` (module docstring, 3), without the margin."""
        xv = np.abs(np.asarray(x, dtype=np.float64))
        if x_next is not None:
            xv = np.maximum(xv, np.abs(np.asarray(x_next, dtype=np.float64)))
        f = self.force + (0.0 if dtil is None else np.abs(np.asarray(dtil, dtype=np.float64)))
        return self.meas1 + self.G_force @ f + self.G_mismatch @ xv


def _state_jacobian(model: MechanicalModel, x: FloatArray, u: FloatArray) -> FloatArray:
    """``A = d(dq, ddq)/dx`` of ``model`` at ``(x, u)`` (central differences; construction only)."""
    n = model.n

    def f(xx: FloatArray) -> FloatArray:
        return np.concatenate([xx[n:], model.acceleration(xx[:n], xx[n:], u)])

    A = np.zeros((2 * n, 2 * n))
    for j in range(2 * n):
        d = 1e-6 * max(1.0, abs(float(x[j])))
        e = np.zeros(2 * n)
        e[j] = d
        A[:, j] = (f(x + e) - f(x - e)) / (2 * d)
    return A


_GL16_X, _GL16_W = np.polynomial.legendre.leggauss(16)


def _abs_integral(A: FloatArray, E: FloatArray, h: float) -> FloatArray:
    """``int_0^h |e^(A s) E| ds`` elementwise (Gauss-Legendre, 16 nodes on each of two panels)."""
    out = np.zeros((A.shape[0], E.shape[1]))
    for a, b in ((0.0, 0.5 * h), (0.5 * h, h)):
        for x, w in zip(_GL16_X, _GL16_W):
            sk = 0.5 * (b - a) * x + 0.5 * (a + b)
            out += 0.5 * (b - a) * w * np.abs(scipy.linalg.expm(A * sk) @ E)
    return out


def declared_bounds(model: MechanicalModel, h: float, x_nominal: ArrayLike, u_nominal: ArrayLike, *,
                    force: Sequence[float] | None = None, measurement: Sequence[float] | None = None,
                    plants: Sequence[MechanicalModel] = (), points: int = 16) -> DeclaredBounds:
    """The one-period innovation bound of the declared bounds, linearized along a nominal motion.

    The innovation of a sample against the model's one-period prediction from the sample before
    it is ``e = n_k - Phi n_(k-1) + w + m`` to first order: the two measurement errors
    (``|n| <= measurement``), the response ``w`` over the period to an unknown force
    (``|f_c| <= force[c]``, any signal) and ``m`` to the difference of a true plant from the model
    (``plants``, e.g. the ends of a damper range). :class:`DeclaredBounds` holds the three parts'
    worst cases per component, the largest over ``points`` samples of the nominal motion
    ``(x_nominal, u_nominal)`` (shapes ``(K, 2n)``, ``(K', m)``). This is how
    :func:`~rti_tube.ancillary.sampled_tube.sampled_tightening` derives the tube's ``beta_1``,
    per state component instead of per output.

    Raises
    ------
    SettingsError
        A bound has the wrong length (``force``: n values, ``measurement``: 2n).
    """
    n = model.n
    fv = np.zeros(n) if force is None else np.asarray(force, dtype=np.float64).reshape(-1)
    mv = np.zeros(2 * n) if measurement is None else np.asarray(measurement, dtype=np.float64).reshape(-1)
    if fv.shape != (n,):
        raise SettingsError(f"the declared `force` bound has {fv.shape[0]} values; the model has n = {n} coordinates.")
    if mv.shape != (2 * n,):
        raise SettingsError(f"the declared `measurement` bound has {mv.shape[0]} values; the state has 2 n = {2 * n}.")
    X = np.asarray(x_nominal, dtype=np.float64)
    U = np.asarray(u_nominal, dtype=np.float64)
    rows = [k for k in range(X.shape[0]) if np.all(np.isfinite(X[k]))]
    if not rows:
        raise SettingsError("the nominal motion has no finite state to linearize the declared bounds at.")
    pick = sorted({rows[int(round(i))] for i in np.linspace(0, len(rows) - 1, min(points, len(rows)))})
    meas1 = np.zeros(2 * n)
    Gf = np.zeros((2 * n, n))
    Gm = np.zeros((2 * n, 2 * n))
    for k in pick:
        x = X[k]
        u = U[min(k, U.shape[0] - 1)]
        A = _state_jacobian(model, x, u)
        Phi = scipy.linalg.expm(A * h)
        meas1 = np.maximum(meas1, mv + np.abs(Phi) @ mv)
        if np.any(fv > 0.0):
            E = np.vstack([np.zeros((n, n)), np.linalg.inv(model.mass_matrix(x[:n]))])
            Gf = np.maximum(Gf, _abs_integral(A, E, h))
        for pl in plants:
            A_p = _state_jacobian(pl, x, u)
            dA = A_p - A
            dA[np.abs(dA) <= 1e-12 * max(1.0, float(np.max(np.abs(A))))] = 0.0
            if np.any(dA):
                Gm = np.maximum(Gm, _abs_integral(A_p, dA, h))
    return DeclaredBounds(meas1=meas1, G_force=Gf, G_mismatch=Gm, force=fv)


@njit(cache=True, nogil=True)
def _solve_into(A, b, n, work, out):  # pragma: no cover - numba
    """``out = A^-1 b`` for a small dense ``A`` (row-major, flat, length n*n) by Gaussian elimination
    with partial pivoting on a copy in ``work`` (length n*n + n). Returns False if ``A`` is singular."""
    for i in range(n * n):
        work[i] = A[i]
    for i in range(n):
        work[n * n + i] = b[i]
    for c in range(n):
        p = c
        best = abs(work[c * n + c])
        for r in range(c + 1, n):
            v = abs(work[r * n + c])
            if v > best:
                best = v
                p = r
        if not best > 0.0:
            return False
        if p != c:
            for j in range(n):
                t = work[c * n + j]
                work[c * n + j] = work[p * n + j]
                work[p * n + j] = t
            t = work[n * n + c]
            work[n * n + c] = work[n * n + p]
            work[n * n + p] = t
        for r in range(c + 1, n):
            f = work[r * n + c] / work[c * n + c]
            if f != 0.0:
                for j in range(c, n):
                    work[r * n + j] -= f * work[c * n + j]
                work[n * n + r] -= f * work[n * n + c]
    for r in range(n - 1, -1, -1):
        s = work[n * n + r]
        for j in range(r + 1, n):
            s -= work[r * n + j] * out[j]
        out[r] = s / work[r * n + r]
    return True


@njit(cache=True, nogil=True)
def _model_point_into(z, x, n, q0, dq0, ddq0, u0, u, d0, dtil, it, t):  # pragma: no cover - numba
    """The model's node point of the state ``x = (q, dq)``, ``ddq = 0``, input ``u``, estimate ``dtil`` and time
    ``t`` into ``z`` (the other slots are left as they are)."""
    for i in range(n):
        z[q0 + i] = x[i]
        z[dq0 + i] = x[n + i]
        z[ddq0 + i] = 0.0
        z[d0 + i] = dtil[i]
    for i in range(u.shape[0]):
        z[u0 + i] = u[i]
    z[it] = t


@njit(cache=True, nogil=True)
def _state_rate_into(mass, bias, n, work, acc, x, out):  # pragma: no cover - numba
    """``out = (dq, M^-1 (-bias))`` from the evaluated mass matrix and ``bias = res(q, dq, ddq = 0)``."""
    for i in range(n):
        bias[i] = -bias[i]
    ok = _solve_into(mass, bias, n, work, acc)
    for i in range(n):
        out[i] = x[n + i]
        out[n + i] = acc[i]
    return ok


@njit(cache=True, nogil=True)
def _rk4_stage_into(xs, x, k, c):  # pragma: no cover - numba
    """``xs = k * c + x`` (the point of the next Runge-Kutta stage)."""
    for i in range(xs.shape[0]):
        xs[i] = k[i] * c + x[i]


@njit(cache=True, nogil=True)
def _rk4_combine(k, c6, x):  # pragma: no cover - numba
    """``x += ((k0 + 2 (k1 + k2)) + k3) * c6`` (``c6 = dt / 6``), in the order of the original in-place steps."""
    for i in range(x.shape[0]):
        k1 = (k[1, i] + k[2, i]) * 2.0
        x[i] += ((k[0, i] + k1) + k[3, i]) * c6


class MeasurementGate:
    """Plausibility and consistency check of each sample (module docstring), allocation-free per tick.

    Parameters
    ----------
    model : MechanicalModel
        The nominal model (its residual and mass-matrix kernels predict the next state).
    settings : GateSettings
    h : float
        Sampling period [s].
    accel_bound : array_like, shape (n,)
        Used when ``settings.accel_bound`` is None.
    noise : array_like, shape (2n,)
        Used when ``settings.noise`` is None.
    substeps : int
        Used when ``settings.substeps`` is None (:func:`default_substeps`).
    x_nominal, u_nominal : array_like, optional
        The nominal motion (shapes ``(K, 2n)`` and ``(K', m)``) the declared bounds are linearized
        along (:func:`declared_bounds`); needed when ``settings`` declares ``force``,
        ``measurement`` or ``plant_params``.
    """

    def __setstate__(self, state: dict[str, object]) -> None:
        """Unpickling (and ``copy.deepcopy``): the read-only view of the look-ahead prediction is a view again
        (pickle stores a view as an array of its own)."""
        self.__dict__.update(state)
        self._ahead_x_view = self._ahead_x.view()
        self._ahead_x_view.setflags(write=False)

    def __init__(self, model: MechanicalModel, settings: GateSettings, h: float, *, accel_bound: ArrayLike,
                 noise: ArrayLike, substeps: int = 1, x_nominal: ArrayLike | None = None,
                 u_nominal: ArrayLike | None = None) -> None:
        if not isinstance(settings, GateSettings):
            raise SettingsError(f"`gate` must be a GateSettings, got {type(settings).__name__}.")
        n = model.n
        self.model = model
        self.settings = settings
        self.h = float(h)
        self.n = n
        for name in ("q_max", "dq_max"):
            k = len(getattr(settings, name))
            if k not in (0, 1, n):
                raise SettingsError(f"`{name}` has {k} bounds for a system with n = {n} coordinates (give 1 or {n}).")
        self.q_max = np.full(n, np.inf) if not settings.q_max else np.broadcast_to(
            np.asarray(settings.q_max, dtype=np.float64), (n,)).copy()
        self.dq_max = np.full(n, np.inf) if not settings.dq_max else np.broadcast_to(
            np.asarray(settings.dq_max, dtype=np.float64), (n,)).copy()
        #: Runge-Kutta steps per period of the prediction
        self.substeps = int(settings.substeps if settings.substeps is not None else substeps)
        self.accel = self._resolve(settings.accel_bound, accel_bound, n, "accel_bound")
        self.noise = self._resolve(settings.noise, noise, 2 * n, "noise")
        #: the one-period bound of the declared force, measurement and damper bounds (None: none declared)
        self.declared: DeclaredBounds | None = None
        if settings.force is not None or settings.measurement is not None or settings.plant_params:
            if x_nominal is None or u_nominal is None:
                raise SettingsError("declared gate bounds (force, measurement, plant_params) need the nominal motion "
                                    "(x_nominal, u_nominal) to be linearized along.")
            try:
                plants = [model.with_params(**dict(ps)) for ps in settings.plant_params]  # type: ignore[attr-defined]
            except (AttributeError, KeyError, TypeError, ValueError) as exc:
                raise SettingsError(f"`plant_params` of the gate: {exc}") from None
            self.declared = declared_bounds(model, self.h, x_nominal, u_nominal, force=settings.force,
                                            measurement=settings.measurement, plants=plants)
        d = self.declared
        self._decl = d is not None
        self._meas1 = d.meas1 if d is not None else np.zeros(2 * n)
        self._Gf = np.ascontiguousarray(d.G_force) if d is not None else np.zeros((2 * n, n))
        self._Gm = np.ascontiguousarray(d.G_mismatch) if d is not None else np.zeros((2 * n, 2 * n))
        self._force = d.force if d is not None else np.zeros(n)
        #: a repeated sample is stale when the prediction moved beyond this (the noise or the declared measurement bound)
        meas = np.asarray(settings.measurement, dtype=np.float64) if settings.measurement is not None else np.zeros(2 * n)
        self._stale_noise = np.maximum(self.noise, meas)
        # the raw samples' one-period innovations and their thresholds, for the history test (4)
        R = settings.reacquire
        self._he = np.zeros((R + 1, 2 * n))
        self._hthr = np.ones((R + 1, 2 * n))
        self._saved_he = np.zeros((R + 1, 2 * n))
        self._saved_hthr = np.ones((R + 1, 2 * n))
        self._hn = 0          # consecutive valid innovations held (at most R + 1)
        self._hi = 0          # slot of the newest
        self._raw_used = False   # the previous raw sample is the last used state (it was accepted)
        # a run of bit-identical samples (test 5): its length, the model run from its first sample, stale or not
        self._rep_n = 0
        self._rep_stale = False
        self._rep_x = np.zeros(2 * n)
        self._rep_tmp = np.zeros(2 * n)
        self._thr1 = np.zeros(2 * n)
        lay = model.layout
        # slot offsets of the model's node point (one fused pack per model evaluation, _model_point_into)
        self._pt = (int(lay.q.start), int(lay.dq.start), int(lay.ddq.start), int(lay.u.start), int(lay.dtil.start),
                    int(lay.t))
        self._no_d = np.zeros(n)   # the estimate when there is none
        self._no_e = np.zeros(2 * n)
        self._z = np.zeros(lay.size)
        self._bias = np.zeros(n)
        self._mass = np.zeros(n * n)
        self._work = np.zeros(n * n + n)
        self._acc = np.zeros(n)
        self._k = np.zeros((4, 2 * n))
        self._xs = np.zeros(2 * n)
        self._thr = np.zeros(2 * n)
        self._err = np.zeros(2 * n)
        #: the state to use for the last sample checked: the sample, or the prediction
        self.x = np.zeros(2 * n)
        #: the model's prediction for the last sample checked
        self.x_pred = np.zeros(2 * n)
        self._last = np.zeros(2 * n)
        self._saved_last = np.zeros(2 * n)
        self._raw = np.zeros(2 * n)
        self._saved_raw = np.zeros(2 * n)
        self._xr = np.zeros(2 * n)
        self._raw_ok = False
        self._first = True
        self._saved: tuple = (True, 0, 0, 0.0, 0, 0, 0, False, False, 0, 0, False, False, 0.0, 0, 0, 0, False)
        self._saved_rep = np.zeros(2 * n)
        # the prediction of the next sample made ahead of it (predict_ahead): its inputs and result
        self._ahead = False
        self._ahead_ok = False
        self._ahead_x = np.zeros(2 * n)
        self._ahead_x_view = self._ahead_x.view()
        self._ahead_x_view.setflags(write=False)
        self._ahead_u = np.zeros(model.m)
        self._ahead_d = np.zeros(n)
        self._ahead_has_d = False
        self._ahead_t = 0.0
        #: checks whose prediction was made ahead of the sample (:meth:`predict_ahead`)
        self.predicted_ahead = 0
        #: innovation ratio of the last sample (max over components of ``|x - xhat|`` / threshold; > 1 rejects)
        self.ratio = 0.0
        #: ticks since the last accepted sample
        self.since = 0
        #: consecutive rejections
        self.streak = 0
        #: rejections since construction, and times the sensor was declared lost
        self.rejections = 0
        self.lost_events = 0
        self.status = GateStatus.ACCEPTED
        #: the last sample was admitted by the sensor's history (test 4) against the model's prediction
        self.by_history = False
        #: the last sample ended a rejection streak and its state lies beyond the one-period threshold of the
        #: dead-reckoned prediction (the used state jumped: the supervisor limits the next inputs)
        self.reacquired = False
        #: ratio of the last accepted sample to the one-period threshold about the prediction (the jump)
        self.jump = 0.0
        #: samples admitted by the sensor's history, and re-acquisitions, since construction
        self.history_accepts = 0
        self.reacquisitions = 0

    @staticmethod
    def _resolve(given: float | tuple[float, ...] | None, default: ArrayLike, size: int, name: str) -> FloatArray:
        if isinstance(given, (int, float)):
            given = (float(given),)
        if given is None:
            v = np.asarray(default, dtype=np.float64).reshape(-1)
            if v.shape[0] == 1:
                v = np.full(size, float(v[0]))
        elif len(given) == 1:
            v = np.full(size, given[0])
        else:
            v = np.asarray(given, dtype=np.float64)
        if v.shape != (size,) or not np.all(np.isfinite(v)) or np.any(v <= 0.0):
            raise SettingsError(f"`{name}` must be one bound or {size} bounds > 0, got {given if given is not None else default!r}.")
        return v

    # ------------------------------------------------------------------ state
    @property
    def lost(self) -> bool:
        """Whether more than ``max_rejections`` consecutive samples were rejected."""
        return self.streak > self.settings.max_rejections

    def reset(self, x0: FloatArray) -> None:
        """Forget the past; the finite ``x0`` stands in for a first sample that is rejected."""
        np.copyto(self._last, x0)
        np.copyto(self.x, x0)
        np.copyto(self.x_pred, x0)
        self._first = True
        self._raw_ok = False
        self._raw_used = False
        self._hn = 0
        self._rep_n = 0
        self._rep_stale = False
        self.since = 0
        self.streak = 0
        self.ratio = 0.0
        self.status = GateStatus.ACCEPTED
        self.by_history = False
        self.reacquired = False
        self.jump = 0.0
        self._ahead = False

    def save(self) -> None:
        """Remember the state (for :meth:`restore`: a tick that fails leaves the gate as it was)."""
        np.copyto(self._saved_last, self._last)
        np.copyto(self._saved_raw, self._raw)
        np.copyto(self._saved_he, self._he)
        np.copyto(self._saved_hthr, self._hthr)
        self._saved = (self._first, self.since, self.streak, self.ratio, int(self.status), self.rejections,
                       self.lost_events, self._raw_ok, self._raw_used, self._hn, self._hi, self.by_history,
                       self.reacquired, self.jump, self.history_accepts, self.reacquisitions, self._rep_n,
                       self._rep_stale)
        np.copyto(self._saved_rep, self._rep_x)

    def restore(self) -> None:
        """Go back to the state of the last :meth:`save`."""
        np.copyto(self._last, self._saved_last)
        np.copyto(self._raw, self._saved_raw)
        np.copyto(self._he, self._saved_he)
        np.copyto(self._hthr, self._saved_hthr)
        (f, self.since, self.streak, self.ratio, status, self.rejections, self.lost_events, raw_ok, raw_used, self._hn,
         self._hi, self.by_history, self.reacquired, self.jump, self.history_accepts, self.reacquisitions, self._rep_n,
         self._rep_stale) = self._saved
        np.copyto(self._rep_x, self._saved_rep)
        self._first = bool(f)
        self._raw_ok = bool(raw_ok)
        self._raw_used = bool(raw_used)
        self.status = GateStatus(status)
        self._ahead = False

    @property
    def last(self) -> FloatArray:
        """The last state used (the sample, or the prediction that replaced it), read-only."""
        v = self._last.view()
        v.setflags(write=False)
        return v

    def inside_envelope(self, x: FloatArray) -> bool:
        """Whether ``x`` is finite and (with the gate enabled) inside the envelope; allocation-free."""
        xv = np.asarray(x, dtype=np.float64)
        if xv.shape != (2 * self.n,):
            return False
        return bool(_inside(xv, self.q_max, self.dq_max, self.n, self.settings.enabled))

    # ------------------------------------------------------------- prediction
    def _deriv(self, x: FloatArray, u: FloatArray, dtil: FloatArray | None, t: float, out: FloatArray) -> bool:
        n = self.n
        z = self._z
        q0, dq0, ddq0, u0, d0, it = self._pt
        _model_point_into(z, x, n, q0, dq0, ddq0, u0, u, d0, self._no_d if dtil is None else dtil, it, float(t))
        k = self.model.kernels
        th = self.model.theta
        k.res.value_into(z, th, self._bias)
        k.mass.value_into(z, th, self._mass)
        return bool(_state_rate_into(self._mass, self._bias, n, self._work, self._acc, x, out))

    def predict_into(self, x0: FloatArray, u: FloatArray, dtil: FloatArray | None, t0: float, T: float,
                     out: FloatArray) -> bool:
        """``out`` = the nominal model from ``x0`` at ``t0`` over ``T`` [s] with ``u`` held (RK4). False if it failed.

        Raises
        ------
        UsageError
            ``u`` is not an input of length ``m`` or ``dtil`` not an estimate of length ``n`` (the
            compiled point packing does not check).
        """
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.model.m,):
            raise UsageError(f"`u` must be an input of length {self.model.m}, got shape {u.shape}.")
        if dtil is not None:
            dtil = np.asarray(dtil, dtype=np.float64)
            if dtil.shape != (self.n,):
                raise UsageError(f"`dtil` must be an estimate of length {self.n}, got shape {dtil.shape}.")
        steps = self.substeps * max(1, int(round(T / self.h)))
        dt = T / steps
        k = self._k
        xs = self._xs
        np.copyto(out, x0)
        t = t0
        for _ in range(steps):
            ok = self._deriv(out, u, dtil, t, k[0])
            _rk4_stage_into(xs, out, k[0], 0.5 * dt)
            ok = self._deriv(xs, u, dtil, t + 0.5 * dt, k[1]) and ok
            _rk4_stage_into(xs, out, k[1], 0.5 * dt)
            ok = self._deriv(xs, u, dtil, t + 0.5 * dt, k[2]) and ok
            _rk4_stage_into(xs, out, k[2], dt)
            ok = self._deriv(xs, u, dtil, t + dt, k[3]) and ok
            if not ok:
                return False
            _rk4_combine(k, dt / 6.0, out)
            t += dt
        return all_finite(out)

    def predict_ahead(self, u: FloatArray, dtil: FloatArray | None, t: float) -> None:
        """Predict the next sample (one period from the last state, ``u`` held from ``t``) before it arrives.

        The prediction :meth:`check` makes for a sample one period after the last one depends only
        on the last state and the input since; made ahead (after the input is out), it is reused by
        the next :meth:`check` with the same ``u``, ``dtil`` and ``t`` and ``J = 1``, so the check at
        the sample only compares. Any other check predicts as usual.
        """
        self._ahead = False
        if self._first:
            return
        self._ahead_ok = self.predict_into(self._last, u, dtil, t, self.h, self._ahead_x) and \
            self.inside_envelope(self._ahead_x)
        np.copyto(self._ahead_u, u)
        self._ahead_has_d = dtil is not None
        if dtil is not None:
            np.copyto(self._ahead_d, dtil)
        self._ahead_t = float(t)
        self._ahead = True

    @property
    def prediction(self) -> FloatArray | None:
        """The prediction of the next sample made by :meth:`predict_ahead` (read-only view); ``None``
        when there is none (before the first sample, or a prediction outside the envelope)."""
        return self._ahead_x_view if (self._ahead and self._ahead_ok) else None

    def _ahead_matches(self, u: FloatArray, dtil: FloatArray | None, t: float, J: int) -> bool:
        if not (self._ahead and J == 1 and t == self._ahead_t and (dtil is not None) == self._ahead_has_d):
            return False
        if not same_values(np.asarray(u, dtype=np.float64), self._ahead_u):
            return False
        return dtil is None or bool(same_values(np.asarray(dtil, dtype=np.float64), self._ahead_d))

    # ------------------------------------------------------------------ check
    def thresholds_into(self, T: float, x_from: FloatArray, x_to: FloatArray, dtil: FloatArray | None,
                        out: FloatArray) -> FloatArray:
        """The consistency threshold of each component after ``T`` seconds of prediction from ``x_from``
        to ``x_to`` (module docstring, 3), into ``out`` (allocation-free)."""
        has_d = dtil is not None
        _thresholds_into(out, self.accel, self.noise, float(T), self.h, self.n, self._decl, self._meas1, self._Gf,
                         self._force, dtil if has_d else self._no_d, has_d, self._Gm, x_from, x_to, DECLARED_MARGIN)
        return out

    def _ratio(self, x: FloatArray, ref: FloatArray, T: float, x_from: FloatArray | None = None,
               dtil: FloatArray | None = None) -> float:
        """``max_i |x_i - ref_i| / threshold_i(T)``, the threshold after ``T`` seconds of prediction from
        ``x_from`` (default the last used state) to ``ref``."""
        self.thresholds_into(T, self._last if x_from is None else x_from, ref, dtil, self._thr)
        return float(_ratio_to(x, ref, self._thr))

    def _record_innovation(self, x: FloatArray, xr: FloatArray, x_from: FloatArray, dtil: FloatArray | None) -> None:
        """Push the raw innovation ``x - xr`` (one period from the raw sample ``x_from``) and its threshold."""
        R1 = self._he.shape[0]
        self._hi = (self._hi + 1) % R1
        _sub_into(self._he[self._hi], x, xr)
        self.thresholds_into(self.h, x_from, xr, dtil, self._hthr[self._hi])
        self._hn = min(self._hn + 1, R1)

    def _history_admits(self) -> bool:
        """Test 4 of the module docstring on the innovations held: the last ``R`` inside their thresholds
        (the sensor agrees with the model again), or changed by less than the threshold over each of the
        last ``R`` periods (a smooth model error)."""
        R = self.settings.reacquire
        R1 = R + 1
        if self._hn < R:
            return False
        inside = True
        for j in range(R):
            s = (self._hi - j) % R1
            if not _ratio_to(self._he[s], self._no_e, self._hthr[s]) <= 1.0:
                inside = False
                break
        if inside:
            return True
        if self._hn < R1:
            return False
        for j in range(R):
            s = (self._hi - j) % R1
            if not _diff_ratio(self._he[s], self._he[(s - 1) % R1], self._hthr[s]) <= 1.0:
                return False
        return True

    def _repeat(self, x: FloatArray, xr: FloatArray | None, u_prev: FloatArray, dtil: FloatArray | None,
                t_prev: float) -> bool:
        """Test 5 of the module docstring: ``x`` repeats the previous raw sample bit for bit while the model,
        run from the first of the repeated samples with the inputs applied since, moved beyond the noise
        bound. Once stale, a run of repeats stays stale until the sample changes."""
        if xr is None or not same_values(x, self._raw):
            self._rep_n = 0
            self._rep_stale = False
            return False
        if self._rep_n == 0:
            np.copyto(self._rep_x, xr)       # one period of the model from the first repeated sample
        elif not self._rep_stale:
            if not self.predict_into(self._rep_x, u_prev, dtil, t_prev, self.h, self._rep_tmp):
                return False
            np.copyto(self._rep_x, self._rep_tmp)
        self._rep_n += 1
        if not self._rep_stale and _moved(self._rep_x, self._raw, self._stale_noise):
            self._rep_stale = True
        return self._rep_stale

    def check(self, x: FloatArray, u_prev: FloatArray, dtil: FloatArray | None, t_prev: float, J: int) -> GateStatus:
        """Check the sample ``x`` taken ``J`` periods after the last one; :attr:`x` is then the state to use.

        ``u_prev``: the input the plant received since; ``dtil``: the disturbance estimate (or
        None); ``t_prev``: the time of the last sample [s]. The first sample after :meth:`reset`
        is checked for finiteness and the envelope only (there is no prediction yet); if it fails,
        the state given to :meth:`reset` is used.
        """
        st = self.settings
        J = max(int(J), 1)
        first = self._first
        if first:
            np.copyto(self.x_pred, self._last)
        elif self._ahead_matches(u_prev, dtil, t_prev, J):
            np.copyto(self.x_pred, self._ahead_x if self._ahead_ok else self._last)
            self.predicted_ahead += 1
        elif not (self.predict_into(self._last, u_prev, dtil, t_prev, J * self.h, self.x_pred)
                  and self.inside_envelope(self.x_pred)):
            np.copyto(self.x_pred, self._last)   # a prediction that fails or leaves the envelope holds the last state
        self._ahead = False
        status = GateStatus.ACCEPTED
        self.ratio = 0.0
        self.by_history = False
        self.reacquired = False
        since0 = self.since
        finite = all_finite(x)
        inside = finite and self.inside_envelope(x)
        checks = st.enabled and st.consistency and not first
        # the model's one-period prediction from the previous raw sample (tests 4 and 5): when that
        # sample was used, it is x_pred; after a rejection it is predicted here
        xr: FloatArray | None = None
        if inside and checks and J == 1 and self._raw_ok:
            if self._raw_used:
                xr = self.x_pred
            elif self.predict_into(self._raw, u_prev, dtil, t_prev, self.h, self._xr) and self.inside_envelope(self._xr):
                xr = self._xr
        if not finite:
            status = GateStatus.NONFINITE
        elif not inside:
            status = GateStatus.OUTSIDE_ENVELOPE
        elif checks and st.stale and self._repeat(x, xr, u_prev, dtil, t_prev):
            status = GateStatus.STALE
        elif checks:
            if xr is not None:
                self._record_innovation(x, xr, self._raw, dtil)
            else:
                self._hn = 0
            self.ratio = self._ratio(x, self.x_pred, (self.since + J) * self.h, dtil=dtil)
            if not self.ratio <= 1.0:
                status = GateStatus.INCONSISTENT
            elif self.since > 0 and not self._ratio(x, self.x_pred, J * self.h, dtil=dtil) <= 1.0:
                # re-acquisition after a rejection: a sample that only the grown (dead-reckoning)
                # threshold admits must also agree with the sample before it (the sensor agrees with
                # itself over one period), so that a burst of outliers is not let in one by one
                ok = xr is not None and self._ratio(x, xr, self.h, x_from=self._raw, dtil=dtil) <= 1.0
                if not ok:
                    status = GateStatus.INCONSISTENT
            if status is GateStatus.INCONSISTENT and self._history_admits():
                status = GateStatus.ACCEPTED
                self.by_history = True
                self.history_accepts += 1
        if status is not GateStatus.STALE and not (inside and checks and xr is not None):
            self._hn = 0           # the chain of raw innovations is broken (a gap, a bad sample, a stale one)
        if status is GateStatus.STALE:
            self._hn = 0
        # the raw sample, for the tests 4 and 5 of the next one
        self._raw_ok = inside
        if inside:
            np.copyto(self._raw, x)
        self._raw_used = status is GateStatus.ACCEPTED
        if status is GateStatus.ACCEPTED:
            if since0 > 0 and checks:
                # how far the used state jumps from the dead-reckoned prediction, in one-period thresholds
                self.jump = self._ratio(x, self.x_pred, J * self.h, dtil=dtil)
                self.reacquired = self.jump > 1.0
                if self.reacquired:
                    self.reacquisitions += 1
            else:
                self.jump = 0.0
            np.copyto(self.x, x)
            self.since = 0
            self.streak = 0
        else:
            np.copyto(self.x, self.x_pred)
            self.since += J
            self.streak += 1
            self.rejections += 1
            if self.streak == st.max_rejections + 1:
                self.lost_events += 1
        np.copyto(self._last, self.x)
        self._first = False
        self.status = status
        return status
