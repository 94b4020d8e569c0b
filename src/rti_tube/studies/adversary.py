"""A reusable adversary: disturbances chosen to break a tube's promise, inside the bounds it declares.

A scenario declares what its tube must hold for: bounds on unknown generalized forces
(``Scenario.tube_force``), on the measurement error (``tube_measurement``) and a set of plants
(``tube_plant_params``, e.g. the ends of a damping range). An :class:`Attack` is one way to choose
the true disturbance inside those bounds:

* ``"constant"``: a constant force at the bound, with the given signs per coordinate;
* ``"switching"``: the same, its signs flipped at chosen ticks;
* ``"bang_bang"``: the force that maximizes the output's deviation ``node`` periods ahead of the
  ancillary loop linearized at the target (the signs of its impulse response, switching within a
  period), repeated every ``node`` periods, pushed towards ``direction``;
* ``"random"``: a random bang-bang force, its signs redrawn at every quadrature point;

on the plant of the scenario or one of its plant set (``plant``), with a measurement error at the bound
(``measurement="worst"``: the sign that hides the output's motion towards ``direction``) or
uniform inside it (``"random"``). :func:`run_attack` runs a scenario's closed loop under an attack
and reports what the tube promised: output-limit violations of the true plant and, at every MPC
tick, the ratio of the next true output's distance from the plan's node 1 to the promised
``beta_1`` (at most 1 when the promise holds).

The force of the plant enters as ``M q'' + g = A u - delta`` (eq. 8); an attack's force replaces
the scenario's own constant disturbance (the declared bound covers it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.linalg

from .._typing import FloatArray
from .._validate import integer, one_of
from ..ancillary.conditions import linearize_closed_loop
from ..ancillary.sampled_tube import _zoh
from ..control.rti import RTIStatus
from ..errors import SettingsError
from ..sim.plant import Plant
from .experiment import Setup, build, diverged, wire
from .scenarios import Scenario

__all__ = ["Attack", "AttackResult", "attacks_for", "run_attack"]

#: Sub-steps per period of the plant under an attack (the force may switch sign between them).
SUBSTEPS = 8


@dataclass(frozen=True, kw_only=True)
class Attack:
    """One adversarial disturbance inside a scenario's declared bounds (module docstring).

    Attributes
    ----------
    name : str
    kind : {"constant", "switching", "bang_bang", "random"}
    signs : tuple of float
        ``"constant"``, ``"switching"``: the sign (+1, -1 or 0) of the force on each coordinate.
    switch_ticks : tuple of int
        ``"switching"``: the ticks at which every sign flips.
    node : int
        ``"bang_bang"``: the number of periods whose output deviation the force maximizes.
    direction : float
        ``"bang_bang"`` and ``measurement="worst"``: +1 pushes the output up, -1 down.
    measurement : {"none", "worst", "random"}
        The measurement error, at or inside ``Scenario.tube_measurement``.
    plant : tuple of (name, value)
        Parameters of the true plant instead of the scenario's own (``()``: the scenario's), e.g. an
        end of ``tube_plant_params``.
    seed : int
    """

    name: str
    kind: Literal["constant", "switching", "bang_bang", "random"] = "constant"
    signs: tuple[float, ...] = ()
    switch_ticks: tuple[int, ...] = ()
    node: int = 5
    direction: float = 1.0
    measurement: Literal["none", "worst", "random"] = "none"
    plant: tuple[tuple[str, float], ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        one_of(self.kind, "kind", ("constant", "switching", "bang_bang", "random"))
        one_of(self.measurement, "measurement", ("none", "worst", "random"))
        integer(self.node, "node", lo=1, hi=10**6)
        if self.direction not in (1.0, -1.0):
            raise SettingsError(f"`direction` must be +1 or -1, got {self.direction}.")
        if self.kind in ("constant", "switching") and not self.signs:
            raise SettingsError(f"an attack of kind {self.kind!r} needs `signs` (one per coordinate).")
        if any(s not in (-1.0, 0.0, 1.0) for s in self.signs):
            raise SettingsError(f"`signs` must be -1, 0 or +1, got {self.signs}.")


@dataclass
class AttackResult:
    """What happened under an attack (:func:`run_attack`).

    Attributes
    ----------
    attack : Attack
    controller : str
    t : ndarray, shape (K + 1,)
        Sample times [s].
    y : ndarray, shape (K + 1, ny)
        The true plant's output.
    u : ndarray, shape (K, m)
        The applied input.
    used_mpc : ndarray of bool, shape (K,)
    limit_excess : ndarray, shape (K + 1,)
        ``max(y - y_hi, y_lo - y, 0)`` over the outputs [output unit] (zero without limits).
    promise : ndarray, shape (K,)
        At each MPC tick ``k`` with a tube, ``max_j |y_j(t_{k+1}) - y_plan,1,j| / beta_1,j``; NaN elsewhere.
    finished : bool
        The run reached the end of the grid (not diverged).
    x : ndarray, shape (K + 1, 2 n)
        The true plant's state (NaN after a divergence).
    y_ref : ndarray, shape (K + 1, ny)
        The reference ``y_d`` at the sample times.
    extra : dict
        ``qp_failures``: ticks whose QP failed; ``qp_inaccurate``: ticks that applied an inexact QP iterate
        (``RTIStatus.INACCURATE``: solved to reduced accuracy or stopped at the iteration limit, D6);
        ``qp_iter_max``: the most ADMM iterations of one tick (``None`` without an MPC).
    """

    attack: Attack
    controller: str
    t: FloatArray
    y: FloatArray
    u: FloatArray
    used_mpc: FloatArray
    limit_excess: FloatArray
    promise: FloatArray
    finished: bool
    x: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    y_ref: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def violations(self) -> int:
        """Samples at which the true output is outside the limits."""
        return int(np.sum(self.limit_excess > 0.0))

    @property
    def broken_promises(self) -> int:
        """MPC ticks whose next true output left the promised ``beta_1`` about the plan's node 1."""
        p = self.promise[np.isfinite(self.promise)]
        return int(np.sum(p > 1.0))

    @property
    def worst_promise(self) -> float:
        p = self.promise[np.isfinite(self.promise)]
        return float(p.max()) if p.size else float("nan")


def attacks_for(sc: Scenario, *, seeds: Sequence[int] = (0, 1), node: int | None = None) -> list[Attack]:
    """The standard set of attacks for a scenario's declared bounds: constant at +-bound on each coordinate,
    one sign switch mid-run and one late, bang-bang towards either limit, random ones, the measurement
    error at its bound, each end of the plant set."""
    n = len(sc.x0) // 2
    K = sc.n_intervals
    nd = node if node is not None else max(2, min(10, sc.N_receding if sc.horizon == "receding" else 10))
    out: list[Attack] = []
    forced = [j for j in range(n) if (sc.tube_force[j] if sc.tube_force else 0.0) > 0.0]
    for j in forced:
        for s in (1.0, -1.0):
            sg = tuple(s if i == j else 0.0 for i in range(n))
            out.append(Attack(name=f"constant {'+' if s > 0 else '-'}f{j + 1}", kind="constant", signs=sg))
    if forced:
        allp = tuple(1.0 if j in forced else 0.0 for j in range(n))
        out.append(Attack(name="all forces +", kind="constant", signs=allp))
        out.append(Attack(name="switch at K/2", kind="switching", signs=allp, switch_ticks=(K // 2,)))
        out.append(Attack(name="switch at K/4 and 3K/4", kind="switching", signs=tuple(-s for s in allp),
                          switch_ticks=(K // 4, 3 * K // 4)))
        for d in (1.0, -1.0):
            out.append(Attack(name=f"bang-bang {nd} periods {'up' if d > 0 else 'down'}", kind="bang_bang", node=nd,
                              direction=d))
        for s in seeds:
            out.append(Attack(name=f"random {s}", kind="random", seed=int(s)))
    if any(sc.tube_measurement):
        for d in (1.0, -1.0):
            out.append(Attack(name=f"measurement {'up' if d > 0 else 'down'}", kind="bang_bang", node=nd, direction=d,
                              measurement="worst"))
        out.append(Attack(name="measurement random", kind="random", seed=7, measurement="random"))
    for pp in sc.tube_plant_params:
        out.append(Attack(name="plant " + ", ".join(f"{k}={v:g}" for k, v in pp), kind="bang_bang", node=nd,
                          plant=tuple(pp)))
    if not out:
        out.append(Attack(name="nominal", kind="random", seed=0))
    return out


class _Forces:
    """The force of an attack at tick ``k``, sub-step ``s``."""

    def __init__(self, attack: Attack, st: Setup, h: float, S: int) -> None:
        sc = st.scenario
        n = st.model.n
        self.attack, self.S, self.n = attack, S, n
        self.eps = np.zeros(n) if not sc.tube_force else np.asarray(sc.tube_force, dtype=np.float64)
        self.rng = np.random.default_rng(attack.seed)
        self.pattern: FloatArray | None = None
        if attack.kind == "bang_bang":
            self.pattern = self._bang_bang(st, h, S, attack.node, attack.direction)

    def _bang_bang(self, st: Setup, h: float, S: int, node: int, direction: float) -> FloatArray:
        """Signs (node, S, n) maximizing ``direction * C e_node`` of the linearized ancillary loop."""
        d, m = st.design, st.model
        sc = st.scenario
        r0 = st.reference.values[0]
        _, A, B, K = linearize_closed_loop(d, None, r=r0, k_a=sc.k_a)
        Phi, Gam = _zoh(A, B, h)
        F = Phi + Gam @ K
        n = m.n
        qs = d.q_star(r0)
        Minv = np.linalg.inv(m.mass_matrix(qs))
        E = np.vstack([np.zeros((n, n)), Minv])
        C = np.zeros(2 * n)
        for i in range(n):
            dq = np.zeros(n)
            dq[i] = 1e-7
            C[i] = float((m.output(qs + dq) - m.output(qs - dq))[0] / 2e-7)
        sig = np.zeros((node, S, n))
        for l in range(node):
            psi = C @ np.linalg.matrix_power(F, node - 1 - l)
            for k in range(S):
                s_before_end = h - (k + 0.5) * h / S
                sig[l, k] = np.sign(psi @ scipy.linalg.expm(A * s_before_end) @ E)
        # the plant's force is -delta (eq. 8): delta = -sign pushes the output in `direction`
        return -direction * sig

    def force(self, k: int, s: int) -> FloatArray:
        a = self.attack
        if a.kind == "constant":
            return -np.asarray(a.signs) * self.eps
        if a.kind == "switching":
            flips = sum(1 for kk in a.switch_ticks if k >= kk)
            return -np.asarray(a.signs) * self.eps * (-1.0) ** flips
        if a.kind == "bang_bang":
            assert self.pattern is not None
            return self.pattern[k % a.node, s] * self.eps
        return self.rng.choice([-1.0, 1.0], size=self.n) * self.eps


def run_attack(sc: Scenario, controller: str, attack: Attack, *, setup: Setup | None = None, mpc_always: bool = True,
               substeps: int = SUBSTEPS) -> AttackResult:
    """Run the scenario's loop under an attack (module docstring); ``mpc_always`` keeps the MPC on at every tick."""
    if sc.inner_substeps > 1 or sc.input_hold != "zoh":
        raise SettingsError("run_attack runs loops whose input is held over the period (inner_substeps = 1, "
                            "input_hold = 'zoh').")
    st = setup or build(sc)
    loop = wire(st, controller, mpc_always=mpc_always)
    sup, obs = loop.supervisor, loop.observer
    ctrl = sup.ctrl
    try:
        model = st.model.with_params(**dict(attack.plant)) if attack.plant else st.plant_model
    except (KeyError, ValueError) as exc:
        raise SettingsError(f"attack {attack.name!r}: bad `plant`: {exc}") from None
    plant = Plant(model, integrator=sc.plant_integrator)
    h, K, n = sc.h, sc.n_intervals, st.model.n
    S = int(substeps)
    forces = _Forces(attack, st, h, S)
    mbound = np.zeros(2 * n) if not sc.tube_measurement else np.asarray(sc.tube_measurement, dtype=np.float64)
    rng = np.random.default_rng(attack.seed + 1000)
    Cs = np.zeros(2 * n)
    qs = st.design.q_star(st.reference.values[0])
    for i in range(n):
        dq = np.zeros(n)
        dq[i] = 1e-7
        Cs[i] = float((st.model.output(qs + dq) - st.model.output(qs - dq))[0] / 2e-7)

    def sense(x: FloatArray) -> FloatArray:
        if attack.measurement == "none" or not np.any(mbound):
            return x
        if attack.measurement == "random":
            return x + rng.uniform(-1.0, 1.0, 2 * n) * mbound
        # hide the motion towards `direction`: the measured output lags behind the true one
        return x - attack.direction * np.where(Cs != 0.0, np.sign(Cs), 1.0) * mbound

    x = plant.reset(np.asarray(sc.x0, dtype=np.float64))
    sup.reset(sense(x))
    ny = st.model.ny
    ys = np.full((K + 1, ny), np.nan)
    ys[0] = st.model.output(x[:n])
    xs = np.full((K + 1, 2 * n), np.nan)
    xs[0] = x
    us = np.full((K, st.model.m), np.nan)
    used = np.zeros(K, dtype=bool)
    promise = np.full(K, np.nan)
    pending: tuple[int, FloatArray, FloatArray] | None = None
    finished = True
    for k in range(K):
        u = sup.step(sense(x), k * h)
        us[k] = u
        used[k] = bool(sup.active)
        pending = None
        if ctrl is not None and sup.active and ctrl.tr.tube_mode == "sampled":
            b1 = ctrl.tr.promise_at(ctrl.plan)[0][min(1, ctrl.tr.N - 1)]
            y1 = st.model.output(ctrl.tr.node_values(ctrl.plan, "q")[min(1, ctrl.tr.N - 1)])
            pending = (k, y1, b1)
        try:
            for s in range(S):
                plant.delta = forces.force(k, s)
                x = plant.step(u, h / S)
        except Exception:  # noqa: BLE001 - a diverging plant ends the run, recorded
            finished = False
            break
        if obs is not None:
            obs.applied = np.asarray(u, dtype=np.float64).copy()
        sup.input_applied(u)
        ys[k + 1] = st.model.output(x[:n])
        xs[k + 1] = x
        if pending is not None:
            kk, y1, b1 = pending
            promise[kk] = float(np.max(np.abs(ys[k + 1] - y1) / np.maximum(b1, 1e-300)))
        if diverged(x, st):
            finished = False
            break
    excess = np.zeros(K + 1)
    if sc.y_limits is not None:
        lo, hi = sc.y_limits
        fin = np.all(np.isfinite(ys), axis=1)
        excess[fin] = np.max(np.maximum(np.maximum(ys[fin] - hi, lo - ys[fin]), 0.0), axis=1)
    status = sup.log.view()["status"]
    y_ref = np.asarray(st.feedforward.y_ref[: K + 1], dtype=np.float64)
    return AttackResult(attack=attack, controller=controller, t=h * np.arange(K + 1), y=ys, u=us, used_mpc=used,
                        limit_excess=excess, promise=promise, finished=finished, x=xs, y_ref=y_ref,
                        extra={"qp_failures": int(np.sum(status == int(RTIStatus.FAILED))),
                               "qp_inaccurate": int(np.sum(status == int(RTIStatus.INACCURATE))),
                               "qp_iter_max": int(np.max(ctrl.log.qp_iter)) if ctrl is not None and ctrl.log.n else None})
