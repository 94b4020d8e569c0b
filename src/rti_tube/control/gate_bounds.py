"""The bounds of the measurement gate's consistency test, derived from the nominal motion and the declared bounds.

Test 3 of :mod:`rti_tube.control.gate` (docs/robustness.md R1) compares a sample's innovation
with a threshold per state component. Its parts are derived here, once, at construction:

* :func:`default_gate_bounds` -- the heuristic's acceleration bound ``a`` (twice the largest
  acceleration of the feed-forward's motion) and noise bound (1 % of its largest position and
  velocity), used where :class:`~rti_tube.control.gate_settings.GateSettings` gives none;
* :func:`default_substeps` -- the Runge-Kutta steps per period of the prediction, from the
  spectral radius of the model's open-loop Jacobian;
* :func:`declared_bounds` -- where the true plant's bounds are declared (force, measurement,
  plant parameters), the one-period worst case they allow, linearized along the nominal motion::

      beta_i = mu_i + sum_j |Phi_ij| mu_j + sum_c G_ic (f_c + |dtil_c|) + sum_k Gm_ik |x_k|

  as :func:`~rti_tube.ancillary.sampled_tube.sampled_tightening` derives the tube's ``beta_1``;
  the gate applies it times :data:`DECLARED_MARGIN`.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

from .._typing import ArrayLike, FloatArray
from ..errors import SettingsError
from ..models.base import MechanicalModel

__all__ = ["DeclaredBounds", "declared_bounds", "default_gate_bounds", "default_substeps", "DECLARED_MARGIN"]

#: Factor on the threshold derived from the declared bounds: the bound is linearized along the
#: nominal motion (the largest over its samples) and the force's response over one period is the
#: linear one; 1.25 covers the states and input changes the linearization does not see.
DECLARED_MARGIN = 1.25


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
    key = _cache_key(model, h, x_nominal, u_nominal, force, measurement, plants, points)
    if key is None:
        return _declared_bounds(model, h, x_nominal, u_nominal, force=force, measurement=measurement,
                                plants=plants, points=points)
    store = _CACHE.setdefault(model.kernels, {})
    if key not in store:
        if len(store) >= _CACHE_SIZE:
            store.pop(next(iter(store)))
        store[key] = _declared_bounds(model, h, x_nominal, u_nominal, force=force, measurement=measurement,
                                      plants=plants, points=points)
    return _copy(store[key])


#: Results of :func:`declared_bounds` per model structure (its kernels) and inputs: a pure function of them,
#: computed once (0.05-0.1 s of matrix exponentials) for the many loops wired on one setup.
_CACHE: weakref.WeakKeyDictionary[object, dict[tuple[object, ...], DeclaredBounds]] = weakref.WeakKeyDictionary()
_CACHE_SIZE = 32


def _copy(d: DeclaredBounds) -> DeclaredBounds:
    return replace(d, meas1=d.meas1.copy(), G_force=d.G_force.copy(), G_mismatch=d.G_mismatch.copy(),
                   force=d.force.copy())


def _bytes(v: object) -> tuple[object, ...]:
    a = np.asarray(v, dtype=np.float64)
    return (a.shape, a.tobytes())


def _cache_key(model: MechanicalModel, h: float, x_nominal: ArrayLike, u_nominal: ArrayLike,
               force: Sequence[float] | None, measurement: Sequence[float] | None,
               plants: Sequence[MechanicalModel], points: int) -> tuple[object, ...] | None:
    """The inputs that determine the result; ``None`` (not cached) where a plant has other kernels or an input
    is not numeric (the computation then raises its own error)."""
    if any(pl.kernels is not model.kernels for pl in plants):
        return None
    try:
        return (_bytes(model.theta), float(h), _bytes(x_nominal), _bytes(u_nominal),
                None if force is None else _bytes(force), None if measurement is None else _bytes(measurement),
                tuple(_bytes(pl.theta) for pl in plants), int(points))
    except (TypeError, ValueError):
        return None


def _declared_bounds(model: MechanicalModel, h: float, x_nominal: ArrayLike, u_nominal: ArrayLike, *,
                     force: Sequence[float] | None, measurement: Sequence[float] | None,
                     plants: Sequence[MechanicalModel], points: int) -> DeclaredBounds:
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
