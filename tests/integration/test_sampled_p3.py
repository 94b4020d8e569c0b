"""P3 with the sampled tube (``TubeMPCProblem(tube="sampled")``, docs/decisions.md F3).

The layout and degrees of freedom of the new mode, its constraint Jacobian against finite
differences, the RTI shift, the tightening against the true plant (the worst case holds on the
linear two-mass plant for forces inside the bound, and is attained), errors naming the argument,
and the closed loop: nothing allocated per tick, the supervisor's log.
"""

from __future__ import annotations

import numpy as np
import pytest

import rti_tube as rt
from engine_problems import H_TM, X0_TM, heap_growth_over_ticks, two_mass_feedforward, two_mass_reference
from rti_tube.ancillary.sampled_tube import TubeBounds, sampled_tightening
from rti_tube.errors import SettingsError
from rti_tube.qp.assembly import QPAssembler
from rti_tube.transcription.problems import Horizon, Reference, Scaling, TubeMPCProblem
from rti_tube.transcription.transcribe import transcribe
from helpers import constraint_jacobian_fd


def _p3s(design, N: int = 6, **kw) -> TubeMPCProblem:  # type: ignore[no-untyped-def]
    base = dict(design=design, reference=two_mass_reference(), horizon=Horizon(N=N, h=H_TM), R=0.5, tube="sampled",
                prediction="policy", k_m=2.0, k_a=1.0, tracking_Q=100.0, terminal="soft",
                tube_bounds=TubeBounds(force=(0.2, 0.1)))
    base.update(kw)
    return TubeMPCProblem(**base)


def test_layout_has_no_tube_state_and_the_degrees_of_freedom_are_p2s(two_mass, rng) -> None:
    n, m, N = two_mass.model.n, two_mass.model.m, 6
    tr = transcribe(_p3s(two_mass.design, N=N, y_limits=(0.8, 1.6), limit_weight=1e4))
    assert [k for k, _ in tr.var.kinds] == ["q", "dq", "ddq", "a", "ddq_left", "u", "u_aux", "s_y"]
    assert not tr.has_tube_state and tr.tube_mode == "sampled"
    for kind in ("c_tube", "c_int", "c_init", "alpha_c", "alpha_bound", "y_tight"):
        assert kind not in tr.nlp.rows
    assert "y_lim" in tr.nlp.rows and "alpha" not in tr.nlp.res_rows
    tr.set_state(X0_TM)
    J = tr.nlp.constraints(rng.normal(size=tr.nlp.n_var), jac=True)[1]
    eq = tr.nlp.lo == tr.nlp.hi
    # soft terminal: the free inputs u_i (m per node) and the slacks (ny per node, inequalities only)
    assert tr.nlp.n_var - np.linalg.matrix_rank(J[eq]) == N * m + N * two_mass.model.ny
    with pytest.raises(SettingsError, match="tube width variable"):
        tr.set_tube_width(1.0)


@pytest.mark.parametrize("hold, substeps", [("zoh", 1), ("foh", 1), ("zoh", 2)])
def test_sampled_p3_jacobian(two_mass, rng, hold: str, substeps: int) -> None:
    tr = transcribe(_p3s(two_mass.design, N=4, input_hold=hold, substeps=substeps, y_limits=(0.8, 1.6),
                         limit_weight=1e4, u_max=15.0, scaling=Scaling.identity(),
                         tube_plants=(two_mass.model.with_params(b=11.0),)))
    assert tr.var.size_of("zeta") == 2 and "zeta_bound" in tr.nlp.rows   # the damper mismatch (F3.4)
    tr.set_state(X0_TM)
    tr.set_estimate([0.3, -0.2])
    x = tr.guess(X0_TM, rng.normal(7.0, 3.0, size=(4, 1)))
    x = x + 0.05 * rng.normal(size=x.shape) * np.maximum(1.0, np.abs(x))
    asm = QPAssembler(tr.nlp)
    asm.calibrate(x)
    A = asm.A.toarray()
    J = constraint_jacobian_fd(tr.nlp, x)
    scale = np.maximum(1.0, np.max(np.abs(J), axis=1))
    assert np.max(np.abs(A - J) / scale[:, None]) < 1e-6
    # the policy drives the prediction: c_mot depends on u (k_m) and on u_aux (k_a)
    rm = tr.nlp.rows.index("c_mot")[1]
    assert A[rm[0], tr.var.at("u", 1)[0]] == pytest.approx(-2.0) and A[rm[0], tr.var.at("u_aux", 1)[0]] == pytest.approx(-1.0)


def test_inertia_wheel_sampled_p3_jacobian(rng) -> None:
    from engine_problems import X0_IWP, iwp_reference

    model = rt.systems.inertia_wheel_pendulum()
    design = rt.systems.inertia_wheel_design(model)
    ref = Reference(iwp_reference().values[:5], h=iwp_reference().h)
    tr = transcribe(TubeMPCProblem(design=design, reference=ref, horizon=Horizon(N=4, h=ref.h), tube="sampled",
                                   prediction="policy", k_m=2.0, k_a=1.0, tracking_Q=1e3, predict_disturbance=True,
                                   y_limits=(0.0, 0.102), limit_weight=1e4, terminal="soft", scaling=Scaling.identity(),
                                   tube_bounds=TubeBounds(force=(1e-3, 1e-3))))
    tr.set_state(X0_IWP)
    tr.set_estimate([0.05, 0.01])
    x = tr.guess(X0_IWP, rng.normal(0.0, 0.1, size=(4, 1)))
    x = x + 1e-3 * rng.normal(size=x.shape) * np.maximum(1.0, np.abs(x))
    asm = QPAssembler(tr.nlp)
    asm.calibrate(x)
    J = constraint_jacobian_fd(tr.nlp, x, rel_step=1e-7)
    scale = np.maximum(1.0, np.max(np.abs(J), axis=1))
    assert np.max(np.abs(asm.A.toarray() - J) / scale[:, None]) < 1e-5


def test_the_limits_are_tightened_by_beta_on_nodes_1_to_the_terminal(two_mass) -> None:
    tr = transcribe(_p3s(two_mass.design, N=6, y_limits=(0.8, 1.6), limit_weight=1e4))
    beta = tr.sampled.beta[:, 0]
    assert beta[0] == 0.0 and np.all(np.diff(beta) > 0.0)       # no measurement error; it grows
    rl = tr.nlp.rows.index("y_lim")
    assert tr.nlp.hi[rl[0, 0]] >= 1e29 and tr.nlp.lo[rl[0, 1]] <= -1e29   # node 0 is measured
    assert np.allclose(tr.nlp.hi[rl[1:, 0]], 1.6 - beta[1:]) and np.allclose(tr.nlp.lo[rl[1:, 1]], 0.8 + beta[1:])


def test_the_tightening_holds_and_is_attained_on_the_true_two_mass_plant(two_mass) -> None:
    """eq. F3.2 is the exact worst case of the linear loop: a bang-bang force attains it, random ones stay inside."""
    model, d = two_mass.model, two_mass.design
    h, N, eps = 0.25, 8, (0.4, 0.2)
    plants = [model.with_params(b=11.0)]
    st = sampled_tightening(d, h, N, TubeBounds(force=eps), plants=plants, r=[1.0])
    rng = np.random.default_rng(5)
    xs = np.concatenate([d.q_star(r=[1.0]), np.zeros(2)])
    worst = 0.0
    for pl in (model, plants[0]):
        for trial in range(6):
            x0 = xs + rng.normal(0.0, 0.2, 4)
            nominal, perturbed = rt.Plant(pl, integrator="DOP853"), rt.Plant(pl, integrator="DOP853")
            xn, xp = nominal.reset(x0), perturbed.reset(x0)
            for i in range(1, N):
                f = np.array([rng.uniform(-1, 1) * eps[0], rng.uniform(-1, 1) * eps[1]])   # the plant's residual + f
                perturbed.delta = f
                un, up = d.u_ida(xn, r=[1.0]), d.u_ida(xp, r=[1.0])
                xn, xp = nominal.step(un, h), perturbed.step(up, h)
                worst = max(worst, abs(xp[1] - xn[1]) / st.beta[i, 0])
    assert worst <= 1.0 + 1e-6
    # and it is the exact worst case: the l1 norm of the impulse response, reached by the force
    # sign(C F^(N-2-j) e^(A s) E_c) over each period (a fine trapezoidal rule here, Gauss-Legendre there)
    from rti_tube.ancillary.sampled_tube import sampled_loop
    import scipy.linalg

    Minv = np.linalg.inv(model.mass_matrix(np.zeros(2)))
    C = np.array([0.0, 1.0, 0.0, 0.0])
    s = np.linspace(0.0, h, 4001)
    E = np.vstack([np.zeros((2, 2)), Minv])
    reach = []
    for pl in (model, plants[0]):
        F, _, _, A, B = sampled_loop(d, pl, h, 1, r=[1.0])
        resp = np.stack([scipy.linalg.expm(A * si) @ E for si in s])      # (S, 4, 2)
        tot = 0.0
        for j in range(N - 1):
            g = np.einsum("k,skc->sc", C @ np.linalg.matrix_power(F, N - 2 - j), resp)
            tot += sum(eps[c] * np.trapezoid(np.abs(g[:, c]), s) for c in range(2))
        reach.append(tot)
    assert max(reach) == pytest.approx(st.beta[N - 1, 0], rel=1e-5)


def test_the_plan_motion_through_a_damper_mismatch_tightens_the_limits(two_mass) -> None:
    """F3.4: zeta bounds |dq| of the plan over each interval; the limit rows carry + G zeta (lower-triangular)."""
    m = two_mass.model
    tr = transcribe(_p3s(two_mass.design, N=5, y_limits=(0.8, 1.6), limit_weight=1e4, scaling=Scaling.identity(),
                         tube_plants=(m.with_params(b=11.0),)))
    st = tr.sampled
    assert st.mismatch_cols.tolist() == [2, 3] and np.all(st.G[:, 0, :] > 0.0)
    tr.set_state(X0_TM)
    ctrl = rt.RTIController(tr)
    ctrl.reset(X0_TM, 0.0, U=np.full((5, 1), 7.0))
    ctrl.feedback(X0_TM, 0.0)
    dq, zeta = tr.node_values(ctrl.plan, "dq"), tr.node_values(ctrl.plan, "zeta")
    assert np.allclose(zeta[:-1], np.maximum(np.abs(dq[:-1]), np.abs(dq[1:])), atol=1e-6)
    J = tr.nlp.constraints(ctrl.plan, jac=True)[1]
    rl = tr.nlp.rows.index("y_lim")
    z = tr.var.index("zeta")
    assert np.allclose(J[rl[3, 0], z[:3].ravel()], np.concatenate([st.G[2 - l, 0] for l in range(3)]))
    assert np.all(J[rl[3, 0], z[3:].ravel()] == 0.0) and np.allclose(J[rl[3, 1], z[:3].ravel()], -J[rl[3, 0], z[:3].ravel()])
    # a plant that differs in more than its damping is refused (its difference belongs in TubeBounds.force)
    with pytest.raises(SettingsError, match="damping"):
        transcribe(_p3s(two_mass.design, N=5, y_limits=(0.8, 1.6), tube_plants=(m.with_params(k2=3.5),)))


def test_long_lags_of_the_mismatch_term_are_bounded_by_a_geometric_accumulator(two_mass, rng) -> None:
    """Beyond ZETA_LAGS the coupling is gamma sigma_i >= sum_{d >= L} G[d] zeta (a banded upper bound, F3.4)."""
    from rti_tube.transcription.transcribe import ZETA_LAGS

    m, N = two_mass.model, 16
    tr = transcribe(_p3s(two_mass.design, N=N, y_limits=(0.8, 1.6), limit_weight=1e4, scaling=Scaling.identity(),
                         tube_plants=(m.with_params(b=11.0),)))
    assert "sigma" in tr.var and ZETA_LAGS < N - 1
    tr.set_state(X0_TM)
    x = tr.guess(X0_TM, np.full((N, 1), 7.0))
    zeta = np.abs(rng.normal(size=(N, 2)))
    x[tr.var.index("zeta")] = zeta
    # sigma from its recursion (the equality rows)
    L, lam = ZETA_LAGS, tr._zeta_lambda
    sig = np.zeros((N, 2))
    for i in range(N - 1):
        sig[i + 1] = lam * sig[i] + (lam**L * zeta[i - L] if i >= L else 0.0)
    x[tr.var.index("sigma")] = sig
    assert np.max(np.abs(tr.nlp.constraints(x)[0][tr.nlp.rows.index("sigma_rec").ravel()])) < 1e-12
    G = tr.sampled.G[:, 0, :]
    J = tr.nlp.constraints(x, jac=True)[1]
    rl = tr.nlp.rows.index("y_lim")
    cols = np.concatenate([tr.var.index("zeta").ravel(), tr.var.index("sigma").ravel()])
    for i in range(1, N):
        planned = J[rl[i, 0], cols] @ np.concatenate([zeta.ravel(), sig.ravel()])
        exact = sum(G[i - 1 - l] @ zeta[l] for l in range(i))
        assert planned >= exact - 1e-12                  # an upper bound ...
        if i <= L:
            assert planned == pytest.approx(exact, rel=1e-12)   # ... exact within the first L lags


def test_sampled_settings_are_checked(two_mass) -> None:
    d = two_mass.design
    with pytest.raises(SettingsError, match="prediction='policy'"):
        _p3s(d, prediction="nominal")
    with pytest.raises(SettingsError, match="fixed_alpha"):
        _p3s(d, fixed_alpha=0.5)
    with pytest.raises(SettingsError, match="tube_bounds.force"):
        _p3s(d, tube_bounds=TubeBounds(force=(0.1,)))
    with pytest.raises(SettingsError, match="tube='sampled'"):
        TubeMPCProblem(design=d, reference=two_mass_reference(), horizon=Horizon(N=5, h=H_TM),
                       tube_bounds=TubeBounds(force=(0.1, 0.0)))
    with pytest.raises(SettingsError, match="tube"):
        _p3s(d, tube="discrete")
    with pytest.raises(SettingsError, match="measurement"):
        TubeBounds(force=(0.1, 0.0), measurement=(0.1,))
    with pytest.raises(SettingsError, match=">= 0"):
        TubeBounds(force=(-0.1, 0.0))


def test_sampled_p3_closed_loop_allocates_nothing_per_tick_and_logs_the_measured_width(two_mass) -> None:
    ctrl = rt.RTIController(_p3s(two_mass.design, N=8, y_limits=(0.8, 1.6), limit_weight=1e4))
    ctrl.reset(X0_TM, 0.0, U=np.full((8, 1), 7.0))
    assert heap_growth_over_ticks(ctrl, H_TM) < 2048   # as test_no_memory_growth_per_tick
    ff = two_mass_feedforward(two_mass.model)
    ctrl = rt.RTIController(_p3s(two_mass.design, N=8))
    sup = rt.Supervisor(ff, ctrl, rt.SupervisorSettings(tolerance=0.05, k_m=2.0, k_a=1.0, mpc_always=True))
    plant = rt.Plant(two_mass.plant_model, integrator="DOP853")
    x = plant.reset(X0_TM)
    sup.reset(x)
    for k in range(6):
        u = sup.step(x, k * H_TM)
        x = plant.step(u, H_TM)
    lg = sup.log.view()
    assert np.all(lg["alpha"] == 0.0)          # the law without its tube action
    tr = ctrl.tr
    r0 = tr.measured_width(X0_TM, [two_mass_reference().values[0, 0]])
    assert lg["c"][0] == pytest.approx(r0**2)
    assert r0 >= np.sqrt(two_mass.design.H_d(X0_TM, r=two_mass_reference().values[0]))
    # the applied input is (k_m - k_a) u_1 + k_a u_ida(x; alpha = 0)
    assert np.allclose(lg["u_applied"][:, 0], lg["u_mpc"][:, 0] + lg["u_mpc"][:, 0] + lg["u_aux"][:, 0])
    assert np.all(np.isfinite(lg["c_plan"]))
