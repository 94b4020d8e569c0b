"""Is the tube invariant in closed loop?  Per tick, the true state against the tube the plan promised.

    python examples/tube_invariance.py SCENARIO CONTROLLER [KEY=VALUE ...]
    python examples/tube_invariance.py two_mass p3
    python examples/tube_invariance.py two_mass p3_coupled k_m=2.0
    python examples/tube_invariance.py two_mass p3_tube
    python examples/tube_invariance.py inertia_wheel p3_tube

Runs the scenario with the MPC on at every tick (the scenario's plant and gains, ``KEY=VALUE``
overriding scenario fields, values parsed as Python literals) and counts the ticks ``k`` at which
the true state at ``t_{k+1}`` lies in the tube the plan promised for that instant (docs/campaign.md,
"Is the tube invariant in closed loop?"):

* the continuous tube (``p3``, ``p3_fixed_alpha``, ``p3_coupled``): ``H_d(x_true(t_{k+1}); r_{k+1}) <= c_1``;
* the sampled tube (``p3_tube``, docs/decisions.md F3), three promises of the plan's node 1:
  the output ``|y(x_true) - y(x_plan,1)| <= beta_1`` (what the limits are tightened by), the tube
  about the plan ``sqrt(W(x_true - x_plan,1)) <= width_1``, and the tube about the target
  ``W(x_true - x*_1) <= r_1^2``; each with the tolerance ``TOL`` (below) for the QP's accuracy
  and the transcription's integration error.

With output limits (``y_limits=(lo,hi)``) it also counts the planned nodes whose tube output range
is wider than the band.
"""

from __future__ import annotations

import ast
import sys

import numpy as np

import rti_tube as rt

#: Tolerance of the sampled tube's checks: relative to the promise, plus an absolute part in the
#: units of the output (``beta``) or of ``sqrt(W)`` (the plan's one-step prediction error on the
#: model itself, integration and QP accuracy, is below 1e-6 on both examples: see the report).
TOL_REL, TOL_ABS = 1e-6, 1e-6


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        raise SystemExit(__doc__)
    name, kind = argv[0], argv[1]
    over = {k: ast.literal_eval(v) for k, v in (a.split("=", 1) for a in argv[2:])}
    sc = rt.studies.get_scenario(name).with_(**over)
    st = rt.studies.build(sc)
    loop = rt.studies.wire(st, kind, mpc_always=True)
    sup, plant, ctrl = loop.supervisor, loop.plant, loop.supervisor.ctrl
    if ctrl is None or ctrl.tr.kind != "P3":
        raise SystemExit("the controller must be a P3 variant (p3, p3_fixed_alpha, p3_coupled, p3_tube).")
    tr, d = ctrl.tr, st.design
    x = plant.reset(np.asarray(sc.x0, dtype=np.float64))
    sup.reset(x)
    sampled = tr.sampled is not None
    kappa = float(d.output_error_gain()[0])
    ticks = nodes = too_wide = 0
    inside = np.zeros(3, dtype=int)
    ratio: list[list[float]] = [[], [], []]
    for k in range(sc.n_intervals):
        t = k * sc.h
        if not ctrl.can_run(t):
            break
        u = sup.step(x, t)
        plan = ctrl.plan
        if sampled:
            assert tr.sampled is not None
            dtil = sup.log.dtil[sup.log.n - 1].copy()
            x1 = np.concatenate([tr.node_values(plan, "q")[1], tr.node_values(plan, "dq")[1]])
            y1 = st.model.output(x1[: st.model.n])
            r1 = float(tr.planned_widths(plan, dtil)[1])
            xs1 = tr.target_state(1, dtil)
            beta, width = tr.tube_promise(plan)
            beta1, w1 = float(beta[1, 0]), float(width[1])
            if sc.y_limits is not None:
                half = 0.5 * (sc.y_limits[1] - sc.y_limits[0])
                nodes += tr.terminal_node
                too_wide += int(np.sum(tr.sampled.beta[1: tr.terminal_node + 1, 0] > half))
        else:
            c_plan = tr.node_values(plan, "c")[: tr.terminal_node + 1, 0]
            if sc.y_limits is not None:
                half = 0.5 * (sc.y_limits[1] - sc.y_limits[0])
                nodes += c_plan.size - 1
                too_wide += int(np.sum(np.sqrt(2 * kappa * np.maximum(c_plan[1:], 0.0)) > half))
        x = plant.step(u, sc.h)
        ticks += 1
        if sampled:
            tube = tr.sampled.tube
            checks = ((float(abs(st.model.output(x[: st.model.n])[0] - y1[0])), beta1),
                      (tube.width(x, x1), w1), (tube.width(x, xs1), r1))
            for j, (val, bound) in enumerate(checks):
                inside[j] += val <= bound * (1 + TOL_REL) + TOL_ABS
                ratio[j].append(val / max(bound, 1e-12))
        else:
            H = float(d.H_d(x, r=st.reference.values[k + 1]))
            inside[0] += H <= c_plan[1] * (1 + 1e-6) + 1e-12
            ratio[0].append(H / max(float(c_plan[1]), 1e-12))
    pct = lambda j: f"{inside[j]} ({100 * inside[j] / max(ticks, 1):.0f} %)"  # noqa: E731
    if sampled:
        print(f"{name} / {kind} {over or ''}: {ticks} MPC ticks; true state at the next tick inside the planned tube: "
              f"output |y - y_plan,1| <= beta_1 in {pct(0)}, about the plan sqrt(W) <= width_1 in {pct(1)}, about the "
              f"target W <= r_1^2 in {pct(2)}; ratio to the promise median / max: "
              + ", ".join(f"{np.median(r):.3g} / {np.max(r):.3g}" for r in ratio))
    else:
        print(f"{name} / {kind} {over or ''}: {ticks} MPC ticks; true state inside the planned tube at the next "
              f"tick in {pct(0)}; H_d / c_1 median {np.median(ratio[0]):.3g}, max {np.max(ratio[0]):.3g}")
    if nodes:
        print(f"  planned nodes whose tube output range is wider than the limits: {too_wide} of {nodes} "
              f"({100 * too_wide / nodes:.1f} %)")


if __name__ == "__main__":
    main(sys.argv[1:])
