"""After the fault: the gate re-acquires the real sensor within a bound, and no tick's input leaves a bound.

Four faults that end (:data:`rti_tube.studies.faults.AFTER_CASES`): a sensor stuck for 50 ticks, a
drifted encoder bias removed at once, a 3-tick mismatch between the input the actuator applied and
the one the supervisor assumes, and a plant whose damping is 10 times the model's. They run on both
examples, the flexible-joint arm of ``examples/flexible_joint.py`` and a system declared here (a motor
turning a load through a shaft), each with its scenario's recommended controller under Algorithm 1,
on a grid of 80 ticks of the scenario's period.

The bounds (docs/robustness.md, R1 and R4):

* after the fault ends at most ``reacquire + 1 = 3`` consecutive samples are rejected (the first true
  sample has a faulty predecessor; the next two must agree with the model, or change their
  disagreement smoothly);
* no tick applies more than 3 times the fault-free run's largest input, and every recovery input
  (a fallback, a shifted plan, the ticks after a re-acquisition) stays inside the recovery bound;
* every tick whose input did not come from an accepted solve carries an event flag.

The last test shows that the new checks are what does it: with the history test out of reach and no
stale-sample check, the inertia wheel's friction case is rejected for 18 ticks in a row (input 7.9x
the fault-free peak) and the flexible-joint arm under the literal P3 falls while its sensor is stuck.

The default controller is the dynamic tube-MPC. Its QP knows the recovery window: the applied input of
every node of the plan is bounded by the recovery bound while the window is open (``u_window`` rows,
``Transcription.set_input_window``); before that, a clip after the solve alone let the real-time iteration
wind up on inputs that were never applied (up to 1522x the fault-free peak on the shaft).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

import rti_tube as rt
from rti_tube.studies import faults as F
from rti_tube.studies.experiment import build
from rti_tube.studies.realtime import default_controller
from rti_tube.studies.scenarios import get_scenario
from rti_tube.studies.system import import_object

ROOT = Path(__file__).resolve().parents[2]

#: rejected samples after the fault ends, at most (GateSettings.reacquire + 1)
REACQUIRE_BOUND = 3
#: the largest input of a faulty run, at most this times the fault-free run's
PEAK_BOUND = 3.0
SEEDS = (0, 1)


# ------------------------------------------------------------------------------------------ a system of the test
def _shaft_model(**params: float) -> rt.SymbolicModel:
    """A motor (q1, driven) turning a load (q2, the output) through an elastic shaft; viscous friction on both."""
    q1, q2 = sp.symbols("q1 q2", real=True)
    J1, J2, k, c1, c2 = sp.symbols("J1 J2 k c1 c2", real=True)
    return rt.SymbolicModel(
        "motor_shaft_load", q=(q1, q2), mass_matrix=sp.diag(J1, J2), potential=k / 2 * (q2 - q1) ** 2,
        damping=sp.diag(c1, c2), input_matrix=sp.Matrix([1, 0]), output=[q2],
        params={"J1": 0.02, "J2": 0.05, "k": 2.0, "c1": 0.01, "c2": 0.03, **params},
        positive=("J1", "J2", "k"), nonnegative=("c1", "c2"),
    )


def _shaft_design(model: rt.SymbolicModel, *, k_v: float = 0.2) -> rt.IdaPbcDesign:
    """``M_d = diag(a1, a3)``: the matching fixes the load's part of ``V_d`` to ``(J2/a3) V``, a motor spring is free."""
    q1, q2 = model.coordinates
    r = model.symbols.r[0]
    J2, k = sp.symbols("J2 k", real=True)
    a1, a3, kp, kv = sp.symbols("a1 a3 k_p k_v", real=True)
    s1, s2 = sp.symbols("s1 s2", real=True)
    V_d = J2 / a3 * k / 2 * (q2 - q1) ** 2 + kp / 2 * (q1 - s1) ** 2
    return rt.IdaPbcDesign(model, M_d=sp.diag(a1, a3), V_d=V_d, k_v=kv, q_star=[r, r], q_star_symbols=(s1, s2),
                           params={"a1": 0.02, "a3": 0.05, "k_p": 1.0, "k_v": k_v},
                           tube=rt.TubeSettings(kind="matched", bound=0.05), name="motor_shaft_load_ida_pbc")


SHAFT = rt.System(
    name="motor_shaft_load", model=_shaft_model, design=_shaft_design,
    units=rt.Units(position="rad", velocity="rad/s", input="N m", coordinate="q", output="q2 (load)"),
    envelope=rt.Envelope(q_max=(20.0, 20.0)),
    defaults=dict(x0=(0.0, 0.0, 0.0, 0.0), tf=8.0, n_intervals=80, tolerance=0.01,
                  reference=rt.ReferenceSpec(kind="smoothstep", times=(0.5, 3.0), values=(0.0, 1.0)),
                  plant_params=(("k", 1.7), ("c2", 0.05)), horizon="receding", N_receding=12),
)


def _scenario(name: str) -> rt.Scenario:
    if name == "flexible_joint":
        sc = import_object(str(ROOT / "examples" / "flexible_joint.py") + ":FLEXIBLE_JOINT").scenario()
    elif name == "shaft":
        sc = SHAFT.scenario()
    elif name == "two_mass":
        # a receding window of 12 nodes (3 s) instead of the shrinking 81: the same limits, tube and law, a
        # QP a fortieth the size (the dynamic tube's tightening block grows with the square of the window)
        sc = get_scenario(name).with_(horizon="receding", N_receding=12)
    else:
        sc = get_scenario(name)
    return sc.with_(tf=80 * sc.h, n_intervals=80)


@functools.lru_cache(maxsize=8)
def _setup(name: str) -> tuple[object, str]:
    sc = _scenario(name)
    return build(sc), default_controller(sc)


SYSTEMS = ("two_mass", "inertia_wheel", "flexible_joint", "shaft")


def test_the_declared_system_is_a_valid_ida_pbc_design() -> None:
    d = _shaft_design(_shaft_model())
    rep = rt.check_conditions(d, r=[0.4])
    assert rep["matching"].holds and rep["strict_minimizer"].holds and rep["M_d_pd"].holds


@pytest.mark.slow
@pytest.mark.parametrize("case", F.AFTER_CASES)
@pytest.mark.parametrize("system", SYSTEMS)
def test_the_sensor_is_reacquired_and_no_input_leaves_its_bound(system: str, case: str) -> None:
    setup, controller = _setup(system)
    for seed in SEEDS:
        r = F.after_fault(setup, case, seed, controller=controller, stuck_ticks=50)
        what = (system, controller, case, seed, r.kind)
        # the numbers of docs/robustness.md's table ("After the fault, with the tube-MPC"; shown with -s)
        print(f"\n{system} {case} seed {seed} {controller}: {r.reacquire_ticks} rejected after the fault, "
              f"largest input {r.peak_ratio:.3f}x the fault-free peak")
        assert r.escaped is None and r.survived and r.finite, what
        assert r.reacquire_ticks <= REACQUIRE_BOUND, (what, r.reacquire_ticks)
        assert r.peak_ratio <= PEAK_BOUND, (what, r.peak_ratio)
        assert r.recovery_within, (what, r.recovery_max)
        assert r.unflagged == 0, what
        if case == "stuck":
            # the stuck samples were rejected as stale (not used as the plant's state) and the sensor was
            # found again after the fault
            assert np.count_nonzero(r.events & int(rt.TickEvent.SAMPLE_STALE)) >= 40, what


def _plain_gate(setup: object) -> rt.GateSettings:
    """The gate of ``wire`` with the history test out of reach (100 agreeing samples) and no stale check."""
    sc = setup.scenario  # type: ignore[attr-defined]
    env = setup.system.envelope  # type: ignore[attr-defined]
    force = sc.tube_force if any(v > 0 for v in sc.tube_force) else None
    return rt.GateSettings(q_max=env.q_max, dq_max=env.dq_max, force=force, measurement=sc.tube_measurement or None,
                           plant_params=sc.tube_plant_params, reacquire=100, stale=False)


@pytest.mark.slow
@pytest.mark.parametrize(("system", "case"), [("inertia_wheel", "friction"), ("flexible_joint", "stuck")])
def test_without_the_history_and_stale_tests_the_bounds_fail(system: str, case: str) -> None:
    """The checks can fail: with the plain gate the inertia wheel's 10x friction is rejected for 18 ticks in a row
    and its input reaches 7.9 times the fault-free peak; the flexible-joint arm, controlled on its stuck sensor's
    value for 50 ticks, leaves its envelope."""
    setup, controller = _setup(system)
    if system == "flexible_joint":
        controller = "p3"     # the dynamic tube-MPC survives this one with the plain gate too
    runs = [F.after_fault(setup, case, s, controller=controller, stuck_ticks=50, gate=_plain_gate(setup))
            for s in SEEDS]
    if case == "friction":
        assert all(r.reacquire_ticks > 3 * REACQUIRE_BOUND and r.peak_ratio > 2 * PEAK_BOUND for r in runs), \
            [(r.reacquire_ticks, r.peak_ratio) for r in runs]
    else:
        assert not any(r.survived for r in runs)
