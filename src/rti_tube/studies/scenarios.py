"""The paper's examples as data: named scenarios of Sect. 5 (system, plant, grid, reference, tuning).

Every scenario is a frozen :class:`Scenario`; :func:`get_scenario` returns one by name and
:data:`SCENARIOS` lists them. The paper gives its references only as figures; the passage
points below are our design, chosen to fit the text (a rest-to-rest motion of ``x2`` early on,
the system at rest for ``6 < t < 24`` where "c is constant", and a return at the end; see
``docs/reproduction.md``).
"""

from __future__ import annotations

import functools
import inspect
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from scipy.interpolate import PchipInterpolator

from .._typing import FloatArray
from .._validate import as_vector, integer, is_real, one_of, optional_real, real, text
from ..errors import SettingsError
from ..systems import inertia_wheel as iwp
from ..transcription.problems import Reference, check_output_limits
from .catalog import about
from .system import INERTIA_WHEEL, TWO_MASS, System, _kind_of, _call_factory, import_object, resolve_system

__all__ = ["ReferenceSpec", "Scenario", "SCENARIOS", "get_scenario", "scenario_names", "field_help"]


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
    tube_gain_weight : float
        Cost of the dynamic tube's gain, ``weight sum_i kappa_i^2 h`` (``TubeGain.weight``), for
        ``"p3_dynamic"`` [1/s].
    tube_gain_step : float
        Proximal weight of a gain's change per tick (``TubeGain.step_weight``), for ``"p3_dynamic"``
        [-].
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
    tube_gain_weight: float = 0.1
    tube_gain_step: float = 0.0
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


_TM_POINTS_T = (0.0, 2.0, 4.0, 6.0, 24.0, 26.0, 28.0, 30.0)
_TM_POINTS_Y = (1.0, 1.1, 1.4, 1.5, 1.5, 1.4, 1.1, 1.0)
#: The sampled tube (p3_tube, docs/decisions.md F3) holds for the damper range b in [7, 11] N s/m (the
#: model's 7 to the campaigns' 7 + 4; the scenario's plant has 9), no unknown force (linear spring) and
#: the transcription's one-step error at h = 0.25 s: 1.5x its largest value along the nominal run on the
#: model itself (at the first tick, x1' = 0.83 m/s), per state component.
_TM_TUBE = dict(tube_plant_params=((("b", 7.0),), (("b", 11.0),)), tube_force=(0.0, 0.0),
                tube_prediction=(0.0126, 0.0053, 0.1, 0.037))
_TM = dict(x0=(0.5, 1.0, 0.8294, -0.0027), tf=30.0, n_intervals=120, tolerance=0.12,
           k_a=1.0, R=0.5, gamma_obj=0.7, tube_Q=100.0, plant_params=(("b", 9.0),), plant_integrator="DOP853", substeps=1,
           **_TM_TUBE)
_TM_SMOOTH = ReferenceSpec(kind="pchip", times=_TM_POINTS_T, values=_TM_POINTS_Y)
#: The two-mass example with the method at work (the README's first command): the paper's plant (b = 9 against
#: the model's 7), reference and tolerance, and an output limit below the reference's plateau, x2 <= 1.45 m, that
#: every controller must ride for 18 s. Inside the MPCs: |u| <= 15 N, the limits elastic with W = 1e4 1/m^2 s (an
#: exact penalty for the tube-MPCs), a soft terminal, 4 integrator steps per period (the plan's one-step error then
#: 0.16 mm instead of 3.5 mm, T1); k_m = 2: the MPC's input on top of the law (with the paper's k_m = k_a = 1 the
#: plant receives the law alone, A8). The tube holds for the damper range b in [7, 11] and the integrator's error
#: (derived from the scenario: 1.5x the largest one-step error along the feed-forward).
_TM_LIMIT = dict(y_limits=(0.8, 1.45), limit_weight=1e4, u_max=15.0, terminal="soft", substeps=4, k_m=2.0,
                 tube_prediction=())

#: Inertia wheel, Sect. 5.2 as printed: q(0) = (0, 0.01) rad, q'(0) = (0.1874, 0.1074) rad/s.
_IWP_X0 = (0.0, 0.01, 0.1874, 0.1074)
#: q2 reference (our design, the paper gives none): a rest-to-rest quintic of the wheel angle
#: from its initial value 0.01 rad to 0.1 rad over the whole horizon.
_IWP_REF = ReferenceSpec(kind="smoothstep", times=(0.0, 0.15), values=(0.01, 0.1))
#: The printed disturbance read at acceleration level (E14): the force M (18, 0) [N m].
_IWP_DELTA = tuple(float(v) for v in iwp.paper_disturbance(iwp.inertia_wheel_pendulum()))
#: The printed numbers of Sect. 5.2.1 (one integrator step per period, as the paper); the observer gain is the printed gamma = 3.5 with the library's
#: default form Gamma = gamma I (E8).
_IWP = dict(tf=0.15, n_intervals=120, tolerance=0.0015, R=5.0, gamma_obj=0.7, observer_gamma=3.5, substeps=1,
            reference=_IWP_REF, disturbance=_IWP_DELTA, tube_force=tuple(abs(v) for v in _IWP_DELTA))
#: The paper's IDA-PBC numbers (m1 = 0.4, m3 = 5, psi = 1, k_p = 2, k_v = 0.8) for the printed scenarios; the
#: others use the library's default design, stable with the plant's friction (docs/decisions.md F1).
_PAPER = (("tuning", "paper"),)
#: The working tuning with the ancillary law in the loop (docs/decisions.md F4): k_a = 0.25, k_m = k_a + 1 (the
#: MPC input on top of the law), P3 weight R = 0.05 and the sampled-tube P3's tracking weight tube_Q = 1e4 on
#: a receding 8-node (8.75 ms) window: the smallest nominal max |q2_d - q2| of the sampled-tube P3 over
#: k_a in {0.25, 0.5, 1}, R in {0.005, 0.05}, Q in {1e4, 1e5}. P2 keeps Q = 100 (with 1e4 its nominal max
#: error is 1 % smaller). The sampled tube holds for the printed disturbance as a bound on an unknown
#: force, |delta| = (0.2229, 0.0449) N m (its estimate is predicted; the error of the estimate must stay inside).
_IWP_WORKING = dict(k_m=1.25, k_a=0.25, R=0.05, tube_Q=1e4, horizon="receding", N_receding=8,
                    tube_force=tuple(abs(v) for v in _IWP_DELTA))
#: Larger angles (Figs. 11, 12; our design): the pendulum starts beyond the angle at which gravity
#: balances the printed disturbance (q1* = asin(0.2229/a3) = 0.525 rad), so it leans slowly
#: further out and q1 stays above 0.2 rad (Fig. 11) and 1 rad (Fig. 12) over the horizon.
_IWP_X0_FIG11 = (0.6, 0.01, 0.1874, 0.1074)
_IWP_X0_FIG12 = (1.0, 0.01, 0.1874, 0.1074)

SCENARIOS: dict[str, Scenario] = {}


def _add(s: Scenario) -> None:
    SCENARIOS[s.name] = s


def _tm(**kw: Any) -> Scenario:
    return TWO_MASS.scenario(**{**_TM, **kw})


def _iw(**kw: Any) -> Scenario:
    return INERTIA_WHEEL.scenario(**{**_IWP, **kw})


_add(_tm(**about("two_mass"), reference=_TM_SMOOTH, **_TM_LIMIT))
_add(_tm(**about("two_mass_paper"), reference=_TM_SMOOTH))
_add(_tm(**about("two_mass_free_ic"), reference=_TM_SMOOTH, ff_ic="free"))
_add(_tm(**about("two_mass_linear_interp"),
         reference=ReferenceSpec(kind="linear", times=_TM_POINTS_T, values=_TM_POINTS_Y)))
_add(_tm(**about("two_mass_pulse"), reference=ReferenceSpec(kind="pulse", times=(6.0, 18.0), values=(1.0, 1.5))))
_add(_tm(**about("two_mass_nonlinear"), model_options=(("spring", "nonlinear"),), reference=_TM_SMOOTH))
# the printed tuning falls (docs/decisions.md E14, E18)
_add(_iw(**about("inertia_wheel_printed"), x0=_IWP_X0, k_m=20.0, k_a=-4.0, design_options=_PAPER))
_add(_iw(**about("inertia_wheel"), x0=_IWP_X0, **_IWP_WORKING))
_add(_iw(**about("inertia_wheel_q1_02_printed"), x0=_IWP_X0_FIG11, k_m=10.0, k_a=-5.0, design_options=_PAPER))
_add(_iw(**about("inertia_wheel_q1_02"), x0=_IWP_X0_FIG11, **_IWP_WORKING))
_add(_iw(**about("inertia_wheel_q1_1_printed"), x0=_IWP_X0_FIG12, k_m=2.0, k_a=-1.2, design_options=_PAPER))
_add(_iw(**about("inertia_wheel_q1_1"), x0=_IWP_X0_FIG12, **_IWP_WORKING))


def get_scenario(name: str) -> Scenario:
    """A scenario: a shipped one by name, or ``"package.module:attr"`` naming a user's Scenario or System.

    A System gives its default scenario (:meth:`System.scenario`); ``attr`` may also be a
    function without arguments returning either. ``SettingsError`` names the known scenarios
    otherwise.
    """
    if not isinstance(name, str):
        raise SettingsError(f"a scenario is named by a string, got {name!r}.")
    if name in SCENARIOS:
        return SCENARIOS[name]
    if ":" not in name:
        raise SettingsError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)} "
                            "(or 'package.module:attr' for your own scenario or system).")
    return _import_scenario(name)


@functools.lru_cache(maxsize=64)
def _import_scenario(ref: str) -> Scenario:
    obj, gave = _call_factory(import_object(ref), ref, (Scenario, System), "an rti_tube Scenario or System")
    if isinstance(obj, System):
        object.__setattr__(obj, "_ref", ref)
        obj = obj.scenario()
    if not isinstance(obj, Scenario):
        raise SettingsError(f"{ref!r} {gave} {_kind_of(obj)}, not an rti_tube Scenario or System (expected one, or "
                            "a function without arguments that returns one).")
    return obj


def field_help() -> dict[str, tuple[str, str]]:
    """Every :class:`Scenario` field -> (its type, its one-line meaning with the unit), read from the
    Attributes section of the class docstring (so the command's ``--set help`` cannot drift from it).

    An entry naming several fields (``tf, n_intervals : float, int``) gives each its own type and
    the shared meaning. The meaning is the entry's first sentence, with the reST markup removed.
    """
    doc = inspect.cleandoc(Scenario.__doc__ or "")
    body = doc.split("Attributes\n----------\n", 1)[1]
    entries: list[tuple[str, list[str]]] = []
    for line in body.splitlines():
        if line and not line[0].isspace() and " : " in line:
            entries.append((line, []))
        elif entries and line.strip():
            entries[-1][1].append(line.strip())
    out: dict[str, tuple[str, str]] = {}
    for head, text in entries:
        names, _, kinds = head.partition(" : ")
        fields = [n.strip() for n in names.split(",")]
        parts = [t.strip() for t in kinds.split(",")]
        # "float, int" types two fields one each; "float, optional" or "tuple of (name, value)" types them all
        types = parts if (len(parts) == len(fields) > 1 and "(" not in kinds and "optional" not in parts) \
            else [kinds.strip()] * len(fields)
        plain = re.sub(r":\w+:`~?(?:[\w.]+\.)?(\w+)`", r"\1", " ".join(text)).replace("``", "")
        m = re.search(r"(?<!e\.g)(?<!i\.e)(?<!eq)(?<!Fig)\.(\s|$)", plain)
        first = plain[: m.start() + 1] if m else plain
        for f, t in zip(fields, types):
            out[f] = (t, first)
    return out


def scenario_names() -> list[str]:
    return list(SCENARIOS)
