"""The Fly-Crane as a :class:`plant.system.System`: the paper's system (docs/MODEL.md), a thin
wrapper around :class:`plant.model.FlyCrane` that changes none of its numbers (its kinematics,
inverse kinematics, tensions and the laws' own rows are the model's own functions)."""

from __future__ import annotations

import math

import numpy as np

from skytow.plant.model import FlyCrane, robot_position_and_rows
from skytow.plant.system import Coordinate, System

_PI = math.pi


class FlyCraneSystem(System):
    kind = "flycrane"
    coordinates = (
        Coordinate("alpha_1", "rad", _PI), Coordinate("alpha_2", "rad", _PI), Coordinate("alpha_3", "rad", _PI),
        Coordinate("x", "m", 1.0e3), Coordinate("y", "m", 1.0e3), Coordinate("z", "m", 1.0e3),
        Coordinate("phi", "rad", 2 * _PI), Coordinate("theta", "rad", _PI / 2, strict=True),
        Coordinate("psi", "rad", 2 * _PI),
    )
    agents = (1, 2, 3)
    rows_per_agent = 3
    p_name = "robot position"
    # What only the Fly-Crane has (plant.system.System's capabilities): the dynamic plant, the
    # paths, the ROS 2 bridge's topics; its traces keep their bytes (no p: it is h(q)).
    dynamic_plant = True
    paths = True
    ros2_bridge = True
    trace_keeps_p = False

    def __init__(self, crane: FlyCrane | None = None):
        self.crane = crane if crane is not None else FlyCrane()

    @classmethod
    def from_config(cls, *, edge_m: float = 1.0, cable_m: float = 1.5, load_mass_kg: float = 1.0, **_unused):
        return cls(FlyCrane(edge_m=edge_m, cable_m=cable_m, load_mass_kg=load_mass_kg))

    @property
    def model(self) -> FlyCrane:
        return self.crane

    @property
    def mu_kernel(self) -> FlyCrane:
        return self.crane

    def reference_from(self, alpha_deg, load) -> np.ndarray:
        return np.concatenate([np.deg2rad(alpha_deg), load])

    def positions_and_jacobian_single(self, q, *, with_jacobian: bool = True):
        return self.crane.positions_and_jacobian_single(q, with_jacobian=with_jacobian)

    def agent_position_and_rows(self, q, agent: int):
        return robot_position_and_rows(self.crane, np.asarray(q, dtype=float), agent)

    def sigma_min(self, q) -> float:
        return self.crane.sigma_min(q)

    def forward(self, p, q_near) -> np.ndarray:
        return self.crane.inverse(p, q_near)

    def cable_tensions(self, q, p=None) -> np.ndarray:
        return self.crane.cable_tensions(q)

    def q_ref_default(self) -> np.ndarray:
        return np.concatenate([np.deg2rad([75.0, 75.0, 75.0]), [0.5, 0.5, 0.0, 0.0, 0.0, 0.0]])

    def drawing(self, q, p) -> dict:
        from skytow.plant.model import rotation_matrix

        q, p = np.asarray(q, dtype=float), np.asarray(p, dtype=float)
        vertices = q[3:6] + self.crane.vertices_b @ rotation_matrix(*q[6:9]).T
        robots = p.reshape(3, 3)
        cables = [(robots[i], vertices[(i + j) % 3]) for i in range(3) for j in (0, 1)]
        edges = [(vertices[k], vertices[(k + 1) % 3]) for k in range(3)]
        return {"points": robots, "segments": np.array(cables + edges)}
