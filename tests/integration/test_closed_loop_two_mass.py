"""Two-mass closed loop with the IDA-PBC law evaluated continuously (Plant.step_continuous), no disturbance.

paper-errata 8.2 and 10 item 12. The plant has the damper b = 9 (the law is designed on b = 7; it does
not depend on b). ``u = design.u_ida(x, r=[x2*])`` with alpha = c = 0, i.e. ``u_es + u_di``.
"""

from __future__ import annotations

import numpy as np
import pytest

from rti_tube import Plant
from rti_tube.systems import two_mass_design, two_mass_spring_damper

from helpers import StaticLaw, TWO_MASS_X0, simulate

X2_STAR = 1.0
T_END, DT = 30.0, 0.025  # [s]: H_d sampled every 25 ms (1200 samples)


def _ida_law(design, x2s: float = X2_STAR) -> StaticLaw:
    return StaticLaw(lambda t, x: design.u_ida(x, r=[x2s]))


@pytest.fixture(scope="module")
def trajectory(two_mass):
    plant = Plant(two_mass.plant_model)
    plant.reset(TWO_MASS_X0)
    t, x, _ = simulate(plant, _ida_law(two_mass.design), np.zeros(0), DT, int(round(T_END / DT)))
    Hd = np.array([two_mass.design.H_d(xk, r=[X2_STAR]) for xk in x])
    return t, x, Hd


def test_H_d_never_increases(trajectory) -> None:
    t, x, Hd = trajectory
    assert t[-1] == pytest.approx(T_END)
    assert Hd[0] == pytest.approx(1.7228856917, rel=1e-9)
    # non-increasing up to integration round-off (1e-10 relative to H_d(0))
    assert np.max(np.diff(Hd)) <= 1e-10 * Hd[0]
    # and strictly decreasing overall, by many orders of magnitude
    assert Hd[-1] < 1e-6 * Hd[0]


def test_converges_to_q_star(trajectory) -> None:
    _, x, _ = trajectory
    x_star = np.array([4.0 / 3.0 * X2_STAR, X2_STAR, 0.0, 0.0])
    err = np.linalg.norm(x[-1] - x_star)
    # slowest closed-loop mode -0.2674 1/s: e^(-0.2674 * 30) ~ 3.3e-4 (paper-errata 8.2: 3.3e-4 at b = 9)
    assert err < 1e-3
    assert err == pytest.approx(3.3e-4, rel=0.1)
    # the output error decays monotonically in envelope: late errors are far below early ones
    e2 = np.abs(x[:, 1] - X2_STAR)
    assert np.max(e2[-20:]) < 1e-2 * np.max(e2[:20])


def test_printed_tuning_diverges(two_mass) -> None:
    """E1: a2 = -1 is a saddle of V_d; from x0 the loop diverges (eigenvalue +0.663 at b = 9)."""
    plant = Plant(two_mass.plant_model)
    plant.reset(TWO_MASS_X0)
    _, x, _ = simulate(plant, _ida_law(two_mass.printed), np.zeros(0), 1.0, 10)
    assert np.linalg.norm(x[-1]) > 50 * np.linalg.norm(x[0])


def test_nonlinear_spring_gives_the_same_closed_loop(two_mass) -> None:
    """paper-errata 10 item 12: with V1 = 1/2 (k10 + k11 x1^2) x1^2 the closed loop equals the linear one."""
    nl = two_mass_spring_damper(spring="nonlinear")
    d_nl = two_mass_design(nl)
    runs = []
    for model, design in ((two_mass.model, two_mass.design), (nl, d_nl)):
        plant = Plant(model.with_params(b=9.0))
        plant.reset(TWO_MASS_X0)
        _, x, _ = simulate(plant, _ida_law(design), np.zeros(0), 1.0, 30)
        runs.append(x)
    assert np.max(np.abs(runs[0] - runs[1])) <= 1e-8
    # and the open loops do differ (the identity is a property of the law, not of a trivial model)
    a_lin = two_mass.model.acceleration([1.5, 0.0], [0, 0], [0])
    a_nl = nl.acceleration([1.5, 0.0], [0, 0], [0])
    assert abs(a_lin[0] - a_nl[0]) > 0.1


def test_spring_law_mismatch_shifts_the_equilibrium(two_mass) -> None:
    """E17: the 'stiffness' plant under the 'energy' controller settles at x2 = 1.0727, not 1."""
    from scipy.optimize import fsolve

    d = two_mass_design(two_mass_spring_damper(spring="nonlinear"))
    plant = two_mass_spring_damper(spring="nonlinear", spring_law="stiffness", b=9.0)

    def static(q: np.ndarray) -> np.ndarray:
        x = np.concatenate([q, [0.0, 0.0]])
        return plant.acceleration(q, [0.0, 0.0], d.u_ida(x, r=[1.0]))

    q_eq = fsolve(static, np.array([4.0 / 3.0, 1.0]), xtol=1e-13)
    assert np.max(np.abs(static(q_eq))) < 1e-10
    # independently: mass 2 gives x1 = (k2 + k3) x2 / k2 = 4/3 x2; mass 1 then leaves the cubic
    # k11 (4/3)^3 x2^3 - 2 x2 + 2 = 0 (plant k11 x1^3 against the controller's 2 k11 x1^3)
    roots = np.roots([0.05 * (4.0 / 3.0) ** 3, 0.0, -2.0, 2.0])
    root = min(r.real for r in roots if abs(r.imag) < 1e-12 and r.real > 0)
    assert q_eq[1] == pytest.approx(root, rel=1e-10)
    assert q_eq[0] == pytest.approx(4.0 / 3.0 * root, rel=1e-10)
    # paper-errata 8.2 quotes x2 = 1.0727; the equilibrium is 1.07326. The quoted value is x2(30 s) of the
    # b = 9 closed loop from x0 (1.07267: the slow mode has not fully settled), so only 1e-3 is asserted
    assert q_eq[1] == pytest.approx(1.0727, abs=1e-3)


def test_inner_loop_approaches_the_continuous_law(two_mass, trajectory) -> None:
    """Plant.step_inner holds the law for h/n_sub: a first-order (in h/n_sub) approximation of the
    continuous loop. Checked over the first 5 s (20 periods of h = 0.25 s) against the continuous run."""
    t_ref, x_ref, _ = trajectory
    law = lambda t, x: two_mass.design.u_ida(x, r=[X2_STAR])  # noqa: E731
    worst = {}
    for n_sub in (20, 40):
        plant = Plant(two_mass.plant_model)
        plant.reset(TWO_MASS_X0)
        errs = []
        for k in range(20):
            x = plant.step_inner(law, 0.25, n_sub)
            i = int(round((k + 1) * 0.25 / DT))
            assert t_ref[i] == pytest.approx(plant.t)
            errs.append(np.max(np.abs(x - x_ref[i])))
        worst[n_sub] = max(errs)
    assert worst[20] < 5e-3  # sub-step 12.5 ms
    assert 1.7 < worst[20] / worst[40] < 2.3, worst  # first order in the hold time
