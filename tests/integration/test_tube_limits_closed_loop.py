"""Issue 6: in closed loop, a true-plant violation of an untightened output limit has a cause.

The tube-tightened limits (docs/decisions.md, C1) keep the tube's output range ``y*_i +- m(c_i)``
inside the limits on the plan. For the two-mass system the energy bound is exact, so
``|y_true - y*| <= sqrt(2 kappa H_d(x_true))`` always holds, and a true output beyond a limit at
tick ``k+1`` implies (a) the plan's tube range at node 1, ``y*_1 +- m(c_1)``, already crossed the
limit (the elastic slack was used, or the QP failed and the fallback plan violates its rows) or
(b) the true state left the planned tube, ``H_d(x_{k+1}) > c_1``. The test runs the limited
two-mass loop under the paper's damper uncertainty and checks that implication at every tick; it
also reports how often (a) and (b) happened and how many QPs failed (printed with ``-s``). It
checks the tightening's formula (centre, kappa, margin), not that the controller is good: the
measured loop is poor (docs/campaign.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from rti_tube.control.supervisor import Supervisor, SupervisorSettings
from rti_tube.studies.experiment import build, make_controller
from rti_tube.studies.scenarios import get_scenario
from rti_tube.sim.plant import Plant

LIMITS = (0.8, 1.52)   # y = x2 [m]; the reference peaks at 1.5, so the upper limit binds
TICKS = 40             # of 120 (10 s of 30 s: activation, the rise and the start of the plateau)


@pytest.mark.parametrize("kind", ["p3_coupled", "p3"])
def test_plant_violations_only_where_the_plan_was_elastic_or_the_state_left_the_tube(kind):
    sc = get_scenario("two_mass").with_(k_m=2.0, y_limits=LIMITS, limit_weight=1e4, terminal="soft",
                                        plant_params=(("b", 9.0),),   # b = 7 + 2: the paper's uncertain damper
                                        horizon="receding", N_receding=24)  # 6 s ahead: the implication per tick
    st = build(sc)
    ctrl = make_controller(st, kind, sc.k_m, sc.k_a)
    tr = ctrl.tr
    d = st.design
    kappa = float(d.output_error_gain()[0])
    sup = Supervisor(st.feedforward, ctrl, SupervisorSettings(tolerance=sc.tolerance, k_m=sc.k_m, k_a=sc.k_a,
                                                              mpc_always=True), capacity=sc.n_intervals + 1)
    plant = Plant(st.plant_model, delta=st.delta, integrator=sc.plant_integrator)
    x = plant.reset(np.asarray(sc.x0, dtype=np.float64))
    sup.reset(x)
    lo, hi = LIMITS
    ticks = violations = crossed = left_tube = failed = 0
    eta = tr.problem.tightening_eta
    worst_bound_gap = -np.inf
    for k in range(TICKS):
        t = k * sc.h
        u = sup.step(x, t)
        if not ctrl.can_run(t):
            break
        failed += not ctrl.status.ok
        c1 = float(tr.node_values(ctrl.plan, "c")[1, 0])
        x = plant.step(u, sc.h)
        r1 = st.reference.values[k + 1]
        y_star = float(d.q_star(r1)[1])
        H = float(d.H_d(x, r=r1))
        y = float(x[1])
        # the energy bound itself (exact for the two-mass system's quadratic V'_d)
        worst_bound_gap = max(worst_bound_gap, abs(y - y_star) - np.sqrt(2 * kappa * max(H, 0.0)))
        ticks += 1
        m1 = np.sqrt(2 * kappa * 0.5 * (c1 + np.sqrt(c1**2 + eta**2)) + eta**2)
        range_crossed = y_star + m1 > hi or y_star - m1 < lo
        outside = H > c1 * (1 + 1e-6) + 1e-9
        crossed += range_crossed
        left_tube += outside
        if y > hi * (1 + 1e-9) or y < lo * (1 - 1e-9):
            violations += 1
            assert range_crossed or outside, (f"tick {k + 1}: y = {y:.6f} beyond {LIMITS}, the planned range "
                                              f"{y_star:.4f} +- {m1:.4g} inside and H_d = {H:.6g} <= c_1 = {c1:.6g}")
    print(f"\n{kind}: {ticks} ticks, {failed} failed QPs, {violations} plant violations of {LIMITS}; planned "
          f"tube range at node 1 across a limit in {crossed}, true state outside the planned tube in {left_tube}")
    assert ticks == TICKS
    assert worst_bound_gap <= 1e-9          # |y - y*| <= sqrt(2 kappa H_d) on the true trajectory
