"""OSQP's C API from compiled code (rti_tube.qp.osqp_capi, issue 23 item 1): the wrapper's solver, bit for bit."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import osqp
import pytest
import scipy.sparse as sps

from rti_tube.qp import osqp_capi as capi
from rti_tube.qp.settings import OSQPSettings

from engine_problems import X0_TM, two_mass_p3

if not capi.AVAILABLE:
    pytest.skip(f"OSQP C path unavailable: {capi.REASON}", allow_module_level=True)

SETTINGS = [OSQPSettings(), OSQPSettings.accurate(), OSQPSettings(rho_is_vec=False, adaptive_rho=False, scaling=0)]
SETTINGS_IDS = ["default", "accurate", "plain"]


def _wrapper(P, q, A, l, u, settings: OSQPSettings) -> osqp.OSQP:  # type: ignore[no-untyped-def]
    """The Python path, set up as OSQPBackend does it."""
    s = osqp.OSQP()
    s.setup(P=sps.csc_matrix(P), q=q, A=sps.csc_matrix(A), l=l, u=u, **settings.solver_options())
    return s


def _same(ref: osqp.OSQP, cs: capi.CSolver) -> None:
    """Solve both; x, y, status, iterations and the info fields agree bit for bit."""
    res = ref.solve(raise_error=False)
    status, it, nrho, obj = cs.solve()
    assert (status, it, nrho) == (res.info.status_val, res.info.iter, res.info.rho_updates)
    assert np.float64(obj).tobytes() == np.float64(res.info.obj_val).tobytes()
    assert res.x.tobytes() == cs.x.tobytes()
    assert res.y.tobytes() == cs.y.tobytes()
    info = cs.info()
    for name in capi._INFO_FIELDS:
        a, b = info[name], getattr(res.info, name)
        assert a == b or (a != a and b != b), name


def _random_qp(rng: np.random.Generator, n: int = 30, m: int = 40):  # type: ignore[no-untyped-def]
    M = sps.random(n, n, density=0.15, random_state=rng, format="csc")
    P = sps.triu(M @ M.T + 0.1 * sps.eye(n), format="csc")
    A = sps.vstack([sps.random(m - n, n, density=0.2, random_state=rng), sps.eye(n)], format="csc")
    q = rng.normal(size=n)
    l = -rng.uniform(0.5, 2.0, size=m)
    u = rng.uniform(0.5, 2.0, size=m)
    u[:3] = l[:3]             # equality rows (their own rho class)
    l[5:8] = -np.inf          # one-sided rows and a free one
    u[8] = np.inf
    l[8] = -np.inf
    return P, q, A, l, u


@pytest.mark.parametrize("settings", SETTINGS, ids=SETTINGS_IDS)
def test_random_qp_is_bit_identical(rng, settings):
    P, q, A, l, u = _random_qp(rng)
    _same(_wrapper(P, q, A, l, u, settings), capi.CSolver(P, q, A, l, u, settings))


@pytest.mark.parametrize("settings", SETTINGS, ids=SETTINGS_IDS)
def test_updates_and_warm_starts_stay_bit_identical(rng, settings):
    P, q, A, l, u = _random_qp(rng)
    ref, cs = _wrapper(P, q, A, l, u, settings), capi.CSolver(P, q, A, l, u, settings)
    _same(ref, cs)
    for k in range(8):
        kw: dict[str, np.ndarray] = {"q": q + 0.1 * rng.normal(size=q.shape)}
        if k % 2:
            kw["l"] = l - 0.05 * rng.uniform(size=l.shape)
            kw["u"] = u + 0.05 * rng.uniform(size=u.shape)
        if k % 3 == 1:   # values only, same pattern (refactorizes)
            kw["Px"] = P.data * (1.0 + 0.1 * rng.uniform(size=P.nnz))
            kw["Ax"] = A.data * (1.0 + 0.1 * rng.normal(size=A.nnz))
        if k == 5:
            kw = {"Ax": A.data * 0.9}
        ref.update(**kw)
        cs.update(**kw)
        if k % 2 == 0:   # a shifted warm start, as the RTI loop does
            x0, y0 = cs.x * 0.9, cs.y * 0.9
            ref.warm_start(x=x0, y=y0)
            cs.warm_start(x0, y0)
        if k == 3:
            ref.warm_start(x=np.zeros_like(q))
            cs.warm_start(x=np.zeros_like(q))
        _same(ref, cs)


def test_infeasible_qp_is_bit_identical():
    P = sps.csc_matrix(np.eye(2))
    A = sps.csc_matrix(np.array([[1.0, 1.0], [1.0, 1.0]]))
    q, l, u = np.zeros(2), np.array([1.0, -np.inf]), np.array([np.inf, -1.0])
    st = OSQPSettings()
    ref, cs = _wrapper(P, q, A, l, u, st), capi.CSolver(P, q, A, l, u, st)
    _same(ref, cs)
    assert cs.solve()[0] == int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE)


def test_library_qp_sequence_is_bit_identical(two_mass, rng):
    """The QP of a P3 transcription (QPAssembler), relinearized at moving points: same iterates on both paths."""
    from rti_tube.qp.assembly import QPAssembler
    from rti_tube.transcription.transcribe import transcribe

    tr = transcribe(two_mass_p3(two_mass.design, N=6))
    tr.set_state(X0_TM)
    x = tr.guess(X0_TM, np.full((6, 1), 7.0))
    asm = QPAssembler(tr.nlp)
    asm.calibrate(x)
    asm.linearize(x)
    P, A = asm.scaled_matrices()
    st = OSQPSettings()
    ref = _wrapper(P, asm.q, A, asm.l, asm.u, st)
    cs = capi.CSolver(P, asm.q, A, asm.l, asm.u, st)
    _same(ref, cs)
    for _ in range(5):
        asm.linearize(x + 0.01 * rng.normal(size=x.shape))
        P, A = asm.scaled_matrices()
        kw = {"q": asm.q.copy(), "l": asm.l.copy(), "u": asm.u.copy(), "Px": P.data.copy(), "Ax": A.data.copy()}
        ref.update(**kw)
        cs.update(**kw)
        x0, y0 = cs.x.copy(), cs.y.copy()
        ref.warm_start(x=x0, y=y0)
        cs.warm_start(x0, y0)
        _same(ref, cs)
    assert cs.solve()[0] in (1, 2)   # a real solve, not a failure that both report alike


def test_bad_arguments_return_codes_and_a_freed_solver_is_refused(rng):
    P, q, A, l, u = _random_qp(rng)
    cs = capi.CSolver(P, q, A, l, u)
    h = cs.handle
    assert capi.capi_update_vec(h, np.zeros(3), np.zeros(0), np.zeros(0), cs.lbuf, cs.ubuf) == capi.E_SHAPE
    assert capi.capi_update_vec(h, np.zeros(0), np.zeros(7), np.zeros(0), cs.lbuf, cs.ubuf) == capi.E_SHAPE
    assert capi.capi_update_mat(h, np.zeros(P.nnz + 1), np.zeros(0)) == capi.E_SHAPE
    assert capi.capi_warm_start(h, np.zeros(2 * cs.n)[::2], np.zeros(0)) == capi.E_SHAPE   # strided
    assert capi.capi_solve(h, np.zeros(1), cs.y)[0] == capi.E_SHAPE
    cs.close()
    assert cs.closed and h[capi.H_SOLVER] == 0
    assert capi.capi_solve(h, cs.x, cs.y)[0] == capi.E_FREED
    assert capi.capi_update_mat(h, np.zeros(0), np.zeros(0)) == capi.E_FREED
    cs.close()   # idempotent
    with pytest.raises(capi.SolveError):
        cs.solve()


def test_solver_is_freed_when_collected(rng):
    P, q, A, l, u = _random_qp(rng)
    cs = capi.CSolver(P, q, A, l, u)
    h = cs.handle
    assert h[capi.H_SOLVER] != 0
    del cs
    gc.collect()
    assert h[capi.H_SOLVER] == 0


def test_setup_failure_is_an_error_not_a_crash():
    P = sps.csc_matrix(np.array([[-1.0, 0.0], [0.0, 1.0]]))   # non-convex
    A = sps.csc_matrix(np.eye(2))
    with pytest.raises(capi.SolveError, match="osqp_setup"):
        capi.CSolver(P, np.zeros(2), A, -np.ones(2), np.ones(2))


def _run(script: str, tmp_path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    tests = Path(__file__).resolve().parents[1]
    e = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(tests), os.environ.get("PYTHONPATH", "")]),
             **env)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(script)], capture_output=True, text=True, env=e,
                          cwd=tmp_path, timeout=600)


USER_MODULE = '''
"""A user's compiled function calling the C path (cached by numba)."""
from numba import njit
from rti_tube.qp.osqp_capi import capi_solve, capi_update_vec, capi_warm_start


@njit(cache=True)
def tick(h, q, l, u, lbuf, ubuf, x, y, empty):
    total = 0
    for k in range(3):
        q[0] += 0.1
        if capi_update_vec(h, q, l, u, lbuf, ubuf) != 0:
            return -1
        if capi_warm_start(h, x, empty) != 0:
            return -1
        flag, status, it, nrho, obj = capi_solve(h, x, y)
        if flag != 0:
            return -1
        total += it
    return total
'''

USER_SCRIPT = '''
import numpy as np, scipy.sparse as sps
from rti_tube.qp import osqp_capi as capi
assert capi.AVAILABLE, capi.REASON
from capi_user import tick
P = sps.csc_matrix(np.array([[4.0, 1.0], [1.0, 2.0]]))
A = sps.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))
cs = capi.CSolver(P, np.array([1.0, 1.0]), A, np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.7, 0.7]))
q = np.array([1.0, 1.0])
total = tick(cs.handle, q, np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.7, 0.7]), cs.lbuf, cs.ubuf, cs.x, cs.y,
             np.zeros(0))
print("RESULT", total, cs.x.tobytes().hex(), cs.y.tobytes().hex())
'''


def test_compiled_caller_loads_from_numba_cache_in_a_fresh_process(tmp_path):
    (tmp_path / "capi_user.py").write_text(USER_MODULE)
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "NUMBA_DEBUG_CACHE": "1"}
    first = _run(USER_SCRIPT, tmp_path, **env)
    assert first.returncode == 0, first.stderr + first.stdout
    assert "data saved" in first.stdout and "capi_user.tick" in first.stdout
    second = _run(USER_SCRIPT, tmp_path, **env)
    assert second.returncode == 0, second.stderr + second.stdout
    assert "data saved" not in second.stdout, second.stdout   # nothing compiled again: every function from the cache
    assert "data loaded" in second.stdout and "capi_user.tick" in second.stdout
    res = [line for line in first.stdout.splitlines() if line.startswith("RESULT")]
    assert res and res == [line for line in second.stdout.splitlines() if line.startswith("RESULT")]
    assert int(res[0].split()[1]) > 0


BROKEN_VERSION = '''
import logging
records = []
class Keep(logging.Handler):
    def emit(self, record):
        records.append(record)
logging.getLogger("rti_tube").addHandler(Keep())
import osqp
osqp.__version__ = "0.6.7"      # a wheel whose structures were not checked
import rti_tube
from rti_tube.qp import osqp_capi as capi
assert not capi.AVAILABLE and "0.6.7" in capi.REASON, capi.REASON
warnings = [r for r in records if r.levelno == logging.WARNING]
assert len(warnings) == 1 and "0.6.7" in warnings[0].getMessage(), [r.getMessage() for r in records]
try:
    capi.CSolver(None, None, None, None, None)
except rti_tube.SettingsError as exc:
    assert "unavailable" in str(exc)
else:
    raise AssertionError("CSolver set up without the C path")
# the Python path is untouched
import numpy as np, scipy.sparse as sps
from rti_tube.qp.osqp_backend import OSQPBackend
b = OSQPBackend()
b.setup(sps.csc_matrix(np.eye(2)), np.ones(2), sps.csc_matrix(np.eye(2)), -np.ones(2), np.ones(2))
assert b.solve().status.ok
print("OK", len(warnings))
'''

BROKEN_SYMBOL = '''
import ctypes, importlib, logging
import numpy as np
records = []
class Keep(logging.Handler):
    def emit(self, record):
        records.append(record)
logging.getLogger("rti_tube").addHandler(Keep())
import rti_tube
from rti_tube.qp import osqp_capi as capi
assert capi.AVAILABLE, capi.REASON
real = ctypes.CDLL
class NoSolve:
    def __init__(self, path):
        self._lib = real(path)
    def __getattr__(self, name):
        if name == "osqp_solve":
            raise AttributeError(name)
        return getattr(self._lib, name)
ctypes.CDLL = NoSolve       # an extension without osqp_solve
capi = importlib.reload(capi)
ctypes.CDLL = real
assert not capi.AVAILABLE and "osqp_solve" in capi.REASON, capi.REASON
warnings = [r for r in records if r.levelno == logging.WARNING]
assert len(warnings) == 1 and "osqp_solve" in warnings[0].getMessage()
try:   # the compiled functions are gone: an error, not a call of an unbound name
    capi.capi_solve(np.zeros(5, dtype=np.int64), np.zeros(1), np.zeros(1))
except rti_tube.SettingsError:
    pass
else:
    raise AssertionError("capi_solve callable without the C path")
from numba import njit
from numba.core.errors import TypingError
solve = capi.capi_solve
@njit
def user(h, x, y):
    return solve(h, x, y)
try:
    user(np.zeros(5, dtype=np.int64), np.zeros(1), np.zeros(1))
except TypingError:
    pass
else:
    raise AssertionError("compiled a call into the unavailable C path")
print("OK", len(warnings))
'''


@pytest.mark.parametrize("script", [BROKEN_VERSION, BROKEN_SYMBOL], ids=["version", "symbol"])
def test_broken_binding_falls_back_with_one_warning(tmp_path, script):
    out = _run(script, tmp_path)
    assert out.returncode == 0, out.stderr + out.stdout
    assert "OK 1" in out.stdout
