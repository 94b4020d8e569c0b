"""rti_tube: real-time-iteration dynamic tube-MPC for underactuated mechanical systems.

Layers (each imports only from the ones before it): ``codegen`` / ``parameters`` / ``point``
-> ``models`` -> ``integrators`` -> ``ancillary`` -> ``systems`` -> ``sim`` -> ``transcription``
-> ``qp`` -> ``control``.
"""

from .ancillary.conditions import ConditionsReport as ConditionsReport
from .ancillary.conditions import check_conditions as check_conditions
from .ancillary.conditions import linearize_closed_loop as linearize_closed_loop
from .ancillary.conditions import zoh_spectral_radius as zoh_spectral_radius
from .ancillary.ida_pbc import IdaPbcDesign as IdaPbcDesign
from .ancillary.observer import DisturbanceObserver as DisturbanceObserver
from .ancillary.observer import observer_gain as observer_gain
from .ancillary.tube import TubeSettings as TubeSettings
from .ancillary.tube import backward_euler_width as backward_euler_width
from .errors import ModelError as ModelError
from .errors import RtiTubeError as RtiTubeError
from .errors import SettingsError as SettingsError
from .errors import SolveError as SolveError
from .integrators.generalized_alpha import GeneralizedAlpha as GeneralizedAlpha
from .integrators.generalized_alpha import GeneralizedAlphaStepper as GeneralizedAlphaStepper
from .models.base import MechanicalModel as MechanicalModel
from .models.symbolic import SymbolicModel as SymbolicModel
from .parameters import ParameterSet as ParameterSet
from .point import PointLayout as PointLayout
from .sim.plant import Plant as Plant
from . import systems as systems

__version__ = "0.1.0"
