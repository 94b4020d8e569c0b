"""What the ``rti-tube`` command names, in words: controller kinds, shipped scenarios and systems.

This module imports nothing beyond the standard library, so that ``rti-tube --help`` and
``rti-tube list`` answer without loading SymPy, numba or the solvers. It is the one place these
names and their one-line descriptions are written: :data:`~rti_tube.studies.experiment.CONTROLLERS`,
the shipped :data:`~rti_tube.studies.scenarios.SCENARIOS` and
:data:`~rti_tube.studies.system.SYSTEMS` take their names, figures and descriptions from here.
"""

from __future__ import annotations

__all__ = ["CONTROLLER_HELP", "CONTROLLERS", "SCENARIO_INDEX", "SYSTEM_INDEX", "about"]

#: Every controller kind of :func:`~rti_tube.studies.experiment.make_controller`, with what it is in
#: one line. The policy gains ``k_m``, ``k_a`` (eq. 52) combine the MPC's input with the ancillary law.
CONTROLLER_HELP: dict[str, str] = {
    "p3": "the paper's dynamic tube-MPC (problem P3) as printed: the MPC plans an input on top of the "
          "IDA-PBC ancillary law (applied pi = k_m u + k_a u_aux) and the tube's width c with its rate alpha "
          "(the tube ODE, eq. 25)",
    "p3_fixed_alpha": "P3 with the tube rate alpha held at a constant (the Scenario's fixed_alpha): the paper's "
                      "'tube-MPC with fixed alpha' comparison",
    "p2": "the baseline MPC (problem P2): the MPC's input alone on the nominal model, a tracking term, no "
          "ancillary law and no tube",
    "ff": "the feed-forward alone: the input planned offline by problem P1 on the nominal model, no feedback",
    "p3_coupled": "P3 whose prediction is driven by the applied policy pi = k_m u + k_a u_aux, with P2's tracking "
                  "term and a soft terminal condition",
    "p3_tube": "P3 with the sampled-data tube: the tube is centred on the plan and its width follows from "
               "declared bounds on what the plan does not know (the Scenario's tube_* fields: unknown forces, "
               "measurement and prediction errors, a range of plants), so the tightened limits hold at the "
               "sampling instants",
    "p3_dynamic": "the sampled dynamic tube-MPC: as p3_tube, and the optimizer chooses the tube's gain per node "
                  "(the paper's alpha, the tube's rate): it buys a narrower tube with ancillary effort where a limit "
                  "is near and relaxes it where there is room; the input keeps the ancillary action in reserve",
}
#: The controller kinds, in the order of :data:`CONTROLLER_HELP`.
CONTROLLERS: tuple[str, ...] = tuple(CONTROLLER_HELP)

#: The shipped scenarios: name -> (the paper's figure it reproduces, one-line description), in the
#: order ``rti-tube list`` prints them.
SCENARIO_INDEX: dict[str, tuple[str, str]] = {
    "two_mass": ("Fig. 3 with a limit", "two-mass-spring-damper, the paper's plant and reference, with an output "
                 "limit below the reference's plateau (x2 <= 1.45 m): the tube-MPC keeps it, the feed-forward and P2 "
                 "do not"),
    "two_mass_paper": ("Fig. 3, 4", "two-mass-spring-damper as in the paper: linear spring, smooth reference, no "
                       "limits, k_m = k_a = 1"),
    "two_mass_free_ic": ("Fig. 3 (P1 free IC)", "as two_mass_paper, but P1 chooses its own initial state (the paper's "
                         "reading); the plant still starts at the printed x0"),
    "two_mass_linear_interp": ("Fig. 5", "two-mass-spring-damper, same passage points, linear interpolation"),
    "two_mass_pulse": ("Fig. 6", "two-mass-spring-damper, pulse command"),
    "two_mass_nonlinear": ("Fig. 7", "two-mass-spring-damper, nonlinear spring k1 = k10 + k11 x1^2 "
                           "(k10 = 5, k11 = 0.05)"),
    "inertia_wheel_printed": ("Fig. 9, 10", "inertia-wheel pendulum, printed tuning (k_v = 0.8, k_m = 20, k_a = -4): "
                              "the pendulum falls"),
    "inertia_wheel": ("Fig. 9, 10", "inertia-wheel pendulum, working tuning: the law in the loop (k_m = 1.25, "
                      "k_a = 0.25), receding 8-node P3"),
    "inertia_wheel_q1_02_printed": ("Fig. 11", "inertia wheel, larger angles (q1 >= 0.2), printed k_m = 10, k_a = -5"),
    "inertia_wheel_q1_02": ("Fig. 11", "inertia wheel, larger angles (q1 >= 0.2), working tuning"),
    "inertia_wheel_q1_1_printed": ("Fig. 12", "inertia wheel, larger angles (q1 >= 1), printed k_m = 2, k_a = -1.2"),
    "inertia_wheel_q1_1": ("Fig. 12", "inertia wheel, larger angles (q1 >= 1), working tuning"),
}

#: The shipped systems: name -> one-line description.
SYSTEM_INDEX: dict[str, str] = {
    "two_mass": "two-mass-spring-damper (Sect. 5.1)",
    "inertia_wheel": "inertia-wheel pendulum (Sect. 5.2)",
}


def about(name: str) -> dict[str, str]:
    """``name``, ``figure`` and ``description`` of a shipped scenario, as :class:`Scenario` fields."""
    figure, description = SCENARIO_INDEX[name]
    return {"name": name, "figure": figure, "description": description}
