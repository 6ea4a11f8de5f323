"""The dynamic plant's parameters (``[plant]`` in a scenario; docs/dynamic.md): a light
module, with no numerical kernel behind it, so that reading a scenario or building a node
that drives the kinematic plant does not load the dynamic plant's compiler.

:class:`PlantParams` is what a scenario sets (``system.scenario.PlantConfig`` adds
``model``), :class:`DynamicParams` adds what no scenario sets and packs both into the
kernel's parameter array (``PAR_*``: the indices :mod:`plant.dynamic` reads).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# Standard gravity (m/s^2), the value plant.model uses.
GRAVITY_M_S2 = 9.81

# ArduPilot's position controller's default setpoint limits (AC_PosControl.h:
# POSCONTROL_ACCEL_NE_MSS = 1.0 m/s^2, POSCONTROL_JERK_NE_MSSS = 5.0 m/s^3); the jerk is ten times
# ArduPilot's, measured (docs/dynamic.md): at 5 m/s^3 the far offline run limit-cycles at |e| ~ 0.03,
# at 10 the online one loses its cables; at 50 both converge (the force loop follows it: w_n a = 20).
ACCEL_MAX_M_S2 = 1.0
JERK_MAX_M_S3 = 50.0
# The damper's ramp as a fraction of the mean static stretch m_L g / (6 k_c) (docs/dynamic.md).
RAMP_FRACTION_OF_STATIC_STRETCH = 0.25
# The tension-aware acceleration limit never goes below this fraction of accel_max_m_s2 (a
# configuration whose static tensions are already at the margin must still be left).
ACCEL_FLOOR_FRACTION = 0.05
# The shaping filter's time constant (s): a_wanted = (u - s) / tau, the acceleration following
# it with tau / 4 (critically damped: a double pole at 2 / tau = 400 rad/s).
SHAPING_TAU_S = 5e-3
TENSION_FEEDFORWARDS = ("static", "observer")
SATURATIONS = ("vertical-first", "box")

# The packed parameters of the kernel (a float array; the indices name its entries).
(PAR_ROBOT_MASS, PAR_LOAD_MASS, PAR_J1, PAR_J2, PAR_J3, PAR_STIFFNESS, PAR_DAMPING, PAR_RAMP,
 PAR_KP, PAR_KV, PAR_CAP, PAR_FMAX, PAR_FXY, PAR_FZMIN, PAR_GRAVITY, PAR_CABLE, PAR_PASSIVE,
 PAR_PASSIVE_FZ, PAR_OBSERVER, PAR_ACCEL_MAX, PAR_JERK_MAX, PAR_TENSION_MARGIN, PAR_SHAPING_TAU,
 PAR_STATIC_FF, PAR_VERTICAL_FIRST, PAR_ACCEL_FLOOR) = range(26)
N_PARAMS = 26


@dataclass(frozen=True)
class PlantParams:
    """The dynamic plant's parameters (``[plant]`` in a scenario; docs/dynamic.md).

    ``load_inertia_kg_m2`` None: a thin triangular plate, ``diag(m l^2/24, m l^2/24, m l^2/12)``;
    ``thrust_min_z_n`` None: ``0.1 m_L g``. ``speed_max_m_s`` None: no limit on a robot's
    commanded speed (else a longer command is cut to it, and counted). ``damping_ramp_m``
    None: a quarter of the mean static stretch ``m_L g / (6 k_c)``. ``accel_max_m_s2`` 0 (or
    None): no setpoint shaping (the held command reaches the force loop as a step, as before issue 23).
    ``tension_feedforward``: ``"static"`` the static load share at the current configuration,
    ``"observer"`` the measured cable forces through ``tension_observer_rad_s``.
    ``thrust_saturation``: ``"vertical-first"`` (the vertical thrust kept, the horizontal part
    scaled down along its direction) or ``"box"`` (each axis clipped, the vertical giving way).
    """

    robot_mass_kg: float = 1.145
    thrust_max_n: float = 20.06
    cable_stiffness_n_per_m: float = 1.0e4
    cable_damping_n_s_per_m: float = 20.0
    damping_ramp_m: float | None = None
    inner_loop_rad_s: float = 20.0
    inner_loop_damping: float = 1.0
    tracking_cap_m: float = 0.3
    step_s: float = 1.0e-4
    tension_warning_n: float = 0.5
    thrust_min_z_n: float | None = None
    speed_max_m_s: float | None = None
    tension_observer_rad_s: float = 20.0
    load_inertia_kg_m2: tuple[float, float, float] | None = None
    accel_max_m_s2: float | None = ACCEL_MAX_M_S2
    jerk_max_m_s3: float = JERK_MAX_M_S3
    tension_margin_n: float = 0.2
    tension_feedforward: str = "static"
    thrust_saturation: str = "vertical-first"


@dataclass(frozen=True)
class DynamicParams(PlantParams):
    """:class:`PlantParams` and what no scenario sets: gravity, and the oracles' passive
    robots (a constant thrust ``m_R g e3``, or 0)."""

    gravity_m_s2: float = GRAVITY_M_S2
    passive: bool = False

    def inertia(self, model) -> tuple[float, float, float]:
        if self.load_inertia_kg_m2 is not None:
            return tuple(float(x) for x in self.load_inertia_kg_m2)
        plate = model.load_mass_kg * model.edge_m**2 / 24.0
        return plate, plate, 2.0 * plate

    def thrust_min_z(self, model) -> float:
        if self.thrust_min_z_n is not None:
            return float(self.thrust_min_z_n)
        return 0.1 * model.load_mass_kg * self.gravity_m_s2

    def ramp_m(self, model) -> float:
        """The damper's ramp: ``damping_ramp_m``, or a quarter of the mean static stretch."""
        if self.damping_ramp_m is not None:
            return float(self.damping_ramp_m)
        # standard gravity, so that the oracles' weightless plant keeps its damper
        return RAMP_FRACTION_OF_STATIC_STRETCH * model.load_mass_kg * GRAVITY_M_S2 / (6 * self.cable_stiffness_n_per_m)

    @property
    def shaped(self) -> bool:
        return bool(self.accel_max_m_s2) and not self.passive

    def packed(self, model):
        """The kernel's parameter array (the ``PAR_*`` indices)."""
        import numpy as np

        par = np.zeros(N_PARAMS)
        j1, j2, j3 = self.inertia(model)
        w_n = self.inner_loop_rad_s
        par[[PAR_ROBOT_MASS, PAR_LOAD_MASS, PAR_J1, PAR_J2, PAR_J3]] = self.robot_mass_kg, model.load_mass_kg, j1, j2, j3
        par[[PAR_STIFFNESS, PAR_DAMPING, PAR_RAMP]] = \
            self.cable_stiffness_n_per_m, self.cable_damping_n_s_per_m, self.ramp_m(model)
        par[[PAR_KP, PAR_KV, PAR_CAP]] = w_n**2, 2 * self.inner_loop_damping * w_n, self.tracking_cap_m
        par[[PAR_FMAX, PAR_FXY, PAR_FZMIN]] = self.thrust_max_n, self.thrust_max_n / 3.0, self.thrust_min_z(model)
        par[[PAR_GRAVITY, PAR_CABLE]] = self.gravity_m_s2, model.cable_m
        par[PAR_PASSIVE] = 1.0 if self.passive else 0.0
        par[PAR_PASSIVE_FZ] = self.robot_mass_kg * self.gravity_m_s2
        par[PAR_OBSERVER] = self.tension_observer_rad_s
        par[PAR_ACCEL_MAX] = self.accel_max_m_s2 if self.shaped else 0.0
        par[PAR_JERK_MAX] = self.jerk_max_m_s3 if math.isfinite(self.jerk_max_m_s3) else 1e300
        par[PAR_TENSION_MARGIN] = self.tension_margin_n
        par[PAR_SHAPING_TAU] = SHAPING_TAU_S
        par[PAR_STATIC_FF] = 1.0 if self.tension_feedforward == "static" else 0.0
        par[PAR_VERTICAL_FIRST] = 1.0 if self.thrust_saturation == "vertical-first" else 0.0
        par[PAR_ACCEL_FLOOR] = ACCEL_FLOOR_FRACTION * (self.accel_max_m_s2 or 0.0)
        return par
