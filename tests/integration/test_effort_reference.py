"""The sampled tube-MPCs' effort measured from the feed-forward (docs/decisions.md D7, issue 26 item 4).

Under the policy ``pi = k_m u + k_a u_aux``, ``u_aux + u = u_ida(x)``, the feed-forward is not ``u = 0``: the
MPC input that makes the plant receive ``u_ff`` along the feed-forward's own motion is
``u_ref = (u_ff - k_a u_ida(x_ff)) / (k_m - k_a)``. With the paper's ``R u^2`` the plan pays for following the
feed-forward; with ``R (u - u_ref)^2`` only for departing from it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import rti_tube as rt
from engine_problems import H_TM, two_mass_reference
from rti_tube.ancillary.sampled_tube import TubeBounds
from rti_tube.control.feedforward import policy_input_reference
from rti_tube.transcription.problems import Horizon, TubeMPCProblem
from rti_tube.transcription.transcribe import transcribe

ROOT = Path(__file__).resolve().parents[2]


def _problem(system, **kw):  # type: ignore[no-untyped-def]
    base = dict(design=system.design, reference=two_mass_reference(), horizon=Horizon(N=7, h=H_TM), R=0.5,
                tube="sampled", prediction="policy", k_m=2.0, k_a=1.0, tracking_Q=100.0, terminal="soft",
                tube_bounds=TubeBounds(force=(0.107, 0.0)))
    base.update(kw)
    return TubeMPCProblem(**base)


def test_the_effort_rows_are_measured_from_the_reference_of_each_window(two_mass) -> None:  # type: ignore[no-untyped-def]
    """``res_offset`` of node ``i``'s effort row is ``-u_ref[k0 + i]``, the last row past the end; the QP's
    effort residual is ``sqrt(h R) (u_i - u_ref)``; ``None`` keeps the paper's ``R u^2``."""
    K = two_mass_reference().K
    uref = np.linspace(-1.0, 2.0, K).reshape(K, 1)
    tr = transcribe(_problem(two_mass, input_reference=uref))
    rows = tr.nlp.res_rows.index("effort")
    for k0 in (0, 5, K - 3):
        tr.set_window(k0)
        want = -uref[np.minimum(k0 + np.arange(tr.N), K - 1), :]
        assert np.array_equal(tr.nlp.res_offset[rows], want)
    x = np.zeros(tr.var.size)
    x[tr.var.index("u")[:, 0]] = 0.25
    r, _ = tr.nlp.residuals(x)
    k0 = K - 3
    assert np.allclose(r[rows[:, 0]], np.sqrt(H_TM * 0.5) * (0.25 - uref[np.minimum(k0 + np.arange(tr.N), K - 1), 0]),
                       rtol=0, atol=1e-12)
    plain = transcribe(_problem(two_mass))
    plain.set_window(5)
    assert not np.any(plain.nlp.res_offset[plain.nlp.res_rows.index("effort")])
    for bad in (np.zeros((K, 2)), np.full((K, 1), np.nan), np.zeros((0, 1))):
        with pytest.raises(rt.SettingsError, match="input_reference"):
            _problem(two_mass, input_reference=bad)


def test_the_reference_input_makes_the_policy_apply_the_feed_forward(two_mass) -> None:  # type: ignore[no-untyped-def]
    """On the feed-forward's own states the policy with ``u_ref`` hands the plant ``u_ff`` (the law evaluated by the
    design's exact kernel, not the smooth one the function uses), and ``k_m = k_a`` gives zeros."""
    sc = rt.studies.get_scenario("two_mass")
    st = rt.studies.build(sc.with_(tf=5.0, n_intervals=20))
    ff = st.feedforward
    k_m, k_a = 2.0, 1.0
    uref = policy_input_reference(st.design, ff, k_m, k_a)
    d = st.design
    for k in range(0, ff.u.shape[0], 4):
        u_ida = np.asarray(d.u_ida(ff.x[k], r=ff.y_ref[k], dtil=np.zeros(d.model.n)))
        pi = k_m * uref[k] + k_a * (u_ida - uref[k])
        assert np.allclose(pi, ff.u[k], rtol=0, atol=1e-10)
    assert not np.any(policy_input_reference(st.design, ff, 1.0, 1.0))


def test_measured_from_the_feed_forward_the_tube_mpc_tracks_better_than_it_alone() -> None:
    """Campaign ``two_mass_tube`` sample 116 (damper +0.48, an initial offset): the feed-forward alone 25.3 mm;
    the dynamic tube-MPC with the paper's ``R u^2`` 33.7 mm (it pays for following the feed-forward), with the
    effort measured from it below the feed-forward's (both at the first ticks, the MPC on from tick 0)."""
    rt.limit_blas_threads(1)
    from rti_tube.studies import campaign as cp
    from rti_tube.studies.campaign_case import run_case

    spec = cp.load_spec(ROOT / "examples" / "campaigns" / "two_mass_tube.toml")
    zero = dataclasses.replace(spec, overrides=(*spec.overrides, ("effort_reference", "zero")))
    err = {}
    for label, sp in (("default", spec), ("zero", zero)):
        for case in sp.iter_cases():
            if case.sample == 116 and (case.controller == "p3_dynamic" or (label == "default" and case.controller == "ff")):
                row = run_case(case)
                assert not row.get("error") and row["finished"], row
                err[(label, case.controller)] = float(row["max_abs_error"])
            if case.sample > 116:
                break
    ff, own, paper = err[("default", "ff")], err[("default", "p3_dynamic")], err[("zero", "p3_dynamic")]
    assert own <= ff < paper, err
