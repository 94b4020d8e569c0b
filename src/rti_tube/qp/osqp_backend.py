"""OSQP behind the QPBackend protocol (the only module that imports osqp)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import osqp
import scipy.sparse as sps
from numba import njit

from .._typing import FloatArray
from .._validate import positive
from ..errors import SettingsError, SolveError
from .backend import QPResult, QPStatus

__all__ = ["OSQPSettings", "OSQPBackend"]

#: Bounds at least this large are infinite for rti_tube (``transcription.nlp.INF`` is 1e30).
_INF = 1e29
#: Finite stand-in for an infinite bound of a type-stable row: below OSQP's own infinity
#: threshold (``OSQP_INFTY * MIN_SCALING = 1e26``), so OSQP sees an inequality, not a free row.
_BIG = 1e20


@njit(cache=True, nogil=True)
def _stabilize_bounds(l, u, rows, band, lo, hi):  # pragma: no cover - numba
    """``lo, hi = l, u`` with the ``rows`` kept in OSQP's inequality class (see ``set_stable_rows``)."""
    lo[:] = l
    hi[:] = u
    for k in range(rows.shape[0]):
        i = rows[k]
        a = l[i]
        b = u[i]
        if a <= -_INF:
            a = -_BIG
        if b >= _INF:
            b = _BIG
        if b - a < 2.0 * band:
            m = 0.5 * (a + b)
            a = m - band
            b = m + band
        lo[i] = a
        hi[i] = b


@dataclass(frozen=True, slots=True, kw_only=True)
class OSQPSettings:
    """OSQP options used by rti_tube (names as in OSQP; see its documentation).

    The defaults suit a real-time iteration: moderate tolerances, no polishing, warm starts,
    and a fixed ``adaptive_rho_interval`` so that iterates are repeatable tick to tick.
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
    #: default since issue 5): the classic primal/dual residual test alone. A warm-started RTI solve
    #: then stops much sooner: inertia-wheel P3, 121 nodes, 119 ticks: iterations p50 30 -> 25,
    #: p99 496 -> 64, max 645 -> 70, closed-loop max error within 0.4 % (``bench/speed_lab.py``).
    #: :meth:`accurate` keeps the gap test.
    check_dualgap: bool = False

    def __post_init__(self) -> None:
        for name in ("eps_abs", "eps_rel", "eps_prim_inf", "eps_dual_inf", "rho", "sigma"):
            positive(getattr(self, name), name)
        if not 0.0 < self.alpha < 2.0:
            raise SettingsError(f"`alpha` must lie in (0, 2), got {self.alpha}.")
        if self.max_iter < 1:
            raise SettingsError(f"`max_iter` must be >= 1, got {self.max_iter}.")
        if self.adaptive_rho_interval < 0 or self.check_termination < 0 or self.scaling < 0:
            raise SettingsError("`adaptive_rho_interval`, `check_termination` and `scaling` must be >= 0.")
        if not (math.isfinite(self.time_limit) and self.time_limit >= 0.0):
            raise SettingsError(f"`time_limit` must be >= 0 [s], got {self.time_limit}.")

    @classmethod
    def accurate(cls) -> OSQPSettings:
        """Tight tolerances and polishing, for SQP to convergence and reference solves."""
        return cls(eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, polishing=True, adaptive_rho_interval=0,
                   check_termination=10, check_dualgap=True)


_STATUS = {  # OSQP's status_val (osqp.SolverStatus) -> ours
    1: QPStatus.SOLVED,
    2: QPStatus.SOLVED_INACCURATE,
    3: QPStatus.PRIMAL_INFEASIBLE,
    4: QPStatus.PRIMAL_INFEASIBLE,
    5: QPStatus.DUAL_INFEASIBLE,
    6: QPStatus.DUAL_INFEASIBLE,
    7: QPStatus.MAX_ITER,
    8: QPStatus.TIME_LIMIT,
    9: QPStatus.NON_CONVEX,
    10: QPStatus.ERROR,
    11: QPStatus.NOT_SOLVED,
}


class OSQPBackend:
    """OSQP 1.x, set up once and updated in place."""

    def __init__(self, settings: OSQPSettings | None = None) -> None:
        self.settings = settings or OSQPSettings()
        self.setups = 0
        #: ``update`` calls that changed ``P`` or ``A`` values (each refactorizes the KKT matrix).
        self.matrix_updates = 0
        #: Internal rho updates summed over all solves (each refactorizes too, with ``adaptive_rho``).
        self.rho_updates = 0
        self._solver: osqp.OSQP | None = None
        self._x = np.zeros(0)
        self._y = np.zeros(0)
        self._max_iter = self.settings.max_iter
        self._stable = np.zeros(0, dtype=np.int64)
        self._band = 0.0
        self._lo = np.zeros(0)
        self._hi = np.zeros(0)
        #: OSQP's info object of the last solve (diagnostics: ``rho_estimate``, residuals).
        self.last_info = None

    def set_stable_rows(self, rows: np.ndarray, band: float) -> None:
        """Keep ``rows`` in one OSQP constraint class for good (call before :meth:`setup`).

        OSQP gives each row a step size by class (free ``rho_min``, inequality ``rho``, equality
        ``1e3 rho``) and *refactorizes the KKT matrix* whenever a bounds update moves a row to
        another class. A shrinking horizon moves the terminal equality one row per tick (free ->
        equality, equality -> free): one refactorization per tick even with a constant matrix.
        For the given rows the backend passes an infinite bound as ``+-1e20`` and widens an
        equality ``l = u = v`` to ``[v - band, v + band]`` (scaled units), so they stay
        inequalities: the equality then holds to ``band``, which should be below the solver
        tolerance (``eps_abs``).
        """
        self._stable = np.ascontiguousarray(rows, dtype=np.int64)
        self._band = float(band)

    def _bounds(self, l: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        if self._stable.shape[0] == 0:
            return l, u
        if self._lo.shape != l.shape:
            self._lo = np.zeros(l.shape[0])
            self._hi = np.zeros(l.shape[0])
        _stabilize_bounds(l, u, self._stable, self._band, self._lo, self._hi)
        return self._lo, self._hi

    def setup(self, P: sps.csc_matrix, q: FloatArray, A: sps.csc_matrix, l: FloatArray, u: FloatArray) -> None:
        l, u = self._bounds(np.asarray(l, dtype=np.float64), np.asarray(u, dtype=np.float64))
        opts = asdict(self.settings)
        if opts["time_limit"] == 0.0:
            opts["time_limit"] = 1e10
        solver = osqp.OSQP()
        try:
            solver.setup(P=sps.csc_matrix(P), q=np.asarray(q, dtype=np.float64), A=sps.csc_matrix(A),
                         l=np.asarray(l, dtype=np.float64), u=np.asarray(u, dtype=np.float64), **opts)
        except Exception as exc:  # OSQP raises ValueError/OSQPException for bad data
            raise SolveError(f"OSQP setup failed: {exc}") from exc
        self._solver = solver
        self.setups += 1
        self._x = np.zeros(A.shape[1])
        self._y = np.zeros(A.shape[0])

    def _need(self) -> osqp.OSQP:
        if self._solver is None:
            raise SettingsError("call `setup` before using the backend.")
        return self._solver

    def update(self, *, Px: FloatArray | None = None, Ax: FloatArray | None = None, q: FloatArray | None = None,
               l: FloatArray | None = None, u: FloatArray | None = None) -> None:
        s = self._need()
        kw = {}
        if q is not None:
            kw["q"] = q
        if self._stable.shape[0] and (l is not None or u is not None):
            if l is None or u is None:
                raise SettingsError("with stable rows, update `l` and `u` together.")
            l, u = self._bounds(l, u)
        if l is not None:
            kw["l"] = l
        if u is not None:
            kw["u"] = u
        if Px is not None:
            kw["Px"] = Px
        if Ax is not None:
            kw["Ax"] = Ax
        if Px is not None or Ax is not None:
            self.matrix_updates += 1
        if kw:
            s.update(**kw)

    def warm_start(self, x: FloatArray, y: FloatArray) -> None:
        self._need().warm_start(x=x, y=y)

    def set_max_iter(self, max_iter: int) -> None:
        it = int(max_iter)
        if it < 1:
            raise SettingsError(f"`max_iter` must be >= 1, got {max_iter}.")
        if it != self._max_iter:
            self._need().update_settings(max_iter=it)
            self._max_iter = it

    def solve(self) -> QPResult:
        s = self._need()
        try:
            res = s.solve(raise_error=False)
        except Exception:  # never let a solver failure escape into a control loop
            return QPResult(QPStatus.ERROR, 0, self._x, self._y, float("nan"), 0.0, 0.0)
        info = res.info
        self.last_info = info
        status = _STATUS.get(int(info.status_val), QPStatus.ERROR)
        x = res.x
        y = res.y
        if x is not None and x.shape == self._x.shape and np.all(np.isfinite(x)):
            np.copyto(self._x, x)
        elif status.ok:
            status = QPStatus.ERROR
        if y is not None and y.shape == self._y.shape and np.all(np.isfinite(y)):
            np.copyto(self._y, y)
        nrho = int(getattr(info, "rho_updates", 0))
        self.rho_updates += nrho
        return QPResult(status, int(info.iter), self._x, self._y, float(info.obj_val), float(info.solve_time),
                        float(getattr(info, "update_time", 0.0)), nrho)
