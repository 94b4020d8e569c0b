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
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .._validate import integer
from . import experiment
from .campaign_case import LIMIT_NAMES, Case, apply_overrides, run_case
from .campaign_table import COLUMN_NAMES, COLUMNS, CampaignTable, read_table
from ..errors import SettingsError
from .scenarios import Scenario, get_scenario

__all__ = ["Dimension", "Limits", "CampaignSpec", "Case", "CampaignReport", "COLUMNS", "COLUMN_NAMES", "load_spec",
           "run_case", "run_campaign", "read_table", "summarize", "spec_rows", "spread", "MAX_LISTED"]

#: The most cases (or samples) :meth:`CampaignSpec.cases` lists; above it, :meth:`CampaignSpec.iter_cases`.
MAX_LISTED = 1_000_000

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
    max_cases : int, optional
        Refuse a spec with more cases than this (``None``: any size; the cases are generated one
        at a time, so ``limit`` applies before anything is listed).
    adversary : bool
        Every sample also runs under an attack of :func:`rti_tube.studies.adversary.attacks_for`
        (sample ``i`` the attack ``i`` modulo their number: each scenario's attacks in turn),
        under Algorithm 1 (the scenario's switch and tolerance). The attack's force replaces the
        scenario's disturbance and brings its own measurement error (no ``noise_std``); an attack
        on an end of the plant set replaces the sampled plant.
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
    max_cases: int | None = None
    adversary: bool = False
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
            ns = self.n_samples
            if isinstance(ns, float) and math.isfinite(ns) and ns.is_integer():
                object.__setattr__(self, "n_samples", int(ns))     # 1e12 from TOML or JSON
            if isinstance(self.n_samples, bool) or not (isinstance(self.n_samples, int) and self.n_samples >= 1):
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
        if self.mode == "grid":
            # a repeated grid value gives the same case twice: refused here, without listing the cases
            for d, axis in zip(sorted(self.uncertainty, key=lambda d: d.name), self._grid_axes()):
                if len(set(axis)) != len(axis):
                    raise SettingsError(f"the spec gives the same case twice: uncertainty `{d.name}` repeats a grid "
                                        f"value ({list(d.values or ())}).")
        if not isinstance(self.adversary, bool):
            raise SettingsError(f"`adversary` must be true or false, got {self.adversary!r}.")
        if self.adversary and any(d.name == "noise_std" for d in self.uncertainty):
            raise SettingsError("`adversary` brings its own measurement error (the declared bound): drop `noise_std`.")
        if self.adversary:
            for s in self.scenarios:
                sc = self.nominal(s)
                if sc.inner_substeps > 1 or sc.input_hold != "zoh":
                    raise SettingsError(f"`adversary` runs loops whose input is held over the period; scenario {s!r} "
                                        "has inner_substeps > 1 or input_hold != 'zoh'.")
        if self.max_cases is not None:
            integer(self.max_cases, "max_cases", lo=1)
            if self.n_cases > self.max_cases:
                raise SettingsError(f"campaign {self.name!r} has {self.n_cases} cases, more than its `max_cases` = "
                                    f"{self.max_cases}; raise `max_cases` or shrink the spec.")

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

    # ------------------------------------------------------------------ the cases, generated lazily
    def _grid_axes(self) -> list[list[Any]]:
        nx = self._nx
        return [[_as_state(v, d.name, nx) if _is_vector(d.name) else v for v in d.values or ()]
                for d in sorted(self.uncertainty, key=lambda d: d.name)]

    @property
    def n_samples_total(self) -> int:
        """Uncertainty samples of the campaign: ``n_samples``, or the grid's points (computed, not listed)."""
        if self.mode == "grid":
            return math.prod(len(a) for a in self._grid_axes())
        return int(self.n_samples)  # type: ignore[arg-type]

    @property
    def n_cases(self) -> int:
        """Cases of the campaign: samples x scenarios x controllers (computed, not listed)."""
        return self.n_samples_total * len(self.scenarios) * (len(self.controllers) or 1)

    def sample(self, i: int) -> dict[str, Any]:
        """Uncertainty sample ``i`` (a grid point or a random draw), computed on its own."""
        if not 0 <= i < self.n_samples_total:
            raise SettingsError(f"sample {i} is outside the campaign's {self.n_samples_total} samples.")
        dims = sorted(self.uncertainty, key=lambda d: d.name)
        if self.mode == "grid":
            axes = self._grid_axes()
            point = []
            rest = i
            for a in reversed(axes):            # itertools.product order: the last axis varies fastest
                rest, j = divmod(rest, len(a))
                point.append(a[j])
            s = dict(zip((d.name for d in dims), reversed(point)))
            s["noise_seed"] = _seed_from(("grid", self.seed, sorted(s.items())))
            return s
        s = {d.name: d.draw(np.random.default_rng([self.seed, i, _dimension_seed(d.name)]), self._nx) for d in dims}
        s["noise_seed"] = _seed_from(("sample", self.seed, i))
        return s

    def iter_samples(self) -> Iterator[dict[str, Any]]:
        """The uncertainty samples, in order, one at a time."""
        for i in range(self.n_samples_total):
            yield self.sample(i)

    def samples(self, *, max_listed: int = MAX_LISTED) -> list[dict[str, Any]]:
        """The uncertainty samples as a list (refused above ``max_listed``: use :meth:`iter_samples`)."""
        n = self.n_samples_total
        if n > max_listed:
            raise SettingsError(f"campaign {self.name!r} has {n} samples, more than the {max_listed} a list may hold; "
                                "iterate with iter_samples().")
        return list(self.iter_samples())

    def _limits_key(self) -> tuple[tuple[str, Any], ...]:
        # limits added after the first campaigns enter a case (and its id) only when set, so the
        # ids of existing tables stay valid
        return tuple((k, getattr(self.limits, k)) for k in (*LIMIT_NAMES, "rtol")
                     if k not in ("y_max", "y_min") or getattr(self.limits, k) is not None)

    def attacks_of(self, scenario: str) -> tuple[str, ...]:
        """The names of the attacks the scenario's samples run under (``adversary``; empty without)."""
        if not self.adversary:
            return ()
        cache = self.__dict__.setdefault("_attack_names", {})
        if scenario not in cache:
            from .adversary import attacks_for

            cache[scenario] = tuple(a.name for a in attacks_for(self.nominal(scenario)))
        return cache[scenario]  # type: ignore[no-any-return]

    def _case(self, index: int, i: int, s: Mapping[str, Any], sc: str, c: str,
              lim: tuple[tuple[str, Any], ...]) -> Case:
        plant = tuple((k, float(v)) for k, v in s.items() if k not in GENERIC_DIMENSIONS and k != "noise_seed")
        names = self.attacks_of(sc)
        return Case(index=index, sample=i, scenario=sc, controller=c, plant=plant,
                    attack=names[i % len(names)] if names else None,
                    disturbance_scale=s.get("disturbance_scale"),
                    x0_offset=tuple(s.get("x0_offset", (0.0,) * self._nx)),
                    noise_std=tuple(s.get("noise_std", (0.0,) * self._nx)),
                    noise_seed=s["noise_seed"], overrides=self.overrides, limits=lim)

    def case(self, index: int) -> Case:
        """Case ``index`` = ``(sample * n_scenarios + scenario) * n_controllers + controller``, computed on its own."""
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < self.n_cases:
            raise SettingsError(f"case {index!r} is outside the campaign's {self.n_cases} cases.")
        nc, ns = len(self.controllers) or 1, len(self.scenarios)   # no controllers named: each scenario's own
        i, rest = divmod(int(index), ns * nc)
        j, k = divmod(rest, nc)
        sc = self.scenarios[j]
        return self._case(int(index), i, self.sample(i), sc, self.controllers_of(sc)[k], self._limits_key())

    def iter_cases(self) -> Iterator[Case]:
        """Every case in index order, generated one at a time (a campaign of any size)."""
        lim = self._limits_key()
        ctrls = {sc: self.controllers_of(sc) for sc in self.scenarios}
        index = 0
        for i, s in enumerate(self.iter_samples()):
            for sc in self.scenarios:
                for c in ctrls[sc]:
                    yield self._case(index, i, s, sc, c, lim)
                    index += 1

    def cases(self, *, max_listed: int = MAX_LISTED) -> list[Case]:
        """Every case as a list; index ``(sample * n_scenarios + scenario) * n_controllers + controller``.

        Refused above ``max_listed`` cases (a list of that size is the memory problem itself);
        :meth:`iter_cases` and :func:`run_campaign` generate them one at a time.
        """
        n = self.n_cases
        if n > max_listed:
            raise SettingsError(f"campaign {self.name!r} has {n} cases, more than the {max_listed} a list may hold; "
                                "iterate with iter_cases() (run_campaign does).")
        out = list(self.iter_cases())
        ids = [c.id for c in out]
        if len(set(ids)) != len(ids):
            raise SettingsError("the spec gives the same case twice (a grid value repeated?).")
        return out


def _first_missing(pending: Iterator[Case], limit: int, spec: CampaignSpec) -> list[Case]:
    """Up to ``limit`` missing cases of every (scenario, controller) pair, read lazily in case order.

    What :func:`spread` needs to choose ``limit`` cases without listing a campaign of any size: the
    scan stops once every pair has ``limit``, or (a pair with few or no cases missing) once ``limit``
    cases are in hand and ``limit`` times the pairs' count more have been read since.
    """
    n_pairs = sum(len(spec.controllers_of(sc)) for sc in spec.scenarios)
    got: dict[tuple[str, str], int] = {}
    out: list[Case] = []
    full = 0
    patience: int | None = None
    for c in pending:
        key = (c.scenario, c.controller)
        n = got.get(key, 0)
        if n < limit:
            got[key] = n + 1
            out.append(c)
            full += n + 1 == limit
            if full >= n_pairs:
                break
        if patience is None:
            if len(out) >= limit:
                patience = limit * n_pairs
        else:
            patience -= 1
            if patience <= 0:
                break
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
    duplicates: int = 0           # rows of the table that repeat a case id (merged: each case counted once)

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
    n_cases = spec.n_cases
    table = CampaignTable(p)
    lost: list[tuple[str, str]] = []
    computed = 0
    t0 = time.perf_counter()
    try:
        done = table.case_ids
        mine, duplicates = spec_rows(spec, table.rows)
        n_skipped = len(mine)
        todo = n_cases - n_skipped if limit is None else min(limit, n_cases - n_skipped)
        # the cases are generated one at a time and the limit applies before anything is listed:
        # a campaign of any size (n_samples = 1e12) starts at once and in bounded memory
        pending: Iterator[Case] = (c for c in spec.iter_cases() if c.id not in done)
        if limit is not None:
            own = {sc: experiment.default_controller(spec.nominal(sc)) for sc in spec.scenarios}
            pending = iter(spread(_first_missing(pending, limit, spec), limit, first=own))

        def write(row: dict[str, Any]) -> None:
            nonlocal computed
            table.append(row)
            computed += 1
            if on_row is not None:
                on_row(row)
            if progress is not None:
                progress(computed, todo, f"{row['scenario']}/{row['controller']}")

        if todo > 0 and workers == 0 and scheduler is None:
            for c in pending:
                write(run_case(c))
        elif todo > 0:
            distributed = _distributed()
            with _client(workers, scheduler) as client:
                # a bounded window of tasks in flight, refilled as they finish (not every case submitted at once)
                window = max(4 * max(workers, 1), 16)
                futs: dict[Any, Case] = {}
                ac = distributed.as_completed()

                def submit_next() -> None:
                    c = next(pending, None)
                    if c is not None:
                        f = client.submit(run_case, c, key=f"rti-tube-case-{c.id}", pure=False)
                        futs[f] = c
                        ac.add(f)

                for _ in range(window):
                    submit_next()
                for fut in ac:
                    c = futs.pop(fut)
                    try:
                        row = fut.result()
                    except Exception as exc:  # noqa: BLE001 - a lost worker: not written, so retried next time
                        lost.append((c.id, f"{type(exc).__name__}: {exc}"))
                        submit_next()
                        continue
                    finally:
                        fut.release()
                    write(row)
                    submit_next()
        wall = time.perf_counter() - t0
    finally:
        table.close()
    rows, duplicates = spec_rows(spec, read_table(p))
    if duplicates:
        warnings.warn(f"table {str(p)!r} holds {duplicates} duplicated row(s) (a case id written twice); each case "
                      "is counted once, its first row", RuntimeWarning, stacklevel=2)
    remaining = n_cases - len(rows)
    text = summarize(rows, spec=spec, n_cases=n_cases, run_note=(
        f"This invocation: {computed} runs in {wall:.1f} s ({computed / wall if wall > 0 else 0:.2f} runs/s), "
        f"{n_skipped} already in the table, {remaining} still missing."
        + (f" {duplicates} duplicated row(s) of the table merged." if duplicates else "")))
    sp = p.with_name(p.stem + ".summary.md")
    sp.write_text(text)
    return CampaignReport(p, sp, n_cases, n_skipped, computed, remaining, wall, table.truncated_bytes, lost, text,
                          duplicates)


def spec_rows(spec: CampaignSpec, rows: Sequence[Mapping[str, Any]]) -> tuple[list[Mapping[str, Any]], int]:
    """The rows of a table that belong to ``spec``, each case once, and the number of duplicated rows merged.

    A row belongs to the spec when the case at its ``case_index`` has its ``case_id`` (each row's case
    is regenerated on its own: the spec's cases are never listed). A case id written twice (an
    edited or concatenated table) counts once, its first row.
    """
    n = spec.n_cases
    seen: set[str] = set()
    out: list[Mapping[str, Any]] = []
    dup = 0
    for r in rows:
        cid, idx = r.get("case_id"), r.get("case_index")
        if not isinstance(idx, int) or not 0 <= idx < n or spec.case(idx).id != cid:
            continue
        if cid in seen:
            dup += 1
            continue
        seen.add(cid)
        out.append(r)
    return out, dup


# ---------------------------------------------------------------------------- the summary
def _q(v: list[float], q: float) -> str:
    return f"{np.quantile(v, q):.4g}" if v else "-"


_SHORT = {"tracking_error": "e", "input": "u", "q1": "q1", "y_max": "y+", "y_min": "y-"}


def _limit_text(k: str, v: float) -> str:
    if k == "y_max":
        return f"y <= {v:g}"
    if k == "y_min":
        return f"y >= {v:g}"
    return f"|{'y_d - y' if k == 'tracking_error' else 'u' if k == 'input' else k}| <= {v:g}"


def summarize(rows: Sequence[Mapping[str, Any]], *, spec: CampaignSpec | None = None, n_cases: int | None = None,
              run_note: str = "") -> str:
    """Markdown: per scenario x controller, quantiles of the tracking error, violation rate, failures."""
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["controller"]), []).append(r)
    order = [(s, c) for s in spec.scenarios for c in spec.controllers_of(s)] if spec else sorted(groups)
    lines = [f"# Campaign {spec.name if spec else ''}".rstrip(), ""]
    if spec is not None:
        lim = ", ".join(_limit_text(k, getattr(spec.limits, k))
                        for k in LIMIT_NAMES if getattr(spec.limits, k) is not None) or "none"
        dims = ", ".join(d.name for d in spec.uncertainty) or "none"
        lines += [f"{len(rows)} of {n_cases} cases in the table; {spec.mode} "
                  f"({spec.n_samples if spec.mode == 'sample' else 'grid'} samples, seed {spec.seed}) over {dims}; "
                  f"limits {lim}.", ""]
    if run_note:
        lines += [run_note, ""]
    names = " / ".join(_SHORT[k] for k in LIMIT_NAMES)
    lines += [f"| scenario | controller | runs | max abs(e) p50 / p90 / max | rms(e) p50 | viol. rate ({names}) | worst viol. "
              f"({names}) | saturated runs / ticks max | effort p50 | c range | promise max / broken | tick ms p50 | diverged | "
              "QP fail | errors |",
              "|" + "---|" * 15]
    for key in order:
        g = groups.get(key, [])
        if not g:
            continue
        ok = [r for r in g if not r.get("error")]
        e = [r["max_abs_error"] for r in ok if r["max_abs_error"] is not None]
        rms = [r["rms_error"] for r in ok if r["rms_error"] is not None]
        viol = [r for r in ok if r.get("violations") is not None]
        rate = "-"
        if viol:
            per = " / ".join(f"{sum(1 for r in viol if (r.get(f'viol_{k}_count') or 0) > 0) / len(viol):.0%}"
                             if viol[0].get(f"viol_{k}_count") is not None else "-" for k in LIMIT_NAMES)
            rate = f"{sum(1 for r in viol if r['violations'] > 0) / len(viol):.1%} ({per})"
        worst = " / ".join(
            (f"{max(ws):.3g}" if ws else "-") for ws in
            ([r[f"viol_{k}_worst"] for r in ok if r.get(f"viol_{k}_worst") is not None] for k in LIMIT_NAMES))
        sat = [r["saturation_count"] for r in ok if r.get("saturation_count") is not None]
        eff = [r["input_effort"] for r in ok if r.get("input_effort") is not None]
        cmin = [r["tube_c_min"] for r in ok if r.get("tube_c_min") is not None]
        cmax = [r["tube_c_max"] for r in ok if r.get("tube_c_max") is not None]
        crange = f"{min(cmin):.3g} .. {max(cmax):.3g}" if cmin else "-"
        prom = [r["tube_promise_max"] for r in ok if r.get("tube_promise_max") is not None]
        broken = sum(r.get("tube_promise_broken") or 0 for r in ok)
        ptext = f"{max(prom):.3g} / {broken}" if prom else "-"
        tick = [r["tick_median_ms"] for r in ok if r.get("tick_median_ms") is not None]
        div = sum(1 for r in ok if not r.get("finished"))
        qpf = sum(r.get("qp_failures") or 0 for r in ok)
        lines.append(f"| {key[0]} | {key[1]} | {len(g)} | {_q(e, .5)} / {_q(e, .9)} / {_q(e, 1)} | {_q(rms, .5)} | "
                     f"{rate} | {worst} | {f'{sum(1 for x in sat if x > 0) / len(sat):.0%} / {max(sat)}' if sat else '-'} | {_q(eff, .5)} | {crange} | {ptext} | {_q(tick, .5)} | {div} | {qpf} | "
                     f"{len(g) - len(ok)} |")
    lines += ["", "e = y_d - y at the grid times (true plant states); viol. rate: share of runs with at least one sample "
              "beyond a limit (any, then per limit); worst viol.: largest excess over the limit; saturated: runs with a tick at |u| >= the input "
              "limit (1 - rtol), and the most such ticks in one run; effort: sum u^2 h; promise: under an attack, the largest "
              "|y(t_k+1) - y_plan,1| / beta_1 over the MPC ticks and the ticks above 1 (summed); QP fail: ticks whose QP failed (summed); errors: runs that raised (see the table's `error`); "
              "diverged: runs that did not finish (non-finite, blow-up or a fallen pendulum). Quantiles are over the "
              "runs that did not raise."]
    return "\n".join(lines) + "\n"
