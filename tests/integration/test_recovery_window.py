"""The recovery window as an input bound of the QP (docs/robustness.md R4, ``Transcription.set_input_window``).

While the window after a re-acquisition is open, the supervisor bounds the applied input of every node
of the plan, ``|pi_i| <= U``; the plan is then the input the plant receives. These tests check the rows
themselves: the bound holds on the plan of P2 and of the sampled P3 (whose applied input is
``k_m u + k_a u_aux``), it is lifted again, and a bad bound is refused. The closed-loop effect (no
wind-up after the fault) is tested in tests/faults/test_after_the_fault.py.
"""

from __future__ import annotations

import numpy as np
import pytest

import rti_tube as rt
from engine_problems import H_TM, X0_TM, two_mass_p2, two_mass_reference
from rti_tube.ancillary.sampled_tube import TubeBounds
from rti_tube.errors import SettingsError
from rti_tube.transcription.problems import Horizon, TubeMPCProblem


def _p3s(design, N: int = 8) -> TubeMPCProblem:  # type: ignore[no-untyped-def]
    return TubeMPCProblem(design=design, reference=two_mass_reference(), horizon=Horizon(N=N, h=H_TM), R=0.5,
                          tube="sampled", prediction="policy", k_m=2.0, k_a=1.0, tracking_Q=100.0,
                          terminal="soft", tube_bounds=TubeBounds(force=(0.2, 0.1)))


def _applied(ctrl: rt.RTIController) -> np.ndarray:
    """The plan's applied input per node: ``u`` (P2) or ``k_m u + k_a u_aux`` (P3)."""
    tr, z = ctrl.tr, ctrl.plan
    u = z[tr.var.index("u")]
    if tr.kind == "P2":
        return u
    p = tr.problem
    return p.k_m * u + p.k_a * z[tr.var.index("u_aux")]  # type: ignore[union-attr]


def _ticks(ctrl: rt.RTIController, x: np.ndarray, k0: int, n: int) -> np.ndarray:
    """``n`` ticks at the same measured state (a plant that does not follow: the worst case for wind-up)."""
    peak = 0.0
    for k in range(k0, k0 + n):
        ctrl.step(x, k * H_TM)
        assert ctrl.status.ok, ctrl.status
        peak = max(peak, float(np.max(np.abs(_applied(ctrl)))))
    return np.array([peak, float(np.max(np.abs(ctrl.u)))])


@pytest.mark.parametrize("kind", ["P2", "P3"])
def test_the_window_bounds_every_node_of_the_plan_and_is_lifted_again(two_mass, kind: str) -> None:
    prob = two_mass_p2(two_mass.model, terminal="soft") if kind == "P2" else _p3s(two_mass.design)
    ctrl = rt.RTIController(prob, rt.RTISettings(solver=rt.SolverSettings(osqp=rt.OSQPSettings(
        eps_abs=1e-7, eps_rel=1e-7, max_iter=20000))))
    x = np.asarray(X0_TM, dtype=np.float64) + np.array([0.0, -0.3, 0.0, 0.0])   # far from the reference
    ctrl.reset(x, 0.0, U=np.full((prob.horizon.N, 1), 7.0))
    free = _ticks(ctrl, x, 0, 4)
    bound = 0.5 * free[0]
    assert bound > 0.0
    ctrl.set_input_window(bound)
    held = _ticks(ctrl, x, 4, 4)
    tol = 1e-4 * max(1.0, bound)
    assert held[0] <= bound + tol, (held, bound)      # every node of the plan
    assert held[1] <= bound + tol                     # and the input of this tick
    ctrl.set_input_window(None)
    again = _ticks(ctrl, x, 8, 4)
    assert again[0] > bound + 10 * tol                # free again: the plan asks more than the window allowed


def test_a_bad_window_is_refused(two_mass) -> None:
    ctrl = rt.RTIController(_p3s(two_mass.design, N=6))
    for bad in (0.0, -1.0, np.nan, [1.0, 2.0]):
        with pytest.raises((SettingsError, ValueError)):
            ctrl.set_input_window(bad)
    ctrl.set_input_window(np.inf)      # an input with no bound: free rows
    assert np.all(ctrl.tr.nlp.hi[ctrl.tr.nlp.rows.index("u_window")] >= 1e29)
