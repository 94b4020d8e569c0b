"""The paced loop's ticks against the same ticks replayed back to back (no sleep, no plant in between).

One paced run of a scenario (``rt.studies.run_realtime``, the real-time preset, two phases, primed:
what ``rti-tube realtime`` runs) records the states the supervisor used. A second supervisor, wired
and warmed up the same way, is then fed those states tick by tick with nothing in between: no
sleep until the next release, no simulated plant. Each tick is ``Supervisor.step`` plus
``Supervisor.prepare_next``, the paced loop's compute. Both loops take the same path (the same
refreshes of the frozen Jacobian, the same tracking), so the two distributions differ only by what
the paced loop does between ticks. Printed per repeat: compute p50 / p99, the ticks that refactorized
and their median, max |y_d - y| of the paced loop and how far the replay's MPC inputs are from it.

    python bench/tight_replay.py inertia_wheel_printed [--N 0] [--repeats 2]

The scenario's own MPC policy is used (``--mpc-always --k-m 1 --k-a 0`` for the printed literal P3, as
``rti-tube realtime`` is run for issue 13; Algorithm 1 with shadow ticks otherwise).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import time

import numpy as np

import rti_tube as rt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--N", type=int, default=0, help="receding horizon N_receding (0: the scenario's)")
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    sc = rt.studies.get_scenario(a.scenario)
    if a.N:
        sc = dataclasses.replace(sc, N_receding=a.N)
    printed = a.scenario == "inertia_wheel_printed"
    kw = dict(mpc_always=True, k_m=1.0, k_a=0.0) if printed else dict(shadow=True)
    ctrl = "p3" if printed else rt.studies.realtime.default_controller(sc)
    setup = rt.studies.build(sc)
    fr = rt.FixedRateSettings(period=sc.h, prepare_ahead=True, overrun="skip")
    rti = rt.studies.realtime.realtime_settings(sc)
    for _ in range(a.repeats):
        res, sup = rt.studies.run_realtime(sc, ctrl, settings=fr, setup=setup, rti_settings=rti, prime=True, **kw)
        lg, n = sup.log, sup.log.n
        xs, ks = lg.x[:n].copy(), lg.k[:n].copy()
        c = res.log.compute[:n] * 1e3
        f = res.log.factorizations[:n] > 0
        print(f"paced: compute p50 {np.nanmedian(c):.3f} p99 {np.nanpercentile(c, 99):.3f} ms; {int(f.sum())} ticks "
              f"refactorized, median {np.nanmedian(c[f]) if f.any() else float('nan'):.3f} ms; "
              f"max |e| {np.nanmax(np.abs(lg.e[:n])):.7g}; misses {res.summary.misses}")
        # the same samples back to back, on a supervisor wired and warmed up as run_realtime does (a fresh one:
        # the paced run's own, reset and primed again, keeps state that moves its inputs by ~1e-6)
        loop = rt.studies.wire(setup, ctrl, rti_settings=rti, capacity=n + 30, **kw)
        s2, plant = loop.supervisor, loop.plant
        x0 = np.asarray(sc.x0, dtype=float)
        paced = s2.settings
        s2.reconfigure(dataclasses.replace(paced, mpc_always=True))
        x = plant.reset(x0)
        s2.reset(x)
        for k in range(20):
            u = s2.step(x, k * sc.h)
            s2.prepare_next()
            x = plant.step(u, sc.h)
        s2.reconfigure(dataclasses.replace(paced, max_time_skip=max(paced.max_time_skip, n)))
        s2.reset(x0)
        gc.collect()
        gc.disable()
        try:
            s2.prime(x0, 0.0)
            be = s2.ctrl.engine.backend
            T, F = np.zeros(n), np.zeros(n, dtype=bool)
            for i in range(n):
                f0 = be.factorizations
                t0 = time.perf_counter()
                s2.step(xs[i], float(ks[i]) * sc.h)
                s2.prepare_next()
                T[i] = time.perf_counter() - t0
                F[i] = be.factorizations > f0
        finally:
            gc.enable()
        T *= 1e3
        print(f"tight: compute p50 {np.median(T):.3f} p99 {np.percentile(T, 99):.3f} ms; {int(F.sum())} ticks "
              f"refactorized, median {np.median(T[F]) if F.any() else float('nan'):.3f} ms; "
              f"max |u_mpc - paced u_mpc| {np.nanmax(np.abs(s2.log.u_mpc[:n] - lg.u_mpc[:n])):.3g} (0: the same path)")


if __name__ == "__main__":
    main()
