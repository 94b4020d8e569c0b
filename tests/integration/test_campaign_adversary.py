"""Campaigns under the adversary (``adversary = true``): every sample runs under one attack of
:func:`rti_tube.studies.adversary.attacks_for` in turn, under Algorithm 1, and its row records the
attack, the limits and the tube's one-step promise (issue 26; docs/campaign.md).

A short two-mass problem (12 s, 48 intervals, the limit 1.45 m binding from 5 s on, a declared
force of 0.05 N) keeps the runs to about a second each.
"""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import pytest

import rti_tube as rt
from rti_tube.studies import adversary as AD
from rti_tube.studies import campaign as cp
from rti_tube.studies import campaign_table as ct
from rti_tube.studies.campaign_case import Case
from rti_tube.errors import SettingsError

pytestmark = pytest.mark.slow

SPEC = {"name": "adv", "scenarios": ["two_mass"], "controllers": ["p2", "p3_dynamic"], "n_samples": 4, "seed": 3,
        "adversary": True,
        "overrides": {"tf": 12.0, "n_intervals": 48, "tube_force": [0.05, 0.0]},
        "uncertainty": {"delta_b": {"uniform": [0.0, 4.0]}},
        "limits": {"y_max": 1.45, "y_min": 0.8}}


def test_each_sample_runs_under_the_next_attack() -> None:
    spec = cp.CampaignSpec.from_dict(SPEC)
    names = [a.name for a in AD.attacks_for(spec.nominal("two_mass"))]
    assert spec.attacks_of("two_mass") == tuple(names) and len(names) >= 8
    cases = spec.cases()
    assert [c.attack for c in cases] == [names[i % len(names)] for i in range(4) for _ in range(2)]
    # the two controllers of a sample meet the same attack; the attack is part of the case's id
    assert cases[0].attack == cases[1].attack and cases[0].id != cp.CampaignSpec.from_dict(
        {**SPEC, "adversary": False}).cases()[0].id


def test_a_case_without_an_attack_keeps_the_id_it_had_before_the_field_existed() -> None:
    c = cp.CampaignSpec.from_dict({**SPEC, "adversary": False}).cases()[0]
    assert c.attack is None
    fields = ("scenario", "controller", "plant", "disturbance_scale", "x0_offset", "noise_std", "noise_seed",
              "overrides", "limits")
    blob = json.dumps({f: getattr(c, f) for f in fields}, sort_keys=True, separators=(",", ":"), default=repr)
    assert c.id == hashlib.sha256(blob.encode()).hexdigest()[:16]


def test_adversary_refuses_what_it_cannot_run() -> None:
    with pytest.raises(SettingsError, match="noise_std"):
        cp.CampaignSpec.from_dict({**SPEC, "uncertainty": {"noise_std": 0.01}})
    with pytest.raises(SettingsError, match="held over the period"):
        cp.CampaignSpec.from_dict({**SPEC, "overrides": {**SPEC["overrides"], "inner_substeps": 4}})
    with pytest.raises(SettingsError, match="true or false"):
        cp.CampaignSpec.from_dict({**SPEC, "adversary": "yes"})


def test_attacked_rows_record_the_attack_the_limits_and_the_promise(tmp_path: Path) -> None:
    """The dynamic tube keeps the limit and its promise under every attack run; P2 meets the same attacks."""
    rt.limit_blas_threads(1)
    spec = cp.CampaignSpec.from_dict(SPEC)
    out = tmp_path / "adv.csv"
    rep = cp.run_campaign(spec, out, workers=0)
    assert rep.n_computed == 8
    rows = cp.read_table(out)
    assert all(not r["error"] for r in rows), [r["error"] for r in rows]
    assert {r["attack"] for r in rows} == set(spec.attacks_of("two_mass")[:4])
    tube = [r for r in rows if r["controller"] == "p3_dynamic"]
    assert all(r["finished"] and r["violations"] == 0 for r in tube)
    assert all(r["mpc_ticks"] > 0 and r["tube_promise_broken"] == 0 and 0.0 < r["tube_promise_max"] <= 1.0
               for r in tube)
    # the QP's work is recorded for attacked rows too (a tick stopped at the iteration limit shows here, D6)
    assert all(isinstance(r["qp_iter_max"], int) and 0 < r["qp_iter_max"] <= 4000 for r in tube)
    # P2 has no tube: no promise recorded; its rows have the same metrics (the check could fail there)
    p2 = [r for r in rows if r["controller"] == "p2"]
    assert all(r["tube_promise_max"] is None and r["violations"] is not None for r in p2)
    assert "p3_dynamic" in cp.summarize(rows, spec=spec, n_cases=spec.n_cases)


def test_a_table_of_an_earlier_layout_is_read_and_extended_in_its_own(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    old = [c for c in ct.COLUMN_NAMES if c not in ct.LATER_COLUMNS]
    path = tmp_path / "old.csv"
    spec = cp.CampaignSpec.from_dict({**SPEC, "adversary": False, "controllers": ["ff"]})
    first = spec.cases()[0]
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(old)
        w.writerow(["" if c not in ("case_id", "scenario", "controller", "finished") else
                    {"case_id": first.id, "scenario": "two_mass", "controller": "ff", "finished": "true"}[c]
                    for c in old])
    rows = cp.read_table(path)
    assert rows[0]["case_id"] == first.id and rows[0]["attack"] is None and set(rows[0]) == set(ct.COLUMN_NAMES)
    monkeypatch.setattr(cp, "run_case", lambda c: {"case_id": c.id, "scenario": c.scenario, "controller": c.controller,
                                                   "attack": "x", "finished": True})
    rep = cp.run_campaign(spec, path, workers=0)
    assert rep.n_computed == 3                                  # the first case was in the table
    with open(path, newline="") as f:
        lines = list(csv.reader(f))
    assert lines[0] == old and all(len(r) == len(old) for r in lines)
    bad = tmp_path / "bad.csv"
    bad.write_text(",".join(old[:-1] + ["surprise"]) + "\n")
    with pytest.raises(SettingsError, match="other columns"):
        cp.read_table(bad)
