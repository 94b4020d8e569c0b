"""Robustness campaigns (issue 6, item 3): reproducible cases, stable ids, resume after a kill, Dask on loopback."""

from __future__ import annotations

import functools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rti_tube.studies import campaign as cp
from rti_tube.studies import experiment
from rti_tube.errors import SettingsError

ROOT = Path(__file__).resolve().parents[2]
#: Every wait on another process is a hang guard only, never what a test checks: generous, so that a
#: loaded machine (a campaign on 2 busy cores) does not fail a test by its speed.
HANG_GUARD = 900.0

#: A small spec run by the local-cluster and the external-scheduler tests alike (the same text).
SMALL_TOML = """
name = "small"
scenarios = ["two_mass_paper"]   # the paper's setting: no limits, one integrator step (cheap runs)
controllers = ["ff", "p2", "p3"]
mode = "sample"
n_samples = {n}
seed = 7

[overrides]
tf = {tf}
n_intervals = {K}

[uncertainty]
delta_b = {{ uniform = [0.0, 4.0] }}
k11 = {{ uniform = [0.0, 0.2] }}
x0_offset = {{ normal = [0.0, [0.05, 0.05, 0.05, 0.05]] }}
noise_std = {{ values = [0.0, 0.002] }}

[limits]
tracking_error = 0.15
input = 12.0
"""


#: The inertia wheel over its full horizon, for the engine comparison (its LAPACK calls are large enough
#: for a multithreaded BLAS to change the round-off).
SMALL_IWP_TOML = """
name = "small_iwp"
scenarios = ["inertia_wheel"]
controllers = ["ff", "p2", "p3"]
n_samples = 2
seed = 11

[uncertainty]
disturbance_scale = { uniform = [0.5, 1.5] }
x0_offset = { normal = [0.0, [0.01, 0.002, 0.05, 0.05]] }
noise_std = { uniform = [0.0, [1e-4, 1e-4, 1e-3, 1e-3]] }

[limits]
tracking_error = 0.003
input = 0.2
q1 = 0.25
"""


def _spec_file(tmp_path: Path, n: int = 4, tf: float = 3.0, K: int = 12) -> Path:
    p = tmp_path / "small.toml"
    p.write_text(SMALL_TOML.format(n=n, tf=tf, K=K))
    return p


def _spec(**kw: object) -> cp.CampaignSpec:
    d: dict[str, object] = dict(name="t", scenarios=["two_mass"], controllers=["ff", "p3"], n_samples=5, seed=3,
                                uncertainty={"delta_b": {"uniform": [0.0, 4.0]}, "x0_offset": {"normal": [0.0, 0.02]},
                                             "noise_std": {"values": [0.0, 0.001]}},
                                overrides={"tf": 3.0, "n_intervals": 12})
    d.update(kw)
    return cp.CampaignSpec.from_dict(d)


@functools.cache
def _dask_import_error() -> str | None:
    """Why ``dask.distributed`` cannot start in this interpreter, or None (checked once, in a fresh process).

    A CI machine had a Python whose ``_ssl`` extension was built for another version: ``import distributed``
    failed there, so nothing of Dask can run and the tests that start clusters are skipped with that reason.
    """
    r = subprocess.run([sys.executable, "-c", "import distributed, distributed.comm.tcp"], capture_output=True,
                       text=True, timeout=HANG_GUARD)
    return None if r.returncode == 0 else (r.stderr.strip().splitlines() or ["(no message)"])[-1]


def _needs_dask() -> None:
    err = _dask_import_error()
    if err is not None:
        pytest.skip(f"dask.distributed does not import in this Python: {err}")


def _run_cli(*args: str, timeout: float = HANG_GUARD) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "rti_tube.studies.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


# ------------------------------------------------------------------------------ cases and ids
def test_seeded_sampling_is_reproducible_and_extends() -> None:
    a, b = _spec().cases(), _spec().cases()
    assert [c.id for c in a] == [c.id for c in b] and a == b
    other = _spec(seed=4).cases()
    assert {c.id for c in a}.isdisjoint({c.id for c in other})
    # raising n_samples keeps the earlier samples: a campaign can be extended and resumed
    longer = _spec(n_samples=8).cases()
    assert [c.id for c in longer[: len(a)]] == [c.id for c in a]
    # every controller sees the same uncertainty sample and noise sequence
    by_sample = {}
    for c in a:
        key = (c.plant, c.x0_offset, c.noise_std, c.noise_seed)
        by_sample.setdefault(c.sample, set()).add(key)
    assert all(len(v) == 1 for v in by_sample.values()) and len(by_sample) == 5
    # draws are within their ranges, and not all equal
    db = np.array([dict(c.plant)["delta_b"] for c in a])
    assert np.all((db >= 0.0) & (db <= 4.0)) and np.ptp(db) > 0.1


def test_case_ids_are_stable_across_processes_and_versions() -> None:
    ids = [c.id for c in _spec().cases()]
    code = ("import json, rti_tube.studies.campaign as cp; d = json.loads(%r); print(json.dumps([c.id for c in "
            "cp.CampaignSpec.from_dict(d).cases()]))") % json.dumps(dict(
                name="t", scenarios=["two_mass"], controllers=["ff", "p3"], n_samples=5, seed=3,
                uncertainty={"delta_b": {"uniform": [0.0, 4.0]}, "x0_offset": {"normal": [0.0, 0.02]},
                             "noise_std": {"values": [0.0, 0.001]}}, overrides={"tf": 3.0, "n_intervals": 12}))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONHASHSEED": "12345"})
    assert json.loads(out.stdout) == ids
    # a golden grid case: the id is a hash of the case's parameters, fixed across versions
    grid = cp.CampaignSpec.from_dict(dict(name="g", scenarios=["two_mass"], controllers=["p2"], mode="grid",
                                          uncertainty={"delta_b": [0.0, 2.0]}))
    cases = grid.cases()
    assert [dict(c.plant)["delta_b"] for c in cases] == [0.0, 2.0]
    assert cases[1].id == "a7654f493d647cbb"   # the case fields changed with the generic plant perturbations
    # the id depends on the parameters, not on the position in the campaign
    regrid = cp.CampaignSpec.from_dict(dict(name="g", scenarios=["two_mass"], controllers=["p2"], mode="grid",
                                            uncertainty={"delta_b": [2.0, 5.0, 0.0]}))
    assert {c.id for c in regrid.cases()} >= {c.id for c in cases}
    changed = cp.CampaignSpec.from_dict(dict(name="g", scenarios=["two_mass"], controllers=["p2"], mode="grid",
                                             uncertainty={"delta_b": [0.0, 2.0]}, limits={"input": 5.0}))
    assert {c.id for c in changed.cases()}.isdisjoint(c.id for c in cases)


def test_grid_is_the_product_of_values() -> None:
    s = cp.CampaignSpec.from_dict(dict(name="g", scenarios=["inertia_wheel"], controllers=["ff", "p3"], mode="grid",
                                       uncertainty={"disturbance_scale": [0.5, 1.0, 1.5],
                                                    "x0_offset": {"values": [0.0, [0.01, 0, 0, 0]]}}))
    cases = s.cases()
    assert len(cases) == 3 * 2 * 2
    assert {(c.disturbance_scale, c.x0_offset[0]) for c in cases} == {(d, x) for d in (0.5, 1.0, 1.5) for x in (0.0, 0.01)}
    assert [c.index for c in cases] == list(range(len(cases)))


def test_spec_errors_are_named() -> None:
    with pytest.raises(SettingsError, match="unknown controller 'nope'"):
        _spec(controllers=["nope"])
    with pytest.raises(SettingsError, match="unknown uncertainty 'delta_b' for scenario 'inertia_wheel'"):
        _spec(scenarios=["inertia_wheel"])
    with pytest.raises(SettingsError, match="has no parameter 'nope'"):
        _spec(uncertainty={"param.nope": [1.0]})
    with pytest.raises(SettingsError, match="needs a disturbance"):
        _spec(uncertainty={"disturbance_scale": [1.0]})
    with pytest.raises(SettingsError, match="4-vector"):
        _spec(uncertainty={"x0_offset": {"values": [[0.1, 0.2]]}})
    with pytest.raises(SettingsError, match="needs `values`"):
        _spec(mode="grid", n_samples=None)
    with pytest.raises(SettingsError, match="n_samples"):
        _spec(n_samples=0)
    with pytest.raises(SettingsError, match="unknown scenario field 'tff'"):
        _spec(overrides={"tff": 1.0})
    with pytest.raises(SettingsError, match="noise_std"):
        _spec(uncertainty={"noise_std": {"uniform": [-1.0, 1.0]}})
    with pytest.raises(SettingsError, match="unknown campaign keys"):
        _spec(workers=3)


def test_controller_names_are_strings_resolved_at_run_time(monkeypatch: pytest.MonkeyPatch) -> None:
    """A controller kind added to experiment.CONTROLLERS later works without changing the campaign code."""
    monkeypatch.setattr(experiment, "CONTROLLERS", (*experiment.CONTROLLERS, "p9_future"))
    seen = []
    real = experiment.run_scenario

    def fake(sc, controller, **kw):  # type: ignore[no-untyped-def]
        seen.append(controller)
        return real(sc, "ff", **kw)

    monkeypatch.setattr(experiment, "run_scenario", fake)
    case = _spec(controllers=["p9_future"], n_samples=1).cases()[0]
    row = cp.run_case(case)
    assert seen == ["p9_future"] and row["controller"] == "p9_future" and row.get("error") is None


def test_spec_files_toml_and_json_agree(tmp_path: Path) -> None:
    t = _spec_file(tmp_path)
    d = cp.load_spec(t)
    j = tmp_path / "small.json"
    j.write_text(json.dumps({"name": "small", "scenarios": ["two_mass_paper"], "controllers": ["ff", "p2", "p3"],
                             "mode": "sample", "n_samples": 4, "seed": 7, "overrides": {"tf": 3.0, "n_intervals": 12},
                             "uncertainty": {"delta_b": {"uniform": [0.0, 4.0]}, "k11": {"uniform": [0.0, 0.2]},
                                             "x0_offset": {"normal": [0.0, [0.05] * 4]},
                                             "noise_std": {"values": [0.0, 0.002]}},
                             "limits": {"tracking_error": 0.15, "input": 12.0}}))
    assert [c.id for c in cp.load_spec(j).cases()] == [c.id for c in d.cases()]
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [")
    with pytest.raises(SettingsError, match="does not parse"):
        cp.load_spec(bad)


@pytest.mark.parametrize("name", ["two_mass", "inertia_wheel"])
def test_example_specs_have_500_runs(name: str) -> None:
    spec = cp.load_spec(ROOT / "examples" / "campaigns" / f"{name}.toml")
    assert len(spec.cases()) >= 500
    assert {"ff", "p2", "p3_fixed_alpha", "p3"} <= set(spec.controllers)
    assert all(cp.get_scenario(s).system_name == name for s in spec.scenarios)


# --------------------------------------------------------------------------- one case's physics
def test_uncertainty_reaches_the_plant_and_noise_only_the_controller() -> None:
    base = dict(name="n", scenarios=["two_mass"], mode="grid", overrides={"tf": 6.0, "n_intervals": 24, "tolerance": 0.01})
    rows = {}
    for noise in (0.0, 0.01):
        for ctrl in ("ff", "p2"):
            s = cp.CampaignSpec.from_dict({**base, "controllers": [ctrl], "uncertainty": {"noise_std": [noise]}})
            rows[noise, ctrl] = cp.run_case(s.cases()[0])
    for r in rows.values():
        assert r.get("error") is None and r["finished"]
    # feed-forward alone is open loop: the noise does not reach the plant, and the metrics use the true states
    assert rows[0.01, "ff"]["max_abs_error"] == rows[0.0, "ff"]["max_abs_error"]
    assert rows[0.01, "ff"]["input_effort"] == rows[0.0, "ff"]["input_effort"]
    # the MPC sees the noisy measurement: it applies different inputs
    assert rows[0.0, "p2"]["mpc_ticks"] > 0
    assert abs(rows[0.01, "p2"]["input_effort"] - rows[0.0, "p2"]["input_effort"]) > 1e-6
    # the damper and the spring nonlinearity reach the plant (feed-forward: the error changes)
    e = {}
    for unc in ({"delta_b": [0.0]}, {"delta_b": [4.0]}, {"k11": [0.5]}):
        s = cp.CampaignSpec.from_dict({**base, "controllers": ["ff"], "uncertainty": unc})
        e[json.dumps(unc)] = cp.run_case(s.cases()[0])["max_abs_error"]
    assert len({round(v, 9) for v in e.values()}) == 3


def test_limits_count_violations_from_the_trajectory() -> None:
    s = cp.CampaignSpec.from_dict(dict(name="l", scenarios=["two_mass"], controllers=["ff"], mode="grid",
                                       overrides={"tf": 3.0, "n_intervals": 12},
                                       limits={"tracking_error": 0.05, "input": 1.0, "q1": 100.0}))
    row = cp.run_case(s.cases()[0])
    assert row["viol_tracking_error_count"] > 0
    assert row["viol_tracking_error_worst"] == pytest.approx(row["max_abs_error"] - 0.05)
    assert row["viol_input_count"] == row["saturation_count"] > 0
    assert row["viol_input_worst"] == pytest.approx(row["max_abs_input"] - 1.0)
    assert row["viol_q1_count"] == 0 and row["viol_q1_worst"] == 0.0
    assert row["violations"] == row["viol_tracking_error_count"] + row["viol_input_count"]


# ------------------------------------------------------------------------------------ resume
def test_resume_after_limit_and_truncated_line(tmp_path: Path) -> None:
    spec = cp.load_spec(_spec_file(tmp_path, n=4))
    out = tmp_path / "t.csv"
    n = len(spec.cases())
    first: list[str] = []
    rep = cp.run_campaign(spec, out, workers=0, limit=5, on_row=lambda r: first.append(r["case_id"]))
    assert rep.n_computed == 5 and rep.n_remaining == n - 5 and len(cp.read_table(out)) == 5
    # a kill in the middle of a write leaves a truncated last line: it is cut and that case recomputed
    data = out.read_bytes()
    out.write_bytes(data[: data.rfind(b"\n", 0, len(data) - 1) + 1 + 25])
    second: list[str] = []
    rep = cp.run_campaign(spec, out, workers=0, on_row=lambda r: second.append(r["case_id"]))
    assert rep.truncated_bytes == 25 and rep.n_skipped == 4
    assert set(second) == {c.id for c in spec.cases()} - set(first[:4])
    rows = cp.read_table(out)
    assert sorted(r["case_id"] for r in rows) == sorted(c.id for c in spec.cases())
    third: list[str] = []
    rep = cp.run_campaign(spec, out, workers=0, on_row=lambda r: third.append(r["case_id"]))
    assert third == [] and rep.n_skipped == n and "12 of 12 cases" in rep.summary


def test_a_second_campaign_on_the_same_table_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "t.csv"
    t = cp.CampaignTable(out)
    try:
        with pytest.raises(SettingsError, match="another campaign"):
            cp.run_campaign(_spec(), out, workers=0)
    finally:
        t.close()


def test_parquet_table_resumes(tmp_path: Path) -> None:
    pytest.importorskip("pyarrow")
    spec = _spec(n_samples=2)
    out = tmp_path / "t.parquet"
    assert cp.run_campaign(spec, out, workers=0, limit=1).n_computed == 1
    rep = cp.run_campaign(spec, out, workers=0)
    assert rep.n_computed == len(spec.cases()) - 1
    assert sorted(r["case_id"] for r in cp.read_table(out)) == sorted(c.id for c in spec.cases())


def _pids_of_group(pgid: int) -> list[int]:
    import psutil

    out = []
    for p in psutil.process_iter(["pid"]):
        try:
            if os.getpgid(p.pid) == pgid:
                out.append(p.pid)
        except (ProcessLookupError, PermissionError):
            pass
    return out


@pytest.mark.slow
def test_killed_local_cluster_campaign_restarts_with_only_the_missing_cases(tmp_path: Path) -> None:
    """SIGKILL the CLI and its local Dask cluster half-way; the restart computes exactly the missing cases."""
    _needs_dask()
    spec_path = _spec_file(tmp_path, n=4, tf=15.0, K=60)   # 12 runs, killed after 4
    n = len(cp.load_spec(spec_path).cases())
    out = tmp_path / "t.csv"
    err = tmp_path / "killed.err"
    with open(err, "wb") as errf:
        # one worker process: a local cluster all the same (the engine comparison below runs one of two workers)
        proc = subprocess.Popen([sys.executable, "-m", "rti_tube.studies.cli", "campaign", str(spec_path), "--workers", "1",
                                 "--out", str(out)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=errf,
                                start_new_session=True)
    try:
        deadline = time.monotonic() + HANG_GUARD
        while time.monotonic() < deadline and proc.poll() is None:
            if out.exists() and out.read_bytes().count(b"\n") >= 1 + 4:
                break
            time.sleep(0.02)
        assert proc.poll() is None, f"campaign ended before the kill: {err.read_text()[-2000:]}"
        os.killpg(proc.pid, signal.SIGKILL)   # the CLI and its worker processes (one process group)
        proc.wait(timeout=HANG_GUARD)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for pid in _pids_of_group(proc.pid):  # nothing of the killed campaign survives
            os.kill(pid, signal.SIGKILL)
    before = out.read_bytes()
    k = len(cp.read_table(out))
    assert 4 <= k < n
    r = _run_cli("campaign", str(spec_path), "--workers", "1", "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    rows = cp.read_table(out)
    ids = [x["case_id"] for x in rows]
    assert len(ids) == len(set(ids)) == n
    assert sorted(ids) == sorted(c.id for c in cp.load_spec(spec_path).cases())
    # the rows of the killed run are kept as they were (at most a truncated last line cut), and only the
    # missing cases were computed: the restart wrote n - k rows, from other processes
    kept = before[: before.rfind(b"\n") + 1]
    assert out.read_bytes().startswith(kept)
    assert f"{n - k} runs in" in r.stdout and f"{k} already done" in r.stdout
    old_pids = {x["pid"] for x in rows[:k]}
    assert old_pids.isdisjoint(x["pid"] for x in rows[k:])


# ------------------------------------------------------------------------- external scheduler
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port}")


@pytest.mark.slow
def test_same_spec_runs_on_a_separately_started_scheduler_and_two_workers(tmp_path: Path) -> None:
    """One spec file, three engines (external scheduler + 2 workers, local cluster, this process): one table."""
    _needs_dask()
    spec_path = tmp_path / "small_iwp.toml"
    spec_path.write_text(SMALL_IWP_TOML)
    spec = cp.load_spec(spec_path)
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    procs: list[subprocess.Popen[bytes]] = []
    logs = []

    def start(*args: str) -> None:
        log = open(tmp_path / f"dask{len(procs)}.log", "wb")  # noqa: SIM115
        logs.append(log)
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=log, stderr=log, cwd=tmp_path,
                                      start_new_session=True))

    try:
        start("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard")
        _wait_port(port, HANG_GUARD)
        for _ in range(2):  # each a nanny and its worker process, one thread
            start("worker", addr, "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1")
        deadline = time.monotonic() + HANG_GUARD
        while time.monotonic() < deadline and sum(
                (tmp_path / f"dask{i}.log").read_text().count("Registered to") for i in (1, 2)) < 2:
            time.sleep(0.1)
        out = tmp_path / "ext.csv"
        r = _run_cli("campaign", str(spec_path), "--scheduler", addr, "--out", str(out))
        assert r.returncode == 0, r.stderr[-2000:]
        rows = cp.read_table(out)
        assert sorted(x["case_id"] for x in rows) == sorted(c.id for c in spec.cases())
        assert all(x["error"] is None and x["finished"] for x in rows)
        workers = {x["worker"] for x in rows}
        assert len(workers) == 2 and all(w.startswith("tcp://127.0.0.1:") for w in workers)
        assert "| inertia_wheel | p3 | 2 |" in (tmp_path / "ext.summary.md").read_text()
    finally:
        for p in reversed(procs):  # workers first, then the scheduler
            if p.poll() is None:
                p.terminate()
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in logs:
            log.close()
    # the engine does not change the results: the local cluster and this process give the same numbers
    local = tmp_path / "local.csv"
    r = _run_cli("campaign", str(spec_path), "--workers", "2", "--out", str(local))
    assert r.returncode == 0, r.stderr[-2000:]
    here = tmp_path / "here.csv"
    cp.run_campaign(spec, here, workers=0)
    for other in (local, here):
        ref = {x["case_id"]: x for x in cp.read_table(other)}
        assert ref.keys() == {x["case_id"] for x in rows}
        for x in rows:
            for key in ("max_abs_error", "rms_error", "input_effort", "max_abs_input", "mpc_ticks", "violations",
                        "tube_c_max", "qp_failures"):
                assert x[key] == ref[x["case_id"]][key], (other.name, key)


@pytest.mark.parametrize("blocked", ["distributed", "ssl"])
def test_a_dask_that_does_not_import_is_a_named_settings_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                               blocked: str) -> None:
    """Missing or broken (a module it needs fails to load): a SettingsError naming the cause, never an ImportError."""
    def dask_modules() -> dict[str, object]:
        return {m: v for m, v in sys.modules.items() if m == "distributed" or m.startswith("distributed.")}

    saved = dask_modules()
    for mod in saved:
        del sys.modules[mod]
    monkeypatch.setitem(sys.modules, blocked, None)   # the import of `blocked` raises ImportError
    try:
        _campaign_without_dask(tmp_path, blocked)
    finally:   # drop what the failed import left half-done, put back what was imported before
        for mod in dask_modules():
            del sys.modules[mod]
        sys.modules.update(saved)


def _campaign_without_dask(tmp_path: Path, blocked: str) -> None:
    spec = _spec(controllers=["ff"], n_samples=1)
    with pytest.raises(SettingsError, match="workers=0") as ei:
        cp.run_campaign(spec, tmp_path / "t.csv", workers=2)
    msg = str(ei.value)
    assert ("pip install" in msg) if blocked == "distributed" else ("does not import in this Python" in msg)
    assert not (tmp_path / "t.csv").exists() or cp.read_table(tmp_path / "t.csv") == []
    cp.run_campaign(spec, tmp_path / "t.csv", workers=0)   # and the campaign runs without Dask
    assert len(cp.read_table(tmp_path / "t.csv")) == len(spec.cases())


def test_summary_reports_quantiles_violation_rates_and_failures() -> None:
    spec = _spec(controllers=["p3"], limits={"tracking_error": 0.1, "input": 5.0})
    base = {k: None for k in cp.COLUMN_NAMES}
    rows = []
    for i, e in enumerate([0.05, 0.2, 0.3, 0.4]):
        rows.append({**base, "case_id": str(i), "scenario": "two_mass", "controller": "p3", "max_abs_error": e,
                     "rms_error": e / 2, "finished": i != 3, "violations": int(e > 0.1), "viol_tracking_error_count":
                     int(e > 0.1), "viol_tracking_error_worst": max(0.0, e - 0.1), "viol_input_count": 0,
                     "viol_input_worst": 0.0, "saturation_count": i % 2, "qp_failures": 1})
    rows.append({**base, "case_id": "x", "scenario": "two_mass", "controller": "p3", "error": "SolveError: boom"})
    text = cp.summarize(rows, spec=spec, n_cases=10)
    line = next(ln for ln in text.splitlines() if ln.startswith("| two_mass | p3 |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[2] == "5"                                   # runs, the errored one included
    assert cells[3] == "0.25 / 0.37 / 0.4"                   # max |e| quantiles over the 4 that ran
    assert cells[5] == "75.0% (75% / 0% / - / - / -)"                # 3 of 4 violate the tracking limit, q1 not checked
    assert cells[6] == "0.3 / 0 / - / - / -"
    assert cells[7] == "50% / 1"
    assert cells[-3:] == ["1", "4", "1"]                     # diverged, QP failures, errors
    assert "5 of 10 cases" in text


@pytest.mark.parametrize("scenario", ["two_mass", "two_mass_nonlinear"])
def test_plant_perturbations_combine(scenario: str) -> None:
    """delta_b and k11 given together both reach the true plant; the controller's model is untouched."""
    from rti_tube.studies import campaign_case

    s = cp.CampaignSpec.from_dict(dict(name="p", scenarios=[scenario], controllers=["ff"], mode="grid",
                                       uncertainty={"delta_b": [3.5], "k11": [0.07]}))
    case = s.cases()[0]
    st = campaign_case._nominal_setup(s.nominal(scenario))
    pm, delta = campaign_case._plant(case, st)
    assert pm.param("b") == pytest.approx(st.model.param("b") + 3.5) and pm.param("k11") == 0.07
    assert pm.param("k10") == st.model.params.get("k1", st.model.params.get("k10"))
    assert st.model.param("b") == 7.0 and np.all(delta == 0.0)
    assert {k: v for k, v in pm.params.items() if k not in ("b", "k10", "k11")} == \
        {k: v for k, v in st.model.params.items() if k not in ("b", "k1", "k10", "k11")}
    iwp = cp.CampaignSpec.from_dict(dict(name="i", scenarios=["inertia_wheel"], controllers=["ff"], mode="grid",
                                         uncertainty={"disturbance_scale": [1.5]}))
    st = campaign_case._nominal_setup(iwp.nominal("inertia_wheel"))
    pm, delta = campaign_case._plant(iwp.cases()[0], st)
    assert pm is st.plant_model and np.allclose(delta, 1.5 * st.delta) and np.any(st.delta != 0)


def test_run_scenario_measure_hook_feeds_the_controller_and_records_the_true_plant() -> None:
    sc = cp.get_scenario("two_mass").with_(tf=6.0, n_intervals=24, tolerance=0.01)
    seen: list[np.ndarray] = []

    def sensor(x: np.ndarray) -> np.ndarray:
        seen.append(x.copy())
        return x + np.array([0.0, 0.05, 0.0, 0.0])   # a biased position sensor

    exact = experiment.run_scenario(sc, "p2")
    biased = experiment.run_scenario(sc, "p2", measure=sensor)
    assert len(seen) == sc.n_intervals + 1          # one measurement per sample, x_0 .. x_K
    np.testing.assert_allclose(seen[0], biased.x[0], atol=0.0)   # it saw the true states ...
    np.testing.assert_allclose(seen[5], biased.x[5], atol=0.0)
    assert not np.allclose(biased.x, exact.x)       # ... and the controller acted on the biased ones
    assert biased.metrics["max_abs_error"] == pytest.approx(float(np.max(np.abs(biased.y_ref[:, 0] - biased.x[:, 1]))))


@pytest.mark.parametrize("path", sorted((ROOT / "examples" / "campaigns").glob("*.toml")), ids=lambda p: p.stem)
def test_every_example_spec_loads_and_builds_its_scenarios(path) -> None:
    spec = cp.load_spec(path)
    cases = spec.cases()
    assert cases and len({c.id for c in cases}) == len(cases)
    for name in spec.scenarios:
        sc = spec.nominal(name)           # overrides applied and validated (limits, gains, terminal)
        if "limits" in path.stem:
            assert sc.y_limits is not None and sc.limit_weight is not None and sc.terminal == "soft"
