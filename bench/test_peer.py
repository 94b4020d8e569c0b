"""Peer comparison (issue 5, item 1): our RTI tick vs the same P3 NLP solved to convergence per tick.

Per case (paper example and receding horizon ``N``), benchmark group ``peer-<example>-N<N>``:

* ``rti``   -- our RTI tick, ``RTIController.step`` (prepare + feedback), default settings;
* ``rti_rt`` -- the same with the real-time preset ``RTISettings.realtime(h)`` of the scenario's period;
* ``sqp``   -- our SQP (:func:`rti_tube.control.sqp.solve_sqp`) to convergence per tick, warm-started
  from the previous solution shifted by one node;
* ``ipopt`` -- CasADi + IPOPT on the same NLP (``bench/casadi_p3.py``), exact Hessian, primal and
  dual warm start from the shifted previous solution, tolerances ``casadi_p3.IPOPT_TOL``.

Timing is a closed-loop replay: the measured states (and the tube width and estimate the
supervisor passed) of one closed-loop run of the RTI controller are fed tick by tick to each
controller; tick 0 (reset, cold start) and tick 1 (warm-up) are untimed, every later tick is one
round. Each controller is then also run in its own closed loop on the plant over the same ticks,
and its tracking error ``max_k |y_d - y|`` is reported, so that speed is never bought with a worse
controller unnoticed. The closing summary (``conftest_peer.py``) prints the ratios of this run.

Closed loop: Algorithm 1 with the MPC on at every tick and the policy ``k_m = 1, k_a = 0`` (the
MPC's first input is applied): with the paper's two-mass policy (1, 1) the plant input is
``u_ida(x; alpha_1, c)``, on which the MPC acts only through ``alpha_1 = alpha_min`` (the checked mathematics (docs/paper-errata.md) A7),
so tracking could not tell the solvers apart; the printed inertia-wheel policy (20, -4) diverges
under a zero-order hold (E18).

    pytest bench/test_peer.py --benchmark-only          # the benchmarks and the summary
    pytest bench/test_peer.py                           # also the plain equality tests
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

pytest.importorskip("casadi", reason="the peer bench needs CasADi + IPOPT: pip install -e '.[bench]'",
                    exc_type=ImportError)

import casadi_p3 as peer  # noqa: E402

import rti_tube as rt  # noqa: E402
Setup = rt.studies.Setup
build = rt.studies.build
get_scenario = rt.studies.get_scenario

pytest_plugins = ["conftest_peer"]  # the summary hook; registered after this module is imported


def _results() -> dict[str, dict[str, Any]]:
    import conftest_peer  # imported by pytest as a plugin by now (importing it earlier defeats assert rewriting)

    return conftest_peer.RESULTS

#: (example, scenario, N): receding horizons of N nodes.
CASES = [("two_mass", "two_mass", 40), ("inertia_wheel", "inertia_wheel_printed", 40),
         ("two_mass", "two_mass", 120), ("inertia_wheel", "inertia_wheel_printed", 120)]
CONTROLLERS = ("rti", "rti_rt", "sqp", "ipopt")
POLICY = (1.0, 0.0)  # k_m, k_a
WARMUP = 1           # tick 1 (after the untimed tick 0)


@dataclass
class Case:
    id: str
    setup: Setup
    N: int
    recording: peer.ClosedLoop
    inputs: list[tuple[Any, ...]]


@functools.cache
def _setup(scenario: str) -> Setup:
    return build(get_scenario(scenario))


@functools.cache
def get_case(example: str, scenario: str, N: int) -> Case:
    """Build the example, check the NLP equality, record the RTI closed loop (the replay's states)."""
    st = _setup(scenario)
    cid = f"{example}-N{N}"
    res = _results().setdefault(cid, {})
    res["policy"] = f"k_m={POLICY[0]:g},k_a={POLICY[1]:g}"
    res["check"] = peer.nlp_equality(st, N)
    res["optimum"] = peer.optimum_equality(st, 10)
    rec = peer.closed_loop(st, peer.rti_controller(peer.make_problem(st, N)), st.scenario.n_intervals,
                           k_m=POLICY[0], k_a=POLICY[1])
    res.setdefault("rti", {})["tracking_error"] = rec.max_abs_error
    res["rti"]["finished"] = rec.finished
    return Case(cid, st, N, rec, peer.replay_inputs(rec))


def _controller(kind: str, case: Case) -> Any:
    prob = peer.make_problem(case.setup, case.N)
    if kind == "rti":
        return peer.rti_controller(prob)
    if kind == "rti_rt":
        return rt.RTIController(prob, rt.RTISettings.realtime(case.setup.scenario.h))
    if kind == "sqp":
        return peer.SQPTickController(prob)
    return peer.IpoptTickController(prob)


CASE_IDS = [f"{e}-N{N}" for e, _, N in CASES]


@pytest.mark.parametrize("kind", CONTROLLERS)
@pytest.mark.parametrize("case_args", CASES, ids=CASE_IDS)
def test_peer_tick(benchmark: Any, case_args: tuple[str, str, int], kind: str) -> None:
    case = get_case(*case_args)
    benchmark.group = f"peer-{case.id}"
    benchmark.extra_info.update({"controller": kind, "N": case.N, "policy": _results()[case.id]["policy"]})
    ctrl = _controller(kind, case)
    peer.start(ctrl, case.setup, case.inputs[0])
    ticks = iter(case.inputs[1:])
    u_idx = ctrl.tr.var.index("u").ravel()
    plans: list[np.ndarray] = [np.array(ctrl.plan)[u_idx]]

    def setup() -> tuple[tuple[Any, ...], dict[str, Any]]:
        x, t, c, d = next(ticks)
        return (x, t), {"c0": c, "dtil": d}

    def teardown(*_: Any, **__: Any) -> None:
        plans.append(np.array(ctrl.plan)[u_idx])  # outside the timed call

    rounds = len(case.inputs) - 1 - WARMUP
    benchmark.pedantic(ctrl.step, setup=setup, teardown=teardown, rounds=rounds, warmup_rounds=WARMUP, iterations=1)
    out = _results()[case.id].setdefault(kind, {})
    stats = getattr(getattr(benchmark, "stats", None), "stats", None)
    if stats is not None and getattr(stats, "rounds", 0):
        data = sorted(stats.sorted_data)
        out.update({"median": float(stats.median), "p90": float(np.percentile(data, 90)), "rounds": int(stats.rounds)})
    if kind in ("sqp", "ipopt"):
        it = ctrl.iterations[1:] or ctrl.iterations  # --benchmark-disable: one tick only
        out.update({"iter_median": f"{np.median(it):g}", "iter_max": f"{max(it)}", "failures": ctrl.failures})
        benchmark.extra_info.update({"iter_median": float(np.median(it)), "failures": ctrl.failures})
    out["plans_u"] = plans
    if kind == "ipopt" and "plans_u" in _results()[case.id].get("sqp", {}):
        sq = _results()[case.id]["sqp"]["plans_u"]
        if len(sq) == len(plans):
            out["u_vs_sqp"] = float(max(np.max(np.abs(a - b)) for a, b in zip(plans, sq)))
    # the same controller in its own closed loop on the plant, over the same ticks
    if kind == "rti":
        err = _results()[case.id]["rti"]["tracking_error"]
    else:
        run = peer.closed_loop(case.setup, _controller(kind, case), case.setup.scenario.n_intervals,
                               k_m=POLICY[0], k_a=POLICY[1])
        err = run.max_abs_error
        out.update({"tracking_error": err, "finished": run.finished})
    benchmark.extra_info["tracking_error"] = err
    if kind != "rti":
        assert ctrl.failures == 0, f"{kind}: {ctrl.failures} ticks not converged"


# ------------------------------------------------------------------ plain checks (not benchmarks)
@pytest.mark.parametrize("case_args", CASES, ids=CASE_IDS)
def test_casadi_nlp_is_ours(case_args: tuple[str, str, int]) -> None:
    """Constraint values and cost agree to 1e-10 (relative), the constraint Jacobian to 1e-7."""
    chk = peer.nlp_equality(_setup(case_args[1]), case_args[2])
    assert chk["g_rel"] < 1e-10 and chk["cost_rel"] < 1e-10, chk
    # worst Jacobian entry (6e-8 on the inertia wheel): our kernel's derivative of the smooth switch at
    # exactly H_d = c (node 0, c_0 = H_d(x_0)), where its Jacobian code rounds H_d - c to -5e-9 and
    # takes the polynomial branch; CasADi's is the exact one-sided -alpha s there
    assert chk["jac_rel"] < 1e-7, chk


@pytest.mark.parametrize("scenario", ["two_mass", "inertia_wheel_printed"])
def test_ipopt_optimum_is_sqp_optimum(scenario: str) -> None:
    """On a short window IPOPT's converged optimum is solve_sqp's: cost to 1e-6 relative, inputs to 1e-6."""
    o = peer.optimum_equality(_setup(scenario), 10)
    assert o["ipopt_status"] == "Solve_Succeeded" and o["sqp_status"] == "CONVERGED", o
    assert o["cost_rel"] < 1e-6 and o["u_max_abs_diff"] < 1e-6, o
