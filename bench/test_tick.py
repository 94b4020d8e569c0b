"""Per-tick prepare, feedback and step of the RTI controller on both paper examples (closed-loop replay)."""

from __future__ import annotations

import pytest

from conftest import ROUNDS, WARMUP

EXAMPLES = ("two_mass", "inertia_wheel")


def _bench_phases(benchmark, rep, phase):  # type: ignore[no-untyped-def]
    ctrl = rep.ctrl
    if phase == "step":
        benchmark.pedantic(ctrl.step, setup=rep.step_args, rounds=ROUNDS, warmup_rounds=WARMUP, iterations=1)
    elif phase == "prepare":
        state = {"pending": None}

        def setup():  # type: ignore[no-untyped-def]
            if state["pending"] is not None:  # finish the previous tick (not timed)
                x, t = state["pending"]
                ctrl.feedback(x, t)
            (x, t), _ = rep.step_args()
            state["pending"] = (x, t)
            return (t,), {}

        benchmark.pedantic(ctrl.prepare, setup=setup, rounds=ROUNDS, warmup_rounds=WARMUP, iterations=1)
        x, t = state["pending"]
        ctrl.feedback(x, t)
    else:
        def setup():  # type: ignore[no-untyped-def]
            (x, t), _ = rep.step_args()
            ctrl.prepare(t)
            return (x, t), {}

        benchmark.pedantic(ctrl.feedback, setup=setup, rounds=ROUNDS, warmup_rounds=WARMUP, iterations=1)


@pytest.mark.parametrize("phase", ["prepare", "feedback", "step"])
@pytest.mark.parametrize("example", EXAMPLES)
def test_receding_120(benchmark, replays, example, phase):
    benchmark.group = f"tick-{example}"
    benchmark.name = f"test_{phase}" if phase != "step" else "test_step"
    _bench_phases(benchmark, replays[example], phase)


@pytest.mark.parametrize("phase", ["step"])
@pytest.mark.parametrize("example", EXAMPLES)
def test_shrinking_121(benchmark, replays_shrinking, example, phase):
    benchmark.group = f"tick-{example}"
    benchmark.name = "test_step_shrinking"
    _bench_phases(benchmark, replays_shrinking[example], phase)


@pytest.mark.parametrize("example", EXAMPLES)
def test_frozen_jacobian(benchmark, replays_frozen, example):
    benchmark.group = f"tick-{example}"
    benchmark.name = "test_step_frozen_jacobian"
    _bench_phases(benchmark, replays_frozen[example], "step")


@pytest.mark.parametrize("phase", ["prepare", "feedback", "step"])
@pytest.mark.parametrize("example", EXAMPLES)
def test_realtime_preset(benchmark, replays_realtime, example, phase):
    """Issue 5: ``RTISettings.realtime(h)`` on the shrinking 121-node P3 (compare with test_step_shrinking)."""
    benchmark.group = f"tick-{example}"
    benchmark.name = f"test_{phase}_realtime_preset"
    _bench_phases(benchmark, replays_realtime[example], phase)
