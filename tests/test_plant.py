"""The plant behaviour's own checks: its singularity and slack-cable warnings, said once per
crossing, and the health check behind them, computed once per configuration."""

from __future__ import annotations

import numpy as np
import pytest

from skytow.plant.node import SIGMA_MIN_WARNING, PlantBehaviour
from skytow.transport.codec import make_message

PERIOD_S = 0.01


def plant_at(model, q0, periods: int = 10) -> PlantBehaviour:
    return PlantBehaviour(model, q0, periods=periods, sample_time_s=lambda h: h * PERIOD_S)


def events(out) -> list[tuple[str, str]]:
    return [(o.body["level"], o.body["text"]) for o in out if o.kind == "event"]


def command(robot: int, u, *, h: int = 0, seq: int = 0):
    return make_message("command", sender=f"agent-{robot}", seq=seq, t_s=h * PERIOD_S, deliver_s=h * PERIOD_S,
                        body={"robot": robot, "h": h, "u": list(u), "gain_per_s": 10.0, "hold_s": PERIOD_S,
                              "apply_at_s": h * PERIOD_S})


def inverted(model, q_ref) -> np.ndarray:
    """The platform mirrored above the robots: the same robot positions, cables that push
    (negative tensions; test_model holds that)."""
    q = q_ref.copy()
    q[:3] = -q_ref[:3]
    q[5] = 2 * model.radius_m * np.sin(q_ref[0])
    return q


def test_a_healthy_configuration_samples_without_warnings(model, q_ref):
    plant = plant_at(model, q_ref)
    out = plant.step(0.0, [])
    assert [o.kind for o in out] == ["truth"]
    np.testing.assert_array_equal(out[0].body["q"], q_ref)


def test_near_a_singularity_it_warns_once_and_says_when_it_cleared(model, q_ref):
    near = np.array([np.deg2rad(101.0)] * 3 + [0.0] * 6)  # equal angles near 101.8 deg: singular
    assert model.sigma_min(near) < SIGMA_MIN_WARNING < model.sigma_min(q_ref)
    plant = plant_at(model, near)
    out = plant.step(0.0, [])
    first = events(out)
    assert len(first) == 1 and first[0][0] == "warning" and first[0][1].startswith("near a singularity: ")
    assert [o.body["node"] for o in out if o.kind == "event"] == ["plant"]
    assert f"{model.sigma_min(near):.3g}" in first[0][1]
    assert events(plant.step(PERIOD_S, [])) == []  # still there: not said again
    plant.q = q_ref.copy()
    cleared = events(plant.step(2 * PERIOD_S, []))
    assert len(cleared) == 1 and cleared[0][0] == "info" and cleared[0][1].startswith("cleared: near a singularity")


def test_a_cable_that_would_push_is_a_slack_warning(model, q_ref):
    plant = plant_at(model, inverted(model, q_ref))
    said = events(plant.step(0.0, []))
    assert [level for level, _ in said] == ["warning"]
    assert said[0][1].startswith("a cable would go slack: min tension ")
    assert f"{float(np.min(model.cable_tensions(inverted(model, q_ref)))):.3g}" in said[0][1]


class CountingModel:
    """The model, counting the health computations the plant asks of it."""

    def __init__(self, model):
        self.model, self.calls = model, 0

    def __getattr__(self, name):
        return getattr(self.model, name)

    def sigma_min(self, q):
        self.calls += 1
        return self.model.sigma_min(q)


def test_the_health_check_runs_once_per_configuration(model, q_ref):
    counting = CountingModel(model)
    plant = plant_at(counting, q_ref)
    for h in range(4):  # the robots hold still: q does not change
        plant.step(h * PERIOD_S, [])
    assert plant.next_sample == 4 and counting.calls == 1
    # Robot 1 moves for one period: a new q at the next sample, checked afresh.
    plant.step(4 * PERIOD_S, [command(1, [0.01, 0.0, 0.0], h=4)])
    plant.step(5 * PERIOD_S, [])
    assert not np.array_equal(plant.q, q_ref)
    assert counting.calls == 2
    assert plant._health() == pytest.approx((model.sigma_min(plant.q), float(np.min(model.cable_tensions(plant.q)))),
                                            rel=0, abs=0)


class FixedHealth:
    """The model with sigma_min(A_q) and the smallest tension set by the test."""

    def __init__(self, model, sigma: float, tension: float):
        self.model, self.sigma, self.tension = model, sigma, tension

    def __getattr__(self, name):
        return getattr(self.model, name)

    def sigma_min(self, q):
        return self.sigma

    def cable_tensions(self, q):
        return np.full(6, self.tension)


def test_the_warnings_start_strictly_below_their_thresholds(model, q_ref):
    """sigma_min exactly at SIGMA_MIN_WARNING and a tension of exactly 0 N (a cable just taut)
    are no warnings; just below each, the warning is said."""
    assert events(plant_at(FixedHealth(model, SIGMA_MIN_WARNING, 0.0), q_ref).step(0.0, [])) == []
    below = events(plant_at(FixedHealth(model, np.nextafter(SIGMA_MIN_WARNING, 0.0), -1e-300), q_ref).step(0.0, []))
    assert [text.split(":")[0] for _, text in below] == ["near a singularity", "a cable would go slack"]
