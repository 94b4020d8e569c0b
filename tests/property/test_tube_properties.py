"""The dynamic tube (eq. 23-25, paper-errata 4): rate, switch, backward-Euler width, and the boundary inequality.

The boundary inequality is the heart of Proposition 1 (paper-errata 4.2): with u0 switched on at
``H_d = c``, for a matched disturbance ``delta = G delta0`` with ``|delta0| <= eps``,

    d/dt (H_d - c) = -w^T sym(D_d) w - s delta0 - eps |s|  <= 0,

independently of alpha and c. It is checked here pointwise with the *exact* switch (the simulated
trajectories in ``integration/test_tube_invariance.py`` use the C2 ramp, because the exact switch
makes a stiff integrator crawl along the boundary).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rti_tube as rt
from rti_tube.ancillary.conditions import closed_loop_damping

from helpers import TWO_MASS_X0

finite = dict(allow_nan=False, allow_infinity=False)


# ---------------------------------------------------------------------------- tube ODE, item 14
def test_zero_passive_output_freezes_the_width(two_mass, rng) -> None:
    """s = 0 => c' = 0 (eq. 25), also when the masses move (dq in the null space of s = 2 x1' + 3 x2')."""
    d = two_mass.design
    for _ in range(20):
        q = rng.uniform(-2, 2, 2)
        dq = rng.uniform(-2, 2) * np.array([3.0, -2.0])
        x = np.concatenate([q, dq])
        assert d.passive_output(x)[0] == pytest.approx(0.0, abs=1e-14)
        alpha, c = rng.uniform(0, 5), rng.uniform(0, 5)
        assert d.tube_rate(x, alpha=alpha, c=c) == pytest.approx(0.0, abs=1e-13)
        # the smooth rate only adds eps*eta (sqrt(s^2 + eta^2) over-approximates |s|)
        assert d.tube_rate(x, alpha=alpha, c=c, smooth=True) == pytest.approx(
            d.param("tube_bound") * d.param("tube_eta"), rel=1e-6)


def test_tube_rate_formula(two_mass, rng) -> None:
    """c' = eps |s| - alpha c s^2 with s = 2 x1' + 3 x2' (a = (1, 1, 2), eps = 1)."""
    d = two_mass.design
    for _ in range(20):
        x = rng.uniform(-2, 2, 4)
        alpha, c = rng.uniform(0, 5), rng.uniform(0, 5)
        s = 2 * x[2] + 3 * x[3]
        assert d.tube_rate(x, alpha=alpha, c=c) == pytest.approx(abs(s) - alpha * c * s**2, rel=1e-12, abs=1e-12)
        assert d.tube_rate(x, alpha=alpha, c=c, smooth=True) >= d.tube_rate(x, alpha=alpha, c=c)


def test_adaptive_tube_rate_formula(inertia_wheel, rng) -> None:
    """Eq. (36): c' = mu^2 p^T p - alpha c s^2 (mu = 1)."""
    d = inertia_wheel.design
    for _ in range(10):
        x = np.concatenate([rng.uniform(-0.5, 0.5, 2), rng.uniform(-1, 1, 2)])
        alpha, c = rng.uniform(0, 1e-3), rng.uniform(0, 5)
        p = d.model.momentum(x[:2], x[2:])
        s = d.passive_output(x)[0]
        assert d.tube_rate(x, alpha=alpha, c=c) == pytest.approx(p @ p - alpha * c * s**2, rel=1e-10)


@settings(max_examples=300, deadline=None)
@given(c=st.floats(0.0, 1e6, **finite), h=st.floats(1e-9, 1e3, **finite), drive=st.floats(0.0, 1e6, **finite),
       alpha=st.floats(0.0, 1e6, **finite), w2=st.floats(0.0, 1e8, **finite))
def test_backward_euler_width_keeps_c_nonnegative(c: float, h: float, drive: float, alpha: float, w2: float) -> None:
    c1 = rt.backward_euler_width(c, h, drive, alpha, w2)
    assert math.isfinite(c1)
    assert c1 >= 0.0
    # it is the implicit step c1 = c + h (drive - alpha c1 w2)
    assert c1 == pytest.approx(c + h * (drive - alpha * c1 * w2), rel=1e-9, abs=1e-9 * max(1.0, c, h * drive))
    # without drive the width can only shrink; without damping it can only grow
    if drive == 0.0:
        assert c1 <= c
    if alpha == 0.0 or w2 == 0.0:
        assert c1 >= c


def test_explicit_euler_would_go_negative() -> None:
    """Why backward Euler (paper-errata 4.4): for the IWP h alpha s^2 ~ 19 alpha; explicit Euler flips the sign."""
    c, h, alpha, w2 = 1.0, 1.3e-3, 1.0, 122.0**2
    assert c + h * (0.0 - alpha * c * w2) < 0.0
    assert 0.0 <= rt.backward_euler_width(c, h, 0.0, alpha, w2) < c


# ------------------------------------------------------------------------------- switch and u0
def test_switch_and_tube_action(two_mass, rng) -> None:
    d = two_mass.design
    tau = d.param("tube_tau")
    for _ in range(20):
        x = rng.uniform(-2, 2, 4)
        Hd = d.H_d(x, r=[1.0])
        alpha = rng.uniform(0.1, 3)
        s = d.passive_output(x)[0]
        # on the boundary c == H_d exactly: eq. (24) switches u0 on (the switch's tolerance absorbs
        # the round-off of the terms kernel's own H_d; test_exact_switch_is_on_at_the_boundary)
        for c, sig in ((Hd, 1.0), (Hd - 0.3, 1.0), (Hd + 2 * tau, 0.0)):
            t = d.terms(x, alpha=alpha, c=c, r=[1.0])
            assert t["u0"][0] == pytest.approx(-alpha * c * s, rel=1e-12, abs=1e-14)
            assert t["sigma"][0] == sig
            assert t["sigma_smooth"][0] == sig  # the ramp is exactly 1 for H_d >= c and 0 below -tau
            u_exact = d.u_ida(x, alpha=alpha, c=c, r=[1.0])
            u_smooth = d.u_ida(x, alpha=alpha, c=c, r=[1.0], smooth=True)
            assert u_exact == pytest.approx(u_smooth, rel=1e-13, abs=1e-13)
            assert u_exact[0] == pytest.approx(t["u_es"][0] + t["u_di"][0] + sig * t["u0"][0], rel=1e-12, abs=1e-13)


@pytest.mark.parametrize("name", ["two_mass", "inertia_wheel"])
def test_exact_switch_is_on_at_the_boundary(request, rng, name: str) -> None:
    """eq. (24): at c = H_d(x), as the supervisor sets it at an activation tick, sigma = 1 and u_ida has u0.

    ``H_d`` is evaluated by its own kernel and again inside the law's kernels (other operation
    order): without the switch's relative tolerance (``SWITCH_RTOL``) about 16 % of random states
    rounded to ``H_d - c < 0`` and lost ``u0``. Just outside the tolerance the switch is off.
    """
    system = request.getfixturevalue(name)
    d = system.design
    n = d.model.n
    for _ in range(300):
        x = np.concatenate([rng.uniform(-1, 1, n) * system.q_scale, rng.uniform(-1, 1, n) * system.dq_scale])
        r = rng.uniform(-1, 1, d.model.ny) * system.r_scale
        dtil = rng.uniform(-1, 1, n) * system.dtil_scale
        alpha = rng.uniform(0.01, 2.0)
        c = d.H_d(x, r=r, dtil=dtil)
        t = d.terms(x, alpha=alpha, c=c, r=r, dtil=dtil)
        assert t["sigma"][0] == 1.0 and t["sigma_smooth"][0] == 1.0
        u = d.u_ida(x, alpha=alpha, c=c, r=r, dtil=dtil)
        np.testing.assert_allclose(u, t["u_es"] + t["u_adpt"] + t["u_di"] + t["u0"], rtol=1e-12, atol=1e-12)
        # inside the tube by more than the tolerance: off
        above = c + 1e-6 * max(1.0, abs(c))
        assert d.terms(x, alpha=alpha, c=above, r=r, dtil=dtil)["sigma"][0] == 0.0


def test_smooth_switch_is_a_monotone_c1_ramp(two_mass) -> None:
    d = two_mass.design
    tau = d.param("tube_tau")
    x = TWO_MASS_X0
    Hd = d.H_d(x, r=[1.0])
    gaps = np.linspace(-1.5 * tau, 0.5 * tau, 401)  # H_d - c
    sig = np.array([d.terms(x, alpha=1.0, c=Hd - g, r=[1.0])["sigma_smooth"][0] for g in gaps])
    assert np.all((sig >= 0.0) & (sig <= 1.0))
    assert np.all(np.diff(sig) >= -1e-15)
    # exactly 1 / 0 beyond the ends (a 1e-9 tau margin absorbs the round-off of H_d - c)
    assert np.all(sig[gaps >= 1e-9 * tau] == 1.0) and np.all(sig[gaps <= -tau * (1 + 1e-9)] == 0.0)
    slope = np.diff(sig) / np.diff(gaps)
    assert abs(slope[0]) < 1e-3 / tau and abs(slope[-1]) < 1e-3 / tau  # flat at both ends (C1, in fact C2)
    assert np.max(slope) == pytest.approx(15.0 / 8.0 / tau, rel=1e-3)  # peak slope of the quintic at xi = 1/2


# ------------------------------------------------------------------ Proposition 1, pointwise
def _boundary_rate(d, plant, x: np.ndarray, alpha: float, delta0: float, *, u0_on: bool) -> float:
    """d/dt (H_d - c) at c = H_d(x) for u = law - delta0 on the plant (matched delta = G delta0)."""
    c = d.H_d(x, r=[1.0])
    if u0_on:
        u = d.u_ida(x, alpha=alpha, c=c, r=[1.0])  # exact switch: on at H_d = c
    else:
        t = d.terms(x, alpha=alpha, c=c, r=[1.0])
        u = t["u_es"] + t["u_di"]
    ddq = plant.acceleration(x[:2], x[2:], u - delta0)
    return d.H_d_rate(x, ddq, r=[1.0]) - d.tube_rate(x, alpha=alpha, c=c)


@settings(max_examples=150, deadline=None)
@given(x=st.lists(st.floats(-2.0, 2.0, **finite), min_size=4, max_size=4), alpha=st.floats(0.0, 10.0, **finite),
       frac=st.floats(-1.0, 1.0, **finite))
def test_boundary_inequality_with_u0(two_mass, x: list[float], alpha: float, frac: float) -> None:
    d, plant = two_mass.design, two_mass.plant_model
    eps = d.param("tube_bound")
    xv = np.array(x)
    delta0 = frac * eps
    rate = _boundary_rate(d, plant, xv, alpha, delta0, u0_on=True)
    M = plant.mass_matrix(xv[:2])
    w = np.linalg.solve(d.M_d_matrix(), M @ xv[2:])
    s = w[0]  # G = (1, 0)
    Dd, *_ = closed_loop_damping(d, plant)
    expected = -w @ (0.5 * (Dd + Dd.T)) @ w - s * delta0 - eps * abs(s)
    scale = max(1.0, abs(expected), alpha * d.H_d(xv, r=[1.0]) * s**2)
    assert rate == pytest.approx(expected, abs=1e-10 * scale)
    assert rate <= 1e-10 * scale


def test_boundary_inequality_fails_without_u0(two_mass) -> None:
    """E5: without u0 and with alpha c = kv, a boundary point along the negative eigenvector of
    sym(D M^-1 M_d) leaves the tube under the adversarial delta0 = -0.999 eps sign(s)."""
    d, plant = two_mass.design, two_mass.plant_model
    eps, kv = d.param("tube_bound"), d.param("k_v")
    _, _, DMM, _ = closed_loop_damping(d, plant)
    ev, V = np.linalg.eigh(0.5 * (DMM + DMM.T))
    assert ev[0] < 0
    w = V[:, 0]
    dq = np.linalg.solve(plant.mass_matrix(np.zeros(2)), d.M_d_matrix() @ w)
    x = np.concatenate([d.q_star(r=[1.0]), dq])
    c = d.H_d(x, r=[1.0])
    alpha = kv / c
    s = d.passive_output(x)[0]
    delta0 = -0.999 * eps * np.sign(s)
    rate_off = _boundary_rate(d, plant, x, alpha, delta0, u0_on=False)
    assert rate_off == pytest.approx(-ev[0] - 0.001 * eps * abs(s), rel=1e-9)
    assert rate_off > 0.0
    assert _boundary_rate(d, plant, x, alpha, delta0, u0_on=True) < 0.0
    # with alpha c = kv - 1.2 kappa_min the inside-tube condition holds again (paper-errata 4.2)
    kappa = rt.check_conditions(d, plant=plant)["inside_tube"].value[1]
    rate_margin = _boundary_rate(d, plant, x, (kv - 1.2 * kappa) / c, delta0, u0_on=False)
    assert rate_margin < 0.0
