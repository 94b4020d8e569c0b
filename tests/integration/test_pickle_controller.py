"""Save and load: a pickled Supervisor is the same controller, in this process and in a new one.

A primed supervisor of each example (the two-mass P3, the inertia-wheel P3 with its observer, the
flexible-joint arm of examples/flexible_joint.py with the sampled tube) is pickled; the original
then runs a loop, and the copy runs the same loop in a fresh interpreter: every record of both
logs must be bit-identical. ``copy.deepcopy`` goes through the same hooks and must match too. The
loop uses the default RTI settings (no wall-time budget), whose iterations do not depend on the
machine's speed.
"""

from __future__ import annotations

import copy
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import rti_tube as rt
from helpers import RUN_LOOP

ROOT = Path(__file__).resolve().parents[2]

#: The loop both processes run (the child executes this same text).
LOOP = RUN_LOOP
exec(LOOP)

CHILD = LOOP + '''
import pickle, sys
for blob, out, ticks in zip(sys.argv[1::3], sys.argv[2::3], sys.argv[3::3]):   # one interpreter for every case
    loop = pickle.load(open(blob, "rb"))
    np.savez(out, **run_loop(loop, int(ticks)))
'''


def _flexible_joint() -> rt.Scenario:
    sys.path.insert(0, str(ROOT))
    try:
        from examples.flexible_joint import FLEXIBLE_JOINT
    finally:
        sys.path.remove(str(ROOT))
    # a bound on the link's unknown torque: the sampled tube needs one (it refuses a tube of zero width)
    return FLEXIBLE_JOINT.scenario().with_(tube_force=(0.005, 0.0))


CASES = {
    "two_mass_p3": (lambda: rt.studies.get_scenario("two_mass_paper"), "p3", 20),
    # the default controller, the sampled dynamic tube, at the binding limit (its tightening block and switch)
    "two_mass_p3_dynamic": (lambda: rt.studies.get_scenario("two_mass"), "p3_dynamic", 12),
    "inertia_wheel_p3": (lambda: rt.studies.get_scenario("inertia_wheel"), "p3", 40),
    "flexible_joint_p3_tube": (_flexible_joint, "p3_tube", 40),
}


def _primed(name: str) -> rt.studies.Loop:
    make, controller, _ = CASES[name]
    sc = make()
    loop = rt.studies.wire(rt.studies.build(sc), controller, mpc_always=True)
    x0 = np.asarray(sc.x0, dtype=np.float64)
    loop.supervisor.reset(x0)
    loop.supervisor.prime(x0, 0.0)
    return loop


def _same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> list[str]:
    assert set(a) == set(b)
    return [k for k in a if a[k].shape != b[k].shape or not np.array_equal(a[k], b[k], equal_nan=True)]


@pytest.fixture(scope="module")
def loops_here_and_there(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[dict[str, np.ndarray], ...]]:
    """Per case: the original's records, the records of its pickle run in one new interpreter (every case's pickle
    in the same child: one start-up), and those of its ``copy.deepcopy``."""
    tmp = tmp_path_factory.mktemp("pickles")
    here, twins, args = {}, {}, []
    for name in CASES:
        ticks = CASES[name][2]
        loop = _primed(name)
        blob = tmp / f"{name}.pkl"
        blob.write_bytes(pickle.dumps(loop))
        twin = copy.deepcopy(loop)
        here[name] = run_loop(loop, ticks)  # noqa: F821 - defined by exec(LOOP)
        twins[name] = run_loop(twin, ticks)  # noqa: F821
        args += [str(blob), str(tmp / f"{name}.npz"), str(ticks)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    p = subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True, env=env, timeout=900)
    assert p.returncode == 0, p.stderr
    out = {}
    for name in CASES:
        with np.load(tmp / f"{name}.npz") as z:
            out[name] = (here[name], {k: z[k] for k in z.files}, twins[name])
    return out


@pytest.mark.parametrize("name", list(CASES))
def test_pickled_primed_supervisor_runs_the_same_loop_in_a_new_process(name: str, loops_here_and_there) -> None:  # type: ignore[no-untyped-def]
    ticks = CASES[name][2]
    here, there, twin = loops_here_and_there[name]
    assert here["used_mpc"].all() and (here["status"] == int(rt.RTIStatus.OK)).sum() >= ticks // 2, \
        "the loop must exercise the MPC for the comparison to mean something"
    assert _same(here, there) == [], "records that differ after loading in a new process"
    assert _same(here, twin) == [], "records that differ after copy.deepcopy"


def test_unpickled_controller_shares_its_buffers_as_the_original_does() -> None:
    """The links that pickle cannot keep (views) are restored: what the kernels write, the solver reads."""
    loop = _primed("two_mass_p3")
    sup = pickle.loads(pickle.dumps(loop.supervisor))
    asm = sup.ctrl.engine.asm
    assert asm.A.data is asm.A_data and asm.P.data is asm.P_data
    assert np.shares_memory(sup.ctrl.u, sup.ctrl._u) and np.shares_memory(sup.u_end, sup._u_end)
    assert not sup.ctrl.u.flags.writeable
    b = sup.ctrl.engine.backend
    assert b._solver is not None and b.rebuilds >= 1
