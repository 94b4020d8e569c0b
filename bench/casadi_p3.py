"""CasADi + IPOPT peer of the P3 NLP, and per-tick "solve to convergence" controllers (issue 5, peer).

The peer must solve *our* NLP, not a look-alike. It is therefore built generically from a
:class:`~rti_tube.transcription.transcribe.Transcription`:

* the decision vector, the constant sparse parts (generalized-alpha rows, identities, ``-dc``,
  ``c_int``, ``c_alpha``, bounds rows, ...) and the gather/scatter maps of every kernel block are
  read from :class:`~rti_tube.transcription.nlp.SparseNLP` and become sparse CasADi matrices;
* every kernel (dynamics residual, output, smooth tube rate, smooth ``u_ida`` with its
  ``Piecewise`` switch, ``alpha c``) is rebuilt from the SymPy expressions kept on the model
  and the design (``M_sym, g_sym, A_sym, h_sym``; ``u_es_sym, u_adpt_sym, u_di_sym, u0_sym,
  s_sym, H_d_sym`` and :mod:`rti_tube.ancillary.tube`'s smooth norm and switch) and converted to
  CasADi ``SX`` by :func:`sympy_to_casadi` (``Piecewise -> if_else``, ``Min/Max -> fmin/fmax``,
  ``asin``, ``sqrt``, ...);
* everything our transcription changes per tick (node-point data ``zdata`` of every block: the
  reference, the estimate, the time; the residual weights and offsets; the bounds ``lo, hi``) is
  a CasADi parameter or a bound, read from the transcription at each solve, so the peer is
  always set exactly like our controller.

:meth:`CasadiP3.check` compares constraint values, cost and constraint Jacobian with
``nlp.constraints``/``nlp.cost`` at given points. IPOPT runs with the exact Hessian of the
Lagrangian (CasADi's default), MUMPS, the tolerances of :data:`IPOPT_TOL`, on the NLP in our QP's
variable/row/objective scaling (the same problem, the same preconditioning as our solvers), and
per tick with the warm start of :data:`IPOPT_WARM`.

The controllers :class:`IpoptTickController` and :class:`SQPTickController` have the interface
the :class:`~rti_tube.control.supervisor.Supervisor` uses from an ``RTIController``
(``reset/prepare/feedback/step/first/status/tr/h/tick_index``) and solve the NLP of each tick
to convergence, warm-started from the previous solution shifted by one node.
:func:`closed_loop` runs any of them (or our ``RTIController``) on the scenario's plant under
Algorithm 1; :func:`replay_inputs` and :func:`start` turn a recorded run into the per-tick inputs
of a replay. :func:`nlp_equality` and :func:`optimum_equality` are the checks that the peer solves
our NLP (``python bench/casadi_p3.py`` prints them).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sps
import sympy as sp

import rti_tube as rt
DisturbanceObserver = rt.DisturbanceObserver
observer_gain = rt.observer_gain
smooth_norm = rt.ancillary.tube.smooth_norm
smooth_switch = rt.ancillary.tube.smooth_switch
RTIController = rt.RTIController
RTISettings = rt.RTISettings
RTIStatus = rt.RTIStatus
SQPSettings = rt.SQPSettings
SQPStatus = rt.SQPStatus
solve_sqp = rt.solve_sqp
QPIteration = rt.control.qp_iteration.QPIteration
Supervisor = rt.Supervisor
SupervisorSettings = rt.SupervisorSettings
QPAssembler = rt.qp.assembly.QPAssembler
Setup = rt.studies.Setup
Plant = rt.Plant
INF = rt.transcription.nlp.INF
KernelBlock = rt.transcription.nlp.KernelBlock
Horizon = rt.Horizon
TubeMPCProblem = rt.TubeMPCProblem
Transcription = rt.transcription.transcribe.Transcription
transcribe = rt.transcription.transcribe.transcribe

__all__ = ["IPOPT_TOL", "sympy_to_casadi", "kernel_expressions", "CasadiP3", "IpoptTickController",
           "SQPTickController", "make_problem", "ClosedLoop", "closed_loop", "replay_inputs", "start", "rti_controller",
           "check_points", "nlp_equality", "optimum_equality"]

#: IPOPT termination: all of these hold at a returned solution ("acceptable" early termination is
#: disabled). ``tol`` is IPOPT's scaled overall error; the ``*_tol`` are absolute on the problem IPOPT
#: sees, i.e. our NLP in our QP's scaling (:class:`CasadiP3`, ``scaled=True``). ``compl_inf_tol`` is
#: tight because the P3 cost's pull on ``alpha`` towards ``alpha_min`` is tiny: at 1e-8 IPOPT stops
#: with ``alpha`` 6 % above its bound on the two-mass problem (1e-10: 2e-4 %, 2-3 more iterations).
IPOPT_TOL: dict[str, float] = {
    "tol": 1e-8,
    "dual_inf_tol": 1e-8,
    "constr_viol_tol": 1e-8,
    "compl_inf_tol": 1e-10,
}

#: Warm-start settings (primal and dual from the shifted previous solution). Measured on the
#: closed-loop replays (N = 40): the adaptive barrier update with ``mu_init = 1e-6`` needs a median
#: 3-5 iterations per tick, the monotone one 10-18, ``mu_init = 1e-2`` about 30, a cold start
#: (``mu_init = 0.1``, no warm start) 31-44; bound pushes of 1e-6 instead of 1e-9 cost 2-3 more.
IPOPT_WARM: dict[str, Any] = {
    "warm_start_init_point": "yes",
    "mu_strategy": "adaptive",
    "mu_init": 1e-6,
    "warm_start_bound_push": 1e-9,
    "warm_start_bound_frac": 1e-9,
    "warm_start_slack_bound_push": 1e-9,
    "warm_start_slack_bound_frac": 1e-9,
    "warm_start_mult_bound_push": 1e-9,
}


# ============================================================ SymPy -> CasADi
_UNARY: dict[type, Callable[[Any], Any]] = {
    sp.sin: ca.sin, sp.cos: ca.cos, sp.tan: ca.tan, sp.asin: ca.asin, sp.acos: ca.acos, sp.atan: ca.atan,
    sp.sinh: ca.sinh, sp.cosh: ca.cosh, sp.tanh: ca.tanh, sp.exp: ca.exp, sp.log: ca.log, sp.Abs: ca.fabs,
    sp.sign: ca.sign,
}


def sympy_to_casadi(exprs: Sequence[sp.Expr], env: dict[sp.Symbol, Any]) -> list[Any]:
    """Convert SymPy expressions to CasADi (SX/MX or floats), sharing common subexpressions.

    ``env`` maps every free symbol to a CasADi expression or a number. Supported: numbers, ``pi``,
    ``E``, ``Add, Mul, Pow`` (``sqrt`` for ``1/2``), the functions of ``_UNARY``, ``atan2``,
    ``Min, Max``, ``Heaviside`` (1 at 0, as :mod:`rti_tube.codegen` prints it) and ``Piecewise``
    with relational/``And``/``Or``/``Not`` conditions (nested ``if_else``, first true branch wins).
    """
    memo: dict[sp.Basic, Any] = {}

    def cv(e: sp.Basic) -> Any:
        if e in memo:
            return memo[e]
        out: Any
        if isinstance(e, sp.Symbol):
            if e not in env:
                raise KeyError(f"symbol {e} has no CasADi value")
            out = env[e]
        elif e is sp.true or isinstance(e, sp.logic.boolalg.BooleanTrue):
            out = 1.0
        elif e is sp.false or isinstance(e, sp.logic.boolalg.BooleanFalse):
            out = 0.0
        elif e.is_Number or e in (sp.pi, sp.E):
            out = float(e)
        elif isinstance(e, sp.Add):
            args = [cv(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = out + a
        elif isinstance(e, sp.Mul):
            args = [cv(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = out * a
        elif isinstance(e, sp.Pow):
            b, x = e.args
            if x == sp.Rational(1, 2):
                out = ca.sqrt(cv(b))
            elif x == sp.Rational(-1, 2):
                out = 1.0 / ca.sqrt(cv(b))
            elif x == -1:
                out = 1.0 / cv(b)
            elif x.is_Integer and int(x) > 0:
                out = ca.constpow(cv(b), float(int(x)))
            elif x.is_Integer:
                out = 1.0 / ca.constpow(cv(b), float(-int(x)))
            else:
                out = cv(b) ** cv(x)
        elif type(e) in _UNARY:
            out = _UNARY[type(e)](cv(e.args[0]))
        elif isinstance(e, sp.atan2):
            out = ca.atan2(cv(e.args[0]), cv(e.args[1]))
        elif isinstance(e, (sp.Min, sp.Max)):
            f = ca.fmin if isinstance(e, sp.Min) else ca.fmax
            args = [cv(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = f(out, a)
        elif isinstance(e, sp.Heaviside):
            out = ca.if_else(cv(e.args[0]) >= 0, 1.0, 0.0)
        elif isinstance(e, sp.Piecewise):
            out = None
            for val, cond in reversed(e.args):
                v = cv(val)
                if cond is sp.true:
                    out = v
                else:
                    if out is None:
                        out = np.nan  # no branch true (SymPy: undefined)
                    out = ca.if_else(cv(cond), v, out)
        elif isinstance(e, sp.core.relational.Relational):
            a, b = cv(e.lhs), cv(e.rhs)
            op = e.rel_op
            out = {">=": lambda: a >= b, "<=": lambda: a <= b, ">": lambda: a > b, "<": lambda: a < b,
                   "==": lambda: a == b, "!=": lambda: a != b}[op]()
        elif isinstance(e, sp.And):
            args = [cv(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = ca.logic_and(out, a)
        elif isinstance(e, sp.Or):
            args = [cv(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = ca.logic_or(out, a)
        elif isinstance(e, sp.Not):
            out = ca.logic_not(cv(e.args[0]))
        else:
            raise NotImplementedError(f"sympy_to_casadi: no rule for {type(e).__name__} ({e})")
        memo[e] = out
        return out

    return [cv(sp.sympify(e)) for e in exprs]


# ============================================================ kernel expressions
@dataclass
class KernelExpr:
    """SymPy expressions of one kernel in the node-point symbols, with its parameter symbols."""

    exprs: list[sp.Expr]
    params: tuple[sp.Symbol, ...]


def kernel_expressions(tr: Transcription) -> dict[str, KernelExpr]:
    """The SymPy expressions behind every kernel block of a P2/P3 transcription, by block name.

    Rebuilt from the model and the design exactly as :class:`SymbolicModel` and
    :class:`IdaPbcDesign` declare their kernels (``res``, ``output``, ``tube_rate`` smooth,
    ``u_ida`` smooth, ``alpha c``). :meth:`CasadiP3.check` verifies them numerically against
    the compiled kernels through ``nlp.constraints``/``nlp.cost``.
    """
    model = tr.model
    S = model.symbols  # type: ignore[attr-defined]
    dqv, ddqv, uv, dtil = sp.Matrix(S.dq), sp.Matrix(S.ddq), sp.Matrix(S.u), sp.Matrix(S.dtil)
    M, A = model.M_sym, model.A_sym  # type: ignore[attr-defined]
    res = M * ddqv + model.g_sym - A * uv + dtil  # type: ignore[attr-defined]
    mp = tuple(model.param_symbols)  # type: ignore[attr-defined]
    out = {
        "c_mot": KernelExpr(list(res), mp),
        "c_mot_left": KernelExpr(list(res), mp),   # the held input's left-limit rows (T1): the same residual
        "terminal": KernelExpr(list(model.h_sym), mp),  # type: ignore[attr-defined]
        "track": KernelExpr(list(model.h_sym), mp),  # type: ignore[attr-defined]
        "terminal_soft": KernelExpr(list(model.h_sym), mp),  # type: ignore[attr-defined]
        "alpha_c": KernelExpr([S.alpha * S.c], ()),
    }
    d = tr.design
    if d is not None:
        ps = d.parameters.symbols
        tau, eta, bound = ps["tube_tau"], ps["tube_eta"], ps["tube_bound"]
        s = d.s_sym
        Hd = d.H_d_sym
        sig = smooth_switch(Hd, S.c, tau)
        u_ida = d.u_es_sym + d.u_adpt_sym + d.u_di_sym + sig * d.u0_sym
        w2 = (s.T * s)[0, 0]
        if d.tube.kind == "matched":
            drive = bound * smooth_norm(s, eta)
        else:
            p = M * dqv
            drive = bound**2 * (p.T * p)[0, 0]
        rate = drive - S.alpha * S.c * w2
        dp = tuple(d.param_symbols)
        out["c_tube"] = KernelExpr([rate], dp)
        out["c_aux"] = KernelExpr(list(u_ida), dp)
    return out


# ============================================================ the NLP in CasADi
def _dm(mat: sps.spmatrix) -> ca.DM:
    """scipy sparse -> CasADi DM (duplicates summed)."""
    c = sps.csc_matrix(mat)
    c.sum_duplicates()
    c.sort_indices()
    sp_ = ca.Sparsity(c.shape[0], c.shape[1], c.indptr.astype(np.int64).tolist(), c.indices.astype(np.int64).tolist())
    return ca.DM(sp_, c.data.tolist())


def _inf(v: np.ndarray) -> np.ndarray:
    out = v.copy()
    out[out <= -INF] = -np.inf
    out[out >= INF] = np.inf
    return out


class CasadiP3:
    """Our transcribed NLP ``min sum (w (rho(x) + off))^2  s.t.  lo <= g(x) <= hi`` in CasADi, solved by IPOPT.

    Parameters
    ----------
    tr : Transcription
        P2 or P3 (the peer reads its layout once and its data at every solve).
    ipopt : dict, optional
        Extra IPOPT options (override :data:`IPOPT_TOL`).
    warm : bool
        Use the warm-start options :data:`IPOPT_WARM` (primal and dual initial point given).
    jit : bool
        Let CasADi generate and compile C code for the NLP functions (default: its SX virtual machine).
    scaled : bool
        Give IPOPT the problem in our QP's scaling (variables ``x = D xs`` with ``D = nlp.var_scale``,
        rows ``E g``, objective ``s f``; ``E, s`` from :meth:`calibrate`): the same NLP, the same
        preconditioning as our solvers. Unscaled, the P3 objective's gradient in ``alpha`` is so
        small (inertia wheel: ``2 gamma h alpha_min ~ 2e-6``) that IPOPT stops with ``alpha`` off
        its bound ``alpha_min`` by up to ~80 % at ``tol = 1e-8``.
    """

    def __init__(self, tr: Transcription, *, ipopt: dict[str, Any] | None = None, warm: bool = True,
                 jit: bool = False, scaled: bool = True) -> None:
        self.tr = tr
        nlp = tr.nlp
        nv = nlp.n_var
        x = ca.SX.sym("x", nv)
        exprs = kernel_expressions(tr)
        z_syms = tr.model.symbols.flat()  # type: ignore[attr-defined]
        nz = len(z_syms)
        zsx = ca.SX.sym("z", nz)
        funcs: dict[str, ca.Function] = {}
        for name, ke in exprs.items():
            blk = self._find_block(name)
            if blk is None:
                continue
            env: dict[sp.Symbol, Any] = {s: zsx[i] for i, s in enumerate(z_syms)}
            env.update({s: float(v) for s, v in zip(ke.params, blk.theta)})
            outs = sympy_to_casadi(ke.exprs, env)
            if len(outs) != blk.kernel.n_out:
                raise ValueError(f"kernel {name}: {len(outs)} expressions for {blk.kernel.n_out} outputs")
            funcs[name] = ca.Function(f"k_{name}", [zsx], [ca.vertcat(*[ca.SX(o) for o in outs])])
        self.kernel_functions = funcs
        p_parts: list[ca.SX] = []
        self._blocks: list[KernelBlock] = []

        def add_blocks(blocks: list[KernelBlock], nrows: int) -> ca.SX:
            acc = ca.SX.zeros(nrows, 1)
            for b in blocks:
                if b.name not in funcs:
                    raise ValueError(f"no expression for kernel block {b.name!r}")
                K, nzb = b.zdata.shape
                assert nzb == nz
                P = ca.SX.sym(f"zdata_{b.name}", nz * K)
                p_parts.append(P)
                self._blocks.append(b)
                kk, ee, tt = np.nonzero(b.zidx >= 0)
                G = sps.coo_matrix((b.zcoef[kk, ee, tt], (kk * nz + ee, b.zidx[kk, ee, tt])), shape=(K * nz, nv))
                Zflat = P + ca.mtimes(_dm(G), x)
                Z = ca.reshape(Zflat, nz, K)
                OUT = funcs[b.name].map(K)(Z)  # (r, K)
                r = b.kernel.n_out
                kk2, jj = np.nonzero(b.rows >= 0)
                Sc = sps.coo_matrix((b.rcoef[kk2, jj], (b.rows[kk2, jj], kk2 * r + jj)), shape=(nrows, K * r))
                acc = acc + ca.mtimes(_dm(Sc), ca.reshape(OUT, r * K, 1))
            return acc

        rc, cc, vc = nlp.con_lin.arrays()
        A_con = _dm(sps.coo_matrix((vc, (rc, cc)), shape=(nlp.n_con, nv)))
        g = ca.mtimes(A_con, x) + add_blocks(nlp.con_blocks, nlp.n_con)
        rr, cr, vr = nlp.res_lin.arrays()
        A_res = _dm(sps.coo_matrix((vr, (rr, cr)), shape=(nlp.n_res, nv)))
        rho = ca.mtimes(A_res, x) + add_blocks(nlp.res_blocks, nlp.n_res)
        w = ca.SX.sym("res_weight", nlp.n_res)
        off = ca.SX.sym("res_offset", nlp.n_res)
        p_parts += [w, off]
        rw = w * (rho + off)
        f = ca.dot(rw, rw)
        p = ca.vertcat(*p_parts)
        self.n_p = p.shape[0]
        self._x, self._p = x, p
        self.g_fun = ca.Function("g", [x, p], [g])
        self.f_fun = ca.Function("f", [x, p], [f])
        # IPOPT solves the same NLP in our QP's scaling: x = D xs, rows E g, objective s f
        self.scaled = bool(scaled)
        self.D = nlp.var_scale.copy() if self.scaled else np.ones(nv)
        self.E = np.ones(nlp.n_con)
        self.obj_scale = 1.0
        xs = ca.SX.sym("xs", nv)
        E = ca.SX.sym("row_scale", nlp.n_con)
        so = ca.SX.sym("obj_scale")
        ps = ca.vertcat(p, E, so)
        xD = ca.DM(self.D) * xs
        gs = E * self.g_fun(xD, p)
        fs = so * self.f_fun(xD, p)
        opts: dict[str, Any] = {"ipopt": {"print_level": 0, "sb": "yes", "linear_solver": "mumps",
                                          "hessian_approximation": "exact", "acceptable_iter": 0,
                                          "max_iter": 500, **IPOPT_TOL},
                                "print_time": False, "error_on_fail": False}
        if warm:
            opts["ipopt"].update(IPOPT_WARM)
        if ipopt:
            opts["ipopt"].update(ipopt)
        if jit:
            opts.update({"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O1"], "verbose": False}})
        self.options = opts
        t0 = time.perf_counter()
        self.solver = ca.nlpsol("p3_ipopt", "ipopt", {"x": xs, "p": ps, "f": fs, "g": gs}, opts)
        self.build_time = time.perf_counter() - t0
        self.last_stats: dict[str, Any] = {}

    def calibrate(self, x: np.ndarray) -> None:
        """Take the row and objective scales of our QP (:meth:`QPAssembler.calibrate` at ``x``); no-op unscaled.

        The variable scale is the problem's :class:`~rti_tube.transcription.problems.Scaling`
        (``nlp.var_scale``); ``E`` and the objective factor are what our RTI/SQP calibrate at
        their first linearization. Multipliers of :meth:`solve` are those of the scaled problem.
        """
        if not self.scaled:
            return
        asm = QPAssembler(self.tr.nlp)
        asm.calibrate(np.asarray(x, dtype=np.float64))
        self.E[:] = asm.E
        self.obj_scale = float(asm.obj_scale)

    def _find_block(self, name: str) -> KernelBlock | None:
        for b in (*self.tr.nlp.con_blocks, *self.tr.nlp.res_blocks):
            if b.name == name:
                return b
        return None

    # ------------------------------------------------------------ data
    def parameters(self) -> np.ndarray:
        """The per-tick data of the transcription as the CasADi parameter vector."""
        nlp = self.tr.nlp
        return np.concatenate([b.zdata.ravel() for b in self._blocks] + [nlp.res_weight, nlp.res_offset])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        nlp = self.tr.nlp
        return _inf(nlp.lo), _inf(nlp.hi)

    # ------------------------------------------------------------ evaluation / check
    def constraints(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self.g_fun(x, self.parameters())).ravel()

    def cost(self, x: np.ndarray) -> float:
        return float(self.f_fun(x, self.parameters()))

    def check(self, points: Sequence[np.ndarray], *, jacobian: bool = True) -> dict[str, float]:
        """Largest differences from our NLP at ``points``: ``g``, cost and (optionally) the constraint Jacobian.

        Each is ``max |ours - casadi| / max(1, |ours|)`` over all entries and points; ours is
        ``nlp.constraints(x, jac=True)`` (compiled numba kernels, dense Jacobian) and ``nlp.cost``.
        """
        eg = ef = ej = 0.0
        p = self.parameters()
        jac = None
        if jacobian:
            jac = ca.Function("jg", [self._x, self._p], [ca.jacobian(self.g_fun(self._x, self._p), self._x)])
        for x in points:
            g_ours, J_ours = self.tr.nlp.constraints(x, jac=jacobian)
            g_ca = self.constraints(x)
            eg = max(eg, float(np.max(np.abs(g_ca - g_ours) / np.maximum(1.0, np.abs(g_ours)))))
            f_ours = self.tr.nlp.cost(x)
            ef = max(ef, abs(self.cost(x) - f_ours) / max(1.0, abs(f_ours)))
            if jac is not None and J_ours is not None:
                J_ca = np.asarray(ca.DM(jac(x, p)).full())
                ej = max(ej, float(np.max(np.abs(J_ca - J_ours) / np.maximum(1.0, np.abs(J_ours)))))
        return {"g_rel": eg, "cost_rel": ef, "jac_rel": ej, "points": float(len(points))}

    # ------------------------------------------------------------ solve
    def solve(self, x0: np.ndarray, lam_g0: np.ndarray | None = None,
              lam_x0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """IPOPT from ``x0`` (and the scaled problem's multipliers, if given); returns ``x, lam_g, lam_x, stats``.

        ``x`` is in the original variables; ``lam_g, lam_x`` belong to the scaled problem (feed
        them back as the next warm start).
        """
        lbg, ubg = self.bounds()
        args: dict[str, Any] = {"x0": np.asarray(x0) / self.D,
                                "p": np.concatenate([self.parameters(), self.E, [self.obj_scale]]),
                                "lbg": self.E * lbg, "ubg": self.E * ubg}
        if lam_g0 is not None:
            args["lam_g0"] = lam_g0
        if lam_x0 is not None:
            args["lam_x0"] = lam_x0
        sol = self.solver(**args)
        st = self.solver.stats()
        self.last_stats = st
        xs = np.asarray(sol["x"]).ravel()
        return (self.D * xs, np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel(),
                {"status": st.get("return_status"), "success": bool(st.get("success")),
                 "iter": int(st.get("iter_count", -1)), "f": float(sol["f"]) / self.obj_scale,
                 "t_wall": float(st.get("t_wall_total", np.nan))})


# ============================================================ per-tick controllers
class _TickController:
    """What the Supervisor uses from an RTIController, for a controller that solves each tick to convergence."""

    def __init__(self, problem: TubeMPCProblem) -> None:
        self.tr = transcribe(problem)
        tr = self.tr
        self._x = np.zeros(tr.nlp.n_var)
        self._shift_x = tr.var.shift_map()
        self._shift_y = tr.nlp.rows.shift_map()
        self._u_idx = tr.var.at("u", 0)
        self.status = RTIStatus.NOT_STARTED
        self._k = -1
        self._prepared_k = -1
        self._c0 = 0.0
        self._fresh = True
        self.failures = 0
        self.iterations: list[int] = []
        self.solve_times: list[float] = []

    @property
    def h(self) -> float:
        return self.tr.h

    def tick_index(self, t: float) -> int:
        return self.tr.reference.index_of(t)

    def can_run(self, t: float) -> bool:
        """As :meth:`RTIController.can_run`: a shrinking window needs at least 2 nodes left."""
        return self.tr.mode != "shrinking" or self.tick_index(t) <= self.tr.reference.K - 2

    def reset(self, x0: np.ndarray, t0: float, *, guess: np.ndarray | None = None, U: np.ndarray | None = None,
              c0: float | None = None, dtil: np.ndarray | None = None) -> None:
        """As :meth:`RTIController.reset`: window, estimate, tube width, state and the marched guess."""
        tr = self.tr
        x = np.asarray(x0, dtype=np.float64)
        k = self.tick_index(t0)
        tr.set_window(k)
        if dtil is not None:
            tr.set_estimate(np.asarray(dtil, dtype=np.float64))
        c = c0 if c0 is not None else tr.design.H_d(x, r=tr.reference_window[0], dtil=dtil)  # type: ignore[union-attr]
        self._c0 = max(float(c), 0.0)
        tr.set_tube_width(self._c0)
        tr.set_state(x)
        xg = guess if guess is not None else tr.guess(x, U, c0=self._c0, dtil=dtil)
        self._x[:] = xg
        self._k = k
        self._prepared_k = k
        self._fresh = True
        self.status = RTIStatus.OK

    def prepare(self, t: float, *, dtil: np.ndarray | None = None) -> None:
        k = self.tick_index(t)
        if k == self._k + 1:
            self._x[:] = self._x[self._shift_x]
            self._shift_duals()
        elif k != self._k:
            raise ValueError(f"prepare() for tick {k} after a plan for tick {self._k}")
        self.tr.set_window(k)
        if dtil is not None:
            self.tr.set_estimate(dtil)
        self._prepared_k = k

    def feedback(self, x: np.ndarray, t: float, *, c0: float | None = None) -> np.ndarray:
        k = self.tick_index(t)
        if k != self._prepared_k:
            raise ValueError(f"feedback() at tick {k}, prepared for {self._prepared_k}")
        tr = self.tr
        tr.set_state(np.asarray(x, dtype=np.float64))
        if c0 is not None:
            self._c0 = float(c0)
        tr.set_tube_width(self._c0)
        t0 = time.perf_counter()
        ok = self._solve()
        self.solve_times.append(time.perf_counter() - t0)
        self._fresh = False
        self._k = k
        self.status = RTIStatus.OK if ok else RTIStatus.INACCURATE
        if not ok:
            self.failures += 1
        return self._x[self._u_idx].copy()

    def step(self, x: np.ndarray, t: float, *, c0: float | None = None, dtil: np.ndarray | None = None) -> np.ndarray:
        if self._prepared_k != self.tick_index(t):
            self.prepare(t, dtil=dtil)
        return self.feedback(x, t, c0=c0)

    def first(self, kind: str) -> np.ndarray:
        return self._x[self.tr.var.at(kind, 0)].copy()

    @property
    def plan(self) -> np.ndarray:
        return self._x.copy()

    def _shift_duals(self) -> None:
        pass

    def _solve(self) -> bool:
        raise NotImplementedError


class IpoptTickController(_TickController):
    """CasADi + IPOPT to convergence per tick, primal and dual warm-started from the shifted previous solution.

    The first solve after :meth:`reset` (a cold start from the marched guess) uses a solver
    without the warm-start options; every later tick uses :data:`IPOPT_WARM`.
    """

    def __init__(self, problem: TubeMPCProblem, *, jit: bool = False, ipopt: dict[str, Any] | None = None) -> None:
        super().__init__(problem)
        self.warm = CasadiP3(self.tr, warm=True, jit=jit, ipopt=ipopt)
        self.cold = CasadiP3(self.tr, warm=False, jit=jit, ipopt=ipopt)
        self._lam_g = np.zeros(self.tr.nlp.n_con)
        self._lam_x = np.zeros(self.tr.nlp.n_var)
        self.stats: list[dict[str, Any]] = []
        self._calibrated = False

    def reset(self, x0: np.ndarray, t0: float, **kw: Any) -> None:
        """As :meth:`RTIController.reset`; the first call also fixes the scaling (as our engine's setup does)."""
        super().reset(x0, t0, **kw)
        if not self._calibrated:
            self.warm.calibrate(self._x)
            self.cold.E[:], self.cold.obj_scale = self.warm.E, self.warm.obj_scale
            self._calibrated = True

    def _shift_duals(self) -> None:
        self._lam_g[:] = self._lam_g[self._shift_y]
        self._lam_x[:] = self._lam_x[self._shift_x]

    def _solve(self) -> bool:
        if self._fresh:
            x, lg, lx, st = self.cold.solve(self._x)
        else:
            x, lg, lx, st = self.warm.solve(self._x, self._lam_g, self._lam_x)
        self.stats.append(st)
        self.iterations.append(st["iter"])
        if not np.all(np.isfinite(x)):
            return False
        self._x[:], self._lam_g[:], self._lam_x[:] = x, lg, lx
        return st["success"]


class SQPTickController(_TickController):
    """Our SQP (:func:`rti_tube.control.sqp.solve_sqp`) to convergence per tick from the shifted previous plan.

    One QP engine (OSQP set up once) is reused for every tick. ``solve_sqp`` takes a primal
    guess only, so its duals start at zero every tick.
    """

    def __init__(self, problem: TubeMPCProblem, settings: SQPSettings | None = None) -> None:
        super().__init__(problem)
        self.settings = settings or SQPSettings()
        self.engine = QPIteration(self.tr, osqp=self.settings.osqp, reg=self.settings.reg)
        self.results: list[Any] = []

    def _solve(self) -> bool:
        res = solve_sqp(self.tr, self._x, self.settings, engine=self.engine, raise_on_failure=False)
        self.iterations.append(res.iterations)
        self.results.append((res.status, res.cost, res.kkt))
        if not np.all(np.isfinite(res.x)):
            return False
        self._x[:] = res.x
        return res.status is SQPStatus.CONVERGED


# ============================================================ closed loop and replay
def make_problem(setup: Setup, N: int, mode: str = "receding") -> TubeMPCProblem:
    """The scenario's P3 (as :func:`rti_tube.studies.experiment.run_scenario` builds it) with an ``N``-node horizon."""
    sc = setup.scenario
    hz = Horizon(N=N, h=sc.h, mode=mode)  # type: ignore[arg-type]
    return TubeMPCProblem(design=setup.design, reference=setup.reference, horizon=hz, R=sc.R,
                          gamma_obj=sc.gamma_obj, alpha_min=sc.alpha_min, scaling=setup.scaling)


@dataclass
class ClosedLoop:
    """One closed-loop run: measured states, the data fed to the controller, per-tick compute times."""

    x: np.ndarray           # (K + 1, 2n) plant states at t_0..t_K
    t: np.ndarray           # (K,) tick times
    c: np.ndarray           # (K,) tube width passed to the controller
    dtil: np.ndarray        # (K, n) estimate passed to the controller
    u: np.ndarray           # (K, m) applied input
    u_mpc: np.ndarray       # (K, m) the controller's first input
    tick_s: np.ndarray      # (K,) wall time of the controller's call per tick (Supervisor overhead included)
    max_abs_error: float    # max_k |y_d(t_k) - y(x_k)| over k = 0..K
    finished: bool
    extra: dict[str, Any] = field(default_factory=dict)


def _tracking_error(setup: Setup, xs: np.ndarray) -> float:
    n = setup.model.n
    ok = np.all(np.isfinite(xs), axis=1)
    y = np.array([setup.model.output(x[:n]) for x in xs[ok]])
    yd = setup.reference.values[: xs.shape[0]][ok]
    return float(np.max(np.abs(yd - y))) if y.size else float("nan")


def closed_loop(setup: Setup, ctrl: Any, ticks: int, *, k_m: float, k_a: float) -> ClosedLoop:
    """Algorithm 1 with the MPC on at every tick, the given policy gains, on the scenario's plant.

    Mirrors :func:`rti_tube.studies.experiment.run_scenario` (``mpc_always=True``, zero-order hold, the
    scenario's observer) for any controller with the RTIController interface.
    """
    sc = setup.scenario
    if sc.inner_substeps != 1:
        raise NotImplementedError("closed_loop: zero-order hold only (inner_substeps == 1)")
    obs = None
    if sc.observer_gamma > 0:
        obs = DisturbanceObserver(setup.model, observer_gain(setup.model, sc.observer_gamma))
    # the Supervisor accepts an RTIController only (it validates its controller): it is built around one for the
    # same problem and then drives `ctrl` (the tick controllers share the transcription's layout and interface)
    proto = ctrl if isinstance(ctrl, RTIController) else RTIController(ctrl.tr.problem)
    sup = Supervisor(setup.feedforward, proto, SupervisorSettings(tolerance=sc.tolerance, k_m=k_m, k_a=k_a,
                                                                  mpc_always=True), observer=obs, capacity=ticks + 1)
    sup.ctrl = ctrl
    plant = Plant(setup.plant_model, delta=setup.delta)
    x = plant.reset(np.asarray(sc.x0, dtype=np.float64))
    sup.reset(x)
    n, m = setup.model.n, setup.model.m
    xs = np.full((ticks + 1, 2 * n), np.nan)
    xs[0] = x
    tick_s = np.full(ticks, np.nan)
    finished = True
    for k in range(ticks):
        t = k * sc.h
        t0 = time.perf_counter()
        u = sup.step(x, t)
        tick_s[k] = time.perf_counter() - t0
        try:
            x = plant.step(u, sc.h)
        except Exception:  # noqa: BLE001 - a diverging plant ends the run (recorded)
            finished = False
            break
        if not np.all(np.isfinite(x)) or np.max(np.abs(x)) > sc.blowup_bound or not setup.system.envelope.contains(x):
            finished = False
            xs[k + 1] = x
            break
        xs[k + 1] = x
    lg = sup.log.view()
    K = lg["t"].shape[0]
    return ClosedLoop(x=xs, t=lg["t"], c=lg["c"], dtil=lg["dtil"], u=lg["u_applied"], u_mpc=lg["u_mpc"][:K, :m],
                      tick_s=tick_s[:K], max_abs_error=_tracking_error(setup, xs), finished=finished)


def replay_inputs(run: ClosedLoop) -> list[tuple[Any, ...]]:
    """Per tick ``k``: ``(x_k, t_k, c_k, dtil_k)`` of a recorded run (what the Supervisor passed the controller)."""
    K = run.t.shape[0]
    return [(run.x[k].copy(), float(run.t[k]), float(run.c[k]), run.dtil[k].copy()) for k in range(K)
            if np.all(np.isfinite(run.x[k]))]


def start(ctrl: Any, setup: Setup, first: tuple[Any, ...]) -> None:
    """Tick 0 of a replay: reset from the feed-forward guess, as the Supervisor does, and solve."""
    x, t, c, d = first
    k = ctrl.tick_index(t)
    ctrl.reset(x, t, U=setup.feedforward.window(k, ctrl.tr.N), c0=c, dtil=d)
    ctrl.feedback(x, t, c0=c)


def rti_controller(problem: TubeMPCProblem) -> RTIController:
    """Our RTI controller as :func:`rti_tube.studies.experiment.run_scenario` builds it (default settings)."""
    return RTIController(problem, RTISettings())


# ============================================================ equality checks
def check_points(tr: Transcription, x_ref: np.ndarray, rng: np.random.Generator, n: int = 5) -> list[np.ndarray]:
    """Points to compare the two NLPs at: ``x_ref``, random perturbations of 1 %, 10 % and 100 % of
    the typical magnitudes, and points whose tube widths sit inside the smooth switch's ramp
    ``-tau < H_d - c < 0`` at every node (the ``Piecewise`` polynomial branch of ``u_ida``)."""
    var, D = tr.var, tr.nlp.var_scale
    pts = [x_ref.copy()]
    for s in (0.01, 0.1, 1.0):
        pts += [x_ref + s * D * rng.normal(size=x_ref.size) for _ in range(n)]
    d = tr.design
    if d is not None:
        lay = tr.model.layout
        dtil = tr.aux_block.zdata[0, lay.dtil]
        tau = d.param("tube_tau")
        yref = tr.reference_window
        for _ in range(n):
            x = x_ref + 0.1 * D * rng.normal(size=x_ref.size)
            for i in range(tr.N):
                st = np.concatenate([x[var.at("q", i)], x[var.at("dq", i)]])
                x[var.at("c", i)] = d.H_d(st, r=yref[i], dtil=dtil) + tau * rng.uniform(0.05, 0.95)
            pts.append(x)
    return pts


def nlp_equality(setup: Setup, N: int, *, seed: int = 0, k0: int = 3) -> dict[str, float]:
    """Constraint values, cost and Jacobian of :class:`CasadiP3` against ours at :func:`check_points`.

    The transcription is set at window ``k0`` with a non-zero estimate, the scenario's initial
    state and a tube width of ``H_d(x0)`` (all per-tick data paths exercised).
    """
    tr = transcribe(make_problem(setup, N))
    rng = np.random.default_rng(seed)
    x0 = np.asarray(setup.scenario.x0, dtype=np.float64)
    dtil = 0.01 * rng.normal(size=tr.model.n)
    tr.set_window(k0)
    tr.set_estimate(dtil)
    tr.set_state(x0)
    c0 = max(tr.design.H_d(x0, r=tr.reference_window[0], dtil=dtil), 0.0)  # type: ignore[union-attr]
    tr.set_tube_width(c0)
    xg = tr.guess(x0, setup.feedforward.window(k0, N), c0=c0, dtil=dtil)
    return CasadiP3(tr, warm=False).check(check_points(tr, xg, rng))


def optimum_equality(setup: Setup, N: int = 10) -> dict[str, Any]:
    """IPOPT's optimum vs :func:`solve_sqp`'s on the first window (cold start from the marched guess)."""
    tr = transcribe(make_problem(setup, N))
    sc = setup.scenario
    x0 = np.asarray(sc.x0, dtype=np.float64)
    dtil = np.zeros(tr.model.n)
    tr.set_window(0)
    tr.set_estimate(dtil)
    tr.set_state(x0)
    c0 = max(tr.design.H_d(x0, r=tr.reference_window[0], dtil=dtil), 0.0)  # type: ignore[union-attr]
    tr.set_tube_width(c0)
    xg = tr.guess(x0, setup.feedforward.window(0, N), c0=c0, dtil=dtil)
    peer = CasadiP3(tr, warm=False)
    peer.calibrate(xg)
    x, _, _, st = peer.solve(xg)
    ref = solve_sqp(tr, xg, raise_on_failure=False)   # its status is reported (the test checks CONVERGED)
    ui, ai = tr.var.index("u").ravel(), tr.var.index("alpha").ravel()
    return {"N": N, "ipopt_status": st["status"], "ipopt_iter": st["iter"], "sqp_status": ref.status.name,
            "sqp_iter": ref.iterations, "cost_ipopt": tr.nlp.cost(x), "cost_sqp": ref.cost,
            "cost_rel": abs(tr.nlp.cost(x) - ref.cost) / abs(ref.cost),
            "u_max_abs_diff": float(np.max(np.abs(x[ui] - ref.x[ui]))),
            "alpha_max_abs_diff": float(np.max(np.abs(x[ai] - ref.x[ai]))),
            "ipopt_max_violation": float(np.max(tr.nlp.violation(x)))}


if __name__ == "__main__":  # pragma: no cover - manual check
    build = rt.studies.build
    get_scenario = rt.studies.get_scenario

    for name in ("two_mass", "inertia_wheel_printed"):
        st = build(get_scenario(name))
        for N in (10, 40):
            print(name, f"N={N}", "NLP equality", nlp_equality(st, N))
        print(name, "optimum", optimum_equality(st, 10))
