"""The assembled constraint Jacobian of every transcription variant against central finite differences.

The held input (T1) adds rows that reuse the model's residual kernel with other variables in its
slots (``ddq_left`` and the previous interval's input, interior points of sub-steps, an
interpolated input) and generalized-alpha rows with a linear map of the last point's
pseudo-acceleration (T4). The QP matrix ``A`` that :class:`QPAssembler` writes through its
scatter maps is compared with central differences of the NLP's constraint *values*
(``SparseNLP.constraints``), with the identity scaling so that ``A = J_g``.
"""

from __future__ import annotations

import numpy as np
import pytest

from engine_problems import X0_TM, two_mass_p2, two_mass_p3, two_mass_reference
from rti_tube.qp.assembly import QPAssembler
from rti_tube.systems import two_mass_spring_damper
from rti_tube.transcription.problems import FeedforwardProblem, Reference, Scaling
from rti_tube.transcription.transcribe import transcribe
from helpers import constraint_jacobian_fd

VARIANTS = [("zoh", 1), ("foh", 1), ("zoh", 3), ("foh", 2)]


def _check(tr, rng) -> None:
    x = tr.guess(X0_TM, rng.normal(7.0, 3.0, size=(tr.N, tr.model.m)))
    x = x + 0.05 * rng.normal(size=x.shape) * np.maximum(1.0, np.abs(x))   # off the dynamics
    asm = QPAssembler(tr.nlp)
    asm.calibrate(x)
    assert np.all(asm.E == 1.0) and np.all(asm.D == 1.0)
    A = asm.A.toarray()
    J = constraint_jacobian_fd(tr.nlp, x)
    scale = np.maximum(1.0, np.max(np.abs(J), axis=1))
    err = np.max(np.abs(A - J) / scale[:, None])
    assert err < 1e-6, err
    # the dynamics rows of the held input are really there (a missing entry would be an error of ~1)
    for kind in ("c_mot_left", "c_mot_sub"):
        if kind in tr.nlp.rows:
            assert np.abs(A[tr.nlp.rows.index(kind).ravel()]).max() > 0.1


@pytest.mark.parametrize("hold, substeps", VARIANTS)
def test_p1_and_p2_jacobians(two_mass, rng, hold: str, substeps: int) -> None:
    kw = dict(input_hold=hold, substeps=substeps, scaling=Scaling.identity())
    ref = Reference(two_mass_reference().values[:4], h=0.25)
    for model in (two_mass.model, two_mass_spring_damper(spring="nonlinear", k11=0.5)):
        p1 = transcribe(FeedforwardProblem(model=model, reference=ref, x0=X0_TM, **kw))
        p1.set_state(X0_TM)
        _check(p1, rng)
        p2 = transcribe(two_mass_p2(model, N=4, **kw))
        p2.set_state(X0_TM)
        _check(p2, rng)


@pytest.mark.parametrize("prediction", ["nominal", "policy"])
@pytest.mark.parametrize("hold, substeps", VARIANTS)
def test_p3_jacobians(two_mass, rng, hold: str, substeps: int, prediction: str) -> None:
    tr = transcribe(two_mass_p3(two_mass.design, N=4, input_hold=hold, substeps=substeps, prediction=prediction,
                                k_m=1.5, k_a=0.5, scaling=Scaling.identity()))
    tr.set_state(X0_TM)
    tr.set_tube_width(1.0)
    _check(tr, rng)


def test_inertia_wheel_p3_jacobian(inertia_wheel, rng) -> None:
    """A nonlinear mass matrix and gravity: the left-limit rows carry M(q_{i+1}) and g(q_{i+1})."""
    from engine_problems import X0_IWP, iwp_reference
    from rti_tube.transcription.problems import Horizon, TubeMPCProblem

    ref = Reference(iwp_reference().values[:5], h=iwp_reference().h)
    for hold, substeps in (("zoh", 1), ("zoh", 2)):
        tr = transcribe(TubeMPCProblem(design=inertia_wheel.design, reference=ref, horizon=Horizon(N=4, h=ref.h),
                                       input_hold=hold, substeps=substeps, scaling=Scaling.identity()))
        tr.set_state(X0_IWP)
        tr.set_tube_width(0.5)
        x = tr.guess(X0_IWP, rng.normal(0.0, 0.1, size=(4, 1)))
        x = x + 1e-3 * rng.normal(size=x.shape) * np.maximum(1.0, np.abs(x))
        asm = QPAssembler(tr.nlp)
        asm.calibrate(x)
        J = constraint_jacobian_fd(tr.nlp, x, rel_step=1e-7)
        scale = np.maximum(1.0, np.max(np.abs(J), axis=1))
        assert np.max(np.abs(asm.A.toarray() - J) / scale[:, None]) < 1e-5
