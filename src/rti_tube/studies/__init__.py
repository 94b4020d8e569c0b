"""The application layer: systems, scenarios, closed-loop experiments, reproduction, campaigns, plots and the CLI.

Nothing in the core (models, integrators, ancillary, transcription, qp, control, sim) imports this
package; it wires the core into closed-loop studies of a :class:`System` -- the paper's two
examples or a user's own -- and into the ``rti-tube`` command. The plotting functions load
matplotlib on first use. A loop written by hand around a :class:`~rti_tube.Supervisor` is
summarized and drawn by :func:`summarize_loop` and :func:`plot_loop`.
"""

from __future__ import annotations

from typing import Any

from .experiment import CONTROLLERS as CONTROLLERS
from .experiment import Loop as Loop
from .experiment import RunResult as RunResult
from .experiment import Setup as Setup
from .experiment import build as build
from .experiment import compute_metrics as compute_metrics
from .experiment import make_controller as make_controller
from .experiment import run_scenario as run_scenario
from .experiment import wire as wire
from .loop import LoopSummary as LoopSummary
from .loop import loop_records as loop_records
from .loop import plot_loop as plot_loop
from .loop import summarize_loop as summarize_loop
from .realtime import run_realtime as run_realtime
from .scenarios import SCENARIOS as SCENARIOS
from .scenarios import ReferenceSpec as ReferenceSpec
from .scenarios import Scenario as Scenario
from .scenarios import get_scenario as get_scenario
from .scenarios import scenario_names as scenario_names
from .system import INERTIA_WHEEL as INERTIA_WHEEL
from .system import SYSTEMS as SYSTEMS
from .system import TWO_MASS as TWO_MASS
from .system import Envelope as Envelope
from .system import System as System
from .system import Units as Units
from .system import derive_scale as derive_scale
from .system import resolve_system as resolve_system

__all__ = ["CONTROLLERS", "Loop", "RunResult", "Setup", "build", "compute_metrics", "make_controller", "run_scenario",
           "wire", "LoopSummary", "summarize_loop", "loop_records", "plot_loop", "run_realtime", "SCENARIOS", "ReferenceSpec", "Scenario", "get_scenario", "scenario_names",
           "INERTIA_WHEEL", "SYSTEMS", "TWO_MASS", "Envelope", "System", "Units", "derive_scale", "resolve_system",
           "plot_run", "plot_comparison", "plot_tick_histogram", "load_spec", "run_campaign", "read_table",
           "CampaignSpec"]

_LAZY = {"plot_run": "plots", "plot_comparison": "plots", "plot_tick_histogram": "plots",
         "load_spec": "campaign", "run_campaign": "campaign", "read_table": "campaign", "CampaignSpec": "campaign"}


def __getattr__(name: str) -> Any:
    # matplotlib and the campaign machinery load on first use only
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'rti_tube.studies' has no attribute {name!r}")
