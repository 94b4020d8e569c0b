"""Bad input raises a ValueError that names the offending argument (style guide 6), early, before any loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

import rti_tube as rt
from rti_tube import GeneralizedAlpha, GeneralizedAlphaStepper, Plant
from rti_tube.ancillary.conditions import zoh_spectral_radius
from rti_tube.systems import (inertia_wheel_pendulum, paper_disturbance, two_mass_design,
                              two_mass_spring_damper)

from helpers import StaticLaw, TWO_MASS_X0

NON_FINITE = [math.nan, math.inf, -math.inf]


# ------------------------------------------------------------------------- model parameters
@pytest.mark.parametrize("kwargs, name", [({"m1": -1.0}, "m1"), ({"m2": 0.0}, "m2"), ({"b": -0.1}, "b"),
                                          ({"k2": -3.0}, "k2")])
def test_two_mass_bad_parameters(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=f"`{name}`"):
        two_mass_spring_damper(**kwargs)


@pytest.mark.parametrize("kwargs, name", [({"m_p": 0.0}, "m_p"), ({"I_w": -1e-3}, "I_w"), ({"l": 0.0}, "l"),
                                          ({"b1": -0.02}, "b1")])
def test_inertia_wheel_bad_parameters(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=f"`{name}`"):
        inertia_wheel_pendulum(**kwargs)


def test_inertia_wheel_unknown_parameter() -> None:
    with pytest.raises(ValueError, match="`mass`"):
        inertia_wheel_pendulum(mass=1.0)


@pytest.mark.parametrize("kwargs, name", [({"m1": 0.0}, "m1"), ({"m2": -3.0}, "m2"), ({"b": -1.0}, "b"),
                                          ({"b": math.nan}, "b"), ({"k1": math.inf}, "k1"), ({"nope": 1.0}, "nope")])
def test_with_params_checks(two_mass, kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=f"`{name}`"):
        two_mass.model.with_params(**kwargs)


def test_with_params_rejects_derived_parameters(inertia_wheel) -> None:
    with pytest.raises(ValueError, match="`a1`"):
        inertia_wheel.model.with_params(a1=1.0)
    with pytest.raises(ValueError, match="`m_p`"):
        inertia_wheel.model.with_params(m_p=0.0)


def test_with_params_leaves_the_original_alone(two_mass) -> None:
    plant = two_mass.model.with_params(b=9.0)
    assert plant.param("b") == 9.0 and two_mass.model.param("b") == 7.0


def test_design_with_params_checks(two_mass) -> None:
    with pytest.raises(ValueError, match="`k_v`"):
        two_mass.design.with_params(k_v=-1.0)
    with pytest.raises(ValueError, match="`bound`"):
        two_mass.design.with_params(tube_bound=0.0)
    with pytest.raises(ValueError, match="`tuning`"):
        two_mass_design(two_mass.model, tuning="typo")


# ------------------------------------------------------------------------- generalized-alpha
@pytest.mark.parametrize("rho", [-0.1, 1.0 + 1e-9, 2.0, *NON_FINITE])
def test_rho_inf_outside_unit_interval(two_mass, rho: float) -> None:
    with pytest.raises(ValueError, match="`rho_inf`"):
        GeneralizedAlpha.from_rho_inf(rho)
    with pytest.raises(ValueError, match="`rho_inf`"):
        GeneralizedAlphaStepper(two_mass.model, rho)
    with pytest.raises(ValueError, match="`rho_inf`"):
        Plant(two_mass.model, integrator="genalpha", rho_inf=rho)


@pytest.mark.parametrize("h", [0.0, -0.25, *NON_FINITE])
def test_constraint_blocks_bad_h(h: float) -> None:
    with pytest.raises(ValueError, match="`h`"):
        GeneralizedAlpha.from_rho_inf(0.9).constraint_blocks(h=h, n=2)


@pytest.mark.parametrize("h", [0.0, -1e-3, math.nan])
def test_stepper_bad_h(two_mass, h: float) -> None:
    st = GeneralizedAlphaStepper(two_mass.model)
    s = st.initialize(TWO_MASS_X0, [0.0])
    with pytest.raises(ValueError, match="`h`"):
        st.step(s, [0.0], h)


def test_stepper_bad_shapes(two_mass) -> None:
    st = GeneralizedAlphaStepper(two_mass.model)
    with pytest.raises(ValueError, match="`x0`"):
        st.initialize([0.0, 0.0, 0.0], [0.0])
    with pytest.raises(ValueError, match="`u0`"):
        st.initialize(TWO_MASS_X0, [0.0, 1.0])
    s = st.initialize(TWO_MASS_X0, [0.0])
    with pytest.raises(ValueError, match="`u`"):
        st.step(s, [math.nan], 0.1)
    with pytest.raises(ValueError, match="`delta`"):
        st.step(s, [0.0], 0.1, delta=[1.0])


# ------------------------------------------------------------------------------------ plant
@pytest.fixture
def plant(two_mass) -> Plant:
    p = Plant(two_mass.plant_model)
    p.reset(TWO_MASS_X0)
    return p


@pytest.mark.parametrize("h", [-1.0, 0.0, *NON_FINITE])
def test_plant_step_bad_h(plant: Plant, h: float) -> None:
    with pytest.raises(ValueError, match="`h`"):
        plant.step([0.0], h=h)
    with pytest.raises(ValueError, match="`h`"):
        plant.step_inner(lambda t, x: [0.0], h=h, n_sub=2)
    with pytest.raises(ValueError, match="`h`"):
        plant.step_continuous(StaticLaw(lambda t, x: [0.0]), np.zeros(0), h=h)


def test_plant_bad_input_and_state(plant: Plant) -> None:
    with pytest.raises(ValueError, match="`u`"):
        plant.step([0.0, 1.0], 0.1)
    with pytest.raises(ValueError, match="`u`"):
        plant.step([math.nan], 0.1)
    with pytest.raises(ValueError, match="`u`"):
        plant.step(np.zeros((1, 1)), 0.1)
    with pytest.raises(ValueError, match="`x0`"):
        plant.reset([0.5, 1.0, 0.8])
    with pytest.raises(ValueError, match="`x0`"):
        plant.reset([0.5, 1.0, math.inf, 0.0])
    with pytest.raises(ValueError, match="`n_sub`"):
        plant.step_inner(lambda t, x: [0.0], 0.1, n_sub=0)
    with pytest.raises(ValueError, match="`xi`"):
        plant.step_continuous(StaticLaw(lambda t, x: [0.0]), np.zeros(2), 0.1)
    np.testing.assert_array_equal(plant.x, TWO_MASS_X0)  # nothing was advanced by the failed calls
    assert plant.t == 0.0


def test_plant_bad_construction(two_mass) -> None:
    with pytest.raises(ValueError, match="`delta`"):
        Plant(two_mass.model, delta=[1.0])
    with pytest.raises(ValueError, match="`delta`"):
        Plant(two_mass.model, delta=[math.nan, 0.0])
    with pytest.raises(ValueError, match="`integrator`"):
        Plant(two_mass.model, integrator="Euler")
    with pytest.raises(ValueError, match="`substeps`"):
        Plant(two_mass.model, integrator="genalpha", substeps=0)
    with pytest.raises(ValueError, match="`rtol`"):
        Plant(two_mass.model, rtol=0.0)


def test_plant_must_be_reset_first(two_mass) -> None:
    with pytest.raises(ValueError, match="reset"):
        Plant(two_mass.model).step([0.0], 0.1)


# ------------------------------------------------------------------------- design and model
def test_design_bad_state(two_mass) -> None:
    d = two_mass.design
    with pytest.raises(ValueError, match="`x`"):
        d.u_ida([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="`x`"):
        d.H_d([0.0, 0.0, math.nan, 0.0])
    with pytest.raises(ValueError, match="`r`"):
        d.u_ida(TWO_MASS_X0, r=[1.0, 2.0])
    with pytest.raises(ValueError, match="`dtil`"):
        d.u_ida(TWO_MASS_X0, dtil=[1.0])
    with pytest.raises(ValueError, match="`q`"):
        two_mass.model.residual([0.0], [0.0, 0.0], [0.0, 0.0], [0.0])
    with pytest.raises(ValueError, match="`u`"):
        two_mass.model.acceleration([0.0, 0.0], [0.0, 0.0], [math.inf])


# ------------------------------------------------------------------------- tube and observer
@pytest.mark.parametrize("kwargs, name", [({"kind": "bounded"}, "kind"), ({"bound": 0.0}, "bound"),
                                          ({"bound": math.nan}, "bound"), ({"eta": -1e-6}, "eta"),
                                          ({"tau": -1.0}, "tau")])
def test_tube_settings(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=f"`{name}`"):
        rt.TubeSettings(**kwargs)


def test_backward_euler_width_checks() -> None:
    for h in (0.0, -0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="`h`"):
            rt.backward_euler_width(1.0, h, 1.0, 1.0, 1.0)
    with pytest.raises(ValueError):
        rt.backward_euler_width(-1.0, 0.1, 1.0, 1.0, 1.0)
    with pytest.raises(ValueError):
        rt.backward_euler_width(1.0, 0.1, 1.0, -1.0, 1.0)


def test_observer_checks(inertia_wheel) -> None:
    m = inertia_wheel.model
    with pytest.raises(ValueError, match="`gamma`"):
        rt.observer_gain(m, 0.0)
    with pytest.raises(ValueError, match="`kind`"):
        rt.observer_gain(m, 1.0, kind="diagonal")
    with pytest.raises(ValueError, match="`Gamma`"):
        rt.DisturbanceObserver(m, np.eye(3))
    with pytest.raises(ValueError, match="symmetric"):
        rt.DisturbanceObserver(m, [[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ValueError, match="positive definite"):
        rt.DisturbanceObserver(m, [[1.0, 0.0], [0.0, -1.0]])
    obs = rt.DisturbanceObserver(m, np.eye(2))
    with pytest.raises(ValueError, match="`x0`"):
        obs.reset([0.0, 0.0])
    x = np.zeros(4)
    with pytest.raises(ValueError, match="`h`"):
        obs.update(x, np.zeros(1), x, 0.0)
    with pytest.raises(ValueError, match="`level`"):
        paper_disturbance(m, level="torque")


def test_conditions_checks(two_mass) -> None:
    with pytest.raises(ValueError, match="`alpha`"):
        rt.check_conditions(two_mass.design, alpha=-1.0)
    with pytest.raises(ValueError, match="`c`"):
        rt.check_conditions(two_mass.design, c=math.nan)
    with pytest.raises(ValueError, match="`h`"):
        zoh_spectral_radius(np.zeros((4, 4)), np.zeros((4, 1)), np.zeros((1, 4)), 0.0)


def test_errors_are_library_errors(two_mass) -> None:
    """Every error above is also an RtiTubeError (one hierarchy), except the inertia-wheel unknown key."""
    with pytest.raises(rt.RtiTubeError):
        two_mass.model.with_params(m1=0.0)
    with pytest.raises(rt.SettingsError):
        GeneralizedAlpha.from_rho_inf(3.0)
    with pytest.raises(rt.ModelError):
        two_mass_spring_damper(m1=-1.0)


@pytest.mark.parametrize("name", ["c", "alpha", "t"])
def test_parameter_name_clashing_with_the_node_point(name: str) -> None:
    """A damping coefficient called ``c`` is natural, but ``c`` is the tube width of the node point."""
    import sympy as sp

    y = sp.Symbol("y", real=True)
    p = sp.Symbol(name, real=True)
    with pytest.raises(ValueError, match=f"`{name}`"):
        rt.SymbolicModel("clash_" + name, q=(y,), mass_matrix=sp.Matrix([[1]]), potential=y**2 / 2,
                         damping=sp.Matrix([[p]]), input_matrix=sp.Matrix([[1]]), output=[y], params={name: 0.3})


# ------------------------------------------------------------------------- designs, references, outputs
def _chain3(b: float) -> rt.SymbolicModel:
    """Three unit masses in a chain, actuated at the first, one damper between masses 2 and 3."""
    import sympy as sp

    x = sp.symbols("x1:4", real=True)
    k, bb = sp.symbols("k b", real=True)
    return rt.SymbolicModel("chain3", q=x, mass_matrix=sp.eye(3),
                            potential=k / 2 * ((x[1] - x[0]) ** 2 + (x[2] - x[1]) ** 2 + x[2] ** 2),
                            damping=bb * sp.Matrix([[0, 0, 0], [0, 1, -1], [0, -1, 1]]), input_matrix=sp.Matrix([1, 0, 0]),
                            output=[x[2]], params={"k": 1.0, "b": b})


@pytest.mark.parametrize("b, c", [(0.3, 0.1), (0.7, 0.3), (1.0, 0.45)])
def test_kappa_min_is_finite_when_round_off_makes_a_null_eigenvalue_negative(b: float, c: float) -> None:
    """sym(D M^-1 M_d) has an exact null vector orthogonal to G; eigvalsh returns it as -1e-17 for every kappa.

    The strict bisection reported inf for b = 0.3 and 0.7. By hand (M = I): sym(D M_d) =
    b [[0, c, -c], [c, 1, -1], [-c, -1, 1]]; in the basis (e1, (e2 - e3)/sqrt 2, (e2 + e3)/sqrt 2) the last
    direction is null and kappa e1 e1^T + sym(D M_d) is semi-definite iff 2 b kappa >= 2 b^2 c^2: kappa_min = b c^2.
    """
    import sympy as sp

    model = _chain3(b)
    x1, x2, x3 = model.coordinates
    d = rt.IdaPbcDesign(model, M_d=sp.Matrix([[2, c, -c], [c, 1.5, 0.5], [-c, 0.5, 1.5]]),
                        V_d=(x1**2 + x2**2 + x3**2) / 2, k_v=1.0, q_star=[0, 0, 0], params={},
                        tube=rt.TubeSettings(), validate=False)
    kappa = rt.check_conditions(d)["inside_tube"].data["kappa_min"][0]
    assert math.isfinite(kappa) and kappa == pytest.approx(b * c**2, rel=1e-8)


def test_a_design_is_validated_when_it_is_built(two_mass) -> None:
    import sympy as sp

    model = two_mass.design.model
    with pytest.raises(rt.ModelError, match="strict minimizer"):
        two_mass_design(model, a=(1.0, -1.0, 2.5))
    x1, x2 = model.coordinates
    with pytest.raises(rt.ModelError, match="matching equations"):
        rt.IdaPbcDesign(model, M_d=sp.eye(2), V_d=(x1**2 + x2**2) / 2, k_v=1.0, q_star=[0, 0], params={},
                        tube=rt.TubeSettings())
    with pytest.raises(rt.ModelError, match="`k_v` must be positive definite"):
        two_mass_design(model, k_v=-1.0)
    # a known violation stays available, explicitly
    assert not two_mass_design(model, tuning="printed").validate


def test_gradient_of_V_d_at_q_star_is_a_value(two_mass) -> None:
    c = rt.check_conditions(two_mass.design, r=[1.2])["strict_minimizer"]
    np.testing.assert_allclose(c.data["grad_V_d_at_q_star"], 0.0, atol=1e-12)
    np.testing.assert_allclose(c.data["q_star"], [1.2 * 4.0 / 3.0, 1.2])
    np.testing.assert_allclose(np.sort(c.data["hessian_eigenvalues"]), [3.0, 6.0])


def test_reference_type_length_and_window_are_checked(two_mass) -> None:
    ref = rt.Reference(np.ones(21), h=0.25)
    with pytest.raises(ValueError, match="`reference` must be a Reference, got ndarray"):
        rt.FeedforwardProblem(model=two_mass.design.model, reference=np.ones(21), x0=TWO_MASS_X0)
    with pytest.raises(ValueError, match="`reference` must be a Reference, got ndarray"):
        rt.TubeMPCProblem(design=two_mass.design, reference=np.ones(21), horizon=rt.Horizon(N=5, h=0.25))
    with pytest.raises(ValueError, match="receding horizon of N = 30 nodes is longer than the reference"):
        rt.BaselineMPCProblem(model=two_mass.design.model, reference=ref, horizon=rt.Horizon(N=30, h=0.25))
    ff = rt.solve_feedforward(rt.FeedforwardProblem(model=two_mass.design.model, reference=ref, x0=TWO_MASS_X0))
    short = rt.Reference(np.ones(20), h=0.25)
    ctrl = rt.RTIController(rt.TubeMPCProblem(design=two_mass.design, reference=short, horizon=rt.Horizon(N=5, h=0.25)))
    with pytest.raises(ValueError, match="controller's reference \\(20 samples.*feed-forward's \\(21 samples"):
        rt.Supervisor(ff, ctrl, rt.SupervisorSettings(tolerance=0.1))


def test_an_output_that_does_not_depend_on_q_is_refused() -> None:
    import sympy as sp

    x1, x2 = sp.symbols("x1 x2", real=True)
    with pytest.raises(rt.ModelError, match="`output\\[0\\]` = 1 does not depend on the coordinates"):
        rt.SymbolicModel("const_output", q=(x1, x2), mass_matrix=sp.eye(2), potential=(x1**2 + x2**2) / 2,
                         damping=sp.zeros(2, 2), input_matrix=sp.Matrix([1, 0]), output=[1], params={})


# ------------------------------------------------------------------------- the held input (T1)
@pytest.mark.parametrize("kwargs, name", [({"input_hold": "linear"}, "input_hold"), ({"substeps": 0}, "substeps"),
                                          ({"substeps": 1.5}, "substeps"), ({"substeps": True}, "substeps")])
def test_transcription_hold_settings(two_mass, kwargs: dict, name: str) -> None:
    from rti_tube.transcription.problems import BaselineMPCProblem, FeedforwardProblem, Horizon, Reference, TubeMPCProblem

    ref = Reference(np.ones(10), h=0.25)
    hz = Horizon(N=5, h=0.25)
    for make in (lambda: FeedforwardProblem(model=two_mass.model, reference=ref, x0=TWO_MASS_X0, **kwargs),
                 lambda: BaselineMPCProblem(model=two_mass.model, reference=ref, horizon=hz, **kwargs),
                 lambda: TubeMPCProblem(design=two_mass.design, reference=ref, horizon=hz, **kwargs)):
        with pytest.raises(ValueError, match=f"`{name}`"):
            make()


def test_march_grid_and_ramp_checks(two_mass) -> None:
    st = GeneralizedAlphaStepper(two_mass.model)
    U = np.full((4, 1), 7.0)
    with pytest.raises(ValueError, match="`hold`"):
        st.march_grid(TWO_MASS_X0, U, 0.25, hold="linear")
    with pytest.raises(ValueError, match="`substeps`"):
        st.march_grid(TWO_MASS_X0, U, 0.25, substeps=0)
    with pytest.raises(ValueError, match="`U`"):
        st.march_grid(TWO_MASS_X0, np.full((4, 1), math.nan), 0.25)
    p = Plant(two_mass.plant_model)
    p.reset(TWO_MASS_X0)
    with pytest.raises(ValueError, match="`u_end`"):
        p.step([1.0], 0.25, u_end=[1.0, 2.0])


def test_a_relative_tolerance_below_scipys_floor_is_refused(two_mass) -> None:
    """scipy raises an rtol below 100 eps itself, with a warning; the plant refuses it up front, naming it
    (a property test found rtol = 4.3e-67)."""
    for r in (4.27e-67, 1e-15):
        with pytest.raises(rt.SettingsError, match="rtol"):
            Plant(two_mass.plant_model, rtol=r)
    p = Plant(two_mass.plant_model, rtol=100 * np.finfo(float).eps)
    p.reset(TWO_MASS_X0)
    assert np.all(np.isfinite(p.step([1.0], 0.05)))


def test_a_state_of_another_system_is_named_in_the_scenario_error() -> None:
    """An ``x0`` of the wrong length contradicts the scenario's per-coordinate tube data: the error names ``x0``
    (a property test found the message naming only ``tube_force``, a field the caller never gave)."""
    with pytest.raises(rt.SettingsError, match="`x0`"):
        rt.studies.get_scenario("two_mass").with_(x0=[0.0, 0.0])


@pytest.mark.parametrize("values", [np.ones((5, 0)), np.ones((0,)), np.ones((0, 1)), np.ones((1, 2)), np.ones((5, 1, 1))])
def test_an_empty_or_misshapen_reference_is_refused_at_construction(values: np.ndarray) -> None:
    """``Reference(np.ones((5, 0)), 0.25)`` used to be accepted and to fail later inside numpy: no output is an error."""
    with pytest.raises(rt.SettingsError, match="`values` must have shape"):
        rt.Reference(values, 0.25)


def test_the_recovery_and_gate_bounds_are_refused_at_construction() -> None:
    for make in (lambda: rt.GateSettings(force=()), lambda: rt.GateSettings(force=(-1.0,)),
                 lambda: rt.GateSettings(measurement=(math.nan,)), lambda: rt.GateSettings(reacquire=0),
                 lambda: rt.GateSettings(plant_params=((("b", "soft"),),)), lambda: rt.GateSettings(stale=1),
                 lambda: rt.RecoverySettings(input_scale=0.9), lambda: rt.SupervisorSettings(tolerance=0.1, time_jitter=1.0),
                 lambda: rt.SupervisorSettings(tolerance=0.1, recovery="x"),
                 lambda: rt.System(name="s", model=lambda: None, design=lambda m: None, input_range=(0.0,))):
        with pytest.raises(rt.SettingsError):
            make()
