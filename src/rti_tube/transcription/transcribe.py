"""Direct transcription of P1, P2 and P3 into a :class:`SparseNLP` with per-tick data setters.

What the paper leaves implicit is decided here (paper-errata 6, ``docs/decisions.md``):

* A1: the first node's velocity is fixed with its position (``x_init``);
* A2: ``a_0 = ddq_0`` (``a_init``);
* T1/T4: the input is held over each interval by default (``input_hold="zoh"``): the equation of
  motion holds at each node with the node's input (``c_mot``, right limit ``ddq``) and with the
  previous interval's input (``c_mot_left``, left limit ``ddq_left``); generalized-alpha on
  interval ``i`` runs from ``(ddq_i, a_i)`` to ``(ddq_left_{i+1}, a_{i+1} - ddq_{i+1} +
  ddq_left_{i+1})`` (``a - ddq`` is continuous across the input's jump), optionally in
  ``substeps`` steps with interior points (``c_mot_sub``);
* A3: ``c_{i+1} = c_i + h dc_{i+1}`` (backward Euler, ``c_int``);
* A4: ``alpha >= alpha_min > 0``, ``c >= 0``, ``alpha c <= k_v - kv_margin``;
* A5: ``c_0 = c_ctrl`` (``c_init``), ``dalpha`` by forward differences and the last node repeated;
* A9: node ``i`` of the window is global grid point ``k + i``; the terminal output is imposed at
  the window's last node (receding) or at the reference's last grid point (shrinking). To keep
  one sparsity pattern for every tick, a terminal row exists at every node and only the
  terminal node's row has finite bounds; nodes after it form a cost-free tail (P2: no tracking
  there; the tail's optimum does not feed back on the nodes before it).

The measured state enters only through the bounds of ``x_init`` (and ``c_init``).
"""

from __future__ import annotations

import numpy as np

from .._typing import ArrayLike, FloatArray, IntArray
from .._validate import as_vector
from ..ancillary.ida_pbc import IdaPbcDesign
from ..ancillary.dynamic_tube import GainDirections, TubeWindow, gain_directions, mismatch_basis, tube_window
from ..ancillary.sampled_tube import SampledTightening, TubeBounds, sampled_tightening
from ..codegen import KernelSpec, compile_kernels
from ..errors import SettingsError
from ..integrators.generalized_alpha import GeneralizedAlpha, GeneralizedAlphaStepper
from ..models.base import MechanicalModel
from .layout import RowLayout, VariableLayout
from .nlp import INF, KernelBlock, SparseNLP
from .problems import BaselineMPCProblem, FeedforwardProblem, Reference, TubeMPCProblem
from .tube_block import TighteningKernel

__all__ = ["Transcription", "transcribe"]

MECH_KINDS = ("q", "dq", "ddq", "a")
#: Interior points per interval at which the dynamic tube bounds the plan's velocity through a damper mismatch.
ZETA_INNER = 3
#: Lags of the sampled tube's damper-mismatch term taken exactly; longer ones are bounded by a
#: geometric envelope through an accumulator (F3.4), which keeps the KKT matrix banded.
ZETA_LAGS = 8


def var_kinds_of(kinds: list[tuple[str, int]]) -> set[str]:
    return {k for k, _ in kinds}


def _diag(W: FloatArray, name: str) -> FloatArray:
    if not np.allclose(W, np.diag(np.diag(W))):
        raise SettingsError(f"`{name}` must be diagonal (rti_tube weights residuals componentwise).")
    return np.diag(W).copy()


def _alpha_c_kernel(model: MechanicalModel):  # type: ignore[no-untyped-def]
    """Kernel ``alpha * c`` in the model's node point (for ``alpha c <= k_v``)."""
    S = model.layout.symbols()
    mod = compile_kernels(f"alpha_c_{model.layout.n}_{model.layout.m}_{model.layout.ny}", S.flat(), (),
                          [KernelSpec("alpha_c", (S.alpha * S.c,), jacobian=True, wrt=S.decision())])
    return mod["alpha_c"]


def _tightening_kernel(design: IdaPbcDesign):  # type: ignore[no-untyped-def]
    """Kernel ``(y* + m(c), y* - m(c))``: the output range of the tube ``{H_d <= c}`` (docs/decisions.md C1).

    ``y* = y(q*(r, dtil))`` is the output at the ancillary controller's target, the centre of the
    tube, and ``m(c) = sqrt(2 kappa c+ + eta^2)`` bounds ``|y - y*|`` inside it. ``c+ = (c +
    sqrt(c^2 + eta^2)) / 2`` is a smooth ``max(c, 0)`` (``c <= c+ <= c + eta / 2`` for ``c >= 0``),
    so ``m`` over-approximates ``sqrt(2 kappa c)`` by at most ``sqrt(kappa eta + eta^2)``.
    """
    import sympy as sp

    model = design.model
    S = design.symbols
    ny = model.ny
    kap = sp.symbols(f"_kappa1:{ny + 1}", real=True)
    eta = sp.Symbol("_tight_eta", real=True)
    at_target = dict(zip(model.symbols.q, design.q_star_sym))  # type: ignore[attr-defined]
    y_star = [sp.sympify(e).xreplace(at_target) for e in model.h_sym]  # type: ignore[attr-defined]
    # c+ keeps m defined (and conservative) at the slightly negative c an inexact QP step can leave
    c_pos = (S.c + sp.sqrt(S.c**2 + eta**2)) / 2
    mrg = [sp.sqrt(2 * kap[j] * c_pos + eta**2) for j in range(ny)]
    exprs = tuple([y_star[j] + mrg[j] for j in range(ny)] + [y_star[j] - mrg[j] for j in range(ny)])
    mod = compile_kernels(f"tube_output_range_{model.name}_{design.name}", S.flat(),
                          (*design.param_symbols, *kap, eta),
                          [KernelSpec("y_tight", exprs, jacobian=True, wrt=S.decision())])
    return mod["y_tight"]


class Transcription:
    """A transcribed P1, P2 or P3 and its data: the window start, measured state, estimate, tube width.

    Build with :func:`transcribe`. Node ``i`` of the window is the global grid point
    ``k0 + i`` of the reference. All setters write into preallocated data and allocate nothing
    in the steady state.
    """

    def __init__(self, problem: FeedforwardProblem | BaselineMPCProblem | TubeMPCProblem) -> None:
        self.problem = problem
        self.tight_block: KernelBlock | None = None   # the tube's output range (P3 with y_limits)
        if isinstance(problem, TubeMPCProblem):
            self.kind = "P3"
            self.design: IdaPbcDesign | None = problem.design
            model: MechanicalModel = problem.design.model
            N, h = problem.horizon.N, problem.horizon.h
        elif isinstance(problem, BaselineMPCProblem):
            self.kind = "P2"
            self.design = None
            model = problem.model
            N, h = problem.horizon.N, problem.horizon.h
        elif isinstance(problem, FeedforwardProblem):
            self.kind = "P1"
            self.design = None
            model = problem.model
            N, h = problem.N, problem.h
        else:
            raise SettingsError(f"cannot transcribe {type(problem).__name__}.")
        self.model: MechanicalModel = model
        self.reference: Reference = problem.reference
        #: P3's tube: "continuous" (eq. 25/36, the c/alpha variables) or "sampled" (F3); None for P1/P2
        self.tube_mode: str | None = str(problem.tube) if isinstance(problem, TubeMPCProblem) else None
        self.sampled: SampledTightening | None = None
        #: the dynamic tube (P3 with tube="sampled" and a tube_gain, D1-D4): the gains' directions and the
        #: tightening block; None otherwise
        self.gains: GainDirections | None = None
        self.tube_window: TubeWindow | None = None
        #: P3 with an input reference (D7): minus the reference per grid sample, the effort rows, a node index buffer
        self._uref_neg: FloatArray | None = None
        self._effort_rows = np.zeros((0, 0), dtype=np.intp)
        self._uref_idx = np.zeros(0, dtype=np.intp)
        self._uref_buf: FloatArray = np.zeros((0, 0))
        self.tight_kernel: TighteningKernel | None = None
        #: the dynamic tube: the nodes over which its narrowest tube fits inside the output limits (N: all)
        self.tube_fits_nodes = int(N)
        #: the dynamic tube: the gains' cost weight in force, TubeGain.weight or the derived one of "tube"
        #: [1/s per kappa^2] (0 without the dynamic tube)
        self.gain_weight = 0.0
        self._n_zeta = 0
        self.N, self.h = int(N), float(h)
        self.dynamic = False
        self._dtil = np.zeros(model.n)   # the estimate of the last set_estimate (the dynamic tube's targets)
        if self.kind != "P1" and self.N > self.reference.K and problem.horizon.mode == "shrinking":  # type: ignore[union-attr]
            raise SettingsError(f"a shrinking horizon of N={self.N} nodes exceeds the reference ({self.reference.K}).")
        self.mode = "shrinking" if self.kind == "P1" else problem.horizon.mode  # type: ignore[union-attr]
        self.genalpha = GeneralizedAlpha.from_rho_inf(problem.rho_inf)
        n, m, ny = model.n, model.m, model.ny
        self.hold = str(problem.input_hold)
        self.substeps = int(problem.substeps)
        S = self.substeps
        kinds: list[tuple[str, int]] = [("q", n), ("dq", n), ("ddq", n), ("a", n)]
        if self.hold == "zoh":
            kinds += [("ddq_left", n)]   # acceleration at the node under the previous input (T1)
        if S > 1:
            # interior points of the interval that ends at the node (T1, substeps)
            kinds += [(f"{k}_sub", n * (S - 1)) for k in MECH_KINDS]
        if self.tube_mode == "continuous":
            kinds += [("c", 1), ("alpha", 1), ("dc", 1), ("dalpha", 1), ("u", m), ("u_aux", m)]
        elif self.tube_mode == "sampled":
            kinds += [("u", m), ("u_aux", m)]   # no tube state: the width is data (F3)
            prob3 = problem
            assert isinstance(prob3, TubeMPCProblem) and self.design is not None
            bounds = prob3.tube_bounds if prob3.tube_bounds is not None else TubeBounds(force=(0.0,) * n)
            # the dynamic tube chooses its gain: its zero-gain end (the static tube) may not contract (D1)
            self.sampled = sampled_tightening(self.design, h, self.N, bounds, plants=prob3.tube_plants,
                                              k_a=float(prob3.k_a), r=self.reference.values[0],
                                              allow_unstable=prob3.tube_gain is not None)
            self.dynamic = prob3.tube_gain is not None
            tightened = prob3.y_limits is not None or (self.dynamic and prob3.u_max is not None)
            if self.dynamic:
                # the states through which the damping set acts (one column for a damper range, D2)
                self._mis_basis = mismatch_basis(self.design, prob3.tube_plants, k_a=float(prob3.k_a),
                                                 r=self.reference.values[0])
                self._n_zeta = int(self._mis_basis.shape[1]) if tightened else 0
            else:
                self._n_zeta = int(self.sampled.mismatch_cols.size) if tightened else 0
            if self.dynamic:
                kinds += [("kappa", 1)]   # the gain of each interval (D1)
            if self._n_zeta:
                # zeta_i >= |dq_k| of the plan over interval i, for the damping a plant changes (F3.4);
                # static tube: lags below L exactly, the tail through a geometric accumulator sigma (banded);
                # dynamic tube: every lag exactly, through the tightening block (D2)
                self._zeta_L = min(ZETA_LAGS, self.N - 1)
                kinds += [("zeta", self._n_zeta)]
                if self._zeta_L < self.N - 1 and not self.dynamic:
                    kinds += [("sigma", self._n_zeta)]
        else:
            kinds += [("u", m)]
        limits = self.kind != "P1" and problem.y_limits is not None  # type: ignore[union-attr]
        elastic = limits and problem.limit_weight is not None  # type: ignore[union-attr]
        if elastic:
            kinds += [("s_y", ny)]   # slack of the elastic output limits (C2)
        var = VariableLayout(kinds, self.N)
        nodes = np.arange(self.N)
        intervals = np.arange(self.N - 1)
        row_kinds: list[tuple[str, int, IntArray | list[int]]] = [("x_init", 2 * n, [0]), ("a_init", n, [0]),
                                                                   ("c_mot", n, nodes)]
        if self.hold == "zoh":
            row_kinds += [("c_mot_left", n, nodes[1:]), ("left_init", n, [0])]
        if S > 1:
            row_kinds += [("c_mot_sub", n * (S - 1), nodes[1:]), ("sub_init", 4 * n * (S - 1), [0])]
        row_kinds += [("gen_alpha", 3 * n * S, intervals), ("terminal", ny, nodes)]
        res_kinds: list[tuple[str, int, IntArray | list[int]]] = []
        if self.kind == "P1":
            res_kinds += [("track", ny, nodes), ("effort", m, nodes)]
        elif self.kind == "P2":
            inputs = ("rate", m, intervals) if problem.input_cost == "rate" else ("effort", m, nodes)  # type: ignore[union-attr]
            res_kinds += [("track", ny, nodes), inputs, ("terminal_soft", ny, nodes)]
            if problem.u_max is not None:  # type: ignore[union-attr]
                row_kinds += [("u_applied", m, nodes)]
            if limits:
                row_kinds += [("y_lim", 2 * ny, nodes)]
        elif self.tube_mode == "sampled":
            row_kinds += [("c_aux", m, nodes)]
            if problem.u_max is not None:  # type: ignore[union-attr]
                # the dynamic tube tightens the two sides apart (upper rows, then lower rows; D2)
                row_kinds += [("u_applied", 2 * m if self.dynamic else m, nodes)]
            if self.dynamic:
                row_kinds += [("kappa_bound", 1, nodes)]
                res_kinds += [("kappa", 1, nodes)]
                blk = problem.tube_gain.blocks(self.N)  # type: ignore[union-attr]
                self._kappa_blocks = blk
                tied = nodes[1:][blk[1:] == blk[:-1]]    # nodes that share the gain of the node before
                if tied.size:
                    row_kinds += [("kappa_tie", 1, tied)]
            if limits:
                row_kinds += [("y_lim", 2 * ny, nodes)]   # plain output rows, bounds tightened by beta (F3)
            if self._n_zeta:
                row_kinds += [("zeta_bound", 4 * self._n_zeta, intervals)]
                if self.dynamic:   # and at interior points of each interval (D2)
                    row_kinds += [("zeta_inner", 2 * ZETA_INNER * self._n_zeta, intervals)]
                res_kinds += [("zeta", self._n_zeta, nodes)]
                if "sigma" in var_kinds_of(kinds):
                    row_kinds += [("sigma_rec", self._n_zeta, intervals), ("sigma_init", self._n_zeta, [0])]
            res_kinds += [("effort", m, nodes), ("terminal_soft", ny, nodes)]
            if problem.tracking_Q > 0.0:  # type: ignore[union-attr]
                res_kinds += [("track", ny, nodes)]
        else:
            row_kinds += [("c_tube", 1, nodes), ("c_int", 1, intervals), ("c_init", 1, [0]), ("c_aux", m, nodes),
                          ("c_alpha", 1, intervals), ("c_alpha_last", 1, [self.N - 1]), ("alpha_c", 1, nodes),
                          ("alpha_bound", 1, nodes), ("c_bound", 1, nodes)]
            if problem.u_max is not None:  # type: ignore[union-attr]
                row_kinds += [("u_applied", m, nodes)]
            if problem.y_limits is not None:  # type: ignore[union-attr]
                row_kinds += [("y_tight", 2 * ny, nodes)]
            res_kinds += [("alpha", 1, nodes), ("effort", m, nodes), ("terminal_soft", ny, nodes)]
            if problem.tracking_Q > 0.0:  # type: ignore[union-attr]
                res_kinds += [("track", ny, nodes)]
        if self.kind != "P1":
            # the input the plant receives, free unless a recovery window bounds it (R4, set_input_window)
            row_kinds += [("u_window", m, nodes)]
        if elastic:
            row_kinds += [("s_bound", ny, nodes)]
            res_kinds += [("limit_slack", ny, nodes)]
        nlp = SparseNLP(var, RowLayout(row_kinds), RowLayout(res_kinds))
        self.nlp = nlp
        self.var = var
        self._build_mechanics()
        if self.tube_mode == "continuous":
            self._build_tube()
        elif self.tube_mode == "sampled":
            self._build_sampled()
        if self.kind != "P1":
            self._build_limits()
        self._build_cost()
        self._build_scaling()
        # per-tick data buffers
        self._yref = np.zeros((self.N, ny))
        self._times = np.zeros(self.N)
        self._node_numbers = np.arange(self.N)
        self.k0 = -1
        self.terminal_node = self.N - 1
        self._terminal_soft = False
        #: (terminal node, soft) of the last window: set_window rewrites the bound patterns only when it moves
        self._window_pattern: tuple[int, bool] | None = None
        self.set_window(0)

    # ================================================================ building
    def _block(self, name: str, kernel, theta: FloatArray, sources: dict[str, list[tuple[str, float]]],  # type: ignore[no-untyped-def]
               rows: IntArray, rcoef: FloatArray | float, target: str) -> KernelBlock:
        """A kernel at every node, its slots gathered from variable kinds of the same node."""
        var = self.var
        src = {slot: [(var.index(kind), coef) for kind, coef in terms] for slot, terms in sources.items()}
        return self._block_at(name, kernel, theta, np.arange(self.N), src, rows, rcoef, target)

    def _block_at(self, name: str, kernel, theta: FloatArray, nodes: IntArray,  # type: ignore[no-untyped-def]
                  sources: dict[str, list[tuple[IntArray, float]]], rows: IntArray, rcoef: FloatArray | float,
                  target: str, t_offset: float = 0.0) -> KernelBlock:
        """A kernel at the given nodes, its slots gathered from explicit index arrays, shape (K, size)."""
        K = int(np.asarray(nodes).shape[0])
        blk = KernelBlock(name, kernel, theta, self.model.layout, nodes, sources, rows,
                          np.broadcast_to(np.asarray(rcoef, dtype=np.float64), (K, kernel.n_out)).copy(),
                          t_offset=t_offset)
        (self.nlp.con_blocks if target == "con" else self.nlp.res_blocks).append(blk)
        return blk

    def _sub_index(self, kind: str, j: int) -> IntArray:
        """Indices of interior point ``j`` (0-based) of ``kind`` at every node, shape (N, n)."""
        n = self.model.n
        return self.var.index(f"{kind}_sub")[:, j * n:(j + 1) * n]

    def _interval_points(self) -> list[dict[str, list[tuple[IntArray, float]]]]:
        """The points of every interval's generalized-alpha steps as linear maps of the variables.

        Point ``p = 0 .. S`` of interval ``i`` (``S`` = substeps) is ``t_i + p h / S``: node ``i``
        (right limits), the interior points stored at node ``i + 1``, and node ``i + 1`` with its
        left limits. Each component (``q, dq, ddq, a``) is a list of ``(indices (N-1, n),
        coefficient)``; under a zero-order hold the last point's acceleration is ``ddq_left`` and
        its pseudo-acceleration ``a - ddq + ddq_left`` (``a - ddq`` continuous, T4).
        """
        var, S = self.var, self.substeps
        first = {k: [(var.index(k)[:-1], 1.0)] for k in MECH_KINDS}
        pts = [first]
        for j in range(S - 1):
            pts.append({k: [(self._sub_index(k, j)[1:], 1.0)] for k in MECH_KINDS})
        last: dict[str, list[tuple[IntArray, float]]] = {"q": [(var.index("q")[1:], 1.0)],
                                                         "dq": [(var.index("dq")[1:], 1.0)]}
        if self.hold == "zoh":
            last["ddq"] = [(var.index("ddq_left")[1:], 1.0)]
            last["a"] = [(var.index("a")[1:], 1.0), (var.index("ddq")[1:], -1.0), (var.index("ddq_left")[1:], 1.0)]
        else:
            last["ddq"] = [(var.index("ddq")[1:], 1.0)]
            last["a"] = [(var.index("a")[1:], 1.0)]
        pts.append(last)
        return pts

    def _build_mechanics(self) -> None:
        nlp, var, model = self.nlp, self.var, self.model
        n, N, h, S = model.n, self.N, self.h, self.substeps
        rows = nlp.rows
        # c_mot: M ddq + g - A u (+ dtil if predicted) = 0 at every node (eq. 8), the node's own input.
        prob = self.problem
        if self.kind == "P3" and prob.prediction == "policy":  # type: ignore[union-attr]
            u_src: list[tuple[str, float]] = [("u", float(prob.k_m)), ("u_aux", float(prob.k_a))]  # type: ignore[union-attr]
        else:
            u_src = [("u", 1.0)]
        self.mot_block = self._block("c_mot", model.kernels.res, model.theta,
                                     {"q": [("q", 1.0)], "dq": [("dq", 1.0)], "ddq": [("ddq", 1.0)], "u": u_src},
                                     rows.index("c_mot"), 1.0, "con")
        self.dynamics_blocks: list[KernelBlock] = [self.mot_block]
        # the input of the interval ending at node i = 1..N-1, at the fraction th of the interval
        def interval_input(th: float) -> list[tuple[IntArray, float]]:
            if self.hold == "zoh":
                return [(var.index(k)[:-1], c) for k, c in u_src]
            return [(var.index(k)[:-1], (1.0 - th) * c) for k, c in u_src] + [(var.index(k)[1:], th * c) for k, c in u_src]
        later = np.arange(1, N)
        if self.hold == "zoh":
            # c_mot_left: eq. (8) at node i with the input held over interval i-1 (the left limit, T1)
            self.dynamics_blocks.append(self._block_at(
                "c_mot_left", model.kernels.res, model.theta, later,
                {"q": [(var.index("q")[1:], 1.0)], "dq": [(var.index("dq")[1:], 1.0)],
                 "ddq": [(var.index("ddq_left")[1:], 1.0)], "u": interval_input(1.0)},
                rows.index("c_mot_left"), 1.0, "con"))
            # node 0 ends no interval: its left limit is pinned to its right limit
            rl0 = rows.index("left_init")[0]
            nlp.con_lin.add(rl0, var.at("ddq_left", 0), 1.0)
            nlp.con_lin.add(rl0, var.at("ddq", 0), -1.0)
        if S > 1:
            rsub = rows.index("c_mot_sub")
            for j in range(S - 1):
                th = (j + 1) / S
                self.dynamics_blocks.append(self._block_at(
                    f"c_mot_sub{j}", model.kernels.res, model.theta, later,
                    {"q": [(self._sub_index("q", j)[1:], 1.0)], "dq": [(self._sub_index("dq", j)[1:], 1.0)],
                     "ddq": [(self._sub_index("ddq", j)[1:], 1.0)], "u": interval_input(th)},
                    rsub[:, j * n:(j + 1) * n], 1.0, "con", t_offset=(th - 1.0) * h))
            # node 0's interior points belong to no interval: pinned to node 0's values
            rs0 = rows.index("sub_init")[0].reshape(4, S - 1, n)
            for c, k in enumerate(MECH_KINDS):
                for j in range(S - 1):
                    nlp.con_lin.add(rs0[c, j], self._sub_index(k, j)[0], 1.0)
                    nlp.con_lin.add(rs0[c, j], var.at(k, 0), -1.0)
        # generalized-alpha rows (eq. 11-13), S steps of h / S per interval: E_k chi_p + E_k1 chi_p+1 = 0.
        Ek, Ek1 = self.genalpha.constraint_blocks(h / S, n)
        ga_rows = rows.index("gen_alpha")  # (N-1, 3n S)
        pts = self._interval_points()
        for j in range(S):
            rr_j = ga_rows[:, 3 * n * j:3 * n * (j + 1)]
            for E, pt in ((Ek, pts[j]), (Ek1, pts[j + 1])):
                for c, k in enumerate(MECH_KINDS):
                    blockE = E[:, c * n:(c + 1) * n]
                    r_nz, l_nz = np.nonzero(blockE)
                    for idx, coef in pt[k]:
                        vals = np.broadcast_to(blockE[r_nz, l_nz] * coef, (N - 1, r_nz.shape[0])).ravel()
                        nlp.con_lin.add(rr_j[:, r_nz], idx[:, l_nz], vals)
        # a_0 = ddq_0 (A2)
        ra = rows.index("a_init")[0]
        nlp.con_lin.add(ra, var.at("a", 0), 1.0)
        nlp.con_lin.add(ra, var.at("ddq", 0), -1.0)
        # measured state at node 0 (A1): identity rows, bounds set by set_state
        rx = rows.index("x_init")[0]
        nlp.con_lin.add(rx, np.concatenate([var.at("q", 0), var.at("dq", 0)]), 1.0)
        nlp.lo[rx], nlp.hi[rx] = -INF, INF
        # terminal output rows at every node (activated by bounds)
        self.term_block = self._block("terminal", model.kernels.output, model.theta, {"q": [("q", 1.0)]},
                                      rows.index("terminal"), 1.0, "con")
        rt = rows.index("terminal")
        nlp.lo[rt.ravel()], nlp.hi[rt.ravel()] = -INF, INF

    def _build_tube(self) -> None:
        assert self.design is not None
        prob = self.problem
        assert isinstance(prob, TubeMPCProblem)
        nlp, var, design = self.nlp, self.var, self.design
        N, h, m = self.N, self.h, self.model.m
        rows = nlp.rows
        mech = {"q": [("q", 1.0)], "dq": [("dq", 1.0)], "alpha": [("alpha", 1.0)], "c": [("c", 1.0)]}
        # c_tube: -dc + tube_rate(q, dq, alpha, c) = 0 (eq. 25/36, smooth form)
        rtube = rows.index("c_tube")
        self.tube_block = self._block("c_tube", design.kernels.tube_rate, design.theta, mech, rtube, 1.0, "con")
        nlp.con_lin.add(rtube[:, 0], var.index("dc")[:, 0], -1.0)
        # c_int: c_{i+1} - c_i - h dc_{i+1} = 0 (A3)
        rint = rows.index("c_int")[:, 0]
        nlp.con_lin.add(rint, var.index("c")[1:, 0], 1.0)
        nlp.con_lin.add(rint, var.index("c")[:-1, 0], -1.0)
        nlp.con_lin.add(rint, var.index("dc")[1:, 0], -h)
        # c_0 = c_ctrl (A5)
        rc0 = rows.index("c_init")[0]
        nlp.con_lin.add(rc0, var.at("c", 0), 1.0)
        # c_aux: -(u_aux + u) + u_ida(q, dq; alpha, c, q*(r_i, dtil)) = 0
        raux = rows.index("c_aux")
        self.aux_block = self._block("c_aux", design.kernels.u_ida, design.theta, mech, raux, 1.0, "con")
        for j in range(m):
            nlp.con_lin.add(raux[:, j], var.index("u_aux")[:, j], -1.0)
            nlp.con_lin.add(raux[:, j], var.index("u")[:, j], -1.0)
        # c_alpha: dalpha_i - (alpha_{i+1} - alpha_i)/h = 0; last node repeats (A5)
        ral = rows.index("c_alpha")[:, 0]
        nlp.con_lin.add(ral, var.index("dalpha")[:-1, 0], 1.0)
        nlp.con_lin.add(ral, var.index("alpha")[1:, 0], -1.0 / h)
        nlp.con_lin.add(ral, var.index("alpha")[:-1, 0], 1.0 / h)
        rall = rows.index("c_alpha_last")[0, 0]
        nlp.con_lin.add(rall, var.at("dalpha", N - 1), 1.0)
        nlp.con_lin.add(rall, var.at("dalpha", N - 2), -1.0)
        # alpha c <= k_v - margin (A4)
        rac = rows.index("alpha_c")
        self.alpha_c_block = self._block("alpha_c", _alpha_c_kernel(self.model), np.zeros(0),
                                         {"alpha": [("alpha", 1.0)], "c": [("c", 1.0)]}, rac, 1.0, "con")
        kv = float(np.min(np.linalg.eigvalsh(design.k_v_matrix())))
        nlp.lo[rac.ravel()] = -INF
        nlp.hi[rac.ravel()] = kv - prob.kv_margin
        # bounds on alpha and c
        rab = rows.index("alpha_bound")[:, 0]
        nlp.con_lin.add(rab, var.index("alpha")[:, 0], 1.0)
        if prob.fixed_alpha is None:
            nlp.lo[rab], nlp.hi[rab] = prob.alpha_min, INF
        else:
            nlp.lo[rab], nlp.hi[rab] = prob.fixed_alpha, prob.fixed_alpha
        rcb = rows.index("c_bound")[:, 0]
        nlp.con_lin.add(rcb, var.index("c")[:, 0], 1.0)
        nlp.lo[rcb], nlp.hi[rcb] = 0.0, (INF if prob.c_max is None else prob.c_max)
        if prob.u_max is not None:
            # |pi| = |k_m u + k_a u_aux| <= u_max: the input the plant receives (C3)
            rua = rows.index("u_applied")
            for j in range(m):
                nlp.con_lin.add(rua[:, j], var.index("u")[:, j], float(prob.k_m))
                nlp.con_lin.add(rua[:, j], var.index("u_aux")[:, j], float(prob.k_a))
            nlp.lo[rua.ravel()], nlp.hi[rua.ravel()] = -prob.u_max, prob.u_max

    def _build_sampled(self) -> None:
        """P3 with the sampled tube (F3): the policy's ancillary part and the tube's tightening (data)."""
        assert self.design is not None
        prob = self.problem
        assert isinstance(prob, TubeMPCProblem)
        nlp, var, design, m = self.nlp, self.var, self.design, self.model.m
        # c_aux: -(u_aux + u) + u_ida(q, dq; alpha = 0, r_i, dtil) = 0 (the law without its tube action)
        raux = nlp.rows.index("c_aux")
        self.aux_block = self._block("c_aux", design.kernels.u_ida, design.theta, {"q": [("q", 1.0)], "dq": [("dq", 1.0)]},
                                     raux, 1.0, "con")
        for j in range(m):
            nlp.con_lin.add(raux[:, j], var.index("u_aux")[:, j], -1.0)
            nlp.con_lin.add(raux[:, j], var.index("u")[:, j], -1.0)
        if prob.u_max is not None:
            rua = nlp.rows.index("u_applied")
            sides = 2 if self.dynamic else 1
            for sd in range(sides):
                for j in range(m):
                    nlp.con_lin.add(rua[:, sd * m + j], var.index("u")[:, j], float(prob.k_m))
                    nlp.con_lin.add(rua[:, sd * m + j], var.index("u_aux")[:, j], float(prob.k_a))
            nlp.lo[rua.ravel()], nlp.hi[rua.ravel()] = -prob.u_max, prob.u_max
            if self.dynamic:   # pi + beta^u <= u_max (upper rows), pi - beta^u >= -u_max (lower rows)
                nlp.lo[rua[:, :m].ravel()] = -INF
                nlp.hi[rua[:, m:].ravel()] = INF
        assert self.sampled is not None
        if self.dynamic:
            self._build_gains()
        if prob.y_limits is not None:
            lo, hi = (float(v) for v in prob.y_limits)
            self._lim_hi = np.ascontiguousarray(hi - self.sampled.beta)
            self._lim_lo = np.ascontiguousarray(lo + self.sampled.beta)

    def _build_gains(self) -> None:
        """The dynamic tube's gains (D1): directions, bounds ``0 <= kappa_i <= kappa_max`` and their cost."""
        prob = self.problem
        assert isinstance(prob, TubeMPCProblem) and self.design is not None and prob.tube_gain is not None
        nlp, var, N, h = self.nlp, self.var, self.N, self.h
        bounds = prob.tube_bounds if prob.tube_bounds is not None else TubeBounds(force=(0.0,) * self.model.n)
        sc = prob.scaling
        u_ref = float(prob.u_max) if prob.u_max is not None else sc.of("u")
        x_scale = np.concatenate([np.full(self.model.n, sc.of("q")), np.full(self.model.n, sc.of("dq"))])
        r0 = self.reference.values[0]
        self.gains = gain_directions(self.design, h, prob.tube_gain, k_a=float(prob.k_a), r=r0, bounds=bounds,
                                     u_ref=u_ref, x_scale=x_scale, N=min(N, 40) if N >= 2 else 2)
        self.tube_window = tube_window(self.design, h, N, bounds, K0=self.gains.K0, K1=self.gains.K1,
                                       plants=prob.tube_plants, k_a=float(prob.k_a), r=r0,
                                       kappa_max=self.gains.kappa_max)
        self._check_tube_fits(prob)
        kap = var.index("kappa")[:, 0]
        rk = nlp.rows.index("kappa_bound")[:, 0]
        nlp.con_lin.add(rk, kap, 1.0)
        nlp.lo[rk], nlp.hi[rk] = 0.0, self.gains.kappa_max
        nlp.row_step[rk] = float(prob.tube_gain.max_step)   # the gains' trust region per iteration
        if "kappa_tie" in nlp.rows:   # kappa_i = kappa_{i-1} inside a gain block
            rt_ = nlp.rows.index("kappa_tie")[:, 0]
            blk = self._kappa_blocks
            tied = np.flatnonzero(np.concatenate([[False], blk[1:] == blk[:-1]]))
            nlp.con_lin.add(rt_, kap[tied], 1.0)
            nlp.con_lin.add(rt_, kap[tied - 1], -1.0)
            nlp.lo[rt_], nlp.hi[rt_] = 0.0, 0.0
        rr = nlp.res_rows.index("kappa")[:, 0]
        nlp.res_lin.add(rr, kap, 1.0)
        nlp.res_weight[rr] = np.sqrt(h * self.gain_weight)
        nlp.var_prox[kap] = float(prob.tube_gain.step_weight)

    def _check_tube_fits(self, prob: TubeMPCProblem) -> None:
        """Refuse bounds that no admissible input can meet (D2): with ``u_max``, when the ancillary action's reserve
        exceeds the input range at some node for every constant gain; with ``y_limits``, when the one-step tube
        alone is wider than the limits. Records :attr:`tube_fits_nodes`, the nodes over which the narrowest tube
        (the best constant gain) fits inside the limits."""
        from ..ancillary.dynamic_tube import evaluate_tightening

        assert self.tube_window is not None and self.gains is not None
        N = self.N
        cands = [evaluate_tightening(self.tube_window, np.full(N, k * self.gains.kappa_max))[:2] for k in (0.0, 0.5, 1.0)]
        # the gain's price (TubeGain.weight); "tube": tracking_Q |beta_1|^2 (beta_1 depends on no gain, D1)
        w = prob.tube_gain.weight if prob.tube_gain is not None else 0.0
        beta1 = cands[0][0][1] if N >= 2 else np.zeros(self.model.ny)
        self.gain_weight = float(prob.tracking_Q) * float(np.sum(beta1 ** 2)) if w == "tube" else float(w)
        if prob.u_max is not None:
            need = [float(np.max(bu[1:])) for _, bu in cands]
            if min(need) >= float(prob.u_max):
                best = cands[int(np.argmin(need))][1]
                i = int(np.argmax(np.max(best, axis=1) >= float(prob.u_max)))
                raise SettingsError(
                    f"the tube's declared bounds (forces {tuple(round(v, 6) for v in (prob.tube_bounds.force if prob.tube_bounds else ()))}, "
                    "measurement and prediction errors, the plant set) need more than the whole input range for the "
                    f"ancillary action alone: {min(need):.4g} at the best gain against u_max = {float(prob.u_max):g} "
                    f"(from node {i} of {N}). No admissible input can keep this tube: declare smaller bounds, a larger "
                    "u_max, or a shorter window.")
        self.tube_fits_nodes = N
        if prob.y_limits is not None:
            half = 0.5 * (float(prob.y_limits[1]) - float(prob.y_limits[0]))
            by = np.min(np.stack([c[0] for c in cands]), axis=0)     # (N, ny), the narrowest of the candidates
            wide = np.flatnonzero(np.max(by, axis=1) >= half)
            if wide.size and wide[0] <= 1:
                raise SettingsError(
                    f"the tube's one-step bound ({float(np.max(by[1])):.4g}) is wider than half the output limits' "
                    f"span ({half:.4g}): no plan can keep the next sample inside them for every disturbance inside the "
                    "declared bounds. Declare smaller bounds or wider limits.")
            self.tube_fits_nodes = int(wide[0]) if wide.size else N

    def _tube_loop_is_linear(self, prob: TubeMPCProblem) -> bool:
        """Whether the loop the tube linearizes is the same at every state and target (a linear model and law)."""
        from ..ancillary.conditions import linearize_closed_loop

        assert self.design is not None
        d, n = self.design, self.model.n
        r0 = np.asarray(self.reference.values[0], dtype=np.float64)
        base = linearize_closed_loop(d, None, r=r0, k_a=float(prob.k_a))
        rng = np.random.default_rng(7)
        sc = prob.scaling
        xs = np.concatenate([d.q_star(r0), np.zeros(n)])
        for _ in range(2):
            dx = rng.uniform(-1, 1, 2 * n) * np.concatenate([np.full(n, sc.of("q")), np.full(n, sc.of("dq"))])
            dt = rng.uniform(-1, 1, n) * 0.1
            other = linearize_closed_loop(d, None, x=xs + dx, r=r0 + 0.1 * sc.of("q"), dtil=dt, k_a=float(prob.k_a))
            for a, b in zip(base[1:], other[1:]):
                if not np.allclose(a, b, rtol=1e-9, atol=1e-12):
                    return False
        return True

    def _build_tightening(self) -> None:
        """The tightening block (D2): ``+- beta_i(kappa, zeta)`` into the output and input limit rows."""
        prob = self.problem
        assert isinstance(prob, TubeMPCProblem) and self.tube_window is not None
        nlp, var, N, ny, m = self.nlp, self.var, self.N, self.model.ny, self.model.m
        outputs, inputs = prob.y_limits is not None, prob.u_max is not None
        if not (outputs or inputs):
            return
        if self._n_zeta != self.tube_window.nz:
            raise SettingsError("internal: the tube's damper columns differ between the window and the layout.")
        relin = None
        if not self._tube_loop_is_linear(prob):
            # a nonlinear model: the window follows the plan's own states (D2), not only the first target
            from ..ancillary.dynamic_tube import WindowAlongPlan

            assert self.gains is not None and self.design is not None and prob.tube_gain is not None
            sc = prob.scaling
            x_scale = np.concatenate([np.full(self.model.n, sc.of("q")), np.full(self.model.n, sc.of("dq"))])
            bounds = prob.tube_bounds if prob.tube_bounds is not None else TubeBounds(force=(0.0,) * self.model.n)
            relin = WindowAlongPlan(self.design, self.h, N, bounds, self.gains, plants=prob.tube_plants,
                                    k_a=float(prob.k_a), data=lambda: (self._yref, self._dtil), x_scale=x_scale,
                                    kind=prob.tube_gain.kind, window=self.tube_window)
            self.window_along_plan = relin
        kern = TighteningKernel(self.tube_window, outputs=outputs, inputs=inputs, blocks=self._kappa_blocks,
                                relinearize=relin)
        self.tight_kernel = kern
        rows = np.full((1, kern.n_out), -1, dtype=np.int64)
        rcoef = np.zeros((1, kern.n_out))
        rl = nlp.rows.index("y_lim") if outputs else None
        ru = nlp.rows.index("u_applied") if inputs else None
        for i in range(1, N):
            for sd, sign in ((0, 1.0), (1, -1.0)):
                if rl is not None:
                    for j in range(ny):
                        o = kern.out_y[i, j, sd]
                        rows[0, o], rcoef[0, o] = rl[i, sd * ny + j], sign
                if ru is not None:
                    for j in range(m):
                        o = kern.out_u[i, j, sd]
                        rows[0, o], rcoef[0, o] = ru[i, sd * m + j], sign
        kstart = var.index("kappa")[:, 0][kern.block_starts]
        src: dict[str, list[tuple[IntArray, float]]] = {"kappa": [(kstart.reshape(1, kern.nb), 1.0)]}
        if self._n_zeta:
            src["zeta"] = [(var.index("zeta")[:-1].reshape(1, -1), 1.0)]
        if relin is not None:   # the plan's states: the linearization point of the window (data, no derivative)
            src["x"] = [(np.hstack([var.index("q"), var.index("dq")]).reshape(1, -1), 1.0)]
        blk = KernelBlock("dynamic_tightening", kern, np.zeros(0), kern.point, np.zeros(1, dtype=np.int64), src,  # type: ignore[arg-type]
                          rows, rcoef)
        nlp.con_blocks.append(blk)
        self.tight_dynamic_block = blk

    def _build_zeta(self, rl: IntArray | None) -> None:
        """The plan's own motion through a damping mismatch (F3.4): ``+- sum_{l<i} G[i-1-l] zeta_l`` in the limit rows.

        ``zeta_l >= |dq_k|`` at both ends of interval ``l`` (``zeta_bound``); a small cost keeps
        ``zeta`` at that bound where no limit is active. The rows of node ``i`` couple to every
        earlier interval (a lower-triangular block).
        """
        assert self.sampled is not None
        nlp, var, n, ny, N = self.nlp, self.var, self.model.n, self.model.ny, self.N
        G, cols = self.sampled.G, self.sampled.mismatch_cols
        L = self._zeta_L
        z = var.index("zeta")

        def add(i: int, idx: IntArray, g: FloatArray) -> None:   # +g x in row i's upper, -g x in its lower rows
            assert rl is not None
            for j in range(ny):
                nz = np.flatnonzero(g[j] > 0.0)
                if nz.size:
                    nlp.con_lin.add(np.full(nz.size, rl[i, j]), idx[nz], g[j, nz])
                    nlp.con_lin.add(np.full(nz.size, rl[i, ny + j]), idx[nz], -g[j, nz])

        for i in range(1, N):
            if self.dynamic:
                break                                   # the tightening block carries every lag (D2)
            for l_ in range(max(0, i - L), i):         # lags d = i-1-l < L: exact
                add(i, z[l_], G[i - 1 - l_])
        if "sigma" in self.var:
            # lags d >= L: G[d] <= gamma lam^d; sigma_i = sum_{l <= i-1-L} lam^(i-1-l) zeta_l, i.e.
            # sigma_{i+1} = lam sigma_i + lam^L zeta_{i-L} (sigma_i = 0 for i <= L)
            tail = G[L:]                                # (N-L, ny, nc)
            lam = float(np.clip(self.sampled.tube.a, 0.5, 0.999))
            lam_d = lam ** np.arange(L, N)
            self._zeta_gamma = np.max(tail / lam_d[:, None, None], axis=0)   # (ny, nc): G[d] <= gamma lam^d, d >= L
            self._zeta_lambda = lam
            sg = var.index("sigma")
            for i in range(L + 1, N):
                add(i, sg[i], self._zeta_gamma)
            rs = nlp.rows.index("sigma_rec")            # (N-1, nc)
            for c in range(cols.size):
                nlp.con_lin.add(rs[:, c], sg[1:, c], 1.0)
                nlp.con_lin.add(rs[:, c], sg[:-1, c], -lam)
                i_ok = np.arange(L, N - 1)              # interval i carries zeta_{i-L}
                nlp.con_lin.add(rs[i_ok, c], z[i_ok - L, c], -lam ** L)
            r0 = nlp.rows.index("sigma_init")[0]
            nlp.con_lin.add(r0, sg[0], 1.0)
            nlp.lo[rs.ravel()], nlp.hi[rs.ravel()] = 0.0, 0.0
            nlp.lo[r0], nlp.hi[r0] = 0.0, 0.0
        rz = nlp.rows.index("zeta_bound")            # (N-1, 4 nc)
        nc = self._n_zeta
        dq = var.index("dq")
        if self.dynamic:
            # zeta_l >= |V^T x| at both ends of interval l, V the mismatch basis (D2)
            xi = np.hstack([var.index("q"), dq])    # (N, 2n)
            V = self._mis_basis
            for c in range(nc):
                nzr = np.flatnonzero(np.abs(V[:, c]) > 0.0)
                for blk, (node_off, sign) in enumerate(((0, -1.0), (0, 1.0), (1, -1.0), (1, 1.0))):
                    r_ = rz[:, blk * nc + c]
                    nlp.con_lin.add(r_, z[:-1, c], 1.0)
                    for a in nzr:
                        nlp.con_lin.add(r_, xi[node_off:N - 1 + node_off, a], sign * float(V[a, c]))
                    nlp.lo[r_], nlp.hi[r_] = 0.0, INF
            self._build_zeta_inner()
            cols = np.zeros(0, dtype=np.int64)
        for c, k in enumerate(cols):
            kq = int(k) - n
            for blk, (node_off, sign) in enumerate(((0, -1.0), (0, 1.0), (1, -1.0), (1, 1.0))):
                r_ = rz[:, blk * nc + c]
                nlp.con_lin.add(r_, z[:-1, c], 1.0)
                nlp.con_lin.add(r_, dq[node_off:N - 1 + node_off, kq], sign)
                nlp.lo[r_], nlp.hi[r_] = 0.0, INF
        rr = nlp.res_rows.index("zeta")
        nlp.res_lin.add(rr.ravel(), z.ravel(), 1.0)
        nlp.res_weight[rr.ravel()] = np.sqrt(self.h) * 1e-3   # a regularization, not a design weight

    def _build_zeta_inner(self) -> None:
        """``zeta_l >= |V^T x(t)|`` at interior points ``t`` of interval ``l`` too (D2): the velocity between two nodes
        can exceed both ends' (a plan that swings within a period), and the damper's force acts all along.

        ``x(t) - x*_l = Phi(t) (x_l - x*_l) + Gamma(t) (pi_l - u*_l)`` for the model linearized at the target
        (the input ``pi = k_m u + k_a u_aux`` held), ``x*_l`` the law's target at node ``l`` and ``u*_l`` its
        holding input; the rows' bounds carry ``V^T (Phi(t) x*_l + Gamma(t) u*_l)``, zero for a linear model
        without constant forces (:meth:`set_window` rewrites them otherwise).
        """
        from ..ancillary.conditions import linearize_closed_loop
        from ..ancillary.sampled_tube import _zoh

        prob = self.problem
        assert isinstance(prob, TubeMPCProblem) and self.design is not None
        nlp, var, N, n, m = self.nlp, self.var, self.N, self.model.n, self.model.m
        r0 = self.reference.values[0]
        _, A, B, _ = linearize_closed_loop(self.design, None, r=r0, k_a=float(prob.k_a))
        V = self._mis_basis
        nc = self._n_zeta
        ts = self.h * np.arange(1, ZETA_INNER + 1) / (ZETA_INNER + 1)
        self._zeta_maps = [(V.T @ Ph, V.T @ Ga) for Ph, Ga in (_zoh(A, B, float(t)) for t in ts)]   # (nc, 2n), (nc, m)
        xi = np.hstack([var.index("q"), var.index("dq")])[:-1]       # (N-1, 2n): the interval's first node
        rows = nlp.rows.index("zeta_inner")                          # (N-1, 2 P nc)
        z = var.index("zeta")[:-1]
        for p, (VP, VG) in enumerate(self._zeta_maps):
            for sd, sign in enumerate((1.0, -1.0)):
                for c in range(nc):
                    r_ = rows[:, (2 * p + sd) * nc + c]
                    nlp.con_lin.add(r_, z[:, c], 1.0)
                    for a in np.flatnonzero(VP[c] != 0.0):
                        nlp.con_lin.add(r_, xi[:, a], -sign * float(VP[c, a]))
                    for j in np.flatnonzero(VG[c] != 0.0):
                        nlp.con_lin.add(r_, var.index("u")[:-1, j], -sign * float(prob.k_m) * float(VG[c, j]))
                        nlp.con_lin.add(r_, var.index("u_aux")[:-1, j], -sign * float(prob.k_a) * float(VG[c, j]))
                    nlp.lo[r_], nlp.hi[r_] = 0.0, INF
        # the constant part V^T (Phi x* + Gamma u*): zero for a linear model without constant forces
        self._zeta_affine = not self._zeta_offsets_vanish()

    def _zeta_offsets_vanish(self) -> bool:
        assert self.design is not None
        d = self.design
        for r in (self.reference.values[0], self.reference.values[-1]):
            xs = np.concatenate([d.q_star(r), np.zeros(self.model.n)])
            us = d.u_ida(xs, r=r)
            for VP, VG in self._zeta_maps:
                if np.max(np.abs(VP @ xs + VG @ us)) > 1e-12 * (1.0 + np.max(np.abs(xs)) + np.max(np.abs(us))):
                    return False
        return True

    def _set_zeta_offsets(self) -> None:
        """The bounds of the interior rows for this window's targets (a model with constant forces, D2)."""
        assert self.design is not None
        d, nlp, nc = self.design, self.nlp, self._n_zeta
        rows = nlp.rows.index("zeta_inner")
        for l in range(self.N - 1):
            r = self._yref[l]
            xs = np.concatenate([d.q_star(r, self._dtil), np.zeros(self.model.n)])
            us = d.u_ida(xs, r=r, dtil=self._dtil)
            for p, (VP, VG) in enumerate(self._zeta_maps):
                g = VP @ xs + VG @ us
                for sd, sign in enumerate((1.0, -1.0)):
                    nlp.lo[rows[l, (2 * p + sd) * nc:(2 * p + sd + 1) * nc]] = -sign * g

    def _build_limits(self) -> None:
        """Output limits (C1, C2, C5): tightened by the tube in P3, plain in P2; hard or elastic.

        Rows come in pairs per output: ``upper_j = y_j (+ m_j(c)) - s_j <= y_hi`` and
        ``lower_j = y_j (- m_j(c)) + s_j >= y_lo``, the slack ``s >= 0`` only when elastic.
        """
        nlp, var, model = self.nlp, self.var, self.model
        prob = self.problem
        rows, ny = nlp.rows, model.ny
        if self.kind == "P2" and prob.u_max is not None:  # type: ignore[union-attr]
            ru = rows.index("u_applied")
            for j in range(model.m):
                nlp.con_lin.add(ru[:, j], var.index("u")[:, j], 1.0)
            nlp.lo[ru.ravel()], nlp.hi[ru.ravel()] = -prob.u_max, prob.u_max  # type: ignore[union-attr]
        # the applied input pi (the MPC's u in P2, k_m u + k_a u_aux in P3), free unless a recovery window
        # bounds it (set_input_window)
        rw = rows.index("u_window")
        for j in range(model.m):
            if self.kind == "P2":
                nlp.con_lin.add(rw[:, j], var.index("u")[:, j], 1.0)
            else:
                nlp.con_lin.add(rw[:, j], var.index("u")[:, j], float(prob.k_m))  # type: ignore[union-attr]
                nlp.con_lin.add(rw[:, j], var.index("u_aux")[:, j], float(prob.k_a))  # type: ignore[union-attr]
        nlp.lo[rw.ravel()], nlp.hi[rw.ravel()] = -INF, INF
        self._input_window: tuple[float, ...] | None = None
        if prob.y_limits is None:  # type: ignore[union-attr]
            if self.dynamic:   # input rows alone (u_max): the damper columns and the tightening block
                if self._n_zeta:
                    self._build_zeta(None)
                self._build_tightening()
            return
        if self.tube_mode == "continuous":
            assert self.design is not None
            kappa = self.design.output_error_gain()
            rl = rows.index("y_tight")
            self.tight_block = self._block("y_tight", _tightening_kernel(self.design), np.concatenate(
                [self.design.theta, kappa, [prob.tightening_eta]]), {"c": [("c", 1.0)]},  # type: ignore[union-attr]
                rl, 1.0, "con")
        else:
            rl = rows.index("y_lim")
            self._block("y_lim_hi", model.kernels.output, model.theta, {"q": [("q", 1.0)]}, rl[:, :ny], 1.0, "con")
            self._block("y_lim_lo", model.kernels.output, model.theta, {"q": [("q", 1.0)]}, rl[:, ny:], 1.0, "con")
            if self.tube_mode == "sampled" and self._n_zeta:
                self._build_zeta(rl)
            if self.dynamic:
                self._build_tightening()
        # the rows' bounds depend on the window (node 0 measured, a free tail): set_window writes them
        if prob.limit_weight is not None:  # type: ignore[union-attr]
            s = var.index("s_y")
            nlp.con_lin.add(rl[:, :ny].ravel(), s.ravel(), -1.0)
            nlp.con_lin.add(rl[:, ny:].ravel(), s.ravel(), 1.0)
            rs = rows.index("s_bound")
            nlp.con_lin.add(rs.ravel(), s.ravel(), 1.0)
            nlp.lo[rs.ravel()], nlp.hi[rs.ravel()] = 0.0, INF
            rr = nlp.res_rows.index("limit_slack")
            nlp.res_lin.add(rr.ravel(), s.ravel(), 1.0)
            nlp.res_weight[rr.ravel()] = np.sqrt(self.h * float(prob.limit_weight))  # type: ignore[union-attr]
            l1 = getattr(prob, "limit_l1", None)
            if l1 is not None:   # the exact penalty c^T s (C2)
                nlp.lin_cost[s.ravel()] = self.h * float(l1)

    def _build_cost(self) -> None:
        nlp, var, model, h = self.nlp, self.var, self.model, self.h
        prob = self.problem
        R = _diag(prob.R, "R")  # type: ignore[arg-type]
        rr = nlp.res_rows
        if "track" in rr:
            self.track_block = self._block("track", model.kernels.output, model.theta, {"q": [("q", 1.0)]},
                                           rr.index("track"), 1.0, "res")
            Qd = (_diag(prob.Q, "Q") if self.kind != "P3"  # type: ignore[arg-type,union-attr]
                  else np.full(model.ny, float(prob.tracking_Q)))  # type: ignore[union-attr]
            self._track_w = np.sqrt(h * Qd)
            nlp.res_weight[rr.index("track")] = self._track_w[None, :]
        if "effort" in rr:
            re = rr.index("effort")
            for j in range(model.m):
                nlp.res_lin.add(re[:, j], var.index("u")[:, j], 1.0)
            nlp.res_weight[re] = np.sqrt(h * R)[None, :]
            uref = getattr(prob, "input_reference", None)
            if uref is not None:   # the effort is measured from a reference input per grid sample (D7)
                self._effort_rows = np.ascontiguousarray(re)
                self._uref_neg = -np.asarray(uref, dtype=np.float64)
                self._uref_idx = np.zeros(re.shape[0], dtype=np.intp)
                self._uref_buf = np.zeros((re.shape[0], re.shape[1]))
        if "rate" in rr:
            rrate = rr.index("rate")
            for j in range(model.m):
                nlp.res_lin.add(rrate[:, j], var.index("u")[1:, j], 1.0)
                nlp.res_lin.add(rrate[:, j], var.index("u")[:-1, j], -1.0)
            nlp.res_weight[rrate] = np.sqrt(h * R)[None, :]
        if "alpha" in rr:
            ral = rr.index("alpha")[:, 0]
            nlp.res_lin.add(ral, var.index("alpha")[:, 0], 1.0)
            nlp.res_weight[ral] = np.sqrt(h * prob.gamma_obj)  # type: ignore[union-attr]
        if "terminal_soft" in rr:
            self.soft_block = self._block("terminal_soft", model.kernels.output, model.theta, {"q": [("q", 1.0)]},
                                          rr.index("terminal_soft"), 1.0, "res")
            nlp.res_weight[rr.index("terminal_soft")] = 0.0

    def _build_scaling(self) -> None:
        sc = self.problem.scaling
        for kind, size in self.var.kinds:
            self.nlp.var_scale[self.var.index(kind)] = sc.of(kind)
        if sc.rows == "none":
            for k in self.nlp.row_kind_scale:
                self.nlp.row_kind_scale[k] = 1.0
        self.nlp.objective_scale = sc.objective

    # ============================================================ tick data
    def set_window(self, k0: int) -> None:
        """Place node 0 at global grid index ``k0`` (reference, time, terminal node, tail weights)."""
        k0 = int(k0)
        if k0 < 0:
            raise SettingsError(f"window start must be >= 0, got {k0}.")
        ref = self.reference
        self.reference.window_into(k0, self._yref)
        np.multiply(self._node_numbers, self.h, out=self._times)
        self._times += ref.t0 + k0 * self.h
        nlp = self.nlp
        for blk in (*nlp.con_blocks, *nlp.res_blocks):
            blk.set_times(self._times)
        if self.kind == "P3":
            self.aux_block.set_slot("r", self._yref)
            if self.tight_block is not None:
                self.tight_block.set_slot("r", self._yref)
        # terminal node
        if self.mode == "shrinking":
            iT = min(self.N - 1, ref.K - 1 - k0)
            if iT < 1:
                raise SettingsError(f"the window starting at {k0} leaves fewer than 2 nodes before the end "
                                    f"of the reference ({ref.K} samples).")
        else:
            iT = self.N - 1
        self.k0 = k0
        self.terminal_node = iT
        prob = self.problem
        soft = self.kind != "P1" and (prob.terminal == "soft" or iT + 1 < prob.min_hard_nodes)  # type: ignore[union-attr]
        self._terminal_soft = bool(soft)
        rt = nlp.rows.index("terminal")
        yT = self._yref[iT]
        rr = nlp.res_rows
        if getattr(self, "_zeta_affine", False):   # the dynamic tube's interior velocity rows follow the targets
            self._set_zeta_offsets()
        if self._uref_neg is not None:
            # node i's input is held over grid interval k0 + i; past the reference's last sample, its last row
            idx = self._uref_idx
            np.add(self._node_numbers, k0, out=idx)
            np.minimum(idx, self._uref_neg.shape[0] - 1, out=idx)
            np.take(self._uref_neg, idx, axis=0, out=self._uref_buf)
            nlp.res_offset[self._effort_rows] = self._uref_buf
        if self._window_pattern == (iT, soft):
            # the same terminal node and kind as the last window (every tick of a receding horizon): the
            # bound and weight patterns below are unchanged; only the values that follow y_d are rewritten
            if not soft:
                nlp.lo[rt[iT]], nlp.hi[rt[iT]] = yT, yT
            elif "terminal_soft" in rr:
                nlp.res_offset[rr.index("terminal_soft")[iT]] = -yT
            if "track" in rr:
                nlp.res_offset[rr.index("track")] = -self._yref
            return
        self._window_pattern = (iT, bool(soft))
        if self.tight_kernel is not None:
            self.tight_kernel.i_last = iT      # rows after the terminal node are free: not evaluated
        nlp.lo[rt.ravel()], nlp.hi[rt.ravel()] = -INF, INF
        if not soft:
            nlp.lo[rt[iT]], nlp.hi[rt[iT]] = yT, yT
        if "terminal_soft" in rr:
            rs = rr.index("terminal_soft")
            nlp.res_weight[rs.ravel()] = 0.0
            nlp.res_offset[rs.ravel()] = 0.0
            if soft:
                nlp.res_weight[rs[iT]] = np.sqrt(prob.terminal_weight)  # type: ignore[union-attr]
                nlp.res_offset[rs[iT]] = -yT
        lim = "y_tight" if "y_tight" in nlp.rows else ("y_lim" if "y_lim" in nlp.rows else None)
        if lim is not None:
            # output limits at nodes 1..iT: node 0 is measured, the tail after iT is free
            rl = nlp.rows.index(lim)
            ny = self.model.ny
            lo, hi = prob.y_limits  # type: ignore[union-attr, misc]
            nlp.lo[rl[:, :ny].ravel()], nlp.hi[rl[:, :ny].ravel()] = -INF, hi
            nlp.lo[rl[:, ny:].ravel()], nlp.hi[rl[:, ny:].ravel()] = lo, INF
            if self.tube_mode == "sampled" and not self.dynamic:
                # the plan's output within the limits less the tube's worst case beta_i (F3); the dynamic
                # tube's beta(kappa) is in the rows themselves (the tightening block, D2)
                nlp.hi[rl[:, :ny]] = self._lim_hi
                nlp.lo[rl[:, ny:]] = self._lim_lo
            nlp.lo[rl[0]], nlp.hi[rl[0]] = -INF, INF
            nlp.lo[rl[iT + 1:].ravel()], nlp.hi[rl[iT + 1:].ravel()] = -INF, INF
        if "track" in rr:
            rtr = rr.index("track")
            nlp.res_offset[rtr] = -self._yref
            nlp.res_weight[rtr] = self._track_w[None, :]
            if iT < self.N - 1:
                nlp.res_weight[rtr[iT + 1:]] = 0.0  # cost-free tail after the terminal node

    def input_window_rows(self) -> IntArray:
        """The rows of the recovery window's input bound (``u_window``; empty for P1): constant linear rows,
        switched off in the QP while free (:class:`~rti_tube.control.qp_iteration.QPIteration`)."""
        if "u_window" not in self.nlp.rows:
            return np.zeros(0, dtype=np.int64)
        return np.ascontiguousarray(self.nlp.rows.index("u_window").ravel(), dtype=np.int64)

    @property
    def input_window(self) -> tuple[float, ...] | None:
        """The recovery window's bound per input (:meth:`set_input_window`), ``None`` while free."""
        return getattr(self, "_input_window", None)

    def set_input_window(self, bound: ArrayLike | None) -> bool:
        """Bound the applied input of every node of the plan, ``|pi_j| <= bound_j`` (``None``: free again).

        The recovery window after a re-acquisition of the sensor (docs/robustness.md R4) holds the
        input the plant receives within the recovery bound. With the bound in the QP the plan is the
        input the plant gets; a clip after the solve alone leaves the real-time iteration planning
        inputs that are never applied, and it winds up (docs/robustness.md, "After the fault, with
        the tube-MPC"). The QP that holds the rows switches them on or off to match before it is next
        written (:class:`~rti_tube.control.qp_iteration.QPIteration`). Returns whether the bounds changed.
        """
        if self.kind == "P1":
            raise SettingsError("P1 has no applied-input rows (it is solved offline).")
        m = self.model.m
        if bound is None:
            key = None
        else:
            b = np.broadcast_to(np.asarray(bound, dtype=np.float64), (m,))
            if np.any(np.isnan(b)) or np.any(b <= 0.0):
                raise SettingsError(f"the input window's bound must be > 0 per input, got {b}.")
            key = tuple(float(min(v, INF)) for v in b)
        if key == self._input_window:
            return False
        self._input_window = key
        rw = self.nlp.rows.index("u_window")
        if key is None:
            self.nlp.lo[rw.ravel()], self.nlp.hi[rw.ravel()] = -INF, INF
        else:
            kb = np.asarray(key)
            self.nlp.lo[rw] = -kb[None, :]
            self.nlp.hi[rw] = kb[None, :]
        return True

    def set_state(self, x: ArrayLike) -> None:
        """Measured state ``x = (q, dq)`` at node 0 (bounds of ``x_init``)."""
        rx = self.nlp.rows.index("x_init")[0]
        xv = np.asarray(x, dtype=np.float64)
        self.nlp.lo[rx] = xv
        self.nlp.hi[rx] = xv

    def release_state(self) -> None:
        """Leave the initial state free (P1 with ``ic="free"``)."""
        rx = self.nlp.rows.index("x_init")[0]
        self.nlp.lo[rx] = -INF
        self.nlp.hi[rx] = INF

    def set_estimate(self, dtil: ArrayLike) -> None:
        """Disturbance estimate used by the ancillary law (and by the prediction if enabled)."""
        d = np.asarray(dtil, dtype=np.float64)
        self._dtil[:] = d
        lay = self.model.layout
        if self.kind == "P3":
            self.aux_block.zdata[:, lay.dtil] = d
            if self.tight_block is not None:
                self.tight_block.zdata[:, lay.dtil] = d
            if self.tube_mode == "continuous":
                self.tube_block.zdata[:, lay.dtil] = d
            if self.problem.predict_disturbance:  # type: ignore[union-attr]
                for blk in self.dynamics_blocks:
                    blk.zdata[:, lay.dtil] = d

    def carry_pseudo_acceleration(self, g: FloatArray) -> None:
        """Fix ``a_0 - ddq_0`` to its value in the linearization point (``g``: constraint values there)."""
        ra = self.nlp.rows.index("a_init")[0]
        self.nlp.lo[ra] = g[ra]
        self.nlp.hi[ra] = g[ra]

    def reset_pseudo_acceleration(self) -> None:
        """``a_0 = ddq_0`` (A2)."""
        ra = self.nlp.rows.index("a_init")[0]
        self.nlp.lo[ra] = 0.0
        self.nlp.hi[ra] = 0.0

    @property
    def has_tube_state(self) -> bool:
        """Whether the decision vector holds a tube width ``c`` (the continuous tube of P3; F3 has none)."""
        return self.tube_mode == "continuous"

    def set_tube_width(self, c0: float) -> None:
        """Tube width at node 0 (the controller's state, A5) [J]."""
        if not self.has_tube_state:
            raise SettingsError("only P3 with the continuous tube has a tube width variable (tube='sampled': "
                                "the width is data, Transcription.sampled).")
        rc0 = self.nlp.rows.index("c_init")[0, 0]
        self.nlp.lo[rc0] = c0
        self.nlp.hi[rc0] = c0

    @property
    def terminal_is_soft(self) -> bool:
        return self._terminal_soft

    # ============================================================ guesses
    def guess(self, x0: ArrayLike, U: ArrayLike | None = None, *, alpha: float | None = None,
              c0: float | None = None, dtil: ArrayLike | None = None) -> FloatArray:
        """A dynamically consistent initial guess: the transcription's model marched from ``x0``.

        The march is the transcription's own discretization (input hold, sub-steps:
        :meth:`GeneralizedAlphaStepper.march_grid`), so every dynamics row holds exactly.

        Parameters
        ----------
        x0 : array_like, shape (2n,)
        U : array_like, shape (N, m), optional
            Node inputs (default zero), e.g. the feed-forward over the window.
        alpha, c0 : float, optional
            P3: tube rate (default ``alpha_min`` or the fixed value) and initial width (default
            ``H_d(x0)``); ``c`` is then integrated by backward Euler along the guess.
        dtil : array_like, optional
            Disturbance estimate for the law (P3).
        """
        model, var, N, h = self.model, self.var, self.N, self.h
        n, m = model.n, model.m
        Uv = np.zeros((N, m)) if U is None else np.asarray(U, dtype=np.float64).reshape(N, m)
        stepper = GeneralizedAlphaStepper(model, self.problem.rho_inf)
        grid = stepper.march_grid(x0, Uv, h, float(self._times[0]), hold=self.hold, substeps=self.substeps)
        Q, DQ = grid.q, grid.dq
        x = np.zeros(var.size)
        for kind, arr in (("q", Q), ("dq", DQ), ("ddq", grid.ddq), ("a", grid.a), ("u", Uv)):
            x[var.index(kind)] = arr
        if "ddq_left" in var:
            x[var.index("ddq_left")] = grid.ddq_left
        if self.substeps > 1:
            for kind, arr in (("q", grid.sub_q), ("dq", grid.sub_dq), ("ddq", grid.sub_ddq), ("a", grid.sub_a)):
                x[var.index(f"{kind}_sub")] = arr.reshape(N, -1)
        if self.tube_mode == "sampled":
            assert self.design is not None
            prob = self.problem
            d = self.design
            dt = np.zeros(n) if dtil is None else as_vector(dtil, "dtil", n)
            km, ka = float(prob.k_m), float(prob.k_a)  # type: ignore[union-attr]
            for i in range(N):
                ui = d.u_ida(np.concatenate([Q[i], DQ[i]]), r=self._yref[i], dtil=dt, smooth=True)
                # the march used U as the plant input: k_m u + k_a u_aux = U with u + u_aux = u_ida
                u_mpc = (Uv[i] - ka * ui) / (km - ka) if km != ka else Uv[i]
                x[var.at("u", i)] = u_mpc
                x[var.at("u_aux", i)] = ui - u_mpc
            if self.dynamic and self.gains is not None:
                # the gains start mid-range: the tightening is convex in each gain and steepest at zero, where
                # its linearization would promise more than a gain buys (D2)
                assert isinstance(prob, TubeMPCProblem) and prob.tube_gain is not None
                x[var.index("kappa")[:, 0]] = prob.tube_gain.initial * self.gains.kappa_max
            if "zeta" in var and self.sampled is not None:
                if self.dynamic:
                    v = np.abs(np.hstack([Q, DQ]) @ self._mis_basis)
                else:
                    v = np.abs(DQ[:, self.sampled.mismatch_cols - n])
                x[var.index("zeta")[:-1]] = np.maximum(v[:-1], v[1:])
                x[var.index("zeta")[-1]] = v[-1]
        elif self.kind == "P3":
            assert self.design is not None
            prob = self.problem
            d = self.design
            a = (prob.fixed_alpha or prob.alpha_min) if alpha is None else float(alpha)  # type: ignore[union-attr]
            dt = np.zeros(n) if dtil is None else as_vector(dtil, "dtil", n)
            c = d.H_d(np.concatenate([Q[0], DQ[0]]), r=self._yref[0], dtil=dt) if c0 is None else float(c0)
            c = max(c, 0.0)
            cs = np.zeros(N)
            dcs = np.zeros(N)
            cs[0] = c
            for i in range(N):
                xi = np.concatenate([Q[i], DQ[i]])
                terms = d.kernels.tube_terms.value(d.point(xi, r=self._yref[i], dtil=dt), d.theta)
                if i > 0:
                    cs[i] = (cs[i - 1] + h * terms[1]) / (1.0 + h * a * terms[2])
                    dcs[i] = (cs[i] - cs[i - 1]) / h
            dcs[0] = d.tube_rate(np.concatenate([Q[0], DQ[0]]), alpha=a, c=cs[0], smooth=True)
            x[var.index("alpha")[:, 0]] = a
            x[var.index("c")[:, 0]] = cs
            x[var.index("dc")[:, 0]] = dcs
            policy = prob.prediction == "policy"  # type: ignore[union-attr]
            km, ka = float(prob.k_m), float(prob.k_a)  # type: ignore[union-attr]
            for i in range(N):
                xi = np.concatenate([Q[i], DQ[i]])
                ui = d.u_ida(xi, alpha=a, c=cs[i], r=self._yref[i], dtil=dt, smooth=True)
                if policy and km != ka:
                    # the march used U as the plant input: choose u, u_aux with k_m u + k_a u_aux = U
                    # and u + u_aux = u_ida (both constraints hold exactly)
                    u_mpc = (Uv[i] - ka * ui) / (km - ka)
                    x[var.at("u", i)] = u_mpc
                    x[var.at("u_aux", i)] = ui - u_mpc
                else:
                    # (with policy prediction and k_m = k_a the plant input is k_a u_ida whatever u is;
                    # this guess violates c_mot there and the first iteration corrects it)
                    x[var.at("u_aux", i)] = ui - Uv[i]
        return x

    def project_tube(self, x: FloatArray) -> None:
        """Make the tube variables of ``x`` consistent with its nominal part, in place (P3 only).

        ``c`` is re-integrated from ``c_0`` by backward Euler along ``(q, dq, alpha)`` (``c_int`` and
        ``c_tube`` exactly), ``dc`` follows, ``u_aux = u_ida - u`` (``c_aux``) and ``dalpha`` by
        forward differences (``c_alpha``). The tube block never feeds back on the nominal block
        of the literal P3 (the checked mathematics (docs/paper-errata.md) A7), so this is an exact feasibility restoration used by the
        SQP line search (a second-order correction). Allocates; offline use.
        """
        if self.kind != "P3":
            return
        assert self.design is not None
        d, var, N, h = self.design, self.var, self.N, self.h
        if self.tube_mode == "sampled":
            return   # no tube states (F3); u_aux drives the prediction, it is not a tube variable
        lay = self.model.layout
        q, dq = x[var.index("q")], x[var.index("dq")]
        alpha = x[var.index("alpha")[:, 0]]
        c = x[var.index("c")[:, 0]].copy()
        rc0 = self.nlp.rows.index("c_init")[0, 0]
        if self.nlp.lo[rc0] > -INF:
            c[0] = self.nlp.lo[rc0]
        dtil = self.aux_block.zdata[0, lay.dtil]
        dc = np.zeros(N)
        for i in range(N):
            z = d.point(np.concatenate([q[i], dq[i]]), alpha=alpha[i], r=self._yref[i], dtil=dtil)
            # c_i solves c_i = c_{i-1} + h (drive(c_i) - alpha c_i w2) with the smooth drive (exact for c)
            terms = d.kernels.tube_terms.value(z, d.theta)
            if i > 0:
                c[i] = (c[i - 1] + h * terms[1]) / (1.0 + h * alpha[i] * terms[2])
            z[lay.c] = c[i]
            dc[i] = d.kernels.tube_rate.value(z, d.theta)[0]
            x[var.at("u_aux", i)] = d.kernels.u_ida.value(z, d.theta) - x[var.at("u", i)]
        x[var.index("c")[:, 0]] = c
        x[var.index("dc")[:, 0]] = dc
        x[var.index("dalpha")[:-1, 0]] = np.diff(alpha) / h
        x[var.at("dalpha", N - 1)] = x[var.at("dalpha", N - 2)]

    # ============================================================ the sampled tube (F3)
    def target_state(self, i: int, dtil: ArrayLike | None = None) -> FloatArray:
        """``x*_i = (q*(y_d(t_i), dtil), 0)``: the ancillary law's target at node ``i`` (P3; allocates)."""
        assert self.design is not None
        return np.concatenate([self.design.q_star(self._yref[i], dtil), np.zeros(self.model.n)])

    def measured_width(self, x: ArrayLike, r: ArrayLike | None = None, dtil: ArrayLike | None = None) -> float:
        """``r_0 = max(sqrt(W(x - x*)), sqrt(max(H_d(x), 0)))``: the measured width of the tube about the target (F3).

        ``x* = (q*(r, dtil), 0)`` with ``r`` the reference now (default: node 0's of the window).
        """
        if self.sampled is None or self.design is None:
            raise SettingsError("measured_width needs P3 with tube='sampled'.")
        xv = np.asarray(x, dtype=np.float64)
        rv = self._yref[0] if r is None else np.asarray(r, dtype=np.float64)
        xs = np.concatenate([self.design.q_star(rv, dtil), np.zeros(self.model.n)])
        w = self.sampled.tube.width(xv, xs)
        return max(w, float(np.sqrt(max(self.design.H_d(xv, r=rv, dtil=dtil), 0.0))))

    def planned_widths(self, x: FloatArray, dtil: ArrayLike | None = None) -> FloatArray:
        """Widths of the planned tube about each node's target, shape (N,) (F3; allocates).

        ``r_i = sqrt(W(x_plan,i - x*_i)) + width_i``: the true state at node ``i`` lies within
        ``width_i`` of the plan (the tube about the plan, :attr:`sampled`), so within ``r_i`` of
        the target (triangle inequality): ``W(x_true(t_i) - x*_i) <= r_i^2``.
        """
        if self.sampled is None:
            raise SettingsError("planned_widths needs P3 with tube='sampled'.")
        X = np.hstack([self.node_values(x, "q"), self.node_values(x, "dq")])
        r = np.array([self.sampled.tube.width(X[i], self.target_state(i, dtil)) for i in range(self.N)])
        return r + self.sampled.promise(self.node_values(x, "dq"))[1]

    def tube_promise(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """What the plan ``x`` promises about the true state (F3): ``(beta (N, ny), width (N,))``.

        ``|y(x_true(t_i)) - y(q_i)| <= beta[i]`` and ``sqrt(W(x_true(t_i) - x_i)) <= width[i]``, with
        the plan's own motion through a damping mismatch included (:meth:`SampledTightening.promise`).
        """
        if self.sampled is None:
            raise SettingsError("tube_promise needs P3 with tube='sampled'.")
        return self.sampled.promise(self.node_values(x, "dq"))

    def promise_at(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The tightening that the plan ``x`` promises, ``(beta_y (N, ny), beta_u (N, m))`` (P3, sampled tube).

        ``|y(x_true(t_i)) - y(q_i)| <= beta_y[i]`` for every disturbance inside the declared bounds
        (exact for the linearized loop): the dynamic tube's at the plan's gains and damper bounds (D2),
        the static tube's with the plan's motion through a damper mismatch (F3.4). ``beta_u``: the input
        the ancillary action may need at node ``i`` (zero for the static tube, which keeps no reserve).
        Allocates.
        """
        if self.sampled is None:
            raise SettingsError("promise_at needs P3 with tube='sampled'.")
        if self.dynamic and self.tube_window is not None:
            from ..ancillary.dynamic_tube import evaluate_tightening

            kap = np.asarray(x)[self.var.index("kappa")[:, 0]]
            zet = np.asarray(x)[self.var.index("zeta")[:-1]] if self._n_zeta else None
            by, bu = evaluate_tightening(self.tube_window, kap, zet, i_last=self.terminal_node)[:2]
            return by, bu
        beta, _ = self.sampled.promise(self.node_values(x, "dq"))
        return beta, np.zeros((self.N, self.model.m))

    # ============================================================ reading
    def node_values(self, x: FloatArray, kind: str) -> FloatArray:
        """Values of ``kind`` at every node, shape (N, size)."""
        return np.asarray(x)[self.var.index(kind)]

    @property
    def times(self) -> FloatArray:
        """Times of the window's nodes [s]."""
        return self._times.copy()

    @property
    def reference_window(self) -> FloatArray:
        """``y_d`` at the window's nodes."""
        return self._yref.copy()


def transcribe(problem: FeedforwardProblem | BaselineMPCProblem | TubeMPCProblem) -> Transcription:
    """Transcribe a problem description into a :class:`Transcription` (builds every index map once)."""
    return Transcription(problem)
