"""IDA-PBC ancillary law with the dynamic tube and the adaptive term (eq. 19-25, 32-36).

An :class:`IdaPbcDesign` is declared symbolically on top of a :class:`SymbolicModel`:
the closed-loop inertia ``M_d``, the closed-loop potential ``V_d`` (a solution of the
matching PDE (22)), the damping gain ``k_v``, the assignable equilibrium ``q*(r, dtil)``
as a function of the reference output ``r`` and the disturbance estimate ``dtil``, and
(for Proposition 2) the non-conservative forces ``Lambda(dtil)`` of eq. (32). The library
derives every law and generates numba kernels with exact Jacobians:

* ``u_es = G^+ (grad_q H - M_d M^-1 grad_q H_d)`` with ``J_2 = 0`` (eq. 20);
* ``u_di = -k_v s``, ``s = G^T M_d^-1 p`` (eq. 20; the collocated passive output);
* ``u_adpt = G^+ (dtil - M_d M^-1 Lambda)`` (eq. 35);
* ``u0 = -alpha c s`` and the switch ``sigma(H_d - c)`` (eq. 24, 25, 34, 36);
* ``u_ida = u_es + u_adpt + u_di + sigma u0``;
* the tube rate ``c' = drive - alpha c s^T s`` (eq. 25 or 36);
* the closed-loop energy ``H_d = 1/2 p^T M_d^-1 p + V'_d`` with, by default, the
  normalised potential ``V'_d(q) = V_d(q) - V_d(q*) + Lambda^T (q - q*)`` (the checked mathematics (docs/paper-errata.md) E13:
  ``V'_d(q*) = 0`` so that the tube ``{H_d < c}``, ``c > 0`` is a neighbourhood of ``q*``).

Seed-math E4: the closed-loop damping ``D_d = G k_v G^T + D M^-1 M_d`` is not symmetric;
only ``sym(D_d)`` matters, see :mod:`rti_tube.ancillary.conditions`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import sympy as sp

from .._typing import ArrayLike, FloatArray
from .._validate import as_vector
from ..codegen import Kernel, KernelSpec, compile_kernels
from ..errors import ModelError, SettingsError
from ..models.symbolic import SymbolicModel
from ..parameters import ParameterSet
from .tube import TubeSettings, exact_norm, exact_switch, smooth_norm, smooth_switch

__all__ = ["IdaPbcDesign", "DesignKernels"]


@dataclass(frozen=True)
class DesignKernels:
    """Kernels of an IDA-PBC design, in the node-point layout of its model.

    ``u_ida`` (m, Jacobian): smooth law for the optimizer. ``u_ida_exact`` (m): exact
    switch, for simulation. ``H_d`` (1, Jacobian). ``s`` (m, Jacobian). ``tube_rate`` (1,
    Jacobian): smooth ``c'``. ``tube_rate_exact`` (1). ``tube_terms`` (3):
    ``(drive_exact, drive_smooth, s^T s)``. ``terms`` (4m + 2): ``(u_es, u_di, u_adpt, u0,
    sigma_exact, sigma_smooth)`` with ``u0 = -alpha c s`` before the switch. ``q_star`` (n).
    ``H_d_rate`` (1): ``dH_d/dt`` from ``(q, dq, ddq)``.
    """

    u_ida: Kernel
    u_ida_exact: Kernel
    H_d: Kernel
    s: Kernel
    tube_rate: Kernel
    tube_rate_exact: Kernel
    tube_terms: Kernel
    terms: Kernel
    q_star: Kernel
    H_d_rate: Kernel


class IdaPbcDesign:
    """An IDA-PBC ancillary design with its dynamic tube (Sect. 4).

    Parameters
    ----------
    model : SymbolicModel
        The nominal model the law is designed for.
    M_d : sympy Matrix, shape (n, n)
        Closed-loop inertia (symmetric positive definite). Constant or ``M_d(q)``.
    V_d : sympy expression
        Closed-loop potential; may use the placeholders ``q_star_symbols``.
    k_v : sympy Matrix or expression, shape (m, m)
        Damping-injection gain (eq. 20), symmetric positive definite.
    q_star : sequence of n sympy expressions
        The equilibrium ``q*`` as a function of the reference ``r`` (model symbols ``r1..``)
        and the disturbance estimate ``dtil1..`` (eq. 32, the checked mathematics (docs/paper-errata.md) A13).
    q_star_symbols : sequence of n sympy Symbols, optional
        Placeholders for ``q*`` used inside ``V_d``; replaced by ``q_star``.
    Lambda : sequence of n sympy expressions, optional
        Non-conservative forces of eq. (32), functions of ``dtil`` and parameters only
        (constant in ``q``); default zero.
    params : mapping str -> float
        The design's own parameters (tuning), by name.
    derived : mapping str -> sympy expression, optional
        Design parameters derived from others (e.g. ``m2 = m1 I2/I1 + psi``).
    tube : TubeSettings
    normalize : bool
        Use the normalised ``V'_d`` (default, the checked mathematics (docs/paper-errata.md) E13). ``False`` keeps the paper's
        ``V_d`` (plus ``Lambda^T (q - q*)``), whose value at ``q*`` need not be zero.
    u_es : sequence of m sympy expressions, optional
        Override of the energy-shaping law (to run a *printed* law that was not derived from
        eq. 20). The matching residual then reports whether it achieves eq. (19).
    name : str
    validate : bool
        Check at construction that the design is an IDA-PBC design at all: ``M_d`` and ``k_v``
        positive definite, the matching equations (19)/(22) hold (residual at random points below
        ``1e-9``) and ``q*`` is a strict minimizer of ``V'_d`` (zero gradient, positive definite
        Hessian; at ``r = 0``, ``dtil = 0``). A failure raises :class:`ModelError` naming the
        condition. ``False`` builds a design known to violate them (the paper's printed readings,
        E1 and E10, which :func:`~rti_tube.ancillary.conditions.check_conditions` then reports).
    """

    def __init__(self, model: SymbolicModel, *, M_d: object, V_d: object, k_v: object,
                 q_star: Sequence[object], params: Mapping[str, float], tube: TubeSettings,
                 derived: Mapping[str, object] | None = None,
                 q_star_symbols: Sequence[sp.Symbol] = (), Lambda: Sequence[object] | None = None,
                 normalize: bool = True, u_es: Sequence[object] | None = None, name: str = "design",
                 validate: bool = True) -> None:
        if not isinstance(model, SymbolicModel):
            raise ModelError("IdaPbcDesign needs a SymbolicModel (its M, V, D, A are used symbolically).")
        if not isinstance(tube, TubeSettings):
            raise ModelError("`tube` must be a TubeSettings.")
        self.model = model
        self.tube = tube
        self.normalize = bool(normalize)
        self.name = name
        n, m = model.n, model.m
        S = model.symbols
        reserved = {"tube_bound", "tube_eta", "tube_tau"}
        if (set(params) | set(derived or {})) & reserved:
            raise ModelError(f"design parameter names {sorted(reserved)} are reserved.")
        base = {**params, "tube_bound": tube.bound, "tube_eta": tube.eta, "tube_tau": tube.tau}
        self.parameters = ParameterSet(base, derived, upstream=model.parameters)
        psyms = self.parameters.symbols
        bound, eta, tau = psyms["tube_bound"], psyms["tube_eta"], psyms["tube_tau"]
        if len(q_star_symbols) not in (0, n):
            raise ModelError(f"`q_star_symbols` must have {n} symbols, got {len(q_star_symbols)}.")
        by_name: dict[str, sp.Symbol] = {s.name: s for s in S.flat()}
        by_name.update(psyms)
        # the model's own coordinate symbols (e.g. x1, x2) stand for the canonical q1..qn
        own = {s: S.q[i] for i, s in enumerate(getattr(model, "coordinates", ()))}
        qs_ph = {s.name: sp.Symbol(f"_qstar_{i}", real=True) for i, s in enumerate(q_star_symbols)}

        def canon(e: object, what: str, allow_qstar: bool = False) -> sp.Expr:
            expr = sp.sympify(e)
            rep: dict[sp.Symbol, sp.Symbol] = {}
            for s in expr.free_symbols:
                if allow_qstar and s.name in qs_ph:
                    rep[s] = qs_ph[s.name]
                elif s in own:
                    rep[s] = own[s]
                elif s.name in by_name:
                    rep[s] = by_name[s.name]
                else:
                    raise ModelError(f"`{what}` uses symbol {s.name!r}, which is not one of the model's coordinates "
                                     f"({', '.join(x.name for x in own) or '-'}), a node symbol "
                                     f"({', '.join(x.name for x in S.flat())}; the reference is `model.symbols.r`), "
                                     "a model parameter or a design parameter.")
            return expr.xreplace(rep)

        Md = sp.Matrix(M_d).applyfunc(lambda e: canon(e, "M_d"))
        if Md.shape != (n, n):
            raise ModelError(f"`M_d` must have shape {(n, n)}, got {Md.shape}.")
        kv = sp.Matrix([[k_v]]) if not isinstance(k_v, (sp.MatrixBase, list, tuple)) else sp.Matrix(k_v)
        kv = kv.applyfunc(lambda e: canon(e, "k_v"))
        if kv.shape != (m, m):
            raise ModelError(f"`k_v` must have shape {(m, m)}, got {kv.shape}.")
        if len(q_star) != n:
            raise ModelError(f"`q_star` must have {n} expressions, got {len(q_star)}.")
        qstar = sp.Matrix([canon(e, "q_star") for e in q_star])
        for e in qstar:
            if e.free_symbols & set(S.q) or e.free_symbols & set(S.dq):
                raise ModelError("`q_star` may depend on the reference r, the estimate dtil and parameters only.")
        Lam = sp.zeros(n, 1) if Lambda is None else sp.Matrix([canon(e, "Lambda") for e in Lambda])
        if Lam.shape != (n, 1):
            raise ModelError(f"`Lambda` must have {n} entries.")
        if any(e.free_symbols & (set(S.q) | set(S.dq)) for e in Lam):
            raise ModelError("`Lambda` must not depend on q or dq (needed for the normalised V'_d).")
        Vd_raw = canon(V_d, "V_d", allow_qstar=True)
        Vd = Vd_raw.xreplace({qs_ph[s.name]: qstar[i] for i, s in enumerate(q_star_symbols)})

        q, dq = sp.Matrix(S.q), sp.Matrix(S.dq)
        M, A, V = model.M_sym, model.A_sym, model.V_sym
        Minv = M.inv()
        p = M * dq
        Mdinv = Md.inv()
        G = A
        Gpinv = (G.T * G).inv() * G.T
        w = Mdinv * p  # grad_p H_d
        s = (G.T * w).applyfunc(sp.expand)  # collocated passive output (the checked mathematics (docs/paper-errata.md) notation)
        star = dict(zip(S.q, qstar))
        if self.normalize:
            Vd_prime = Vd - Vd.xreplace(star) + (Lam.T * (q - qstar))[0, 0]
        else:
            Vd_prime = Vd + (Lam.T * (q - qstar))[0, 0]

        # grad_q of the Hamiltonians at fixed momentum p (eq. 20): use momentum symbols.
        P = sp.Matrix(sp.symbols(f"_p1:{n + 1}", real=True))
        H_p = (P.T * M.inv() * P)[0, 0] / 2 + V
        Hd_p = (P.T * Md.inv() * P)[0, 0] / 2 + Vd
        at_p = dict(zip(P, p))
        gradq_H = sp.Matrix([sp.diff(H_p, qi) for qi in S.q]).xreplace(at_p)
        gradq_Hd = sp.Matrix([sp.diff(Hd_p, qi) for qi in S.q]).xreplace(at_p)
        if u_es is None:
            ues = Gpinv * (gradq_H - Md * Minv * gradq_Hd)
        else:
            if len(u_es) != m:
                raise ModelError(f"`u_es` must have {m} expressions.")
            ues = sp.Matrix([canon(e, "u_es") for e in u_es])
        dtil = sp.Matrix(S.dtil)
        uadpt = Gpinv * (dtil - Md * Minv * Lam)
        udi = -kv * s
        alpha, c = S.alpha, S.c
        u0 = -alpha * c * s
        Hd = (p.T * Mdinv * p)[0, 0] / 2 + Vd_prime
        sig_exact = exact_switch(Hd, c)
        sig_smooth = smooth_switch(Hd, c, tau)
        u_ida_smooth = ues + uadpt + udi + sig_smooth * u0
        u_ida_exact = ues + uadpt + udi + sig_exact * u0
        w2 = (s.T * s)[0, 0]
        if tube.kind == "matched":
            drive_exact, drive_smooth = bound * exact_norm(s), bound * smooth_norm(s, eta)
        else:
            drive_exact = drive_smooth = bound**2 * (p.T * p)[0, 0]
        rate_smooth = drive_smooth - alpha * c * w2
        rate_exact = drive_exact - alpha * c * w2
        # dH_d/dt along a measured motion (q, dq, ddq): grad_q H_d'.dq + w.(dp/dt)
        ddq = sp.Matrix(S.ddq)
        pdot = M * ddq + sum((sp.diff(M, S.q[k]) * S.dq[k] for k in range(n)), sp.zeros(n, n)) * dq
        Hdp_prime = (P.T * Md.inv() * P)[0, 0] / 2 + Vd_prime
        gradq_Hd_prime = sp.Matrix([sp.diff(Hdp_prime, qi) for qi in S.q]).xreplace(at_p)
        Hd_rate = (gradq_Hd_prime.T * dq)[0, 0] + (w.T * pdot)[0, 0]

        # Symbolic pieces kept for checks (conditions, tests, docs).
        self.symbols = S
        self.M_d_sym, self.V_d_sym, self.V_d_prime_sym, self.k_v_sym = Md, Vd, Vd_prime, kv
        self.q_star_sym, self.Lambda_sym, self.G_sym, self.G_pinv_sym = qstar, Lam, G, Gpinv
        self.s_sym, self.u_es_sym, self.u_di_sym, self.u_adpt_sym, self.u0_sym = s, ues, udi, uadpt, u0
        self.H_d_sym = Hd
        self.u_es_overridden = u_es is not None
        self.grad_V_sym = sp.Matrix([sp.diff(V, qi) for qi in S.q])
        self.grad_V_d_sym = sp.Matrix([sp.diff(Vd, qi) for qi in S.q])

        self.param_symbols: tuple[sp.Symbol, ...] = self.parameters.symbol_list()
        specs = [
            KernelSpec("u_ida", tuple(u_ida_smooth), jacobian=True, wrt=S.decision()),
            KernelSpec("u_ida_exact", tuple(u_ida_exact), jacobian=False),
            KernelSpec("H_d", (Hd,), jacobian=True, wrt=S.decision()),
            KernelSpec("s", tuple(s), jacobian=True, wrt=S.decision()),
            KernelSpec("tube_rate", (rate_smooth,), jacobian=True, wrt=S.decision()),
            KernelSpec("tube_rate_exact", (rate_exact,), jacobian=False),
            KernelSpec("tube_terms", (drive_exact, drive_smooth, w2), jacobian=False),
            KernelSpec("terms", (*ues, *udi, *uadpt, *u0, sig_exact, sig_smooth), jacobian=False),
            KernelSpec("q_star", tuple(qstar), jacobian=False),
            KernelSpec("H_d_rate", (Hd_rate,), jacobian=False),
        ]
        mod = compile_kernels(f"design_{model.name}_{name}", S.flat(), self.param_symbols, specs)
        self.kernels = DesignKernels(**{sp_.name: mod[sp_.name] for sp_ in specs})
        self.validate = bool(validate)
        self._check_numeric()

    # ------------------------------------------------------------------ params
    def _check_numeric(self) -> None:
        Md = self.M_d_matrix()
        if not np.allclose(Md, Md.T, rtol=1e-12, atol=0.0):
            raise ModelError(f"`M_d` must be symmetric, got {Md}.")
        if not np.all(np.linalg.eigvalsh(Md) > 0.0):
            raise ModelError(f"`M_d` must be positive definite, got eigenvalues {np.linalg.eigvalsh(Md)}.")
        kv = self.k_v_matrix()
        if not np.all(np.linalg.eigvalsh((kv + kv.T) / 2) > 0.0):
            raise ModelError(f"`k_v` must be positive definite, got {kv}.")
        for name in ("tube_bound", "tube_eta", "tube_tau"):
            if not self.param(name) > 0.0:
                raise ModelError(f"`{name}` must be > 0, got {self.param(name)}.")
        if self.validate:
            self._check_ida_pbc()

    def _check_ida_pbc(self) -> None:
        """The matching equations and the strict minimum of ``V'_d`` at ``q*`` (``validate=True``)."""
        from .conditions import check_conditions

        try:
            rep = check_conditions(self, n_samples=8)
        except (ValueError, ArithmeticError, TypeError) as exc:
            raise ModelError(f"design {self.name!r}: its conditions cannot be evaluated at r = 0 ({exc}); "
                             "build it with validate=False to skip the checks.") from None
        for cond, what in (("matching", "the matching equations (19)/(22) do not hold"),
                           ("strict_minimizer", "q* is not a strict minimizer of V'_d (a zero gradient and a "
                                                "positive definite Hessian are needed)")):
            c = rep[cond]
            if not c.holds:
                raise ModelError(f"design {self.name!r}: {what}: {c.detail}. Build it with validate=False to "
                                 "study a design known to violate it.")

    @property
    def theta(self) -> FloatArray:
        """Parameter vector of the design kernels: model, design, derived, tube values."""
        return self.parameters.theta

    @property
    def param_names(self) -> tuple[str, ...]:
        """Names of ``theta``'s entries."""
        return self.parameters.names

    @property
    def params(self) -> dict[str, float]:
        """All parameter values (model, design, tube) by name."""
        return self.parameters.as_dict()

    def param(self, name: str) -> float:
        """One parameter value."""
        return self.parameters.value(name)

    def with_params(self, *, validate: bool | None = None, **values: float) -> IdaPbcDesign:
        """A copy with design or tube parameters changed (``k_v=0.2``, ``tube_bound=...``); shares kernels.

        Model parameters of the design are the *nominal* model's and cannot be changed here:
        a plant with other parameters is a different model, not a different controller.
        ``validate`` (default: as this design) re-checks the matching equations and the minimum of
        ``V'_d`` when a tuning parameter changes (``k_v`` and the tube's numbers affect neither).
        """
        clone = object.__new__(IdaPbcDesign)
        clone.__dict__.update(self.__dict__)
        clone.parameters = self.parameters.replaced(values)
        if "tube_bound" in values or "tube_eta" in values or "tube_tau" in values:
            try:
                clone.tube = TubeSettings(kind=self.tube.kind, bound=clone.param("tube_bound"),
                                          eta=clone.param("tube_eta"), tau=clone.param("tube_tau"))
            except SettingsError as exc:   # name the design parameter that was given
                given = ", ".join(f"`{k}`" for k in ("tube_bound", "tube_eta", "tube_tau") if k in values)
                raise SettingsError(f"design parameter {given}: {exc}") from None
        keep = self.validate if validate is None else bool(validate)
        clone.validate = keep and not set(values) <= {"k_v", "tube_bound", "tube_eta", "tube_tau"}
        clone._check_numeric()
        clone.validate = keep
        return clone

    def numeric(self, expr: sp.Expr | sp.Matrix, theta: FloatArray | None = None) -> sp.Expr | sp.Matrix:
        """Substitute the parameter values into a symbolic expression of this design."""
        th = self.theta if theta is None else theta
        return sp.sympify(expr).xreplace({s: sp.Float(float(v)) for s, v in zip(self.param_symbols, th)})

    def M_d_matrix(self, q: ArrayLike | None = None) -> FloatArray:
        """Numeric ``M_d`` (at ``q`` if it depends on q; default q = 0)."""
        qv = np.zeros(self.model.n) if q is None else as_vector(q, "q", self.model.n)
        e = self.numeric(self.M_d_sym).xreplace({s: sp.Float(v) for s, v in zip(self.symbols.q, qv)})
        return np.array(e, dtype=np.float64)

    def k_v_matrix(self) -> FloatArray:
        """Numeric ``k_v``, shape (m, m)."""
        return np.array(self.numeric(self.k_v_sym), dtype=np.float64)

    # ---------------------------------------------------- numeric conveniences
    def point(self, x: ArrayLike, *, alpha: float = 0.0, c: float = 0.0, r: ArrayLike | None = None,
              dtil: ArrayLike | None = None, ddq: ArrayLike | None = None, t: float = 0.0) -> FloatArray:
        """Node point for the state ``x = (q, dq)`` (allocates)."""
        n = self.model.n
        xv = self.model.check_state(x)
        return self.model.layout.pack(q=xv[:n], dq=xv[n:], ddq=ddq, alpha=alpha, c=c, r=r, dtil=dtil, t=t)

    def u_ida(self, x: ArrayLike, *, alpha: float = 0.0, c: float = 0.0, r: ArrayLike | None = None,
              dtil: ArrayLike | None = None, smooth: bool = False) -> FloatArray:
        """Ancillary law ``u_es + u_adpt + u_di + sigma u0`` (eq. 24/34), shape (m,)."""
        k = self.kernels.u_ida if smooth else self.kernels.u_ida_exact
        return k.value(self.point(x, alpha=alpha, c=c, r=r, dtil=dtil), self.theta)

    def H_d(self, x: ArrayLike, *, r: ArrayLike | None = None, dtil: ArrayLike | None = None) -> float:
        """Closed-loop energy ``H_d`` (normalised unless ``normalize=False``) [J]."""
        return float(self.kernels.H_d.value(self.point(x, r=r, dtil=dtil), self.theta)[0])

    def H_d_rate(self, x: ArrayLike, ddq: ArrayLike, *, r: ArrayLike | None = None,
                 dtil: ArrayLike | None = None) -> float:
        """``dH_d/dt`` along a motion with acceleration ``ddq`` [W]."""
        return float(self.kernels.H_d_rate.value(self.point(x, r=r, dtil=dtil, ddq=ddq), self.theta)[0])

    def passive_output(self, x: ArrayLike) -> FloatArray:
        """``s = G^T M_d^-1 p``, shape (m,)."""
        return self.kernels.s.value(self.point(x), self.theta)

    def tube_rate(self, x: ArrayLike, *, alpha: float, c: float, smooth: bool = False) -> float:
        """``c'`` of eq. (25) or (36)."""
        k = self.kernels.tube_rate if smooth else self.kernels.tube_rate_exact
        return float(k.value(self.point(x, alpha=alpha, c=c), self.theta)[0])

    def q_star(self, r: ArrayLike | None = None, dtil: ArrayLike | None = None) -> FloatArray:
        """Assigned equilibrium ``q*(r, dtil)``, shape (n,)."""
        z = self.model.layout.pack(r=r, dtil=dtil)
        return self.kernels.q_star.value(z, self.theta)

    def output_error_gain(self, r: ArrayLike | None = None, dtil: ArrayLike | None = None) -> FloatArray:
        """``kappa_j = C_j H^-1 C_j^T``: inside the tube ``{H_d <= c}``, ``|y_j - y*_j| <= sqrt(2 kappa_j c)``.

        ``H`` is the Hessian of ``V'_d`` at ``q*(r, dtil)`` and ``C`` the output Jacobian there.
        Since ``H_d >= V'_d``, the bound is exact for a quadratic ``V'_d`` (the two-mass system:
        ``H = diag(3, 6)``, ``kappa = 1/6`` for ``y = x2``) and a second-order estimate otherwise
        (the inertia wheel, whose ``V_d`` contains ``cos q1``; valid for small ``c``). Used by the
        tube-tightened output limits (docs/decisions.md C1).
        """
        model = self.model
        S = self.symbols
        n, ny = model.n, model.ny
        rv = np.zeros(ny) if r is None else as_vector(r, "r", ny)
        dv = np.zeros(n) if dtil is None else as_vector(dtil, "dtil", n)
        qs = self.q_star(rv, dv)
        subs = {**dict(zip(S.r, map(sp.Float, rv))), **dict(zip(S.dtil, map(sp.Float, dv))),
                **dict(zip(S.q, map(sp.Float, qs)))}
        Vp = self.numeric(self.V_d_prime_sym)
        H = np.array([[float(sp.diff(Vp, a, b).xreplace(subs)) for b in S.q] for a in S.q])
        C = model.kernels.output.jacobian(model.layout.pack(q=qs), model.theta)[:, model.layout.q]
        return np.einsum("ij,ij->i", C @ np.linalg.inv(H), C)

    def terms(self, x: ArrayLike, *, alpha: float = 0.0, c: float = 0.0, r: ArrayLike | None = None,
              dtil: ArrayLike | None = None) -> dict[str, FloatArray]:
        """The parts of the law by name: ``u_es, u_di, u_adpt, u0, sigma, sigma_smooth``."""
        m = self.model.m
        v = self.kernels.terms.value(self.point(x, alpha=alpha, c=c, r=r, dtil=dtil), self.theta)
        return {"u_es": v[:m], "u_di": v[m:2 * m], "u_adpt": v[2 * m:3 * m], "u0": v[3 * m:4 * m],
                "sigma": v[4 * m:4 * m + 1], "sigma_smooth": v[4 * m + 1:]}
