"""rti_tube: real-time-iteration dynamic tube-MPC for underactuated mechanical systems.

Everything a user's own loop needs is here, ``import rti_tube as rt``:

* models and designs: :class:`SymbolicModel`, :class:`MechanicalModel`, :class:`IdaPbcDesign`,
  :class:`TubeSettings`, the sampled-data tube (:class:`TubeBounds`, :func:`sampled_tube`,
  :func:`sampled_tightening`; docs/decisions.md F2, F3), the dynamic sampled tube (:class:`TubeGain`,
  :func:`gain_directions`, :func:`tube_window`, :func:`evaluate_tightening`; D1-D4), the observer, the condition checks; the paper's examples in
  :mod:`rti_tube.systems`;
* problems P1-P3 (:class:`FeedforwardProblem`, :class:`BaselineMPCProblem`,
  :class:`TubeMPCProblem`) on a :class:`Horizon` with a :class:`Reference` and a :class:`Scaling`;
* solvers: :func:`solve_feedforward` (P1), :func:`solve_sqp`, the :class:`RTIController` and
  Algorithm 1 (:class:`Supervisor`) with its safety layer (:class:`GateSettings`, :class:`TickEvent`;
  ``docs/robustness.md``);
* simulation: :class:`Plant` and the embedded-style :class:`FixedRateRunner`;
* the QP backend protocol, statuses and errors.

The application layer (systems, scenarios, closed-loop experiments, reproduction, campaigns,
plots, the ``rti-tube`` command) is :mod:`rti_tube.studies`; its front names (:class:`System`,
:class:`Scenario`, :class:`ReferenceSpec`, :func:`run_scenario`) are here too.

Layers (each imports only from the ones before it): ``codegen`` / ``parameters`` / ``point``
-> ``models`` -> ``integrators`` -> ``ancillary`` -> ``systems`` -> ``sim.plant`` ->
``transcription`` -> ``qp`` -> ``control`` -> ``sim.runner`` -> ``studies``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:   # the names below, for type checkers; at run time each loads on first use (__getattr__)
    from . import systems as systems
    from .ancillary.conditions import ConditionsReport as ConditionsReport
    from .ancillary.conditions import check_conditions as check_conditions
    from .ancillary.conditions import linearize_closed_loop as linearize_closed_loop
    from .ancillary.conditions import zoh_spectral_radius as zoh_spectral_radius
    from .ancillary.ida_pbc import IdaPbcDesign as IdaPbcDesign
    from .ancillary.observer import DisturbanceObserver as DisturbanceObserver
    from .ancillary.observer import observer_gain as observer_gain
    from .ancillary.sampled_tube import SampledTightening as SampledTightening
    from .ancillary.sampled_tube import SampledTube as SampledTube
    from .ancillary.sampled_tube import TubeBounds as TubeBounds
    from .ancillary.dynamic_tube import TubeGain as TubeGain
    from .ancillary.dynamic_tube import evaluate_tightening as evaluate_tightening
    from .ancillary.dynamic_tube import gain_directions as gain_directions
    from .ancillary.dynamic_tube import tube_window as tube_window
    from .ancillary.sampled_tube import sampled_tightening as sampled_tightening
    from .ancillary.sampled_tube import sampled_tube as sampled_tube
    from .ancillary.tube import TubeSettings as TubeSettings
    from .ancillary.tube import backward_euler_width as backward_euler_width
    from .control.feedforward import Feedforward as Feedforward
    from .control.feedforward import policy_input_reference as policy_input_reference
    from .control.feedforward import solve_feedforward as solve_feedforward
    from .control.rti import RTIController as RTIController
    from .control.rti_log import RTILog as RTILog
    from .control.rti import RTISettings as RTISettings
    from .qp.ldl import QuasiDefiniteLDL as QuasiDefiniteLDL
    from .qp.predictor import TangentialPredictor as TangentialPredictor
    from .control.rti_settings import BudgetSettings as BudgetSettings
    from .control.rti_settings import FrozenJacobian as FrozenJacobian
    from .control.rti_settings import IterationSettings as IterationSettings
    from .control.rti_settings import PresolveSettings as PresolveSettings
    from .control.rti_settings import RowSettings as RowSettings
    from .control.rti_settings import SolverSettings as SolverSettings
    from .control.rti_settings import StableRows as StableRows
    from .control.rti_log import RTIStatus as RTIStatus
    from .control.sqp import SQPResult as SQPResult
    from .control.sqp import SQPSettings as SQPSettings
    from .control.sqp import SQPStatus as SQPStatus
    from .control.sqp import solve_sqp as solve_sqp
    from .control.supervisor import Supervisor as Supervisor
    from .control.tick_log import SupervisorLog as SupervisorLog
    from .control.supervisor_settings import SupervisorSettings as SupervisorSettings
    from .control.tick_log import TickEvent as TickEvent
    from .control.switching import TubeSwitch as TubeSwitch
    from .control.supervisor import tube_width_step as tube_width_step
    from .control.gate_settings import GateSettings as GateSettings
    from .control.gate_settings import GateStatus as GateStatus
    from .control.gate import MeasurementGate as MeasurementGate
    from .control.gate_bounds import DeclaredBounds as DeclaredBounds
    from .control.gate_bounds import declared_bounds as declared_bounds
    from .control.recovery import RecoveryLimiter as RecoveryLimiter
    from .control.recovery import RecoverySettings as RecoverySettings
    from ._threads import limit_blas_threads as limit_blas_threads
    from .errors import ModelError as ModelError
    from .errors import RtiTubeError as RtiTubeError
    from .errors import SettingsError as SettingsError
    from .errors import SolveError as SolveError
    from .errors import UsageError as UsageError
    from .integrators.generalized_alpha import GeneralizedAlpha as GeneralizedAlpha
    from .integrators.generalized_alpha import GeneralizedAlphaStepper as GeneralizedAlphaStepper
    from .models.base import MechanicalModel as MechanicalModel
    from .models.symbolic import SymbolicModel as SymbolicModel
    from .parameters import ParameterSet as ParameterSet
    from .point import PointLayout as PointLayout
    from .qp.backend import QPBackend as QPBackend
    from .qp.backend import QPResult as QPResult
    from .qp.backend import QPStatus as QPStatus
    from .qp.settings import OSQPSettings as OSQPSettings
    from .sim.plant import Plant as Plant
    from .sim.runner import FixedRateRunner as FixedRateRunner
    from .sim.runner import FixedRateSettings as FixedRateSettings
    from .sim.runner import VirtualClock as VirtualClock
    from .sim.runner import RealtimeResult as RealtimeResult
    from .sim.runner import RealtimeSummary as RealtimeSummary
    from .sim.runner import TickLog as TickLog
    from .transcription.problems import BaselineMPCProblem as BaselineMPCProblem
    from .transcription.problems import FeedforwardProblem as FeedforwardProblem
    from .transcription.problems import Horizon as Horizon
    from .transcription.problems import Reference as Reference
    from .transcription.problems import Scaling as Scaling
    from .transcription.problems import TubeMPCProblem as TubeMPCProblem
    from . import studies as studies
    from .studies.experiment import run_scenario as run_scenario
    from .studies.system import Envelope as Envelope
    from .studies.system import ReferenceSpec as ReferenceSpec
    from .studies.system import Scenario as Scenario
    from .studies.system import System as System
    from .studies.system import Units as Units

__version__ = "0.1.0"

#: Where each public name lives (relative to this package); ``""`` marks a subpackage. A name loads
#: its module on first use, so ``import rti_tube`` and the ``rti-tube`` command's ``--help`` and
#: ``list`` do not import SymPy, numba or the QP solvers.
_EXPORTS: dict[str, str] = {
    "systems": "",
    "studies": "",
    "ConditionsReport": "ancillary.conditions",
    "check_conditions": "ancillary.conditions",
    "linearize_closed_loop": "ancillary.conditions",
    "zoh_spectral_radius": "ancillary.conditions",
    "IdaPbcDesign": "ancillary.ida_pbc",
    "DisturbanceObserver": "ancillary.observer",
    "observer_gain": "ancillary.observer",
    "SampledTightening": "ancillary.sampled_tube",
    "SampledTube": "ancillary.sampled_tube",
    "TubeBounds": "ancillary.sampled_tube",
    "TubeGain": "ancillary.dynamic_tube",
    "evaluate_tightening": "ancillary.dynamic_tube",
    "gain_directions": "ancillary.dynamic_tube",
    "tube_window": "ancillary.dynamic_tube",
    "sampled_tightening": "ancillary.sampled_tube",
    "sampled_tube": "ancillary.sampled_tube",
    "TubeSettings": "ancillary.tube",
    "backward_euler_width": "ancillary.tube",
    "Feedforward": "control.feedforward",
    "solve_feedforward": "control.feedforward",
    "policy_input_reference": "control.feedforward",
    "RTIController": "control.rti",
    "RTILog": "control.rti_log",
    "RTISettings": "control.rti",
    "RTIStatus": "control.rti_log",
    "QuasiDefiniteLDL": "qp.ldl",
    "TangentialPredictor": "qp.predictor",
    "BudgetSettings": "control.rti_settings",
    "FrozenJacobian": "control.rti_settings",
    "IterationSettings": "control.rti_settings",
    "PresolveSettings": "control.rti_settings",
    "RowSettings": "control.rti_settings",
    "SolverSettings": "control.rti_settings",
    "StableRows": "control.rti_settings",
    "SQPResult": "control.sqp",
    "SQPSettings": "control.sqp",
    "SQPStatus": "control.sqp",
    "solve_sqp": "control.sqp",
    "Supervisor": "control.supervisor",
    "SupervisorLog": "control.tick_log",
    "SupervisorSettings": "control.supervisor_settings",
    "TickEvent": "control.tick_log",
    "TubeSwitch": "control.switching",
    "tube_width_step": "control.supervisor",
    "GateSettings": "control.gate_settings",
    "GateStatus": "control.gate_settings",
    "MeasurementGate": "control.gate",
    "DeclaredBounds": "control.gate_bounds",
    "declared_bounds": "control.gate_bounds",
    "RecoveryLimiter": "control.recovery",
    "RecoverySettings": "control.recovery",
    "limit_blas_threads": "_threads",
    "ModelError": "errors",
    "RtiTubeError": "errors",
    "SettingsError": "errors",
    "SolveError": "errors",
    "UsageError": "errors",
    "GeneralizedAlpha": "integrators.generalized_alpha",
    "GeneralizedAlphaStepper": "integrators.generalized_alpha",
    "MechanicalModel": "models.base",
    "SymbolicModel": "models.symbolic",
    "ParameterSet": "parameters",
    "PointLayout": "point",
    "QPBackend": "qp.backend",
    "QPResult": "qp.backend",
    "QPStatus": "qp.backend",
    "OSQPSettings": "qp.settings",
    "Plant": "sim.plant",
    "FixedRateRunner": "sim.runner",
    "FixedRateSettings": "sim.runner",
    "VirtualClock": "sim.runner",
    "RealtimeResult": "sim.runner",
    "RealtimeSummary": "sim.runner",
    "TickLog": "sim.runner",
    "BaselineMPCProblem": "transcription.problems",
    "FeedforwardProblem": "transcription.problems",
    "Horizon": "transcription.problems",
    "Reference": "transcription.problems",
    "Scaling": "transcription.problems",
    "TubeMPCProblem": "transcription.problems",
    "run_scenario": "studies.experiment",
    "ReferenceSpec": "studies.system",
    "Scenario": "studies.system",
    "Envelope": "studies.system",
    "System": "studies.system",
    "Units": "studies.system",
}

__all__ = [
    # models and designs
    "MechanicalModel", "SymbolicModel", "ParameterSet", "PointLayout", "IdaPbcDesign", "TubeSettings",
    "DisturbanceObserver", "observer_gain", "backward_euler_width",
    "TubeBounds", "SampledTube", "SampledTightening", "sampled_tube", "sampled_tightening",
    "TubeGain", "gain_directions", "tube_window", "evaluate_tightening", "ConditionsReport", "check_conditions",
    "linearize_closed_loop", "zoh_spectral_radius", "GeneralizedAlpha", "GeneralizedAlphaStepper", "systems",
    # problems
    "Horizon", "Reference", "Scaling", "FeedforwardProblem", "BaselineMPCProblem", "TubeMPCProblem",
    # solvers and controllers
    "Feedforward", "solve_feedforward", "policy_input_reference", "SQPSettings", "SQPResult", "SQPStatus", "solve_sqp",
    "RTISettings", "SolverSettings", "IterationSettings", "FrozenJacobian", "PresolveSettings", "BudgetSettings",
    "RowSettings", "StableRows", "RTIStatus", "RTILog", "RTIController", "SupervisorSettings", "SupervisorLog", "Supervisor",
    "TubeSwitch",
    # the safety layer (docs/robustness.md)
    "GateSettings", "GateStatus", "MeasurementGate", "TickEvent", "tube_width_step", "DeclaredBounds", "declared_bounds",
    "RecoverySettings", "RecoveryLimiter",
    # QP backend
    "QPBackend", "QPResult", "QPStatus", "OSQPSettings", "TangentialPredictor", "QuasiDefiniteLDL",
    # simulation
    "Plant", "FixedRateRunner", "VirtualClock", "FixedRateSettings", "RealtimeResult", "RealtimeSummary", "TickLog",
    "limit_blas_threads",
    # errors
    "RtiTubeError", "ModelError", "SettingsError", "SolveError", "UsageError",
    # the application layer (rti_tube.studies): a user's system, scenarios, closed-loop runs
    "studies", "System", "Units", "Envelope", "Scenario", "ReferenceSpec", "run_scenario",
]


def __getattr__(name: str) -> Any:
    # PEP 562: a public name is imported on first use and then cached in the module's namespace
    where = _EXPORTS.get(name)
    if where is None:
        raise AttributeError(f"module 'rti_tube' has no attribute {name!r}")
    import importlib

    value = importlib.import_module(f".{where or name}", __name__)
    if where:
        value = getattr(value, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
