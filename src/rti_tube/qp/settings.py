"""Settings of the QP backends (plain data: importing this module loads no solver)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

from .._validate import boolean, integer, one_of, real
from ..errors import SettingsError

__all__ = ["OSQPSettings", "PATHS"]

#: The values of :attr:`OSQPSettings.path`.
PATHS = ("python", "compiled")


@dataclass(frozen=True, slots=True, kw_only=True)
class OSQPSettings:
    """OSQP options used by rti_tube (names as in OSQP; see its documentation).

    The defaults suit a real-time iteration: moderate tolerances, no polishing, warm starts,
    and a fixed ``adaptive_rho_interval`` so that iterates are repeatable tick to tick.
    Every field but :attr:`path` is one of OSQP's own settings (:meth:`solver_options`).
    """

    eps_abs: float = 1e-4
    eps_rel: float = 1e-4
    eps_prim_inf: float = 1e-6
    eps_dual_inf: float = 1e-6
    max_iter: int = 4000
    rho: float = 0.1
    sigma: float = 1e-6
    alpha: float = 1.6
    adaptive_rho: bool = True
    adaptive_rho_interval: int = 25
    check_termination: int = 5
    scaling: int = 10
    polishing: bool = False
    warm_starting: bool = True
    time_limit: float = 0.0  # [s], 0 = none
    verbose: bool = False
    #: One step size per constraint class (free / inequality / equality, OSQP's default) or one for
    #: all rows. Per class, OSQP refactorizes whenever a bounds update moves a row to another class.
    rho_is_vec: bool = True
    #: OSQP 1.x by default also stops only when the duality gap is below the tolerances. Off (our
    #: default): the classic primal/dual residual test alone, with which a warm-started RTI solve
    #: stops much sooner at the same closed loop (bench/README.md has the measurement).
    #: :meth:`accurate` keeps the gap test.
    check_dualgap: bool = False
    #: How the backend calls OSQP (not an OSQP setting): ``"python"`` (the default) through the
    #: ``osqp`` package's Python wrapper and its extension, one Python call per update, warm start
    #: and solve; ``"compiled"`` through OSQP's C API from numba-compiled functions
    #: (:mod:`rti_tube.qp.osqp_capi`): the same C solver, set up and called with the same data,
    #: so the same iterates bit for bit. Where that path is unavailable (another ``osqp`` version,
    #: algebra or build; ``osqp_capi.REASON``) the backend takes the Python path and says so once
    #: (a ``logging`` warning); ``OSQPBackend.path`` is the path in use. It lives here, with the
    #: solver's options, because the backend is built from these settings alone
    #: (``SolverSettings.osqp``), so a controller's settings choose it as they choose the rest.
    path: Literal["python", "compiled"] = "python"

    def __post_init__(self) -> None:
        for name in ("eps_abs", "eps_rel"):
            real(getattr(self, name), name, lo=0.0, hi=1e6)
        if self.eps_abs == 0.0 and self.eps_rel == 0.0:
            raise SettingsError("`eps_abs` and `eps_rel` cannot both be 0 (OSQP could never stop).")
        for name in ("eps_prim_inf", "eps_dual_inf"):
            real(getattr(self, name), name, lo=0.0, lo_open=True, hi=1e6)
        real(self.rho, "rho", lo=1e-6, hi=1e6)        # OSQP's own [RHO_MIN, RHO_MAX]
        real(self.sigma, "sigma", lo=0.0, lo_open=True, hi=1e6)
        real(self.alpha, "alpha", lo=0.0, lo_open=True, hi=2.0, hi_open=True)
        integer(self.max_iter, "max_iter", lo=1, hi=2**31 - 1)
        boolean(self.adaptive_rho, "adaptive_rho")
        integer(self.adaptive_rho_interval, "adaptive_rho_interval", lo=0, hi=2**31 - 1)
        integer(self.check_termination, "check_termination", lo=0, hi=2**31 - 1)
        integer(self.scaling, "scaling", lo=0, hi=100)
        boolean(self.polishing, "polishing")
        boolean(self.warm_starting, "warm_starting")
        real(self.time_limit, "time_limit", lo=0.0, hi=1e9, unit="s")
        boolean(self.verbose, "verbose")
        boolean(self.rho_is_vec, "rho_is_vec")
        boolean(self.check_dualgap, "check_dualgap")
        one_of(self.path, "path", PATHS)

    def solver_options(self) -> dict[str, Any]:
        """OSQP's own settings, as the backend passes them to its setup: every field but :attr:`path`,
        with ``time_limit = 0`` (none) as ``1e10`` (OSQP's own 0 is not "no limit")."""
        opts = asdict(self)
        del opts["path"]
        if opts["time_limit"] == 0.0:
            opts["time_limit"] = 1e10
        return opts

    @classmethod
    def accurate(cls) -> OSQPSettings:
        """Tight tolerances and polishing, for SQP to convergence and reference solves."""
        return cls(eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, polishing=True, adaptive_rho_interval=0,
                   check_termination=10, check_dualgap=True)
