"""Sect. 5.2 closed loops (the whole 0.15 s horizon is only 120 cheap ticks).

* The printed tuning falls within a few ticks of the first MPC activation (E14, E18).
* The working tuning (the ancillary law in the loop, k_m = 1.25, k_a = 0.25, receding 8 nodes; F4)
  with the sampled-tube P3 keeps the pendulum up and q2 within 0.0015 rad after the MPC phase, for
  Fig. 9's and the larger-angle initial states; during the MPC phase the error reaches 1.2-1.5x
  the tolerance (Algorithm 1 switches the MPC on once it is exceeded).
* The literal P3 predicts with the MPC input alone: with the law in the loop it does not track.
* Why no ancillary action can be kept: balancing the pendulum spins the wheel away (physics).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from paper_runs import run

from rti_tube.studies.reproduce import iwp_linear_analysis, iwp_physics
from rti_tube.studies.scenarios import get_scenario

pytestmark = pytest.mark.paper

TOL = 0.0015  # rad (Sect. 5.2.1)


@pytest.mark.parametrize("name", ["inertia_wheel_printed", "inertia_wheel_q1_02_printed", "inertia_wheel_q1_1_printed"])
def test_printed_tuning_diverges_right_after_the_mpc_switches_on(name: str) -> None:
    res = run(name)
    m = res.metrics
    assert not m["finished"]
    assert m["diverged_at_s"] is not None and m["diverged_at_s"] < get_scenario(name).tf
    t_on = m["mpc_windows_s"][0][0]
    assert m["diverged_at_s"] - t_on <= 4 * get_scenario(name).h   # within a few ticks
    assert m["max_abs_input"] > 100.0                                 # N m, vs ~0.1 N m of the feed-forward


@pytest.mark.parametrize("name,q1_min,off_at_end", [("inertia_wheel", None, True), ("inertia_wheel_q1_02", 0.2, True),
                                                     ("inertia_wheel_q1_1", 1.0, True)])
def test_working_tuning_keeps_the_pendulum_up_and_q2_within_tolerance_after_the_mpc(name: str, q1_min: float | None,
                                                                                    off_at_end: bool) -> None:
    """The sampled-tube P3 (F3) with the working tuning (F4), its effort measured from the feed-forward (D7).
    Measured max |e| 0.00147 / 0.00121 / 0.00125 rad, each inside the paper's 0.0015, and the MPC off at the end;
    with the paper's R u^2 Fig. 12's start ends at 0.00192 rad with the MPC still on (docs/decisions.md D7)."""
    res = run(name, "p3_tube")
    m = res.metrics
    assert m["finished"]
    assert np.all(np.isfinite(res.log["u_plant"]))
    assert m["max_abs_input"] < 1.0                                   # N m
    q1 = res.x[:, 0]
    assert np.max(np.abs(q1)) < math.pi / 2
    if q1_min is not None:                                            # Figs. 11, 12: q1 stays in the nonlinear range
        assert np.min(q1) >= q1_min
    assert m["mpc_ticks"] >= 1
    assert m["mpc_on_at_end"] is not off_at_end
    if off_at_end:
        assert m["max_abs_error_after_mpc"] <= TOL
    assert m["max_abs_error"] < 1.6 * TOL                             # never far outside the band


def test_feedforward_alone_leaves_the_tolerance() -> None:
    m = run("inertia_wheel", "ff").metrics
    assert m["finished"] and m["mpc_ticks"] == 0
    assert m["max_abs_error"] > TOL


def test_tracking_q2_lets_the_disturbance_push_the_pendulum_over() -> None:
    """While q2 tracks, q1'' ~ -delta1/I1 = -18 rad/s^2: q1 ends near -0.19 rad (still up at t_f)."""
    ph = iwp_physics()
    assert ph["pendulum_accel_when_q2_tracks_at_q1_0"] == pytest.approx(-18.0, rel=1e-6)
    res = run("inertia_wheel")
    q1_end, dq1_0 = res.x[-1, 0], res.x[0, 2]
    tf = get_scenario("inertia_wheel").tf
    predicted = dq1_0 * tf + 0.5 * ph["pendulum_accel_when_q2_tracks_at_q1_0"] * tf**2
    assert q1_end == pytest.approx(predicted, abs=0.02)


def test_holding_the_pendulum_spins_the_wheel_out_of_the_band_within_a_few_ticks() -> None:
    ph = iwp_physics()
    assert ph["wheel_accel_to_hold_q1_at_0"] == pytest.approx(-ph["delta_force_1"] / 2.495e-3)
    assert ph["time_to_leave_tolerance_s"] < 5 * ph["h"]
    # and an active ancillary law (right sign, damping small enough for the hold) indeed loses q2: within a
    # few ticks of the MPC's activation (0.085 s; the feed-forward alone now stays in the band until then,
    # T1) q2 is an order of magnitude outside the band, before the pendulum falls
    res = run("inertia_wheel_printed", k_a=4.0, k_v=0.001, tf=0.1, n_intervals=80)
    t_on = res.metrics["mpc_windows_s"][0][0]
    k_on = int(round(t_on / ph["h"]))
    e = np.abs(res.y_ref[:, 0] - res.x[:, 1])
    assert np.all(e[:k_on] <= TOL)
    assert np.nanmax(e[k_on: k_on + 5]) > 10 * TOL


def test_ancillary_law_is_zoh_unstable_with_the_printed_gains_and_stable_for_small_k_v() -> None:
    lin = {(r["k_v"], r["k_a"]): r for r in iwp_linear_analysis(k_vs=(0.8, 0.001), k_as=(-4.0, 4.0), n_subs=(1, 40))["rows"]}
    assert lin[(0.8, -4.0)]["amplification_per_tick"]["1"] > 10        # printed: ZOH unstable
    assert lin[(0.8, -4.0)]["amplification_per_tick"]["40"] > 10       # and an inner loop does not help (k_a < 0)
    assert lin[(0.8, -4.0)]["max_re_continuous"] > 1e4                 # anti-damping, E18
    assert lin[(0.8, 4.0)]["amplification_per_tick"]["40"] < 1.01      # sign flipped + inner loop: ~continuous
    assert lin[(0.001, 4.0)]["amplification_per_tick"]["1"] < 1.0      # or a small k_v under ZOH at h


def test_dynamic_and_fixed_alpha_p3_work_without_the_law_and_not_with_it() -> None:
    """With k_a = 0 (the former working tuning) the tube does not reach the plant and both literal variants
    track (Fig. 10); with the law in the loop (k_a = 0.25) their plan, driven by the MPC input alone, misses
    the law's action (A6) and they do not (measured max |e| 0.047 and 0.041 rad)."""
    for ctrl in ("p3", "p3_fixed_alpha"):
        m = run("inertia_wheel", ctrl, k_m=1.0, k_a=0.0).metrics
        assert m["finished"] and m["max_abs_error_after_mpc"] <= TOL
        m = run("inertia_wheel", ctrl).metrics
        assert m["finished"] and m["max_abs_error"] > 10 * TOL
