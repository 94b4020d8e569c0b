"""How close is the feedback to the exact QP solution at the measured state? (decision T8)

Along a closed loop on a virtual clock (the preset with the capped feedback solve, ``predictor=False``,
floor of iterations), at every tick with a gate prediction ``x_p``: the QP the feedback solves (the
held matrices, the gradient-corrected ``q``) is solved exactly (OSQP at ``--eps``, polished) at
``x_p`` and at the measured ``x``. Printed, against the exact first input at ``x``:

* the correction itself, ``|u(x) - u(x_p)|``;
* the capped feedback solve's input (what the preset without the predictor applies);
* the tangential predictor from the exact solution at ``x_p``, with the gain of its active set;
* the same with the equality rows alone.

    python bench/predictor_accuracy.py [--scenario inertia_wheel] [--nodes 40] [--ticks 60] [--eps 1e-11]

Slow by design (two exact solves and a factorization per tick; about 3 minutes with the defaults).
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sps

import rti_tube as rt

QPIteration = rt.control.qp_iteration.QPIteration
bounds_delta = rt.qp.kernels.bounds_delta


def exact(P: Any, q: Any, A: Any, l: Any, u: Any, eps: float) -> tuple[np.ndarray, np.ndarray]:
    s = osqp.OSQP()
    s.setup(P=P, q=q, A=A, l=l, u=u, eps_abs=eps, eps_rel=eps, max_iter=400000, polishing=True, verbose=False,
            scaling=10, adaptive_rho=True)
    r = s.solve(raise_error=False)
    return np.array(r.x), np.array(r.y)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="inertia_wheel")
    ap.add_argument("--nodes", type=int, default=40, help="receding nodes (0: the scenario's own horizon)")
    ap.add_argument("--ticks", type=int, default=60)
    ap.add_argument("--eps", type=float, default=1e-11)
    a = ap.parse_args()
    sc = rt.studies.get_scenario(a.scenario)
    if a.nodes:
        sc = dataclasses.replace(sc, N_receding=a.nodes)
    ctrl_name = rt.studies.realtime.default_controller(sc)
    setup = rt.studies.build(sc)
    held: dict[str, Any] = {}
    rows: list[dict[str, Any]] = []
    prep, feedback, lin = rt.RTIController.prepare, rt.RTIController.feedback, QPIteration.linearize

    def prepare_spy(self: Any, t: float, **kw: Any) -> None:
        held["x_pred"] = None if kw.get("x_pred") is None else np.array(kw["x_pred"])
        prep(self, t, **kw)

    def linearize_spy(self: Any, xbar: Any, **kw: Any) -> bool:
        pushed = lin(self, xbar, **kw)
        held["A"], held["P"] = self.asm.A_ref.copy(), self.P_held.copy()
        held["frozen"] = kw.get("y_bar") is not None
        return pushed

    def feedback_spy(self: Any, x: Any, t: float, **kw: Any) -> Any:
        asm, tr = self.engine.asm, self.tr
        xp = held.get("x_pred")
        rec = None
        if xp is not None and "A" in held:
            P = sps.csc_matrix((held["P"], asm.P.indices, asm.P.indptr), shape=asm.P.shape)
            A = sps.csc_matrix((held["A"], asm.A.indices, asm.A.indptr), shape=asm.A.shape)
            q = (asm.q_corrected if held["frozen"] else asm.q).copy()

            def bounds(state: Any) -> tuple[np.ndarray, np.ndarray]:
                tr.set_state(state)
                lo, hi = np.empty_like(asm.l), np.empty_like(asm.u)
                bounds_delta(tr.nlp.lo, tr.nlp.hi, asm.g, asm.E, 1e30, lo, hi)
                return np.where(lo < -1e19, -np.inf, lo), np.where(hi > 1e19, np.inf, hi)

            lp, up = bounds(xp)
            lm, um = bounds(np.asarray(x, dtype=np.float64))
            zp, yp = exact(P, q, A, lp, up, a.eps)
            zm, _ = exact(P, q, A, lm, um, a.eps)
            xr = np.flatnonzero((lp != lm) | (up != um))
            iu, D = self._u_idx, asm.D
            rec = {"exact": D[iu] * zm[iu], "at_pred": D[iu] * zp[iu]}   # steps of the input from the plan
            for label, y in (("predictor", yp), ("predictor_eq", np.zeros_like(yp))):
                tp = rt.TangentialPredictor(P, A, iu, xr, D[iu], asm.E[xr])
                tp.observe(lp, up, y, 1e20, 0)
                ok = tp.compute(P.data, A.data, tp.observed, 0)
                rec[label] = D[iu] * zp[iu] + (tp.G @ ((lm[xr] - lp[xr]) / asm.E[xr]) if ok else np.nan)
        u = feedback(self, x, t, **kw)
        if rec is not None:
            rec["rti"] = self.engine.dx[self._u_idx].copy()   # the feedback's step in the input (as D z above)
            rows.append(rec)
        return u

    rt.RTIController.prepare, rt.RTIController.feedback = prepare_spy, feedback_spy  # type: ignore[method-assign]
    QPIteration.linearize = linearize_spy  # type: ignore[method-assign]
    try:
        st = rt.RTISettings.realtime(sc.h, predictor=False)
        st = dataclasses.replace(st, budget=dataclasses.replace(st.budget, tick=1e-9))  # type: ignore[arg-type]
        vc = rt.VirtualClock(step=1e-6)
        rt.studies.run_realtime(sc, ctrl_name, settings=rt.FixedRateSettings(period=sc.h, prepare_ahead=True),
                                setup=setup, rti_settings=st, clock=vc, sleep=vc.sleep, prime=True, mpc_always=True,
                                ticks=a.ticks, warmup_ticks=0)
    finally:
        rt.RTIController.prepare, rt.RTIController.feedback = prep, feedback  # type: ignore[method-assign]
        QPIteration.linearize = lin  # type: ignore[method-assign]
    ex = np.array([r["exact"][0] for r in rows])
    print(f"{sc.name} / {ctrl_name}, {a.nodes or 'own'} nodes, MPC at every tick, {len(rows)} ticks; "
          f"max |u| {np.max(np.abs(ex)):.4g}")
    corr = np.abs(ex - np.array([r["at_pred"][0] for r in rows]))
    print(f"  the correction |u(x) - u(x_p)|: median {np.median(corr):.3g}, max {corr.max():.3g}")
    for key, label in (("rti", "capped feedback solve (predictor=False)"), ("predictor", "tangential predictor"),
                       ("predictor_eq", "predictor, equality rows only")):
        err = np.abs(np.array([r[key][0] for r in rows]) - ex)
        print(f"  {label:40s} |u - u_exact(x)|: median {np.median(err):.3g}, p90 {np.percentile(err, 90):.3g}, "
              f"max {np.max(err):.3g}")


if __name__ == "__main__":
    main()
