"""Benchmark fixtures (controllers built and numba compiled outside the timed rounds) and a summary.

The summary printed after the run reads every benchmark of this session and reports, from the
same run: the tick split (kernels + CSC writes, OSQP factorization, OSQP solve, the rest), the
growth exponent of the tick time in ``N``, and the ratios that issue 5 asks for.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from _replay import make_replay  # noqa: E402

import rti_tube as rt  # noqa: E402
RTISettings = rt.RTISettings

ROUNDS = 40
WARMUP = 5


@pytest.fixture(scope="session")
def replays():
    """Both examples at the paper's horizon (120 nodes), receding, default settings."""
    return {ex: make_replay(ex, N=120, mode="receding", n_ticks=60) for ex in ("two_mass", "inertia_wheel")}


@pytest.fixture(scope="session")
def replays_shrinking():
    """Both examples with the paper's shrinking horizon (121 nodes at t = 0)."""
    return {ex: make_replay(ex, mode="shrinking", n_ticks=60) for ex in ("two_mass", "inertia_wheel")}


@pytest.fixture(scope="session")
def replays_frozen():
    """Inexact-Jacobian RTI (frozen constraint matrix, refreshed on drift)."""
    st = RTISettings(iteration=rt.IterationSettings(frozen_jacobian=rt.FrozenJacobian(refresh_tol=1.0)))
    return {ex: make_replay(ex, N=120, mode="receding", settings=st, n_ticks=60) for ex in ("two_mass", "inertia_wheel")}


@pytest.fixture(scope="session")
def replays_realtime():
    """The issue-5 preset ``RTISettings.realtime(h)``, shrinking horizon (121 nodes)."""
    get_scenario = rt.studies.get_scenario

    out = {}
    for ex in ("two_mass", "inertia_wheel"):
        h = get_scenario("two_mass" if ex == "two_mass" else "inertia_wheel_printed").h
        out[ex] = make_replay(ex, mode="shrinking", settings=RTISettings.realtime(h), n_ticks=60)
    return out


def _median(b) -> float:  # type: ignore[no-untyped-def]
    return float(np.median(b.stats.data)) if b.stats.data else float("nan")


def pytest_terminal_summary(terminalreporter, exitstatus, config):  # type: ignore[no-untyped-def]
    bs = getattr(config, "_benchmarksession", None)
    if bs is None or not bs.benchmarks:
        return
    by = {(b.group, b.name.split("[")[0], b.param): b for b in bs.benchmarks if b.stats.data}
    tr = terminalreporter
    tr.write_sep("=", "rti_tube summary (medians from this run)")
    for ex in ("two_mass", "inertia_wheel"):
        parts = {k[1]: _median(b) for k, b in by.items() if k[0] == f"split-{ex}"}
        step = [b for k, b in by.items() if k[0] == f"tick-{ex}" and k[1] == "test_step"]
        if parts and step:
            total = _median(step[0])
            lin = parts.get("test_linearize", 0.0)
            fac = parts.get("test_osqp_update_matrices", 0.0)
            vec = parts.get("test_osqp_update_vectors", 0.0)
            sol = parts.get("test_osqp_solve", 0.0)
            rest = total - lin - fac - vec - sol
            tr.write_line(f"{ex}: step {1e3 * total:.3f} ms = kernels+CSC {1e3 * lin:.3f} + OSQP factorization "
                          f"{1e3 * fac:.3f} + OSQP vector update {1e3 * vec:.3f} + OSQP solve {1e3 * sol:.3f} + rest "
                          f"{1e3 * rest:.3f} ms; outside OSQP's factorization and iterations: "
                          f"{100 * (total - fac - sol) / total:.1f} %")
        for key, b in by.items():
            if key[0] == f"tick-{ex}" and b.stats.data:
                d = np.asarray(b.stats.data)
                tr.write_line(f"{ex}: {key[1]:28s} median {1e3 * np.median(d):.3f} ms  p99 {1e3 * np.percentile(d, 99):.3f} ms"
                              f"  max {1e3 * d.max():.3f} ms")
    for ex in ("two_mass", "inertia_wheel"):
        pts = sorted((int(b.param.split("-")[-1]), _median(b)) for k, b in by.items()
                     if k[0] == f"osqp-floor-{ex}" and b.param)
        if len(pts) >= 3:
            kk = np.array([p[0] for p in pts], dtype=float)
            tt = np.array([p[1] for p in pts])
            per, fixed = np.polyfit(kk, tt, 1)
            tr.write_line(f"{ex}: OSQP capped solve (preset, 121 nodes): "
                          + ", ".join(f"{int(k)} it {1e3 * t:.3f} ms" for k, t in pts)
                          + f"; fit: fixed {1e3 * fixed:.3f} ms + {1e3 * per:.3f} ms per iteration")
    def _n_of(b) -> int:  # type: ignore[no-untyped-def]
        tag = b.param or b.name
        digits = "".join(ch for ch in tag.split("N-")[-1] if ch.isdigit())
        return int(digits) if digits else 0

    for group, what in (("scaling", "defaults"), ("scaling-realtime", "RTISettings.realtime(h)")):
        sc = sorted(((_n_of(b), _median(b)) for k, b in by.items() if k[0] == group), key=lambda p: p[0])
        if len(sc) >= 3:
            N = np.array([p[0] for p in sc], dtype=float)
            T = np.array([p[1] for p in sc])
            slope = float(np.polyfit(np.log(N), np.log(T), 1)[0])
            tr.write_line(f"scaling (inertia wheel, receding, {what}): "
                          + ", ".join(f"N={int(n)}: {1e3 * t:.3f} ms" for n, t in sc) + f"; growth exponent {slope:.2f}")
