"""The gate never rejects a sample the declared bounds make possible (docs/robustness.md R1).

The inertia wheel's scenario declares the unknown force on each coordinate (``tube_force``, the
printed disturbance's size); here it also declares a measurement bound. Adversarial forces inside
the force bound (constant at either sign, a sign flip after the observer has learned the first sign,
a random bang-bang signal) drive the plant while the sampled-tube MPC is on at every tick, and every
sample is perturbed by an error inside the measurement bound: no sample is rejected and none needs
the sensor-history test (each is inside the model's one-period threshold). The two-mass system's
declared damper range is run at both ends. Without the declared bounds (the heuristic threshold
alone) the same runs have samples rejected: the test can fail.
"""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest

import rti_tube as rt
from rti_tube.studies.experiment import build, wire
from rti_tube.studies.scenarios import get_scenario

K = 60
MEAS = (5e-4, 5e-4, 0.04, 0.04)   # rad, rad, rad/s, rad/s: an encoder and a differentiated velocity


@functools.lru_cache(maxsize=4)
def _setup(name: str) -> object:
    sc = get_scenario(name)
    sc = sc.with_(tf=K * sc.h, n_intervals=K)
    if name == "inertia_wheel":
        sc = sc.with_(tube_measurement=MEAS)
    return build(sc)


def _run(setup: object, force_of: object, rng: np.random.Generator, *, meas: np.ndarray | None,
         gate: rt.GateSettings | None = None, plant_params: dict[str, float] | None = None) -> rt.Supervisor:
    """The MPC on at every tick; the plant's force ``force_of(k)`` held over period ``k``; measurement error in ``meas``."""
    loop = wire(setup, "p3_tube", mpc_always=True, gate=gate)  # type: ignore[arg-type]
    sup, obs = loop.supervisor, loop.observer
    st = setup  # type: ignore[assignment]
    plant_model = st.plant_model if plant_params is None else st.model.with_params(**plant_params)  # type: ignore[attr-defined]
    plant = rt.Plant(plant_model, delta=np.zeros(st.model.n), integrator=st.scenario.plant_integrator)  # type: ignore[attr-defined]
    x = plant.reset(np.asarray(st.scenario.x0, dtype=float))  # type: ignore[attr-defined]
    h = st.scenario.h  # type: ignore[attr-defined]

    def sense(xt: np.ndarray) -> np.ndarray:
        return xt if meas is None else xt + rng.uniform(-1.0, 1.0, size=xt.shape) * meas

    sup.reset(sense(x))
    for k in range(K):
        u = sup.step(sense(x), k * h)
        if obs is not None:
            obs.applied = np.array(u)
        plant.delta = np.asarray(force_of(k), dtype=float)   # type: ignore[operator]
        x = plant.step(u, h)
        assert np.all(np.isfinite(x))
    return sup


def _adversaries(F: np.ndarray, seeds: tuple[int, ...]) -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for s in itertools.product((-1.0, 1.0), repeat=F.shape[0]):
        out.append((f"constant {s}", lambda k, s=np.array(s): s * F))
    for k_s in (20, 35):
        out.append((f"flip at {k_s}", lambda k, k_s=k_s: F if k < k_s else -F))
    for seed in seeds:
        signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=(K, F.shape[0]))
        out.append((f"bang-bang {seed}", lambda k, sg=signs: sg[k] * F))
    return out


def _ratios(sup: rt.Supervisor) -> tuple[int, int, float]:
    lg = sup.log
    ev = lg.events[: lg.n]
    mism = int(np.count_nonzero(ev & int(rt.TickEvent.MODEL_MISMATCH)))
    return sup.gate.rejections, mism, float(np.max(lg.gate_ratio[1: lg.n]))


@pytest.mark.slow
def test_no_sample_inside_the_declared_bounds_is_rejected_on_the_inertia_wheel() -> None:
    setup = _setup("inertia_wheel")
    F = np.asarray(setup.scenario.tube_force)  # type: ignore[attr-defined]
    worst = 0.0
    for name, force in _adversaries(F, seeds=(0, 1)):
        sup = _run(setup, force, np.random.default_rng(7), meas=np.asarray(MEAS))
        rej, mism, ratio = _ratios(sup)
        assert rej == 0 and mism == 0 and ratio <= 1.0, (name, rej, mism, ratio)
        worst = max(worst, ratio)
    assert worst > 0.3   # the adversaries use a good part of the threshold


@pytest.mark.slow
def test_without_the_declared_bounds_the_same_samples_are_rejected() -> None:
    """The same runs with the heuristic threshold alone (no declared force or measurement bound): a velocity
    error inside the declared 0.04 rad/s is beyond it, and samples are rejected (about 20 of 60 per run)."""
    setup = _setup("inertia_wheel")
    F = np.asarray(setup.scenario.tube_force)  # type: ignore[attr-defined]
    env = setup.system.envelope  # type: ignore[attr-defined]
    plain = rt.GateSettings(q_max=env.q_max, dq_max=env.dq_max)
    for name, force in _adversaries(F, seeds=(0,))[::3]:
        sup = _run(setup, force, np.random.default_rng(7), meas=np.asarray(MEAS), gate=plain)
        rej, mism, ratio = _ratios(sup)
        assert ratio > 1.0 and rej > 5, (name, rej, mism, ratio)


@pytest.mark.slow
@pytest.mark.parametrize("b", [7.0, 11.0])
def test_the_two_mass_damper_range_is_inside_the_gate(b: float) -> None:
    setup = _setup("two_mass")
    sup = _run(setup, lambda k: np.zeros(2), np.random.default_rng(0), meas=None, plant_params={"b": b})
    rej, mism, ratio = _ratios(sup)
    assert rej == 0 and mism == 0 and ratio <= 1.0, (b, rej, mism, ratio)


def test_declared_bounds_are_computed_once_per_inputs_and_returned_as_copies() -> None:
    """The gate's declared bounds are a pure function of the model (kernels and parameters), the period, the
    nominal motion and the bounds: a second gate on the same inputs gets equal arrays of its own, and a change
    of any input (here the damper of a plant at the end of the set) gives the bound of the new inputs."""
    from rti_tube.control import gate_bounds as GB

    st = _setup("two_mass")
    model = st.model  # type: ignore[attr-defined]
    X = np.asarray(st.feedforward.x[:K + 1])  # type: ignore[attr-defined]
    U = np.asarray(st.feedforward.u[:K])  # type: ignore[attr-defined]
    b = model.param("b")
    args = dict(force=[0.05, 0.0], measurement=[1e-4] * 4)
    d1 = GB.declared_bounds(model, 0.25, X, U, plants=[model.with_params(b=b + 2.0)], **args)
    d2 = GB.declared_bounds(model, 0.25, X, U, plants=[model.with_params(b=b + 2.0)], **args)
    for a1, a2 in ((d1.meas1, d2.meas1), (d1.G_force, d2.G_force), (d1.G_mismatch, d2.G_mismatch)):
        assert np.array_equal(a1, a2) and a1 is not a2
    d1.G_mismatch[:] = -1.0                                  # a caller's change does not reach the next gate
    d3 = GB.declared_bounds(model, 0.25, X, U, plants=[model.with_params(b=b + 2.0)], **args)
    assert np.array_equal(d3.G_mismatch, d2.G_mismatch)
    fresh = GB._declared_bounds(model, 0.25, X, U, plants=[model.with_params(b=b + 4.0)], points=16, **args)
    d4 = GB.declared_bounds(model, 0.25, X, U, plants=[model.with_params(b=b + 4.0)], **args)
    assert np.array_equal(d4.G_mismatch, fresh.G_mismatch) and not np.array_equal(d4.G_mismatch, d2.G_mismatch)
