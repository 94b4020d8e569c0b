"""Every generated Jacobian against central finite differences at random node points (pink:test_jacobians).

``Kernel.jacobian(z, theta)`` (the structural non-zeros ``jac_rows/jac_cols`` scattered into a dense
matrix) is compared, over the decision columns (q, dq, ddq, u, alpha, c), with central differences
of ``Kernel.value``. The row-wise relative error must be below 1e-6; a structural non-zero missing
from the pattern would give an error of 1.

The smooth switch of ``u_ida`` is a C2 ramp on ``H_d - c in (-tau, 0)`` with kinks (of the third
derivative) at both ends, so the random points are drawn in three regions and kept away from the
kinks: outside the tube (``sigma = 1``), deep inside (``sigma = 0``) and in the middle of the ramp
(``xi = 1/2``, with a wide ramp ``tube_tau`` so that the finite-difference steps stay inside it).
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers import decision_columns, jacobian_relative_error

N_POINTS = 15
REGIONS = ("outside", "inside", "ramp")


def _random_point(system, design, rng: np.random.Generator, region: str) -> tuple[np.ndarray, object]:
    """A node point in the given switch region, and the design (a wide-ramp copy for ``"ramp"``)."""
    lay = design.model.layout
    n, m = lay.n, lay.m
    z = np.zeros(lay.size)
    z[lay.q] = rng.uniform(-1, 1, n) * system.q_scale
    z[lay.dq] = rng.uniform(-1, 1, n) * system.dq_scale
    z[lay.ddq] = rng.uniform(-1, 1, n) * 2.0
    z[lay.u] = rng.uniform(-1, 1, m) * 2.0
    z[lay.alpha] = rng.uniform(0.1, 2.0)
    z[lay.r] = rng.uniform(-1, 1, lay.ny) * system.r_scale
    z[lay.dtil] = rng.uniform(-1, 1, n) * system.dtil_scale
    z[lay.t] = rng.uniform(0, 10)
    Hd = float(design.kernels.H_d.value(z, design.theta)[0])
    if region == "outside":
        z[lay.c] = Hd - 0.5 * max(abs(Hd), 0.1)  # H_d - c = 0.5 |H_d| >> FD step x |grad|
        return z, design
    if region == "inside":
        z[lay.c] = Hd + 0.5 * max(abs(Hd), 0.1) + design.param("tube_tau")
        return z, design
    tau = max(abs(Hd), 0.1)
    wide = design.with_params(tube_tau=tau)
    z[lay.c] = Hd + 0.5 * tau  # xi = 1/2: the middle of the ramp
    return z, wide


def test_model_kernels(system, rng) -> None:
    model = system.plant_model
    lay = model.layout
    cols = decision_columns(lay)
    for kernel in (model.kernels.res, model.kernels.output):
        assert kernel.has_jacobian
        for _ in range(N_POINTS):
            z, _ = _random_point(system, system.design, rng, "outside")
            err = jacobian_relative_error(kernel, z, model.theta, cols)
            assert err < 1e-6, (kernel.name, err, z)


@pytest.mark.parametrize("region", REGIONS)
@pytest.mark.parametrize("kernel_name", ["u_ida", "H_d", "s", "tube_rate"])
def test_design_kernels(system, rng, kernel_name: str, region: str) -> None:
    cols = decision_columns(system.design.model.layout)
    for _ in range(N_POINTS):
        z, design = _random_point(system, system.design, rng, region)
        kernel = getattr(design.kernels, kernel_name)
        err = jacobian_relative_error(kernel, z, design.theta, cols)
        assert err < 1e-6, (kernel_name, region, err, z)


def test_printed_designs_too(system, rng) -> None:
    cols = decision_columns(system.printed.model.layout)
    for _ in range(N_POINTS):
        z, design = _random_point(system, system.printed, rng, "outside")
        for name in ("u_ida", "H_d", "s", "tube_rate"):
            err = jacobian_relative_error(getattr(design.kernels, name), z, design.theta, cols)
            assert err < 1e-6, (name, err)


def test_ramp_region_is_really_the_ramp(system, rng) -> None:
    """The ramp points above have 0 < sigma_smooth < 1 and u0 enters u_ida partially (so the test means something)."""
    lay = system.design.model.layout
    for _ in range(5):
        z, design = _random_point(system, system.design, rng, "ramp")
        terms = design.kernels.terms.value(z, design.theta)
        m = lay.m
        sigma_smooth = terms[4 * m + 1]
        assert sigma_smooth == pytest.approx(0.5, abs=1e-12)  # xi^3 (10 - 15 xi + 6 xi^2) at xi = 1/2
        assert terms[4 * m] == 0.0  # the exact switch is off inside the tube


def test_jacobian_error_detects_a_wrong_derivative(two_mass, rng) -> None:
    """The metric is sensitive: a Jacobian value perturbed by 1e-4 relative is flagged."""
    d = two_mass.design
    kernel = d.kernels.u_ida
    z, _ = _random_point(two_mass, d, rng, "outside")

    class Perturbed:
        name, n_out, n_z = kernel.name, kernel.n_out, kernel.n_z

        def value(self, zz, th):
            return kernel.value(zz, th)

        def jacobian(self, zz, th):
            J = kernel.jacobian(zz, th)
            return J * (1.0 + 1e-4)

    cols = decision_columns(d.model.layout)
    assert jacobian_relative_error(kernel, z, d.theta, cols) < 1e-6
    assert jacobian_relative_error(Perturbed(), z, d.theta, cols) > 5e-5


@pytest.mark.parametrize("kernel_name", ["u_ida", "H_d", "s", "tube_rate"])
def test_batched_kernels_equal_pointwise(system, rng, kernel_name: str) -> None:
    """``*_nodes_into`` (used by the transcription) equals the per-point kernels."""
    d = system.design
    k = getattr(d.kernels, kernel_name)
    Z = np.array([_random_point(system, d, rng, "outside")[0] for _ in range(6)])
    out = np.zeros((len(Z), k.n_out))
    jac = np.zeros((len(Z), k.nnz))
    k.value_nodes_into(Z, d.theta, out)
    k.jac_nodes_into(Z, d.theta, jac)
    for i, z in enumerate(Z):
        np.testing.assert_array_equal(out[i], k.value(z, d.theta))
        J = k.jacobian(z, d.theta)
        np.testing.assert_array_equal(jac[i], J[k.jac_rows, k.jac_cols])


def test_jacobians_are_zero_in_data_columns(system) -> None:
    """Reference, disturbance estimate and time are data, not decision variables: no pattern entries there."""
    lay = system.design.model.layout
    kernels = [system.model.kernels.res, system.model.kernels.output,
               *(getattr(system.design.kernels, n) for n in ("u_ida", "H_d", "s", "tube_rate"))]
    for k in kernels:
        assert np.all(k.jac_cols <= lay.c), k.name
        # and the pattern has no duplicates
        assert len(set(zip(k.jac_rows.tolist(), k.jac_cols.tolist()))) == k.nnz
