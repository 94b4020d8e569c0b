"""Inertia-wheel pendulum (Sect. 5.2): the numbers of paper-errata 9 and 10 items 17-20, 22, 23.

Expected values come from the checked mathematics (docs/paper-errata.md); where a formula is written here it is recomputed from
Table 1, never read back from the library's derived parameters.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import rti_tube as rt
from rti_tube.ancillary.conditions import linearize_closed_loop, zoh_spectral_radius
from rti_tube.systems import inertia_wheel_design, max_tube_width, paper_disturbance
from rti_tube.systems.inertia_wheel import TABLE_1

from helpers import INERTIA_WHEEL_X0

T1 = TABLE_1
A1 = T1["m_p"] * T1["l_c1"] ** 2 + T1["m_w"] * T1["l"] ** 2 + T1["I_p"]
A2 = T1["I_w"]
A3 = T1["g"] * (T1["m_p"] * T1["l_c1"] + T1["m_w"] * T1["l"])
I1 = A1 + A2
M1, M3, PSI, KP, KV = 0.4, 5.0, 1.0, 2.0, 0.8
M2 = M1 * A2 / I1 + PSI
DET_M = A1 * A2
G0 = -PSI * I1 / ((M1 - M2) * A2)
G2 = A3 * (M2 - M3) / (M1 - M2)
G3 = A1 * (M1 * M3 - M2**2) / (M1 - M2)


# -------------------------------------------------------------------------------- item 17
def test_model_constants(inertia_wheel) -> None:
    m = inertia_wheel.model
    assert A1 == pytest.approx(9.888668956e-3, rel=1e-9)
    assert A3 == pytest.approx(4.446355032e-1, rel=1e-9)
    assert m.param("a1") == pytest.approx(9.888668956e-3, rel=1e-9)
    assert m.param("a2") == pytest.approx(2.495e-3, rel=1e-12)
    assert m.param("a3") == pytest.approx(0.4446355032, rel=1e-9)
    M = m.mass_matrix([0.3, -1.0])
    np.testing.assert_allclose(M, [[I1, A2], [A2, A2]], rtol=1e-13)  # E10: M11 = a1 + a2
    assert np.linalg.det(M) == pytest.approx(2.467222904522e-5, rel=1e-9)
    assert np.linalg.det(M) == pytest.approx(m.param("a1") * m.param("a2"), rel=1e-10)


def test_gravity_sign_upright(inertia_wheel) -> None:
    """E9: V = a3 cos q1, so gravity accelerates the pendulum away from the upright q1 = 0."""
    m = inertia_wheel.model
    F = m.momentum_rate([0.2, 0.0], [0.0, 0.0], [0.0])  # -grad V at rest
    np.testing.assert_allclose(F, [A3 * math.sin(0.2), 0.0], rtol=1e-13)
    assert m.acceleration([0.2, 0.0], [0.0, 0.0], [0.0])[0] > 0


# -------------------------------------------------------------------------------- item 18
def test_design_constants(inertia_wheel) -> None:
    d = inertia_wheel.design
    assert M2 == pytest.approx(1.0805900096, rel=1e-9)
    for name, mine, seed in (("m2", M2, 1.0805900096), ("gamma0", G0, 7.2927817058),
                             ("gamma2", G2, 2.5605853873), ("gamma3", G3, -1.2093313976e-2)):
        assert d.param(name) == pytest.approx(seed, rel=1e-9), name
        assert d.param(name) == pytest.approx(mine, rel=1e-12), name
    assert M1 * M3 - M2**2 == pytest.approx(0.832325231, rel=1e-8)
    Md = d.M_d_matrix()
    np.testing.assert_allclose(Md, DET_M * np.array([[M1, M2], [M2, M3]]), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.eigvalsh(Md), [3.91806e-6, 1.29312e-4], rtol=1e-5)
    # the second form of gamma3 in paper-errata 9.2
    g3_alt = A2 * (M2 - M3) * G0 + (M3 * I1 - M2 * A2)
    assert g3_alt == pytest.approx(G3, rel=1e-10)


def test_printed_reading_constants(inertia_wheel) -> None:
    """paper-errata 9.2: the printed m2 = -0.4 a2/(a1+a2) + psi = 0.9194098; gamma2 = 3.493147."""
    dp = inertia_wheel.printed
    assert dp.param("m2") == pytest.approx(0.9194098, abs=5e-7)
    assert dp.param("gamma2") == pytest.approx(3.493147, abs=5e-7)


# -------------------------------------------------------------------------------- item 19
def test_matching_corrected_vs_printed(inertia_wheel) -> None:
    rep = rt.check_conditions(inertia_wheel.design, n_samples=30, seed=3)
    assert rep["matching"].holds
    assert np.max(rep["matching"].value) <= 1e-10
    rep_p = rt.check_conditions(inertia_wheel.printed, n_samples=30, seed=3)
    assert not rep_p["matching"].holds
    assert rep_p["matching"].value[1] > 1e-2  # the G_perp part, i.e. the PDE (22) itself, is violated


# -------------------------------------------------------------------------------- item 20
def test_u_es_u_adpt_and_s(inertia_wheel, rng) -> None:
    d = inertia_wheel.design
    lay = d.model.layout
    for _ in range(10):
        x = np.concatenate([rng.uniform(-0.6, 0.6, 2), rng.uniform(-1, 1, 2)])
        r = rng.uniform(-0.5, 0.5)
        dt = rng.uniform(-0.2, 0.2, 2)
        q1s = math.asin(dt[0] / A3)
        t = d.terms(x, r=[r], dtil=dt)
        ues = G2 * math.sin(x[0]) - KP * G3 * (x[1] - r + G0 * (x[0] - q1s))
        assert t["u_es"][0] == pytest.approx(ues, rel=1e-10, abs=1e-12)
        assert t["u_adpt"][0] == pytest.approx(dt[1] - dt[0] * (M2 - M3) / (M1 - M2), rel=1e-10, abs=1e-12)
        np.testing.assert_allclose(d.q_star(r=[r], dtil=dt), [q1s, r], rtol=1e-13, atol=1e-15)
    # s = -603.04245 q1' - 82.69032 q2'
    J = d.kernels.s.jacobian(d.point(INERTIA_WHEEL_X0), d.theta)[0, lay.dq]
    np.testing.assert_allclose(J, [-603.04245, -82.69032], rtol=1e-7)
    # closed form (m1 p2 - m2 p1)/(det M (m1 m3 - m2^2))
    p = d.model.momentum(INERTIA_WHEEL_X0[:2], INERTIA_WHEEL_X0[2:])
    s_formula = (M1 * p[1] - M2 * p[0]) / (DET_M * (M1 * M3 - M2**2))
    assert d.passive_output(INERTIA_WHEEL_X0)[0] == pytest.approx(s_formula, rel=1e-12)


def test_numbers_at_x0(inertia_wheel) -> None:
    """paper-errata 9.6: s0 = -121.891, u_di(0) = 97.51 N m (kv = 0.8)."""
    d = inertia_wheel.design
    assert d.passive_output(INERTIA_WHEEL_X0)[0] == pytest.approx(-121.891, abs=5e-4)
    assert d.terms(INERTIA_WHEEL_X0)["u_di"][0] == pytest.approx(97.51, abs=5e-3)


# -------------------------------------------------------------------------------- item 22
def test_normalised_potential_and_tube_bound(inertia_wheel) -> None:
    d = inertia_wheel.design
    lay = d.model.layout
    delta = paper_disturbance(inertia_wheel.model)
    qs = d.q_star(r=[0.0], dtil=delta)
    assert qs[0] == pytest.approx(0.5251272151, rel=1e-9)
    z = d.point(np.concatenate([qs, [0.0, 0.0]]), r=[0.0], dtil=delta)
    assert d.kernels.H_d.value(z, d.theta)[0] == pytest.approx(0.0, abs=1e-12)   # V'_d(q*) = 0
    np.testing.assert_allclose(d.kernels.H_d.jacobian(z, d.theta)[0, lay.q], 0.0, atol=1e-10)  # grad V'_d(q*) = 0
    # un-normalised (57): V_d(q*) = a3/((m1 - m2) I2) = -261.8472502
    dn = inertia_wheel_design(inertia_wheel.model, tuning="paper", normalize=False)
    assert dn.H_d(np.zeros(4)) == pytest.approx(-261.8472502, rel=1e-9)
    assert dn.H_d(np.zeros(4)) == pytest.approx(A3 / ((M1 - M2) * A2), rel=1e-12)
    # the paper's printed H_d(x0) = -261.126 is the corrected (m2 = 1.0806) but un-normalised value
    assert dn.H_d(INERTIA_WHEEL_X0) == pytest.approx(-261.126, abs=5e-4)
    assert max_tube_width(d) == pytest.approx(523.6945004, rel=1e-9)
    assert max_tube_width(d) == pytest.approx(2 * A3 / ((M2 - M1) * A2), rel=1e-12)
    assert d.H_d(INERTIA_WHEEL_X0) == pytest.approx(0.7209877658, rel=1e-9)


def test_strict_minimizer_hessian(inertia_wheel) -> None:
    """Hessian of V'_d at q* = 0: [[368.2166, 14.5856], [14.5856, 2]], eigenvalues {1.42001, 368.797}."""
    d = inertia_wheel.design
    lay = d.model.layout
    rep = rt.check_conditions(d)
    assert rep["strict_minimizer"].holds
    np.testing.assert_allclose(rep["strict_minimizer"].value, [1.42001, 368.797], rtol=2e-6)
    z = d.point(np.zeros(4))
    H = np.zeros((2, 2))
    for j in range(2):
        zp, zm = z.copy(), z.copy()
        zp[j] += 1e-5
        zm[j] -= 1e-5
        H[:, j] = (d.kernels.H_d.jacobian(zp, d.theta)[0, lay.q] - d.kernels.H_d.jacobian(zm, d.theta)[0, lay.q]) / 2e-5
    np.testing.assert_allclose(H, [[368.2166, 14.5856], [14.5856, 2.0]], atol=5e-5)
    # closed form: V_d = a3 cos q1/((m1-m2) I2) + kp/2 (q2 + gamma0 q1)^2
    np.testing.assert_allclose(H, [[-A3 / ((M1 - M2) * A2) + KP * G0**2, KP * G0], [KP * G0, KP]], rtol=1e-7)


def test_proposition_2_conditions_are_reported_not_met(inertia_wheel) -> None:
    """paper-errata 5.3: with gamma = 3.5, mu = 1, kv = 0.8, b = 0.02 the printed (37a) has eigenvalues
    {-0.2501, 2.554}, (37b) {-0.2501, -0.2459}; the Young-type condition fails too. Reported, not met."""
    rep = rt.check_conditions(inertia_wheel.design, Gamma=3.5 * np.eye(2), mu=1.0)
    np.testing.assert_allclose(rep["eq37a"].value, [-0.2501, 2.554], atol=5e-4)
    np.testing.assert_allclose(rep["eq37b"].value, [-0.2501, -0.2459], atol=5e-5)
    assert not rep["eq37a"].holds and not rep["eq37b"].holds and not rep["young"].holds


# ---------------------------------------------------------------------------- disturbance
def test_paper_disturbance_readings(inertia_wheel) -> None:
    m, d = inertia_wheel.model, inertia_wheel.design
    delta = paper_disturbance(m)
    np.testing.assert_allclose(delta, [0.22290604, 0.04491], rtol=1e-7)
    np.testing.assert_allclose(delta, np.array([[I1, A2], [A2, A2]]) @ [18.0, 0.0], rtol=1e-13)
    assert delta[0] / A3 == pytest.approx(0.50132308, rel=1e-7)
    assert d.q_star(r=[0.0], dtil=delta)[0] == pytest.approx(0.52512722, rel=1e-8)
    t = d.terms(INERTIA_WHEEL_X0, dtil=delta)
    assert t["u_adpt"][0] == pytest.approx(-1.23877056, rel=1e-8)
    assert KP * G3 * G0 * d.q_star(dtil=delta)[0] == pytest.approx(-9.2626e-2, abs=5e-6)
    # the force reading: 18 N m is 40.5 x the largest gravity torque, no equilibrium (q* is clipped)
    force = paper_disturbance(m, level="force")
    np.testing.assert_allclose(force, [18.0, 0.0])
    assert force[0] / A3 == pytest.approx(40.48, abs=5e-3)
    assert d.q_star(dtil=force)[0] == pytest.approx(math.asin(0.99), rel=1e-13)


# -------------------------------------------------------------------------------- item 23
def test_closed_loop_eigenvalues_with_friction(inertia_wheel) -> None:
    A_cl, A_ol, B, K = linearize_closed_loop(inertia_wheel.design, inertia_wheel.model)
    ev = np.linalg.eigvals(A_cl)
    ev = ev[np.argsort(ev.real)]
    assert ev[0].real == pytest.approx(-15598.4, rel=1e-4)
    osc = ev[np.abs(ev.imag) > 1.0]
    assert len(osc) == 2
    np.testing.assert_allclose(np.sort_complex(osc), [1.71399 - 8.57138j, 1.71399 + 8.57138j], rtol=1e-4)
    slow = ev[(np.abs(ev.imag) < 1.0) & (np.abs(ev.real) < 1.0)]
    assert len(slow) == 1
    # the checked mathematics (docs/paper-errata.md) quotes the slow mode as -3.70e-4; this library's linearization and an independent
    # finite-difference linearization of the nonlinear closed loop (test_linearization_by_finite_differences)
    # both give -3.6573e-4, so only the sign and the magnitude class are asserted here.
    assert -3.8e-4 <= slow[0].real <= -3.6e-4
    assert np.max(ev.real) > 0  # E18: the pendulum friction b1 destabilises the continuous closed loop
    assert zoh_spectral_radius(A_ol, B, K, 0.0013) == pytest.approx(19.075, abs=1e-2)


def test_closed_loop_without_friction_is_stable(inertia_wheel) -> None:
    plant = inertia_wheel.model.with_params(b1=0.0, b2=0.0)
    A_cl, *_ = linearize_closed_loop(inertia_wheel.design, plant)
    ev = np.linalg.eigvals(A_cl)
    assert np.max(ev.real) < 0
    # paper-errata 9.6: {-15582.9, -0.00441 +- 8.74674j, -3.70e-4 (here -3.656e-4)}
    assert np.min(ev.real) == pytest.approx(-15582.9, rel=1e-5)
    osc = np.sort_complex(ev[np.abs(ev.imag) > 1.0])
    np.testing.assert_allclose(osc.imag, [-8.74674, 8.74674], rtol=1e-5)
    np.testing.assert_allclose(osc.real, [-0.00441, -0.00441], atol=1e-5)
    # the damping-injection rate kv m1/(det M (m1 m3 - m2^2)) = 15582.9 1/s (to leading order)
    assert KV * M1 / (DET_M * (M1 * M3 - M2**2)) == pytest.approx(-np.min(ev.real), rel=1e-5)
    # only b1 destabilises: b2 alone is harmless
    A_b2, *_ = linearize_closed_loop(inertia_wheel.design, inertia_wheel.model.with_params(b1=0.0))
    assert np.max(np.linalg.eigvals(A_b2).real) < 0


@pytest.mark.parametrize("b1", [0.0, 0.02])
def test_linearization_by_finite_differences(inertia_wheel, b1: float) -> None:
    """An independent linearization: central differences of the nonlinear closed-loop vector field."""
    plant = inertia_wheel.model.with_params(b1=b1)
    d = inertia_wheel.design

    def f(x: np.ndarray) -> np.ndarray:
        u = d.u_ida(x)  # exact law, alpha = c = 0: u_es + u_di
        return np.concatenate([x[2:], plant.acceleration(x[:2], x[2:], u)])

    A = np.zeros((4, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = 1e-6
        A[:, j] = (f(e) - f(-e)) / 2e-6
    A_cl, *_ = linearize_closed_loop(d, plant)
    np.testing.assert_allclose(A, A_cl, rtol=1e-6, atol=1e-6 * np.max(np.abs(A_cl)))
    ev = np.linalg.eigvals(A)
    slow = ev[(np.abs(ev.imag) < 1.0) & (np.abs(ev.real) < 1.0)]
    assert slow[0].real == pytest.approx(-3.657e-4, rel=2e-3)
