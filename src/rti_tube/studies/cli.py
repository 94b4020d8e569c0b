"""The ``rti-tube`` command line: list, run and reproduce the paper's scenarios.

* ``rti-tube list`` -- the scenarios of Sect. 5, the shipped systems and the controllers;
* ``rti-tube run SCENARIO [--controller C] [--out DIR] [--tolerance TOL] [--set KEY=VALUE ...]
  [--scenario-file FILE.json]`` -- one closed loop: metrics (JSON), the paper-style figure and a
  verdict line; ``--set help`` lists every scenario field;
* ``rti-tube realtime SCENARIO [...]`` -- the same loop in the fixed-rate wall-clock runner:
  deadline misses, timings and a verdict;
* ``rti-tube reproduce [--out DIR] [--jobs N] [--only NAME ...] [--docs FILE.md]`` -- every scenario and
  comparison of Sect. 5, all figures and a summary table (markdown and JSON);
* ``rti-tube campaign SPEC [--workers N | --scheduler ADDR] [--out FILE] [--limit K]`` -- a robustness
  campaign on Dask (:mod:`rti_tube.studies.campaign`): one resumable table and a markdown summary;
* ``rti-tube faults [--runs N] [--seed S] [--example E ...] [--mode M ...] [--case C ...] [--out FILE.md]``
  -- the fault-injection table of ``docs/robustness.md`` (:mod:`rti_tube.studies.faults`).

Bad input (an unknown scenario, a reference that does not cover the horizon, a tolerance <= 0, a
malformed override, an option argparse refuses, an output path that cannot be written) ends with
a one-line error on stderr and exit code 2; every output path is checked before a run starts. An
unexpected internal error is one line too, with exit code 1 (``RTI_TUBE_DEBUG=1`` shows the traceback).
A closed loop that diverges ends with its verdict line (``DIVERGED``) and exit code 3.

Building the parser and ``list`` import only the standard library, numpy and
:mod:`rti_tube.studies.catalog`: ``--help`` and ``list`` answer without loading SymPy or numba.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import tempfile
import textwrap
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RtiTubeError, SettingsError

__all__ = ["main"]


#: Exit code of a closed loop that diverged (its verdict line says DIVERGED).
EXIT_DIVERGED = 3

_EXIT_CODES = ("exit codes: 0 the command finished (a run's verdict line says OK or FAILED); 1 an internal error "
               "(RTI_TUBE_DEBUG=1 shows the traceback); 2 bad input (one line on stderr, before any run starts); "
               f"{EXIT_DIVERGED} a closed loop diverged (its verdict line says DIVERGED).")


class _Progress:
    """Progress on stderr (no dependency): one line per setup phase, then a bar over the loop's ticks.

    The bar is one line rewritten in place on a terminal; on a stream that is not a terminal it
    prints one line per step (``every_line``), one per ``1 / sparse`` of the run, or only the last.
    Elapsed times count from the start of the command's work, setup included.
    """

    def __init__(self, label: str, enabled: bool = True, *, every_line: bool | None = None, sparse: int = 0) -> None:
        self.label = label
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.every_line = (not self.tty) if every_line is None else every_line
        #: not a terminal: one line per ``1 / sparse`` of the run (0: only the last line)
        self.sparse = int(sparse)
        self._next = 1
        self.t0 = _T0

    def phase(self, what: str) -> None:
        """A phase begins (setup, or the work after the loop): one line with the time elapsed so far."""
        if self.enabled:
            sys.stderr.write(f"{self.label} {time.perf_counter() - self.t0:6.1f} s: {what}\n")
            sys.stderr.flush()

    def __call__(self, k: int, K: int, what: str = "") -> None:
        if not self.enabled:
            return
        w = 30
        f = int(w * k / max(K, 1))
        el = time.perf_counter() - self.t0
        line = f"{self.label} [{'#' * f}{'.' * (w - f)}] {k}/{K} {el:5.0f} s {what}"
        if self.tty and not self.every_line:
            sys.stderr.write("\r" + line[:150].ljust(150))
            if k >= K:
                sys.stderr.write("\n")
        elif self.every_line or k >= K:
            sys.stderr.write(line + "\n")
        elif self.sparse and k * self.sparse >= self._next * K:
            self._next = k * self.sparse // max(K, 1) + 1
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


#: When the command started (``main``): progress times count from here, the library's loading included.
_T0 = time.perf_counter()


def _loading() -> None:
    """On a terminal, say that the library's numerical part is loading (SymPy, numba, OSQP), the first time only.

    Elsewhere (a pipe, a log) nothing is printed: the first phase line's time includes the loading,
    and a bad input's error stays the only line.
    """
    if sys.stderr.isatty() and "rti_tube.studies.experiment" not in sys.modules:
        print("rti-tube: loading the library (SymPy, numba, OSQP) ...", file=sys.stderr, flush=True)


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (its own prints the usage first)."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        self.exit(2, f"rti-tube: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def _probe_dir(q: Path) -> str | None:
    """Why a file cannot be created in the existing directory ``q`` (None: it can). Tried, not inferred from
    the permission bits: ``os.access`` says yes to root on a read-only or virtual file system (/proc)."""
    try:
        with tempfile.TemporaryFile(dir=q):
            return None
    except OSError as exc:
        return exc.strerror or type(exc).__name__


def _writable_dir(path: str, what: str) -> Path:
    """``path`` as a directory that exists or can be created, and is writable (checked now, before any run)."""
    p = Path(path)
    for q in (p, *p.parents):
        if q.exists():
            if not q.is_dir():
                raise SettingsError(f"{what} {str(p)!r}: {str(q)!r} is a file, not a directory.")
            why = None if os.access(q, os.W_OK | os.X_OK) else "permission denied"
            why = why or _probe_dir(q)
            if why:
                raise SettingsError(f"{what} {str(p)!r}: {str(q)!r} is not writable ({why}).")
            break
    return p


def _writable_file(path: str, what: str, suffixes: tuple[str, ...] = ()) -> Path:
    """``path`` as a file that can be written: not a directory, in a writable (or creatable) directory."""
    p = Path(path)
    if suffixes and p.suffix not in suffixes:
        raise SettingsError(f"{what} {str(p)!r} must end in {' or '.join(suffixes)}.")
    if p.is_dir():
        raise SettingsError(f"{what} {str(p)!r} is a directory.")
    if p.exists():
        try:
            with open(p, "ab"):     # opened for appending and closed: nothing is changed
                pass
        except OSError as exc:
            raise SettingsError(f"{what} {str(p)!r} is not writable ({exc.strerror or type(exc).__name__}).") from None
    _writable_dir(str(p.parent), f"the directory of {what}")
    return p


def _parse_value(text: str) -> Any:
    try:
        v = json.loads(text)
    except json.JSONDecodeError:
        return text
    return tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v


def _base_scenario(args: argparse.Namespace) -> Any:
    """The scenario named on the command line: SCENARIO, or the default scenario of ``--system``."""
    from .scenarios import get_scenario
    from .system import resolve_system

    system = getattr(args, "system", None)
    if args.scenario is not None and system is not None:
        raise SettingsError("give a SCENARIO or --system, not both (a system's scenario is changed with --set).")
    if args.scenario is None and system is None:
        raise SettingsError("give a SCENARIO (see `rti-tube list`) or --system package.module:attr.")
    if system is not None:
        return resolve_system(system).scenario()
    return get_scenario(args.scenario)


def _scenario_from_args(args: argparse.Namespace) -> Any:
    from .scenarios import ReferenceSpec, Scenario

    sc = _base_scenario(args)
    changes: dict[str, Any] = {}
    if args.scenario_file:
        try:
            data = json.loads(Path(args.scenario_file).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise SettingsError(f"cannot read scenario file {args.scenario_file!r}: {exc}") from None
        if not isinstance(data, dict):
            raise SettingsError(f"scenario file {args.scenario_file!r} must hold a JSON object of overrides.")
        changes.update(data)
    for item in args.set or ():
        if item.strip() == "help":
            continue
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise SettingsError(f"--set expects KEY=VALUE, got {item!r} (--set help lists the keys).")
        changes[key.strip()] = _parse_value(val.strip())
    if args.tolerance is not None:
        changes["tolerance"] = args.tolerance
    fields = {f.name for f in dataclasses.fields(Scenario)}
    for key in changes:
        if key not in fields:
            raise SettingsError(f"unknown scenario field {key!r}; known: {', '.join(sorted(fields))} "
                                "(--set help says what each is).")
    if isinstance(changes.get("reference"), dict):
        ref = changes["reference"]
        try:
            changes["reference"] = ReferenceSpec(kind=ref["kind"], times=tuple(ref["times"]), values=tuple(ref["values"]))
        except (KeyError, TypeError) as exc:
            raise SettingsError(f"`reference` needs kind, times and values: {exc}") from None
    for key in ("x0", "plant_params", "disturbance"):
        if isinstance(changes.get(key), list):
            changes[key] = tuple(tuple(x) if isinstance(x, list) else x for x in changes[key])
    try:
        return sc.with_(**changes) if changes else sc
    except TypeError as exc:
        raise SettingsError(str(exc)) from None


def _wants_field_help(args: argparse.Namespace) -> bool:
    return any(item.strip() == "help" for item in (args.set or ()))


def _short(v: Any, width: int = 70) -> str:
    """A field's value as ``--set`` takes it (JSON; a reference as its object), shortened to ``width``."""
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        v = dataclasses.asdict(v)
    try:
        text = json.dumps(v)
    except (TypeError, ValueError):
        text = str(v)
    return text if len(text) <= width else text[: width - 3] + "..."


def _print_field_help(args: argparse.Namespace) -> int:
    """``--set help``: every Scenario field, its value in this scenario and its meaning (from the docstring)."""
    from .experiment import default_controller
    from .scenarios import Scenario, field_help

    sc = _scenario_from_args(args)
    units = sc.system_def.units
    meaning = field_help()
    print(f"Scenario fields of {sc.name!r} (system {sc.system_name}; output {units.output} [{units.position}], "
          f"position [{units.position}], velocity [{units.velocity}], input [{units.input}]).")
    print(f"Change one with --set KEY=VALUE (a JSON value, e.g. --set tf=40 --set 'x0=[0, 0.01, 0, 0]'). "
          f"This scenario's own controller: {default_controller(sc)}.")
    for f in dataclasses.fields(Scenario):
        kind, text = meaning.get(f.name, ("", "(not documented)"))
        value = getattr(sc, f.name)
        if f.name == "system":
            value = sc.system_name
        print(f"  {f.name} = {_short(value)}    ({kind})")
        print(textwrap.fill(text, width=100, initial_indent="      ", subsequent_indent="      "))
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    from .catalog import CONTROLLER_HELP, SCENARIO_INDEX, SYSTEM_INDEX

    print("scenarios (rti-tube run NAME):")
    for name, (figure, description) in SCENARIO_INDEX.items():
        print(f"  {name:28s} {figure:20s} {description}")
    print("systems (rti-tube run --system NAME; your own: --system package.module:attr or path/to/file.py:attr):")
    for name, description in SYSTEM_INDEX.items():
        print(f"  {name:28s} {description}")
    print("controllers (--controller KIND; default: the scenario's own):")
    for name, text in CONTROLLER_HELP.items():
        print(textwrap.fill(text, width=110, initial_indent=f"  {name:16s} ", subsequent_indent=" " * 19))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    _loading()
    if _wants_field_help(args):
        return _print_field_help(args)
    from .experiment import build, check_controller, default_controller, run_scenario, verdict_line

    sc = _scenario_from_args(args)
    own = args.controller or default_controller(sc)
    check_controller(sc, own)
    # without --controller: the scenario's own controller beside the feed-forward alone and P2 on the same plant
    kinds = [own] if args.controller else [c for c in ("ff", "p2", own) if c != own] + [own]
    out = _writable_dir(args.out, "--out")
    stem = f"{sc.name}_{own}"
    files = [out / f"{stem}.json", out / f"{stem}.png"] + ([out / f"{sc.name}.json", out / f"{sc.name}.png"]
                                                            if len(kinds) > 1 else [])
    for f in files:
        _writable_file(str(f), "the output")
    out.mkdir(parents=True, exist_ok=True)
    prog = _Progress(f"{sc.name}/{own}", every_line=False)
    setup = build(sc, phase=prog.phase)
    results = {}
    for kind in kinds:
        prog.label = f"{sc.name}/{kind}"
        results[kind] = run_scenario(sc, kind, setup=setup, progress=prog, phase=prog.phase)
    res = results[own]
    (out / f"{stem}.json").write_text(json.dumps(res.metrics, indent=2))
    prog.phase("drawing the figures")
    from .plots import plot_method, plot_run

    figs = [plot_run(res, out / f"{stem}.png", title=f"{sc.name} ({sc.figure}): {own}")]
    if len(kinds) > 1:
        summary = {"scenario": sc.name, "controller": own,
                   "controllers": {k: r.metrics for k, r in results.items()}}
        (out / f"{sc.name}.json").write_text(json.dumps(summary, indent=2))
        figs.insert(0, plot_method([results[k] for k in kinds], out / f"{sc.name}.png",
                                   title=f"{sc.name}: the feed-forward alone, P2 and {own} on the same plant"))
        print(json.dumps(summary, indent=2))
    else:
        print(json.dumps(res.metrics, indent=2))
    m = res.metrics
    if own != "ff" and m.get("mpc_ticks") == 0 and m.get("finished"):
        print(f"note: the output error stayed within the tolerance {m['tolerance']:g} (max {m['max_abs_error']:.4g}) "
              "and no limit was at risk, so Algorithm 1 never switched the MPC on and the feed-forward ran alone; "
              "a smaller --tolerance (or output limits, --set y_limits=[lo,hi]) brings the MPC in.", file=sys.stderr)
    written = [str(f) for f in files if f.suffix == ".json"] + [str(f) for f in figs]
    print("wrote " + ", ".join(written))
    diverged = False
    for kind in kinds:
        mk = results[kind].metrics
        diverged |= mk["verdict"] == "diverged"
        print("verdict: " + verdict_line(mk, results[kind].units), file=sys.stderr)
    return EXIT_DIVERGED if diverged else 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from .reproduce import reproduce

    if args.jobs is not None and args.jobs < 1:
        raise SettingsError(f"--jobs must be >= 1, got {args.jobs}.")
    jobs = args.jobs if args.jobs is not None else max(1, min(2, os.cpu_count() or 1))
    if args.docs is not None:
        if Path(args.docs).is_dir():
            raise SettingsError(f"--docs {args.docs!r} is a directory.")
        if not Path(args.docs).is_file():
            raise SettingsError(f"--docs: no such file {args.docs!r}.")
        _writable_file(args.docs, "--docs")
    _writable_dir(args.out, "--out")
    for sub in ("summary.md", "summary.json", "runs", "figures"):
        if (Path(args.out) / sub).exists() and ((Path(args.out) / sub).is_dir() != (sub in ("runs", "figures"))):
            raise SettingsError(f"--out {args.out!r}: {sub!r} exists with the wrong type (file vs directory).")
    t0 = time.perf_counter()
    rep = reproduce(args.out, jobs=jobs, only=args.only, progress=_Progress("reproduce"), docs=args.docs)
    out = Path(args.out)
    n_fail = sum(1 for r in rep.summary["runs"] if not r["finished"])
    print(f"{len(rep.specs)} runs ({n_fail} diverged, as recorded), {len(rep.figures)} figures in "
          f"{time.perf_counter() - t0:.0f} s; wrote {out / 'summary.md'}, {out / 'summary.json'}, {out / 'runs'}/*.json, "
          f"{out / 'figures'}/*.png" + (f"; updated {args.docs}" if args.docs else ""))
    return 0


def _cmd_realtime(args: argparse.Namespace) -> int:
    _loading()
    if _wants_field_help(args):
        return _print_field_help(args)
    from ..sim.runner import FixedRateSettings
    from .experiment import default_controller
    from .realtime import realtime_settings, run_realtime

    sc = _scenario_from_args(args)
    if args.hist:
        _writable_file(args.hist, "--hist", (".png", ".pdf", ".svg"))
    controller = args.controller or default_controller(sc)
    rti = None if args.rti_defaults else realtime_settings(sc)
    shadow = not args.mpc_always and not args.no_shadow
    st = FixedRateSettings(period=sc.h, rate_scale=args.rate_scale, miss_policy=args.policy, spin=args.spin,
                           prepare_ahead=not args.rti_defaults, overrun=args.overrun)
    prog = _Progress(f"{sc.name}/{controller} realtime", every_line=False, sparse=10)
    res, sup = run_realtime(sc, controller, settings=st, ticks=args.ticks, mpc_always=args.mpc_always,
                            k_m=args.k_m, k_a=args.k_a, rti_settings=rti, prime=not args.no_prime, shadow=shadow,
                            progress=prog, phase=prog.phase)
    mode = "MPC every tick" if args.mpc_always else ("Algorithm 1, shadow ticks" if shadow else "Algorithm 1")
    what = "the library defaults" if args.rti_defaults else f"RTISettings.realtime({sc.h:g})"
    print(f"{sc.name} / {controller} ({mode}; {what}; horizon {sc.horizon}"
          f"{f' N = {sc.N_receding}' if sc.horizon == 'receding' else ''})")
    print(res.summary)
    if args.policy != "hold":
        used = ("the ancillary law" if sup.ancillary_radius < 1.0 else "the shifted plan") if args.policy == "ancillary" \
            else sup.fallback_kind.replace("_", " ")
        print(f"  miss fallback: {used} (the IDA-PBC law alone has ZOH spectral radius "
              f"{sup.ancillary_radius:.4g} at h = {sc.h:g} s)")
    lg = sup.log
    on = lg.used_mpc[: lg.n]
    comp = res.log.compute[: res.log.n]
    # the MPC's switch-ons: tick 0 when it starts on, and every tick where Algorithm 1 turns it on
    sw = [k for k in range(min(on.shape[0], comp.shape[0])) if on[k] and (k == 0 or not on[k - 1])]
    ran = [float(comp[k]) for k in sw if np.isfinite(comp[k])]   # a skipped tick (overrun="skip") has no compute
    if ran:
        worst = max(ran)
        print(f"  activations      {len(sw)} MPC switch-ons (tick 0 included), compute of the slowest "
              f"{1e3 * worst:.3f} ms (period {1e3 * sc.h:.4g} ms)")
    ctrl = sup.ctrl
    pred = getattr(ctrl, "predictor", None)
    if ctrl is not None and pred is not None:
        print(f"  predictor        {ctrl.predictor_ticks} feedbacks without a QP solve (the tangential predictor: "
              f"the prepared solution corrected by its gain to the measured state), "
              f"{ctrl.predictor_stale} with a held gain; {pred.computations} gain computations "
              f"(the last {1e3 * pred.t_compute:.3g} ms, {pred.method or '-'}; a usual one {1e3 * pred.t_expected:.3g} ms)")
    units = sc.system_def.units
    pu = units.position
    # a diverged run's later states are not finite: their error is NaN (the verdict says DIVERGED), not an error
    ny = sup.ff.y_ref.shape[1]
    y = np.array([sup.model.output(x[: sup.model.n]) if np.isfinite(x).all() else np.full(ny, np.nan) for x in res.x])
    e = sup.ff.y_ref[: res.x.shape[0]] - y.reshape(len(res.x), ny)
    fin = np.all(np.isfinite(e), axis=1)
    ef = np.abs(e[fin])
    if ef.size:
        print(f"  tracking         max |y_d - y| {float(np.max(ef)):.6g} {pu} against the tolerance "
              f"{sc.tolerance:g} {pu} ({float(np.max(ef)) / sc.tolerance:.2g}x)")
    if args.hist:
        from .plots import plot_tick_histogram

        fig = plot_tick_histogram(res, args.hist, title=f"{sc.name} / {controller}: fixed-rate loop, "
                                  f"rate_scale {args.rate_scale:g}, policy {args.policy}")
        print(f"wrote {fig}")
    for line in _deadline_hints(res.summary, args.rate_scale):
        print(line, file=sys.stderr)
    verdict, code = _realtime_verdict(sc, controller, res, on, np.abs(e).max(axis=1) if e.size else np.zeros(0),
                                      mpc_always=bool(args.mpc_always))
    print("verdict: " + verdict, file=sys.stderr)
    return code


def _realtime_verdict(sc: Any, controller: str, res: Any, on: Any, err: Any, *,
                      mpc_always: bool = False) -> tuple[str, int]:
    """The realtime run's verdict line and exit code: deadlines, tracking against the tolerance, divergence.

    ``err[k]`` is ``|y_d - y|`` at the state measured at tick ``k`` (NaN where not finite); ``on`` the
    MPC's on/off per tick. As ``run``'s verdict, the error must end inside the tolerance after the
    MPC's last tick, with the MPC off at the end. With ``mpc_always`` (``--mpc-always``: the MPC on at
    every tick by request, so it is on at the end by construction) the error at the last sample must be
    inside the tolerance.
    """
    pu = sc.system_def.units.position
    summ = res.summary
    parts = [f"{summ.misses} of {summ.ticks} deadlines missed", f"{int(np.sum(on))} MPC ticks"]
    fin = np.isfinite(err)
    if fin.any():
        parts.append(f"max |e| {float(np.max(err[fin])):.4g} {pu} against the tolerance {sc.tolerance:g} {pu}")
    diverged = res.stop_reason is not None or not fin.all()
    if diverged:
        head = "DIVERGED" + (f" ({res.stop_reason})" if res.stop_reason else "")
        return f"{sc.name} / {controller} realtime: {head} -- " + "; ".join(parts), EXIT_DIVERGED
    if mpc_always:
        settled = bool(err.size and float(err[-1]) <= sc.tolerance)
        end = f"{float(err[-1]):.4g} {pu}" if err.size else "(no sample)"
        parts.append(f"the MPC on at every tick (--mpc-always); the error at the end {end} is "
                     + ("within" if settled else "outside") + " the tolerance")
    else:
        idx = np.flatnonzero(on)
        after = err[idx[-1] + 1:] if idx.size else err
        on_at_end = bool(on.size and on[-1])
        settled = bool(not on_at_end and after.size and float(np.max(after)) <= sc.tolerance)
        if settled:
            parts.append("within the tolerance " + ("over the whole run" if not idx.size else "after the MPC phase"))
        elif on_at_end:
            parts.append("the MPC is still on at the end: the error did not return inside the tolerance")
        else:
            parts.append("outside the tolerance after the MPC phase")
    ok = settled and summ.misses == 0
    return f"{sc.name} / {controller} realtime: {'OK' if ok else 'FAILED'} -- " + "; ".join(parts), 0


def _deadline_hints(summ: Any, rate_scale: float) -> list[str]:
    """Why deadlines may have been missed and what to try: the measured split against the deadline, the
    machine's load (``os.getloadavg``) against its CPUs."""
    if not summ.misses:
        return []
    ms = 1e3
    deadline = summ.wall_period
    lines = [f"deadlines: {summ.misses} of {summ.ticks} ticks missed their {ms * deadline:.4g} ms deadline "
             f"(period {ms * summ.period:.4g} ms x rate_scale {rate_scale:g}); the controller's own compute: "
             f"p50 {ms * summ.compute_p50:.3g} ms, p99 {ms * summ.compute_p99:.3g} ms, max {ms * summ.compute_max:.3g} ms "
             f"(prepare p99 {ms * summ.prepare_p99:.3g} ms, feedback p99 {ms * summ.feedback_p99:.3g} ms); "
             f"{summ.overruns} ticks computed longer than the deadline."]
    cpus = os.cpu_count() or 1
    try:
        load: tuple[float, float, float] | None = os.getloadavg()
    except OSError:   # not available on this platform
        load = None
    if load is not None:
        lines.append(f"machine load (os.getloadavg, 1/5/15 min): {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} on "
                     f"{cpus} CPUs" + (": other processes compete for the cores, so a tick can wait for a core "
                                       "rather than for its own computation." if load[0] >= 0.75 * cpus else "."))
    slow = summ.compute_p99 > deadline
    # at least twice the current scale, and enough for 1.5x the measured p99 compute; one digit, rounded up
    p99 = summ.compute_p99 if math.isfinite(summ.compute_p99) else 0.0
    want = max(2.0 * rate_scale, 1.5 * p99 / summ.period if summ.period > 0 else 0.0)
    digit = 10.0 ** math.floor(math.log10(want))
    suggest = float(f"{digit * math.ceil(want / digit - 1e-9):.3g}")
    if slow:
        why = ("the compute itself exceeds the deadline at the 99th percentile: the controller is too slow for "
               "this period on this machine (or was slowed by the load above).")
    else:
        why = ("the compute fits the deadline at the 99th percentile, so the misses come from late starts or "
               "rare long ticks: typically other processes on the machine (the load above), a garbage "
               "collection or a first-time compilation.")
    lines.append(f"why it may be: {why} To try: a quieter machine (close other jobs), or --rate-scale {suggest:g} "
                 f"(each deadline {suggest:g}x the period in wall-clock time; the controller is unchanged).")
    return lines


def _cmd_campaign(args: argparse.Namespace) -> int:
    from .campaign import load_spec, run_campaign

    spec = load_spec(args.spec)
    out = args.out or str(Path("out") / "campaign" / f"{spec.name}.csv")
    _writable_file(out, "--out", (".csv", ".parquet"))
    for name in ("workers", "limit"):
        v = getattr(args, name)
        if v is not None and v < 0:
            raise SettingsError(f"--{name} must be >= 0, got {v}.")
    workers = 0 if args.scheduler else (args.workers if args.workers is not None else max(1, min(2, os.cpu_count() or 1)))
    where = args.scheduler or (f"a local Dask cluster of {workers} worker processes" if workers else "this process")
    print(f"campaign {spec.name}: {spec.n_cases} cases -> {out} on {where}", file=sys.stderr)
    kinds = sorted({c for s in spec.scenarios for c in spec.controllers_of(s)})
    if args.limit is not None and 0 < args.limit < len(kinds):
        print(f"note: --limit {args.limit} is fewer cases than the spec's {len(kinds)} controllers: each case takes "
              f"another controller (the scenario's own first); --limit {len(kinds)} covers every one", file=sys.stderr)
    try:
        with warnings.catch_warnings():   # a merged duplicate row is reported below, in one line
            warnings.simplefilter("ignore", RuntimeWarning)
            rep = run_campaign(spec, out, workers=workers, scheduler=args.scheduler, limit=args.limit,
                               progress=_Progress(f"campaign {spec.name}"))
    except KeyboardInterrupt:
        print(f"\ninterrupted: the rows written so far are in {out}; run the same command to resume", file=sys.stderr)
        return 130
    print(rep.summary)
    if rep.truncated_bytes:
        print(f"repaired {rep.table}: cut a truncated last line of {rep.truncated_bytes} bytes (an interrupted write); "
              "its case is run again", file=sys.stderr)
    for cid, msg in rep.lost[:5]:
        print(f"lost (rerun to retry): {cid}: {msg}", file=sys.stderr)
    if getattr(rep, "duplicates", 0):
        print(f"warning: {rep.table} holds {rep.duplicates} duplicated row(s) (a case id written twice); each case "
              "was counted once", file=sys.stderr)
    print(f"{rep.n_computed} runs in {rep.wall_s:.1f} s ({rep.throughput:.2f} runs/s), {rep.n_skipped} already done, "
          f"{rep.n_remaining} missing; wrote {rep.table} and {rep.summary_path}")
    return 0


def _cmd_faults(args: argparse.Namespace) -> int:
    from . import faults

    if args.runs < 1:
        raise SettingsError(f"--runs must be >= 1, got {args.runs}.")
    for opt, known in (("example", faults.EXAMPLES), ("mode", faults.MODES), ("case", faults.CASES)):
        for v in getattr(args, opt) or ():
            _faults_choice(v, known, f"--{opt}")
    if args.out:
        _writable_file(args.out, "--out", (".md",))
    runs, rows = faults.fault_table(args.runs, examples=args.example or faults.EXAMPLES,
                                    modes=args.mode or faults.MODES, cases=args.case or faults.CASES, seed=args.seed,
                                    progress=_Progress("faults"))
    table = faults.format_table(rows)
    print(table)
    if args.out:
        cmd = f"rti-tube faults --runs {args.runs} --seed {args.seed}"
        for opt in ("example", "mode", "case"):
            if getattr(args, opt):
                cmd += f" --{opt} " + " ".join(getattr(args, opt))
        faults.write_table(args.out, table, command=cmd + f" --out {args.out}")
        print(f"wrote {args.out}")
    return 0


def _para(text: str) -> str:
    """A paragraph wrapped for the terminal (the raw help formatter keeps the epilog's own line breaks)."""
    return textwrap.fill(" ".join(text.split()), width=100)


def _controllers_epilog(kinds: Sequence[str]) -> str:
    """The controllers, one line each (from :data:`~rti_tube.studies.catalog.CONTROLLER_HELP`), and the exit codes."""
    from .catalog import CONTROLLER_HELP

    lines = ["controllers (--controller):"]
    for k in kinds:
        lines.append(textwrap.fill(CONTROLLER_HELP[k], width=100, initial_indent=f"  {k:15s} ",
                                   subsequent_indent=" " * 18))
    lines += ["", _para("Scenario fields (--set KEY=VALUE): `--set help` lists every one with its meaning, its unit "
                        "and the scenario's value."), "", _para(_EXIT_CODES)]
    return "\n".join(lines)


def _faults_choice(value: str, known: Sequence[str], what: str) -> None:
    if value not in known:
        raise SettingsError(f"unknown {what} {value!r}; known: {', '.join(known)}.")


def _parser() -> argparse.ArgumentParser:
    # the standard library and the catalog only: --help must not import SymPy or numba
    from .catalog import CONTROLLERS

    raw = argparse.RawDescriptionHelpFormatter
    p = _Parser(prog="rti-tube", formatter_class=raw,
                description=_para("RTI dynamic tube-MPC for underactuated mechanical systems: the paper's examples, your "
                            "own system, real-time runs, robustness campaigns. `rti-tube COMMAND --help` explains "
                            "each command."),
                epilog=_para(_EXIT_CODES))
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("list", help="list the shipped scenarios, systems and controllers",
                   description=_para("The shipped scenarios (with the paper's figure each reproduces), the shipped systems "
                               "and the controller kinds, one line each.")).set_defaults(func=_cmd_list)
    r = sub.add_parser("run", help="run one scenario in closed loop; write metrics (JSON), a figure and a verdict",
                       formatter_class=raw, epilog=_controllers_epilog(CONTROLLERS),
                       description=_para("Run one scenario's closed loop (Algorithm 1: the feed-forward, the MPC switched on "
                                   "while the output error exceeds the tolerance) on its true plant. Writes "
                                   "OUT/SCENARIO_CONTROLLER.json (the metrics) and .png (the figure), prints the "
                                   "metrics, and ends with one verdict line on stderr: the MPC ticks, the largest "
                                   "output error against the tolerance, the limits' violations and whether the error "
                                   "ends inside the tolerance band after the MPC phase."))
    r.add_argument("scenario", nargs="?", default=None,
                   help="a shipped scenario (rti-tube list), or package.module:attr or path/to/file.py:attr naming "
                        "your own Scenario or System")
    r.add_argument("--system", default=None, metavar="REF",
                   help="run the default scenario of a system instead: a shipped name (two_mass, inertia_wheel), or "
                        "package.module:attr or path/to/file.py:attr naming your own System")
    r.add_argument("--controller", default=None, choices=CONTROLLERS, metavar="KIND",
                   help="the controller, one of the list below (default: the scenario's own, the one `realtime` "
                        "and campaigns use; --set help names it)")
    r.add_argument("--out", default="out", metavar="DIR",
                   help="directory of the metrics and the figure, created if missing (default: %(default)s)")
    r.add_argument("--tolerance", type=float, default=None, metavar="TOL",
                   help="the output error above which Algorithm 1 switches the MPC on, also the verdict's band, > 0 "
                        "[the output's unit, e.g. m or rad] (default: the scenario's)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="change a scenario field (a JSON value), repeatable, e.g. --set tf=40 --set k_v=0.5; "
                        "--set help lists every field with its meaning, unit and value")
    r.add_argument("--scenario-file", default=None, metavar="FILE.json",
                   help="a JSON object of scenario field changes, applied before --set, e.g. "
                        "{\"reference\": {\"kind\": \"linear\", \"times\": [0, 30], \"values\": [1, 1.5]}}")
    r.set_defaults(func=_cmd_run)
    q = sub.add_parser("reproduce", help="run every scenario and comparison of Sect. 5; figures and a summary",
                       description=_para("Run every scenario and comparison of the paper's Sect. 5, draw one figure per "
                                   "paper figure and write summary.md / summary.json (every run, the paper's claims "
                                   "against the runs) under --out."))
    q.add_argument("--out", default="out/reproduce", metavar="DIR", help="output directory (default: %(default)s)")
    q.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="worker processes, >= 1 (default: min(2, the number of CPUs))")
    q.add_argument("--only", nargs="+", default=None, metavar="SCENARIO",
                   help="restrict to these scenarios (default: all of rti-tube list)")
    q.add_argument("--docs", default=None, metavar="FILE.md",
                   help="also rewrite the generated blocks of this markdown file (e.g. docs/reproduction.md)")
    q.set_defaults(func=_cmd_reproduce)
    rt = sub.add_parser("realtime", help="run a scenario in the fixed-rate wall-clock loop; deadlines and a verdict",
                        formatter_class=raw, epilog=_controllers_epilog(tuple(c for c in CONTROLLERS if c != "ff")),
                        description=_para("Run a scenario's closed loop in the fixed-rate runner: each tick is released "
                                    "every period h x rate_scale of wall-clock time and must deliver its input before "
                                    "the next release. Prints the deadline misses, the compute times (prepare and "
                                    "feedback phases), the tracking error with its unit, why deadlines may have been "
                                    "missed and what to try, and one verdict line on stderr."))
    rt.add_argument("scenario", nargs="?", default=None,
                    help="a shipped scenario (rti-tube list), or package.module:attr or path/to/file.py:attr")
    rt.add_argument("--system", default=None, metavar="REF",
                    help="the default scenario of a system: a shipped name, or package.module:attr or file.py:attr")
    rt.add_argument("--controller", default=None, choices=tuple(c for c in CONTROLLERS if c != "ff"), metavar="KIND",
                    help="the controller, one of the list below (default: the scenario's own, as for run)")
    rt.add_argument("--tolerance", type=float, default=None, metavar="TOL",
                    help="the MPC switching tolerance, > 0 [the output's unit] (default: the scenario's)")
    rt.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="change a scenario field (a JSON value), e.g. --set horizon='\"receding\"' "
                         "--set N_receding=120; --set help lists the fields")
    rt.add_argument("--scenario-file", default=None, metavar="FILE.json", help="a JSON object of scenario field changes")
    rt.add_argument("--rti-defaults", action="store_true",
                    help="the controller's default settings instead of RTISettings.realtime(h) (the real-time "
                         "preset of the scenario's period), one-phase ticks")
    rt.add_argument("--no-shadow", action="store_true",
                    help="no shadow ticks (the RTI kept running while Algorithm 1 has the MPC off): each switch-on "
                         "re-initializes the MPC")
    rt.add_argument("--no-prime", action="store_true",
                    help="do not activate the controller before the loop (tick 0 then pays the activation)")
    rt.add_argument("--rate-scale", type=float, default=1.0, metavar="X",
                    help="wall-clock seconds per simulated second, > 0: each deadline is h x X (default: %(default)s, "
                         "real time; a larger X gives a slow or loaded machine more time)")
    rt.add_argument("--ticks", type=int, default=None, metavar="K",
                    help="ticks to run, 1 <= K <= n_intervals (default: the whole grid)")
    rt.add_argument("--policy", default="hold", choices=("hold", "ancillary", "fallback"),
                    help="the input of a tick that misses its deadline: the last input held, the IDA-PBC law "
                         "alone, or the supervisor's fallback law (default: %(default)s; docs/robustness.md)")
    rt.add_argument("--overrun", default="skip", choices=("skip", "catch_up"),
                    help="after an overrun: skip the ticks whose deadline passed before they could start "
                         "(a stall costs the ticks it covers), or run every tick late until the backlog "
                         "is worked off (default: %(default)s)")
    rt.add_argument("--spin", type=float, default=5e-4, metavar="S",
                    help="busy-wait window before each release, >= 0 [s] (default: %(default)s)")
    rt.add_argument("--mpc-always", action="store_true", help="the MPC at every tick (not Algorithm 1)")
    rt.add_argument("--k-m", type=float, default=None, metavar="K_M",
                    help="override the policy gain k_m of pi = k_m u + k_a u_aux (eq. 52) [-] (default: the scenario's)")
    rt.add_argument("--k-a", type=float, default=None, metavar="K_A",
                    help="override the policy gain k_a [-] (default: the scenario's)")
    rt.add_argument("--hist", default=None, metavar="FILE",
                    help="write a histogram of tick times against the deadline (.png, .pdf or .svg)")
    rt.set_defaults(func=_cmd_realtime)
    cp = sub.add_parser("campaign", help="run a robustness campaign (TOML/JSON spec) on Dask; resumable table",
                        description=_para("Run scenario x controller x uncertainty cases of a spec (docs/campaign.md) on a "
                                    "local Dask cluster or a running scheduler; rows are appended to one table as "
                                    "they arrive, and running the same command again computes only the missing "
                                    "cases."))
    cp.add_argument("spec", help="campaign spec, .toml or .json (docs/campaign.md, rti_tube.studies.campaign)")
    cw = cp.add_mutually_exclusive_group()
    cw.add_argument("--workers", type=int, default=None, metavar="N",
                    help="local cluster processes, >= 0 (default: min(2, the number of CPUs); 0: in this process)")
    cw.add_argument("--scheduler", default=None, metavar="ADDR",
                    help="a running Dask scheduler instead, e.g. tcp://127.0.0.1:8786")
    cp.add_argument("--out", default=None, metavar="FILE",
                    help="the table, .csv or .parquet (default: out/campaign/NAME.csv)")
    cp.add_argument("--limit", type=int, default=None, metavar="K",
                    help="compute at most K missing cases, then stop: a sample that covers every controller of "
                         "the spec (the scenario's own first) and, as far as K allows, every scenario (default: all)")
    cp.set_defaults(func=_cmd_campaign)
    fl = sub.add_parser("faults", help="inject faults into both examples' loops; print the table of docs/robustness.md",
                        description=_para("Inject faults (sensor outliers, NaN, bursts, solver failures, clock faults, "
                                    "overruns) into both examples' closed loops and print the table of "
                                    "docs/robustness.md. An unknown --example, --mode or --case lists the known ones."))
    fl.add_argument("--runs", type=int, default=20, metavar="N",
                    help="randomized runs per example, configuration and case, >= 1 (default: %(default)s)")
    fl.add_argument("--seed", type=int, default=0, metavar="S", help="the first seed (default: %(default)s)")
    fl.add_argument("--example", nargs="+", default=None, metavar="E", help="the examples (default: all)")
    fl.add_argument("--mode", nargs="+", default=None, metavar="M", help="the supervisor configurations (default: all)")
    fl.add_argument("--case", nargs="+", default=None, metavar="C", help="the fault cases (default: all)")
    fl.add_argument("--out", default=None, metavar="FILE.md", help="rewrite the generated block of this markdown file")
    fl.set_defaults(func=_cmd_faults)
    return p


def argv_list(argv: Sequence[str] | None) -> list[str]:
    return list(sys.argv[1:] if argv is None else argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rti-tube``; bad input gives a one-line error and exit code 2."""
    global _T0
    _T0 = time.perf_counter()
    # user systems are named by import path relative to where the command runs (as `python -m`)
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command not in ("list",) and "help" not in argv_list(argv):
        from .._threads import limit_blas_threads

        limit_blas_threads(1)
    try:
        return int(args.func(args))
    except (RtiTubeError, ValueError, OSError) as exc:
        msg = " ".join(str(exc).split())
        if isinstance(exc, OSError) and not msg:
            msg = type(exc).__name__
        print(f"rti-tube: error: {msg}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - one line, not a traceback (RTI_TUBE_DEBUG=1 shows it)
        if os.environ.get("RTI_TUBE_DEBUG"):
            raise
        msg = " ".join(f"{type(exc).__name__}: {exc}".split())
        print(f"rti-tube: internal error: {msg} (RTI_TUBE_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
