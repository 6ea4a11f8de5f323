"""The cross-check model D1 (docs/dynamic.md): every cable rigid and taut, reduced coordinates.

``M(q) qdd + c(q, qd) + G(q) = A_q^T f``, with

    M = blkdiag(0_3, m_L I_3, W^T J_L W) + m_R A_q^T A_q
    G = m_L g e_z (the z row) + m_R g A_q^T [e3; e3; e3]
    c = m_R A_q^T (dA_q qd) + W^T (J_L dW dTheta + omega_B x J_L omega_B)   (rotational rows)

``omega_B = W dTheta`` for ``R = Rz(psi) Ry(theta) Rx(phi)``. The robots' thrusts ``f`` (9,)
come from the caller. The tensions follow from each robot's balance,
``sum_{j in i} t_j u_j = f_i - m_R g e3 - m_R (A_i qdd + dA_i qd)`` (3x2 least squares); a
negative one means D1 no longer holds (the cable would go slack), and :meth:`TautModel.step`
flags it. It shares nothing with :mod:`plant.dynamic` but the geometry of :class:`FlyCrane`
(its public ``positions`` and ``jacobian``): the tests hold the two models together as the
cables of D2 stiffen.
"""

from __future__ import annotations

import math

import numpy as np

from skytow.plant.model import GRAVITY_M_S2, FlyCrane, rotation_matrix

# Central differences of A_q along qd (m per unit of q): dA qd to about 1e-10.
DIRECTIONAL_STEP = 1e-6
CABLES_OF_ROBOT = ((0, 1), (2, 3), (4, 5))
VERTICES_OF_ROBOT = ((0, 1), (1, 2), (2, 0))


def euler_rate_matrix(phi: float, theta: float) -> np.ndarray:
    """``W`` (3, 3) with ``omega_B = W [dphi, dtheta, dpsi]``."""
    sf, cf, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
    return np.array([[1.0, 0.0, -st], [0.0, cf, sf * ct], [0.0, -sf, cf * ct]])


def euler_rate_matrix_dot(phi: float, theta: float, dphi: float, dtheta: float) -> np.ndarray:
    sf, cf, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
    return np.array([[0.0, 0.0, -ct * dtheta],
                     [0.0, -sf * dphi, cf * ct * dphi - sf * st * dtheta],
                     [0.0, -cf * dphi, -sf * ct * dphi - cf * st * dtheta]])


class TautModel:
    """D1 for a :class:`FlyCrane` with robots of ``robot_mass_kg`` and a platform of principal
    inertia ``inertia_kg_m2`` (3,)."""

    def __init__(self, model: FlyCrane, *, robot_mass_kg: float, inertia_kg_m2, gravity_m_s2: float = GRAVITY_M_S2):
        self.model, self.m_r, self.g = model, robot_mass_kg, gravity_m_s2
        self.inertia = np.diag(np.asarray(inertia_kg_m2, dtype=float))

    def _a_dot_qd(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        h = DIRECTIONAL_STEP
        return (self.model.jacobian(q + h * qd) - self.model.jacobian(q - h * qd)) @ qd / (2 * h)

    def accelerations(self, q, qd, f) -> tuple[np.ndarray, np.ndarray, float]:
        """``qdd`` (9,), the tensions (6,) (N) and the least-squares residual (N)."""
        q, qd, f = (np.asarray(x, dtype=float) for x in (q, qd, f))
        jac = self.model.jacobian(q)
        w = euler_rate_matrix(q[6], q[7])
        w_dot = euler_rate_matrix_dot(q[6], q[7], qd[6], qd[7])
        omega = w @ qd[6:9]
        a_dot_qd = self._a_dot_qd(q, qd)
        mass = self.m_r * jac.T @ jac
        mass[3:6, 3:6] += self.model.load_mass_kg * np.eye(3)
        mass[6:9, 6:9] += w.T @ self.inertia @ w
        bias = self.m_r * jac.T @ a_dot_qd
        bias[6:9] += w.T @ (self.inertia @ w_dot @ qd[6:9] + np.cross(omega, self.inertia @ omega))
        gravity = self.m_r * self.g * jac.T @ np.tile([0.0, 0.0, 1.0], 3)
        gravity[5] += self.model.load_mass_kg * self.g
        qdd = np.linalg.solve(mass, jac.T @ f - bias - gravity)
        tensions, residual = self._tensions(q, f, jac @ qdd + a_dot_qd)
        return qdd, tensions, residual

    def _tensions(self, q, f, robot_acc) -> tuple[np.ndarray, float]:
        model = self.model
        rotation = rotation_matrix(q[6], q[7], q[8])
        robots = model.positions(q).reshape(3, 3)
        vertices = q[3:6] + model.vertices_b @ rotation.T
        tensions, residual = np.zeros(6), 0.0
        for i in range(3):
            directions = np.stack([robots[i] - vertices[k] for k in VERTICES_OF_ROBOT[i]], axis=1)
            directions /= np.linalg.norm(directions, axis=0)
            pull = f[3 * i:3 * i + 3] - self.m_r * (self.g * np.array([0.0, 0.0, 1.0]) + robot_acc[3 * i:3 * i + 3])
            solution, *_ = np.linalg.lstsq(directions, pull, rcond=None)
            tensions[list(CABLES_OF_ROBOT[i])] = solution
            residual = max(residual, float(np.linalg.norm(directions @ solution - pull)))
        return tensions, residual

    def step(self, q, qd, f, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """One RK4 step of ``dt_s`` with the thrusts ``f`` held; returns ``q``, ``qd``, the
        tensions at the start and whether one of them was negative (D1 no longer holds)."""
        def derivative(state):
            qdd, _, _ = self.accelerations(state[:9], state[9:], f)
            return np.concatenate([state[9:], qdd])

        state = np.concatenate([q, qd])
        _, tensions, _ = self.accelerations(q, qd, f)
        k1 = derivative(state)
        k2 = derivative(state + 0.5 * dt_s * k1)
        k3 = derivative(state + 0.5 * dt_s * k2)
        k4 = derivative(state + dt_s * k3)
        state = state + dt_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return state[:9], state[9:], tensions, bool(np.min(tensions) < 0)
