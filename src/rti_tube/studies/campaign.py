"""Robustness campaigns: scenario x controller x uncertainty, run on Dask, one resumable table.

A campaign is a :class:`CampaignSpec`, loaded by :func:`load_spec` from a TOML file (``tomllib``)
or a JSON file with the same keys::

    name = "two_mass"
    scenarios = ["two_mass"]                     # rti_tube.scenarios names
    controllers = ["ff", "p2", "p3"]             # experiment.CONTROLLERS kinds (omitted: each scenario's own)
    mode = "sample"                              # or "grid"
    n_samples = 125
    seed = 2021
    [overrides]                                  # scenario fields for every case (optional)
    tf = 10.0
    [uncertainty]
    delta_b = { uniform = [0.0, 4.0] }
    x0_offset = { normal = [0.0, [0.05, 0.05, 0.05, 0.05]] }
    noise_std = [0.0, 0.001]                     # a bare list is a list of values
    [limits]
    tracking_error = 0.15
    input = 15.0

Every uncertainty sample is applied to every scenario and controller, so the controllers are
compared on the same Monte Carlo sample (and the same measurement-noise sequence). Cases are
deterministic functions of ``(spec, index)``; each has a stable id, a hash of everything that
determines its row (scenario and overrides, controller, plant perturbation, initial-state
offset, noise std and seed, limits) -- not of the library's code: delete the table after
changing a controller.

Uncertainty dimensions (``[uncertainty]``), each a constant, a list of values (``values``), a
``uniform = [lo, hi]`` or a ``normal = [mean, std]`` range:

* ``param.NAME``: the plant's parameter ``NAME`` is the scenario's plant value plus this offset
  (its ``plant_params`` entry, else the model's value; any system whose model has that
  parameter). The two-mass scenarios' plant has ``b = 9`` against the model's 7, so
  ``param.b = 1`` gives a plant with ``b = 10``;
* a perturbation the system declares (:attr:`rti_tube.studies.system.System.perturbations`);
  the two-mass system: ``delta_b`` (the damper is ``b_model + delta_b`` [N s/m], paper 2: the
  model's value, not the plant's, as the paper defines it) and
  ``k11`` (the spring is ``k1 = k10 + k11 x1^2`` with ``k10`` the model's ``k1`` [N/m^3], on
  the linear-spring scenarios an unmodelled nonlinearity);
* ``disturbance_scale``: the plant's force is ``scale * delta`` (scenarios with a disturbance;
  paper 1);
* ``x0_offset``: added to the scenario's ``x0`` [the state's units]; each value or bound a
  scalar (every component) or a vector of the state's length; the feed-forward P1 stays the one
  planned from the nominal ``x0`` (the plan does not know where the plant really starts);
* ``noise_std``: standard deviation of white Gaussian noise added to the state fed to the
  controller (supervisor, MPC, observer) every tick; scalar or a state-length vector; the
  metrics use the true plant states.

Scenarios are shipped names or ``"package.module:attr"`` (a Scenario, or a System whose default
scenario is used); ``system = "package.module:attr"`` alone runs that system's default scenario.

``mode = "grid"`` takes the product of the ``values`` of every dimension; ``mode = "sample"``
draws ``n_samples`` samples, sample ``s`` of dimension ``d`` from ``default_rng([seed, s, d])``,
so raising ``n_samples`` or adding a dimension leaves the other draws unchanged.

A worker runs :func:`rti_tube.campaign_case.run_case` per case; rows go to the table of
:mod:`rti_tube.campaign_table`. :func:`run_campaign` runs on a ``dask.distributed``
``LocalCluster`` of ``workers`` processes with one thread each, or on an existing scheduler by
address; ``workers=0`` runs in this process (debugging). Each row is appended as it arrives.

Resume semantics: the table is read first; every case whose id is already in it (a finished,
diverged or errored run alike) is skipped; the rest is computed. CSV rows are written by one
``write`` of a whole line, flushed and ``fsync``-ed, so a killed campaign leaves whole rows and
at most one truncated last line, which is cut off on restart (that case is computed again).
Parquet tables (``.parquet``, needs pyarrow) are rewritten atomically (temporary file +
``os.replace``) at most every 2 s and at the end: a kill loses at most those seconds of results,
never the file. A lock (``flock``) keeps a second campaign off the same table. A task the cluster
loses (a worker killed) is not written, so the next invocation computes it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.util
import itertools
import json
import math
import os
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from . import experiment
from .campaign_case import LIMIT_NAMES, Case, apply_overrides, run_case
from .campaign_table import COLUMN_NAMES, COLUMNS, CampaignTable, read_table, summarize
from ..errors import SettingsError
from .scenarios import Scenario, get_scenario

__all__ = ["Dimension", "Limits", "CampaignSpec", "Case", "CampaignReport", "COLUMNS", "COLUMN_NAMES", "load_spec",
           "run_case", "run_campaign", "read_table", "summarize", "spread"]

#: The generic uncertainty dimensions and whether each is a state vector; ``param.NAME`` and the
#: system's own perturbations are scalars.
GENERIC_DIMENSIONS: dict[str, bool] = {"disturbance_scale": False, "x0_offset": True, "noise_std": True}


def _is_vector(name: str) -> bool:
    return GENERIC_DIMENSIONS.get(name, False)


def _dimension_seed(name: str) -> int:
    """A stable per-dimension stream id (adding a dimension leaves the other draws unchanged)."""
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "big")


# ----------------------------------------------------------------------------------------- spec
def _value(v: Any, name: str, vector: bool) -> float | tuple[float, ...]:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise SettingsError(f"uncertainty `{name}`: {v!r} is not a number{' or a state vector' if vector else ''}.") from None
    if not np.all(np.isfinite(a)):
        raise SettingsError(f"uncertainty `{name}`: {v!r} is not finite.")
    if not vector:
        if a.ndim != 0:
            raise SettingsError(f"uncertainty `{name}` is a scalar, got {v!r}.")
        return float(a)
    if a.ndim > 1:
        raise SettingsError(f"uncertainty `{name}` is a scalar or a state vector, got {v!r}.")
    return float(a) if a.ndim == 0 else tuple(float(x) for x in a)


def _as_state(v: float | tuple[float, ...], name: str, nx: int) -> tuple[float, ...]:
    """A scalar broadcast to the state, or a vector of the state's length."""
    if isinstance(v, tuple):
        if len(v) != nx:
            raise SettingsError(f"uncertainty `{name}` is a scalar or a {nx}-vector (the state (q, dq)), got {v!r}.")
        return v
    return (float(v),) * nx


@dataclass(frozen=True, kw_only=True)
class Dimension:
    """One uncertain quantity: a list of values, or a range to sample (exactly one of the three)."""

    name: str
    values: tuple[Any, ...] | None = None          # grid points / discrete choices
    uniform: tuple[Any, Any] | None = None         # [lo, hi]
    normal: tuple[Any, Any] | None = None          # [mean, std]

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or (self.name.startswith("param.") and len(self.name) < 7):
            raise SettingsError(f"an uncertainty dimension needs a name, got {self.name!r}.")
        given = [k for k in ("values", "uniform", "normal") if getattr(self, k) is not None]
        if len(given) != 1:
            raise SettingsError(f"uncertainty `{self.name}` needs exactly one of values, uniform, normal; got {given}.")
        vec = _is_vector(self.name)
        if self.values is not None:
            if len(self.values) < 1:
                raise SettingsError(f"uncertainty `{self.name}`: `values` is empty.")
            object.__setattr__(self, "values", tuple(_value(v, self.name, vec) for v in self.values))
        for k in ("uniform", "normal"):
            pair = getattr(self, k)
            if pair is not None:
                if len(pair) != 2:
                    raise SettingsError(f"uncertainty `{self.name}`: `{k}` is [{'lo, hi' if k == 'uniform' else 'mean, std'}].")
                object.__setattr__(self, k, (_value(pair[0], self.name, vec), _value(pair[1], self.name, vec)))
        if self.uniform is not None and np.any(np.asarray(self.uniform[1]) < np.asarray(self.uniform[0])):
            raise SettingsError(f"uncertainty `{self.name}`: uniform needs lo <= hi, got {self.uniform}.")
        if self.normal is not None and np.any(np.asarray(self.normal[1]) < 0.0):
            raise SettingsError(f"uncertainty `{self.name}`: normal needs std >= 0, got {self.normal}.")
        if self.name == "noise_std":
            if self.normal is not None:
                raise SettingsError("uncertainty `noise_std` is a standard deviation: give values or a uniform range.")
            lows = self.values if self.values is not None else (self.uniform[0],)  # type: ignore[index]
            if any(np.any(np.asarray(v) < 0.0) for v in lows):
                raise SettingsError("uncertainty `noise_std` must be >= 0.")

    @classmethod
    def from_value(cls, name: str, v: Any) -> Dimension:
        """``3.0`` (constant), ``[1, 2]`` (values; a constant vector is ``[[a, b, c, d]]``) or ``{uniform = [lo, hi]}``."""
        if isinstance(v, Mapping):
            unknown = set(v) - {"values", "uniform", "normal"}
            if unknown:
                raise SettingsError(f"uncertainty `{name}`: unknown keys {sorted(unknown)} (values, uniform, normal).")
            return cls(name=name, **{k: tuple(x) for k, x in v.items()})
        if isinstance(v, (list, tuple)):  # a bare list is always a list of values (a vector: [[...]])
            return cls(name=name, values=tuple(v))
        return cls(name=name, values=(v,))

    def draw(self, rng: np.random.Generator, nx: int) -> float | tuple[float, ...]:
        """One sample (a vector dimension: of the state's length ``nx``)."""
        vec = _is_vector(self.name)
        if self.values is not None:
            v = self.values[int(rng.integers(len(self.values)))]
            return _as_state(v, self.name, nx) if vec else v
        lo_hi = self.uniform if self.uniform is not None else self.normal
        assert lo_hi is not None
        a, b = (np.asarray(_as_state(x, self.name, nx) if vec else x, dtype=np.float64) for x in lo_hi)
        shape = (nx,) if vec else ()
        x = rng.uniform(a, b, size=shape) if self.uniform is not None else rng.normal(a, b, size=shape)
        return tuple(float(v) for v in x) if vec else float(x)

    def check_state(self, nx: int) -> None:
        """Vector values and bounds must fit a state of length ``nx``."""
        if not _is_vector(self.name):
            return
        for v in (*(self.values or ()), *(self.uniform or ()), *(self.normal or ())):
            _as_state(v, self.name, nx)


@dataclass(frozen=True, kw_only=True)
class Limits:
    """Constraint limits the runs are checked against (``None``: not checked).

    A sample violates a limit when its magnitude exceeds ``bound * (1 + rtol)``; an input
    saturates when ``|u| >= input * (1 - rtol)``.
    """

    tracking_error: float | None = None    # |y_d - y| at the grid times [m or rad]
    input: float | None = None             # |u| the plant received, peak within each tick [N or N m]
    q1: float | None = None                # |q1| at the grid times (IWP: pendulum angle) [m or rad]
    y_max: float | None = None             # y <= y_max at the grid times (the output, q2) [m or rad]
    y_min: float | None = None             # y >= y_min at the grid times [m or rad]
    rtol: float = 1e-3

    def __post_init__(self) -> None:
        for k in ("tracking_error", "input", "q1"):
            v = getattr(self, k)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SettingsError(f"limit `{k}` must be a positive number, got {v!r}.")
        for k in ("y_max", "y_min"):
            v = getattr(self, k)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise SettingsError(f"limit `{k}` must be a finite number, got {v!r}.")
        if self.y_max is not None and self.y_min is not None and not self.y_min < self.y_max:
            raise SettingsError(f"limits need `y_min` < `y_max`, got {self.y_min} and {self.y_max}.")
        if not (0.0 <= self.rtol < 1.0):
            raise SettingsError(f"limit `rtol` must be in [0, 1), got {self.rtol!r}.")


def _freeze(v: Any) -> Any:
    return tuple(_freeze(x) for x in v) if isinstance(v, (list, tuple)) else v


def _freeze_mapping(d: Mapping[str, Any]) -> tuple[tuple[str, Any], ...]:
    return tuple((k, _freeze_mapping(v) if isinstance(v, Mapping) else _freeze(v)) for k, v in sorted(d.items()))


@dataclass(frozen=True, kw_only=True)
class CampaignSpec:
    """A campaign: scenarios x controllers x uncertainty samples, checked against limits.

    Attributes
    ----------
    name : str
    scenarios : tuple of str
        Scenario names or ``"package.module:attr"`` (:func:`rti_tube.studies.scenarios.get_scenario`).
    system : str, optional
        A system (shipped name or ``"package.module:attr"``); without ``scenarios``, its default
        scenario is the campaign's scenario.
    controllers : tuple of str
        Controller kinds of :data:`rti_tube.experiment.CONTROLLERS` (checked at run time, so a kind
        added there works here unchanged). Empty (the key omitted): each scenario runs its own,
        :func:`~rti_tube.studies.experiment.default_controller` (:meth:`controllers_of`).
    uncertainty : tuple of Dimension
    mode : {"sample", "grid"}
    n_samples : int
        Samples (``mode = "sample"``; required there, not allowed for a grid).
    seed : int
    limits : Limits
    overrides : tuple of (field, value)
        Scenario fields changed for every case (e.g. ``tf``, ``n_intervals`` for short runs).
    """

    name: str
    controllers: tuple[str, ...] = ()
    scenarios: tuple[str, ...] = ()
    system: str | None = None
    uncertainty: tuple[Dimension, ...] = ()
    mode: Literal["sample", "grid"] = "sample"
    n_samples: int | None = None
    seed: int = 0
    limits: Limits = field(default_factory=Limits)
    overrides: tuple[tuple[str, Any], ...] = ()
    #: length of the state (q, dq) of the scenarios, for the state-vector dimensions (derived)
    _nx: int = field(default=0, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.system is not None:
            if not isinstance(self.system, str):
                raise SettingsError(f"`system` must be a name or 'package.module:attr', got {self.system!r}.")
            if not self.scenarios:
                object.__setattr__(self, "scenarios", (self.system,))
        if not self.scenarios:
            raise SettingsError("a campaign needs at least one scenario (or a `system`).")
        for c in self.controllers:
            if c not in experiment.CONTROLLERS:
                raise SettingsError(f"unknown controller {c!r}; known: {', '.join(experiment.CONTROLLERS)}.")
        if len(set(self.scenarios)) != len(self.scenarios) or len(set(self.controllers)) != len(self.controllers):
            raise SettingsError("`scenarios` and `controllers` must not repeat a name.")
        names = [d.name for d in self.uncertainty]
        if len(set(names)) != len(names):
            raise SettingsError(f"an uncertainty dimension is given twice: {names}.")
        nxs = set()
        for s in self.scenarios:
            sc = self.nominal(s)
            nxs.add(len(sc.x0))
            system = sc.system_def
            for d in self.uncertainty:
                if d.name.startswith("param."):
                    par = d.name[len("param."):]
                    model = system.build_model(**dict(sc.model_options))
                    if par not in model.params:
                        raise SettingsError(f"uncertainty `{d.name}`: the model of scenario {s!r} has no parameter "
                                            f"{par!r}; it has {', '.join(model.params)}.")
                elif d.name == "disturbance_scale":
                    if not any(sc.disturbance):
                        raise SettingsError(f"uncertainty `disturbance_scale` needs a disturbance, and scenario {s!r} "
                                            "has none.")
                elif d.name not in GENERIC_DIMENSIONS and d.name not in system.perturbations:
                    known = [*GENERIC_DIMENSIONS, "param.NAME", *system.perturbations]
                    raise SettingsError(f"unknown uncertainty {d.name!r} for scenario {s!r} (system {system.name!r}); "
                                        f"known: {', '.join(known)}.")
        if len(nxs) > 1 and any(_is_vector(d.name) for d in self.uncertainty):
            raise SettingsError(f"the scenarios have states of different lengths {sorted(nxs)}: state-vector "
                                "uncertainties need one length.")
        object.__setattr__(self, "_nx", nxs.pop())
        for d in self.uncertainty:
            d.check_state(self._nx)
        if self.mode == "sample":
            if not (isinstance(self.n_samples, int) and self.n_samples >= 1):
                raise SettingsError(f"`n_samples` must be an integer >= 1 for mode = 'sample', got {self.n_samples!r}.")
        elif self.mode == "grid":
            if self.n_samples is not None:
                raise SettingsError("`n_samples` is for mode = 'sample'; a grid has one case per grid point.")
            bad = [d.name for d in self.uncertainty if d.values is None]
            if bad:
                raise SettingsError(f"mode = 'grid' needs `values` for every dimension; ranges given for {bad}.")
        else:
            raise SettingsError(f"`mode` must be 'sample' or 'grid', got {self.mode!r}.")
        if not isinstance(self.seed, int):
            raise SettingsError(f"`seed` must be an integer, got {self.seed!r}.")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CampaignSpec:
        """From the parsed TOML/JSON (keys as the attributes; ``uncertainty``, ``limits``, ``overrides`` tables)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise SettingsError(f"unknown campaign keys {sorted(unknown)}; known: {', '.join(sorted(known))}.")
        kw = dict(d)
        for k in ("scenarios", "controllers"):
            if isinstance(kw.get(k), str):
                kw[k] = (kw[k],)
            if k in kw:
                kw[k] = tuple(kw[k])
        unc = kw.pop("uncertainty", {}) or {}
        if not isinstance(unc, Mapping):
            raise SettingsError("`uncertainty` must be a table of dimension -> value/range.")
        kw["uncertainty"] = tuple(Dimension.from_value(k, v) for k, v in unc.items())
        lim = kw.pop("limits", {}) or {}
        if not isinstance(lim, Mapping) or set(lim) - {*LIMIT_NAMES, "rtol"}:
            raise SettingsError(f"`limits` must be a table with keys among {', '.join(LIMIT_NAMES)}, rtol.")
        kw["limits"] = Limits(**lim)
        kw["overrides"] = _freeze_mapping(kw.pop("overrides", {}) or {})
        try:
            return cls(**kw)
        except TypeError as exc:
            raise SettingsError(f"campaign spec: {exc}") from None

    def nominal(self, scenario: str) -> Scenario:
        """The scenario with the spec's overrides (what the controllers are designed for)."""
        return apply_overrides(get_scenario(scenario), self.overrides)

    def controllers_of(self, scenario: str) -> tuple[str, ...]:
        """The controllers run on ``scenario``: the spec's, or the scenario's own when the spec names none."""
        return self.controllers or (experiment.default_controller(self.nominal(scenario)),)

    def samples(self) -> list[dict[str, Any]]:
        """The uncertainty samples, in order (a grid point or a random draw each)."""
        dims = sorted(self.uncertainty, key=lambda d: d.name)
        nx = self._nx
        out: list[dict[str, Any]] = []
        if self.mode == "grid":
            axes = [[_as_state(v, d.name, nx) if _is_vector(d.name) else v for v in d.values or ()] for d in dims]
            for point in itertools.product(*axes):
                s = dict(zip((d.name for d in dims), point))
                s["noise_seed"] = _seed_from(("grid", self.seed, sorted(s.items())))
                out.append(s)
        else:
            for i in range(int(self.n_samples)):  # type: ignore[arg-type]
                s = {d.name: d.draw(np.random.default_rng([self.seed, i, _dimension_seed(d.name)]), nx)
                     for d in dims}
                s["noise_seed"] = _seed_from(("sample", self.seed, i))
                out.append(s)
        return out

    def cases(self) -> list[Case]:
        """Every case; index ``(sample * n_scenarios + scenario) * n_controllers + controller``."""
        out: list[Case] = []
        # limits added after the first campaigns enter a case (and its id) only when set, so the
        # ids of existing tables stay valid
        lim = tuple((k, getattr(self.limits, k)) for k in (*LIMIT_NAMES, "rtol")
                    if k not in ("y_max", "y_min") or getattr(self.limits, k) is not None)
        ctrls = {sc: self.controllers_of(sc) for sc in self.scenarios}
        for i, s in enumerate(self.samples()):
            for sc in self.scenarios:
                for c in ctrls[sc]:
                    plant = tuple((k, float(v)) for k, v in s.items()
                                  if k not in GENERIC_DIMENSIONS and k != "noise_seed")
                    out.append(Case(index=len(out), sample=i, scenario=sc, controller=c, plant=plant,
                                    disturbance_scale=s.get("disturbance_scale"),
                                    x0_offset=tuple(s.get("x0_offset", (0.0,) * self._nx)),
                                    noise_std=tuple(s.get("noise_std", (0.0,) * self._nx)),
                                    noise_seed=s["noise_seed"], overrides=self.overrides, limits=lim))
        ids = [c.id for c in out]
        if len(set(ids)) != len(ids):
            raise SettingsError("the spec gives the same case twice (a grid value repeated?).")
        return out


def spread(cases: list[Case], k: int, first: Mapping[str, str] | None = None) -> list[Case]:
    """At most ``k`` of ``cases``, chosen to cover every controller first and every scenario as far as ``k`` allows.

    The cases are grouped by (scenario, controller) pair, each group in case order. Round ``r``
    takes the ``r``-th case of every pair that still has one; within a round the pairs are taken
    greedily, each time the first pair (in case order) that brings a controller not yet taken since
    all were last covered, among those one that brings a scenario not yet taken likewise, and among
    those the scenario's own controller (``first[scenario]``, e.g. its
    :func:`~rti_tube.studies.experiment.default_controller`) before the others. So the first
    ``n_controllers`` cases cover every controller, the scenarios rotate under them, and a ``k``
    below the number of controllers still reaches the scenario's own; the first round's cases are
    the first missing sample of each pair (the controllers compared on the same sample, as the
    campaign is). Deterministic: a repeated ``--limit`` run continues with the next cases.
    """
    if k <= 0:
        return []
    own = dict(first or {})
    groups: dict[tuple[str, str], list[Case]] = {}
    for c in cases:
        groups.setdefault((c.scenario, c.controller), []).append(c)
    pairs = list(groups)
    all_c = {c for _, c in pairs}
    all_s = {s for s, _ in pairs}
    order: list[tuple[str, str]] = []
    seen_c: set[str] = set()
    seen_s: set[str] = set()
    left = list(pairs)
    while left:
        i = max(range(len(left)), key=lambda j: (left[j][1] not in seen_c, left[j][0] not in seen_s,
                                                 own.get(left[j][0]) == left[j][1], -j))
        best = left.pop(i)
        order.append(best)
        seen_c.add(best[1])
        seen_s.add(best[0])
        if seen_c >= all_c:
            seen_c = set()
        if seen_s >= all_s:
            seen_s = set()
    out: list[Case] = []
    for r in range(max(len(g) for g in groups.values()) if groups else 0):
        for p in order:
            if r < len(groups[p]):
                out.append(groups[p][r])
                if len(out) == k:
                    return out
    return out


def load_spec(path: str | os.PathLike[str]) -> CampaignSpec:
    """Read a campaign spec from a ``.toml`` (``tomllib``) or ``.json`` file."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise SettingsError(f"cannot read campaign spec {str(p)!r}: {exc.strerror}.") from None
    try:
        if p.suffix == ".toml":
            data = tomllib.loads(text.decode())
        elif p.suffix == ".json":
            data = json.loads(text)
        else:
            raise SettingsError(f"campaign spec {str(p)!r}: use a .toml or .json file.")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SettingsError(f"campaign spec {str(p)!r} does not parse: {exc}") from None
    if not isinstance(data, Mapping):
        raise SettingsError(f"campaign spec {str(p)!r} must hold a table/object.")
    data = dict(data)
    data.setdefault("name", p.stem)
    return CampaignSpec.from_dict(data)


def _seed_from(obj: Any) -> int:
    h = hashlib.sha256(json.dumps(obj, sort_keys=True, default=list).encode()).digest()
    return int.from_bytes(h[:8], "big") >> 1


# ------------------------------------------------------------------------------------- execution
@dataclass
class CampaignReport:
    """What one invocation of :func:`run_campaign` did."""

    table: Path
    summary_path: Path
    n_cases: int                  # cases of the spec
    n_skipped: int                # already in the table when it started
    n_computed: int               # rows written by this invocation
    n_remaining: int              # cases of the spec still missing from the table
    wall_s: float                 # of the computing part (cluster start included)
    truncated_bytes: int          # cut off a truncated last CSV line on start
    lost: list[tuple[str, str]]   # (case id, message) of tasks the cluster could not run (retried next time)
    summary: str                  # markdown

    @property
    def throughput(self) -> float:
        """Computed runs per second of wall time."""
        return self.n_computed / self.wall_s if self.wall_s > 0 else 0.0


def _distributed() -> Any:
    """Import ``dask.distributed``, or say why it cannot run here (a ``SettingsError``, never an ImportError).

    Two different failures: the package is missing (install it), or it is installed but one of the modules it
    needs does not load in this interpreter (seen on a CI machine whose ``_ssl`` extension was built for
    another Python). The second is named with its cause; ``workers=0`` runs the campaign without Dask.
    """
    try:
        import distributed
    except ImportError as exc:
        if isinstance(exc, ModuleNotFoundError) and exc.name in ("distributed", "dask"):
            raise SettingsError("campaigns on several processes run on dask.distributed: "
                                "pip install 'dask[distributed]' (or run in this process with workers=0 / --workers 0)."
                                ) from None
        raise SettingsError(f"dask.distributed is installed but does not import in this Python "
                            f"({type(exc).__name__}: {exc}); run in this process with workers=0 / --workers 0.") from None
    return distributed


@contextlib.contextmanager
def _client(workers: int, scheduler: str | None) -> Iterator[Any]:
    distributed = _distributed()
    Client, LocalCluster = distributed.Client, distributed.LocalCluster
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=30)
        except OSError as exc:
            raise SettingsError(f"cannot reach the Dask scheduler {scheduler!r}: {exc}") from None
        with client:
            yield client
    else:
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cl, \
                Client(cl) as client:
            yield client


def run_campaign(spec: CampaignSpec, out: str | os.PathLike[str], *, workers: int = 2, scheduler: str | None = None,
                 limit: int | None = None, progress: Callable[[int, int, str], None] | None = None,
                 on_row: Callable[[dict[str, Any]], None] | None = None) -> CampaignReport:
    """Compute the spec's cases missing from the table ``out`` and append them; write the summary.

    Parameters
    ----------
    spec : CampaignSpec
    out : path
        ``.csv`` (default) or ``.parquet`` table; the summary goes to ``<stem>.summary.md`` beside it.
    workers : int
        Processes of the local cluster (one thread each); 0 runs the cases in this process.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``); ``workers`` is then ignored.
    limit : int, optional
        Compute at most this many missing cases, then stop: a sample of the missing cases that
        covers every controller of the spec and, as far as ``limit`` allows, every scenario, the
        scenario's own controller first (:func:`spread`), so that a quick trial reaches every
        controller (or, with fewer cases than controllers, the scenario's own among them).
    progress : callable, optional
        ``progress(k, K, what)`` after each row.
    on_row : callable, optional
        Called with each row after it is written.
    """
    p = Path(out)
    if p.suffix not in (".csv", ".parquet"):
        raise SettingsError(f"the table must be a .csv or .parquet file, got {str(p)!r}.")
    if p.suffix == ".parquet":
        if importlib.util.find_spec("pyarrow") is None:
            raise SettingsError("Parquet tables need pyarrow (pip install pyarrow); use a .csv table.") from None
    if workers < 0 or (limit is not None and limit < 0):
        raise SettingsError("`workers` and `limit` must be >= 0.")
    cases = spec.cases()
    table = CampaignTable(p)
    lost: list[tuple[str, str]] = []
    computed = 0
    t0 = time.perf_counter()
    try:
        done = table.case_ids
        pending = [c for c in cases if c.id not in done]
        n_skipped = len(cases) - len(pending)
        if limit is not None:
            own = {sc: experiment.default_controller(spec.nominal(sc)) for sc in spec.scenarios}
            pending = spread(pending, limit, first=own)

        def write(row: dict[str, Any]) -> None:
            nonlocal computed
            table.append(row)
            computed += 1
            if on_row is not None:
                on_row(row)
            if progress is not None:
                progress(computed, len(pending), f"{row['scenario']}/{row['controller']}")

        if pending and workers == 0 and scheduler is None:
            for c in pending:
                write(run_case(c))
        elif pending:
            as_completed = _distributed().as_completed
            with _client(workers, scheduler) as client:
                futs = {client.submit(run_case, c, key=f"rti-tube-case-{c.id}", pure=False): c for c in pending}
                for fut in as_completed(futs):
                    try:
                        row = fut.result()
                    except Exception as exc:  # noqa: BLE001 - a lost worker: not written, so retried next time
                        lost.append((futs[fut].id, f"{type(exc).__name__}: {exc}"))
                        continue
                    finally:
                        fut.release()
                    write(row)
        wall = time.perf_counter() - t0
    finally:
        table.close()
    ids = {c.id for c in cases}
    rows = [r for r in read_table(p) if r["case_id"] in ids]
    remaining = len(ids - {r["case_id"] for r in rows})
    text = summarize(rows, spec=spec, n_cases=len(cases), run_note=(
        f"This invocation: {computed} runs in {wall:.1f} s ({computed / wall if wall > 0 else 0:.2f} runs/s), "
        f"{n_skipped} already in the table, {remaining} still missing."))
    sp = p.with_name(p.stem + ".summary.md")
    sp.write_text(text)
    return CampaignReport(p, sp, len(cases), n_skipped, computed, remaining, wall, table.truncated_bytes, lost, text)
