"""OSQP's own floor of a capped solve: the fixed cost of one call and the cost of one ADMM iteration.

The warm-started solve of a prepared real-time tick (``RTISettings.realtime(h)``, shrinking horizon,
121 nodes) capped at ``k = 1, 2, 3, 5`` iterations, from the same warm start every round. The summary
fits ``t(k) = fixed + k * per_iteration`` per example. OSQP 1.x evaluates its residuals, objective
and duality gap after the first iteration and again at the exit (``update_info``; the rho estimate
too), so a capped solve costs a few iterations' worth more than its iterations (bench/README.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import ROUNDS, WARMUP

EXAMPLES = ("two_mass", "inertia_wheel")
CAPS = (1, 2, 3, 5)


@pytest.mark.parametrize("cap", CAPS)
@pytest.mark.parametrize("example", EXAMPLES)
def test_osqp_capped_solve(benchmark, replays_realtime, example, cap):
    benchmark.group = f"osqp-floor-{example}"
    rep = replays_realtime[example]
    ctrl = rep.ctrl
    be = ctrl.engine.backend
    (x, t), _ = rep.step_args()
    ctrl.prepare(t)
    ctrl.tr.set_state(x)
    ctrl.engine.refresh_bounds()
    zero = np.zeros(ctrl.tr.nlp.n_var)
    y0 = ctrl._ybar.copy()
    be.set_max_iter(cap)

    def setup():  # type: ignore[no-untyped-def]
        be.warm_start(zero, y0)
        return (), {}

    res = benchmark.pedantic(be.solve, setup=setup, rounds=ROUNDS, warmup_rounds=WARMUP, iterations=1)
    ctrl.feedback(x, t)   # leave the controller at a finished tick for the next benchmark
    assert res.iterations <= cap
