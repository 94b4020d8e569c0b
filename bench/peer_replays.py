"""How often the real-time preset fails a tick when the peer bench's recorded states are replayed.

The recorded closed loop of ``bench/test_peer.py`` (the default RTI controller, literal P3 on a
receding horizon, policy ``k_m = 1, k_a = 0``) gives the states; each replay feeds them to a fresh
``RTIController`` with the real-time preset, under its time budget (so every replay differs: the
counts are rates of a random event). Printed per case and drift rule: replays with a failed tick,
and refreshes of the frozen Jacobian per tick (decision T7 in docs/decisions.md).

    python bench/peer_replays.py [--reps 20] [--rules preset,t6,step_nocap] [--cases two_mass:40,...]

Needs the bench extra (CasADi, imported by ``casadi_p3``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

import casadi_p3 as peer
import rti_tube as rt

#: the drift rules: the preset (T7), the entry drift of T6, and the step measure without its cap
RULES = {
    "preset": None,
    "t6": dict(refresh_tol=0.2, measure="entry"),
    "step_nocap": dict(refresh_tol=1.0, measure="step", entry_cap=math.inf),
}
CASES = "inertia_wheel_printed:40,inertia_wheel_printed:120,two_mass:40,two_mass:120"


def settings(h: float, rule: str) -> rt.RTISettings:
    st = rt.RTISettings.realtime(h)
    kw = RULES[rule]
    if kw is None:
        return st
    return dataclasses.replace(st, iteration=dataclasses.replace(st.iteration, frozen_jacobian=rt.FrozenJacobian(**kw)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--rules", default="preset")
    ap.add_argument("--cases", default=CASES)
    a = ap.parse_args()
    for case in a.cases.split(","):
        scen, n = case.split(":")
        setup = rt.studies.build(rt.studies.get_scenario(scen))
        rec = peer.closed_loop(setup, peer.rti_controller(peer.make_problem(setup, int(n))),
                               setup.scenario.n_intervals, k_m=1.0, k_a=0.0)
        inputs = peer.replay_inputs(rec)
        for rule in a.rules.split(","):
            failed, refreshes = 0, []
            for _ in range(a.reps):
                ctrl = rt.RTIController(peer.make_problem(setup, int(n)), settings(setup.scenario.h, rule))
                peer.start(ctrl, setup, inputs[0])
                for x, t, c, d in inputs[1:]:
                    ctrl.step(x, t, c0=c, dtil=d)
                failed += ctrl.failures > 0
                refreshes.append(float(np.mean(ctrl.log.refreshed[1:ctrl.log.n])))
            print(f"{scen} N={n} {rule}: replays with a failed tick {failed} of {a.reps}, "
                  f"refreshes per tick {np.mean(refreshes):.3f}", flush=True)


if __name__ == "__main__":
    main()
