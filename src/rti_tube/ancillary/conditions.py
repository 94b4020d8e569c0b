"""Which sufficient conditions of the theory hold for a tuning (Sect. 4, paper-errata 3-5).

:func:`check_conditions` evaluates, for an :class:`IdaPbcDesign` and a (possibly perturbed)
plant damping:

* ``M_d_pd`` -- ``M_d = M_d^T > 0``;
* ``matching`` -- the closed loop equals eq. (19): ``grad V - M_d M^-1 grad V_d - G u_es = 0``
  at random points (its ``G_perp`` part is the matching PDE (22));
* ``strict_minimizer`` -- ``grad V'_d(q*) = 0`` and the Hessian's eigenvalues are > 0 (E2:
  eigenvalues, not the determinant);
* ``sym_D_d_pd`` -- ``sym(D_d) > 0``, ``D_d = G k_v G^T + D M^-1 M_d`` (E4: only the symmetric
  part matters; it is what Proposition 1 needs at the tube boundary, paper-errata 4.2);
* ``kv_ge_alpha_c`` -- the paper's ``k_v >= alpha c`` (eq. 24);
* ``inside_tube`` -- the corrected inside-tube condition without ``u0``,
  ``sym(G (k_v - alpha c) G^T + D M^-1 M_d) >= 0`` (E5), with the margin ``kappa_min``;
* ``eq37a``, ``eq37b`` -- the printed conditions (37) (E6: not valid bounds; reported only);
* ``young`` -- the rigorous replacement of (37) for Proposition 2 (paper-errata 5.3),
  ``[[sym(D_d), -I/2], [-I/2, Gamma - I/4]] >= 0``.

:func:`linearize_closed_loop` and :func:`zoh_spectral_radius` give the closed-loop
eigenvalues and the sampled-data (zero-order hold) spectral radius (the checked mathematics (docs/paper-errata.md) E18, 9.6).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import scipy.linalg
import sympy as sp

from .._typing import ArrayLike, FloatArray
from .._validate import as_matrix, as_vector, nonnegative, positive
from ..codegen import Kernel
from ..models.base import MechanicalModel
from ..models.symbolic import SymbolicModel
from ..point import PointSymbols
from .tube import TubeSettings

__all__ = ["Condition", "ConditionsReport", "IdaPbcInterface", "check_conditions", "linearize_closed_loop", "zoh_spectral_radius",
           "closed_loop_damping"]


class _LawKernels(Protocol):
    @property
    def u_ida(self) -> Kernel: ...


class IdaPbcInterface(Protocol):
    """An IDA-PBC design as the checks read it: what :class:`~rti_tube.ancillary.ida_pbc.IdaPbcDesign` provides.

    The checks take the design class's interface, not the class: the design validates itself with
    :func:`check_conditions` when it is built (``validate=True``), so :mod:`~rti_tube.ancillary.ida_pbc`
    imports this module, and this module does not import it. The symbolic members are SymPy matrices
    and expressions.
    """

    @property
    def model(self) -> SymbolicModel: ...
    @property
    def symbols(self) -> PointSymbols: ...
    @property
    def tube(self) -> TubeSettings: ...
    @property
    def theta(self) -> FloatArray: ...
    @property
    def kernels(self) -> _LawKernels: ...
    @property
    def M_d_sym(self) -> Any: ...
    @property
    def V_d_prime_sym(self) -> Any: ...
    @property
    def G_sym(self) -> Any: ...
    @property
    def u_es_sym(self) -> Any: ...
    @property
    def grad_V_sym(self) -> Any: ...
    @property
    def grad_V_d_sym(self) -> Any: ...

    def numeric(self, expr: sp.Expr | sp.Matrix, theta: FloatArray | None = None) -> sp.Expr | sp.Matrix: ...
    def M_d_matrix(self, q: ArrayLike | None = None) -> FloatArray: ...
    def k_v_matrix(self) -> FloatArray: ...
    def q_star(self, r: ArrayLike | None = None, dtil: ArrayLike | None = None) -> FloatArray: ...
    def point(self, x: ArrayLike, *, r: ArrayLike | None = None, dtil: ArrayLike | None = None) -> FloatArray: ...


@dataclass(frozen=True)
class Condition:
    """One condition: whether it holds, and the numbers behind the verdict.

    ``value`` is the condition's main number (e.g. the eigenvalues tested); ``data`` holds every
    number of the verdict by name (e.g. ``data["grad_V_d_at_q_star"]`` of ``strict_minimizer``).
    """

    name: str
    reference: str
    holds: bool
    value: FloatArray
    detail: str
    data: dict[str, FloatArray] = field(default_factory=dict)


@dataclass(frozen=True)
class ConditionsReport:
    """All conditions checked for one tuning."""

    conditions: tuple[Condition, ...]

    def __getitem__(self, name: str) -> Condition:
        for c in self.conditions:
            if c.name == name:
                return c
        raise KeyError(f"no condition {name!r}; have {[c.name for c in self.conditions]}.")

    def __contains__(self, name: str) -> bool:
        return any(c.name == name for c in self.conditions)

    @property
    def failed(self) -> tuple[str, ...]:
        """Names of the conditions that do not hold."""
        return tuple(c.name for c in self.conditions if not c.holds)

    def __str__(self) -> str:
        w = max(len(c.name) for c in self.conditions)
        lines = [f"{'condition':<{w}}  holds  {'reference':<24} detail"]
        for c in self.conditions:
            lines.append(f"{c.name:<{w}}  {'yes' if c.holds else 'NO ':<5}  {c.reference:<24} {c.detail}")
        return "\n".join(lines)


def _sym(X: FloatArray) -> FloatArray:
    return 0.5 * (X + X.T)


def closed_loop_damping(design: IdaPbcInterface, plant: MechanicalModel | None = None,
                        q: ArrayLike | None = None) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(D_d, G k_v G^T, D M^-1 M_d, G)`` at ``q`` (default 0) with the plant's damping ``D``."""
    model = design.model
    n = model.n
    qv = np.zeros(n) if q is None else as_vector(q, "q", n)
    pl = model if plant is None else plant
    # D from the damping kernel: D dq is linear in dq, so its columns are D e_j.
    D = np.zeros((n, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = 1.0
        z = model.layout.pack(q=qv, dq=e)
        D[:, j] = pl.kernels.damping_force.value(z, pl.theta)
    M = model.mass_matrix(qv)
    Md = design.M_d_matrix(qv)
    G = np.array(design.numeric(design.G_sym).xreplace(dict(zip(design.symbols.q, map(sp.Float, qv)))),
                 dtype=np.float64)
    kv = design.k_v_matrix()
    GkG = G @ kv @ G.T
    DMM = D @ np.linalg.solve(M, Md)
    return GkG + DMM, GkG, DMM, G


def _min_eig(X: FloatArray) -> float:
    return float(np.min(np.linalg.eigvalsh(_sym(X))))


def _kappa_min(GG: FloatArray, DMM: FloatArray) -> float:
    """Smallest scalar ``kappa`` with ``sym(kappa G G^T + D M^-1 M_d) >= 0`` (bisection).

    Eigenvalues down to ``-tol`` count as zero, ``tol = 1e-12`` times the largest magnitude in
    the matrices: the semi-definite case (e.g. ``kappa_min = b/16`` of a chain with one damper) has
    an eigenvalue that round-off puts at ``-1e-33`` for every ``kappa``, which a strict ``< 0``
    takes for infeasibility. ``inf``: no ``kappa`` makes the matrix semi-definite.
    """
    scale = max(float(np.max(np.abs(GG))), float(np.max(np.abs(DMM))), 1e-300)
    tol = 1e-12 * scale

    def neg(kappa: float) -> bool:
        return _min_eig(kappa * GG + DMM) < -tol * max(1.0, kappa)

    if not neg(0.0):
        return 0.0
    lo, hi = 0.0, 1.0
    while neg(hi):
        hi *= 2.0
        if hi > 1e12:
            return float("inf")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if neg(mid):
            lo = mid
        else:
            hi = mid
    return hi


def check_conditions(design: IdaPbcInterface, *, plant: MechanicalModel | None = None, alpha: float = 0.0,
                     c: float = 0.0, r: ArrayLike | None = None, dtil: ArrayLike | None = None,
                     Gamma: ArrayLike | None = None, mu: float | None = None, n_samples: int = 20,
                     seed: int = 0, atol: float = 1e-9) -> ConditionsReport:
    """Evaluate the sufficient conditions of Sect. 4 for one tuning.

    Parameters
    ----------
    design : IdaPbcDesign
    plant : MechanicalModel, optional
        Model whose damping enters ``D_d`` (the plant's, e.g. ``b = 9``); default the design's.
    alpha, c : float
        Tube rate and width at which the tube conditions are evaluated.
    r, dtil : array_like, optional
        Reference and disturbance estimate defining ``q*``.
    Gamma : array_like, shape (n, n), optional
        Observer gain; enables ``eq37a``, ``eq37b`` and ``young`` (Proposition 2).
    mu : float, optional
        Bound of Assumption 2 used in (37) (default: the design's tube bound).
    n_samples : int
        Random points for the matching check.
    atol : float
        Tolerance of the matching and gradient checks.
    """
    model = design.model
    n, m = model.n, model.m
    a = nonnegative(alpha, "alpha")
    cc = nonnegative(c, "c")
    conds: list[Condition] = []

    Md = design.M_d_matrix()
    ev = np.linalg.eigvalsh(_sym(Md))
    conds.append(Condition("M_d_pd", "Sect. 4.1", bool(np.all(ev > 0) and np.allclose(Md, Md.T)), ev,
                           f"eig M_d = {np.array2string(ev, precision=6)}"))

    # Matching: grad V - M_d M^-1 grad V_d - G u_es (uses the design's u_es, derived or printed).
    S = design.symbols
    M = model.M_sym
    resid = design.grad_V_sym - design.M_d_sym * M.inv() * design.grad_V_d_sym - design.G_sym * design.u_es_sym
    args = [*S.q, *S.r, *S.dtil]
    f = sp.lambdify(args, design.numeric(resid), modules="numpy")
    rng = np.random.default_rng(seed)
    worst = 0.0
    G_perp_worst = 0.0
    Gnum = np.array(design.numeric(design.G_sym), dtype=np.float64) if not design.G_sym.free_symbols & set(S.q) else None
    for _ in range(int(n_samples)):
        pt = rng.uniform(-1.0, 1.0, size=len(args))
        pt[n + model.ny:] *= 0.1  # modest disturbance estimates keep q* assignable
        v = np.asarray(f(*pt), dtype=np.float64).reshape(n)
        worst = max(worst, float(np.max(np.abs(v))))
        if Gnum is not None:
            Gp = scipy.linalg.null_space(Gnum.T).T
            G_perp_worst = max(G_perp_worst, float(np.max(np.abs(Gp @ v))))
    conds.append(Condition("matching", "eq. (19), (22)", worst <= atol, np.array([worst, G_perp_worst]),
                           f"max |grad V - M_d M^-1 grad V_d - G u_es| = {worst:.3e} (G_perp part {G_perp_worst:.3e})",
                           {"residual": np.array([worst]), "residual_G_perp": np.array([G_perp_worst])}))

    # Strict minimizer of V'_d at q*.
    qs = design.q_star(r, dtil)
    Vp = design.numeric(design.V_d_prime_sym)
    subs = dict(zip(S.r, map(sp.Float, np.zeros(model.ny) if r is None else as_vector(r, "r", model.ny))))
    subs.update(zip(S.dtil, map(sp.Float, np.zeros(n) if dtil is None else as_vector(dtil, "dtil", n))))
    Vp = Vp.xreplace(subs)
    at = dict(zip(S.q, map(sp.Float, qs)))
    grad = np.array([float(sp.diff(Vp, qi).xreplace(at)) for qi in S.q])
    hess = np.array([[float(sp.diff(Vp, qi, qj).xreplace(at)) for qj in S.q] for qi in S.q])
    hev = np.linalg.eigvalsh(_sym(hess))
    ok = bool(np.max(np.abs(grad)) <= 1e-7 * max(1.0, float(np.max(np.abs(hess)))) and np.all(hev > 0))
    conds.append(Condition("strict_minimizer", "Sect. 4.1: eigenvalues, not det (E2)", ok, hev,
                           f"|grad V'_d(q*)| = {np.max(np.abs(grad)):.2e}, eig Hess = {np.array2string(hev, precision=6)}",
                           {"q_star": np.asarray(qs, dtype=np.float64), "grad_V_d_at_q_star": grad,
                            "hessian_V_d_at_q_star": hess, "hessian_eigenvalues": hev}))

    Dd, GkG, DMM, G = closed_loop_damping(design, plant, qs)
    evD = np.linalg.eigvalsh(_sym(Dd))
    conds.append(Condition("sym_D_d_pd", "Prop. 1: symmetric part (E4)", bool(np.all(evD > 0)), evD,
                           f"eig sym(D_d) = {np.array2string(evD, precision=6)}, det D_d = {np.linalg.det(Dd):.6g}",
                           {"D_d": Dd, "eigenvalues": evD}))

    kv = design.k_v_matrix()
    margin = float(np.min(np.linalg.eigvalsh(_sym(kv))) - a * cc)
    conds.append(Condition("kv_ge_alpha_c", "eq. (24), (28)", margin >= 0.0, np.array([margin]),
                           f"min eig k_v - alpha c = {margin:.6g}"))

    GG = G @ G.T
    kappa = _kappa_min(GG, DMM)
    inside = _min_eig(G @ (kv - a * cc * np.eye(m)) @ G.T + DMM)
    conds.append(Condition("inside_tube", "Prop. 1 proof, corrected (E5)", inside >= -1e-12, np.array([inside, kappa]),
                           f"min eig sym(G(k_v - alpha c)G^T + D M^-1 M_d) = {inside:.6g}; kappa_min = {kappa:.6g}",
                           {"min_eigenvalue": np.array([inside]), "kappa_min": np.array([kappa])}))

    if Gamma is not None:
        Gm = as_matrix(Gamma, "Gamma", (n, n))
        muv = design.tube.bound if mu is None else positive(mu, "mu")
        gam = float(np.min(np.linalg.eigvalsh(_sym(Gm))))
        T0 = np.eye(n) + muv * Md
        e37a = np.linalg.eigvalsh(_sym(gam * Dd - 0.25 * T0 @ T0))
        e37b = np.linalg.eigvalsh(_sym(gam * DMM - 0.25 * T0 @ T0))
        conds.append(Condition("eq37a", "eq. (37) as printed, not a bound (E6)", bool(np.all(e37a > 0)), e37a,
                               f"eig = {np.array2string(e37a, precision=4)} (printed condition, not a valid bound)"))
        conds.append(Condition("eq37b", "eq. (37) as printed, not a bound (E6)", bool(np.all(e37b > 0)), e37b,
                               f"eig = {np.array2string(e37b, precision=4)} (printed condition, not a valid bound)"))
        block = np.block([[_sym(Dd), -0.5 * np.eye(n)], [-0.5 * np.eye(n), _sym(Gm) - 0.25 * np.eye(n)]])
        eb = np.linalg.eigvalsh(block)
        conds.append(Condition("young", "Prop. 2, by Young's inequality (E6)", bool(np.all(eb >= 0)), eb,
                               f"min eig [[sym D_d, -I/2], [-I/2, Gamma - I/4]] = {eb.min():.4g}"))
    return ConditionsReport(tuple(conds))


def linearize_closed_loop(design: IdaPbcInterface, plant: MechanicalModel | None = None, *, x: ArrayLike | None = None,
                          r: ArrayLike | None = None, dtil: ArrayLike | None = None, k_a: float = 1.0,
                          delta: ArrayLike | None = None) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Linearize the plant in closed loop with ``u = k_a u_ida(x)`` (no tube action) at ``x``.

    Uses the exact Jacobians of the plant residual and of the smooth law (``alpha = c = 0``).

    Returns
    -------
    A_cl : ndarray, shape (2n, 2n)
        Continuous closed-loop matrix.
    A_ol, B : ndarray
        Open-loop ``x' = A_ol x + B u`` at ``x``.
    K : ndarray, shape (m, 2n)
        Gain of the law: ``du = K dx``.
    """
    model = design.model
    pl = model if plant is None else plant
    n, m = model.n, model.m
    lay = model.layout
    xs = np.concatenate([design.q_star(r, dtil), np.zeros(n)]) if x is None else model.check_state(x)
    z = design.point(xs, r=r, dtil=dtil)
    zl = z.copy()   # the law's point, before the plant's input and acceleration are written into z
    u = k_a * design.kernels.u_ida.value(z, design.theta)
    z[lay.u] = u
    z[lay.dtil] = 0.0 if delta is None else as_vector(delta, "delta", n)
    Minv = np.linalg.inv(pl.mass_matrix(xs[:n]))
    z[lay.ddq] = -Minv @ pl.kernels.res.value(z, pl.theta)
    J = pl.kernels.res.jacobian(z, pl.theta)
    A_ol = np.zeros((2 * n, 2 * n))
    A_ol[:n, n:] = np.eye(n)
    A_ol[n:, :n] = -Minv @ J[:, lay.q]
    A_ol[n:, n:] = -Minv @ J[:, lay.dq]
    B = np.zeros((2 * n, m))
    B[n:, :] = -Minv @ J[:, lay.u]
    Ju = design.kernels.u_ida.jacobian(zl, design.theta)
    K = k_a * np.hstack([Ju[:, lay.q], Ju[:, lay.dq]])
    return A_ol + B @ K, A_ol, B, K


def zoh_spectral_radius(A_ol: FloatArray, B: FloatArray, K: FloatArray, h: float) -> float:
    """Spectral radius of the sampled loop ``x+ = (Phi + Gamma_d K) x`` under a zero-order hold of period h."""
    hh = positive(h, "h", unit="s")
    nx, m = B.shape
    big = np.zeros((nx + m, nx + m))
    big[:nx, :nx] = A_ol
    big[:nx, nx:] = B
    E = scipy.linalg.expm(big * hh)
    Phi, Gd = E[:nx, :nx], E[:nx, nx:]
    return float(np.max(np.abs(np.linalg.eigvals(Phi + Gd @ K))))
