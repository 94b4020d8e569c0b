"""The dynamic sampled tube (docs/decisions.md D1-D4): the tightening along a gain schedule, checked independently.

* the compiled kernel against the direct sums over every disturbance interval (values) and against
  finite differences (the derivatives in the gains and in the damper bounds);
* with every gain at 0 it is the static tube of F3 (another implementation: Gauss-Legendre quadrature,
  powers of one loop matrix);
* it is the exact worst case of the linear two-mass loop along a random gain schedule: random forces
  inside the bounds never exceed it, and the bang-bang force built from its own signs attains it;
* the fast direction narrows the tube far ahead, the paper's damping direction cannot;
* the transcription's tightening rows (output and input limits) against finite differences, with
  gain blocks and the damper range.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import rti_tube as rt
from engine_problems import H_TM, X0_TM, two_mass_reference
from rti_tube.ancillary import dynamic_tube as DT
from rti_tube.ancillary.conditions import linearize_closed_loop
from rti_tube.ancillary.sampled_tube import TubeBounds, _zoh, sampled_tightening
from rti_tube.transcription.problems import Horizon, TubeMPCProblem
from rti_tube.transcription.transcribe import transcribe

BOUNDS = TubeBounds(force=(0.107, 0.03), prediction=(5e-4, 2.5e-4, 4.2e-3, 1.6e-3), measurement=(1e-3, 0.0, 2e-3, 0.0))


def _window(sys_, N: int, kind: str = "fast", plants: bool = True, bounds: TubeBounds = BOUNDS,
            k_a: float = 1.0, r=(1.0,)):  # type: ignore[no-untyped-def]
    d, m = sys_.design, sys_.model
    pl = (m.with_params(b=7.0), m.with_params(b=11.0)) if plants and "b" in m.params else ()
    g = DT.gain_directions(d, H_TM if sys_.name == "two_mass" else 0.00125, DT.TubeGain(kind=kind), k_a=k_a, r=list(r),
                           bounds=bounds, u_ref=15.0 if sys_.name == "two_mass" else 0.2, N=20)
    h = H_TM if sys_.name == "two_mass" else 0.00125
    return g, DT.tube_window(d, h, N, bounds, K0=g.K0, K1=g.K1, plants=pl, k_a=k_a, r=list(r), kappa_max=g.kappa_max)


@pytest.mark.parametrize("kind", ["fast", "damping"])
def test_the_kernel_equals_the_direct_sums_and_its_derivatives_the_finite_differences(two_mass, kind) -> None:
    N = 9
    g, win = _window(two_mass, N, kind)
    assert win.nz == 1 and win.plants == 3          # the damper range acts through one state direction
    rng = np.random.default_rng(3)
    kap = rng.uniform(0.0, g.kappa_max, N)
    zet = rng.uniform(0.0, 0.4, (N - 1, win.nz))
    by, bu, jyk, jyz, juk, _ = DT.evaluate_tightening(win, kap, zet)
    ry, ru, rdy, rdu = DT.dynamic_tightening(win, kap, zet)
    assert np.allclose(by, ry, rtol=1e-12, atol=1e-15) and np.allclose(bu, ru, rtol=1e-12, atol=1e-15)
    assert np.all(by[1:] > 0.0) and np.all(bu[1:] > 0.0) and np.all(by[0] == 0.0)
    assert np.abs(jyk - rdy).max() <= 1e-6 * np.abs(rdy).max()
    assert np.abs(juk - rdu).max() <= 1e-6 * np.abs(rdu).max()
    # the output rows do not depend on later gains; the input rows depend on their own node's gain
    assert np.all(np.triu(jyk[:, 0, :]) == 0.0) and np.any(juk[np.arange(1, N), 0, np.arange(1, N)] != 0.0)
    # beta is linear in zeta: the derivative is the difference quotient for any step
    z2 = zet.copy()
    z2[2, 0] += 0.1
    by2 = DT.evaluate_tightening(win, kap, z2)[0]
    assert np.allclose((by2 - by)[:, 0], 0.1 * jyz[:, 0, 2, 0], rtol=1e-10, atol=1e-15)
    assert np.all(jyz[:3, 0, 2, 0] == 0.0) and np.all(jyz[3:, 0, 2, 0] > 0.0)


def test_without_gains_it_is_the_static_tube(two_mass) -> None:
    N = 14
    _, win = _window(two_mass, N)
    m = two_mass.model
    st = sampled_tightening(two_mass.design, H_TM, N, BOUNDS, plants=(m.with_params(b=7.0), m.with_params(b=11.0)),
                            r=[1.0])
    by = DT.evaluate_tightening(win, np.zeros(N))[0]
    # midpoint rule on 16 points against Gauss-Legendre on 64: the same integral to 1e-3
    assert np.allclose(by[1:, 0], st.beta[1:, 0], rtol=1e-3)


def _true_error(A: np.ndarray, B: np.ndarray, E: np.ndarray, K_seq, f_seq, e0: np.ndarray, h: float, S: int):  # type: ignore[no-untyped-def]
    """The exact error of the linear sampled loop: input K_i e_i held, force piecewise constant on S parts."""
    nx = A.shape[0]
    Phi, Gam = _zoh(A, B, h)
    _, Gf = _zoh(A, E, h / S)
    Fs = scipy.linalg.expm(A * h / S)
    e = e0.copy()
    out = [e.copy()]
    for K, f in zip(K_seq, f_seq):
        v = K @ e
        x = Phi @ e + Gam @ v
        acc = np.zeros(nx)
        for k in range(S):                           # int_0^h e^{A (h - s)} E f(s) ds, f constant on each part
            acc = Fs @ acc + Gf @ f[k]
        e = x + acc
        out.append(e.copy())
    return np.array(out)


def test_it_is_the_exact_worst_case_of_the_linear_loop_along_a_gain_schedule(two_mass) -> None:
    """Random forces, measurement errors and gains: never above beta; the bang-bang force of its signs attains it."""
    N, S = 10, 16
    bounds = TubeBounds(force=(0.2, 0.05), measurement=(1e-3, 0.0, 2e-3, 0.0))
    g, win = _window(two_mass, N, plants=False, bounds=bounds)
    d, m = two_mass.design, two_mass.model
    _, A, B, _ = linearize_closed_loop(d, None, r=[1.0])
    E = np.vstack([np.zeros((2, 2)), np.linalg.inv(m.mass_matrix(np.zeros(2)))])
    C = win.Cy[0, 0]
    rng = np.random.default_rng(11)
    for trial in range(4):
        kap = rng.uniform(0.0, 1.0, N)
        K_seq = [g.K0 + kap[i] * g.K1 for i in range(N - 1)]
        beta = DT.evaluate_tightening(win, kap)[0][:, 0]
        for _ in range(5):
            f = [rng.uniform(-1, 1, (S, 2)) * np.array(bounds.force) for _ in range(N - 1)]
            e0 = rng.uniform(-1, 1, 4) * np.array(bounds.measurement)
            err = _true_error(A, B, E, K_seq, f, e0, H_TM, S)
            assert np.all(np.abs(err[1:] @ C) <= beta[1:] * (1 + 1e-9))
        # the worst case for node i: f = eps sign(psi_il e^{A s} E) on each midpoint part, e0 = m sign(psi_i,-1)
        i = N - 1
        Fm = [win.Fa[0, l] + kap[l] * win.Fb[0, l] for l in range(N - 1)]
        f_worst = []
        psi = C.copy()
        psis = {}
        for l in range(i - 1, -1, -1):
            psis[l] = psi.copy()
            psi = psi @ Fm[l]
        e0 = np.sign(psi) * np.array(bounds.measurement)
        for l in range(N - 1):
            # Zf[s] = (h/S) e^{A s_k} E eps at s_k = (k + 1/2) h / S after the force acts; part k of the
            # period (time t_l + k h/S) is s = h - (k + 1/2) h / S before its end
            sg = np.sign(np.einsum("a,sac->sc", psis[l], win.Zf[0, l]))[::-1]
            f_worst.append(sg * np.array(bounds.force))
        err = _true_error(A, B, E, K_seq, f_worst, e0, H_TM, S)
        reach = abs(err[i] @ C)
        assert reach == pytest.approx(beta[i], rel=1e-3)       # midpoint quadrature of the kernel (3e-5 measured)


def test_the_fast_direction_narrows_the_tube_far_ahead_and_the_damping_direction_cannot(two_mass) -> None:
    N = 41
    bounds = TubeBounds(force=(0.107, 0.0))
    out = {}
    for kind in ("fast", "damping"):
        g, win = _window(two_mass, N, kind, plants=False, bounds=bounds)
        out[kind] = [DT.evaluate_tightening(win, np.full(N, k * g.kappa_max))[0][:, 0] for k in (0.0, 0.5, 1.0)]
    f0, f5, f1 = out["fast"]
    d0, _, d1 = out["damping"]
    assert np.allclose(f0, d0)                                  # the same static tube at kappa = 0
    assert np.all(f1[5:] < f5[5:]) and np.all(f5[5:] < f0[5:])  # more gain, a narrower tube ...
    assert f1[40] < 0.2 * f0[40]                                # ... by a factor 5 and more 10 s ahead
    assert d1[40] > 0.8 * d0[40]                                # the paper's damping injection: the slow mode stays


def _problem(model, design, N: int = 7, **kw):  # type: ignore[no-untyped-def]
    base = dict(design=design, reference=two_mass_reference(), horizon=Horizon(N=N, h=H_TM), R=0.5, tube="sampled",
                prediction="policy", k_m=2.0, k_a=1.0, tracking_Q=100.0, terminal="soft", tube_bounds=BOUNDS,
                tube_plants=(model.with_params(b=11.0),), tube_gain=rt.TubeGain(nodes_per_gain=2), u_max=20.0,
                y_limits=(0.8, 1.6), limit_weight=1e4)
    base.update(kw)
    return TubeMPCProblem(**base)


def test_the_transcribed_tightening_rows_equal_finite_differences(two_mass) -> None:
    tr = transcribe(_problem(two_mass.model, two_mass.design))
    assert "kappa" in tr.var and "kappa_tie" in tr.nlp.rows and tr.nlp.rows.index("u_applied").shape == (7, 2)
    x = tr.guess(X0_TM, np.full((7, 1), 7.0))
    kap = tr.var.index("kappa")[:, 0]
    x[kap] = np.repeat(np.random.default_rng(0).uniform(0, 1, 4), 2)[:7]
    g, J = tr.nlp.constraints(x, jac=True)
    assert J is not None
    Jfd = np.zeros_like(J)
    for j in range(x.size):
        e = 1e-7 * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += e
        xm[j] -= e
        Jfd[:, j] = (tr.nlp.constraints(xp)[0] - tr.nlp.constraints(xm)[0]) / (2 * e)
    assert np.abs(J - Jfd).max() <= 1e-6 * np.abs(J).max()
    rl, ru = tr.nlp.rows.index("y_lim"), tr.nlp.rows.index("u_applied")
    # the gains of a block share one column: the rows see only each block's first node's kappa
    assert np.any(J[rl[4, 0], kap[[0, 2]]] != 0.0) and np.all(J[:, kap[[1, 3, 5]]][np.r_[rl.ravel(), ru.ravel()]] == 0.0)
    # the upper and lower rows carry +beta and -beta
    yv = tr.model.output(x[tr.var.index("q")[4]])[0]
    assert g[rl[4, 0]] - yv == pytest.approx(-(g[rl[4, 1]] - yv))
    assert g[rl[4, 0]] - yv > 0.0


def test_a_controller_with_the_dynamic_tube_runs_and_keeps_its_gains_in_range(two_mass) -> None:
    prob = _problem(two_mass.model, two_mass.design, N=8)
    ctrl = rt.RTIController(prob)
    ctrl.reset(X0_TM, 0.0, U=np.full((8, 1), 7.0))
    for k in range(4):
        u = ctrl.step(X0_TM, k * H_TM)
        assert np.all(np.isfinite(u)) and ctrl.status is rt.RTIStatus.OK
        kap = ctrl.tr.node_values(ctrl.plan, "kappa")[:, 0]
        assert np.all(kap >= -1e-3) and np.all(kap <= ctrl.tr.gains.kappa_max + 1e-3)


def test_the_dynamic_tube_settings_are_checked(two_mass) -> None:
    with pytest.raises(rt.SettingsError, match="kappa_max"):
        rt.TubeGain(kappa_max=2.0)
    with pytest.raises(rt.SettingsError, match="kind"):
        rt.TubeGain(kind="lqr")  # type: ignore[arg-type]
    with pytest.raises(rt.SettingsError, match="tube_gain"):
        _problem(two_mass.model, two_mass.design, tube="continuous", prediction="nominal", tube_bounds=None,
                 tube_plants=())
    with pytest.raises(rt.SettingsError, match="TubeGain"):
        _problem(two_mass.model, two_mass.design, tube_gain="fast")


def test_the_gains_price_derived_from_the_one_step_tube(two_mass) -> None:
    """``TubeGain(weight="tube")``: the gain's cost weight is ``tracking_Q |beta_1|^2`` (D4, the gain's price),
    ``beta_1`` recomputed here from the window at zero gain; a number stays the number; a wrong word is refused."""
    from rti_tube.ancillary.dynamic_tube import evaluate_tightening

    tr = transcribe(_problem(two_mass.model, two_mass.design, tube_gain=rt.TubeGain(nodes_per_gain=2, weight="tube")))
    beta1 = evaluate_tightening(tr.tube_window, np.zeros(tr.N))[0][1]
    assert np.all(beta1 > 0.0)
    assert tr.gain_weight == pytest.approx(100.0 * float(np.sum(beta1 ** 2)), rel=1e-12)
    rr = tr.nlp.res_rows.index("kappa")[:, 0]
    assert np.allclose(tr.nlp.res_weight[rr], np.sqrt(H_TM * tr.gain_weight), rtol=1e-12)
    # a number stays the number; the default is 0.1 (D4: the derived price broke the real-time preset)
    fixed = rt.TubeGain(nodes_per_gain=2, weight=0.5)
    assert transcribe(_problem(two_mass.model, two_mass.design, tube_gain=fixed)).gain_weight == 0.5
    assert transcribe(_problem(two_mass.model, two_mass.design)).gain_weight == 0.1
    with pytest.raises(rt.SettingsError, match="weight"):
        rt.TubeGain(weight="tubes")  # type: ignore[arg-type]
