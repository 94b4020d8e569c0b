"""The real-time targets from the command a user runs: ``rti-tube realtime`` at the real rate and 50x slower.

For each case, runs ``python -m rti_tube.studies.cli realtime ...`` (a fresh process each time, as a
user would) ``--repeats`` times at the real rate and once 50x slower than real time (where nothing
misses: the reference loop), parses the summary lines and prints, pooled over the real-rate runs:
deadline misses, compute p99, feedback (measurement to input) p99, the per-tick split, the tracking
error against the 50x-slower run, and the slowest MPC switch-on tick.

    python bench/realtime_targets.py [--repeats 3] [--only printed printed_p3 tube tube120]

Run it on an otherwise idle machine (check ``uptime`` first); the load average is printed per run.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys

CASES = {
    # issue 23's command as quoted; it runs the scenario's own controller, the dynamic tube since it became the default
    "printed": ["inertia_wheel_printed", "--mpc-always", "--k-m", "1", "--k-a", "0"],
    # the literal P3 that the printed target was set for
    "printed_p3": ["inertia_wheel_printed", "--mpc-always", "--k-m", "1", "--k-a", "0", "--controller", "p3"],
    "tube": ["inertia_wheel"],
    "tube120": ["inertia_wheel", "--set", "N_receding=120"],
}


def _num(pattern: str, text: str) -> float:
    m = re.search(pattern, text)
    return float(m.group(1)) if m else float("nan")


def run(args: list[str], rate_scale: float) -> dict[str, float | str]:
    cmd = [sys.executable, "-m", "rti_tube.studies.cli", "realtime", *args, "--rate-scale", f"{rate_scale:g}"]
    load = os.getloadavg()[0]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode not in (0, 3):   # 3: the run diverged (its verdict says so); anything else is an error
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {proc.stderr.strip().splitlines()[-1:]}")
    out = proc.stdout
    verdict = [ln for ln in proc.stderr.splitlines() if ln.startswith("verdict:")]
    m = re.search(r"deadline misses\s+(\d+) / (\d+)", out)
    return {
        "load": load, "text": out + "".join(f"  {v}\n" for v in verdict),
        "misses": float(m.group(1)) if m else float("nan"), "ticks": float(m.group(2)) if m else float("nan"),
        "compute_p50": _num(r"compute \[ms\]\s+p50\s+([\d.]+)", out),
        "compute_p99": _num(r"compute \[ms\]\s+p50\s+[\d.]+\s+p99\s+([\d.]+)", out),
        "compute_max": _num(r"compute \[ms\].*max\s+([\d.]+)", out),
        "feedback_p50": _num(r"feedback \[ms\]\s+p50\s+([\d.]+)", out),
        "feedback_p99": _num(r"feedback \[ms\]\s+p50\s+[\d.]+\s+p99\s+([\d.]+)", out),
        "factor_p50": _num(r"OSQP factorization ([\d.]+)", out),
        "solve_p50": _num(r"OSQP iterations ([\d.]+)", out),
        "ours_p50": _num(r"our code ([\d.]+)", out),
        "iters_p50": _num(r"QP iterations\s+p50 ([\d.]+)", out),
        "activation": _num(r"compute of the slowest ([\d.]+) ms", out),
        "tracking": _num(r"max \|y_d - y\| ([\d.eE+-]+)", out),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", nargs="+", choices=tuple(CASES), default=tuple(CASES))
    a = ap.parse_args()
    for name in a.only:
        args = CASES[name]
        print(f"\n=== rti-tube realtime {' '.join(args)}", flush=True)
        slow = run(args, 50.0)
        print(f"--- 50x slower (reference): load {slow['load']:.2f}, misses {slow['misses']:.0f} / {slow['ticks']:.0f}, "
              f"tracking {slow['tracking']:.6g}", flush=True)
        runs = []
        for r in range(a.repeats):
            res = run(args, 1.0)
            runs.append(res)
            rel = res["tracking"] / slow["tracking"] - 1.0  # type: ignore[operator]
            print(f"--- run {r + 1}: load {res['load']:.2f}\n{res['text'].rstrip()}\n"
                  f"    tracking vs 50x slower: {100 * rel:+.2f} %", flush=True)
        mis = sum(int(r["misses"]) for r in runs)  # type: ignore[arg-type]
        tk = sum(int(r["ticks"]) for r in runs)  # type: ignore[arg-type]
        worst = {k: max(float(r[k]) for r in runs) for k in ("compute_p99", "feedback_p99", "activation", "compute_max")}
        rels = [100 * (float(r["tracking"]) / float(slow["tracking"]) - 1.0) for r in runs]
        print(f"SUMMARY {name}: misses {mis} / {tk}; compute p99 (worst run) {worst['compute_p99']:.3f} ms, max "
              f"{worst['compute_max']:.3f}; feedback p99 (worst run) {worst['feedback_p99']:.3f} ms; slowest activation "
              f"{worst['activation']:.3f} ms; tracking vs 50x slower {', '.join(f'{v:+.2f} %' for v in rels)}; "
              f"split p50 (run 1): factorization {runs[0]['factor_p50']}, iterations {runs[0]['solve_p50']}, ours "
              f"{runs[0]['ours_p50']} ms; QP iterations p50 {runs[0]['iters_p50']}", flush=True)


if __name__ == "__main__":
    main()
