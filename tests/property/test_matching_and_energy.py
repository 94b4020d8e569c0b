"""Matching (eq. 22), the target closed loop (eq. 19) and the energy balance of H_d at random points.

paper-errata 3, 10 items 6, 9, 19. Three independent views of the same fact:

1. ``check_conditions(...)["matching"]`` (the library's own symbolic residual);
2. the PDE (22) ``G_perp (grad V - M_d M^-1 grad V_d) = 0`` evaluated numerically from the model's
   force kernel and the Jacobian of ``H_d``;
3. the open loop driven by ``u_ida`` equals the port-Hamiltonian target (19)
   ``p' = -M_d M^-1 grad_q H_d - D_d grad_p H_d`` (with the plant's own damping in ``D_d``).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import rti_tube as rt
from rti_tube.ancillary.conditions import closed_loop_damping


def _random_state(system, rng: np.random.Generator) -> np.ndarray:
    n = system.model.n
    return np.concatenate([rng.uniform(-1, 1, n) * system.q_scale, rng.uniform(-1, 1, n) * system.dq_scale])


def _grad_q_H_d(design, x: np.ndarray, r, dtil=None) -> np.ndarray:
    z = design.point(x, r=r, dtil=dtil)
    return design.kernels.H_d.jacobian(z, design.theta)[0, design.model.layout.q]


def _G(design) -> np.ndarray:
    return np.array(design.numeric(design.G_sym), dtype=np.float64)


def _pde_residual(design, q: np.ndarray, r) -> float:
    """|G_perp (grad V - M_d M^-1 grad V_d)| at q (dq = 0, dtil = 0, so grad_q H_d = grad V_d)."""
    model = design.model
    n = model.n
    grad_V = -model.momentum_rate(q, np.zeros(n), np.zeros(model.m))  # F = -grad V at rest, u = 0
    grad_Vd = _grad_q_H_d(design, np.concatenate([q, np.zeros(n)]), r)
    Gp = scipy.linalg.null_space(_G(design).T).T
    M = model.mass_matrix(q)
    v = grad_V - design.M_d_matrix(q) @ np.linalg.solve(M, grad_Vd)
    return float(np.max(np.abs(Gp @ v)) / max(1.0, np.max(np.abs(grad_V)), np.max(np.abs(grad_Vd))))


def test_matching_condition_report(system) -> None:
    rep = rt.check_conditions(system.design, n_samples=30, seed=11)
    assert rep["matching"].holds, rep["matching"].detail
    assert rep["M_d_pd"].holds


def test_pde_22_numerically(system, rng) -> None:
    for _ in range(25):
        q = rng.uniform(-1, 1, system.model.n) * system.q_scale * 2
        r = rng.uniform(-1, 1, 1) * system.r_scale
        assert _pde_residual(system.design, q, r) <= 1e-12


def test_pde_22_fails_for_the_printed_inertia_wheel(inertia_wheel, rng) -> None:
    """paper-errata 10 item 19: the literal (mixed a1 / I1) formulas do not solve the PDE."""
    res = [_pde_residual(inertia_wheel.printed, rng.uniform(-0.6, 0.6, 2), [0.0]) for _ in range(10)]
    assert max(res) > 1e-5  # relative; seven orders of magnitude above the corrected design's round-off


def test_pde_22_holds_for_both_signs_of_a2(two_mass, rng) -> None:
    """(54) solves the PDE for any a_i: the printed a2 = -1 is wrong because of the Hessian, not the PDE."""
    for a in [(1.0, -1.0, 2.0), (1.0, 0.5, 2.0), (2.0, 0.3, 1.5)]:
        d = two_mass.design.with_params(a1=a[0], a2=a[1], a3=a[2], validate=False)  # a2 = -1: a saddle (E1)
        q = rng.uniform(-2, 2, 2)
        assert _pde_residual(d, q, [rng.uniform(-1, 1)]) <= 1e-12


def _target_vs_open_loop(system, design, x: np.ndarray, r, dtil) -> tuple[np.ndarray, np.ndarray]:
    """(p' of the plant under u_ida, p' of the target (19)); the plant has the disturbance delta = dtil."""
    plant = system.plant_model
    n = plant.n
    q, dq = x[:n], x[n:]
    M = plant.mass_matrix(q)
    u = design.u_ida(x, r=r, dtil=dtil)                 # alpha = c = 0: u_es + u_adpt + u_di
    pdot = M @ plant.acceleration(q, dq, u, delta=dtil)  # constant M: p' = M q''
    Md = design.M_d_matrix(q)
    w = np.linalg.solve(Md, M @ dq)                      # grad_p H_d
    Dd, *_ = closed_loop_damping(design, plant, q)
    target = -Md @ np.linalg.solve(M, _grad_q_H_d(design, x, r, dtil)) - Dd @ w
    return pdot, target


def test_open_loop_plus_u_ida_is_the_target_closed_loop(system, rng) -> None:
    """paper-errata 10 item 9, with the plant damping (b = 9 for the two-mass system) and, for the
    inertia wheel, a disturbance force equal to the estimate (the adaptive term of eq. 32-35)."""
    for _ in range(25):
        x = _random_state(system, rng)
        r = rng.uniform(-1, 1, 1) * system.r_scale
        dtil = rng.uniform(-1, 1, system.model.n) * system.dtil_scale if system.name == "inertia_wheel" else None
        pdot, target = _target_vs_open_loop(system, system.design, x, r, dtil)
        scale = max(1.0, np.max(np.abs(target)))
        np.testing.assert_allclose(pdot, target, atol=1e-11 * scale, rtol=0)


def test_target_closed_loop_differs_for_the_printed_inertia_wheel(inertia_wheel, rng) -> None:
    worst = 0.0
    for _ in range(10):
        x = _random_state(inertia_wheel, rng)
        pdot, target = _target_vs_open_loop(inertia_wheel, inertia_wheel.printed, x, [0.0], None)
        worst = max(worst, float(np.max(np.abs(pdot - target))))
    assert worst > 1e-3


def test_u_ida_does_not_depend_on_the_damping(two_mass, rng) -> None:
    """paper-errata 3: the law does not depend on D, so a damper error only changes D_d."""
    d7 = two_mass.design
    d_other = rt.systems.two_mass_design(two_mass.model.with_params(b=2.0))
    for _ in range(5):
        x = _random_state(two_mass, rng)
        assert d7.u_ida(x, r=[0.4]) == pytest.approx(d_other.u_ida(x, r=[0.4]), rel=1e-13, abs=1e-13)


# ------------------------------------------------------------------------------ energy balance
def test_H_d_rate_is_minus_sym_D_d_quadratic_form(system, rng) -> None:
    """Along the closed loop without disturbance: dH_d/dt = -w^T sym(D_d) w (paper-errata 3, E4)."""
    d, plant = system.design, system.plant_model
    n = plant.n
    for _ in range(25):
        x = _random_state(system, rng)
        r = rng.uniform(-1, 1, 1) * system.r_scale
        ddq = plant.acceleration(x[:n], x[n:], d.u_ida(x, r=r))
        rate = d.H_d_rate(x, ddq, r=r)
        M = plant.mass_matrix(x[:n])
        w = np.linalg.solve(d.M_d_matrix(), M @ x[n:])
        Dd, *_ = closed_loop_damping(d, plant, x[:n])
        expected = -w @ (0.5 * (Dd + Dd.T)) @ w
        assert rate == pytest.approx(expected, rel=1e-9, abs=1e-12 * max(1.0, abs(expected)))
        # and H_d_rate is the chain rule of H_d's own Jacobian
        z = d.point(x, r=r, ddq=ddq)
        J = d.kernels.H_d.jacobian(z, d.theta)[0]
        lay = plant.layout
        chain = J[lay.q] @ x[n:] + J[lay.dq] @ ddq
        assert rate == pytest.approx(chain, rel=1e-9, abs=1e-12 * max(1.0, abs(chain)))


def test_two_mass_H_d_never_increases_pointwise(two_mass, rng) -> None:
    """sym(D_d) > 0 at b = 9, so dH_d/dt <= 0 at every state (and < 0 unless p = 0)."""
    d, plant = two_mass.design, two_mass.plant_model
    rates = []
    for _ in range(200):
        x = _random_state(two_mass, rng) * 3
        ddq = plant.acceleration(x[:2], x[2:], d.u_ida(x, r=[1.0]))
        rates.append(d.H_d_rate(x, ddq, r=[1.0]))
    assert max(rates) < 0.0


def test_inertia_wheel_sym_D_d_is_indefinite(inertia_wheel) -> None:
    """paper-errata 5.3 / 9.6: with b1 = 0.02, sym(D_d) has the eigenvalue -3.4e-5: report, do not assume."""
    rep = rt.check_conditions(inertia_wheel.design)
    assert not rep["sym_D_d_pd"].holds
    assert rep["sym_D_d_pd"].value[0] == pytest.approx(-3.396229e-05, rel=1e-5)
