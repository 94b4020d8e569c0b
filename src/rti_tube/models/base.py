"""MechanicalModel: ``M(q) q'' + g(q, q', t) = A(q) u - delta``, ``y = h(q)`` (eq. 8-10, 16-18)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._validate import as_vector
from ..codegen import Kernel
from ..errors import ModelError
from ..parameters import ParameterSet
from ..point import PointLayout

__all__ = ["MechanicalModel", "ModelKernels"]


@dataclass(frozen=True)
class ModelKernels:
    """The numba kernels a model provides, all in the node-point layout ``z``.

    res : Kernel, n outputs, with Jacobian
        ``M(q) ddq + g(q, dq, t) - A(q) u + delta`` (eq. 8 as a residual; ``delta`` is read
        from the ``dtil`` slot of ``z``). Its Jacobian gives every block of ``c_mot``.
    mass : Kernel, n*n outputs (row-major)
        ``M(q)``.
    output : Kernel, ny outputs, with Jacobian
        Tracked output ``y = h(q)`` (eq. 10; the checked mathematics (docs/paper-errata.md) A14 calls it ``y``, not the passive output).
    momentum : Kernel, n outputs
        ``p = M(q) dq`` (eq. 16).
    energy : Kernel, 2 outputs
        ``(kinetic, potential)``; their sum is ``H`` (eq. 16).
    momentum_rate : Kernel, n outputs
        ``-grad_q H - D grad_p H + G u`` (eq. 17 without ``delta``), i.e. ``dp/dt + delta``;
        the I&I observer (eq. 33) integrates it.
    damping_force : Kernel, n outputs
        ``D(q) dq`` (the paper's (59) omits it from the observer; the checked mathematics (docs/paper-errata.md) E8).

    A hand-written model builds these with :meth:`rti_tube.codegen.Kernel.from_functions`
    from its own ``@njit`` functions of the same signatures.
    """

    res: Kernel
    mass: Kernel
    output: Kernel
    momentum: Kernel
    energy: Kernel
    momentum_rate: Kernel
    damping_force: Kernel


class MechanicalModel:
    """A mechanical system in the form of eq. (8), with its port-Hamiltonian view (eq. 16-18).

    The numeric parameters live in ``theta`` (names in ``param_names``); the compiled
    kernels take ``theta`` as an argument, so a perturbed plant (``with_params``) shares the
    compiled code of the nominal model.

    Parameters
    ----------
    name : str
    layout : PointLayout
        Sizes ``n`` (coordinates), ``m`` (inputs), ``ny`` (outputs).
    params : ParameterSet
    kernels : ModelKernels
    positive : tuple of str
        Parameters that must be > 0 (masses, inertias, lengths).
    nonnegative : tuple of str
        Parameters that must be >= 0 (damping coefficients).
    units : mapping str -> str
        Unit of each parameter, for messages and docs.
    """

    def __init__(self, name: str, layout: PointLayout, params: ParameterSet, kernels: ModelKernels, *,
                 positive: tuple[str, ...] = (), nonnegative: tuple[str, ...] = (),
                 units: Mapping[str, str] | None = None) -> None:
        self.name = name
        self.layout = layout
        self.kernels = kernels
        self.positive = tuple(positive)
        self.nonnegative = tuple(nonnegative)
        self.units = dict(units or {})
        unknown = [p for p in (*self.positive, *self.nonnegative) if p not in params.names]
        if unknown:
            raise ModelError(f"sign-checked parameters {unknown} are not parameters of {name!r}.")
        self.parameters = params
        self._check_theta(params.theta)

    # ------------------------------------------------------------------ sizes
    @property
    def n(self) -> int:
        """Number of generalized coordinates."""
        return self.layout.n

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.layout.m

    @property
    def ny(self) -> int:
        """Number of tracked outputs."""
        return self.layout.ny

    # ------------------------------------------------------------- parameters
    @property
    def theta(self) -> FloatArray:
        """Parameter vector the kernels read (base then derived values)."""
        return self.parameters.theta

    @property
    def param_names(self) -> tuple[str, ...]:
        """Names of ``theta``'s entries."""
        return self.parameters.names

    def _check_theta(self, theta: FloatArray) -> FloatArray:
        names = self.parameters.names
        for name in self.positive:
            v = theta[names.index(name)]
            if not v > 0.0:
                raise ModelError(f"model parameter `{name}` must be > 0{self._unit(name)}, got {v}.")
        for name in self.nonnegative:
            v = theta[names.index(name)]
            if not v >= 0.0:
                raise ModelError(f"model parameter `{name}` must be >= 0{self._unit(name)}, got {v}.")
        return theta

    def _unit(self, name: str) -> str:
        u = self.units.get(name)
        return f" [{u}]" if u else ""

    @property
    def params(self) -> dict[str, float]:
        """Parameter values by name (base and derived)."""
        return self.parameters.as_dict()

    def param(self, name: str) -> float:
        """One parameter value."""
        return self.parameters.value(name)

    def with_params(self, **values: float) -> MechanicalModel:
        """A copy with some base parameters changed (e.g. the plant's ``b + Delta b``). Shares the kernels."""
        params = self.parameters.replaced(values)
        self._check_theta(params.theta)
        clone = object.__new__(type(self))
        clone.__dict__.update(self.__dict__)
        clone.parameters = params
        return clone

    # ------------------------------------------------ numpy conveniences (allocate)
    def _point(self, q: ArrayLike, dq: ArrayLike | None = None, ddq: ArrayLike | None = None,
               u: ArrayLike | None = None, t: float = 0.0, delta: ArrayLike | None = None) -> FloatArray:
        return self.layout.pack(q=q, dq=dq, ddq=ddq, u=u, t=t, dtil=delta)

    def mass_matrix(self, q: ArrayLike) -> FloatArray:
        """``M(q)``, shape (n, n)."""
        return self.kernels.mass.value(self._point(q), self.theta).reshape(self.n, self.n)

    def residual(self, q: ArrayLike, dq: ArrayLike, ddq: ArrayLike, u: ArrayLike, t: float = 0.0,
                 delta: ArrayLike | None = None) -> FloatArray:
        """``M ddq + g - A u + delta`` (eq. 8), shape (n,)."""
        return self.kernels.res.value(self._point(q, dq, ddq, u, t, delta), self.theta)

    def acceleration(self, q: ArrayLike, dq: ArrayLike, u: ArrayLike, t: float = 0.0,
                     delta: ArrayLike | None = None) -> FloatArray:
        """``ddq`` solving eq. (8) for the given input and disturbance force, shape (n,)."""
        z = self._point(q, dq, None, u, t, delta)
        bias = self.kernels.res.value(z, self.theta)
        return np.linalg.solve(self.kernels.mass.value(z, self.theta).reshape(self.n, self.n), -bias)

    def output(self, q: ArrayLike) -> FloatArray:
        """Tracked output ``y = h(q)`` (eq. 10), shape (ny,)."""
        return self.kernels.output.value(self._point(q), self.theta)

    def momentum(self, q: ArrayLike, dq: ArrayLike) -> FloatArray:
        """``p = M(q) dq`` (eq. 16)."""
        return self.kernels.momentum.value(self._point(q, dq), self.theta)

    def hamiltonian(self, q: ArrayLike, dq: ArrayLike) -> float:
        """Total energy ``H = 1/2 p^T M^-1 p + V`` (eq. 16) [J]."""
        e = self.kernels.energy.value(self._point(q, dq), self.theta)
        return float(e[0] + e[1])

    def momentum_rate(self, q: ArrayLike, dq: ArrayLike, u: ArrayLike) -> FloatArray:
        """``-grad_q H - D grad_p H + G u`` (eq. 17 without the disturbance)."""
        return self.kernels.momentum_rate.value(self._point(q, dq, None, u), self.theta)

    def check_state(self, x: ArrayLike, name: str = "x") -> FloatArray:
        """Validate a state ``x = (q, dq)`` of length 2n; return it as a float vector."""
        return as_vector(x, name, 2 * self.n)

    def __repr__(self) -> str:
        ps = ", ".join(f"{k}={self.param(k):g}" for k in self.parameters.base_names)
        return f"{type(self).__name__}({self.name!r}, n={self.n}, m={self.m}, {ps})"
