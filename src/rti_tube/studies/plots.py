"""Figures laid out like the paper's panels (the only matplotlib import in src/).

* :func:`plot_run` -- the nine panels of Figs. 3, 5-7, 9, 11, 12 for one closed-loop run;
* :func:`plot_comparison` -- output and output error of several runs on the same scenario
  (Figs. 4a, b and 10), optionally a second group of runs below (Fig. 4c, d: policy gains).

Shaded spans mark the ticks at which the MPC was on. A run that diverged is drawn up to its
last finite sample, its title says when it diverged, and panels whose values span many decades
use a symmetric-log axis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from .._typing import FloatArray  # noqa: E402
from .experiment import RunResult  # noqa: E402
from ..sim.runner import RealtimeResult  # noqa: E402

__all__ = ["plot_run", "plot_comparison", "plot_tick_histogram"]

_MPC_SPAN: dict[str, Any] = dict(color="tab:orange", alpha=0.13, lw=0)


def _grid_times(res: RunResult) -> tuple[FloatArray, float]:
    tk = res.log["t"]
    h = float(tk[1] - tk[0]) if tk.shape[0] > 1 else 1.0
    return np.arange(res.x.shape[0]) * h, h


def _shade_mpc(ax: Axes, res: RunResult, h: float, label: bool = False) -> None:
    first = True
    for a, b in res.metrics.get("mpc_windows_s", []):
        ax.axvspan(a, b + h, label="MPC on" if (label and first) else None, **_MPC_SPAN)
        first = False


def _maybe_symlog(ax: Axes, *arrays: FloatArray, typical: float) -> None:
    vals = np.concatenate([np.abs(np.asarray(a, dtype=np.float64)).ravel() for a in arrays])
    vals = vals[np.isfinite(vals)]
    if vals.size and vals.max() > 1e3 * typical:
        ax.set_yscale("symlog", linthresh=10.0 ** math.ceil(math.log10(typical)))


def _title(res: RunResult, title: str | None) -> str:
    t = title or f"{res.scenario}: {res.controller}"
    d = res.metrics.get("diverged_at_s")
    return t + (f"  --  diverged (state left its bound) at t = {d:.4g} s" if d is not None else "")


def _units(res: RunResult) -> tuple[str, str, str, str, str]:
    u = res.units
    return u.position, u.velocity, u.input, u.coordinate, u.output


def _output(res: RunResult) -> FloatArray:
    return res.y[:, 0] if res.y.shape[0] == res.x.shape[0] else res.x[:, res.x.shape[1] // 2 - 1]


def plot_run(res: RunResult, path: str | Path, *, title: str | None = None) -> Path:
    """Nine panels as in Fig. 3/9: error, inputs, positions, velocities, phase portrait of the
    first coordinate, alpha, alpha', planned c per MPC iteration, and the tube: the width at each
    MPC tick, the width it promised for the next tick and the plant's own ``H_d`` (continuous tube)
    or ``W(x - x*)`` (sampled tube, F3) along the run (units: ``res.units``)."""
    pu, vu, fu, sym, yname = _units(res)
    t, h = _grid_times(res)
    tk = res.log["t"]
    used = res.log["used_mpc"]
    tf = float(t[-1])
    fig, axs = plt.subplots(3, 3, figsize=(15, 11.5), constrained_layout=True)
    yd = res.y_ref[:, 0]
    y = _output(res)
    n = res.x.shape[1] // 2
    scale = max(float(np.max(np.abs(yd))), 1e-12)
    tol = res.metrics.get("tolerance")

    ax = axs[0, 0]
    _shade_mpc(ax, res, h, label=True)
    ax.plot(t, 100 * (yd - y) / scale, color="C3", label=f"100 (y_d - {yname}) / max|y_d|")
    if tol is not None:
        ax.axhline(100 * tol / scale, color="k", ls=":", lw=1, label="+/- tolerance")
        ax.axhline(-100 * tol / scale, color="k", ls=":", lw=1)
    _maybe_symlog(ax, 100 * (yd - y) / scale, typical=100 * (tol or scale) / scale)
    ax.set(xlabel="t [s]", ylabel="relative output error [%]", title="(a) output error")
    ax.legend(fontsize=8, loc="best")

    ax = axs[0, 1]
    _shade_mpc(ax, res, h)
    u_pl = res.log["u_plant"][:, 0]
    ax.step(tk, u_pl, where="post", color="C0", label="u (applied, tick mean)")
    ax.step(tk, res.log["u_ff"][:, 0], where="post", ls="--", color="C1", label="u_ff (P1)")
    ufb = np.where(used, u_pl, np.nan)
    ax.step(tk, ufb, where="post", lw=2.5, alpha=0.7, color="C2", label="u_fb = pi (MPC on)")
    _maybe_symlog(ax, u_pl, typical=max(float(np.max(np.abs(res.log["u_ff"][:, 0]))), 1e-6))
    ax.set(xlabel="t [s]", ylabel=f"input [{fu}]", title="(b) inputs")
    ax.legend(fontsize=8, loc="best")

    ax = axs[0, 2]
    _shade_mpc(ax, res, h)
    for i in range(n):
        ax.plot(t, res.x[:, i], label=f"{sym}{i + 1}")
    ax.plot(t, y, lw=2.2, alpha=0.5, label=f"{yname} (output)")
    ax.plot(t, yd, "k--", label="reference y_d")
    _maybe_symlog(ax, res.x[:, :n], typical=scale)
    ax.set(xlabel="t [s]", ylabel=f"position [{pu}]", title="(c) positions")
    ax.legend(fontsize=8, loc="best")

    ax = axs[1, 0]
    for i in range(n):
        ax.plot(t, res.x[:, n + i], label=f"{sym}{i + 1}'")
    _maybe_symlog(ax, res.x[:, n:], typical=1.0)
    ax.set(xlabel="t [s]", ylabel=f"velocity [{vu}]", title="(d) velocities")
    ax.legend(fontsize=8, loc="best")

    ax = axs[1, 1]
    ax.plot(res.x[:, 0], res.x[:, n], color="C0", label="trajectory")
    ax.plot(res.x[0, 0], res.x[0, n], "o", color="C1", label="start")
    ok = np.flatnonzero(np.isfinite(res.x[:, 0]))
    if ok.size:
        ax.plot(res.x[ok[-1], 0], res.x[ok[-1], n], "s", color="C3", label="end")
    ax.xaxis.set_major_locator(MaxNLocator(6))
    ax.set(xlabel=f"{sym}1 [{pu}]", ylabel=f"{sym}1' [{vu}]", title=f"(e) phase portrait of {sym}1")
    ax.legend(fontsize=8, loc="best")

    al = np.where(used, res.log["alpha"], np.nan)
    ax = axs[1, 2]
    ax.plot(tk, al, "o-", ms=3)
    ax.set(xlabel="t [s]", ylabel="alpha [-]", title="(f) alpha (first node of P3)")
    ax = axs[2, 0]
    dal = np.full_like(al, np.nan)
    if tk.shape[0] > 1:
        dal[1:] = np.diff(al) / h
    ax.plot(tk, dal, "o-", ms=3)
    ax.set(xlabel="t [s]", ylabel="alpha' [1/s]", title="(g) alpha' (difference of first nodes)")
    for a in (axs[1, 2], axs[2, 0]):
        if not np.any(np.isfinite(a.get_lines()[0].get_ydata())):
            a.text(0.5, 0.5, "no P3 tick", transform=a.transAxes, ha="center", va="center", color="0.4")

    ax = axs[2, 1]
    plans = res.plans_c
    if plans:
        cmap = plt.get_cmap("viridis")
        t_first = [p[0] for p in plans]
        lo, hi = min(t_first), max(t_first)
        for t0, c in plans:
            ax.plot(t0 + h * np.arange(c.shape[0]), c, lw=0.9, color=cmap(0.0 if hi == lo else (t0 - lo) / (hi - lo)))
        sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(lo, hi if hi > lo else lo + h))
        fig.colorbar(sm, ax=ax, label="MPC tick time [s]", pad=0.01)
        _maybe_symlog(ax, *[p[1] for p in plans], typical=max(float(np.nanmax(np.abs(plans[0][1]))), 1e-6))
    else:
        ax.text(0.5, 0.5, "no P3 tick", transform=ax.transAxes, ha="center", va="center", color="0.4")
    if "W_true" in res.log:   # the sampled tube (F3): squared widths about each node's target
        ax.set(xlabel="t [s]", ylabel="planned r^2 about the target [-]", title="(h) tube planned at each MPC iteration")
    else:
        ax.set(xlabel="t [s]", ylabel="planned c [J]", title="(h) c planned at each MPC iteration")

    ax = axs[2, 2]
    _shade_mpc(ax, res, h)
    sampled = "W_true" in res.log
    c1 = np.where(used, res.log["c"], np.nan)
    ax.plot(tk, c1, "o", ms=3, color="b", label="r_0^2 (measured width)" if sampled else "c (first node)")
    if plans:   # the width each tick promised for the next one (node 1 of its plan)
        ax.plot([p[0] + h for p in plans], [p[1][1] if p[1].shape[0] > 1 else np.nan for p in plans], "v", ms=4,
                color="C3", label="promised for t + h (node 1)")
    true = res.log.get("W_true") if sampled else res.log.get("H_d_true")
    if true is not None:
        ax.plot(t[: true.shape[0]], true, "-", lw=1.2, color="k",
                label="plant: W(x - x*)" if sampled else "plant: H_d(x)")
    if not np.any(np.isfinite(c1)):
        ax.text(0.5, 0.5, "no P3 tick (MPC off)", transform=ax.transAxes, ha="center", va="center", color="0.4")
    arrays = [a_ for a_ in (c1, true) if a_ is not None]
    _maybe_symlog(ax, *arrays, typical=max(float(np.nanmax(np.abs(c1))) if np.any(np.isfinite(c1)) else 1.0, 1e-9))
    ax.set(xlabel="t [s]", ylabel="W [-]" if sampled else "c, H_d [J]",
           title="(i) tube: width promised vs the plant" + (" (sampled, F3)" if sampled else ""))
    ax.legend(fontsize=8, loc="best")

    for a in axs.flat:
        a.grid(alpha=0.3)
    for a in (axs[0, 0], axs[0, 1], axs[0, 2], axs[1, 0], axs[1, 2], axs[2, 0], axs[2, 1], axs[2, 2]):
        a.set_xlim(0.0, tf)
    for a in (axs[1, 2], axs[2, 0]):
        if a.get_yscale() == "linear":
            a.ticklabel_format(axis="y", style="sci", scilimits=(-3, 3), useOffset=True)
    fig.suptitle(_title(res, title))
    return _save(fig, path)


def _comparison_axes(axs: Sequence[Axes], results: Sequence[RunResult], labels: Sequence[str],
                     tag: tuple[str, str], tf: float) -> None:
    pu, yname = (_units(results[0])[0], _units(results[0])[4]) if results else ("-", "y")
    tol = results[0].metrics.get("tolerance") if results else None
    styles = ["-", "--", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1))]
    for i, (r, lab) in enumerate(zip(results, labels)):
        t, _ = _grid_times(r)
        ls = styles[i % len(styles)]
        d = r.metrics.get("diverged_at_s")
        lab2 = lab + (f" (diverged at {d:.3g} s)" if d is not None else "")
        axs[0].plot(t, _output(r), ls=ls, lw=1.6, label=lab2, color=f"C{i}")
        axs[1].plot(t, r.y_ref[:, 0] - _output(r), ls=ls, lw=1.6, label=lab2, color=f"C{i}")
    if results:
        t, _ = _grid_times(results[0])
        axs[0].plot(t, results[0].y_ref[:, 0], "k", lw=0.8, alpha=0.6, label="reference y_d")
        if tol is not None:
            axs[1].axhline(tol, color="k", ls=":", lw=1, label="+/- tolerance")
            axs[1].axhline(-tol, color="k", ls=":", lw=1)
        finite = [np.abs(r.y_ref[:, 0] - _output(r)) for r in results]
        _maybe_symlog(axs[1], *finite, typical=tol or 1.0)
        _maybe_symlog(axs[0], *[_output(r) for r in results], typical=max(float(np.max(np.abs(results[0].y_ref))), 1e-9))
    axs[0].set(xlabel="t [s]", ylabel=f"output {yname} [{pu}]", title=f"({tag[0]}) output")
    axs[1].set(xlabel="t [s]", ylabel=f"output error y_d - {yname} [{pu}]", title=f"({tag[1]}) output error")
    for a in axs:
        a.grid(alpha=0.3)
        a.set_xlim(0.0, tf)
        a.legend(fontsize=8, loc="best")


def plot_comparison(results: Sequence[RunResult], path: str | Path, *, title: str = "",
                    labels: Sequence[str] | None = None, second: Sequence[RunResult] | None = None,
                    second_labels: Sequence[str] | None = None, second_title: str = "") -> Path:
    """Output and output error of several controllers on the same scenario (Fig. 4a, b; Fig. 10).

    With ``second``, a second row compares another group (Fig. 4c, d: policy gains).
    """
    labels = list(labels) if labels is not None else [r.controller for r in results]
    rows = 2 if second else 1
    fig, axs = plt.subplots(rows, 2, figsize=(14, 4.8 * rows), constrained_layout=True, squeeze=False)
    tf = float(_grid_times(results[0])[0][-1]) if results else 1.0
    _comparison_axes(axs[0], results, labels, ("a", "b"), tf)
    if second:
        sl = list(second_labels) if second_labels is not None else [r.controller for r in second]
        _comparison_axes(axs[1], second, sl, ("c", "d"), tf)
        if second_title:
            axs[1, 0].set_title(f"(c) output -- {second_title}")
            axs[1, 1].set_title(f"(d) output error -- {second_title}")
    fig.suptitle(title)
    return _save(fig, path)


def _save(fig: plt.Figure, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def plot_tick_histogram(res: RealtimeResult, path: str | Path, *, title: str = "") -> Path:
    """Fixed-rate loop ticks against their deadline, in wall-clock milliseconds: (a) histogram of
    compute and response times (log bins), (b) the per-tick phase split of the compute time, (c) the
    response and start lateness per tick (the backlog after overruns) with the misses marked."""
    log, s = res.log, res.settings
    n = log.n
    dl = 1e3 * s.wall_period
    comp = 1e3 * log.compute[:n]
    resp = 1e3 * log.response
    late = 1e3 * log.start_lateness[:n]
    miss = np.asarray(log.missed[:n], dtype=bool)
    k = np.arange(n)
    fig, axs = plt.subplots(1, 3, figsize=(17, 4.6), constrained_layout=True)
    ax = axs[0]
    pos = np.concatenate([comp, resp, [dl]])
    pos = pos[np.isfinite(pos) & (pos > 0)]
    lo, hi = (0.5 * pos.min(), 2.0 * pos.max()) if pos.size else (0.1 * dl, 10 * dl)
    bins = np.geomspace(lo, hi, 60)
    ax.hist(comp[np.isfinite(comp)], bins=bins, alpha=0.7, label="compute (start to finish)")
    ax.hist(resp, bins=bins, histtype="step", lw=1.5, color="k", label="response (release to finish)")
    ax.axvline(dl, color="C3", lw=2, label=f"deadline {dl:.3g} ms")
    sm = res.summary
    ax.set(xscale="log", xlabel="tick time [ms] (wall clock)", ylabel="ticks [count]",
           title=f"(a) {sm.misses} / {n} missed, {sm.overruns} overruns; compute p50 "
                 f"{1e3 * sm.compute_p50:.3g}, p99 {1e3 * sm.compute_p99:.3g} ms")
    ax.legend(fontsize=8)
    ax = axs[1]
    tp = np.nan_to_num(1e3 * log.t_prepare[:n])
    tf = np.nan_to_num(1e3 * log.t_feedback[:n])
    other = np.maximum(np.nan_to_num(comp) - tp - tf, 0.0)   # a skipped tick ran nothing
    ax.bar(k, tp, width=1.0, label="prepare", color="C0")
    ax.bar(k, tf, width=1.0, bottom=tp, label="feedback", color="C1")
    ax.bar(k, other, width=1.0, bottom=tp + tf, label="other (outside the RTI phases)", color="C7")
    ax.axhline(dl, color="C3", lw=2, label="deadline")
    top = max(2.0 * dl, 1.2 * float(np.percentile(comp, 95))) if n else 2.0 * dl
    ax.set_ylim(0.0, top)
    ax.set(xlabel="tick k", ylabel="compute time [ms] (wall clock)",
           title="(b) phase split per tick (axis clipped at the p95)")
    ax.legend(fontsize=8)
    ax = axs[2]
    ax.plot(k, resp, ".-", ms=3, lw=0.8, color="k", label="response (release to finish)")
    ax.plot(k, np.maximum(late, 1e-4), ".", ms=3, color="C2", label="start lateness (start - release)")
    if miss.any():
        ax.plot(k[miss], resp[miss], "x", color="C3", ms=5, label="missed")
    ax.axhline(dl, color="C3", lw=2, label="deadline")
    ax.set(yscale="log", xlabel="tick k", ylabel="time [ms] (wall clock)", title="(c) response and backlog per tick")
    ax.legend(fontsize=8)
    for a in axs:
        a.grid(alpha=0.3)
    fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_campaign(tables: dict[str, list[dict[str, object]]], path: str | Path, *,
                  columns: tuple[tuple[str, str], ...] = (("max_abs_error", "max |y_d - y|"),
                                                          ("max_abs_input", "max |u| [N or N m]"))) -> Path:
    """Distributions over a Monte Carlo campaign: one box plot per controller, per example and metric.

    ``tables`` maps an example name to its rows (dicts with ``controller`` and the metric columns).
    """
    names = list(tables)
    fig, axs = plt.subplots(len(columns), len(names), figsize=(6.5 * len(names), 3.8 * len(columns)),
                            constrained_layout=True, squeeze=False)
    for j, ex in enumerate(names):
        rows = tables[ex]
        ctrls = sorted({str(r["controller"]) for r in rows})
        for i, (col, label) in enumerate(columns):
            data = []
            for ctl in ctrls:
                vals = np.array([float(r[col]) for r in rows if r["controller"] == ctl  # type: ignore[arg-type]
                                 and r.get(col) not in (None, "")], dtype=np.float64)
                data.append(vals[np.isfinite(vals)])
            ax = axs[i, j]
            ax.boxplot(data, showfliers=True, whis=(5, 95))
            ax.set_xticks(range(1, len(ctrls) + 1), ctrls, rotation=20)
            ax.set_yscale("log")
            ax.set(ylabel=label, title=f"{ex}: {label} ({len(rows) // max(len(ctrls), 1)} samples per controller)")
            ax.grid(alpha=0.3, axis="y")
    fig.suptitle("Monte Carlo campaign: whiskers 5-95 %, boxes quartiles")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

