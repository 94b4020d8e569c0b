"""Growth of the tick time with the horizon length N (inertia wheel, receding horizon).

Group ``scaling``: the default settings (OSQP to its tolerance, adaptive rho); group
``scaling-realtime``: the real-time preset ``RTISettings.realtime(h)`` (a fixed iteration floor
under the period's budget, so the growth is that of one factorization and a few iterations).
"""

from __future__ import annotations

import pytest

from _replay import make_replay
from conftest import WARMUP

import rti_tube as rt

NS = (30, 60, 120, 240, 480)
#: the inertia wheel's reference held to 0.75 s (600 intervals of 1.25 ms): room for the longest window
LONG = dict(tf=0.75, n_intervals=600)


@pytest.fixture(scope="module")
def scaling_replays():
    return {N: make_replay("inertia_wheel", N=N, mode="receding", n_ticks=30, scenario_over=LONG) for N in NS}


@pytest.mark.parametrize("N", NS, ids=[f"N-{N}" for N in NS])
def test_step_vs_N(benchmark, scaling_replays, N):
    benchmark.group = "scaling"
    rep = scaling_replays[N]
    benchmark.pedantic(rep.ctrl.step, setup=rep.step_args, rounds=20, warmup_rounds=WARMUP, iterations=1)


@pytest.fixture(scope="module")
def scaling_replays_realtime():
    h = rt.studies.get_scenario("inertia_wheel_printed").h
    return {N: make_replay("inertia_wheel", N=N, mode="receding", n_ticks=30, settings=rt.RTISettings.realtime(h),
                           scenario_over=LONG)
            for N in NS}


@pytest.mark.parametrize("N", NS, ids=[f"N-{N}" for N in NS])
def test_step_vs_N_realtime(benchmark, scaling_replays_realtime, N):
    benchmark.group = "scaling-realtime"
    rep = scaling_replays_realtime[N]
    benchmark.pedantic(rep.ctrl.step, setup=rep.step_args, rounds=20, warmup_rounds=WARMUP, iterations=1)
