"""The inertia-wheel ancillary law with the plant's friction, and the sampled-data tube (docs/decisions.md F1, F2)."""

from __future__ import annotations

import numpy as np
import pytest

import rti_tube as rt
from rti_tube.ancillary.sampled_tube import energy_growth, energy_hessian, sampled_loop, sampled_tube

H_IWP = 0.00125


@pytest.fixture(scope="module")
def iwp() -> tuple[rt.SymbolicModel, rt.IdaPbcDesign]:
    model = rt.systems.inertia_wheel_pendulum()      # Table 1: b1 = b2 = 0.02, the plant's friction
    return model, rt.systems.inertia_wheel_design(model)


def test_default_iwp_design_is_stable_with_the_plant_friction_and_under_the_zoh(iwp) -> None:
    model, d = iwp
    assert model.param("b1") == 0.02 and model.param("b2") == 0.02
    A_cl, A_ol, B, K = rt.linearize_closed_loop(d, model)
    ev = np.linalg.eigvals(A_cl)
    assert np.max(ev.real) < -3.0                                   # -3.73 (F1)
    assert rt.zoh_spectral_radius(A_ol, B, K, H_IWP) < 1.0           # 0.9953
    # the paper's tuning is unstable on both counts (E18)
    dp = rt.systems.inertia_wheel_design(model, tuning="paper")
    A_cl, A_ol, B, K = rt.linearize_closed_loop(dp, model)
    assert np.max(np.linalg.eigvals(A_cl).real) == pytest.approx(1.71399, rel=1e-4)
    assert rt.zoh_spectral_radius(A_ol, B, K, H_IWP) > 18.0


def test_no_iwp_design_makes_H_d_non_increasing_with_pendulum_friction(iwp) -> None:
    """F1: the unactuated matching row forces sym(D_d)_11 = b1 I2 (m1 - m2), and a strict minimum needs m1 < m2."""
    model, d = iwp
    rng = np.random.default_rng(7)
    p = model.params
    for _ in range(12):
        m1 = float(10 ** rng.uniform(-1, 0.5))
        psi = m1 * p["a1"] / (p["a1"] + p["a2"]) * (1 + float(10 ** rng.uniform(-2, 1)))   # m2 > m1: a strict minimum
        m2 = m1 * p["a2"] / (p["a1"] + p["a2"]) + psi
        m3 = float(m2**2 / m1 * (1 + 10 ** rng.uniform(-1, 1)))     # M_d positive definite
        di = rt.systems.inertia_wheel_design(model, m1=m1, m3=m3, psi=psi, k_p=float(10 ** rng.uniform(0, 2)),
                                             k_v=float(10 ** rng.uniform(-3, 0)))
        Dd = rt.check_conditions(di, plant=model)["sym_D_d_pd"].data["D_d"]
        assert 0.5 * (Dd + Dd.T)[0, 0] == pytest.approx(model.param("b1") * p["a2"] * (m1 - m2), rel=1e-9)
        assert 0.5 * (Dd + Dd.T)[0, 0] < 0.0
    # so H_d grows along the default design's friction loop too, sampled or not
    P_H = energy_hessian(d)
    for n_sub in (1, 10):
        F = sampled_loop(d, model, H_IWP, n_sub)[0]
        assert energy_growth(F, P_H, 1) > 1.03 and energy_growth(F, P_H, 40) > 2.7


def test_the_sampled_tube_function_contracts_along_the_sampled_loop(iwp) -> None:
    """W = (x - x*)^T P (x - x*), P >= P_H a Lyapunov matrix of the sampled friction loop, shrinks every step."""
    model, d = iwp
    tube = sampled_tube(d, H_IWP)
    F = sampled_loop(d, model, H_IWP)[0]
    growth = [energy_growth(F, tube.P, k) for k in (1, 5, 10, 20, 40)]
    assert all(g < 1.0 for g in growth) and growth[-1] < 0.9
    assert tube.contracts and tube.a == pytest.approx(np.sqrt(growth[0]), rel=1e-9)
    assert np.min(np.linalg.eigvalsh(tube.P - tube.P_H)) > -1e-9 * np.max(np.abs(tube.P))   # P >= P_H
    # two-mass at h = 0.25 s: one ZOH step raises H_d (paper-errata 13), the tube function does not
    m2 = rt.systems.two_mass_spring_damper()
    d2 = rt.systems.two_mass_design(m2)
    F2 = sampled_loop(d2, m2.with_params(b=9.0), 0.25, r=[1.0])[0]
    assert energy_growth(F2, energy_hessian(d2, r=[1.0]), 1) == pytest.approx(1.0024, abs=2e-4)
    t2 = sampled_tube(d2, 0.25, plants=[m2.with_params(b=9.0), m2.with_params(b=11.0)], r=[1.0])
    assert t2.contracts and all(energy_growth(F2, t2.P, k) < 1.0 for k in (1, 5, 10))


def test_the_width_update_holds_on_the_true_two_mass_plant_with_a_bounded_matched_disturbance() -> None:
    """The two-mass plant is linear: r_{k+1} <= a r_k + b_matched eps holds exactly for any force |delta_0| <= eps."""
    model = rt.systems.two_mass_spring_damper()
    design = rt.systems.two_mass_design(model)
    plant_model = model.with_params(b=9.0)
    tube = sampled_tube(design, 0.25, plants=[plant_model], r=[1.0])
    xs = np.concatenate([design.q_star(r=[1.0]), np.zeros(2)])
    eps = 0.3
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(25):
        x = xs + rng.normal(0.0, 0.3, 4)
        for _ in range(6):
            d0 = float(rng.uniform(-eps, eps))
            plant = rt.Plant(plant_model, delta=np.array([-d0, 0.0]), integrator="DOP853")  # force on mass 1
            plant.reset(x)
            u = design.u_ida(x, r=[1.0])                            # the ancillary law, held over h
            x_next = plant.step(u, 0.25)
            bound = tube.a * tube.width(x, xs) + tube.b_matched * eps
            worst = max(worst, tube.width(x_next, xs) / bound)
            x = x_next
    assert worst <= 1.0 + 1e-6
