"""A reference trajectory ``q^d(t)`` (docs/paths.md): what every robot and the planner know.

Built from the ``[path]`` table: waypoints (configurations in MODEL.md's order, rad and m)
reached at ``times_s``, interpolated as

- ``spline``: a C^2 cubic spline through every waypoint, clamped (zero velocity) at both ends;
- ``quintic``: quintic segments from rest to rest (zero velocity and acceleration at every
  waypoint): C^2, the point-to-point move R2 (docs/paths.md);
- ``linear``: two waypoints, constant velocity between them (R1);
- ``circle``: from the first (only) waypoint, with ``times_s = [start, end]``, the load's (x, y) on a circle of ``circle_radius_m`` at
  ``circle_hz`` (centre at ``-radius`` in x), the cable angles ``+ circle_alpha_deg sin`` and
  the roll ``+ circle_roll_deg sin``, until ``times_s[-1]`` (R3).

Before the first time the reference is the first waypoint, after the last time the last value
(a reference at rest). Pure numpy (scipy's CubicSpline for ``spline``, imported then only).
"""

from __future__ import annotations

import math

import numpy as np

INTERPOLATIONS = ("spline", "quintic", "linear", "circle")


class Reference:
    """``q^d(t)`` and ``dq^d/dt`` (shape (9,)) for any ``t`` (s)."""

    def __init__(self, waypoints, times_s, *, interpolation: str = "spline", circle_radius_m: float = 0.5,
                 circle_hz: float = 0.2, circle_alpha_deg: float = 0.0, circle_roll_deg: float = 0.0):
        self.waypoints = np.asarray(waypoints, dtype=float)
        self.times_s = np.asarray(times_s, dtype=float)
        if interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation: expected one of {', '.join(INTERPOLATIONS)}, got {interpolation!r}")
        if self.waypoints.ndim != 2 or self.waypoints.shape[1] != 9 or len(self.waypoints) < 1:
            raise ValueError(f"waypoints: expected a list of configurations of 9 numbers, got shape "
                             f"{self.waypoints.shape}")
        if interpolation == "circle":
            if len(self.waypoints) != 1 or self.times_s.shape != (2,):
                raise ValueError("interpolation circle: expected one waypoint (the start) and times_s = [start, end]")
        elif self.times_s.shape != (len(self.waypoints),):
            raise ValueError(f"times_s: expected one time per waypoint ({len(self.waypoints)}), got "
                             f"{len(self.times_s)}")
        if len(self.times_s) > 1 and not np.all(np.diff(self.times_s) > 0):
            raise ValueError(f"times_s: expected strictly increasing times, got {self.times_s.tolist()}")
        if interpolation == "linear" and len(self.waypoints) != 2:
            raise ValueError(f"interpolation linear: expected exactly 2 waypoints (constant velocity), got "
                             f"{len(self.waypoints)}")
        self.interpolation = interpolation
        self.start_s = float(self.times_s[0])
        self.end_s = float(self.times_s[-1])
        self._spline = None
        if interpolation == "spline" and len(self.waypoints) >= 2:
            from scipy.interpolate import CubicSpline

            self._spline = CubicSpline(self.times_s, self.waypoints, axis=0, bc_type="clamped")
        self.circle = (float(circle_radius_m), float(circle_hz), math.radians(circle_alpha_deg),
                       math.radians(circle_roll_deg))

    @classmethod
    def from_config(cls, path) -> "Reference":
        """From a scenario's :class:`system.scenario.PathConfig`."""
        return cls(path.waypoints, path.times_s, interpolation=path.interpolation,
                   circle_radius_m=path.circle_radius_m, circle_hz=path.circle_hz,
                   circle_alpha_deg=path.circle_alpha_deg, circle_roll_deg=path.circle_roll_deg)

    def q(self, t_s: float) -> np.ndarray:
        """``q^d(t)``, shape (9,)."""
        return self._evaluate(t_s, 0)

    def dq(self, t_s: float) -> np.ndarray:
        """``dq^d/dt``, shape (9,) (1/s and m/s)."""
        return self._evaluate(t_s, 1)

    def ddq(self, t_s: float) -> np.ndarray:
        """``d^2 q^d/dt^2``, shape (9,)."""
        return self._evaluate(t_s, 2)

    def _evaluate(self, t_s: float, order: int) -> np.ndarray:
        t = float(t_s)
        if len(self.waypoints) == 1 and self.interpolation != "circle":
            return self.waypoints[0].copy() if order == 0 else np.zeros(9)
        if t < self.start_s or t > self.end_s:
            # At rest outside [start, end] (the ends of spline and quintic have zero velocity;
            # linear and the circle start and stop there with a step in velocity).
            if order:
                return np.zeros(9)
            t = min(max(t, self.start_s), self.end_s)
        if self.interpolation == "spline":
            return np.asarray(self._spline(t, order), dtype=float)
        if self.interpolation == "linear":
            (q0, q1), (t0, t1) = self.waypoints, self.times_s
            velocity = (q1 - q0) / (t1 - t0)
            return [q0 + (t - t0) * velocity, velocity, np.zeros(9)][order]
        if self.interpolation == "quintic":
            index = min(int(np.searchsorted(self.times_s, t, side="right")) - 1, len(self.times_s) - 2)
            t0, t1 = self.times_s[index], self.times_s[index + 1]
            q0, q1 = self.waypoints[index], self.waypoints[index + 1]
            span = t1 - t0
            s = (t - t0) / span
            shape = [10 * s**3 - 15 * s**4 + 6 * s**5, (30 * s**2 - 60 * s**3 + 30 * s**4) / span,
                     (60 * s - 180 * s**2 + 120 * s**3) / span**2][order]
            return (q0 if order == 0 else 0.0) + shape * (q1 - q0)
        # circle
        radius, hz, alpha_amplitude, roll_amplitude = self.circle
        omega = 2 * math.pi * hz
        phase = omega * (t - self.start_s)
        if order == 0:
            cos, sin = math.cos(phase) - 1.0, math.sin(phase)
        elif order == 1:
            cos, sin = -omega * math.sin(phase), omega * math.cos(phase)
        else:
            cos, sin = -omega**2 * math.cos(phase), -omega**2 * math.sin(phase)
        offset = np.zeros(9)
        offset[0:3] = alpha_amplitude * sin
        offset[3] = radius * cos
        offset[4] = radius * sin
        offset[6] = roll_amplitude * sin
        return (self.waypoints[0] if order == 0 else 0.0) + offset
