"""What moves the plant between two instants: the kinematic Fly-Crane or the dynamic one.

The plant node (:mod:`plant.node`) keeps the commands (which ``u`` is in force, until when)
and hands the physics one interval at a time. A physics object has a small interface:

    advance(t_s, u)      move from its time to ``t_s`` with ``u : ndarray, shape (9,)`` (m/s)
                         in force throughout; returns the events it saw, ``[(level, text)]``;
                         raises :class:`plant.model.KinematicsError` when it cannot follow
    q, p                 the configuration (9,) (rad, m) and robot positions (9,) (m) now
    truth_velocities(u)  the robot velocities (9,) (m/s) the truth reports: the commands ``u``
                         for the kinematic plant, the robots' real velocities for the dynamic one
    sample(h, t_s)       record the per-sample diagnostics of sample ``h`` at ``t_s``
    stats()              what it measured, a JSON-ready dict (``{}`` for the kinematic plant)

:class:`KinematicPhysics` (here) is the paper's plant (``p_dot = u``, exact: ``p`` moves on
straight lines and ``q`` follows by inverse kinematics).
:class:`plant.dynamic_plant.DynamicPhysics` is the model D2 of docs/dynamic.md; it lives apart so
that a kinematic run never imports the compiler its kernel uses.
"""

from __future__ import annotations

import numpy as np

from skytow.plant.model import FlyCrane


class KinematicPhysics:
    """The kinematic plant: exact for piecewise-constant robot velocities."""

    model_name = "kinematic"

    def __init__(self, model: FlyCrane, q0):
        self.model = model
        self.q = np.array(q0, dtype=float)
        self.p = model.positions(self.q)
        self.t_s = 0.0

    def truth_velocities(self, u: np.ndarray) -> np.ndarray:
        return u

    def advance(self, t_s: float, u: np.ndarray) -> list[tuple[str, str]]:
        if t_s > self.t_s and np.any(u):
            target = self.p + (t_s - self.t_s) * u
            self.q = self.model.inverse(target, self.q)
            self.p = target
        self.t_s = max(self.t_s, t_s)
        return []

    def sample(self, h: int, t_s: float) -> None:
        pass

    def warm_up(self) -> None:
        """Nothing to load (the dynamic plant's compiled kernel is; :meth:`PlantBehaviour.warm_up`)."""

    def stats(self) -> dict:
        return {}
