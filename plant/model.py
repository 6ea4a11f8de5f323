"""The Fly-Crane: three point robots carrying a rigid triangle on six cables.

This module is the reference implementation of ``MODEL.md``: the kinematics ``p = h(q)`` (1),
the analytic Jacobian ``A_q`` (2)-(3) with its star structure, inverse kinematics continued
from a nearby configuration, and the static cable tensions.

Conventions (one place, used everywhere):

- ``q : ndarray, shape (9,)`` is ``[alpha_1, alpha_2, alpha_3, x, y, z, phi, theta, psi]``
  (rad, m), roll-pitch-yaw with ``R = Rz(psi) Ry(theta) Rx(phi)``.
- ``p : ndarray, shape (9,)`` is ``[p_1; p_2; p_3]``, each robot's position in the world (m).
- The kinematics is written twice, once per shape of input: the scalar kernel
  :func:`flat_kinematics` (one ``q``, plain floats) and the batched kernel
  :func:`star_kinematics` (``q`` of shape (9, M), batch axis last). The rotation is written
  once, :func:`rotation_entries`, for both. The methods on :class:`FlyCrane` are built on
  them; ``positions_batch`` and ``positions_and_jacobian_batch`` take ``q`` of shape (M, 9)
  and return a leading ``M`` axis.

Numerical failures that the world can cause (an inverse kinematics that does not converge
near a singularity) raise :class:`KinematicsError`, whose message says where and why.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import math

import numpy as np

GRAVITY_M_S2 = 9.81
N_ROBOTS = 3
N_COORDS = 9
VERTEX_ANGLES_DEG = (90.0, 210.0, 330.0)

# Newton's method on h(q) = p: the residual is in metres; 1e-12 m is far below any
# physical meaning and a few ulps above what float64 reaches for |p| ~ 1 m.
IK_TOLERANCE_M = 1e-12
IK_MAX_ITERATIONS = 30
# Continuation along a straight robot path: the largest change of any one coordinate of p
# per Newton solve. Small enough that Newton from the previous point stays on the branch.
IK_CONTINUATION_STEP_M = 0.05
# The largest change of any coordinate of q (rad or m) one continuation step may make. On the
# branch it is about |dp| / sigma_min(A_q), below 1 wherever sigma_min > 0.15; a larger jump
# means Newton left the branch (near a singularity) and the answer is not the continuation.
IK_MAX_JUMP = 1.0


class ModelShapeError(ValueError):
    """An array argument with the wrong shape or non-finite entries."""


class KinematicsError(ArithmeticError):
    """Inverse kinematics failed: no convergence, or a singular Jacobian on the way."""


# What tells the branches of h^-1 apart (docs/MODEL.md, "Inverse kinematics"): a continuation
# stays on one branch only while neither changes sign. det A_q is zero on the singular
# surfaces between branches (alpha ~ 101.8 deg for equal angles and a level platform);
# cos(phi) cos(theta), the vertical component of the load's own up axis, is zero where the
# load stands on its edge and negative once it has turned over (the straight robot path from
# q^r to h(q^r + 1.2 in alpha_1) ends there, with phi = -2.72 rad, on no singularity).
BRANCH_QUANTITIES = ("det A_q", "cos(phi) cos(theta)")


class BranchError(KinematicsError):
    """A continuation that would leave the branch of ``h^-1`` it started on.

    Attributes: ``quantity`` (one of :data:`BRANCH_QUANTITIES`), ``before`` and ``after`` (its
    values on the two sides of the step), ``robot`` (1..3, the robot whose motion drives the
    continuation: the one that moves farthest), ``step`` and ``steps``.
    """

    def __init__(self, message: str, *, quantity: str, before: float, after: float, robot: int,
                 step: int, steps: int):
        super().__init__(message)
        self.quantity, self.before, self.after = quantity, before, after
        self.robot, self.step, self.steps = robot, step, steps


try:  # numpy's gufunc behind np.linalg.det, without the Python wrapper's checks: the same bits
    from numpy.linalg._umath_linalg import det as _determinant
except ImportError:  # pragma: no cover - other numpy layouts
    _determinant = np.linalg.det


def branch_signature(q: np.ndarray, jacobian: np.ndarray) -> tuple[float, float]:
    """``(det A_q, cos(phi) cos(theta))`` at ``q`` given ``A_q``: their signs name the branch."""
    return float(_determinant(jacobian)), branch_signature_angles(q)


def branch_signature_angles(q: np.ndarray) -> float:
    """``cos(phi) cos(theta)`` at ``q``: the second entry of :func:`branch_signature`."""
    return math.cos(float(q[6])) * math.cos(float(q[7]))


def max_abs(values) -> float:
    """``max |v|`` over plain floats (a list), NaN if any is NaN: ``float(np.max(np.abs(v)))``
    without numpy's per-call cost (for a 9-vector, most of it)."""
    largest = 0.0
    for value in values:
        size = abs(value)
        if not size <= largest:
            if size != size:
                return size
            largest = size
    return largest


def newton_solve(positions_and_jacobian, p: np.ndarray, q0: np.ndarray, *, context: str = "",
                 name: str = "inverse kinematics", at_start: tuple | None = None) -> np.ndarray:
    """Newton's method for ``h(q) = p`` from ``q0`` (no continuation), ``h`` and ``A_q`` from
    ``positions_and_jacobian(q, with_jacobian=...)``; :class:`KinematicsError` names ``name``
    and ``context`` when the Jacobian is singular or it does not converge. The Fly-Crane's
    (:meth:`FlyCrane.newton`) and every square system's (:class:`plant.system.SquareContinuation`).
    ``at_start``, if given, is ``positions_and_jacobian(q0)`` already evaluated (a continuation
    has it from its branch check): the first iteration uses it instead of evaluating again."""
    q = np.array(q0, dtype=float)
    for iteration in range(IK_MAX_ITERATIONS):
        position, jac = at_start if iteration == 0 and at_start is not None else positions_and_jacobian(q)
        residual = position - p
        converged = max_abs(residual.tolist()) <= IK_TOLERANCE_M
        try:
            q -= np.linalg.solve(jac, residual)
        except np.linalg.LinAlgError as error:
            raise KinematicsError(f"{name} ({context}): singular Jacobian at q={q.tolist()}") from error
        if converged:
            # One more step after convergence polishes q to rounding level, so that
            # motions far below the tolerance (the last samples of a converging run)
            # still move q instead of stalling at the tolerance.
            return q
    position = positions_and_jacobian(q, with_jacobian=False)[0]
    raise KinematicsError(
        f"{name} ({context}) did not converge in {IK_MAX_ITERATIONS} Newton "
        f"iterations: residual {np.max(np.abs(position - p)):.3g} m at q={q.tolist()}; "
        "the target is probably near a singularity or out of reach"
    )


def leaving_robot(p_from: np.ndarray, p_to: np.ndarray) -> int:
    """The robot (1..3) that moves farthest from ``p_from`` to ``p_to`` (shape (9,))."""
    moves = np.abs(np.asarray(p_to, dtype=float) - np.asarray(p_from, dtype=float)).reshape(N_ROBOTS, 3)
    return int(np.argmax(np.max(moves, axis=1))) + 1


def check_branch(start: tuple[float, float], now: tuple[float, float], *, robot: int, step: int, steps: int,
                 context: str) -> None:
    """Raise :class:`BranchError` if ``now``'s branch signature has a sign ``start``'s has not."""
    for quantity, before, after in zip(BRANCH_QUANTITIES, start, now):
        if (before > 0.0) != (after > 0.0):
            where = ("across a singular surface" if quantity == "det A_q" else "the load turning over")
            raise BranchError(
                f"inverse kinematics ({context}): robot {robot}'s path leaves the branch it started on, "
                f"{where}: {quantity} changes sign ({before:.3g} -> {after:.3g}); refused, the robots' "
                "motion would put the load on another branch of h^-1",
                quantity=quantity, before=before, after=after, robot=robot, step=step, steps=steps)


def _as_vector(name: str, value, length: int = N_COORDS) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (length,):
        raise ModelShapeError(f"{name}: expected shape ({length},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ModelShapeError(f"{name}: expected finite numbers, got {array.tolist()}")
    return array


def rotation_entries(cf, sf, ct, st, cp, sp) -> tuple:
    """The nine entries of ``R = Rz(psi) Ry(theta) Rx(phi)``, row-major, from the cosines and
    sines of ``phi``, ``theta`` and ``psi``: the one place the rotation is written. Plain
    floats give floats (the scalar kernel), arrays give arrays (the batched kernel)."""
    cpt, spt = cp * st, sp * st
    return (cp * ct, cpt * sf - sp * cf, cpt * cf + sp * sf,
            sp * ct, spt * sf + cp * cf, spt * cf - cp * sf,
            -st, ct * sf, ct * cf)


def rotation_matrix(phi, theta, psi) -> np.ndarray:
    """``R = Rz(psi) Ry(theta) Rx(phi)``: shape (3, 3) for one attitude, (..., 3, 3) for
    angles that are arrays of one shape."""
    if all(np.ndim(angle) == 0 for angle in (phi, theta, psi)):
        phi, theta, psi = float(phi), float(theta), float(psi)
        entries = rotation_entries(math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta),
                                   math.cos(psi), math.sin(psi))
        return np.array(entries).reshape(3, 3)
    angles = np.broadcast_arrays(*(np.asarray(angle, dtype=float) for angle in (phi, theta, psi)))
    entries = rotation_entries(*(f(angle) for angle in angles for f in (np.cos, np.sin)))
    return np.stack(np.broadcast_arrays(*entries), axis=-1).reshape(angles[0].shape + (3, 3))


@dataclass(frozen=True)
class FlyCrane:
    """Geometry of the platform and cables (MODEL.md, "Geometry").

    Parameters
    ----------
    edge_m : float
        Edge length ``l`` of the equilateral platform.
    cable_m : float
        Length ``L`` of each of the six cables.
    load_mass_kg : float
        Platform mass ``m_L``, used only for the cable tensions.
    """

    edge_m: float = 1.0
    cable_m: float = 1.5
    load_mass_kg: float = 1.0
    vertices_b: np.ndarray = field(init=False, repr=False)
    midpoints_b: np.ndarray = field(init=False, repr=False)
    normals_b: np.ndarray = field(init=False, repr=False)
    radius_m: float = field(init=False)
    _planar: tuple = field(init=False, repr=False)
    _planar_columns: np.ndarray = field(init=False, repr=False)
    _vertices_xy: tuple = field(init=False, repr=False)
    # The robots, 1-based: each an agent owning three rows of A_q (not a field: the
    # kinematics object's name for them, as every system's, plant.system).
    agents = tuple(range(1, N_ROBOTS + 1))

    def __post_init__(self):
        for name in ("edge_m", "cable_m", "load_mass_kg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"FlyCrane.{name}: expected a positive number, got {value!r}")
        if self.cable_m <= self.edge_m / 2:
            raise ValueError(
                f"FlyCrane.cable_m: a cable of {self.cable_m} m cannot reach both ends of a "
                f"{self.edge_m} m edge; use cable_m > edge_m / 2"
            )
        angles = np.deg2rad(VERTEX_ANGLES_DEG)
        vertices = (self.edge_m / np.sqrt(3.0)) * np.stack(
            [np.cos(angles), np.sin(angles), np.zeros(3)], axis=1
        )
        midpoints = 0.5 * (vertices + np.roll(vertices, -1, axis=0))
        normals = midpoints / np.linalg.norm(midpoints, axis=1, keepdims=True)
        object.__setattr__(self, "vertices_b", vertices)
        object.__setattr__(self, "midpoints_b", midpoints)
        object.__setattr__(self, "normals_b", normals)
        object.__setattr__(self, "radius_m", float(np.sqrt(self.cable_m**2 - (self.edge_m / 2) ** 2)))
        planar = tuple((float(c[0]), float(c[1]), float(n[0]), float(n[1])) for c, n in zip(midpoints, normals))
        object.__setattr__(self, "_planar", planar)
        # Robot i's c_i (x, y) and d n_i (x, y) as four (3, 1) columns, for broadcasting over
        # the batch axis of the batched kernel.
        columns = np.array(planar).T[:, :, None]
        columns.flags.writeable = False
        object.__setattr__(self, "_planar_columns", columns)
        object.__setattr__(self, "_vertices_xy", tuple((float(v[0]), float(v[1])) for v in vertices))

    # -- forward kinematics ------------------------------------------------------------
    def positions_batch(self, q: np.ndarray) -> np.ndarray:
        """``h(q)`` for ``q`` of shape (M, 9); returns ``p`` of shape (M, 9)."""
        return self.positions_and_jacobian_batch(q, with_jacobian=False)[0]

    def positions_and_jacobian_batch(self, q: np.ndarray, *, with_jacobian: bool = True):
        """``h(q)`` and ``A_q`` for ``q`` of shape (M, 9): shapes (M, 9) and (M, 9, 9).

        The batched kernel (:func:`star_kinematics`, batch axis last) with the dense Jacobian
        assembled from its star blocks, for callers that want one row per configuration.
        """
        p, blocks = star_kinematics(self, np.ascontiguousarray(np.asarray(q, dtype=float).T),
                                    with_jacobian=with_jacobian)
        if blocks is None:
            return p.T.copy(), None
        d_alpha, d_orient = blocks
        jac = np.zeros(p.shape[1:] + (N_COORDS, N_COORDS))
        for i in range(N_ROBOTS):
            rows = slice(3 * i, 3 * i + 3)
            jac[:, rows, i] = d_alpha[i].T
            jac[:, rows, 6:] = d_orient[i].transpose(2, 0, 1)
        jac[:, range(N_COORDS), [3, 4, 5] * N_ROBOTS] = 1.0  # the position columns: the identity per robot
        return p.T.copy(), jac

    def positions_and_jacobian_single(self, q, *, with_jacobian: bool = True):
        """``h(q)`` (9,) and ``A_q`` (9, 9) for one ``q`` (9,): the per-sample hot path.

        The scalar kernel (:func:`flat_kinematics`): for a single configuration numpy's
        per-call overhead would cost ten times the arithmetic.
        """
        p, jac = flat_kinematics(self, q, (0, 1, 2), with_jacobian)
        if jac is None:
            return np.array(p), None
        return np.array(p), np.fromiter(jac, float, N_COORDS * N_COORDS).reshape(N_COORDS, N_COORDS)

    def positions(self, q) -> np.ndarray:
        """``p = h(q)``, shape (9,), for ``q`` of shape (9,)."""
        return self.positions_and_jacobian_single(_as_vector("q", q), with_jacobian=False)[0]

    def jacobian(self, q) -> np.ndarray:
        """``A_q = dh/dq``, shape (9, 9): robot ``i``'s rows are ``3i:3i+3`` (0-based i)."""
        return self.positions_and_jacobian_single(_as_vector("q", q))[1]

    def robot_rows(self, q, robot: int) -> np.ndarray:
        """Robot ``robot``'s (1-based) own three rows of ``A_q``, shape (3, 9).

        Only column ``robot - 1`` among the cable angles is non-zero (the star structure),
        so a robot needs its own ``alpha_i`` and the load pose ``q_L`` and nothing else.
        """
        if robot not in (1, 2, 3):
            raise ValueError(f"robot: expected 1, 2 or 3, got {robot!r}")
        rows = slice(3 * (robot - 1), 3 * robot)
        return self.jacobian(q)[rows]

    def agent_position_and_rows(self, q, agent: int) -> tuple[np.ndarray, np.ndarray]:
        """Robot ``agent``'s position and own three rows of ``A_q``: :func:`robot_position_and_rows`
        (the name every system's kinematics has, :mod:`plant.system`)."""
        return robot_position_and_rows(self, q, agent)

    def sigma_min(self, q) -> float:
        """Smallest singular value of ``A_q`` (distance to a singularity)."""
        return float(np.linalg.svd(self.jacobian(q), compute_uv=False)[-1])

    # -- inverse kinematics -------------------------------------------------------------
    def inverse(self, p, q_near, *, max_step_m: float = IK_CONTINUATION_STEP_M) -> np.ndarray:
        """``q = h^-1(p)`` on the branch continuously connected to ``q_near``.

        The robots are moved from ``h(q_near)`` to ``p`` on a straight line in steps of at
        most ``max_step_m``, each step solved by Newton's method from the previous one.
        Raises :class:`KinematicsError` naming the step and the reason when it fails.
        """
        p = _as_vector("p", p)
        q = _as_vector("q_near", q_near).copy()
        start, jacobian = self.positions_and_jacobian_single(q)
        signature = branch_signature(q, jacobian)
        distance = max_abs((p - start).tolist())
        steps = max(1, int(np.ceil(distance / max_step_m)))
        robot = leaving_robot(start, p)
        at_q = (start, jacobian)  # h and A_q where the next Newton starts: evaluated once
        for step in range(1, steps + 1):
            target = start + (step / steps) * (p - start)
            previous = q
            context = f"continuation step {step}/{steps}"
            q = self.newton(target, q, context=context, at_start=at_q)
            jump = max_abs((q - previous).tolist())
            if jump > IK_MAX_JUMP:
                raise KinematicsError(
                    f"inverse kinematics (continuation step {step}/{steps}) jumped by {jump:.3g} in q for a "
                    f"robot step of at most {max_step_m} m: another branch, near a singularity "
                    f"(sigma_min(A_q) = {self.sigma_min(previous):.3g} where it left)"
                )
            at_q = self.positions_and_jacobian_single(q)
            check_branch(signature, branch_signature(q, at_q[1]), robot=robot, step=step, steps=steps, context=context)
        return q

    def newton(self, p: np.ndarray, q0: np.ndarray, *, context: str = "", at_start: tuple | None = None) -> np.ndarray:
        """Newton's method for ``h(q) = p`` from ``q0`` (no continuation); ``at_start``: ``h(q0)``
        and ``A_(q0)`` if already evaluated (:func:`newton_solve`)."""
        return newton_solve(self.positions_and_jacobian_single, p, q0, context=context, at_start=at_start)

    # -- statics ------------------------------------------------------------------------
    def cable_tensions(self, q) -> np.ndarray:
        """Static tensions of the six cables (N), shape (6,), robots holding still.

        Cable ``2(i-1)`` joins robot ``i`` to vertex ``v_i``, cable ``2(i-1)+1`` to
        ``v_(i+1)``. Solves ``sum t_j u_j = [0, 0, m_L g]`` and the torque balance about
        the centroid. A negative entry means the configuration cannot hang as modelled.
        The plant calls this every sample: the wrench matrix is written out in plain floats
        (for one 6x6 system numpy's per-call overhead costs more than the arithmetic); the
        tests hold it to the statics written column by column.
        """
        q = _as_vector("q", q)
        p, _ = flat_kinematics(self, q, (0, 1, 2), False)
        _, _, _, x, y, z, phi, theta, psi = q.tolist()
        r00, r01, _, r10, r11, _, r20, r21, _ = rotation_entries(
            math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), math.cos(psi), math.sin(psi))
        # The vertices lie in the platform's plane (z = 0 in B): arm = R[:, :2] v_xy.
        arms = [(r00 * vx + r01 * vy, r10 * vx + r11 * vy, r20 * vx + r21 * vy) for vx, vy in self._vertices_xy]
        wrench = [0.0] * 36  # row-major: rows force x, y, z, torque x, y, z; a column per cable
        for column, (robot, vertex) in enumerate(zip(_CABLE_ROBOT, _CABLE_VERTEX)):
            ax, ay, az = arms[vertex]
            dx, dy, dz = p[3 * robot] - x - ax, p[3 * robot + 1] - y - ay, p[3 * robot + 2] - z - az
            norm = math.sqrt(dx * dx + dy * dy + dz * dz)
            dx, dy, dz = dx / norm, dy / norm, dz / norm
            wrench[column], wrench[6 + column], wrench[12 + column] = dx, dy, dz
            # arm x direction
            wrench[18 + column], wrench[24 + column], wrench[30 + column] = \
                ay * dz - az * dy, az * dx - ax * dz, ax * dy - ay * dx
        return np.linalg.solve(np.array(wrench).reshape(6, 6), self._load_wrench)

    @property
    def _load_wrench(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.load_mass_kg * GRAVITY_M_S2, 0.0, 0.0, 0.0])


# Cable 2(i-1) + j joins robot i to vertex v_(i+j) (0-based below).
_CABLE_ROBOT = (0, 0, 1, 1, 2, 2)
_CABLE_VERTEX = (0, 1, 1, 2, 2, 0)


def flat_kinematics(model: FlyCrane, q, robots: tuple[int, ...] = (0, 1, 2), with_jacobian: bool = True):
    """The scalar kernel: ``h(q)`` and ``A_q`` for one ``q`` (9,) as flat row-major lists of
    plain floats, filled in for the (0-based) ``robots`` only; the other entries stay 0.
    Robot ``i`` reads only ``alpha_i`` and ``q_L``.

    With ``w_i = R s_i`` the arm from the centroid to robot i, the orientation columns are
    cross products: ``dR/dphi s = R[:, 0] x w``, ``dR/dtheta s = (-sin psi, cos psi, 0) x w``
    and ``dR/dpsi s = e_z x w`` (MODEL.md); :func:`star_kinematics` is the same for a batch.
    """
    a1, a2, a3, x, y, z, phi, theta, psi = q.tolist() if isinstance(q, np.ndarray) else map(float, q)
    cp, sp = math.cos(psi), math.sin(psi)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rotation_entries(
        math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), cp, sp)
    d = model.radius_m
    alphas = (a1, a2, a3)
    p = [0.0] * N_COORDS
    jac = [0.0] * (N_COORDS * N_COORDS) if with_jacobian else None
    for i in robots:
        ca, sa = math.cos(alphas[i]), math.sin(alphas[i])
        cx, cy, nx, ny = model._planar[i]
        sx, sy, sz = cx + d * ca * nx, cy + d * ca * ny, d * sa
        wx = r00 * sx + r01 * sy + r02 * sz
        wy = r10 * sx + r11 * sy + r12 * sz
        wz = r20 * sx + r21 * sy + r22 * sz
        row = 3 * i
        p[row], p[row + 1], p[row + 2] = x + wx, y + wy, z + wz
        if jac is None:
            continue
        dx, dy, dz = -d * sa * nx, -d * sa * ny, d * ca
        k = 9 * row  # flat index of (row, 0)
        jac[k + i] = r00 * dx + r01 * dy + r02 * dz
        jac[k + 9 + i] = r10 * dx + r11 * dy + r12 * dz
        jac[k + 18 + i] = r20 * dx + r21 * dy + r22 * dz
        jac[k + 3] = jac[k + 13] = jac[k + 23] = 1.0
        # roll: (R e_x) x w; pitch: (-sin psi, cos psi, 0) x w; yaw: e_z x w
        jac[k + 6], jac[k + 15], jac[k + 24] = r10 * wz - r20 * wy, r20 * wx - r00 * wz, r00 * wy - r10 * wx
        jac[k + 7], jac[k + 16], jac[k + 25] = cp * wz, sp * wz, -sp * wy - cp * wx
        jac[k + 8], jac[k + 17] = -wy, wx
    return p, jac


def star_kinematics(model: FlyCrane, q: np.ndarray, *, with_jacobian: bool = True):
    """The batched kernel: ``h(q)`` and the star blocks of ``A_q`` for a batch, batch axis
    last (contiguous per entry), the one layout of every batched computation here.

    ``q`` has shape (9, M); returns ``p`` (9, M) and, with the Jacobian, robot i's alpha
    column ``d_alpha[i]`` (3, M) and its orientation columns ``d_orient[i]`` (3, 3, M), the
    angle index second; the position columns are the identity (MODEL.md). The formulas of
    :func:`flat_kinematics` with the three robots stacked. ``w_i = R s_i`` and
    ``R ds_i/dalpha_i`` are one ``einsum`` each over the robots, a third of the cost of their
    multiply-adds written out (0.06-0.13 against 0.35-0.43 ms for 4096 samples).
    """
    shape = q.shape[1:]
    cos, sin = np.empty((2, 6) + shape)
    for k, row in enumerate((0, 1, 2, 6, 7, 8)):
        np.cos(q[row], out=cos[k])
        np.sin(q[row], out=sin[k])
    ca, sa = cos[:3], sin[:3]
    cf, ct, cp = cos[3:]
    sf, st, sp = sin[3:]
    r = np.stack(rotation_entries(cf, sf, ct, st, cp, sp)).reshape((3, 3) + shape)
    d = model.radius_m
    cx, cy, nx, ny = model._planar_columns
    # s_i(alpha_i) in B, robot first: c + (d cos alpha) n and d sin alpha, in the scalar
    # kernel's order of operations (so the two agree to the bit where numpy's sin/cos do).
    s = np.empty((3, 3) + shape)
    dca = np.multiply(ca, d, out=ca)
    np.multiply(dca, nx, out=s[:, 0])
    s[:, 0] += cx
    np.multiply(dca, ny, out=s[:, 1])
    s[:, 1] += cy
    dsa = np.multiply(sa, d, out=s[:, 2])
    w = np.einsum("kjm,ijm->ikm", r, s)
    p = (w + q[None, 3:6]).reshape(q.shape)
    if not with_jacobian:
        return p, None
    np.multiply(dsa, -nx, out=s[:, 0])  # now ds_i/dalpha_i = (-(d sin alpha) n, d cos alpha)
    np.multiply(dsa, -ny, out=s[:, 1])
    s[:, 2] = dca
    d_alpha = np.einsum("kjm,ijm->ikm", r, s)
    # roll: (R e_x) x w; pitch: (-sin psi, cos psi, 0) x w; yaw: e_z x w
    w0, w1, w2 = w[:, 0], w[:, 1], w[:, 2]
    o = np.empty((3, 3, 3) + shape)
    o[:, 0, 0] = r[1, 0] * w2 - r[2, 0] * w1
    o[:, 1, 0] = r[2, 0] * w0 - r[0, 0] * w2
    o[:, 2, 0] = r[0, 0] * w1 - r[1, 0] * w0
    np.multiply(cp, w2, out=o[:, 0, 1])
    np.multiply(sp, w2, out=o[:, 1, 1])
    o[:, 2, 1] = -(sp * w1 + cp * w0)
    np.negative(w1, out=o[:, 0, 2])
    o[:, 1, 2] = w0
    o[:, 2, 2] = 0.0
    return p, (d_alpha, o)


def robot_position_and_rows(model: FlyCrane, q: np.ndarray, robot: int) -> tuple[np.ndarray, np.ndarray]:
    """Robot ``robot``'s (1-based) position ``h_i(alpha_i, q_L)``, shape (3,), and its own
    three rows of ``A_q``, shape (3, 9), computed from ``alpha_i`` and ``q_L`` alone.

    This is what an onboard computer evaluates: it never touches another robot's angle.
    """
    i = robot - 1
    p, jac = flat_kinematics(model, q, (i,), True)
    return np.array(p[3 * i : 3 * i + 3]), np.array(jac[27 * i : 27 * i + 27]).reshape(3, N_COORDS)
