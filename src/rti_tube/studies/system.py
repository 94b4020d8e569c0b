"""System: a user's underactuated system as every application entry point takes it.

A :class:`System` bundles what the application layer needs beyond the model and the design:
factories for both (with their structural options, e.g. a nonlinear spring or the paper's
printed tuning), the typical magnitudes of the transcription variables (derived automatically
when not given), the units and names used in figures, the physical envelope of the state (the
divergence test of a run and the plausibility bounds of a measurement) and the defaults of a
closed-loop study (initial state, grid, reference, tolerance, weights, plant deviations).

The two examples of the paper are :data:`TWO_MASS` and :data:`INERTIA_WHEEL`. A user's own
system is declared the same way in the user's own module and named by its import path
``"package.module:attr"`` wherever a system is expected (``Scenario(system=...)``,
``rti-tube run --system package.module:attr``, a campaign spec's ``system = "..."``)::

    import rti_tube as rt
    MY_SYSTEM = rt.System(name="my_system", model=my_model, design=my_design,
                          defaults=dict(x0=(...), tf=10.0, n_intervals=100, tolerance=0.05,
                                        reference=rt.ReferenceSpec(kind="smoothstep", times=(0, 5), values=(0, 1))))

A :class:`Scenario` is one closed-loop study of a system (its reference a :class:`ReferenceSpec`);
it is defined here, beside the System it names, because each needs the other
(:meth:`System.scenario` builds one, a Scenario resolves its system); the shipped scenarios and
their lookup by name are :mod:`rti_tube.studies.scenarios`.

``docs/your-own-system.md`` walks through one from the equations to a closed loop with a tube.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.util
import inspect
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy.interpolate import PchipInterpolator

from .._typing import ArrayLike, FloatArray
from .._validate import as_vector, integer, is_real, one_of, optional_real, real, text
from ..ancillary.ida_pbc import IdaPbcDesign
from ..errors import SettingsError
from ..models.symbolic import SymbolicModel
from ..systems import inertia_wheel as iwp
from ..systems import two_mass as tm
from ..transcription.problems import Reference, check_output_limits
from .catalog import SYSTEM_INDEX

__all__ = ["System", "Units", "Envelope", "TWO_MASS", "INERTIA_WHEEL", "SYSTEMS", "resolve_system",
           "derive_scale", "import_object", "SCALE_KINDS", "Scenario", "ReferenceSpec"]

#: The kinds of transcription variables that :class:`~rti_tube.transcription.problems.Scaling`
#: scales: positions, velocities, accelerations, pseudo-accelerations, inputs (P2/P3), the tube
#: width, its rate and their time derivatives (P3), the ancillary input (P3) and the slack of
#: elastic output limits.
SCALE_KINDS = ("q", "dq", "ddq", "a", "u", "c", "alpha", "dc", "dalpha", "u_aux", "s_y")


@dataclass(frozen=True, slots=True, kw_only=True)
class Units:
    """Units and names used in messages and figures.

    Attributes
    ----------
    position, velocity, input : str
        Units of ``q``, ``dq`` and ``u`` (e.g. ``"m"``, ``"m/s"``, ``"N"``).
    coordinate : str
        Symbol of the coordinates in legends (``"x"`` gives ``x1, x2``).
    output : str
        Name of the tracked output in legends.
    """

    position: str = "-"
    velocity: str = "-/s"
    input: str = "-"
    coordinate: str = "q"
    output: str = "y"

    def __post_init__(self) -> None:
        for name in ("position", "velocity", "input", "coordinate", "output"):
            text(getattr(self, name), f"Units.{name}")


@dataclass(frozen=True, slots=True, kw_only=True)
class Envelope:
    """The physically plausible state: ``|q_i| <= q_max[i]`` and ``|dq_i| <= dq_max[i]`` (``inf``: unbounded).

    A closed-loop run counts as diverged (it stops, recorded) when the true state leaves the
    envelope; measurements outside it are implausible.
    """

    q_max: tuple[float, ...] = ()
    dq_max: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("q_max", "dq_max"):
            vals = getattr(self, name)
            if isinstance(vals, (str, bytes)) or not isinstance(vals, (tuple, list, np.ndarray)) \
                    or not all(is_real(v) for v in vals):
                raise SettingsError(f"`Envelope.{name}` must be a sequence of bounds, got {vals!r}.")
            t = tuple(float(v) for v in vals)
            if any(math.isnan(v) or v <= 0.0 for v in t):
                raise SettingsError(f"`Envelope.{name}` must hold bounds > 0 (inf: unbounded), got {t}.")
            object.__setattr__(self, name, t)
        if self.q_max and self.dq_max and len(self.q_max) != len(self.dq_max):
            raise SettingsError(f"`Envelope.q_max` and `Envelope.dq_max` need as many bounds (one per coordinate), "
                                f"got {len(self.q_max)} and {len(self.dq_max)}.")

    def check_size(self, n: int) -> None:
        for name in ("q_max", "dq_max"):
            k = len(getattr(self, name))
            if k not in (0, n):
                raise SettingsError(f"`Envelope.{name}` has {k} bounds for a system with n = {n} coordinates.")

    def contains(self, x: FloatArray) -> bool:
        """Whether the state ``x = (q, dq)`` is finite and inside the envelope."""
        if not np.all(np.isfinite(x)):
            return False
        n = x.shape[0] // 2
        self.check_size(n)
        if self.q_max and np.any(np.abs(x[:n]) > np.asarray(self.q_max)):
            return False
        return not (self.dq_max and np.any(np.abs(x[n:]) > np.asarray(self.dq_max)))


@dataclass(frozen=True, kw_only=True, eq=False)
class System:
    """An underactuated system, its IDA-PBC design and the defaults of a closed-loop study.

    Three fields are required: ``name``, ``model`` and ``design``; every other one has a default
    (``scale``: derived; ``units``: ``"-"``; ``envelope``: unbounded; no tube width limit, no
    named perturbations, no defaults). To run the system by name (``rti-tube run --system``,
    :meth:`scenario`, a campaign's ``system = ...``), ``defaults`` must also give the
    :class:`~rti_tube.studies.scenarios.Scenario` fields that have no default of their own:
    ``x0``, ``tf``, ``n_intervals``, ``reference`` and ``tolerance`` (``name`` and
    ``description`` default to the system's). For the sampled-tube controller ``"p3_tube"``
    the defaults should also bound what its plan does not know: ``tube_force``,
    ``tube_measurement``, ``tube_prediction`` or ``tube_plant_params`` (the Scenario says what
    each bounds, with units; with none of them ``"p3_tube"`` is refused).

    Attributes
    ----------
    name : str
        Name of the system (labels, the shipped systems' registry).
    model : callable
        ``model(**model_options) -> SymbolicModel``: the nominal model (a
        :class:`~rti_tube.models.symbolic.SymbolicModel` is accepted too, for a system without
        options).
    design : callable
        ``design(model, **design_options) -> IdaPbcDesign``: the ancillary design for a model
        (an :class:`~rti_tube.ancillary.ida_pbc.IdaPbcDesign` is accepted too).
    scale : mapping str -> float, optional
        Typical magnitude of each transcription variable kind (:data:`SCALE_KINDS`; kinds not
        given are derived). ``None``: all derived by :func:`derive_scale`.
    units : Units
    envelope : Envelope
        Plausible states; also the divergence test of a run.
    tube_width_limit : callable, optional
        ``limit(design) -> c_max`` [J]: the largest tube width that is still a bounded
        neighbourhood of the target (for a periodic ``V_d``; the checked mathematics (docs/paper-errata.md) E13). ``None``: no limit.
    perturbations : mapping str -> callable
        Named plant perturbations for robustness campaigns, beyond the generic ones (a parameter
        offset ``param.NAME``, the disturbance scale, initial-state offsets, sensor noise):
        ``perturb(plant_model, value, nominal_model) -> plant_model``, applied in this order.
    input_range : tuple of float, optional
        The actuator's range ``|u_i| <= input_range[i]`` [input units], one value or one per
        input: no recovery input (a fallback, a shifted plan, the inputs after a re-acquisition of
        the sensor) exceeds it (:class:`~rti_tube.control.recovery.RecoverySettings`). ``None``:
        not declared (the recovery bound is 3x the feed-forward's envelope).
    defaults : mapping
        Default fields of a :class:`~rti_tube.studies.scenarios.Scenario` of this system
        (``x0``, ``tf``, ``n_intervals``, ``reference``, ``tolerance`` are needed by
        :meth:`scenario`; weights, limits, tube bounds, ... optional): :meth:`scenario` starts
        from them.
    description : str
        One line on the system (``rti-tube list``, reports).
    """

    name: str
    model: Callable[..., SymbolicModel] | SymbolicModel
    design: Callable[..., IdaPbcDesign] | IdaPbcDesign
    scale: Mapping[str, float] | None = None
    units: Units = field(default_factory=Units)
    envelope: Envelope = field(default_factory=Envelope)
    tube_width_limit: Callable[[IdaPbcDesign], float] | None = None
    perturbations: Mapping[str, Callable[[Any, float, Any], Any]] = field(default_factory=dict)
    input_range: tuple[float, ...] | None = None
    defaults: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise SettingsError(f"`System.name` must be a non-empty string, got {self.name!r}.")
        if not (callable(self.model) or isinstance(self.model, SymbolicModel)):
            raise SettingsError("`System.model` must be a SymbolicModel or a factory model(**options).")
        if not (callable(self.design) or isinstance(self.design, IdaPbcDesign)):
            raise SettingsError("`System.design` must be an IdaPbcDesign or a factory design(model, **options).")
        if self.scale is not None:
            for k, v in self.scale.items():
                if k not in SCALE_KINDS:
                    raise SettingsError(f"`System.scale` has an unknown kind {k!r}; the kinds are {SCALE_KINDS}.")
                if not (is_real(v) and math.isfinite(float(v)) and float(v) > 0.0):
                    raise SettingsError(f"`System.scale[{k!r}]` must be a positive magnitude, got {v!r}.")
        if not isinstance(self.units, Units):
            raise SettingsError("`System.units` must be a Units.")
        if not isinstance(self.envelope, Envelope):
            raise SettingsError("`System.envelope` must be an Envelope.")
        if not isinstance(self.defaults, Mapping):
            raise SettingsError("`System.defaults` must be a mapping of Scenario fields.")
        if not isinstance(self.perturbations, Mapping) or not all(
                isinstance(k, str) and callable(v) for k, v in self.perturbations.items()):
            raise SettingsError("`System.perturbations` must map names to functions perturb(plant, value, nominal).")
        if self.tube_width_limit is not None and not callable(self.tube_width_limit):
            raise SettingsError("`System.tube_width_limit` must be a function limit(design) -> c_max, or None.")
        text(self.description, "System.description")
        if self.input_range is not None:
            r: Any = (self.input_range,) if is_real(self.input_range) else self.input_range
            if not isinstance(r, (tuple, list)) or not r or not all(
                    is_real(v) and math.isfinite(float(v)) and float(v) > 0.0 for v in r):
                raise SettingsError(f"`System.input_range` must be one or more numbers > 0, got {self.input_range!r}.")
            object.__setattr__(self, "input_range", tuple(float(v) for v in r))

    # ------------------------------------------------------------------ building
    def build_model(self, **options: Any) -> SymbolicModel:
        """The nominal model with the given structural options."""
        if isinstance(self.model, SymbolicModel):
            if options:
                raise SettingsError(f"system {self.name!r} has a fixed model: it takes no model options, "
                                    f"got {sorted(options)}.")
            return self.model
        try:
            model = self.model(**options)
        except TypeError as exc:
            raise SettingsError(f"system {self.name!r}: bad model options {options}: {exc}") from None
        if not isinstance(model, SymbolicModel):
            raise SettingsError(f"system {self.name!r}: the model factory returned {type(model).__name__}, "
                                "not a SymbolicModel.")
        self.envelope.check_size(model.n)
        return model

    def build_design(self, model: SymbolicModel, **options: Any) -> IdaPbcDesign:
        """The ancillary design of ``model`` with the given options."""
        if isinstance(self.design, IdaPbcDesign):
            if options:
                raise SettingsError(f"system {self.name!r} has a fixed design: it takes no design options, "
                                    f"got {sorted(options)}.")
            if self.design.model is not model:
                raise SettingsError(f"system {self.name!r} has a fixed design built for its own model; "
                                    "give a design factory to use other model options.")
            return self.design
        try:
            design = self.design(model, **options)
        except TypeError as exc:
            raise SettingsError(f"system {self.name!r}: bad design options {options}: {exc}") from None
        if not isinstance(design, IdaPbcDesign):
            raise SettingsError(f"system {self.name!r}: the design factory returned {type(design).__name__}, "
                                "not an IdaPbcDesign.")
        return design

    def scenario(self, **fields: Any) -> Any:
        """A :class:`~rti_tube.studies.system.Scenario` of this system: :attr:`defaults` updated by ``fields``."""
        kw: dict[str, Any] = {"name": self.name, "description": self.description}
        kw.update(self.defaults)
        kw.update(fields)
        kw["system"] = self
        required = [f.name for f in dataclasses.fields(Scenario)
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
        missing = [f for f in required if f not in kw]
        if missing:
            raise SettingsError(f"system {self.name!r}: a scenario needs {', '.join(missing)}, which neither "
                                f"`System.defaults` nor the call gives ({', '.join(required)} have no default "
                                "of their own).")
        try:
            return Scenario(**kw)
        except TypeError as exc:
            raise SettingsError(f"system {self.name!r}: {exc}") from None

    def __repr__(self) -> str:
        return f"System({self.name!r})"

    def __reduce__(self) -> Any:
        # a shipped or imported system pickles by reference (a campaign worker resolves the same object)
        ref = getattr(self, "_ref", None) or (self.name if SYSTEMS.get(self.name) is self else None)
        if ref is not None:
            return (resolve_system, (ref,))
        return (_rebuild_system, (tuple((f, getattr(self, f)) for f in _FIELDS),))


_FIELDS = ("name", "model", "design", "scale", "units", "envelope", "tube_width_limit", "perturbations", "defaults",
           "description")


def _rebuild_system(items: tuple[tuple[str, Any], ...]) -> System:
    return System(**dict(items))


# ---------------------------------------------------------------------------- a scenario of a system
@dataclass(frozen=True, kw_only=True)
class ReferenceSpec:
    """An output reference through passage points.

    ``kind``: ``"pchip"`` (smooth, shape preserving, C1), ``"linear"`` (piecewise linear through
    the same points), ``"pulse"`` (``low`` outside ``[t_on, t_off)``, ``high`` inside) or
    ``"smoothstep"`` (quintic rest-to-rest from ``values[0]`` to ``values[1]`` over ``times``).
    """

    kind: Literal["pchip", "linear", "pulse", "smoothstep"]
    times: tuple[float, ...]
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        one_of(self.kind, "kind", ("pchip", "linear", "pulse", "smoothstep"))
        for name in ("times", "values"):
            v = getattr(self, name)
            if not isinstance(v, (tuple, list, np.ndarray)) or not all(is_real(a) for a in v):
                raise SettingsError(f"`{name}` of a reference must be a sequence of real numbers, got {v!r}.")
            t = tuple(float(a) for a in v)
            if not all(math.isfinite(a) and abs(a) <= 1e12 for a in t):
                raise SettingsError(f"`{name}` of a reference must be finite, got {t}.")
            object.__setattr__(self, name, t)
        if len(self.times) != len(self.values) or len(self.times) < 2:
            raise SettingsError("`times` and `values` of a reference need the same length >= 2.")
        span = max(1.0, self.times[-1] - self.times[0])
        if np.any(np.diff(self.times) <= 1e-9 * span):
            raise SettingsError(f"reference `times` must increase (by more than 1e-9 of their span), got {self.times}.")

    def covers(self, t0: float, tf: float) -> bool:
        """Whether the reference is defined on ``[t0, tf]``.

        Passage-point references (``"pchip"``, ``"linear"``) are defined between their first and
        last point only; ``"pulse"`` and ``"smoothstep"`` hold their end values and cover any span.
        """
        if self.kind in ("pulse", "smoothstep"):
            return True
        tol = 1e-9 * max(1.0, abs(tf))
        return self.times[0] <= t0 + tol and self.times[-1] >= tf - tol

    def __call__(self, t: FloatArray) -> FloatArray:
        tt = np.asarray(t, dtype=np.float64)
        T, V = np.asarray(self.times), np.asarray(self.values)
        if self.kind == "pchip":
            return PchipInterpolator(T, V, extrapolate=False)(np.clip(tt, T[0], T[-1]))
        if self.kind == "linear":
            return np.interp(tt, T, V)
        if self.kind == "pulse":
            return np.where((tt >= T[0]) & (tt < T[1]), V[1], V[0])
        s = np.clip((tt - T[0]) / (T[1] - T[0]), 0.0, 1.0)
        return V[0] + (V[1] - V[0]) * (10 * s**3 - 15 * s**4 + 6 * s**5)


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """One closed-loop study: a system, its plant, grid, reference and tuning.

    Seven fields have no default: ``name``, ``system``, ``x0``, ``tf``, ``n_intervals``,
    ``reference`` and ``tolerance`` (a :class:`~rti_tube.studies.system.System`'s ``defaults``
    supply them for :meth:`System.scenario`); every other field has the default shown in the
    signature. On the command line every field is set with ``--set KEY=VALUE`` (a JSON value);
    ``rti-tube run SCENARIO --set help`` prints this list with the scenario's values. The first
    sentence of each entry below is its one-line meaning, with its unit in brackets
    (``[output]``: the unit of the tracked output, ``[position]``, ``[velocity]``, ``[input]``:
    the system's :class:`~rti_tube.studies.system.Units`; ``[-]``: dimensionless).

    Attributes
    ----------
    name : str
        Name of the study, used in file names and labels [-].
    system : str or System
        The system under study: a :class:`~rti_tube.studies.system.System`, a shipped system's name
        (``"two_mass"``, ``"inertia_wheel"``) or a user's ``"package.module:attr"`` [-].
    x0 : tuple
        Initial state ``(q, dq)`` of the plant, ``2 n`` values [position, velocity].
    tf, n_intervals : float, int
        Time grid ``t_k = k tf / n_intervals``: the horizon ``tf`` [s] and its number of sampling
        intervals [-]. The sampling period is ``h = tf / n_intervals`` (A10: 120 intervals, 121 nodes).
    reference : ReferenceSpec
        The output reference ``y_d(t)`` through passage points [output]. On the command line a JSON
        object ``{"kind": ..., "times": [...], "values": [...]}`` (times [s]).
    tolerance : float
        Output error ``|y_d - y|`` above which Algorithm 1 switches the MPC on [output]. It is
        also the band the verdict of a run checks after the MPC phase.
    figure, description : str
        The paper's figure the scenario reproduces, and a one-line description (labels only) [-].
    model_options, design_options : tuple of (name, value)
        Structural options of the system's model and design factories, as ``(name, value)`` pairs [-].
        Two-mass: ``spring``; ``tuning``; inertia wheel: ``reading``, ``m1``, ...
    k_v, tube_bound : float, optional
        Override the design's damping injection ``k_v`` and its tube bound ``eps`` (eq. 25) or
        ``mu`` (eq. 36) [the design's own units]; ``None``: the design's own value.
    plant_params : tuple of (name, value)
        Parameters of the true plant that differ from the model, ``(name, value)`` pairs [the
        model's parameter units]. The two-mass plant has ``b = 9`` N s/m against the model's 7.
    disturbance : tuple of float
        Constant generalized force on the plant, one value per coordinate [input] (``()``: none).
    k_m, k_a : float
        Policy gains of eq. (52): the plant receives ``pi = k_m u + k_a u_aux``, the MPC's input
        ``u`` and the IDA-PBC law's ``u_aux`` [-].
    R, gamma_obj, alpha_min : float
        P3's cost ``sum [gamma_obj alpha^2 + R u^2] h``: the input weight ``R`` [1/input^2 s], the
        weight of the tube rate ``gamma_obj`` [-] and the lower bound ``alpha_min`` of the tube
        rate ``alpha`` [-].
    ff_Q, ff_R : float
        Weights of the feed-forward problem P1 on the output error [1/output^2 s] and the input
        [1/input^2 s].
    ff_ic : {"fixed", "free"}
        Initial state of P1: the plant's ``x0`` (``"fixed"``) or its own choice (``"free"``,
        the paper's reading; paper-errata 6.1) [-].
    p2_Q, p2_R : float
        Weights of the baseline MPC P2 on the output error [1/output^2 s] and the input's change
        [1/input^2 s] (not given by the paper).
    fixed_alpha : float
        The constant tube rate of the controller ``p3_fixed_alpha`` [-].
    observer_gamma : float
        Gain of the disturbance observer (immersion and invariance, ``Gamma = gamma I``) [-]; 0
        disables the observer.
    inner_substeps : int
        Ancillary-law evaluations per sampling period while the MPC is on [-] (1: the input held
        over the period, zero-order hold; E18).
    horizon : {"shrinking", "receding"}
        The MPC's window: from the current tick to ``tf`` (``"shrinking"``) or ``N_receding``
        nodes ahead (``"receding"``) [-].
    N_receding : int
        Nodes of the receding window, the current one included [-].
    blowup_bound : float
        The run stops, counted as diverged, when ``max |x|`` exceeds this [position, velocity];
        also when the state leaves the system's
        :class:`~rti_tube.studies.system.Envelope` (inertia wheel: fallen).
    plant_integrator : {"Radau", "BDF", "DOP853", "genalpha"}
        Integrator of the true plant (``Plant(integrator=...)``) [-]. Under a zero-order hold the
        plant sees its open-loop dynamics, which are not stiff for either example; the two-mass
        scenarios use ``"DOP853"`` (ten times faster than Radau, same states to ~1e-9:
        ``tests/paper``), the inertia wheel keeps Radau.
    u_max : float, optional
        Input limit imposed inside the MPCs and on the supervisor's input [input]: ``|u| <= u_max``
        in P2, ``|k_m u + k_a u_aux| <= u_max`` in P3 (not in the paper; ``None``: no limit).
    y_limits : (float, float), optional
        Output limits ``(lo, hi)`` imposed inside the MPCs [output]: plain in P2, tightened by the
        tube in P3 (C1); ``None``: none.
    limit_weight : float, optional
        Weight of the elastic output limits' slack [1/output^2 s]; ``None``: hard output limits
        (``TubeMPCProblem.limit_weight``).
    terminal : {"hard", "soft"}
        Terminal condition of P2 and P3 [-] (``"p3_coupled"`` is always soft). With input limits
        a hard terminal equality on a short window can make the QP infeasible (C4).
    input_hold : {"zoh", "foh"}
        How P1-P3 model the input between nodes [-]: held (``"zoh"``, the default, what
        ``step()`` returns) or ramped to the next node's (``"foh"``; the plant then ramps it too; T1).
    substeps : int, optional
        Integrator steps of the transcription per sampling period [-] (T1). ``None`` (the
        default): derived when the problem is built, the fewest steps over which the fastest mode
        of the model, open loop or under the ancillary law (linearized at the reference's start),
        turns by at most 1 rad per step (:func:`rti_tube.studies.experiment.integration_steps`):
        one generalized-alpha step over a mode that turns by 1.3 rad per period mispredicts the
        policy the tube-MPC plans with, and its closed loop oscillates (docs/decisions.md D5).
        The paper's own scenarios set 1.
    tube_force : tuple of float
        Bounds on the unknown generalized forces on the true plant, one per coordinate [input];
        ``()``: none. What the sampled tube of ``"p3_tube"`` must hold for
        (``TubeBounds.force``; docs/decisions.md F3); a bound > 0 also makes ``"p3_tube"`` the
        scenario's own controller.
    tube_measurement : tuple of float
        Bounds on the measurement error, one per state component [position, velocity]; ``()``:
        none. For ``"p3_tube"`` (``TubeBounds.measurement``).
    tube_prediction : tuple of float
        Bounds on the plan's one-step prediction error, one per state component [position,
        velocity]; ``()``: none. For ``"p3_tube"``: the transcription's integrator against the
        exact sampled model (``TubeBounds.prediction``).
    tube_Q : float, optional
        Weight of the tracking term of the tube-MPCs (``"p3_tube"``, ``"p3_dynamic"``) [1/output^2 s];
        ``None``: the feed-forward's trade-off ``R ff_Q / ff_R`` (:meth:`tracking_weight`).
    tube_plant_params : tuple of parameter sets
        The true plants the tube of ``"p3_tube"`` must hold for, each as ``(name, value)`` pairs
        of the model's parameters [the model's parameter units], e.g. the ends of a damping range.
        ``"p3_tube"`` needs at least one of ``tube_force``, ``tube_measurement``,
        ``tube_prediction`` > 0 or a ``tube_plant_params`` entry: with none its tube has zero width
        and it is refused.
    tube_gain_weight : float or "tube"
        Cost of the dynamic tube's gain, ``weight sum_i kappa_i^2 h`` (``TubeGain.weight``), for
        ``"p3_dynamic"`` [1/s]; ``"tube"``: derived from the tracking weight and the one-step tube.
    tube_gain_step : float
        Proximal weight of a gain's change per tick (``TubeGain.step_weight``), for ``"p3_dynamic"``
        [-].
    effort_reference : {"feedforward", "zero"}
        What the sampled tube-MPCs' (``"p3_tube"``, ``"p3_dynamic"``) effort term is measured from:
        ``"feedforward"`` (default), the MPC input that makes the policy apply the feed-forward along its own
        motion (:func:`~rti_tube.control.feedforward.policy_input_reference`), so that the plan pays only for
        departing from it; ``"zero"``: ``R u^2`` as in the paper (docs/decisions.md D7) [-].
    tube_limit_penalty : {"scenario", "derived"}
        The elastic output limits' penalty of the sampled tube-MPCs (``"p3_tube"``, ``"p3_dynamic"``) [-].
        ``"scenario"`` (default): ``limit_weight`` for both the quadratic and the exact (linear) penalty.
        ``"derived"``: the quadratic weight is the tracking weight (:meth:`tracking_weight`), and the linear
        one is ``2 W (y_hi - y_lo) N``, the tracking cost of an output pinned a whole limit span from its
        reference at each of the window's ``N`` nodes. Where the error stays within that span, this bounds the
        limit rows' multipliers, so the penalty stays exact, and it keeps the QP's cost scale the tracking's (docs/decisions.md D6, "Why those QPs stop
        at the limit"). P2 keeps ``limit_weight``.
    switch_lookahead : int, optional
        Periods over which the feed-forward alone must keep the output limits (with its own tube) for
        Algorithm 1 to leave the MPC off, for the sampled tubes with ``y_limits`` [-]; ``None``: the
        MPC's window length less one, at most 40 (docs/decisions.md D3).
    notes : tuple of str
        Free-text remarks kept with the scenario (reports) [-].
    """

    name: str
    system: str | System
    x0: tuple[float, ...]
    tf: float
    n_intervals: int
    reference: ReferenceSpec
    tolerance: float
    figure: str = ""
    description: str = ""
    model_options: tuple[tuple[str, Any], ...] = ()
    design_options: tuple[tuple[str, Any], ...] = ()
    k_v: float | None = None
    tube_bound: float | None = None
    plant_params: tuple[tuple[str, float], ...] = ()
    disturbance: tuple[float, ...] = ()
    k_m: float | None = None
    k_a: float = 1.0
    R: float = 0.5
    gamma_obj: float = 0.7
    alpha_min: float = 1e-3
    ff_Q: float = 2e4
    ff_R: float = 1.0
    ff_ic: Literal["fixed", "free"] = "fixed"
    p2_Q: float = 100.0
    p2_R: float = 0.5
    fixed_alpha: float = 0.5
    observer_gamma: float = 0.0
    inner_substeps: int = 1
    horizon: Literal["shrinking", "receding"] = "shrinking"
    N_receding: int = 40
    blowup_bound: float = 1e6
    plant_integrator: Literal["Radau", "BDF", "DOP853", "genalpha"] = "Radau"
    u_max: float | None = None
    y_limits: tuple[float, float] | None = None
    limit_weight: float | None = None
    terminal: Literal["hard", "soft"] = "hard"
    input_hold: Literal["zoh", "foh"] = "zoh"
    substeps: int | None = None
    tube_force: tuple[float, ...] = ()
    tube_measurement: tuple[float, ...] = ()
    tube_prediction: tuple[float, ...] = ()
    tube_Q: float | None = None
    tube_plant_params: tuple[tuple[tuple[str, float], ...], ...] = ()
    tube_gain_weight: float | Literal["tube"] = 0.1
    tube_gain_step: float = 0.0
    effort_reference: Literal["feedforward", "zero"] = "feedforward"
    tube_limit_penalty: Literal["scenario", "derived"] = "scenario"
    switch_lookahead: int | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        text(self.name, "name", empty=False)
        if not isinstance(self.system, (str, System)):
            raise SettingsError(f"`system` must be a System, a shipped name or 'package.module:attr', got {self.system!r}.")
        if not isinstance(self.reference, ReferenceSpec):
            raise SettingsError(f"`reference` must be a ReferenceSpec, got {type(self.reference).__name__}.")
        text(self.figure, "figure")
        text(self.description, "description")
        for name in ("model_options", "design_options", "plant_params"):
            v = getattr(self, name)
            if isinstance(v, Mapping):
                v = tuple(sorted(v.items()))
            if isinstance(v, (str, bytes)):
                raise SettingsError(f"`{name}` must be (name, value) pairs, got {v!r}.")
            try:
                v = tuple((str(k), val) for k, val in v)
            except (TypeError, ValueError):
                raise SettingsError(f"`{name}` must be (name, value) pairs, got {getattr(self, name)!r}.") from None
            object.__setattr__(self, name, v)
        for k, val in self.plant_params:
            real(val, f"plant_params[{k!r}]")
        real(self.tf, "tf", lo=0.0, lo_open=True, hi=1e6, unit="s")
        integer(self.n_intervals, "n_intervals", lo=2, hi=10**6)
        real(self.tolerance, "tolerance", lo=0.0, lo_open=True, hi=1e12)
        integer(self.inner_substeps, "inner_substeps", lo=1, hi=1000)
        x0 = as_vector(self.x0, "x0", error=SettingsError)
        if x0.shape[0] < 2 or x0.shape[0] % 2:
            raise SettingsError(f"`x0` must be a state (q, dq) of even length, got {x0.shape[0]} values.")
        object.__setattr__(self, "x0", tuple(float(v) for v in x0))
        if self.disturbance:
            d = as_vector(self.disturbance, "disturbance", x0.shape[0] // 2, error=SettingsError)
            object.__setattr__(self, "disturbance", tuple(float(v) for v in d))
        for name in ("k_v", "tube_bound", "u_max", "limit_weight", "tube_Q"):
            optional_real(getattr(self, name), name, lo=0.0, lo_open=True, hi=1e12)
        if self.k_m is not None:
            real(self.k_m, "k_m", lo=-1e6, hi=1e6)
        real(self.k_a, "k_a", lo=-1e6, hi=1e6)
        for name in ("R", "gamma_obj", "ff_Q", "ff_R", "p2_Q", "p2_R", "tube_gain_weight", "tube_gain_step"):
            if not (name == "tube_gain_weight" and self.tube_gain_weight == "tube"):
                real(getattr(self, name), name, lo=0.0, hi=1e12)
        real(self.alpha_min, "alpha_min", lo=0.0, lo_open=True, hi=1e6)
        real(self.fixed_alpha, "fixed_alpha", lo=0.0, lo_open=True, hi=1e6)
        if self.fixed_alpha < self.alpha_min:
            raise SettingsError(f"`fixed_alpha` ({self.fixed_alpha}) is below `alpha_min` ({self.alpha_min}).")
        real(self.observer_gamma, "observer_gamma", lo=0.0, hi=1e6)
        real(self.blowup_bound, "blowup_bound", lo=0.0, lo_open=True)
        if not self.reference.covers(0.0, self.tf):
            raise SettingsError(f"the reference of {self.name!r} is defined on [{self.reference.times[0]}, "
                                f"{self.reference.times[-1]}] s and does not cover the horizon [0, {self.tf}] s (`tf`).")
        one_of(self.plant_integrator, "plant_integrator", ("Radau", "BDF", "DOP853", "genalpha"))
        one_of(self.terminal, "terminal", ("hard", "soft"))
        one_of(self.effort_reference, "effort_reference", ("feedforward", "zero"))
        one_of(self.tube_limit_penalty, "tube_limit_penalty", ("scenario", "derived"))
        one_of(self.horizon, "horizon", ("shrinking", "receding"))
        one_of(self.ff_ic, "ff_ic", ("fixed", "free"))
        one_of(self.input_hold, "input_hold", ("zoh", "foh"))
        if self.substeps is not None and (isinstance(self.substeps, bool) or not isinstance(self.substeps, (int, np.integer))
                                          or self.substeps < 1):
            raise SettingsError(f"`substeps` must be None (derived) or an integer >= 1, got {self.substeps!r}.")
        if self.y_limits is not None:
            check_output_limits(self.y_limits, None)
            object.__setattr__(self, "y_limits", tuple(float(v) for v in self.y_limits))  # type: ignore[union-attr]
        integer(self.N_receding, "N_receding", lo=2, hi=10**6)
        if self.switch_lookahead is not None:
            integer(self.switch_lookahead, "switch_lookahead", lo=1, hi=10**6)
        if self.horizon == "receding" and self.N_receding > self.n_intervals + 1:
            raise SettingsError(f"`horizon` 'receding' with `N_receding` = {self.N_receding} nodes exceeds the grid's "
                                f"{self.n_intervals + 1} samples (`n_intervals` + 1).")
        if not isinstance(self.notes, (tuple, list)) or not all(isinstance(v, str) for v in self.notes):
            raise SettingsError(f"`notes` must be a tuple of strings, got {self.notes!r}.")
        for name in ("tube_force", "tube_measurement", "tube_prediction"):
            v = getattr(self, name)
            try:
                vv = tuple(float(a) for a in v)
            except (TypeError, ValueError):
                raise SettingsError(f"`{name}` must be a sequence of numbers, got {v!r}.") from None
            if not all(np.isfinite(a) and a >= 0.0 for a in vv):
                raise SettingsError(f"`{name}` must be finite and >= 0, got {vv}.")
            object.__setattr__(self, name, vv)
        if self.tube_force and len(self.tube_force) != x0.shape[0] // 2:
            raise SettingsError(f"`tube_force` has {len(self.tube_force)} values but `x0` has {x0.shape[0]} entries "
                                f"(n = {x0.shape[0] // 2} coordinates): one of them is for another system.")
        for name in ("tube_measurement", "tube_prediction"):
            if getattr(self, name) and len(getattr(self, name)) != x0.shape[0]:
                raise SettingsError(f"`{name}` has {len(getattr(self, name))} values but `x0` has {x0.shape[0]} "
                                    "entries: one of them is for another system.")
        try:
            tpp = tuple(tuple((str(k), float(v)) for k, v in (ps.items() if isinstance(ps, Mapping) else ps))
                        for ps in self.tube_plant_params)
        except (TypeError, ValueError):
            raise SettingsError("`tube_plant_params` must be a sequence of parameter sets, each (name, value) pairs, "
                                f"got {self.tube_plant_params!r}.") from None
        object.__setattr__(self, "tube_plant_params", tpp)

    @property
    def h(self) -> float:
        """Sampling period [s]."""
        return self.tf / self.n_intervals

    @property
    def system_def(self) -> System:
        """The :class:`~rti_tube.studies.system.System` this scenario names."""
        return resolve_system(self.system)

    @property
    def system_name(self) -> str:
        """The system's name (for labels)."""
        return self.system_def.name

    def sampled_reference(self) -> Reference:
        """The reference on the grid; fails if it does not cover ``[0, tf]``."""
        t = self.h * np.arange(self.n_intervals + 1)
        if not self.reference.covers(0.0, self.tf):
            raise SettingsError(f"the reference of {self.name!r} does not cover [0, {self.tf}] s.")
        vals = self.reference(t)
        if not np.all(np.isfinite(vals)):
            raise SettingsError(f"the reference of {self.name!r} is not finite on [0, {self.tf}] s.")
        return Reference(vals, self.h)

    def policy_gains(self, controller: str) -> tuple[float, float]:
        """``(k_m, k_a)`` of eq. (52) for a controller kind: ``k_m`` as given, else the paper's 1 for its literal P3
        (``"p3"``, ``"p3_fixed_alpha"``) and ``k_a + 1`` for the P3 variants whose plan is driven by the policy: the
        MPC's input on top of the law (with ``k_m = k_a`` the plant receives the law alone, whatever the MPC
        plans, A8)."""
        if self.k_m is not None:
            return float(self.k_m), float(self.k_a)
        if controller in ("p3", "p3_fixed_alpha"):
            return 1.0, float(self.k_a)
        return float(self.k_a) + 1.0, float(self.k_a)

    def tracking_weight(self) -> float:
        """The tube-MPC's tracking weight: ``tube_Q`` as given, else the feed-forward's trade-off ``R ff_Q / ff_R``
        between the output error and the input [1/output^2 s]."""
        if self.tube_Q is not None:
            return float(self.tube_Q)
        return float(self.R) * float(self.ff_Q) / float(self.ff_R) if self.ff_R > 0.0 else float(self.p2_Q)

    def with_(self, **changes: object) -> Scenario:
        """A modified copy (``dataclasses.replace``)."""
        return replace(self, **changes)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- automatic scales
def derive_scale(design: IdaPbcDesign, x0: ArrayLike, reference: FloatArray, h: float,
                 given: Mapping[str, float] | None = None) -> dict[str, float]:
    """Typical magnitudes of the transcription variables from the ancillary closed loop.

    The nominal model is simulated under its own IDA-PBC law (``u = u_ida``, no tube action),
    regulating to the reference's first sample from ``x0`` and then following the reference
    (held between samples) over its whole length. Each kind's magnitude is the largest absolute
    value seen (positions: also ``x0`` and the reference), floored at a small fraction of the
    next kind so that no scale is zero. Kinds in ``given`` are kept. A model whose closed loop
    blows up falls back to the magnitudes of ``x0`` and the reference.
    """
    from scipy.integrate import solve_ivp

    model = design.model
    n = model.n
    x = as_vector(x0, "x0", 2 * n)
    ref = np.asarray(reference, dtype=np.float64).reshape(-1, model.ny)
    K = ref.shape[0]
    T = max(K - 1, 1) * h

    def law(t: float, xx: FloatArray) -> FloatArray:
        k = min(int(t / h), K - 1)
        return design.u_ida(xx, r=ref[k])

    def rhs(t: float, xx: FloatArray) -> FloatArray:
        u = law(t, xx)
        return np.concatenate([xx[n:], model.acceleration(xx[:n], xx[n:], u, t)])

    ts = np.linspace(0.0, T, min(max(K, 50), 2000))
    pos = max(float(np.max(np.abs(x[:n]))), float(np.max(np.abs(ref))), 1e-3)
    scale = {"q": pos}
    try:
        sol = solve_ivp(rhs, (0.0, T), x, t_eval=ts, method="LSODA", rtol=1e-6, atol=1e-9)
        X = sol.y.T if sol.success else np.zeros((0, 2 * n))
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        X = np.zeros((0, 2 * n))
    if X.shape[0] and np.all(np.isfinite(X)) and float(np.max(np.abs(X))) < 1e6 * max(pos, 1.0):
        U = np.array([law(t, xx) for t, xx in zip(ts, X)])
        DDQ = np.array([model.acceleration(xx[:n], xx[n:], u, t) for t, xx, u in zip(ts, X, U)])
        Hd = np.array([design.H_d(xx, r=ref[min(int(t / h), K - 1)]) for t, xx in zip(ts, X)])
        scale["q"] = max(pos, float(np.max(np.abs(X[:, :n]))))
        scale["dq"] = float(np.max(np.abs(X[:, n:])))
        scale["ddq"] = float(np.max(np.abs(DDQ)))
        scale["u"] = float(np.max(np.abs(U)))
        scale["c"] = float(np.max(np.abs(Hd)))
    # floors: a kind that never moved (a system at rest) gets a magnitude from its neighbours
    tsc = max(h, 1e-6)
    scale["dq"] = max(scale.get("dq", 0.0), scale["q"] / max(T, 10 * tsc), 1e-6)
    scale["ddq"] = max(scale.get("ddq", 0.0), scale["dq"] / max(T, 10 * tsc), 1e-6)
    scale["a"] = scale["ddq"]
    scale["u"] = max(scale.get("u", 0.0), 1e-6)
    scale["u_aux"] = scale["u"]
    scale["c"] = max(scale.get("c", 0.0), 1e-9)
    scale["dc"] = max(scale["c"] / max(T, 10 * tsc), 1e-9)
    scale["alpha"] = 0.01   # alpha sits near alpha_min (1e-3) in the literal P3 (A7)
    scale["dalpha"] = 0.01
    scale["s_y"] = max(0.1 * scale["q"], 1e-6)
    out = {k: float(v) for k, v in scale.items()}
    if given:
        out.update({k: float(v) for k, v in given.items()})
    return out


# ---------------------------------------------------------------------------- the paper's systems
def _two_mass_model(*, spring: str = "linear", **params: float) -> SymbolicModel:
    return tm.two_mass_spring_damper(spring=spring, **params)  # type: ignore[arg-type]


def _two_mass_design(model: SymbolicModel, *, tuning: str = "corrected", k_v: float = 1.0,
                     eps: float = 1.0) -> IdaPbcDesign:
    return tm.two_mass_design(model, tuning=tuning, k_v=k_v, eps=eps)  # type: ignore[arg-type]


def _two_mass_k11(plant: Any, k11: float, nominal: Any) -> Any:
    """The plant's spring ``k1 = k10 + k11 x1^2`` (``k10``: the linear model's ``k1``) [N/m^3]."""
    if "k11" in plant.params:
        return plant.with_params(k11=k11)
    p = dict(plant.params)
    p["k10"] = p.pop("k1")
    return _two_mass_model(spring="nonlinear", **p).with_params(k11=k11)


def _two_mass_delta_b(plant: Any, delta_b: float, nominal: Any) -> Any:
    """The plant's damper ``b_model + delta_b`` [N s/m] (paper: 2)."""
    return plant.with_params(b=nominal.param("b") + delta_b)


def _iwp_model(**params: float) -> SymbolicModel:
    return iwp.inertia_wheel_pendulum(**params)


def _iwp_design(model: SymbolicModel, *, reading: str = "corrected", **tuning: float) -> IdaPbcDesign:
    return iwp.inertia_wheel_design(model, reading=reading, **tuning)  # type: ignore[arg-type]


#: Two-mass-spring-damper of Sect. 5.1 (model options: ``spring``; design options: ``tuning``,
#: ``k_v``, ``eps``).
TWO_MASS = System(
    name="two_mass", model=_two_mass_model, design=_two_mass_design, scale=tm.TYPICAL_SCALE,
    units=Units(position="m", velocity="m/s", input="N", coordinate="x", output="x2"),
    perturbations={"k11": _two_mass_k11, "delta_b": _two_mass_delta_b},
    description=SYSTEM_INDEX["two_mass"],
)
#: Inertia-wheel pendulum of Sect. 5.2 (design options: ``reading`` and the tuning of
#: :func:`~rti_tube.systems.inertia_wheel.inertia_wheel_design`). The pendulum has fallen when
#: ``|q1| > pi/2``.
INERTIA_WHEEL = System(
    name="inertia_wheel", model=_iwp_model, design=_iwp_design, scale=iwp.TYPICAL_SCALE,
    units=Units(position="rad", velocity="rad/s", input="N m", coordinate="q", output="q2"),
    envelope=Envelope(q_max=(math.pi / 2, math.inf)), tube_width_limit=iwp.max_tube_width,
    description=SYSTEM_INDEX["inertia_wheel"],
)
#: The shipped systems by name.
SYSTEMS: dict[str, System] = {s.name: s for s in (TWO_MASS, INERTIA_WHEEL)}


def import_object(ref: str) -> Any:
    """The object named by ``"package.module:attr"`` or ``"path/to/file.py:attr"`` (``attr`` may be dotted).

    A module path is imported as usual (the ``rti-tube`` command puts the working directory on
    ``sys.path`` first, as ``python -m`` does); a ``.py`` path is loaded from that file, with its
    directory put first on ``sys.path`` (as ``python path/to/file.py`` does), so that the file
    can import the modules beside it.
    """
    mod_name, _, attr = ref.rpartition(":")
    if not mod_name or not attr:
        raise SettingsError(f"expected 'package.module:attr' or 'file.py:attr', got {ref!r}.")
    where = mod_name
    try:
        if mod_name.endswith(".py"):
            path = Path(mod_name)
            if not path.is_file():
                raise SettingsError(f"no such file {mod_name!r} (in {ref!r}).")
            folder = str(path.resolve().parent)
            if folder not in sys.path:   # the file's own imports of its sibling modules
                sys.path.insert(0, folder)
            spec = importlib.util.spec_from_file_location(f"rti_tube_user_{path.stem}", path)
            if spec is None or spec.loader is None:
                raise SettingsError(f"cannot load {mod_name!r} as a Python module.")
            mod = importlib.util.module_from_spec(spec)
            sys.modules[spec.name] = mod
            try:
                spec.loader.exec_module(mod)
            except BaseException:
                sys.modules.pop(spec.name, None)
                raise
        else:
            where = _module_file(mod_name)
            mod = importlib.import_module(mod_name)
    except SettingsError:
        raise
    except ImportError as exc:
        raise SettingsError(f"cannot import the module of {ref!r}: {exc}") from None
    except SystemExit as exc:
        # a module that exits while it is imported must not end the command silently with its own code
        raise SettingsError(f"importing {where!r} (for {ref!r}) called sys.exit({exc.code!r})") from None
    except Exception as exc:  # noqa: BLE001 - the user's module: its error is named, in one line
        raise SettingsError(f"importing {where!r} (for {ref!r}) raised {type(exc).__name__}: {exc}") from None
    obj: Any = mod
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise SettingsError(f"module {mod_name!r} has no attribute {attr!r} ({ref!r}).")
        obj = getattr(obj, part)
    return obj


def _module_file(mod_name: str) -> str:
    """The file a module would be imported from (its name when it cannot be found)."""
    try:
        spec = importlib.util.find_spec(mod_name)
    except (ImportError, ValueError):
        return mod_name
    return str(spec.origin) if spec is not None and spec.origin else mod_name


def _kind_of(obj: Any) -> str:
    """What an object is, in words, for an error message."""
    if isinstance(obj, type):
        return f"the class {obj.__name__}"
    if inspect.isroutine(obj):
        return f"the function {getattr(obj, '__name__', '?')}{_signature(obj)}"
    if inspect.ismodule(obj):
        return f"the module {obj.__name__}"
    return f"a {type(obj).__name__}"


def _signature(obj: Any) -> str:
    """``(m, *, k_p=2.0)``: the parameters without their annotations."""
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return "(...)"
    plain = [p.replace(annotation=inspect.Parameter.empty) for p in sig.parameters.values()]
    return str(sig.replace(parameters=plain, return_annotation=inspect.Signature.empty))


def _call_factory(obj: Any, ref: str, wanted: tuple[type, ...], what: str) -> tuple[Any, str]:
    """``obj`` itself when it is one of ``wanted`` (or not a function), else the result of calling it
    without arguments (a user names an object or a factory of one by ``"module:attr"``), with the
    words for what ``ref`` gave (``"is"`` or ``"returned"``) for the caller's error message.

    A function that needs arguments (a model or design factory, named by mistake) or one whose
    call fails is a ``SettingsError`` naming ``ref`` and ``what`` was expected, never a TypeError.
    """
    if isinstance(obj, wanted) or not inspect.isroutine(obj):
        return obj, "is"
    try:
        inspect.signature(obj).bind()
    except TypeError:
        raise SettingsError(f"{ref!r} names {_kind_of(obj)}, which needs arguments; expected {what} (name the "
                            f"object itself, e.g. the module-level `NAME = rt.System(...)`, or a function without "
                            "arguments that returns one).") from None
    except ValueError:   # no signature to check (a builtin): call it and see
        pass
    try:
        return obj(), f"names {_kind_of(obj)}, which returned"
    except SettingsError:
        raise
    except SystemExit as exc:
        raise SettingsError(f"{ref!r}: calling {_kind_of(obj)} called sys.exit({exc.code!r})") from None
    except Exception as exc:  # noqa: BLE001 - the user's factory: one line naming it, not a traceback
        raise SettingsError(f"{ref!r}: calling {_kind_of(obj)} raised {type(exc).__name__}: {exc}") from None


@functools.lru_cache(maxsize=64)
def _import_system(ref: str) -> System:
    obj, gave = _call_factory(import_object(ref), ref, (System,), "an rti_tube System")
    if not isinstance(obj, System):
        raise SettingsError(f"{ref!r} {gave} {_kind_of(obj)}, not an rti_tube System (expected a System, or a "
                            "function without arguments that returns one).")
    object.__setattr__(obj, "_ref", ref)
    return obj


def resolve_system(ref: str | System) -> System:
    """A :class:`System` from a shipped name, an import path ``"package.module:attr"`` or a System.

    ``attr`` may name a System or a function without arguments that returns one.
    """
    if isinstance(ref, System):
        return ref
    if not isinstance(ref, str):
        raise SettingsError(f"a system is a System, a shipped name or 'package.module:attr', got {ref!r}.")
    if ref in SYSTEMS:
        return SYSTEMS[ref]
    return _import_system(ref)
