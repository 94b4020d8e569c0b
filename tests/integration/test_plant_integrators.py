"""The plant's two integrators agree: Radau (solve_ivp, rtol 1e-10) vs sub-stepped generalized-alpha.

Both integrate the same ZOH input sequence. Generalized-alpha is second order, so the gap to Radau
shrinks about 4x when the number of sub-steps doubles; the stated tolerance is for the default
``substeps=20`` and for 80 sub-steps per sampling period.
"""

from __future__ import annotations

import numpy as np
import pytest

from rti_tube import Plant
from rti_tube.systems import paper_disturbance

from helpers import INERTIA_WHEEL_X0, TWO_MASS_X0


def _inputs(n: int, amplitude: float) -> np.ndarray:
    k = np.arange(n)
    return amplitude * np.sin(0.7 * k)[:, None]


def _run(plant: Plant, x0: np.ndarray, U: np.ndarray, h: float) -> np.ndarray:
    plant.reset(x0)
    return np.array([plant.step(u, h) for u in U])


CASES = {
    # name: (h [s], number of periods, input amplitude, tolerance at 20 sub-steps, at 80 sub-steps)
    "two_mass": (0.25, 40, 2.0, 5e-4, 3e-5),      # observed 1.9e-4, 1.2e-5 [m, m/s]
    "inertia_wheel": (0.00125, 120, 0.01, 2e-7, 1e-8),  # observed 7.1e-8, 4.4e-9 [rad, rad/s]
}


@pytest.mark.parametrize("name", list(CASES))
def test_radau_and_genalpha_agree(request, name: str) -> None:
    system = request.getfixturevalue(name)
    h, n, amp, tol20, tol80 = CASES[name]
    model = system.plant_model
    delta = paper_disturbance(model) if name == "inertia_wheel" else None
    x0 = INERTIA_WHEEL_X0 if name == "inertia_wheel" else TWO_MASS_X0
    U = _inputs(n, amp)
    ref = _run(Plant(model, delta=delta), x0, U, h)
    errs = {}
    for sub in (20, 40, 80):
        ga = _run(Plant(model, delta=delta, integrator="genalpha", substeps=sub, rho_inf=0.8), x0, U, h)
        errs[sub] = float(np.max(np.abs(ga - ref)))
    assert errs[20] < tol20, errs
    assert errs[80] < tol80, errs
    # second order: halving the sub-step cuts the gap by ~4
    for a, b in ((20, 40), (40, 80)):
        assert 3.0 < errs[a] / errs[b] < 5.0, errs
    # the run is not trivial
    assert np.max(np.abs(ref[-1] - x0)) > 1e-3


def test_other_solve_ivp_methods_agree(two_mass) -> None:
    h, n, amp = 0.25, 20, 2.0
    U = _inputs(n, amp)
    ref = _run(Plant(two_mass.plant_model), TWO_MASS_X0, U, h)
    for method in ("BDF", "DOP853"):
        other = _run(Plant(two_mass.plant_model, integrator=method), TWO_MASS_X0, U, h)
        assert np.max(np.abs(other - ref)) < 1e-7, method


def test_zoh_step_matches_the_exact_discretization(two_mass) -> None:
    """For the linear two-mass plant a ZOH step is exactly expm([[A, B], [0, 0]] h)."""
    import scipy.linalg

    from rti_tube.ancillary.conditions import linearize_closed_loop

    _, A, B, _ = linearize_closed_loop(two_mass.design, two_mass.plant_model)
    h = 0.25
    big = np.zeros((5, 5))
    big[:4, :4], big[:4, 4:] = A, B
    E = scipy.linalg.expm(big * h)
    Phi, Gd = E[:4, :4], E[:4, 4:]
    U = _inputs(12, 2.0)
    xs = _run(Plant(two_mass.plant_model), TWO_MASS_X0, U, h)
    x = TWO_MASS_X0.copy()
    for k, u in enumerate(U):
        x = Phi @ x + Gd @ u
        np.testing.assert_allclose(xs[k], x, atol=1e-8)
