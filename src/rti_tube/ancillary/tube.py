"""The dynamic tube: width ``c``, rate ``alpha``, tube action ``u0`` and the switch (eq. 23-25, 34, 36).

The tube is the sub-level set ``{H_d < c}`` of the closed-loop energy (eq. 23). Its width
obeys (eq. 25, matched disturbances, Proposition 1)::

    c' = eps ||s|| - alpha c s^T s,          s = G^T grad_p H_d      (passive output)

or (eq. 36, adaptive observer, Proposition 2)::

    c' = mu^2 p^T p - alpha c s^T s.

The tube action ``u0 = -alpha c s`` is switched on when ``H_d >= c`` (eq. 24, 34).

Non-smooth terms have two forms:

* **exact** (simulation): ``||s||`` and the step ``sigma = 1[H_d - c >= -SWITCH_RTOL (H_d + c)]``
  (eq. 24 with a relative tolerance: on the boundary ``c = H_d``, e.g. at an activation tick where
  ``c`` is set to ``H_d(x)``, two roundings of the same energy must not switch ``u0`` off; inside
  the tube ``u0`` only adds damping, so switching it on a little early keeps Proposition 1,
  paper-errata 4.2; decision E5);
* **smooth** (optimizer, paper-errata 4.3): ``sqrt(s^T s + eta^2)``, which over-approximates
  ``||s||`` so the tube only widens (conservative), and a one-sided C2 ramp
  ``sigma = xi^3 (10 - 15 xi + 6 xi^2)``, ``xi = clip((H_d - c + tau)/tau, 0, 1)``, which is
  **exactly 1 for H_d >= c**: inside the tube ``u0`` only adds damping, so any
  ``sigma in [0, 1]`` there keeps Proposition 1 (paper-errata 4.2).

The width is integrated by backward Euler (the checked mathematics (docs/paper-errata.md) A3, 4.4), which keeps ``c >= 0`` for any
step because ``alpha s^T s`` is stiff (``h alpha s^2 ~ 19 alpha`` for the inertia-wheel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import sympy as sp

from .._validate import one_of, real
from ..errors import SettingsError

__all__ = ["TubeSettings", "smooth_norm", "exact_norm", "smooth_switch", "exact_switch",
           "backward_euler_width", "TUBE_KINDS", "SWITCH_RTOL"]

TUBE_KINDS = ("matched", "adaptive")

#: Relative tolerance of the exact switch (eq. 24): ``u0`` is on for ``H_d - c >= -SWITCH_RTOL (H_d + c)``.
#: Far above the round-off of two evaluations of ``H_d`` (about 1e-16 relative, 1e-13 with the
#: inertia wheel's normalisation ``V_d - V_d(q*)``), far below any physical change of the energy.
SWITCH_RTOL = 1e-9


@dataclass(frozen=True, slots=True, kw_only=True)
class TubeSettings:
    """Tube law and its smoothing.

    Attributes
    ----------
    kind : {"matched", "adaptive"}
        ``"matched"``: eq. (25), drive ``eps ||s||`` (Proposition 1, bounded matched disturbance).
        ``"adaptive"``: eq. (36), drive ``mu^2 p^T p`` (Proposition 2, I&I observer).
    bound : float
        ``eps`` [N or N m, the bound on the matched disturbance ``|delta0| < eps``] for
        ``"matched"``; ``mu`` [1/s, ``|delta'| < mu |p|``] for ``"adaptive"``.
    eta : float
        Smoothing of ``||s||`` in the optimizer, same unit as ``s``. Choose it small against
        the typical ``|s|`` (paper-errata 4.3: 1e-6 for the two-mass system, about 1e-4 ``|s|`` for
        the inertia wheel).
    tau : float
        Width of the smooth switch ramp below ``H_d = c`` [J] (> 0; the exact step is the
        ``*_exact`` kernels, used in simulation).
    """

    kind: Literal["matched", "adaptive"] = "matched"
    bound: float = 1.0
    eta: float = 1e-6
    tau: float = 1e-3

    def __post_init__(self) -> None:
        one_of(self.kind, "kind", TUBE_KINDS)
        real(self.bound, "bound", lo=0.0, lo_open=True, hi=1e12)
        real(self.eta, "eta", lo=0.0, lo_open=True, hi=1e6)
        real(self.tau, "tau", lo=0.0, lo_open=True, hi=1e12, unit="J")


def exact_norm(s: sp.Matrix) -> sp.Expr:
    """``||s||`` (exact, eq. 25)."""
    return sp.sqrt((s.T * s)[0, 0])


def smooth_norm(s: sp.Matrix, eta: sp.Expr) -> sp.Expr:
    """``sqrt(s^T s + eta^2) >= ||s||`` (paper-errata 4.3)."""
    return sp.sqrt((s.T * s)[0, 0] + eta**2)


def _on(H_d: sp.Expr, c: sp.Expr, rtol: float) -> sp.Expr:
    """``H_d - c >= -rtol (H_d + c)``: the relative tolerance for ``H_d, c >= 0`` (the tube's range).

    Written without ``Abs``: sympy's Piecewise recurses when it differentiates a condition with
    ``Abs`` of a sum of squares (a quadratic ``V_d``).
    """
    r = sp.Float(rtol)
    return (1 + r) * H_d - (1 - r) * c >= 0


def exact_switch(H_d: sp.Expr, c: sp.Expr, rtol: float = SWITCH_RTOL) -> sp.Expr:
    """``1`` if ``H_d >= c`` up to the relative tolerance ``rtol``, else ``0`` (eq. 24; see :data:`SWITCH_RTOL`).

    ``H_d - c >= -rtol (H_d + c)`` (``H_d, c >= 0`` in the tube's range): on the boundary ``c = H_d`` the tube action is on
    whatever the rounding of ``H_d`` (decision E5).
    """
    return sp.Piecewise((1, _on(H_d, c, rtol)), (0, True))


def smooth_switch(H_d: sp.Expr, c: sp.Expr, tau: sp.Expr, rtol: float = SWITCH_RTOL) -> sp.Expr:
    """One-sided C2 ramp in ``x = H_d - c``: 0 for ``x <= -tau``, 1 for ``x >= 0`` (paper-errata 4.3).

    The end ``x >= 0`` has the tolerance of :func:`exact_switch`, so that ``sigma`` is exactly 1 on
    the boundary (the ramp's polynomial rounds to ``1 + 2e-15`` there); the ramp is flat to second
    order at ``x = 0``, so the tolerance changes ``sigma`` by less than ``10 (2 rtol H_d / tau)^3``.
    """
    x = H_d - c
    xi = (x + tau) / tau
    return sp.Piecewise((1, _on(H_d, c, rtol)), (0, x <= -tau), (xi**3 * (10 - 15 * xi + 6 * xi**2), True))


def backward_euler_width(c: float, h: float, drive: float, alpha: float, w2: float) -> float:
    """One backward-Euler step of the tube width (paper-errata 4.4).

    ``c_next = (c + h drive(x_next)) / (1 + h alpha w2(x_next))`` with ``drive`` the
    first term of eq. (25)/(36) and ``w2 = s^T s`` at the *new* state.
    """
    if not (h > 0.0 and math.isfinite(h)):
        raise SettingsError(f"`h` must be a positive time [s], got {h}.")
    if alpha < 0.0 or c < 0.0 or drive < 0.0 or w2 < 0.0:
        raise SettingsError(f"backward_euler_width needs c, alpha, drive, w2 >= 0, got {c}, {alpha}, {drive}, {w2}.")
    return (c + h * drive) / (1.0 + h * alpha * w2)
