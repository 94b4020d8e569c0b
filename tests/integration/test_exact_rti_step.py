"""The RTI step is the exact QP of the linearization (T5): no proximal shift, and an exact active-set solve.

* P2 of the linear two-mass model is linear-quadratic: one RTI step is its solution, and the
  closed loop with default settings equals the loop that solves P2 to convergence every tick.
* The literal P3 decouples (A7): its optimum has ``alpha = alpha_min``; the default RTI logs that
  value at every tick (the earlier proximal term ``reg = 1e-4`` and the ADMM tolerance left it
  0.02-0.06 away).
* ``reg = 0`` is well-posed: every shipped problem is strictly convex on the null space of its
  equality rows (the reduced Gauss-Newton Hessian is positive definite).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import rti_tube as rt
from engine_problems import (H_IWP, H_TM, X0_IWP, X0_TM, iwp_reference, tm_scaling, two_mass_feedforward, two_mass_p2,
                             two_mass_p3, two_mass_reference)
from rti_tube.control.rti import RTIController, RTISettings, SolverSettings
from rti_tube.control.sqp import solve_sqp
from rti_tube.control.supervisor import Supervisor, SupervisorSettings
from rti_tube.qp.assembly import QPAssembler
from rti_tube.transcription.problems import (BaselineMPCProblem, FeedforwardProblem, Horizon, Reference, Scaling,
                                             TubeMPCProblem)
from rti_tube.transcription.transcribe import transcribe

SHRINKING = Horizon(N=121, h=H_TM, mode="shrinking")
X_OFF = X0_TM + np.array([0.0, 0.2, 0.0, 0.0])  # 0.2 m above the reference: the MPC has work to do


def _p2(model) -> BaselineMPCProblem:
    """The two_mass scenario's P2: Q = 100, R = 0.5, shrinking window over the 121-sample reference."""
    return BaselineMPCProblem(model=model, reference=two_mass_reference(), horizon=SHRINKING, Q=100.0, R=0.5,
                              scaling=tm_scaling())


def test_one_rti_step_on_the_linear_quadratic_p2_is_its_solution(two_mass) -> None:
    """Measured u_0: exact 0.958221 N; default RTI the same to 1e-12; the earlier reg = 1e-4 gave 1.048963."""
    prob = two_mass_p2(two_mass.model, N=40)
    tr = transcribe(prob)
    tr.set_state(X_OFF)
    u_exact = tr.node_values(solve_sqp(tr, tr.guess(X_OFF, np.full((40, 1), 7.0))).x, "u")[:, 0]
    for settings, close in ((RTISettings(), True), (RTISettings(solver=SolverSettings(reg=1e-4, exact_kkt=False)), False)):
        ctrl = RTIController(prob, settings)
        ctrl.reset(X_OFF, 0.0, U=np.full((40, 1), 7.0))
        ctrl.feedback(X_OFF, 0.0)
        err = np.max(np.abs(ctrl.tr.node_values(ctrl.plan, "u")[:, 0] - u_exact))
        assert (err < 1e-9) if close else (err > 1e-2), (settings, err)


def test_p2_closed_loop_with_default_settings_equals_the_converged_solver(two_mass) -> None:
    """The whole 30 s reference on the b = 9 plant, P2 at every tick: default RTI vs P2 solved to
    convergence every tick (SQP with exact KKT steps). Measured max |dy| = 3.6e-15 m (1.3e-3 m with
    the earlier proximal term)."""
    model, plant_model = two_mass.model, two_mass.plant_model
    ticks = 120
    # the RTI with default settings
    ctrl = RTIController(_p2(model))
    plant = rt.Plant(plant_model)
    x = plant.reset(X_OFF)
    ctrl.reset(x, 0.0, U=np.full((121, 1), 7.0))
    y_rti = [x[1]]
    for k in range(ticks):
        x = plant.step(ctrl.step(x, k * H_TM), H_TM)
        y_rti.append(x[1])
    assert np.all(ctrl.log.status == 0) and ctrl.engine.refinements_rejected == 0
    # P2 solved to convergence at every tick
    tr = transcribe(_p2(model))
    plant = rt.Plant(plant_model)
    x = plant.reset(X_OFF)
    y_sqp = [x[1]]
    guess = None
    for k in range(ticks):
        tr.set_window(k)
        tr.set_state(x)
        res = solve_sqp(tr, tr.guess(x, np.full((tr.N, 1), 7.0)) if guess is None else guess)
        x = plant.step(tr.node_values(res.x, "u")[0], H_TM)
        y_sqp.append(x[1])
        guess = np.concatenate([res.x[tr.var.block:], res.x[-tr.var.block:]])
    assert np.max(np.abs(np.array(y_rti) - np.array(y_sqp))) <= 1e-6


def test_literal_p3_logs_alpha_min_in_closed_loop(two_mass) -> None:
    """Algorithm 1 with the MPC at every tick, literal P3 (shrinking, 121 nodes), b = 9 plant, 60 ticks:
    the applied alpha (node 0 of each plan) is alpha_min within 1e-6 (measured: exactly), and every
    QP's active set checked out. With the earlier defaults the same loop logged up to 0.0573."""
    d = two_mass.design
    ff = two_mass_feedforward(two_mass.model)
    prob = TubeMPCProblem(design=d, reference=two_mass_reference(), horizon=SHRINKING, R=0.5, gamma_obj=0.7,
                          scaling=tm_scaling())
    ctrl = RTIController(prob)
    sup = Supervisor(ff, ctrl, SupervisorSettings(tolerance=0.12, mpc_always=True))
    plant = rt.Plant(two_mass.plant_model)
    x = plant.reset(X_OFF)
    sup.reset(x)
    for k in range(60):
        x = plant.step(sup.step(x, k * H_TM), H_TM)
    alpha = sup.log.alpha[: sup.log.n]
    np.testing.assert_allclose(alpha, prob.alpha_min, rtol=0, atol=1e-6)
    assert ctrl.engine.refinements == 60 and ctrl.engine.refinements_rejected == 0


def test_repeated_rti_at_a_frozen_state_stays_at_alpha_min(two_mass) -> None:
    """The A7 experiment of docs/decisions.md: RTI iterations at a frozen state converge to the SQP
    solution, so alpha stays alpha_min (it drifted to 0.04-0.06 with reg = 1e-4 or without the exact
    KKT refinement)."""
    N = 40
    ctrl = RTIController(two_mass_p3(two_mass.design, N=N))
    ctrl.reset(X_OFF, 0.0, U=np.full((N, 1), 7.0))
    for _ in range(20):
        ctrl.prepare(0.0)
        ctrl.feedback(X_OFF, 0.0)
        np.testing.assert_allclose(ctrl.tr.node_values(ctrl.plan, "alpha"), 1e-3, rtol=0, atol=1e-9)


def _reduced_hessian_min_eig(tr, x) -> float:
    """Smallest eigenvalue of Z^T P Z / max|P| with Z a basis of the null space of the equality rows."""
    asm = QPAssembler(tr.nlp)
    asm.calibrate(x)
    P, _, A, l, u = asm.dense_qp()
    eq = l == u
    Z = scipy.linalg.null_space(A[eq])
    H = Z.T @ P @ Z
    return float(np.min(np.linalg.eigvalsh(0.5 * (H + H.T)))) / float(np.max(np.abs(P)))


@pytest.mark.parametrize("hold", ["zoh", "foh"])
def test_zero_regularization_is_well_posed_for_every_shipped_problem(two_mass, inertia_wheel, hold: str) -> None:
    """Without a proximal term the QP has a unique solution iff the Hessian is positive definite on the
    null space of the equality rows (the inequality rows only restrict a strictly convex problem)."""
    N = 6
    kw = dict(input_hold=hold, scaling=Scaling.identity())
    tm, d = two_mass.model, two_mass.design
    ref = Reference(two_mass_reference().values[:N], h=H_TM)
    hz = Horizon(N=N, h=H_TM)
    problems = [
        FeedforwardProblem(model=tm, reference=ref, x0=X0_TM, **kw),
        BaselineMPCProblem(model=tm, reference=ref, horizon=hz, Q=100.0, **kw),
        BaselineMPCProblem(model=tm, reference=ref, horizon=hz, Q=100.0, input_cost="level", **kw),
        BaselineMPCProblem(model=tm, reference=ref, horizon=hz, Q=100.0, terminal="soft", u_max=20.0,
                           y_limits=(0.0, 2.0), limit_weight=1e3, **kw),
        TubeMPCProblem(design=d, reference=ref, horizon=hz, **kw),
        TubeMPCProblem(design=d, reference=ref, horizon=hz, fixed_alpha=0.5, **kw),
        TubeMPCProblem(design=d, reference=ref, horizon=hz, prediction="policy", tracking_Q=100.0, terminal="soft",
                       **kw),
        TubeMPCProblem(design=d, reference=ref, horizon=hz, u_max=20.0, y_limits=(0.0, 2.0), limit_weight=1e3,
                       terminal="soft", **kw),
        TubeMPCProblem(design=d, reference=ref, horizon=hz, substeps=2, **kw),
    ]
    iref = Reference(iwp_reference().values[:N], h=H_IWP)
    problems += [TubeMPCProblem(design=inertia_wheel.design, reference=iref, horizon=Horizon(N=N, h=H_IWP), R=5.0, **kw),
                 BaselineMPCProblem(model=inertia_wheel.model, reference=iref, horizon=Horizon(N=N, h=H_IWP), **kw)]
    for prob in problems:
        tr = transcribe(prob)
        x0 = X0_IWP if tr.model is inertia_wheel.model else X0_TM
        tr.set_state(x0)
        if tr.kind == "P3":
            tr.set_tube_width(0.5)
        x = tr.guess(x0, np.full((N, 1), 0.05 if x0 is X0_IWP else 7.0))
        assert _reduced_hessian_min_eig(tr, x) > 1e-12, type(prob).__name__
    # and the check can fail: P2 with Q = 0 penalises only the input rate, and a soft terminal leaves the
    # level of u free
    tr = transcribe(BaselineMPCProblem(model=tm, reference=ref, horizon=hz, Q=0.0, terminal="soft", terminal_weight=0.0,
                                       **kw))
    tr.set_state(X0_TM)
    assert _reduced_hessian_min_eig(tr, tr.guess(X0_TM, np.full((N, 1), 7.0))) < 1e-12
