"""Sect. 5.1 closed loops, shortened to 12 s: tracking, MPC activity, finite inputs, literal-P3 facts.

Each test runs a scenario of :mod:`rti_tube.studies.scenarios` with the paper's grid step (h = 0.25 s)
over the first 12 s, which contain the reference's rise and (for the pulse) its first edge.
The assertions are the reproduction's claims (docs/reproduction.md), in their shortened form.

Since the transcription models the held input (T1), the feed-forward alone tracks the smooth
references within the paper's 0.12 m even on the b = 9 plant (max 0.091 m, against 0.124 m with
the earlier first-order-hold transcription), so Algorithm 1 never switches the MPC on there. The
tests of the MPC phase use ``TIGHT = 0.08`` m, below the feed-forward's error.
"""

from __future__ import annotations

import numpy as np
import pytest
from paper_runs import TWO_MASS_SHORT, errors, first_above, run

from rti_tube.studies.experiment import build
from rti_tube.studies.scenarios import get_scenario

pytestmark = pytest.mark.paper

TOL = 0.12  # m (Sect. 5.1.1)
TIGHT = 0.08  # m: below the feed-forward's own 0.091 m on the b = 9 plant, so the MPC switches on


def _common(res, *, mpc_expected: bool, tol: float = TOL) -> dict:
    m = res.metrics
    assert m["finished"], m
    assert np.all(np.isfinite(res.log["u_plant"])), "inputs must stay finite"
    assert np.all(np.isfinite(res.x))
    if mpc_expected:
        assert m["mpc_ticks"] >= 1, "Algorithm 1 should have switched the MPC on"
        assert not m["mpc_on_at_end"]
        assert m["max_abs_error_after_mpc"] is not None and m["max_abs_error_after_mpc"] <= tol
    return m


@pytest.mark.parametrize("name, tol", [("two_mass_paper", TIGHT), ("two_mass_pulse", TOL), ("two_mass_nonlinear", TIGHT)])
def test_p3_switches_on_where_the_feedforward_leaves_the_tolerance(name: str, tol: float) -> None:
    """Algorithm 1: the MPC's first tick is the first sample with |e| > tol under the feed-forward."""
    ff = run(name, "ff", tolerance=tol, **TWO_MASS_SHORT)
    p3 = run(name, "p3", tolerance=tol, **TWO_MASS_SHORT)
    m = _common(p3, mpc_expected=True, tol=tol)
    t_on = first_above(ff, tol)
    assert t_on is not None
    assert m["mpc_windows_s"][0][0] == pytest.approx(t_on)


@pytest.mark.parametrize("name", ["two_mass_paper", "two_mass_nonlinear"])
def test_two_mass_smooth_reference_tracks_within_tolerance_with_the_feedforward_alone(name: str) -> None:
    """The held input is what P1 planned (T1): on the b = 9 plant the feed-forward's error stays below
    0.12 m (0.0907 m two_mass, 0.0909 m nonlinear), so the MPC never switches on. With the earlier
    first-order-hold transcription it reached 0.124 m and the MPC acted for 2 ticks."""
    m = _common(run(name, **TWO_MASS_SHORT), mpc_expected=False)
    assert m["mpc_ticks"] == 0
    assert m["max_abs_error"] < 0.8 * TOL


def test_linear_interpolation_needs_no_mpc() -> None:
    """Fig. 5: with these passage points the feed-forward alone stays within 0.12 m (the paper: six iterations)."""
    res = run("two_mass_linear_interp", **TWO_MASS_SHORT)
    m = _common(res, mpc_expected=False)
    assert m["mpc_ticks"] == 0
    assert m["max_abs_error"] < TOL


def test_pulse_edges_switch_the_mpc_on_and_the_error_returns_within_tolerance() -> None:
    res = run("two_mass_pulse", **TWO_MASS_SHORT)
    m = _common(res, mpc_expected=True)
    # the pulse edge at 6 s is a jump of 0.5 m: it must trigger the MPC
    assert any(a <= 6.0 <= b + 0.25 for a, b in m["mpc_windows_s"])
    assert m["max_abs_error"] > TOL


def test_free_initial_state_of_p1_makes_the_mpc_work_from_the_start() -> None:
    """P1 with a free initial state (the paper's reading) plans from another state than the plant's x0."""
    sc = dict(TWO_MASS_SHORT)
    ff = run("two_mass_free_ic", "ff", **sc)
    p3 = run("two_mass_free_ic", "p3", **sc)
    assert ff.metrics["max_abs_error"] > 1.0           # the plan and the plant disagree from t = 0
    m = _common(p3, mpc_expected=False)
    assert m["mpc_windows_s"][0][0] <= 1.0
    assert m["mpc_ticks"] >= 20
    assert m["max_abs_error"] < 0.5 * ff.metrics["max_abs_error"]


def test_literal_p3_keeps_alpha_at_alpha_min_while_alpha_c_stays_below_k_v() -> None:
    """A7: the literal P3 decouples; alpha* = alpha_min. One RTI step is the exact QP solution (T5), so
    the logged alpha is alpha_min to 1e-6 (it was 0.02-0.044 away with the earlier proximal term and
    the ADMM tolerance; the bound here was 5e-5 on a run where alpha happened to stay close)."""
    sc = get_scenario("two_mass_paper")
    res = run("two_mass_paper", tolerance=TIGHT, **TWO_MASS_SHORT)
    used = res.log["used_mpc"]
    al = res.log["alpha"][used]
    assert al.size >= 1
    np.testing.assert_allclose(al, sc.alpha_min, rtol=0, atol=1e-6)
    k_v = build(sc).design.param("k_v")   # the scenario keeps the design's k_v = 1
    assert k_v == 1.0 and np.all(al * res.log["c"][used] <= k_v)


def test_literal_policy_applies_the_ida_pbc_law() -> None:
    """A8: with k_m = k_a = 1 the applied input is u_ida(x; alpha_1, c) -- the MPC input cancels."""
    res = run("two_mass_paper", tolerance=TIGHT, **TWO_MASS_SHORT)
    used = res.log["used_mpc"]
    assert used.any()
    np.testing.assert_allclose(res.log["u_plant"][used, 0], (res.log["u_aux"] + res.log["u_mpc"])[used, 0],
                               rtol=1e-12, atol=1e-12)


def test_k_m_changes_the_response_once_the_mpc_is_on() -> None:
    """Fig. 4c, d: pi = (k_m - k_a) u + k_a u_ida, so k_m != k_a feeds the MPC input through."""
    base = run("two_mass_paper", tolerance=TIGHT, **TWO_MASS_SHORT)
    other = run("two_mass_paper", k_m=2.0, k_a=1.0, tolerance=TIGHT, **TWO_MASS_SHORT)
    t_on = base.metrics["mpc_windows_s"][0][0]
    k_on = int(round(t_on / 0.25))
    d = np.abs(other.x[:, 1] - base.x[:, 1])
    assert np.max(d[: k_on + 1]) < 1e-9     # identical before the first MPC tick
    assert np.max(d) > 1e-3                 # different after it


def test_p2_depends_on_its_tracking_weight() -> None:
    """P2's Q is not given by the paper; two values give different closed loops (paper-errata 12)."""
    lo = run("two_mass_paper", "p2", p2_Q=1e2, tolerance=TIGHT, **TWO_MASS_SHORT)
    hi = run("two_mass_paper", "p2", p2_Q=1e4, tolerance=TIGHT, **TWO_MASS_SHORT)
    assert lo.metrics["finished"] and hi.metrics["finished"]
    assert hi.metrics["mpc_ticks"] > lo.metrics["mpc_ticks"]
    assert np.all(np.isfinite(hi.log["u_plant"]))


def test_feedforward_floor_on_the_nominal_plant_is_below_the_tolerance() -> None:
    """The feed-forward's own error on the nominal plant b = 7 (paper-errata 12): below 0.12 m, above 0."""
    m = run("two_mass_paper", "ff", plant_params=(), **TWO_MASS_SHORT).metrics
    assert 0.01 < m["max_abs_error"] < TOL


def test_feedforward_on_the_nominal_plant_is_what_p1_planned() -> None:
    """T1: the whole two_mass scenario (30 s), feed-forward alone on the nominal plant (b = 7, no model
    mismatch): its output error is within 1.5x of P1's own planned error, because the plant holds the
    input as P1 modelled it. Measured 0.0228 m against P1's 0.0191 m (x1.19); with the first-order-hold
    transcription 0.1017 m against 0.0198 m (x5.1)."""
    res = run("two_mass_paper", "ff", plant_params=())
    ff = build(get_scenario("two_mass_paper")).feedforward
    planned = float(np.max(np.abs(ff.y[:, 0] - ff.y_ref[:, 0])))
    m = res.metrics
    assert m["finished"] and m["mpc_ticks"] == 0
    assert m["max_abs_error"] <= 1.5 * planned
    # and the plant follows the plan's own output to the integrator's error (test_plan_equals_plant)
    assert np.max(np.abs(res.x[:, 1] - ff.y[:, 0])) < 0.005


def test_dop853_plant_agrees_with_radau() -> None:
    """The two-mass scenarios integrate the plant with DOP853; Radau gives the same states."""
    a = run("two_mass_paper", "ff", tf=5.0, n_intervals=20)
    b = run("two_mass_paper", "ff", tf=5.0, n_intervals=20, plant_integrator="Radau")
    np.testing.assert_allclose(a.x, b.x, atol=1e-7)
    assert np.max(errors(a)) > 0.0
