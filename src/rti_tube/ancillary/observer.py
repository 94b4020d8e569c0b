"""Adaptive I&I disturbance estimate (eq. 33, 59 as corrected in paper-errata 5.1, E7, E8).

The estimate is ``dtil = dhat + beta(p)`` with ``beta(p) = -Gamma p``; the paper's printed
"dhat = ..." is the *time derivative* of the observer state (E7)::

    d dhat/dt = Gamma ( -grad_q H - D grad_p H + G u_applied - dtil )

so that the estimation error ``z = dtil - delta`` obeys ``z' = -Gamma z - delta'`` exactly,
for any constant symmetric positive definite ``Gamma``. ``Gamma = gamma I`` is eq. (33) and
Proposition 2; ``Gamma = gamma adj(M) = gamma det(M) M^-1`` reproduces the printed (59)
(which, in addition, omits the damping term ``D grad_p H``: ``include_damping=False``).

``u_applied`` must be the input the plant actually receives (the policy, or ``u_ff`` while
the MPC is off), otherwise ``z`` settles at ``G (u_ida - u_applied)``.

Two ways to run it:

* :meth:`DisturbanceObserver.derivative` -- the continuous right-hand side, integrated with
  the plant (``Plant.step_continuous``);
* :meth:`DisturbanceObserver.update` -- the sampled controller's update over one period with
  the input held: trapezoidal in ``F`` and implicit in ``dtil`` (Crank-Nicolson on the
  linear error dynamics, so ``z_{k+1} = (I + h Gamma/2)^-1 (I - h Gamma/2) z_k`` up to the
  quadrature error of ``F``). Allocation-free.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numba import njit

from .._typing import ArrayLike, FloatArray
from .._vector import same_values
from .._validate import as_matrix, as_vector, boolean, one_of, positive, real
from ..errors import ModelError, UsageError
from ..models.base import MechanicalModel


@njit(cache=True, nogil=True)
def _pack_into(z, x, n, q0, dq0, u, u0):  # pragma: no cover - numba
    """``x = (q, dq)`` and ``u`` (when not empty) into their slots of the node point ``z``."""
    for i in range(n):
        z[q0 + i] = x[i]
        z[dq0 + i] = x[n + i]
    for i in range(u.shape[0]):
        z[u0 + i] = u[i]


@njit(cache=True, nogil=True)
def _advance(F0, F1, G, rhs_mat, lhs_inv, dhat, hh, p, dtil, rhs):  # pragma: no cover - numba
    """The trapezoidal step of :meth:`DisturbanceObserver.update` from the two half forces, in place.

    ``F1 += G p``; ``F0 += F1``; ``dhat = lhs_inv (rhs_mat dhat + hh G F0)``; ``dtil = dhat - G p``
    (``G p`` is kept in ``dtil`` meanwhile).
    """
    n = dhat.shape[0]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += G[i, j] * p[j]
        dtil[i] = acc
        F1[i] += acc
    for i in range(n):
        F0[i] += F1[i]
    for i in range(n):
        a = 0.0
        b = 0.0
        for j in range(n):
            a += rhs_mat[i, j] * dhat[j]
            b += G[i, j] * F0[j]
        rhs[i] = a + hh * b
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += lhs_inv[i, j] * rhs[j]
        dhat[i] = acc
    for i in range(n):
        dtil[i] = dhat[i] - dtil[i]


__all__ = ["DisturbanceObserver", "observer_gain"]


def observer_gain(model: MechanicalModel, gamma: float, kind: Literal["identity", "adjugate"] = "identity") -> FloatArray:
    """``Gamma = gamma I`` (eq. 33) or ``gamma adj(M)`` (eq. 59; constant ``M`` taken at q = 0)."""
    one_of(kind, "kind", ("identity", "adjugate"))
    g = real(gamma, "gamma", lo=0.0, lo_open=True, hi=1e9, unit="1/s")
    n = model.n
    if kind == "identity":
        return g * np.eye(n)
    M = model.mass_matrix(np.zeros(n))
    return g * np.linalg.det(M) * np.linalg.inv(M)


def _vec(v: ArrayLike, size: int, name: str) -> FloatArray:
    """``v`` as a float vector of length ``size`` (the compiled packing does not check)."""
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (size,):
        raise UsageError(f"`{name}` must have shape ({size},), got {a.shape}.")
    return a


class DisturbanceObserver:
    """The I&I estimate ``dtil`` of a constant disturbance force ``delta``, carried by a controller.

    Parameters
    ----------
    model : MechanicalModel
        The nominal model (its ``momentum_rate`` and ``momentum`` kernels are used).
    Gamma : array_like, shape (n, n)
        Symmetric positive definite gain [1/s]; see :func:`observer_gain`.
    include_damping : bool
        Include ``D grad_p H`` (default, the checked mathematics (docs/paper-errata.md) E8); ``False`` is the printed (59).
    """

    def __init__(self, model: MechanicalModel, Gamma: ArrayLike, *, include_damping: bool = True) -> None:
        n = model.n
        G = as_matrix(Gamma, "Gamma", (n, n))
        if not np.allclose(G, G.T, rtol=1e-12, atol=1e-15):
            raise ModelError("`Gamma` must be symmetric.")
        if not np.all(np.linalg.eigvalsh(G) > 0.0):
            raise ModelError(f"`Gamma` must be positive definite, got eigenvalues {np.linalg.eigvalsh(G)}.")
        self.model = model
        self.Gamma = G
        self.include_damping = boolean(include_damping, "include_damping", error=ModelError)
        self.delta_hat = np.zeros(n)
        self._z = np.zeros(model.layout.size)
        lay = model.layout
        self._n, self._q0, self._dq0, self._u0 = n, int(lay.q.start), int(lay.dq.start), int(lay.u.start)
        self._no_u = np.zeros(0)
        self._F0 = np.zeros(n)
        self._F1 = np.zeros(n)
        self._p = np.zeros(n)
        self._tmp = np.zeros(n)
        self._dtil = np.zeros(n)
        self._h = -1.0
        self._lhs_inv = np.eye(n)
        # the first half of the next update, computed ahead (prepare_update)
        self._ahead = False
        self._ahead_x = np.zeros(2 * n)
        self._ahead_u = np.zeros(model.m)
        self._ahead_F = np.zeros(n)

    # ---------------------------------------------------------------- pieces
    def _force(self, x: FloatArray, u: FloatArray, out: FloatArray) -> None:
        """``F = -grad_q H - D grad_p H + G u`` (or without the damping term) into ``out``."""
        z = self._z
        _pack_into(z, x, self._n, self._q0, self._dq0, u, self._u0)
        k = self.model.kernels
        k.momentum_rate.value_into(z, self.model.theta, out)
        if not self.include_damping:
            k.damping_force.value_into(z, self.model.theta, self._tmp)
            out += self._tmp

    def _momentum(self, x: FloatArray, out: FloatArray) -> None:
        _pack_into(self._z, x, self._n, self._q0, self._dq0, self._no_u, self._u0)
        self.model.kernels.momentum.value_into(self._z, self.model.theta, out)

    # ------------------------------------------------------------------- API
    def reset(self, x0: ArrayLike, dtil0: ArrayLike | None = None) -> FloatArray:
        """Start the observer so that ``dtil(0) = dtil0`` (default 0, paper-errata 5.1). Returns ``dtil``."""
        x = self.model.check_state(x0, "x0")
        d0 = np.zeros(self.model.n) if dtil0 is None else as_vector(dtil0, "dtil0", self.model.n)
        self._momentum(x, self._p)
        self.delta_hat[:] = d0 + self.Gamma @ self._p
        return self.estimate(x)

    def estimate(self, x: ArrayLike, out: FloatArray | None = None) -> FloatArray:
        """``dtil = dhat - Gamma p(x)`` at state ``x``."""
        xv = _vec(x, 2 * self._n, "x")
        self._momentum(xv, self._p)
        res = self._dtil if out is None else out
        np.dot(self.Gamma, self._p, out=self._tmp)
        np.subtract(self.delta_hat, self._tmp, out=res)
        return res if out is not None else res.copy()

    def derivative(self, x: FloatArray, u_applied: FloatArray, delta_hat: FloatArray) -> FloatArray:
        """``d dhat/dt`` for the given observer state (continuous form, allocates its result)."""
        xv = _vec(x, 2 * self._n, "x")
        self._force(xv, _vec(u_applied, self.model.m, "u_applied"), self._F0)
        self._momentum(xv, self._p)
        dtil = delta_hat - self.Gamma @ self._p
        return self.Gamma @ (self._F0 - dtil)

    def _first_half(self, x: FloatArray, u: FloatArray, out: FloatArray) -> None:
        """``out = F(x, u) + Gamma p(x)``: the half of the trapezoidal update at the period's start."""
        self._force(x, u, out)
        self._momentum(x, self._p)
        out += self.Gamma @ self._p

    def prepare_update(self, x_prev: FloatArray, u_applied: FloatArray) -> None:
        """Compute the part of the next :meth:`update` that does not need the next sample, ahead of it.

        ``F(x_prev, u) + Gamma p(x_prev)`` depends on the last state and the held input only; an
        :meth:`update` with the same ``x_prev`` and ``u_applied`` reuses it (any other recomputes).
        """
        xv = _vec(x_prev, 2 * self._n, "x_prev")
        uv = _vec(u_applied, self.model.m, "u_applied")
        self._first_half(xv, uv, self._ahead_F)
        np.copyto(self._ahead_x, xv)
        np.copyto(self._ahead_u, uv)
        self._ahead = True

    def update(self, x_prev: FloatArray, u_applied: FloatArray, x_next: FloatArray, h: float) -> FloatArray:
        """Advance ``dhat`` over one period ``h`` [s] in which ``u_applied`` was held; returns ``dtil(x_next)``.

        Trapezoidal in ``F``, implicit in ``dtil``::

            (I + h Gamma/2) dhat+ = (I - h Gamma/2) dhat + h Gamma/2 (F(x, u) + Gamma p + F(x+, u) + Gamma p+)
        """
        if h != self._h:
            positive(h, "h", unit="s")
            self._h = float(h)
            self._lhs_inv = np.ascontiguousarray(np.linalg.inv(np.eye(self.model.n) + 0.5 * h * self.Gamma))
            self._rhs_mat = np.ascontiguousarray(np.eye(self.model.n) - 0.5 * h * self.Gamma)
        G = self.Gamma
        xp = _vec(x_prev, 2 * self._n, "x_prev")
        uv = _vec(u_applied, self.model.m, "u_applied")
        if self._ahead and same_values(xp, self._ahead_x) and same_values(uv, self._ahead_u):
            np.copyto(self._F0, self._ahead_F)
        else:
            self._first_half(xp, uv, self._F0)
        self._ahead = False
        xn = _vec(x_next, 2 * self._n, "x_next")
        self._force(xn, uv, self._F1)
        self._momentum(xn, self._p)
        _advance(self._F0, self._F1, G, self._rhs_mat, self._lhs_inv, self.delta_hat, 0.5 * h, self._p, self._dtil,
                 self._tmp)
        return self._dtil.copy()
