"""Inertia-wheel pendulum of Sect. 5.2: model (eq. 56), IDA-PBC design (eq. 57, 58), observer (eq. 59).

Coordinates ``q = (q1, q2)`` [rad]: pendulum angle from the upright vertical and wheel angle
relative to the pendulum; the torque ``u`` [N m] drives the wheel; the output is ``y = q2``.

Paper errata handled here (``docs/decisions.md``):

* E9: gravity enters as ``- a3 sin q1`` (``V = a3 cos q1``, upright at ``q1 = 0``).
* E10: every formula uses ``I1 := M11 = a1 + a2``, ``I2 := a2``, ``det M = a1 a2`` with
  ``a1`` from Table 1 (the printed (57)/(58) are exact only if "a1" meant ``I1``).
* E11: ``gamma3 = a1 (m1 m3 - m2^2)/(m1 - m2)`` (the printed one has the wrong sign and an
  undefined ``eps``).
* E12: ``m2 = m1 I2/I1 + psi`` (the printed numeric choice has a minus sign).
* E13: ``V_d`` is normalised to ``V'_d(q*) = 0``.
* E14/E15: the printed ``delta = (18, 0)`` is read at acceleration level by default: the
  generalized force is ``M (18, 0)`` (see :func:`paper_disturbance`).

``reading="printed"`` builds the literal formulas with Table-1 ``a1`` everywhere, the
printed ``m2``, ``gamma0``, ``gamma3`` (with ``eps -> psi``) and an un-normalised ``V_d``;
its matching residual (22) is not zero, which :mod:`rti_tube.ancillary.conditions` reports.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import sympy as sp

from .._typing import FloatArray
from .._validate import boolean, finite_scalar, one_of, real
from ..errors import ModelError
from ..ancillary.ida_pbc import IdaPbcDesign
from ..ancillary.tube import TubeSettings
from ..models.symbolic import SymbolicModel

__all__ = ["inertia_wheel_pendulum", "inertia_wheel_design", "paper_disturbance", "max_tube_width", "TYPICAL_SCALE", "PAPER_Q0", "PAPER_DQ0",
           "PAPER_DELTA", "TABLE_1", "PAPER_TUNING", "FRICTION_TUNING", "TUNINGS"]

#: Table 1 of the paper.
TABLE_1 = {"m_p": 0.2164, "l": 0.2346, "l_c1": 0.1173, "I_p": 2.233e-3, "m_w": 0.0850, "I_w": 2.495e-3,
           "g": 9.81, "b1": 0.02, "b2": 0.02}
TABLE_1_UNITS = {"m_p": "kg", "l": "m", "l_c1": "m", "I_p": "kg m^2", "m_w": "kg", "I_w": "kg m^2",
                 "g": "m/s^2", "b1": "N m s/rad", "b2": "N m s/rad"}
#: Initial configuration and velocity of Sect. 5.2 [rad, rad/s].
PAPER_Q0 = (0.0, 0.01)
PAPER_DQ0 = (0.1874, 0.1074)
#: Typical magnitudes per transcription variable kind (``Scaling.variables``): angles ~0.1 rad,
#: rates ~1 rad/s, accelerations ~100 rad/s^2 (the wheel, I2 = 2.5e-3 kg m^2), torques ~0.1 N m,
#: the ancillary torque u_aux ~10 N m (u_di(x0) = 97.5 N m), tube width ~1 J.
TYPICAL_SCALE = {"q": 0.1, "dq": 1.0, "ddq": 100.0, "a": 100.0, "c": 1.0, "alpha": 0.01, "dc": 10.0,
                 "dalpha": 0.1, "u": 0.1, "u_aux": 10.0, "s_y": 1.0}
#: The printed disturbance (Sect. 5.2); its level is a matter of reading (E14, E15).
PAPER_DELTA = (18.0, 0.0)
#: The paper's tuning of Sect. 5.2.1 (``m2`` follows from ``m1`` and ``psi``). With the plant's
#: pendulum friction its closed loop is unstable (+1.714 +- 8.571j) and its zero-order hold at
#: h = 1.25 ms diverges (spectral radius 18.3): the checked mathematics (docs/paper-errata.md) E18, docs/decisions.md F1.
PAPER_TUNING = {"m1": 0.4, "m3": 5.0, "psi": 1.0, "k_p": 2.0, "k_v": 0.8}
#: The default tuning of the corrected design (docs/decisions.md F1): asymptotically stable with the
#: plant's friction b1 = b2 = 0.02 (continuous eigenvalues -16.61 +- 22.90j, -3.73 +- 2.65j) and under
#: the zero-order hold at h = 1.25 ms (spectral radius 0.9953); chosen for the largest worst-case ZOH
#: margin over +-5 % tuning errors and pendulum friction b1 in [0, 0.04], with |u| <= 0.5 N m from the
#: paper's initial state.
FRICTION_TUNING = {"m1": 0.4, "m3": 77.5, "psi": 2.74, "k_p": 9.9, "k_v": 0.0407}
TUNINGS = {"friction": FRICTION_TUNING, "paper": PAPER_TUNING}


def inertia_wheel_pendulum(**params: float) -> SymbolicModel:
    """The model of eq. (56) with the sign of E9: ``M q'' + B_n q' - (a3 sin q1, 0) = (0, 1) u - delta``.

    Keyword arguments override Table 1 (``m_p, l, l_c1, I_p, m_w, I_w, g, b1, b2``, SI units).
    Derived parameters: ``a1 = m_p l_c1^2 + m_w l^2 + I_p``, ``a2 = I_w``,
    ``a3 = g (m_p l_c1 + m_w l)`` (eq. 56), ``I1 = a1 + a2`` and ``det_M = a1 a2`` (E10).
    """
    values = dict(TABLE_1)
    for k, v in params.items():
        if k not in values:
            raise ValueError(f"unknown inertia-wheel parameter `{k}`; known: {tuple(values)}.")
        values[k] = v
    P = {k: sp.Symbol(k, real=True) for k in values}
    a1, a2, a3, I1 = sp.symbols("a1 a2 a3 I1", real=True)
    derived = {
        "a1": P["m_p"] * P["l_c1"] ** 2 + P["m_w"] * P["l"] ** 2 + P["I_p"],
        "a2": P["I_w"],
        "a3": P["g"] * (P["m_p"] * P["l_c1"] + P["m_w"] * P["l"]),
        "I1": a1 + a2,
        "det_M": a1 * a2,
    }
    q1, q2 = sp.symbols("q1 q2", real=True)
    return SymbolicModel(
        "inertia_wheel", q=(q1, q2), mass_matrix=sp.Matrix([[I1, a2], [a2, a2]]), potential=a3 * sp.cos(q1),
        damping=sp.diag(P["b1"], P["b2"]), input_matrix=sp.Matrix([0, 1]), output=[q2],
        params=values, derived=derived, positive=("m_p", "l", "l_c1", "I_p", "m_w", "I_w", "g"),
        nonnegative=("b1", "b2"), units=TABLE_1_UNITS,
    )


def paper_disturbance(model: SymbolicModel, level: Literal["acceleration", "force"] = "acceleration",
                      value: tuple[float, float] = PAPER_DELTA) -> FloatArray:
    """Generalized force ``delta`` [N m] of the printed ``delta = (18, 0)``.

    ``"acceleration"`` (default, E14/E15): the value is at acceleration level as in eq. (9),
    so the force is ``M (18, 0) = (0.2229, 0.0449)`` N m and ``q1* = 0.525`` rad exists.
    ``"force"``: the value is a torque, 40 times the maximal gravity torque: no equilibrium.
    """
    one_of(level, "level", ("acceleration", "force"))
    v = np.asarray(value, dtype=np.float64)
    if level == "force":
        return v.copy()
    return model.mass_matrix(np.zeros(2)) @ v


def inertia_wheel_design(model: SymbolicModel, *, reading: Literal["corrected", "printed"] = "corrected",
                         tuning: Literal["friction", "paper"] | None = None, m1: float | None = None,
                         m3: float | None = None, psi: float | None = None, k_p: float | None = None,
                         k_v: float | None = None, mu: float = 1.0, tau: float = 1e-3, q1_star_clip: float = 0.99,
                         normalize: bool = True) -> IdaPbcDesign:
    """IDA-PBC design of Sect. 5.2 with the adaptive term and the tube of eq. (36).

    Parameters
    ----------
    model : SymbolicModel
        From :func:`inertia_wheel_pendulum`.
    reading : {"corrected", "printed"}
        Corrected formulas (default) or the literal printed ones (module docstring).
    tuning : {"friction", "paper"}, optional
        The numbers of ``m1, m3, psi, k_p, k_v``: :data:`FRICTION_TUNING` (stable with the plant's
        friction and under the zero-order hold at 1.25 ms; the default of the corrected reading) or
        the paper's :data:`PAPER_TUNING` (the default of the printed reading). Each of the five
        keyword arguments below overrides its value.
    m1, m3, psi : float, optional
        ``M_d = det(M) [[m1, m2], [m2, m3]]`` with ``m2 = m1 I2/I1 + psi`` (dimensionless).
    k_p : float, optional
        Potential shaping gain (eq. 57).
    k_v : float, optional
        Damping injection (eq. 20) [paper 0.8; E18: unstable under a ZOH at 1.3 ms].
    mu : float
        Bound of eq. (36) [1/s] (paper 1).
    tau : float
        Switch smoothing width [J].
    q1_star_clip : float
        ``q1* = asin(clip(dtil1/a3, -q1_star_clip, q1_star_clip))`` (assignability, |dtil1| <= a3).
    normalize : bool
        Normalise ``V_d`` so that ``V'_d(q*) = 0`` (E13; corrected reading only, the printed
        reading is never normalised).
    """
    one_of(reading, "reading", ("corrected", "printed"))
    base = TUNINGS[one_of(tuning or ("friction" if reading == "corrected" else "paper"), "tuning", tuple(TUNINGS))]
    given = {"m1": m1, "m3": m3, "psi": psi, "k_p": k_p, "k_v": k_v}
    values = {k: finite_scalar(base[k] if v is None else v, k, error=ModelError) for k, v in given.items()}
    real(mu, "mu", lo=0.0, lo_open=True, hi=1e12, unit="1/s")
    real(tau, "tau", lo=0.0, lo_open=True, hi=1e12, unit="J")
    real(q1_star_clip, "q1_star_clip", lo=0.0, lo_open=True, hi=1.0, hi_open=True)
    boolean(normalize, "normalize")
    S = model.symbols
    q1, q2 = S.q
    r = S.r[0]
    d1 = S.dtil[0]
    a1, a2, a3, I1, detM = sp.symbols("a1 a2 a3 I1 det_M", real=True)
    I2 = a2
    M1, M2, M3, PSI, KP, KV = sp.symbols("m1 m2 m3 psi k_p k_v", real=True)
    G0, G2, G3 = sp.symbols("gamma0 gamma2 gamma3", real=True)
    qs1, qs2 = sp.symbols("qs1 qs2", real=True)  # placeholders for q*
    clip = sp.Float(q1_star_clip)
    q1s_expr = sp.asin(sp.Min(sp.Max(d1 / a3, -clip), clip))
    params = values
    tube = TubeSettings(kind="adaptive", bound=mu, eta=1e-6, tau=tau)
    if reading == "corrected":
        derived = {
            "m2": M1 * I2 / I1 + PSI,                                   # E12
            "gamma0": -PSI * I1 / ((M1 - M2) * I2),                     # (57) with I1 (E10)
            "gamma2": a3 * (M2 - M3) / (M1 - M2),                       # printed, correct
            "gamma3": a1 * (M1 * M3 - M2**2) / (M1 - M2),               # E11
        }
        Vd = a3 * sp.cos(q1) / ((M1 - M2) * I2) + KP / 2 * (q2 - qs2 + G0 * (q1 - qs1)) ** 2
        return IdaPbcDesign(
            model, M_d=detM * sp.Matrix([[M1, M2], [M2, M3]]), V_d=Vd, k_v=KV,
            q_star=[q1s_expr, r], q_star_symbols=(qs1, qs2),
            Lambda=[d1 / (I2 * (M1 - M2)), 0], params=params, derived=derived, tube=tube,
            normalize=normalize, name="ida_pbc_corrected",
        )
    # The literal print: Table-1 a1 in (57)/(58), printed m2 (E12), gamma3 with eps -> psi (E11).
    derived = {
        "m2": -M1 * a2 / (a1 + a2) + PSI,
        "gamma0": -(M2 * a1 - M1 * a2) / ((M1 - M2) * a2),
        "gamma2": a3 * (M2 - M3) / (M1 - M2),
        "gamma3": PSI * a1 * (M2 - M3) / (M1 - M2) - (M3 * a1 - M2 * a2),
    }
    e = q2 - r + G0 * q1
    Vd = a3 * sp.cos(q1) / ((M1 - M2) * a2) + KP / 2 * e**2
    # u_es + the q1*- and dtil1-terms of the printed u_adpt (58); the generic u_adpt adds dtil2.
    ues = G2 * sp.sin(q1) - KP * G3 * e - d1 * (M2 - M3) / (M1 - M2) + KP * G3 * G0 * q1s_expr
    return IdaPbcDesign(
        model, M_d=(a1 * a2 - a2**2) * sp.Matrix([[M1, M2], [M2, M3]]), V_d=Vd, k_v=KV,
        q_star=[q1s_expr, r], params=params, derived=derived, tube=tube, normalize=False, u_es=[ues],
        name="ida_pbc_printed", validate=False,  # the printed formulas violate the matching PDE (E10)
    )


def max_tube_width(design: IdaPbcDesign) -> float:
    """``c_max = 2 a3 / ((m2 - m1) I2)`` [J]: above it ``{H_d < c}`` is no longer a bounded
    neighbourhood of ``q*``, because ``V_d`` is periodic in ``q1`` (the checked mathematics (docs/paper-errata.md) E13, 9.3)."""
    p = design.params
    return 2.0 * p["a3"] / ((p["m2"] - p["m1"]) * p["a2"])
