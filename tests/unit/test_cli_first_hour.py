"""The first hour of a new user (issue 22, items 3-5): defaults that work, a verdict on every run, ``--help``
that explains, and the small stumbles of a user's own system, each fixed or refused with a clear error.

No test here asserts on wall-clock time: "``--help`` answers fast" is checked as "``--help`` and ``list``
import neither SymPy nor numba" in a fresh interpreter.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import rti_tube as rt
from rti_tube.errors import SettingsError
from rti_tube.studies import campaign as cp
from rti_tube.studies import cli, experiment
from rti_tube.studies.campaign_case import Case, _plant
from rti_tube.studies.catalog import CONTROLLER_HELP, CONTROLLERS, SCENARIO_INDEX, SYSTEM_INDEX
from rti_tube.studies.cli import main
from rti_tube.studies.scenarios import SCENARIOS, Scenario, field_help, get_scenario
from rti_tube.studies.system import SYSTEMS, System, resolve_system

ROOT = Path(__file__).resolve().parents[2]
HANG_GUARD = 300   # s: a subprocess that hangs fails here; the time is not what is tested
FLEX = f"{ROOT / 'examples' / 'flexible_joint.py'}"


def _short_two_mass(**kw: object) -> Scenario:
    """The two-mass scenario on a 2 s, 8-interval grid (the same period h = 0.25 s): seconds, not minutes."""
    return get_scenario("two_mass_paper").with_(tf=2.0, n_intervals=8, **kw)


def _one_error_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2, (argv, err)
    assert len(err) == 1 and err[0].startswith("rti-tube: error:") and "Traceback" not in err[0], err
    return err[0]


# ------------------------------------------------------------------------------------------ --help and list
def test_help_and_list_import_neither_sympy_nor_numba() -> None:
    """Building the parser, every command's --help text and `list` in a fresh interpreter: no SymPy, no numba."""
    code = textwrap.dedent("""
        import contextlib, io, sys
        from rti_tube.studies import cli
        p = cli._parser()
        texts = [p.format_help()]
        sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
        texts += [sp.format_help() for sp in sub.choices.values()]
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert cli.main(["list"]) == 0
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                cli.main(["run", "--help"])
            except SystemExit as exc:
                assert exc.code == 0
        heavy = sorted(m for m in ("sympy", "numba", "osqp", "scipy", "matplotlib") if m in sys.modules)
        print(heavy, len(texts), "two_mass" in out.getvalue())
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=HANG_GUARD,
                       env=dict(os.environ, PYTHONPATH=str(ROOT / "src")))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["[]", "7", "True"], r.stdout


def test_help_says_what_each_controller_is_every_option_its_default_and_the_exit_codes() -> None:
    p = cli._parser()
    sub = next(a for a in p._actions if isinstance(a, cli.argparse._SubParsersAction))
    assert "exit codes" in p.format_help() and f"{cli.EXIT_DIVERGED} a closed loop diverged" in " ".join(
        p.format_help().split())
    for name, sp in sub.choices.items():
        for act in sp._actions:
            if not act.option_strings or act.dest == "help":
                continue
            assert act.help, (name, act.option_strings)                     # every option is explained
            if act.default not in (None, False):                            # and says its default
                assert "(default: %(default)s" in act.help, (name, act.option_strings, act.help)
    for cmd, kinds in (("run", CONTROLLERS), ("realtime", tuple(c for c in CONTROLLERS if c != "ff"))):
        text = " ".join(sub.choices[cmd].format_help().split())
        for k in kinds:   # each controller in words, from the catalog
            assert f"{k} {' '.join(CONTROLLER_HELP[k].split())}" in text, (cmd, k)
        assert "--set help" in text and "exit codes" in text
    run_help = " ".join(sub.choices["run"].format_help().split())
    assert "[the output's unit" in run_help and "(default: out)" in run_help
    rt_help = " ".join(sub.choices["realtime"].format_help().split())
    assert "[s]" in rt_help and "rate_scale" in rt_help and "(default: 1.0" in rt_help
    assert set(CONTROLLERS) == set(experiment.CONTROLLERS) and all(CONTROLLER_HELP[k] for k in CONTROLLERS)


def test_no_decision_id_is_the_only_explanation_in_the_help_or_list(capsys: pytest.CaptureFixture[str]) -> None:
    """The words come first; an id may follow in parentheses (issue 24, item 4)."""
    import re

    p = cli._parser()
    sub = next(a for a in p._actions if isinstance(a, cli.argparse._SubParsersAction))
    assert main(["list"]) == 0
    texts = [p.format_help(), *(sp.format_help() for sp in sub.choices.values()), capsys.readouterr().out]
    bare = re.compile(r"\((?:[ETACFRN]\d+(?:, )?)+\)")   # "(T8)", "(E14, E18)": an id alone in parentheses
    for t in texts:
        assert not bare.search(t), bare.search(t)


def test_list_names_every_shipped_scenario_system_and_controller(capsys: pytest.CaptureFixture[str]) -> None:
    """`list` reads the catalog; the scenarios and systems take their names and words from the same catalog."""
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert list(SCENARIOS) == list(SCENARIO_INDEX) and list(SYSTEMS) == list(SYSTEM_INDEX)
    for name, sc in SCENARIOS.items():
        assert (sc.figure, sc.description) == SCENARIO_INDEX[name]
        assert f"  {name:28s} {sc.figure:20s} {sc.description}" in out
    for name, system in SYSTEMS.items():
        assert system.description == SYSTEM_INDEX[name] and name in out
    for k in CONTROLLERS:
        assert f"  {k:16s} " in out


def test_set_help_lists_every_scenario_field_with_its_meaning_unit_and_value(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    meaning = field_help()
    fields = [f.name for f in dataclasses.fields(Scenario)]
    assert sorted(meaning) == sorted(fields)                  # the docstring documents every field
    for name, (kind, text) in meaning.items():
        assert kind and text.endswith((".", ")")) and "[" in text and "]" in text, (name, text)   # with a unit
    assert "[s]" in meaning["tf"][1] and "[output]" in meaning["tolerance"][1] and "[input]" in meaning["tube_force"][1]
    assert main(["run", "inertia_wheel", "--set", "help", "--set", "tf=0.1", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert not (tmp_path / "o").exists()                      # nothing ran
    assert "own controller: p3_dynamic" in out and "[rad]" in out and "  tf = 0.1 " in out
    for name in fields:
        assert f"\n  {name} = " in out, name
        assert " ".join(meaning[name][1].split()[:6]) in " ".join(out.split()), name


# ---------------------------------------------------------------------------------------------- defaults
def test_default_controller_is_one_function_that_run_realtime_campaign_and_the_api_ask(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Changing experiment.default_controller changes every entry point that needs a default."""
    from rti_tube.studies import realtime

    assert realtime.default_controller is experiment.default_controller
    assert experiment.default_controller(get_scenario("inertia_wheel")) == "p3_dynamic"
    assert inspect.signature(rt.run_scenario).parameters["controller"].default is None
    assert inspect.signature(rt.studies.run_realtime).parameters["controller"].default is None
    monkeypatch.setattr(experiment, "default_controller", lambda sc: "p2")
    sc = _short_two_mass()
    assert rt.run_scenario(sc).controller == "p2"                                       # the Python API
    res, sup = rt.studies.run_realtime(sc, ticks=3, warmup_ticks=0,
                                       settings=rt.FixedRateSettings(period=sc.h, rate_scale=1e-3))
    assert sup.ctrl is not None and sup.ctrl.tr.kind == "P2"                            # realtime
    spec = cp.CampaignSpec.from_dict({"name": "d", "scenarios": ["two_mass"], "mode": "grid"})
    assert [c.controller for c in spec.cases()] == ["p2"]                               # a campaign without controllers
    assert main(["run", "two_mass_paper", "--set", "tf=2", "--set", "n_intervals=8", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "two_mass_paper_p2.json").is_file()                              # the command
    assert "two_mass_paper / p2: " in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------- verdicts
def test_metrics_count_limit_violations_and_the_band_after_the_mpc(tmp_path: Path) -> None:
    """compute_metrics on one short run, with limits set after the fact to values the run crosses: the counts
    match a direct count on the recorded trajectory."""
    sc = _short_two_mass()
    st = experiment.build(sc)
    res = experiment.run_scenario(sc, "ff", setup=st)
    y, u = res.y[:, 0], res.log["u_peak"]
    lo, hi = float(np.min(y)) - 1.0, float(np.quantile(y, 0.7))
    umax = float(np.quantile(np.abs(u), 0.5))
    lim = dataclasses.replace(st, scenario=sc.with_(y_limits=(lo, hi), u_max=umax))
    m = experiment.compute_metrics(res, lim)
    assert m["output_limit_violations"] == int(np.sum(y > hi + 1e-9 * abs(hi))) > 0
    assert m["output_limit_worst"] == pytest.approx(float(np.max(y) - hi))
    assert m["input_limit_violations"] == int(np.sum(np.abs(u) > umax * (1 + 1e-9))) > 0
    assert m["verdict"] == "failed" and m["mpc_ticks"] == 0
    plain = experiment.compute_metrics(res, st)
    assert plain["output_limit_violations"] is None and plain["input_limit_violations"] is None
    assert plain["within_tolerance_after_mpc"] == (plain["max_abs_error"] <= sc.tolerance)
    line = experiment.verdict_line(m, res.units)
    assert line.startswith("two_mass_paper / ff: FAILED -- 0 MPC ticks; max |e| ") and " m against the tolerance 0.12 m" in line
    assert f"output limits [{lo:g}, {hi:g}] m: {m['output_limit_violations']} samples beyond" in line
    assert f"{m['input_limit_violations']} ticks beyond" in line and " N" in line


def test_verdict_line_says_ok_failed_or_diverged_with_units() -> None:
    base = dict(scenario="s", controller="c", verdict="ok", mpc_ticks=7, max_abs_error=0.2, tolerance=0.1,
                output_limits=None, input_limit=None, within_tolerance_after_mpc=True, max_abs_error_after_mpc=0.05,
                mpc_on_at_end=False, diverged_at_s=None)
    units = rt.Units(position="rad", input="N m")
    ok = experiment.verdict_line(base, units)
    assert ok == ("s / c: OK -- 7 MPC ticks; max |e| 0.2 rad against the tolerance 0.1 rad (2x); "
                  "within the tolerance after the MPC phase (max |e| 0.05 rad)")
    late = experiment.verdict_line({**base, "verdict": "failed", "within_tolerance_after_mpc": False,
                                    "mpc_on_at_end": True, "max_abs_error_after_mpc": None}, units)
    assert late.startswith("s / c: FAILED") and "still on at the end" in late
    div = experiment.verdict_line({**base, "verdict": "diverged", "diverged_at_s": 0.0875}, units)
    assert div.startswith("s / c: DIVERGED at t = 0.0875 s -- the plant left") and "within" not in div


def test_every_run_ends_with_a_verdict_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "two_mass", "--controller", "p2", "--set", "tf=3", "--set", "n_intervals=12",
                 "--tolerance", "0.01", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    m = json.loads((tmp_path / "two_mass_p2.json").read_text())
    assert err[-1] == "verdict: " + experiment.verdict_line(m, rt.studies.TWO_MASS.units)
    assert m["mpc_ticks"] > 0 and f"{m['mpc_ticks']} MPC ticks" in err[-1] and "against the tolerance 0.01 m" in err[-1]
    # the setup is reported before the loop's bar: design, feed-forward, controller
    phases = [ln for ln in err if ln.startswith("two_mass/p2 ") and " s: " in ln]
    assert [p.split(" s: ")[1].split()[0] for p in phases[:3]] == ["IDA-PBC", "feed-forward", "controller"]


def test_a_diverged_run_says_so_and_exits_3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The inertia wheel's printed tuning falls (it used to exit 0 with a silent stderr)."""
    rc = main(["run", "inertia_wheel_printed", "--controller", "p3", "--set", "tf=0.1", "--set", "n_intervals=80",
               "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    m = json.loads((tmp_path / "inertia_wheel_printed_p3.json").read_text())
    assert rc == cli.EXIT_DIVERGED == 3
    assert m["verdict"] == "diverged" and not m["finished"] and m["diverged_at_s"] is not None
    assert err[-1].startswith("verdict: inertia_wheel_printed / p3: DIVERGED at t = ")


def test_realtime_prints_units_a_verdict_and_why_deadlines_were_missed(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "getloadavg", lambda: (3.0, 2.0, 1.0))
    # 0.1 ms deadlines against a compute of milliseconds: misses on any machine (the numbers are not asserted)
    rc = main(["realtime", "two_mass_paper", "--controller", "p3", "--ticks", "6", "--rate-scale", "0.0004",
               "--mpc-always"])
    out, err = capsys.readouterr()
    assert rc == 0
    assert "m against the tolerance 0.12 m" in out
    lines = err.strip().splitlines()
    assert lines[-1].startswith("verdict: two_mass_paper / p3 realtime: FAILED -- ") and "deadlines missed" in lines[-1]
    text = " ".join(err.split())
    assert "machine load (os.getloadavg, 1/5/15 min): 3.00 / 2.00 / 1.00" in text and "--rate-scale" in text
    assert "a quieter machine" in text and "prepare p99" in text and "feedback p99" in text


def test_the_realtime_verdict_with_the_mpc_forced_on_judges_the_final_error() -> None:
    """With ``--mpc-always`` the MPC is on at the end by request; the verdict then reads the last sample's error
    (it said "FAILED -- the MPC is still on at the end" for a run that ended at 0.1x its tolerance)."""
    sc = SimpleNamespace(name="s", tolerance=0.01, system_def=SimpleNamespace(units=SimpleNamespace(position="m")))
    res = SimpleNamespace(summary=SimpleNamespace(misses=0, ticks=4), stop_reason=None)
    on = np.ones(4, dtype=bool)
    good, code = cli._realtime_verdict(sc, "c", res, on, np.array([0.05, 0.02, 0.008, 0.001]), mpc_always=True)
    assert code == 0 and good.startswith("s / c realtime: OK -- ") and "the error at the end 0.001 m is within" in good
    bad, _ = cli._realtime_verdict(sc, "c", res, on, np.array([0.001, 0.001, 0.001, 0.02]), mpc_always=True)
    assert bad.startswith("s / c realtime: FAILED -- ") and "the error at the end 0.02 m is outside" in bad
    # Algorithm 1's reading is unchanged: on at the end is not settled
    alg1, _ = cli._realtime_verdict(sc, "c", res, on, np.array([0.05, 0.02, 0.008, 0.001]))
    assert "FAILED" in alg1 and "still on at the end" in alg1
    missed = SimpleNamespace(summary=SimpleNamespace(misses=2, ticks=4), stop_reason=None)
    late, _ = cli._realtime_verdict(sc, "c", missed, on, np.array([0.05, 0.02, 0.008, 0.001]), mpc_always=True)
    assert late.startswith("s / c realtime: FAILED -- 2 of 4 deadlines missed")


def test_deadline_hints_name_the_split_the_load_and_a_rate_scale(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "getloadavg", lambda: (0.1, 0.1, 0.1))
    fast = SimpleNamespace(misses=3, ticks=100, wall_period=1e-3, period=1e-3, compute_p50=2e-4, compute_p99=5e-4,
                           compute_max=3e-3, prepare_p99=3e-4, feedback_p99=2e-4, overruns=1)
    hints = " ".join(cli._deadline_hints(fast, 1.0))
    assert "compute fits the deadline" in hints and "--rate-scale 2 " in hints
    slow = SimpleNamespace(**{**vars(fast), "compute_p99": 4e-3})
    hints = " ".join(cli._deadline_hints(slow, 1.0))
    assert "exceeds the deadline" in hints and "--rate-scale 6 " in hints     # 1.5 x p99 / period
    assert cli._deadline_hints(SimpleNamespace(**{**vars(fast), "misses": 0}), 1.0) == []


# ------------------------------------------------------------------------------------------------ stumbles
def test_the_docstrings_document_the_tube_fields_and_what_a_system_must_give() -> None:
    req = [f.name for f in dataclasses.fields(Scenario) if f.name not in ("name", "system")   # the System's own
           and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    sdoc = " ".join((System.__doc__ or "").split())
    assert "Three fields are required: ``name``, ``model`` and ``design``" in sdoc
    for name in req:
        assert f"``{name}``" in sdoc, name
    for name in ("tube_force", "tube_measurement", "tube_prediction", "tube_plant_params"):
        assert f"``{name}``" in sdoc and "p3_tube" in field_help()[name][1] + field_help()["tube_plant_params"][1]
    readme = (ROOT / "README.md").read_text()
    assert "--set help" in readme and "rt.System" in readme
    with pytest.raises(SettingsError, match="needs x0, tf"):
        System(name="bare", model=rt.studies.TWO_MASS.model, design=rt.studies.TWO_MASS.design).scenario()


def test_a_system_file_that_imports_its_sibling_module_loads(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    pkg = tmp_path / "my_project"
    pkg.mkdir()
    (pkg / "my_parts.py").write_text(textwrap.dedent("""
        import rti_tube as rt

        two = rt.studies.TWO_MASS
        SYSTEM = rt.System(name="sibling_system", model=two.model, design=two.design, scale=two.scale, units=two.units,
                           defaults=dict(x0=(0.5, 1.0, 0.8294, -0.0027), tf=3.0, n_intervals=12, tolerance=0.12,
                                         reference=rt.ReferenceSpec(kind="linear", times=(0.0, 3.0), values=(1.0, 1.2))))
    """))
    (pkg / "my_system.py").write_text("from my_parts import SYSTEM\n\n\ndef make():\n    return SYSTEM\n")
    monkeypatch.chdir(tmp_path)   # the file is named relative to another directory than its own
    assert main(["run", "--system", "my_project/my_system.py:SYSTEM", "--set", "help"]) == 0
    assert "Scenario fields of 'sibling_system'" in capsys.readouterr().out
    assert resolve_system(f"{pkg / 'my_system.py'}:make").name == "sibling_system"   # a factory without arguments


@pytest.mark.parametrize("ref,needle", [(f"{FLEX}:model", "names the function model(**params), which returned "
                                                           "a SymbolicModel, not an rti_tube System"),
                                        (f"{FLEX}:design", "names the function design(m, *, a1=None, a3=None, "
                                                            "k_p=2.0, k_v=0.05, eps=0.05), which needs arguments"),
                                        ("rti_tube:System", "is the class System"),
                                        ("rti_tube.studies.experiment:build", "names the function build(")])
def test_a_system_attr_that_is_a_function_or_a_class_is_a_one_line_error(
        ref: str, needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    err = _one_error_line(capsys, ["run", "--system", ref])
    assert needle in err and ("System" in err)


def test_a_factory_that_raises_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "broken_factory.py"
    f.write_text("def make():\n    raise RuntimeError('no such lab')\n")
    err = _one_error_line(capsys, ["run", "--system", f"{f}:make"])
    assert "calling the function make() raised RuntimeError: no such lab" in err


def test_a_sampled_tube_without_declared_bounds_holds_for_the_derived_integrator_error() -> None:
    """A scenario that declares no tube bounds gets the derived prediction bound (1.5x the transcription's
    largest one-step error along the feed-forward), never a tube of zero width."""
    flex = resolve_system(f"{FLEX}:FLEXIBLE_JOINT").scenario().with_(tf=0.6, n_intervals=30)
    experiment.check_controller(flex, "p3_tube")                              # accepted: the bound is derived
    st = experiment.build(flex)
    bounds, _ = experiment.tube_bounds(st)
    derived = np.asarray(experiment.derived_prediction_bound(st))
    assert np.all(np.asarray(bounds.prediction) == derived) and np.max(derived) > 0.0
    # the derivation: from the feed-forward's states, one period of the transcription's integrator against the exact
    from rti_tube.integrators.generalized_alpha import GeneralizedAlphaStepper
    ff, k = st.feedforward, 7
    g = GeneralizedAlphaStepper(st.model, 0.9).march_grid(ff.x[k], np.stack([ff.u[k], ff.u[k]]), flex.h,
                                                           float(ff.t[k]), hold="zoh", substeps=st.substeps)
    pl = rt.Plant(st.model, integrator="DOP853")
    pl.reset(ff.x[k], float(ff.t[k]))
    err = np.abs(np.concatenate([g.q[1], g.dq[1]]) - pl.step(ff.u[k], flex.h))
    assert np.all(err <= derived / experiment.PREDICTION_MARGIN + 1e-15)
    declared = flex.with_(tube_prediction=(1e-3,) * 4)
    assert experiment.tube_bounds(experiment.build(declared))[0].prediction == (1e-3,) * 4   # a declared one wins


def test_param_offsets_are_added_to_the_plants_value() -> None:
    """The two-mass plant has b = 9 (the model 7): param.b = 1 gives 10, as the campaign docs say."""
    model = rt.studies.TWO_MASS.build_model()
    st = SimpleNamespace(model=model, plant_model=model.with_params(b=9.0), delta=np.zeros(2),
                         system=rt.studies.TWO_MASS)
    case = Case(index=0, sample=0, scenario="two_mass", controller="ff", plant=(("param.b", 1.0),),
                disturbance_scale=None, x0_offset=(0.0,) * 4, noise_std=(0.0,) * 4, noise_seed=0, overrides=(),
                limits=())
    pm, _ = _plant(case, st)   # type: ignore[arg-type]
    assert pm.param("b") == 10.0 and model.param("b") == 7.0
    # the system's own delta_b is the paper's: the model's damper plus the offset
    pm, _ = _plant(dataclasses.replace(case, plant=(("delta_b", 2.0),)), st)   # type: ignore[arg-type]
    assert pm.param("b") == 9.0
    assert "scenario's plant value plus this offset" in " ".join((cp.__doc__ or "").split())


def test_metric_labels_name_the_unactuated_coordinate_from_the_input_matrix() -> None:
    """Two-mass: the force acts on x1, so x2 is the unactuated one (the old label took x1 for both examples)."""
    assert experiment.unactuated_coordinates(rt.studies.TWO_MASS.build_model()) == [1]
    assert experiment.unactuated_coordinates(rt.studies.INERTIA_WHEEL.build_model()) == [0]
    flex = resolve_system(f"{FLEX}:FLEXIBLE_JOINT")
    assert experiment.unactuated_coordinates(flex.build_model()) == [0]
    sc = _short_two_mass()
    res = experiment.run_scenario(sc, "ff")
    m = res.metrics
    assert m["unactuated_coordinates"] == ["x2"]
    assert m["unactuated_range"] == m["coordinate_ranges"]["x2"] == [float(np.min(res.x[:, 1])), float(np.max(res.x[:, 1]))]


def _cases(scenarios: tuple[str, ...], controllers: tuple[str, ...], samples: int) -> list[Case]:
    return [Case(index=i, sample=s, scenario=sc, controller=c, plant=(), disturbance_scale=None, x0_offset=(),
                 noise_std=(), noise_seed=s, overrides=(), limits=())
            for i, (s, sc, c) in enumerate((s, sc, c) for s in range(samples) for sc in scenarios for c in controllers)]


@pytest.mark.parametrize("n_s,n_c", [(1, 6), (2, 3), (3, 2), (2, 5)])
def test_spread_covers_every_controller_then_every_scenario(n_s: int, n_c: int) -> None:
    scen = tuple(f"s{i}" for i in range(n_s))
    ctrl = tuple(f"c{i}" for i in range(n_c))
    cases = _cases(scen, ctrl, 4)
    for k in range(1, len(cases) + 1):
        got = cp.spread(cases, k)
        assert len(got) == k and len({c.id for c in got}) == k
        assert len({c.controller for c in got}) == min(k, n_c)             # every controller, as far as k allows
        if k >= max(n_c, n_s):
            assert {c.scenario for c in got} == set(scen)                   # and every scenario
    assert sorted(c.index for c in cp.spread(cases, len(cases) + 5)) == [c.index for c in cases]
    assert cp.spread(cases, 0) == []
    assert [c.sample for c in cp.spread(cases, n_s * n_c)] == [0] * (n_s * n_c)   # the first round: one sample


def test_campaign_limit_reaches_every_controller_of_the_spec(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`campaign --limit 4` on the inertia-wheel tube spec (then 6 controllers) ran its first four cases, which never
    reached p3_tube, the scenario's own controller; `--limit` now spreads over the controllers and scenarios."""
    ran: list[Case] = []

    def fake(case: Case) -> dict[str, object]:
        ran.append(case)
        return {"case_id": case.id, "case_index": case.index, "sample": case.sample, "scenario": case.scenario,
                "controller": case.controller, "finished": True}

    monkeypatch.setattr(cp, "run_case", fake)
    # the shipped spec with the static tube's and the literal P3's columns back (it runs ff, p2 and p3_dynamic)
    text = (ROOT / "examples" / "campaigns" / "inertia_wheel_tube.toml").read_text()
    text = re.sub(r"(?m)^controllers = .*$", 'controllers = ["ff", "p2", "p3", "p3_tube", "p3_dynamic"]', text)
    (tmp_path / "spec.toml").write_text(text)
    spec = cp.load_spec(tmp_path / "spec.toml")
    nc = len(spec.controllers)
    assert nc >= 4 and "p3_dynamic" in spec.controllers
    rep = cp.run_campaign(spec, tmp_path / "t.csv", workers=0, limit=4)
    assert rep.n_computed == 4 and len({c.controller for c in ran}) == 4 and "p3_dynamic" in {c.controller for c in ran}
    assert {c.sample for c in ran} == {0}                            # the controllers compared on the same sample
    cp.run_campaign(spec, tmp_path / "t.csv", workers=0, limit=nc)   # the next round: every controller once
    assert len({c.id for c in ran}) == 4 + nc and {c.controller for c in ran[4:]} == set(spec.controllers)
    two = cp.CampaignSpec.from_dict({"name": "two", "scenarios": ["inertia_wheel", "inertia_wheel_q1_02"],
                                     "controllers": ["ff", "p2", "p3"], "n_samples": 2})
    ran.clear()
    cp.run_campaign(two, tmp_path / "two.csv", workers=0, limit=3)
    assert {c.controller for c in ran} == {"ff", "p2", "p3"} and {c.scenario for c in ran} == set(two.scenarios)


def test_campaign_limit_below_the_number_of_controllers_says_so(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(cp, "run_case", lambda c: {"case_id": c.id, "scenario": c.scenario, "controller": c.controller})
    spec = ROOT / "examples" / "campaigns" / "inertia_wheel_tube.toml"
    nc = len(cp.load_spec(spec).controllers)
    assert main(["campaign", str(spec), "--workers", "0", "--limit", "2", "--out", str(tmp_path / "t.csv")]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert f"--limit 2 is fewer cases than the spec's {nc} controllers" in err and f"--limit {nc} covers every one" in err


@pytest.mark.parametrize("package", ["rti_tube", "rti_tube.studies"])
def test_the_lazy_namespaces_agree_with_their_type_checking_imports(package: str) -> None:
    """`import rti_tube` loads nothing heavy: each public name loads its module on first use (PEP 562). The
    table that says where a name lives and the imports type checkers read must name the same objects."""
    import ast
    import importlib

    mod = importlib.import_module(package)
    path = Path(mod.__file__ or "")
    tree = ast.parse(path.read_text())
    block = next(n for n in tree.body if isinstance(n, ast.If) and getattr(n.test, "id", "") == "TYPE_CHECKING")
    typed: dict[str, str] = {}
    for node in block.body:
        assert isinstance(node, ast.ImportFrom) and node.level == 1
        for a in node.names:
            assert a.asname == a.name
            typed[a.name] = node.module or ""
    exports = {k: (v or k if package == "rti_tube" else v) for k, v in mod._EXPORTS.items()}
    typed = {k: (v or k) for k, v in typed.items()}
    assert typed == exports
    assert set(mod.__all__) <= set(exports) and set(mod.__all__) <= set(dir(mod))
    with pytest.raises(AttributeError):
        getattr(mod, "no_such_name")


def test_a_realtime_run_whose_plant_state_turns_non_finite_says_diverged_and_exits_3(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """A plant integration that returns NaN (seen on the inertia wheel at N = 120 after missed deadlines) ends with
    the DIVERGED verdict and exit 3; its NaN states used to reach the output map and exit 2 with "`q` must be
    finite"."""
    from rti_tube.studies import realtime

    real_step = realtime._ScenarioPlant.step
    calls = {"n": 0}

    def step(self: realtime._ScenarioPlant, u: np.ndarray, h: float) -> np.ndarray:
        calls["n"] += 1
        x = real_step(self, u, h)
        return np.full_like(x, np.nan) if calls["n"] > 30 else x

    monkeypatch.setattr(realtime._ScenarioPlant, "step", step)
    rc = main(["realtime", "inertia_wheel", "--rate-scale", "50", "--ticks", "60"])
    err = capsys.readouterr().err.strip().splitlines()
    assert calls["n"] > 30
    assert rc == cli.EXIT_DIVERGED
    assert err[-1].startswith("verdict: inertia_wheel / p3_dynamic realtime: DIVERGED"), err[-3:]
