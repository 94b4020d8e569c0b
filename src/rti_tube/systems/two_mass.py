"""Two-mass-spring-damper of Sect. 5.1: model (eq. 53), IDA-PBC design (eq. 54, 55) and tube (eq. 25).

Coordinates ``q = (x1, x2)`` [m]; the force ``u`` [N] acts on mass 1; the output is
``y = x2``. Defaults are the paper's values; the plant's damper is ``b + Delta b`` with
``Delta b = 2`` N s/m (so 9 N s/m), the controller's model uses ``b = 7`` N s/m.

Paper errata handled here (``docs/decisions.md``):

* E1: the printed ``a2 = -1`` makes the Hessian of ``V_d`` ``diag(-3, 6)`` (a saddle) and the
  closed loop unstable. The default is ``a2 = +1`` (``M_d = [[1, -1], [-1, 2]]``: the
  "-1" of the text is the off-diagonal *entry*); ``a2=-1`` is the ``"printed"`` tuning.
* E17: the nonlinear spring ``k1 = k10 + k11 x1^2`` is modelled by its energy
  ``V1 = 1/2 (k10 + k11 x1^2) x1^2`` (spring force ``k10 x1 + 2 k11 x1^3``), which is what the
  printed ``u_es`` (with ``2 k11 x1^3``) matches. ``spring_law="stiffness"`` gives the force
  ``(k10 + k11 x1^2) x1`` instead (a plant/controller mismatch if mixed).
"""

from __future__ import annotations

from typing import Literal

import sympy as sp

from .._validate import finite_scalar, one_of, real
from ..errors import ModelError
from ..ancillary.ida_pbc import IdaPbcDesign
from ..ancillary.tube import TubeSettings
from ..models.symbolic import SymbolicModel

__all__ = ["two_mass_spring_damper", "two_mass_design", "PAPER_X0", "PAPER_STATE0", "PAPER_DELTA_B", "M_D_ENTRIES", "TYPICAL_SCALE"]

#: Initial state of Sect. 5.1 *as printed*, in the paper's order ``(x1, x1', x2, x2')`` [m, m/s].
#: rti_tube's states are ``(q, dq) = (x1, x2, x1', x2')``: pass :data:`PAPER_STATE0` to the API.
PAPER_X0 = (0.5, 0.8294, 1.0, -0.0027)
#: The same initial state in rti_tube's order ``(q, dq) = (x1, x2, x1', x2')``.
PAPER_STATE0 = (0.5, 1.0, 0.8294, -0.0027)
#: Damper uncertainty of the plant [N s/m].
PAPER_DELTA_B = 2.0
#: Typical magnitudes per transcription variable kind (``Scaling.variables``): positions ~1 m,
#: velocities ~1 m/s, accelerations ~3 m/s^2, forces ~6 N (the static input 7.67 x2*), tube
#: width ~2 J, and alpha at its literal optimum alpha_min ~ 1e-3..1e-2 (scaling it to 1 slows
#: ADMM by an order of magnitude: the alpha >= alpha_min bound is then weakly active).
TYPICAL_SCALE = {"q": 1.0, "dq": 1.0, "ddq": 3.0, "a": 3.0, "c": 2.0, "alpha": 0.01, "dc": 2.0, "dalpha": 0.01,
                 "u": 6.0, "u_aux": 6.0, "s_y": 0.1}
#: ``(a1, a2, a3)`` of ``M_d = [[a1, -a2], [-a2, a3]]``: corrected (E1) and printed.
M_D_ENTRIES = {"corrected": (1.0, 1.0, 2.0), "printed": (1.0, -1.0, 2.0)}


def two_mass_spring_damper(*, spring: Literal["linear", "nonlinear"] = "linear",
                           spring_law: Literal["energy", "stiffness"] = "energy", m1: float = 1.0,
                           m2: float = 3.0, k1: float = 5.0, k10: float = 5.0, k11: float = 0.05,
                           k2: float = 3.0, k3: float = 1.0, b: float = 7.0) -> SymbolicModel:
    """The model of eq. (53) (linear spring) or its nonlinear-spring variant.

    Parameters
    ----------
    spring : {"linear", "nonlinear"}
        ``k1`` constant [N/m] or ``k1 = k10 + k11 x1^2`` (k10 [N/m], k11 [N/m^3]).
    spring_law : {"energy", "stiffness"}
        For the nonlinear spring: ``V1 = 1/2 (k10 + k11 x1^2) x1^2`` (default, E17) or the
        force ``(k10 + k11 x1^2) x1``, i.e. ``V1 = k10 x1^2/2 + k11 x1^4/4``.
    m1, m2 : float
        Masses [kg].
    k2, k3 : float
        Linear springs [N/m].
    b : float
        Damper [N s/m] (nominal 7; the paper's plant has ``b + 2``).
    """
    one_of(spring, "spring", ("linear", "nonlinear"))
    one_of(spring_law, "spring_law", ("energy", "stiffness"))
    x1, x2 = sp.symbols("x1 x2", real=True)
    M1, M2, K2, K3, B = sp.symbols("m1 m2 k2 k3 b", real=True)
    params = {"m1": m1, "m2": m2, "k2": k2, "k3": k3, "b": b}
    units = {"m1": "kg", "m2": "kg", "k2": "N/m", "k3": "N/m", "b": "N s/m"}
    if spring == "linear":
        K1 = sp.Symbol("k1", real=True)
        V1 = K1 * x1**2 / 2
        params["k1"] = k1
        units["k1"] = "N/m"
        positive: tuple[str, ...] = ("m1", "m2")
        name = "two_mass_linear"
    else:
        K10, K11 = sp.symbols("k10 k11", real=True)
        V1 = (K10 + K11 * x1**2) * x1**2 / 2 if spring_law == "energy" else K10 * x1**2 / 2 + K11 * x1**4 / 4
        params.update(k10=k10, k11=k11)
        units.update(k10="N/m", k11="N/m^3")
        positive = ("m1", "m2")
        name = f"two_mass_nonlinear_{spring_law}"
    V = V1 + K2 * (x2 - x1) ** 2 / 2 + K3 * x2**2 / 2
    return SymbolicModel(
        name, q=(x1, x2), mass_matrix=sp.diag(M1, M2), potential=V,
        damping=B * sp.Matrix([[1, -1], [-1, 1]]), input_matrix=sp.Matrix([1, 0]), output=[x2],
        params=params, positive=positive, nonnegative=("b", "k2", "k3"), units=units,
    )


def two_mass_design(model: SymbolicModel, *, tuning: Literal["corrected", "printed"] = "corrected",
                    a: tuple[float, float, float] | None = None, k_v: float = 1.0, eps: float = 1.0,
                    eta: float = 1e-6, tau: float = 1e-3) -> IdaPbcDesign:
    """IDA-PBC design of Sect. 5.1: ``M_d = [[a1, -a2], [-a2, a3]]``, ``V_d`` of eq. (54), ``J2 = 0``.

    Parameters
    ----------
    model : SymbolicModel
        A model from :func:`two_mass_spring_damper` (the nominal one, ``b = 7``).
    tuning : {"corrected", "printed"}
        ``a = (1, 1, 2)`` (E1, default) or the printed ``a = (1, -1, 2)``.
    a : (a1, a2, a3), optional
        Explicit entries of ``M_d`` (overrides ``tuning``).
    k_v : float
        Damping injection [N s/m] (eq. 20; paper 1).
    eps : float
        Tube drive, the matched disturbance bound [N] (eq. 25; paper 1).
    eta, tau : float
        Smoothing of ``|s|`` [m/s-like units of s] and of the switch [J] (paper-errata 4.3).
    """
    one_of(tuning, "tuning", tuple(M_D_ENTRIES))
    if a is not None and (isinstance(a, (str, bytes)) or not hasattr(a, "__len__") or len(a) != 3):
        raise ModelError(f"`a` must be the three entries (a1, a2, a3) of M_d, got {a!r}.")
    a1v, a2v, a3v = M_D_ENTRIES[tuning] if a is None else (finite_scalar(v, "a", error=ModelError) for v in a)
    real(eps, "eps", lo=0.0, lo_open=True, hi=1e12, unit="N")
    real(eta, "eta", lo=0.0, lo_open=True, hi=1e6)
    real(tau, "tau", lo=0.0, lo_open=True, hi=1e12, unit="J")
    S = model.symbols
    x1, x2 = S.q
    xs = S.r[0]
    m1, m2, k2, k3 = sp.symbols("m1 m2 k2 k3", real=True)
    a1, a2, a3, kv = sp.symbols("a1 a2 a3 k_v", real=True)
    Vd = (m1 * x1**2 * (k2 + a3 * m1 * (k2 + k3) / (a2 * m2)) / (2 * a2)
          - m1**2 * (k2 + k3) * (a3 * x1**2 / m2 + a2 * x1 * x2 / m1) / a2**2
          + m1**2 * m2 * (k2 + k3) * (a3 * x1 / m2 + a2 * (x2 - xs) / m1) ** 2 / (2 * a2**2 * a3)
          + m1 * xs**2 * (k2 + k3) ** 2 / (2 * a2 * k2))  # eq. (54)
    return IdaPbcDesign(
        model, M_d=sp.Matrix([[a1, -a2], [-a2, a3]]), V_d=Vd, k_v=kv,
        q_star=[(k2 + k3) * xs / k2, xs],  # q* = ((k2+k3) x2*/k2, x2*) (Sect. 5.1)
        params={"a1": a1v, "a2": a2v, "a3": a3v, "k_v": k_v},
        tube=TubeSettings(kind="matched", bound=eps, eta=eta, tau=tau), name="ida_pbc",
        validate=(a1v, a2v, a3v) != M_D_ENTRIES["printed"],  # the printed a2 = -1 makes q* a saddle (E1)
    )
