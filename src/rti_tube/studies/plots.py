"""Figures laid out like the paper's panels (the only matplotlib import in src/).

* :func:`plot_run` -- the panels of Figs. 3, 5-7, 9, 11, 12 for one closed-loop run (only those with
  something to show);
* :func:`plot_method` -- the method at work: controllers on the same plant, the limits and the tube;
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

__all__ = ["plot_run", "plot_method", "plot_comparison", "plot_tick_histogram"]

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


def _panel_grid(count: int, cols: int = 3, size: tuple[float, float] = (5.0, 3.8)) -> tuple[plt.Figure, list[Axes]]:
    """A figure with exactly ``count`` panels (no empty axes), ``cols`` per row."""
    cols = max(1, min(cols, count))
    rows = math.ceil(count / cols)
    fig, axs = plt.subplots(rows, cols, figsize=(size[0] * cols, size[1] * rows), constrained_layout=True,
                            squeeze=False)
    flat = list(axs.flat)
    for a in flat[count:]:
        fig.delaxes(a)
    return fig, flat[:count]


def plot_run(res: RunResult, path: str | Path, *, title: str | None = None) -> Path:
    """The paper's panels (Fig. 3/9) of one closed-loop run, each drawn only where it has something to show.

    Always: the output error, the inputs, the positions with the output and the reference (with the
    output limits where the scenario has them), the velocities and the phase portrait of an
    unactuated coordinate. With a P3 tick of the paper's tube: ``alpha``, ``alpha'`` and ``c``
    planned at each MPC iteration, and the width against the plant's ``H_d``. With a sampled tube:
    the plan's output with its promised band ``y_plan +- beta`` at each MPC iteration, the gain
    ``kappa`` the dynamic tube chose along the plan, and the promise check (the next true output's
    distance from the plan's node 1 against ``beta_1``). Units: ``res.units``.
    """
    pu, vu, fu, sym, yname = _units(res)
    t, h = _grid_times(res)
    tk = res.log["t"]
    used = np.asarray(res.log["used_mpc"], dtype=bool)
    tf = float(t[-1])
    yd = res.y_ref[:, 0]
    y = _output(res)
    n = res.x.shape[1] // 2
    scale = max(float(np.max(np.abs(yd))), 1e-12)
    tol = res.metrics.get("tolerance")
    lims = res.metrics.get("output_limits")
    unact = res.metrics.get("unactuated_coordinates") or [f"{sym}1"]
    j_un = max(0, int(str(unact[0])[len(sym):]) - 1) if str(unact[0]).startswith(sym) else 0
    al = np.where(used, res.log["alpha"], np.nan)
    paper_tube = bool(res.plans_c) and not res.tube_plans and np.any(np.isfinite(al))
    panels: list[str] = ["error", "inputs", "positions", "velocities", "phase"]
    if paper_tube:
        panels += ["alpha", "dalpha", "c_plans", "c_width"]
    if res.tube_plans:
        panels += ["tube_plans"]
        if any(p[3].size and np.any(p[3] > 1e-6) for p in res.tube_plans):
            panels += ["gains"]
        panels += ["promise"]
    fig, axs = _panel_grid(len(panels))
    ax_of = dict(zip(panels, axs))
    tags = iter("abcdefghijklmnop")

    ax = ax_of["error"]
    _shade_mpc(ax, res, h, label=True)
    ax.plot(t, 100 * (yd - y) / scale, color="C3", label=f"100 (y_d - {yname}) / max|y_d|")
    if tol is not None:
        ax.axhline(100 * tol / scale, color="k", ls=":", lw=1, label="+/- tolerance")
        ax.axhline(-100 * tol / scale, color="k", ls=":", lw=1)
    _maybe_symlog(ax, 100 * (yd - y) / scale, typical=100 * (tol or scale) / scale)
    ax.set(xlabel="t [s]", ylabel="relative output error [%]", title=f"({next(tags)}) output error")

    ax = ax_of["inputs"]
    _shade_mpc(ax, res, h)
    u_pl = res.log["u_plant"][:, 0]
    ax.step(tk, u_pl, where="post", color="C0", label="u (applied, tick mean)")
    ax.step(tk, res.log["u_ff"][:, 0], where="post", ls="--", color="C1", label="u_ff (P1)")
    if used.any():
        ax.step(tk, np.where(used, u_pl, np.nan), where="post", lw=2.5, alpha=0.7, color="C2", label="u_fb = pi (MPC on)")
    umax = res.metrics.get("input_limit")
    if umax is not None:
        ax.axhline(umax, color="C3", lw=1.2, label="input limit")
        ax.axhline(-umax, color="C3", lw=1.2)
    _maybe_symlog(ax, u_pl, typical=max(float(np.max(np.abs(res.log["u_ff"][:, 0]))), 1e-6))
    ax.set(xlabel="t [s]", ylabel=f"input [{fu}]", title=f"({next(tags)}) inputs")

    ax = ax_of["positions"]
    _shade_mpc(ax, res, h)
    for i in range(n):
        ax.plot(t, res.x[:, i], label=f"{sym}{i + 1}")
    ax.plot(t, y, lw=2.2, alpha=0.5, label=f"{yname} (output)")
    ax.plot(t, yd, "k--", label="reference y_d")
    if lims is not None:
        _draw_limits(ax, lims, t, y)
    _maybe_symlog(ax, res.x[:, :n], typical=scale)
    ax.set(xlabel="t [s]", ylabel=f"position [{pu}]", title=f"({next(tags)}) positions")

    ax = ax_of["velocities"]
    for i in range(n):
        ax.plot(t, res.x[:, n + i], label=f"{sym}{i + 1}'")
    _maybe_symlog(ax, res.x[:, n:], typical=1.0)
    ax.set(xlabel="t [s]", ylabel=f"velocity [{vu}]", title=f"({next(tags)}) velocities")

    ax = ax_of["phase"]
    xj, vj = res.x[:, j_un], res.x[:, n + j_un]
    ax.plot(xj, vj, color="C0", label="trajectory")
    ax.plot(xj[0], vj[0], "o", color="C1", label="start")
    ok = np.flatnonzero(np.isfinite(xj))
    if ok.size:
        ax.plot(xj[ok[-1]], vj[ok[-1]], "s", color="C3", label="end")
    ax.xaxis.set_major_locator(MaxNLocator(6))
    ax.set(xlabel=f"{sym}{j_un + 1} [{pu}]", ylabel=f"{sym}{j_un + 1}' [{vu}]",
           title=f"({next(tags)}) phase portrait of {sym}{j_un + 1} (unactuated)")

    if paper_tube:
        ax = ax_of["alpha"]
        ax.plot(tk, al, "o-", ms=3)
        ax.set(xlabel="t [s]", ylabel="alpha [-]", title=f"({next(tags)}) alpha (first node of P3)")
        ax = ax_of["dalpha"]
        dal = np.full_like(al, np.nan)
        if tk.shape[0] > 1:
            dal[1:] = np.diff(al) / h
        ax.plot(tk, dal, "o-", ms=3)
        ax.set(xlabel="t [s]", ylabel="alpha' [1/s]", title=f"({next(tags)}) alpha' (difference of first nodes)")
        for a in (ax_of["alpha"], ax_of["dalpha"]):
            if a.get_yscale() == "linear":
                a.ticklabel_format(axis="y", style="sci", scilimits=(-3, 3), useOffset=True)
        ax = ax_of["c_plans"]
        plans = res.plans_c
        cmap = plt.get_cmap("viridis")
        t_first = [p[0] for p in plans]
        lo, hi = min(t_first), max(t_first)
        for t0, c in plans:
            ax.plot(t0 + h * np.arange(c.shape[0]), c, lw=0.9, color=cmap(0.0 if hi == lo else (t0 - lo) / (hi - lo)))
        sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(lo, hi if hi > lo else lo + h))
        fig.colorbar(sm, ax=ax, label="MPC tick time [s]", pad=0.01)
        _maybe_symlog(ax, *[p[1] for p in plans], typical=max(float(np.nanmax(np.abs(plans[0][1]))), 1e-6))
        ax.set(xlabel="t [s]", ylabel="planned c [J]", title=f"({next(tags)}) c planned at each MPC iteration")
        ax = ax_of["c_width"]
        _shade_mpc(ax, res, h)
        c1 = np.where(used, res.log["c"], np.nan)
        ax.plot(tk, c1, "o", ms=3, color="b", label="c (first node)")
        ax.plot([p[0] + h for p in plans], [p[1][1] if p[1].shape[0] > 1 else np.nan for p in plans], "v", ms=4,
                color="C3", label="promised for t + h (node 1)")
        true = res.log.get("H_d_true")
        if true is not None:
            ax.plot(t[: true.shape[0]], true, "-", lw=1.2, color="k", label="plant: H_d(x)")
        _maybe_symlog(ax, c1, *( [true] if true is not None else []),
                      typical=max(float(np.nanmax(np.abs(c1))), 1e-9))
        ax.set(xlabel="t [s]", ylabel="c, H_d [J]", title=f"({next(tags)}) tube: width promised vs the plant")

    if res.tube_plans:
        _tube_plan_panels(res, ax_of, tags, lims, h, fig)

    for a in axs:
        a.grid(alpha=0.3)
        if a is not ax_of["phase"]:
            a.set_xlim(0.0, tf)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=8, loc="best")
    fig.suptitle(_title(res, title))
    return _save(fig, path)


def _draw_limits(ax: Axes, lims: Sequence[float], t: FloatArray, y: FloatArray, color: str = "C3",
                 label: str = "output limits") -> None:
    """The output limits, and an x at every sample of ``y`` outside them."""
    lo, hi = float(lims[0]), float(lims[1])
    ax.axhline(hi, color=color, lw=1.3, label=label)
    ax.axhline(lo, color=color, lw=1.3)
    out = np.isfinite(y) & ((y > hi + 1e-9) | (y < lo - 1e-9))
    if out.any():
        ax.plot(t[out], y[out], "x", color=color, ms=6, mew=1.6, label=f"outside the limits ({int(out.sum())})")


def _promise_ratio(res: RunResult, h: float) -> tuple[FloatArray, FloatArray]:
    """Per MPC tick: ``(t_k, max_j |y(t_{k+1}) - y_plan,1| / beta_1)`` (the promise holds where <= 1)."""
    tt, rr = [], []
    y = res.y
    for t0, yp, beta, _ in res.tube_plans:
        k = int(round(t0 / h)) + 1
        if yp.shape[0] < 2 or k >= y.shape[0] or not np.all(np.isfinite(y[k])):
            continue
        b = np.maximum(beta[1], 1e-300)
        tt.append(t0)
        rr.append(float(np.max(np.abs(y[k] - yp[1]) / b)))
    return np.asarray(tt), np.asarray(rr)


def _tube_plan_panels(res: RunResult, ax_of: dict[str, Axes], tags: Any, lims: Sequence[float] | None, h: float,
                      fig: plt.Figure) -> None:
    pu, yname = _units(res)[0], _units(res)[4]
    plans = res.tube_plans
    t, _ = _grid_times(res)
    # (1) each plan's output with its promised band, every few ticks, and the limits
    ax = ax_of["tube_plans"]
    cmap = plt.get_cmap("viridis")
    lo_t, hi_t = plans[0][0], plans[-1][0]
    step = max(1, len(plans) // 12)
    for t0, yp, beta, _ in plans[::step]:
        tt = t0 + h * np.arange(yp.shape[0])
        col = cmap(0.0 if hi_t == lo_t else (t0 - lo_t) / (hi_t - lo_t))
        ax.plot(tt, yp[:, 0], lw=0.9, color=col)
        ax.fill_between(tt, yp[:, 0] - beta[:, 0], yp[:, 0] + beta[:, 0], color=col, alpha=0.12, lw=0)
    ax.plot(t, _output(res), "k", lw=1.6, label=f"{yname} (plant)")
    if lims is not None:
        _draw_limits(ax, lims, t, _output(res))
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(lo_t, hi_t if hi_t > lo_t else lo_t + h))
    fig.colorbar(sm, ax=ax, label="MPC tick time [s]", pad=0.01)
    ax.set(xlabel="t [s]", ylabel=f"output [{pu}]",
           title=f"({next(tags)}) plans with their tube y_plan +- beta (every {step} MPC ticks)")
    # (2) the dynamic tube's gains along a plan: the plan whose gains vary most (the trade at work), else the
    # plan whose tube comes closest to a limit
    if "gains" in ax_of:
        ax = ax_of["gains"]
        i_best = 0
        spread = [float(np.ptp(k)) if np.size(k) else 0.0 for _, _, _, k in plans]
        if max(spread) > 0.02:
            i_best = int(np.argmax(spread))
        elif lims is not None:
            margin = [min(float(np.min(lims[1] - (yp[1:, 0] + b[1:, 0]))), float(np.min((yp[1:, 0] - b[1:, 0]) - lims[0])))
                      if yp.shape[0] > 1 else np.inf for _, yp, b, _ in plans]
            i_best = int(np.argmin(margin))
        t0, yp, beta, kap = plans[i_best]
        tt = t0 + h * np.arange(yp.shape[0])
        ax.plot(tt, 1e3 * beta[:, 0], color="C0", label="tube half-width beta [milli-unit]")
        ax.set(xlabel="t [s]", ylabel=f"beta [1e-3 {pu}]",
               title=f"({next(tags)}) the plan of t = {t0:.3g} s: its tube and the gains it chose")
        a2 = ax.twinx()
        a2.step(tt, kap, where="post", color="C1", label="gain kappa (0: the IDA-PBC law, 1: the fast gain)")
        a2.set_ylabel("kappa [-]")
        a2.set_ylim(-0.05, 1.05)
        if lims is not None:
            dist = np.minimum(lims[1] - yp[:, 0], yp[:, 0] - lims[0])
            ax.plot(tt, 1e3 * dist, color="C3", ls="--", lw=1.0, label="plan's distance to the nearest limit")
            top = 4.0 * float(np.max(beta[:, 0])) if np.all(np.isfinite(beta[:, 0])) else np.nan
            if np.isfinite(top) and top > 0.0:
                ax.set_ylim(0.0, 1e3 * top)     # the tube's scale: where the distance leaves it, there is room
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = a2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="best")
    # (3) the promise: the next true output against the plan's node 1, in units of beta_1
    ax = ax_of["promise"]
    tt, rr = _promise_ratio(res, h)
    ax.plot(tt, rr, "o", ms=3, color="C0", label="|y(t + h) - y_plan,1| / beta_1")
    ax.axhline(1.0, color="C3", lw=1.2, label="the promise (<= 1)")
    worst = float(np.max(rr)) if rr.size else float("nan")
    ax.set(xlabel="t [s]", ylabel="ratio [-]", ylim=(0.0, max(1.2, 1.1 * worst) if np.isfinite(worst) else 1.2),
           title=f"({next(tags)}) the promise at each MPC tick (worst {worst:.3g})")


def plot_method(results: Sequence[RunResult], path: str | Path, *, title: str = "") -> Path:
    """The method at work: several controllers on the same plant, the tube-MPC's tube and the limits.

    (a) the outputs with the reference, the output limits (samples outside marked x) and the tube
    of each tube-MPC (``y_plan,1 +- beta_1`` promised at each MPC tick for the next sample); (b) the
    output errors with the tolerance; (c) the applied inputs with the input limit; (d) when each
    controller had the MPC on. Runs without a tube simply have no band; nothing is drawn empty.
    """
    if not results:
        raise ValueError("plot_method needs at least one run.")
    r0 = results[0]
    pu, _, fu, _, yname = _units(r0)
    t, h = _grid_times(r0)
    lims = r0.metrics.get("output_limits")
    tol = r0.metrics.get("tolerance")
    tubes = [r for r in results if r.tube_plans]
    zoom = lims is not None and bool(tubes)
    fig, axs = _panel_grid(5 if zoom else 4, cols=2 if not zoom else 3, size=(6.2, 4.0))
    ax = axs[0]
    ax.plot(t, r0.y_ref[:, 0], "k--", lw=1.0, label="reference y_d")
    for i, r in enumerate(results):
        col = f"C{i}"
        v = r.metrics.get("output_limit_violations")
        lab = r.controller + (f" ({v} samples outside)" if lims is not None and v is not None else "")
        ax.plot(t, _output(r), color=col, lw=1.5, label=lab)
        if r.tube_plans:
            tb = np.array([p[0] + h for p in r.tube_plans if p[1].shape[0] > 1])
            yb = np.array([p[1][1, 0] for p in r.tube_plans if p[1].shape[0] > 1])
            bb = np.array([p[2][1, 0] for p in r.tube_plans if p[1].shape[0] > 1])
            ax.fill_between(tb, yb - bb, yb + bb, color=col, alpha=0.25, lw=0, step="mid",
                            label=f"{r.controller}: tube promised for the next sample")
    if lims is not None:
        lo, hi = float(lims[0]), float(lims[1])
        ax.axhline(hi, color="C3", lw=1.3, label="output limits")
        ax.axhline(lo, color="C3", lw=1.3)
        for i, r in enumerate(results):
            yy = _output(r)
            out = np.isfinite(yy) & ((yy > hi + 1e-9) | (yy < lo - 1e-9))
            if out.any():
                ax.plot(t[out], yy[out], "x", color=f"C{i}", ms=5)
        span = max(float(np.nanmax(r0.y_ref[:, 0])) - float(np.nanmin(r0.y_ref[:, 0])), 1e-9)
        ax.set_ylim(min(lo, float(np.nanmin(r0.y_ref[:, 0]))) - 0.15 * span, max(hi, float(np.nanmax(r0.y_ref[:, 0]))) + 0.15 * span)
    ax.set(xlabel="t [s]", ylabel=f"output {yname} [{pu}]", title="(a) output, limits and the tube")
    ax = axs[1]
    for i, r in enumerate(results):
        ax.plot(t, r.y_ref[:, 0] - _output(r), color=f"C{i}", lw=1.4, label=r.controller)
    if tol is not None:
        ax.axhline(tol, color="k", ls=":", lw=1, label="+/- tolerance (Algorithm 1)")
        ax.axhline(-tol, color="k", ls=":", lw=1)
    ax.set(xlabel="t [s]", ylabel=f"y_d - {yname} [{pu}]", title="(b) output error")
    ax = axs[2]
    for i, r in enumerate(results):
        ax.step(r.log["t"], r.log["u_plant"][:, 0], where="post", color=f"C{i}", lw=1.2, label=r.controller)
    umax = r0.metrics.get("input_limit")
    if umax is not None:
        ax.axhline(umax, color="C3", lw=1.2, label="input limit")
        ax.axhline(-umax, color="C3", lw=1.2)
    ax.set(xlabel="t [s]", ylabel=f"input [{fu}]", title="(c) applied input")
    ax = axs[3]
    for i, r in enumerate(results):
        on = np.asarray(r.log["used_mpc"], dtype=float)
        ax.step(r.log["t"], i + 0.8 * on, where="post", color=f"C{i}", lw=1.6,
                label=f"{r.controller}: {int(on.sum())} MPC ticks")
    ax.set_yticks(range(len(results)), [r.controller for r in results])
    ax.set(xlabel="t [s]", title="(d) MPC on (raised) or off, per controller")
    if zoom:
        # (e) close to the limit the tube-MPC rides: its tube, the limit, and where the others cross it
        assert lims is not None
        ax = axs[4]
        r = tubes[0]
        i_r = results.index(r)
        y_r = _output(r)
        lo, hi = float(lims[0]), float(lims[1])
        upper = np.nanmax(y_r) > 0.5 * (lo + hi)
        lim = hi if upper else lo
        tb = np.array([p[0] + h for p in r.tube_plans if p[1].shape[0] > 1])
        yb = np.array([p[1][1, 0] for p in r.tube_plans if p[1].shape[0] > 1])
        bb = np.array([p[2][1, 0] for p in r.tube_plans if p[1].shape[0] > 1])
        for i, rr in enumerate(results):
            ax.plot(t, _output(rr), color=f"C{i}", lw=1.5, label=rr.controller)
        ax.fill_between(tb, yb - bb, yb + bb, color=f"C{i_r}", alpha=0.3, lw=0, step="mid",
                        label="tube promised for the next sample")
        ax.axhline(lim, color="C3", lw=1.3, label="output limit")
        gap = np.abs(y_r - lim)
        w = float(np.nanmedian(bb)) if bb.size else 0.0
        pad = max(8.0 * w, 2.0 * float(np.nanmin(gap)) if np.any(np.isfinite(gap)) else 0.0, 1e-9)
        near = gap < pad
        ax.set_ylim(lim - pad, lim + pad)
        if np.any(near):
            tn = t[near]
            ax.set_xlim(float(tn[0]) - h, float(tn[-1]) + h)
        ax.set(xlabel="t [s]", ylabel=f"output {yname} [{pu}]", title="(e) close to the limit")
    for k, a in enumerate(axs):
        a.grid(alpha=0.3)
        if k < 4:
            a.set_xlim(0.0, float(t[-1]))
        a.legend(fontsize=8, loc="best")
    fig.suptitle(title or f"{r0.scenario}: " + ", ".join(r.controller for r in results))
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

