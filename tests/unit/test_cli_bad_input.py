"""Every bad input of the ``rti-tube`` command is one line on stderr and exit code 2, before any run starts.

The list holds the issue's cases (``--set reference=abc``, an unwritable ``--out``, a metrics path
that is a directory, ``campaign --out`` under a regular file) and the ones added with the
validation of every settings field. Each case runs ``main(argv)`` in process; a few run the
installed entry point in a subprocess too, to see the real stderr.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rti_tube.studies.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _fill(arg: str, files: dict[str, str]) -> str:
    for k, v in files.items():
        arg = arg.replace("{" + k + "}", v)
    return arg


@pytest.fixture
def files(tmp_path: Path) -> dict[str, str]:
    """Paths the bad inputs refer to: a regular file, bad JSON/TOML, a metrics path that is a directory."""
    reg = tmp_path / "regular"
    reg.write_text("not a directory")
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "list.json").write_text("[1, 2]")
    (tmp_path / "types.json").write_text('{"tf": "long"}')
    (tmp_path / "bad.toml").write_text("name = [unclosed")
    (tmp_path / "unknown.toml").write_text('name = "x"\nscenarios = ["two_mass"]\nbogus = 1\n')
    (tmp_path / "spec.txt").write_text("")
    good = tmp_path / "good.toml"
    good.write_text('name = "g"\nscenarios = ["two_mass"]\ncontrollers = ["ff"]\nmode = "grid"\n')
    from rti_tube.studies.campaign import load_spec

    assert len(load_spec(good).cases()) == 1   # the spec is fine: only the option under test is bad
    from rti_tube.studies.experiment import default_controller
    from rti_tube.studies.scenarios import get_scenario

    out = tmp_path / "outdir"
    own = default_controller(get_scenario("two_mass"))    # `run two_mass` writes two_mass_<its own controller>.json
    (out / f"two_mass_{own}.json").mkdir(parents=True)   # the metrics path is a directory
    (tmp_path / "table_dir.csv").mkdir()
    (tmp_path / "hist_dir.png").mkdir()
    (tmp_path / "docs.md").mkdir()
    # user systems that fail while they are imported or built
    (tmp_path / "raising_sys.py").write_text("raise RuntimeError('the lab PC is not connected')\n")
    (tmp_path / "exiting_sys.py").write_text("import sys\nsys.exit(3)\n")
    (tmp_path / "raising_mod.py").write_text("import math\nX = math.sqrt(-1)\n")
    (tmp_path / "factory_sys.py").write_text("def make():\n    raise KeyError('k_p')\n")
    return {"reg": str(reg), "tmp": str(tmp_path), "bad_json": str(tmp_path / "bad.json"),
            "list_json": str(tmp_path / "list.json"), "types_json": str(tmp_path / "types.json"),
            "bad_toml": str(tmp_path / "bad.toml"), "unknown_toml": str(tmp_path / "unknown.toml"),
            "spec_txt": str(tmp_path / "spec.txt"), "good": str(good), "out": str(out),
            "table_dir": str(tmp_path / "table_dir.csv"), "hist_dir": str(tmp_path / "hist_dir.png"),
            "docs_dir": str(tmp_path / "docs.md")}


BAD = [
    # the command itself
    [],
    ["bogus"],
    ["run", "two_mass", "--no-such-option"],
    # the scenario or system
    ["run", "no_such_scenario"],
    ["run"],
    ["run", "two_mass", "--system", "two_mass"],
    ["run", "--system", "no.such.module:attr"],
    ["run", "--system", "missing_file.py:X"],
    ["run", "--system", "rti_tube:not_there"],
    ["run", "--system", "rti_tube:__version__"],
    ["run", "--system", "no_colon"],
    ["run", "--system", "raising_sys.py:SYSTEM"],
    ["run", "--system", "exiting_sys.py:SYSTEM"],
    ["run", "--system", "raising_mod:SYSTEM"],
    ["run", "--system", "factory_sys.py:make"],
    ["run", "exiting_sys.py:SCENARIO"],
    ["realtime", "--system", "exiting_sys.py:SYSTEM"],
    ["run", "two_mass", "--controller", "p9"],
    # the tolerance
    ["run", "two_mass", "--tolerance", "-1"],
    ["run", "two_mass", "--tolerance", "nan"],
    ["run", "two_mass", "--tolerance", "inf"],
    ["run", "two_mass", "--tolerance", "abc"],
    # --set
    ["run", "two_mass", "--set", "reference=abc"],
    ["run", "two_mass", "--set", "reference={\"kind\": \"linear\"}"],
    ["run", "two_mass", "--set", "reference={\"kind\": \"spline\", \"times\": [0, 30], \"values\": [1, 1]}"],
    ["run", "two_mass", "--set", "reference={\"kind\": \"linear\", \"times\": [0, \"a\"], \"values\": [1, 1]}"],
    ["run", "two_mass", "--set", "tf=abc"],
    ["run", "two_mass", "--set", "tf=-1"],
    ["run", "two_mass", "--set", "tf=31"],
    ["run", "two_mass", "--set", "tf=true"],
    ["run", "two_mass", "--set", "n_intervals=2.5"],
    ["run", "two_mass", "--set", "n_intervals=true"],
    ["run", "two_mass", "--set", "n_intervals=NaN"],
    ["run", "two_mass", "--set", "n_intervals=1"],
    ["run", "two_mass", "--set", "nonsense=1"],
    ["run", "two_mass", "--set", "tf"],
    ["run", "two_mass", "--set", "=3"],
    ["run", "two_mass", "--set", "x0=[1, 2, 3]"],
    ["run", "two_mass", "--set", "x0=[1, 2, \"a\", 4]"],
    ["run", "two_mass", "--set", "observer_gamma=NaN"],
    ["run", "two_mass", "--set", "observer_gamma=-1"],
    ["run", "two_mass", "--set", "disturbance=[1, 2, 3]"],
    ["run", "two_mass", "--set", "horizon=circular"],
    ["run", "two_mass", "--set", "plant_integrator=Euler"],
    ["run", "two_mass", "--set", "u_max=0"],
    ["run", "two_mass", "--set", "y_limits=[2, 1]"],
    ["run", "two_mass", "--set", "inner_substeps=0"],
    ["run", "two_mass", "--set", "inner_substeps=1e9"],
    ["run", "two_mass", "--set", "horizon=\"receding\"", "--set", "N_receding=1000"],
    ["run", "two_mass", "--set", "fixed_alpha=1e-9"],
    ["run", "two_mass", "--set", "k_m=1e300"],
    ["run", "two_mass", "--set", "plant_params=[[\"zz\", 1]]"],
    ["run", "two_mass", "--set", "plant_params=[[\"b\", \"soft\"]]"],
    ["run", "two_mass", "--set", "name=\"\""],
    ["run", "two_mass", "--set", "notes=[1, 2]"],
    # --scenario-file
    ["run", "two_mass", "--scenario-file", "missing.json"],
    ["run", "two_mass", "--scenario-file", "{bad_json}"],
    ["run", "two_mass", "--scenario-file", "{list_json}"],
    ["run", "two_mass", "--scenario-file", "{types_json}"],
    # outputs, checked before the run
    ["run", "two_mass", "--out", "{reg}"],
    ["run", "two_mass", "--out", "{reg}/sub"],
    ["run", "two_mass", "--out", "{out}"],
    # realtime
    ["realtime", "two_mass", "--rate-scale", "0"],
    ["realtime", "two_mass", "--rate-scale", "nan"],
    ["realtime", "two_mass", "--rate-scale", "-2"],
    ["realtime", "two_mass", "--ticks", "0"],
    ["realtime", "two_mass", "--ticks", "100000"],
    ["realtime", "two_mass", "--spin", "-1"],
    ["realtime", "two_mass", "--spin", "inf"],
    ["realtime", "two_mass", "--policy", "skip"],
    ["realtime", "two_mass", "--k-m", "nan"],
    ["realtime", "two_mass", "--hist", "{hist_dir}"],
    ["realtime", "two_mass", "--hist", "ticks.txt"],
    ["realtime", "two_mass", "--hist", "{reg}/ticks.png"],
    ["realtime", "two_mass", "--hist", "/proc/rti_tube_ticks.png"],
    ["realtime", "two_mass", "--hist", "/proc/no_such_dir/ticks.png"],
    ["realtime", "unknown_scenario"],
    ["realtime", "two_mass", "--set", "no_such_field=1"],
    ["realtime", "two_mass", "--set", "N_receding"],
    # reproduce
    ["reproduce", "--jobs", "0"],
    ["reproduce", "--docs", "missing.md"],
    ["reproduce", "--docs", "{docs_dir}"],
    ["reproduce", "--out", "{reg}"],
    ["reproduce", "--only", "no_such_scenario", "--out", "{tmp}/rep"],
    # campaign
    ["campaign", "missing.toml"],
    ["campaign", "{bad_toml}"],
    ["campaign", "{unknown_toml}"],
    ["campaign", "{spec_txt}"],
    ["campaign", "{good}", "--out", "{reg}/table.csv"],
    ["campaign", "{good}", "--out", "{tmp}/table.txt"],
    ["campaign", "{good}", "--out", "{table_dir}"],
    ["campaign", "{good}", "--workers", "-1"],
    ["campaign", "{good}", "--limit", "-1"],
    # faults
    ["faults", "--runs", "0"],
    ["faults", "--case", "nope"],
    ["faults", "--out", "table.txt"],
    ["faults", "--out", "{reg}/table.md"],
    ["faults", "--out", "/proc/rti_tube_table.md"],
    ["campaign", "{good}", "--out", "/proc/rti_tube_table.csv"],
    ["run", "two_mass", "--out", "/proc/rti_tube_out"],
]


@pytest.mark.parametrize("argv", BAD, ids=[" ".join(a)[:60] or "(none)" for a in BAD])
def test_bad_input_is_one_line_and_exit_2(argv: list[str], files: dict[str, str], capsys: pytest.CaptureFixture,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(files["tmp"])
    args = [_fill(a, files) for a in argv]
    try:
        code = main(args)
    except SystemExit as exc:   # argparse
        code = exc.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, (args, code, err)
    assert len(lines) == 1 and lines[0].startswith("rti-tube: error:"), (args, err)
    assert "Traceback" not in err


@pytest.mark.parametrize(("argv", "words"), [
    (["run", "--system", "raising_sys.py:SYSTEM"], ["raising_sys.py", "RuntimeError", "the lab PC is not connected"]),
    (["run", "--system", "exiting_sys.py:SYSTEM"], ["exiting_sys.py", "sys.exit(3)"]),
    (["run", "--system", "raising_mod:SYSTEM"], ["raising_mod.py", "ValueError", "math domain error"]),
    (["run", "--system", "factory_sys.py:make"], ["factory_sys.py:make", "KeyError", "k_p"]),
    (["faults", "--out", "/proc/rti_tube_table.md"], ["/proc", "not writable"]),
])
def test_a_failing_user_module_or_output_is_named(argv: list[str], words: list[str], files: dict[str, str],
                                                capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    """The one line names the file and the exception (or the exit code), before anything runs."""
    monkeypatch.chdir(files["tmp"])
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and all(w in err for w in words), err


@pytest.mark.parametrize("argv", [["run", "two_mass", "--set", "reference=abc"], ["run", "two_mass", "--out", "{out}"],
                                  ["campaign", "{good}", "--out", "{reg}/table.csv"], ["realtime", "two_mass", "--ticks", "0"],
                                  ["run", "--system", "exiting_sys.py:SYSTEM"], ["faults", "--out", "/proc/t.md"]])
def test_bad_input_through_the_entry_point(argv: list[str], files: dict[str, str]) -> None:
    """The same through ``python -m rti_tube.studies.cli``: no traceback, one line, exit 2, nothing written."""
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    before = sorted(p.name for p in Path(files["out"]).iterdir())
    r = subprocess.run([sys.executable, "-m", "rti_tube.studies.cli", *[_fill(a, files) for a in argv]],
                       capture_output=True, text=True, cwd=files["tmp"], env=env, timeout=300)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert len([ln for ln in r.stderr.splitlines() if ln.strip()]) == 1, r.stderr
    assert sorted(p.name for p in Path(files["out"]).iterdir()) == before


def test_a_repaired_table_tail_is_reported(files: dict[str, str], capsys: pytest.CaptureFixture,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """The campaign command says when it cut a truncated last CSV line (an interrupted write)."""
    from rti_tube.studies import campaign

    class Report:
        table = Path(files["tmp"]) / "t.csv"
        summary = "summary"
        lost: list = []
        truncated_bytes = 25
        n_computed = n_skipped = n_remaining = 0
        wall_s = throughput = 0.0
        summary_path = Path(files["tmp"]) / "t.md"

    monkeypatch.setattr(campaign, "run_campaign", lambda *a, **k: Report())
    assert main(["campaign", files["good"], "--out", str(Path(files["tmp"]) / "t.csv"), "--workers", "0"]) == 0
    err = capsys.readouterr().err
    assert "cut a truncated last line of 25 bytes" in err
