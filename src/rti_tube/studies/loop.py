"""Your own loop, seen: a summary and a figure of a :class:`~rti_tube.Supervisor` loop written by hand.

:func:`rti_tube.studies.run_scenario` returns a :class:`RunResult` with metrics and
:func:`plot_run` draws it. A loop written by hand (``sup.step`` / ``plant.step`` /
``sup.prepare_next`` in a ``for`` loop, a real plant, a test bench) has only the supervisor; its
records are :attr:`Supervisor.log` (:class:`~rti_tube.SupervisorLog`, one row per tick: time,
output error, applied / feed-forward / MPC inputs, tube rate and width, status, events, the state
used) and, with an MPC, :attr:`RTIController.log` (:class:`~rti_tube.RTILog`, one row per RTI tick:
the preparation and feedback times, QP iterations, status). From these two:

* :func:`summarize_loop` -- a :class:`LoopSummary`: errors, inputs, MPC ticks and windows, the tube
  width range, QP statuses, safety-layer events and the compute times, printable as a table;
* :func:`plot_loop` -- six panels: output with reference and the tube's output band, output
  error with the tolerance, inputs, tube width, MPC on/off with the safety-layer events, and
  the per-tick compute times.

Both read the logs only: call them after the loop (or between ticks); they allocate and are
not meant for the loop itself. matplotlib is imported by :func:`plot_loop` on first use.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .._typing import FloatArray
from ..control.rti import RTIStatus
from ..control.supervisor import Supervisor, TickEvent
from ..errors import UsageError
from .system import Units

if TYPE_CHECKING:  # pragma: no cover - typing only
    from matplotlib.figure import Figure

__all__ = ["LoopSummary", "summarize_loop", "loop_records", "plot_loop"]


@dataclass(frozen=True, slots=True)
class LoopSummary:
    """What a hand-written :class:`~rti_tube.Supervisor` loop did (:func:`summarize_loop`).

    Errors are ``|y_d - y|_inf`` at the ticks, in the output's unit; inputs in the input's unit;
    times in seconds unless named ``_ms``. ``str(summary)`` is a two-column table.

    Attributes
    ----------
    ticks : int
        Ticks in the supervisor's log.
    t_start, t_end, h : float
        Time of the first and the last tick and the sampling period [s].
    tolerance : float
        Output error above which Algorithm 1 switches the MPC on.
    max_abs_error, rms_error : float
        Largest and root-mean-square output error over the ticks (non-finite errors skipped).
    mpc_ticks : int
        Ticks whose input came from the MPC.
    mpc_windows : tuple of (float, float)
        Start and end times [s] of the runs of consecutive MPC ticks.
    max_abs_input : float
        Largest applied input ``max |u_k|``.
    tube : {"none", "continuous", "sampled"}
        The controller's tube: none (feed-forward only or P2), P3's continuous tube (width ``c``
        [J], an energy level of ``H_d``), or the sampled tube (width ``r_0^2``, squared, about the
        target).
    tube_width_range : tuple of (float, float) or None
        Smallest and largest tube width logged at the MPC ticks.
    qp_ok, qp_inaccurate, qp_failed : int
        MPC ticks whose QP was solved, solved to reduced accuracy, or failed (the shifted
        previous plan was applied then).
    fallbacks, faults, saturated, rejected_samples : int
        Ticks that applied the fallback input, that caught an exception, whose input was clipped
        to ``u_max``, and whose sample was replaced by the model's prediction.
    rti_ticks : int
        Rows of the controller's own log (MPC ticks, shadow ticks and priming iterations); 0
        without a controller.
    feedback_ms_median, feedback_ms_max, prepare_ms_median, prepare_ms_max : float
        Wall time of the feedback phase (measurement to input) and of the preparation phase
        [ms] over those rows (NaN without a controller).
    qp_iterations_median, qp_iterations_max : float
        ADMM iterations of the feedback QP over those rows (NaN without a controller).
    """

    ticks: int
    t_start: float
    t_end: float
    h: float
    tolerance: float
    max_abs_error: float
    rms_error: float
    mpc_ticks: int
    mpc_windows: tuple[tuple[float, float], ...]
    max_abs_input: float
    tube: str
    tube_width_range: tuple[float, float] | None
    qp_ok: int
    qp_inaccurate: int
    qp_failed: int
    fallbacks: int
    faults: int
    saturated: int
    rejected_samples: int
    rti_ticks: int
    feedback_ms_median: float
    feedback_ms_max: float
    prepare_ms_median: float
    prepare_ms_max: float
    qp_iterations_median: float
    qp_iterations_max: float

    def as_dict(self) -> dict[str, Any]:
        """The fields as a plain dict (JSON-ready: tuples become lists)."""
        d = asdict(self)
        d["mpc_windows"] = [list(w) for w in self.mpc_windows]
        if self.tube_width_range is not None:
            d["tube_width_range"] = list(self.tube_width_range)
        return d

    def __str__(self) -> str:
        return self.table()

    def table(self, *, timings: bool = True) -> str:
        """The summary as a two-column table; ``timings=False`` leaves out the wall times (they
        differ from run to run and machine to machine, the rest does not)."""
        def g(v: float) -> str:
            return "--" if not math.isfinite(v) else f"{v:.4g}"

        wins = ", ".join(f"{a:.4g}-{b:.4g}" for a, b in self.mpc_windows) or "none"
        width = ("--" if self.tube_width_range is None
                 else f"{g(self.tube_width_range[0])} .. {g(self.tube_width_range[1])}")
        rows = [
            ("ticks", f"{self.ticks} (t = {g(self.t_start)} .. {g(self.t_end)} s, h = {g(self.h)} s)"),
            ("max |y_d - y|", f"{g(self.max_abs_error)} (tolerance {g(self.tolerance)})"),
            ("RMS error", g(self.rms_error)),
            ("MPC ticks", f"{self.mpc_ticks} of {self.ticks}"),
            ("MPC on [s]", wins),
            ("max |u|", g(self.max_abs_input)),
            ("tube", self.tube + ("" if self.tube == "none" else
                                  f", width {width}" if self.tube == "continuous" else
                                  f" (about the plan), squared norm width about the target r_0^2 {width}")),
            ("QPs", f"{self.qp_ok} solved, {self.qp_inaccurate} inaccurate, {self.qp_failed} failed"),
            ("safety layer", f"{self.fallbacks} fallback, {self.faults} fault, {self.saturated} saturated, "
                             f"{self.rejected_samples} rejected samples"),
            ("RTI ticks", str(self.rti_ticks)),
            ("QP iterations", f"median {g(self.qp_iterations_median)}, max {g(self.qp_iterations_max)}"),
        ]
        if timings:
            rows += [("feedback [ms]", f"median {g(self.feedback_ms_median)}, max {g(self.feedback_ms_max)}"),
                     ("preparation [ms]", f"median {g(self.prepare_ms_median)}, max {g(self.prepare_ms_max)}")]
        w = max(len(k) for k, _ in rows)
        return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def _check(sup: Supervisor) -> int:
    if not isinstance(sup, Supervisor):
        raise UsageError(f"expected a Supervisor (its log is read), got {type(sup).__name__}.")
    return int(sup.log.n)


def _tube_kind(sup: Supervisor) -> str:
    ctrl = sup.ctrl
    if ctrl is None or ctrl.tr.kind != "P3":
        return "none"
    return "sampled" if ctrl.tr.tube_mode == "sampled" else "continuous"


def _windows(t: FloatArray, used: np.ndarray) -> tuple[tuple[float, float], ...]:
    out: list[tuple[float, float]] = []
    start: float | None = None
    for k in range(t.shape[0]):
        if used[k] and start is None:
            start = float(t[k])
        if start is not None and (not used[k] or k == t.shape[0] - 1):
            out.append((start, float(t[k - 1] if not used[k] else t[k])))
            start = None
    return tuple(out)


def _stat(a: FloatArray, fn: Any) -> float:
    a = a[np.isfinite(a)]
    return float(fn(a)) if a.size else math.nan


def summarize_loop(sup: Supervisor) -> LoopSummary:
    """Summarize the ticks in ``sup.log`` (and its controller's log): a :class:`LoopSummary`.

    Parameters
    ----------
    sup : Supervisor
        A supervisor after (part of) a loop; its log is read, nothing is changed.

    Raises
    ------
    UsageError
        ``sup`` is not a :class:`~rti_tube.Supervisor`, or its log has no tick (call it after
        the loop).
    """
    n = _check(sup)
    if n == 0:
        raise UsageError("the supervisor's log has no tick: summarize after the loop (sup.step ...).")
    lg = sup.log
    t = lg.t[:n]
    e = lg.e[:n]
    used = lg.used_mpc[:n]
    ev = lg.events[:n]
    st = lg.status[:n][used]
    ef = e[np.isfinite(e)]
    kind = _tube_kind(sup)
    c = lg.c[:n][used]
    c = c[np.isfinite(c)]
    ctrl = sup.ctrl
    if ctrl is not None and ctrl.log.n:
        fb = np.asarray(ctrl.log.t_feedback) * 1e3
        pr = np.asarray(ctrl.log.t_prepare) * 1e3
        it = np.asarray(ctrl.log.qp_iter, dtype=np.float64)
    else:
        fb = pr = it = np.zeros(0)

    def flag(f: TickEvent) -> int:
        return int(np.count_nonzero(ev & int(f)))

    return LoopSummary(
        ticks=n, t_start=float(t[0]), t_end=float(t[-1]), h=float(sup.ff.h), tolerance=float(sup.settings.tolerance),
        max_abs_error=float(np.max(ef)) if ef.size else math.nan,
        rms_error=float(np.sqrt(np.mean(ef ** 2))) if ef.size else math.nan,
        mpc_ticks=int(np.count_nonzero(used)), mpc_windows=_windows(t, used),
        max_abs_input=float(np.max(np.abs(lg.u_applied[:n]))),
        tube=kind, tube_width_range=(float(c.min()), float(c.max())) if (kind != "none" and c.size) else None,
        qp_ok=int(np.count_nonzero(st == int(RTIStatus.OK))),
        qp_inaccurate=int(np.count_nonzero(st == int(RTIStatus.INACCURATE))),
        qp_failed=int(np.count_nonzero((st != int(RTIStatus.OK)) & (st != int(RTIStatus.INACCURATE)))),
        fallbacks=flag(TickEvent.FALLBACK), faults=flag(TickEvent.FAULT), saturated=flag(TickEvent.SATURATED),
        rejected_samples=int(np.count_nonzero(ev & int(TickEvent.rejected_sample()))),
        rti_ticks=int(fb.shape[0]),
        feedback_ms_median=_stat(fb, np.median), feedback_ms_max=_stat(fb, np.max),
        prepare_ms_median=_stat(pr, np.median), prepare_ms_max=_stat(pr, np.max),
        qp_iterations_median=_stat(it, np.median), qp_iterations_max=_stat(it, np.max),
    )


def loop_records(sup: Supervisor) -> dict[str, FloatArray]:
    """The per-tick records of a loop, as arrays over the ticks (copies), with what the log does not hold.

    Everything of ``sup.log.view()`` (``t``, ``e``, ``used_mpc``, ``u_applied``, ``u_ff``, ``u_mpc``,
    ``alpha``, ``c``, ``x``, ...) and:

    * ``y``, shape (ticks, ny): the output ``h(q)`` of the state each tick used;
    * ``y_ref``, shape (ticks, ny): the reference ``y_d(t_k)``;
    * ``band``, shape (ticks, ny): the half-width of the tube's output band at the MPC ticks (NaN
      elsewhere and without a tube): inside the continuous tube ``{H_d <= c}`` the output stays
      within ``sqrt(2 kappa c)`` of the target's (:meth:`IdaPbcDesign.output_error_gain`); inside
      the sampled tube of squared width ``r_0^2`` within ``kappa_y r_0`` (:class:`SampledTube`);
    * ``y_star``, shape (ticks, ny): the output at the target ``q*(y_d, dtil)`` the band is
      centred on (NaN without a design).
    """
    n = _check(sup)
    rec = sup.log.view()
    model = sup.model
    nq = model.n
    ny = int(sup.ff.y_ref.shape[1])
    y = np.full((n, ny), np.nan)
    yref = np.full((n, ny), np.nan)
    ystar = np.full((n, ny), np.nan)
    band = np.full((n, ny), np.nan)
    kind = _tube_kind(sup)
    design = sup.design
    kappa_y = None
    if kind == "sampled" and sup.ctrl is not None and sup.ctrl.tr.sampled is not None:
        kappa_y = np.asarray(sup.ctrl.tr.sampled.tube.kappa_y, dtype=np.float64)
    for k in range(n):
        xk = rec["x"][k]
        yref[k] = sup.y_ref(float(rec["t"][k]))
        if np.all(np.isfinite(xk)):
            y[k] = model.output(xk[:nq])
        if design is None:
            continue
        dk = rec["dtil"][k]
        try:
            ystar[k] = model.output(design.q_star(yref[k], dk))
        except Exception:  # noqa: BLE001 - a target that cannot be evaluated leaves NaN (a figure, not a check)
            continue
        ck = float(rec["c"][k])
        if not (rec["used_mpc"][k] and math.isfinite(ck) and ck >= 0.0):
            continue
        if kind == "continuous":
            band[k] = np.sqrt(2.0 * np.asarray(design.output_error_gain(yref[k], dk)) * ck)
        elif kappa_y is not None:
            band[k] = kappa_y * math.sqrt(ck)
    rec["y"] = y
    rec["y_ref"] = yref
    rec["y_star"] = ystar
    rec["band"] = band
    return rec


def plot_loop(sup: Supervisor, path: str | Path | None = None, *, title: str | None = None,
              units: Units | None = None) -> Figure:
    """Six panels of a hand-written loop, from ``sup.log`` and its controller's log.

    (a) output ``y`` and reference ``y_d``, with the tube's output band about the target at the
    MPC ticks (:func:`loop_records`); (b) output error ``|y_d - y|`` and the tolerance of
    Algorithm 1; (c) inputs: applied, feed-forward ``u_ff`` and the MPC's ``u_1``; (d) the tube
    width logged at the MPC ticks; (e) MPC on/off and the ticks with a fallback, fault, clipped
    input or rejected sample; (f) feedback and preparation time per RTI tick [ms] and the QP
    iterations. Shaded spans mark the MPC ticks.

    Parameters
    ----------
    sup : Supervisor
        After (part of) a loop.
    path : path, optional
        Where to write the figure (the suffix picks the format, e.g. ``.png``, ``.pdf``).
    title : str, optional
        The figure's title (default: the controller kind and the tick count).
    units : Units, optional
        Units and names for the axes (a :class:`~rti_tube.Units`; a :class:`~rti_tube.System`'s
        ``units``).

    Returns
    -------
    matplotlib.figure.Figure
        The figure (not closed: ``plt.close(fig)`` when drawing many).
    """
    import matplotlib.pyplot as plt

    n = _check(sup)
    if n == 0:
        raise UsageError("the supervisor's log has no tick: plot after the loop (sup.step ...).")
    un = units or Units()
    if not isinstance(un, Units):
        raise UsageError(f"`units` must be a Units, got {type(un).__name__}.")
    rec = loop_records(sup)
    s = summarize_loop(sup)
    t = rec["t"]
    used = rec["used_mpc"].astype(bool)
    h = s.h
    fig, axs = plt.subplots(2, 3, figsize=(15, 8), constrained_layout=True)

    def shade(ax: Any, label: bool = False) -> None:
        for i, (a, b) in enumerate(s.mpc_windows):
            ax.axvspan(a, b + h, color="tab:orange", alpha=0.13, lw=0, label="MPC on" if (label and i == 0) else None)

    ny = rec["y"].shape[1]
    ax = axs[0, 0]
    shade(ax, label=True)
    for j in range(ny):
        sfx = f"[{j}]" if ny > 1 else ""
        lo, hi = rec["y_star"][:, j] - rec["band"][:, j], rec["y_star"][:, j] + rec["band"][:, j]
        if np.any(np.isfinite(lo)):
            ax.fill_between(t, lo, hi, step="post", color="C2", alpha=0.25, lw=0,
                            label=f"tube's output band{sfx} (MPC ticks)")
        ax.plot(t, rec["y"][:, j], color=f"C{j}", label=f"{un.output}{sfx}")
        ax.plot(t, rec["y_ref"][:, j], "k--", lw=1, label=f"reference y_d{sfx}")
    ax.set(xlabel="t [s]", ylabel=f"output [{un.position}]", title="(a) output")
    ax.legend(fontsize=8, loc="best")

    ax = axs[0, 1]
    shade(ax)
    ax.plot(t, rec["e"], color="C3", label="|y_d - y|")
    ax.axhline(s.tolerance, color="k", ls=":", lw=1, label="tolerance (MPC on above)")
    ax.set(xlabel="t [s]", ylabel=f"output error [{un.position}]", title="(b) output error")
    ax.legend(fontsize=8, loc="best")

    ax = axs[0, 2]
    shade(ax)
    m = rec["u_applied"].shape[1]
    for j in range(m):
        sfx = f"[{j}]" if m > 1 else ""
        ax.step(t, rec["u_applied"][:, j], where="post", color=f"C{j}", label=f"u applied{sfx}")
        ax.step(t, rec["u_ff"][:, j], where="post", ls="--", color=f"C{j + 1}", label=f"u_ff (feed-forward){sfx}")
        ax.plot(t, rec["u_mpc"][:, j], ".", ms=4, color=f"C{j + 2}", label=f"u_1 (MPC){sfx}")
    ax.set(xlabel="t [s]", ylabel=f"input [{un.input}]", title="(c) inputs")
    ax.legend(fontsize=8, loc="best")

    ax = axs[1, 0]
    shade(ax)
    if s.tube == "none":
        ax.text(0.5, 0.5, "no tube (feed-forward only or P2)", transform=ax.transAxes, ha="center", va="center",
                color="0.4")
    else:
        lab = "r_0^2, measured about the target" if s.tube == "sampled" else "c (tube width, energy level)"
        ax.plot(t, np.where(used, rec["c"], np.nan), "o", ms=3, color="b", label=lab)
        ax.plot(t + h, np.where(used, rec["c_plan"], np.nan), "v", ms=3, color="C3", label="promised for t + h")
        ax.legend(fontsize=8, loc="best")
    ax.set(xlabel="t [s]", ylabel="W [-]" if s.tube == "sampled" else "c [J]", title="(d) tube width")

    ax = axs[1, 1]
    ax.step(t, used.astype(float), where="post", color="tab:orange", label="MPC on")
    ev = rec["events"].astype(np.int64)
    marks = [(TickEvent.FALLBACK, "fallback", "v"), (TickEvent.FAULT, "fault", "x"),
             (TickEvent.SATURATED, "input clipped", "^"), (TickEvent.rejected_sample(), "sample rejected", "s")]
    for i, (f, lab, mk) in enumerate(marks):
        hit = (ev & int(f)) != 0
        if np.any(hit):
            ax.plot(t[hit], np.full(int(hit.sum()), 1.15 + 0.1 * i), mk, ms=5, ls="none", label=lab)
    ax.set(xlabel="t [s]", ylabel="on (1) / off (0)", title="(e) MPC and the safety layer", ylim=(-0.1, 1.6))
    ax.legend(fontsize=8, loc="center right")

    ax = axs[1, 2]
    ctrl = sup.ctrl
    if ctrl is not None and ctrl.log.n:
        tr = np.asarray(ctrl.log.t)
        ax.plot(tr, np.asarray(ctrl.log.t_feedback) * 1e3, ".", ms=4, label="feedback (sample to input)")
        ax.plot(tr, np.asarray(ctrl.log.t_prepare) * 1e3, ".", ms=4, label="preparation")
        ax.set(ylabel="wall time [ms]")
        ax2 = ax.twinx()
        ax2.plot(tr, np.asarray(ctrl.log.qp_iter), "+", ms=5, color="0.4", label="QP iterations")
        ax2.set(ylabel="QP iterations")
        ax2.legend(fontsize=8, loc="upper right")
        ax.legend(fontsize=8, loc="upper left")
    else:
        ax.text(0.5, 0.5, "no controller", transform=ax.transAxes, ha="center", va="center", color="0.4")
    ax.set(xlabel="t [s]", title="(f) compute per RTI tick")

    for a in axs.flat:
        a.grid(alpha=0.3)
        a.set_xlim(s.t_start, s.t_end + h)
    kindname = "feed-forward only" if ctrl is None else f"{ctrl.tr.kind}" + (
        f", {s.tube} tube" if s.tube != "none" else "")
    fig.suptitle(title or f"Supervisor loop ({kindname}): {s.ticks} ticks, {s.mpc_ticks} with the MPC")
    if path is not None:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(p, dpi=110)
    return fig
