"""A six-cable spatial parallel robot (a CDPR, n = m = 6) as a :class:`plant.system.System`.

Geometry (m, world z up; docs/systems.md): anchor ``a_i`` on the frame at radius 2.0 and height
3.0, at angles -15, 15, 105, 135, 225, 255 deg; platform point ``b_i`` in the platform's body frame
at radius 0.25 in its plane z = 0, at angles -45, 45, 75, 165, 195, 285 deg; cable i joins ``a_i``
to ``b_i``. ``q = (x, y, z, phi, theta, psi)`` (m, rad), ``R = Rz(psi) Ry(theta) Rx(phi)`` as in
docs/MODEL.md, and ``p_i = l_i(q) = |a_i - (x + R b_i)|``: each winch is an agent that commands
its cable's rate of change of length ``u_i = dl_i/dt`` from its own row of ``A_q``.

With ``d_i = x + R b_i - a_i``, ``l_i = |d_i|`` and ``n_i = d_i / l_i``, row i of ``A_q`` is
``[n_i, n_i . (R e_x x w_i), n_i . ((-sin psi, cos psi, 0) x w_i), n_i . (e_z x w_i)]`` with
``w_i = R b_i`` (the angle columns of docs/MODEL.md). The kinematic plant is the inverse of
``h`` continued from the last configuration (:class:`plant.system.SquareContinuation`). The
cables pull only: the static tensions solve ``sum t_i (-n_i) = (0, 0, m g)`` and
``sum w_i x t_i (-n_i) = 0`` (the platform's centre of mass at its origin).
"""

from __future__ import annotations

import math

import numpy as np

from skytow.plant.model import GRAVITY_M_S2, rotation_entries
from skytow.plant.system import Coordinate, SquareContinuation, System

ANCHOR_RADIUS_M, ANCHOR_HEIGHT_M = 2.0, 3.0
ANCHOR_ANGLES_DEG = (-15.0, 15.0, 105.0, 135.0, 225.0, 255.0)
PLATFORM_RADIUS_M = 0.25
PLATFORM_ANGLES_DEG = (-45.0, 45.0, 75.0, 165.0, 195.0, 285.0)
Q_REF = (0.0, 0.0, 1.5, 0.0, 0.0, 0.0)
MASS_KG = 2.0


def _ring(radius: float, angles_deg, z: float) -> np.ndarray:
    angles = np.deg2rad(angles_deg)
    return np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(len(angles), z)], axis=1)


def _cross(a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``np.cross(a, w)`` for ``a`` (3,) and ``w`` (k, 3): the same products and differences in the
    same order, so the same bits, at under half its cost on these small arrays (the plant and every
    agent evaluate ``A_q`` each period)."""
    out = np.empty_like(w)
    out[:, 0] = a[1] * w[:, 2] - a[2] * w[:, 1]
    out[:, 1] = a[2] * w[:, 0] - a[0] * w[:, 2]
    out[:, 2] = a[0] * w[:, 1] - a[1] * w[:, 0]
    return out


class Cdpr6(SquareContinuation, System):
    kind = "cdpr6"
    coordinates = (
        Coordinate("x", "m", 1.0e3), Coordinate("y", "m", 1.0e3), Coordinate("z", "m", 1.0e3),
        Coordinate("phi", "rad", 2 * math.pi), Coordinate("theta", "rad", math.pi / 2, strict=True),
        Coordinate("psi", "rad", 2 * math.pi),
    )
    agents = (1, 2, 3, 4, 5, 6)
    rows_per_agent = 1
    p_name = "cable length"

    def __init__(self, *, mass_kg: float = MASS_KG):
        if not (math.isfinite(mass_kg) and mass_kg > 0):
            raise ValueError(f"cdpr6 mass: expected a positive number of kg, got {mass_kg!r}")
        self.mass_kg = float(mass_kg)
        self.anchors = _ring(ANCHOR_RADIUS_M, ANCHOR_ANGLES_DEG, ANCHOR_HEIGHT_M)
        self.points_b = _ring(PLATFORM_RADIUS_M, PLATFORM_ANGLES_DEG, 0.0)

    @classmethod
    def from_config(cls, *, load_mass_kg: float = MASS_KG, **_unused):
        return cls(mass_kg=load_mass_kg)

    def q_ref_default(self) -> np.ndarray:
        return np.array(Q_REF)

    def _rotation(self, q):
        phi, theta, psi = float(q[3]), float(q[4]), float(q[5])
        r = np.array(rotation_entries(math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta),
                                      math.cos(psi), math.sin(psi))).reshape(3, 3)
        return r, psi

    def positions_and_jacobian_single(self, q, *, with_jacobian: bool = True):
        q = np.asarray(q, dtype=float)
        r, psi = self._rotation(q)
        w = self.points_b @ r.T  # (6, 3): R b_i
        d = q[:3] + w - self.anchors
        lengths = np.sqrt(np.einsum("ij,ij->i", d, d))
        if not with_jacobian:
            return lengths, None
        n = d / lengths[:, None]
        jac = np.empty((6, 6))
        jac[:, :3] = n
        axes = (r[:, 0], np.array([-math.sin(psi), math.cos(psi), 0.0]), np.array([0.0, 0.0, 1.0]))
        for k, axis in enumerate(axes):
            jac[:, 3 + k] = np.einsum("ij,ij->i", n, _cross(axis, w))
        return lengths, jac

    def positions_and_jacobian_batch(self, q: np.ndarray, *, with_jacobian: bool = True):
        """``h`` (M, 6) and ``A_q`` (M, 6, 6) for ``q`` of shape (M, 6) (the gain design's batch)."""
        q = np.asarray(q, dtype=float)
        c, s = np.cos(q[:, 3:]), np.sin(q[:, 3:])
        r = np.stack(rotation_entries(c[:, 0], s[:, 0], c[:, 1], s[:, 1], c[:, 2], s[:, 2]), axis=-1).reshape(-1, 3, 3)
        w = np.einsum("mab,ib->mia", r, self.points_b)
        d = q[:, None, :3] + w - self.anchors
        lengths = np.linalg.norm(d, axis=2)
        if not with_jacobian:
            return lengths, None
        n = d / lengths[..., None]
        zeros, ones = np.zeros(len(q)), np.ones(len(q))
        axes = (r[:, :, 0], np.stack([-s[:, 2], c[:, 2], zeros], axis=1), np.stack([zeros, zeros, ones], axis=1))
        jac = np.empty((len(q), 6, 6))
        jac[:, :, :3] = n
        for k, axis in enumerate(axes):
            jac[:, :, 3 + k] = np.einsum("mij,mij->mi", n, np.cross(axis[:, None, :], w))
        return lengths, jac

    def cable_tensions(self, q, p=None) -> np.ndarray:
        """The six static tensions (N) at ``q`` (the platform at rest, the winches holding)."""
        q = self.vector("q", q, 6)
        r, _ = self._rotation(q)
        w = self.points_b @ r.T
        d = q[:3] + w - self.anchors
        pull = -d / np.linalg.norm(d, axis=1)[:, None]  # the force direction of each cable on the platform
        wrench = np.vstack([pull.T, np.cross(w, pull).T])
        return np.linalg.solve(wrench, np.array([0.0, 0.0, self.mass_kg * GRAVITY_M_S2, 0.0, 0.0, 0.0]))

    def check(self, q) -> str | None:
        reason = super().check(q)
        if reason is None and float(np.asarray(q, dtype=float)[2]) >= ANCHOR_HEIGHT_M:
            return f"q z = {float(q[2])!r} m: the platform must hang below the anchors (z < {ANCHOR_HEIGHT_M} m)"
        return reason

    def drawing(self, q, p) -> dict:
        q = np.asarray(q, dtype=float)
        r, _ = self._rotation(q)
        points = q[:3] + self.points_b @ r.T
        cables = np.stack([self.anchors, points], axis=1)
        rim = np.stack([points, np.roll(points, -1, axis=0)], axis=1)
        return {"points": np.vstack([self.anchors, points]), "segments": np.concatenate([cables, rim])}
