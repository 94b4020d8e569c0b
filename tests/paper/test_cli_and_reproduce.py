"""The command line of the reproduction: bad input exits with code 2 and one line; reproduce writes its outputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rti_tube.studies.cli import main
from rti_tube.errors import SettingsError
from rti_tube.studies.reproduce import markdown_blocks, update_markdown_blocks
from rti_tube.studies.scenarios import ReferenceSpec, get_scenario

pytestmark = pytest.mark.paper


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], needle: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    assert err.startswith("rti-tube: error: ")
    assert needle in err
    assert "Traceback" not in err


def test_unknown_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    _one_line_error(capsys, ["run", "no_such_scenario"], "unknown scenario 'no_such_scenario'")


@pytest.mark.parametrize("tol", ["0", "-0.1"])
def test_tolerance_must_be_positive(capsys: pytest.CaptureFixture[str], tol: str) -> None:
    _one_line_error(capsys, ["run", "two_mass", f"--tolerance={tol}"], "`tolerance` must be > 0")


def test_reference_that_does_not_cover_the_horizon(capsys: pytest.CaptureFixture[str]) -> None:
    _one_line_error(capsys, ["run", "two_mass", "--set", "tf=40"], "does not cover the horizon [0, 40")


def test_reference_from_a_scenario_file_that_does_not_cover_the_horizon(capsys: pytest.CaptureFixture[str],
                                                                          tmp_path: Path) -> None:
    f = tmp_path / "sc.json"
    f.write_text(json.dumps({"reference": {"kind": "linear", "times": [0.0, 10.0], "values": [1.0, 1.5]}}))
    _one_line_error(capsys, ["run", "two_mass", "--scenario-file", str(f)], "does not cover the horizon")


def test_unknown_override_and_unknown_reproduce_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    _one_line_error(capsys, ["run", "two_mass", "--set", "no_field=1"], "unknown scenario field 'no_field'")
    _one_line_error(capsys, ["reproduce", "--only", "nope"], "unknown scenario 'nope'")


def test_console_script_exit_code_is_2_without_traceback() -> None:
    p = subprocess.run([sys.executable, "-m", "rti_tube.studies.cli", "run", "two_mass", "--tolerance", "0"],
                       capture_output=True, text=True, check=False)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "Traceback" not in p.stderr


def test_scenario_api_rejects_the_same_inputs() -> None:
    sc = get_scenario("two_mass")
    with pytest.raises(SettingsError, match="does not cover"):
        sc.with_(reference=ReferenceSpec(kind="pchip", times=(1.0, 30.0), values=(1.0, 1.0)))
    with pytest.raises(SettingsError, match="tolerance"):
        sc.with_(tolerance=0.0)
    assert ReferenceSpec(kind="pulse", times=(1.0, 2.0), values=(0.0, 1.0)).covers(0.0, 100.0)


def test_reproduce_writes_metrics_figures_and_summary(tmp_path: Path) -> None:
    out = tmp_path / "rep"
    assert main(["reproduce", "--only", "inertia_wheel", "--out", str(out), "--jobs", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    runs = {r["run"]: r for r in summary["runs"]}
    assert set(runs) == {"feed-forward only", "P2 baseline MPC, Q = 1e2", "P3 tube-MPC, fixed alpha", "P3 dynamic tube-MPC",
                         "P3 with the sampled tube (F3)"}
    assert all(r["scenario"] == "inertia_wheel" for r in summary["runs"])
    per_run = sorted((out / "runs").glob("*.json"))
    assert len(per_run) == 5
    m = json.loads(per_run[0].read_text())
    for key in ("max_abs_error", "max_rel_error", "rms_error", "mpc_windows_s", "mpc_ticks", "input_effort",
                "tube_width_range", "finished", "diverged_at_s"):
        assert key in m
    assert any(c["figure"] == "Fig. 9" for c in summary["claims"])
    assert (out / "figures" / "fig09_inertia_wheel.png").stat().st_size > 10_000
    md = (out / "summary.md").read_text()
    assert "| inertia_wheel | P3 dynamic tube-MPC |" in md
    assert "| inertia_wheel | P3 with the sampled tube (F3) |" in md


def test_markdown_blocks_are_rewritten_between_their_markers(tmp_path: Path) -> None:
    doc = tmp_path / "doc.md"
    doc.write_text("intro\n<!-- BEGIN runs -->\nold\n<!-- END runs -->\nkept\n<!-- BEGIN other -->\nx\n<!-- END other -->\n")
    done = update_markdown_blocks(doc, {"runs": "new table", "absent": "y"})
    assert done == ["runs"]
    assert doc.read_text() == ("intro\n<!-- BEGIN runs -->\nnew table\n<!-- END runs -->\nkept\n"
                               "<!-- BEGIN other -->\nx\n<!-- END other -->\n")
    assert "runs" in markdown_blocks({"runs": [], "claims": [], "superiority": [], "figures": []})


def test_run_says_when_algorithm_1_never_switched_the_mpc_on(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The paper's two-mass example: the feed-forward stays within the tolerance (T1), no MPC tick, and
    the command says so instead of leaving empty MPC panels unexplained; with a small tolerance it does not."""
    assert main(["run", "two_mass_paper", "--controller", "p3", "--out", str(tmp_path), "--set", "tf=8.0"]) == 0
    cap = capsys.readouterr()
    metrics = json.loads((tmp_path / "two_mass_paper_p3.json").read_text())
    assert metrics["mpc_ticks"] == 0
    assert "never switched the MPC on" in cap.err
    assert main(["run", "two_mass_paper", "--controller", "p3", "--out", str(tmp_path), "--set", "tf=8.0",
                 "--tolerance", "0.01"]) == 0
    cap = capsys.readouterr()
    assert json.loads((tmp_path / "two_mass_paper_p3.json").read_text())["mpc_ticks"] > 0
    assert "never switched" not in cap.err
