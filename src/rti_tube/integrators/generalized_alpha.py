"""Generalized-alpha time integration (eq. 11-13): parameters, stepper and transcription blocks.

Arnold-Bruls convention, as in eq. (13): ``alpha_m`` and ``alpha_f`` weight the *old* values::

    (11)  dq[k+1] = dq[k] + h [(1 - gamma) a[k] + gamma a[k+1]]
    (12)   q[k+1] =  q[k] + h dq[k] + h^2 [(1/2 - beta) a[k] + beta a[k+1]]
    (13)  (1 - alpha_m) a[k+1] + alpha_m a[k] = (1 - alpha_f) ddq[k+1] + alpha_f ddq[k]

with the equation of motion enforced at every node, ``a`` the pseudo-acceleration (it never
enters the equation of motion) and ``a[0] = ddq[0]`` (paper-errata 1.4).

An input held over each step (zero-order hold, decision T1) makes ``ddq`` jump at the nodes:
a step from ``t_k`` uses the acceleration under the new input at ``t_k`` (the right limit) and
under the same input at ``t_{k+1}`` (the left limit). The pseudo-acceleration jumps with it,
``a+ = a- + ddq+ - ddq-`` (``a - ddq`` is continuous): ``a`` tracks ``ddq(t + (alpha_m -
alpha_f) h)`` of the trajectory that the *next* input drives, and the held-input integration
stays second order. Carrying ``a`` unchanged across the jump is first order, and so is
resetting ``a = ddq`` at every node unless ``gamma (1 - alpha_f) / (1 - alpha_m) = 1/2``
(``docs/decisions.md``, T4). The parameters follow
from the spectral radius at infinite frequency ``rho_inf`` (Chung & Hulbert 1993)::

    alpha_m = (2 rho - 1)/(rho + 1),  alpha_f = rho/(rho + 1),
    gamma = 1/2 + alpha_f - alpha_m,   beta = (gamma + 1/2)^2 / 4.

Codes such as OpenSees weight the *new* values (``alpha <- 1 - alpha``); do not mix them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._validate import as_vector, in_closed_interval, positive
from ..errors import SettingsError, SolveError
from ..models.base import MechanicalModel

__all__ = ["GeneralizedAlpha", "GeneralizedAlphaStepper", "GenAlphaState", "GridTrajectory", "HOLDS"]

#: Input between two nodes: held (``"zoh"``) or interpolated linearly (``"foh"``), decision T1.
HOLDS = ("zoh", "foh")


@dataclass(frozen=True, slots=True)
class GeneralizedAlpha:
    """The four generalized-alpha parameters.

    Build with :meth:`from_rho_inf`; the fields are then consistent (second order,
    unconditionally stable for linear problems).
    """

    rho_inf: float
    alpha_m: float
    alpha_f: float
    gamma: float
    beta: float

    @classmethod
    def from_rho_inf(cls, rho_inf: float = 0.9) -> GeneralizedAlpha:
        """Chung & Hulbert parameters for ``rho_inf`` in [0, 1] (paper-errata 1.2)."""
        rho = in_closed_interval(rho_inf, "rho_inf", 0.0, 1.0)
        alpha_m = (2.0 * rho - 1.0) / (rho + 1.0)
        alpha_f = rho / (rho + 1.0)
        gamma = 0.5 + alpha_f - alpha_m
        beta = 0.25 * (gamma + 0.5) ** 2
        return cls(rho, alpha_m, alpha_f, gamma, beta)

    # ------------------------------------------------------------ analysis
    def amplification_matrix(self, omega_h: float) -> FloatArray:
        """One-step map of ``(q, h dq, h^2 a)`` for ``ddq + omega^2 q = 0`` with ``Omega = omega h``.

        Shape (3, 3). Its spectral radius tends to ``rho_inf`` as ``Omega -> oo``.
        """
        W2 = float(omega_h) ** 2
        am, af, g, b = self.alpha_m, self.alpha_f, self.gamma, self.beta
        # Unknowns at k+1: (Q, V, A) with ddq = -W2 Q (units: Q = q, V = h dq, A = h^2 a).
        lhs = np.array([
            [1.0, 0.0, -b],
            [0.0, 1.0, -g],
            [(1.0 - af) * W2, 0.0, 1.0 - am],
        ])
        rhs = np.array([
            [1.0, 1.0, 0.5 - b],
            [0.0, 1.0, 1.0 - g],
            [-af * W2, 0.0, -am],
        ])
        return np.linalg.solve(lhs, rhs)

    def spectral_radius(self, omega_h: float) -> float:
        """Spectral radius of :meth:`amplification_matrix`."""
        return float(np.max(np.abs(np.linalg.eigvals(self.amplification_matrix(omega_h)))))

    # ------------------------------------------------------- transcription
    def constraint_blocks(self, h: float, n: int) -> tuple[FloatArray, FloatArray]:
        """Linear blocks ``E_k, E_k1`` of ``A_intg chi - b_intg = 0`` for one interval (eq. 11-13).

        The rows of one interval are ``E_k @ chi_k + E_k1 @ chi_k1 = 0`` (``b_intg = 0``), with the
        node vector ``chi = (q, dq, ddq, a)`` of length ``4n``. Row blocks, each ``n`` rows:
        velocity update (11), position update (12), pseudo-acceleration (13).

        Returns
        -------
        E_k, E_k1 : ndarray, shape (3n, 4n)
        """
        hh = positive(h, "h", unit="s")
        I = np.eye(n)
        Z = np.zeros((n, n))
        g, b, am, af = self.gamma, self.beta, self.alpha_m, self.alpha_f
        E_k = np.block([
            [Z, -I, Z, -hh * (1.0 - g) * I],                 # (11)
            [-I, -hh * I, Z, -hh**2 * (0.5 - b) * I],        # (12)
            [Z, Z, -af * I, am * I],                         # (13)
        ])
        E_k1 = np.block([
            [Z, I, Z, -hh * g * I],
            [I, Z, Z, -hh**2 * b * I],
            [Z, Z, -(1.0 - af) * I, (1.0 - am) * I],
        ])
        return E_k, E_k1


@dataclass(slots=True)
class GenAlphaState:
    """State of the stepper: node values ``(q, dq, ddq, a)`` at time ``t``."""

    t: float
    q: FloatArray
    dq: FloatArray
    ddq: FloatArray
    a: FloatArray

    @property
    def x(self) -> FloatArray:
        """``(q, dq)``."""
        return np.concatenate([self.q, self.dq])


@dataclass(frozen=True, slots=True)
class GridTrajectory:
    """Node values of the transcription's discretization along a grid (:meth:`GeneralizedAlphaStepper.march_grid`).

    Attributes
    ----------
    q, dq : ndarray, shape (N, n)
        Positions and velocities at the nodes.
    ddq, a : ndarray, shape (N, n)
        Acceleration and pseudo-acceleration at node ``i`` under the node's own input ``u_i``
        (the right limits, which start interval ``i``).
    ddq_left : ndarray, shape (N, n)
        Acceleration at node ``i`` under the input of the interval that ends there (the left
        limit): ``u_{i-1}`` under a zero-order hold; equal to ``ddq`` under a first-order hold
        and at node 0 (no interval ends there).
    sub_q, sub_dq, sub_ddq, sub_a : ndarray, shape (N, substeps - 1, n)
        Interior points of the interval that *ends* at node ``i`` (``t_{i-1} + j h / substeps``,
        ``j = 1 .. substeps - 1``); node 0 repeats its own values (no interval ends there).
    """

    q: FloatArray
    dq: FloatArray
    ddq: FloatArray
    a: FloatArray
    ddq_left: FloatArray
    sub_q: FloatArray
    sub_dq: FloatArray
    sub_ddq: FloatArray
    sub_a: FloatArray


class GeneralizedAlphaStepper:
    """Generalized-alpha simulation of a :class:`MechanicalModel` (eq. 11-13 plus eq. 8 at every node).

    Each step solves the equation of motion at the new node for ``ddq[k+1]`` by Newton's
    method with the exact Jacobian of the model residual. The input is held constant over
    the step (zero-order hold): at the start of a step ``ddq[k]`` is re-evaluated with the
    new input, and the pseudo-acceleration jumps by the same amount (``a - ddq`` carries over;
    decision T4).

    Parameters
    ----------
    model : MechanicalModel
    rho_inf : float
        Spectral radius at infinity, in [0, 1] (default 0.9, paper-errata 1.4; use <= 0.8 for a
        stiff closed loop).
    theta : array_like, optional
        Model parameters (default: the model's).
    tol : float
        Newton tolerance on the residual's infinity norm [N or N m].
    max_iter : int
    """

    def __init__(self, model: MechanicalModel, rho_inf: float = 0.9, *, theta: ArrayLike | None = None,
                 tol: float = 1e-11, max_iter: int = 30) -> None:
        self.model = model
        self.params = GeneralizedAlpha.from_rho_inf(rho_inf)
        self.theta = model.theta if theta is None else as_vector(theta, "theta", len(model.param_names))
        self.tol = positive(tol, "tol")
        self.max_iter = int(max_iter)
        lay = model.layout
        self._z = np.zeros(lay.size)
        self._res = np.zeros(lay.n)
        self._jac = np.zeros(model.kernels.res.nnz)
        k = model.kernels.res
        self._ddq_sel = (k.jac_cols >= lay.ddq.start) & (k.jac_cols < lay.ddq.stop)
        self._sel_q = (k.jac_cols >= lay.q.start) & (k.jac_cols < lay.q.stop)
        self._sel_dq = (k.jac_cols >= lay.dq.start) & (k.jac_cols < lay.dq.stop)

    def _eval(self, q: FloatArray, dq: FloatArray, ddq: FloatArray, u: FloatArray, t: float,
              delta: FloatArray | None, jac: bool) -> None:
        lay = self.model.layout
        z = self._z
        z[lay.q], z[lay.dq], z[lay.ddq], z[lay.u] = q, dq, ddq, u
        z[lay.dtil] = 0.0 if delta is None else delta
        z[lay.t] = t
        self.model.kernels.res.value_into(z, self.theta, self._res)
        if jac:
            self.model.kernels.res.jac_into(z, self.theta, self._jac)

    def _dense(self, sel: np.ndarray, offset: int) -> FloatArray:
        k = self.model.kernels.res
        J = np.zeros((self.model.n, self.model.n))
        J[k.jac_rows[sel], k.jac_cols[sel] - offset] = self._jac[sel]
        return J

    def consistent_acceleration(self, q: ArrayLike, dq: ArrayLike, u: ArrayLike, t: float = 0.0,
                                delta: ArrayLike | None = None) -> FloatArray:
        """``ddq`` solving eq. (8) at one node."""
        n = self.model.n
        return self._accel(as_vector(q, "q", n), as_vector(dq, "dq", n), as_vector(u, "u", self.model.m), float(t),
                           None if delta is None else as_vector(delta, "delta", n))

    def _accel(self, q: FloatArray, dq: FloatArray, u: FloatArray, t: float, delta: FloatArray | None) -> FloatArray:
        zero = np.zeros(self.model.n)
        self._eval(q, dq, zero, u, t, delta, jac=True)
        Mq = self._dense(self._ddq_sel, self.model.layout.ddq.start)
        return np.linalg.solve(Mq, -self._res)

    def initialize(self, x0: ArrayLike, u0: ArrayLike, t0: float = 0.0, delta: ArrayLike | None = None) -> GenAlphaState:
        """Start state with ``a[0] = ddq[0]`` (paper-errata 1.4)."""
        n = self.model.n
        x = self.model.check_state(x0, "x0")
        u = as_vector(u0, "u0", self.model.m)
        d = None if delta is None else as_vector(delta, "delta", n)
        ddq = self._accel(x[:n], x[n:], u, float(t0), d)
        return GenAlphaState(float(t0), x[:n].copy(), x[n:].copy(), ddq, ddq.copy())

    def _newton(self, q0: FloatArray, dq0: FloatArray, ddq0: FloatArray, a0: FloatArray, u1: FloatArray,
                t1: float, h: float, delta: FloatArray | None) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Solve eq. (8) at the new node with (11)-(13) substituted; returns ``(q1, dq1, ddq1, a1)``."""
        p = self.params
        g, b, am, af = p.gamma, p.beta, p.alpha_m, p.alpha_f
        lay = self.model.layout
        ddq1 = ddq0.copy()
        da = (1.0 - af) / (1.0 - am)  # d a1 / d ddq1
        for _ in range(self.max_iter):
            a1 = (af * ddq0 + (1.0 - af) * ddq1 - am * a0) / (1.0 - am)
            dq1 = dq0 + h * ((1.0 - g) * a0 + g * a1)
            q1 = q0 + h * dq0 + h**2 * ((0.5 - b) * a0 + b * a1)
            self._eval(q1, dq1, ddq1, u1, t1, delta, jac=True)
            if np.max(np.abs(self._res)) <= self.tol:
                return q1, dq1, ddq1, a1
            J = (self._dense(self._ddq_sel, lay.ddq.start) + self._dense(self._sel_dq, lay.dq.start) * (h * g * da)
                 + self._dense(self._sel_q, lay.q.start) * (h**2 * b * da))
            ddq1 = ddq1 - np.linalg.solve(J, self._res)
        raise SolveError(f"generalized-alpha Newton did not converge at t={t1:.6g} s "
                         f"(residual {np.max(np.abs(self._res)):.3e}).")

    def step(self, state: GenAlphaState, u: ArrayLike, h: float, delta: ArrayLike | None = None) -> GenAlphaState:
        """Advance by ``h`` [s] with the input ``u`` held over the step; returns a new state."""
        hh = positive(h, "h", unit="s")
        n = self.model.n
        uu = as_vector(u, "u", self.model.m)
        d = None if delta is None else as_vector(delta, "delta", n)
        ddq0 = self._accel(state.q, state.dq, uu, state.t, d)  # ZOH: the new input acts from t_k on
        a0 = state.a + (ddq0 - state.ddq)                       # a jumps with ddq (a - ddq continuous, T4)
        q1, dq1, ddq1, a1 = self._newton(state.q, state.dq, ddq0, a0, uu, state.t + hh, hh, d)
        return GenAlphaState(state.t + hh, q1, dq1, ddq1, a1)

    def march(self, x0: ArrayLike, U: ArrayLike, h: float, t0: float = 0.0,
              delta: ArrayLike | None = None) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Node values of the first-order-hold discretization (eq. 8 at every node with ``u_i`` only).

        Node ``i`` uses its own input ``u_i`` and eq. (11)-(13) join the nodes: the discrete model
        of P1-P3 with ``input_hold="foh"`` and one step per interval. :meth:`march_grid` marches
        either hold with sub-steps.

        Returns
        -------
        q, dq, ddq, a : ndarray, shape (N, n)
        """
        g = self.march_grid(x0, U, h, t0, delta, hold="foh", substeps=1)
        return g.q, g.dq, g.ddq, g.a

    def march_grid(self, x0: ArrayLike, U: ArrayLike, h: float, t0: float = 0.0, delta: ArrayLike | None = None, *,
                   hold: str = "zoh", substeps: int = 1) -> GridTrajectory:
        """March the discretization of a transcription (P1-P3) from ``x0`` with the node inputs ``U``.

        Interval ``i`` (``t_i`` to ``t_{i+1}``) takes ``substeps`` generalized-alpha steps of
        ``h / substeps`` under the input ``u_i`` held (``hold="zoh"``: the pseudo-acceleration
        jumps with the acceleration at every node, T4) or interpolated linearly from ``u_i`` to
        ``u_{i+1}`` (``hold="foh"``: no jump). These are exactly the rows ``c_mot``,
        ``c_mot_left``, ``c_mot_sub`` and ``gen_alpha`` of the transcription, so the result is
        a dynamically consistent guess (and the reference the plant is compared with).

        Parameters
        ----------
        x0 : array_like, shape (2n,)
        U : array_like, shape (N, m)
            Node inputs.
        h : float
            Interval [s].
        t0 : float
            Time of node 0 [s].
        delta : array_like, shape (n,), optional
            Disturbance force in the model residual.
        hold : {"zoh", "foh"}
        substeps : int
            Steps per interval (>= 1).

        Returns
        -------
        GridTrajectory
        """
        hh = positive(h, "h", unit="s")
        if hold not in HOLDS:
            raise SettingsError(f"`hold` must be one of {HOLDS}, got {hold!r}.")
        S = int(substeps)
        if S < 1 or S != substeps:
            raise SettingsError(f"`substeps` must be an integer >= 1, got {substeps!r}.")
        n, m = self.model.n, self.model.m
        x = self.model.check_state(x0, "x0")
        Uv = np.asarray(U, dtype=np.float64).reshape(-1, m)
        if not np.all(np.isfinite(Uv)):
            raise SettingsError("`U` must be finite.")
        N = Uv.shape[0]
        d = None if delta is None else as_vector(delta, "delta", n)
        Q, DQ, DDQ, A, DDQL = (np.zeros((N, n)) for _ in range(5))
        SQ, SDQ, SDDQ, SA = (np.zeros((N, S - 1, n)) for _ in range(4))
        Q[0], DQ[0] = x[:n], x[n:]
        DDQ[0] = self._accel(Q[0], DQ[0], Uv[0], float(t0), d)
        A[0] = DDQ[0]
        DDQL[0] = DDQ[0]
        SQ[0], SDQ[0], SDDQ[0], SA[0] = Q[0], DQ[0], DDQ[0], A[0]
        hs = hh / S
        for i in range(N - 1):
            q, dq, ddq, a = Q[i], DQ[i], DDQ[i], A[i]
            for j in range(1, S + 1):
                th = j / S
                uj = Uv[i] if hold == "zoh" else (1.0 - th) * Uv[i] + th * Uv[i + 1]
                q, dq, ddq, a = self._newton(q, dq, ddq, a, uj, float(t0) + (i + th) * hh, hs, d)
                if j < S:
                    SQ[i + 1, j - 1], SDQ[i + 1, j - 1], SDDQ[i + 1, j - 1], SA[i + 1, j - 1] = q, dq, ddq, a
            Q[i + 1], DQ[i + 1] = q, dq
            DDQL[i + 1] = ddq
            if hold == "zoh":
                DDQ[i + 1] = self._accel(q, dq, Uv[i + 1], float(t0) + (i + 1) * hh, d)
                A[i + 1] = a + (DDQ[i + 1] - ddq)
            else:
                DDQ[i + 1], A[i + 1] = ddq, a
        return GridTrajectory(Q, DQ, DDQ, A, DDQL, SQ, SDQ, SDDQ, SA)
