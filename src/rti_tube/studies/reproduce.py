"""Reproduce Sect. 5 of the paper: every scenario and comparison, one figure per paper figure, a summary.

:func:`reproduce` runs the closed loops listed by :func:`run_specs` (in parallel processes),
writes each run's metrics as JSON, draws the figures of :data:`FIGURES`, and writes
``summary.md`` / ``summary.json``: the table of every run, the paper-vs-rti_tube table of the claims
of Sect. 5 (:func:`claims`), the controller ranking per scenario "in the paper's sense"
(:func:`superiority`) and the evidence for the inertia-wheel tuning (:func:`iwp_tuning`).
With ``docs=PATH`` the generated blocks of a markdown file (between ``<!-- BEGIN name -->`` and
``<!-- END name -->``) are rewritten, so every number in ``docs/reproduction.md`` comes from this
command.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import re
import subprocess
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SettingsError
from .experiment import RunResult, build, run_scenario
from .scenarios import SCENARIOS, get_scenario

__all__ = ["RunSpec", "FigureSpec", "FIGURES", "run_specs", "execute", "reproduce", "claims", "superiority",
           "iwp_tuning", "iwp_linear_analysis", "iwp_physics", "update_markdown_blocks"]

TWO_MASS = ("two_mass_paper", "two_mass_free_ic", "two_mass_linear_interp", "two_mass_pulse", "two_mass_nonlinear")
IWP = ("inertia_wheel_printed", "inertia_wheel", "inertia_wheel_q1_02_printed", "inertia_wheel_q1_02",
       "inertia_wheel_q1_1_printed", "inertia_wheel_q1_1")
#: the inertia-wheel scenarios with the working tuning of F4 (the default design, the law in the loop)
IWP_WORKING = ("inertia_wheel", "inertia_wheel_q1_02", "inertia_wheel_q1_1")
#: The two values of the P2 tracking weight compared (the paper gives none; paper-errata 12).
P2_Q_VALUES = (1e2, 1e4)
#: Policy gains of the Fig. 4c, d comparison (k_a = 1 as printed; k_m varied).
FIG4_KM = (0.5, 2.0, 5.0)


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run: a scenario, a controller, scenario overrides and policy gains."""

    key: str
    scenario: str
    controller: str
    label: str
    overrides: tuple[tuple[str, Any], ...] = ()
    k_m: float | None = None
    k_a: float | None = None
    group: str = "comparison"   # "comparison", "floor", "policy", "tube", "iwp_tuning"
    changes: str = ""           # what differs from the printed tuning (iwp_tuning group)


@dataclass(frozen=True)
class FigureSpec:
    """One output figure: a paper figure drawn from one run (``kind="run"``) or a comparison."""

    file: str
    paper: str
    kind: str
    keys: tuple[str, ...]
    title: str
    second: tuple[str, ...] = ()
    second_title: str = ""
    second_first_label: str = ""


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", s).strip("_").lower()


def _fmt_q(q: float) -> str:
    return f"1e{int(round(math.log10(q)))}" if q > 0 and float(10 ** round(math.log10(q))) == q else f"{q:g}"


def run_specs(only: Iterable[str] | None = None) -> list[RunSpec]:
    """Every run of the reproduction (restricted to the scenarios in ``only``)."""
    keep = set(only) if only is not None else None
    specs: list[RunSpec] = []

    def add(sc: str, ctrl: str, label: str, **kw: Any) -> None:
        if keep is None or sc in keep:
            specs.append(RunSpec(key=f"{sc}__{_slug(label)}", scenario=sc, controller=ctrl, label=label, **kw))

    for sc in TWO_MASS:
        add(sc, "ff", "feed-forward only")
        add(sc, "ff", "feed-forward only, nominal plant b = 7", overrides=(("plant_params", ()),), group="floor")
        for q in P2_Q_VALUES:
            add(sc, "p2", f"P2 baseline MPC, Q = {_fmt_q(q)}", overrides=(("p2_Q", q),))
        add(sc, "p3_fixed_alpha", "P3 tube-MPC, fixed alpha")
        add(sc, "p3", "P3 dynamic tube-MPC")
    for sc in ("two_mass_paper", "two_mass_free_ic"):
        for km in FIG4_KM:
            add(sc, "p3", f"P3, k_m = {km:g}, k_a = 1", k_m=km, k_a=1.0, group="policy")
    for sc in IWP:
        add(sc, "ff", "feed-forward only")
        add(sc, "p2", f"P2 baseline MPC, Q = {_fmt_q(SCENARIOS[sc].p2_Q)}")
        add(sc, "p3_fixed_alpha", "P3 tube-MPC, fixed alpha")
        add(sc, "p3", "P3 dynamic tube-MPC")
        if sc in IWP_WORKING:   # the printed design's sampled loop is unstable (E18): it has no sampled tube
            add(sc, "p3_tube", "P3 with the sampled tube (F3)")
    add("two_mass_paper", "p3_tube", "P3 with the sampled tube (F3), k_m = 2, tolerance 0.01",
        overrides=(("tolerance", 0.01),), k_m=2.0, k_a=1.0, group="tube")
    for label, changes, ov, km_c, ka_c, bases in IWP_CANDIDATES:
        for base in bases:
            add(base, "p3", f"candidate: {label}", overrides=ov, k_m=km_c, k_a=ka_c, group="iwp_tuning", changes=changes)
    return specs


#: Candidate changes of the printed inertia-wheel tuning (docs/reproduction.md): label, what changes, scenario
#: overrides, k_m (None: the scenario's printed value), k_a, and the printed scenarios it runs on.
#: The first row is the printed tuning itself.
_IWP_ALL = ("inertia_wheel_printed", "inertia_wheel_q1_02_printed", "inertia_wheel_q1_1_printed")
_IWP_BASE = ("inertia_wheel_printed",)
_REC = (("horizon", "receding"),)
IWP_CANDIDATES: tuple[tuple[str, str, tuple[tuple[str, Any], ...], float | None, float | None, tuple[str, ...]], ...] = (
    ("printed", "none", (), None, None, _IWP_BASE),
    ("inner loop 40", "ancillary law at h/40 (inner loop)", (("inner_substeps", 40),), None, None, _IWP_BASE),
    ("k_v = 0.01", "k_v 0.8 -> 0.01", (("k_v", 0.01),), None, None, _IWP_BASE),
    ("k_a = +4", "sign of k_a", (), None, 4.0, _IWP_BASE),
    ("k_a = +4, inner loop 40", "sign of k_a; inner loop h/40", (("inner_substeps", 40),), None, 4.0, _IWP_BASE),
    ("k_a = +4, k_v = 0.01", "sign of k_a; k_v -> 0.01", (("k_v", 0.01),), None, 4.0, _IWP_BASE),
    ("k_a = +4, k_v = 0.001", "sign of k_a; k_v -> 0.001", (("k_v", 0.001),), None, 4.0, _IWP_BASE),
    ("k_a = +4, inner loop 40, observer 50", "sign of k_a; inner loop; observer gamma 3.5 -> 50",
     (("inner_substeps", 40), ("observer_gamma", 50.0)), None, 4.0, _IWP_BASE),
    ("IDA-PBC only, inner loop 40", "k_m = k_a = 1 (pi = u_ida); inner loop", (("inner_substeps", 40),), 1.0, 1.0, _IWP_BASE),
    ("k_a = 0", "k_a -> 0 (pi = k_m u)", (), None, 0.0, _IWP_ALL),
    ("k_m = 1, k_a = 0", "pi = u (the MPC input alone)", (), 1.0, 0.0, _IWP_ALL),
    ("k_a = 0, receding N = 8", "pi = k_m u; receding 8-node P3", _REC + (("N_receding", 8),), None, 0.0, _IWP_ALL),
    ("k_m = 1, k_a = 0, receding N = 6", "pi = u; receding 6-node P3", _REC + (("N_receding", 6),), 1.0, 0.0, _IWP_ALL),
    ("k_m = 1, k_a = 0, receding N = 8", "pi = u; receding 8-node P3 (the working tuning before the law was kept in the loop, F4)",
     _REC + (("N_receding", 8),), 1.0, 0.0, _IWP_ALL),
    ("k_m = 1, k_a = 0, receding N = 12", "pi = u; receding 12-node P3", _REC + (("N_receding", 12),), 1.0, 0.0, _IWP_ALL),
    ("k_m = 1, k_a = 0, receding N = 16", "pi = u; receding 16-node P3", _REC + (("N_receding", 16),), 1.0, 0.0, _IWP_BASE),
)


def _key(sc: str, label: str) -> str:
    return f"{sc}__{_slug(label)}"


_P3 = "P3 dynamic tube-MPC"
_FIX = "P3 tube-MPC, fixed alpha"
_FF = "feed-forward only"
_TUBE = "P3 with the sampled tube (F3)"
_TUBE_TM = "P3 with the sampled tube (F3), k_m = 2, tolerance 0.01"


def _cmp_keys(sc: str) -> tuple[str, ...]:
    p2 = [f"P2 baseline MPC, Q = {_fmt_q(q)}" for q in (P2_Q_VALUES if sc in TWO_MASS else (SCENARIOS[sc].p2_Q,))]
    tube = (_TUBE,) if sc in IWP_WORKING else ()
    return tuple(_key(sc, lab) for lab in (*tube, _P3, _FIX, *p2, _FF))


def _policy_keys(sc: str) -> tuple[str, ...]:
    return (_key(sc, _P3),) + tuple(_key(sc, f"P3, k_m = {km:g}, k_a = 1") for km in FIG4_KM)


FIGURES: tuple[FigureSpec, ...] = (
    FigureSpec("fig03_two_mass.png", "Fig. 3", "run", (_key("two_mass_paper", _P3),),
               "Fig. 3 -- two-mass, smooth reference: dynamic tube-MPC (P3, P1 with the printed x0)"),
    FigureSpec("fig03_two_mass_free_ic.png", "Fig. 3 (P1 free IC)", "run", (_key("two_mass_free_ic", _P3),),
               "Fig. 3 variant -- P1 with a free initial state (the paper's reading); plant from the printed x0"),
    FigureSpec("fig04_two_mass_comparison.png", "Fig. 4", "comparison", _cmp_keys("two_mass_paper"),
               "Fig. 4 -- two-mass, smooth reference: (a, b) controllers on the b = 9 plant; (c, d) policy gains",
               second=_policy_keys("two_mass_paper"), second_title="k_m varied, k_a = 1",
               second_first_label="P3, k_m = 1, k_a = 1 (printed)"),
    FigureSpec("fig04_two_mass_free_ic_comparison.png", "Fig. 4 (P1 free IC)", "comparison", _cmp_keys("two_mass_free_ic"),
               "Fig. 4 variant -- P1 with a free initial state: (a, b) controllers; (c, d) policy gains",
               second=_policy_keys("two_mass_free_ic"), second_title="k_m varied, k_a = 1",
               second_first_label="P3, k_m = 1, k_a = 1 (printed)"),
    FigureSpec("fig05_two_mass_linear_interp.png", "Fig. 5", "run", (_key("two_mass_linear_interp", _P3),),
               "Fig. 5 -- two-mass, same passage points, linear interpolation: P3"),
    FigureSpec("fig06_two_mass_pulse.png", "Fig. 6", "run", (_key("two_mass_pulse", _P3),),
               "Fig. 6 -- two-mass, pulse command: P3"),
    FigureSpec("fig07_two_mass_nonlinear.png", "Fig. 7", "run", (_key("two_mass_nonlinear", _P3),),
               "Fig. 7 -- two-mass, nonlinear spring k1 = k10 + k11 x1^2: P3"),
    FigureSpec("fig03_two_mass_tube.png", "Fig. 3 (sampled tube)", "run", (_key("two_mass_paper", _TUBE_TM),),
               "Fig. 3 with the sampled tube (F3): k_m = 2, tolerance 0.01 m; panel (i): the width promised vs the plant"),
    FigureSpec("fig09_inertia_wheel.png", "Fig. 9", "run", (_key("inertia_wheel", _TUBE),),
               "Fig. 9 -- inertia wheel, working tuning (F4: k_m = 1.25, k_a = 0.25, receding 8 nodes): P3 with the sampled tube"),
    FigureSpec("fig09_inertia_wheel_literal_p3.png", "Fig. 9 (literal P3)", "run", (_key("inertia_wheel", _P3),),
               "Fig. 9 -- inertia wheel, working tuning (F4): the literal P3 (its plan misses the law's action, A6)"),
    FigureSpec("fig09_inertia_wheel_printed.png", "Fig. 9 (printed)", "run", (_key("inertia_wheel_printed", _P3),),
               "Fig. 9 -- inertia wheel, printed tuning (k_v = 0.8, k_m = 20, k_a = -4): P3"),
    FigureSpec("fig10_inertia_wheel_comparison.png", "Fig. 10", "comparison", _cmp_keys("inertia_wheel"),
               "Fig. 10 -- inertia wheel, working tuning: dynamic vs fixed-alpha tube-MPC (and P2, feed-forward)",
               second=_cmp_keys("inertia_wheel_printed"), second_title="printed tuning"),
    FigureSpec("fig11_inertia_wheel_q1_02.png", "Fig. 11", "run", (_key("inertia_wheel_q1_02", _TUBE),),
               "Fig. 11 -- inertia wheel, larger angles (q1 >= 0.2), working tuning (F4): P3 with the sampled tube"),
    FigureSpec("fig11_inertia_wheel_q1_02_printed.png", "Fig. 11 (printed)", "run",
               (_key("inertia_wheel_q1_02_printed", _P3),), "Fig. 11 -- larger angles, printed k_m = 10, k_a = -5: P3"),
    FigureSpec("fig12_inertia_wheel_q1_1.png", "Fig. 12", "run", (_key("inertia_wheel_q1_1", _TUBE),),
               "Fig. 12 -- inertia wheel, larger angles (q1 >= 1), working tuning (F4): P3 with the sampled tube"),
    FigureSpec("fig12_inertia_wheel_q1_1_printed.png", "Fig. 12 (printed)", "run",
               (_key("inertia_wheel_q1_1_printed", _P3),), "Fig. 12 -- larger angles, printed k_m = 2, k_a = -1.2: P3"),
)


# ----------------------------------------------------------------------------------------- running
def execute(spec: RunSpec) -> RunResult:
    """Run one spec (top-level, so worker processes can call it)."""
    sc = get_scenario(spec.scenario)
    if spec.overrides:
        sc = sc.with_(**dict(spec.overrides))
    setup = build(sc)
    return run_scenario(sc, spec.controller, setup=setup, k_m=spec.k_m, k_a=spec.k_a)  # type: ignore[arg-type]


@dataclass
class Reproduction:
    """Everything :func:`reproduce` computed."""

    specs: list[RunSpec]
    results: dict[str, RunResult]
    figures: list[Path] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)


def _run_all(specs: list[RunSpec], jobs: int, progress: Callable[[int, int, str], None] | None) -> dict[str, RunResult]:
    out: dict[str, RunResult] = {}
    n = len(specs)
    if jobs <= 1:
        for i, s in enumerate(specs):
            out[s.key] = execute(s)
            if progress:
                progress(i + 1, n, s.key)
        return out
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as ex:
        futs = {ex.submit(execute, s): s for s in specs}
        for i, f in enumerate(as_completed(futs)):
            s = futs[f]
            out[s.key] = f.result()
            if progress:
                progress(i + 1, n, s.key)
    return out


def reproduce(out: str | Path, *, jobs: int = 2, only: Iterable[str] | None = None,
              progress: Callable[[int, int, str], None] | None = None, docs: str | Path | None = None) -> Reproduction:
    """Run every scenario and comparison; write metrics, figures and the summary into ``out``.

    Parameters
    ----------
    out : path
        Output directory (``runs/*.json``, ``figures/*.png``, ``summary.md``, ``summary.json``).
    jobs : int
        Worker processes (1: in this process).
    only : iterable of str, optional
        Restrict to these scenario names (figures needing other scenarios are skipped).
    progress : callable, optional
        ``progress(done, total, label)`` after each run and each figure.
    docs : path, optional
        A markdown file whose generated blocks are rewritten with the tables.
    """
    names = None if only is None else list(only)
    if names is not None:
        for nm in names:
            get_scenario(nm)  # unknown names fail early, with the known ones listed
    specs = run_specs(names)
    if not specs:
        raise SettingsError("nothing to reproduce for the selected scenarios.")
    t_start = time.perf_counter()
    outp = Path(out)
    (outp / "runs").mkdir(parents=True, exist_ok=True)
    (outp / "figures").mkdir(parents=True, exist_ok=True)
    figs = [f for f in FIGURES if all(k in {s.key for s in specs} for k in f.keys + f.second)]
    total = len(specs) + len(figs)
    prog = (lambda i, n, lab: progress(i, total, lab)) if progress else None
    results = _run_all(specs, max(1, int(jobs)), prog)
    rep = Reproduction(specs, results)
    for s in specs:
        (outp / "runs" / f"{s.key}.json").write_text(json.dumps({"label": s.label, "group": s.group,
                                                                  "k_m": s.k_m, "k_a": s.k_a,
                                                                  "overrides": [list(o) for o in s.overrides],
                                                                  **results[s.key].metrics}, indent=2))
    from .plots import plot_comparison, plot_run

    label_of = {s.key: s.label for s in specs}
    for i, f in enumerate(figs):
        path = outp / "figures" / f.file
        if f.kind == "run":
            rep.figures.append(plot_run(results[f.keys[0]], path, title=f.title))
        else:
            rep.figures.append(plot_comparison([results[k] for k in f.keys], path, title=f.title,
                                               labels=[label_of[k] for k in f.keys],
                                               second=[results[k] for k in f.second] or None,
                                               second_labels=[f.second_first_label if (i == 0 and f.second_first_label)
                                                              else label_of[k] for i, k in enumerate(f.second)],
                                               second_title=f.second_title))
        if progress:
            progress(len(specs) + i + 1, total, f.file)
    rep.summary = summarize(specs, results, figs)
    rep.summary["provenance"] = {"command": "rti-tube reproduce" + (f" --only {' '.join(names)}" if names else ""),
                                 "commit": _git_commit(), "runs": len(specs), "figures": len(figs),
                                 "elapsed_s": time.perf_counter() - t_start, "jobs": max(1, int(jobs))}
    (outp / "summary.json").write_text(json.dumps(rep.summary, indent=2))
    blocks = markdown_blocks(rep.summary)
    md = ["# Reproduction summary", "", "Generated by `rti-tube reproduce`; see docs/reproduction.md for the reading.", ""]
    for name, text in blocks.items():
        md += [f"## {name}", "", text, ""]
    (outp / "summary.md").write_text("\n".join(md))
    if docs is not None:
        update_markdown_blocks(docs, blocks)
    return rep


def _git_commit() -> str:
    try:
        p = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False,
                           cwd=Path(__file__).resolve().parent)
        return p.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


# ------------------------------------------------------------------------------------ analysis
def _r(v: Any, nd: int = 4) -> Any:
    if v is None:
        return None
    if isinstance(v, float):
        if not math.isfinite(v):
            return None
        return float(f"{v:.{nd}g}")
    return v


def _works_iwp(m: dict[str, Any]) -> bool:
    """Inertia-wheel success: the pendulum stays up (|q1| < pi/2 over the run, no divergence), the
    MPC has switched off again before t_f, and |e| <= tolerance after its last tick."""
    after = m.get("max_abs_error_after_mpc")
    q1 = m["unactuated_range"]
    return bool(m["finished"] and not m["mpc_on_at_end"] and after is not None and after <= m["tolerance"]
                and max(abs(q1[0]), abs(q1[1])) < math.pi / 2)


def _row(spec: RunSpec, m: dict[str, Any]) -> dict[str, Any]:
    st = m.get("solve_time_ms") or {}
    return {
        "scenario": spec.scenario, "figure": SCENARIOS[spec.scenario].figure, "run": spec.label, "group": spec.group,
        "key": spec.key, "finished": m["finished"], "diverged_at_s": _r(m["diverged_at_s"]),
        "max_abs_error": _r(m["max_abs_error"]), "max_rel_error_pct": _r(None if m["max_rel_error"] is None
                                                                          else 100 * m["max_rel_error"], 3),
        "max_rel_error_pointwise_pct": _r(None if m.get("max_rel_error_pointwise") is None
                                          else 100 * m["max_rel_error_pointwise"], 3),
        "rms_error": _r(m["rms_error"]), "max_abs_error_after_mpc": _r(m["max_abs_error_after_mpc"]),
        "tolerance": m["tolerance"], "mpc_ticks": m["mpc_ticks"], "mpc_windows_s": m["mpc_windows_s"],
        "mpc_on_at_end": m["mpc_on_at_end"], "input_effort": _r(m["input_effort"]),
        "max_abs_input": _r(m["max_abs_input"]), "alpha_range": [_r(a) for a in m["alpha_range"]] if m["alpha_range"] else None,
        "tube_width_range": [_r(a) for a in m["tube_width_range"]] if m["tube_width_range"] else None,
        "unactuated_range": [_r(a) for a in m["unactuated_range"]], "qp_failures": m.get("qp_failures"),
        "tick_median_ms": _r(st.get("tick_median"), 3), "tick_p99_ms": _r(st.get("tick_p99"), 3),
    }


def superiority(rows: dict[str, dict[str, Any]], scenario: str) -> list[dict[str, Any]]:
    """P3 against fixed-alpha P3 and P2 on one scenario, "in the paper's sense".

    The paper's sense (Fig. 4a, b; Fig. 10) is a smaller output error on the same plant. P3 is
    "better" if both its maximum and its RMS error are lower by more than 1 %, "worse" if both
    are higher by more than 1 % (or the other run finished and P3 diverged), "equal" if both
    agree within 1 %, and "mixed" otherwise.
    """
    p3 = rows.get(_key(scenario, _P3))
    out: list[dict[str, Any]] = []
    if p3 is None:
        return out
    others = [_FIX] + ([f"P2 baseline MPC, Q = {_fmt_q(q)}" for q in P2_Q_VALUES] if scenario in TWO_MASS
                       else [f"P2 baseline MPC, Q = {_fmt_q(SCENARIOS[scenario].p2_Q)}"]) + [_FF]
    for lab in others:
        o = rows.get(_key(scenario, lab))
        if o is None:
            continue
        if not p3["finished"] or not o["finished"]:
            verdict = ("both diverged" if not (p3["finished"] or o["finished"]) else
                       "worse" if not p3["finished"] else "better")
        else:
            d = []
            for k in ("max_abs_error", "rms_error"):
                a, b = p3[k], o[k]
                d.append(0 if abs(a - b) <= 0.01 * max(abs(b), 1e-300) else (-1 if a < b else 1))
            verdict = ("equal" if d == [0, 0] else "better" if max(d) <= 0 and min(d) < 0
                       else "worse" if min(d) >= 0 and max(d) > 0 else "mixed")
        out.append({"scenario": scenario, "against": lab, "verdict": verdict,
                    "p3_max": p3["max_abs_error"], "other_max": o["max_abs_error"],
                    "p3_rms": p3["rms_error"], "other_rms": o["rms_error"],
                    "p3_ticks": p3["mpc_ticks"], "other_ticks": o["mpc_ticks"],
                    "p3_diverged_at_s": p3["diverged_at_s"], "other_diverged_at_s": o["diverged_at_s"]})
    return out


def iwp_physics() -> dict[str, float]:
    """Why q2 tracking and balancing the pendulum conflict under the printed disturbance (Sect. 5.2).

    With ``M = [[I1, I2], [I2, I2]]`` the first row of eq. (56) does not contain ``u``:
    ``I1 q1'' + I2 q2'' + b1 q1' - a3 sin q1 = -delta1``. Holding the pendulum at rest at ``q1 = 0``
    therefore forces ``q2'' = -delta1/I2`` whatever the input; tracking a slow ``q2`` reference
    (``q2'' ~ 0``) instead leaves ``q1'' = (a3 sin q1 - delta1)/I1``: the pendulum is pushed over.
    """
    from ..systems import inertia_wheel as iw

    model = iw.inertia_wheel_pendulum()
    p = model.params
    delta = iw.paper_disturbance(model)
    I1, I2, a3 = p["a1"] + p["a2"], p["a2"], p["a3"]
    sc = SCENARIOS["inertia_wheel"]
    q2dd_hold = -delta[0] / I2
    return {
        "delta_force_1": float(delta[0]), "delta_force_2": float(delta[1]),
        "q1_star_balance": float(math.asin(delta[0] / a3)),
        "wheel_accel_to_hold_q1_at_0": float(q2dd_hold),
        "time_to_leave_tolerance_s": float(math.sqrt(2 * sc.tolerance / abs(q2dd_hold))),
        "pendulum_accel_when_q2_tracks_at_q1_0": float(-delta[0] / I1),
        "tolerance": sc.tolerance, "h": sc.h,
    }


def iwp_linear_analysis(k_vs: tuple[float, ...] = (0.8, 0.2, 0.1, 0.01, 0.001),
                        k_as: tuple[float, ...] = (-4.0, -5.0, -1.2, 1.0, 4.0, 5.0, 1.2),
                        n_subs: tuple[int, ...] = (1, 40)) -> dict[str, Any]:
    """Stability of the ancillary part ``u = k_a u_ida(x)`` of the policy with the paper's IDA-PBC numbers, linearized at the upright
    equilibrium (``q* = 0``, no disturbance), sampled by a zero-order hold at ``h / n_sub``.

    Returns, per ``(k_v, k_a, n_sub)``, the amplification per controller tick ``rho(h/n)^n`` (below 1:
    stable) and the largest real part of the continuous closed loop [1/s].
    """
    from ..ancillary.conditions import linearize_closed_loop, zoh_spectral_radius
    from ..systems import inertia_wheel as iw

    model = iw.inertia_wheel_pendulum()
    h = SCENARIOS["inertia_wheel"].h
    rows = []
    for kv in k_vs:
        d = iw.inertia_wheel_design(model, tuning="paper", k_v=kv)   # the printed gains, k_v varied
        for ka in k_as:
            A_cl, A, B, K = linearize_closed_loop(d, r=[0.0], k_a=ka)
            per_tick = {str(n): float(zoh_spectral_radius(A, B, K, h / n) ** n) for n in n_subs}
            rows.append({"k_v": kv, "k_a": ka, "max_re_continuous": float(np.max(np.linalg.eigvals(A_cl).real)),
                         "amplification_per_tick": per_tick})
    return {"h": h, "n_subs": list(n_subs), "rows": rows}


def iwp_tuning(specs: list[RunSpec], rows: dict[str, dict[str, Any]], metrics: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The inertia-wheel tuning evidence: linear analysis, physics, candidate closed loops."""
    cand = []
    for s in specs:
        if s.group != "iwp_tuning":
            continue
        m = metrics[s.key]
        sc = SCENARIOS[s.scenario]
        cand.append({**rows[s.key], "changes": s.changes, "k_m": s.k_m if s.k_m is not None else sc.policy_gains(s.controller)[0],
                     "k_a": s.k_a if s.k_a is not None else sc.k_a, "works": _works_iwp(m)})
    return {"linear": iwp_linear_analysis(), "physics": iwp_physics(), "candidates": cand}


def summarize(specs: list[RunSpec], results: dict[str, RunResult], figs: list[FigureSpec]) -> dict[str, Any]:
    metrics = {s.key: results[s.key].metrics for s in specs}
    rows = {s.key: _row(s, metrics[s.key]) for s in specs}
    scen = sorted({s.scenario for s in specs}, key=lambda n: list(SCENARIOS).index(n))
    sup = [v for sc in scen for v in superiority(rows, sc)]
    out: dict[str, Any] = {"runs": [rows[s.key] for s in specs if s.group != "iwp_tuning"], "superiority": sup,
                           "figures": [{"file": f"figures/{f.file}", "paper": f.paper} for f in figs]}
    if any(s.group == "iwp_tuning" for s in specs):
        out["iwp_tuning"] = iwp_tuning(specs, rows, metrics)
    out["claims"] = claims(rows, results)
    return out


def _win(ws: list[Any], h: float) -> str:
    """MPC windows as first-to-last tick times (the paper's "0.100 <= t <= 0.111")."""
    if not ws:
        return "none"
    parts = [f"{a:.4g}-{b:.4g}" for a, b in ws[:3]]
    return ", ".join(parts) + (f", ... ({len(ws)} windows)" if len(ws) > 3 else "")


def _ticks_per_window(ws: list[Any], h: float) -> str:
    return " + ".join(str(int(round((b - a) / h)) + 1) for a, b in ws) if ws else "0"


def claims(rows: dict[str, dict[str, Any]], results: dict[str, RunResult]) -> list[dict[str, Any]]:
    """The quantitative claims of Sect. 5, the paper's value beside rti_tube's (only for runs present)."""
    out: list[dict[str, Any]] = []

    def get(sc: str, lab: str) -> dict[str, Any] | None:
        return rows.get(_key(sc, lab))

    def add(fig: str, claim: str, paper: str, ours: str, source: str) -> None:
        out.append({"figure": fig, "claim": claim, "paper": paper, "ours": ours, "source": source})

    for sc, fig in (("two_mass_paper", "Fig. 3"), ("two_mass_free_ic", "Fig. 3 (P1 free IC)")):
        r = get(sc, _P3)
        if r is None:
            continue
        h = SCENARIOS[sc].h
        add(fig, "maximum relative output error", "around 15 %",
            f"{r['max_rel_error_pct']} % of max y_d ({r['max_rel_error_pointwise_pct']} % pointwise)", r["key"])
        add(fig, "time interval in which the MPC acts", "1.5 <= t <= 3.0 s", _win(r["mpc_windows_s"], h) + " s", r["key"])
        add(fig, "MPC iterations", "5", f"{r['mpc_ticks']}", r["key"])
        res = results[r["key"]]
        used = res.log["used_mpc"]
        tk = res.log["t"]
        mask = used.astype(bool) & (tk > 6.0) & (tk < 24.0)
        c = res.log["c"][mask]
        add(fig, "c constant for 6 < t < 24", "constant",
            "MPC off there (no c)" if not c.size else f"c in [{_r(float(c.min()))}, {_r(float(c.max()))}] J over {c.size} ticks",
            r["key"])
        f = get(sc, "feed-forward only, nominal plant b = 7")
        if f is not None:
            ffp = build(get_scenario(sc)).feedforward
            plan_err = float(np.max(np.abs(ffp.y_ref[:, 0] - ffp.y[:, 0])))
            add(fig, "feed-forward error on the nominal plant (the floor)", "not reported",
                f"max |e| = {f['max_abs_error']} m (tolerance {f['tolerance']} m); P1's own planned "
                f"output error {_r(plan_err, 3)} m", f["key"])
        ff = get(sc, _FF)
        if ff is not None:
            add(fig, "feed-forward alone on the b = 9 plant", "not reported",
                f"max |e| = {ff['max_abs_error']} m, RMS {ff['rms_error']} m; P3: {r['max_abs_error']} m, RMS {r['rms_error']} m",
                ff["key"])
    for sc in ("two_mass_paper", "two_mass_free_ic"):
        r = get(sc, _P3)
        if r is None:
            continue
        res0 = results[r["key"]]
        diffs = []
        for km in FIG4_KM:
            o = get(sc, f"P3, k_m = {km:g}, k_a = 1")
            if o is None:
                continue
            d = np.abs(results[o["key"]].x[:, 1] - res0.x[:, 1])
            diffs.append(f"k_m = {km:g}: max |dy| {_r(float(np.nanmax(d)), 3)} m, {o['mpc_ticks']} ticks")
        if diffs:
            add("Fig. 4c, d" + (" (P1 free IC)" if sc.endswith("free_ic") else ""), "varying k_m: small effect on the "
                "initial transient, negligible after", "small / negligible",
                f"vs k_m = 1 ({r['mpc_ticks']} ticks): " + "; ".join(diffs), r["key"])
    r5, r3 = get("two_mass_linear_interp", _P3), get("two_mass_paper", _P3)
    if r5 is not None:
        add("Fig. 5", "MPC iterations (one more than Fig. 3)", "6",
            f"{r5['mpc_ticks']}" + (f" (Fig. 3: {r3['mpc_ticks']})" if r3 else ""), r5["key"])
        add("Fig. 5", "maximum output error", "not given", f"{r5['max_abs_error']} m ({r5['max_rel_error_pct']} %)", r5["key"])
    r6 = get("two_mass_pulse", _P3)
    if r6 is not None:
        add("Fig. 6", "pulse command tracked", "tracking achieved (figure)",
            f"max |e| {r6['max_abs_error']} m, after the last MPC tick {r6['max_abs_error_after_mpc']} m, "
            f"{r6['mpc_ticks']} ticks", r6["key"])
    r7 = get("two_mass_nonlinear", _P3)
    if r7 is not None:
        add("Fig. 7", "feedback active longer than in the linear case", "longer",
            f"{r7['mpc_ticks']} ticks" + (f" vs {r3['mpc_ticks']} (Fig. 3)" if r3 else ""), r7["key"])
        add("Fig. 7", "tracking achieved", "achieved (figure)",
            f"max |e| {r7['max_abs_error']} m, after the last MPC tick {r7['max_abs_error_after_mpc']} m", r7["key"])
    # the working tuning's controller is the sampled-tube P3 (F4: with the law in the loop the literal P3's
    # plan misses the law's action); the printed tuning is run with the literal P3
    for sc, fig, tag, lab in (("inertia_wheel", "Fig. 9", "working, sampled tube", _TUBE),
                              ("inertia_wheel_printed", "Fig. 9", "printed", _P3)):
        r = get(sc, lab)
        if r is None:
            continue
        h = SCENARIOS[sc].h
        if not r["finished"]:
            add(fig, f"closed loop runs ({tag} tuning)", "runs to 0.15 s",
                f"falls / diverges at t = {r['diverged_at_s']} s after {r['mpc_ticks']} MPC ticks", r["key"])
            continue
        add(fig, f"maximum output error ({tag})", "approximately 2.3 %",
            f"{r['max_rel_error_pct']} % of max y_d ({r['max_rel_error_pointwise_pct']} % pointwise), "
            f"{r['max_abs_error']} rad", r["key"])
        add(fig, f"MPC windows ({tag})", "0.100-0.111 s and 0.130-0.139 s", _win(r["mpc_windows_s"], h) + " s", r["key"])
        add(fig, f"MPC iterations ({tag})", "13 = 8 + 5", f"{r['mpc_ticks']} = {_ticks_per_window(r['mpc_windows_s'], h)}",
            r["key"])
        width = "measured width r_0^2" if lab == _TUBE else "c"
        add(fig, f"c varies in time ({tag})", "varies",
            f"{width} in [{r['tube_width_range'][0]}, {r['tube_width_range'][1]}]" + ("" if lab == _TUBE else " J")
            if r["tube_width_range"] else "no P3 tick", r["key"])
        add(fig, f"pendulum angle q1 over the run ({tag})", "stays up (figure)",
            f"q1 in [{r['unactuated_range'][0]}, {r['unactuated_range'][1]}] rad", r["key"])
    for sc, fig, lo, lab in (("inertia_wheel_q1_02", "Fig. 11 (sampled tube)", 0.2, _TUBE),
                             ("inertia_wheel_q1_1", "Fig. 12 (sampled tube)", 1.0, _TUBE),
                             ("inertia_wheel_q1_02_printed", "Fig. 11 (printed)", 0.2, _P3),
                             ("inertia_wheel_q1_1_printed", "Fig. 12 (printed)", 1.0, _P3)):
        r = get(sc, lab)
        if r is None:
            continue
        if not r["finished"]:
            add(fig, "q2 regulated, q1 in the nonlinear range", f"achieved, q1 >= {lo:g}",
                f"falls / diverges at t = {r['diverged_at_s']} s after {r['mpc_ticks']} MPC ticks", r["key"])
            continue
        q1 = r["unactuated_range"]
        add(fig, "q2 regulated, q1 in the nonlinear range", f"achieved, q1 >= {lo:g}",
            f"after the last MPC tick |e| <= {r['max_abs_error_after_mpc']} rad (tol {r['tolerance']}); q1 in "
            f"[{q1[0]}, {q1[1]}] rad, sin(q1)/q1 = {_r(math.sin(q1[0]) / q1[0], 3)}..{_r(math.sin(q1[1]) / q1[1], 3)}; "
            f"{r['mpc_ticks']} ticks", r["key"])
    return out


# --------------------------------------------------------------------------------------- markdown
def _cell(v: Any) -> str:
    if v is None:
        return "--"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_cell(x) for x in v) + "]"
    return str(v).replace("|", "/")


def _table(header: list[str], body: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in body]
    return "\n".join(lines)


def markdown_blocks(summary: dict[str, Any]) -> dict[str, str]:
    """The generated tables, by block name."""
    blocks: dict[str, str] = {}
    runs = summary["runs"]
    h_of = {n: SCENARIOS[n].h for n in SCENARIOS}
    blocks["runs"] = _table(
        ["scenario", "run", "finished", "max abs e", "max rel e [%]", "RMS e", "max e after MPC", "MPC ticks",
         "MPC windows [s]", "effort sum u^2 h", "max abs u", "alpha range", "c range [J]", "QP fails", "tick median [ms]"],
        [[r["scenario"], r["run"], r["finished"] if r["finished"] else f"diverged at {r['diverged_at_s']} s",
          r["max_abs_error"], r["max_rel_error_pct"], r["rms_error"], r["max_abs_error_after_mpc"], r["mpc_ticks"],
          _win(r["mpc_windows_s"], h_of[r["scenario"]]), r["input_effort"], r["max_abs_input"], r["alpha_range"],
          r["tube_width_range"], r["qp_failures"], r["tick_median_ms"]] for r in runs])
    blocks["claims"] = _table(["figure", "claim", "paper", "rti_tube", "run"],
                              [[c["figure"], c["claim"], c["paper"], c["ours"], f"`{c['source']}`"] for c in summary["claims"]])
    blocks["superiority"] = _table(
        ["scenario", "P3 against", "verdict", "max e: P3 / other", "RMS e: P3 / other", "MPC ticks: P3 / other"],
        [[s["scenario"], s["against"], s["verdict"], f"{_cell(s['p3_max'])} / {_cell(s['other_max'])}",
          f"{_cell(s['p3_rms'])} / {_cell(s['other_rms'])}", f"{s['p3_ticks']} / {s['other_ticks']}"]
         for s in summary["superiority"]])
    if "iwp_tuning" in summary:
        t = summary["iwp_tuning"]
        lin = t["linear"]
        ns = lin["n_subs"]
        kas = sorted({r["k_a"] for r in lin["rows"]}, key=lambda a: (a > 0, abs(a)))
        kvs = sorted({r["k_v"] for r in lin["rows"]}, reverse=True)
        by = {(r["k_v"], r["k_a"]): r for r in lin["rows"]}
        body = []
        for kv in kvs:
            body.append([kv] + [" / ".join(f"{by[(kv, ka)]['amplification_per_tick'][str(n)]:.4g}" for n in ns) for ka in kas]
                        + [f"{by[(kv, 4.0)]['max_re_continuous']:.3g}" if (kv, 4.0) in by else "--",
                           f"{by[(kv, -4.0)]['max_re_continuous']:.3g}" if (kv, -4.0) in by else "--"])
        blocks["iwp_linear"] = (
            f"Amplification per controller tick (h = {lin['h']:.6g} s) of `u = k_a u_ida(x)` linearized upright, "
            f"zero-order hold at h / n for n = {' / '.join(str(n) for n in ns)} (below 1: stable); last columns: largest real "
            "part of the continuous loop [1/s] for k_a = +4 and -4.\n\n"
            + _table(["k_v"] + [f"k_a = {ka:g}" for ka in kas] + ["max Re (k_a = +4)", "max Re (k_a = -4)"], body))
        ph = t["physics"]
        blocks["iwp_physics"] = _table(["quantity", "value"], [
            ["disturbance force M (18, 0) [N m]", f"({ph['delta_force_1']:.5g}, {ph['delta_force_2']:.5g})"],
            ["balance angle q1* = asin(delta1 / a3) [rad]", f"{ph['q1_star_balance']:.5g}"],
            ["wheel acceleration forced by holding q1 = 0, -delta1 / I2 [rad/s^2]", f"{ph['wheel_accel_to_hold_q1_at_0']:.5g}"],
            ["time for q2 to leave the tolerance band at that acceleration [s]", f"{ph['time_to_leave_tolerance_s']:.3g}"],
            ["pendulum acceleration at q1 = 0 while q2 tracks, -delta1 / I1 [rad/s^2]",
             f"{ph['pendulum_accel_when_q2_tracks_at_q1_0']:.5g}"],
        ])
        blocks["iwp_candidates"] = _table(
            ["printed scenario", "candidate", "changes from the printed tuning", "k_m", "k_a", "finished", "max abs e [rad]",
             "max e after MPC [rad]", "MPC ticks", "MPC on at t_f", "max abs u [N m]", "q1 range [rad]", "QP fails", "works"],
            [[c["scenario"], c["run"].removeprefix("candidate: "), c["changes"], c["k_m"], c["k_a"], c["finished"] if c["finished"] else f"diverged at {c['diverged_at_s']} s",
              c["max_abs_error"], c["max_abs_error_after_mpc"], c["mpc_ticks"], c["mpc_on_at_end"], c["max_abs_input"],
              c["unactuated_range"], c["qp_failures"], c["works"]] for c in t["candidates"]])
    blocks["figures"] = "\n".join(f"- {f['paper']}: `{f['file']}`" for f in summary["figures"])
    blocks["scenarios"] = scenario_table()
    prov = summary.get("provenance")
    if prov:
        blocks["provenance"] = (f"Generated by `{prov['command']}` at commit `{prov['commit']}` "
                                f"({prov['runs']} runs, {prov['figures']} figures, {prov['elapsed_s']:.0f} s with "
                                f"{prov['jobs']} worker processes).")
    return blocks


def scenario_table() -> str:
    """The scenarios' data as a markdown table (inputs of the reproduction, from :mod:`rti_tube.scenarios`)."""
    body = []
    for n, sc in SCENARIOS.items():
        ref = sc.reference
        sysd = sc.system_def
        design = sysd.build_design(sysd.build_model(**dict(sc.model_options)), **dict(sc.design_options))
        k_v = sc.k_v if sc.k_v is not None else design.param("k_v")
        bound = sc.tube_bound if sc.tube_bound is not None else design.param("tube_bound")
        body.append([f"`{n}`", sc.figure, f"{ref.kind}: t = {list(ref.times)}, y = {list(ref.values)}",
                     list(sc.x0), f"{sc.tf:g} s / {sc.n_intervals} (h = {sc.h:.6g} s)", sc.tolerance,
                     f"({sc.policy_gains('p3')[0]:g}, {sc.k_a:g})", k_v, bound, f"{sc.R:g} / {sc.gamma_obj:g}",
                     sc.horizon + (f" N = {sc.N_receding}" if sc.horizon == "receding" else ""),
                     ", ".join(f"{k} = {v:g}" for k, v in sc.plant_params) or "nominal",
                     f"{sc.ff_ic}, Q/R = {sc.ff_Q / sc.ff_R:g}", f"{sc.p2_Q:g} / {sc.p2_R:g}", sc.fixed_alpha,
                     sc.observer_gamma])
    return _table(["scenario", "paper", "reference (rti_tube's design)", "x0 = (q, dq)", "t_f / intervals", "tol",
                   "(k_m, k_a)", "k_v", "eps or mu", "R / gamma_obj", "P2/P3 horizon", "plant", "P1 initial state",
                   "P2 Q / R", "fixed alpha", "observer gamma"], body)


def update_markdown_blocks(path: str | Path, blocks: dict[str, str]) -> list[str]:
    """Rewrite ``<!-- BEGIN name -->`` ... ``<!-- END name -->`` blocks of a markdown file; returns the names done."""
    p = Path(path)
    text = p.read_text()
    done = []
    for name, body in blocks.items():
        pat = re.compile(rf"(<!-- BEGIN {re.escape(name)} -->\n).*?(\n<!-- END {re.escape(name)} -->)", re.S)
        if pat.search(text):
            text = pat.sub(lambda mm: mm.group(1) + body + mm.group(2), text)
            done.append(name)
    p.write_text(text)
    return done
