"""Robustness campaigns: scenario x controller x uncertainty, run on Dask, one resumable table.

A campaign is a :class:`CampaignSpec` (loaded from a TOML or JSON file by :func:`load_spec`):
scenarios x controllers x uncertainty samples. Every uncertainty sample is applied to every
scenario and controller, so the controllers are compared on the same Monte Carlo sample (and
the same measurement-noise sequence). Cases are deterministic functions of ``(spec, index)``;
each has a stable id, a hash of everything that determines its row (scenario and overrides,
controller, plant perturbation, initial-state offset, noise std and seed, limits).

Uncertainty dimensions (``[uncertainty]``), each a constant, a list of values (``values``), a
``uniform = [lo, hi]`` or a ``normal = [mean, std]`` range:

* ``delta_b`` (two-mass): the plant's damper is ``b_model + delta_b`` [N s/m] (paper: 2);
* ``k11`` (two-mass): the plant's spring is ``k1 = k10 + k11 x1^2`` with ``k10`` the model's
  ``k1`` [N/m^3] (on the linear-spring scenarios an unmodelled nonlinearity);
* ``disturbance_scale`` (inertia wheel): the plant's force is ``scale * delta`` (paper: 1);
* ``x0_offset``: added to the scenario's ``x0`` [m, m/s or rad, rad/s]; scalar or 4-vector;
  the feed-forward P1 stays the one planned from the nominal ``x0`` (the plan does not know
  where the plant really starts);
* ``noise_std``: standard deviation of white Gaussian noise added to the state fed to the
  controller (supervisor, MPC, observer) every tick; scalar or 4-vector; the metrics use the
  true plant states.

``mode = "grid"`` takes the product of the ``values`` of every dimension; ``mode = "sample"``
draws ``n_samples`` samples, sample ``s`` of dimension ``d`` from ``default_rng([seed, s, d])``,
so raising ``n_samples`` or adding a dimension leaves the other draws unchanged.

Execution (:func:`run_campaign`): a ``dask.distributed`` ``LocalCluster`` of ``workers``
processes with one thread each, or an existing scheduler by address; ``workers=0`` runs in
this process (debugging). Each result is appended to the table as it arrives.

Resume semantics: the table is read first; every case whose id is already in it (a finished,
diverged or errored run alike) is skipped; the rest is computed. CSV rows are written by one
``write`` of a whole line, flushed and ``fsync``-ed, so a killed campaign leaves whole rows and
at most one truncated last line, which is cut off on restart (that case is computed again).
Parquet tables (``.parquet``, needs pyarrow) are rewritten atomically (temporary file +
``os.replace``) at most every ``parquet_flush_s`` seconds and at the end: a kill loses at most
those seconds of results, never the file. A lock (``flock``) keeps a second campaign off the
same table.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import functools
import hashlib
import io
import itertools
import json
import math
import os
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from . import experiment
from .errors import SettingsError
from .scenarios import ReferenceSpec, Scenario, get_scenario
from .sim.plant import Plant
from .systems import two_mass as tm

__all__ = ["Dimension", "Limits", "CampaignSpec", "Case", "CampaignReport", "COLUMNS", "load_spec",
           "run_case", "run_campaign", "read_table", "summarize"]

#: Known uncertainty dimensions: name -> (systems it applies to, vector-valued).
DIMENSIONS: dict[str, tuple[tuple[str, ...], bool]] = {
    "delta_b": (("two_mass",), False),
    "k11": (("two_mass",), False),
    "disturbance_scale": (("inertia_wheel",), False),
    "x0_offset": (("two_mass", "inertia_wheel"), True),
    "noise_std": (("two_mass", "inertia_wheel"), True),
}
_NX = 4  # both systems have the state (q1, q2, dq1, dq2)
_LIMITS = ("tracking_error", "input", "q1")


# ----------------------------------------------------------------------------------------- spec
def _value(v: Any, name: str, vector: bool) -> float | tuple[float, ...]:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise SettingsError(f"uncertainty `{name}`: {v!r} is not a number{' or a 4-vector' if vector else ''}.") from None
    if not np.all(np.isfinite(a)):
        raise SettingsError(f"uncertainty `{name}`: {v!r} is not finite.")
    if not vector:
        if a.ndim != 0:
            raise SettingsError(f"uncertainty `{name}` is a scalar, got {v!r}.")
        return float(a)
    if a.ndim == 0:
        a = np.full(_NX, float(a))
    if a.shape != (_NX,):
        raise SettingsError(f"uncertainty `{name}` is a scalar or a {_NX}-vector (q1, q2, dq1, dq2), got {v!r}.")
    return tuple(float(x) for x in a)


@dataclass(frozen=True, kw_only=True)
class Dimension:
    """One uncertain quantity: a list of values, or a range to sample (exactly one of the three)."""

    name: str
    values: tuple[Any, ...] | None = None          # grid points / discrete choices
    uniform: tuple[Any, Any] | None = None         # [lo, hi]
    normal: tuple[Any, Any] | None = None          # [mean, std]

    def __post_init__(self) -> None:
        if self.name not in DIMENSIONS:
            raise SettingsError(f"unknown uncertainty {self.name!r}; known: {', '.join(DIMENSIONS)}.")
        given = [k for k in ("values", "uniform", "normal") if getattr(self, k) is not None]
        if len(given) != 1:
            raise SettingsError(f"uncertainty `{self.name}` needs exactly one of values, uniform, normal; got {given}.")
        vec = DIMENSIONS[self.name][1]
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

    def draw(self, rng: np.random.Generator) -> float | tuple[float, ...]:
        """One sample."""
        vec = DIMENSIONS[self.name][1]
        if self.values is not None:
            return self.values[int(rng.integers(len(self.values)))]
        a, b = (np.asarray(x, dtype=np.float64) for x in (self.uniform or self.normal))  # type: ignore[union-attr]
        shape = (_NX,) if vec else ()
        x = rng.uniform(a, b, size=shape) if self.uniform is not None else rng.normal(a, b, size=shape)
        return tuple(float(v) for v in x) if vec else float(x)


@dataclass(frozen=True, kw_only=True)
class Limits:
    """Constraint limits the runs are checked against (``None``: not checked).

    A sample violates a limit when its magnitude exceeds ``bound * (1 + rtol)``; an input
    saturates when ``|u| >= input * (1 - rtol)``.
    """

    tracking_error: float | None = None    # |y_d - y| at the grid times [m or rad]
    input: float | None = None             # |u| the plant received, peak within each tick [N or N m]
    q1: float | None = None                # |q1| at the grid times (IWP: pendulum angle) [m or rad]
    rtol: float = 1e-3

    def __post_init__(self) -> None:
        for k in _LIMITS:
            v = getattr(self, k)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SettingsError(f"limit `{k}` must be a positive number, got {v!r}.")
        if not (0.0 <= self.rtol < 1.0):
            raise SettingsError(f"limit `rtol` must be in [0, 1), got {self.rtol!r}.")


def _freeze(v: Any) -> Any:
    return tuple(_freeze(x) for x in v) if isinstance(v, (list, tuple)) else v


def _apply_overrides(sc: Scenario, overrides: tuple[tuple[str, Any], ...]) -> Scenario:
    fields = {f.name for f in dataclasses.fields(Scenario)}
    changes: dict[str, Any] = {}
    for k, v in overrides:
        if k not in fields or k == "name":
            raise SettingsError(f"unknown scenario field {k!r} in `overrides`; known: {', '.join(sorted(fields - {'name'}))}.")
        if k == "reference" and isinstance(v, tuple):
            v = ReferenceSpec(**dict(v))
        changes[k] = v
    try:
        return sc.with_(**changes) if changes else sc
    except TypeError as exc:
        raise SettingsError(f"`overrides`: {exc}") from None


def _freeze_mapping(d: Mapping[str, Any]) -> tuple[tuple[str, Any], ...]:
    return tuple((k, _freeze_mapping(v) if isinstance(v, Mapping) else _freeze(v)) for k, v in sorted(d.items()))


@dataclass(frozen=True, kw_only=True)
class CampaignSpec:
    """A campaign: scenarios x controllers x uncertainty samples, checked against limits.

    Attributes
    ----------
    name : str
    scenarios : tuple of str
        Scenario names (:func:`rti_tube.scenarios.get_scenario`).
    controllers : tuple of str
        Controller kinds of :data:`rti_tube.experiment.CONTROLLERS` (checked at run time, so a kind
        added there works here unchanged).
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
    scenarios: tuple[str, ...]
    controllers: tuple[str, ...]
    uncertainty: tuple[Dimension, ...] = ()
    mode: Literal["sample", "grid"] = "sample"
    n_samples: int | None = None
    seed: int = 0
    limits: Limits = field(default_factory=Limits)
    overrides: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if not self.scenarios or not self.controllers:
            raise SettingsError("a campaign needs at least one scenario and one controller.")
        for c in self.controllers:
            if c not in experiment.CONTROLLERS:
                raise SettingsError(f"unknown controller {c!r}; known: {', '.join(experiment.CONTROLLERS)}.")
        if len(set(self.scenarios)) != len(self.scenarios) or len(set(self.controllers)) != len(self.controllers):
            raise SettingsError("`scenarios` and `controllers` must not repeat a name.")
        names = [d.name for d in self.uncertainty]
        if len(set(names)) != len(names):
            raise SettingsError(f"an uncertainty dimension is given twice: {names}.")
        for s in self.scenarios:
            system = self.nominal(s).system
            for d in self.uncertainty:
                if system not in DIMENSIONS[d.name][0]:
                    raise SettingsError(f"uncertainty `{d.name}` does not apply to scenario {s!r} ({system}); "
                                        f"it applies to {', '.join(DIMENSIONS[d.name][0])}.")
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
        if not isinstance(lim, Mapping) or set(lim) - {*_LIMITS, "rtol"}:
            raise SettingsError(f"`limits` must be a table with keys among {', '.join(_LIMITS)}, rtol.")
        kw["limits"] = Limits(**lim)
        kw["overrides"] = _freeze_mapping(kw.pop("overrides", {}) or {})
        try:
            return cls(**kw)
        except TypeError as exc:
            raise SettingsError(f"campaign spec: {exc}") from None

    def nominal(self, scenario: str) -> Scenario:
        """The scenario with the spec's overrides (what the controllers are designed for)."""
        return _apply_overrides(get_scenario(scenario), self.overrides)

    def samples(self) -> list[dict[str, Any]]:
        """The uncertainty samples, in order (a grid point or a random draw each)."""
        dims = sorted(self.uncertainty, key=lambda d: list(DIMENSIONS).index(d.name))
        out: list[dict[str, Any]] = []
        if self.mode == "grid":
            for point in itertools.product(*(d.values for d in dims)):  # type: ignore[misc]
                s = dict(zip((d.name for d in dims), point))
                s["noise_seed"] = _seed_from(("grid", self.seed, sorted(s.items())))
                out.append(s)
        else:
            for i in range(int(self.n_samples)):  # type: ignore[arg-type]
                s = {d.name: d.draw(np.random.default_rng([self.seed, i, list(DIMENSIONS).index(d.name)]))
                     for d in dims}
                s["noise_seed"] = _seed_from(("sample", self.seed, i))
                out.append(s)
        return out

    def cases(self) -> list[Case]:
        """Every case; index ``(sample * n_scenarios + scenario) * n_controllers + controller``."""
        out: list[Case] = []
        lim = tuple((k, getattr(self.limits, k)) for k in (*_LIMITS, "rtol"))
        for i, s in enumerate(self.samples()):
            for sc in self.scenarios:
                for c in self.controllers:
                    out.append(Case(index=len(out), sample=i, scenario=sc, controller=c,
                                    delta_b=s.get("delta_b"), k11=s.get("k11"),
                                    disturbance_scale=s.get("disturbance_scale"),
                                    x0_offset=s.get("x0_offset", (0.0,) * _NX), noise_std=s.get("noise_std", (0.0,) * _NX),
                                    noise_seed=s["noise_seed"], overrides=self.overrides, limits=lim))
        ids = [c.id for c in out]
        if len(set(ids)) != len(ids):
            raise SettingsError("the spec gives the same case twice (a grid value repeated?).")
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


# ---------------------------------------------------------------------------------------- cases
@dataclass(frozen=True, kw_only=True)
class Case:
    """One closed-loop run of a campaign (picklable; sent to the workers)."""

    index: int
    sample: int
    scenario: str
    controller: str
    delta_b: float | None
    k11: float | None
    disturbance_scale: float | None
    x0_offset: tuple[float, ...]
    noise_std: tuple[float, ...]
    noise_seed: int
    overrides: tuple[tuple[str, Any], ...]
    limits: tuple[tuple[str, Any], ...]

    @functools.cached_property
    def id(self) -> str:
        """16 hex digits of the SHA-256 of the canonical JSON of every field but ``index`` and ``sample``."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("index", "sample")}
        blob = json.dumps(d, sort_keys=True, separators=(",", ":"), default=repr)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=8)
def _nominal_setup(sc: Scenario) -> experiment.Setup:
    """Model, design, reference and P1 of the nominal scenario, built once per worker process."""
    return experiment.build(sc)


@functools.lru_cache(maxsize=4)
def _nonlinear_two_mass(params: tuple[tuple[str, float], ...]) -> Any:
    """A nonlinear-spring two-mass plant with the linear model's other parameters (k10 = k1)."""
    p = dict(params)
    p["k10"] = p.pop("k1")
    p.pop("k11", None)
    return tm.two_mass_spring_damper(spring="nonlinear", **p)


def _plant(case: Case, st: experiment.Setup) -> tuple[Any, np.ndarray]:
    """The case's true plant model and disturbance force."""
    pm, delta = st.plant_model, st.delta
    if case.delta_b is not None or case.k11 is not None:
        changes: dict[str, float] = {}
        if case.delta_b is not None:
            changes["b"] = st.model.param("b") + case.delta_b
        if case.k11 is not None:
            if "k11" in st.model.params:
                changes["k11"] = case.k11
            else:
                base = dict(pm.params)
                pm = _nonlinear_two_mass(tuple(sorted(base.items())))
                changes.update({k: v for k, v in base.items() if k != "k1"})
                changes["k11"] = case.k11
        pm = pm.with_params(**changes)
    if case.disturbance_scale is not None:
        delta = case.disturbance_scale * np.asarray(st.delta, dtype=np.float64)
    return pm, delta


# Measurement noise without touching experiment.py: while a noisy case runs, experiment.Plant is
# a subclass whose reset()/step() integrate the true plant but return a noisy measurement; the
# true states are kept and replace the run's trajectory before its metrics are recomputed.
_noise = threading.local()
_noise_lock = threading.Lock()
_noise_users = 0


class _MeasuredPlant(Plant):
    """The true plant; what ``reset``/``step``/``step_inner`` return (and the inner law sees) is measured."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        cfg = getattr(_noise, "cfg", None)
        self._cfg = cfg
        self._true: list[np.ndarray] = []
        self._inner = False
        if cfg is not None:
            cfg["plants"].append(self)

    def _measure(self, x: np.ndarray) -> np.ndarray:
        if self._cfg is None:
            return x
        return x + self._cfg["std"] * self._cfg["rng"].standard_normal(x.shape)

    def reset(self, x0: Any, t0: float = 0.0) -> np.ndarray:
        x = super().reset(x0, t0)
        self._true = [x.copy()]
        return self._measure(x)

    def step(self, u: Any, h: float) -> np.ndarray:
        x = super().step(u, h)
        if self._inner:
            return x
        self._true.append(x.copy())
        return self._measure(x)

    def step_inner(self, law: Callable[[float, np.ndarray], Any], h: float, n_sub: int) -> np.ndarray:
        self._inner = True
        try:
            x = super().step_inner(lambda t, xx: law(t, self._measure(xx)), h, n_sub)
        finally:
            self._inner = False
        self._true.append(x.copy())
        return self._measure(x)


@contextlib.contextmanager
def _measurement_noise(std: np.ndarray, seed: int) -> Iterator[dict[str, Any]]:
    global _noise_users
    cfg: dict[str, Any] = {"std": std, "rng": np.random.default_rng(seed), "plants": []}
    with _noise_lock:
        if _noise_users == 0:
            _noise.original = experiment.Plant
            experiment.Plant = _MeasuredPlant  # type: ignore[misc]
        _noise_users += 1
    _noise.cfg = cfg
    try:
        yield cfg
    finally:
        _noise.cfg = None
        with _noise_lock:
            _noise_users -= 1
            if _noise_users == 0:
                experiment.Plant = _noise.original  # type: ignore[misc]


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return "local"


def _violations(x: np.ndarray, bound: float | None, rtol: float) -> tuple[int | None, float | None]:
    """Samples of ``|x|`` beyond ``bound (1 + rtol)`` and the largest excess ``max |x| - bound`` (>= 0)."""
    if bound is None:
        return None, None
    v = np.abs(x[np.isfinite(x)])
    over = v > bound * (1.0 + rtol)
    return int(over.sum()), float(max(0.0, float(v.max()) - bound)) if v.size else 0.0


def _one_blas_thread() -> contextlib.AbstractContextManager[Any]:
    """BLAS/LAPACK on one thread while a case runs (threadpoolctl, when installed).

    A Dask nanny starts its workers with ``OPENBLAS_NUM_THREADS=1``, a ``--no-nanny`` worker or this
    process does not; multithreaded BLAS sums in another order, and the closed loops amplify that
    round-off (1e-16 in the plant, up to 1e-5 in a tracking error). One thread makes a row the same
    on every engine, and two single-threaded workers do not oversubscribe two cores.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1)


def run_case(case: Case) -> dict[str, Any]:
    """Run one case (on a worker) and return its table row; an exception becomes the row's ``error``."""
    with _one_blas_thread():
        return _run_case(case)


def _run_case(case: Case) -> dict[str, Any]:
    t0 = time.perf_counter()
    row: dict[str, Any] = {"case_id": case.id, "case_index": case.index, "sample": case.sample,
                           "scenario": case.scenario, "controller": case.controller, "delta_b": case.delta_b,
                           "k11": case.k11, "disturbance_scale": case.disturbance_scale,
                           "noise_seed": case.noise_seed, "worker": _worker_name(), "pid": os.getpid()}
    for i in range(_NX):
        row[f"x0_offset_{i}"] = case.x0_offset[i]
        row[f"noise_std_{i}"] = case.noise_std[i]
    try:
        nominal = _apply_overrides(get_scenario(case.scenario), case.overrides)
        hits = _nominal_setup.cache_info().hits
        st = _nominal_setup(nominal)
        row["setup_cached"] = _nominal_setup.cache_info().hits > hits
        sc = nominal.with_(x0=tuple(float(a) + b for a, b in zip(nominal.x0, case.x0_offset)))
        pm, delta = _plant(case, st)
        cst = dataclasses.replace(st, scenario=sc, plant_model=pm, delta=delta)
        t1 = time.perf_counter()
        std = np.asarray(case.noise_std, dtype=np.float64)
        if np.any(std > 0.0):
            with _measurement_noise(std, case.noise_seed) as cfg:
                res = experiment.run_scenario(sc, case.controller, setup=cst)  # type: ignore[arg-type]
            if len(cfg["plants"]) != 1:
                raise RuntimeError("measurement noise needs experiment.run_scenario to build its plant as "
                                   "experiment.Plant(...) exactly once")
            true = np.asarray(cfg["plants"][0]._true)
            res.x[: true.shape[0]] = true
            res.metrics = experiment.compute_metrics(res, cst, diverged_at=res.metrics["diverged_at_s"])
        else:
            res = experiment.run_scenario(sc, case.controller, setup=cst)  # type: ignore[arg-type]
        row["wall_s"] = time.perf_counter() - t1
        row.update(_row_metrics(res, dict(case.limits)))
    except Exception as exc:  # noqa: BLE001 - recorded in the table: one bad case does not stop a campaign
        row["error"] = f"{type(exc).__name__}: {' '.join(str(exc).split())}"[:500]
        row["finished"] = False
        row.setdefault("wall_s", time.perf_counter() - t0)
    return row


def _row_metrics(res: experiment.RunResult, lim: dict[str, Any]) -> dict[str, Any]:
    m = res.metrics
    e = res.y_ref[:, 0] - res.x[:, 1]
    u = res.log["u_peak"][:, 0]
    rtol = float(lim["rtol"])
    out: dict[str, Any] = {k: m.get(k) for k in ("finished", "diverged_at_s", "max_abs_error", "rms_error",
                                                  "final_abs_error", "max_abs_error_after_mpc", "mpc_ticks",
                                                  "input_effort", "max_abs_input", "qp_failures")}
    total = 0
    for name, sig in (("tracking_error", e), ("input", u), ("q1", res.x[:, 0])):
        n, worst = _violations(sig, lim[name], rtol)
        out[f"viol_{name}_count"], out[f"viol_{name}_worst"] = n, worst
        total += n or 0
    out["violations"] = total if any(lim[k] is not None for k in _LIMITS) else None
    if lim["input"] is not None:
        uf = np.abs(u[np.isfinite(u)])
        out["saturation_count"] = int(np.sum(uf >= lim["input"] * (1.0 - rtol)))
    for key, lo, hi in (("tube_width_range", "tube_c_min", "tube_c_max"), ("alpha_range", "alpha_min", "alpha_max")):
        r = m.get(key)
        out[lo], out[hi] = (r[0], r[1]) if r else (None, None)
    st = m.get("solve_time_ms") or {}
    out["tick_median_ms"], out["tick_p99_ms"] = st.get("tick_median"), st.get("tick_p99")
    out["feedback_max_ms"], out["qp_iter_max"] = st.get("feedback_max"), st.get("qp_iter_max")
    return out


# ---------------------------------------------------------------------------------------- table
_S, _I, _F, _B = "str", "int", "float", "bool"
#: The table's columns and types, in order (every row has all of them; empty = not applicable).
COLUMNS: tuple[tuple[str, str], ...] = (
    ("case_id", _S), ("case_index", _I), ("sample", _I), ("scenario", _S), ("controller", _S),
    ("delta_b", _F), ("k11", _F), ("disturbance_scale", _F),
    *((f"x0_offset_{i}", _F) for i in range(_NX)), *((f"noise_std_{i}", _F) for i in range(_NX)), ("noise_seed", _I),
    ("finished", _B), ("diverged_at_s", _F), ("error", _S),
    ("max_abs_error", _F), ("rms_error", _F), ("final_abs_error", _F), ("max_abs_error_after_mpc", _F),
    ("mpc_ticks", _I), ("input_effort", _F), ("max_abs_input", _F), ("saturation_count", _I),
    *((f"viol_{k}_{w}", t) for k in _LIMITS for w, t in (("count", _I), ("worst", _F))), ("violations", _I),
    ("tube_c_min", _F), ("tube_c_max", _F), ("alpha_min", _F), ("alpha_max", _F),
    ("tick_median_ms", _F), ("tick_p99_ms", _F), ("feedback_max_ms", _F), ("qp_iter_max", _I), ("qp_failures", _I),
    ("wall_s", _F), ("setup_cached", _B), ("worker", _S), ("pid", _I),
)
_NAMES = tuple(c for c, _ in COLUMNS)


def _to_text(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    return str(v)


def _from_text(s: str, kind: str) -> Any:
    if s == "":
        return None
    if kind == _I:
        return int(s)
    if kind == _F:
        return float(s)
    if kind == _B:
        return s == "true"
    return s


class _Table:
    """The campaign's table: read existing rows, append new ones (CSV per row, Parquet rewritten atomically)."""

    def __init__(self, path: Path, *, parquet_flush_s: float = 2.0) -> None:
        self.path = path
        self.parquet = path.suffix == ".parquet"
        self.flush_s = parquet_flush_s
        self.truncated_bytes = 0
        path.parent.mkdir(parents=True, exist_ok=True)
        lock_path = path.with_name(path.name + ".lock") if self.parquet else path
        self._lockf = open(lock_path, "a+b")  # noqa: SIM115 - held for the campaign
        try:
            fcntl.flock(self._lockf, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lockf.close()
            raise SettingsError(f"another campaign is writing {str(path)!r}.") from None
        if self.parquet:
            self.rows = read_table(path) if path.exists() else []
            self._dirty, self._last = False, time.monotonic()
        else:
            self.rows = self._read_csv_repair()
            self._f = open(path, "a", newline="", encoding="utf-8")  # noqa: SIM115
            if not self.rows and path.stat().st_size == 0:
                self._write_line(_NAMES)

    def _read_csv_repair(self) -> list[dict[str, Any]]:
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            keep = data.rfind(b"\n") + 1
            self.truncated_bytes = len(data) - keep
            os.truncate(self.path, keep)
        return read_table(self.path) if self.path.stat().st_size else []

    def _write_line(self, values: Sequence[str]) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(values)
        self._f.write(buf.getvalue())
        self._f.flush()
        os.fsync(self._f.fileno())

    @property
    def case_ids(self) -> set[str]:
        return {r["case_id"] for r in self.rows}

    def append(self, row: Mapping[str, Any]) -> None:
        full = {k: row.get(k) for k in _NAMES}
        self.rows.append(full)
        if self.parquet:
            self._dirty = True
            if time.monotonic() - self._last >= self.flush_s:
                self._write_parquet()
        else:
            self._write_line([_to_text(full[k]) for k in _NAMES])

    def _write_parquet(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        types = {_S: pa.string(), _I: pa.int64(), _F: pa.float64(), _B: pa.bool_()}
        schema = pa.schema([(c, types[t]) for c, t in COLUMNS])
        tab = pa.Table.from_pylist(self.rows, schema=schema)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        pq.write_table(tab, tmp)
        os.replace(tmp, self.path)
        self._dirty, self._last = False, time.monotonic()

    def close(self) -> None:
        if self.parquet:
            if self._dirty:
                self._write_parquet()
        else:
            self._f.close()
        self._lockf.close()


def read_table(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The rows of a campaign table (CSV or Parquet), typed; a truncated last CSV line is ignored."""
    p = Path(path)
    if p.suffix == ".parquet":
        try:
            import pyarrow.parquet as pq
        except ImportError:
            raise SettingsError("Parquet tables need pyarrow (pip install pyarrow); use a .csv table.") from None
        rows = pq.read_table(p).to_pylist()
        if rows and set(rows[0]) != set(_NAMES):
            raise SettingsError(f"table {str(p)!r} has other columns than this version writes; use another --out.")
        return rows
    text = p.read_text(encoding="utf-8")
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    lines = list(csv.reader(io.StringIO(text)))
    if not lines:
        return []
    if tuple(lines[0]) != _NAMES:
        raise SettingsError(f"table {str(p)!r} has other columns than this version writes; use another --out.")
    kinds = [t for _, t in COLUMNS]
    out = []
    for n, line in enumerate(lines[1:], start=2):
        if len(line) != len(_NAMES):
            raise SettingsError(f"table {str(p)!r} line {n} has {len(line)} fields, expected {len(_NAMES)}.")
        out.append({k: _from_text(s, t) for k, s, t in zip(_NAMES, line, kinds)})
    return out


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


@contextlib.contextmanager
def _client(workers: int, scheduler: str | None) -> Iterator[Any]:
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise SettingsError("campaigns run on dask.distributed: pip install 'dask[distributed]'.") from None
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
        Compute at most this many missing cases (in case order), then stop.
    progress : callable, optional
        ``progress(k, K, what)`` after each row.
    on_row : callable, optional
        Called with each row after it is written.
    """
    p = Path(out)
    if p.suffix not in (".csv", ".parquet"):
        raise SettingsError(f"the table must be a .csv or .parquet file, got {str(p)!r}.")
    if p.suffix == ".parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise SettingsError("Parquet tables need pyarrow (pip install pyarrow); use a .csv table.") from None
    if workers < 0 or (limit is not None and limit < 0):
        raise SettingsError("`workers` and `limit` must be >= 0.")
    cases = spec.cases()
    table = _Table(p)
    lost: list[tuple[str, str]] = []
    computed = 0
    t0 = time.perf_counter()
    try:
        done = table.case_ids
        pending = [c for c in cases if c.id not in done]
        n_skipped = len(cases) - len(pending)
        if limit is not None:
            pending = pending[:limit]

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
            from distributed import as_completed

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


# --------------------------------------------------------------------------------------- summary
def _q(v: list[float], q: float) -> str:
    return f"{np.quantile(v, q):.4g}" if v else "-"


def summarize(rows: Sequence[Mapping[str, Any]], *, spec: CampaignSpec | None = None, n_cases: int | None = None,
              run_note: str = "") -> str:
    """Markdown: per scenario x controller, quantiles of the tracking error, violation rate, failures."""
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["controller"]), []).append(r)
    order = [(s, c) for s in spec.scenarios for c in spec.controllers] if spec else sorted(groups)
    lines = [f"# Campaign {spec.name if spec else ''}".rstrip(), ""]
    if spec is not None:
        lim = ", ".join(f"|{'y_d - y' if k == 'tracking_error' else 'u' if k == 'input' else k}| <= {getattr(spec.limits, k):g}"
                        for k in _LIMITS if getattr(spec.limits, k) is not None) or "none"
        dims = ", ".join(d.name for d in spec.uncertainty) or "none"
        lines += [f"{len(rows)} of {n_cases} cases in the table; {spec.mode} "
                  f"({spec.n_samples if spec.mode == 'sample' else 'grid'} samples, seed {spec.seed}) over {dims}; "
                  f"limits {lim}.", ""]
    if run_note:
        lines += [run_note, ""]
    lines += ["| scenario | controller | runs | max abs(e) p50 / p90 / max | rms(e) p50 | viol. rate (e / u / q1) | worst viol. "
              "(e / u / q1) | saturated runs / ticks max | effort p50 | c range | tick ms p50 | diverged | QP fail | errors |",
              "|" + "---|" * 14]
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
                             if viol[0].get(f"viol_{k}_count") is not None else "-" for k in _LIMITS)
            rate = f"{sum(1 for r in viol if r['violations'] > 0) / len(viol):.1%} ({per})"
        worst = " / ".join(
            (f"{max(ws):.3g}" if ws else "-") for ws in
            ([r[f"viol_{k}_worst"] for r in ok if r.get(f"viol_{k}_worst") is not None] for k in _LIMITS))
        sat = [r["saturation_count"] for r in ok if r.get("saturation_count") is not None]
        eff = [r["input_effort"] for r in ok if r.get("input_effort") is not None]
        cmin = [r["tube_c_min"] for r in ok if r.get("tube_c_min") is not None]
        cmax = [r["tube_c_max"] for r in ok if r.get("tube_c_max") is not None]
        crange = f"{min(cmin):.3g} .. {max(cmax):.3g}" if cmin else "-"
        tick = [r["tick_median_ms"] for r in ok if r.get("tick_median_ms") is not None]
        div = sum(1 for r in ok if not r.get("finished"))
        qpf = sum(r.get("qp_failures") or 0 for r in ok)
        lines.append(f"| {key[0]} | {key[1]} | {len(g)} | {_q(e, .5)} / {_q(e, .9)} / {_q(e, 1)} | {_q(rms, .5)} | "
                     f"{rate} | {worst} | {f'{sum(1 for x in sat if x > 0) / len(sat):.0%} / {max(sat)}' if sat else '-'} | {_q(eff, .5)} | {crange} | {_q(tick, .5)} | {div} | {qpf} | "
                     f"{len(g) - len(ok)} |")
    lines += ["", "e = y_d - y at the grid times (true plant states); viol. rate: share of runs with at least one sample "
              "beyond a limit (any, then per limit); worst viol.: largest excess over the limit; saturated: runs with a tick at |u| >= the input "
              "limit (1 - rtol), and the most such ticks in one run; effort: sum u^2 h; QP fail: ticks whose QP failed (summed); errors: runs that raised (see the table's `error`); "
              "diverged: runs that did not finish (non-finite, blow-up or a fallen pendulum). Quantiles are over the "
              "runs that did not raise."]
    return "\n".join(lines) + "\n"
