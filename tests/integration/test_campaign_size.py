"""Campaigns of any size: the cases are generated one at a time, and a duplicated table row is merged.

``n_samples = 1e12`` with ``--limit 1`` computes one case and stops (it used to list and hash every case
first, with memory growing until the machine gave up), and so does an 810,000-case grid; a table that
holds one case twice counts it once, with a warning. The subprocess timeouts are hang guards only.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from rti_tube.errors import SettingsError
from rti_tube.studies import campaign as cp

ROOT = Path(__file__).resolve().parents[2]
HANG_GUARD = 900.0

BIG = dict(name="big", scenarios=["two_mass"], controllers=["ff"], n_samples=1e12, seed=1,
           overrides={"tf": 3.0, "n_intervals": 12}, uncertainty={"delta_b": {"uniform": [0.0, 4.0]}})
#: 810,000 grid points: 90 x 90 x 100
GRID = dict(name="grid", scenarios=["two_mass"], controllers=["ff"], mode="grid", overrides={"tf": 3.0, "n_intervals": 12},
            uncertainty={"delta_b": [0.04 * i for i in range(90)], "k11": [0.001 * i for i in range(90)],
                         "param.k2": [0.01 * i for i in range(100)]})


def test_the_size_is_computed_and_each_case_on_its_own() -> None:
    big = cp.CampaignSpec.from_dict(BIG)
    assert big.n_cases == 10**12 and isinstance(big.n_samples, int)
    last = big.case(10**12 - 1)
    assert last.index == 10**12 - 1 and last.sample == 10**12 - 1
    with pytest.raises(SettingsError, match="iter_cases"):
        big.cases()
    with pytest.raises(SettingsError, match="outside"):
        big.case(10**12)
    # the lazy cases are the listed ones, case by case and in order (grid and sample, several controllers)
    for d in (dict(name="s", scenarios=["two_mass"], controllers=["ff", "p2"], n_samples=4, seed=3,
                   uncertainty={"delta_b": {"uniform": [0.0, 4.0]}, "noise_std": [0.0, 0.001]}),
              dict(name="g", scenarios=["two_mass"], controllers=["ff", "p3"], mode="grid",
                   uncertainty={"delta_b": [0.0, 2.0, 4.0], "x0_offset": {"values": [0.0, [0.01, 0, 0, 0]]}})):
        spec = cp.CampaignSpec.from_dict(d)
        listed = spec.cases()
        assert len(listed) == spec.n_cases
        assert [spec.case(i) for i in range(spec.n_cases)] == listed == list(spec.iter_cases())
    grid = cp.CampaignSpec.from_dict(dict(name="g", scenarios=["two_mass"], controllers=["p2"], mode="grid",
                                          uncertainty={"delta_b": [0.0, 2.0]}))
    assert grid.case(1).id == "a7654f493d647cbb"     # the golden id of tests/integration/test_campaign.py


def test_a_repeated_grid_value_and_an_oversized_spec_are_refused() -> None:
    with pytest.raises(SettingsError, match="same case twice: uncertainty `delta_b` repeats"):
        cp.CampaignSpec.from_dict(dict(name="g", scenarios=["two_mass"], controllers=["ff"], mode="grid",
                                       uncertainty={"delta_b": [0.0, 2.0, 0]}))
    with pytest.raises(SettingsError, match="max_cases"):
        cp.CampaignSpec.from_dict(dict(BIG, max_cases=10**6))
    with pytest.raises(SettingsError, match="n_samples"):
        cp.CampaignSpec.from_dict(dict(BIG, n_samples=2.5))


@pytest.mark.parametrize("spec", [BIG, GRID], ids=["1e12 samples", "810000-point grid"])
def test_limit_1_runs_one_case_at_once_in_bounded_memory(tmp_path: Path, spec: dict) -> None:
    """Through the command line, in a subprocess: one row, exit 0, peak memory far below what a listing takes."""
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "table.csv"
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    r = subprocess.run([sys.executable, "-m", "rti_tube.studies.cli", "campaign", str(path), "--workers", "0",
                        "--limit", "1", "--out", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=HANG_GUARD)
    assert r.returncode == 0, r.stderr
    rss_mb = max(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, before) / 1024
    assert rss_mb < 1000, rss_mb        # Linux reports kB; the listed 810,000-case grid took 0.94 GB
    rows = cp.read_table(out)
    assert len(rows) == 1 and rows[0]["case_index"] == 0
    n = cp.CampaignSpec.from_dict(spec).n_cases
    assert f"{n} cases" in r.stderr and f"1 runs in" in r.stdout and f"{n - 1} missing" in r.stdout


def test_a_duplicated_row_is_merged_with_a_warning(tmp_path: Path) -> None:
    spec = cp.CampaignSpec.from_dict(dict(name="d", scenarios=["two_mass"], controllers=["ff"], n_samples=2, seed=0,
                                          overrides={"tf": 3.0, "n_intervals": 12},
                                          uncertainty={"delta_b": {"uniform": [0.0, 4.0]}}))
    out = tmp_path / "t.csv"
    rep = cp.run_campaign(spec, out, workers=0)
    assert rep.n_computed == 2 and rep.duplicates == 0
    lines = out.read_text().splitlines(keepends=True)
    out.write_text("".join(lines + [lines[-1]]))          # the last row twice (a concatenated or edited table)
    with pytest.warns(RuntimeWarning, match="1 duplicated row"):
        rep = cp.run_campaign(spec, out, workers=0)
    assert rep.n_computed == 0 and rep.duplicates == 1 and rep.n_remaining == 0 and rep.n_skipped == 2
    assert "2 of 2 cases in the table" in rep.summary and "1 duplicated row(s) of the table merged" in rep.summary
    rows, dup = cp.spec_rows(spec, cp.read_table(out))
    assert len(rows) == 2 and dup == 1
    # through the command line: one warning line, no Python warning text
    (tmp_path / "spec.json").write_text(json.dumps(dict(name="d", scenarios=["two_mass"], controllers=["ff"],
                                                        n_samples=2, seed=0, overrides={"tf": 3.0, "n_intervals": 12},
                                                        uncertainty={"delta_b": {"uniform": [0.0, 4.0]}})))
    r = subprocess.run([sys.executable, "-m", "rti_tube.studies.cli", "campaign", str(tmp_path / "spec.json"),
                        "--workers", "0", "--out", str(out)], capture_output=True, text=True, cwd=ROOT,
                       timeout=HANG_GUARD)
    assert r.returncode == 0, r.stderr
    warn = [ln for ln in r.stderr.splitlines() if "warning" in ln.lower()]
    assert len(warn) == 1 and warn[0].startswith("warning:") and "1 duplicated row" in warn[0], r.stderr
