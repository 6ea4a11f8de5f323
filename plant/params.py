"""The dynamic plant's parameters a scenario may set (``[plant]``; docs/dynamic.md): a light
module, so that reading a scenario does not load the dynamic plant's compiled kernel."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PlantParams:
    """The dynamic plant's parameters (``[plant]`` in a scenario; docs/dynamic.md).

    ``load_inertia_kg_m2`` None: a thin triangular plate, ``diag(m l^2/24, m l^2/24, m l^2/12)``;
    ``thrust_min_z_n`` None: ``0.1 m_L g`` (docs/dynamic.md). ``speed_max_m_s`` None: no
    limit on a robot's commanded speed (else a longer command is cut to it, and counted).
    """

    robot_mass_kg: float = 1.145
    thrust_max_n: float = 20.06
    cable_stiffness_n_per_m: float = 1.0e4
    cable_damping_n_s_per_m: float = 20.0
    damping_ramp_m: float = 1.0e-4
    inner_loop_rad_s: float = 20.0
    inner_loop_damping: float = 1.0
    tracking_cap_m: float = 0.3
    step_s: float = 1.0e-4
    tension_warning_n: float = 0.5
    thrust_min_z_n: float | None = None
    speed_max_m_s: float | None = None
    tension_observer_rad_s: float = 20.0
    load_inertia_kg_m2: tuple[float, float, float] | None = None
