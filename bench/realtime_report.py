"""The inertia-wheel pendulum in the fixed-rate loop at its real rate: deadline misses and where a tick's time goes.

Runs ``rti_tube.studies.realtime.run_realtime`` on ``inertia_wheel_printed`` (N = 120 intervals, 121 nodes,
shrinking horizon, P3) with the MPC on at every tick and the policy ``k_m = 1, k_a = 0`` (the printed
``20, -4`` diverges under a ZOH, erratum E18), ``repeats`` times per configuration, and prints for each
run the summary and, pooled over the runs, the split of the ticks after the first (tick 0 is the
activation: ``RTIController.reset`` and a cold QP):

* ``prepare`` / ``feedback`` from the RTI log, and inside them OSQP's own ``solve_time`` and
  ``update_time`` (as OSQP reports them at the solve) and the iteration count;
* ``other``: the tick's compute time outside ``prepare + feedback`` (Algorithm 1's own work: observer,
  tube width, ``u_ida``, copies).

Configurations: the sampling period ``h = 0.15 / 120 = 1.25 ms`` at ``rate_scale`` 1 (hold fallback,
ancillary fallback, Algorithm 1's switching instead of the MPC at every tick); the same 50x slower than
real time, where nothing misses, so the ticks are those of the nominal closed loop (at real rate the
misses change the loop and with it the QPs); the issue-5 preset ``RTISettings.realtime(h)`` (with and
without ``run_realtime(prime=True)``: the activation tick done before the loop); a 1.3 ms deadline on the same grid
(``rate_scale = 1.3 / 1.25 = 1.04``); the literal ``h = 1.3 ms`` grid (``tf = 0.156 s``, 120
intervals); and the inexact-Jacobian RTI (frozen constraint matrix), at real rate and 50x slower. Wall-clock numbers on a shared
2-core machine: run several times.

    python bench/realtime_report.py [--repeats 3] [--only NAME]
"""

from __future__ import annotations

import argparse
import os

import numpy as np

import rti_tube as rt
RTISettings = rt.RTISettings
build = rt.studies.build
FixedRateSettings = rt.FixedRateSettings
run_realtime = rt.studies.run_realtime
get_scenario = rt.studies.get_scenario


def _ms(a: np.ndarray) -> str:
    a = a[np.isfinite(a)]
    if not a.size:
        return "n/a"
    return f"p50 {1e3 * np.median(a):7.3f}  p99 {1e3 * np.percentile(a, 99):7.3f}  max {1e3 * np.max(a):7.3f}"


def run(label: str, sc_over: dict, *, rate_scale: float = 1.0, rti: RTISettings | None = None, repeats: int = 3,
        policy: str = "hold", mpc_always: bool = True, prime: bool = False) -> None:
    sc = get_scenario("inertia_wheel_printed")
    sc = sc.with_(**sc_over) if sc_over else sc
    setup = build(sc)
    pooled: dict[str, list[np.ndarray]] = {k: [] for k in ("compute", "prepare", "feedback", "solve", "update",
                                                            "other", "iter", "missed", "start_late")}
    rti_txt = "default" if rti is None else repr(rti)
    rti_txt += ", primed" if prime else ""
    print(f"\n=== {label}: h = {1e3 * sc.h:.4g} ms, deadline {1e3 * sc.h * rate_scale:.4g} ms, "
          f"{sc.n_intervals} intervals, policy {policy}, RTI {rti_txt}, "
          f"{'MPC every tick' if mpc_always else 'Algorithm 1'}")
    for r in range(repeats):
        st = FixedRateSettings(period=sc.h, rate_scale=rate_scale, miss_policy=policy)  # type: ignore[arg-type]
        res, sup = run_realtime(sc, "p3", settings=st, mpc_always=mpc_always, k_m=1.0, k_a=0.0, setup=setup,
                                rti_settings=rti, prime=prime)
        e = setup.reference.values[: res.x.shape[0], 0] - res.x[:, 1]
        print(f"--- run {r + 1}/{repeats}: load average {os.getloadavg()[0]:.2f}")
        print(res.summary)
        lg, n = res.log, res.log.n
        rl = sup.ctrl.log  # type: ignore[union-attr]
        k = np.arange(1, n)[lg.qp_iter[1:n] >= 0]     # MPC ticks after the activation tick 0
        nr = int(np.count_nonzero(lg.qp_iter[:n] >= 0))
        rec = np.arange(rl.n - nr, rl.n)[np.cumsum(lg.qp_iter[:n] >= 0)[k] - 1]  # their rows in the RTI log
        pooled["compute"].append(lg.compute[k])
        pooled["prepare"].append(lg.t_prepare[k])
        pooled["feedback"].append(lg.t_feedback[k])
        pooled["solve"].append(rl.osqp_solve[rec])
        pooled["update"].append(rl.osqp_update[rec])
        pooled["other"].append(lg.compute[k] - lg.t_prepare[k] - lg.t_feedback[k])
        pooled["iter"].append(lg.qp_iter[k].astype(float))
        pooled["missed"].append(lg.missed[k].astype(float))
        pooled["start_late"].append(lg.start_lateness[k])
        print(f"    tracking max |y_d - q2| = {float(np.nanmax(np.abs(e))):.6f} rad")
        print(f"    tick 0 (activation): compute {1e3 * lg.compute[0]:.3f} ms, feedback "
              f"{1e3 * lg.t_feedback[0]:.3f} ms, {lg.qp_iter[0]} iterations, missed {bool(lg.missed[0])}")
    P = {k: np.concatenate(v) for k, v in pooled.items()}
    print(f"--- pooled over {repeats} runs, MPC ticks after tick 0 ({P['compute'].size} ticks):")
    print(f"    misses {int(P['missed'].sum())} / {P['missed'].size}")
    for name in ("compute", "prepare", "feedback", "solve", "update", "other", "start_late"):
        print(f"    {name:10s} [ms] {_ms(P[name])}")
    it = P["iter"]
    print(f"    OSQP iterations p50 {np.median(it):.0f}  p99 {np.percentile(it, 99):.0f}  max {it.max():.0f}; "
          f"solve per iteration p50 {1e6 * np.median(P['solve'] / np.maximum(it, 1)):.1f} us")
    comp = P["compute"]
    share = {name: float(np.sum(P[name]) / np.sum(comp)) for name in ("prepare", "feedback", "solve", "update", "other")}
    print("    share of the compute time: " + ", ".join(f"{k} {100 * v:.0f} %" for k, v in share.items()))


CONFIGS = {
    "h1.25": dict(label="IWP, h = 1.25 ms (0.15 s / 120), real rate", sc_over={}),
    "ancillary": dict(label="IWP, h = 1.25 ms, real rate, ancillary fallback", sc_over={}, policy="ancillary"),
    "algorithm1": dict(label="IWP, h = 1.25 ms, real rate, Algorithm 1 switching", sc_over={}, mpc_always=False),
    "nominal": dict(label="IWP, h = 1.25 ms, 50x slower than real time (no misses: the nominal loop's ticks)",
                    sc_over={}, rate_scale=50.0),
    "deadline1.3": dict(label="IWP, h = 1.25 ms grid, 1.3 ms deadline (rate_scale 1.04)", sc_over={},
                        rate_scale=1.3 / 1.25),
    "h1.3": dict(label="IWP, literal h = 1.3 ms grid (tf = 0.156 s), real rate", sc_over={"tf": 0.156}),
    "frozen": dict(label="IWP, h = 1.25 ms, inexact-Jacobian RTI (frozen matrix, refresh_tol 1.0)", sc_over={},
                   rti=rt.RTISettings(iteration=rt.IterationSettings(frozen_jacobian=rt.FrozenJacobian(refresh_tol=1.0)))),
    "cap10": dict(label="IWP, h = 1.25 ms, real rate, feedback iteration cap 10", sc_over={},
                  rti=rt.RTISettings(iteration=rt.IterationSettings(feedback_max_iter=10))),
    "frozen_cap10": dict(label="IWP, h = 1.25 ms, real rate, inexact-Jacobian RTI with feedback iteration cap 10",
                         sc_over={}, rti=rt.RTISettings(iteration=rt.IterationSettings(frozen_jacobian=rt.FrozenJacobian(refresh_tol=1.0), feedback_max_iter=10))),
    "realtime": dict(label="IWP, h = 1.25 ms, real rate, RTISettings.realtime(h) (one-time equilibration, fixed rho, "
                          "alpha 1, time-budgeted QP, >= 5 iterations)", sc_over={}, rti=RTISettings.realtime(0.15 / 120)),
    "realtime_primed": dict(label="IWP, h = 1.25 ms, real rate, RTISettings.realtime(h), controller primed before the "
                                 "loop", sc_over={}, rti=RTISettings.realtime(0.15 / 120), prime=True),
    "realtime_nominal": dict(label="IWP, h = 1.25 ms, RTISettings.realtime(h), 50x slower than real time", sc_over={},
                             rti=RTISettings.realtime(0.15 / 120), rate_scale=50.0),
    "primed": dict(label="IWP, h = 1.25 ms, real rate, default RTI, controller primed before the loop", sc_over={},
                   prime=True),
    "frozen_nominal": dict(label="IWP, h = 1.25 ms, inexact-Jacobian RTI, 50x slower than real time", sc_over={},
                           rti=rt.RTISettings(iteration=rt.IterationSettings(frozen_jacobian=rt.FrozenJacobian(refresh_tol=1.0))), rate_scale=50.0),
}

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", choices=tuple(CONFIGS), default=None)
    args = ap.parse_args()
    for name, cfg in CONFIGS.items():
        if args.only is None or args.only == name:
            run(repeats=args.repeats, **cfg)  # type: ignore[arg-type]
