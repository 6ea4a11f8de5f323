"""A four-cable camera (a Skycam: n = 3, m = 4), the first non-square system, as a
:class:`plant.system.System`.

A point-mass camera (5 kg by default) hangs from four winches at the corners of a stadium,
anchors ``a_i = (+-30, +-20, 25)`` m; ``q = (x, y, z)`` (m); ``p`` is the four cable lengths
``l_i``, and ``h_i(q) = |q - a_i|``: ``A_q`` is 4 x 3, row i the unit vector ``(q - a_i) / |q - a_i|``.
Each winch is an agent that commands ``u_i = dl_i/dt`` from its own row.

The kinematic plant is the physically exact quasi-static one for inextensible cables under
gravity: the camera sits at the lowest point of the intersection of the balls
``|x - a_i| <= l_i`` (:meth:`Camera4.forward`). Four lengths are consistent only on the 3-manifold
``l = h(q)``; off it (the planner's straight lines in length space leave it at second order)
a cable whose length is more than the distance it spans is slack, and :meth:`Camera4.slack_m`
says by how much. The lowest point is found exactly, not iteratively: minimising ``z`` over an
intersection of balls is convex, so the answer is the lowest feasible point among the lowest
points of each ball (one cable taut), of each pair's intersection circle (two) and the two
points of each triple's intersection (three).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from skytow.plant.model import GRAVITY_M_S2, KinematicsError
from skytow.plant.system import Coordinate, System

ANCHORS_M = ((30.0, 20.0, 25.0), (-30.0, 20.0, 25.0), (-30.0, -20.0, 25.0), (30.0, -20.0, 25.0))
Q_REF = (5.0, -3.0, 10.0)
MASS_KG = 5.0
# A cable counts as slack when its length exceeds the distance it spans by more than this (m):
# far above the rounding of lengths of tens of metres (1e-14 relative), far below any physical slack.
SLACK_TOLERANCE_M = 1e-9
# A candidate point is inside a ball when its distance is at most the radius plus this (m).
FEASIBLE_TOLERANCE_M = 1e-9
_PAIRS = tuple(itertools.combinations(range(4), 2))
_TRIPLES = tuple(itertools.combinations(range(4), 3))


class Camera4(System):
    kind = "camera4"
    coordinates = (Coordinate("x", "m", 1.0e3), Coordinate("y", "m", 1.0e3), Coordinate("z", "m", 1.0e3))
    agents = (1, 2, 3, 4)
    rows_per_agent = 1
    p_name = "cable length"
    divergence_bound = 20.0  # m: twice the far scenario's ball, r2 = 10 m

    def __init__(self, *, mass_kg: float = MASS_KG):
        if not (math.isfinite(mass_kg) and mass_kg > 0):
            raise ValueError(f"camera4 mass: expected a positive number of kg, got {mass_kg!r}")
        self.mass_kg = float(mass_kg)
        self.anchors = np.array(ANCHORS_M)
        self._circles = tuple(self._circle_frame(i, j) for i, j in _PAIRS)
        self._triples = tuple(self._triple_frame(*triple) for triple in _TRIPLES)

    @classmethod
    def from_config(cls, *, load_mass_kg: float = MASS_KG, **_unused):
        return cls(mass_kg=load_mass_kg)

    def q_ref_default(self) -> np.ndarray:
        return np.array(Q_REF)

    # -- kinematics ---------------------------------------------------------------------
    def positions_and_jacobian_single(self, q, *, with_jacobian: bool = True):
        d = np.asarray(q, dtype=float) - self.anchors
        lengths = np.sqrt(np.einsum("ij,ij->i", d, d))
        return lengths, (d / lengths[:, None] if with_jacobian else None)

    def positions_and_jacobian_batch(self, q, *, with_jacobian: bool = True):
        d = np.asarray(q, dtype=float)[:, None, :] - self.anchors
        lengths = np.linalg.norm(d, axis=2)
        return lengths, (d / lengths[..., None] if with_jacobian else None)

    def inverse(self, p, q_near=None) -> np.ndarray:
        """The forward map of the plant (:meth:`forward`); ``q_near`` is not needed: the
        lowest point is unique."""
        return self.forward(p, q_near)

    def forward(self, p, q_near=None) -> np.ndarray:
        """The camera's position for cable lengths ``p`` (4,): the lowest point of the
        intersection of the balls ``|x - a_i| <= p_i``. Raises :class:`KinematicsError` when
        they do not intersect (the cables are too short to meet)."""
        q, ok = self.forward_batch(self.vector("p", p, 4)[None, :])
        if not ok[0]:
            raise KinematicsError(f"camera4: the cable lengths {np.asarray(p).tolist()} m cannot meet "
                                  "(the balls around the anchors do not intersect)")
        return q[0]

    def forward_batch(self, lengths: np.ndarray, q_near=None):
        """:meth:`forward` for lengths of shape (M, 4): the points (M, 3) and whether each exists."""
        lengths = np.asarray(lengths, dtype=float)
        candidates = [self._lowest_of_ball(lengths, i) for i in range(4)]
        candidates += [self._lowest_of_circle(lengths, frame) for frame in self._circles]
        for frame in self._triples:
            candidates += self._triple_points(lengths, frame)
        points = np.stack(candidates, axis=1)  # (M, K, 3), NaN where a candidate does not exist
        distance = np.linalg.norm(points[:, :, None, :] - self.anchors, axis=3)  # (M, K, 4)
        inside = np.all(distance <= lengths[:, None, :] + FEASIBLE_TOLERANCE_M, axis=2) & np.isfinite(points[..., 2])
        z = np.where(inside, points[..., 2], np.inf)
        best = np.argmin(z, axis=1)
        found = np.isfinite(z[np.arange(len(z)), best])
        return points[np.arange(len(points)), best], found

    def _lowest_of_ball(self, lengths, i):
        point = np.broadcast_to(self.anchors[i], (len(lengths), 3)).copy()
        point[:, 2] -= lengths[:, i]
        return point

    def _circle_frame(self, i, j):
        """The geometry of pair (i, j), once: anchor i, the unit axis to anchor j, their distance,
        and the unit direction of the lowest point of their intersection circle from its centre."""
        a, b = self.anchors[i], self.anchors[j]
        axis = b - a
        distance = float(np.linalg.norm(axis))
        axis = axis / distance
        down = np.array([0.0, 0.0, -1.0]) - (-axis[2]) * axis  # -e_z projected on the circle's plane
        if float(np.linalg.norm(down)) < 1e-12:  # a vertical pair: every point of the circle is equally low
            down = np.cross(axis, [1.0, 0.0, 0.0])
        return i, j, a, axis, distance, down / float(np.linalg.norm(down))

    def _lowest_of_circle(self, lengths, frame):
        i, j, a, axis, distance, down = frame
        along = (distance**2 + lengths[:, i] ** 2 - lengths[:, j] ** 2) / (2 * distance)
        radius2 = lengths[:, i] ** 2 - along**2
        radius = np.sqrt(np.where(radius2 >= 0, radius2, np.nan))
        return a + along[:, None] * axis + radius[:, None] * down

    def _triple_frame(self, i, j, k):
        """Trilateration's frame of anchors (i, j, k), once."""
        p1, p2, p3 = self.anchors[i], self.anchors[j], self.anchors[k]
        d = float(np.linalg.norm(p2 - p1))
        ex = (p2 - p1) / d
        offset = p3 - p1
        ii = float(ex @ offset)
        ey = offset - ii * ex
        jj = float(np.linalg.norm(ey))
        ey = ey / jj
        return i, j, k, p1, ex, ey, np.cross(ex, ey), d, ii, jj

    def _triple_points(self, lengths, frame):
        i, j, k, p1, ex, ey, ez, d, ii, jj = frame
        r1, r2, r3 = lengths[:, i], lengths[:, j], lengths[:, k]
        x = (r1**2 - r2**2 + d**2) / (2 * d)
        y = (r1**2 - r3**2 + ii**2 + jj**2) / (2 * jj) - ii * x / jj
        z2 = r1**2 - x**2 - y**2
        z = np.sqrt(np.where(z2 >= 0, z2, np.nan))
        base = p1 + x[:, None] * ex + y[:, None] * ey
        return [base + z[:, None] * ez, base - z[:, None] * ez]

    def slack_m(self, q, p) -> np.ndarray:
        """Per cable, its length minus the distance it spans (m), zero where taut."""
        spanned = self.positions_and_jacobian_single(q, with_jacobian=False)[0]
        slack = np.asarray(p, dtype=float) - spanned
        return np.where(slack > SLACK_TOLERANCE_M, slack, 0.0)

    # -- statics ------------------------------------------------------------------------
    def cable_tensions(self, q, p=None) -> np.ndarray:
        """The four static tensions (N): zero on a slack cable; the taut ones balance the
        weight. Four taut cables are statically indeterminate for a point mass (three
        equations): the tensions given are then the least-norm ones (the pseudo-inverse)."""
        q = self.vector("q", q, 3)
        taut = np.ones(4, dtype=bool) if p is None else self.slack_m(q, p) == 0.0
        pull = self.anchors - q
        pull /= np.linalg.norm(pull, axis=1)[:, None]
        tensions = np.zeros(4)
        weight = np.array([0.0, 0.0, self.mass_kg * GRAVITY_M_S2])
        tensions[taut] = np.linalg.lstsq(pull[taut].T, weight, rcond=None)[0]
        return tensions

    def feasible(self, q, p=None) -> bool:
        """Whether some tensions >= 0 on the taut cables hold the camera still at ``q``
        (non-negative least squares with no residual)."""
        from scipy.optimize import nnls

        q = self.vector("q", q, 3)
        taut = np.ones(4, dtype=bool) if p is None else self.slack_m(q, p) == 0.0
        pull = self.anchors - q
        pull /= np.linalg.norm(pull, axis=1)[:, None]
        _, residual = nnls(pull[taut].T, np.array([0.0, 0.0, self.mass_kg * GRAVITY_M_S2]))
        return bool(residual <= 1e-9 * self.mass_kg * GRAVITY_M_S2)

    def check(self, q) -> str | None:
        reason = super().check(q)
        if reason is None:
            x, y, z = (float(v) for v in q)
            if not (abs(x) < 30.0 and abs(y) < 20.0 and z < 25.0):
                return f"q = {[x, y, z]} m: the camera must hang below the anchors, inside |x| < 30, |y| < 20, z < 25"
        return reason

    def drawing(self, q, p) -> dict:
        q = np.asarray(q, dtype=float)
        return {"points": np.vstack([self.anchors, q[None]]),
                "segments": np.stack([self.anchors, np.broadcast_to(q, (4, 3))], axis=1)}
