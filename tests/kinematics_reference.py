"""The slow, obvious kinematics and statics the tests hold the model's kernels to: the
rotation as the product of its three elementary rotations and their derivatives, ``h(q)`` and
``A_q`` from those matrices multiplied out, and the cable tensions one cable at a time.

Nothing here is fast or shipped; it is written the way MODEL.md reads."""

from __future__ import annotations

import numpy as np

from skytow.plant.model import GRAVITY_M_S2, FlyCrane, N_COORDS, N_ROBOTS


def rotation_and_derivatives(phi, theta, psi) -> tuple[np.ndarray, np.ndarray]:
    """``R = Rz(psi) Ry(theta) Rx(phi)`` and ``[dR/dphi, dR/dtheta, dR/dpsi]``.

    Angles are scalars or arrays of shape (M,); returns ``R`` of shape (..., 3, 3) and the
    derivatives of shape (..., 3, 3, 3) with the angle index first after the batch axes.
    """
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    zero, one = np.zeros_like(cf), np.ones_like(cf)

    def mat(rows):
        return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)

    rx = mat([[one, zero, zero], [zero, cf, -sf], [zero, sf, cf]])
    ry = mat([[ct, zero, st], [zero, one, zero], [-st, zero, ct]])
    rz = mat([[cp, -sp, zero], [sp, cp, zero], [zero, zero, one]])
    drx = mat([[zero, zero, zero], [zero, -sf, -cf], [zero, cf, -sf]])
    dry = mat([[-st, zero, ct], [zero, zero, zero], [-ct, zero, -st]])
    drz = mat([[-sp, -cp, zero], [cp, -sp, zero], [zero, zero, zero]])
    rzy = rz @ ry
    rotation = rzy @ rx
    derivatives = np.stack([rzy @ drx, rz @ dry @ rx, drz @ ry @ rx], axis=-3)
    return rotation, derivatives


def anchors_b(model: FlyCrane, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``s_i(alpha_i)`` and ``ds_i/dalpha_i`` in B, shapes (..., 3, 3) (robot, xyz)."""
    ca, sa = np.cos(alpha)[..., None], np.sin(alpha)[..., None]
    e_z = np.array([0.0, 0.0, 1.0])
    s = model.midpoints_b + model.radius_m * (ca * model.normals_b + sa * e_z)
    ds = model.radius_m * (-sa * model.normals_b + ca * e_z)
    return s, ds


def positions_and_jacobian(model: FlyCrane, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``h(q)`` and ``A_q`` with the rotation matrices and their derivatives multiplied out.
    ``q`` (M, 9); shapes (M, 9), (M, 9, 9)."""
    m = q.shape[0]
    rotation, d_rotation = rotation_and_derivatives(q[:, 6], q[:, 7], q[:, 8])
    s, ds = anchors_b(model, q[:, :3])
    p = q[:, None, 3:6] + np.einsum("mab,mib->mia", rotation, s)
    jac = np.zeros((m, N_ROBOTS, 3, N_COORDS))
    d_alpha = np.einsum("mab,mib->mia", rotation, ds)
    for i in range(N_ROBOTS):
        jac[:, i, :, i] = d_alpha[:, i]
    jac[:, :, :, 3:6] = np.eye(3)
    jac[:, :, :, 6:9] = np.einsum("mkab,mib->miak", d_rotation, s)
    return p.reshape(m, N_COORDS), jac.reshape(m, N_COORDS, N_COORDS)


def cable_tensions(model: FlyCrane, q: np.ndarray) -> np.ndarray:
    """The six static tensions one cable at a time, as the statics read."""
    q = np.asarray(q, dtype=float)
    rotation, _ = rotation_and_derivatives(q[6], q[7], q[8])
    robots = positions_and_jacobian(model, q[None])[0].reshape(N_ROBOTS, 3)
    arms = model.vertices_b @ rotation.T
    wrench = np.zeros((6, 6))
    for i in range(N_ROBOTS):
        for j, vertex in enumerate((i, (i + 1) % N_ROBOTS)):
            direction = robots[i] - (q[3:6] + arms[vertex])
            direction /= np.linalg.norm(direction)
            column = 2 * i + j
            wrench[:3, column] = direction
            wrench[3:, column] = np.cross(arms[vertex], direction)
    return np.linalg.solve(wrench, [0.0, 0.0, model.load_mass_kg * GRAVITY_M_S2, 0.0, 0.0, 0.0])
