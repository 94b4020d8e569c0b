"""The tangential predictor (decision T8): its gain against finite differences of exact QP solutions, its
active-set bookkeeping, and the controller's feedback through it against an accurate feedback solve."""

from __future__ import annotations

import dataclasses

import numpy as np
import osqp
import pytest
import scipy.sparse as sps

from rti_tube.control.rti import RTIStatus
from rti_tube.control.rti_settings import PresolveSettings, RTISettings
from rti_tube.errors import SettingsError
from rti_tube.qp.predictor import TangentialPredictor, _active_rows_into

BIG = 1e20


def _qp(rng: np.random.Generator):  # type: ignore[no-untyped-def]
    """``min 1/2 z'Pz + q'z`` with 3 equality rows (the 'initial state', rows 0-2), one more equality and
    4 inequalities, one of which is active at the solution (row 4: ``z_5 <= -0.1``, pushed against it by q)."""
    n = 8
    M = rng.standard_normal((n, n))
    Pf = M @ M.T + n * np.eye(n)
    A = np.zeros((8, n))
    A[0, 0] = A[1, 1] = A[2, 2] = 1.0            # "initial state" rows
    A[3] = rng.standard_normal(n)                # another equality (dynamics-like)
    A[4, 5] = 1.0                                # z_5 <= -0.1: active (q pushes z_5 up)
    A[5:] = rng.standard_normal((3, n))          # loose inequalities
    q = rng.standard_normal(n)
    q[5] = -50.0
    b = np.array([0.3, -0.2, 0.1])
    l = np.r_[b, 0.5, -BIG, -BIG, -BIG, -BIG]
    u = np.r_[b, 0.5, -0.1, BIG, BIG, BIG]
    return sps.csc_matrix(np.triu(Pf)), q, sps.csc_matrix(A), l, u


def _solve(P, q, A, l, u):  # type: ignore[no-untyped-def]
    s = osqp.OSQP()
    s.setup(P=P, q=q, A=A, l=np.maximum(l, -1e30), u=np.minimum(u, 1e30), eps_abs=1e-12, eps_rel=1e-12,
            max_iter=100000, polishing=True, verbose=False)
    r = s.solve(raise_error=True)
    assert r.info.status_val == 1, r.info.status      # solved
    return np.array(r.x), np.array(r.y)


def test_gain_is_the_derivative_of_the_exact_solution(rng) -> None:
    """``G = d u / d b`` of the first 'input' (z_6, z_7 scaled by D) to the three equality rows (scaled by E),
    against central differences of QP solutions solved to 1e-12, with the active inequality in the KKT
    system; without it (the equality rows alone) the gain is another one."""
    P, q, A, l, u = _qp(rng)
    rows = np.array([0, 1, 2])
    u_cols = np.array([6, 7])
    D = np.array([2.0, 0.5])
    E = np.array([1.0, 3.0, 0.25])
    z, y = _solve(P, q, A, l, u)
    assert y[4] > 1e-6                                   # the inequality is active at the solution
    tp = TangentialPredictor(P, A, u_cols, rows, D, E)
    assert not tp.observe(l, u, y, BIG, version=0)       # no gain yet
    assert tp.observed.tolist() == [True, True, True, True, True, False, False, False]
    assert tp.compute(P.data, A.data, tp.observed, version=0)
    assert tp.observe(l, u, y, BIG, version=0) and not tp.observe(l, u, y, BIG, version=1)
    # G maps a change of the physical bound (the row's value is E times it) to the physical input D z
    G_expected = D[:, None] * np.array([[(_solve(P, q, A, *_bump(l, u, j, 1e-5))[0][c]
                                          - _solve(P, q, A, *_bump(l, u, j, -1e-5))[0][c]) / 2e-5 for j in range(3)]
                                        for c in u_cols]) * E[None, :]   # d(row) = E d(physical)
    np.testing.assert_allclose(tp.G, G_expected, rtol=1e-5, atol=1e-7)
    assert tp.residual < 1e-9
    eq_only = TangentialPredictor(P, A, u_cols, rows, D, E)
    eq_only.observe(l, u, np.zeros_like(y), BIG, version=0)
    assert eq_only.compute(P.data, A.data, eq_only.observed, version=0)
    assert np.max(np.abs(eq_only.G - tp.G)) > 1e-3 * np.max(np.abs(tp.G))


def test_the_fixed_pattern_ldl_and_the_lu_give_the_same_gain(rng, monkeypatch) -> None:
    """The first-choice factorization (the LDL^T on the pattern of all rows, T9) and the fallback (a sparse
    LU of the active rows' matrix) give the same gain; with the fallback off, a failing LDL^T gives none."""
    P, q, A, l, u = _qp(rng)
    z, y = _solve(P, q, A, l, u)
    args = (P, A, np.array([6, 7]), np.array([0, 1, 2]), np.array([2.0, 0.5]), np.array([1.0, 3.0, 0.25]))
    a = TangentialPredictor(*args)
    a.observe(l, u, y, BIG, version=0)
    assert a.compute(P.data, A.data, a.observed, version=0) and a.method == "ldl" and a.t_expected > 0.0
    b = TangentialPredictor(*args)
    b._ldl_failed = True            # as if its pattern could not be built
    b.observe(l, u, y, BIG, version=0)
    assert b.compute(P.data, A.data, b.observed, version=0) and b.method == "lu"
    np.testing.assert_allclose(a.G, b.G, rtol=1e-9, atol=1e-12)
    c = TangentialPredictor(*args)
    c.observe(l, u, y, BIG, version=0)
    monkeypatch.setattr(TangentialPredictor, "_compute_ldl", lambda self, *a: None)
    assert not c.compute(P.data, A.data, c.observed, version=0, lu_fallback=False) and c.active is None
    assert c.method == ""
    assert c.compute(P.data, A.data, c.observed, version=0) and c.method == "lu"
    np.testing.assert_allclose(c.G, b.G, rtol=0, atol=0)


def test_a_gain_whose_solves_do_not_converge_is_refused(rng, monkeypatch) -> None:
    """Neither path returns a gain whose refined residual is above the acceptance (a nearly singular
    active set gives no gain rather than a wrong one); the gain held before stays."""
    import rti_tube.qp.predictor as PR

    P, q, A, l, u = _qp(rng)
    z, y = _solve(P, q, A, l, u)
    tp = TangentialPredictor(P, A, np.array([6, 7]), np.array([0, 1, 2]), np.array([2.0, 0.5]), np.ones(3))
    tp.observe(l, u, y, BIG, version=0)
    assert tp.compute(P.data, A.data, tp.observed, version=0)
    G = tp.G.copy()
    monkeypatch.setattr(PR, "_ACCEPTED", -1.0)
    monkeypatch.setattr(PR, "_REFINED", -1.0)
    assert not tp.compute(P.data, A.data, tp.observed, version=1) and tp.active is None and tp.method == ""
    np.testing.assert_array_equal(tp.G, G)


def _bump(l, u, j, d):  # type: ignore[no-untyped-def]
    l2, u2 = l.copy(), u.copy()
    l2[j] += d
    u2[j] += d
    return l2, u2


def test_compute_refuses_an_inactive_feedback_row_and_non_finite_matrices(rng) -> None:
    P, q, A, l, u = _qp(rng)
    tp = TangentialPredictor(P, A, np.array([6]), np.array([0, 5]), np.ones(1), np.ones(2))
    tp.observe(l, u, np.zeros(8), BIG, version=0)
    assert not tp.compute(P.data, A.data, tp.observed, version=0) and tp.active is None   # row 5 is not active
    tp = TangentialPredictor(P, A, np.array([6]), np.array([0]), np.ones(1), np.ones(1))
    bad = P.data.copy()
    bad[0] = np.nan
    assert not tp.compute(bad, A.data, tp.observed | True, version=0) and tp.active is None


def test_the_compiled_active_set_is_the_numpy_rule(rng) -> None:
    m = 200
    l = rng.choice([-BIG, -1.0, 0.0, 2.0], m)
    u = np.where(rng.random(m) < 0.3, l, rng.choice([BIG, 3.0], m))
    u = np.maximum(u, l)
    y = rng.choice([-1.0, 0.0, 0.0, 1.0], m)
    ref = rng.random(m) < 0.5
    out = np.zeros(m, dtype=bool)
    same = _active_rows_into(l, u, y, BIG, ref, out)
    expect = ((l == u) & (np.abs(l) < BIG)) | ((y > 0) & (u < BIG)) | ((y < 0) & (l > -BIG))
    assert out.tolist() == expect.tolist() and same == bool(np.array_equal(expect, ref))
    assert _active_rows_into(l, u, y, BIG, expect.copy(), out)


@pytest.mark.parametrize("kwargs, name", [({"feedback": "tangent"}, "feedback"), ({"stale_gain": "keep"}, "stale_gain")])
def test_presolve_settings_name_a_bad_field(kwargs, name) -> None:
    with pytest.raises(SettingsError, match=f"`{name}`"):
        PresolveSettings(**kwargs)


def test_realtime_preset_uses_the_predictor_and_can_leave_it() -> None:
    st = RTISettings.realtime(1.25e-3)
    assert st.presolve == PresolveSettings(max_iter=3, feedback="predictor", stale_gain="hold")
    assert RTISettings.realtime(1.25e-3, min_iter=4).presolve.max_iter == 4   # type: ignore[union-attr]
    assert RTISettings.realtime(1.25e-3, predictor=False).presolve is None
    with pytest.raises(SettingsError, match="`predictor`"):
        RTISettings.realtime(1.25e-3, predictor="yes")  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def printed_setup():  # type: ignore[no-untyped-def]
    from rti_tube.studies.experiment import build
    from rti_tube.studies.scenarios import get_scenario

    sc = get_scenario("inertia_wheel_printed")
    return sc, build(sc)


def _accurate(presolve: PresolveSettings) -> RTISettings:
    from rti_tube.qp.settings import OSQPSettings

    base = RTISettings()
    # polished, at 1e-9: ADMM alone at 1e-10 ran into max_iter on one of these QPs (numpy 2.4, scipy 1.17) and
    # returned an input 0.08 away from the converged one, and polished at 1e-10 it ran into max_iter again once
    # the QP gained the recovery window's rows (switched off: zeros in the pattern, a change of rounding only);
    # at 1e-9 both solves converge in under 4000 iterations and the two inputs agree to 2e-8. The reference
    # must be a solved QP (checked in the test)
    osq = OSQPSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=200000, adaptive_rho=True, polishing=True)
    return dataclasses.replace(base, solver=dataclasses.replace(base.solver, osqp=osq), presolve=presolve)


@pytest.mark.slow
def test_predictor_feedback_equals_an_accurate_feedback_solve(printed_setup) -> None:
    """The literal P3 (121 nodes, the tube's alpha at its bound: active inequality rows). With the presolve
    solved accurately at a prediction and a measured state near it, the predicted input equals the input of
    an accurate feedback solve at the measured state (the solution map is affine on the active set)."""
    from rti_tube.studies.experiment import wire

    sc, setup = printed_setup
    ctrls = {fb: wire(setup, "p3", mpc_always=True, k_m=1.0, k_a=0.0,
                      rti_settings=_accurate(PresolveSettings(feedback=fb))).supervisor.ctrl
             for fb in ("solve", "predictor")}
    x0 = np.asarray(sc.x0, dtype=np.float64)
    for scale in (1e-5, 1e-3):
        us = {}
        for fb, c in ctrls.items():
            c.reset(x0, 0.0, U=setup.feedforward.window(0, c.tr.N), dtil=np.zeros(c.tr.model.n))
            c.feedback(x0, 0.0)
            xp = np.r_[c.tr.node_values(c.plan, "q")[1], c.tr.node_values(c.plan, "dq")[1]]
            dx = scale * (np.abs(xp) + 1e-2) * np.random.default_rng(7).standard_normal(xp.shape)
            c.prepare(sc.h, x_pred=xp)
            us[fb] = np.array(c.feedback(xp + dx, sc.h))
            assert c.log.status[-1] == RTIStatus.OK, (fb, scale, RTIStatus(int(c.log.status[-1])))
        cp = ctrls["predictor"]
        assert cp.log.qp_iter[-1] == 0 and cp.predictor_ticks >= 1       # no feedback solve
        assert cp.predictor is not None and int(cp.predictor.active.sum()) > cp.tr.nlp.n_con // 2
        np.testing.assert_allclose(us["predictor"], us["solve"], rtol=0, atol=1e-6 * max(1.0, np.abs(us["solve"]).max()))


@pytest.mark.slow
def test_realtime_loop_feedback_solves_no_qp_and_tracks_as_the_feedback_solve() -> None:
    """The default inertia-wheel loop at 40 nodes, the MPC at every tick, on a virtual clock at the floor of
    iterations: with the predictor every tick embeds the sample without a QP solve
    (``qp_iter == 0``, the presolve's 3 iterations), and the closed loop tracks as with the feedback solve
    (measured: max |e| 1.0565e-4 against 1.0931e-4 rad; 1.0902e-4 before the priming prepared tick 0 again)."""
    import rti_tube as rt
    from rti_tube.studies.experiment import build
    from rti_tube.studies.realtime import run_realtime
    from rti_tube.studies.scenarios import get_scenario

    sc = dataclasses.replace(get_scenario("inertia_wheel"), N_receding=40)
    setup = build(sc)
    out = {}
    for pred in (False, True):
        st = RTISettings.realtime(sc.h, predictor=pred)
        st = dataclasses.replace(st, budget=dataclasses.replace(st.budget, tick=1e-9))   # type: ignore[arg-type]
        vc = rt.VirtualClock(step=1e-6)
        res, sup = run_realtime(sc, "p3_tube", settings=rt.FixedRateSettings(period=sc.h, prepare_ahead=True),
                                setup=setup, rti_settings=st, clock=vc, sleep=vc.sleep, prime=True, mpc_always=True)
        assert res.stop_reason is None and res.summary.qp_failures == 0
        out[pred] = (float(np.nanmax(np.abs(sup.log.e[: sup.log.n]))), sup.ctrl)
    e_solve, _ = out[False]
    e_pred, c = out[True]
    lg = c.log
    # every paced tick, tick 0 included (the priming prepared it again with its state as the prediction)
    k = sc.n_intervals
    assert c.predictor_ticks == k                        # the paced run (run_realtime counts it alone)
    assert np.all(lg.qp_iter[-k:] == 0) and np.all(lg.presolve_iter[-k:] == 3)
    assert e_pred <= 1.02 * e_solve        # not worse than the feedback solve by more than 2 %


@pytest.mark.slow
@pytest.mark.parametrize("stale", ["hold", "solve"])
def test_a_stale_gain_is_held_or_replaced_by_a_feedback_solve(stale: str) -> None:
    """A matrix refreshed at every tick (``refresh_every=1``) makes the gain stale at every tick, and the floor
    budget never lets it be recomputed: ``"hold"`` keeps predicting with it, ``"solve"`` solves the feedback QP.
    A restart of the controller keeps the gain (no new factorization)."""
    import rti_tube as rt
    from rti_tube.studies.experiment import build
    from rti_tube.studies.realtime import run_realtime
    from rti_tube.studies.scenarios import get_scenario

    sc = dataclasses.replace(get_scenario("inertia_wheel"), N_receding=12)
    setup = build(sc)
    st = RTISettings.realtime(sc.h)
    st = dataclasses.replace(st, budget=dataclasses.replace(st.budget, tick=1e-9),  # type: ignore[arg-type]
                             presolve=dataclasses.replace(st.presolve, stale_gain=stale),  # type: ignore[arg-type]
                             iteration=dataclasses.replace(st.iteration, frozen_jacobian=rt.FrozenJacobian(refresh_every=1)))
    vc = rt.VirtualClock(step=1e-6)
    res, sup = run_realtime(sc, "p3_tube", settings=rt.FixedRateSettings(period=sc.h, prepare_ahead=True), ticks=30,
                            setup=setup, rti_settings=st, clock=vc, sleep=vc.sleep, prime=True, mpc_always=True)
    c = sup.ctrl
    assert res.summary.qp_failures == 0 and c.predictor_stale >= 28
    lg = c.log
    if stale == "hold":
        assert c.predictor_ticks >= 28 and np.all(lg.qp_iter[-28:] == 0)   # (the last preparation has no feedback)
    else:
        assert c.predictor_ticks == 0 and np.all(lg.qp_iter[-28:] > 0)
    n = c.predictor.computations  # type: ignore[union-attr]
    c.reset(np.asarray(sc.x0, dtype=np.float64), 0.0, U=setup.feedforward.window(0, c.tr.N), dtil=np.zeros(c.tr.model.n))
    assert c.predictor.computations == n  # type: ignore[union-attr]


def test_a_preparation_without_its_feedback_leaves_the_plan_and_the_predictor_unarmed() -> None:
    """The presolve's solution becomes the plan only in the feedback that uses it: a tick prepared with a
    prediction and then skipped leaves the plan of the last feedback (the next preparation shifts it by the
    ticks elapsed), and a preparation without a prediction disarms the predictor (found by a stall on the
    literal P3, where a skipped tick made the next preparation shift an already shifted plan)."""
    import rti_tube as rt
    from rti_tube.studies.experiment import build, wire
    from rti_tube.studies.scenarios import get_scenario

    sc = dataclasses.replace(get_scenario("inertia_wheel"), N_receding=12)
    setup = build(sc)
    st = RTISettings.realtime(sc.h)
    st = dataclasses.replace(st, budget=dataclasses.replace(st.budget, tick=1e-9))  # type: ignore[arg-type]
    c = wire(setup, "p3_tube", mpc_always=True, rti_settings=st).supervisor.ctrl
    assert c is not None
    x0 = np.asarray(sc.x0, dtype=np.float64)
    c.reset(x0, 0.0, U=setup.feedforward.window(0, c.tr.N), dtil=np.zeros(c.tr.model.n))
    c.feedback(x0, 0.0)
    plan = np.array(c.plan)
    xp = np.r_[c.tr.node_values(c.plan, "q")[1], c.tr.node_values(c.plan, "dq")[1]]
    c.prepare(sc.h, x_pred=xp)
    assert c._pred_ready and np.array_equal(np.array(c.plan), plan)   # armed; the plan is still tick 0's
    c.prepare(3 * sc.h)                                                # ticks 1 and 2 skipped, no prediction
    assert not c._pred_ready
    # the linearization point is tick 0's plan moved by three nodes (not the presolve of tick 1 moved by three)
    tr = c.tr
    q0, q3 = tr.node_values(plan, "q"), tr.node_values(c._xbar, "q")
    np.testing.assert_array_equal(q3[: tr.N - 3], q0[3:])
    c.feedback(xp, 3 * sc.h)
    assert c.log.qp_iter[-1] > 0 and c.status is not rt.RTIStatus.FAILED   # a feedback solve
