"""The plant node's command book-keeping, driven by hand (issue 19, mutation testing).

The oracle is the model alone: with ``p_dot = u`` piecewise constant the robots move on
straight lines, ``p(t) = p(t0) + u (t - t0)``, and ``q`` is the model's inverse kinematics of
those positions continued from the previous ``q``. Counts (samples, commands applied, delays
recorded) are hand counts.
"""

from __future__ import annotations

import numpy as np
import pytest

from skytow.plant.node import PlantBehaviour
from skytow.transport.codec import make_message

T = 0.01
ROUNDING = 1e-9


def plant_at(model, q0, periods: int = 3) -> PlantBehaviour:
    return PlantBehaviour(model, q0, periods=periods, sample_time_s=lambda h: h * T)


def command(robot: int, u, *, h: int, deliver_s: float, hold_s: float = T, gain_per_s: float = 10.0):
    return make_message("command", sender=f"agent-{robot}", seq=h + 1, t_s=h * T, deliver_s=deliver_s,
                        body={"robot": robot, "h": h, "u": list(u), "gain_per_s": gain_per_s, "hold_s": hold_s,
                              "apply_at_s": deliver_s})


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
    assert set(plant.stats()) == {"commands_applied", "kinematics_failures", "late_commands", "loop_delay_s",
                                 "sample_lateness_s"}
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


# -- scheduled commands (compensation = "predict", issue 28 item 3) ------------------------------
def scheduled(robot: int, u, *, h: int, sent_s: float, apply_at_s: float, hold_s: float = T, seq: int | None = None):
    return make_message("command", sender=f"agent-{robot}", seq=h + 1 if seq is None else seq, t_s=sent_s,
                        deliver_s=sent_s, body={"robot": robot, "h": h, "u": list(u), "gain_per_s": 10.0,
                                                "hold_s": hold_s, "apply_at_s": apply_at_s})


def scheduled_plant(model, q0, periods: int = 4) -> PlantBehaviour:
    return PlantBehaviour(model, q0, periods=periods, sample_time_s=lambda h: h * T, scheduled=True)


def test_a_scheduled_command_applies_at_its_instant_whatever_the_plants_wake_up(model, q_ref):
    """Robot 1 at u1 from 4 ms for one period, robot 2 at u2 from 13 ms for 10 ms, both sent at
    once. One plant is woken at every instant, another only at 37 ms (a busy host): both give
    the exact truths p(t_h) = p0 + u (overlap of the hold with [0, t_h]), and the loop delays
    are the instants' (apply_at - t_h), not the wake-up's."""
    u1, u2 = np.array([0.02, -0.01, 0.015]), np.array([-0.01, 0.02, 0.005])
    inbox = [scheduled(1, u1, h=0, sent_s=0.001, apply_at_s=0.004),
             scheduled(2, u2, h=0, sent_s=0.001, apply_at_s=0.013)]
    p0 = model.positions(q_ref)

    def exact(t):
        return p0 + robot_u(1, u1) * min(max(t - 0.004, 0.0), T) + robot_u(2, u2) * min(max(t - 0.013, 0.0), T)

    on_time, late = scheduled_plant(model, q_ref), scheduled_plant(model, q_ref)
    seen_on_time = truths(on_time.step(0.0, [])) + truths(on_time.step(0.001, inbox))
    while (t := on_time.next_wakeup_s()) is not None and t < 0.035:
        seen_on_time += truths(on_time.step(t, []))
    seen_late = truths(late.step(0.0, [])) + truths(late.step(0.001, inbox)) + truths(late.step(0.037, []))
    assert [b["h"] for b in seen_on_time] == [b["h"] for b in seen_late] == [0, 1, 2, 3]
    for a, b in zip(seen_on_time, seen_late):
        t_h = a["h"] * T
        assert np.max(np.abs(np.array(a["p"]) - exact(t_h))) < ROUNDING
        assert np.max(np.abs(np.array(b["p"]) - exact(t_h))) < ROUNDING
        assert np.max(np.abs(np.array(b["q"]) - model.inverse(exact(t_h), q_ref))) < ROUNDING
    # Truth u is what is in force right after t_h: at 10 ms robot 1 only, at 20 ms robot 2 only.
    assert seen_late[1]["u"] == robot_u(1, u1).tolist() and seen_late[2]["u"] == robot_u(2, u2).tolist()
    delays = late.stats()["loop_delay_s"]
    assert delays[0] == [[0, pytest.approx(0.004, abs=1e-15)]] and delays[1] == [[0, pytest.approx(0.013, abs=1e-15)]]
    assert late.stats()["sample_lateness_s"] == pytest.approx([0.0, 0.027, 0.017, 0.007], abs=1e-15)
    assert late.stats()["late_commands"] == 0 and late.stats()["commands_applied"] == [1, 1, 0]


def test_scheduled_commands_apply_in_the_order_of_their_instants_not_of_their_arrival(model, q_ref):
    """Robot 1's command for 15 ms arrives before its command for 5 ms (sent later, overtaken):
    the one for 5 ms runs until 15 ms, then the other for its hold."""
    u_a, u_b = np.array([0.01, 0.0, 0.0]), np.array([0.0, 0.02, 0.0])
    plant = scheduled_plant(model, q_ref)
    plant.step(0.0, [])
    plant.step(0.002, [scheduled(1, u_b, h=1, sent_s=0.002, apply_at_s=0.015, seq=2),
                       scheduled(1, u_a, h=0, sent_s=0.002, apply_at_s=0.005, hold_s=0.05, seq=1)])
    (b,) = truths(plant.step(0.02, []))[-1:]
    p0 = model.positions(q_ref)
    assert np.max(np.abs(np.array(b["p"]) - (p0 + robot_u(1, u_a) * 0.01 + robot_u(1, u_b) * 0.005))) < ROUNDING


def test_a_scheduled_command_that_comes_after_the_plant_passed_its_instant_is_late(model, q_ref):
    """The plant is at 20 ms (sample 2 sent): a command for 15 ms is late, dropped, counted and
    warned once; a stop for 15 ms (the watchdog's) applies at once; one for 20 ms is on time."""
    plant = scheduled_plant(model, q_ref)
    plant.step(0.0, [])
    u3 = np.array([0.01, 0.0, 0.0])
    plant.step(0.001, [scheduled(1, u3, h=0, sent_s=0.001, apply_at_s=0.004, hold_s=1.0)])
    plant.step(0.02, [])
    out = plant.step(0.021, [scheduled(2, u3, h=1, sent_s=0.021, apply_at_s=0.015)])
    assert [(o.body["level"], o.body["text"]) for o in out if o.kind == "event"] == [
        ("warning", "robot 2, sample 1: the command came 5 ms after its instant: dropped; later ones are counted")]
    assert plant.step(0.022, [scheduled(3, u3, h=1, sent_s=0.022, apply_at_s=0.015)]) == []
    assert plant.stats()["late_commands"] == 2 and plant.stats()["commands_applied"] == [1, 0, 0]
    plant.step(0.023, [scheduled(1, np.zeros(3), h=1, sent_s=0.023, apply_at_s=0.015, seq=5),
                       scheduled(2, u3, h=2, sent_s=0.023, apply_at_s=0.02, seq=6)])
    (b,) = truths(plant.step(0.03, []))
    p0 = model.positions(q_ref)
    # Robot 1 moved 4 -> 20 ms and stopped there (the stop at once), robot 2 from 20 ms.
    expected = p0 + robot_u(1, u3) * 0.016 + robot_u(2, u3) * 0.01
    assert np.max(np.abs(np.array(b["p"]) - expected)) < ROUNDING
    assert plant.stats()["late_commands"] == 2 and plant.stats()["commands_applied"] == [2, 1, 0]
    # The late stop (gain 10 here, like a law's u = 0 at q^r) is no step of the loop: its delay
    # is not recorded; every recorded one is its instant's.
    delays = plant.stats()["loop_delay_s"]
    assert delays[0] == [[0, pytest.approx(0.004, abs=1e-15)]] and delays[1] == [[2, pytest.approx(0.0, abs=1e-15)]]


def test_the_sensor_labels_a_truth_with_its_sampling_instant_not_its_send_time(model, q_ref):
    """A plant that woke late sends sample 3's truth (exact at t_3) at 37 ms: the measurement's
    t_sample_s is t_3 from the schedule; without a schedule, the truth's send time."""
    from skytow.sensor.node import SensorBehaviour

    truth = make_message("truth", sender="plant", seq=3, t_s=0.037, deliver_s=0.037,
                         body={"h": 3, "q": q_ref.tolist(), "p": [0.0] * 9, "u": [0.0] * 9})
    (measurement,) = SensorBehaviour(sample_time_s=lambda h: h * T).step(0.037, [truth])
    assert measurement.body["t_sample_s"] == 3 * T and measurement.body["h"] == 3
    assert SensorBehaviour().step(0.037, [truth])[0].body["t_sample_s"] == 0.037


def test_the_trace_times_a_late_sent_truth_at_its_instant(model, q_ref):
    """The orchestrator's trace, like the sensor, times truth h by the schedule: a plant that woke
    late sends the truth of t_3 at 37 ms, and the trace's t of sample 3 is 30 ms (the instant q
    is of), so a tracked path's q^d is taken there too."""
    from skytow.system.trace import TraceRecorder
    from skytow.transport.codec import encode

    def truth(h, sent_s):
        return encode(make_message("truth", sender="plant", seq=h, t_s=sent_s, deliver_s=sent_s,
                                   body={"h": h, "q": q_ref.tolist(), "p": [0.0] * 9, "u": [0.0] * 9}))

    timed = TraceRecorder(strategy="offline", period_s=T, periods=3, q_ref=q_ref, sample_time_s=lambda h: h * T)
    untimed = TraceRecorder(strategy="offline", period_s=T, periods=3, q_ref=q_ref)
    for recorder in (timed, untimed):
        for h, sent in ((0, 0.0), (1, 0.012), (2, 0.02), (3, 0.037)):
            recorder.receive("truth", truth(h, sent))
    assert timed.trace().t_s == [0.0, T, 2 * T, 3 * T]
    assert untimed.trace().t_s == [0.0, 0.012, 0.02, 0.037]
