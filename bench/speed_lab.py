"""Issue 5 lab: RTI settings on the inertia-wheel P3 (N = 120, h = 1.25 ms), tracking and cost per tick.

For each named configuration, two kinds of runs of ``run_realtime`` on ``inertia_wheel_printed``
(``k_m = 1, k_a = 0``, MPC at every tick):

* ``virtual``: a virtual clock that only advances when the runner sleeps, so no tick ever misses:
  the nominal closed loop of the settings. Reports the tracking error ``max |y_d - q2|``, its
  ratio to the reference configuration's and the largest deviation of ``q2`` from the reference
  trajectory, plus per-tick iterations, rho updates, matrix pushes and the controller's own
  ``prepare`` / ``feedback`` times (``perf_counter`` inside the controller, real).
* ``real``: the wall-clock loop at the real rate (misses change the loop; the summary's numbers).

Timings are wall clock on a shared machine: compare configurations of the same run only.

    python bench/speed_lab.py [--real R] [--virtual V] [--prime] NAME [NAME ...]

``NAME`` is a key of ``CONFIGS`` or an ``RTISettings(...)`` expression (``fixed(rho, ...)`` is an
``OSQPSettings`` with a fixed step size).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

import rti_tube as rt
RTISettings = rt.RTISettings
build = rt.studies.build
OSQPSettings = rt.OSQPSettings
FixedRateSettings = rt.FixedRateSettings
run_realtime = rt.studies.run_realtime
get_scenario = rt.studies.get_scenario

SC = get_scenario("inertia_wheel_printed")
_SETUP = None


def setup():  # type: ignore[no-untyped-def]
    global _SETUP
    if _SETUP is None:
        _SETUP = build(SC)
    return _SETUP


PRIME = False


def run_once(rti: RTISettings | None, *, virtual: bool):  # type: ignore[no-untyped-def]
    st = setup()
    fr = FixedRateSettings(period=SC.h)
    kw = {}
    if virtual:
        vc = rt.VirtualClock(step=1e-6)
        kw = dict(clock=vc, sleep=vc.sleep)
    res, sup = run_realtime(SC, "p3", settings=fr, mpc_always=True, k_m=1.0, k_a=0.0, setup=st,
                            rti_settings=rti, prime=PRIME and not virtual, **kw)
    return res, sup


def tracking(res) -> np.ndarray:  # type: ignore[no-untyped-def]
    yd = setup().reference.values[: res.x.shape[0], 0]
    return yd - res.x[:, 1]


def ticks(res, sup):  # type: ignore[no-untyped-def]
    lg, n = res.log, res.log.n
    rl = sup.ctrl.log
    k = np.arange(1, n)[lg.qp_iter[1:n] >= 0]
    nr = int(np.count_nonzero(lg.qp_iter[:n] >= 0))
    rec = np.arange(rl.n - nr, rl.n)[np.cumsum(lg.qp_iter[:n] >= 0)[k] - 1]
    return k, rec


def pct(a: np.ndarray) -> str:
    return f"p50 {1e3 * np.median(a):6.3f} p99 {1e3 * np.percentile(a, 99):6.3f} max {1e3 * a.max():6.3f}"


def report_virtual(name: str, rti: RTISettings | None, e_ref: np.ndarray | None, reps: int) -> np.ndarray:
    out = None
    tp, tf, it, pit, rho, ref, stat = [], [], [], [], [], [], []
    for _ in range(reps):
        res, sup = run_once(rti, virtual=True)
        k, rec = ticks(res, sup)
        rl = sup.ctrl.log
        tp.append(rl.t_prepare[rec]); tf.append(rl.t_feedback[rec]); it.append(rl.qp_iter[rec])
        pit.append(rl.presolve_iter[rec]); rho.append(rl.rho_updates[rec]); ref.append(rl.refreshed[rec])
        stat.append(rl.status[rec])
        e = tracking(res)
        out = e if out is None else out
    tp, tf, it, pit, rho, ref, stat = (np.concatenate(v) for v in (tp, tf, it, pit, rho, ref, stat))
    e = out
    assert e is not None
    emax = float(np.nanmax(np.abs(e)))
    line = f"[virtual] {name:22s} max|e| {emax:.6f}"
    if e_ref is not None:
        er = float(np.nanmax(np.abs(e_ref)))
        dev = float(np.nanmax(np.abs(e - e_ref)))
        line += f" ratio {emax / er:.4f} dev_q2 {dev:.2e} (rel {dev / er:.3f})"
    if res.stop_reason:
        line += f" STOPPED: {res.stop_reason}"
    print(line)
    print(f"          prepare {pct(tp)} | feedback {pct(tf)} | sum {pct(tp + tf)}")
    print(f"          iter fb p50 {np.median(it):.0f} p99 {np.percentile(it, 99):.0f} max {it.max()}; presolve p50 "
          f"{np.median(pit):.0f} max {pit.max()}; rho updates/tick mean {rho.mean():.2f} max {rho.max()}; "
          f"matrix pushes {ref.sum()} / {ref.size}; status ok/inacc/fail {np.bincount(stat, minlength=3)[:3]}")
    sys.stdout.flush()
    return e


def report_real(name: str, rti: RTISettings | None, e_ref: np.ndarray | None, reps: int) -> None:
    for r in range(reps):
        res, sup = run_once(rti, virtual=False)
        k, rec = ticks(res, sup)
        lg = res.log
        rl = sup.ctrl.log
        e = tracking(res)
        emax = float(np.nanmax(np.abs(e)))
        extra = ""
        if e_ref is not None:
            extra = f" ratio {emax / float(np.nanmax(np.abs(e_ref))):.4f}"
        print(f"[real {r + 1}] {name:21s} load {os.getloadavg()[0]:.2f} misses {int(lg.missed[k].sum())}/{k.size} "
              f"(all {int(lg.missed[:lg.n].sum())}/{lg.n}) compute {pct(lg.compute[k])} | feedback "
              f"{pct(lg.t_feedback[k])} | iter p50 {np.median(rl.qp_iter[rec]):.0f} max {rl.qp_iter[rec].max()} "
              f"| max|e| {emax:.6f}{extra}{' STOPPED ' + str(res.stop_reason) if res.stop_reason else ''}")
        sys.stdout.flush()


def fixed(rho: float, **kw) -> OSQPSettings:  # type: ignore[no-untyped-def]
    return OSQPSettings(adaptive_rho=False, rho=rho, **kw)


CONFIGS: dict[str, RTISettings | None] = {
    "ref": RTISettings(solver=rt.SolverSettings(osqp=OSQPSettings(eps_abs=1e-6, eps_rel=1e-6, max_iter=20000))),
    "default": None,
    "frozen": RTISettings(iteration=rt.IterationSettings(frozen_jacobian=rt.FrozenJacobian(refresh_tol=1.0))),
    "frozen_inf": RTISettings(iteration=rt.IterationSettings(frozen_jacobian=rt.FrozenJacobian(refresh_tol=1e30))),
}
for _r in (0.01, 0.03, 0.1, 0.3, 1.0, 2.0, 3.0, 5.0, 10.0, 30.0):
    CONFIGS[f"fixrho{_r}"] = RTISettings(solver=rt.SolverSettings(osqp=fixed(_r)))
    CONFIGS[f"frozen_fixrho{_r}"] = RTISettings(iteration=rt.IterationSettings(frozen_jacobian=rt.FrozenJacobian(refresh_tol=1e30)), solver=rt.SolverSettings(osqp=fixed(_r)))


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("names", nargs="+")
    ap.add_argument("--real", type=int, default=0)
    ap.add_argument("--virtual", type=int, default=1)
    ap.add_argument("--prime", action="store_true", help="activate the controller before the paced loop")
    args = ap.parse_args()
    PRIME = args.prime
    t0 = time.time()
    e_ref = report_virtual("ref", CONFIGS["ref"], None, 1)
    for n in args.names:
        if n == "ref":
            continue
        cfg = CONFIGS[n] if n in CONFIGS else eval(n)  # noqa: S307 - lab tool: an RTISettings expression
        if args.virtual:
            report_virtual(n[:40], cfg, e_ref, args.virtual)
        if args.real:
            report_real(n[:40], cfg, e_ref, args.real)
    print(f"({time.time() - t0:.0f} s)")
