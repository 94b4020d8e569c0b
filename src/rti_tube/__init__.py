"""rti_tube: real-time-iteration dynamic tube-MPC for underactuated mechanical systems."""

from .errors import ModelError as ModelError
from .errors import RtiTubeError as RtiTubeError
from .errors import SettingsError as SettingsError
from .errors import SolveError as SolveError

__version__ = "0.1.0"
