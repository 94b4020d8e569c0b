"""The paper's two examples: two-mass-spring-damper (Sect. 5.1) and inertia-wheel pendulum (Sect. 5.2)."""

from .inertia_wheel import inertia_wheel_design as inertia_wheel_design
from .inertia_wheel import inertia_wheel_pendulum as inertia_wheel_pendulum
from .inertia_wheel import max_tube_width as max_tube_width
from .inertia_wheel import paper_disturbance as paper_disturbance
from .two_mass import two_mass_design as two_mass_design
from .two_mass import two_mass_spring_damper as two_mass_spring_damper
