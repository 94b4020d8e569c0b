"""Two-mass-spring-damper (Sect. 5.1): the numbers of paper-errata 8 and 10 items 5, 7, 8, 10, 11, 12.

State convention of the library: x = (q, dq) = (x1, x2, x1', x2'); the paper's (53) uses
(x1, x1', x2, x2') -- ``helpers.PAPER_TO_LIB`` converts.
"""

from __future__ import annotations

import numpy as np
import pytest

import rti_tube as rt
from rti_tube.ancillary.conditions import closed_loop_damping, linearize_closed_loop, zoh_spectral_radius
from rti_tube.systems import two_mass_design, two_mass_spring_damper

from helpers import PAPER_TO_LIB, TWO_MASS_X0

P = dict(m1=1.0, m2=3.0, k1=5.0, k2=3.0, k3=1.0)


def paper_A_B(b: float) -> tuple[np.ndarray, np.ndarray]:
    """(53) written out from the paper, in the paper's state order (x1, x1', x2, x2')."""
    m1, m2, k1, k2, k3 = P["m1"], P["m2"], P["k1"], P["k2"], P["k3"]
    A = np.array([
        [0, 1, 0, 0],
        [-(k1 + k2) / m1, -b / m1, k2 / m1, b / m1],
        [0, 0, 0, 1],
        [k2 / m2, b / m2, -(k2 + k3) / m2, -b / m2],
    ])
    B = np.array([[0.0], [1.0 / m1], [0.0], [0.0]])
    return A, B


# --------------------------------------------------------------------------------- item 5
@pytest.mark.parametrize("b", [7.0, 9.0])
def test_state_space_matches_eq53(two_mass, rng, b: float) -> None:
    model = two_mass.model.with_params(b=b)
    A, B = paper_A_B(b)
    perm = PAPER_TO_LIB  # x_lib = x_paper[perm]
    A_lib = A[np.ix_(perm, perm)]
    B_lib = B[perm]
    # linearization machinery (exact Jacobians of the residual)
    _, A_ol, B_ol, _ = linearize_closed_loop(two_mass.design, model, r=[0.3])
    np.testing.assert_allclose(A_ol, A_lib, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(B_ol, B_lib, rtol=1e-13, atol=1e-13)
    # and the nonlinear acceleration itself, at random states and inputs
    for _ in range(5):
        x = rng.uniform(-2, 2, 4)
        u = rng.uniform(-2, 2, 1)
        ddq = model.acceleration(x[:2], x[2:], u)
        xdot = np.concatenate([x[2:], ddq])
        np.testing.assert_allclose(xdot, A_lib @ x + B_lib @ u, rtol=1e-12, atol=1e-12)


def test_open_loop_eigenvalues(two_mass) -> None:
    """paper-errata 8.1: -8.408, -0.660, -0.1325 +- 1.1680j at b = 7."""
    A, _ = paper_A_B(7.0)
    _, A_ol, _, _ = linearize_closed_loop(two_mass.design, two_mass.model, r=[0.0])
    ev = np.sort_complex(np.linalg.eigvals(A_ol))
    np.testing.assert_allclose(ev, np.sort_complex(np.array([-8.408, -0.660, -0.1325 + 1.1680j, -0.1325 - 1.1680j])),
                               atol=1e-3)
    np.testing.assert_allclose(ev, np.sort_complex(np.linalg.eigvals(A)), atol=1e-10)


# --------------------------------------------------------------------------------- item 7
@pytest.mark.parametrize("tuning, hess, minimizer", [("corrected", (3.0, 6.0), True), ("printed", (-3.0, 6.0), False)])
def test_q_star_hessian(two_mass, tuning: str, hess: tuple[float, float], minimizer: bool) -> None:
    design = two_mass.design if tuning == "corrected" else two_mass.printed
    x2s = 0.7
    qs = design.q_star(r=[x2s])
    np.testing.assert_allclose(qs, [4.0 / 3.0 * x2s, x2s], rtol=1e-14)
    rep = rt.check_conditions(design, r=[x2s])
    np.testing.assert_allclose(np.sort(rep["strict_minimizer"].value), hess, rtol=1e-10)
    assert rep["strict_minimizer"].holds is minimizer
    # independently: gradient of H_d at (q*, 0) is zero, V'_d(q*) = 0 and the Hessian by finite differences
    lay = design.model.layout
    z = design.point(np.concatenate([qs, [0.0, 0.0]]), r=[x2s])
    assert design.kernels.H_d.value(z, design.theta)[0] == pytest.approx(0.0, abs=1e-13)
    grad = design.kernels.H_d.jacobian(z, design.theta)[0, lay.q]
    np.testing.assert_allclose(grad, 0.0, atol=1e-12)
    H = np.zeros((2, 2))
    for j in range(2):
        zp, zm = z.copy(), z.copy()
        zp[j] += 1e-4
        zm[j] -= 1e-4
        H[:, j] = (design.kernels.H_d.jacobian(zp, design.theta)[0, lay.q]
                   - design.kernels.H_d.jacobian(zm, design.theta)[0, lay.q]) / 2e-4
    np.testing.assert_allclose(H, np.diag(hess), atol=1e-8)  # E2: the Hessian is diagonal


# --------------------------------------------------------------------------------- item 8
def test_numbers_at_x0(two_mass) -> None:
    d = two_mass.design
    x0 = TWO_MASS_X0
    r = [1.0]
    q0 = np.concatenate([x0[:2], [0.0, 0.0]])
    assert d.H_d(q0, r=r) == pytest.approx(1.0416666667, rel=1e-9)  # V_d(x0)
    assert d.H_d(x0, r=r) == pytest.approx(1.7228856917, rel=1e-9)
    assert d.passive_output(x0)[0] == pytest.approx(1.6507, rel=1e-12)
    t = d.terms(x0, r=r)
    assert t["u_es"][0] == pytest.approx(3.5, rel=1e-12)
    assert t["u_di"][0] == pytest.approx(-1.6507, rel=1e-12)
    assert t["u_adpt"][0] == 0.0
    assert d.u_ida(x0, r=r)[0] == pytest.approx(3.5 - 1.6507, rel=1e-12)


def test_closed_forms_of_eq55(two_mass, rng) -> None:
    """u_es = 5x1 - x2 + 2x2*, s = 2x1' + 3x2', V_d = 3x1^2/2 - 4x1x2* + 3x2^2 - 6x2x2* + 17x2*^2/3 (a = (1,1,2));
    the printed a2 = -1 gives u_es = 11x1 - 5x2 - 2x2*, s = 2x1' - 3x2'."""
    d, dp = two_mass.design, two_mass.printed
    for _ in range(10):
        x = rng.uniform(-2, 2, 4)
        xs = rng.uniform(-1.5, 1.5)
        x1, x2, v1, v2 = x
        t = d.terms(x, r=[xs])
        assert t["u_es"][0] == pytest.approx(5 * x1 - x2 + 2 * xs, rel=1e-12, abs=1e-12)
        assert d.passive_output(x)[0] == pytest.approx(2 * v1 + 3 * v2, rel=1e-12, abs=1e-12)
        Vd = 1.5 * x1**2 - 4 * x1 * xs + 3 * x2**2 - 6 * x2 * xs + 17 * xs**2 / 3
        assert d.H_d(np.array([x1, x2, 0, 0]), r=[xs]) == pytest.approx(Vd, rel=1e-11, abs=1e-12)
        tp = dp.terms(x, r=[xs])
        assert tp["u_es"][0] == pytest.approx(11 * x1 - 5 * x2 - 2 * xs, rel=1e-12, abs=1e-12)
        assert dp.passive_output(x)[0] == pytest.approx(2 * v1 - 3 * v2, rel=1e-12, abs=1e-12)
        # general (55) with the design's a_i and model's k_i, m_i
        a1, a2, a3 = 1.0, 1.0, 2.0
        m1, m2, k1, k2, k3, kv = P["m1"], P["m2"], P["k1"], P["k2"], P["k3"], 1.0
        ues = k1 * x1 + k2 * (x1 - x2) + a1 * (k2 * xs - k2 * x1 + k3 * xs) / a2 + a2 * (k2 + k3) * (x2 - xs) / a3
        udi = -kv * (a3 * m1 * v1 + a2 * m2 * v2) / (a1 * a3 - a2**2)
        assert t["u_es"][0] == pytest.approx(ues, rel=1e-12, abs=1e-12)
        assert t["u_di"][0] == pytest.approx(udi, rel=1e-12, abs=1e-12)


def test_linear_gain_of_u_ida(two_mass) -> None:
    """Gain of u_ida on (x1, x1', x2, x2') is [5, -2, -1, -3] (paper-errata 8.2)."""
    _, _, _, K = linearize_closed_loop(two_mass.design, two_mass.plant_model, r=[1.0])
    np.testing.assert_allclose(K[0][np.argsort(PAPER_TO_LIB)], [5.0, -2.0, -1.0, -3.0], rtol=1e-13)


# -------------------------------------------------------------------------------- item 10
@pytest.mark.parametrize("b, det, eig, kappa", [
    (7.0, 11.6666666667, (0.47885727, 21.52114273), 0.1166666667),
    (9.0, 15.0, (0.46301363, 27.53698637), 0.15),
])
def test_sym_D_d(two_mass, b: float, det: float, eig: tuple[float, float], kappa: float) -> None:
    plant = two_mass.model.with_params(b=b)
    Dd, GkG, DMM, G = closed_loop_damping(two_mass.design, plant)
    # E3/E4 closed form of D_d (not symmetric) with a = (1, 1, 2), kv = 1
    a1, a2, a3, kv, m1, m2 = 1.0, 1.0, 2.0, 1.0, P["m1"], P["m2"]
    expected = np.array([[kv + b * (a1 / m1 + a2 / m2), -b * (a2 / m1 + a3 / m2)],
                         [-b * (a1 / m1 + a2 / m2), b * (a2 / m1 + a3 / m2)]])
    np.testing.assert_allclose(Dd, expected, rtol=1e-13)
    assert not np.allclose(Dd, Dd.T)  # E4: D_d is not symmetric
    assert np.linalg.det(Dd) == pytest.approx(det, rel=1e-9)
    assert np.linalg.det(Dd) == pytest.approx(kv * b * (a2 / m1 + a3 / m2), rel=1e-12)  # E3
    assert np.linalg.det(Dd) != pytest.approx(kv * b * (a2 + a3) / m2, rel=1e-3)     # the printed formula
    np.testing.assert_allclose(np.linalg.eigvalsh(0.5 * (Dd + Dd.T)), eig, rtol=1e-6)
    rep = rt.check_conditions(two_mass.design, plant=plant, r=[1.0])
    assert rep["sym_D_d_pd"].holds
    np.testing.assert_allclose(rep["sym_D_d_pd"].value, eig, rtol=1e-6)
    assert rep["inside_tube"].value[1] == pytest.approx(kappa, rel=1e-8)
    # kappa_min independently: with G G^T = diag(1, 0), sym(kappa G G^T + S) >= 0 iff kappa >= S12^2/S22 - S11
    S = 0.5 * (DMM + DMM.T)
    assert S[1, 1] > 0
    assert S[0, 1] ** 2 / S[1, 1] - S[0, 0] == pytest.approx(kappa, rel=1e-9)
    # sym(D M^-1 M_d) alone is indefinite (paper-errata 3): physical damping can inject energy into H_d
    assert np.min(np.linalg.eigvalsh(S)) < 0


def test_sym_D_M_Md_eigenvalues_b7(two_mass) -> None:
    """paper-errata 8.2: eig sym(D M^-1 M_d) = {-0.0646, 21.06} at b = 7."""
    _, _, DMM, _ = closed_loop_damping(two_mass.design, two_mass.model)
    ev = np.linalg.eigvalsh(0.5 * (DMM + DMM.T))
    assert ev[0] == pytest.approx(-0.0646, abs=5e-5)  # quoted to the digits given
    assert ev[1] == pytest.approx(21.06, abs=5e-3)


def test_printed_tuning_sym_D_d(two_mass) -> None:
    """a2 = -1: det D_d = -7/3, eig sym(D_d) = {-2.5, 5.83}: not positive definite."""
    Dd, *_ = closed_loop_damping(two_mass.printed, two_mass.model)
    assert np.linalg.det(Dd) == pytest.approx(-7.0 / 3.0, rel=1e-12)
    np.testing.assert_allclose(np.linalg.eigvalsh(0.5 * (Dd + Dd.T)), [-2.5, 5.8333333333], rtol=1e-9)
    assert not rt.check_conditions(two_mass.printed, r=[1.0])["sym_D_d_pd"].holds


def test_kappa_min_via_with_params(two_mass) -> None:
    """model.with_params(b=9.0) reaches the design checks: kappa_min scales with b."""
    k9 = rt.check_conditions(two_mass.design, plant=two_mass.model.with_params(b=9.0))["inside_tube"].value[1]
    k7 = rt.check_conditions(two_mass.design, plant=two_mass.model)["inside_tube"].value[1]
    assert k9 / k7 == pytest.approx(9.0 / 7.0, rel=1e-8)
    # alpha c = kv - kappa_min is the largest inside-tube-admissible product (E5)
    rep_ok = rt.check_conditions(two_mass.design, plant=two_mass.plant_model, alpha=0.84, c=1.0)
    rep_bad = rt.check_conditions(two_mass.design, plant=two_mass.plant_model, alpha=0.86, c=1.0)
    assert rep_ok["inside_tube"].holds and not rep_bad["inside_tube"].holds
    assert rep_bad["kv_ge_alpha_c"].holds  # the paper's kv >= alpha c does not imply it


# -------------------------------------------------------------------------------- item 11
def test_closed_loop_eigenvalues_b9(two_mass) -> None:
    A_cl, A_ol, B, K = linearize_closed_loop(two_mass.design, two_mass.plant_model, r=[1.0])
    ev = np.sort_complex(np.linalg.eigvals(A_cl))
    expected = np.sort_complex(np.array([-12.5304, -0.2674, -0.6011 + 0.4853j, -0.6011 - 0.4853j]))
    np.testing.assert_allclose(ev, expected, atol=1e-4)
    # independent: (53) at b = 9 closed with the the checked mathematics' gain [5, -2, -1, -3] (paper order)
    A, Bp = paper_A_B(9.0)
    ev_paper = np.sort_complex(np.linalg.eigvals(A + Bp @ np.array([[5.0, -2.0, -1.0, -3.0]])))
    np.testing.assert_allclose(ev, ev_paper, atol=1e-10)
    assert zoh_spectral_radius(A_ol, B, K, 0.25) == pytest.approx(0.9407, abs=1e-4)


def test_printed_tuning_is_unstable(two_mass) -> None:
    """E1: a2 = -1 gives the eigenvalue +0.7054 at b = 7 (and +0.663 at b = 9)."""
    A_cl, *_ = linearize_closed_loop(two_mass.printed, two_mass.model, r=[1.0])
    ev = np.linalg.eigvals(A_cl)
    assert np.max(ev.real) == pytest.approx(0.7054, abs=1e-4)
    A_cl9, *_ = linearize_closed_loop(two_mass.printed, two_mass.plant_model, r=[1.0])
    assert np.max(np.linalg.eigvals(A_cl9).real) == pytest.approx(0.663, abs=1e-3)
    np.testing.assert_allclose(np.sort_complex(ev), np.sort_complex(
        np.array([-11.675, 0.7054, -0.182 + 0.458j, -0.182 - 0.458j])), atol=1e-3)


# -------------------------------------------------------------------------------- item 12
def test_nonlinear_spring_u_es_is_the_papers(rng) -> None:
    model = two_mass_spring_damper(spring="nonlinear")
    d = two_mass_design(model)
    k10, k11, k2, k3, a1, a2, a3 = 5.0, 0.05, 3.0, 1.0, 1.0, 1.0, 2.0
    for _ in range(10):
        x = rng.uniform(-2, 2, 4)
        xs = rng.uniform(-1.5, 1.5)
        x1, x2 = x[:2]
        expected = (k10 * x1 + 2 * k11 * x1**3 + k2 * (x1 - x2) + a1 * (k2 * xs - k2 * x1 + k3 * xs) / a2
                    + a2 * (k2 + k3) * (x2 - xs) / a3)
        assert d.terms(x, r=[xs])["u_es"][0] == pytest.approx(expected, rel=1e-12, abs=1e-12)
    # the spring force of the default (energy) law is k10 x1 + 2 k11 x1^3 (E17) ...
    q = np.array([0.7, 0.0])
    assert -model.momentum_rate(q, [0, 0], [0])[0] == pytest.approx(5 * 0.7 + 2 * 0.05 * 0.7**3 + 3 * 0.7, rel=1e-13)
    # ... and (k10 + k11 x1^2) x1 for spring_law="stiffness"
    ms = two_mass_spring_damper(spring="nonlinear", spring_law="stiffness")
    assert -ms.momentum_rate(q, [0, 0], [0])[0] == pytest.approx((5 + 0.05 * 0.7**2) * 0.7 + 3 * 0.7, rel=1e-13)


def test_paper_state_orders() -> None:
    """PAPER_X0 is the printed (x1, x1', x2, x2'); PAPER_STATE0 the same state in the library's (q, dq) order."""
    from rti_tube.systems.two_mass import PAPER_STATE0, PAPER_X0

    np.testing.assert_array_equal(np.asarray(PAPER_X0)[PAPER_TO_LIB], PAPER_STATE0)
    np.testing.assert_array_equal(TWO_MASS_X0, [0.5, 1.0, 0.8294, -0.0027])
