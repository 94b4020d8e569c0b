"""One case of a robustness campaign and how a worker runs it (plant perturbation, measurement noise, row).

:func:`run_case` is the task a Dask worker runs: the nominal scenario's setup (model, design,
reference, P1 feed-forward) is built once per worker process and reused; the case only changes
the true plant (damper, spring nonlinearity, disturbance), the initial state and the
measurement noise. Its row (:data:`rti_tube.campaign_table.COLUMNS`) adds constraint
violations against the case's limits, computed from the true trajectories.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import experiment
from ..errors import SettingsError
from .scenarios import ReferenceSpec, Scenario, get_scenario

__all__ = ["Case", "run_case", "apply_overrides", "LIMIT_NAMES"]

#: The limits a run is checked against (``Limits`` fields).
LIMIT_NAMES = ("tracking_error", "input", "q1", "y_max", "y_min")


def apply_overrides(sc: Scenario, overrides: tuple[tuple[str, Any], ...]) -> Scenario:
    """The scenario with the spec's ``overrides`` (``reference`` as a table of kind, times, values)."""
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


@dataclass(frozen=True, kw_only=True)
class Case:
    """One closed-loop run of a campaign (picklable; sent to the workers)."""

    index: int
    sample: int
    scenario: str
    controller: str
    plant: tuple[tuple[str, float], ...]   # plant perturbations: ``param.NAME`` offsets and the system's own
    disturbance_scale: float | None
    x0_offset: tuple[float, ...]
    noise_std: tuple[float, ...]
    noise_seed: int
    overrides: tuple[tuple[str, Any], ...]
    limits: tuple[tuple[str, Any], ...]
    #: the name of an attack of :func:`rti_tube.studies.adversary.attacks_for` (``None``: no adversary)
    attack: str | None = None

    @functools.cached_property
    def id(self) -> str:
        """16 hex digits of the SHA-256 of the canonical JSON of every field but ``index`` and ``sample``.

        ``attack`` enters only when set, so the ids of tables written before it existed stay valid.
        """
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("index", "sample")
             and (f.name != "attack" or self.attack is not None)}
        blob = json.dumps(d, sort_keys=True, separators=(",", ":"), default=repr)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=8)
def _nominal_setup(sc: Scenario) -> experiment.Setup:
    """Model, design, reference and P1 of the nominal scenario, built once per worker process."""
    return experiment.build(sc)


def _plant(case: Case, st: experiment.Setup) -> tuple[Any, np.ndarray]:
    """The case's true plant model and disturbance force.

    The system's own perturbations apply first, in the order the system declares them, then the
    ``param.NAME`` offsets, added to the value of the scenario's plant (its ``plant_params``, else the
    model's value): an uncertainty about the plant the scenario describes, as ``x0_offset`` is
    about its ``x0``.
    """
    pm, delta = st.plant_model, st.delta
    given = dict(case.plant)
    for name, perturb in st.system.perturbations.items():
        if name in given:
            pm = perturb(pm, given[name], st.model)
    offsets = {k[len("param."):]: st.plant_model.param(k[len("param."):]) + v for k, v in case.plant
               if k.startswith("param.")}
    if offsets:
        pm = pm.with_params(**offsets)
    if case.disturbance_scale is not None:
        delta = case.disturbance_scale * np.asarray(st.delta, dtype=np.float64)
    return pm, delta


def _noisy_sensor(std: np.ndarray, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    """Additive Gaussian measurement noise of standard deviation ``std`` per state, seeded."""
    rng = np.random.default_rng(seed)

    def measure(x: np.ndarray) -> np.ndarray:
        return x + std * rng.standard_normal(x.shape)

    return measure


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


def _one_sided(x: np.ndarray, bound: float | None, rtol: float, upper: bool) -> tuple[int | None, float | None]:
    """Samples beyond a one-sided limit (``x <= bound`` if ``upper`` else ``x >= bound``) and the worst excess."""
    if bound is None:
        return None, None
    v = x[np.isfinite(x)]
    excess = (v - bound) if upper else (bound - v)
    over = excess > rtol * max(abs(bound), 1e-12)
    return int(over.sum()), float(max(0.0, float(excess.max()))) if v.size else 0.0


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
    row: dict[str, Any] = {"case_id": case.id, "case_index": case.index, "sample": case.sample, "attack": case.attack,
                           "scenario": case.scenario, "controller": case.controller,
                           "plant": json.dumps(dict(case.plant), sort_keys=True),
                           "disturbance_scale": case.disturbance_scale,
                           "x0_offset": json.dumps(list(case.x0_offset)), "noise_std": json.dumps(list(case.noise_std)),
                           "noise_seed": case.noise_seed, "worker": _worker_name(), "pid": os.getpid()}
    try:
        nominal = apply_overrides(get_scenario(case.scenario), case.overrides)
        hits = _nominal_setup.cache_info().hits
        st = _nominal_setup(nominal)
        row["setup_cached"] = _nominal_setup.cache_info().hits > hits
        sc = nominal.with_(x0=tuple(float(a) + b for a, b in zip(nominal.x0, case.x0_offset)))
        pm, delta = _plant(case, st)
        cst = dataclasses.replace(st, scenario=sc, plant_model=pm, delta=delta)
        t1 = time.perf_counter()
        std = np.asarray(case.noise_std, dtype=np.float64)
        sensor = _noisy_sensor(std, case.noise_seed) if np.any(std > 0.0) else None
        if case.attack is not None:
            if sensor is not None:
                raise SettingsError("an attack brings its own measurement error: use no `noise_std` with `adversary`.")
            ares = _run_attacked(sc, case, cst)
            row["wall_s"] = time.perf_counter() - t1
            row.update(_attack_metrics(ares, dict(case.limits)))
        else:
            res = experiment.run_scenario(sc, case.controller, setup=cst, measure=sensor)
            row["wall_s"] = time.perf_counter() - t1
            row.update(_row_metrics(res, dict(case.limits)))
    except Exception as exc:  # noqa: BLE001 - recorded in the table: one bad case does not stop a campaign
        row["error"] = f"{type(exc).__name__}: {' '.join(str(exc).split())}"[:500]
        row["finished"] = False
        row.setdefault("wall_s", time.perf_counter() - t0)
    return row


def _run_attacked(sc: Scenario, case: Case, st: experiment.Setup) -> Any:
    """The case's loop under its attack (:func:`rti_tube.studies.adversary.run_attack`), under Algorithm 1
    (the scenario's switch and tolerance), on the case's plant unless the attack names one of the plant set."""
    from . import adversary

    byname = {a.name: a for a in adversary.attacks_for(sc)}
    if case.attack not in byname:
        raise SettingsError(f"attack {case.attack!r} is not among the scenario's: {', '.join(byname)}.")
    return adversary.run_attack(sc, case.controller, byname[case.attack], setup=st, mpc_always=False)


def _attack_metrics(res: Any, lim: dict[str, Any]) -> dict[str, Any]:
    """The row of an attacked run (the columns :func:`_row_metrics` fills that an attack's result has)."""
    fin = np.all(np.isfinite(res.y), axis=1)
    e = (res.y_ref[:, 0] - res.y[:, 0])[fin]
    u = np.abs(res.u[np.all(np.isfinite(res.u), axis=1)])
    h = float(res.t[1] - res.t[0]) if res.t.size > 1 else 0.0
    rtol = float(lim["rtol"])
    out: dict[str, Any] = {
        "finished": bool(res.finished), "diverged_at_s": None if res.finished else float(res.t[int(fin.sum()) - 1]),
        "max_abs_error": float(np.max(np.abs(e))) if e.size else None,
        "rms_error": float(np.sqrt(np.mean(e ** 2))) if e.size else None,
        "final_abs_error": float(abs(e[-1])) if e.size else None,
        "mpc_ticks": int(np.sum(res.used_mpc)),
        "input_effort": float(np.sum(u ** 2) * h), "max_abs_input": float(u.max()) if u.size else None,
        "qp_failures": int(res.extra.get("qp_failures", 0)), "qp_iter_max": res.extra.get("qp_iter_max"),
        "tube_promise_max": res.worst_promise if np.isfinite(res.worst_promise) else None,
        "tube_promise_broken": res.broken_promises}
    if e.size and np.any(res.used_mpc):
        first = int(np.argmax(res.used_mpc))
        out["max_abs_error_after_mpc"] = float(np.max(np.abs(e[first:]))) if first < e.size else None
    out.update(_limit_checks(e, res.u[:, 0], res.x[:, 0], res.y[:, 0], lim))
    if lim["input"] is not None:
        out["saturation_count"] = int(np.sum(u[:, 0] >= lim["input"] * (1.0 - rtol))) if u.size else 0
    return out


def _limit_checks(e: np.ndarray, u: np.ndarray, q1: np.ndarray, y: np.ndarray, lim: dict[str, Any]) -> dict[str, Any]:
    """``viol_*_count`` / ``viol_*_worst`` per limit of :data:`LIMIT_NAMES` and their total ``violations``
    (``None`` where no limit is set), from the tracking error, the input, ``q1`` and the tracked output."""
    rtol = float(lim["rtol"])
    checks = [("tracking_error", _violations(e, lim["tracking_error"], rtol)),
              ("input", _violations(u, lim["input"], rtol)),
              ("q1", _violations(q1, lim["q1"], rtol)),
              ("y_max", _one_sided(y, lim.get("y_max"), rtol, True)),
              ("y_min", _one_sided(y, lim.get("y_min"), rtol, False))]
    out: dict[str, Any] = {}
    total = 0
    for name, (n, worst) in checks:
        out[f"viol_{name}_count"], out[f"viol_{name}_worst"] = n, worst
        total += n or 0
    out["violations"] = total if any(lim.get(k) is not None for k in LIMIT_NAMES) else None
    return out


def _row_metrics(res: experiment.RunResult, lim: dict[str, Any]) -> dict[str, Any]:
    m = res.metrics
    e = res.y_ref[:, 0] - res.y[:, 0]
    u = res.log["u_peak"][:, 0]
    rtol = float(lim["rtol"])
    out: dict[str, Any] = {k: m.get(k) for k in ("finished", "diverged_at_s", "max_abs_error", "rms_error",
                                                  "final_abs_error", "max_abs_error_after_mpc", "mpc_ticks",
                                                  "input_effort", "max_abs_input", "qp_failures")}
    out.update(_limit_checks(e, u, res.x[:, 0], res.y[:, 0], lim))   # y: the true plant's output, not the plan's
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
