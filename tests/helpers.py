"""Test helpers: finite differences, random node points, continuous-time laws for ``Plant.step_continuous``.

Nothing here computes an expected value from the library's own formulas: the laws below only
*call* the library (the thing under test) and the checks compare its output with independent
quantities (finite differences, closed forms, the the checked mathematics (docs/paper-errata.md) numbers).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rti_tube.ancillary.ida_pbc import IdaPbcDesign
from rti_tube.codegen import Kernel
from rti_tube.sim.plant import Plant
from rti_tube.systems.two_mass import PAPER_X0 as TWO_MASS_PAPER_X0
from rti_tube.systems.inertia_wheel import PAPER_DQ0, PAPER_Q0

#: The library's state is x = (q, dq) = (x1, x2, x1', x2'); the paper's (53) orders (x1, x1', x2, x2').
#: ``x_lib = x_paper[PAPER_TO_LIB]``.
PAPER_TO_LIB = np.array([0, 2, 1, 3])

#: Sect. 5.1 initial state in the library's order: (0.5, 1.0, 0.8294, -0.0027).
TWO_MASS_X0 = np.asarray(TWO_MASS_PAPER_X0, dtype=np.float64)[PAPER_TO_LIB]
#: Sect. 5.2 initial state (q1, q2, q1', q2').
INERTIA_WHEEL_X0 = np.array([*PAPER_Q0, *PAPER_DQ0], dtype=np.float64)


def decision_columns(layout) -> np.ndarray:
    """Indices of the decision variables (q, dq, ddq, u, alpha, c) of a ``PointLayout``."""
    return np.arange(layout.c + 1)


def central_difference(kernel: Kernel, z: np.ndarray, theta: np.ndarray, cols: np.ndarray,
                       rel_step: float = 1e-6) -> np.ndarray:
    """Dense ``dF/dz[:, cols]`` by central differences with steps ``rel_step * max(1, |z_j|)``."""
    J = np.zeros((kernel.n_out, len(cols)))
    for k, j in enumerate(cols):
        h = rel_step * max(1.0, abs(z[j]))
        zp, zm = z.copy(), z.copy()
        zp[j] += h
        zm[j] -= h
        J[:, k] = (kernel.value(zp, theta) - kernel.value(zm, theta)) / (2.0 * h)
    return J


def constraint_jacobian_fd(nlp, x: np.ndarray, rel_step: float = 1e-6) -> np.ndarray:
    """Central differences of an NLP's constraints ``nlp.constraints(x)[0]`` in every variable (dense)."""
    J = np.zeros((nlp.n_con, nlp.n_var))
    for j in range(nlp.n_var):
        e = rel_step * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += e
        xm[j] -= e
        J[:, j] = (nlp.constraints(xp)[0] - nlp.constraints(xm)[0]) / (2.0 * e)
    return J


def jacobian_relative_error(kernel: Kernel, z: np.ndarray, theta: np.ndarray, cols: np.ndarray,
                            rel_step: float = 1e-6) -> float:
    """Largest row-wise relative error ``max_j |J_fd - J| / max_j |J|`` over the decision columns.

    A row whose analytic and FD derivatives both vanish counts as exact. A structural
    non-zero missing from ``jac_rows/jac_cols`` shows up as an error of 1.
    """
    J = kernel.jacobian(z, theta)[:, cols]
    Jfd = central_difference(kernel, z, theta, cols, rel_step)
    worst = 0.0
    for i in range(J.shape[0]):
        scale = max(np.max(np.abs(J[i])), np.max(np.abs(Jfd[i])))
        if scale == 0.0:
            continue
        worst = max(worst, float(np.max(np.abs(J[i] - Jfd[i])) / scale))
    return worst


def closed_loop_acceleration(plant_model, x: np.ndarray, u: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
    """``ddq`` of ``plant_model`` at state ``x`` under input ``u`` and disturbance force ``delta``."""
    n = plant_model.n
    return plant_model.acceleration(x[:n], x[n:], u, delta=delta)


# ----------------------------------------------------------------------------- continuous laws
class StaticLaw:
    """``u = law(t, x)``, no internal state (``n_state = 0``)."""

    n_state = 0

    def __init__(self, law: Callable[[float, np.ndarray], np.ndarray]) -> None:
        self._law = law

    def output(self, t: float, x: np.ndarray, xi: np.ndarray) -> np.ndarray:
        return np.atleast_1d(np.asarray(self._law(t, x), dtype=np.float64))

    def derivative(self, t: float, x: np.ndarray, xi: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.zeros(0)


class TubeLaw:
    """Two-mass IDA-PBC law with the tube width ``c`` as its state (``xi = (c,)``).

    The plant receives ``u_law(x; alpha, c) - delta0(s)``: a matched disturbance
    ``delta = G delta0`` acting as ``M q'' + g = G u - delta`` is the same as subtracting
    ``delta0`` from the input. ``delta0 = -0.999 eps tanh(s / 1e-4)`` is the adversarial choice
    of paper-errata 4.2 (it pushes ``H_d`` up at almost the bound ``eps``).

    ``mode``:
        ``"smooth"`` -- the library's C2 law ``u_ida`` (``sigma = 1`` exactly for ``H_d >= c``);
        ``"no_u0"`` -- ``u_es + u_di`` only (the tube action never switched on).
    The width follows ``c' = eps |s| - alpha c s^2`` (``design.tube_rate``, exact norm).
    """

    n_state = 1

    def __init__(self, design: IdaPbcDesign, *, alpha: float, r: float, mode: str, eps: float,
                 sharpness: float = 1e-4) -> None:
        if mode not in ("smooth", "no_u0"):
            raise ValueError(mode)
        self.design, self.mode, self.eps, self.sharpness = design, mode, eps, sharpness
        lay = design.model.layout
        self._lay = lay
        self._z = np.zeros(lay.size)
        self._z[lay.r] = r
        self._z[lay.alpha] = alpha
        self._out = np.zeros(1)

    def _point(self, x: np.ndarray, c: float) -> np.ndarray:
        lay = self._lay
        self._z[lay.q] = x[:2]
        self._z[lay.dq] = x[2:]
        self._z[lay.c] = c
        return self._z

    def delta0(self, x: np.ndarray) -> float:
        K = self.design.kernels
        K.s.value_into(self._point(x, 0.0), self.design.theta, self._out)
        return -0.999 * self.eps * float(np.tanh(self._out[0] / self.sharpness))

    def output(self, t: float, x: np.ndarray, xi: np.ndarray) -> np.ndarray:
        d0 = self.delta0(x)
        z = self._point(x, float(xi[0]))
        K, th = self.design.kernels, self.design.theta
        if self.mode == "smooth":
            K.u_ida.value_into(z, th, self._out)
            u = self._out[0]
        else:
            terms = K.terms.value(z, th)  # (u_es, u_di, u_adpt, u0, sigma, sigma_smooth)
            u = terms[0] + terms[1]
        return np.array([u - d0])

    def derivative(self, t: float, x: np.ndarray, xi: np.ndarray, u: np.ndarray) -> np.ndarray:
        z = self._point(x, float(xi[0]))
        self.design.kernels.tube_rate_exact.value_into(z, self.design.theta, self._out)
        return self._out.copy()


def simulate(plant: Plant, law, xi0: np.ndarray, dt: float, n_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run ``plant.step_continuous`` ``n_steps`` times; return times, states and law states (with t = t0)."""
    ts = [plant.t]
    xs = [plant.x]
    xis = [np.asarray(xi0, dtype=np.float64).copy()]
    xi = xis[0]
    for _ in range(n_steps):
        x, xi = plant.step_continuous(law, xi, dt)
        ts.append(plant.t)
        xs.append(x)
        xis.append(xi)
    return np.array(ts), np.array(xs), np.array(xis)


#: A closed loop of a wired :class:`rti_tube.studies.Loop` for ``ticks`` periods, as source text: the tests that
#: compare two runs bit for bit ``exec`` it here and send the same text to a child interpreter. ``run_loop`` returns
#: every record of the supervisor's log, the RTI log's iterations, status, cost and refreshes, and the last plan.
RUN_LOOP = '''
import numpy as np

def run_loop(loop, ticks):
    sup, plant = loop.supervisor, loop.plant
    sc = loop.setup.scenario
    x = plant.reset(np.asarray(sc.x0, dtype=np.float64))
    for k in range(ticks):
        u = sup.step(x, t=k * sc.h)
        x = plant.step(u, sc.h)
        sup.input_applied(u)
        sup.prepare_next()
    rec = sup.log.view()
    ctrl = sup.ctrl
    for name in ("qp_iter", "status", "cost", "refreshed"):
        rec["rti_" + name] = np.asarray(getattr(ctrl.log, name)).copy()
    rec["plan"] = np.array(ctrl.plan)
    return rec
'''
