"""I&I disturbance observer (eq. 33, 59 as corrected in paper-errata 5.1; 9.5; 10 item 21).

For a constant disturbance force delta and *any* applied input, the error z = dtil - delta obeys
z' = -Gamma z exactly, so z(t) = expm(-Gamma t) z(0) along every simulated trajectory. The
observer state dhat is integrated with the plant (Plant.step_continuous, xi = dhat). The input is an
arbitrary state- and time-dependent signal, not the IDA-PBC law (whose 64 us damping-injection mode
would only slow the stiff integrator down, the checked mathematics (docs/paper-errata.md) E18).

Tolerance: the checked mathematics (docs/paper-errata.md) claims max errors of 4e-16 / 3e-17 and atol 1e-10 as safe. Here (Radau,
rtol 1e-10, atol 1e-12) the largest observed error is ~1e-14, so atol 1e-10 is asserted.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import rti_tube as rt
from rti_tube import Plant
from rti_tube.systems import paper_disturbance

from helpers import INERTIA_WHEEL_X0, TWO_MASS_X0, simulate

H = 0.00125       # IWP sampling period (the checked mathematics (docs/paper-errata.md) A10) [s]
N_STEPS = 120     # 0.15 s horizon


class ObserverLaw:
    """u = 0.01 sin(20 t) - 0.002 q2' (arbitrary); xi = (dhat, zeta) with the observer under test and,
    for the damping-free variant, the filter zeta' = -Gamma (zeta - D dq) that z must follow."""

    def __init__(self, observer: rt.DisturbanceObserver, model, gain: float = 0.01) -> None:
        self.obs, self.model, self.gain = observer, model, gain
        self.n = model.n
        self.n_state = 2 * model.n

    def output(self, t: float, x: np.ndarray, xi: np.ndarray) -> np.ndarray:
        return np.array([self.gain * np.sin(20.0 * t) - 0.002 * x[-1]])

    def derivative(self, t: float, x: np.ndarray, xi: np.ndarray, u: np.ndarray) -> np.ndarray:
        n = self.n
        dhat_dot = self.obs.derivative(x, u, xi[:n])
        z = self.model.layout.pack(q=x[:n], dq=x[n:])
        Ddq = self.model.kernels.damping_force.value(z, self.model.theta)
        zeta_dot = -self.obs.Gamma @ (xi[n:] - Ddq)
        return np.concatenate([dhat_dot, zeta_dot])


CASES = [("inertia_wheel", "identity", 3.5), ("inertia_wheel", "identity", 50.0), ("inertia_wheel", "adjugate", 3.5),
         ("two_mass", "identity", 2.0), ("two_mass", "adjugate", 2.0)]


def _setup(request, system_name: str):
    system = request.getfixturevalue(system_name)
    model = system.model
    if system_name == "inertia_wheel":
        return model, paper_disturbance(model), INERTIA_WHEEL_X0
    return model, np.array([0.3, -0.2]), TWO_MASS_X0  # any constant force on the two-mass plant


def _run_continuous(model, delta, x0, Gamma, include_damping: bool, dtil0=None, n_steps=N_STEPS, dt=H):
    obs = rt.DisturbanceObserver(model, Gamma, include_damping=include_damping)
    est0 = obs.reset(x0, dtil0)
    z0 = est0 - delta
    plant = Plant(model, delta=delta)
    plant.reset(x0)
    law = ObserverLaw(obs, model)
    t, x, xi = simulate(plant, law, np.concatenate([obs.delta_hat, z0]), dt, n_steps)
    n = model.n
    Gamma = np.asarray(Gamma)
    z = np.array([xi[k, :n] - Gamma @ model.momentum(x[k, :n], x[k, n:]) - delta for k in range(len(t))])
    return t, x, xi, z, z0


@pytest.mark.parametrize("system_name, kind, gamma", CASES)
def test_error_decays_exactly(request, system_name: str, kind: str, gamma: float) -> None:
    model, delta, x0 = _setup(request, system_name)
    Gamma = rt.observer_gain(model, gamma, kind)
    t, x, _, z, z0 = _run_continuous(model, delta, x0, Gamma, include_damping=True)
    assert np.max(np.abs(z0 + delta)) < 1e-15  # dtil(0) = 0 by reset()
    expected = np.array([scipy.linalg.expm(-Gamma * tk) @ z0 for tk in t])
    np.testing.assert_allclose(z, expected, atol=1e-10, rtol=0)
    # the trajectory is not trivial: the plant moved
    assert np.max(np.abs(x[-1] - x[0])) > 1e-3


def test_iwp_estimate_after_the_horizon(inertia_wheel) -> None:
    """paper-errata 9.5: Gamma = 3.5 I with dhat(0) = Gamma p(0) gives dtil(0.15) = [0.0910, 0.0183] (41 %),
    Gamma = gamma adj(M) only [2.3e-4, 1.5e-7]; gamma = 50 reaches 99.9 %."""
    model = inertia_wheel.model
    delta = paper_disturbance(model)
    got = {}
    for kind, gamma in (("identity", 3.5), ("adjugate", 3.5), ("identity", 50.0)):
        _, _, _, z, _ = _run_continuous(model, delta, INERTIA_WHEEL_X0, rt.observer_gain(model, gamma, kind), True)
        got[(kind, gamma)] = z[-1] + delta
    np.testing.assert_allclose(got[("identity", 3.5)], [0.0910, 0.0183], atol=5e-5)
    np.testing.assert_allclose(got[("adjugate", 3.5)], [2.3e-4, 1.5e-7], rtol=0.05)
    np.testing.assert_allclose(got[("identity", 50.0)], [0.22278, 0.04489], atol=5e-6)
    # eig(gamma adj M) = {0.006654, 0.045421} 1/s (time constants 150 s and 22 s)
    np.testing.assert_allclose(np.linalg.eigvalsh(rt.observer_gain(model, 3.5, "adjugate")), [0.006654, 0.045421],
                               rtol=1e-4)


def test_without_damping_the_estimate_lumps_in_D_dq(inertia_wheel) -> None:
    """The printed (59) omits D grad_p H: then z' = -Gamma (z - D dq), i.e. z follows D dq, not 0."""
    model = inertia_wheel.model
    delta = paper_disturbance(model)
    Gamma = rt.observer_gain(model, 50.0, "identity")
    t, x, xi, z, _ = _run_continuous(model, delta, INERTIA_WHEEL_X0, Gamma, include_damping=False)
    np.testing.assert_allclose(z, xi[:, 2:], atol=1e-10, rtol=0)  # exactly the filtered D dq
    _, _, _, z_ok, _ = _run_continuous(model, delta, INERTIA_WHEEL_X0, Gamma, include_damping=True)
    assert np.max(np.abs(z[-1])) > 1e-2          # biased by ~ D dq ~ 0.02 x 2.5 rad/s
    assert np.max(np.abs(z[-1])) > 50 * np.max(np.abs(z_ok[-1]))


@pytest.mark.parametrize("include_damping", [True, False])
def test_discrete_update_converges(inertia_wheel, include_damping: bool) -> None:
    """The sampled update (trapezoidal F, Crank-Nicolson in dtil): gamma = 50, 120 steps of 1.25 ms
    under a zero-order-held input reach delta within 0.1 %; without the damping term they do not."""
    model = inertia_wheel.model
    delta = paper_disturbance(model)
    obs = rt.DisturbanceObserver(model, rt.observer_gain(model, 50.0, "identity"), include_damping=include_damping)
    plant = Plant(model, delta=delta)
    x = plant.reset(INERTIA_WHEEL_X0)
    est = obs.reset(x)
    np.testing.assert_array_equal(est, 0.0)
    for k in range(N_STEPS):
        u = np.array([0.01 * np.sin(20.0 * k * H)])
        x_next = plant.step(u, H)
        est = obs.update(x, u, x_next, H)
        x = x_next
    rel = np.abs(est - delta) / np.abs(delta)
    if include_damping:
        assert np.all(rel < 1e-3), rel
        # the error factor per step of Crank-Nicolson is (1 - h gamma/2)/(1 + h gamma/2); 120 steps: 5.5e-4
        factor = ((1 - H * 25.0) / (1 + H * 25.0)) ** N_STEPS
        np.testing.assert_allclose(rel, factor, rtol=0.05)
    else:
        assert np.max(rel) > 0.05, rel


def test_estimate_uses_the_applied_input(inertia_wheel) -> None:
    """If the observer is fed another input than the plant received, z settles at G (u_fed - u_applied)
    (paper-errata 5.1). Checked by running with a wrong constant input offset."""
    model = inertia_wheel.model
    delta = paper_disturbance(model)
    Gamma = rt.observer_gain(model, 50.0, "identity")
    obs = rt.DisturbanceObserver(model, Gamma)
    plant = Plant(model, delta=delta)
    x = plant.reset(INERTIA_WHEEL_X0)
    obs.reset(x)
    offset = 0.05
    for k in range(2 * N_STEPS):
        u = np.array([0.0])
        x_next = plant.step(u, H)
        est = obs.update(x, u + offset, x_next, H)
        x = x_next
    np.testing.assert_allclose(est - delta, [0.0, offset], atol=1e-3 * offset + 1e-6)


def test_wrong_shapes_are_refused_before_the_compiled_packing(inertia_wheel) -> None:
    """Every public entry that packs a state or an input checks its shape (the compiled packing reads blindly)."""
    obs = rt.DisturbanceObserver(inertia_wheel.model, 5.0 * np.eye(2))
    obs.reset(np.zeros(4))
    good_x, good_u = np.zeros(4), np.zeros(1)
    with pytest.raises(rt.UsageError, match="x_prev"):
        obs.update(np.zeros(3), good_u, good_x, 1e-3)
    with pytest.raises(rt.UsageError, match="u_applied"):
        obs.update(good_x, np.zeros(2), good_x, 1e-3)
    with pytest.raises(rt.UsageError, match="x_next"):
        obs.update(good_x, good_u, np.zeros(5), 1e-3)
    with pytest.raises(rt.UsageError, match="x_prev"):
        obs.prepare_update(np.zeros(2), good_u)
    with pytest.raises(rt.UsageError, match="`x`"):
        obs.estimate(np.zeros(6))
    # lists are vectors too, and the estimate does not move at rest without a disturbance
    np.testing.assert_array_equal(obs.update([0.0] * 4, [0.0], [0.0] * 4, 1e-3), np.zeros(2))
