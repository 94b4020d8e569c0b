"""Growth of the tick time with the horizon length N (inertia wheel, receding horizon)."""

from __future__ import annotations

import pytest

from _replay import make_replay
from conftest import WARMUP

NS = (30, 60, 120, 240, 480)


@pytest.fixture(scope="module")
def scaling_replays():
    return {N: make_replay("inertia_wheel", N=N, mode="receding", n_ticks=30) for N in NS}


@pytest.mark.parametrize("N", NS, ids=[f"N-{N}" for N in NS])
def test_step_vs_N(benchmark, scaling_replays, N):
    benchmark.group = "scaling"
    rep = scaling_replays[N]
    benchmark.pedantic(rep.ctrl.step, setup=rep.step_args, rounds=20, warmup_rounds=WARMUP, iterations=1)
