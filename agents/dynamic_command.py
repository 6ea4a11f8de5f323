"""Commands the dynamic plant's robots can follow (docs/dynamic.md, "Commands the robots can
follow"): both strategies' laws, on the dynamic plant, with

- the gain capped at ``k_dyn`` (:mod:`plant.dynamic_stability`: the sampled loop's own
  stability on this plant, with a gain margin of 2): the offline gain is ``min(k*, k_dyn)``
  (:func:`system.build.design_gain`), the online ``k_h = min(tau_o(e_h) / T, k_dyn)``;
- each robot's velocity command shaped by ArduPilot's square-root controller: the command a
  robot gets for a displacement ``D`` still to go (``|A^(i) e_h|``, what ``u_i = -k A^(i) e_h``
  asks over ``1 / k``) is ``k D`` near the goal and ``sqrt(2 a (D - a / (2 k^2)))`` beyond
  ``a / k^2``: never more than the speed from which the robot can still stop at the command
  acceleration ``a``. Near ``q^r`` (D below ``a / k^2``: 0.45 mm at ``kT = 0.47``) the law is
  the paper's unchanged, so the linear analysis holds; far from it the laws ask for the
  time-optimal approach under ``a`` instead of a velocity step no robot can follow.

The laws stay what they were (decentralized offline, one broadcast online); these wrappers
only scale each robot's three rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from skytow.agents.laws import OnlinePlan

# The command acceleration as a fraction of the plant's setpoint limit (the inner loop keeps
# the rest to track with: the shaping's own lag and the cables' swing).
COMMAND_ACCEL_FRACTION = 0.5


def sqrt_speed(distance: float, gain_per_s: float, accel_m_s2: float) -> float:
    """ArduPilot's sqrt controller: ``k D`` up to ``D = a / k^2``, then ``sqrt(2 a (D - a / (2 k^2)))``."""
    linear = accel_m_s2 / (gain_per_s * gain_per_s)
    if distance > linear:
        return math.sqrt(2.0 * accel_m_s2 * (distance - 0.5 * linear))
    return gain_per_s * distance


def shape(u: np.ndarray, gain_per_s: float, accel_m_s2: float) -> np.ndarray:
    """``u`` (9,) or (3,) with each robot's speed cut to the sqrt controller's, direction kept."""
    u = np.asarray(u, dtype=float)
    if gain_per_s <= 0:
        return u
    rows = u.reshape(-1, 3).copy()
    for i, row in enumerate(rows):
        speed = float(np.linalg.norm(row))
        if speed > 0:
            allowed = sqrt_speed(speed / gain_per_s, gain_per_s, accel_m_s2)
            if allowed < speed:
                rows[i] = row * (allowed / speed)
    return rows.reshape(u.shape)


@dataclass(frozen=True)
class ShapedAgentLaw:
    """An agent's law (offline, tracking, waypoints) with its commands shaped (see the module)."""

    law: object
    accel_m_s2: float

    def __getattr__(self, name):  # the wrapped law's fields (model, q_ref, robot, gain_per_s, ...)
        if name.startswith("__") or name == "law":
            raise AttributeError(name)  # copy and pickle look these up before the fields exist
        return getattr(self.law, name)

    def command(self, q_h: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        return shape(self.law.command(q_h, t_s), self.law.gain_per_s, self.accel_m_s2)

    def command_all(self, q: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        return shape(self.law.command_all(q, t_s), self.law.gain_per_s, self.accel_m_s2)


@dataclass(frozen=True)
class DynamicPlannerLaw:
    """The online planner's law on the dynamic plant: ``k_h`` capped at the dynamic plant's cap
    where ``q_h`` is (the loop linearised along the way to q^r, plant.dynamic_stability's
    schedule: what the plant's inner loop, shaping and cables allow there) and each robot's
    command shaped (see the module). ``plan(...).gain_per_s`` is the gain applied."""

    law: object
    schedule: object  # plant.dynamic_stability.GainSchedule
    accel_m_s2: float
    # agents.dynamic_response.ResponsePredictor: near q^r the command from the predicted
    # dynamic response (None: the capped kinematic law throughout)
    predictor: object = None

    def __getattr__(self, name):  # the wrapped law's fields (model, q_ref, robot, gain_per_s, ...)
        if name.startswith("__") or name == "law":
            raise AttributeError(name)  # copy and pickle look these up before the fields exist
        return getattr(self.law, name)

    def cap_per_s(self, q_h: np.ndarray) -> float:
        return self.schedule.cap_at(q_h, online=True) / self.law.period_s

    def plan(self, q_h: np.ndarray, t_s: float = 0.0) -> OnlinePlan:
        """The plan of the sample taken at ``t_s`` (its index ``round(t_s / T)`` for the
        predictor's count of lost samples)."""
        plan = self.law.plan(q_h, t_s)
        gain, u = plan.gain_per_s, plan.u
        cap = self.cap_per_s(q_h)
        if gain > cap:
            u, gain = u * (cap / gain), cap
        u = shape(u, gain, self.accel_m_s2)
        if self.predictor is not None:
            self.predictor.measure(int(round(t_s / self.law.period_s)), q_h)
            if self.predictor.active():
                u = self.predictor.command()
                # the gain along the kinematic direction w = -A e that this command amounts to
                w = -(np.asarray(self.law.model.jacobian(q_h)) @ (np.asarray(q_h) - self.law.q_ref))
                gain = float(u @ w / (w @ w)) if float(w @ w) > 0 else 0.0
            self.predictor.sent(u)
        return OnlinePlan(gain, plan.search, u)

    def reset(self) -> None:
        """Forget every sample planned so far (after a warm-up plan)."""
        if self.predictor is not None:
            self.predictor.reset()
