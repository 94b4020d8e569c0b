"""Small factory problems for the RTI-engine tests (short horizons, the paper's two systems)."""

from __future__ import annotations

import numpy as np

from rti_tube.control.feedforward import Feedforward, solve_feedforward
from rti_tube.systems import inertia_wheel as iwp
from rti_tube.systems import two_mass as tm
from rti_tube.transcription.problems import (BaselineMPCProblem, FeedforwardProblem, Horizon, Reference, Scaling,
                                             TubeMPCProblem)

H_TM = 0.25
H_IWP = 0.15 / 120
X0_TM = np.array([0.5, 1.0, 0.8294, -0.0027])  # (x1, x2, x1', x2'): the paper's state in q/dq order
X0_IWP = np.array([0.0, 0.01, 0.1874, 0.1074])


def smoothstep(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def two_mass_reference(tf: float = 30.0) -> Reference:
    """Rest-to-rest move of x2 from 1.0 to 1.5 m over the first 6 s, then hold."""
    return Reference.from_function(lambda t: 1.0 + 0.5 * smoothstep(t / 6.0), t0=0.0, tf=tf, h=H_TM)


def iwp_reference() -> Reference:
    """q2 from 0.01 to 0.1 rad over 0.15 s."""
    return Reference.from_function(lambda t: 0.01 + 0.09 * smoothstep(t / 0.15), t0=0.0, tf=0.15, h=H_IWP)


def tm_scaling() -> Scaling:
    return Scaling(variables=tm.TYPICAL_SCALE)


def iwp_scaling() -> Scaling:
    return Scaling(variables=iwp.TYPICAL_SCALE)


def two_mass_p3(design, N: int = 8, **kw) -> TubeMPCProblem:  # type: ignore[no-untyped-def]
    kw.setdefault("scaling", tm_scaling())
    return TubeMPCProblem(design=design, reference=two_mass_reference(), horizon=Horizon(N=N, h=H_TM),
                          R=0.5, gamma_obj=0.7, **kw)


def two_mass_p2(model, N: int = 8, **kw) -> BaselineMPCProblem:  # type: ignore[no-untyped-def]
    kw.setdefault("scaling", tm_scaling())
    kw.setdefault("Q", 100.0)
    return BaselineMPCProblem(model=model, reference=two_mass_reference(), horizon=Horizon(N=N, h=H_TM), R=0.5, **kw)


def two_mass_feedforward(model) -> Feedforward:  # type: ignore[no-untyped-def]
    return solve_feedforward(FeedforwardProblem(model=model, reference=two_mass_reference(), Q=2e4, R=1.0,
                                                x0=X0_TM, scaling=tm_scaling()))


def heap_growth_over_ticks(ctrl, h: float, *, n_ticks: int = 150) -> int:  # type: ignore[no-untyped-def]
    """Bytes the heap grows over ticks 60..150 of ``ctrl.step`` on precomputed measurements near X0_TM.

    Ticks 0..30 warm up (numba dispatch caches, OSQP workspace), 30..60 settle, then the heap is
    compared between tick 60 and ``n_ticks``; no plant is in the loop.
    """
    import tracemalloc

    xs = [X0_TM + 1e-3 * np.sin(k) for k in range(n_ticks)]
    for k in range(30):
        ctrl.step(xs[k], k * h)
    tracemalloc.start()
    for k in range(30, 60):
        ctrl.step(xs[k], k * h)
    snap1 = tracemalloc.take_snapshot()
    for k in range(60, n_ticks):
        ctrl.step(xs[k], k * h)
    snap2 = tracemalloc.take_snapshot()
    tracemalloc.stop()
    return int(sum(s.size_diff for s in snap2.compare_to(snap1, "filename")))


def rti_at_a_frozen_state(ctrl, x0: np.ndarray, ticks: int = 40) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Node inputs of ``ctrl`` after ``ticks`` RTI iterations at a frozen state and time 0 (its fixed point)."""
    ctrl.reset(x0, 0.0, U=np.full((ctrl.tr.N, 1), 7.0))
    for _ in range(ticks):
        ctrl.prepare(0.0)
        ctrl.feedback(x0, 0.0)
    return ctrl.tr.node_values(ctrl.plan, "u")
