"""Closed-loop replay: record the measured states of a real closed loop once, then feed them tick by tick.

Benchmarks time the controller on the sequence of QPs a closed loop actually produces (not one
frozen state). Recording runs the same controller in closed loop on the scenario's plant; the
replay resets the controller (outside the timed region) whenever the sequence is exhausted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import rti_tube as rt
RTIController = rt.RTIController
RTISettings = rt.RTISettings
Setup = rt.studies.Setup
build = rt.studies.build
get_scenario = rt.studies.get_scenario
Horizon = rt.Horizon
TubeMPCProblem = rt.TubeMPCProblem

EXAMPLES = {"two_mass": "two_mass", "inertia_wheel": "inertia_wheel_printed"}


@dataclass
class Replay:
    """A controller and the measured states of one recorded closed loop."""

    name: str
    setup: Setup
    ctrl: RTIController
    states: np.ndarray
    times: np.ndarray
    k: int = 0

    @property
    def K(self) -> int:
        return int(self.times.shape[0])

    def restart(self) -> None:
        """Reset the controller at the first recorded state (solves tick 0; not timed)."""
        ff = self.setup.feedforward
        self.ctrl.reset(self.states[0], float(self.times[0]), U=ff.window(0, self.ctrl.tr.N))
        self.ctrl.feedback(self.states[0], float(self.times[0]))
        self.k = 1

    def ensure(self) -> None:
        if self.k >= self.K:
            self.restart()

    def step_args(self) -> tuple[tuple[np.ndarray, float], dict]:
        """pedantic setup for a full step: next tick's measurement (advances)."""
        self.ensure()
        k = self.k
        self.k += 1
        return (self.states[k], float(self.times[k])), {}


def make_replay(example: str, *, N: int = 120, mode: str = "receding", settings: RTISettings | None = None,
                n_ticks: int = 60, k_m: float = 1.0, k_a: float = 0.0, scenario_over: dict | None = None) -> Replay:
    """Build the example's P3 controller and record ``n_ticks`` measured states in closed loop.

    The policy is ``pi = k_m u + k_a u_aux`` (default the pure MPC input, which stays bounded for
    the inertia wheel; the printed ``(20, -4)`` diverges under a zero-order hold, erratum E18).
    ``scenario_over``: scenario fields to change (e.g. a longer ``tf`` for horizons longer than the
    reference).
    """
    sc = get_scenario(EXAMPLES[example])
    if scenario_over:
        sc = sc.with_(**scenario_over)
    setup = build(sc)
    Nn = sc.n_intervals + 1 if mode == "shrinking" else N
    prob = TubeMPCProblem(design=setup.design, reference=setup.reference, horizon=Horizon(N=Nn, h=sc.h, mode=mode),
                          R=sc.R, gamma_obj=sc.gamma_obj, alpha_min=sc.alpha_min, scaling=setup.scaling)
    ctrl = RTIController(prob, settings or RTISettings())
    plant = rt.Plant(setup.plant_model, delta=setup.delta)
    x = plant.reset(np.asarray(sc.x0, dtype=np.float64))
    ff = setup.feedforward
    ctrl.reset(x, 0.0, U=ff.window(0, ctrl.tr.N))
    n = min(n_ticks, sc.n_intervals - 1)
    states, times = [], []
    d = setup.design
    for k in range(n):
        t = k * sc.h
        states.append(x.copy())
        times.append(t)
        u = ctrl.step(x, t).copy()
        ua = d.u_ida(x, alpha=ctrl.first("alpha")[0], c=ctrl.first("c")[0], r=setup.reference.values[min(k, setup.reference.K - 1)])
        x = plant.step(k_m * u + k_a * (ua - u), sc.h)
    rep = Replay(example, setup, ctrl, np.array(states), np.array(times))
    rep.restart()
    return rep
