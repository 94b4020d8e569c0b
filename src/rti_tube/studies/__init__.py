"""The application layer: systems, scenarios, closed-loop experiments, reproduction, campaigns, plots and the CLI.

Nothing in the core (models, integrators, ancillary, transcription, qp, control, sim) imports this
package; it wires the core into closed-loop studies of a :class:`System` -- the paper's two
examples or a user's own -- and into the ``rti-tube`` command. Every public name loads its module
on first use (matplotlib, the campaign machinery and the solvers alike), so the command's
``--help`` and ``list`` stay light. A loop written by hand around a :class:`~rti_tube.Supervisor` is
summarized and drawn by :func:`summarize_loop` and :func:`plot_loop`; :func:`run_attack` runs a
scenario under an adversarial disturbance inside its declared bounds.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:   # the names below, for type checkers; at run time each loads on first use (__getattr__)
    from .campaign import CampaignSpec as CampaignSpec
    from .campaign import load_spec as load_spec
    from .campaign import read_table as read_table
    from .campaign import run_campaign as run_campaign
    from .experiment import CONTROLLERS as CONTROLLERS
    from .experiment import Loop as Loop
    from .experiment import RunResult as RunResult
    from .experiment import Setup as Setup
    from .experiment import build as build
    from .experiment import compute_metrics as compute_metrics
    from .experiment import default_controller as default_controller
    from .experiment import make_controller as make_controller
    from .experiment import run_scenario as run_scenario
    from .experiment import verdict_line as verdict_line
    from .experiment import wire as wire
    from .loop import LoopSummary as LoopSummary
    from .loop import loop_records as loop_records
    from .loop import plot_loop as plot_loop
    from .loop import summarize_loop as summarize_loop
    from .adversary import Attack as Attack
    from .adversary import AttackResult as AttackResult
    from .adversary import attacks_for as attacks_for
    from .adversary import run_attack as run_attack
    from .plots import plot_comparison as plot_comparison
    from .plots import plot_method as plot_method
    from .plots import plot_run as plot_run
    from .plots import plot_tick_histogram as plot_tick_histogram
    from .realtime import run_realtime as run_realtime
    from .scenarios import SCENARIOS as SCENARIOS
    from .scenarios import get_scenario as get_scenario
    from .scenarios import scenario_names as scenario_names
    from .system import INERTIA_WHEEL as INERTIA_WHEEL
    from .system import SYSTEMS as SYSTEMS
    from .system import TWO_MASS as TWO_MASS
    from .system import Envelope as Envelope
    from .system import ReferenceSpec as ReferenceSpec
    from .system import Scenario as Scenario
    from .system import System as System
    from .system import Units as Units
    from .system import derive_scale as derive_scale
    from .system import resolve_system as resolve_system

__all__ = ["CONTROLLERS", "Loop", "RunResult", "Setup", "build", "compute_metrics", "default_controller",
           "make_controller", "run_scenario", "verdict_line", "wire", "LoopSummary", "summarize_loop", "loop_records",
           "plot_loop", "Attack", "AttackResult", "attacks_for", "run_attack", "run_realtime", "SCENARIOS", "ReferenceSpec", "Scenario",
           "get_scenario", "scenario_names", "INERTIA_WHEEL", "SYSTEMS", "TWO_MASS", "Envelope", "System", "Units",
           "derive_scale", "resolve_system", "plot_run", "plot_method", "plot_comparison", "plot_tick_histogram", "load_spec",
           "run_campaign", "read_table", "CampaignSpec"]

#: The module of each public name.
_EXPORTS: dict[str, str] = {
    **dict.fromkeys(("CONTROLLERS", "Loop", "RunResult", "Setup", "build", "compute_metrics", "default_controller",
                     "make_controller", "run_scenario", "verdict_line", "wire"), "experiment"),
    "run_realtime": "realtime",
    **dict.fromkeys(("LoopSummary", "summarize_loop", "loop_records", "plot_loop"), "loop"),
    **dict.fromkeys(("Attack", "AttackResult", "attacks_for", "run_attack"), "adversary"),
    **dict.fromkeys(("SCENARIOS", "get_scenario", "scenario_names"), "scenarios"),
    **dict.fromkeys(("INERTIA_WHEEL", "SYSTEMS", "TWO_MASS", "Envelope", "System", "Units", "derive_scale",
                     "resolve_system", "ReferenceSpec", "Scenario"), "system"),
    **dict.fromkeys(("plot_run", "plot_method", "plot_comparison", "plot_tick_histogram"), "plots"),
    **dict.fromkeys(("load_spec", "run_campaign", "read_table", "CampaignSpec"), "campaign"),
}


def __getattr__(name: str) -> Any:
    # PEP 562: a public name is imported on first use and then cached in the package's namespace
    where = _EXPORTS.get(name)
    if where is None:
        raise AttributeError(f"module 'rti_tube.studies' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{where}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
