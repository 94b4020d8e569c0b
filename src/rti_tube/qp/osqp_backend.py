"""OSQP behind the QPBackend protocol (with :mod:`.osqp_capi`, its C API, the only modules that import osqp)."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
import osqp
import scipy.sparse as sps
from numba import njit

from .._typing import FloatArray
from ..errors import SettingsError, SolveError
from .backend import QPResult, QPStatus
from ..transcription.nlp import INF, INF_THRESHOLD
from .settings import OSQPSettings

if TYPE_CHECKING:
    from . import osqp_capi

__all__ = ["OSQPSettings", "OSQPBackend"]

_INF = INF_THRESHOLD
#: Finite stand-in for an infinite bound of a type-stable row: below OSQP's own infinity
#: threshold (``OSQP_INFTY * MIN_SCALING = 1e26``), so OSQP sees an inequality, not a free row.
_BIG = 1e20
_FREE = INF  # bounds of a free row (numba reads module globals as constants)

_log = logging.getLogger(__name__)
#: The fallback from the compiled path to the Python one is reported once per process.
_fallback_warned = False
_EMPTY = np.zeros(0)


def _capi() -> Any:
    """The C path's module (:mod:`.osqp_capi`), imported on first use: its import checks and probe solve cost
    about 0.5 s, which a process on the default Python path does not pay."""
    from . import osqp_capi

    return osqp_capi


def _choose_path(settings: OSQPSettings) -> str:
    """The path a backend with ``settings`` takes: ``settings.path``, or ``"python"`` when the C path is unavailable."""
    global _fallback_warned
    if settings.path != "compiled":
        return "python"
    if _capi().AVAILABLE:
        return "compiled"
    if not _fallback_warned:
        _fallback_warned = True
        _log.warning("rti_tube: OSQPSettings(path='compiled') asked for, but OSQP's C path is unavailable (%s); "
                     "the QP backend uses osqp's Python wrapper instead.", _capi().REASON)
    return "python"


def _c_array(a: FloatArray | None) -> np.ndarray:
    """``a`` as the compiled functions take it (contiguous float64; an empty array for ``None``)."""
    return _EMPTY if a is None else np.ascontiguousarray(a, dtype=np.float64)


def _c_check(flag: int, what: str) -> None:
    if flag != 0:
        raise SolveError(f"OSQP {what} failed with code {flag}"
                         + (f" ({_OSQP_ERRORS[flag]})." if flag in _OSQP_ERRORS else "."))


class _CInfo:
    """OSQP's info structure of a C-path solver, read on access (as the extension's ``info`` is a live view)."""

    __slots__ = ("_cs",)

    def __init__(self, cs: osqp_capi.CSolver) -> None:
        self._cs = cs   # kept alive with the view: its structure is read, never a freed one

    def __getattr__(self, name: str) -> Any:
        try:
            return self._cs.info()[name]
        except (KeyError, SettingsError):
            raise AttributeError(name) from None


@njit(cache=True, nogil=True)
def _bad_entry(x, allow_inf):  # pragma: no cover - numba
    """Index of the first NaN (or, unless ``allow_inf``, infinite) entry of ``x``; -1 if none."""
    for i in range(x.shape[0]):
        v = x[i]
        if v != v or (not allow_inf and (v == np.inf or v == -np.inf)):
            return i
    return -1


def _check_data(name: str, x: FloatArray | None, allow_inf: bool = False) -> None:
    """Refuse QP data that OSQP would reject (it prints to the C stderr and returns a bare code otherwise)."""
    if x is None:
        return
    v = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
    i = int(_bad_entry(v, allow_inf))
    if i >= 0:
        raise SolveError(f"QP data `{name}` has a {'NaN' if v[i] != v[i] else 'non-finite'} entry at index {i}; "
                         "not passed to OSQP.")


@njit(cache=True, nogil=True)
def _clip_into(l, u, big, lo, hi):  # pragma: no cover - numba
    """``lo = max(l, -big)``, ``hi = min(u, big)`` (what OSQP's Python ``update`` does, without allocating)."""
    for i in range(l.shape[0]):
        a = l[i]
        b = u[i]
        lo[i] = a if a > -big else -big
        hi[i] = b if b < big else big


@njit(cache=True, nogil=True)
def _row_class(a, b):  # pragma: no cover - numba
    """OSQP's constraint class of a row with bounds ``a, b``: 0 free, 1 inequality, 2 equality (``u - l < 1e-4``)."""
    if a <= -_INF and b >= _INF:
        return 0
    if b - a < 1e-4:
        return 2
    return 1


@njit(cache=True, nogil=True)
def _stable_band(a, b, band):  # pragma: no cover - numba
    """The bounds of a stable row: infinite ends at ``+-_BIG``, an equality widened to ``mid +- band``."""
    if a <= -_INF:
        a = -_BIG
    if b >= _INF:
        b = _BIG
    if b - a < 2.0 * band:
        m = 0.5 * (a + b)
        a = m - band
        b = m + band
    return a, b


@njit(cache=True, nogil=True)
def _class_changes(l, u, cls):  # pragma: no cover - numba
    """Rows whose OSQP constraint class (0 free, 1 inequality, 2 equality) changes with ``l, u``; updates ``cls``.

    OSQP (``rho_is_vec``) gives each class its own step size and refactorizes the KKT matrix when
    a bounds update moves any row to another class: a nonzero count is one refactorization.
    """
    n = 0
    for i in range(l.shape[0]):
        c = _row_class(l[i], u[i])
        if c != cls[i]:
            cls[i] = c
            n += 1
    return n


@njit(cache=True, nogil=True)
def _stabilize_bounds(l, u, rows, band, lo, hi):  # pragma: no cover - numba
    """``lo, hi = l, u`` with the ``rows`` kept in OSQP's inequality class (see ``set_stable_rows``)."""
    lo[:] = l
    hi[:] = u
    for k in range(rows.shape[0]):
        i = rows[k]
        a, b = _stable_band(l[i], u[i], band)
        lo[i] = a
        hi[i] = b


@njit(cache=True, nogil=True)
def _merge_values(full, perm, ex_pos, ex_row, active, out):  # pragma: no cover - numba
    """Values of the merged matrix: the full ones permuted, the inactive exclusive rows' entries zeroed."""
    for i in range(perm.shape[0]):
        out[i] = full[perm[i]]
    for k in range(ex_pos.shape[0]):
        if ex_row[k] != active:
            out[ex_pos[k]] = 0.0


@njit(cache=True, nogil=True)
def _merge_bounds(l, u, keep, ex, lo, hi):  # pragma: no cover - numba
    """Bounds of the merged rows (the kept ones, then the merged row); returns the active exclusive row or -1."""
    for i in range(keep.shape[0]):
        lo[i] = l[keep[i]]
        hi[i] = u[keep[i]]
    act = -1
    for k in range(ex.shape[0]):
        j = ex[k]
        if l[j] > -_INF or u[j] < _INF:
            act = j
            break
    r = keep.shape[0]
    if act >= 0:
        lo[r] = l[act]
        hi[r] = u[act]
    else:
        lo[r] = -_FREE
        hi[r] = _FREE
    return act


@njit(cache=True, nogil=True)
def _fused_bounds(l, u, q, keep, ex, active, cls, big, lo, hi, stable, band):  # pragma: no cover - numba
    """The bounds update of :meth:`OSQPBackend.update_vectors` in one pass; 0 when it may go straight to OSQP.

    Writes the (merged, when ``keep``/``ex`` are given; widened as :func:`_stabilize_bounds` does on
    the rows flagged in ``stable``, when given) bounds clipped to ``+-big`` into ``lo, hi`` and
    returns 0, or returns without a push: 1 for a NaN (or infinite ``q``) entry, 2 for a row that
    changes its OSQP constraint class (``cls``, see :func:`_class_changes`) or a change of the active
    exclusive row. Either case goes through the full :meth:`OSQPBackend.update`, which reports and
    counts it.
    """
    for i in range(q.shape[0]):
        v = q[i]
        if v != v or v == np.inf or v == -np.inf:
            return 1
    merged = ex.shape[0] > 0   # (keep may be empty: every row exclusive)
    m = keep.shape[0] if merged else l.shape[0]
    for i in range(m):
        j = keep[i] if merged else i
        a = l[j]
        b = u[j]
        if a != a or b != b:
            return 1
        if stable.shape[0] > 0 and stable[i]:
            a, b = _stable_band(a, b, band)
        if _row_class(a, b) != cls[i]:
            return 2
        lo[i] = a if a > -big else -big
        hi[i] = b if b < big else big
    if merged:
        act = -1
        for k in range(ex.shape[0]):
            j = ex[k]
            if l[j] != l[j] or u[j] != u[j]:
                return 1
            if act < 0 and (l[j] > -_INF or u[j] < _INF):
                act = j
        if act != active:
            return 2
        a = l[act] if act >= 0 else -_FREE
        b = u[act] if act >= 0 else _FREE
        if _row_class(a, b) != cls[m]:
            return 2
        lo[m] = a if a > -big else -big
        hi[m] = b if b < big else big
    return 0


@njit(cache=True, nogil=True)
def _expand_dual(yr, keep, ex, act, y):  # pragma: no cover - numba
    for k in range(ex.shape[0]):
        y[ex[k]] = 0.0
    for i in range(keep.shape[0]):
        y[keep[i]] = yr[i]
    if act >= 0:
        y[act] = yr[keep.shape[0]]


@njit(cache=True, nogil=True)
def _reduce_dual(y, keep, act, yr):  # pragma: no cover - numba
    for i in range(keep.shape[0]):
        yr[i] = y[keep[i]]
    yr[keep.shape[0]] = y[act] if act >= 0 else 0.0


class _ExclusiveRows:
    """Row map of :meth:`OSQPBackend.set_exclusive_rows`: the exclusive rows become one row (appended last)."""

    def __init__(self, A: sps.csc_matrix, rows: np.ndarray) -> None:
        m, n = A.shape
        ex = np.unique(np.asarray(rows, dtype=np.int64))
        if ex.size < 2 or ex[0] < 0 or ex[-1] >= m:
            raise SettingsError("exclusive rows: give at least two valid row indices.")
        keep = np.setdiff1d(np.arange(m, dtype=np.int64), ex)
        rmap = np.empty(m, dtype=np.int64)
        rmap[keep] = np.arange(keep.shape[0])
        rmap[ex] = keep.shape[0]
        A = sps.csc_matrix(A)
        A.sort_indices()
        coo = A.tocoo()
        nnz = coo.data.shape[0]
        red = sps.csc_matrix((np.arange(1, nnz + 1, dtype=np.float64), (rmap[coo.row], coo.col)),
                             shape=(keep.shape[0] + 1, n))
        red.sort_indices()
        if red.nnz != nnz:
            raise SettingsError("exclusive rows share a column: they cannot be merged into one row.")
        self.perm = np.ascontiguousarray(red.data.astype(np.int64) - 1)
        orig_row = coo.row[self.perm]
        is_ex = np.isin(orig_row, ex)
        self.ex_pos = np.ascontiguousarray(np.nonzero(is_ex)[0], dtype=np.int64)
        self.ex_row = np.ascontiguousarray(orig_row[is_ex], dtype=np.int64)
        self.keep, self.ex = keep, ex
        self.indices, self.indptr = red.indices.copy(), red.indptr.copy()
        self.m, self.m_red, self.n = m, keep.shape[0] + 1, n
        self.A_full = A.data.copy()
        self.A_red = np.zeros(nnz)
        self.lo = np.zeros(self.m_red)
        self.hi = np.zeros(self.m_red)
        self.y_red = np.zeros(self.m_red)
        self.active = -1

    def matrix(self) -> sps.csc_matrix:
        _merge_values(self.A_full, self.perm, self.ex_pos, self.ex_row, self.active, self.A_red)
        return sps.csc_matrix((self.A_red.copy(), self.indices, self.indptr), shape=(self.m_red, self.n))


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


#: OSQP 1.x's error codes (``osqp_error_type``), for messages that say more than the number.
_OSQP_ERRORS = {1: "data validation error", 2: "settings validation error", 3: "linear system solver load error",
                4: "linear system solver initialization error", 5: "non-convex problem", 6: "memory allocation error",
                7: "workspace not initialized"}


def _osqp_error(exc: BaseException) -> str:
    """OSQP's exception text, with the meaning of a bare error code."""
    text = str(exc).strip()
    code = text.rsplit(" ", 1)[-1].rstrip(".")
    if code.isdigit() and int(code) in _OSQP_ERRORS:
        return f"{text} ({_OSQP_ERRORS[int(code)]})"
    return text


class OSQPBackend:
    """OSQP 1.x, set up once and updated in place.

    Pickling (and ``copy.deepcopy``) is supported. OSQP's solver object itself cannot be pickled, and
    its state is more than the data last pushed: the Ruiz scaling is recomputed from the data it
    holds at every matrix update, its step size ``rho`` adapts inside a solve, and its iterate
    carries over to the next solve. None of that can be read back from OSQP. The backend therefore
    keeps the data as last pushed to OSQP (problem-sized buffers, written in place at each push),
    the last iterate it set or received, and reads the current ``rho`` when pickled; from these
    :meth:`_rebuild` sets a new solver up. Pickling rebuilds the pickled backend's own solver in
    the same way, so the original and the copy continue from the same solver state and run the
    same iterations, bit for bit, in this or another process (one KKT factorization each).

    ``settings.path`` chooses how OSQP is called (:attr:`OSQPSettings.path`, :attr:`path`):
    through its Python wrapper's extension, or, with ``"compiled"``, through OSQP's C API from the
    compiled functions of :mod:`.osqp_capi` (the solver owned by a :class:`~.osqp_capi.CSolver`).
    Both paths set the solver up with the same data and settings and make the same C calls in the
    same order (vector and matrix-value updates, warm starts, solves, ``osqp_update_rho`` for
    :meth:`set_rho`, ``osqp_update_settings`` with the settings set up from for
    :meth:`set_max_iter`), so every feature of the one is on the other and the results are the
    same bit for bit. A C call that fails raises :class:`~rti_tube.SolveError` where the
    extension raises ``ValueError``; a failed solve is a ``QPStatus.ERROR`` result on both.
    """

    def __init__(self, settings: OSQPSettings | None = None) -> None:
        self.settings = settings or OSQPSettings()
        self.setups = 0
        #: ``update`` calls that changed ``P`` or ``A`` values (each refactorizes the KKT matrix).
        self.matrix_updates = 0
        #: Internal rho updates summed over all solves (each refactorizes too, with ``adaptive_rho``).
        self.rho_updates = 0
        self._solver: osqp.OSQP | None = None
        self._ext = None
        self._infty = 1e30
        self._lclip = np.zeros(0)
        self._uclip = np.zeros(0)
        self._x = np.zeros(0)
        self._y = np.zeros(0)
        self._max_iter = self.settings.max_iter
        self._stable = np.zeros(0, dtype=np.int64)
        self._band = 0.0
        self._lo = np.zeros(0)
        self._hi = np.zeros(0)
        self._ex_rows: np.ndarray | None = None
        self._ex: _ExclusiveRows | None = None
        #: Bounds updates that moved a row to another OSQP constraint class (each refactorizes, with
        #: ``rho_is_vec``; OSQP's own test is ``u - l < 1e-4`` on its scaled bounds, mirrored here).
        self.class_changes = 0
        #: Wall time [s] spent in matrix updates (the KKT refactorization) and in ``solve`` calls, summed.
        self.t_factor = 0.0
        self.t_solve = 0.0
        self._cls = np.zeros(0, dtype=np.int64)
        self._noq = np.zeros(0)
        self._stable_mask = np.zeros(0, dtype=np.bool_)
        #: :meth:`update_vectors` calls that went to OSQP in the fused pass (the others went through ``update``).
        self.fused_updates = 0
        self._nokeep = np.zeros(0, dtype=np.int64)
        #: OSQP's info object of the last solve (diagnostics: ``rho_estimate``, residuals): the
        #: extension's live view on the Python path, one reading the C structure on the compiled path.
        self.last_info: Any = None
        #: Solvers set up again from the held data (pickling, :meth:`_rebuild`); not in :attr:`setups`.
        self.rebuilds = 0
        # what OSQP holds, in its own (reduced, clipped) space: the data as last pushed and the
        # iterate last set or returned (for pickling: :meth:`__getstate__`)
        self._cur_P: sps.csc_matrix | None = None
        self._cur_A: sps.csc_matrix | None = None
        self._cur_q = np.zeros(0)
        self._cur_l = np.zeros(0)
        self._cur_u = np.zeros(0)
        self._it_x = np.zeros(0)
        self._it_y = np.zeros(0)
        self._it_valid = False
        self._rho_now = float(self.settings.rho)
        self._path = _choose_path(self.settings)
        #: The C-path solver (``path == "compiled"``, once set up); ``_solver`` stays None then.
        self._cs: osqp_capi.CSolver | None = None
        self._c_info: _CInfo | None = None

    @property
    def path(self) -> str:
        """The path in use: ``"python"`` or ``"compiled"`` (``settings.path``, unless the C path is unavailable)."""
        return self._path

    @property
    def is_setup(self) -> bool:
        return self._solver is not None or self._cs is not None

    # --------------------------------------------------------------- pickling
    def __getstate__(self) -> dict[str, object]:
        """The backend without OSQP's solver object (which cannot be pickled): the data, iterate and
        ``rho`` that OSQP holds. A set-up solver is rebuilt from them here as well, so the pickled
        backend and its copy continue identically (class docstring)."""
        if self.is_setup:
            self._rho_now = self._current_rho()
            self._rebuild()
        state = self.__dict__.copy()
        state["_was_setup"] = self.is_setup
        state["_solver"] = None
        state["_ext"] = None
        state["_cs"] = None
        state["_c_info"] = None
        state["last_info"] = None
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        was_setup = bool(state.pop("_was_setup", False))
        self.__dict__.update(state)
        self._path = _choose_path(self.settings)   # this process's C path may be unavailable
        if was_setup:
            self._rebuild()

    def _current_rho(self) -> float:
        """OSQP's step size now (``adaptive_rho`` moves it inside a solve)."""
        if self._cs is not None:
            return self._cs.current_rho()
        ext = self._ext
        get = getattr(ext, "get_settings", None)
        if get is not None:
            return float(get().rho)
        return float(self._rho_now)

    def _rebuild(self) -> None:
        """Set a new OSQP solver up from the held data, ``rho`` and iterate (one KKT factorization)."""
        if self._cur_P is None or self._cur_A is None:
            raise SettingsError("call `setup` before rebuilding the backend.")
        rho = min(max(self._rho_now, 1e-6), 1e6)
        if self._path == "compiled":
            try:
                cs = _capi().CSolver(self._cur_P, self._cur_q, self._cur_A, self._cur_l, self._cur_u,
                                     replace(self.settings, max_iter=self._max_iter, rho=rho))
            except SolveError as exc:
                raise SolveError(f"OSQP setup from the held data failed: {exc}") from exc
            self._set_c_solver(cs)
            if self._it_valid:
                _c_check(int(_capi().capi_warm_start(cs.handle, self._it_x, self._it_y)), "warm start")
            self.rebuilds += 1
            return
        opts = self.settings.solver_options()
        opts["max_iter"] = self._max_iter
        opts["rho"] = rho
        solver = osqp.OSQP()
        try:
            solver.setup(P=self._cur_P, q=self._cur_q, A=self._cur_A, l=self._cur_l, u=self._cur_u, **opts)
        except Exception as exc:  # the held data was accepted by OSQP before: this is not expected
            raise SolveError(f"OSQP setup from the held data failed: {_osqp_error(exc)}") from exc
        self._solver = solver
        self._ext = getattr(solver, "_solver", None)
        if self._it_valid:
            if self._ext is not None:
                self._ext.warm_start(self._it_x, self._it_y)
            else:
                solver.warm_start(x=self._it_x, y=self._it_y)
        self.rebuilds += 1

    @property
    def factorizations(self) -> int:
        """KKT factorizations so far: setups, matrix updates, rho updates and constraint-class changes."""
        return self.setups + self.matrix_updates + self.rho_updates + self.class_changes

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

    def set_exclusive_rows(self, rows: np.ndarray) -> None:
        """Hand OSQP the ``rows`` as *one* row (call before :meth:`setup`): at most one of them is bounded at a time.

        The shrinking horizon's terminal equality moves one row per tick; OSQP refactorizes the
        KKT matrix whenever a row changes class (free / inequality / equality), so that move
        costs a refactorization in the bounds update on top of the one of the matrix update. Merged, the moving equality is one
        row that always stays an equality: the move becomes a change of the row's coefficients
        (the active row's entries, the others zero), pushed with the tick's matrix update (one
        refactorization), and the free rows leave the KKT system. The rows must not share a
        column. Duals and bounds are mapped back and forth here; callers see the full problem.
        """
        self._ex_rows = np.ascontiguousarray(rows, dtype=np.int64)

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
        m_full = A.shape[0]
        if self._ex_rows is not None:
            if self._stable.shape[0]:
                raise SettingsError("stable rows and exclusive rows cannot be combined.")
            ex = _ExclusiveRows(A, self._ex_rows)
            ex.active = int(_merge_bounds(l, u, ex.keep, ex.ex, ex.lo, ex.hi))
            A = ex.matrix()
            l, u = ex.lo.copy(), ex.hi.copy()
            self._ex = ex
        _check_data("P", sps.csc_matrix(P).data)
        _check_data("q", q)
        _check_data("A", sps.csc_matrix(A).data)
        _check_data("l", l, allow_inf=True)
        _check_data("u", u, allow_inf=True)
        if self._path == "compiled":
            try:
                cs = _capi().CSolver(sps.csc_matrix(P), np.asarray(q, dtype=np.float64), sps.csc_matrix(A),
                                     np.asarray(l, dtype=np.float64), np.asarray(u, dtype=np.float64),
                                       self.settings)
            except SolveError as exc:
                raise SolveError(f"OSQP setup failed: {exc}") from exc
            self._solver = None
            self._ext = None
            self._set_c_solver(cs)
            self._infty = _capi()._INFTY
        else:
            solver = osqp.OSQP()
            try:
                solver.setup(P=sps.csc_matrix(P), q=np.asarray(q, dtype=np.float64), A=sps.csc_matrix(A),
                             l=np.asarray(l, dtype=np.float64), u=np.asarray(u, dtype=np.float64),
                             **self.settings.solver_options())
            except Exception as exc:  # OSQP raises ValueError/OSQPException for bad data
                raise SolveError(f"OSQP setup failed: {_osqp_error(exc)}") from exc
            self._solver = solver
            # OSQP's compiled solver: updates and solves go to it directly (the Python wrapper copies the
            # bounds, builds a namespace of every info field and keeps a derivative cache at each call)
            self._ext = getattr(solver, "_solver", None)
            self._infty = float(solver.constant("OSQP_INFTY"))
        self._cur_P = sps.csc_matrix(P, copy=True)
        self._cur_A = sps.csc_matrix(A, copy=True)
        self._cur_q = np.array(q, dtype=np.float64)
        self._cur_l = np.array(l, dtype=np.float64)
        self._cur_u = np.array(u, dtype=np.float64)
        self._it_x = np.zeros(A.shape[1])
        self._it_y = np.zeros(A.shape[0])
        self._it_valid = False
        self._rho_now = float(self.settings.rho)
        self._lclip = np.zeros(l.shape[0])
        self._uclip = np.zeros(l.shape[0])
        self.setups += 1
        self._mark_stable_rows()
        self._cls = np.full(l.shape[0], -1, dtype=np.int64)
        _class_changes(np.asarray(l, dtype=np.float64), np.asarray(u, dtype=np.float64), self._cls)
        self._x = np.zeros(A.shape[1])
        self._y = np.zeros(m_full)

    def _set_c_solver(self, cs: osqp_capi.CSolver) -> None:
        self._cs = cs
        self.last_info = None
        self._c_info = _CInfo(cs)

    def _need(self) -> osqp.OSQP:
        if self._solver is None:
            raise SettingsError("call `setup` before using the backend.")
        return self._solver

    def _need_c(self) -> osqp_capi.CSolver | None:
        """The C-path solver, or None on the Python path (which must be set up)."""
        if self._cs is None:
            self._need()
        return self._cs

    def update(self, *, Px: FloatArray | None = None, Ax: FloatArray | None = None, q: FloatArray | None = None,
               l: FloatArray | None = None, u: FloatArray | None = None) -> None:
        cs = self._need_c()
        _check_data("Px", Px)
        _check_data("Ax", Ax)
        _check_data("q", q)
        _check_data("l", l, allow_inf=True)
        _check_data("u", u, allow_inf=True)
        kw = {}
        if q is not None:
            kw["q"] = q
        if self._stable.shape[0] and (l is not None or u is not None):
            if l is None or u is None:
                raise SettingsError("with stable rows, update `l` and `u` together.")
            l, u = self._bounds(l, u)
        ex = self._ex
        if ex is not None:
            push_A = Ax is not None
            if Ax is not None:
                np.copyto(ex.A_full, Ax)
            if l is not None or u is not None:
                if l is None or u is None:
                    raise SettingsError("with exclusive rows, update `l` and `u` together.")
                act = int(_merge_bounds(l, u, ex.keep, ex.ex, ex.lo, ex.hi))
                if act != ex.active:
                    ex.active = act
                    push_A = True  # the merged row's coefficients move with the active row
                l, u = ex.lo, ex.hi
            if push_A:
                _merge_values(ex.A_full, ex.perm, ex.ex_pos, ex.ex_row, ex.active, ex.A_red)
                Ax = ex.A_red
        if l is not None:
            kw["l"] = l
        if u is not None:
            kw["u"] = u
        if Px is not None:
            kw["Px"] = Px
        if Ax is not None:
            kw["Ax"] = Ax
        matrix = Px is not None or Ax is not None
        if l is not None and u is not None and self.settings.rho_is_vec and not matrix:
            if _class_changes(l, u, self._cls):
                self.class_changes += 1
        elif l is not None and u is not None:
            _class_changes(l, u, self._cls)   # folded into the refactorization of the matrix update
        if matrix:
            self.matrix_updates += 1
        if kw:
            t0 = time.perf_counter()
            ext = self._ext
            if cs is not None:
                self._c_update(cs, q, l, u, Px, Ax)
            elif ext is None:
                self._need().update(**kw)
            else:
                lc = uc = None
                if l is not None and u is not None:
                    _clip_into(l, u, self._infty, self._lclip, self._uclip)
                    lc, uc = self._lclip, self._uclip
                elif l is not None or u is not None:
                    self._need().update(**{k: v for k, v in kw.items() if k in ("l", "u")})
                if q is not None or lc is not None:
                    ext.update_data_vec(q=q, l=lc, u=uc)
                if matrix:
                    ext.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
            if matrix:
                self.t_factor += time.perf_counter() - t0
            self._hold(q, l, u, Px, Ax)

    def _c_update(self, cs: osqp_capi.CSolver, q: FloatArray | None, l: FloatArray | None, u: FloatArray | None,
                  Px: FloatArray | None, Ax: FloatArray | None) -> None:
        """The pushes of :meth:`update` on the C path, the same C calls in the same order as the Python path's."""
        h = cs.handle
        if (l is None) != (u is None):
            # the Python path: the wrapper's update with the one bound (clipped), then q alone
            _c_check(int(_capi().capi_update_vec(h, _EMPTY, _c_array(l), _c_array(u), cs.lbuf, cs.ubuf)),
                     "vector update")
            if q is not None:
                _c_check(int(_capi().capi_update_vec(h, _c_array(q), _EMPTY, _EMPTY, cs.lbuf, cs.ubuf)),
                         "vector update")
        elif q is not None or l is not None:
            _c_check(int(_capi().capi_update_vec(h, _c_array(q), _c_array(l), _c_array(u), cs.lbuf, cs.ubuf)),
                     "vector update")
        if Px is not None or Ax is not None:
            _c_check(int(_capi().capi_update_mat(h, _c_array(Px), _c_array(Ax))), "matrix update")

    def _hold(self, q: FloatArray | None, l: FloatArray | None, u: FloatArray | None, Px: FloatArray | None,
              Ax: FloatArray | None) -> None:
        """Keep what OSQP now holds (in place; for pickling). Bounds are held clipped to OSQP's infinity."""
        if q is not None:
            np.copyto(self._cur_q, q)
        if l is not None:
            np.clip(l, -self._infty, self._infty, out=self._cur_l)
        if u is not None:
            np.clip(u, -self._infty, self._infty, out=self._cur_u)
        if Px is not None and self._cur_P is not None:
            np.copyto(self._cur_P.data, Px)
        if Ax is not None and self._cur_A is not None:
            np.copyto(self._cur_A.data, Ax)

    def _mark_stable_rows(self) -> None:
        """The stable rows as a mask over the pushed rows (empty without stable rows), for the fused pass."""
        m = self._lclip.shape[0] if self._stable.shape[0] else 0
        self._stable_mask = np.zeros(m, dtype=np.bool_)
        self._stable_mask[self._stable] = True

    def update_vectors(self, q: FloatArray | None, l: FloatArray, u: FloatArray) -> None:
        """``update(q=q, l=l, u=u)`` in one compiled pass and one OSQP call (the tick's vector pushes).

        The same values reach OSQP as through :meth:`update`. Whatever that path must count or refactorize
        for (a NaN entry, a row that changes its constraint class, another active exclusive row),
        and stable rows, go through :meth:`update` itself.
        """
        ext = self._ext
        cs = self._cs
        if (ext is None and cs is None) or l is None or u is None:
            self.update(q=q, l=l, u=u)
            return
        ex = self._ex
        qq = self._noq if q is None else q
        if self._stable.shape[0] and self._stable_mask.shape[0] != self._lclip.shape[0]:
            self._mark_stable_rows()   # rows set after setup
        if ex is None:
            code = _fused_bounds(l, u, qq, self._nokeep, self._nokeep, -1, self._cls, self._infty,
                                 self._lclip, self._uclip, self._stable_mask, self._band)
        else:
            code = _fused_bounds(l, u, qq, ex.keep, ex.ex, ex.active, self._cls, self._infty,
                                 self._lclip, self._uclip, self._stable_mask, self._band)
        if code != 0:
            self.update(q=q, l=l, u=u)
            return
        if cs is not None:
            _c_check(int(_capi().capi_update_vec(cs.handle, _c_array(q), self._lclip, self._uclip, cs.lbuf,
                                                 cs.ubuf)), "vector update")
        else:
            ext.update_data_vec(q=q, l=self._lclip, u=self._uclip)
        self.fused_updates += 1
        if q is not None:
            np.copyto(self._cur_q, q)
        np.copyto(self._cur_l, self._lclip)
        np.copyto(self._cur_u, self._uclip)

    def warm_start(self, x: FloatArray, y: FloatArray) -> None:
        ex = self._ex
        if ex is not None:
            _reduce_dual(y, ex.keep, ex.active, ex.y_red)
            y = ex.y_red
        cs = self._need_c()
        if cs is not None:
            x = _c_array(x)
            y = _c_array(y)
            _c_check(int(_capi().capi_warm_start(cs.handle, x, y)), "warm start")
        elif self._ext is not None:
            self._ext.warm_start(x, y)
        else:
            self._need().warm_start(x=x, y=y)
        np.copyto(self._it_x, x)
        np.copyto(self._it_y, y)
        self._it_valid = True

    def set_rho(self, rho: float) -> None:
        """Set the ADMM step size (OSQP ``update_rho``: one KKT refactorization, counted in :attr:`rho_updates`)."""
        r = float(rho)
        if not (math.isfinite(r) and 1e-6 <= r <= 1e6):
            raise SettingsError(f"`rho` must lie in [1e-6, 1e6], got {rho}.")
        cs = self._need_c()
        if cs is not None:   # the wrapper's update_settings(rho=...) is its extension's update_rho
            _c_check(int(_capi().capi_update_rho(cs.handle, r)), "rho update")
        else:
            self._need().update_settings(rho=r)
        self.rho_updates += 1

    def set_max_iter(self, max_iter: int) -> None:
        it = int(max_iter)
        if it < 1:
            raise SettingsError(f"`max_iter` must be >= 1, got {max_iter}.")
        if it != self._max_iter:
            cs = self._need_c()
            if cs is not None:
                # the Python path's call: osqp_update_settings with the settings set up from, max_iter changed
                flag = int(_capi().capi_set_max_iter(cs.handle, cs.settings_buf, it))
                if flag != 0:
                    raise SolveError(f"OSQP refused max_iter = {it}: code {flag}")
                self._max_iter = it
                return
            w = self._need()
            ext, st = self._ext, getattr(w, "settings", None)
            if ext is not None and st is not None:
                # the extension's own call: OSQP's Python wrapper walks every settings field per call
                st.max_iter = it
                try:
                    ext.update_settings(st)
                except ValueError as exc:
                    raise SolveError(f"OSQP refused max_iter = {it}: {exc}") from exc
            else:
                w.update_settings(max_iter=it)
            self._max_iter = it

    def solve(self) -> QPResult:
        cs = self._need_c()
        if cs is not None:
            return self._c_solve(cs)
        s = self._need()
        ext = self._ext
        t0 = time.perf_counter()
        try:
            if ext is not None:
                ext.solve()
                info = ext.info
                sol = ext.solution
                x, y = sol.x, sol.y
            else:
                res = s.solve(raise_error=False)
                info, x, y = res.info, res.x, res.y
        except Exception:  # never let a solver failure escape into a control loop
            self.t_solve += time.perf_counter() - t0
            return QPResult(QPStatus.ERROR, 0, self._x, self._y, float("nan"), 0.0, 0.0)
        self.t_solve += time.perf_counter() - t0
        self.last_info = info
        return self._result(x, y, int(info.status_val), int(info.iter), float(info.obj_val), float(info.solve_time),
                            float(getattr(info, "update_time", 0.0)), int(getattr(info, "rho_updates", 0)))

    def _c_solve(self, cs: osqp_capi.CSolver) -> QPResult:
        """:meth:`solve` on the C path: one compiled call (solve, solution and info fields read)."""
        t0 = time.perf_counter()
        flag, status, it, nrho = _capi().capi_solve_into(cs.handle, cs.x, cs.y, cs.out)
        self.t_solve += time.perf_counter() - t0
        if flag != 0:   # the extension raises there, which the Python path turns into this result
            return QPResult(QPStatus.ERROR, 0, self._x, self._y, float("nan"), 0.0, 0.0)
        self.last_info = self._c_info
        out = cs.out
        return self._result(cs.x, cs.y, int(status), int(it), float(out[0]), float(out[1]), float(out[2]), int(nrho))

    def _result(self, x: np.ndarray | None, y: np.ndarray | None, status_val: int, iters: int, obj: float,
                solve_time: float, update_time: float, nrho: int) -> QPResult:
        """The solution of a solve held and mapped back to the full problem (both paths)."""
        # OSQP's iterate carries over to the next solve: held for pickling (in OSQP's space)
        if x is not None and y is not None and x.shape == self._it_x.shape and y.shape == self._it_y.shape:
            np.copyto(self._it_x, x)
            np.copyto(self._it_y, y)
            self._it_valid = _bad_entry(self._it_x, False) < 0 and _bad_entry(self._it_y, False) < 0
        status = _STATUS.get(status_val, QPStatus.ERROR)
        if x is not None and x.shape == self._x.shape and _bad_entry(x, False) < 0:
            np.copyto(self._x, x)
        elif status.ok:
            status = QPStatus.ERROR
        ex = self._ex
        if ex is not None and y is not None and y.shape == (ex.m_red,) and _bad_entry(y, False) < 0:
            _expand_dual(y, ex.keep, ex.ex, ex.active, self._y)
        elif y is not None and y.shape == self._y.shape and _bad_entry(y, False) < 0:
            np.copyto(self._y, y)
        self.rho_updates += nrho
        return QPResult(status, iters, self._x, self._y, obj, solve_time, update_time, nrho)
