"""The sampled-data tube: a width update that the true sampled closed loop keeps (docs/decisions.md F2).

Proposition 1 is a continuous-time statement about ``H_d``. Two things break it for a controller
that samples at ``h``: a zero-order hold can raise ``H_d`` over a step even when it never rises in
continuous time (the two-mass system at h = 0.25 s: x1.0024), and unmatched physical friction can
make ``H_d`` rise in continuous time (the inertia-wheel pendulum: no IDA-PBC design avoids it,
F1). What holds instead, for the loop of the plant with the ancillary law ``k_a u_ida`` sampled
every ``h / n_sub`` and held, linearized at the target ``x* = (q*(r, dtil), 0)``:

* the tube function is ``W(x) = (x - x*)^T P (x - x*)`` with ``P`` a Lyapunov matrix of the
  sampled loop (the discrete Lyapunov equation ``(F/l)^T P (F/l) - P = -P_H``, ``l`` between the
  spectral radius of ``F`` and 1), so that ``P >= P_H``, the Hessian of ``H_d`` at the target:
  ``{W <= c}`` lies inside the quadratic part of ``{H_d <= c}``;
* in the norm ``r = sqrt(W)``, over one period ``h`` (variation of constants, triangle inequality)::

      r_{k+1} <= a r_k + b_input |v_k| + b_matched eps + sum_j b_unmatched[j] eps_u[j] + b_target |r_{k+1} - r_k|

  with ``a = max ||R F R^-1||`` over the plants given (the damping set: a friction mismatch gets its
  own share ``a - a_model``), ``v`` an extra matched input held over the period (the MPC's
  ``(k_m - k_a) u`` plus ``(k_a - 1)`` times the static law), ``eps`` a bound on a matched
  disturbance force (``|delta_0| <= eps``) and ``eps_u[j]`` bounds on unmatched forces on the
  unactuated coordinates, any measurable signals within the bounds;
* inside the tube the output deviates from the target's by at most ``kappa_y r``.

This is exact for the linearized loop (and for a linear plant); for a nonlinear plant it holds
where the linearization does. :func:`sampled_tube` computes the constants; :func:`energy_growth`
the k-step growth of any quadratic tube function (paper-errata 13).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .._typing import ArrayLike, FloatArray, IntArray
from .._validate import positive
from ..errors import ModelError, SettingsError
from ..models.base import MechanicalModel
from .conditions import check_conditions, linearize_closed_loop
from .ida_pbc import IdaPbcDesign

__all__ = ["SampledTube", "sampled_tube", "energy_hessian", "energy_growth", "sampled_loop", "TubeBounds",
           "SampledTightening", "sampled_tightening"]

_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)


def _zoh(A: FloatArray, B: FloatArray, h: float) -> tuple[FloatArray, FloatArray]:
    nx, m = B.shape
    big = np.zeros((nx + m, nx + m))
    big[:nx, :nx] = A
    big[:nx, nx:] = B
    E = scipy.linalg.expm(big * h)
    return E[:nx, :nx], E[:nx, nx:]


def sampled_loop(design: IdaPbcDesign, plant: MechanicalModel | None, h: float, n_sub: int = 1, *,
                 k_a: float = 1.0, r: ArrayLike | None = None, dtil: ArrayLike | None = None
                 ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(F, F_s, Gamma_s, A_ol, B)``: one period ``h`` of the loop with ``k_a u_ida`` held every ``h / n_sub``.

    ``F = F_s^n_sub``, ``F_s = Phi(h_s) + Gamma(h_s) K`` with the law's gain ``K`` (``k_a`` included),
    linearized at the target with the plant's damping (default the design's model).
    """
    hh = positive(h, "h", unit="s")
    if isinstance(n_sub, bool) or not isinstance(n_sub, (int, np.integer)) or n_sub < 1:
        raise SettingsError(f"`n_sub` must be an integer >= 1, got {n_sub!r}.")
    _, A_ol, B, K = linearize_closed_loop(design, plant, r=r, dtil=dtil, k_a=k_a)
    Phi, Gam = _zoh(A_ol, B, hh / n_sub)
    Fs = Phi + Gam @ K
    return np.linalg.matrix_power(Fs, int(n_sub)), Fs, Gam, A_ol, B


def energy_hessian(design: IdaPbcDesign, r: ArrayLike | None = None, dtil: ArrayLike | None = None) -> FloatArray:
    """``P_H``: the Hessian of ``H_d`` at the target in ``x = (q - q*, dq)``, ``blockdiag(grad^2 V'_d, M M_d^-1 M)``."""
    c = check_conditions(design, r=r, dtil=dtil, n_samples=1)["strict_minimizer"]
    Hv = c.data["hessian_V_d_at_q_star"]
    qs = c.data["q_star"]
    M = design.model.mass_matrix(qs)
    Md = design.M_d_matrix(qs)
    n = design.model.n
    P = np.zeros((2 * n, 2 * n))
    P[:n, :n] = 0.5 * (Hv + Hv.T)
    P[n:, n:] = M @ np.linalg.solve(Md, M)
    return 0.5 * (P + P.T)


def energy_growth(F: FloatArray, P: FloatArray, k: int = 1) -> float:
    """Worst growth of ``W = x^T P x`` over ``k`` steps of ``x+ = F x``: ``lambda_max(L^-1 F^kT P F^k L^-T)``."""
    L = np.linalg.cholesky(0.5 * (P + P.T))
    Fk = np.linalg.matrix_power(F, int(k))
    X = np.linalg.solve(L, Fk.T @ P @ Fk)
    X = np.linalg.solve(L, X.T).T
    return float(np.max(np.linalg.eigvalsh(0.5 * (X + X.T))))


@dataclass(frozen=True)
class SampledTube:
    """Constants of the sampled-data width update (module docstring; docs/decisions.md F2).

    Attributes
    ----------
    P : ndarray, shape (2n, 2n)
        ``W(x) = (x - x*)^T P (x - x*)``, ``P >= P_H``.
    P_H : ndarray, shape (2n, 2n)
        Hessian of ``H_d`` at the target.
    a : float
        Contraction of ``r = sqrt(W)`` per period, the worst over the plants (< 1: the tube shrinks).
    a_model : float
        The same for the design's model alone (``a - a_model``: the friction/damping-mismatch term).
    b_matched : float
        Growth of ``r`` per period per unit bound on a matched disturbance force [N or N m].
    b_unmatched : ndarray, shape (n,)
        Per unit bound on an unmatched force on each coordinate (zero on the actuated ones).
    b_input : float
        Per unit extra matched input held over the period [N or N m].
    b_target : float
        Per unit change of the reference between periods (the target moves with it).
    kappa_y : ndarray, shape (ny,)
        ``|y_j - y_j(q*)| <= kappa_y[j] r`` inside ``{W <= r^2}`` (to first order).
    h : float
    n_sub : int
    k_a : float
    """

    P: FloatArray
    P_H: FloatArray
    a: float
    a_model: float
    b_matched: float
    b_unmatched: FloatArray
    b_input: float
    b_target: float
    kappa_y: FloatArray
    h: float
    n_sub: int
    k_a: float

    @property
    def contracts(self) -> bool:
        """Whether the tube shrinks per period without disturbances (``a < 1``)."""
        return self.a < 1.0

    def width(self, x: ArrayLike, x_star: ArrayLike) -> float:
        """``r = sqrt(W(x))`` for the target ``x*``."""
        e = np.asarray(x, dtype=np.float64) - np.asarray(x_star, dtype=np.float64)
        return float(np.sqrt(max(float(e @ self.P @ e), 0.0)))

    def drive(self, *, eps: float = 0.0, eps_unmatched: ArrayLike | None = None, v: float = 0.0,
              dr: float = 0.0) -> float:
        """The additive part of one step: ``b_input |v| + b_matched eps + b_unmatched . eps_u + b_target |dr|``."""
        eu = np.zeros_like(self.b_unmatched) if eps_unmatched is None else np.abs(np.asarray(eps_unmatched, float))
        return float(self.b_input * abs(v) + self.b_matched * abs(eps) + self.b_unmatched @ eu
                     + self.b_target * abs(dr))

    def steady_width(self, drive: float) -> float:
        """``drive / (1 - a)``: the width the update settles at with a constant drive (inf if ``a >= 1``)."""
        return drive / (1.0 - self.a) if self.contracts else float("inf")


def _integrated_gain(R: FloatArray, Fs: FloatArray, A: FloatArray, E: FloatArray, hs: float, n_sub: int) -> float:
    """``sum_j int_0^hs ||R F_s^(n-1-j) e^(A s) E|| ds`` (Gauss-Legendre on 4 panels per sub-step)."""
    tot = 0.0
    edges = np.linspace(0.0, hs, 5)
    expm = [scipy.linalg.expm(A * (0.5 * (b - a) * x + 0.5 * (a + b))) for a, b in zip(edges[:-1], edges[1:])
            for x in _GL_X]
    wts = [0.5 * (b - a) * w for a, b in zip(edges[:-1], edges[1:]) for w in _GL_W]
    for j in range(n_sub):
        Mj = R @ np.linalg.matrix_power(Fs, n_sub - 1 - j)
        tot += sum(w * float(np.linalg.norm(Mj @ ex @ E, 2)) for w, ex in zip(wts, expm))
    return tot


def sampled_tube(design: IdaPbcDesign, h: float, *, plants: Sequence[MechanicalModel] = (), n_sub: int = 1,
                 k_a: float = 1.0, r: ArrayLike | None = None, dtil: ArrayLike | None = None,
                 margin: float = 0.5, method: str = "best", allow_unstable: bool = False) -> SampledTube:
    """The sampled-data tube of ``design`` at period ``h`` (module docstring; docs/decisions.md F2).

    Parameters
    ----------
    design : IdaPbcDesign
    h : float
        MPC sampling period [s].
    plants : sequence of MechanicalModel
        Plants whose loops the tube must hold for (e.g. the nominal and the extreme damping);
        the design's model is always included.
    n_sub : int
        Sub-steps of the ancillary law per period (an inner loop at ``h / n_sub``).
    k_a : float
        Gain of the ancillary law in the applied input (eq. 52).
    r, dtil : array_like, optional
        Reference and estimate of the target the loop is linearized at.
    margin : float
        ``l = rho + margin (1 - rho)`` of the discrete Lyapunov equation for ``F / l`` (0: the
        tightest contraction, ill-conditioned ``P``; 1: ``l = 1``). ``rho`` is the spectral
        radius of the model's loop.
    allow_unstable : bool
        Return a tube of a loop that does not contract (``a >= 1``: its width only grows) with
        ``P = P_H`` instead of refusing it. The dynamic tube (D1) uses such a loop as its zero-gain end.
    method : {"lyapunov", "eigen", "best"}
        ``P`` from the discrete Lyapunov equation, or from the eigenbasis of the model's loop
        (``W = |V^-1 x|^2`` scaled to ``P >= P_H``, which attains ``||F||_P = rho`` and changes
        least under a damping mismatch), or whichever of the two gives the smaller worst-case ``a``.
    """
    if not 0.0 < margin < 1.0:
        raise SettingsError(f"`margin` must lie in (0, 1), got {margin}.")
    F, Fs, Gam, A, B = sampled_loop(design, None, h, n_sub, k_a=k_a, r=r, dtil=dtil)
    rho = float(np.max(np.abs(np.linalg.eigvals(F))))
    unstable = rho >= 1.0
    if unstable and not allow_unstable:
        raise ModelError(f"the sampled loop of design {design.name!r} at h = {h} s (n_sub = {n_sub}, k_a = {k_a}) "
                         f"is unstable (spectral radius {rho:.6g}): no tube function contracts.")
    if method not in ("lyapunov", "eigen", "best"):
        raise SettingsError(f"`method` must be 'lyapunov', 'eigen' or 'best', got {method!r}.")
    P_H = energy_hessian(design, r, dtil)
    loops = [F] + [sampled_loop(design, pl, h, n_sub, k_a=k_a, r=r, dtil=dtil)[0] for pl in plants]
    candidates = []
    if unstable:
        method = "none"
        candidates.append(P_H)
    if method in ("lyapunov", "best"):
        lam = rho + margin * (1.0 - rho)
        candidates.append(scipy.linalg.solve_discrete_lyapunov((F / lam).T, P_H))
    if method in ("eigen", "best"):
        _, V = np.linalg.eig(F)
        Vi = np.linalg.inv(V)
        Pe = np.real(Vi.conj().T @ Vi)
        Pe = 0.5 * (Pe + Pe.T)
        scale = float(np.max(np.real(scipy.linalg.eigvals(P_H, Pe))))   # P >= P_H
        candidates.append(scale * Pe)
    best = None
    for Pc in candidates:
        Pc = 0.5 * (Pc + Pc.T)
        R = np.linalg.cholesky(Pc).T            # P = R^T R
        Ri = np.linalg.inv(R)
        norms = [float(np.linalg.norm(R @ Fl @ Ri, 2)) for Fl in loops]
        if best is None or max(norms) < best[0]:
            best = (max(norms), norms[0], Pc, R)
    assert best is not None
    a, a_model, P, R = best
    model = design.model
    n = model.n
    qs = design.q_star(r, dtil)
    Minv = np.linalg.inv(model.mass_matrix(qs))
    G = np.asarray(design.numeric(design.G_sym).xreplace(dict(zip(design.symbols.q, qs))), dtype=np.float64)
    hs = h / n_sub
    E_m = np.vstack([np.zeros((n, G.shape[1])), Minv @ G])
    b_m = _integrated_gain(R, Fs, A, E_m, hs, n_sub)
    actuated = np.abs(G).sum(axis=1) > 0
    b_u = np.zeros(n)
    for j in range(n):
        if not actuated[j]:
            ej = np.zeros((2 * n, 1))
            ej[n:, 0] = Minv[:, j]
            b_u[j] = _integrated_gain(R, Fs, A, ej, hs, n_sub)
    Gv = sum(np.linalg.matrix_power(Fs, n_sub - 1 - j) @ Gam for j in range(n_sub))
    b_v = float(np.linalg.norm(R @ Gv, 2))
    ny = model.ny
    r0 = np.zeros(ny) if r is None else np.asarray(r, dtype=np.float64).reshape(ny)
    step = 1e-6 * max(1.0, float(np.max(np.abs(r0))))
    dxs = np.zeros((2 * n, ny))
    for j in range(ny):
        rp, rm = r0.copy(), r0.copy()
        rp[j] += step
        rm[j] -= step
        dxs[:n, j] = (design.q_star(rp, dtil) - design.q_star(rm, dtil)) / (2 * step)
    b_D = float(np.linalg.norm(R @ dxs, 2))
    # output sensitivity at the target: C = dy/dq
    C = np.zeros((ny, 2 * n))
    for i in range(n):
        dq = np.zeros(n)
        dq[i] = 1e-7 * max(1.0, abs(float(qs[i])))
        C[:, i] = (model.output(qs + dq) - model.output(qs - dq)) / (2 * dq[i])
    kappa = np.sqrt(np.einsum("ji,ji->j", C, np.linalg.solve(P, C.T).T))
    return SampledTube(P=P, P_H=P_H, a=a, a_model=a_model, b_matched=b_m, b_unmatched=b_u, b_input=b_v,
                       b_target=b_D, kappa_y=kappa, h=float(h), n_sub=int(n_sub), k_a=float(k_a))


@dataclass(frozen=True, kw_only=True)
class TubeBounds:
    """What the sampled tube must hold for: bounds on the unknown inputs of the true plant (decision F3).

    Attributes
    ----------
    force : tuple of float, length n
        ``|f_j(t)| <= force[j]``: a bound on an unknown generalized force on coordinate ``j`` of the
        true plant [N or N m], any measurable signal; matched (actuated coordinates) and unmatched
        alike. It must cover everything the prediction model leaves out along the true trajectory:
        external forces, an unmodelled spring force (the two-mass ``2 k11 x1^3``), the force of a
        damper mismatch (``Delta b (dq1 - dq2)``), the error of a disturbance estimate.
    measurement : tuple of float, length 2n
        ``|x_meas,k - x_k| <= measurement[k]``: a bound on the measurement error of each state
        component (the plan starts at the measured state, the plant at the true one).
    prediction : tuple of float, length 2n
        A bound on the plan's own one-step error per state component: the transcription's
        integrator (generalized-alpha) against the exact sampled model over one period, which
        enters every period like a state disturbance (F3.2). It is not zero at a coarse step
        (two-mass, h = 0.25 s).
    """

    force: tuple[float, ...]
    measurement: tuple[float, ...] = ()
    prediction: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("force", "measurement", "prediction"):
            try:
                v = tuple(float(a) for a in np.atleast_1d(np.asarray(getattr(self, name), dtype=np.float64)))
            except (TypeError, ValueError):
                raise SettingsError(f"`TubeBounds.{name}` must be a sequence of numbers, got {getattr(self, name)!r}.") from None
            if not all(np.isfinite(a) and a >= 0.0 for a in v):
                raise SettingsError(f"`TubeBounds.{name}` must be finite and >= 0, got {v}.")
            object.__setattr__(self, name, v)
        if not self.force:
            raise SettingsError("`TubeBounds.force` needs one bound per generalized coordinate.")
        for name in ("measurement", "prediction"):
            v = getattr(self, name)
            if v and len(v) != 2 * len(self.force):
                raise SettingsError(f"`TubeBounds.{name}` has {len(v)} values; the state has 2 n = {2 * len(self.force)} "
                                    "(one per component of (q, dq)), or give none.")

    def measurement_vector(self, n: int) -> FloatArray:
        """The measurement bound as a state vector (zeros if none was given)."""
        return np.zeros(2 * n) if not self.measurement else np.asarray(self.measurement, dtype=np.float64)

    def prediction_vector(self, n: int) -> FloatArray:
        """The per-period prediction-error bound as a state vector (zeros if none was given)."""
        return np.zeros(2 * n) if not self.prediction else np.asarray(self.prediction, dtype=np.float64)


@dataclass(frozen=True)
class SampledTightening:
    """The sampled tube around the plan, per node of a window (docs/decisions.md F3).

    The plan is re-started at the measured state every tick and is driven by the policy the
    plant receives (the ancillary law ``k_a u_ida`` held over each period plus the MPC's part),
    so the true state minus the plan, ``e_i``, obeys the sampled loop ``e_{i+1} = F_p e_i + w_i``
    of the true plant ``p``, with ``w_i`` the response over one period to the unknown forces of
    :class:`TubeBounds`, and ``e_0`` the measurement error.

    Attributes
    ----------
    beta : ndarray, shape (N, ny)
        ``|y_j(x_true(t_i)) - y_j(x_plan_i)| <= beta[i, j] + sum_{l<i} G[i-1-l, j] . zeta_l``: the
        exact worst case of the linearized loop (eq. F3.2), the worst over the plants; the output
        limits of the plan are tightened by it.
    mismatch_cols : ndarray of int
        The velocity components ``k`` (state indices ``n..2n-1``) whose damping differs between a
        plant and the model: the plan's own motion forces the error through them (eq. F3.4).
    G : ndarray, shape (N, ny, len(mismatch_cols))
        ``G[d, j, c] = max_p int_0^h |C_j F_p^d e^(A_p s) (A_p - A_m)[:, k_c]| ds``: the output
        worst case ``d`` periods later per unit ``zeta = max |dq_k|`` of the plan over a period.
    b_mismatch : ndarray, shape (len(mismatch_cols),)
        The same for the norm width: ``max_p int_0^h ||R e^(A_p s) (A_p - A_m)[:, k_c]|| ds``.
    width : ndarray, shape (N,)
        The norm form ``sqrt(W(x_true(t_i) - x_plan_i)) <= width[i]``, ``W = e^T P e``: the rate
        ``width[i+1] = a width[i] + sum_j b_force[j] force[j]`` (eq. F3.3), ``width[0]`` the largest
        ``sqrt(W)`` of a measurement error inside its box.
    b_force : ndarray, shape (n,)
        Growth of ``sqrt(W)`` per period per unit force bound on each coordinate (worst plant).
    tube : SampledTube
        ``P``, the contraction ``a`` (worst plant) and the other constants of the norm form.
    """

    beta: FloatArray
    width: FloatArray
    b_force: FloatArray
    tube: SampledTube
    mismatch_cols: IntArray
    G: FloatArray
    b_mismatch: FloatArray

    def promise(self, dq_plan: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The full promise of a plan with velocities ``dq_plan`` (N, n): ``(beta_eff (N, ny), width_eff (N,))``.

        ``beta_eff[i] = beta[i] + sum_{l<i} G[i-1-l] zeta_l`` and ``width_eff[i+1] = a width_eff[i] +
        drive + b_mismatch . zeta_i``, ``zeta_l = max(|dq_l|, |dq_{l+1}|)`` on the mismatch columns
        (eq. F3.2-F3.4; allocates).
        """
        N = self.beta.shape[0]
        n = dq_plan.shape[1]
        beta = self.beta.copy()
        width = self.width.copy()
        if self.mismatch_cols.size:
            v = np.abs(dq_plan[:, self.mismatch_cols - n])
            zeta = np.maximum(v[:-1], v[1:])                  # (N-1, nc)
            for y in range(beta.shape[1]):   # beta[i] += sum_{l<i} G[i-1-l] zeta_l: a convolution
                for c in range(zeta.shape[1]):
                    beta[1:, y] += np.convolve(self.G[:N - 1, y, c], zeta[:, c])[:N - 1]
            for i in range(1, N):
                width[i] = self.tube.a * width[i - 1] + (self.width[i] - self.tube.a * self.width[i - 1]) \
                    + float(self.b_mismatch @ zeta[i - 1])
        return beta, width


def _box_norm(R: FloatArray, m: FloatArray) -> float:
    """``max ||R e||`` over the box ``|e_k| <= m_k`` (a vertex; exact by enumeration up to 2^12 vertices)."""
    idx = np.flatnonzero(m > 0.0)
    if idx.size == 0:
        return 0.0
    if idx.size > 12:
        return float(np.linalg.norm(R[:, idx] * m[idx], 2) * np.sqrt(idx.size))
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * idx.size)).reshape(idx.size, -1)
    return float(np.max(np.linalg.norm(R[:, idx] @ (signs * m[idx, None]), axis=0)))


def sampled_tightening(design: IdaPbcDesign, h: float, N: int, bounds: TubeBounds, *,
                       plants: Sequence[MechanicalModel] = (), k_a: float = 1.0, r: ArrayLike | None = None,
                       dtil: ArrayLike | None = None, allow_unstable: bool = False) -> SampledTightening:
    """The output tightening and norm width of the sampled tube around the plan (docs/decisions.md F3).

    For each plant ``p`` (the design's model and ``plants``), with ``F_p`` its sampled loop under
    ``k_a u_ida`` held over ``h`` and ``A_p`` its open loop, linearized at the target of ``r, dtil``,
    and ``C`` the output Jacobian there (eq. F3.2)::

        beta_i = max_p [ sum_k |(C F_p^i)_k| m_k
                         + sum_{j<i} ( sum_c force_c int_0^h |C F_p^(i-1-j) e^(A_p s) E_c| ds
                                       + sum_k |(C F_p^(i-1-j))_k| d_k ) ]

    with ``E_c = (0, M^-1 e_c)`` the channel of a force on coordinate ``c``, ``m`` the measurement
    bound and ``d`` the plan's one-step prediction error bound: the exact worst case of the linear
    loop over every force signal inside the bounds.

    Parameters
    ----------
    design : IdaPbcDesign
    h : float
        Sampling period [s].
    N : int
        Nodes of the window (>= 2).
    bounds : TubeBounds
    plants : sequence of MechanicalModel
        The true plants the tube must hold for (e.g. the ends of a damping range); the design's
        model is always included.
    k_a : float
        Gain of the ancillary law in the applied input (eq. 52).
    r, dtil : array_like, optional
        Reference and estimate of the target the loop is linearized at.
    """
    if not isinstance(bounds, TubeBounds):
        raise SettingsError(f"`bounds` must be a TubeBounds, got {type(bounds).__name__}.")
    model = design.model
    n, ny = model.n, model.ny
    if len(bounds.force) != n:
        raise SettingsError(f"`TubeBounds.force` has {len(bounds.force)} values; the model has n = {n} coordinates.")
    if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 2:
        raise SettingsError(f"`N` must be an integer >= 2, got {N!r}.")
    tube = sampled_tube(design, h, plants=plants, k_a=k_a, r=r, dtil=dtil, allow_unstable=allow_unstable)
    R = np.linalg.cholesky(tube.P).T
    eps = np.asarray(bounds.force, dtype=np.float64)
    meas = bounds.measurement_vector(n)
    pred = bounds.prediction_vector(n)
    qs = design.q_star(r, dtil)
    C = np.zeros((ny, 2 * n))
    for i in range(n):
        dq = np.zeros(n)
        dq[i] = 1e-7 * max(1.0, abs(float(qs[i])))
        C[:, i] = (model.output(qs + dq) - model.output(qs - dq)) / (2 * dq[i])
    edges = np.linspace(0.0, float(h), 5)
    s_nodes = np.array([0.5 * (b - a) * x + 0.5 * (a + b) for a, b in zip(edges[:-1], edges[1:]) for x in _GL_X])
    s_wts = np.array([0.5 * (b - a) * w for a, b in zip(edges[:-1], edges[1:]) for w in _GL_W])
    beta = np.zeros((N, ny))
    b_force = np.zeros(n)
    # the plants may differ from the model in damping only (the A_ol velocity block, eq. F3.4)
    _, A_m, B_m, _ = linearize_closed_loop(design, None, r=r, dtil=dtil, k_a=k_a)
    dA = []
    for pl in plants:
        _, A_p, B_p, _ = linearize_closed_loop(design, pl, r=r, dtil=dtil, k_a=k_a)
        tol = 1e-9 * max(1.0, float(np.max(np.abs(A_m))))
        if np.max(np.abs(A_p[:, :n] - A_m[:, :n])) > tol or np.max(np.abs(B_p - B_m)) > 1e-9 * max(1.0, float(np.max(np.abs(B_m)))):
            raise SettingsError(f"`plants`: plant {getattr(pl, 'name', pl)!r} differs from the model in more than its "
                                "damping (stiffness, gravity or inertia at the target); the sampled tube takes a "
                                "damping range as plants and every other difference as a bound on a force (TubeBounds.force).")
        dA.append(A_p - A_m)
    cols = np.array(sorted({int(k) for d_ in dA for k in np.flatnonzero(np.max(np.abs(d_), axis=0) > 0.0)}), dtype=np.int64)
    G = np.zeros((N, ny, cols.size))
    b_mis = np.zeros(cols.size)
    pls: list[MechanicalModel | None] = [None, *plants]
    for pl_, d_ in zip(pls, [np.zeros_like(A_m), *dA]):
        F, _, _, A, _ = sampled_loop(design, pl_, h, 1, k_a=k_a, r=r, dtil=dtil)
        Minv = np.linalg.inv((model if pl_ is None else pl_).mass_matrix(qs))
        E = np.vstack([np.zeros((n, n)), Minv])                       # force on each coordinate
        resp = np.stack([scipy.linalg.expm(A * s) @ E for s in s_nodes])   # (S, 2n, n)
        for c in range(n):
            if eps[c] > 0.0:
                b_force[c] = max(b_force[c], float(np.sum(s_wts * np.linalg.norm(R @ resp[:, :, c].T, axis=0))))
        # g[j] = eps . int |C F^j e^(A s) E| ds  (ny,), and the measurement term |C F^i| m
        b = np.zeros((N, ny))
        Fj = np.eye(2 * n)
        g = np.zeros((N, ny))
        for j in range(N):
            b[j] = np.abs(C @ Fj) @ meas
            CF = np.einsum("yk,skc->syc", C @ Fj, resp)               # (S, ny, n)
            g[j] = np.einsum("s,syc,c->y", s_wts, np.abs(CF), eps) + np.abs(C @ Fj) @ pred
            Fj = F @ Fj
        cum = np.concatenate([np.zeros((1, ny)), np.cumsum(g[:-1], axis=0)])   # beta_i uses g_0..g_{i-1}
        beta = np.maximum(beta, b + cum)
        if cols.size and pl_ is not None:
            rm = np.stack([scipy.linalg.expm(A * s) @ d_[:, cols] for s in s_nodes])   # (S, 2n, nc)
            b_mis = np.maximum(b_mis, np.einsum("s,sc->c", s_wts, np.linalg.norm(np.einsum("ak,skc->sac", R, rm), axis=1)))
            Fj = np.eye(2 * n)
            for j in range(N):
                G[j] = np.maximum(G[j], np.einsum("s,syc->yc", s_wts, np.abs(np.einsum("yk,skc->syc", C @ Fj, rm))))
                Fj = F @ Fj
    width = np.zeros(N)
    width[0] = _box_norm(R, meas)
    drive = float(b_force @ eps) + _box_norm(R, pred)
    for i in range(1, N):
        width[i] = tube.a * width[i - 1] + drive
    return SampledTightening(beta=beta, width=width, b_force=b_force, tube=tube, mismatch_cols=cols, G=G,
                             b_mismatch=b_mis)
