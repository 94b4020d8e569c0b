"""Proposition 1 (eq. 23-30) along simulated trajectories: paper-errata 4.2 and 10 item 13.

Two-mass plant (b = 9), matched adversarial disturbance ``delta = G delta0`` with
``delta0 = -0.999 eps tanh(s / 1e-4)`` (acting as ``u - delta0``), and the tube width ``c`` integrated
together with the plant from ``c' = eps |s| - alpha c s^2`` (a ContinuousLaw with n_state = 1).

The law with u0 is the library's smooth ``u_ida``: its switch is *exactly 1 for H_d >= c* (and a C2
ramp below, where any sigma in [0, 1] is admissible, paper-errata 4.3), so it is "u0 on for H_d >= c".
The exact step switch makes Radau crawl along the boundary (a sliding motion of a discontinuous
vector field); its boundary inequality is checked pointwise in ``property/test_tube_properties.py``.

The start is the one the checked mathematics (docs/paper-errata.md) describes: q = q*, ``w = grad_p H_d`` along the eigenvector of the
negative eigenvalue of sym(D M^-1 M_d), c(0) = H_d(x0) (on the boundary), alpha c(0) = kv. The size
of w is not given in the checked mathematics (docs/paper-errata.md); |w| = 1 here. The violation without u0 therefore differs from the
quoted 1.43e-4 (it scales with |w|) -- only its sign is the claim.
"""

from __future__ import annotations

import numpy as np
import pytest

from rti_tube import Plant
from rti_tube.ancillary.conditions import closed_loop_damping

from helpers import TWO_MASS_X0, TubeLaw, simulate

R = 1.0                   # reference x2* [m]
DT, N_STEPS = 0.005, 600  # H_d - c sampled every 5 ms over 3 s


def _boundary_start(two_mass, scale: float = 1.0) -> np.ndarray:
    d, plant = two_mass.design, two_mass.plant_model
    _, _, DMM, _ = closed_loop_damping(d, plant)
    ev, V = np.linalg.eigh(0.5 * (DMM + DMM.T))
    assert ev[0] < 0  # sym(D M^-1 M_d) is indefinite (paper-errata 3)
    w = scale * V[:, 0]
    dq = np.linalg.solve(plant.mass_matrix(np.zeros(2)), d.M_d_matrix() @ w)
    return np.concatenate([d.q_star(r=[R]), dq])


def _run(two_mass, x0: np.ndarray, c0: float, alpha: float, mode: str, n_steps: int = N_STEPS):
    d = two_mass.design
    plant = Plant(two_mass.plant_model)
    plant.reset(x0)
    law = TubeLaw(d, alpha=alpha, r=R, mode=mode, eps=d.param("tube_bound"))
    t, x, xi = simulate(plant, law, np.array([c0]), DT, n_steps)
    W = np.array([d.H_d(xk, r=[R]) for xk in x]) - xi[:, 0]  # H_d - c
    return t, x, xi[:, 0], W


@pytest.fixture(scope="module")
def boundary_case(two_mass):
    x0 = _boundary_start(two_mass)
    c0 = two_mass.design.H_d(x0, r=[R])
    return x0, c0, two_mass.design.param("k_v") / c0


def test_with_u0_the_tube_is_invariant(two_mass, boundary_case) -> None:
    x0, c0, alpha = boundary_case
    t, x, c, W = _run(two_mass, x0, c0, alpha, "smooth")
    assert W[0] == pytest.approx(0.0, abs=1e-15)
    assert np.max(W) <= 1e-9
    assert np.all(c >= 0.0)
    # the disturbance really was acting and adversarial (|delta0| near eps while s != 0)
    law = TubeLaw(two_mass.design, alpha=alpha, r=R, mode="smooth", eps=1.0)
    assert max(abs(law.delta0(xk)) for xk in x[:50]) > 0.99


def test_without_u0_the_state_leaves_the_tube(two_mass, boundary_case) -> None:
    """E5: kv >= alpha c and D_d > 0 do not make {H_d <= c} invariant without u0."""
    x0, c0, alpha = boundary_case
    _, _, _, W = _run(two_mass, x0, c0, alpha, "no_u0", n_steps=100)
    assert np.max(W) > 1e-6
    assert W[1] > 0.0  # it leaves immediately (the boundary rate is positive at t = 0)


def test_without_u0_but_with_margin_the_tube_is_invariant(two_mass, boundary_case) -> None:
    """alpha c(0) = kv - 1.2 kappa_min (kappa_min = 0.15 at b = 9): invariant again without u0
    (paper-errata 4.2, the third case of tube_check). The margin is sufficient, not necessary: c grows
    along this run and alpha c exceeds kv - kappa_min later without a violation."""
    x0, c0, _ = boundary_case
    kappa = 0.15
    alpha = (two_mass.design.param("k_v") - 1.2 * kappa) / c0
    _, _, c, W = _run(two_mass, x0, c0, alpha, "no_u0", n_steps=100)
    assert np.max(W) <= 1e-9


@pytest.mark.parametrize("c0, alpha", [(0.2, 5.0), (0.05, 1.0)])
def test_a_trajectory_starting_outside_enters(two_mass, c0: float, alpha: float) -> None:
    x0 = TWO_MASS_X0  # H_d(x0) = 1.72 > c0
    _, _, c, W = _run(two_mass, x0, c0, alpha, "smooth")
    assert W[0] > 1.0
    enter = int(np.argmax(W <= 0.0))
    assert enter > 0, "never entered"
    # while outside, H_d - c decreases strictly (d/dt (H_d - c) <= -w^T sym(D_d) w < 0)
    assert np.all(np.diff(W[:enter + 1]) < 0.0)
    # and it ends (and stays) inside: far below a small fraction of its start
    assert W[-1] <= 0.01 * W[0]
    assert np.max(W[enter:]) <= 1e-9
