"""``skytow path check``: is a scenario's path flyable, before anything starts?

Walks the reference ``q^d(t)`` of ``[path]`` at :data:`POINTS_PER_PERIOD` points per period over
the run (``[control] periods`` periods, or the path's own duration if that is longer) and
reports the smallest ``sigma_min(A_(q^d))``, the smallest static cable tension
(:meth:`plant.model.FlyCrane.cable_tensions`), the largest robot speed
``|dp_i^d| = |[A_(q^d)]_i dq^d|`` and acceleration (the speed's central differences on the
grid). A path through a singularity (``sigma_min < [path] min_sigma``), one that needs a
negative tension, or one over ``[path] max_speed_m_s`` / ``max_accel_m_s2`` is rejected with
the time and the quantity. In waypoint mode, consecutive waypoints farther apart than the
offline gain's design radius (``[control] radius``) are rejected too.

It also measures what the one-command-per-period tracking law leaves between the samples:
with ``e(t_h) = 0`` the robots move on the secant from ``h(q^d(t_h))`` to
``h(q^d(t_h + T))``, so ``|q(t) - q^d(t)|`` is the chord's distance from the curve, O(T^2)
of the reference's curvature (``intersample_max``; exact kinematics at every grid point).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from skytow.plant.model import BRANCH_QUANTITIES, KinematicsError, branch_signature, leaving_robot
from skytow.system.scenario import Scenario, ScenarioError

POINTS_PER_PERIOD = 10
# Waypoint mode: points per straight segment between two waypoints.
SEGMENT_POINTS = 50


@dataclass
class PathReport:
    duration_s: float
    points: int
    sigma_min: float
    sigma_min_at_s: float
    min_tension_n: float
    min_tension_at_s: float
    min_tension_cable: int
    max_speed_m_s: float
    max_speed_at_s: float
    max_speed_robot: int
    max_accel_m_s2: float
    max_accel_at_s: float
    max_accel_robot: int
    intersample_max: float | None
    waypoint_mode: bool = False
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict:
        return dict(self.__dict__) | {"ok": self.ok}

    def lines(self, name: str) -> list[str]:
        if self.waypoint_mode:
            out = [f"{name}: waypoint mode, {self.points} points on the straight segments between the waypoints",
                   f"  smallest sigma_min(A)   {self.sigma_min:.4g}  at segment position {self.sigma_min_at_s:.3f}",
                   f"  smallest tension        {self.min_tension_n:.4g} N  at segment position "
                   f"{self.min_tension_at_s:.3f} (cable {self.min_tension_cable})"]
            return out + ([f"  REJECTED: {text}" for text in self.problems] or ["  feasible"])
        out = [
            f"{name}: path over {self.duration_s:g} s, {self.points} points ({POINTS_PER_PERIOD} per period)",
            f"  smallest sigma_min(A)   {self.sigma_min:.4g}  at t = {self.sigma_min_at_s:.3f} s",
            f"  smallest tension        {self.min_tension_n:.4g} N  at t = {self.min_tension_at_s:.3f} s "
            f"(cable {self.min_tension_cable})",
            f"  largest robot speed     {self.max_speed_m_s:.4g} m/s  at t = {self.max_speed_at_s:.3f} s "
            f"(robot {self.max_speed_robot})",
            f"  largest robot accel     {self.max_accel_m_s2:.4g} m/s^2  at t = {self.max_accel_at_s:.3f} s "
            f"(robot {self.max_accel_robot})",
        ]
        if self.intersample_max is not None:
            out.append(f"  between samples (e(t_h) = 0): max |q - q^d| {self.intersample_max:.3g}")
        out += [f"  REJECTED: {text}" for text in self.problems] or ["  feasible"]
        return out


def check_path(scenario: Scenario, *, intersample: bool = True) -> PathReport:
    """The report for ``scenario``'s path (which it must have)."""
    if not scenario.has_path:
        raise ScenarioError("[path]: this scenario has no path (give [path] waypoints and times_s)")
    from skytow.system.build import model_for

    model = model_for(scenario)
    reference = scenario.trajectory()
    period = scenario.control.period_s
    if scenario.path.mode == "waypoints":
        # The regulation law moves the load roughly straight from waypoint to waypoint, at a
        # speed set by the gain: walk the segments (the "time" is the waypoint index), no speeds.
        waypoints = np.asarray(scenario.path.waypoints)
        count = SEGMENT_POINTS * (len(waypoints) - 1) + 1
        times = np.linspace(0.0, len(waypoints) - 1, count)
        qd = np.array([waypoints[min(int(t), len(waypoints) - 2)] + (t - min(int(t), len(waypoints) - 2))
                       * (waypoints[min(int(t), len(waypoints) - 2) + 1] - waypoints[min(int(t), len(waypoints) - 2)])
                       for t in times]) if len(waypoints) > 1 else waypoints
        times = times if len(waypoints) > 1 else np.zeros(1)
        count = len(qd)
        dqd = np.zeros_like(qd)
        duration = float(times[-1])
    else:
        duration = max(scenario.control.periods * period, reference.end_s)
        count = int(round(duration / period)) * POINTS_PER_PERIOD + 1
        times = np.linspace(0.0, duration, count)
        qd = np.array([reference.q(t) for t in times])
        dqd = np.array([reference.dq(t) for t in times])
    problems: list[str] = []
    sigmas = np.empty(count)
    speeds = np.empty((count, 3))
    tensions = np.empty((count, 6))
    velocity = np.empty((count, 9))
    signatures = np.empty((count, len(BRANCH_QUANTITIES)))
    for index, (q, dq) in enumerate(zip(qd, dqd)):
        jacobian = model.jacobian(q)
        signatures[index] = branch_signature(q, jacobian)
        sigmas[index] = np.linalg.svd(jacobian, compute_uv=False)[-1]
        velocity[index] = jacobian @ dq
        tensions[index] = model.cable_tensions(q)
    speeds = np.linalg.norm(velocity.reshape(count, 3, 3), axis=2)
    accel = (np.zeros((count, 3)) if count < 2 or scenario.path.mode == "waypoints"
             else np.linalg.norm(np.gradient(velocity, times, axis=0).reshape(count, 3, 3), axis=2))
    i_sigma = int(np.argmin(sigmas))
    i_tension, cable = np.unravel_index(int(np.argmin(tensions)), tensions.shape)
    i_speed, robot_speed = np.unravel_index(int(np.argmax(speeds)), speeds.shape)
    i_accel, robot_accel = np.unravel_index(int(np.argmax(accel)), accel.shape)
    path = scenario.path
    if sigmas[i_sigma] < path.min_sigma:
        problems.append(f"singular: sigma_min(A) = {sigmas[i_sigma]:.3g} < [path] min_sigma = {path.min_sigma:g} "
                        f"at {'segment position' if path.mode == 'waypoints' else 't ='} {times[i_sigma]:.3f}"
                        f"{'' if path.mode == 'waypoints' else ' s'}")
    where = "segment position" if path.mode == "waypoints" else "t ="
    unit = "" if path.mode == "waypoints" else " s"
    left = np.flatnonzero(np.any((signatures > 0) != (signatures[0] > 0), axis=1))
    if len(left):
        first = int(left[0])
        column = int(np.argmax((signatures[first] > 0) != (signatures[0] > 0)))
        robot = leaving_robot(model.positions(qd[first - 1]), model.positions(qd[first]))
        problems.append(f"another branch: at {where} {times[first]:.3f}{unit} q^d leaves the branch of h^-1 it "
                        f"starts on, robot {robot} moving most: {BRANCH_QUANTITIES[column]} changes sign "
                        f"({signatures[first - 1, column]:.3g} -> {signatures[first, column]:.3g})")
    if tensions[i_tension, cable] < 0:
        first = int(np.argmax(tensions.min(axis=1) < 0))
        problems.append(f"negative tension: cable {int(np.argmin(tensions[first])) + 1} needs "
                        f"{tensions[first].min():.3g} N at {where} {times[first]:.3f}{unit} "
                        f"(smallest {tensions[i_tension, cable]:.3g} N at {where} {times[i_tension]:.3f}{unit})")
    if path.max_speed_m_s is not None and speeds[i_speed, robot_speed] > path.max_speed_m_s:
        problems.append(f"too fast: robot {robot_speed + 1} at {speeds[i_speed, robot_speed]:.3g} m/s > [path] "
                        f"max_speed_m_s = {path.max_speed_m_s:g} at t = {times[i_speed]:.3f} s")
    if path.max_accel_m_s2 is not None and accel[i_accel, robot_accel] > path.max_accel_m_s2:
        problems.append(f"too much acceleration: robot {robot_accel + 1} at {accel[i_accel, robot_accel]:.3g} m/s^2 "
                        f"> [path] max_accel_m_s2 = {path.max_accel_m_s2:g} at t = {times[i_accel]:.3f} s")
    if path.mode == "waypoints":
        steps = np.linalg.norm(np.diff(np.asarray(path.waypoints), axis=0), axis=1)
        for index, step in enumerate(steps):
            if step > scenario.control.radius:
                problems.append(f"waypoint {index + 1} is {step:.3g} from waypoint {index}, beyond the offline gain's "
                                f"design radius [control] radius = {scenario.control.radius:g}: add waypoints between")
    between = None
    if intersample and path.mode == "track" and not problems:
        try:
            between = _intersample_max(model, reference, qd, times, period)
        except KinematicsError as error:
            problems.append(f"between samples: {error}")
    return PathReport(
        duration_s=float(duration), points=count,
        sigma_min=float(sigmas[i_sigma]), sigma_min_at_s=float(times[i_sigma]),
        min_tension_n=float(tensions[i_tension, cable]), min_tension_at_s=float(times[i_tension]),
        min_tension_cable=int(cable) + 1,
        max_speed_m_s=float(speeds[i_speed, robot_speed]), max_speed_at_s=float(times[i_speed]),
        max_speed_robot=int(robot_speed) + 1,
        max_accel_m_s2=float(accel[i_accel, robot_accel]), max_accel_at_s=float(times[i_accel]),
        max_accel_robot=int(robot_accel) + 1,
        intersample_max=between, problems=problems, waypoint_mode=path.mode == "waypoints",
    )


def _intersample_max(model, reference, qd: np.ndarray, times: np.ndarray, period: float) -> float:
    """``max |q(t) - q^d(t)|`` over the grid when ``e(t_h) = 0`` at every sample: the robots on
    the secant ``h(q^d(t_h)) + (t - t_h) ff(t_h)``, ``q`` by inverse kinematics from ``q^d(t)``."""
    largest = 0.0
    positions = {}
    for t, q_target in zip(times, qd):
        h = int(np.floor(t / period + 1e-9))
        t_h = h * period
        if t - t_h < 1e-12:
            continue  # at a sample the error is zero by construction
        if h not in positions:
            positions[h] = (model.positions(reference.q(t_h)), model.positions(reference.q(t_h + period)))
        start, end = positions[h]
        p = start + (t - t_h) / period * (end - start)
        try:
            q = model.inverse(p, q_target)
        except KinematicsError as error:
            raise KinematicsError(f"at t = {t:.3f} s, {error}") from None
        largest = max(largest, float(np.linalg.norm(q - q_target)))
    return largest


def require_feasible(scenario: Scenario, *, source: str = "scenario") -> None:
    """Raise :class:`ScenarioError` naming every problem of the scenario's path (if it has one)."""
    if not scenario.has_path:
        return
    report = check_path(scenario, intersample=False)
    if report.problems:
        raise ScenarioError(f"{source}: [path] rejected before any process starts: " + "; ".join(report.problems)
                            + " (skytow path check shows the whole walk)")
