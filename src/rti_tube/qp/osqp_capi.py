"""OSQP's C API called from compiled code (issue 23, item 1).

The tick's QP calls (bounds and matrix-value updates, warm start, solve, reading the solution)
go through OSQP's Python wrapper and its pybind11 extension, one Python call each. This module
binds the C functions of that same extension by name, so that ``@njit`` code can call them
directly and numba can still cache that code: each C function is declared as a
``numba.types.ExternalFunction`` and its name is bound to the address found in the extension's
shared library with ``llvmlite.binding.add_symbol`` at import.

It is, with :mod:`.osqp_backend`, the only module that knows OSQP. :class:`~.osqp_backend.OSQPBackend`
calls OSQP through it with ``OSQPSettings(path="compiled")`` (the default stays the Python path).

At import it checks, in this order, that

* the wrapper's version is one whose structures were read here (``_WHEELS``), the compiled C
  library reports the version of the headers read (``_C_VERSION``: ``osqp_api_types.h`` of
  OSQP v1.0.0), with double floats, 32-bit indices and the builtin algebra (the one the wrapper
  uses by default, else the two paths would not be the same solver);
* every C function needed is exported by the extension;
* the settings structure has the layout expected: OSQP's defaults, written by
  ``osqp_set_default_settings`` into :class:`_Settings`, equal the wrapper's, field by field;
* a probe QP solved through this path (setup through ``osqp_setup``, warm start, bounds and
  matrix updates and solves through the compiled functions) gives the wrapper's x, y, status,
  iterations and info fields bit for bit.

If any check fails, :data:`AVAILABLE` is False, :data:`REASON` says why, one ``logging`` warning
is emitted, and the library keeps to the Python path; importing this module never raises.

Safety: a compiled function that calls an unbound name crashes the process. The names are bound
only once the symbols are found, and the compiled functions are compiled (or loaded from numba's
cache) only after that. They check the handle (a solver freed or never set up) and the lengths
and strides of the arrays they pass to C, so a wrong argument returns an error code instead of a
read out of bounds. Call them only with the handle of a live :class:`CSolver`. When the C path is
unavailable they are replaced by a Python function that raises :class:`~rti_tube.SettingsError`.
"""

from __future__ import annotations

import ctypes
import logging
import weakref
from typing import Any

import numpy as np
import scipy.sparse as sps
from numba import carray, njit, types
from numba.extending import intrinsic

from .._typing import FloatArray
from ..errors import SettingsError, SolveError
from .settings import OSQPSettings

__all__ = ["AVAILABLE", "REASON", "CSolver", "capi_update_vec", "capi_update_mat", "capi_warm_start",
           "capi_solve", "capi_solve_into", "capi_update_rho", "capi_set_max_iter", "H_SOLVER", "H_N", "H_M",
           "H_PNNZ", "H_ANNZ"]

_log = logging.getLogger(__name__)

#: Versions of the ``osqp`` wheel whose extension was checked against the structures below
#: (inclusive lower, exclusive upper bound). Outside it the Python path is used.
_WHEELS = ((1, 1, 3), (1, 2, 0))
#: OSQP C library version of the headers the structures below were written from.
_C_VERSION = "1.0.0"

#: The C functions this module binds (the setup and cleanup ones are called through ctypes only).
_SYMBOLS = ("osqp_setup", "osqp_cleanup", "osqp_update_rho", "osqp_set_default_settings", "osqp_version",
            "osqp_update_data_vec", "osqp_update_data_mat", "osqp_warm_start", "osqp_solve", "osqp_update_settings")

# Layouts from OSQP v1.0.0 include/public/osqp_api_types.h (OSQPInt = int, OSQPFloat = double; the
# wheel is built without OSQP_USE_LONG, OSQP_USE_FLOAT or OSQP_PACK_SETTINGS).
_Int = ctypes.c_int
_Float = ctypes.c_double


class _Csc(ctypes.Structure):
    _fields_ = [("m", _Int), ("n", _Int), ("p", ctypes.POINTER(_Int)), ("i", ctypes.POINTER(_Int)),
                ("x", ctypes.POINTER(_Float)), ("nzmax", _Int), ("nz", _Int), ("owned", _Int)]


_SETTINGS_FIELDS: list[tuple[str, Any]] = [
                ("device", _Int), ("linsys_solver", _Int), ("allocate_solution", _Int), ("verbose", _Int),
                ("profiler_level", _Int), ("warm_starting", _Int), ("scaling", _Int), ("polishing", _Int),
                ("rho", _Float), ("rho_is_vec", _Int), ("sigma", _Float), ("alpha", _Float),
                ("cg_max_iter", _Int), ("cg_tol_reduction", _Int), ("cg_tol_fraction", _Float), ("cg_precond", _Int),
                ("adaptive_rho", _Int), ("adaptive_rho_interval", _Int), ("adaptive_rho_fraction", _Float),
                ("adaptive_rho_tolerance", _Float), ("max_iter", _Int), ("eps_abs", _Float), ("eps_rel", _Float),
                ("eps_prim_inf", _Float), ("eps_dual_inf", _Float), ("scaled_termination", _Int),
                ("check_termination", _Int), ("check_dualgap", _Int), ("time_limit", _Float), ("delta", _Float),
                ("polish_refine_iter", _Int)]
_SETTINGS_NAMES = frozenset(name for name, _ in _SETTINGS_FIELDS)
_FLOAT_SETTINGS = frozenset(name for name, ctype in _SETTINGS_FIELDS if ctype is _Float)


class _Settings(ctypes.Structure):
    _fields_ = _SETTINGS_FIELDS


_INFO_LAYOUT: list[tuple[str, Any]] = [("status", ctypes.c_char * 32), ("status_val", _Int), ("status_polish", _Int),
                ("obj_val", _Float), ("dual_obj_val", _Float), ("prim_res", _Float), ("dual_res", _Float),
                ("duality_gap", _Float), ("iter", _Int), ("rho_updates", _Int), ("rho_estimate", _Float),
                ("setup_time", _Float), ("solve_time", _Float), ("update_time", _Float), ("polish_time", _Float),
                ("run_time", _Float), ("primdual_int", _Float), ("rel_kkt_error", _Float)]


class _Info(ctypes.Structure):
    _fields_ = _INFO_LAYOUT


class _Solution(ctypes.Structure):
    _fields_ = [("x", ctypes.c_void_p), ("y", ctypes.c_void_p), ("prim_inf_cert", ctypes.c_void_p),
                ("dual_inf_cert", ctypes.c_void_p)]


class _Solver(ctypes.Structure):
    _fields_ = [("settings", ctypes.c_void_p), ("solution", ctypes.c_void_p), ("info", ctypes.c_void_p),
                ("work", ctypes.c_void_p)]


# byte offsets read by the compiled functions (numba freezes module globals as constants)
_OFF_SOLUTION = _Solver.solution.offset
_OFF_INFO = _Solver.info.offset
_OFF_X = _Solution.x.offset
_OFF_Y = _Solution.y.offset
_OFF_STATUS = _Info.status_val.offset
_OFF_ITER = _Info.iter.offset
_OFF_RHO_UPDATES = _Info.rho_updates.offset
_OFF_OBJ = _Info.obj_val.offset
_OFF_SOLVE_TIME = _Info.solve_time.offset
_OFF_UPDATE_TIME = _Info.update_time.offset
_OFF_MAX_ITER = _Settings.max_iter.offset
_SETTINGS_SIZE = ctypes.sizeof(_Settings)

#: Settings fields the wrapper does not expose, with their defaults in OSQP v1.0.0's ``osqp_set_default_settings``.
_UNEXPOSED = {"allocate_solution": 1, "profiler_level": 0}

#: Info fields compared with the wrapper's in the probe (the timings differ run to run).
_INFO_FIELDS = ("status", "status_val", "status_polish", "obj_val", "dual_obj_val", "prim_res", "dual_res",
                "duality_gap", "iter", "rho_updates", "rho_estimate", "rel_kkt_error")

#: Slots of a handle (an int64 array, so that compiled code can take it): the solver's address
#: (0 once freed), the variable and row counts, the value counts of P (upper triangle) and A.
H_SOLVER, H_N, H_M, H_PNNZ, H_ANNZ = 0, 1, 2, 3, 4

# ------------------------------------------------------------------ compiled side
# Pointers cross into compiled code as integers (handles, ``a.ctypes.data``); these turn them back.


@intrinsic
def _vp(typingctx, addr):  # pragma: no cover - numba
    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(types.voidptr))
    return types.voidptr(types.intp), codegen


@intrinsic
def _f64p(typingctx, addr):  # pragma: no cover - numba
    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(signature.return_type))
    return types.CPointer(types.float64)(types.intp), codegen


@intrinsic
def _i32p(typingctx, addr):  # pragma: no cover - numba
    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(signature.return_type))
    return types.CPointer(types.int32)(types.intp), codegen


@intrinsic
def _i64p(typingctx, addr):  # pragma: no cover - numba
    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(signature.return_type))
    return types.CPointer(types.int64)(types.intp), codegen


# Declared by name only: resolved when compiled (or cached) code is linked, so bound first (below).
_c_update_data_vec = types.ExternalFunction(
    "osqp_update_data_vec", types.int32(types.voidptr, types.voidptr, types.voidptr, types.voidptr))
_c_update_data_mat = types.ExternalFunction(
    "osqp_update_data_mat", types.int32(types.voidptr, types.voidptr, types.voidptr, types.int32,
                                        types.voidptr, types.voidptr, types.int32))
_c_warm_start = types.ExternalFunction("osqp_warm_start", types.int32(types.voidptr, types.voidptr, types.voidptr))
_c_solve = types.ExternalFunction("osqp_solve", types.int32(types.voidptr))
_c_update_rho = types.ExternalFunction("osqp_update_rho", types.int32(types.voidptr, types.float64))
_c_update_settings = types.ExternalFunction("osqp_update_settings", types.int32(types.voidptr, types.voidptr))

#: Error codes of the compiled functions (OSQP's own codes are positive).
E_FREED = -1     # handle of a freed (or never set up) solver
E_SHAPE = -2     # an array of the wrong length, or not contiguous


@njit(cache=True)
def _ptr_or_null(a, size):  # pragma: no cover - numba
    """``a``'s data as a C pointer, NULL for an empty ``a``; -1 if ``a`` cannot be passed as ``size`` doubles."""
    # one integer type on every branch (numba would unify int64 with uint64 as a float)
    if a.shape[0] == 0:
        return np.int64(0)
    if a.shape[0] != size or a.strides[0] != 8:
        return np.int64(-1)
    return np.int64(a.ctypes.data)


@njit(cache=True)
def capi_update_vec(h, q, l, u, lbuf, ubuf):  # pragma: no cover - numba
    """``osqp_update_data_vec`` with ``q, l, u`` (an empty array: not updated); 0 or an error code.

    The bounds are clipped to ``+-OSQP_INFTY`` into ``lbuf, ubuf`` first, as the wrapper's ``update`` does.
    """
    if h[H_SOLVER] == 0:
        return E_FREED
    m = h[H_M]
    pq = _ptr_or_null(q, h[H_N])
    if l.shape[0] != 0:
        if l.shape[0] != m or lbuf.shape[0] != m:
            return E_SHAPE
        for i in range(m):
            v = l[i]
            lbuf[i] = v if v > -_INFTY else -_INFTY   # np.maximum(l, -INFTY): a NaN stays a NaN
            if v != v:
                lbuf[i] = v
    if u.shape[0] != 0:
        if u.shape[0] != m or ubuf.shape[0] != m:
            return E_SHAPE
        for i in range(m):
            v = u[i]
            ubuf[i] = v if v < _INFTY else _INFTY
            if v != v:
                ubuf[i] = v
    pl = 0 if l.shape[0] == 0 else _ptr_or_null(lbuf, m)
    pu = 0 if u.shape[0] == 0 else _ptr_or_null(ubuf, m)
    if pq < 0 or pl < 0 or pu < 0:
        return E_SHAPE
    return _c_update_data_vec(_vp(h[H_SOLVER]), _vp(pq), _vp(pl), _vp(pu))


@njit(cache=True)
def capi_update_mat(h, Px, Ax):  # pragma: no cover - numba
    """``osqp_update_data_mat`` with all values of P (upper triangle) and/or A (an empty array: not updated)."""
    if h[H_SOLVER] == 0:
        return E_FREED
    pp = _ptr_or_null(Px, h[H_PNNZ])
    pa = _ptr_or_null(Ax, h[H_ANNZ])
    if pp < 0 or pa < 0:
        return E_SHAPE
    # the wrapper passes the value count of a given array and 0 for an absent one
    return _c_update_data_mat(_vp(h[H_SOLVER]), _vp(pp), _vp(0), np.int32(Px.shape[0]),
                              _vp(pa), _vp(0), np.int32(Ax.shape[0]))


@njit(cache=True)
def capi_warm_start(h, x, y):  # pragma: no cover - numba
    """``osqp_warm_start`` with ``x`` and/or ``y`` (an empty array: not set)."""
    if h[H_SOLVER] == 0:
        return E_FREED
    px = _ptr_or_null(x, h[H_N])
    py = _ptr_or_null(y, h[H_M])
    if px < 0 or py < 0:
        return E_SHAPE
    return _c_warm_start(_vp(h[H_SOLVER]), _vp(px), _vp(py))


@njit(cache=True)
def capi_solve(h, x, y):  # pragma: no cover - numba
    """``osqp_solve``, then the solution copied into ``x, y``.

    Returns ``(exitflag, status_val, iter, rho_updates, obj_val)``: OSQP's return code (or an
    error code of this module, with the other fields 0 / NaN) and the info fields.
    """
    if h[H_SOLVER] == 0:
        return E_FREED, 0, 0, 0, np.nan
    n = h[H_N]
    m = h[H_M]
    if x.shape[0] != n or y.shape[0] != m or (n > 0 and x.strides[0] != 8) or (m > 0 and y.strides[0] != 8):
        return E_SHAPE, 0, 0, 0, np.nan
    flag = _c_solve(_vp(h[H_SOLVER]))
    solver = h[H_SOLVER]
    sol = carray(_i64p(solver + _OFF_SOLUTION), (1,))[0]
    info = carray(_i64p(solver + _OFF_INFO), (1,))[0]
    if n > 0:
        xs = carray(_f64p(carray(_i64p(sol + _OFF_X), (1,))[0]), (n,))
        x[:] = xs
    if m > 0:
        ys = carray(_f64p(carray(_i64p(sol + _OFF_Y), (1,))[0]), (m,))
        y[:] = ys
    status = carray(_i32p(info + _OFF_STATUS), (1,))[0]
    it = carray(_i32p(info + _OFF_ITER), (1,))[0]
    nrho = carray(_i32p(info + _OFF_RHO_UPDATES), (1,))[0]
    obj = carray(_f64p(info + _OFF_OBJ), (1,))[0]
    return flag, status, it, nrho, obj


@njit(cache=True)
def capi_solve_into(h, x, y, out):  # pragma: no cover - numba
    """:func:`capi_solve`, with ``obj_val, solve_time, update_time`` written into ``out`` (3 floats).

    Returns ``(exitflag, status_val, iter, rho_updates)``. ``out`` is left alone when the solve was
    not called (an error code of this module).
    """
    if out.shape[0] < 3:
        return E_SHAPE, 0, 0, 0
    flag, status, it, nrho, obj = capi_solve(h, x, y)
    if flag < 0:
        return flag, status, it, nrho
    info = carray(_i64p(h[H_SOLVER] + _OFF_INFO), (1,))[0]
    out[0] = obj
    out[1] = carray(_f64p(info + _OFF_SOLVE_TIME), (1,))[0]
    out[2] = carray(_f64p(info + _OFF_UPDATE_TIME), (1,))[0]
    return flag, status, it, nrho


@njit(cache=True)
def capi_update_rho(h, rho):  # pragma: no cover - numba
    """``osqp_update_rho`` (one KKT refactorization); 0 or an error code."""
    if h[H_SOLVER] == 0:
        return E_FREED
    return _c_update_rho(_vp(h[H_SOLVER]), np.float64(rho))


@njit(cache=True)
def capi_set_max_iter(h, sbuf, max_iter):  # pragma: no cover - numba
    """``max_iter`` written into the settings structure ``sbuf`` (its bytes), then ``osqp_update_settings(sbuf)``.

    ``sbuf`` is :attr:`CSolver.settings_buf`: the settings the solver was set up with, as the
    wrapper's ``OSQP.settings`` holds them; the wrapper's own path (``st.max_iter = k;
    update_settings(st)``) passes the same structure, so OSQP sees the same fields.
    """
    if h[H_SOLVER] == 0:
        return E_FREED
    if sbuf.shape[0] != _SETTINGS_SIZE or max_iter < 1 or max_iter > 2147483647:
        return E_SHAPE
    carray(_i32p(sbuf.ctypes.data + _OFF_MAX_ITER), (1,))[0] = np.int32(max_iter)
    return _c_update_settings(_vp(h[H_SOLVER]), _vp(sbuf.ctypes.data))


# ------------------------------------------------------------------ Python side
_lib: Any = None
_INFTY = 1e30   # OSQP_INFTY, read from the extension at import (a frozen constant of the compiled code)

AVAILABLE = False
#: Why the C path is unavailable ("" when it is available).
REASON = "not checked yet"


def _settings_struct(settings: OSQPSettings) -> _Settings:
    """OSQP's defaults with the fields of ``settings``, as the wrapper's ``setup`` writes them."""
    st = _Settings()
    _lib.osqp_set_default_settings(ctypes.byref(st))
    opts = settings.solver_options()   # as OSQPBackend passes them (time_limit 0 is 1e10, no `path`)
    for k, v in opts.items():
        if k not in _SETTINGS_NAMES:   # a ctypes structure would take an unknown name as a plain attribute
            raise SettingsError(f"OSQPSettings.{k} has no field in OSQP's C settings structure.")
        setattr(st, k, float(v) if k in _FLOAT_SETTINGS else int(v))
    return st


def _csc(M: Any, upper: bool) -> tuple[_Csc, tuple[np.ndarray, ...]]:
    """A CSC structure over sorted int32/float64 copies of ``M``'s arrays (returned to keep them alive)."""
    M = sps.csc_matrix(M, copy=True)
    if upper and sps.tril(M, -1).data.size > 0:
        M = sps.triu(M, format="csc")
    M.sort_indices()
    p = np.ascontiguousarray(M.indptr, dtype=np.int32)
    i = np.ascontiguousarray(M.indices, dtype=np.int32)
    x = np.ascontiguousarray(M.data, dtype=np.float64)
    c = _Csc(m=M.shape[0], n=M.shape[1], p=p.ctypes.data_as(ctypes.POINTER(_Int)),
             i=i.ctypes.data_as(ctypes.POINTER(_Int)), x=x.ctypes.data_as(ctypes.POINTER(_Float)),
             nzmax=int(M.nnz), nz=-1, owned=0)
    return c, (p, i, x)


def _free(h: np.ndarray, cleanup: Any) -> None:
    """``osqp_cleanup`` of a handle's solver, once (the finalizer of :class:`CSolver`)."""
    addr = int(h[H_SOLVER])
    h[H_SOLVER] = 0
    if addr:
        cleanup(ctypes.c_void_p(addr))


class CSolver:
    """An OSQP solver owned through the C API: set up with ``osqp_setup``, freed with ``osqp_cleanup``.

    Set up as ``osqp.OSQP().setup(P, q, A, l, u, **settings)`` does it (upper triangle of ``P``,
    sorted indices, bounds clipped to ``+-OSQP_INFTY``, ``osqp_update_rho`` after setup) and with
    the settings :class:`OSQPBackend` passes, so that both give the same iterates bit for bit.
    The compiled functions (``capi_*``) take :attr:`handle` and the buffers held here; the
    methods below are their Python-side callers. The solver is freed when this object is
    collected (or by :meth:`close`); the arrays it was set up from are kept as long.
    """

    def __init__(self, P: Any, q: FloatArray, A: Any, l: FloatArray, u: FloatArray,
                 settings: OSQPSettings | None = None) -> None:
        if not AVAILABLE:
            raise SettingsError(f"the OSQP C path is unavailable: {REASON}")
        self.settings = settings or OSQPSettings()
        Pc, p_keep = _csc(P, upper=True)
        Ac, a_keep = _csc(A, upper=False)
        n, m = int(Pc.n), int(Ac.m)
        if Ac.n != n or Pc.m != n:
            raise SettingsError(f"QP dimensions do not agree: P is {Pc.m} x {Pc.n}, A is {Ac.m} x {Ac.n}.")
        qv = np.ascontiguousarray(q, dtype=np.float64).copy()
        lv = np.maximum(np.asarray(l, dtype=np.float64), -_INFTY)
        uv = np.minimum(np.asarray(u, dtype=np.float64), _INFTY)
        if qv.shape != (n,) or lv.shape != (m,) or uv.shape != (m,):
            raise SettingsError("q, l, u must have the lengths of P's and A's dimensions.")
        st = _settings_struct(self.settings)
        sp = ctypes.c_void_p(0)
        flag = _lib.osqp_setup(ctypes.byref(sp), ctypes.byref(Pc), qv.ctypes.data_as(ctypes.c_void_p),
                               ctypes.byref(Ac), lv.ctypes.data_as(ctypes.c_void_p),
                               uv.ctypes.data_as(ctypes.c_void_p), m, n, ctypes.byref(st))
        if flag != 0:
            if sp.value:   # partly set up (osqp_cleanup skips what was not allocated)
                _lib.osqp_cleanup(sp)
            raise SolveError(f"osqp_setup failed with code {flag}.")
        #: Handle for the compiled functions (slots ``H_*``).
        self.handle = np.array([int(sp.value or 0), n, m, int(Pc.nzmax), int(Ac.nzmax)], dtype=np.int64)
        # the data and settings set up from (OSQP copies them, but they cost nothing to keep)
        self._keep = (Pc, Ac, p_keep, a_keep, qv, lv, uv, st)
        self._finalizer = weakref.finalize(self, _free, self.handle, _lib.osqp_cleanup)
        flag = _lib.osqp_update_rho(ctypes.c_void_p(int(self.handle[H_SOLVER])), float(self.settings.rho))
        if flag != 0:
            self.close()
            raise SolveError(f"osqp_update_rho failed with code {flag}.")
        self.n, self.m = n, m
        #: Clipped bounds pushed by :func:`capi_update_vec`; the last solution (written by :meth:`solve`).
        self.lbuf = np.zeros(m)
        self.ubuf = np.zeros(m)
        self.x = np.zeros(n)
        self.y = np.zeros(m)
        self._empty = np.zeros(0)
        #: The bytes of the settings structure set up from, which :func:`capi_set_max_iter` edits and
        #: passes to ``osqp_update_settings`` (the structure the wrapper keeps as ``OSQP.settings``).
        self.settings_buf = np.ctypeslib.as_array((ctypes.c_uint8 * ctypes.sizeof(_Settings)).from_buffer(st))
        #: ``obj_val, solve_time, update_time`` of the last :func:`capi_solve_into`.
        self.out = np.zeros(3)

    def __reduce__(self) -> Any:
        raise TypeError("a CSolver holds a C solver and cannot be pickled.")

    def close(self) -> None:
        """Free the C solver now (``osqp_cleanup``); later calls return :data:`E_FREED`."""
        self._finalizer()

    @property
    def closed(self) -> bool:
        return int(self.handle[H_SOLVER]) == 0

    def _arr(self, a: FloatArray | None) -> np.ndarray:
        return self._empty if a is None else np.ascontiguousarray(a, dtype=np.float64)

    @staticmethod
    def _check(flag: int, what: str) -> None:
        if flag != 0:
            raise SolveError(f"{what} failed with code {flag}.")

    def update(self, *, q: FloatArray | None = None, l: FloatArray | None = None, u: FloatArray | None = None,
               Px: FloatArray | None = None, Ax: FloatArray | None = None) -> None:
        """``osqp.OSQP.update`` with values only: vectors first, then the matrices (one refactorization)."""
        if q is not None or l is not None or u is not None:
            self._check(int(capi_update_vec(self.handle, self._arr(q), self._arr(l), self._arr(u),
                                            self.lbuf, self.ubuf)), "osqp_update_data_vec")
        if Px is not None or Ax is not None:
            self._check(int(capi_update_mat(self.handle, self._arr(Px), self._arr(Ax))), "osqp_update_data_mat")

    def warm_start(self, x: FloatArray | None = None, y: FloatArray | None = None) -> None:
        self._check(int(capi_warm_start(self.handle, self._arr(x), self._arr(y))), "osqp_warm_start")

    def solve(self) -> tuple[int, int, int, float]:
        """Solve; :attr:`x`, :attr:`y` hold the solution. Returns ``(status_val, iter, rho_updates, obj_val)``."""
        flag, status, it, nrho, obj = capi_solve(self.handle, self.x, self.y)
        if flag < 0:
            raise SolveError(f"osqp_solve not called: code {flag}.")
        return int(status), int(it), int(nrho), float(obj)

    def set_max_iter(self, max_iter: int) -> None:
        """``osqp_update_settings`` with ``max_iter`` changed in the settings set up from (:attr:`settings_buf`)."""
        self._check(int(capi_set_max_iter(self.handle, self.settings_buf, int(max_iter))), "osqp_update_settings")

    def update_rho(self, rho: float) -> None:
        self._check(int(capi_update_rho(self.handle, float(rho))), "osqp_update_rho")

    def current_rho(self) -> float:
        """The solver's step size now (its own settings' ``rho``: ``adaptive_rho`` moves it inside a solve)."""
        if self.closed:
            raise SettingsError("the solver was freed.")
        solver = _Solver.from_address(int(self.handle[H_SOLVER]))
        return float(_Settings.from_address(int(solver.settings or 0)).rho)

    def info(self) -> dict[str, Any]:
        """OSQP's info structure of the last solve, every field."""
        if self.closed:
            raise SettingsError("the solver was freed.")
        solver = _Solver.from_address(int(self.handle[H_SOLVER]))
        inf = _Info.from_address(int(solver.info or 0))
        return {name: (getattr(inf, name).decode() if name == "status" else getattr(inf, name))
                for name, _ in _INFO_LAYOUT}


# ------------------------------------------------------------------ import-time checks
def _version_tuple(text: str) -> tuple[int, ...]:
    parts = []
    for piece in text.split(".")[:3]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def _bind() -> str:
    """Find the extension, check it, bind the names. Returns "" or why the C path cannot be used."""
    global _lib, _INFTY
    import osqp
    from osqp import interface

    if ctypes.sizeof(ctypes.c_void_p) != 8:
        return "not a 64-bit process"
    lo, hi = _WHEELS
    version = str(getattr(osqp, "__version__", "0"))
    if not lo <= _version_tuple(version) < hi:
        return f"osqp {version} is outside the versions checked ({'.'.join(map(str, lo))} to below " \
               f"{'.'.join(map(str, hi))})"
    algebra = interface.default_algebra()
    if algebra != "builtin":
        return f"the osqp wrapper uses the {algebra!r} algebra, not the builtin one bound here"
    import osqp.ext_builtin as ext
    if int(ext.OSQP_USE_FLOAT) != 0 or int(ext.OSQP_USE_LONG) != 0:
        return "the osqp extension is built with float or long indices"
    path = getattr(ext, "__file__", None)
    if not path:
        return "the osqp extension has no file to load"
    lib = ctypes.CDLL(path)   # the already loaded library (dlopen counts references)
    addresses = {}
    for name in _SYMBOLS:
        try:
            fn = getattr(lib, name)
        except AttributeError:
            return f"the osqp extension does not export {name}"
        addr = ctypes.cast(fn, ctypes.c_void_p).value
        if not addr:
            return f"the osqp extension's {name} has no address"
        addresses[name] = addr
    lib.osqp_version.restype = ctypes.c_char_p
    lib.osqp_version.argtypes = []
    cver = (lib.osqp_version() or b"").decode()
    if cver != _C_VERSION:
        return f"the osqp extension's C library is version {cver}, the structures here are of {_C_VERSION}"
    lib.osqp_setup.restype = _Int
    lib.osqp_setup.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                               ctypes.c_void_p, _Int, _Int, ctypes.c_void_p]
    lib.osqp_cleanup.restype = _Int
    lib.osqp_cleanup.argtypes = [ctypes.c_void_p]
    lib.osqp_update_rho.restype = _Int
    lib.osqp_update_rho.argtypes = [ctypes.c_void_p, _Float]
    lib.osqp_set_default_settings.restype = None
    lib.osqp_set_default_settings.argtypes = [ctypes.c_void_p]
    # the settings layout: OSQP's defaults through our structure must equal the wrapper's, field by field
    ours = _Settings()
    lib.osqp_set_default_settings(ctypes.byref(ours))
    theirs = ext.OSQPSettings()
    ext.osqp_set_default_settings(theirs)
    names = {k for k in type(theirs).__dict__ if not k.startswith("_")}
    mine = {name for name, _ in _SETTINGS_FIELDS}
    if names | set(_UNEXPOSED) != mine:
        return f"OSQPSettings fields differ from the layout here: {sorted((names | set(_UNEXPOSED)) ^ mine)}"
    for name, value in _UNEXPOSED.items():
        if getattr(ours, name) != value:
            return f"OSQPSettings.{name}: {getattr(ours, name)!r} through the layout here, {value!r} in OSQP's source"
    for name in sorted(names):
        a, b = getattr(ours, name), getattr(theirs, name)
        b = int(b) if not isinstance(b, float) else b
        if a != b:
            return f"OSQPSettings.{name}: {a!r} through the layout here, {b!r} in the wrapper"
    names = {k for k in ext.OSQPInfo.__dict__ if not k.startswith("_")}
    mine = {name for name, _ in _INFO_LAYOUT}
    if names != mine:
        return f"OSQPInfo fields differ from the layout here: {sorted(names ^ mine)}"
    infty = float(ext.OSQP_INFTY)
    if infty != _INFTY:
        return f"OSQP_INFTY is {infty}, compiled here as {_INFTY}"
    from llvmlite import binding as llb
    for name, addr in addresses.items():
        llb.add_symbol(name, addr)
    _lib = lib
    return ""


def _probe() -> str:
    """A small QP through both paths, with bounds and matrix updates and warm starts: "" if bit-identical."""
    import osqp

    P = sps.csc_matrix(np.array([[4.0, 1.0, 0.0], [1.0, 2.0, 0.5], [0.0, 0.5, 3.0]]))
    A = sps.csc_matrix(np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    q = np.array([1.0, -2.0, 0.5])
    l = np.array([1.0, -np.inf, -1.0, 0.0])
    u = np.array([1.0, 2.0, 0.7, np.inf])
    settings = OSQPSettings(max_iter=200, eps_abs=1e-9, eps_rel=1e-9, adaptive_rho_interval=10)
    opts = settings.solver_options()
    ref = osqp.OSQP()
    ref.setup(P=P, q=q, A=A, l=l, u=u, **opts)
    cs = CSolver(P, q, A, l, u, settings)
    try:
        steps: list[dict[str, Any]] = [
            {},
            {"q": np.array([0.5, -1.0, 1.0]), "l": np.array([0.9, -np.inf, -1.0, -0.1])},
            {"Px": np.array([5.0, 1.0, 2.5, 0.4, 3.0]), "Ax": np.array([1.0, 0.9, 1.1, 1.0, 1.0, 1.0])},
            {"max_iter": 7, "rho": 0.5, "q": np.array([0.4, -1.1, 1.2])},
        ]
        for k, kw in enumerate(steps):
            if "max_iter" in kw:   # a capped solve as OSQPBackend.set_max_iter makes it, and set_rho's update
                ref.settings.max_iter = kw["max_iter"]
                ref._solver.update_settings(ref.settings)
                cs.set_max_iter(kw.pop("max_iter"))
                ref.update_settings(rho=kw["rho"])
                cs.update_rho(kw.pop("rho"))
                if cs.current_rho() != ref._solver.get_settings().rho:
                    return f"probe solve {k}: rho {cs.current_rho()!r} here, {ref._solver.get_settings().rho!r} " \
                           "in the wrapper"
            if kw:
                ref.update(**kw)
                cs.update(**kw)
            if k == 2:
                x0, y0 = np.array([0.3, 0.6, 0.1]), np.array([0.1, 0.0, 0.0, -0.2])
                ref.warm_start(x=x0, y=y0)
                cs.warm_start(x0, y0)
            res = ref.solve(raise_error=False)
            if k == 3:
                flag, _, _, _ = capi_solve_into(cs.handle, cs.x, cs.y, cs.out)
                if flag != 0 or cs.out[0] != res.info.obj_val or not cs.out[1] > 0.0:
                    return f"probe solve {k}: capi_solve_into returned {flag}, {cs.out.tolist()}"
            else:
                cs.solve()
            if res.x.tobytes() != cs.x.tobytes() or res.y.tobytes() != cs.y.tobytes():
                return f"probe solve {k}: x or y differs from the wrapper's"
            mine = cs.info()
            for name in _INFO_FIELDS:
                a, b = mine[name], getattr(res.info, name)
                if a != b and not (isinstance(a, float) and a != a and b != b):
                    return f"probe solve {k}: info.{name} is {a!r} here, {b!r} in the wrapper"
    finally:
        cs.close()
    return ""


def _unavailable(*args: Any, **kwargs: Any) -> Any:
    raise SettingsError(f"the OSQP C path is unavailable: {REASON}")


def _disable() -> None:
    """Replace the compiled functions by a Python function that raises.

    Compiled code calling a name that was never bound crashes the process; a Python function in
    their place makes a caller's ``@njit`` function fail to compile instead (a typing error).
    """
    for name in ("capi_update_vec", "capi_update_mat", "capi_warm_start", "capi_solve", "capi_solve_into",
                 "capi_update_rho", "capi_set_max_iter"):
        globals()[name] = _unavailable


def _check() -> None:
    global AVAILABLE, REASON
    try:
        reason = _bind()
        if not reason:
            AVAILABLE = True   # CSolver refuses to set up otherwise
            reason = _probe()
    except Exception as exc:   # never let this module break an import
        reason = f"{type(exc).__name__}: {exc}"
    AVAILABLE = not reason
    REASON = reason
    if reason:
        _disable()
        _log.warning("rti_tube: OSQP's C API is not used (%s); the QP path through osqp's Python wrapper "
                     "is used instead.", reason)


_check()
