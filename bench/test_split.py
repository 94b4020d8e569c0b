"""The split of one tick: kernels + CSC value writes, OSQP factorization, OSQP vector update, OSQP solve."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import ROUNDS, WARMUP

EXAMPLES = ("two_mass", "inertia_wheel")


@pytest.mark.parametrize("example", EXAMPLES)
def test_linearize(benchmark, replays, example):
    """Every kernel block evaluated and written into P.data, A.data, q, l, u (our code only)."""
    benchmark.group = f"split-{example}"
    rep = replays[example]
    asm, x = rep.ctrl.engine.asm, rep.ctrl.plan.copy()
    benchmark.pedantic(asm.linearize, args=(x,), rounds=ROUNDS, warmup_rounds=WARMUP, iterations=1)


@pytest.mark.parametrize("example", EXAMPLES)
def test_osqp_update_matrices(benchmark, replays, example):
    """OSQP update of P and A values: includes the KKT refactorization."""
    benchmark.group = f"split-{example}"
    rep = replays[example]
    asm, be = rep.ctrl.engine.asm, rep.ctrl.engine.backend
    asm.linearize(rep.ctrl.plan.copy())
    benchmark.pedantic(lambda: be.update(Px=asm.P_data, Ax=asm.A_data), rounds=ROUNDS, warmup_rounds=WARMUP,
                       iterations=1)


@pytest.mark.parametrize("example", EXAMPLES)
def test_osqp_update_vectors(benchmark, replays, example):
    benchmark.group = f"split-{example}"
    rep = replays[example]
    asm, be = rep.ctrl.engine.asm, rep.ctrl.engine.backend
    benchmark.pedantic(lambda: be.update(q=asm.q, l=asm.l, u=asm.u), rounds=ROUNDS, warmup_rounds=WARMUP,
                       iterations=1)


@pytest.mark.parametrize("example", EXAMPLES)
def test_osqp_solve(benchmark, replays, example):
    """The warm-started OSQP solve of a prepared tick (iterations as in the closed loop)."""
    benchmark.group = f"split-{example}"
    rep = replays[example]
    ctrl = rep.ctrl
    be = ctrl.engine.backend
    zero = np.zeros(ctrl.tr.nlp.n_var)

    pending: dict[str, tuple] = {}

    def setup():  # type: ignore[no-untyped-def]
        if "tick" in pending:  # complete the previous tick through the controller (not timed)
            ctrl.feedback(*pending.pop("tick"))
        (x, t), _ = rep.step_args()
        ctrl.prepare(t)
        ctrl.tr.set_state(x)
        ctrl.engine.refresh_bounds()
        be.warm_start(zero, ctrl._ybar)
        pending["tick"] = (x, t)
        return (), {}

    def solve_and_finish():  # type: ignore[no-untyped-def]
        return be.solve()

    benchmark.pedantic(solve_and_finish, setup=setup, rounds=ROUNDS, warmup_rounds=WARMUP, iterations=1)
    if "tick" in pending:
        ctrl.feedback(*pending.pop("tick"))
