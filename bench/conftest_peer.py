"""pytest plugin of the peer bench (loaded by ``bench/test_peer.py`` through ``pytest_plugins``).

``bench/test_peer.py`` fills :data:`RESULTS` (per case: median tick of each controller from its
pytest-benchmark stats, closed-loop tracking errors, IPOPT/SQP iteration counts, the NLP equality
numbers); :func:`pytest_terminal_summary` prints the ratios of the same run at the end.
"""

from __future__ import annotations

from typing import Any

#: case id -> {"rti"|"sqp"|"ipopt": {...}, "check": {...}, "optimum": {...}, "policy": ...}
RESULTS: dict[str, dict[str, Any]] = {}


def _ms(v: float | None) -> str:
    return f"{1e3 * v:9.3f}" if v is not None else f"{'-':>9s}"


def _ratio(a: float | None, b: float | None) -> str:
    return f"{a / b:9.1f}x" if a is not None and b else f"{'-':>10s}"


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if not RESULTS:
        return
    tr = terminalreporter
    tr.section("peer: CasADi + IPOPT and our SQP (both to convergence per tick) vs our RTI tick")
    tr.write_line("per-tick median [ms] over the closed-loop replay (same measured states for all three); "
                  "ratios of medians from this run")
    tr.write_line(f"{'case':24s} {'RTI':>9s} {'RTI rt':>9s} {'SQP':>9s} {'IPOPT':>9s} {'IPOPT/RTI':>10s} "
                  f"{'IPOPT/rt':>10s} {'IPOPT/SQP':>10s} {'SQP/RTI':>10s} | {'p90 RTI':>9s} {'p90 rt':>9s} "
                  f"{'p90 IPOPT':>9s} | IPOPT it med/max | SQP it med/max")
    for case, r in RESULTS.items():
        med = {k: r.get(k, {}).get("median") for k in ("rti", "rti_rt", "sqp", "ipopt")}
        p90 = {k: r.get(k, {}).get("p90") for k in ("rti", "rti_rt", "ipopt")}
        ip, sq = r.get("ipopt", {}), r.get("sqp", {})
        tr.write_line(f"{case:24s} {_ms(med['rti'])} {_ms(med['rti_rt'])} {_ms(med['sqp'])} {_ms(med['ipopt'])} "
                      f"{_ratio(med['ipopt'], med['rti'])} {_ratio(med['ipopt'], med['rti_rt'])} "
                      f"{_ratio(med['ipopt'], med['sqp'])} "
                      f"{_ratio(med['sqp'], med['rti'])} | {_ms(p90['rti'])} {_ms(p90['rti_rt'])} {_ms(p90['ipopt'])} | "
                      f"{ip.get('iter_median', '-')!s:>7s}/{ip.get('iter_max', '-')!s:<7s} | "
                      f"{sq.get('iter_median', '-')!s:>5s}/{sq.get('iter_max', '-')!s:<5s}")
    tr.write_line("")
    tr.write_line("closed-loop tracking error max_k |y_d(t_k) - y(x_k)| of each controller on the plant "
                  "(own closed loop, same ticks, MPC on every tick)")
    tr.write_line(f"{'case':24s} {'policy':>14s} {'RTI':>11s} {'RTI rt':>11s} {'SQP':>11s} {'IPOPT':>11s} "
                  f"{'RTI/IPOPT-1':>12s} {'rt/IPOPT-1':>12s} | replay: max|u_IPOPT - u_SQP| (all nodes, all ticks)")
    for case, r in RESULTS.items():
        e = {k: r.get(k, {}).get("tracking_error") for k in ("rti", "rti_rt", "sqp", "ipopt")}
        rel = f"{e['rti'] / e['ipopt'] - 1.0:+12.2%}" if e["rti"] is not None and e["ipopt"] else f"{'-':>12s}"
        rel += f" {e['rti_rt'] / e['ipopt'] - 1.0:+12.2%}" if e["rti_rt"] is not None and e["ipopt"] else f" {'-':>12s}"
        du = r.get("ipopt", {}).get("u_vs_sqp")

        def f(v: float | None) -> str:
            return f"{v:11.5g}" if v is not None else f"{'-':>11s}"

        tr.write_line(f"{case:24s} {r.get('policy', '-'):>14s} {f(e['rti'])} {f(e['rti_rt'])} {f(e['sqp'])} {f(e['ipopt'])} {rel} | "
                      f"{du if du is None else format(du, '.2e')}")
    tr.write_line("")
    tr.write_line("NLP equality (CasADi vs ours; max |d| / max(1, |ours|) over the check points) and optimum "
                  "(IPOPT vs solve_sqp, first window, cold start)")
    for case, r in RESULTS.items():
        c, o = r.get("check"), r.get("optimum")
        if c:
            tr.write_line(f"{case:24s} g {c['g_rel']:.1e}  cost {c['cost_rel']:.1e}  jacobian {c['jac_rel']:.1e} "
                          f"at {int(c['points'])} points")
        if o:
            tr.write_line(f"{'':24s} N={o['N']}: cost rel {o['cost_rel']:.1e}, max|du| {o['u_max_abs_diff']:.1e}, "
                          f"max|dalpha| {o['alpha_max_abs_diff']:.1e} ({o['ipopt_status']}, {o['ipopt_iter']} it; "
                          f"SQP {o['sqp_status']}, {o['sqp_iter']} it)")
