"""The real-time preset's design choices on a virtual clock: deterministic tables, no timing.

Each closed loop runs ``run_realtime`` in simulated time (:class:`rti_tube.VirtualClock`) with the
preset's time budget at its floor of iterations (``tick = 1e-9``), so every number printed here is
the same on any machine (bench/README.md, "Latest results (issue 13, second session)"):

* ``rows``: the old preset (merged terminal rows, ``refresh_tol = 0.02``) against the new one
  (stable terminal rows on a shrinking horizon, ``0.2``; decision T6) on eight closed loops:
  max |e| and KKT factorizations per tick;
* ``refresh``: the drift tolerance on the printed inertia wheel's literal P3 with the stable rows, in
  the entry measure (T6) and along the step without and with the entry cap (T7);
* ``drift``: the T6 preset (entry drift 0.2) against the preset (drift along the step at 1.0 with an
  entry cap of 1.0, decision T7) on the eight closed loops;
* ``presolve``: a presolve of 2 iterations and a feedback of 1 (or 2), at the gate's prediction of
  the next sample and at the shifted plan's node, against the preset (inertia wheel, 120 nodes);
* ``predictor``: the preset with the feedback solve (``predictor=False``, T7) against the preset with
  the tangential predictor (decision T8) on the eight closed loops: max |e|, factorizations per
  tick, failed ticks, and the predictor's ticks, stale-gain ticks and gain computations.

The sections before ``predictor`` run the preset without the predictor (``predictor=False``): the
settings their decisions were measured with.

    python bench/preset_lab.py [rows] [refresh] [drift] [presolve] [predictor]
"""

from __future__ import annotations

import dataclasses
import math
import sys
from typing import Any

import numpy as np

import rti_tube as rt

#: (scenario, controller, run_realtime keywords, receding nodes or None)
ROW_CASES: list[tuple[str, str, dict[str, Any], int | None]] = [
    ("inertia_wheel_printed", "p3", dict(mpc_always=True, k_m=1.0, k_a=0.0), None),
    ("inertia_wheel", "p3_tube", {}, None),
    ("inertia_wheel", "p3_tube", {}, 120),
    ("inertia_wheel", "p3_tube", dict(mpc_always=True), 40),
    ("two_mass", "p2", dict(mpc_always=True), None),
    ("two_mass", "p3", dict(mpc_always=True), None),
    ("two_mass", "p3_tube", dict(mpc_always=True), None),
    ("two_mass", "p3", {}, None),
]


def floor(st: rt.RTISettings) -> rt.RTISettings:
    """``st`` with a tick budget of 1 ns: every solve runs the floor of iterations, on any machine."""
    assert st.budget is not None
    return dataclasses.replace(st, budget=dataclasses.replace(st.budget, tick=1e-9))


def scenario(name: str, N: int | None) -> Any:
    sc = rt.studies.get_scenario(name)
    return dataclasses.replace(sc, N_receding=N) if N else sc


def run(sc: Any, setup: Any, controller: str, st: rt.RTISettings, **kw: Any) -> tuple[float, float, int]:
    """Max |e| of the supervisor's log, KKT factorizations per tick, failed ticks."""
    vc = rt.VirtualClock(step=1e-6)
    _, sup = rt.studies.run_realtime(sc, controller, settings=rt.FixedRateSettings(period=sc.h, prepare_ahead=True),
                                     setup=setup, rti_settings=st, clock=vc, sleep=vc.sleep, **kw)
    lg, cl = sup.log, sup.ctrl.log
    failed = int(np.sum(cl.status[: cl.n] == int(rt.RTIStatus.FAILED)))
    return float(np.max(lg.e[: lg.n])), float(np.mean(cl.factorizations[1: cl.n])), failed


def drift_measure(st: rt.RTISettings, tol: float, measure: str, entry_cap: float = 1.0) -> rt.RTISettings:
    """``st`` with the frozen Jacobian refreshed at ``tol`` in the drift ``measure`` ("entry" or "step"; the
    step measure with its ``entry_cap``)."""
    return dataclasses.replace(st, iteration=dataclasses.replace(
        st.iteration, frozen_jacobian=rt.FrozenJacobian(refresh_tol=tol, measure=measure,  # type: ignore[arg-type]
                                                        entry_cap=entry_cap)))


def _case(sc: Any, ctrl: str, kw: dict[str, Any]) -> str:
    return (f"{sc.name}/{ctrl}/{sc.horizon}{f' N={sc.N_receding}' if sc.horizon == 'receding' else ''}"
            f"/MPC always {kw.get('mpc_always', False)}")


def rows() -> None:
    """T6: merged terminal rows at an entry drift of 0.02 against the stable rows at 0.2 (the T6 preset)."""
    print("old preset (merged terminal rows, refresh_tol 0.02) | T6 preset (stable rows on a shrinking horizon, 0.2)")
    for name, ctrl, kw, N in ROW_CASES:
        sc = scenario(name, N)
        setup = rt.studies.build(sc)
        t6 = drift_measure(rt.RTISettings.realtime(sc.h, predictor=False), 0.2, "entry")
        old = dataclasses.replace(drift_measure(t6, 0.02, "entry"), rows=rt.RowSettings(equilibrate=10, merge_terminal=True))
        out = [run(sc, setup, ctrl, floor(st), **kw) for st in (old, t6)]
        print(f"{_case(sc, ctrl, kw)}: " + " | ".join(f"max|e| {e:.6g}, factorizations/tick {f:.2f}, failed {n}"
                                                   for e, f, n in out))


def refresh() -> None:
    """The drift tolerance on the printed literal P3: the entry measure (T6), the step measure without and
    with the entry cap of 1.0 (T7, the preset)."""
    sc = scenario("inertia_wheel_printed", None)
    setup = rt.studies.build(sc)
    base = rt.RTISettings.realtime(sc.h, predictor=False)
    for measure, cap, tols in (("entry", 1.0, (0.2, 0.5, 1.0, 2.0, 5.0)), ("step", math.inf, (0.2, 0.5, 1.0, 2.0, 3.0)),
                               ("step", 1.0, (0.5, 1.0, 2.0))):
        for tol in tols:
            e, f, n = run(sc, setup, "p3", floor(drift_measure(base, tol, measure, cap)), mpc_always=True, k_m=1.0,
                          k_a=0.0)
            what = measure if measure == "entry" else f"step, entry cap {cap:g}"
            print(f"measure {what}, refresh_tol {tol:g}: max|e| {e:.6g}, factorizations/tick {f:.3f}, failed {n}")


def drift() -> None:
    """T7: the T6 preset (entry drift 0.2) against the preset (drift along the step at 1.0, entry cap 1.0)."""
    print("T6 preset (entry drift, 0.2) | preset (drift along the step 1.0, entry cap 1.0)")
    for name, ctrl, kw, N in ROW_CASES:
        sc = scenario(name, N)
        setup = rt.studies.build(sc)
        base = rt.RTISettings.realtime(sc.h, predictor=False)
        out = [run(sc, setup, ctrl, floor(st), **kw) for st in (drift_measure(base, 0.2, "entry"), base)]
        print(f"{_case(sc, ctrl, kw)}: " + " | ".join(f"max|e| {e:.6g}, factorizations/tick {f:.3f}, failed {n}"
                                                   for e, f, n in out))


def presolve() -> None:
    for kw in ({}, dict(mpc_always=True)):
        sc = scenario("inertia_wheel", 120)
        setup = rt.studies.build(sc)
        base = drift_measure(rt.RTISettings.realtime(sc.h, predictor=False), 0.2, "entry")   # the T6 preset it was measured with
        print(f"inertia_wheel/p3_tube/N=120/MPC always {kw.get('mpc_always', False)}: preset max|e| "
              f"{run(sc, setup, 'p3_tube', floor(base), **kw)[0]:.6g}")
        for pi, fi in ((2, 1), (2, 2)):
            st = dataclasses.replace(base, presolve=rt.PresolveSettings(max_iter=pi),
                                     budget=dataclasses.replace(base.budget, min_iter=fi))
            at_gate = run(sc, setup, "p3_tube", floor(st), **kw)[0]
            at_plan = _without_gate_prediction(lambda: run(sc, setup, "p3_tube", floor(st), **kw)[0])
            print(f"   presolve {pi} + feedback {fi}: at the gate's prediction {at_gate:.6g}, at the plan's node {at_plan:.6g}")


def predictor() -> None:
    """T8: the feedback solve against the tangential predictor, in the preset otherwise unchanged."""
    print("preset, feedback solve (predictor=False) | preset, tangential predictor")
    for name, ctrl, kw, N in ROW_CASES:
        sc = scenario(name, N)
        setup = rt.studies.build(sc)
        out = []
        for pred in (False, True):
            vc = rt.VirtualClock(step=1e-6)
            st = floor(rt.RTISettings.realtime(sc.h, predictor=pred))
            _, sup = rt.studies.run_realtime(sc, ctrl, settings=rt.FixedRateSettings(period=sc.h, prepare_ahead=True),
                                             setup=setup, rti_settings=st, clock=vc, sleep=vc.sleep, **kw)
            lg, c = sup.log, sup.ctrl
            cl = c.log
            failed = int(np.sum(cl.status[: cl.n] == int(rt.RTIStatus.FAILED)))
            txt = (f"max|e| {float(np.max(lg.e[: lg.n])):.6g}, factorizations/tick "
                   f"{float(np.mean(cl.factorizations[1: cl.n])):.3f}, failed {failed}")
            if pred:
                gains = c.predictor.computations if c.predictor is not None else 0
                txt += f", predictor ticks {c.predictor_ticks}, stale {c.predictor_stale}, gains {gains}"
            out.append(txt)
        print(f"{_case(sc, ctrl, kw)}: " + " | ".join(out), flush=True)


def _without_gate_prediction(f: Any) -> Any:
    """``f()`` with the supervisor passing no prediction to ``prepare`` (the presolve then starts at the plan's node)."""
    gate_cls = rt.MeasurementGate
    saved = gate_cls.prediction
    gate_cls.prediction = property(lambda self: None)  # type: ignore[assignment, method-assign]
    try:
        return f()
    finally:
        gate_cls.prediction = saved  # type: ignore[method-assign]


if __name__ == "__main__":
    what = sys.argv[1:] or ["rows", "refresh", "drift", "presolve", "predictor"]
    for w in what:
        {"rows": rows, "refresh": refresh, "drift": drift, "presolve": presolve, "predictor": predictor}[w]()
