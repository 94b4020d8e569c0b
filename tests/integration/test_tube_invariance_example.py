"""examples/tube_invariance.py on short grids: the sampled tube's promises hold at >= 99 % of the ticks (F3).

The unlimited two-mass case (k_m = 2, the plant's damper b = 9 inside the tube's damping range) and
the inertia wheel with the ancillary law in the loop (the scenario's working tuning, the printed
disturbance inside the tube's force bound), 30 ticks each.
"""

from __future__ import annotations

import re
import runpy
import sys
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "tube_invariance.py"


def _run(capsys, *argv: str) -> list[int]:
    old = sys.argv
    sys.argv = [str(EXAMPLE), *argv]
    try:
        runpy.run_path(str(EXAMPLE), run_name="__main__")
    finally:
        sys.argv = old
    out = capsys.readouterr().out
    ticks = int(re.search(r"(\d+) MPC ticks", out).group(1))  # type: ignore[union-attr]
    inside = [int(v) for v in re.findall(r"in (\d+) \(\d+ %\)", out)]
    assert ticks == 30 and len(inside) == 3, out
    return [100 * v // ticks for v in inside]


@pytest.mark.parametrize("argv", [
    ("two_mass", "p3_tube", "k_m=2.0", "tf=7.5", "n_intervals=30"),
    ("inertia_wheel", "p3_tube", "tf=0.0375", "n_intervals=30"),
])
def test_the_true_state_stays_in_the_planned_sampled_tube(capsys, argv) -> None:
    assert min(_run(capsys, *argv)) >= 99
