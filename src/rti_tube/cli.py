"""The ``rti-tube`` command line: list and run the paper's scenarios, write metrics and figures."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from .errors import RtiTubeError

__all__ = ["main"]


class _Progress:
    """A one-line text progress bar on stderr (no dependency)."""

    def __init__(self, label: str, enabled: bool = True) -> None:
        self.label = label
        self.enabled = enabled and sys.stderr.isatty()

    def __call__(self, k: int, K: int) -> None:
        if not self.enabled:
            return
        w = 30
        f = int(w * k / max(K, 1))
        sys.stderr.write(f"\r{self.label} [{'#' * f}{'.' * (w - f)}] {k}/{K}")
        if k >= K:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _cmd_list(args: argparse.Namespace) -> int:
    from .scenarios import SCENARIOS

    for name, sc in SCENARIOS.items():
        print(f"{name:28s} {sc.figure:12s} {sc.description}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .experiment import build, run_scenario
    from .plots import plot_run
    from .scenarios import get_scenario

    sc = get_scenario(args.scenario)
    if args.tolerance is not None:
        if not args.tolerance > 0:
            raise RtiTubeError(f"--tolerance must be > 0, got {args.tolerance}.")
        sc = sc.with_(tolerance=args.tolerance)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    setup = build(sc)
    res = run_scenario(sc, args.controller, setup=setup, progress=_Progress(f"{sc.name}/{args.controller}"))
    stem = f"{sc.name}_{args.controller}"
    (out / f"{stem}.json").write_text(json.dumps(res.metrics, indent=2))
    fig = plot_run(res, sc.system, out / f"{stem}.png", title=f"{sc.name} ({sc.figure}): {args.controller}")
    print(json.dumps(res.metrics, indent=2))
    print(f"wrote {out / (stem + '.json')} and {fig}")
    return 0


def _cmd_realtime(args: argparse.Namespace) -> int:
    from .realtime import FixedRateSettings, run_realtime
    from .scenarios import get_scenario

    sc = get_scenario(args.scenario)
    st = FixedRateSettings(period=sc.h, rate_scale=args.rate_scale, miss_policy=args.policy, spin=args.spin)
    res, _ = run_realtime(sc, args.controller, settings=st, ticks=args.ticks, mpc_always=args.mpc_always,
                          k_m=args.k_m, k_a=args.k_a, progress=_Progress(f"{sc.name}/{args.controller} realtime"))
    print(f"{sc.name} / {args.controller} ({'MPC every tick' if args.mpc_always else 'Algorithm 1'})")
    print(res.summary)
    if args.hist:
        from .plots import plot_tick_histogram

        fig = plot_tick_histogram(res, args.hist, title=f"{sc.name} / {args.controller}: fixed-rate loop, "
                                  f"rate_scale {args.rate_scale:g}, policy {args.policy}")
        print(f"wrote {fig}")
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rti-tube", description="RTI dynamic tube-MPC: the paper's examples.")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the scenarios").set_defaults(func=_cmd_list)
    r = sub.add_parser("run", help="run one scenario, write metrics (JSON) and a figure")
    r.add_argument("scenario")
    r.add_argument("--controller", default="p3", choices=("p3", "p3_fixed_alpha", "p2", "ff"))
    r.add_argument("--out", default="out")
    r.add_argument("--tolerance", type=float, default=None, help="override the MPC switching tolerance")
    r.set_defaults(func=_cmd_run)
    rt = sub.add_parser("realtime", help="run a scenario in the fixed-rate wall-clock loop; print deadline misses")
    rt.add_argument("scenario")
    rt.add_argument("--controller", default="p3", choices=("p3", "p3_fixed_alpha", "p2"))
    rt.add_argument("--rate-scale", type=float, default=1.0, help="wall-clock seconds per simulated second")
    rt.add_argument("--ticks", type=int, default=None, help="ticks to run (default: the whole grid)")
    rt.add_argument("--policy", default="hold", choices=("hold", "ancillary"), help="input of a missed tick")
    rt.add_argument("--spin", type=float, default=5e-4, help="busy-wait window before each release [s]")
    rt.add_argument("--mpc-always", action="store_true", help="MPC at every tick (not Algorithm 1)")
    rt.add_argument("--k-m", type=float, default=None, help="override the policy gain k_m")
    rt.add_argument("--k-a", type=float, default=None, help="override the policy gain k_a")
    rt.add_argument("--hist", default=None, help="write a histogram of tick times against the deadline (PNG)")
    rt.set_defaults(func=_cmd_realtime)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rti-tube``; bad input gives a one-line error and exit code 2."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (RtiTubeError, ValueError) as exc:
        print(f"rti-tube: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
