"""The plant node's command book-keeping, driven by hand (issue 19, mutation testing).

The oracle is the model alone: with ``p_dot = u`` piecewise constant the robots move on
straight lines, ``p(t) = p(t0) + u (t - t0)``, and ``q`` is the model's inverse kinematics of
those positions continued from the previous ``q``. Counts (samples, commands applied, delays
recorded) are hand counts.
"""

from __future__ import annotations

import numpy as np
import pytest

from plant.node import PlantBehaviour
from transport.codec import make_message

T = 0.01
ROUNDING = 1e-9


def plant_at(model, q0, periods: int = 3) -> PlantBehaviour:
    return PlantBehaviour(model, q0, periods=periods, sample_time_s=lambda h: h * T)


def command(robot: int, u, *, h: int, deliver_s: float, hold_s: float = T, gain_per_s: float = 10.0):
    return make_message("command", sender=f"agent-{robot}", seq=h + 1, t_s=h * T, deliver_s=deliver_s,
                        body={"robot": robot, "h": h, "u": list(u), "gain_per_s": gain_per_s, "hold_s": hold_s})


def truths(out):
    return [o.body for o in out if o.kind == "truth"]


def robot_u(robot: int, u3) -> np.ndarray:
    u = np.zeros(9)
    u[3 * (robot - 1): 3 * robot] = u3
    return u


def test_a_truth_at_each_of_the_periods_plus_one_instants_then_no_wake_up(model, q_ref):
    plant = plant_at(model, q_ref, periods=2)
    assert plant.next_wakeup_s() == 0.0
    hs = []
    while (t := plant.next_wakeup_s()) is not None:
        out = truths(plant.step(t, []))
        hs += [b["h"] for b in out]
        for b in out:
            assert np.max(np.abs(np.array(b["q"]) - q_ref)) == 0.0  # nothing commanded: it stays
            assert np.max(np.abs(np.array(b["p"]) - model.positions(q_ref))) < ROUNDING
            assert b["u"] == [0.0] * 9
    assert hs == [0, 1, 2] and plant.stats()["sample_lateness_s"] == [0.0, 0.0, 0.0]
    assert truths(plant.step(0.05, [])) == []


def test_a_command_moves_its_robot_on_a_straight_line_until_its_hold_expires(model, q_ref):
    plant = plant_at(model, q_ref, periods=3)
    plant.step(0.0, [])
    u3 = np.array([0.02, -0.01, 0.015])
    out = plant.step(0.002, [command(2, u3, h=0, deliver_s=0.002, hold_s=0.013)])  # until 0.015
    assert truths(out) == []
    assert plant.next_wakeup_s() == pytest.approx(T)
    (b1,) = truths(plant.step(T, []))
    p1 = model.positions(q_ref) + robot_u(2, u3) * (T - 0.002)
    assert np.max(np.abs(np.array(b1["p"]) - p1)) < ROUNDING
    assert np.max(np.abs(np.array(b1["q"]) - model.inverse(p1, q_ref))) < 1e-8
    assert np.array(b1["u"]) == pytest.approx(robot_u(2, u3), abs=1e-15)  # in force after t_1
    # The expiry is a wake-up of its own; at it the robot stops.
    assert plant.next_wakeup_s() == pytest.approx(0.015)
    assert truths(plant.step(0.015, [])) == []
    assert plant.next_wakeup_s() == pytest.approx(2 * T)
    (b2,) = truths(plant.step(2 * T, []))
    p2 = model.positions(q_ref) + robot_u(2, u3) * (0.015 - 0.002)
    assert np.max(np.abs(np.array(b2["p"]) - p2)) < ROUNDING
    assert b2["u"] == [0.0] * 9
    assert plant.stats()["commands_applied"] == [0, 1, 0]


def test_a_command_expiring_at_a_sample_is_not_in_force_after_it(model, q_ref):
    plant = plant_at(model, q_ref, periods=3)
    plant.step(0.0, [command(1, [0.01, 0.0, 0.0], h=0, deliver_s=0.0, hold_s=T)])
    (b1,) = truths(plant.step(T, []))
    assert b1["u"] == [0.0] * 9
    (b2,) = truths(plant.step(2 * T, []))
    assert np.array(b2["p"]) == pytest.approx(model.positions(q_ref) + robot_u(1, [0.01, 0, 0]) * T, abs=ROUNDING)


def test_loop_delays_are_recorded_for_commands_of_the_run_with_a_positive_gain_only(model, q_ref):
    plant = plant_at(model, q_ref, periods=3)
    plant.step(0.0, [])
    plant.step(0.004, [command(1, [0, 0, 0], h=0, deliver_s=0.004),
                       command(2, [0, 0, 0], h=0, deliver_s=0.004, gain_per_s=0.0),  # a stop, not a plan
                       command(3, [0, 0, 0], h=0, deliver_s=0.004, gain_per_s=1e-9)])
    plant.step(0.0435, [command(1, [0, 0, 0], h=3, deliver_s=0.0435),
                        command(3, [0, 0, 0], h=4, deliver_s=0.0435)])  # beyond the run's periods
    delays = plant.stats()["loop_delay_s"]
    assert [[h for h, _ in robot] for robot in delays] == [[0, 3], [], [0]]
    assert delays[0][0][1] == pytest.approx(0.004, abs=1e-15) and delays[0][1][1] == pytest.approx(0.0135, abs=1e-15)
    assert delays[2][0][1] == pytest.approx(0.004, abs=1e-15)
    assert plant.stats()["commands_applied"] == [2, 1, 2]


def test_a_late_step_samples_once_and_records_how_late(model, q_ref):
    plant = plant_at(model, q_ref, periods=3)
    plant.step(0.0, [])
    (b,) = truths(plant.step(0.0123, []))
    assert b["h"] == 1 and plant.stats()["sample_lateness_s"] == pytest.approx([0.0, 0.0023], abs=1e-15)
    assert plant.next_wakeup_s() == pytest.approx(2 * T)


def test_where_the_cables_cannot_follow_the_robots_stop_and_the_plant_carries_on(model, q_ref):
    plant = plant_at(model, q_ref, periods=3)
    plant.step(0.0, [command(1, [1000.0, 0.0, 0.0], h=0, deliver_s=0.0, hold_s=1.0)])  # 10 m in a period: out of reach
    out = plant.step(T, [])
    errors = [o.body for o in out if o.kind == "event" and o.body["level"] == "error"]
    assert len(errors) == 1 and errors[0]["text"].startswith("robots stopped at t = 0.01 s: ") and errors[0]["node"] == "plant"
    (b,) = truths(out)
    assert b["u"] == [0.0] * 9 and plant.stats()["kinematics_failures"] == 1
    assert plant.next_wakeup_s() == pytest.approx(2 * T)  # the stopped command's expiry is gone
    (b2,) = truths(plant.step(2 * T, []))
    assert b2["q"] == b["q"]  # stopped: it stays where the model last held
    assert set(plant.stats()) == {"commands_applied", "kinematics_failures", "loop_delay_s", "sample_lateness_s"}
    # A second command out of reach: a second failure, counted.
    plant.step(2 * T, [command(1, [1000.0, 0.0, 0.0], h=2, deliver_s=2 * T, hold_s=1.0)])
    plant.step(3 * T, [])
    assert plant.stats()["kinematics_failures"] == 2


def test_once_every_period_is_sampled_and_no_hold_runs_nothing_is_due(model, q_ref):
    plant = plant_at(model, q_ref, periods=1)
    plant.step(0.0, [command(1, [0.01, 0.0, 0.0], h=0, deliver_s=0.0, hold_s=0.005)])
    assert plant.next_wakeup_s() == 0.005  # the hold's expiry comes before the last sample
    plant.step(0.005, [])
    plant.step(T, [])
    assert plant.next_wakeup_s() is None  # the expired holds are inf, not wake-ups


def test_a_command_stepped_after_its_hold_ran_out_moves_nothing(model, q_ref):
    """Wall time, a late step: a command delivered at 2 ms with a hold of 8 ms is handed to the
    plant only at 10 ms, when its hold is over. By hand: it is never in force, the robot stays
    where it was at the next sample, and the expiry asks for no wake-up."""
    plant = plant_at(model, q_ref, periods=3)
    plant.step(0.0, [])
    (b1,) = truths(plant.step(T, [command(1, [0.01, 0.0, 0.0], h=0, deliver_s=0.002, hold_s=0.008)]))
    assert b1["u"] == [0.0] * 9 and plant.next_wakeup_s() == 2 * T
    (b2,) = truths(plant.step(2 * T, []))
    assert np.max(np.abs(np.array(b2["p"]) - model.positions(q_ref))) < ROUNDING
    assert plant.stats()["commands_applied"] == [1, 0, 0]


class CountingPhysics:
    """A stand-in physics that records what the plant hands it: the plant's contract with
    its physics (plant.physics) is advance, sample, truth_velocities, stats and warm_up."""

    def __init__(self, model, q0, *, stats: dict):
        self.q, self.p = np.array(q0, dtype=float), model.positions(q0)
        self._stats, self.calls = stats, []

    def warm_up(self):
        self.calls.append("warm_up")

    def advance(self, t_s, u):
        self.calls.append(("advance", t_s))
        return [("warning", f"advanced to {t_s:g}")]

    def sample(self, h, t_s):
        self.calls.append(("sample", h, t_s))

    def truth_velocities(self, u):
        return 2.0 * u

    def stats(self):
        return dict(self._stats)


def test_a_given_physics_is_the_one_used_and_its_stats_and_events_go_out(model, q_ref):
    physics = CountingPhysics(model, q_ref, stats={"slack_cable_samples": 4})
    plant = PlantBehaviour(model, q_ref, periods=2, sample_time_s=lambda h: h * T, physics=physics)
    assert plant.physics is physics
    plant.warm_up()
    plant.step(0.0, [command(1, [0.01, 0.0, 0.0], h=0, deliver_s=0.0, hold_s=1.0)])
    out = plant.step(T, [])
    assert [o.body for o in out if o.kind == "event"] == [{"level": "warning", "text": "advanced to 0.01",
                                                           "node": "plant"}]
    assert [(o.stream, o.kind) for o in out if o.kind != "event"] == [("truth", "truth")]
    (truth,) = truths(out)
    assert truth["u"] == pytest.approx(list(robot_u(1, [0.02, 0.0, 0.0])), abs=0.0)
    assert physics.calls == ["warm_up", ("sample", 0, 0.0), ("advance", T), ("sample", 1, T)]
    assert plant.stats()["dynamic"] == {"slack_cable_samples": 4}


def test_the_kinematic_plant_has_no_physics_stats_and_warm_up_needs_none(model, q_ref):
    plant = plant_at(model, q_ref)
    plant.warm_up()  # the kinematic physics has nothing to load
    assert "dynamic" not in plant.stats()
    physics = CountingPhysics(model, q_ref, stats={})
    plant = PlantBehaviour(model, q_ref, periods=2, sample_time_s=lambda h: h * T, physics=physics)
    assert "dynamic" not in plant.stats()


def test_one_robots_hold_expiring_leaves_the_others_commands_whole(model, q_ref):
    """Robots 1 and 3 expire at 4 ms while robot 2's command runs on: by hand, at the next
    sample only robot 2's velocity is in force, all three of its components."""
    plant = plant_at(model, q_ref, periods=3)
    u1, u2, u3 = [0.01, 0.02, 0.03], [0.04, 0.05, 0.06], [0.07, 0.08, 0.09]
    plant.step(0.0, [command(1, u1, h=0, deliver_s=0.0, hold_s=0.004), command(2, u2, h=0, deliver_s=0.0),
                     command(3, u3, h=0, deliver_s=0.0, hold_s=0.004)])
    assert plant.next_wakeup_s() == 0.004
    plant.step(0.004, [])
    assert plant.u.tolist() == [0.0] * 3 + u2 + [0.0] * 3
    (b,) = truths(plant.step(T, []))
    assert b["u"] == [0.0] * 9  # robot 2's hold (one period from 0) ends at the sample
    p = model.positions(q_ref) + robot_u(1, u1) * 0.004 + robot_u(2, u2) * T + robot_u(3, u3) * 0.004
    assert np.max(np.abs(np.array(b["p"]) - p)) < ROUNDING


def test_the_middle_robots_hold_expiring_leaves_its_neighbours_commands_whole(model, q_ref):
    """Robot 2 expires at 4 ms while robots 1 and 3 run on: by hand, only u[3:6] is zeroed,
    robot 3's first component u[6] (the slot next to robot 2's) stays in force."""
    plant = plant_at(model, q_ref, periods=3)
    u1, u2, u3 = [0.01, 0.02, 0.03], [0.04, 0.05, 0.06], [0.07, 0.08, 0.09]
    plant.step(0.0, [command(1, u1, h=0, deliver_s=0.0), command(2, u2, h=0, deliver_s=0.0, hold_s=0.004),
                     command(3, u3, h=0, deliver_s=0.0)])
    plant.step(0.004, [])
    assert plant.u.tolist() == u1 + [0.0] * 3 + u3
    (b,) = truths(plant.step(T, []))
    p = model.positions(q_ref) + robot_u(1, u1) * T + robot_u(2, u2) * 0.004 + robot_u(3, u3) * T
    assert np.max(np.abs(np.array(b["p"]) - p)) < ROUNDING
