"""The true plant: a model with its own parameters and disturbance, integrated under a zero-order hold.

The plant is what the controller does not know exactly: the two-mass plant has the damper
``b + Delta b``; the inertia-wheel plant carries the constant disturbance force ``delta``.
Three ways to advance it by one sampling period ``h``:

* :meth:`Plant.step` -- the input ``u`` is held constant over ``h`` (ZOH), or interpolated
  linearly to ``u_end`` (first-order hold, for transcriptions with ``input_hold="foh"``, T1);
* :meth:`Plant.step_inner` -- an inner loop: ``law(t, x)`` is evaluated every ``h / n_sub``
  and held in between, as an embedded ancillary controller at a higher rate would do
  (the inertia-wheel damping injection is too fast for a ZOH at ``h``: the checked mathematics (docs/paper-errata.md) E18);
* :meth:`Plant.step_continuous` -- a continuous-time law with its own state (the I&I
  observer), integrated together with the plant.

The integrator is SciPy's ``solve_ivp`` (``"Radau"`` by default: stiff and accurate, with
tight tolerances) or generalized-alpha with sub-steps (``"genalpha"``); the tests check one
against the other.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, Protocol

import numpy as np
from scipy.integrate import solve_ivp

from .._typing import ArrayLike, FloatArray
from .._validate import as_vector, integer, one_of, positive, real
from ..errors import SettingsError, SolveError
from ..integrators.generalized_alpha import GeneralizedAlphaStepper
from ..models.base import MechanicalModel

__all__ = ["Plant", "ContinuousLaw", "INTEGRATORS"]

#: scipy's smallest relative tolerance (``solve_ivp`` raises a smaller one to it, with a warning)
_RTOL_MIN = 100.0 * float(np.finfo(float).eps)

INTEGRATORS = ("Radau", "BDF", "DOP853", "genalpha")


class ContinuousLaw(Protocol):
    """A continuous-time control law with an internal state ``xi`` (e.g. an observer)."""

    n_state: int

    def output(self, t: float, x: FloatArray, xi: FloatArray) -> FloatArray:
        """Input ``u(t, x, xi)``, shape (m,)."""
        ...

    def derivative(self, t: float, x: FloatArray, xi: FloatArray, u: FloatArray) -> FloatArray:
        """``d xi / dt``, shape (n_state,)."""
        ...


class Plant:
    """Simulated true plant ``M q'' + g = A u - delta`` with state ``x = (q, dq)``.

    Parameters
    ----------
    model : MechanicalModel
        The *true* model (e.g. ``nominal.with_params(b=9.0)``).
    delta : array_like, shape (n,), optional
        Constant disturbance generalized force [N or N m] (eq. 8). Default zero.
    integrator : {"Radau", "BDF", "DOP853", "genalpha"}
    rtol, atol : float
        Tolerances of ``solve_ivp``. ``rtol`` is at least ``100 eps`` (2.2e-14), the smallest that
        scipy's solvers accept (below it they raise it themselves, with a warning).
    rho_inf : float
        Generalized-alpha spectral radius (``"genalpha"`` only; <= 0.8 for stiff loops).
    substeps : int
        Generalized-alpha steps per call of ``step`` (``"genalpha"`` only).
    """

    def __init__(self, model: MechanicalModel, *, delta: ArrayLike | None = None,
                 integrator: Literal["Radau", "BDF", "DOP853", "genalpha"] = "Radau", rtol: float = 1e-10,
                 atol: float = 1e-12, rho_inf: float = 0.8, substeps: int = 20) -> None:
        self.model = model
        self.integrator = one_of(integrator, "integrator", INTEGRATORS)
        self.delta = np.zeros(model.n) if delta is None else as_vector(delta, "delta", model.n)
        self.rtol = real(rtol, "rtol", lo=_RTOL_MIN, hi=1.0)
        self.atol = real(atol, "atol", lo=0.0, lo_open=True, hi=1e6)
        self.substeps = integer(substeps, "substeps", lo=1, hi=10**6)
        self._stepper = GeneralizedAlphaStepper(model, rho_inf) if integrator == "genalpha" else None
        self._z = np.zeros(model.layout.size)
        self._bias = np.zeros(model.n)
        self._mass = np.zeros(model.n * model.n)
        self._x: FloatArray = np.zeros(2 * model.n)
        self._t = 0.0
        self._started = False

    # ------------------------------------------------------------------ state
    @property
    def x(self) -> FloatArray:
        """Current state ``(q, dq)`` (a copy)."""
        return self._x.copy()

    @property
    def t(self) -> float:
        """Current time [s]."""
        return self._t

    def reset(self, x0: ArrayLike, t0: float = 0.0) -> FloatArray:
        """Set the state; returns it."""
        self._x = self.model.check_state(x0, "x0").copy()
        self._t = float(t0)
        self._started = True
        return self.x

    def acceleration(self, t: float, x: FloatArray, u: FloatArray) -> FloatArray:
        """``ddq`` of the true plant at ``(t, x)`` under input ``u``."""
        lay = self.model.layout
        n = self.model.n
        z = self._z
        z[lay.q], z[lay.dq], z[lay.ddq], z[lay.u], z[lay.dtil] = x[:n], x[n:], 0.0, u, self.delta
        z[lay.t] = t
        k = self.model.kernels
        k.res.value_into(z, self.model.theta, self._bias)
        k.mass.value_into(z, self.model.theta, self._mass)
        return np.linalg.solve(self._mass.reshape(n, n), -self._bias)

    def _rhs(self, t: float, x: FloatArray, u: FloatArray) -> FloatArray:
        n = self.model.n
        return np.concatenate([x[n:], self.acceleration(t, x, u)])

    def _require_started(self) -> None:
        if not self._started:
            raise SettingsError("call `reset(x0)` before stepping the plant.")

    # ------------------------------------------------------------- advancing
    def step(self, u: ArrayLike, h: float, *, u_end: ArrayLike | None = None) -> FloatArray:
        """Advance by ``h`` [s]; returns the new state.

        ``u`` is held constant over the step (zero-order hold, what :meth:`Supervisor.step` returns
        for the default ``input_hold="zoh"``), or, with ``u_end``, interpolated linearly from ``u``
        at the start to ``u_end`` at the end (first-order hold, ``input_hold="foh"``; decision T1).
        """
        self._require_started()
        uu = as_vector(u, "u", self.model.m)
        ue = None if u_end is None else as_vector(u_end, "u_end", self.model.m)
        hh = positive(h, "h", unit="s")
        if self._stepper is not None:
            n = self.model.n
            if ue is None:
                st = self._stepper.initialize(self._x, uu, self._t, self.delta)
                for _ in range(self.substeps):
                    st = self._stepper.step(st, uu, hh / self.substeps, self.delta)
                self._x = np.concatenate([st.q, st.dq])
            else:
                g = self._stepper.march_grid(self._x, np.stack([uu, ue]), hh, self._t, self.delta, hold="foh",
                                             substeps=self.substeps)
                self._x = np.concatenate([g.q[1], g.dq[1]])
            assert self._x.shape == (2 * n,)
        else:
            t0, du = self._t, np.zeros_like(uu) if ue is None else (ue - uu) / hh

            def fun(t: float, x: FloatArray) -> FloatArray:
                return self._rhs(t, x, uu if ue is None else uu + (t - t0) * du)

            sol = solve_ivp(fun, (self._t, self._t + hh), self._x, method=self.integrator, rtol=self.rtol,
                            atol=self.atol)
            if not sol.success:
                raise SolveError(f"plant integration failed at t={self._t:.6g} s: {sol.message}")
            self._x = sol.y[:, -1].copy()
        self._t += hh
        if not np.all(np.isfinite(self._x)):
            raise SolveError(f"the plant state became non-finite at t={self._t:.6g} s.")
        return self.x

    def step_inner(self, law: Callable[[float, FloatArray], ArrayLike], h: float, n_sub: int) -> FloatArray:
        """Advance by ``h`` with ``u = law(t, x)`` re-evaluated every ``h / n_sub`` (inner loop)."""
        if int(n_sub) < 1:
            raise SettingsError(f"`n_sub` must be >= 1, got {n_sub}.")
        hh = positive(h, "h", unit="s")
        dt = hh / int(n_sub)
        for _ in range(int(n_sub)):
            self.step(law(self._t, self.x), dt)
        return self.x

    def step_continuous(self, law: ContinuousLaw, xi: ArrayLike, h: float) -> tuple[FloatArray, FloatArray]:
        """Advance plant and law state together by ``h`` with the law evaluated continuously.

        Returns the new ``(x, xi)``. Uses the stiff ``solve_ivp`` method of this plant
        (``"Radau"`` if the plant integrates with generalized-alpha).
        """
        self._require_started()
        hh = positive(h, "h", unit="s")
        n2 = 2 * self.model.n
        xi0 = as_vector(xi, "xi", law.n_state)

        def rhs(t: float, y: FloatArray) -> FloatArray:
            x, s = y[:n2], y[n2:]
            u = np.asarray(law.output(t, x, s), dtype=np.float64)
            return np.concatenate([self._rhs(t, x, u), law.derivative(t, x, s, u)])

        method = "Radau" if self.integrator == "genalpha" else self.integrator
        sol = solve_ivp(rhs, (self._t, self._t + hh), np.concatenate([self._x, xi0]), method=method,
                        rtol=self.rtol, atol=self.atol)
        if not sol.success:
            raise SolveError(f"closed-loop integration failed at t={self._t:.6g} s: {sol.message}")
        self._x = sol.y[:n2, -1].copy()
        self._t += hh
        return self.x, sol.y[n2:, -1].copy()
