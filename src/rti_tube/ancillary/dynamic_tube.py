"""The sampled dynamic tube: the ancillary gain as a decision per node, and the exact tightening it buys.

The sampled tube about the plan (:mod:`rti_tube.ancillary.sampled_tube`, docs/decisions.md F3)
bounds the error ``e = x_true - x_plan`` of the sampled loop ``e_{i+1} = F e_i + w_i`` with a
*fixed* ancillary gain, so its width is data. The paper's dynamic tube trades the width against
the ancillary effort: Remark 1's extra damping injection ``k_v' = k_v + alpha c`` is a decision.
The sampled analogue (docs/decisions.md D1-D4) gives every interval ``i`` of the plan its own gain

    K(kappa_i) = K_0 + kappa_i K_1,        0 <= kappa_i <= kappa_max,

``K_0`` the linearized ancillary law (``k_a u_ida``, the static tube) and ``K_1`` a direction of
extra feedback (:class:`TubeGain`: the paper's damping injection, or a fast output-regulating
gain). Under the zero-order hold ``F(kappa) = Phi + Gamma K(kappa)`` is affine in ``kappa``, and
the worst case of the output error at node ``i`` over every disturbance inside the declared
bounds is, exactly for the linearized loop (variation of constants and the triangle inequality
are tight: a bang-bang force attains it),

    beta_i(kappa) = max_p [ sum_l ( sum_c eps_c int_0^h |psi_il e^{A s} E_c| ds + |psi_il| d
                                     + sum_k zeta_lk int_0^h |psi_il e^{A s} dA_k| ds )
                            + |psi_i,-1| m ],
    psi_il = C Phi(i, l+1) = C F(kappa_{i-1}) ... F(kappa_{l+1}),

with ``eps`` the force bounds, ``d`` the plan's one-step prediction error, ``m`` the measurement
error, ``zeta_l >= |dq_k|`` the plan's own velocity where a plant of the damping set differs from
the model (``dA_k``), and ``p`` over that set. The same with the row ``k_a K(kappa_i)`` instead of
``C`` bounds the ancillary action at node ``i``: the input limit keeps that much in reserve.

:func:`tightening_into` evaluates ``beta`` and its exact (sub)gradient in every ``kappa_j`` and
``zeta_l`` in ``O(N^2 S n)`` without allocating: one backward pass per row for ``psi`` and the
signed sums ``v_l = d|.|/d psi``, one forward pass ``Y_{j+1} = F_j Y_j + v_j`` for
``d beta_i / d kappa_j = psi_ij K_1-part_j Y_j``. :func:`dynamic_tightening` is the direct
(allocating) reference the tests compare it with.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
import scipy.linalg
from numba import njit

from .._typing import ArrayLike, FloatArray, IntArray
from .._validate import integer, one_of, optional_real, real
from ..errors import ModelError, SettingsError
from ..models.base import MechanicalModel
from .conditions import linearize_closed_loop
from .ida_pbc import IdaPbcDesign
from .sampled_tube import TubeBounds, _zoh

__all__ = ["TubeGain", "GainDirections", "gain_directions", "TubeWindow", "tube_window", "mismatch_basis",
           "WindowAlongPlan", "tightening_into",
           "evaluate_tightening", "dynamic_tightening", "QUADRATURE_POINTS"]

#: Midpoint quadrature points per period of the forces' and damper's responses ``int_0^h |psi e^{As} E| ds``.
QUADRATURE_POINTS = 16


@dataclass(frozen=True, slots=True, kw_only=True)
class TubeGain:
    """The gain the dynamic tube may choose per node (docs/decisions.md D1).

    Attributes
    ----------
    kind : {"fast", "damping"}
        The direction ``K_1`` of extra feedback. ``"damping"``: the paper's Remark 1, extra damping
        injection on the collocated output, ``k_v' = k_v + kappa`` (``kappa`` in the unit of ``k_v``;
        ``kappa = alpha c`` of eq. 24). ``"fast"`` (default): from the ancillary law's gain towards a
        fast output-regulating gain ``K_f`` (a discrete LQR of the sampled model with its weight on
        the tracked output), ``K(kappa) = (1 - kappa) K_0 + kappa K_f`` (``kappa`` dimensionless).
        The damping direction cannot narrow the tube far ahead: the slow mode of the loop does not
        move with it (docs/decisions.md D1 has the numbers).
    kappa_max : float, optional
        Largest gain a node may choose. ``None``: 1 for ``"fast"``; ``k_v`` for ``"damping"`` (the
        paper's ``alpha c <= k_v``).
    weight : float or "tube"
        Cost of the gain, ``weight * sum_i kappa_i^2 h`` (the paper's ``gamma_obj alpha^2``)
        [1/s per kappa^2]. ``"tube"``: the tracking weight times the squared one-step tube,
        ``tracking_Q |beta_1|^2``, so that the whole gain costs what an output error as wide as the
        one-step tube costs (scaled with the problem; docs/decisions.md D4, "the gain's price").
    output_weight : float, optional
        ``"fast"``: the LQR's weight ratio ``q_y / r_u`` in the units of the output and the input
        [(input unit / output unit)^2]. ``None``: the largest on a log grid whose worst-case
        ancillary action stays within ``reserve`` of the input range.
    reserve : float
        ``"fast"`` with ``output_weight=None``: the share of the input range (``u_max``, else
        the system's input scale) that the fast gain's worst-case action may take at steady state.
    step_weight : float
        Proximal weight ``mu`` of a gain's change per real-time iteration: each QP adds
        ``mu sum_i (kappa_i - kappa_i,bar)^2`` (the fixed points are unchanged; it keeps ADMM from
        crawling along the nearly flat cost of the gains and bounds the linearization error of the
        tightening per tick) [1/kappa^2].
    initial : float
        The gain of a plan that starts from scratch, as a share of ``kappa_max`` (the tightening is steepest at
        zero gain, where its linearization is least accurate) [-].
    max_step : float
        The largest change of a gain per real-time iteration (a trust region: the tightening is convex
        in each gain, so its linearization underestimates it further away; the plan's tube stays
        close to the exact one) [-]. ``inf``: none.
    nodes_per_gain : int, optional
        Consecutive nodes that share one gain (piecewise-constant schedule; the tightening couples
        every gain to every later node, so fewer gains make a sparser QP). ``None``:
        ``ceil((N - 1) / 24)``, at most 24 gains per window.
    """

    kind: Literal["fast", "damping"] = "fast"
    kappa_max: float | None = None
    weight: float | Literal["tube"] = 0.1
    output_weight: float | None = None
    reserve: float = 0.5
    step_weight: float = 0.0
    initial: float = 0.5
    max_step: float = 0.1
    nodes_per_gain: int | None = None

    def __post_init__(self) -> None:
        one_of(self.kind, "kind", ("fast", "damping"))
        optional_real(self.kappa_max, "kappa_max", lo=0.0, hi=1e9)
        if self.kind == "fast" and self.kappa_max is not None and self.kappa_max > 1.0:
            raise SettingsError(f"`kappa_max` of the 'fast' gain interpolates from the law (0) to the fast gain (1); "
                                f"got {self.kappa_max} > 1.")
        if self.weight != "tube":
            real(self.weight, "weight", lo=0.0, hi=1e12)
        optional_real(self.output_weight, "output_weight", lo=0.0, lo_open=True, hi=1e16)
        real(self.reserve, "reserve", lo=0.0, lo_open=True, hi=1.0)
        real(self.step_weight, "step_weight", lo=0.0, hi=1e12)
        real(self.initial, "initial", lo=0.0, hi=1.0)
        if not (isinstance(self.max_step, (int, float)) and not isinstance(self.max_step, bool)
                and self.max_step > 0.0):
            raise SettingsError(f"`max_step` must be > 0 (inf: no trust region), got {self.max_step!r}.")
        if self.nodes_per_gain is not None:
            integer(self.nodes_per_gain, "nodes_per_gain", lo=1, hi=10**6)

    def blocks(self, N: int) -> IntArray:
        """The gain block of each of ``N`` nodes, shape (N,): ``floor(i / nodes_per_gain)``."""
        b = self.nodes_per_gain if self.nodes_per_gain is not None else max(1, math.ceil((N - 1) / 24))
        return np.arange(N, dtype=np.int64) // int(b)


@dataclass(frozen=True)
class GainDirections:
    """``K(kappa) = K0 + kappa K1`` of the error feedback (applied-input units), and the range of kappa.

    Attributes
    ----------
    K0, K1 : ndarray, shape (m, 2n)
        ``K0 = k_a dK_ida/dx`` at the target; ``K1`` the direction of :class:`TubeGain`.
    kappa_max : float
    output_weight : float
        The fast gain's weight ratio (``nan`` for ``"damping"``).
    """

    K0: FloatArray
    K1: FloatArray
    kappa_max: float
    output_weight: float


def _output_rows(model: MechanicalModel, q: FloatArray) -> FloatArray:
    """``C = dy/dx`` at ``(q, 0)`` by central differences, shape (ny, 2n) (the output depends on ``q``)."""
    n = model.n
    C = np.zeros((model.ny, 2 * n))
    for i in range(n):
        dq = np.zeros(n)
        dq[i] = 1e-7 * max(1.0, abs(float(q[i])))
        C[:, i] = (model.output(q + dq) - model.output(q - dq)) / (2 * dq[i])
    return C


def _lqr(Phi: FloatArray, Gam: FloatArray, Q: FloatArray, R: FloatArray) -> FloatArray:
    X = scipy.linalg.solve_discrete_are(Phi, Gam, Q, R)
    return -np.linalg.solve(R + Gam.T @ X @ Gam, Gam.T @ X @ Phi)


def gain_directions(design: IdaPbcDesign, h: float, gain: TubeGain, *, k_a: float = 1.0,
                    r: ArrayLike | None = None, dtil: ArrayLike | None = None, bounds: TubeBounds | None = None,
                    u_ref: float | None = None, x_scale: ArrayLike | None = None, N: int = 40) -> GainDirections:
    """The directions ``K0, K1`` of the dynamic tube's gain at the target of ``r, dtil`` (docs/decisions.md D1).

    ``"fast"`` with ``output_weight=None`` chooses the LQR weight ``w = q_y / r_u`` on a log grid: the
    largest ``w`` whose steady worst-case ancillary action under ``bounds`` (the input rows of
    :func:`dynamic_tightening` after ``N`` periods at ``kappa = 1``) stays within ``gain.reserve *
    u_ref``; with no disturbance bound at all, ``w = 1`` in the scaled units. ``x_scale`` (typical
    magnitudes of ``(q, dq)``) regularizes the LQR's state weight.
    """
    model = design.model
    n, m = model.n, model.m
    _, A, B, K0 = linearize_closed_loop(design, None, r=r, dtil=dtil, k_a=k_a)
    qs = design.q_star(r, dtil)
    if gain.kind == "damping":
        M = model.mass_matrix(qs)
        Md = design.M_d_matrix(qs)
        G = np.asarray(design.numeric(design.G_sym).xreplace(dict(zip(design.symbols.q, qs))), dtype=np.float64)
        K1 = np.zeros((m, 2 * n))
        K1[:, n:] = -k_a * (G.T @ np.linalg.solve(Md, M))   # -k_a ds/d(dq), s = G^T M_d^-1 M dq (eq. 20)
        kv = float(np.min(np.linalg.eigvalsh(design.k_v_matrix())))
        kmax = kv if gain.kappa_max is None else float(gain.kappa_max)
        return GainDirections(K0=K0, K1=K1, kappa_max=kmax, output_weight=math.nan)
    Phi, Gam = _zoh(A, B, h)
    C = _output_rows(model, qs)
    xs = np.ones(2 * n) if x_scale is None else np.abs(np.asarray(x_scale, dtype=np.float64))
    xs = np.where(xs > 0, xs, 1.0)
    ys = np.maximum(np.abs(C) @ xs, 1e-12)
    us = 1.0 if u_ref is None else float(u_ref)
    Qx = 1e-6 * np.diag(1.0 / xs**2)
    Cy = C / ys[:, None]

    def fast(w: float) -> FloatArray:
        Q = w * (Cy.T @ Cy) + Qx
        return _lqr(Phi, Gam, Q, np.eye(m) / us**2)

    if gain.output_weight is not None:
        w_best = float(gain.output_weight) * (ys.max() / us) ** 2
    else:
        bnd = bounds if bounds is not None else TubeBounds(force=(0.0,) * n)
        if not any(bnd.force) and not any(bnd.prediction) and not any(bnd.measurement):
            w_best = 1.0
        else:
            w_best = 1e-2
            for w in np.logspace(-2, 8, 21):
                try:
                    Kf = fast(float(w))
                except (np.linalg.LinAlgError, ValueError):
                    break
                if max(abs(np.linalg.eigvals(Phi + Gam @ Kf))) >= 1.0:
                    break
                win = tube_window(design, h, N, bnd, K0=Kf, K1=np.zeros_like(Kf), k_a=k_a, r=r, dtil=dtil)
                _, bu, _, _, _, _ = evaluate_tightening(win, np.zeros(N))
                if float(np.max(bu[-1])) <= gain.reserve * us:
                    w_best = float(w)
                else:
                    break
    Kf = fast(w_best)
    kmax = 1.0 if gain.kappa_max is None else float(gain.kappa_max)
    return GainDirections(K0=K0, K1=Kf - K0, kappa_max=kmax, output_weight=w_best * (us / ys.max()) ** 2)


@dataclass
class TubeWindow:
    """Per-interval data of the exact tightening over a window of ``N`` nodes (:func:`tube_window`).

    Attributes (``P`` plants, ``S`` quadrature points; each array C-contiguous float64)
    ----------
    Fa, Fb : ndarray, shape (P, N-1, 2n, 2n)
        ``F_p,i(kappa) = Fa[p, i] + kappa_i Fb[p, i]`` over interval ``i``.
    Zf : ndarray, shape (P, N-1, S, 2n, n)
        Response at the end of interval ``i`` to a unit force on each coordinate at quadrature point
        ``s``, times the quadrature weight and the force bound.
    Zm : ndarray, shape (P, N-1, S, 2n, nz)
        The same for the damper mismatch along each column of ``mismatch_basis`` (times the weight only).
    pred, meas : ndarray, shape (2n,)
        Prediction-error and measurement-error boxes.
    Cy : ndarray, shape (N, ny, 2n)
        Output rows per node.
    Ku0, Ku1 : ndarray, shape (N, m, 2n)
        The ancillary action's rows ``K0, K1`` per node (the input rows of the tightening).
    mismatch_basis : ndarray, shape (2n, nz)
        Orthonormal basis ``V`` of the states through which a plant's damping differs from the model's
        (``dA_p = dA_p V V^T``): ``zeta_l >= |V^T x|`` over interval ``l`` bounds the mismatch force.
    kappa_max : float
    """

    Fa: FloatArray
    Fb: FloatArray
    Zf: FloatArray
    Zm: FloatArray
    pred: FloatArray
    meas: FloatArray
    Cy: FloatArray
    Ku0: FloatArray
    Ku1: FloatArray
    mismatch_basis: FloatArray
    kappa_max: float

    @property
    def N(self) -> int:
        return int(self.Cy.shape[0])

    @property
    def nz(self) -> int:
        return int(self.Zm.shape[4])

    @property
    def plants(self) -> int:
        return int(self.Fa.shape[0])


def _responses(A: FloatArray, E: FloatArray, h: float, S: int, *,
               steps: tuple[FloatArray, FloatArray] | None = None) -> FloatArray:
    """``(h/S) e^{A s_k} E`` at the midpoints ``s_k = (k + 1/2) h / S``, shape (S, 2n, cols).

    ``steps``: :func:`_response_steps` of the same ``A, h, S``, when several ``E`` share them.
    """
    step, half = _response_steps(A, h, S) if steps is None else steps
    cur = half @ E
    out = np.empty((S, *E.shape))
    for k in range(S):
        out[k] = (h / S) * cur
        cur = step @ cur
    return out


def _response_steps(A: FloatArray, h: float, S: int) -> tuple[FloatArray, FloatArray]:
    """``(e^{A h/S}, e^{A h/(2S)})``: the two exponentials of :func:`_responses`."""
    return scipy.linalg.expm(A * (h / S)), scipy.linalg.expm(A * (0.5 * h / S))


def _row_space(dAs: Sequence[FloatArray], rtol: float = 1e-9) -> FloatArray:
    """Orthonormal basis (columns) of the row space of every ``dA`` together, shape (2n, rank)."""
    nx = dAs[0].shape[1]
    M = np.vstack(list(dAs)) if dAs else np.zeros((0, nx))
    if M.size == 0 or not np.any(M):
        return np.zeros((nx, 0))
    _, sv, Wt = np.linalg.svd(M)
    rank = int(np.sum(sv > rtol * sv[0]))
    V = Wt[:rank].T
    for c in range(rank):   # a sign convention: the largest entry of each column positive
        if V[np.argmax(np.abs(V[:, c])), c] < 0:
            V[:, c] = -V[:, c]
    return np.ascontiguousarray(V)


def mismatch_basis(design: IdaPbcDesign, plants: Sequence[MechanicalModel], *, k_a: float = 1.0,
                   r: ArrayLike | None = None, dtil: ArrayLike | None = None) -> FloatArray:
    """``V`` (2n, nz): the states through which the plants' open loops differ from the model's at the target."""
    _, A_m, _, _ = linearize_closed_loop(design, None, r=r, dtil=dtil, k_a=k_a)
    return _row_space([np.zeros_like(A_m)] + [linearize_closed_loop(design, pl, r=r, dtil=dtil, k_a=k_a)[1] - A_m
                                             for pl in plants])


def tube_window(design: IdaPbcDesign, h: float, N: int, bounds: TubeBounds, *, K0: FloatArray, K1: FloatArray,
                plants: Sequence[MechanicalModel] = (), k_a: float = 1.0, r: ArrayLike | None = None,
                dtil: ArrayLike | None = None, kappa_max: float = 1.0, S: int = QUADRATURE_POINTS) -> TubeWindow:
    """The window data of the exact tightening, linearized at the target of ``r, dtil`` (every interval alike).

    The plants may differ from the design's model in their damping only (as for the static tube,
    :func:`~rti_tube.ancillary.sampled_tube.sampled_tightening`); each plant's loop uses the same gains.
    """
    if not isinstance(bounds, TubeBounds):
        raise SettingsError(f"`bounds` must be a TubeBounds, got {type(bounds).__name__}.")
    model = design.model
    n, ny, m = model.n, model.ny, model.m
    integer(N, "N", lo=2, hi=10**6)
    if len(bounds.force) != n:
        raise SettingsError(f"`TubeBounds.force` has {len(bounds.force)} values; the model has n = {n} coordinates.")
    qs = design.q_star(r, dtil)
    _, A_m, B_m, _ = linearize_closed_loop(design, None, r=r, dtil=dtil, k_a=k_a)
    pls: list[MechanicalModel | None] = [None, *plants]
    As, Bs, dAs = [], [], []
    for pl in pls:
        _, A_p, B_p, _ = linearize_closed_loop(design, pl, r=r, dtil=dtil, k_a=k_a)
        tol = 1e-9 * max(1.0, float(np.max(np.abs(A_m))))
        if np.max(np.abs(A_p[:, :n] - A_m[:, :n])) > tol or np.max(np.abs(B_p - B_m)) > 1e-9 * max(
                1.0, float(np.max(np.abs(B_m)))):
            raise SettingsError(f"`plants`: plant {getattr(pl, 'name', pl)!r} differs from the model in more than its "
                                "damping (stiffness, gravity or inertia at the target); the tube takes a damping range "
                                "as plants and every other difference as a bound on a force (TubeBounds.force).")
        As.append(A_p)
        Bs.append(B_p)
        dAs.append(A_p - A_m)
    V = _row_space(dAs)
    P = len(pls)
    nx = 2 * n
    eps = np.asarray(bounds.force, dtype=np.float64)
    Fa = np.zeros((P, N - 1, nx, nx))
    Fb = np.zeros((P, N - 1, nx, nx))
    Zf = np.zeros((P, N - 1, S, nx, n))
    Zm = np.zeros((P, N - 1, S, nx, V.shape[1]))
    for p, (A_p, B_p, dA) in enumerate(zip(As, Bs, dAs)):
        Phi, Gam = _zoh(A_p, B_p, h)
        Minv = np.linalg.inv((model if pls[p] is None else pls[p]).mass_matrix(qs))   # type: ignore[union-attr]
        E = np.vstack([np.zeros((n, n)), Minv]) * eps[None, :]
        Fa[p] = Phi + Gam @ K0
        Fb[p] = Gam @ K1
        Zf[p] = _responses(A_p, E, h, S)
        if V.shape[1]:
            Zm[p] = _responses(A_p, dA @ V, h, S)
    C = _output_rows(model, qs)
    Cy = np.broadcast_to(C, (N, ny, nx)).copy()
    Ku0 = np.broadcast_to(K0, (N, m, nx)).copy()
    Ku1 = np.broadcast_to(K1, (N, m, nx)).copy()
    return TubeWindow(Fa=np.ascontiguousarray(Fa), Fb=np.ascontiguousarray(Fb), Zf=np.ascontiguousarray(Zf),
                      Zm=np.ascontiguousarray(Zm), pred=bounds.prediction_vector(n).copy(),
                      meas=bounds.measurement_vector(n).copy(), Cy=Cy, Ku0=Ku0, Ku1=Ku1, mismatch_basis=V,
                      kappa_max=float(kappa_max))


class WindowAlongPlan:
    """The tightening's window linearized along the plan's own states, node by node (docs/decisions.md D2).

    :func:`tube_window` linearizes every interval at the target of the first node's reference. For a
    nonlinear model (the inertia wheel's ``sin q1``) that is only exact at the target: a plan that
    leans under a disturbance needs the loop of its own states. Called with the plan's states (the
    linearization point of a tick), this object re-linearizes the intervals whose state moved by
    more than ``tol`` (relative to ``x_scale``) since they were last linearized, after shifting the
    stored data by one node when the plan was shifted (the real-time iteration's shift: usually one
    new node per tick). The fast gain ``K_f`` is kept; ``K_0`` (the law's linearization) and the
    plants' open loops follow the states. Returns the updated :class:`TubeWindow`, or ``None`` when
    nothing moved.

    Parameters
    ----------
    design, h, N, bounds, plants, k_a : as :func:`tube_window`
    gains : GainDirections
    data : callable
        ``data() -> (r (N, ny), dtil (n,))``: the reference at the window's nodes and the estimate (the
        target of the law at each node).
    x_scale : array_like, shape (2n,)
    tol : float
    """

    def __init__(self, design: IdaPbcDesign, h: float, N: int, bounds: TubeBounds, gains: GainDirections, *,
                 plants: Sequence[MechanicalModel] = (), k_a: float = 1.0, data: Callable[[], tuple[FloatArray, FloatArray]],
                 x_scale: ArrayLike, tol: float = 1e-2, kind: str = "fast", S: int = QUADRATURE_POINTS,
                 window: TubeWindow) -> None:
        self.design, self.h, self.N, self.bounds = design, float(h), int(N), bounds
        self.plants: list[MechanicalModel | None] = [None, *plants]
        self.k_a, self.data, self.tol, self.kind, self.S = float(k_a), data, float(tol), kind, int(S)
        self.K_fast = gains.K0 + gains.K1 if kind == "fast" else None
        self.K1_damping = gains.K1 if kind != "fast" else None
        self.window = window
        n = design.model.n
        self.x_scale = np.where(np.abs(np.asarray(x_scale, dtype=np.float64)) > 0,
                                np.abs(np.asarray(x_scale, dtype=np.float64)), 1.0)
        self._lin_x = np.full((self.N, 2 * n), np.nan)
        self._lin_t = np.full((self.N, design.model.ny + n), np.nan)   # (r_i, dtil) of each node's linearization
        self.relinearized = 0       # nodes linearized so far (a counter for tests and benchmarks)

    def _node(self, i: int, x: FloatArray, r: FloatArray, dtil: FloatArray) -> None:
        """Re-linearize node ``i`` (its rows) and interval ``i`` (when ``i < N - 1``) at state ``x``."""
        design, model, w = self.design, self.design.model, self.window
        n = model.n
        V = w.mismatch_basis
        eps = np.asarray(self.bounds.force, dtype=np.float64)
        q = x[:n]
        _, A_m, B_m, K0 = linearize_closed_loop(design, None, x=x, r=r, dtil=dtil, k_a=self.k_a)
        K1 = self.K_fast - K0 if self.K_fast is not None else self.K1_damping
        assert K1 is not None
        w.Cy[i] = _output_rows(model, q)
        w.Ku0[i] = K0
        w.Ku1[i] = K1
        if i < self.N - 1:
            Minv = np.linalg.inv(model.mass_matrix(q))
            E = np.vstack([np.zeros((n, n)), Minv]) * eps[None, :]
            for p, pl in enumerate(self.plants):
                # the model's own loop (pl None) is the linearization above
                A_p, B_p = (A_m, B_m) if pl is None else \
                    linearize_closed_loop(design, pl, x=x, r=r, dtil=dtil, k_a=self.k_a)[1:3]
                Phi, Gam = _zoh(A_p, B_p, self.h)
                w.Fa[p, i] = Phi + Gam @ K0
                w.Fb[p, i] = Gam @ K1
                steps = _response_steps(A_p, self.h, self.S)
                w.Zf[p, i] = _responses(A_p, E, self.h, self.S, steps=steps)
                if V.shape[1]:
                    w.Zm[p, i] = _responses(A_p, (A_p - A_m) @ V, self.h, self.S, steps=steps)
        self._lin_x[i] = x
        self._lin_t[i, :model.ny] = r
        self._lin_t[i, model.ny:] = dtil
        self.relinearized += 1

    def _kept(self, a: FloatArray, b: FloatArray) -> npt.NDArray[np.bool_]:
        """Per row: has the state ``a`` stayed within the tolerance of the linearization point ``b``?"""
        return np.all(np.abs(a - b) <= self.tol * self.x_scale, axis=1)

    def __call__(self, states: FloatArray) -> TubeWindow | None:
        r, dtil = self.data()
        N = self.N
        w = self.window
        tgt = np.concatenate([r, np.broadcast_to(dtil, (N, dtil.shape[0]))], axis=1)
        same_t = np.all(np.abs(tgt - self._lin_t) <= 1e-9 * (1.0 + np.abs(tgt)), axis=1)
        stay = same_t & self._kept(states, self._lin_x)
        if not stay[:-1].all() and N > 1:
            # the shift of a real-time iteration: node i holds what node i + 1 held
            tgt_s = tgt[:-1]
            shifted = self._kept(states[:-1], self._lin_x[1:]) & np.all(
                np.abs(tgt_s - self._lin_t[1:]) <= 1e-9 * (1.0 + np.abs(tgt_s)), axis=1)
            if int(shifted.sum()) > int(stay[:-1].sum()):
                for arr in (w.Cy, w.Ku0, w.Ku1, self._lin_x, self._lin_t):
                    arr[:-1] = arr[1:].copy()
                for arr in (w.Fa, w.Fb, w.Zf, w.Zm):
                    arr[:, :-1] = arr[:, 1:].copy()
                self._lin_x[-1] = np.nan
                stay = same_t & self._kept(states, self._lin_x)
        if stay.all():
            return None
        for i in np.flatnonzero(~stay):
            self._node(int(i), states[i], r[i], dtil)
        return w


# ---------------------------------------------------------------------------------------------- kernel
@njit(cache=True, nogil=True)
def _row(c, i, kappa, zeta, Fa, Fb, Zf, Zm, pred, meas, psi_st, v_st, dk, dz, work):  # pragma: no cover - numba
    """``beta`` of the row ``c`` at node ``i`` for one plant (returned); ``dk[:i]``, ``dz[:i]`` its derivatives in
    ``kappa_j`` and ``zeta_l``; ``work[0]`` the gradient in the row itself (``Y_i``). Uses ``work[0:3]``."""
    nx = c.shape[0]
    S = Zf.shape[1]
    nc = Zf.shape[3]
    nz = Zm.shape[3]
    psi = work[1]
    nxt = work[2]
    for a in range(nx):
        psi[a] = c[a]
    beta = 0.0
    for l in range(i - 1, -1, -1):
        v = v_st[l + 1]
        for a in range(nx):
            psi_st[l + 1, a] = psi[a]
            v[a] = 0.0
        for s in range(S):
            for cc in range(nc):
                t = 0.0
                for a in range(nx):
                    t += psi[a] * Zf[l, s, a, cc]
                if t > 0.0:
                    beta += t
                    for a in range(nx):
                        v[a] += Zf[l, s, a, cc]
                elif t < 0.0:
                    beta -= t
                    for a in range(nx):
                        v[a] -= Zf[l, s, a, cc]
        for a in range(nx):
            if psi[a] > 0.0:
                beta += psi[a] * pred[a]
                v[a] += pred[a]
            elif psi[a] < 0.0:
                beta -= psi[a] * pred[a]
                v[a] -= pred[a]
        for k in range(nz):
            acc = 0.0
            zk = zeta[l, k]
            for s in range(S):
                t = 0.0
                for a in range(nx):
                    t += psi[a] * Zm[l, s, a, k]
                if t > 0.0:
                    acc += t
                    for a in range(nx):
                        v[a] += zk * Zm[l, s, a, k]
                elif t < 0.0:
                    acc -= t
                    for a in range(nx):
                        v[a] -= zk * Zm[l, s, a, k]
            beta += zk * acc
            dz[l, k] = acc
        kl = kappa[l]
        for b in range(nx):
            t = 0.0
            for a in range(nx):
                t += psi[a] * (Fa[l, a, b] + kl * Fb[l, a, b])
            nxt[b] = t
        for a in range(nx):
            psi[a] = nxt[a]
    # the measurement error at node 0
    v = v_st[0]
    for a in range(nx):
        psi_st[0, a] = psi[a]
        if psi[a] > 0.0:
            beta += psi[a] * meas[a]
            v[a] = meas[a]
        elif psi[a] < 0.0:
            beta -= psi[a] * meas[a]
            v[a] = -meas[a]
        else:
            v[a] = 0.0
    # forward: Y_0 = v_{-1}, d beta / d kappa_j = psi_ij Fb_j Y_j, Y_{j+1} = F_j Y_j + v_j (psi_ij at index j + 1)
    Y = work[1]
    for a in range(nx):
        Y[a] = v_st[0, a]
    for j in range(i):
        kj = kappa[j]
        d = 0.0
        for a in range(nx):
            t = 0.0
            u = 0.0
            for b in range(nx):
                t += Fb[j, a, b] * Y[b]
                u += (Fa[j, a, b] + kj * Fb[j, a, b]) * Y[b]
            d += psi_st[j + 1, a] * t
            nxt[a] = u
        dk[j] = d
        for a in range(nx):
            Y[a] = nxt[a] + v_st[j + 1, a]
    for a in range(nx):
        work[0, a] = Y[a]
    return beta


@njit(cache=True, nogil=True)
def tightening_into(kappa, zeta, Fa, Fb, Zf, Zm, pred, meas, Cy, Ku0, Ku1, i_last, beta_y, beta_u,
                    jy_k, jy_z, ju_k, ju_z, psi_st, v_st, dk, dz, work):  # pragma: no cover - numba
    """The exact tightening of every output and input row at nodes ``1 .. i_last`` and its derivatives.

    ``beta_y[i, j]`` (output ``j``) and ``beta_u[i, j]`` (the ancillary action on input ``j``), the worst
    over the plants; ``jy_k[i, j, :i]``, ``jy_z[i, j, :i]``: derivatives of ``beta_y`` in ``kappa`` and
    ``zeta``; ``ju_k[i, j, :i + 1]``, ``ju_z[i, j, :i]`` those of ``beta_u`` (its row ``Ku0 + kappa_i Ku1``
    depends on ``kappa_i`` too). Rows at node 0 and after ``i_last`` are zero. Work arrays:
    ``psi_st, v_st`` (N, 2n), ``dk`` (N,), ``dz`` (N, nz), ``work`` (5, 2n). Allocates nothing.
    """
    N = Cy.shape[0]
    ny = Cy.shape[1]
    m = Ku0.shape[1]
    nx = Cy.shape[2]
    P = Fa.shape[0]
    nz = Zm.shape[4]
    beta_y[:] = 0.0
    beta_u[:] = 0.0
    jy_k[:] = 0.0
    jy_z[:] = 0.0
    ju_k[:] = 0.0
    ju_z[:] = 0.0
    for i in range(1, min(i_last, N - 1) + 1):
        for j in range(ny):
            best = -1.0
            for p in range(P):
                b = _row(Cy[i, j], i, kappa, zeta, Fa[p], Fb[p], Zf[p], Zm[p], pred, meas, psi_st, v_st, dk, dz, work)
                if b > best:
                    best = b
                    for l in range(i):
                        jy_k[i, j, l] = dk[l]
                        for k in range(nz):
                            jy_z[i, j, l, k] = dz[l, k]
            beta_y[i, j] = best
        for j in range(m):
            best = -1.0
            ki = kappa[i]
            row = work[4]
            for a in range(nx):
                row[a] = Ku0[i, j, a] + ki * Ku1[i, j, a]
            for p in range(P):
                b = _row(row, i, kappa, zeta, Fa[p], Fb[p], Zf[p], Zm[p], pred, meas, psi_st, v_st, dk, dz, work)
                if b > best:
                    best = b
                    for l in range(i):
                        ju_k[i, j, l] = dk[l]
                        for k in range(nz):
                            ju_z[i, j, l, k] = dz[l, k]
                    g = 0.0
                    for a in range(nx):
                        g += Ku1[i, j, a] * work[0, a]
                    ju_k[i, j, i] = g
            beta_u[i, j] = best


def evaluate_tightening(win: TubeWindow, kappa: ArrayLike, zeta: ArrayLike | None = None, *,
                        i_last: int | None = None) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray,
                                                            FloatArray]:
    """:func:`tightening_into` with fresh buffers: ``(beta_y, beta_u, jy_k, jy_z, ju_k, ju_z)`` (allocates)."""
    N, ny, nx = win.Cy.shape
    m, nz = win.Ku0.shape[1], win.nz
    kap = np.ascontiguousarray(np.asarray(kappa, dtype=np.float64).reshape(N))
    zet = np.zeros((N - 1, nz)) if zeta is None else np.ascontiguousarray(np.asarray(zeta, dtype=np.float64).reshape(
        N - 1, nz))
    out = (np.zeros((N, ny)), np.zeros((N, m)), np.zeros((N, ny, N)), np.zeros((N, ny, N - 1, nz)),
           np.zeros((N, m, N)), np.zeros((N, m, N - 1, nz)))
    tightening_into(kap, zet, win.Fa, win.Fb, win.Zf, win.Zm, win.pred, win.meas, win.Cy, win.Ku0, win.Ku1,
                    N - 1 if i_last is None else int(i_last), *out, np.zeros((N, nx)), np.zeros((N, nx)), np.zeros(N),
                    np.zeros((N, nz)), np.zeros((5, nx)))
    return out


# ---------------------------------------------------------------------------------------------- reference
def dynamic_tightening(win: TubeWindow, kappa: ArrayLike, zeta: ArrayLike, *, i_last: int | None = None
                       ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(beta_y (N, ny), beta_u (N, m), d beta_y / d kappa (N, ny, N), d beta_u / d kappa (N, m, N))`` by the direct
    sums over every disturbance interval (products of ``F``, finite differences for the derivatives):
    the reference of :func:`tightening_into` (allocates; ``O(N^3)``)."""
    kap = np.asarray(kappa, dtype=np.float64).reshape(win.N)
    zet = np.asarray(zeta, dtype=np.float64).reshape(win.N - 1, win.nz)

    def values(kv: FloatArray) -> tuple[FloatArray, FloatArray]:
        N, ny, nx = win.Cy.shape
        m = win.Ku0.shape[1]
        last = N - 1 if i_last is None else int(i_last)
        by = np.zeros((N, ny))
        bu = np.zeros((N, m))
        for p in range(win.plants):
            F = [win.Fa[p, i] + kv[i] * win.Fb[p, i] for i in range(N - 1)]
            for i in range(1, last + 1):
                rows = [(win.Cy[i], by), (win.Ku0[i] + kv[i] * win.Ku1[i], bu)]
                for Crow, out in rows:
                    tot = np.zeros(Crow.shape[0])
                    Phi = np.eye(nx)                           # Phi(i, l + 1)
                    for l in range(i - 1, -1, -1):
                        psi = Crow @ Phi
                        tot += np.abs(np.einsum("jk,skc->jsc", psi, win.Zf[p, l])).sum(axis=(1, 2))
                        tot += np.abs(psi) @ win.pred
                        if win.nz:
                            tot += np.abs(np.einsum("jk,skc->jsc", psi, win.Zm[p, l])).sum(axis=1) @ zet[l]
                        Phi = Phi @ F[l]
                    tot += np.abs(Crow @ Phi) @ win.meas
                    if out is by:
                        by[i] = np.maximum(by[i], tot)
                    else:
                        bu[i] = np.maximum(bu[i], tot)
        return by, bu

    by, bu = values(kap)
    dy = np.zeros((*by.shape, win.N))
    du = np.zeros((*bu.shape, win.N))
    for j in range(win.N):
        dkap = 1e-7 * max(1.0, abs(kap[j]))
        kp, km = kap.copy(), kap.copy()
        kp[j] += dkap
        km[j] -= dkap
        yp, up = values(kp)
        ym, um = values(km)
        dy[:, :, j] = (yp - ym) / (2 * dkap)
        du[:, :, j] = (up - um) / (2 * dkap)
    return by, bu, dy, du
