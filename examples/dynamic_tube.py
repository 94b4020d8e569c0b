"""The sampled dynamic tube on the paper's two-mass example: what the gain buys, and what it costs.

Prints (docs/decisions.md D1-D4 quote the output):

1. the exact worst-case tightening ``beta_i`` of the output ``i`` periods ahead for constant gains,
   along the paper's direction (extra damping injection, Remark 1) and the fast direction (towards an
   output-regulating LQR gain): the paper's direction cannot narrow the tube far ahead, the fast one can;
2. the binding limit of ``two_mass`` (x2 <= 1.45 m below the 1.5 m plateau) with the MPC on at every tick:
   P2, the static sampled tube and the dynamic tube, their errors and the limit;
3. the gains the dynamic tube chose along one plan near the limit, and the tube they bought.

Run it from the repository root::

    python examples/dynamic_tube.py
"""

from __future__ import annotations

import numpy as np

import rti_tube as rt


def tightening_table() -> None:
    model = rt.systems.two_mass_spring_damper()
    design = rt.systems.two_mass_design(model)
    bounds = rt.TubeBounds(force=(0.107, 0.0))                     # a matched force of 0.107 N on mass 1
    N, nodes = 81, [1, 5, 10, 20, 40, 80]
    print("1. tightening beta_i [mm] of a 0.107 N matched force, constant gain kappa, two-mass at h = 0.25 s")
    print(f"   {'direction':9s} {'kappa':>5s}  " + "  ".join(f"i={i:<3d}" for i in nodes))
    for kind in ("damping", "fast"):
        g = rt.gain_directions(design, 0.25, rt.TubeGain(kind=kind), r=[1.5], bounds=bounds, u_ref=15.0)
        win = rt.tube_window(design, 0.25, N, bounds, K0=g.K0, K1=g.K1, r=[1.5], kappa_max=g.kappa_max)
        for k in (0.0, 0.5, 1.0):
            beta = rt.evaluate_tightening(win, np.full(N, k * g.kappa_max))[0][:, 0]
            print(f"   {kind:9s} {k * g.kappa_max:5.2f}  " + "  ".join(f"{1e3 * beta[i]:5.2f}" for i in nodes))


def binding_limit() -> None:
    sc = rt.studies.get_scenario("two_mass")
    st = rt.studies.build(sc)
    print("2. two_mass, the limit x2 <= 1.45 m, MPC on at every tick (plant b = 9, model 7)")
    runs = {}
    for c in ("p2", "p3_tube", "p3_dynamic"):
        r = rt.run_scenario(sc, c, setup=st, mpc_always=True)
        runs[c] = r
        m = r.metrics
        y = r.y[:, 0]
        print(f"   {c:10s} max |e| {m['max_abs_error']:.4f} m, RMS {m['rms_error']:.4f} m, max x2 {np.nanmax(y):.4f} m, "
              f"samples over the limit {m['output_limit_violations']}")
    r = runs["p3_dynamic"]
    t0, yp, beta, kap = r.tube_plans[40]
    print(f"3. the plan made at t = {t0:g} s: gain kappa and tube half-width beta along it")
    for i in (1, 4, 8, 16, 24, 32, 40, 48, 56, 64):
        if i < yp.shape[0]:
            print(f"   node {i:3d} (t = {t0 + 0.25 * i:5.2f} s): y_plan {yp[i, 0]:.4f} m, beta {1e3 * beta[i, 0]:5.2f} mm, "
                  f"kappa {kap[i]:.2f}, distance to the limit {1e3 * (1.45 - yp[i, 0]):6.2f} mm")


if __name__ == "__main__":
    rt.limit_blas_threads(1)
    tightening_table()
    binding_limit()
