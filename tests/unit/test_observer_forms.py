"""Observer gains and the printed update law (59) (paper-errata 5.1, E7, E8, 10 item 21)."""

from __future__ import annotations

import numpy as np

import rti_tube as rt

from helpers import INERTIA_WHEEL_X0


def test_gains(inertia_wheel) -> None:
    m = inertia_wheel.model
    a1, a2 = m.param("a1"), m.param("a2")
    np.testing.assert_array_equal(rt.observer_gain(m, 3.5), 3.5 * np.eye(2))
    # adj(M) of M = [[a1 + a2, a2], [a2, a2]]
    np.testing.assert_allclose(rt.observer_gain(m, 3.5, "adjugate"), 3.5 * np.array([[a2, -a2], [-a2, a1 + a2]]),
                               rtol=1e-12)


def test_printed_59_is_the_adjugate_form_without_damping(inertia_wheel, rng) -> None:
    """(59) as printed, read as d dhat/dt (E7): the library with Gamma = gamma adj(M), include_damping=False."""
    m = inertia_wheel.model
    a1, a2, a3 = m.param("a1"), m.param("a2"), m.param("a3")
    gamma = 3.5
    obs = rt.DisturbanceObserver(m, rt.observer_gain(m, gamma, "adjugate"), include_damping=False)
    for _ in range(10):
        x = np.concatenate([rng.uniform(-0.5, 0.5, 2), rng.uniform(-2, 2, 2)])
        u = rng.uniform(-1, 1)
        dhat = rng.uniform(-0.3, 0.3, 2)
        obs.delta_hat[:] = dhat
        dtil = obs.estimate(x)
        beta = -gamma * ((a1 + a2) * a2 - a2**2) * x[2:]           # printed beta_1, beta_2
        np.testing.assert_allclose(dtil, dhat + beta, rtol=1e-12, atol=1e-15)
        q1 = x[0]
        printed = gamma * np.array([
            a2 * a3 * np.sin(q1) - a2 * u - a2 * dtil[0] + a2 * dtil[1],
            -a2 * a3 * np.sin(q1) + (a1 + a2) * u + a2 * dtil[0] - (a1 + a2) * dtil[1],
        ])
        np.testing.assert_allclose(obs.derivative(x, np.array([u]), dhat), printed, rtol=1e-11, atol=1e-16)
        # with the damping term (E8) the two differ by Gamma D dq
        full = rt.DisturbanceObserver(m, obs.Gamma).derivative(x, np.array([u]), dhat)
        D = np.diag([m.param("b1"), m.param("b2")])
        np.testing.assert_allclose(printed - full, obs.Gamma @ D @ x[2:], rtol=1e-10, atol=1e-16)


def test_reset_makes_the_estimate_start_at_dtil0(inertia_wheel) -> None:
    m = inertia_wheel.model
    obs = rt.DisturbanceObserver(m, rt.observer_gain(m, 50.0))
    np.testing.assert_allclose(obs.reset(INERTIA_WHEEL_X0), 0.0, atol=1e-15)
    p = m.momentum(INERTIA_WHEEL_X0[:2], INERTIA_WHEEL_X0[2:])
    np.testing.assert_allclose(obs.delta_hat, 50.0 * p, rtol=1e-14)  # dhat(0) = Gamma p(0)
    np.testing.assert_allclose(obs.reset(INERTIA_WHEEL_X0, [0.1, -0.2]), [0.1, -0.2], rtol=1e-13)


def test_error_dynamics_are_linear(inertia_wheel, rng) -> None:
    """z' = -Gamma z for constant delta, pointwise: d/dt dtil = d dhat/dt - Gamma p' with p' = F - delta."""
    m = inertia_wheel.model
    delta = np.array([0.2, 0.05])
    Gamma = rt.observer_gain(m, 7.0)
    obs = rt.DisturbanceObserver(m, Gamma)
    for _ in range(10):
        x = np.concatenate([rng.uniform(-0.5, 0.5, 2), rng.uniform(-2, 2, 2)])
        u = np.array([rng.uniform(-1, 1)])
        dhat = rng.uniform(-0.3, 0.3, 2)
        obs.delta_hat[:] = dhat
        z = obs.estimate(x) - delta
        pdot = m.mass_matrix(x[:2]) @ m.acceleration(x[:2], x[2:], u, delta=delta)
        zdot = obs.derivative(x, u, dhat) - Gamma @ pdot
        np.testing.assert_allclose(zdot, -Gamma @ z, rtol=1e-10, atol=1e-13)
