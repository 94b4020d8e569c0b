"""Issue 6, items 1-2: the coupled P3 (prediction driven by the applied policy) and tube-tightened limits."""

from __future__ import annotations

import numpy as np
import pytest

from engine_problems import X0_TM, two_mass_feedforward, two_mass_p3
from rti_tube.control.rti import RTIController
from rti_tube.control.sqp import solve_sqp
from rti_tube.control.supervisor import Supervisor, SupervisorSettings
from rti_tube.transcription.transcribe import transcribe

N = 16
U7 = np.full((N, 1), 7.0)


def solve(design, **kw):  # type: ignore[no-untyped-def]
    tr = transcribe(two_mass_p3(design, N=N, **kw))
    tr.set_state(X0_TM)
    tr.set_tube_width(0.3)
    return tr, solve_sqp(tr, tr.guess(X0_TM, U7, c0=0.3))


@pytest.mark.parametrize("prediction, coupled", [("nominal", False), ("policy", True)])
def test_alpha_changes_the_predicted_plan_only_when_coupled(two_mass, prediction, coupled):
    plans = []
    for alpha in (0.01, 0.3):
        tr, res = solve(two_mass.design, fixed_alpha=alpha, prediction=prediction, k_m=2.0, k_a=1.0,
                        tracking_Q=100.0, terminal="soft")
        plans.append(tr.node_values(res.x, "q"))
    diff = np.max(np.abs(plans[0] - plans[1]))
    if coupled:
        assert diff > 1e-3  # alpha acts on the plan through u0 = -alpha c s in pi
    else:
        assert diff < 1e-12  # the literal P3: the tube never reaches the nominal block (A7)


def test_tightened_output_limits_hold_on_the_plan_and_move_alpha(two_mass):
    lo, hi = 0.2, 2.2
    tr, res = solve(two_mass.design, prediction="policy", k_m=2.0, k_a=1.0, tracking_Q=100.0, terminal="soft",
                    y_limits=(lo, hi), u_max=15.0)
    kappa = two_mass.design.output_error_gain()[0]
    y = _tube_centre(tr)          # the tube {H_d <= c} is centred on the target q*(r_i), not on the plan
    c = tr.node_values(res.x, "c")[:, 0]
    m = np.sqrt(2 * kappa * c + 1e-12)
    assert np.all(y[1:] + m[1:] <= hi + 1e-6) and np.all(y[1:] - m[1:] >= lo - 1e-6)
    assert np.max(y[1:] + m[1:]) == pytest.approx(hi, abs=1e-5)  # the limit is active
    alpha = tr.node_values(res.x, "alpha")[:, 0]
    assert alpha.max() > 10 * tr.problem.alpha_min  # the optimizer narrows the tube to keep the margin
    pi = 2.0 * tr.node_values(res.x, "u")[:, 0] + tr.node_values(res.x, "u_aux")[:, 0]
    assert np.max(np.abs(pi)) <= 15.0 + 1e-7


def test_output_error_gain_bounds_the_output_inside_the_tube(two_mass, rng):
    """|y - y*| <= sqrt(2 kappa c) on {H_d <= c}, tight for the two-mass system's quadratic V_d."""
    d = two_mass.design
    r = np.array([1.2])
    kappa = d.output_error_gain(r)[0]
    assert kappa == pytest.approx(1.0 / 6.0)
    qs = d.q_star(r)
    c = 0.5
    worst = 0.0
    for _ in range(400):
        v = rng.normal(size=2)
        lo_, hi_ = 0.0, 5.0  # bisect the ray q* + s v to the level set H_d = c (p = 0)
        for _ in range(80):
            mid = 0.5 * (lo_ + hi_)
            if d.H_d(np.concatenate([qs + mid * v, [0.0, 0.0]]), r=r) < c:
                lo_ = mid
            else:
                hi_ = mid
        worst = max(worst, abs((qs + lo_ * v)[1] - r[0]))
    bound = np.sqrt(2 * kappa * c)
    assert worst <= bound + 1e-9
    assert worst >= 0.99 * bound  # and it is attained (up to the sampling of directions)


def test_supervisor_gains_must_match_the_predicted_policy(two_mass):
    ff = two_mass_feedforward(two_mass.model)
    ctrl = RTIController(two_mass_p3(two_mass.design, N=N, prediction="policy", k_m=2.0, k_a=1.0))
    with pytest.raises(ValueError, match="predicts"):
        Supervisor(ff, ctrl, SupervisorSettings(tolerance=0.12, k_m=1.0, k_a=1.0))
    Supervisor(ff, ctrl, SupervisorSettings(tolerance=0.12, k_m=2.0, k_a=1.0))


def test_coupled_settings_validate(two_mass):
    with pytest.raises(ValueError, match="prediction"):
        two_mass_p3(two_mass.design, prediction="closed")
    with pytest.raises(ValueError, match="y_limits"):
        two_mass_p3(two_mass.design, y_limits=(1.0, 0.0))
    with pytest.raises(ValueError, match="u_max"):
        two_mass_p3(two_mass.design, u_max=0.0)
    with pytest.raises(ValueError, match="tracking_Q"):
        two_mass_p3(two_mass.design, tracking_Q=-1.0)


# ----------------------------------------------------------------- elastic (soft) tightened limits
COUPLED = dict(prediction="policy", k_m=2.0, k_a=1.0, tracking_Q=100.0, terminal="soft", u_max=15.0)


def _tube_centre(tr):  # type: ignore[no-untyped-def]
    """y* = y(q*(r_i)) at every node: the output at the ancillary controller's target."""
    d = tr.design
    return np.array([d.q_star(r)[1] for r in tr.reference_window])


def _upper_excess(tr, x, kappa, hi, eta=1e-6):  # type: ignore[no-untyped-def]
    y = _tube_centre(tr)[1:]
    c = tr.node_values(x, "c")[1:, 0]
    c_pos = 0.5 * (c + np.sqrt(c**2 + eta**2))
    return float(np.max(y + np.sqrt(2 * kappa * c_pos + eta**2) - hi))


def test_elastic_limits_converge_to_the_hard_ones_as_the_weight_grows(two_mass):
    """A quadratic penalty W s^2 h: the active limit is exceeded by ~ multiplier / (W h), i.e. ~1/W."""
    lo, hi = 0.2, 2.2
    kappa = two_mass.design.output_error_gain()[0]
    tr_h, hard = solve(two_mass.design, y_limits=(lo, hi), **COUPLED)
    assert _upper_excess(tr_h, hard.x, kappa, hi) == pytest.approx(0.0, abs=1e-6)  # active, and held
    excess = []
    for W in (1e3, 1e5):
        tr, res = solve(two_mass.design, y_limits=(lo, hi), limit_weight=W, **COUPLED)
        ex = _upper_excess(tr, res.x, kappa, hi)
        s = tr.node_values(res.x, "s_y")[:, 0]
        assert s.min() >= -1e-8 and s.max() == pytest.approx(ex, rel=1e-3)  # the slack is the excess
        excess.append(ex)
    assert excess[0] > 0.0 and 50.0 < excess[0] / excess[1] < 200.0
    y_hard = tr_h.node_values(hard.x, "q")[:, 1]
    assert np.max(np.abs(tr.node_values(res.x, "q")[:, 1] - y_hard)) < 1e-3


def test_elastic_limits_keep_the_first_qp_feasible_when_the_tube_is_too_wide(two_mass):
    """c_0 = 0.3 J gives a margin sqrt(2 c / 6) = 0.32 m > the half-width 0.1 m of (0.9, 1.1):
    the hard tightened QP is infeasible, the elastic one is solved."""
    from rti_tube.control.qp_iteration import QPIteration
    from rti_tube.qp.backend import QPStatus

    statuses = {}
    for W in (None, 1e4):
        tr = transcribe(two_mass_p3(two_mass.design, N=N, y_limits=(0.9, 1.1), limit_weight=W, **COUPLED))
        tr.set_state(X0_TM)
        tr.set_tube_width(0.3)
        eng = QPIteration(tr)
        eng.setup(tr.guess(X0_TM, U7, c0=0.3))
        statuses[W] = eng.solve(None).status
    assert statuses[None] is QPStatus.PRIMAL_INFEASIBLE
    assert statuses[1e4] is QPStatus.SOLVED


def test_tightening_margin_is_defined_at_a_slightly_negative_width(two_mass):
    tr = transcribe(two_mass_p3(two_mass.design, N=N, y_limits=(0.2, 2.2), **COUPLED))
    x = tr.guess(X0_TM, U7, c0=0.3)
    x[tr.var.index("c")[:, 0]] = -1e-5   # what an inexact QP step can leave
    g, J = tr.nlp.constraints(x, jac=True)
    assert np.all(np.isfinite(g)) and np.all(np.isfinite(J))


def test_p2_output_and_input_limits_hold_on_the_plan(two_mass):
    from engine_problems import two_mass_p2

    lo, hi = 0.95, 1.02
    tr = transcribe(two_mass_p2(two_mass.model, N=N, terminal="soft", y_limits=(lo, hi), u_max=9.0))
    tr.set_state(X0_TM)
    res = solve_sqp(tr, tr.guess(X0_TM, U7))
    y = tr.node_values(res.x, "q")[1:, 1]
    u = tr.node_values(res.x, "u")[:, 0]
    assert np.all(y <= hi + 1e-6) and np.all(y >= lo - 1e-6)
    assert np.max(np.abs(u)) <= 9.0 + 1e-6
    assert max(np.max(y) - hi, np.max(np.abs(u)) - 9.0) > -1e-4   # and a limit is active
    # the same problem without limits leaves them
    tr0 = transcribe(two_mass_p2(two_mass.model, N=N, terminal="soft"))
    tr0.set_state(X0_TM)
    r0 = solve_sqp(tr0, tr0.guess(X0_TM, U7))
    y0, u0 = tr0.node_values(r0.x, "q")[1:, 1], tr0.node_values(r0.x, "u")[:, 0]
    assert np.max(y0) > hi + 1e-3 or np.min(y0) < lo - 1e-3 or np.max(np.abs(u0)) > 9.0 + 1e-3


def test_limit_settings_validate(two_mass):
    from engine_problems import two_mass_p2

    with pytest.raises(ValueError, match="limit_weight"):
        two_mass_p3(two_mass.design, limit_weight=1e3)          # elastic without limits
    with pytest.raises(ValueError, match="limit_weight"):
        two_mass_p3(two_mass.design, y_limits=(0.0, 2.0), limit_weight=-1.0)
    with pytest.raises(ValueError, match="y_limits"):
        two_mass_p2(two_mass.model, y_limits=(2.0, 1.0))
    with pytest.raises(ValueError, match="u_max"):
        two_mass_p2(two_mass.model, u_max=-1.0)


def test_scenario_limits_reach_every_mpc_with_the_scenario_gains():
    from rti_tube.errors import SettingsError
    from rti_tube.studies.experiment import build, make_controller
    from rti_tube.studies.scenarios import get_scenario

    sc = get_scenario("inertia_wheel").with_(u_max=0.2, y_limits=(0.0, 0.102), limit_weight=1e4, terminal="soft")
    st = build(sc)
    for kind in ("p2", "p3", "p3_fixed_alpha", "p3_coupled", "p3_tube"):
        tr = make_controller(st, kind).tr
        assert "s_y" in tr.var and tr.problem.u_max == 0.2 and tr.problem.terminal == "soft"
        assert ("y_tight" if kind not in ("p2", "p3_tube") else "y_lim") in tr.nlp.rows
        if kind != "p2":
            assert (tr.problem.k_m, tr.problem.k_a) == (sc.k_m, sc.k_a) == (1.25, 0.25)
    for bad in (dict(y_limits=(1.0, 0.0)), dict(u_max=-1.0), dict(limit_weight=0.0), dict(terminal="none")):
        with pytest.raises(SettingsError):
            sc.with_(**bad)


def test_supervisor_refuses_other_gains_when_the_input_limit_uses_them(two_mass):
    ff = two_mass_feedforward(two_mass.model)
    ctrl = RTIController(two_mass_p3(two_mass.design, N=N, k_m=1.0, k_a=0.0, u_max=15.0))
    with pytest.raises(ValueError, match="predicts"):
        Supervisor(ff, ctrl, SupervisorSettings(tolerance=0.12, k_m=1.0, k_a=1.0))
    Supervisor(ff, ctrl, SupervisorSettings(tolerance=0.12, k_m=1.0, k_a=0.0))
