"""The paper's examples as data: named scenarios of Sect. 5 (system, plant, grid, reference, tuning).

Every scenario is a frozen :class:`Scenario` (defined in :mod:`rti_tube.studies.system`, beside
the :class:`System` it names); :func:`get_scenario` returns one by name and :data:`SCENARIOS`
lists them. The paper gives its references only as figures; the passage
points below are our design, chosen to fit the text (a rest-to-rest motion of ``x2`` early on,
the system at rest for ``6 < t < 24`` where "c is constant", and a return at the end; see
``docs/reproduction.md``).
"""

from __future__ import annotations

import functools
import inspect
import re
from typing import Any

from ..errors import SettingsError
from ..systems import inertia_wheel as iwp
from .catalog import about
# a Scenario and its ReferenceSpec are defined beside the System they name (System.scenario builds one),
# importable from here as before
from .system import (INERTIA_WHEEL, TWO_MASS, ReferenceSpec, Scenario, System, _kind_of, _call_factory,
                     import_object)

__all__ = ["ReferenceSpec", "Scenario", "SCENARIOS", "get_scenario", "scenario_names", "field_help"]


_TM_POINTS_T = (0.0, 2.0, 4.0, 6.0, 24.0, 26.0, 28.0, 30.0)
_TM_POINTS_Y = (1.0, 1.1, 1.4, 1.5, 1.5, 1.4, 1.1, 1.0)
#: The sampled tube (p3_tube, docs/decisions.md F3) holds for the damper range b in [7, 11] N s/m (the
#: model's 7 to the campaigns' 7 + 4; the scenario's plant has 9), no unknown force (linear spring) and
#: the transcription's one-step error at h = 0.25 s: 1.5x its largest value along the nominal run on the
#: model itself (at the first tick, x1' = 0.83 m/s), per state component.
_TM_TUBE = dict(tube_plant_params=((("b", 7.0),), (("b", 11.0),)), tube_force=(0.0, 0.0),
                tube_prediction=(0.0126, 0.0053, 0.1, 0.037))
_TM = dict(x0=(0.5, 1.0, 0.8294, -0.0027), tf=30.0, n_intervals=120, tolerance=0.12,
           k_a=1.0, R=0.5, gamma_obj=0.7, tube_Q=100.0, plant_params=(("b", 9.0),), plant_integrator="DOP853", substeps=1,
           **_TM_TUBE)
_TM_SMOOTH = ReferenceSpec(kind="pchip", times=_TM_POINTS_T, values=_TM_POINTS_Y)
#: The two-mass example with the method at work (the README's first command): the paper's plant (b = 9 against
#: the model's 7), reference and tolerance, and an output limit below the reference's plateau, x2 <= 1.45 m, that
#: every controller must ride for 18 s. Inside the MPCs: |u| <= 15 N, the limits elastic with W = 1e4 1/m^2 s (an
#: exact penalty for the tube-MPCs), a soft terminal, 4 integrator steps per period (the plan's one-step error then
#: 0.16 mm instead of 3.5 mm, T1); k_m = 2: the MPC's input on top of the law (with the paper's k_m = k_a = 1 the
#: plant receives the law alone, A8). The tube holds for the damper range b in [7, 11] and the integrator's error
#: (derived from the scenario: 1.5x the largest one-step error along the feed-forward).
_TM_LIMIT = dict(y_limits=(0.8, 1.45), limit_weight=1e4, u_max=15.0, terminal="soft", substeps=4, k_m=2.0,
                 tube_prediction=())

#: Inertia wheel, Sect. 5.2 as printed: q(0) = (0, 0.01) rad, q'(0) = (0.1874, 0.1074) rad/s.
_IWP_X0 = (0.0, 0.01, 0.1874, 0.1074)
#: q2 reference (our design, the paper gives none): a rest-to-rest quintic of the wheel angle
#: from its initial value 0.01 rad to 0.1 rad over the whole horizon.
_IWP_REF = ReferenceSpec(kind="smoothstep", times=(0.0, 0.15), values=(0.01, 0.1))
#: The printed disturbance read at acceleration level (E14): the force M (18, 0) [N m].
_IWP_DELTA = tuple(float(v) for v in iwp.paper_disturbance(iwp.inertia_wheel_pendulum()))
#: The printed numbers of Sect. 5.2.1 (one integrator step per period, as the paper); the observer gain is the printed gamma = 3.5 with the library's
#: default form Gamma = gamma I (E8).
_IWP = dict(tf=0.15, n_intervals=120, tolerance=0.0015, R=5.0, gamma_obj=0.7, observer_gamma=3.5, substeps=1,
            reference=_IWP_REF, disturbance=_IWP_DELTA, tube_force=tuple(abs(v) for v in _IWP_DELTA))
#: The paper's IDA-PBC numbers (m1 = 0.4, m3 = 5, psi = 1, k_p = 2, k_v = 0.8) for the printed scenarios; the
#: others use the library's default design, stable with the plant's friction (docs/decisions.md F1).
_PAPER = (("tuning", "paper"),)
#: The working tuning with the ancillary law in the loop (docs/decisions.md F4): k_a = 0.25, k_m = k_a + 1 (the
#: MPC input on top of the law), P3 weight R = 0.05 and the sampled-tube P3's tracking weight tube_Q = 1e4 on
#: a receding 8-node (8.75 ms) window: the smallest nominal max |q2_d - q2| of the sampled-tube P3 over
#: k_a in {0.25, 0.5, 1}, R in {0.005, 0.05}, Q in {1e4, 1e5}. P2 keeps Q = 100 (with 1e4 its nominal max
#: error is 1 % smaller). The sampled tube holds for the printed disturbance as a bound on an unknown
#: force, |delta| = (0.2229, 0.0449) N m (its estimate is predicted; the error of the estimate must stay inside).
_IWP_WORKING = dict(k_m=1.25, k_a=0.25, R=0.05, tube_Q=1e4, horizon="receding", N_receding=8,
                    tube_force=tuple(abs(v) for v in _IWP_DELTA))
#: Larger angles (Figs. 11, 12; our design): the pendulum starts beyond the angle at which gravity
#: balances the printed disturbance (q1* = asin(0.2229/a3) = 0.525 rad), so it leans slowly
#: further out and q1 stays above 0.2 rad (Fig. 11) and 1 rad (Fig. 12) over the horizon.
_IWP_X0_FIG11 = (0.6, 0.01, 0.1874, 0.1074)
_IWP_X0_FIG12 = (1.0, 0.01, 0.1874, 0.1074)

SCENARIOS: dict[str, Scenario] = {}


def _add(s: Scenario) -> None:
    SCENARIOS[s.name] = s


def _tm(**kw: Any) -> Scenario:
    return TWO_MASS.scenario(**{**_TM, **kw})


def _iw(**kw: Any) -> Scenario:
    return INERTIA_WHEEL.scenario(**{**_IWP, **kw})


_add(_tm(**about("two_mass"), reference=_TM_SMOOTH, **_TM_LIMIT))
_add(_tm(**about("two_mass_paper"), reference=_TM_SMOOTH))
_add(_tm(**about("two_mass_free_ic"), reference=_TM_SMOOTH, ff_ic="free"))
_add(_tm(**about("two_mass_linear_interp"),
         reference=ReferenceSpec(kind="linear", times=_TM_POINTS_T, values=_TM_POINTS_Y)))
_add(_tm(**about("two_mass_pulse"), reference=ReferenceSpec(kind="pulse", times=(6.0, 18.0), values=(1.0, 1.5))))
_add(_tm(**about("two_mass_nonlinear"), model_options=(("spring", "nonlinear"),), reference=_TM_SMOOTH))
# the printed tuning falls (docs/decisions.md E14, E18)
_add(_iw(**about("inertia_wheel_printed"), x0=_IWP_X0, k_m=20.0, k_a=-4.0, design_options=_PAPER))
_add(_iw(**about("inertia_wheel"), x0=_IWP_X0, **_IWP_WORKING))
_add(_iw(**about("inertia_wheel_q1_02_printed"), x0=_IWP_X0_FIG11, k_m=10.0, k_a=-5.0, design_options=_PAPER))
_add(_iw(**about("inertia_wheel_q1_02"), x0=_IWP_X0_FIG11, **_IWP_WORKING))
_add(_iw(**about("inertia_wheel_q1_1_printed"), x0=_IWP_X0_FIG12, k_m=2.0, k_a=-1.2, design_options=_PAPER))
_add(_iw(**about("inertia_wheel_q1_1"), x0=_IWP_X0_FIG12, **_IWP_WORKING))


def get_scenario(name: str) -> Scenario:
    """A scenario: a shipped one by name, or ``"package.module:attr"`` naming a user's Scenario or System.

    A System gives its default scenario (:meth:`System.scenario`); ``attr`` may also be a
    function without arguments returning either. ``SettingsError`` names the known scenarios
    otherwise.
    """
    if not isinstance(name, str):
        raise SettingsError(f"a scenario is named by a string, got {name!r}.")
    if name in SCENARIOS:
        return SCENARIOS[name]
    if ":" not in name:
        raise SettingsError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)} "
                            "(or 'package.module:attr' for your own scenario or system).")
    return _import_scenario(name)


@functools.lru_cache(maxsize=64)
def _import_scenario(ref: str) -> Scenario:
    obj, gave = _call_factory(import_object(ref), ref, (Scenario, System), "an rti_tube Scenario or System")
    if isinstance(obj, System):
        object.__setattr__(obj, "_ref", ref)
        obj = obj.scenario()
    if not isinstance(obj, Scenario):
        raise SettingsError(f"{ref!r} {gave} {_kind_of(obj)}, not an rti_tube Scenario or System (expected one, or "
                            "a function without arguments that returns one).")
    return obj


def field_help() -> dict[str, tuple[str, str]]:
    """Every :class:`Scenario` field -> (its type, its one-line meaning with the unit), read from the
    Attributes section of the class docstring (so the command's ``--set help`` cannot drift from it).

    An entry naming several fields (``tf, n_intervals : float, int``) gives each its own type and
    the shared meaning. The meaning is the entry's first sentence, with the reST markup removed.
    """
    doc = inspect.cleandoc(Scenario.__doc__ or "")
    body = doc.split("Attributes\n----------\n", 1)[1]
    entries: list[tuple[str, list[str]]] = []
    for line in body.splitlines():
        if line and not line[0].isspace() and " : " in line:
            entries.append((line, []))
        elif entries and line.strip():
            entries[-1][1].append(line.strip())
    out: dict[str, tuple[str, str]] = {}
    for head, text in entries:
        names, _, kinds = head.partition(" : ")
        fields = [n.strip() for n in names.split(",")]
        parts = [t.strip() for t in kinds.split(",")]
        # "float, int" types two fields one each; "float, optional" or "tuple of (name, value)" types them all
        types = parts if (len(parts) == len(fields) > 1 and "(" not in kinds and "optional" not in parts) \
            else [kinds.strip()] * len(fields)
        plain = re.sub(r":\w+:`~?(?:[\w.]+\.)?(\w+)`", r"\1", " ".join(text)).replace("``", "")
        m = re.search(r"(?<!e\.g)(?<!i\.e)(?<!eq)(?<!Fig)\.(\s|$)", plain)
        first = plain[: m.start() + 1] if m else plain
        for f, t in zip(fields, types):
            out[f] = (t, first)
    return out


def scenario_names() -> list[str]:
    return list(SCENARIOS)
