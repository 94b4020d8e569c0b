"""Per-tick timing of the RTI controller on both paper examples (closing-note numbers of issue 3).

Runs each example in closed loop with the MPC on at every tick (P3, literal, shrinking horizon of
121 nodes and a receding horizon) and prints the median and worst `prepare` and `feedback` times
and OSQP iterations. Wall-clock numbers on a shared machine: read them as orders of magnitude and
compare ratios within one run; the benchmark suite (`pytest bench/ --benchmark-only`) is the
authoritative measurement.

    python bench/tick_report.py
"""

from __future__ import annotations

import numpy as np

import rti_tube as rt
build = rt.studies.build
run_scenario = rt.run_scenario
get_scenario = rt.studies.get_scenario


def report(name: str, **overrides: object) -> None:
    sc = get_scenario(name)
    k_m = overrides.pop("k_m", None)
    k_a = overrides.pop("k_a", None)
    sc = sc.with_(**overrides) if overrides else sc
    setup = build(sc)
    res = run_scenario(sc, "p3", setup=setup, mpc_always=True, k_m=k_m, k_a=k_a)  # type: ignore[arg-type]
    tp, tf, it = 1e3 * res.t_prepare[1:], 1e3 * res.t_feedback[1:], res.qp_iter[1:]  # tick 0 is the cold start
    label = f"{name} [{sc.horizon}{'' if sc.horizon == 'shrinking' else ' N=' + str(sc.N_receding)}]"
    print(f"{label:42s} prepare ms median {np.median(tp):7.3f} max {np.max(tp):7.3f} | "
          f"feedback ms median {np.median(tf):8.3f} max {np.max(tf):8.3f} | "
          f"OSQP iter median {np.median(it):6.0f} max {np.max(it):6.0f} | cold start {1e3 * res.t_feedback[0]:.1f} ms, "
          f"{res.qp_iter[0]} iter | failures {res.metrics.get('qp_failures')}")


if __name__ == "__main__":
    report("two_mass")
    report("two_mass", horizon="receding", N_receding=40)
    # the printed policy (20, -4) diverges (E18); time the same QP with the pure MPC input
    report("inertia_wheel_printed", k_m=1.0, k_a=0.0)
    report("inertia_wheel_printed", horizon="receding", N_receding=40, k_m=1.0, k_a=0.0)
