"""Descriptions of P1, P2 and P3 (eq. P1, P2, P3): frozen settings that never solve anything.

* :class:`FeedforwardProblem` -- P1: offline feed-forward by optimal control (Sect. 3.3);
* :class:`BaselineMPCProblem` -- P2: baseline MPC with tracking and input-rate cost (Sect. 3.4);
* :class:`TubeMPCProblem` -- P3: dynamic tube-MPC (Sect. 4.4), literal by default, with a fixed
  ``alpha`` for the paper's "tube-MPC with fixed alpha" comparison.

The horizon conventions follow the checked mathematics (docs/paper-errata.md) A9/A10: ``N`` nodes ``t_k + i h``, ``i = 0..N-1``.
The shrinking horizon of the paper ends at the last grid point of the reference; the
receding horizon keeps ``N`` fixed and ends at ``t_k + (N-1) h``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .._typing import ArrayLike, FloatArray
from .._validate import as_vector, boolean, in_closed_interval, integer, one_of, real
from ..ancillary.ida_pbc import IdaPbcDesign
from ..ancillary.dynamic_tube import TubeGain
from ..ancillary.sampled_tube import TubeBounds
from .kernels import window_rows_into
from ..errors import SettingsError
from ..models.base import MechanicalModel

__all__ = ["Horizon", "Reference", "Scaling", "FeedforwardProblem", "BaselineMPCProblem", "TubeMPCProblem",
           "INPUT_HOLDS", "TUBE_MODES"]

#: The tube of P3: the paper's continuous-time tube ODE (``"continuous"``, eq. 25/36, the literal
#: mode) or the sampled-data tube around the plan (``"sampled"``, docs/decisions.md F3).
TUBE_MODES = ("continuous", "sampled")

#: How the input acts between two nodes (decision T1): held over the interval (``"zoh"``, what
#: :meth:`RTIController.step` and :meth:`Supervisor.step` return and :meth:`Plant.step` applies) or
#: interpolated linearly between the nodes' inputs (``"foh"``, the plant then needs
#: ``Plant.step(u, h, u_end=...)``).
INPUT_HOLDS = ("zoh", "foh")


@dataclass(frozen=True, slots=True, kw_only=True)
class Horizon:
    """Transcription grid of P2/P3 (eq. 15, 51).

    Attributes
    ----------
    N : int
        Nodes in the prediction window (>= 2). For ``"shrinking"`` it is the window length at
        the first tick; the window then ends at the reference's last grid point.
    h : float
        Sampling period and transcription step [s].
    mode : {"receding", "shrinking"}
    """

    N: int
    h: float
    mode: Literal["receding", "shrinking"] = "receding"

    def __post_init__(self) -> None:
        integer(self.N, "N", lo=2, hi=10**6)
        real(self.h, "h", lo=0.0, lo_open=True, hi=1e6, unit="s")
        one_of(self.mode, "mode", ("receding", "shrinking"))


class Reference:
    """Output reference ``y_d`` sampled on the grid ``t0 + k h``, ``k = 0..K-1``.

    Beyond the last sample the reference is held (rest-to-rest references end at rest).

    Parameters
    ----------
    values : array_like, shape (K,) or (K, ny)
        ``y_d(t0 + k h)`` [m or rad].
    h : float
        Grid step [s].
    t0 : float
        Time of the first sample [s].
    """

    def __init__(self, values: ArrayLike, h: float, t0: float = 0.0) -> None:
        try:
            v = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            raise SettingsError(f"`values` of the reference must be numeric, got {values!r}.") from None
        if v.ndim == 1:
            v = v[:, None]
        if v.ndim != 2 or v.shape[0] < 2 or v.shape[1] < 1:
            raise SettingsError(f"`values` must have shape (K,) or (K, ny) with K >= 2 and ny >= 1, got "
                                f"{np.shape(values)}.")
        if not np.all(np.isfinite(v)):
            raise SettingsError("`values` of the reference must be finite.")
        self.values = np.ascontiguousarray(v)
        self.values.setflags(write=False)
        self.h = real(h, "h", lo=0.0, lo_open=True, hi=1e6, unit="s")
        self.t0 = real(t0, "t0", lo=-1e12, hi=1e12, unit="s")

    @classmethod
    def from_function(cls, f: Callable[[FloatArray], ArrayLike], *, t0: float, tf: float, h: float) -> Reference:
        """Sample ``f(t)`` (vectorized) on ``t0, t0 + h, ..., tf``."""
        hh = real(h, "h", lo=0.0, lo_open=True, hi=1e6, unit="s")
        t0 = real(t0, "t0", lo=-1e12, hi=1e12, unit="s")
        tf = real(tf, "tf", lo=-1e12, hi=1e12, unit="s")
        if (tf - t0) / hh > 1e7:
            raise SettingsError(f"(tf - t0)/h = {(tf - t0) / hh:g} samples is more than 1e7.")
        K = int(round((tf - t0) / hh)) + 1
        if K < 2 or not math.isclose(t0 + (K - 1) * hh, tf, rel_tol=1e-9, abs_tol=1e-12):
            raise SettingsError(f"(tf - t0)/h must be a positive integer, got ({tf} - {t0})/{hh}.")
        t = t0 + hh * np.arange(K)
        return cls(np.asarray(f(t), dtype=np.float64).reshape(K, -1), hh, t0)

    @property
    def K(self) -> int:
        """Number of samples."""
        return int(self.values.shape[0])

    @property
    def ny(self) -> int:
        return int(self.values.shape[1])

    @property
    def t_end(self) -> float:
        """Time of the last sample [s]."""
        return self.t0 + (self.K - 1) * self.h

    @property
    def times(self) -> FloatArray:
        return self.t0 + self.h * np.arange(self.K)

    def index_of(self, t: float) -> int:
        """Grid index nearest to ``t``."""
        return int(round((float(t) - self.t0) / self.h))

    def window_into(self, k0: int, out: FloatArray) -> None:
        """``out[i] = y_d(t0 + (k0 + i) h)``, held beyond the end, shape (N, ny)."""
        window_rows_into(self.values, int(k0), out)

    def __call__(self, t: float | FloatArray) -> FloatArray:
        """Linear interpolation of the samples (held outside)."""
        tt = np.asarray(t, dtype=np.float64)
        return np.stack([np.interp(tt, self.times, self.values[:, j]) for j in range(self.ny)], axis=-1)


@dataclass(frozen=True, kw_only=True)
class Scaling:
    """Variable and row scaling of the QP (the checked mathematics (docs/paper-errata.md); docs/decisions.md T3).

    The QP solves for ``x / s_kind``, with ``s_kind`` the typical magnitude of each variable kind
    (``q``, ``dq``, ``ddq``, ``a``, ``u``, ``c``, ``alpha``, ``dc``, ``dalpha``, ``u_aux``). Kinds not
    listed get ``default``. Each constraint kind is divided by the largest entry of its scaled
    Jacobian rows at the first linearization (``rows="auto"``) or not at all (``rows="none"``);
    the cost is multiplied by ``objective`` (``None``: so that the largest Hessian entry is 1).
    ``Scaling.identity()`` turns everything off (for checks).
    """

    variables: Mapping[str, float] = field(default_factory=dict)
    default: float = 1.0
    rows: Literal["auto", "none"] = "auto"
    objective: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.variables, Mapping):
            raise SettingsError(f"`variables` must be a mapping kind -> magnitude, got {type(self.variables).__name__}.")
        for k, v in self.variables.items():
            if not isinstance(k, str):
                raise SettingsError(f"`variables` keys must be variable kinds (strings), got {k!r}.")
            real(v, f"variables[{k!r}]", lo=0.0, lo_open=True, hi=1e12)
        real(self.default, "default", lo=0.0, lo_open=True, hi=1e12)
        one_of(self.rows, "rows", ("auto", "none"))
        if self.objective is not None:
            real(self.objective, "objective", lo=0.0, lo_open=True, hi=1e12)

    @classmethod
    def identity(cls) -> Scaling:
        return cls(rows="none", objective=1.0)

    def of(self, kind: str) -> float:
        return float(self.variables.get(kind, self.default))


def check_output_limits(y_limits: tuple[float, float] | None, limit_weight: float | None) -> None:
    """``y_limits = (low, high)`` finite with ``low < high``; ``limit_weight`` positive and only with limits."""
    if y_limits is not None:
        try:
            lo, hi = (real(v, "y_limits") for v in y_limits)  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise SettingsError(f"`y_limits` must be a pair (low, high), got {y_limits!r}.") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise SettingsError(f"`y_limits` must be (low, high) with low < high, got {y_limits}.")
    if limit_weight is not None:
        if y_limits is None:
            raise SettingsError("`limit_weight` makes the output limits elastic: give `y_limits` too.")
        real(limit_weight, "limit_weight", lo=0.0, lo_open=True, hi=1e12)


def _check_weight(w: ArrayLike, name: str, size: int) -> FloatArray:
    """A weight given as a scalar, a vector (diagonal) or a matrix; returns the PSD matrix."""
    if isinstance(w, (bool, np.bool_, str, bytes)) or w is None:
        raise SettingsError(f"`{name}` must be a scalar, a vector or a matrix of weights, got {w!r}.")
    try:
        arr = np.asarray(w, dtype=np.float64)
    except (TypeError, ValueError):
        raise SettingsError(f"`{name}` must be a scalar, a vector or a matrix of weights, got {w!r}.") from None
    if arr.ndim == 0:
        arr = np.eye(size) * float(arr)
    elif arr.ndim == 1:
        arr = np.diag(as_vector(arr, name, size, error=SettingsError))
    if arr.shape != (size, size) or not np.all(np.isfinite(arr)):
        raise SettingsError(f"`{name}` must be a scalar, a length-{size} vector or a {size}x{size} matrix.")
    if np.max(np.abs(arr)) > 1e12:
        raise SettingsError(f"`{name}` must have entries of at most 1e12 in magnitude.")
    if not np.allclose(arr, arr.T) or np.min(np.linalg.eigvalsh(arr)) < 0.0:
        raise SettingsError(f"`{name}` must be symmetric positive semi-definite (a weight >= 0).")
    return arr


def _check_scaling(scaling: object) -> None:
    if not isinstance(scaling, Scaling):
        raise SettingsError(f"`scaling` must be a Scaling, got {type(scaling).__name__}.")


def _check_window(horizon: object, ref: Reference) -> None:
    """The prediction window fits the reference: ``N <= K`` (receding) -- beyond its end a reference is held."""
    if not isinstance(horizon, Horizon):
        raise SettingsError(f"`horizon` must be a Horizon, got {type(horizon).__name__}.")
    if horizon.N > ref.K:
        raise SettingsError(f"the {horizon.mode} horizon of N = {horizon.N} nodes is longer than the reference ({ref.K} samples, "
                            f"{ref.t_end - ref.t0:g} s); give a longer reference or a shorter horizon.")
def _check_hold(input_hold: str, substeps: object) -> None:
    """``input_hold`` in :data:`INPUT_HOLDS`; ``substeps`` an integer >= 1 (shared by P1, P2, P3)."""
    one_of(input_hold, "input_hold", INPUT_HOLDS)
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise SettingsError(f"`substeps` must be an integer >= 1, got {substeps!r}.")


def _check_terminal(terminal: str, terminal_weight: float, min_hard_nodes: int, rho_inf: float) -> None:
    """Validation shared by P2 and P3."""
    one_of(terminal, "terminal", ("hard", "soft"))
    real(terminal_weight, "terminal_weight", lo=0.0, hi=1e12)
    integer(min_hard_nodes, "min_hard_nodes", lo=2, hi=10**6)
    in_closed_interval(rho_inf, "rho_inf", 0.0, 1.0)


def _check_reference(ref: object, model: MechanicalModel, h: float | None) -> None:
    if not isinstance(ref, Reference):
        raise SettingsError(f"`reference` must be a Reference, got {type(ref).__name__} (build one with "
                            "Reference(values, h=...) or Reference.from_function(f, t0=..., tf=..., h=...)).")
    if ref.ny != model.ny:
        raise SettingsError(f"the reference has {ref.ny} outputs, the model {model.ny}.")
    if h is not None and not math.isclose(ref.h, h, rel_tol=1e-9):
        raise SettingsError(f"the reference grid step {ref.h} differs from the transcription step {h}.")


@dataclass(frozen=True, kw_only=True, eq=False)
class FeedforwardProblem:
    """P1: offline feed-forward over the whole reference (eq. P1, Sect. 3.3).

    ``min sum_i [e_i^T Q e_i + u_i^T R u_i] h`` over all nodes (the checked mathematics (docs/paper-errata.md) A9: every input is in
    the cost, so none is left free), ``e_i = y_d(t_i) - y(q_i)``, subject to the equation of
    motion at every node (with the input held over each interval by default, T1),
    generalized-alpha between nodes, ``a_0 = ddq_0`` (A2) and the terminal output
    ``y(q_N) = y_d(t_N)``. Under the hold, the last node's input drives no interval; the effort
    cost sets it to zero.

    Attributes
    ----------
    model : MechanicalModel
        Nominal model.
    reference : Reference
        ``y_d`` on the transcription grid; the problem has ``reference.K`` nodes (pre- and
        post-actuation are simply reference samples before/after the motion).
    Q : float or array
        Tracking weight [1/m^2 s] (paper-errata 6.1: ``Q/R >= 2e4`` to avoid the weak-form bias).
    R : float or array
        Effort weight [1/N^2 s].
    ic : {"fixed", "free"}
        Fix ``x(t_0) = x0`` (default, paper-errata 6.1) or leave it to the optimizer (the paper).
    x0 : array_like, shape (2n,), optional
        Initial state for ``ic="fixed"``.
    input_hold : {"zoh", "foh"}
        The input between two nodes (T1). ``"zoh"`` (default): ``u_i`` is held over the interval
        ``[t_i, t_{i+1})``, as the plant receives it from :meth:`Supervisor.step`; the
        equation of motion (8) then holds at each node twice, with ``u_i`` (right limit, ``ddq``)
        and with ``u_{i-1}`` (left limit, ``ddq_left``), and generalized-alpha (11)-(13) on
        interval ``i`` uses the accelerations under ``u_i`` at both ends. ``"foh"``: eq. (8) at
        each node with its own input only, which models an input interpolated linearly between
        the nodes (the plant must then be stepped with ``Plant.step(u, h, u_end=...)``).
    substeps : int
        Generalized-alpha steps per interval (>= 1): the interval is integrated with ``h /
        substeps`` under the same input (interpolated for ``"foh"``), with interior points as
        extra variables. 1 (default): one step per interval, as eq. (11)-(13) print.
    rho_inf : float
        Generalized-alpha spectral radius (default 0.9).
    scaling : Scaling
    """

    model: MechanicalModel
    reference: Reference
    Q: ArrayLike = 2e4
    R: ArrayLike = 1.0
    ic: Literal["fixed", "free"] = "fixed"
    x0: ArrayLike | None = None
    input_hold: Literal["zoh", "foh"] = "zoh"
    substeps: int = 1
    rho_inf: float = 0.9
    scaling: Scaling = field(default_factory=Scaling)

    def __post_init__(self) -> None:
        if not isinstance(self.model, MechanicalModel):
            raise SettingsError(f"`model` must be a MechanicalModel, got {type(self.model).__name__}.")
        _check_reference(self.reference, self.model, None)
        object.__setattr__(self, "Q", _check_weight(self.Q, "Q", self.model.ny))
        object.__setattr__(self, "R", _check_weight(self.R, "R", self.model.m))
        one_of(self.ic, "ic", ("fixed", "free"))
        if self.ic == "fixed":
            if self.x0 is None:
                raise SettingsError("`x0` is required with ic='fixed'.")
            object.__setattr__(self, "x0", self.model.check_state(self.x0, "x0"))
        in_closed_interval(self.rho_inf, "rho_inf", 0.0, 1.0)
        _check_hold(self.input_hold, self.substeps)
        _check_scaling(self.scaling)

    @property
    def h(self) -> float:
        return self.reference.h

    @property
    def N(self) -> int:
        return self.reference.K


@dataclass(frozen=True, kw_only=True, eq=False)
class BaselineMPCProblem:
    """P2: baseline MPC (eq. P2, Sect. 3.4).

    ``min sum_i e_i^T Q e_i h + sum_i du_i^T R du_i h``, ``du_i = u_{i+1} - u_i``, subject to the
    equation of motion (the input held over each interval by default, T1), generalized-alpha, the
    measured ``q`` *and* ``dq`` at the first node (A1),
    ``a_0 = ddq_0`` (A2) and the terminal output. The terminal equality is replaced by a
    penalty ``terminal_weight |e_N|^2`` when the window has fewer than ``min_hard_nodes`` nodes
    (paper-errata 6.2; not in the paper).

    Attributes
    ----------
    model : MechanicalModel
    reference : Reference
    horizon : Horizon
    Q, R : float or array
        Tracking weight [1/m^2 s] and input-rate weight [1/N^2 s]. The paper gives neither.
    terminal : {"hard", "soft"}
    terminal_weight : float
        Weight of the soft terminal penalty [1/m^2].
    min_hard_nodes : int
    input_cost : {"rate", "level"}
        Penalise ``du`` (P2, default) or ``u`` itself (``Q = 0`` then gives the nominal block of
        the literal P3: the "tube-free problem" of paper-errata 6.4).
    pseudo_acceleration : {"reset", "carry"}
        ``"reset"``: ``a_0 = ddq_0`` at every tick (A2, paper-errata 1.4). ``"carry"``: from the
        second RTI tick on, ``a_0 - ddq_0`` keeps the value of the shifted plan (the integrator's
        memory is carried over, so the shifted plan stays consistent and warm starts improve).
    u_max : float, optional
        Input limit ``|u| <= u_max`` at every node [N or N m] (C3; not in the paper).
    y_limits : (float, float), optional
        Output limits ``y_lo <= y(q) <= y_hi`` at nodes 1.. (node 0 is measured), *not*
        tightened: P2 has no tube (C5; not in the paper).
    limit_weight : float, optional
        ``None``: hard output limits; ``W > 0``: elastic, as in :class:`TubeMPCProblem`.
    input_hold, substeps : as in :class:`FeedforwardProblem`.
    rho_inf : float
    scaling : Scaling
    """

    model: MechanicalModel
    reference: Reference
    horizon: Horizon
    Q: ArrayLike = 1e3
    R: ArrayLike = 0.5
    terminal: Literal["hard", "soft"] = "hard"
    terminal_weight: float = 1e4
    min_hard_nodes: int = 5
    input_cost: Literal["rate", "level"] = "rate"
    pseudo_acceleration: Literal["reset", "carry"] = "reset"
    u_max: float | None = None
    y_limits: tuple[float, float] | None = None
    limit_weight: float | None = None
    input_hold: Literal["zoh", "foh"] = "zoh"
    substeps: int = 1
    rho_inf: float = 0.9
    scaling: Scaling = field(default_factory=Scaling)

    def __post_init__(self) -> None:
        if not isinstance(self.model, MechanicalModel):
            raise SettingsError(f"`model` must be a MechanicalModel, got {type(self.model).__name__}.")
        _check_reference(self.reference, self.model, None)
        _check_window(self.horizon, self.reference)
        _check_reference(self.reference, self.model, self.horizon.h)
        if self.u_max is not None:
            real(self.u_max, "u_max", lo=0.0, lo_open=True, hi=1e12)
        check_output_limits(self.y_limits, self.limit_weight)
        _check_scaling(self.scaling)
        one_of(self.input_cost, "input_cost", ("rate", "level"))
        one_of(self.pseudo_acceleration, "pseudo_acceleration", ("reset", "carry"))
        object.__setattr__(self, "Q", _check_weight(self.Q, "Q", self.model.ny))
        object.__setattr__(self, "R", _check_weight(self.R, "R", self.model.m))
        _check_terminal(self.terminal, self.terminal_weight, self.min_hard_nodes, self.rho_inf)
        _check_hold(self.input_hold, self.substeps)

    @property
    def h(self) -> float:
        return self.horizon.h


@dataclass(frozen=True, kw_only=True, eq=False)
class TubeMPCProblem:
    """P3: dynamic tube-MPC (eq. 51 and P3, Sect. 4.4), literal unless stated.

    Per node ``q, dq, ddq, a, c, alpha, dc, dalpha, u, u_aux``; cost
    ``sum_i [gamma_obj alpha_i^2 + u_i^T R u_i] h`` over all nodes. Constraints: equation of
    motion with the MPC input ``u`` only (``c_mot``; held over each interval by default, ``c_mot_left``,
    T1), generalized-alpha, the measured state at the
    first node (A1), ``a_0 = ddq_0`` (A2), the terminal output, the tube rate ``c_tube`` (smooth
    form), the backward-Euler integration of ``c`` (A3), ``c_0 = c_ctrl`` (A5), ``c_aux``
    (``u_aux + u = u_ida(q, dq; alpha, c)``), ``c_alpha`` (forward difference, last node repeated),
    ``alpha >= alpha_min > 0``, ``c >= 0``, ``alpha c <= k_v - kv_margin`` (A4) and, optionally,
    ``c <= c_max`` (paper-errata 9.3).

    As printed, the problem decouples (A7): ``alpha* = alpha_min`` and ``u*`` does not depend on
    the tube. That is the paper's mode and the default here.

    Attributes
    ----------
    design : IdaPbcDesign
        Ancillary law and tube (its model is the prediction model).
    reference : Reference
    horizon : Horizon
    R : float or array
        Input weight [1/N^2 s] (paper ``beta_obj``: 0.5 two-mass, 5 inertia wheel).
    gamma_obj : float
        Weight of ``alpha^2`` (paper 0.7).
    alpha_min : float
        Lower bound of ``alpha`` (A4; default 1e-3).
    kv_margin : float
        ``alpha c <= k_v - kv_margin`` (0: the paper; ``kappa_min`` keeps the inside-tube condition).
    c_max : float, optional
        Upper bound of ``c`` [J].
    fixed_alpha : float, optional
        Fix ``alpha`` to this value (tube-MPC with a fixed tube rate, Fig. 4, 10).
    terminal : {"hard", "soft"}
    terminal_weight, min_hard_nodes : as in :class:`BaselineMPCProblem`.
    predict_disturbance : bool
        Add the current estimate ``dtil`` to the prediction model's residual (not in the paper).
    pseudo_acceleration : {"reset", "carry"}
        As in :class:`BaselineMPCProblem`.
    prediction : {"nominal", "policy"}
        ``"nominal"``: ``c_mot`` is driven by the MPC input ``u`` (the paper, A6; the tube then
        decouples, A7). ``"policy"`` (C1-C5, not in the paper): ``c_mot`` is driven by the input
        the plant will receive, ``pi = k_m u + k_a u_aux`` with ``u_aux + u = u_ida(q, dq; alpha, c)``,
        so ``alpha`` and ``c`` shape the predicted trajectory through the tube action ``u0``.
    k_m, k_a : float
        Policy gains of eq. (52) used by ``prediction="policy"`` and by ``u_max`` (the supervisor
        must apply the same).
    tracking_Q : float
        Weight of the P2 tracking term ``sum e^T Q e h`` added to the cost (paper-errata 6.4 (a);
        0: the paper's P3) [1/m^2 s or 1/rad^2 s].
    u_max : float, optional
        Limit ``|k_m u + k_a u_aux| <= u_max`` on the applied input at every node [N or N m].
    y_limits : (float, float), optional
        Output limits, tightened by the tube on the plan: ``y_lo + m(c) <= y(q) <= y_hi - m(c)``
        with ``m(c) = sqrt(2 kappa c+ + eta^2)``, ``c+`` a smooth ``max(c, 0)``, and ``kappa`` from
        :meth:`IdaPbcDesign.output_error_gain` (inside ``{H_d <= c}``,
        ``|y - y*| <= sqrt(2 kappa c)``; ``m`` over-approximates it by at most
        ``sqrt(kappa eta + eta^2)``).
    limit_weight : float, optional
        ``None``: the (tightened) output limits are hard. A weight ``W > 0`` makes them elastic:
        a slack ``s_k >= 0`` per node and output relaxes both sides (``y + m(c) - s <= y_hi``,
        ``y - m(c) + s >= y_lo``) at the cost ``W sum s_k^2 h`` [1/m^2 s or 1/rad^2 s]. The QP then
        stays feasible when the tube at activation is wider than the distance to a limit; a
        quadratic penalty lets an active limit be exceeded by about ``multiplier / (2 W h)``, so
        choose ``W`` large against the other weights.
    limit_l1 : float, optional
        With elastic limits, also the linear cost ``limit_l1 sum_k s_k h`` of the slack: an exact
        penalty, so that the slack stays zero wherever the (tightened) limits can be met at all, once
        ``limit_l1`` exceeds the limit rows' multipliers (the quadratic penalty alone lets a limit be
        exceeded by ``multiplier / (2 W h)``) [1/m s or 1/rad s]. ``None``: none.
    tightening_eta : float
        ``eta`` of the tightening margin (keeps ``m`` differentiable at ``c = 0``).
    tube : {"continuous", "sampled"}
        ``"continuous"`` (default): the paper's tube ODE (eq. 25/36) with ``c, alpha`` per node, as
        above. ``"sampled"`` (docs/decisions.md F3, not in the paper): the tube of the sampled loop
        around the plan. The per-node variables are ``q, dq, ddq, a, u, u_aux`` (no ``c, alpha, dc,
        dalpha``); the prediction is the policy (``prediction="policy"`` is required) with the
        ancillary law without its tube action (``u_aux + u = u_ida(q, dq; alpha = 0)``, eq. 52 with
        ``alpha = c = 0``); the output limits ``y_limits`` are tightened by the exact worst case
        ``beta_i`` of the sampled loop under ``tube_bounds`` (eq. F3.2): ``y_lo + beta_i <= y(q_i)
        <= y_hi - beta_i``, elastic with ``limit_weight``. ``gamma_obj``, ``alpha_min``,
        ``kv_margin`` play no role; ``c_max`` and ``fixed_alpha`` must not be set.
    tube_bounds : TubeBounds, optional
        ``tube="sampled"``: bounds on the unknown forces and on the measurement error the tube
        must hold for (default: none, a tube of zero width).
    tube_plants : tuple of MechanicalModel
        ``tube="sampled"``: the true plants the tube must hold for (e.g. the ends of a damping
        range; the design's model is always included): ``beta`` is the worst over them.
    tube_gain : TubeGain, optional
        ``tube="sampled"``: the dynamic tube (docs/decisions.md D1-D4). Every node gets a gain
        ``kappa_i`` in ``[0, kappa_max]`` (a decision, cost ``tube_gain.weight kappa_i^2 h``) of the
        feedback the tube assumes on the error, ``K_0 + kappa_i K_1``, and the limits are tightened by
        the exact worst case along the chosen gains, ``beta_i(kappa)``; with ``u_max`` the input keeps
        the worst-case ancillary action in reserve. ``None``: the static sampled tube (``kappa = 0``,
        the tightening is data).
    input_reference : array_like, shape (K, m), optional
        The MPC input per sample of the reference's grid that the effort term is measured from: the cost
        becomes ``sum (u_i - u_ref,k0+i)^T R (u_i - u_ref,k0+i) h`` (nodes past the last sample take the
        last row) [input unit]. With :func:`~rti_tube.control.feedforward.policy_input_reference` the plan
        pays only for departing from the feed-forward (docs/decisions.md D7). ``None``: ``u_ref = 0``, the
        paper's ``R u^2``.
    input_hold, substeps : as in :class:`FeedforwardProblem`.
    rho_inf : float
    scaling : Scaling
    """

    design: IdaPbcDesign
    reference: Reference
    horizon: Horizon
    R: ArrayLike = 0.5
    gamma_obj: float = 0.7
    alpha_min: float = 1e-3
    kv_margin: float = 0.0
    c_max: float | None = None
    fixed_alpha: float | None = None
    terminal: Literal["hard", "soft"] = "hard"
    terminal_weight: float = 1e4
    min_hard_nodes: int = 5
    predict_disturbance: bool = False
    pseudo_acceleration: Literal["reset", "carry"] = "reset"
    prediction: Literal["nominal", "policy"] = "nominal"
    k_m: float = 1.0
    k_a: float = 1.0
    tracking_Q: float = 0.0
    u_max: float | None = None
    y_limits: tuple[float, float] | None = None
    limit_weight: float | None = None
    limit_l1: float | None = None
    tightening_eta: float = 1e-6
    tube: Literal["continuous", "sampled"] = "continuous"
    tube_bounds: TubeBounds | None = None
    tube_plants: tuple[MechanicalModel, ...] = ()
    tube_gain: TubeGain | None = None
    input_reference: ArrayLike | None = None
    input_hold: Literal["zoh", "foh"] = "zoh"
    substeps: int = 1
    rho_inf: float = 0.9
    scaling: Scaling = field(default_factory=Scaling)

    def __post_init__(self) -> None:
        one_of(self.pseudo_acceleration, "pseudo_acceleration", ("reset", "carry"))
        one_of(self.tube, "tube", TUBE_MODES)
        self._check_input_reference()
        self._check_sampled()
        one_of(self.prediction, "prediction", ("nominal", "policy"))
        for name in ("k_m", "k_a"):
            real(getattr(self, name), name, lo=-1e6, hi=1e6)
        real(self.tracking_Q, "tracking_Q", lo=0.0, hi=1e12)
        if self.u_max is not None:
            real(self.u_max, "u_max", lo=0.0, lo_open=True, hi=1e12)
        check_output_limits(self.y_limits, self.limit_weight)
        if self.limit_l1 is not None:
            if self.limit_weight is None:
                raise SettingsError("`limit_l1` is a penalty of the elastic limits' slack: give `limit_weight` too.")
            real(self.limit_l1, "limit_l1", lo=0.0, lo_open=True, hi=1e12)
        real(self.tightening_eta, "tightening_eta", lo=0.0, lo_open=True, hi=1e6)
        boolean(self.predict_disturbance, "predict_disturbance")
        _check_scaling(self.scaling)
        if not isinstance(self.design, IdaPbcDesign):
            raise SettingsError(f"`design` must be an IdaPbcDesign, got {type(self.design).__name__}.")
        _check_reference(self.reference, self.design.model, None)
        _check_window(self.horizon, self.reference)
        _check_reference(self.reference, self.design.model, self.horizon.h)
        object.__setattr__(self, "R", _check_weight(self.R, "R", self.design.model.m))
        real(self.gamma_obj, "gamma_obj", lo=0.0, hi=1e12)
        real(self.alpha_min, "alpha_min", lo=0.0, lo_open=True, hi=1e6)
        real(self.kv_margin, "kv_margin", lo=0.0)
        kv = float(np.min(np.linalg.eigvalsh(self.design.k_v_matrix())))
        if self.kv_margin >= kv:
            raise SettingsError(f"`kv_margin` ({self.kv_margin}) must be below min eig k_v ({kv}).")
        if self.c_max is not None:
            real(self.c_max, "c_max", lo=0.0, lo_open=True, hi=1e12, unit="J")
        if self.fixed_alpha is not None:
            a = real(self.fixed_alpha, "fixed_alpha", lo=0.0, lo_open=True, hi=1e6)
            if a < self.alpha_min:
                raise SettingsError(f"`fixed_alpha` ({a}) is below `alpha_min` ({self.alpha_min}).")
        _check_terminal(self.terminal, self.terminal_weight, self.min_hard_nodes, self.rho_inf)
        _check_hold(self.input_hold, self.substeps)

    def _check_input_reference(self) -> None:
        """``input_reference``: finite, shape (K, m) with K >= 1; kept as a tuple of rows (the problem stays hashable)."""
        if self.input_reference is None:
            return
        m = self.design.model.m
        try:
            a = np.asarray(self.input_reference, dtype=np.float64)
        except (TypeError, ValueError):
            raise SettingsError("`input_reference` must be a numeric array of shape (K, m).") from None
        if a.ndim == 1 and m == 1:
            a = a.reshape(-1, 1)
        if a.ndim != 2 or a.shape[1] != m or a.shape[0] < 1:
            raise SettingsError(f"`input_reference` must have shape (K, m = {m}) with K >= 1, got {a.shape}.")
        if not np.isfinite(a).all():
            raise SettingsError("`input_reference` must be finite.")
        object.__setattr__(self, "input_reference", tuple(tuple(float(v) for v in row) for row in a))

    def _check_sampled(self) -> None:
        """The settings of ``tube="sampled"`` (and that its own settings are not given otherwise)."""
        plants = tuple(self.tube_plants)
        object.__setattr__(self, "tube_plants", plants)
        if self.tube != "sampled":
            if self.tube_bounds is not None or plants or self.tube_gain is not None:
                raise SettingsError("`tube_bounds`, `tube_plants` and `tube_gain` belong to tube='sampled'; the "
                                    "continuous tube (eq. 25/36) takes its bound from the design.")
            return
        if self.tube_gain is not None and not isinstance(self.tube_gain, TubeGain):
            raise SettingsError(f"`tube_gain` must be a TubeGain, got {type(self.tube_gain).__name__}.")
        if self.prediction != "policy":
            raise SettingsError("tube='sampled' is the tube of the loop the plant receives: give prediction='policy' "
                                f"(got prediction={self.prediction!r}).")
        if self.fixed_alpha is not None or self.c_max is not None:
            raise SettingsError("tube='sampled' has no tube ODE: `fixed_alpha` and `c_max` must not be set.")
        if self.tube_bounds is not None and not isinstance(self.tube_bounds, TubeBounds):
            raise SettingsError(f"`tube_bounds` must be a TubeBounds, got {type(self.tube_bounds).__name__}.")
        for p in plants:
            if not isinstance(p, MechanicalModel):
                raise SettingsError(f"`tube_plants` must be MechanicalModels, got {type(p).__name__}.")
        n = getattr(getattr(self.design, "model", None), "n", None)
        if self.tube_bounds is not None and n is not None and len(self.tube_bounds.force) != n:
            raise SettingsError(f"`tube_bounds.force` has {len(self.tube_bounds.force)} values; the model has "
                                f"n = {n} coordinates.")

    @property
    def model(self) -> MechanicalModel:
        return self.design.model

    @property
    def h(self) -> float:
        return self.horizon.h
