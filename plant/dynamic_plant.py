"""The dynamic plant's physics object (docs/dynamic.md): model D2 of :mod:`plant.dynamic`
behind the interface of :mod:`plant.physics`, its parameters, its rest state, the read-out
of ``q``, and what it reports (tensions, slack intervals, thrust and its saturation, the
inner loops' tracking lag, the distance to the kinematic plant under the same commands).
"""

from __future__ import annotations

import math
import numpy as np

from skytow.plant import dynamic
from skytow.plant.model import FlyCrane, KinematicsError, N_ROBOTS, rotation_matrix
from skytow.plant.params import DynamicParams, PlantParams  # noqa: F401 - DynamicParams re-exported
from skytow.plant.physics import KinematicPhysics

# The largest number of slack/taut transitions kept per run (the rest are counted).
MAX_CABLE_EVENTS = 4096
# A step never straddles a command change; a remainder this small of a step (s) is rounding.
STEP_ROUNDING_S = 1e-12


def _wrench_tensions(anchors: np.ndarray, robots: np.ndarray, centre: np.ndarray, weight_n: float) -> np.ndarray:
    """The six tensions that hold the platform still, from the cables' real geometry:
    ``anchors`` (6, 3) the vertices, ``robots`` (6, 3) each cable's robot, in W."""
    chords = robots - anchors
    directions = chords / np.linalg.norm(chords, axis=1, keepdims=True)
    wrench = np.vstack([directions.T, np.cross(anchors - centre, directions).T])
    return np.linalg.solve(wrench, np.array([0.0, 0.0, weight_n, 0.0, 0.0, 0.0]))


def rest_state(model: FlyCrane, q0, params: DynamicParams) -> tuple[np.ndarray, np.ndarray]:
    """The state (67,) at rest in ``q0``: the platform at ``q0``'s pose, each robot at ``q0``'s
    cable angle but out along its cables by the static stretch ``t_j / k_c`` (so that the
    cables hold the platform), zero velocities, the references at the robots. Returns the
    state and the static tensions (6,) (N); a tension <= 0 (``q0`` cannot hang) is cut to 0."""
    q0 = np.asarray(q0, dtype=float)
    rotation = _rotation(q0)
    centre = q0[3:6]
    vertices_w = centre + model.vertices_b @ rotation.T
    anchors = vertices_w[list(dynamic.CABLE_VERTEX)]
    tensions = np.asarray(model.cable_tensions(q0), dtype=float)
    weight = model.load_mass_kg * params.gravity_m_s2
    for _ in range(4):  # the stretch moves the robots by ~1e-4 m: a fixed point, converged in 3
        robots = _stretched_robots(model, q0, rotation, vertices_w, np.maximum(tensions, 0.0), params)
        tensions = _wrench_tensions(anchors, robots[list(dynamic.CABLE_ROBOT)], centre, weight)
    y = np.zeros(dynamic.STATE_SIZE)
    y[dynamic.X_L] = centre
    y[dynamic.QUAT] = dynamic.quaternion_from_rotation(rotation)
    y[dynamic.P] = robots.ravel()
    y[dynamic.R_REF] = robots.ravel()
    forces = np.zeros((N_ROBOTS, 3))
    chords = robots[list(dynamic.CABLE_ROBOT)] - anchors
    for j, robot in enumerate(dynamic.CABLE_ROBOT):
        forces[robot] += tensions[j] * chords[j] / np.linalg.norm(chords[j])
    y[dynamic.F_HAT] = forces.ravel()  # the observer has settled on the static forces
    return y, tensions


def _rotation(q: np.ndarray) -> np.ndarray:
    return rotation_matrix(q[6], q[7], q[8])


def _stretched_robots(model: FlyCrane, q0, rotation, vertices_w, tensions, params) -> np.ndarray:
    """Robot i where its two cables, stretched to ``L + t / k_c``, meet at angle ``alpha_i``."""
    robots = np.zeros((N_ROBOTS, 3))
    for i in range(N_ROBOTS):
        a, b = vertices_w[i], vertices_w[(i + 1) % N_ROBOTS]
        length_a = model.cable_m + tensions[2 * i] / params.cable_stiffness_n_per_m
        length_b = model.cable_m + tensions[2 * i + 1] / params.cable_stiffness_n_per_m
        edge = np.linalg.norm(b - a)
        along = (length_a**2 - length_b**2 + edge**2) / (2 * edge)
        radius = math.sqrt(length_a**2 - along**2)
        out = rotation @ (math.cos(q0[i]) * model.normals_b[i] + math.sin(q0[i]) * np.array([0.0, 0.0, 1.0]))
        robots[i] = a + along * (b - a) / edge + radius * out
    return robots


def configuration(model: FlyCrane, y: np.ndarray) -> tuple[np.ndarray, float]:
    """``q`` (9,) read out of the state (docs/dynamic.md) and the largest circle residual (m):
    ``s_i = R^T (p_i - x_L) - c_i``, ``alpha_i = atan2(s_i . e_z, s_i . n_i)``, ZYX angles of R."""
    rotation = dynamic.rotation_from_quaternion(y[dynamic.QUAT])
    x_l = y[dynamic.X_L]
    arms = (y[dynamic.P].reshape(3, 3) - x_l) @ rotation  # rows: R^T (p_i - x_L)
    s = arms - model.midpoints_b
    normal_part = np.einsum("ij,ij->i", s, model.normals_b)
    alpha = np.arctan2(s[:, 2], normal_part)
    circle = model.midpoints_b + model.radius_m * (np.cos(alpha)[:, None] * model.normals_b
                                                    + np.sin(alpha)[:, None] * np.array([0.0, 0.0, 1.0]))
    residual = float(np.max(np.linalg.norm(arms - circle, axis=1)))
    theta = -math.asin(max(-1.0, min(1.0, rotation[2, 0])))
    phi = math.atan2(rotation[2, 1], rotation[2, 2])
    psi = math.atan2(rotation[1, 0], rotation[0, 0])
    return np.concatenate([alpha, x_l, [phi, theta, psi]]), residual


class DynamicPhysics:
    """Model D2 integrated with RK4 between the instants the commands change.

    Parameters
    ----------
    model : FlyCrane
        The geometry (and the platform's mass).
    q0 : array_like, shape (9,)
        The initial configuration: the plant starts at rest there (:func:`rest_state`).
    params : DynamicParams
    period_s : float
        The sampling period T: a cable slack for longer than this leaves the feasible set.
    """

    model_name = "dynamic"

    def __init__(self, model: FlyCrane, q0, params: DynamicParams, *, period_s: float):
        self.model, self.params, self.period_s = model, params, period_s
        self.y, self.static_tensions_n = rest_state(model, q0, params)
        self.par = params.packed(model)
        self.verts = np.ascontiguousarray(model.vertices_b, dtype=float)
        self.t_s = 0.0
        self.u = np.zeros(3 * N_ROBOTS)
        self.acc = dynamic.new_accumulators()
        self.events = np.zeros((MAX_CABLE_EVENTS, 3))
        self.n_events = 0
        self.taut = np.ones(dynamic.N_CABLES)
        self.shadow = KinematicPhysics(model, q0)
        self.shadow_error: str | None = None
        self._slack_since = [None] * dynamic.N_CABLES
        self.slack_intervals: list[dict] = []
        self._low = [False] * dynamic.N_CABLES
        self._saturated_s = np.zeros(N_ROBOTS)
        self._min_tension = np.full(dynamic.N_CABLES, np.inf)
        self.speed_saturated = [0] * N_ROBOTS
        self._speed_cut = [False] * N_ROBOTS
        self.samples: dict[str, list] = {key: [] for key in (
            "t_s", "tensions_n", "thrust_n", "saturated", "kinematic_distance", "tracking_lag_m",
            "velocity_lag_m_s", "circle_residual_m", "robots_m", "sigma_min")}
        self.infeasible_start = [j for j, t in enumerate(self.static_tensions_n) if t <= 0]

    # -- the interface ------------------------------------------------------------------
    def warm_up(self) -> None:
        """Load (or compile) the kernel on a copy of the state: nothing of this plant changes."""
        scratch_acc, scratch_events, scratch_taut = dynamic.new_accumulators(), np.zeros((8, 3)), self.taut.copy()
        dynamic.integrate(self.y.copy(), self.u, self.par, self.verts, t0_s=0.0, dt_s=self.params.step_s, steps=1,
                          acc=scratch_acc, events=scratch_events, n_events=0, taut=scratch_taut)
        dynamic.rhs(self.y, self.u, self.par, self.verts)

    @property
    def q(self) -> np.ndarray:
        return configuration(self.model, self.y)[0]

    @property
    def p(self) -> np.ndarray:
        return self.y[dynamic.P].copy()

    def truth_velocities(self, u: np.ndarray) -> np.ndarray:
        return self.y[dynamic.V].copy()

    def advance(self, t_s: float, u: np.ndarray) -> list[tuple[str, str]]:
        span = t_s - self.t_s
        if span <= 0:
            return []
        commanded = np.array(u, dtype=float)
        self.u, speed_events = self._speed_limited(commanded)
        steps = max(1, math.ceil(span / self.params.step_s - STEP_ROUNDING_S / self.params.step_s))
        before_events, before_saturated = self.n_events, self.acc[6:9].copy()
        self.acc[:6] = np.inf  # this interval's smallest tensions
        self.n_events = dynamic.integrate(self.y, self.u, self.par, self.verts, t0_s=self.t_s, dt_s=span / steps,
                                          steps=steps, acc=self.acc, events=self.events,
                                          n_events=self.n_events, taut=self.taut)
        self._min_tension = np.minimum(self._min_tension, self.acc[:6])
        out = speed_events + self._tension_warnings() + self._cable_events(before_events)
        out += self._thrust_events(before_saturated)
        self.t_s = t_s
        out += self._shadow(t_s, commanded)
        return out

    def _speed_limited(self, u: np.ndarray) -> tuple[np.ndarray, list[tuple[str, str]]]:
        """``u`` with each robot's speed cut to ``speed_max_m_s``; each cut is counted, and
        warned about when a robot starts being cut."""
        limit, out = self.params.speed_max_m_s, []
        if limit is None:
            return u, out
        limited = u.reshape(3, 3).copy()
        for robot, speed in enumerate(np.linalg.norm(limited, axis=1)):
            cut = bool(speed > limit)
            if cut:
                limited[robot] *= limit / speed
                self.speed_saturated[robot] += 1
            if cut != self._speed_cut[robot]:
                self._speed_cut[robot] = cut
                out.append(("warning" if cut else "info",
                            f"robot {robot + 1} commanded {speed:.3g} m/s, cut to {limit:g} m/s" if cut
                            else f"robot {robot + 1} back within {limit:g} m/s"))
        return limited.ravel(), out

    def sample(self, h: int, t_s: float) -> None:
        dy, diag = dynamic.rhs(self.y, self.u, self.par, self.verts)
        q, residual = configuration(self.model, self.y)
        p, v, ref = self.y[dynamic.P].reshape(3, 3), self.y[dynamic.V].reshape(3, 3), self.y[dynamic.R_REF].reshape(3, 3)
        record = self.samples
        record["t_s"].append(t_s)
        record["tensions_n"].append(diag[dynamic.DIAG_TENSION].tolist())
        record["thrust_n"].append(diag[dynamic.DIAG_THRUST].tolist())
        record["saturated"].append(diag[dynamic.DIAG_SATURATED].tolist())
        record["kinematic_distance"].append(None if self.shadow_error else float(np.linalg.norm(q - self.shadow.q)))
        record["tracking_lag_m"].append(np.linalg.norm(p - ref, axis=1).tolist())
        record["velocity_lag_m_s"].append(np.linalg.norm(v - self.u.reshape(3, 3), axis=1).tolist())
        record["circle_residual_m"].append(residual)
        record["robots_m"].append(self.y[dynamic.P].tolist())
        record["sigma_min"].append(self.model.sigma_min(q))

    # -- events -------------------------------------------------------------------------
    def _cable_events(self, start: int) -> list[tuple[str, str]]:
        out = []
        for t_event, cable, taut in self.events[start:min(self.n_events, MAX_CABLE_EVENTS)]:
            cable = int(cable)
            if taut == 0:
                self._slack_since[cable] = float(t_event)
                out.append(("warning", f"cable {cable + 1} went slack at t = {t_event:.4f} s"))
                continue
            since = self._slack_since[cable]
            self._slack_since[cable] = None
            if since is None:
                continue
            self.slack_intervals.append({"cable": cable + 1, "start_s": since, "end_s": float(t_event)})
            level = "warning" if t_event - since > self.period_s else "info"
            out.append((level, f"cable {cable + 1} taut again at t = {t_event:.4f} s after "
                               f"{(t_event - since) * 1e3:.1f} ms slack"))
        return out

    def _tension_warnings(self) -> list[tuple[str, str]]:
        out, limit = [], self.params.tension_warning_n
        for cable, tension in enumerate(self.acc[:6]):
            low = bool(tension < limit)
            if low != self._low[cable]:
                self._low[cable] = low
                text = f"cable {cable + 1} tension {'below' if low else 'back above'} {limit:g} N (min {tension:.3g} N)"
                out.append(("warning" if low else "info", text))
        return out

    def _thrust_events(self, before: np.ndarray) -> list[tuple[str, str]]:
        out = []
        for robot, (old, new) in enumerate(zip(before, self.acc[6:9])):
            if new > old and self._saturated_s[robot] == 0:
                out.append(("warning", f"robot {robot + 1} thrust saturated (limit {self.params.thrust_max_n:g} N) "
                                       f"from t <= {self.t_s:.4f} s"))
            self._saturated_s[robot] = new
        return out

    def _shadow(self, t_s: float, u: np.ndarray) -> list[tuple[str, str]]:
        if self.shadow_error is not None:
            return []
        try:
            self.shadow.advance(t_s, u)
        except KinematicsError as error:
            self.shadow_error = f"at t = {t_s:.4f} s: {error}"
            return [("info", f"the kinematic comparison plant stopped {self.shadow_error}")]
        return []

    # -- the report ---------------------------------------------------------------------
    def stats(self) -> dict:
        samples = self.samples
        acc, duration = self.acc, max(self.t_s, 1e-300)
        still_slack = [{"cable": j + 1, "start_s": t, "end_s": None} for j, t in enumerate(self._slack_since) if t is not None]
        slack = self.slack_intervals + still_slack
        longest = max([(s["end_s"] if s["end_s"] is not None else self.t_s) - s["start_s"] for s in slack], default=0.0)
        saturated_fraction = (acc[6:9] / duration).tolist()
        distances = [d for d in samples["kinematic_distance"] if d is not None]
        reasons = []
        if self.infeasible_start:
            reasons.append(f"q0 cannot hang: static tension <= 0 in cable(s) {[j + 1 for j in self.infeasible_start]}")
        if longest > self.period_s:
            reasons.append(f"a cable slack for {longest * 1e3:.1f} ms, longer than a period")
        if any(self.speed_saturated):
            reasons.append(f"commands beyond {self.params.speed_max_m_s:g} m/s cut ({sum(self.speed_saturated)} "
                           "interval(s))")
        if np.any(acc[6:9] > 0):
            reasons.append(f"thrust saturated ({100 * max(saturated_fraction):.1f}% of the time, robot "
                           f"{int(np.argmax(acc[6:9])) + 1})")
        min_tension = self._min_tension
        return {
            "model": "dynamic",
            "params": {k: v for k, v in self.params.__dict__.items() if k != "passive"},
            "static_tensions_n": self.static_tensions_n.tolist(),
            "samples_t_s": samples["t_s"],
            "tensions_n": samples["tensions_n"],
            "thrust_n": samples["thrust_n"],
            "saturated": samples["saturated"],
            "tracking_lag_m": samples["tracking_lag_m"],
            "robots_m": samples["robots_m"],
            "min_tension_n": [None if not math.isfinite(t) else float(t) for t in min_tension],
            "largest_stretch_m": acc[22:28].tolist(),
            "slack_events": slack,
            "slack_transitions": self.n_events,
            "longest_slack_s": longest,
            "thrust_max_n": float(acc[9]),
            "shaping": ({"accel_max_m_s2": self.params.accel_max_m_s2, "jerk_max_m_s3": self.params.jerk_max_m_s3,
                         "tension_margin_n": self.params.tension_margin_n,
                         "largest_accel_m_s2": float(acc[28]),
                         "smallest_limit_m_s2": float(acc[29]) if math.isfinite(acc[29]) else None}
                        if self.params.shaped else None),
            "speed_saturated_intervals": self.speed_saturated,
            "thrust_saturated_s": acc[6:9].tolist(),
            "thrust_saturated_fraction": saturated_fraction,
            "tracking_lag_rms_m": np.sqrt(acc[16:19] / duration).tolist(),
            "tracking_lag_max_m": acc[10:13].tolist(),
            "velocity_lag_rms_m_s": np.sqrt(acc[19:22] / duration).tolist(),
            "velocity_lag_max_m_s": acc[13:16].tolist(),
            "kinematic_distance": samples["kinematic_distance"],
            "kinematic_distance_max": max(distances, default=None),
            "kinematic_comparison_stopped": self.shadow_error,
            "circle_residual_max_m": max(samples["circle_residual_m"], default=0.0),
            "sigma_min": samples["sigma_min"],
            "sigma_min_min": min(samples["sigma_min"], default=None),
            "feasible": not reasons,
            "infeasible": reasons,
        }


def energy_j(model: FlyCrane, y: np.ndarray, params: DynamicParams) -> float:
    """The energy of docs/dynamic.md for passive robots (their weight carried by a constant
    thrust): kinetic energy, the platform's potential energy and the cables' springs."""
    j = np.array(params.inertia(model))
    v, v_l, omega = y[dynamic.V], y[dynamic.V_L], y[dynamic.OMEGA]
    rotation = dynamic.rotation_from_quaternion(y[dynamic.QUAT])
    anchors = y[dynamic.X_L] + model.vertices_b[list(dynamic.CABLE_VERTEX)] @ rotation.T
    robots = y[dynamic.P].reshape(3, 3)[list(dynamic.CABLE_ROBOT)]
    stretch = np.maximum(np.linalg.norm(robots - anchors, axis=1) - model.cable_m, 0.0)
    return float(0.5 * params.robot_mass_kg * v @ v + 0.5 * model.load_mass_kg * v_l @ v_l
                 + 0.5 * omega @ (j * omega) + model.load_mass_kg * params.gravity_m_s2 * y[2]
                 + 0.5 * params.cable_stiffness_n_per_m * stretch @ stretch)
