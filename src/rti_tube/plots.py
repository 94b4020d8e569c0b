"""Figures laid out like the paper's panels (the only matplotlib import in src/)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .experiment import RunResult  # noqa: E402
from .realtime import RealtimeResult  # noqa: E402

__all__ = ["plot_run", "plot_comparison", "plot_tick_histogram"]

_UNITS = {"two_mass": ("m", "m/s", "N", "x"), "inertia_wheel": ("rad", "rad/s", "N m", "q")}


def plot_run(res: RunResult, system: str, path: str | Path, *, title: str | None = None) -> Path:
    """Nine panels as in Fig. 3/9: error, inputs, positions, velocities, phase portrait, alpha,
    alpha', planned c per MPC iteration, tube geometry."""
    pu, vu, fu, sym = _UNITS[system]
    t = np.arange(res.x.shape[0]) * (res.log["t"][1] - res.log["t"][0] if res.log["t"].shape[0] > 1 else 1.0)
    tk = res.log["t"]
    used = res.log["used_mpc"]
    fig, axs = plt.subplots(3, 3, figsize=(15, 11), constrained_layout=True)
    yd = res.y_ref[:, 0]
    y = res.x[:, 1]
    ax = axs[0, 0]
    ax.plot(t, 100 * (yd - y) / max(np.max(np.abs(yd)), 1e-12), color="C3")
    ax.set(xlabel="t [s]", ylabel="relative output error [%]", title="(a) output error")
    ax = axs[0, 1]
    ax.step(tk, res.log["u_applied"][:, 0], where="post", label="u (applied)")
    ax.step(tk, res.log["u_ff"][:, 0], where="post", ls="--", label="u_ff (P1)")
    ufb = np.where(used, res.log["u_applied"][:, 0], np.nan)
    ax.step(tk, ufb, where="post", lw=2.5, alpha=0.6, label="u_fb (MPC on)")
    ax.set(xlabel="t [s]", ylabel=f"input [{fu}]", title="(b) inputs")
    ax.legend(fontsize=8)
    ax = axs[0, 2]
    ax.plot(t, res.x[:, 0], label=f"{sym}1")
    ax.plot(t, y, label=f"{sym}2 (output)")
    ax.plot(t, yd, "k--", label="reference")
    ax.set(xlabel="t [s]", ylabel=f"position [{pu}]", title="(c) positions")
    ax.legend(fontsize=8)
    ax = axs[1, 0]
    ax.plot(t, res.x[:, 2], label=f"{sym}1'")
    ax.plot(t, res.x[:, 3], label=f"{sym}2'")
    ax.set(xlabel="t [s]", ylabel=f"velocity [{vu}]", title="(d) velocities")
    ax.legend(fontsize=8)
    ax = axs[1, 1]
    ax.plot(res.x[:, 0], res.x[:, 2])
    ax.plot(res.x[0, 0], res.x[0, 2], "o", label="start")
    ax.set(xlabel=f"{sym}1 [{pu}]", ylabel=f"{sym}1' [{vu}]", title=f"(e) phase portrait of {sym}1")
    ax.legend(fontsize=8)
    ax = axs[1, 2]
    ax.plot(tk, res.log["alpha"], "o-", ms=3)
    ax.set(xlabel="t [s]", ylabel="alpha [-]", title="(f) alpha (first node of P3)")
    ax = axs[2, 0]
    al = res.log["alpha"]
    dal = np.full_like(al, np.nan)
    dal[1:] = np.diff(al) / max(tk[1] - tk[0], 1e-12) if tk.shape[0] > 1 else np.nan
    ax.plot(tk, dal, "o-", ms=3)
    ax.set(xlabel="t [s]", ylabel="alpha' [1/s]", title="(g) alpha'")
    ax = axs[2, 1]
    h = tk[1] - tk[0] if tk.shape[0] > 1 else 1.0
    for t0, c in res.plans_c[:60]:
        ax.plot(t0 + h * np.arange(c.shape[0]), c, lw=0.8)
    ax.set(xlabel="t [s]", ylabel="c [J]", title="(h) planned tube width per MPC iteration")
    ax = axs[2, 2]
    c1 = res.log["c"]
    ax.plot(tk, c1, "b-", label="c (first node)")
    ax.plot(tk, -c1, "b:", label="-c")
    ax.set(xlabel="t [s]", ylabel="c [J]", title="(i) tube geometry")
    ax.legend(fontsize=8)
    for a in axs.flat:
        a.grid(alpha=0.3)
    for a in (axs[1, 2], axs[2, 0], axs[2, 2]):
        a.ticklabel_format(axis="y", useOffset=False)
        a.set_xlim(t[0], t[-1])
    fig.suptitle(title or f"{res.scenario}: {res.controller}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_comparison(results: list[RunResult], system: str, path: str | Path, *, title: str = "") -> Path:
    """Output and output error of several controllers on the same scenario (Fig. 4, 10)."""
    pu = _UNITS[system][0]
    fig, axs = plt.subplots(1, 2, figsize=(13, 4.5), constrained_layout=True)
    for r in results:
        h = r.log["t"][1] - r.log["t"][0] if r.log["t"].shape[0] > 1 else 1.0
        t = np.arange(r.x.shape[0]) * h
        axs[0].plot(t, r.x[:, 1], label=r.controller)
        axs[1].plot(t, r.y_ref[:, 0] - r.x[:, 1], label=r.controller)
    if results:
        r = results[0]
        h = r.log["t"][1] - r.log["t"][0] if r.log["t"].shape[0] > 1 else 1.0
        axs[0].plot(np.arange(r.x.shape[0]) * h, r.y_ref[:, 0], "k--", label="reference")
    axs[0].set(xlabel="t [s]", ylabel=f"output [{pu}]", title="(a) output")
    axs[1].set(xlabel="t [s]", ylabel=f"output error [{pu}]", title="(b) output error")
    for a in axs:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    miss = log.missed[:n]
    k = np.arange(n)
    fig, axs = plt.subplots(1, 3, figsize=(17, 4.6), constrained_layout=True)
    ax = axs[0]
    pos = np.concatenate([comp, resp, [dl]])
    pos = pos[np.isfinite(pos) & (pos > 0)]
    lo, hi = (0.5 * pos.min(), 2.0 * pos.max()) if pos.size else (0.1 * dl, 10 * dl)
    bins = np.geomspace(lo, hi, 60)
    ax.hist(comp, bins=bins, alpha=0.7, label="compute (start to finish)")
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
    other = np.maximum(comp - tp - tf, 0.0)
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
