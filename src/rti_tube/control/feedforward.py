"""P1 solved offline: the feed-forward input and its nominal trajectory (Sect. 3.3, Algorithm 1 step i)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .._typing import ArrayLike, FloatArray
from ..models.base import MechanicalModel
from ..transcription.problems import FeedforwardProblem
from ..transcription.transcribe import transcribe
from .sqp import SQPResult, SQPSettings, solve_sqp

if TYPE_CHECKING:
    from ..ancillary.ida_pbc import IdaPbcDesign

__all__ = ["Feedforward", "solve_feedforward", "policy_input_reference"]


@dataclass(frozen=True, eq=False)
class Feedforward:
    """The feed-forward of P1 on the reference grid.

    Attributes
    ----------
    t : ndarray, shape (K,)
        Grid times [s].
    u : ndarray, shape (K, m)
        ``u_ff`` at the nodes. With ``hold="zoh"`` (default) the plant holds ``u[k]`` over
        ``[t_k, t_{k+1})``, exactly as P1 modelled it; with ``"foh"`` it ramps from ``u[k]`` to
        ``u[k+1]`` (T1).
    x : ndarray, shape (K, 2n)
        Nominal state ``(q, dq)`` of the transcription.
    y : ndarray, shape (K, ny)
        Nominal output.
    y_ref : ndarray, shape (K, ny)
    sqp : SQPResult
    model : MechanicalModel
        The nominal model P1 was solved for.
    hold : {"zoh", "foh"}
        The input between the nodes that P1 modelled (``FeedforwardProblem.input_hold``).
    """

    t: FloatArray
    u: FloatArray
    x: FloatArray
    y: FloatArray
    y_ref: FloatArray
    sqp: SQPResult
    model: MechanicalModel
    hold: str = "zoh"

    @property
    def h(self) -> float:
        return float(self.t[1] - self.t[0])

    def index(self, t: float) -> int:
        """Grid index of time ``t`` (nearest)."""
        return int(round((float(t) - float(self.t[0])) / self.h))

    @property
    def last_input(self) -> int:
        """Index of the last input that drives the plan: ``K - 2`` under a zero-order hold (the last
        node's input holds over no interval of P1, so its effort cost makes it 0), ``K - 1`` otherwise."""
        K = self.u.shape[0]
        return K - 2 if self.hold == "zoh" else K - 1

    def input_at(self, t: float) -> FloatArray:
        """``u_ff`` at the grid point nearest ``t``, and :attr:`last_input`'s value from there on: held
        over the period under a zero-order hold; the start of the ramp, which ends at ``input_at(t +
        h)``, under a first-order hold."""
        k = min(max(self.index(t), 0), self.last_input)
        return self.u[k]

    def window(self, k0: int, N: int) -> FloatArray:
        """``u_ff`` at ``k0 .. k0+N-1`` (held from :attr:`last_input` on), shape (N, m)."""
        idx = np.minimum(np.arange(k0, k0 + N), self.last_input)
        return self.u[np.maximum(idx, 0)]


def solve_feedforward(problem: FeedforwardProblem, settings: SQPSettings | None = None, *,
                      U_guess: ArrayLike | None = None) -> Feedforward:
    """Solve P1 by SQP to convergence (raises :class:`SolveError` if it does not converge).

    The initial guess marches the model from ``x0`` (or rest) with ``U_guess`` (default zero).
    """
    tr = transcribe(problem)
    n, m = problem.model.n, problem.model.m
    if problem.ic == "fixed":
        tr.set_state(problem.x0)  # type: ignore[arg-type]
        x0 = np.asarray(problem.x0)
    else:
        tr.release_state()
        x0 = np.zeros(2 * n)
    U = np.zeros((tr.N, m)) if U_guess is None else np.asarray(U_guess, dtype=np.float64).reshape(tr.N, m)
    guess = tr.guess(x0, U)
    res = solve_sqp(tr, guess, settings)
    q = tr.node_values(res.x, "q")
    dq = tr.node_values(res.x, "dq")
    u = tr.node_values(res.x, "u").copy()
    y = np.array([problem.model.output(qi) for qi in q])
    return Feedforward(tr.times, u, np.hstack([q, dq]), y, tr.reference_window, res, problem.model, problem.input_hold)


def policy_input_reference(design: IdaPbcDesign, ff: Feedforward, k_m: float, k_a: float) -> FloatArray:
    """The MPC input that makes the policy apply the feed-forward along its own motion, shape (K, m) (D7).

    Under the policy of eq. (52) with ``u_aux + u = u_ida(x)`` the plant receives
    ``pi = k_m u + k_a u_aux = (k_m - k_a) u + k_a u_ida(x)``; on the feed-forward's nominal state ``x_ff,k``
    (the law's target at ``y_ref,k``, no estimate, ``alpha = c = 0``) ``pi = u_ff,k`` needs
    ``u_ref,k = (u_ff,k - k_a u_ida(x_ff,k)) / (k_m - k_a)`` [input unit]. Zero when ``k_m = k_a`` (the MPC
    input then has no authority, A8).
    """
    out = np.zeros_like(ff.u)
    if k_m == k_a:
        return out
    zero = np.zeros(design.model.n)
    for k in range(ff.u.shape[0]):
        u_ida = design.u_ida(ff.x[k], r=ff.y_ref[k], dtil=zero, smooth=True)   # the law the plan predicts with
        out[k] = (ff.u[k] - k_a * u_ida) / (k_m - k_a)
    return out
