"""Per-tick time of the two OSQP paths (``OSQPSettings.path``): the Python wrapper's extension against the C API.

The same replayed closed loop (P3 at 120 nodes, receding, default settings) on both paths; they
make the same OSQP calls with the same data and return the same iterates bit for bit
(tests/integration/test_osqp_compiled_path.py), so the difference is the cost of the calls alone.
"""

from __future__ import annotations

import pytest

import rti_tube as rt
from _replay import make_replay
from conftest import ROUNDS, WARMUP

EXAMPLES = ("two_mass", "inertia_wheel")
PATHS = ("python", "compiled")


@pytest.fixture(scope="module")
def path_replays():
    out = {}
    for ex in EXAMPLES:
        for path in PATHS:
            st = rt.RTISettings(solver=rt.SolverSettings(osqp=rt.OSQPSettings(path=path)))
            rep = make_replay(ex, N=120, mode="receding", settings=st, n_ticks=60)
            if rep.ctrl.engine.backend.path != path:   # the C path is unavailable (a logged warning says why)
                pytest.skip("OSQP C path unavailable: the backend took the Python path")
            out[ex, path] = rep
    return out


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("example", EXAMPLES)
def test_step(benchmark, path_replays, example, path):
    benchmark.group = f"qp-path-{example}"
    rep = path_replays[example, path]
    benchmark.pedantic(rep.ctrl.step, setup=rep.step_args, rounds=ROUNDS, warmup_rounds=WARMUP, iterations=1)
