"""The ``rti-tube`` command line: list, run and reproduce the paper's scenarios.

* ``rti-tube list`` -- the scenarios of Sect. 5;
* ``rti-tube run SCENARIO [--controller C] [--out DIR] [--tolerance TOL] [--set KEY=VALUE ...]
  [--scenario-file FILE.json]`` -- one closed loop: metrics (JSON) and the paper-style figure;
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
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RtiTubeError, SettingsError

__all__ = ["main"]


class _Progress:
    """A one-line text progress bar on stderr (no dependency); one line per step when not a terminal."""

    def __init__(self, label: str, enabled: bool = True, *, every_line: bool | None = None, sparse: int = 0) -> None:
        self.label = label
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.every_line = (not self.tty) if every_line is None else every_line
        #: not a terminal: one line per ``1 / sparse`` of the run (0: only the last line)
        self.sparse = int(sparse)
        self._next = 1
        self.t0 = time.perf_counter()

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
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise SettingsError(f"--set expects KEY=VALUE, got {item!r}.")
        changes[key.strip()] = _parse_value(val.strip())
    if args.tolerance is not None:
        changes["tolerance"] = args.tolerance
    fields = {f.name for f in dataclasses.fields(Scenario)}
    for key in changes:
        if key not in fields:
            raise SettingsError(f"unknown scenario field {key!r}; known: {', '.join(sorted(fields))}.")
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


def _cmd_list(args: argparse.Namespace) -> int:
    from .scenarios import SCENARIOS
    from .system import SYSTEMS

    for name, sc in SCENARIOS.items():
        print(f"{name:28s} {sc.figure:20s} {sc.description}")
    print(f"systems: {', '.join(SYSTEMS)} (your own: --system package.module:attr)")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .experiment import build, run_scenario
    from .plots import plot_run

    sc = _scenario_from_args(args)
    out = _writable_dir(args.out, "--out")
    stem = f"{sc.name}_{args.controller}"
    for suffix in (".json", ".png"):
        _writable_file(str(out / f"{stem}{suffix}"), "the output")
    out.mkdir(parents=True, exist_ok=True)
    setup = build(sc)
    res = run_scenario(sc, args.controller, setup=setup, progress=_Progress(f"{sc.name}/{args.controller}",
                                                                              every_line=False))
    (out / f"{stem}.json").write_text(json.dumps(res.metrics, indent=2))
    fig = plot_run(res, out / f"{stem}.png", title=f"{sc.name} ({sc.figure}): {args.controller}")
    print(json.dumps(res.metrics, indent=2))
    m = res.metrics
    if args.controller != "ff" and m.get("mpc_ticks") == 0 and m.get("finished"):
        # Algorithm 1 never needed the MPC: say so, the figure's MPC and tube panels are empty
        print(f"note: the output error stayed within the tolerance {m['tolerance']:g} (max {m['max_abs_error']:.4g}), "
              "so Algorithm 1 never switched the MPC on and the feed-forward ran alone; the tube panel shows the "
              "plant's own tube function. To see the MPC and its tube: a smaller --tolerance; the sampled tube "
              "(docs/decisions.md F3): --controller p3_tube --tolerance 0.01 --set k_m=2.0 (with k_m = k_a the plant "
              "receives the law alone, whatever the MPC plans).",
              file=sys.stderr)
    print(f"wrote {out / (stem + '.json')} and {fig}")
    return 0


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
    from ..sim.runner import FixedRateSettings
    from .realtime import default_controller, realtime_settings, run_realtime

    sc = _scenario_from_args(args)
    if args.hist:
        _writable_file(args.hist, "--hist", (".png", ".pdf", ".svg"))
    controller = args.controller or default_controller(sc)
    rti = None if args.rti_defaults else realtime_settings(sc)
    shadow = not args.mpc_always and not args.no_shadow
    st = FixedRateSettings(period=sc.h, rate_scale=args.rate_scale, miss_policy=args.policy, spin=args.spin,
                           prepare_ahead=not args.rti_defaults, overrun=args.overrun)
    res, sup = run_realtime(sc, controller, settings=st, ticks=args.ticks, mpc_always=args.mpc_always,
                            k_m=args.k_m, k_a=args.k_a, rti_settings=rti, prime=not args.no_prime, shadow=shadow,
                            progress=_Progress(f"{sc.name}/{controller} realtime", every_line=False, sparse=10))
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
        print(f"  predictor        {ctrl.predictor_ticks} feedbacks without a QP solve (tangential predictor, T8), "
              f"{ctrl.predictor_stale} with a held gain; {pred.computations} gain computations "
              f"(the last {1e3 * pred.t_compute:.3g} ms, {pred.method or '-'}; a usual one {1e3 * pred.t_expected:.3g} ms)")
    e = sup.ff.y_ref[: res.x.shape[0]] - np.array([sup.model.output(x[: sup.model.n]) for x in res.x])
    e = e[np.all(np.isfinite(e), axis=1)]
    if e.size:
        print(f"  tracking         max |y_d - y| {float(np.max(np.abs(e))):.6g}")
    if args.hist:
        from .plots import plot_tick_histogram

        fig = plot_tick_histogram(res, args.hist, title=f"{sc.name} / {controller}: fixed-rate loop, "
                                  f"rate_scale {args.rate_scale:g}, policy {args.policy}")
        print(f"wrote {fig}")
    return 0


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


def _parser() -> argparse.ArgumentParser:
    from .experiment import CONTROLLERS
    from .faults import CASES, EXAMPLES, MODES

    p = _Parser(prog="rti-tube", description="RTI dynamic tube-MPC: the paper's examples.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("list", help="list the scenarios").set_defaults(func=_cmd_list)
    r = sub.add_parser("run", help="run one scenario, write metrics (JSON) and a figure")
    r.add_argument("scenario", nargs="?", default=None,
                   help="a scenario name (rti-tube list) or package.module:attr of your own Scenario or System")
    r.add_argument("--system", default=None, metavar="REF",
                   help="run the default scenario of a system: a shipped name or package.module:attr")
    r.add_argument("--controller", default="p3", choices=CONTROLLERS)
    r.add_argument("--out", default="out")
    r.add_argument("--tolerance", type=float, default=None, help="override the MPC switching tolerance (> 0)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario field (JSON value), e.g. --set tf=40 --set k_v=0.5")
    r.add_argument("--scenario-file", default=None, metavar="FILE.json",
                   help="JSON object of scenario overrides, e.g. {\"reference\": {\"kind\": \"linear\", ...}}")
    r.set_defaults(func=_cmd_run)
    q = sub.add_parser("reproduce", help="run every scenario and comparison of Sect. 5; figures and a summary")
    q.add_argument("--out", default="out/reproduce")
    q.add_argument("--jobs", type=int, default=None, help="worker processes (default: min(2, CPUs))")
    q.add_argument("--only", nargs="+", default=None, metavar="SCENARIO", help="restrict to these scenarios")
    q.add_argument("--docs", default=None, metavar="FILE.md", help="rewrite the generated blocks of this markdown file")
    q.set_defaults(func=_cmd_reproduce)
    rt = sub.add_parser("realtime", help="run a scenario in the fixed-rate wall-clock loop; print deadline misses")
    rt.add_argument("scenario", nargs="?", default=None, help="a scenario name or package.module:attr")
    rt.add_argument("--system", default=None, metavar="REF", help="the default scenario of a system (package.module:attr)")
    rt.add_argument("--controller", default=None, choices=tuple(c for c in CONTROLLERS if c != "ff"),
                    help="default: the scenario's own (p3_tube where it bounds the tube's forces, else p3)")
    rt.add_argument("--tolerance", type=float, default=None, help="override the MPC switching tolerance (> 0)")
    rt.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a scenario field (JSON value), e.g. --set horizon='\"receding\"' --set N_receding=120")
    rt.add_argument("--scenario-file", default=None, metavar="FILE.json", help="JSON object of scenario overrides")
    rt.add_argument("--rti-defaults", action="store_true",
                    help="the controller's default settings instead of RTISettings.realtime(h), one-phase ticks")
    rt.add_argument("--no-shadow", action="store_true",
                    help="no shadow ticks: Algorithm 1 re-initializes the MPC at each switch-on")
    rt.add_argument("--no-prime", action="store_true", help="do not activate the controller before the loop")
    rt.add_argument("--rate-scale", type=float, default=1.0, help="wall-clock seconds per simulated second")
    rt.add_argument("--ticks", type=int, default=None, help="ticks to run (default: the whole grid)")
    rt.add_argument("--policy", default="hold", choices=("hold", "ancillary", "fallback"),
                    help="input of a missed tick (docs/robustness.md R4)")
    rt.add_argument("--overrun", default="skip", choices=("skip", "catch_up"),
                    help="after an overrun: skip the ticks whose deadline passed before they could start "
                         "(default; a stall costs the ticks it covers), or run every tick late until the backlog "
                         "is worked off")
    rt.add_argument("--spin", type=float, default=5e-4, help="busy-wait window before each release [s]")
    rt.add_argument("--mpc-always", action="store_true", help="MPC at every tick (not Algorithm 1)")
    rt.add_argument("--k-m", type=float, default=None, help="override the policy gain k_m")
    rt.add_argument("--k-a", type=float, default=None, help="override the policy gain k_a")
    rt.add_argument("--hist", default=None, help="write a histogram of tick times against the deadline (PNG)")
    rt.set_defaults(func=_cmd_realtime)
    cp = sub.add_parser("campaign", help="run a robustness campaign (TOML/JSON spec) on Dask; resumable table")
    cp.add_argument("spec", help="campaign spec, .toml or .json (see rti_tube.studies.campaign)")
    cw = cp.add_mutually_exclusive_group()
    cw.add_argument("--workers", type=int, default=None, help="local cluster processes (default: min(2, CPUs); 0: in process)")
    cw.add_argument("--scheduler", default=None, metavar="ADDR", help="a running Dask scheduler, e.g. tcp://127.0.0.1:8786")
    cp.add_argument("--out", default=None, metavar="FILE", help="table, .csv or .parquet (default out/campaign/NAME.csv)")
    cp.add_argument("--limit", type=int, default=None, metavar="K", help="compute at most K missing cases, then stop")
    cp.set_defaults(func=_cmd_campaign)
    fl = sub.add_parser("faults", help="inject faults into both examples' loops; print the table of docs/robustness.md")
    fl.add_argument("--runs", type=int, default=20, help="randomized runs per example, configuration and case")
    fl.add_argument("--seed", type=int, default=0, help="first seed")
    fl.add_argument("--example", nargs="+", choices=EXAMPLES, default=None)
    fl.add_argument("--mode", nargs="+", choices=MODES, default=None)
    fl.add_argument("--case", nargs="+", choices=CASES, default=None)
    fl.add_argument("--out", default=None, metavar="FILE.md", help="rewrite the generated block of this markdown file")
    fl.set_defaults(func=_cmd_faults)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rti-tube``; bad input gives a one-line error and exit code 2."""
    # user systems are named by import path relative to where the command runs (as `python -m`)
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    parser = _parser()
    args = parser.parse_args(argv)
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
