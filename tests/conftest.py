"""Shared fixtures: a seeded random generator and the paper's two systems (built once per session).

Warnings are errors (``filterwarnings = ["error", ...]`` in ``pyproject.toml``). The systems are
cheap to rebuild once numba's cache is warm, but the session scope keeps the suite fast and lets
every test share the same compiled kernels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from rti_tube._threads import limit_blas_threads

# BLAS on one thread in every test process: with xdist's workers on two cores OpenBLAS's pool made a 4 x 4
# expm 400x slower (the tiny matrices of a tick want no pool)
limit_blas_threads(1)

from rti_tube.ancillary.ida_pbc import IdaPbcDesign
from rti_tube.models.symbolic import SymbolicModel
from rti_tube.systems import (inertia_wheel_design, inertia_wheel_pendulum, two_mass_design,
                              two_mass_spring_damper)

#: Seed of every random test point; change it to explore, keep it fixed in CI.
SEED = 20210601


@pytest.fixture
def rng() -> np.random.Generator:
    """A freshly seeded generator per test (tests do not depend on their order)."""
    return np.random.default_rng(SEED)


@dataclass(frozen=True)
class System:
    """One example: nominal model, the plant the theory is checked against, and its designs."""

    name: str
    model: SymbolicModel          # the controller's (nominal) model
    plant_model: SymbolicModel    # the true plant: 2MSD b = 9; IWP = nominal (its uncertainty is delta)
    design: IdaPbcDesign          # corrected design (the checked mathematics (docs/paper-errata.md) E1 / E10-E13)
    printed: IdaPbcDesign         # the paper's printed tuning / reading
    q_scale: float                # typical |q| of a random test point [m or rad]
    dq_scale: float               # typical |dq| [m/s or rad/s]
    r_scale: float                # typical |reference| [m or rad]
    dtil_scale: float             # typical |disturbance estimate| [N or N m]


@pytest.fixture(scope="session")
def two_mass() -> System:
    model = two_mass_spring_damper()
    return System("two_mass", model, model.with_params(b=9.0), two_mass_design(model),
                  two_mass_design(model, tuning="printed"), q_scale=1.5, dq_scale=1.5, r_scale=1.0,
                  dtil_scale=0.5)


@pytest.fixture(scope="session")
def inertia_wheel() -> System:
    model = inertia_wheel_pendulum()
    # the paper's tuning: the numbers of paper-errata 9/10 are for it (the library's default is FRICTION_TUNING)
    return System("inertia_wheel", model, model, inertia_wheel_design(model, tuning="paper"),
                  inertia_wheel_design(model, reading="printed"), q_scale=0.6, dq_scale=0.5, r_scale=0.5,
                  dtil_scale=0.1)


ALL_SYSTEMS = ("two_mass", "inertia_wheel")


@pytest.fixture(params=ALL_SYSTEMS)
def system(request: pytest.FixtureRequest) -> System:
    """Parametrizes a test over both of the paper's examples."""
    return request.getfixturevalue(request.param)
