"""Algorithm 1's switch with the tube in it: the MPC stays off only while the feed-forward keeps the limits.

The paper switches the MPC on when the output error exceeds a tolerance and off when it returns
inside (Algorithm 1, steps ii-iii). With output limits that is no promise: the feed-forward runs
alone whenever the error is small, and nothing keeps the limits then (docs/decisions.md F3, D3).
:class:`TubeSwitch` predicts, at every tick, what the feed-forward alone would do from the measured
state over the next ``L`` periods, with its own (open-loop) tube: the exact worst case of the
linearized plant along the feed-forward trajectory under the same declared bounds as the
tube-MPC's (forces, measurement and prediction errors, the plant set and the feed-forward's own
motion through a damper mismatch; :func:`~rti_tube.ancillary.dynamic_tube.evaluate_tightening`
with no feedback). The limits are at risk when the prediction plus its tube leaves them within
``L`` periods: the supervisor then keeps (or switches) the MPC on, whatever the error.

Everything is computed once from the feed-forward; a tick costs ``L`` small matrix-vector
products (no allocation).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

from .._typing import FloatArray
from .._validate import integer
from ..ancillary.dynamic_tube import TubeWindow, _output_rows, _responses, _row_space, evaluate_tightening
from ..ancillary.sampled_tube import TubeBounds, _zoh
from ..errors import SettingsError
from ..models.base import MechanicalModel
from .feedforward import Feedforward

__all__ = ["TubeSwitch", "linearize_plant"]


def linearize_plant(model: MechanicalModel, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(A, B)`` of ``x' = f(x, u)`` at ``(x, u)``: the open loop of eq. (9) linearized (allocates)."""
    n = model.n
    lay = model.layout
    q, dq = np.asarray(x[:n], dtype=np.float64), np.asarray(x[n:], dtype=np.float64)
    ddq = model.acceleration(q, dq, u)
    z = lay.pack(q=q, dq=dq, ddq=ddq, u=u)
    J = model.kernels.res.jacobian(z, model.theta)
    Minv = np.linalg.inv(model.mass_matrix(q))
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -Minv @ J[:, lay.q]
    A[n:, n:] = -Minv @ J[:, lay.dq]
    B = np.zeros((2 * n, model.m))
    B[n:, :] = -Minv @ J[:, lay.u]
    return A, B


@njit(cache=True, nogil=True)
def _at_risk(e, k, L, y_ff, G, beta, lo, hi, y_ref, tol):  # pragma: no cover - numba
    """1 if ``y_ff[k+i] + G[k, i] e +- beta[k, i]`` leaves ``[lo, hi]`` for some ``i = 1 .. L``; 2 if the nominal
    prediction ``y_ff[k+i] + G[k, i] e`` leaves the band ``y_ref[k+i] +- tol`` (``tol < 0``: no band); else 0."""
    ny = y_ff.shape[1]
    nx = e.shape[0]
    for i in range(1, L + 1):
        for j in range(ny):
            y = y_ff[k + i, j]
            for a in range(nx):
                y += G[k, i, j, a] * e[a]
            b = beta[k, i, j]
            if y + b > hi or y - b < lo:
                return 1
            if tol >= 0.0 and abs(y_ref[k + i, j] - y) > tol:
                return 2
    return 0


class TubeSwitch:
    """The tube criterion of Algorithm 1's switch (module docstring).

    Parameters
    ----------
    feedforward : Feedforward
        The P1 solution (its trajectory, inputs and model: the prediction model).
    y_limits : (float, float)
        Output limits [output unit].
    bounds : TubeBounds
        What the true plant may do beyond the model (the tube-MPC's own bounds).
    plants : sequence of MechanicalModel
        The plant set (models that differ in their damping).
    lookahead : int
        ``L``: periods of the feed-forward's prediction that must stay inside the limits for the MPC to
        stay off.

    Attributes
    ----------
    beta : ndarray, shape (K, L + 1, ny)
        The open-loop tube of the prediction from tick ``k``, ``i`` periods ahead [output unit].
    checks, risks : int
        Ticks the criterion was asked about, and those at which the limits were at risk.
    """

    def __init__(self, feedforward: Feedforward, y_limits: tuple[float, float] | None, bounds: TubeBounds, *,
                 plants: Sequence[MechanicalModel] = (), lookahead: int = 8, tolerance: float | None = None) -> None:
        if not isinstance(feedforward, Feedforward):
            raise SettingsError(f"`feedforward` must be a Feedforward, got {type(feedforward).__name__}.")
        if not isinstance(bounds, TubeBounds):
            raise SettingsError(f"`bounds` must be a TubeBounds, got {type(bounds).__name__}.")
        L = integer(lookahead, "lookahead", lo=1, hi=10**5)
        lo, hi = (-np.inf, np.inf) if y_limits is None else (float(v) for v in y_limits)
        if not lo < hi:
            raise SettingsError(f"`y_limits` must be (low, high) with low < high, got {y_limits}.")
        if tolerance is not None and not (np.isfinite(tolerance) and tolerance > 0.0):
            raise SettingsError(f"`tolerance` must be a finite number > 0, got {tolerance}.")
        #: the band the feed-forward's nominal prediction must stay in for the MPC to go off (None: none)
        self.tolerance = None if tolerance is None else float(tolerance)
        ff = feedforward
        model = ff.model
        n, ny = model.n, model.ny
        nx = 2 * n
        K = ff.x.shape[0]
        h = ff.h
        self.ff, self.lo, self.hi, self.L, self.K = ff, lo, hi, int(L), int(K)
        S = 16
        eps = np.asarray(bounds.force, dtype=np.float64)
        if eps.shape != (n,):
            raise SettingsError(f"`TubeBounds.force` has {eps.shape[0]} values; the model has n = {n} coordinates.")
        models = [model, *plants]
        P = len(models)
        # the open loop along the feed-forward, per period and plant
        Fa = np.zeros((P, K, nx, nx))
        Zf = np.zeros((P, K, S, nx, n))
        Cy = np.zeros((K + L, ny, nx))
        lin = []
        for k in range(K):
            u = ff.u[min(k, ff.u.shape[0] - 1)]
            As = [linearize_plant(mm, ff.x[k], u) for mm in models]
            lin.append(As)
            Cy[k] = _output_rows(model, ff.x[k, :n])
        Cy[K:] = Cy[K - 1]
        V = _row_space([a[0] - lin[k][0][0] for k in range(K) for a in lin[k][1:]] or [np.zeros((nx, nx))])
        nz = V.shape[1]
        Zm = np.zeros((P, K, S, nx, nz))
        zeta = np.zeros((K, nz))
        cache: dict[bytes, tuple[FloatArray, FloatArray, FloatArray | None]] = {}
        for k in range(K):
            Minv = np.linalg.inv(model.mass_matrix(ff.x[k, :n]))
            E = np.vstack([np.zeros((n, n)), Minv]) * eps[None, :]
            A_m = lin[k][0][0]
            for p, (A, B) in enumerate(lin[k]):
                key = A.tobytes() + B.tobytes() + E.tobytes() + A_m.tobytes()
                if key not in cache:   # a linear model: every period alike, computed once
                    Phi, _ = _zoh(A, B, h)
                    cache[key] = (Phi, _responses(A, E, h, S), _responses(A, (A - A_m) @ V, h, S) if nz else None)
                Phi, zf, zm = cache[key]
                Fa[p, k] = Phi
                Zf[p, k] = zf
                if zm is not None:
                    Zm[p, k] = zm
            if nz:   # the feed-forward's own motion through the mismatch over period k (known)
                nxt = ff.x[min(k + 1, K - 1)]
                zeta[k] = np.maximum(np.abs(ff.x[k] @ V), np.abs(nxt @ V))
        pred = bounds.prediction_vector(n)
        meas = bounds.measurement_vector(n)
        self.beta = np.zeros((K, L + 1, ny))
        self.G = np.zeros((K, L + 1, ny, nx))
        zeros_m = np.zeros((L + 1, model.m, nx))
        for k in range(K):
            Lk = min(L, K - 1 - k)
            if Lk < 1:
                continue
            sl = slice(k, k + Lk)
            win = TubeWindow(Fa=np.ascontiguousarray(Fa[:, sl]), Fb=np.zeros_like(Fa[:, sl]),
                             Zf=np.ascontiguousarray(Zf[:, sl]), Zm=np.ascontiguousarray(Zm[:, sl]), pred=pred,
                             meas=meas, Cy=np.ascontiguousarray(Cy[k:k + Lk + 1]), Ku0=zeros_m[:Lk + 1].copy(),
                             Ku1=zeros_m[:Lk + 1].copy(), mismatch_basis=V, kappa_max=0.0)
            by = evaluate_tightening(win, np.zeros(Lk + 1), zeta[sl] if nz else None)[0]
            self.beta[k, :Lk + 1] = by
            Phi = np.eye(nx)
            for i in range(1, Lk + 1):       # the nominal model's deviation from the feed-forward
                Phi = Fa[0, k + i - 1] @ Phi
                self.G[k, i] = Cy[k + i] @ Phi
        self._y_ff = np.ascontiguousarray(np.vstack([ff.y, np.repeat(ff.y[-1:], L + 1, axis=0)]))
        self._y_ref = np.ascontiguousarray(np.vstack([ff.y_ref, np.repeat(ff.y_ref[-1:], L + 1, axis=0)]))
        self._e = np.zeros(nx)
        self.checks = 0
        self.risks = 0
        #: why the last :meth:`at_risk` was true: 1 the limits, 2 the tolerance band; 0 not at risk
        self.reason = 0

    def at_risk(self, t: float, x: FloatArray) -> bool:
        """Whether the feed-forward alone, from the measured state ``x`` at time ``t``, may leave the limits
        within the look-ahead (its prediction plus its tube), or, with a ``tolerance``, whether its nominal
        prediction leaves the tolerance band about the reference (the MPC would be switched on again at once:
        it stays on instead). Beyond the grid's end: never."""
        self.reason = 0
        k = self.ff.index(t)
        self.checks += 1
        if k < 0 or k >= self.K - 1:
            return False
        L = min(self.L, self.K - 1 - k)
        np.subtract(x, self.ff.x[k], out=self._e)
        tol = -1.0 if self.tolerance is None else self.tolerance
        self.reason = int(_at_risk(self._e, k, L, self._y_ff, self.G, self.beta, self.lo, self.hi, self._y_ref, tol))
        self.risks += int(self.reason == 1)
        return self.reason > 0
