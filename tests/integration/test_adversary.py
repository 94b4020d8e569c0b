"""The dynamic tube's promise under an adversary, inside the bounds it declares (issue 26, docs/decisions.md D1-D4).

Four systems: the two examples of the paper, the flexible-joint arm of ``examples/flexible_joint.py``
and an elastic drive declared here through the public API only (its load's damper 30 % above the
model's). Each declares bounds on unknown forces and a damping range, has output limits that the
reference rides, and runs with the MPC on at every tick under the attacks of
:func:`rti_tube.studies.adversary.attacks_for`: constant forces at the bound, sign switches,
bang-bang forces built from the loop's impulse response, random ones, each end of the plant set.
The true plant must never leave the limits, and the next true output must never leave the
promised ``beta_1`` about the plan's node 1, to the last tick of a shrinking horizon. Beside it:
the same attacks break P2 (the check can fail), a bang-bang force attains the one-step bound (the
adversary is sharp), and the tube-MPC tracks at least as well as its feed-forward alone.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

import rti_tube as rt
from rti_tube.studies import adversary as AD

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


# ------------------------------------------------------------------------------ a system of the test's own
def _drive_model(**params: float) -> rt.SymbolicModel:
    """A load and a motor coupled by an elastic shaft, no gravity; the torque acts on the motor, the output is the load."""
    q1, q2 = sp.symbols("q1 q2", real=True)
    J_l, J_m, k, b_l, b_m = sp.symbols("J_l J_m k b_l b_m", real=True)
    base = {"J_l": 0.02, "J_m": 0.01, "k": 2.0, "b_l": 0.01, "b_m": 0.005}
    return rt.SymbolicModel("elastic_drive", q=(q1, q2), mass_matrix=sp.diag(J_l, J_m),
                            potential=k / 2 * (q1 - q2) ** 2, damping=sp.diag(b_l, b_m),
                            input_matrix=sp.Matrix([0, 1]), output=[q1], params={**base, **params},
                            positive=("J_l", "J_m", "k"), nonnegative=("b_l", "b_m"))


def _drive_design(m: rt.SymbolicModel) -> rt.IdaPbcDesign:
    """``M_d = M``; ``V_d`` the shaft's spring and a spring of the motor to its target (the matching PDE holds)."""
    q1, q2 = m.coordinates
    r = m.symbols.r[0]
    J_l, k = sp.symbols("J_l k", real=True)
    A1, A3, KP, KV = sp.symbols("a1 a3 k_p k_v", real=True)
    qs1, qs2 = sp.symbols("qs1 qs2", real=True)
    V_d = J_l / A1 * k / 2 * (q1 - q2) ** 2 + KP / 2 * (q2 - qs2) ** 2
    return rt.IdaPbcDesign(m, M_d=sp.diag(A1, A3), V_d=V_d, k_v=KV, q_star=[r, r], q_star_symbols=(qs1, qs2),
                           params={"a1": m.param("J_l"), "a3": m.param("J_m"), "k_p": 1.0, "k_v": 0.05},
                           tube=rt.TubeSettings(kind="matched", bound=0.01, eta=1e-6, tau=1e-4), name="ida_pbc_drive")


DRIVE = rt.System(
    name="elastic_drive", model=_drive_model, design=_drive_design,
    units=rt.Units(position="rad", velocity="rad/s", input="N m", coordinate="q", output="q1 (load)"),
    envelope=rt.Envelope(q_max=(10.0, 10.0), dq_max=(100.0, 100.0)),
    defaults=dict(x0=(0.0, 0.0, 0.0, 0.0), tf=4.0, n_intervals=80, tolerance=0.02,
                  reference=rt.ReferenceSpec(kind="smoothstep", times=(0.2, 2.0), values=(0.0, 1.0)),
                  plant_params=(("b_l", 0.013),),                       # the load's damper 30 % above the model's
                  tube_plant_params=((("b_l", 0.01),), (("b_l", 0.013),)),
                  horizon="receding", N_receding=20, R=1.0, plant_integrator="DOP853"))


def _flexible_joint() -> rt.System:
    sys.path.insert(0, str(ROOT))
    try:
        from examples.flexible_joint import FLEXIBLE_JOINT
    finally:
        sys.path.remove(str(ROOT))
    return FLEXIBLE_JOINT


def _cases() -> dict[str, rt.Scenario]:
    fj = _flexible_joint().scenario()
    return {
        # the README's example on 12 s: the limit binds from 5 s to the end of the shrinking horizon
        "two_mass": rt.studies.get_scenario("two_mass").with_(tf=12.0, n_intervals=48, tube_force=(0.05, 0.0)),
        "inertia_wheel": rt.studies.get_scenario("inertia_wheel").with_(u_max=0.2, y_limits=(0.0, 0.102),
                                                                       limit_weight=2e6),
        "flexible_joint": fj.with_(tf=2.0, n_intervals=100, plant_params=(("b_l", 0.004),),
                                   tube_plant_params=((("b_l", 0.002),), (("b_l", 0.004),)), tube_force=(0.002, 0.002),
                                   y_limits=(-0.1, 0.605), limit_weight=1e5),
        "elastic_drive": DRIVE.scenario().with_(tf=3.0, n_intervals=60, tube_force=(0.001, 0.001),
                                                y_limits=(-0.1, 1.01), limit_weight=1e5),
    }


#: a share of each system's attacks that covers every kind (the whole set runs in ``rti-tube`` studies)
KINDS = ("constant +f1", "constant -f1", "switch at K/2", "bang-bang", "random 0", "plant")


@pytest.fixture(scope="module")
def setups() -> dict[str, tuple[rt.Scenario, rt.studies.Setup]]:
    rt.limit_blas_threads(1)
    return {k: (sc, rt.studies.build(sc)) for k, sc in _cases().items()}


@pytest.mark.parametrize("system", ["two_mass", "inertia_wheel", "flexible_joint", "elastic_drive"])
def test_no_attack_inside_the_bounds_leaves_the_limits_or_the_promise(setups, system: str) -> None:  # type: ignore[no-untyped-def]
    sc, st = setups[system]
    attacks = [a for a in AD.attacks_for(sc) if a.name.startswith(KINDS)]
    assert len(attacks) >= 5
    for a in attacks:
        r = AD.run_attack(sc, "p3_dynamic", a, setup=st)
        assert r.finished, a.name
        assert r.violations == 0, (a.name, float(r.limit_excess.max()))
        assert np.isfinite(r.promise).sum() >= sc.n_intervals - 1        # the tube was in the loop at every tick
        assert r.broken_promises == 0, (a.name, r.worst_promise)


def test_the_same_attacks_break_p2_and_the_bang_bang_attains_the_one_step_bound(setups) -> None:  # type: ignore[no-untyped-def]
    sc, st = setups["two_mass"]
    push = [a for a in AD.attacks_for(sc) if a.name == "constant +f1"][0]
    r2 = AD.run_attack(sc, "p2", push, setup=st)
    assert r2.violations > 0 and r2.limit_excess.max() > 1e-3            # P2 rides the limit and crosses it
    sc, st = setups["inertia_wheel"]
    bb = [a for a in AD.attacks_for(sc) if a.name.startswith("bang-bang")][0]
    r = AD.run_attack(sc, "p3_dynamic", bb, setup=st)
    assert 0.95 < r.worst_promise <= 1.0                                 # the one-step bound is exact and attained


def test_at_the_inertia_wheels_binding_limit_p2_crosses_and_the_tube_does_not() -> None:
    """The upper limit 0.098 rad below the reference's end point 0.1 rad, the MPC on at every tick, the bang-bang
    torque towards the limit (docs/campaign.md "At a binding limit"; D6: some of these QPs stop at their iteration
    limit, and their iterate, not the shifted plan, is applied)."""
    rt.limit_blas_threads(1)
    sc = rt.studies.get_scenario("inertia_wheel").with_(u_max=0.2, y_limits=(0.0, 0.098), limit_weight=2e6,
                                                       terminal="soft")
    st = rt.studies.build(sc)
    up = [a for a in AD.attacks_for(sc) if a.name.startswith("bang-bang") and a.direction > 0][0]
    r2 = AD.run_attack(sc, "p2", up, setup=st)
    assert r2.violations > 0                                             # P2 crosses the limit
    r = AD.run_attack(sc, "p3_dynamic", up, setup=st)
    assert r.finished and r.violations == 0, float(r.limit_excess.max())
    assert r.extra["qp_failures"] == 0


def test_the_derived_limit_penalty_keeps_the_binding_limit_strictly_with_solved_qps() -> None:
    """``tube_limit_penalty="derived"`` (D6): the sampled tube's slack weights on the tracking's scale. At the inertia
    wheel's binding limit, with the scenario's ``limit_weight`` of 2e6, the slack sets the QP's cost scale and ticks
    near the limit apply inexact iterates. With the derived weights, the same bang-bang attack applies none and
    crosses nowhere, not even inside the counting band, and the one-step promise holds."""
    rt.limit_blas_threads(1)
    sc = rt.studies.get_scenario("inertia_wheel").with_(u_max=0.2, y_limits=(0.0, 0.098), limit_weight=2e6,
                                                       terminal="soft", tube_limit_penalty="derived")
    st = rt.studies.build(sc)
    tr = rt.studies.make_controller(st, "p3_dynamic").tr
    w, span = sc.tracking_weight(), 0.098
    rr, s = tr.nlp.res_rows.index("limit_slack").ravel(), tr.var.index("s_y").ravel()
    assert np.allclose(tr.nlp.res_weight[rr] ** 2, tr.h * w, rtol=1e-12)            # quadratic: the tracking weight
    assert np.allclose(tr.nlp.lin_cost[s], tr.h * 2.0 * w * span * tr.N, rtol=1e-12)  # exact: 2 W span N
    up = [a for a in AD.attacks_for(sc) if a.name.startswith("bang-bang") and a.direction > 0][0]
    r = AD.run_attack(sc, "p3_dynamic", up, setup=st)
    assert r.finished and float(r.limit_excess.max()) == 0.0
    assert r.extra["qp_inaccurate"] == 0 and r.worst_promise <= 1.0
    # the scenario's weights stay the default, and a wrong word is refused
    base = rt.studies.make_controller(rt.studies.build(sc.with_(tube_limit_penalty="scenario")), "p3_dynamic").tr
    assert np.allclose(base.nlp.res_weight[rr] ** 2, base.h * 2e6, rtol=1e-12)
    with pytest.raises(rt.SettingsError, match="tube_limit_penalty"):
        sc.with_(tube_limit_penalty="tracking")


def test_algorithm_1_at_the_papers_tolerance_keeps_the_limits(setups) -> None:  # type: ignore[no-untyped-def]
    """With the tube in the switch (D3): the error inside the tolerance no longer turns the MPC off near a limit."""
    sc, st = setups["two_mass"]
    res = rt.run_scenario(sc, "p3_dynamic", setup=st)
    m = res.metrics
    assert sc.tolerance == 0.12 and m["mpc_ticks"] > 0 and m["output_limit_violations"] == 0
    ev = res.log["events"].astype(np.int64)
    assert np.any(ev & int(rt.TickEvent.LIMITS_AT_RISK))                # kept on for the limit, not the error
    ff = rt.run_scenario(sc, "ff", setup=st).metrics
    assert ff["output_limit_violations"] > 0                             # without the MPC the plant crosses


@pytest.mark.parametrize("system", ["flexible_joint_default", "elastic_drive_default", "inertia_wheel"])
def test_the_tube_mpc_tracks_at_least_as_well_as_its_feed_forward(system: str) -> None:
    """Algorithm 1 with the scenario's own controller against the feed-forward alone on the same plant."""
    rt.limit_blas_threads(1)
    sc = {"flexible_joint_default": lambda: _flexible_joint().scenario(),
          "elastic_drive_default": lambda: DRIVE.scenario(),
          "inertia_wheel": lambda: rt.studies.get_scenario("inertia_wheel")}[system]()
    st = rt.studies.build(sc)
    own = rt.run_scenario(sc, setup=st)
    ff = rt.run_scenario(sc, "ff", setup=st)
    assert own.controller == "p3_dynamic"
    assert own.metrics["max_abs_error"] <= ff.metrics["max_abs_error"]
    assert own.metrics["verdict"] == "ok" and math.isfinite(own.metrics["rms_error"])
