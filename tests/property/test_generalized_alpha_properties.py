"""Generalized-alpha: spectral radius, unconditional stability, second order, transcription blocks.

paper-errata 1.3 and 10 items 2-3. The order is measured on a damped oscillator declared as a
:class:`SymbolicModel` (n = m = 1). ``SymbolicModel`` has no time-dependent forcing, and a
``sin`` input applied piecewise-constantly would be only first order in h, so the force is
a *constant* input (exactly representable under the zero-order hold) plus a non-equilibrium
start; the exact solution comes from the matrix exponential.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg
import sympy as sp

import rti_tube as rt
from rti_tube import GeneralizedAlpha, GeneralizedAlphaStepper

MASS, DAMP, STIFF, FORCE = 1.0, 0.3, 4.0, 0.7  # [kg], [N s/m], [N/m], [N]
X0 = np.array([1.0, -0.5])                     # (q, dq) [m, m/s]
T_END = 5.0                                     # [s]


def _oscillator(damp: float = DAMP, stiff: float = STIFF) -> rt.SymbolicModel:
    y = sp.Symbol("y", real=True)
    mass, d, k = sp.symbols("mass damp stiff", real=True)
    return rt.SymbolicModel("test_oscillator", q=(y,), mass_matrix=sp.Matrix([[mass]]), potential=k * y**2 / 2,
                            damping=sp.Matrix([[d]]), input_matrix=sp.Matrix([[1]]), output=[y],
                            params={"mass": MASS, "damp": damp, "stiff": stiff}, positive=("mass",),
                            nonnegative=("damp",))


@pytest.fixture(scope="module")
def oscillator() -> rt.SymbolicModel:
    return _oscillator()


# --------------------------------------------------------------------------- spectral radius
@pytest.mark.parametrize("rho", [0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0])
def test_high_frequency_spectral_radius_is_rho_inf(rho: float) -> None:
    assert abs(GeneralizedAlpha.from_rho_inf(rho).spectral_radius(1e4) - rho) <= 2e-3


@pytest.mark.parametrize("rho", [0.0, 0.3, 0.5, 0.8, 0.9, 1.0])
def test_limit_characteristic_polynomial(rho: float) -> None:
    """As Omega -> oo the characteristic polynomial tends to -(lambda + rho)^3 (paper-errata 1.3)."""
    A = GeneralizedAlpha.from_rho_inf(rho).amplification_matrix(1e7)
    np.testing.assert_allclose(np.poly(A), [1.0, 3 * rho, 3 * rho**2, rho**3], atol=1e-6)


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.8, 0.9, 1.0])
def test_unconditionally_stable(rho: float) -> None:
    p = GeneralizedAlpha.from_rho_inf(rho)
    radii = np.array([p.spectral_radius(w) for w in np.logspace(-3, 4, 1500)])
    assert radii.max() <= 1.0 + 1e-12


def test_spectral_radius_detects_an_unstable_tuning() -> None:
    """The same check fails for an inconsistent parameter set (beta too small), so it can fail."""
    p = dataclasses.replace(GeneralizedAlpha.from_rho_inf(0.9), beta=0.1)
    assert max(p.spectral_radius(w) for w in np.logspace(-3, 4, 300)) > 1.0 + 1e-6


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("omega_h", [0.05, 1.0, 30.0])
def test_amplification_matrix_is_one_stepper_step(rho: float, omega_h: float) -> None:
    """The analytic matrix equals one step of the stepper on q'' + omega^2 q = 0 in (q, h dq, h^2 a)."""
    h = 0.1
    stiff = (omega_h / h) ** 2
    model = _oscillator(damp=0.0, stiff=stiff)
    # the stepper's Newton tolerance is absolute [N]; scale it with the stiffness (forces ~ stiff |q|)
    st = GeneralizedAlphaStepper(model, rho, tol=1e-12 * max(1.0, stiff))
    s0 = st.initialize([0.3, -1.1], [0.0])
    s0 = dataclasses.replace(s0, a=np.array([2.5]))  # an arbitrary pseudo-acceleration
    s1 = st.step(s0, [0.0], h)
    y0 = np.array([s0.q[0], h * s0.dq[0], h**2 * s0.a[0]])
    y1 = np.array([s1.q[0], h * s1.dq[0], h**2 * s1.a[0]])
    np.testing.assert_allclose(GeneralizedAlpha.from_rho_inf(rho).amplification_matrix(omega_h) @ y0, y1,
                               rtol=1e-9, atol=1e-12 * np.max(np.abs(y0)))


# ------------------------------------------------------------------------------------ order
def _exact_states(h: float, n_steps: int) -> np.ndarray:
    """Exact (q, dq) at t = h, 2h, ... for M q'' + D q' + K q = FORCE."""
    A = np.array([[0.0, 1.0], [-STIFF / MASS, -DAMP / MASS]])
    Phi = scipy.linalg.expm(A * h)
    xp = np.array([FORCE / STIFF, 0.0])
    out = np.empty((n_steps, 2))
    e = X0 - xp
    for k in range(n_steps):
        e = Phi @ e
        out[k] = xp + e
    return out


def _max_errors(model: rt.SymbolicModel, rho: float, h: float, gamma_shift: float = 0.0) -> np.ndarray:
    st = GeneralizedAlphaStepper(model, rho)
    if gamma_shift:
        st.params = dataclasses.replace(st.params, gamma=st.params.gamma + gamma_shift)
    n_steps = int(round(T_END / h))
    exact = _exact_states(h, n_steps)
    s = st.initialize(X0, [FORCE])  # a0 = ddq0 (paper-errata 1.4)
    err = np.zeros(2)
    for k in range(n_steps):
        s = st.step(s, [FORCE], h)
        err = np.maximum(err, np.abs(np.array([s.q[0], s.dq[0]]) - exact[k]))
    return err  # (max |q - q_ex|, max |dq - dq_ex|)


STEPS = (0.05, 0.025, 0.0125)


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.8, 0.9, 1.0])
def test_second_order_convergence(oscillator: rt.SymbolicModel, rho: float) -> None:
    errs = np.array([_max_errors(oscillator, rho, h) for h in STEPS])
    orders = np.log2(errs[:-1] / errs[1:])  # rows: halvings, columns: q, dq
    assert np.all(orders >= 1.95), orders
    assert np.all(orders <= 2.2), orders  # not accidentally super-convergent (e.g. a wrong exact solution)


def test_order_check_detects_a_wrong_gamma(oscillator: rt.SymbolicModel) -> None:
    """gamma + 0.1 breaks the order condition: the same measurement then gives order ~1 (paper-errata 1.3)."""
    errs = np.array([_max_errors(oscillator, 0.9, h, gamma_shift=0.1) for h in STEPS])
    orders = np.log2(errs[:-1] / errs[1:])
    assert np.all(orders < 1.3), orders


# ---------------------------------------------------------------------- transcription blocks
@pytest.mark.parametrize("rho", [0.0, 0.8, 1.0])
def test_constraint_blocks_reproduce_stepper_trajectory(rho: float) -> None:
    """E_k chi_k + E_k1 chi_k1 = 0 along a stepper trajectory of the (nonlinear-spring) two-mass model."""
    model = rt.systems.two_mass_spring_damper(spring="nonlinear", k11=0.5)
    st = GeneralizedAlphaStepper(model, rho, tol=1e-13)
    h, u = 0.05, np.array([1.2])
    E0, E1 = GeneralizedAlpha.from_rho_inf(rho).constraint_blocks(h, model.n)
    s = st.initialize([0.5, 1.0, 0.8294, -0.0027], u)
    chis = [np.concatenate([s.q, s.dq, s.ddq, s.a])]
    for _ in range(40):
        s = st.step(s, u, h)
        chis.append(np.concatenate([s.q, s.dq, s.ddq, s.a]))
    chis = np.array(chis)
    scale = np.max(np.abs(chis))
    res = np.array([E0 @ chis[k] + E1 @ chis[k + 1] for k in range(len(chis) - 1)])
    assert np.max(np.abs(res)) <= 1e-12 * scale
    # every node also satisfies the equation of motion (ddq is the true acceleration)
    for c in chis:
        assert np.max(np.abs(model.residual(c[:2], c[2:4], c[4:6], u))) <= 1e-11
    # and the check is sensitive: shifting one pseudo-acceleration breaks (13) and (11)/(12)
    bad = chis.copy()
    bad[10, 6] += 1e-6
    res_bad = E0 @ bad[10] + E1 @ bad[11]
    assert np.max(np.abs(res_bad)) > 1e-8
