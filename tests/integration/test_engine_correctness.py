"""The QP of one RTI step against independent computations: dense Newton step, converged SQP, scipy.

Independence: the reference Jacobians and Gauss-Newton Hessians below come from central finite
differences of the NLP's *values* (``SparseNLP.constraints`` / ``residuals``), not from the
kernel Jacobians, the CSC patterns or the scatter maps that the QP assembly uses.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize as so

from engine_problems import X0_TM, rti_at_a_frozen_state, two_mass_feedforward, two_mass_p2, two_mass_p3
from rti_tube.control.qp_iteration import QPIteration
from rti_tube.control.rti import RTIController
from rti_tube.control.sqp import SQPSettings, solve_sqp
from rti_tube.qp.osqp_backend import OSQPSettings
from rti_tube.transcription.nlp import INF
from rti_tube.transcription.problems import Scaling
from rti_tube.transcription.transcribe import transcribe


def fd_jacobian(f, x, eps=1e-6):  # type: ignore[no-untyped-def]
    f0 = f(x)
    J = np.zeros((f0.shape[0], x.shape[0]))
    for j in range(x.shape[0]):
        e = np.zeros_like(x)
        e[j] = eps * max(1.0, abs(x[j]))
        J[:, j] = (f(x + e) - f(x - e)) / (2 * e[j])
    return J


def start(tr, x0, U=None):  # type: ignore[no-untyped-def]
    tr.set_state(x0)
    if tr.kind == "P3":
        tr.set_tube_width(tr.design.H_d(x0, r=tr.reference_window[0]))
    return tr.guess(x0, U)


def dense_step(tr, x, active_extra):  # type: ignore[no-untyped-def]
    """Gauss-Newton SQP step with equality rows plus the given active bound rows, by dense KKT."""
    nlp = tr.nlp
    g = nlp.constraints(x)[0]
    Jg = fd_jacobian(lambda v: nlp.constraints(v)[0], x)
    rho = nlp.residuals(x)[0]
    Jr = fd_jacobian(lambda v: nlp.residuals(v)[0], x)
    H = 2 * Jr.T @ Jr
    grad = 2 * Jr.T @ rho
    eq = nlp.lo == nlp.hi
    rows = np.nonzero(eq | active_extra)[0]
    target = np.where(eq, nlp.lo, np.where(active_extra, np.where(nlp.lo > -INF, nlp.lo, nlp.hi), 0.0))
    A = Jg[rows]
    b = target[rows] - g[rows]
    n = x.shape[0]
    K = np.block([[H, A.T], [A, np.zeros((rows.shape[0], rows.shape[0]))]])
    sol = np.linalg.lstsq(K, np.concatenate([-grad, b]), rcond=None)[0]
    return sol[:n]


def test_p2_qp_step_equals_dense_newton_step(two_mass):
    tr = transcribe(two_mass_p2(two_mass.model, N=6))
    x = start(tr, X0_TM, np.full((6, 1), 7.0))
    it = QPIteration(tr, osqp=OSQPSettings.accurate(), reg=0.0)
    it.setup(x)
    res, exact = it.solve_exact(None)
    assert exact
    ref = dense_step(tr, x, np.zeros(tr.nlp.n_con, dtype=bool))
    np.testing.assert_allclose(it.dx, ref, rtol=0, atol=1e-6 * max(1.0, np.max(np.abs(ref))))


def test_p3_qp_step_equals_dense_newton_step(two_mass):
    tr = transcribe(two_mass_p3(two_mass.design, N=6))
    x = start(tr, X0_TM, np.full((6, 1), 7.0))
    it = QPIteration(tr, osqp=OSQPSettings.accurate(), reg=0.0)
    it.setup(x)
    res, exact = it.solve_exact(None)
    assert exact
    # active inequality rows of the QP solution: alpha >= alpha_min (the literal P3's optimum, A7)
    lam = it.asm.multipliers(res.y)
    rows_alpha = tr.nlp.rows.index("alpha_bound").ravel()
    active = np.zeros(tr.nlp.n_con, dtype=bool)
    active[rows_alpha] = np.abs(lam[rows_alpha]) > 0
    assert active.sum() >= 1
    ref = dense_step(tr, x, active)
    np.testing.assert_allclose(it.dx, ref, rtol=0, atol=1e-6 * max(1.0, np.max(np.abs(ref))))


def test_rti_at_frozen_state_converges_to_sqp(two_mass):
    prob = two_mass_p3(two_mass.design, N=10)
    tr_ref = transcribe(prob)
    x_ref = solve_sqp(tr_ref, start(tr_ref, X0_TM, np.full((10, 1), 7.0))).x
    u_rti = rti_at_a_frozen_state(RTIController(prob), X0_TM)
    u_sqp = tr_ref.node_values(x_ref, "u")
    np.testing.assert_allclose(u_rti, u_sqp, atol=1e-4 * np.max(np.abs(u_sqp)))


def test_p1_sqp_solution_satisfies_kkt(two_mass):
    ff = two_mass_feedforward(two_mass.model)
    assert max(ff.sqp.kkt) <= 1e-6
    # independent stationarity check in unscaled units: grad J + J_g^T lambda = 0 (FD Jacobians)
    from rti_tube.transcription.problems import FeedforwardProblem
    from engine_problems import two_mass_reference, tm_scaling
    tr = transcribe(FeedforwardProblem(model=two_mass.model, reference=two_mass_reference(), Q=2e4, R=1.0,
                                       x0=X0_TM, scaling=tm_scaling()))
    tr.set_state(X0_TM)
    x = ff.sqp.x
    rho = tr.nlp.residuals(x)[0]
    Jr = fd_jacobian(lambda v: tr.nlp.residuals(v)[0], x)
    Jg = fd_jacobian(lambda v: tr.nlp.constraints(v)[0], x)
    stat = 2 * Jr.T @ rho + Jg.T @ ff.sqp.multipliers
    assert np.max(np.abs(stat)) <= 1e-5 * max(1.0, np.max(np.abs(2 * Jr.T @ rho)))
    assert np.max(tr.nlp.violation(x)) <= 1e-8


def test_p3_sqp_optimum_matches_scipy(two_mass):
    N = 5
    tr = transcribe(two_mass_p3(two_mass.design, N=N))
    x0 = start(tr, X0_TM, np.full((N, 1), 7.0))
    ours = solve_sqp(tr, x0)
    nlp = tr.nlp
    eq = nlp.lo == nlp.hi
    ineq_lo = ~eq & (nlp.lo > -INF)
    ineq_hi = ~eq & (nlp.hi < INF)
    cons = [{"type": "eq", "fun": lambda v: (nlp.constraints(v)[0] - nlp.lo)[eq]},
            {"type": "ineq", "fun": lambda v: np.concatenate([(nlp.constraints(v)[0] - nlp.lo)[ineq_lo],
                                                              (nlp.hi - nlp.constraints(v)[0])[ineq_hi]])}]
    sol = so.minimize(nlp.cost, x0, method="SLSQP", constraints=cons, options={"maxiter": 500, "ftol": 1e-14})
    assert sol.success, sol.message
    assert abs(sol.fun - ours.cost) <= 1e-4 * max(1.0, abs(ours.cost))
    for kind in ("u", "q", "dq"):
        np.testing.assert_allclose(tr.node_values(sol.x, kind), tr.node_values(ours.x, kind), atol=1e-4)
    # alpha: compare with an absolute tolerance (paper-errata 12)
    np.testing.assert_allclose(tr.node_values(sol.x, "alpha"), tr.node_values(ours.x, "alpha"), atol=1e-4)


def test_scaled_qp_has_the_same_solution_as_unscaled(two_mass):
    N = 8
    xs = []
    for scaling in (Scaling.identity(), two_mass_p3(two_mass.design).scaling):
        tr = transcribe(two_mass_p3(two_mass.design, N=N, scaling=scaling))
        xs.append(solve_sqp(tr, start(tr, X0_TM, np.full((N, 1), 7.0))).x)
    np.testing.assert_allclose(xs[0], xs[1], atol=1e-7, rtol=1e-7)


def test_literal_p3_decouples(two_mass):
    """the checked mathematics (docs/paper-errata.md) A7/10.15: alpha* = alpha_min and u* equals the tube-free problem's u*."""
    N = 10
    tr = transcribe(two_mass_p3(two_mass.design, N=N))
    p3 = solve_sqp(tr, start(tr, X0_TM, np.full((N, 1), 7.0)))
    alpha = tr.node_values(p3.x, "alpha")
    np.testing.assert_allclose(alpha, tr.problem.alpha_min, atol=1e-9)
    tf = transcribe(two_mass_p2(two_mass.model, N=N, Q=0.0, input_cost="level"))
    free = solve_sqp(tf, start(tf, X0_TM, np.full((N, 1), 7.0)))
    np.testing.assert_allclose(tr.node_values(p3.x, "u"), tf.node_values(free.x, "u"), atol=1e-8)


def test_sqp_settings_validate():
    with pytest.raises(ValueError, match="max_iter"):
        SQPSettings(max_iter=0)
    with pytest.raises(ValueError, match="tol"):
        SQPSettings(tol=-1.0)


def test_complementarity_counts_inequality_rows_only(two_mass):
    """An equality row's multiplier times its round-off distance to the bound is not a KKT residual;
    an inequality row's multiplier times its distance to the bound is."""
    tr = transcribe(two_mass_p2(two_mass.model))
    x = start(tr, X0_TM)
    it = QPIteration(tr, osqp=SQPSettings().osqp)
    it.setup(x)
    a = it.asm
    eq = np.flatnonzero(a.l == a.u)
    ineq = np.flatnonzero(a.l < a.u)
    assert eq.size and ineq.size
    y = np.zeros(tr.nlp.n_con)
    a.l[eq[0]] = a.u[eq[0]] = 3e-13   # a converged equality row: round-off off its bound
    y[eq[0]] = -3.5e4                  # with a large multiplier
    assert it.kkt_residuals(y)[2] == 0.0
    a.l[ineq[0]], a.u[ineq[0]] = -1.0, 0.5   # an inequality row 0.5 off its upper bound
    y[ineq[0]] = 2.0                           # with a multiplier that says it is active
    assert it.kkt_residuals(y)[2] == pytest.approx(1.0)


@pytest.mark.parametrize("case", ["p3_receding", "p2_limits_shrinking", "p3_soft_shrinking", "p3_soft_receding"])
def test_window_update_equals_a_fresh_window(two_mass, case):
    """``set_window`` rewrites only what moved since the last window (same terminal node: the values that
    follow y_d); every bound, weight, offset and node point equals the full rewrite, tick after tick, across a
    move of the terminal node and a change to a soft terminal."""
    import dataclasses as dc

    from engine_problems import two_mass_reference
    from rti_tube.transcription.problems import Horizon, Reference

    K = 14
    short = Reference(two_mass_reference().values[:K], h=two_mass_reference().h)
    if case == "p3_receding":
        prob = two_mass_p3(two_mass.design, N=6)
        windows = range(0, 10)
    elif case == "p2_limits_shrinking":
        prob = dc.replace(two_mass_p2(two_mass.model, N=8, y_limits=(0.5, 1.7)),
                          horizon=Horizon(N=8, h=short.h, mode="shrinking"), reference=short)
        windows = [0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12, 11, 12]
    elif case == "p3_soft_shrinking":
        prob = dc.replace(two_mass_p3(two_mass.design, N=8), horizon=Horizon(N=8, h=short.h, mode="shrinking"),
                          reference=short, min_hard_nodes=4)
        windows = range(0, 12)
    else:   # a soft terminal that never moves: every window after the first takes the short path
        prob = two_mass_p3(two_mass.design, N=6, terminal="soft", terminal_weight=50.0)
        windows = range(0, 10)
    tr, fresh = transcribe(prob), transcribe(prob)
    nlp, ref = tr.nlp, fresh.nlp
    for k in windows:
        tr.set_window(k)
        fresh._window_pattern = None          # the full rewrite, as at the first window
        fresh.set_window(k)
        assert tr.terminal_node == fresh.terminal_node and tr.terminal_is_soft == fresh.terminal_is_soft
        for name in ("lo", "hi", "res_weight", "res_offset"):
            np.testing.assert_array_equal(getattr(nlp, name), getattr(ref, name), err_msg=f"{name} at window {k}")
        for a, b in zip((*nlp.con_blocks, *nlp.res_blocks), (*ref.con_blocks, *ref.res_blocks)):
            np.testing.assert_array_equal(a.zdata, b.zdata, err_msg=f"{a.name} at window {k}")
