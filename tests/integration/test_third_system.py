"""The third system (examples/flexible_joint.py, declared through the public API only) end to end."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import rti_tube as rt

ROOT = Path(__file__).resolve().parents[2]
REF = f"{ROOT / 'examples' / 'flexible_joint.py'}:FLEXIBLE_JOINT"


@pytest.fixture(scope="module")
def system() -> rt.System:
    return rt.studies.resolve_system(REF)


def test_flexible_joint_design_is_stable_and_dissipative_with_the_plant_friction(system: rt.System) -> None:
    model = system.build_model()
    design = system.build_design(model)
    plant = model.with_params(**dict(system.defaults["plant_params"]))
    rep = rt.check_conditions(design, plant=plant, r=[0.6])
    assert rep["matching"].holds and rep["strict_minimizer"].holds
    # (M^-1 M_d)_11 = a1 / J_l > 0: the link friction dissipates H_d (sym(D_d) is positive semi-definite)
    assert rep["sym_D_d_pd"].holds
    A_cl, A_ol, B, K = rt.linearize_closed_loop(design, plant, r=[0.6])
    assert np.max(np.linalg.eigvals(A_cl).real) < -0.5
    h = system.defaults["tf"] / system.defaults["n_intervals"]
    assert rt.zoh_spectral_radius(A_ol, B, K, h) < 1.0


@pytest.mark.slow
def test_flexible_joint_closed_loop(system: rt.System) -> None:
    sc = system.scenario()
    ff = rt.run_scenario(sc, "ff").metrics
    p2 = rt.run_scenario(sc, "p2").metrics
    p3 = rt.run_scenario(sc, "p3").metrics
    for m in (ff, p2, p3):
        assert m["finished"] and m.get("qp_failures") in (None, 0)
    # the 20 % softer joint takes the feed-forward beyond the tolerance; the MPCs switch on
    assert ff["max_abs_error"] > sc.tolerance and p2["mpc_ticks"] > 0 and p3["mpc_ticks"] > 0
    # the literal P3 applies u_ida (k_m = k_a = 1, A8), which regulates to the current reference point
    # and lags the moving reference (paper-errata 12): it tracks worse than P2 here, as the equations give
    assert p3["max_abs_error"] > p2["max_abs_error"]
    assert p3["tube_width_range"][0] >= 0.0


@pytest.mark.slow
def test_flexible_joint_campaign_and_realtime_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from rti_tube.studies import campaign as cp

    monkeypatch.chdir(ROOT)   # the spec names the system by its path relative to the repository
    spec = cp.load_spec(ROOT / "examples" / "campaigns" / "flexible_joint.toml")
    assert len(spec.cases()) == 500 and spec.scenarios == ("examples/flexible_joint.py:FLEXIBLE_JOINT",)
    rep = cp.run_campaign(spec, tmp_path / "fj.csv", workers=0, limit=3)
    rows = cp.read_table(rep.table)
    assert len(rows) == 3 and all(r["error"] is None and r["finished"] for r in rows)
    sc = rt.studies.resolve_system(REF).scenario()
    # paced 10x slower than real time: this checks the wiring, not the timing (no wall-clock asserts)
    res, sup = rt.studies.run_realtime(sc, "p3", ticks=20, settings=rt.FixedRateSettings(period=sc.h, rate_scale=10.0))
    assert res.summary.ticks == 20 and res.stop_reason is None and np.all(np.isfinite(res.x[:21]))
