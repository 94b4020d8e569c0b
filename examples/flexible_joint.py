"""A third system, declared only through the public API: a single-link arm with a flexible joint.

The arm hangs in a vertical plane; a motor drives it through a torsional spring (Spong's
elastic-joint model). ``q1`` is the link angle from the downward vertical, ``q2`` the motor
angle; the torque ``u`` [N m] acts on the motor, and the tracked output is the *link* angle
``y = q1``, which no actuator moves directly (underactuation degree one, as both examples of
the paper). The numbers are a lab-scale arm of our choosing.

The IDA-PBC design (Ortega, Spong, Gomez-Estern, Blankenstein, IEEE TAC 47(8), 2002, eq. 19-22
of the tube-MPC paper) uses a constant diagonal ``M_d = diag(a1, a3)``: the matching PDE (22)
then fixes the link part of ``V_d`` to ``(J_l/a1) V`` and leaves any function of the motor
angle free, which places the minimum at ``q* = (r, r + m g l sin(r)/k)``. Because
``(M^-1 M_d)_11 = a1/J_l > 0``, the link's physical friction dissipates ``H_d`` as well: the
unactuated row of the matching forces the dissipation ``b_l (M^-1 M_d)_11``, which is negative for
every inertia-wheel design with a strict minimum (docs/decisions.md F1).
``docs/your-own-system.md`` derives it step by step.

Run it::

    rti-tube run --system examples.flexible_joint:FLEXIBLE_JOINT --out out/flexible_joint
    python examples/flexible_joint.py
"""

from __future__ import annotations

import math

import numpy as np
import sympy as sp

import rti_tube as rt

#: Physical parameters [SI]: link and motor inertia [kg m^2], joint stiffness [N m/rad], gravity
#: torque m g l [N m], link and motor friction [N m s/rad].
PARAMS = {"J_l": 0.01, "J_m": 0.004, "k": 1.5, "mgl": 0.245, "b_l": 0.002, "b_m": 0.01}


def model(**params: float) -> rt.SymbolicModel:
    """The elastic-joint arm: ``M = diag(J_l, J_m)``, ``V = mgl (1 - cos q1) + k/2 (q1 - q2)^2``."""
    q1, q2 = sp.symbols("q1 q2", real=True)
    J_l, J_m, k, mgl, b_l, b_m = sp.symbols("J_l J_m k mgl b_l b_m", real=True)
    return rt.SymbolicModel(
        "flexible_joint", q=(q1, q2),
        mass_matrix=sp.diag(J_l, J_m),
        potential=mgl * (1 - sp.cos(q1)) + k / 2 * (q1 - q2) ** 2,
        damping=sp.diag(b_l, b_m),
        input_matrix=sp.Matrix([0, 1]),
        output=[q1],
        params={**PARAMS, **params},
        positive=("J_l", "J_m", "k"), nonnegative=("mgl", "b_l", "b_m"),
        units={"J_l": "kg m^2", "J_m": "kg m^2", "k": "N m/rad", "mgl": "N m", "b_l": "N m s/rad", "b_m": "N m s/rad"},
    )


def design(m: rt.SymbolicModel, *, a1: float | None = None, a3: float | None = None, k_p: float = 2.0,
           k_v: float = 0.05, eps: float = 0.05) -> rt.IdaPbcDesign:
    """IDA-PBC with ``M_d = diag(a1, a3)`` (default: the model's inertias) and a motor-angle spring ``k_p``.

    ``V_d = (J_l/a1) V(q) + k_p/2 (q2 - q2*)^2 - (J_l/a1) mgl sin(q1*) (q2 - q2*)``: its link
    gradient is ``(J_l/a1) dV/dq1`` (the matching PDE with ``a2 = 0``), its gradient vanishes at
    ``q*`` and its Hessian there is positive definite for ``|q1*| < pi/2``. ``k_v`` [N m s/rad]
    injects damping on the motor, ``eps`` [N m] bounds the matched disturbance of the tube (eq. 25).
    """
    q1, q2 = m.coordinates
    r = m.symbols.r[0]
    J_l, J_m, k, mgl = sp.symbols("J_l J_m k mgl", real=True)
    A1, A3, KP, KV = sp.symbols("a1 a3 k_p k_v", real=True)
    qs1, qs2 = sp.symbols("qs1 qs2", real=True)           # placeholders for q*
    V = mgl * (1 - sp.cos(q1)) + k / 2 * (q1 - q2) ** 2
    V_d = J_l / A1 * V + KP / 2 * (q2 - qs2) ** 2 - J_l / A1 * mgl * sp.sin(qs1) * (q2 - qs2)
    return rt.IdaPbcDesign(
        m, M_d=sp.diag(A1, A3), V_d=V_d, k_v=KV,
        q_star=[r, r + mgl * sp.sin(r) / k], q_star_symbols=(qs1, qs2),
        params={"a1": m.param("J_l") if a1 is None else a1, "a3": m.param("J_m") if a3 is None else a3,
                "k_p": k_p, "k_v": k_v},
        tube=rt.TubeSettings(kind="matched", bound=eps, eta=1e-6, tau=1e-4), name="ida_pbc_flexible_joint",
    )


#: The system, with a default study: the link swings from rest at 0 to 0.6 rad on a 3 s grid of
#: 20 ms; the true plant's joint is 20 % softer and its link friction doubled; typical magnitudes
#: of the transcription variables are derived by the library (``scale`` not given).
FLEXIBLE_JOINT = rt.System(
    name="flexible_joint", model=model, design=design,
    units=rt.Units(position="rad", velocity="rad/s", input="N m", coordinate="q", output="q1 (link)"),
    envelope=rt.Envelope(q_max=(math.pi, 4 * math.pi), dq_max=(50.0, 200.0)),
    description="single-link arm with a flexible joint (third system, examples/flexible_joint.py)",
    defaults=dict(
        x0=(0.0, 0.0, 0.0, 0.0), tf=3.0, n_intervals=150, tolerance=0.01,
        reference=rt.ReferenceSpec(kind="smoothstep", times=(0.2, 1.5), values=(0.0, 0.6)),
        plant_params=(("k", 1.2), ("b_l", 0.004)),
        horizon="receding", N_receding=20, R=1.0, p2_Q=100.0, plant_integrator="DOP853",
    ),
)


def main() -> None:
    sc = FLEXIBLE_JOINT.scenario()
    for controller in ("ff", "p2", "p3"):
        m = rt.run_scenario(sc, controller).metrics
        print(f"{controller:3s} max |e| = {m['max_abs_error']:.4f} rad, RMS = {m['rms_error']:.4f} rad, "
              f"MPC ticks {m['mpc_ticks']}, tube width {m['tube_width_range']}")
    cl = rt.linearize_closed_loop(FLEXIBLE_JOINT.design(model()), model(**dict(sc.plant_params)))
    print("closed-loop eigenvalues with the plant's parameters:", np.round(np.linalg.eigvals(cl[0]), 3))


if __name__ == "__main__":
    main()
