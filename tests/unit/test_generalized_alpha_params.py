"""Generalized-alpha parameters (paper-errata 1.2, 10 item 1) and the shape of the transcription blocks."""

from __future__ import annotations

from fractions import Fraction as F

import numpy as np
import pytest

from rti_tube import GeneralizedAlpha

# paper-errata 1.2, the table (exact fractions): rho_inf -> (alpha_m, alpha_f, gamma, beta)
TABLE = {
    0.0: (F(-1), F(0), F(3, 2), F(1)),
    0.5: (F(0), F(1, 3), F(5, 6), F(4, 9)),
    0.8: (F(1, 3), F(4, 9), F(11, 18), F(25, 81)),
    0.9: (F(8, 19), F(9, 19), F(21, 38), F(100, 361)),
    1.0: (F(1, 2), F(1, 2), F(1, 2), F(1, 4)),
}


@pytest.mark.parametrize("rho", sorted(TABLE))
def test_params_match_seed_table(rho: float) -> None:
    p = GeneralizedAlpha.from_rho_inf(rho)
    got = (p.alpha_m, p.alpha_f, p.gamma, p.beta)
    for name, g, e in zip(("alpha_m", "alpha_f", "gamma", "beta"), got, TABLE[rho]):
        assert g == pytest.approx(float(e), rel=1e-12, abs=1e-15), name
    assert p.rho_inf == rho


def test_params_rho_09_decimal() -> None:
    """The decimals quoted in paper-errata 10 item 1."""
    p = GeneralizedAlpha.from_rho_inf(0.9)
    np.testing.assert_allclose([p.alpha_m, p.alpha_f, p.gamma, p.beta],
                               [0.4210526316, 0.4736842105, 0.5526315789, 0.2770083102], rtol=1e-9)


@pytest.mark.parametrize("rho", np.linspace(0.0, 1.0, 11))
def test_order_and_stability_conditions(rho: float) -> None:
    """gamma = 1/2 + alpha_f - alpha_m (second order) and beta = (gamma + 1/2)^2/4 = 1/(rho+1)^2."""
    p = GeneralizedAlpha.from_rho_inf(rho)
    assert p.gamma == pytest.approx(0.5 + p.alpha_f - p.alpha_m, abs=1e-15)
    assert p.beta == pytest.approx(1.0 / (rho + 1.0) ** 2, rel=1e-14)
    assert p.gamma == pytest.approx((3.0 - rho) / (2.0 * (rho + 1.0)), rel=1e-14)
    # Arnold-Bruls convention: alpha_m <= alpha_f <= 1/2 (the OpenSees convention has them >= 1/2)
    assert p.alpha_m <= p.alpha_f <= 0.5 + 1e-15


def test_default_rho_is_09() -> None:
    assert GeneralizedAlpha.from_rho_inf().rho_inf == 0.9


@pytest.mark.parametrize("n", [1, 2, 3])
def test_constraint_block_shapes_and_identity_parts(n: int) -> None:
    """Blocks are (3n, 4n); the chi = (q, dq, ddq, a) coefficients of (11)-(13) at rho = 1, h = 0.1."""
    p = GeneralizedAlpha.from_rho_inf(1.0)  # alpha_m = alpha_f = gamma = 1/2, beta = 1/4
    h = 0.1
    E0, E1 = p.constraint_blocks(h, n)
    assert E0.shape == E1.shape == (3 * n, 4 * n)
    I = np.eye(n)
    # (11): dq1 - dq0 - h/2 a0 - h/2 a1 = 0
    np.testing.assert_allclose(E0[:n, n:2 * n], -I)
    np.testing.assert_allclose(E0[:n, 3 * n:], -h / 2 * I)
    np.testing.assert_allclose(E1[:n, n:2 * n], I)
    np.testing.assert_allclose(E1[:n, 3 * n:], -h / 2 * I)
    # (12): q1 - q0 - h dq0 - h^2/4 a0 - h^2/4 a1 = 0
    np.testing.assert_allclose(E0[n:2 * n, :n], -I)
    np.testing.assert_allclose(E0[n:2 * n, n:2 * n], -h * I)
    np.testing.assert_allclose(E0[n:2 * n, 3 * n:], -h**2 / 4 * I)
    np.testing.assert_allclose(E1[n:2 * n, 3 * n:], -h**2 / 4 * I)
    # (13): a1/2 + a0/2 = ddq1/2 + ddq0/2
    np.testing.assert_allclose(E0[2 * n:, 2 * n:3 * n], -I / 2)
    np.testing.assert_allclose(E0[2 * n:, 3 * n:], I / 2)
    np.testing.assert_allclose(E1[2 * n:, 2 * n:3 * n], -I / 2)
    np.testing.assert_allclose(E1[2 * n:, 3 * n:], I / 2)
