"""The compiled OSQP path (``OSQPSettings(path="compiled")``, issue 23 item 1): the same closed loops bit for bit.

The QP backend calls OSQP either through its Python wrapper's extension or through OSQP's C API
from numba-compiled functions (:mod:`rti_tube.qp.osqp_capi`). Both set up the same C solver and
make the same calls, so every record of a closed loop must be the same on both: the two-mass P2,
the inertia-wheel literal P3, the two-mass P3 with capped and presolved ticks (``set_max_iter`` on
the C path), and the default dynamic tube controller on a short two-mass grid; a backend-level
sequence adds ``set_rho``, exclusive and stable rows. Where the C path is unavailable the backend takes the
Python path and says so once; a backend on the compiled path pickles as one on the Python path.
"""

from __future__ import annotations

import copy
import logging
import os
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sps

import rti_tube as rt
from helpers import RUN_LOOP
from rti_tube.control.rti_settings import IterationSettings, PresolveSettings
from rti_tube.qp import osqp_backend, osqp_capi
from rti_tube.qp.osqp_backend import OSQPBackend

ROOT = Path(__file__).resolve().parents[2]
needs_c = pytest.mark.skipif(not osqp_capi.AVAILABLE, reason=f"OSQP C path unavailable: {osqp_capi.REASON}")

#: The loop every comparison runs (the child process of the pickling test executes this same text).
LOOP = RUN_LOOP
exec(LOOP)


def _capped() -> rt.RTISettings:
    """A capped feedback after a capped presolve: two ``set_max_iter`` calls every tick."""
    return rt.RTISettings(iteration=IterationSettings(feedback_max_iter=12), presolve=PresolveSettings(max_iter=4))


CASES: dict[str, tuple[Any, str, int, Any]] = {
    "two_mass_p2": (lambda: rt.studies.get_scenario("two_mass_paper"), "p2", 30, None),
    "inertia_wheel_p3": (lambda: rt.studies.get_scenario("inertia_wheel"), "p3", 30, None),
    "two_mass_p3_capped": (lambda: rt.studies.get_scenario("two_mass_paper"), "p3", 20, _capped),
    "two_mass_p3_dynamic": (lambda: rt.studies.get_scenario("two_mass").with_(tf=6.0, n_intervals=24),
                            "p3_dynamic", 24, None),
}


def _loop(name: str, path: str) -> rt.studies.Loop:
    make, controller, _, settings = CASES[name]
    sc = make()
    loop = rt.studies.wire(rt.studies.build(sc), controller, mpc_always=True, qp_path=path,
                           rti_settings=settings() if settings is not None else None)
    loop.supervisor.reset(np.asarray(sc.x0, dtype=np.float64))
    return loop


def _differ(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> list[str]:
    assert set(a) == set(b)
    return [k for k in a if a[k].shape != b[k].shape or not np.array_equal(a[k], b[k], equal_nan=True)]


def _backend(loop: rt.studies.Loop) -> OSQPBackend:
    b = loop.supervisor.ctrl.engine.backend
    assert isinstance(b, OSQPBackend)
    return b


@needs_c
@pytest.mark.parametrize("name", list(CASES))
def test_closed_loop_is_bit_identical_on_both_paths(name: str) -> None:
    ticks = CASES[name][2]
    py, c = _loop(name, "python"), _loop(name, "compiled")
    assert (_backend(py).path, _backend(c).path) == ("python", "compiled")
    a = run_loop(py, ticks)  # noqa: F821 - defined by exec(LOOP)
    b = run_loop(c, ticks)  # noqa: F821
    applied = (a["status"] == int(rt.RTIStatus.OK)) | (a["status"] == int(rt.RTIStatus.INACCURATE))  # capped: inaccurate
    assert a["used_mpc"].all() and applied.sum() >= ticks // 2, \
        "the loop must exercise the MPC for the comparison to mean something"
    assert _differ(a, b) == [], "records that differ between the Python and the compiled path"
    bp, bc = _backend(py), _backend(c)
    assert (bp.setups, bp.matrix_updates, bp.rho_updates, bp.class_changes, bp.fused_updates) == \
        (bc.setups, bc.matrix_updates, bc.rho_updates, bc.class_changes, bc.fused_updates)
    assert bc._solver is None and bc._cs is not None   # the compiled path never built the wrapper
    if name.endswith("capped"):
        assert (a["rti_qp_iter"] <= 12).all() and (a["rti_qp_iter"] == 12).any()


def _qp(rng: np.random.Generator, n: int = 24, m: int = 30) -> tuple[Any, ...]:
    M = sps.random(n, n, density=0.2, random_state=rng, format="csc")
    P = sps.triu(M @ M.T + 0.1 * sps.eye(n), format="csc")
    A = sps.vstack([sps.random(m - n, n, density=0.3, random_state=rng), sps.eye(n)], format="csc")
    l, u = -rng.uniform(0.5, 2.0, size=m), rng.uniform(0.5, 2.0, size=m)
    return P, rng.normal(size=n), A, l, u


def _results_equal(a: Any, b: Any) -> bool:
    return (a.status, a.iterations, a.rho_updates) == (b.status, b.iterations, b.rho_updates) and \
        a.x.tobytes() == b.x.tobytes() and a.y.tobytes() == b.y.tobytes() and \
        np.float64(a.objective).tobytes() == np.float64(b.objective).tobytes()


@needs_c
@pytest.mark.parametrize("rows", ["plain", "exclusive", "stable"])
def test_backend_calls_are_bit_identical_on_both_paths(rows: str) -> None:
    """Every per-solve call of the backend (updates, fused vector pushes, warm starts, rho, max_iter, pickling)."""
    rng = np.random.default_rng(7)
    P, q, A, l, u = _qp(rng)
    m = A.shape[0]
    tail = np.arange(m - 3, m)            # rows of which at most one is bounded at a time
    l[tail], u[tail] = -np.inf, np.inf
    l[tail[0]] = u[tail[0]] = 0.1
    backends = []
    for path in ("python", "compiled"):
        b = OSQPBackend(rt.OSQPSettings(path=path))   # type: ignore[arg-type]
        if rows == "exclusive":
            b.set_exclusive_rows(tail)
        elif rows == "stable":
            b.set_stable_rows(tail, 1e-6)
        b.setup(P, q, A, l, u)
        backends.append(b)
    assert [b.path for b in backends] == ["python", "compiled"]
    for k in range(10):
        q2 = q + 0.2 * rng.normal(size=q.shape)
        l2, u2 = l - 0.1 * rng.uniform(size=m), u + 0.1 * rng.uniform(size=m)
        l2[tail], u2[tail] = -np.inf, np.inf
        l2[tail[k % 3]] = u2[tail[k % 3]] = 0.1 * k   # the bounded row moves
        Px = P.data * (1.0 + 0.05 * rng.uniform(size=P.nnz))
        Ax = A.data * (1.0 + 0.05 * rng.normal(size=A.nnz))
        res = []
        for i, b in enumerate(backends):
            if k % 3 == 0:
                b.update(Px=Px, Ax=Ax, q=q2, l=l2, u=u2)
            elif k % 3 == 1:
                b.update_vectors(q2, l2, u2)
                b.update(Ax=Ax)
            else:
                b.update_vectors(None, l2, u2)
                b.update(q=q2)
            if k == 4:
                b.set_rho(0.7)
            b.set_max_iter(3 if k % 4 == 3 else 4000)
            if k % 2:
                b.warm_start(b._x * 0.9, b._y * 0.9)
            if k == 6:   # a pickled copy continues in place of the original
                backends[i] = b = pickle.loads(pickle.dumps(b))
            res.append(b.solve())
        assert _results_equal(*res), k
        bp, bc = backends
        assert bp._current_rho() == bc._current_rho()
        assert bp.last_info.rho_estimate == bc.last_info.rho_estimate
        assert (bp.factorizations, bp.fused_updates, bp.rebuilds) == (bc.factorizations, bc.fused_updates, bc.rebuilds)


def test_path_setting_is_validated() -> None:
    assert rt.OSQPSettings().path == "python"
    with pytest.raises(rt.SettingsError, match="path"):
        rt.OSQPSettings(path="c")  # type: ignore[arg-type]
    assert "path" not in rt.OSQPSettings(path="compiled").solver_options()


def test_unavailable_c_path_falls_back_once_with_the_reason(monkeypatch: pytest.MonkeyPatch,
                                                          caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(osqp_capi, "AVAILABLE", False)
    monkeypatch.setattr(osqp_capi, "REASON", "a reason for the test")
    monkeypatch.setattr(osqp_backend, "_fallback_warned", False)
    with caplog.at_level(logging.WARNING, logger="rti_tube.qp.osqp_backend"):
        fell = _loop("two_mass_p2", "compiled")
        again = OSQPBackend(rt.OSQPSettings(path="compiled"))
    warnings = [r for r in caplog.records if r.name == "rti_tube.qp.osqp_backend"]
    assert len(warnings) == 1 and warnings[0].levelno == logging.WARNING
    assert "a reason for the test" in warnings[0].getMessage() and "path='compiled'" in warnings[0].getMessage()
    assert _backend(fell).path == "python" and again.path == "python"
    ticks = 12
    a = run_loop(fell, ticks)  # noqa: F821
    monkeypatch.undo()
    b = run_loop(_loop("two_mass_p2", "python"), ticks)  # noqa: F821
    assert _differ(a, b) == []


CHILD = LOOP + '''
import pickle, sys
for blob, out, ticks in zip(sys.argv[1::3], sys.argv[2::3], sys.argv[3::3]):
    loop = pickle.load(open(blob, "rb"))
    assert loop.supervisor.ctrl.engine.backend.path == "compiled"
    np.savez(out, **run_loop(loop, int(ticks)))
'''


@needs_c
def test_pickled_compiled_path_continues_bit_identically(tmp_path: Path) -> None:
    """A primed loop on the compiled path: the original, its deepcopy and its pickle in a new process agree."""
    names = ("two_mass_p3_capped",)   # capped: set_max_iter after the rebuild, on the settings set up from
    here, twins, args = {}, {}, []
    for name in names:
        loop = _loop(name, "compiled")
        sc = loop.setup.scenario
        x0 = np.asarray(sc.x0, dtype=np.float64)
        loop.supervisor.prime(x0, 0.0)
        blob = tmp_path / f"{name}.pkl"
        blob.write_bytes(pickle.dumps(loop))
        twins[name] = run_loop(copy.deepcopy(loop), 15)  # noqa: F821
        here[name] = run_loop(loop, 15)  # noqa: F821
        assert _backend(loop).rebuilds >= 1 and _backend(loop).path == "compiled"
        args += [str(blob), str(tmp_path / f"{name}.npz"), "15"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    p = subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr
    for name in names:
        with np.load(tmp_path / f"{name}.npz") as z:
            there = {k: z[k] for k in z.files}
        assert _differ(here[name], there) == [], f"{name}: records that differ after loading in a new process"
        assert _differ(here[name], twins[name]) == [], f"{name}: records that differ after copy.deepcopy"
