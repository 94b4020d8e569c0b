"""A host stall inside one tick, with the runner's two overrun modes: the misses it costs and the tracking after it.

The loop of ``rti-tube realtime`` (the scenario's real-time settings, two phases, primed controller) at the real
rate; tick ``--at`` busy-waits ``--stall`` ms inside the supervisor's step (what a host stall of the shared
machine does to a tick). For ``overrun="catch_up"`` every later tick runs late until the backlog is worked off;
for ``"skip"`` the ticks whose deadline passed before they could start are not computed.

    python bench/stall_recovery.py [--scenario inertia_wheel_printed] [--stall 6.9] [--at 40] [--repeats 2]

Prints per run: misses, skipped, the ticks missed after the stalled one, and max |y_d - y| against the same
loop without a stall 50x slower than real time. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import rti_tube as rt

Supervisor = rt.Supervisor
default_controller = rt.studies.realtime.default_controller
realtime_settings = rt.studies.realtime.realtime_settings
run_realtime = rt.studies.run_realtime


def _max_err(res: rt.RealtimeResult, sup: Supervisor) -> float:
    y = np.array([sup.model.output(x[: sup.model.n]) for x in res.x])
    e = sup.ff.y_ref[: res.x.shape[0]] - y
    e = e[np.all(np.isfinite(e), axis=1)]
    return float(np.max(np.abs(e)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="inertia_wheel_printed")
    ap.add_argument("--stall", type=float, default=6.9, help="busy-wait inside the stalled tick [ms]")
    ap.add_argument("--at", type=int, default=40, help="the stalled tick")
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    sc = rt.studies.get_scenario(a.scenario)
    printed = sc.name == "inertia_wheel_printed"
    ctrl = default_controller(sc)
    kw = dict(mpc_always=True, k_m=1.0, k_a=0.0) if printed else dict(shadow=True)
    setup = rt.studies.build(sc)
    rti = realtime_settings(sc)
    fired = [False]
    plain = Supervisor.step

    def stalling(self, x, t, **k):  # type: ignore[no-untyped-def]
        # by the tick's time, not by the call count: the unpaced warm-up steps the same supervisor first
        if not fired[0] and abs(t - a.at * sc.h) < 0.5 * sc.h:
            fired[0] = True
            t_end = time.perf_counter() + 1e-3 * a.stall
            while time.perf_counter() < t_end:
                pass
        return plain(self, x, t, **k)

    def run(overrun: str, rate_scale: float, stall: bool) -> tuple[rt.RealtimeResult, Supervisor]:
        fired[0] = False
        Supervisor.step = stalling if stall else plain  # type: ignore[method-assign]
        try:
            st = rt.FixedRateSettings(period=sc.h, rate_scale=rate_scale, prepare_ahead=True, overrun=overrun)  # type: ignore[arg-type]
            return run_realtime(sc, ctrl, settings=st, setup=setup, rti_settings=rti, prime=True, **kw)  # type: ignore[arg-type]
        finally:
            Supervisor.step = plain  # type: ignore[method-assign]

    ref = _max_err(*run("catch_up", 50.0, False))
    print(f"{sc.name} / {ctrl}: a {a.stall:g} ms stall in tick {a.at} (period {1e3 * sc.h:g} ms); "
          f"max |e| 50x slower without a stall {ref:.6g}")
    for r in range(a.repeats):
        for overrun in ("catch_up", "skip"):
            res, sup = run(overrun, 1.0, True)
            lg = res.log
            after = int(np.count_nonzero(lg.missed[a.at + 1: lg.n]))
            e = _max_err(res, sup)
            print(f"  run {r + 1} {overrun:8s}: misses {res.summary.misses:3d} / {lg.n}, skipped {res.summary.skipped:2d}, "
                  f"missed after the stalled tick {after:3d}; max |e| {e:.6g} ({100 * (e / ref - 1):+.1f} %); "
                  f"compute p50 {1e3 * res.summary.compute_p50:.3f} ms", flush=True)


if __name__ == "__main__":
    main()
