"""Activation cost of Algorithm 1 with and without the supervisor's shadow mode (two-mass, P3, 20 nodes).

The plant is pushed 0.4 m off the reference at tick 12 so that the MPC switches on; the script
prints the OSQP iterations and the feedback time of the activation tick.

    python bench/shadow_report.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import rti_tube as rt  # noqa: E402
from engine_problems import H_TM, X0_TM, two_mass_feedforward, two_mass_p3  # noqa: E402
RTIController = rt.RTIController
Supervisor = rt.Supervisor
SupervisorSettings = rt.SupervisorSettings


def main() -> None:
    model = rt.systems.two_mass_spring_damper()
    design = rt.systems.two_mass_design(model)
    ff = two_mass_feedforward(model)
    for shadow in (False, True):
        ctrl = RTIController(two_mass_p3(design, N=20))
        sup = Supervisor(ff, ctrl, SupervisorSettings(tolerance=0.12, shadow=shadow))
        plant = rt.Plant(model.with_params(b=9.0))
        x = plant.reset(X0_TM)
        sup.reset(x)
        first = None
        for k in range(30):
            t = k * H_TM
            if k == 12:
                x = x + np.array([0.0, 0.4, 0.0, 0.0])
                plant.reset(x, t)
            u = sup.step(x, t)
            if sup.active and first is None:
                first = (int(ctrl.log.qp_iter[-1]), 1e3 * float(ctrl.log.t_feedback[-1]))
            x = plant.step(u, H_TM)
        print(f"shadow={shadow}: activation tick {first[0]} OSQP iterations, feedback {first[1]:.2f} ms")


if __name__ == "__main__":
    main()
