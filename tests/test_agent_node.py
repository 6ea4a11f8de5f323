"""The agent node's policies, driven by hand (issue 19, mutation testing of agents/node.py).

The oracles do not come from the agent: the offline command is ``u_i = -k A^(i)(q) (q - q_ref)``
with ``A^(i)`` robot i's three rows of the model's own Jacobian (not the fast per-robot rows the
law uses); a prediction is the model's inverse kinematics of the robots moved on straight
lines by the commands already issued; counts, instants and event texts are hand counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from skytow.agents.laws import OfflineAgentLaw
from skytow.agents.node import AgentBehaviour
from skytow.agents.predict import FILL_IN_LIMIT
from skytow.transport.codec import make_message

T = 0.01
K = 25.0  # 1/s
OFFSET = np.array([0.01, -0.02, 0.005, 0.01, 0.0, -0.01, 0.02, 0.01, -0.005])  # rad, m: q - q_ref


def agent(model, q_ref, robot: int = 2, *, mode: str = "offline", hold_s: float = T, watchdog_s: float = 3 * T,
          fallback_after_s: float | None = None, max_age_s: float = math.inf, compensation: str = "none",
          delay_budget_s: float = 0.0, sample_time_s=None) -> AgentBehaviour:
    return AgentBehaviour(OfflineAgentLaw(model, q_ref, K, robot), mode=mode, hold_s=hold_s, watchdog_s=watchdog_s,
                          fallback_after_s=fallback_after_s, max_age_s=max_age_s, compensation=compensation,
                          delay_budget_s=delay_budget_s, sample_time_s=sample_time_s)


def measured(q, h: int, t_sample_s: float, deliver_s: float):
    return make_message("measurement", sender="sensor", seq=h + 1, t_s=t_sample_s, deliver_s=deliver_s,
                        body={"h": h, "t_sample_s": t_sample_s, "q": np.asarray(q, dtype=float).tolist()})


def plan(u9, h: int, t_sample_s: float, deliver_s: float, *, apply_at_s: float | None = None,
         gain_per_s: float = 7.0, hold_s: float = T):
    return make_message("plan", sender="planner", seq=h + 1, t_s=t_sample_s, deliver_s=deliver_s,
                        body={"h": h, "t_sample_s": t_sample_s, "u": list(u9), "gain_per_s": gain_per_s,
                              "hold_s": hold_s, "apply_at_s": t_sample_s if apply_at_s is None else apply_at_s})


def law_oracle(model, q_ref, q) -> np.ndarray:
    """Every robot's offline velocity, (9,), from the model's full Jacobian."""
    return -K * (model.jacobian(q) @ (q - q_ref))


def rows(robot: int) -> slice:
    return slice(3 * robot - 3, 3 * robot)


def commands(out):
    return [o for o in out if o.kind == "command"]


def events(out):
    said = [o for o in out if o.kind == "event"]
    assert all(o.stream == "event" and o.body["node"].startswith("agent-") for o in said)
    return [(o.body["level"], o.body["text"]) for o in said]


# -- construction -------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, match", [
    ({"mode": "centralised"}, r"mode: expected 'offline' or 'online', got 'centralised'"),
    ({"compensation": "smith"}, r"compensation: expected one of none, predict, got 'smith'"),
    ({"delay_budget_s": -0.001}, r"delay_budget_s: expected a number >= 0, got -0.001"),
    ({"delay_budget_s": float("nan")}, r"delay_budget_s: expected a number >= 0, got nan"),
])
def test_bad_settings_are_named(model, q_ref, kwargs, match):
    with pytest.raises(ValueError, match=match):
        agent(model, q_ref, **kwargs)


def test_a_zero_budget_is_allowed_and_the_names_are_robot_is(model, q_ref):
    node = agent(model, q_ref, robot=3, delay_budget_s=0.0)
    assert node.name == "agent-3" and node.robot == 3
    assert node.subscriptions == ("measurement", "command/planner", "reference")
    assert node.publications == ("command/robot/3", "fallback/3", "event")
    assert node.next_wakeup_s() is None
    assert node.stats() == {"commands": 0, "watchdog_stops": 0, "fallback_commands": 0, "stale": 0, "too_old": 0,
                            "late": 0, "fallback_reports": 0, "filled_in": 0}


# -- offline, commands on arrival --------------------------------------------------------------
@pytest.mark.parametrize("robot", [1, 2, 3])
def test_the_offline_command_is_the_robots_rows_of_the_law(model, q_ref, robot):
    node = agent(model, q_ref, robot=robot, hold_s=0.02)
    q = q_ref + OFFSET
    (command,) = node.step(0.004, [measured(q, 0, 0.0, 0.004)])
    assert command.stream == f"command/robot/{robot}" and command.kind == "command"
    assert set(command.body) == {"robot", "h", "u", "gain_per_s", "hold_s", "apply_at_s"}
    assert (command.body["robot"], command.body["h"], command.body["gain_per_s"], command.body["hold_s"],
            command.body["apply_at_s"]) == (robot, 0, K, 0.02, 0.004)  # applied on arrival: sent now
    assert np.max(np.abs(np.array(command.body["u"]) - law_oracle(model, q_ref, q)[rows(robot)])) < 1e-12
    assert node.stats()["commands"] == 1


def test_a_sample_older_than_the_last_one_acted_on_is_stale(model, q_ref):
    node = agent(model, q_ref)
    q = q_ref + OFFSET
    assert len(node.step(0.03, [measured(q, 3, 0.03, 0.03)])) == 1
    assert node.step(0.031, [measured(q, 2, 0.02, 0.031)]) == []  # older
    assert node.step(0.032, [measured(q, 3, 0.03, 0.032)]) == []  # the same sample again
    assert node.stats()["stale"] == 2 and node.stats()["commands"] == 1
    assert len(node.step(0.04, [measured(q, 4, 0.04, 0.04)])) == 1 and node.stats()["stale"] == 2


def test_the_first_sample_may_be_sample_zero(model, q_ref):
    node = agent(model, q_ref)
    (command,) = node.step(0.0, [measured(q_ref + OFFSET, 0, 0.0, 0.0)])
    assert command.body["h"] == 0 and node.stats()["stale"] == 0


def test_a_measurement_exactly_max_age_old_is_still_used(model, q_ref):
    node = agent(model, q_ref, max_age_s=0.25, watchdog_s=10.0)  # 0.25 and 0.75 - 0.5 are exact in binary
    assert len(node.step(0.75, [measured(q_ref + OFFSET, 0, 0.5, 0.75)])) == 1
    assert node.step(1.0, [measured(q_ref + OFFSET, 1, 0.7, 1.0)]) == []  # 0.3 s old
    assert node.stats()["too_old"] == 1
    # Two too old and a fresh one in one inbox: both counted, the fresh one still used.
    out = node.step(2.0, [measured(q_ref + OFFSET, 2, 1.5, 1.9), measured(q_ref + OFFSET, 3, 1.6, 1.95),
                          measured(q_ref + OFFSET, 4, 1.875, 2.0)])
    assert [c.body["h"] for c in commands(out)] == [4] and node.stats()["too_old"] == 3


# -- the watchdog -------------------------------------------------------------------------------
def test_the_watchdog_stops_a_moving_robot_exactly_watchdog_after_its_last_input(model, q_ref):
    node = agent(model, q_ref, hold_s=10.0, watchdog_s=0.25)
    node.step(0.5, [measured(q_ref + OFFSET, 4, 0.5, 0.5)])
    assert node.next_wakeup_s() == 0.75
    assert node.step(0.7, []) == []
    stop, warning = node.step(0.75, [])
    assert stop.stream == "command/robot/2"
    assert stop.body == {"robot": 2, "h": 4, "u": [0.0, 0.0, 0.0], "gain_per_s": 0.0, "hold_s": 10.0, "apply_at_s": 0.75}
    assert warning.stream == "event" and warning.body["level"] == "warning" and warning.body["node"] == "agent-2"
    assert warning.body["text"] == "watchdog: no input for 0.25 s, robot stopped"
    assert node.stats()["watchdog_stops"] == 1 and node.stats()["commands"] == 2
    assert node.next_wakeup_s() is None and node.step(2.0, []) == []  # stopped: nothing more to stop
    node.step(3.0, [measured(q_ref + OFFSET, 5, 3.0, 3.0)])
    assert len(node.step(3.25, [])) == 2 and node.stats()["watchdog_stops"] == 2


def test_a_robot_commanded_to_stand_still_needs_no_watchdog(model, q_ref):
    node = agent(model, q_ref, watchdog_s=0.02)
    (command,) = node.step(0.0, [measured(q_ref, 0, 0.0, 0.0)])  # no error: u = 0
    assert command.body["u"] == [0.0, 0.0, 0.0]
    assert node.next_wakeup_s() is None and node.step(1.0, []) == []
    assert node.stats()["watchdog_stops"] == 0


def test_every_command_restarts_the_watchdog(model, q_ref):
    node = agent(model, q_ref, watchdog_s=0.25)
    node.step(0.0, [measured(q_ref + OFFSET, 0, 0.0, 0.0)])
    node.step(0.125, [measured(q_ref + OFFSET, 1, 0.125, 0.125)])
    assert node.next_wakeup_s() == 0.375
    assert node.step(0.25, []) == []


# -- online: relaying the planner, falling back ---------------------------------------------------
def test_online_the_agent_relays_its_rows_of_the_plan_and_ignores_measurements(model, q_ref):
    node = agent(model, q_ref, robot=3, mode="online", fallback_after_s=0.05)
    u9 = np.arange(1.0, 10.0) / 100
    (command,) = node.step(0.004, [plan(u9, 0, 0.0, 0.004, gain_per_s=7.5)])
    assert command.body == {"robot": 3, "h": 0, "u": [0.07, 0.08, 0.09], "gain_per_s": 7.5, "hold_s": T,
                            "apply_at_s": 0.004}
    assert node.next_wakeup_s() == 0.004 + 3 * T  # a relayed command starts the watchdog too
    assert node.step(0.01, [measured(q_ref + OFFSET, 1, 0.01, 0.01)]) == []  # the planner will answer it
    assert node.step(0.011, [plan(u9, 0, 0.0, 0.011)]) == []  # a repeated plan is stale
    assert node.stats()["stale"] == 1 and node.stats()["fallback_commands"] == 0


def test_offline_the_agent_ignores_the_planner(model, q_ref):
    node = agent(model, q_ref)
    assert node.step(0.0, [plan(np.ones(9), 0, 0.0, 0.0)]) == []
    assert node.stats()["commands"] == 0


def test_a_silent_planner_makes_the_agent_fall_back_after_exactly_its_patience_and_back(model, q_ref):
    node = agent(model, q_ref, robot=1, mode="online", fallback_after_s=0.25, watchdog_s=10.0)
    q = q_ref + OFFSET
    assert node.step(0.125, [measured(q, 0, 0.125, 0.125)]) == []  # silent since t = 0 for 0.125 s
    warning, command = node.step(0.25, [measured(q, 1, 0.25, 0.25)])  # silent 0.25 s: falls back
    assert warning.kind == "event" and warning.body["level"] == "warning"
    assert warning.body["text"] == "planner silent for 0.25 s: falling back to the offline gain"
    assert command.body["h"] == 1 and command.body["gain_per_s"] == K
    assert np.max(np.abs(np.array(command.body["u"]) - law_oracle(model, q_ref, q)[rows(1)])) < 1e-12
    (second,) = node.step(0.375, [measured(q, 2, 0.375, 0.375)])  # still falling back: no second warning
    assert second.kind == "command" and node.stats()["fallback_commands"] == 2
    info, relayed = node.step(0.5, [plan(np.ones(9), 3, 0.5, 0.5)])
    assert events([info]) == [("info", "planner heard again: relaying its commands")]
    assert relayed.body["u"] == [1.0, 1.0, 1.0]
    (again,) = node.step(0.5625, [plan(np.ones(9), 4, 0.5625, 0.5625)])  # heard: said once, not again
    assert again.kind == "command" and again.body["h"] == 4
    assert node.step(0.625, [measured(q, 4, 0.625, 0.625)]) == []  # heard 0.0625 s ago
    assert node.stats()["fallback_commands"] == 2
    # Silent again since 0.5625 s: at 0.8125 s that is 0.25 s.
    warning, _ = node.step(0.8125, [measured(q, 5, 0.8125, 0.8125)])
    assert warning.body["text"] == "planner silent for 0.25 s: falling back to the offline gain"


def test_without_fallback_a_silent_planner_leaves_the_robot_to_the_hold(model, q_ref):
    node = agent(model, q_ref, mode="online", fallback_after_s=None)
    assert node.step(100.0, [measured(q_ref + OFFSET, 0, 100.0, 100.0)]) == []
    assert node.stats()["commands"] == 0


def test_the_measurement_is_seen_before_the_plan_delivered_with_it(model, q_ref):
    """One inbox, the plan listed first, both delivered at 0.5 s: the measurement (silence 0.5 s
    > 0.25 s) makes the agent fall back for sample 5, then the plan is heard (info) and its
    sample 5 is stale. In the other order the plan would be relayed and nothing said."""
    node = agent(model, q_ref, mode="online", fallback_after_s=0.25)
    out = node.step(0.5, [plan(np.ones(9), 5, 0.5, 0.5), measured(q_ref + OFFSET, 5, 0.5, 0.5)])
    assert [o.kind for o in out] == ["event", "command", "event"]
    assert [level for level, _ in events(out)] == ["warning", "info"]
    assert commands(out)[0].body["gain_per_s"] == K and node.stats()["stale"] == 1


def test_an_inbox_is_taken_in_delivery_order(model, q_ref):
    node = agent(model, q_ref)
    q = q_ref + OFFSET
    out = node.step(0.5, [measured(q, 2, 0.2, 0.3), measured(q, 1, 0.1, 0.2)])  # delivered 0.2 then 0.3
    assert [c.body["h"] for c in commands(out)] == [1, 2] and node.stats()["stale"] == 0


# -- scheduled application (predict) -----------------------------------------------------------
def predicting(model, q_ref, robot: int = 2, **kwargs) -> AgentBehaviour:
    return agent(model, q_ref, robot=robot, compensation="predict", delay_budget_s=0.004,
                 sample_time_s=lambda h: h * T, **kwargs)


def test_with_prediction_a_command_goes_out_at_once_with_its_instant(model, q_ref):
    """Sent as soon as it is computed, with its apply_at_s: the plant applies it then (an agent
    that held it to its instant released it late on a busy host, issue 28)."""
    node = predicting(model, q_ref)
    q = q_ref + OFFSET
    (command,) = node.step(0.001, [measured(q, 0, 0.0, 0.001)])
    assert command.body["apply_at_s"] == 0.004 and command.body["hold_s"] == T
    assert node.next_wakeup_s() == 0.014  # nothing more to release: sample 1's fill-in is next
    assert command.body["gain_per_s"] == K and command.body["h"] == 0
    # Nothing issued before it: the prediction is the measured q itself.
    assert np.max(np.abs(np.array(command.body["u"]) - law_oracle(model, q_ref, q)[rows(2)])) < 1e-12
    assert node.stats()["predictions"] >= 1 and node.stats()["commands"] == 1


def test_a_measurement_after_its_instant_is_late_dropped_and_warned_once(model, q_ref):
    node = agent(model, q_ref, compensation="predict", delay_budget_s=0.004)  # no schedule: no fill-ins
    q = q_ref + OFFSET
    out = node.step(0.005, [measured(q, 0, 0.0, 0.005)])  # instant 0.004: 1 ms late
    assert commands(out) == [] and node.stats()["late"] == 1
    assert events(out) == [("warning", "sample 0: a measurement arrived 1 ms after its instant "
                                       "(delay budget 4 ms): dropped; later ones are counted")]
    assert node.step(0.016, [measured(q, 1, 0.01, 0.016)]) == [] and node.stats()["late"] == 2
    at = 0.02 + 0.004  # exactly at its instant
    (on_time,) = node.step(at, [measured(q, 2, 0.02, at)])  # scheduled and released in the same step
    assert on_time.kind == "command" and on_time.body["h"] == 2


def test_a_planners_command_goes_to_the_robot_at_once_with_its_apply_at(model, q_ref):
    node = predicting(model, q_ref, robot=1, mode="online", fallback_after_s=0.05)
    u9 = np.arange(1.0, 10.0) / 100
    (command,) = node.step(0.002, [plan(u9, 0, 0.0, 0.002, apply_at_s=0.004)])
    assert command.body["apply_at_s"] == 0.004 and node.next_wakeup_s() == 0.004 + 3 * T
    assert command.body["u"] == [0.01, 0.02, 0.03] and command.body["h"] == 0 and command.body["gain_per_s"] == 7.0
    out = node.step(0.02, [plan(u9, 1, 0.01, 0.02, apply_at_s=0.014)])
    assert commands(out) == [] and node.stats()["late"] == 1
    assert events(out) == [("warning", "sample 1: the planner's command arrived 6 ms after its instant "
                                       "(delay budget 4 ms): dropped; later ones are counted")]


def test_a_lost_sample_is_filled_in_from_the_model_up_to_the_limit(model, q_ref):
    """Sample 0 measured, then nothing. The fill-in for sample h is due at t_h + d and its
    command is the law at the model's inverse kinematics of the robots moved by the commands
    issued so far (each held one period from its instant), continued from q_0."""
    node = predicting(model, q_ref)
    q0 = q_ref + OFFSET
    node.step(0.0, [measured(q0, 0, 0.0, 0.0)])
    node.step(0.004, [])
    u_all = [law_oracle(model, q_ref, q0)]
    for h in range(1, FILL_IN_LIMIT + 1):
        assert node.next_wakeup_s() == pytest.approx(h * T + 0.004, abs=1e-15)
        assert node.step(h * T + 0.003, []) == []  # not yet due
        (command,) = node.step(h * T + 0.004, [])
        moved = sum(u * T for u in u_all)  # every command issued so far has run its full hold
        q_hat = model.inverse(model.positions(q0) + moved, q0)
        u_all.append(law_oracle(model, q_ref, q_hat))
        assert command.body["h"] == h and command.body["gain_per_s"] == K
        assert np.max(np.abs(np.array(command.body["u"]) - u_all[-1][rows(2)])) < 1e-9
    assert node.stats()["filled_in"] == FILL_IN_LIMIT
    # The limit reached: only the watchdog is left to wake the agent.
    assert node.next_wakeup_s() == pytest.approx(FILL_IN_LIMIT * T + 0.004 + node.watchdog_s, abs=1e-15)
    assert commands(node.step(FILL_IN_LIMIT * T + 0.004 + 0.01, [])) == []
    # A measurement again: the count of fill-ins in a row starts over.
    node.step(0.05, [measured(q0, 5, 0.05, 0.05)])
    assert node.fill_ins.in_a_row == 0


def test_no_fill_in_without_a_budget_or_in_online_mode(model, q_ref):
    q0 = q_ref + OFFSET
    no_budget = agent(model, q_ref, compensation="predict", delay_budget_s=0.0, sample_time_s=lambda h: h * T,
                      watchdog_s=1.0)
    no_budget.step(0.0, [measured(q0, 0, 0.0, 0.0)])
    assert no_budget.next_wakeup_s() == 1.0  # the watchdog only
    online = predicting(model, q_ref, mode="online", fallback_after_s=0.5, watchdog_s=1.0)
    online.step(0.0, [plan(np.ones(9), 0, 0.0, 0.0, apply_at_s=0.004)])
    online.step(0.004, [])
    online.step(0.005, [measured(q0, 1, 0.005, 0.005)])
    assert online.next_wakeup_s() == 1.004  # the planner answers: no fill-in, the watchdog only


def test_with_prediction_the_budget_not_max_age_says_how_old_a_sample_may_be(model, q_ref):
    """max_age 2 ms, budget 4 ms: a sample 3 ms old is within the budget and used; one 5 ms old
    is beyond both: too old (dropped before it could be late). Without prediction the 3 ms old
    one is too old."""
    node = agent(model, q_ref, compensation="predict", delay_budget_s=0.004, max_age_s=0.002, watchdog_s=10.0)
    q = q_ref + OFFSET
    assert len(commands(node.step(0.003, [measured(q, 0, 0.0, 0.003)]))) == 1
    assert node.stats()["too_old"] == 0
    assert node.step(0.015, [measured(q, 1, 0.01, 0.015)]) == []
    assert node.stats()["too_old"] == 1 and node.stats()["late"] == 0
    plain = agent(model, q_ref, max_age_s=0.002)
    assert plain.step(0.003, [measured(q, 0, 0.0, 0.003)]) == [] and plain.stats()["too_old"] == 1


def test_online_with_prediction_the_planner_has_its_budget_on_top_of_the_patience(model, q_ref):
    """fallback 0.25 s, budget 0.125 s: the planner's answer is due 0.125 s after the sample,
    so silence counts from then; the agent falls back at 0.375 s of silence, not before."""
    node = agent(model, q_ref, mode="online", fallback_after_s=0.25, compensation="predict",
                 delay_budget_s=0.125, watchdog_s=10.0)
    q = q_ref + OFFSET
    assert node.step(0.3125, [measured(q, 0, 0.3125, 0.3125)]) == []
    out = node.step(0.375, [measured(q, 1, 0.375, 0.375)])
    assert events(out) == [("warning", "planner silent for 0.375 s: falling back to the offline gain")]
    (command,) = commands(out)
    assert command.body["apply_at_s"] == 0.5  # for its instant
    assert np.max(np.abs(np.array(command.body["u"]) - law_oracle(model, q_ref, q)[rows(2)])) < 1e-12
    assert command.body["gain_per_s"] == K and node.stats()["fallback_commands"] == 1
    node.step(0.625, [measured(q, 2, 0.625, 0.625)])
    assert node.stats()["fallback_commands"] == 2


def test_without_prediction_the_budget_adds_nothing_to_the_patience(model, q_ref):
    node = agent(model, q_ref, mode="online", fallback_after_s=0.25, delay_budget_s=0.125, watchdog_s=10.0)
    warning, command = node.step(0.25, [measured(q_ref + OFFSET, 0, 0.25, 0.25)])
    assert warning.body["level"] == "warning" and command.kind == "command"


def test_an_agent_that_hears_the_planner_again_fills_nothing_in(model, q_ref):
    node = agent(model, q_ref, mode="online", fallback_after_s=0.25, compensation="predict", hold_s=0.125,
                 delay_budget_s=0.0625, sample_time_s=lambda h: h * 0.125, watchdog_s=10.0)
    q = q_ref + OFFSET
    node.step(0.375, [measured(q, 3, 0.375, 0.375)])  # falls back
    node.step(0.4375, [])
    assert node.next_wakeup_s() == 0.5625  # a fill-in is due
    node.step(0.5, [plan(np.ones(9), 4, 0.5, 0.5, apply_at_s=0.5625)])  # heard again
    assert node.falling_back is False
    node.step(0.5625, [])
    assert node.next_wakeup_s() == 0.5625 + 10.0  # the watchdog only: no fill-in of sample 5
    assert node.stats()["filled_in"] == 0


@pytest.mark.parametrize("hold_s, first_h, filled", [
    (0.0625, 0, [1, 2]),  # d + 4 holds = 0.3125 s: sample 2's fill-in is exactly at that horizon, allowed
    (0.05625, 2, [3]),  # 0.45 T: sample 4's fill-in would be 0.3125 s open loop, beyond 0.2875 s
])
def test_fill_ins_stop_where_the_open_loop_would_outlast_the_budget_and_four_holds(model, q_ref, hold_s, first_h,
                                                                                      filled):
    """T = 0.125 s, d = 0.0625 s. Fill-ins go on (up to the limit) while the command being
    filled in lies at most d + (limit + 1) holds after the last measurement: hand counts."""
    node = agent(model, q_ref, compensation="predict", hold_s=hold_s, delay_budget_s=0.0625,
                 sample_time_s=lambda h: h * 0.125, watchdog_s=10.0)
    t0 = first_h * 0.125
    node.step(t0, [measured(q_ref + OFFSET, first_h, t0, t0)])
    node.step(t0 + 0.0625, [])
    seen = []
    while (t := node.next_wakeup_s()) is not None and t < 5.0:
        seen += [c.body["h"] for c in commands(node.step(t, []))]
    assert seen == filled and node.stats()["filled_in"] == len(filled)


def test_a_measurement_is_predicted_to_its_instant_by_the_model(model, q_ref):
    """Sample 0's command (own rows of u0 for every robot, by the common law) runs from 4 ms for
    one period; sample 1, taken at 10 ms, applies at 14 ms: the prediction is the model's
    inverse kinematics of the robots moved by u0 for 4 ms, continued from q_1."""
    node = predicting(model, q_ref, watchdog_s=10.0)
    q0, q1 = q_ref + OFFSET, q_ref + 0.5 * OFFSET
    node.step(0.0, [measured(q0, 0, 0.0, 0.0)])
    node.step(0.004, [])
    u0 = law_oracle(model, q_ref, q0)
    (command,) = node.step(0.011, [measured(q1, 1, 0.01, 0.011)])
    assert command.body["apply_at_s"] == 0.014
    q_hat = model.inverse(model.positions(q1) + u0 * (0.014 - 0.01), q1)
    assert np.max(np.abs(np.array(command.body["u"]) - law_oracle(model, q_ref, q_hat)[rows(2)])) < 1e-9
    assert np.max(np.abs(np.array(command.body["u"]) - law_oracle(model, q_ref, q1)[rows(2)])) > 1e-6


def test_the_defaults_are_no_compensation_no_budget_and_no_age_limit(model, q_ref):
    node = AgentBehaviour(OfflineAgentLaw(model, q_ref, K, 1), mode="offline", hold_s=T, watchdog_s=1.0,
                          fallback_after_s=None)
    assert node.delay_budget_s == 0.0 and node.predictor is None
    (command,) = node.step(1e6, [measured(q_ref + OFFSET, 0, 0.0, 1e6)])  # a million seconds old: used
    assert command.body["h"] == 0 and "predictions" not in node.stats()


def test_a_prediction_the_cables_cannot_follow_is_an_error_event_and_no_command(model, q_ref, monkeypatch):
    from skytow.agents.predict import CommandPredictor
    from skytow.plant.model import KinematicsError

    def out_of_reach(self, q, t_s, to_s, **kwargs):
        raise KinematicsError("out of reach")

    node = predicting(model, q_ref, watchdog_s=10.0)
    node.step(0.0, [measured(q_ref + OFFSET, 0, 0.0, 0.0)])
    node.step(0.004, [])
    monkeypatch.setattr(CommandPredictor, "predict", out_of_reach)
    out = node.step(0.011, [measured(q_ref + OFFSET, 1, 0.01, 0.011)])
    assert [o.body for o in out] == [{"level": "error", "text": "sample 1: no prediction (out of reach); no command",
                                      "node": "agent-2"}]
    # The fill-in of sample 2 (its measurement never comes) fails the same way.
    out = node.step(0.024, [])
    assert [o.body for o in out] == [{"level": "error", "text": "sample 2: no prediction (out of reach); no command",
                                      "node": "agent-2"}]
    assert node.stats()["filled_in"] == 1 and node.stats()["commands"] == 1


def test_fill_ins_while_falling_back_are_fallback_commands(model, q_ref):
    """Online, predicting, the planner silent: sample 3's measurement makes the agent fall back
    (silence 0.375 s >= patience 0.25 + budget 0.0625 s); sample 4's never comes and is filled
    in at t_4 + d = 0.5625 s. Hand count: two fallback commands, one of them a fill-in."""
    node = agent(model, q_ref, mode="online", fallback_after_s=0.25, compensation="predict", hold_s=0.125,
                 delay_budget_s=0.0625, sample_time_s=lambda h: h * 0.125, watchdog_s=10.0)
    q = q_ref + OFFSET
    out = node.step(0.375, [measured(q, 3, 0.375, 0.375)])
    assert [level for level, _ in events(out)] == ["warning"] and len(commands(out)) == 1
    assert commands(node.step(0.4375, [])) == []
    assert node.next_wakeup_s() == 0.5625
    fill_in, report = node.step(0.5625, [])
    assert fill_in.body["h"] == 4
    assert node.stats()["fallback_commands"] == 2 and node.stats()["filled_in"] == 1
    # Each fallback command is reported to the planner, all robots' rows, with its instant.
    assert (report.stream, report.kind) == ("fallback/2", "plan")
    assert report.body["h"] == 4 and report.body["apply_at_s"] == 0.5625 and report.body["t_sample_s"] == 0.5
    assert report.body["u"][3:6] == fill_in.body["u"] and len(report.body["u"]) == 9
    assert report.body["hold_s"] == 0.125 and report.body["gain_per_s"] == K
    assert node.stats()["fallback_reports"] == 2


def test_the_budget_in_the_late_warning_is_in_milliseconds(model, q_ref):
    node = agent(model, q_ref, compensation="predict", delay_budget_s=0.0095)
    out = node.step(0.011, [measured(q_ref + OFFSET, 0, 0.0, 0.011)])
    assert events(out) == [("warning", "sample 0: a measurement arrived 1.5 ms after its instant "
                                       "(delay budget 9.5 ms): dropped; later ones are counted")]


def test_plans_in_one_inbox_go_out_together_each_with_its_instant(model, q_ref):
    """Two plans in one inbox, sample 1 for 0.5 s and sample 2 for 0.45 s: both go out at once,
    each with its own instant (the plant applies them in the order of their instants,
    tests/test_plant_node.py)."""
    node = predicting(model, q_ref, mode="online", fallback_after_s=10.0, watchdog_s=10.0)
    u9 = np.arange(1.0, 10.0) / 100
    out = node.step(0.25, [plan(u9, 1, 0.2, 0.25, apply_at_s=0.5), plan(2 * u9, 2, 0.21, 0.25, apply_at_s=0.45)])
    assert [(c.body["h"], c.body["apply_at_s"]) for c in commands(out)] == [(1, 0.5), (2, 0.45)]
    assert node.next_wakeup_s() == 0.5 + 10.0


@pytest.mark.parametrize("compensation", ["none", "predict"])
def test_warm_up_computes_and_keeps_nothing(model, q_ref, compensation):
    node = agent(model, q_ref, compensation=compensation, delay_budget_s=0.004)
    before = (dict(node.stats()), node.last_h, node.fill_ins.last_measurement, node.last_input_s, node.moving)
    node.warm_up()
    assert (dict(node.stats()), node.last_h, node.fill_ins.last_measurement, node.last_input_s, node.moving) == before
    assert node.next_wakeup_s() is None


# -- the law's instant (a tracking law reads it) ------------------------------------------------------
@dataclass(frozen=True)
class InstantsLaw(OfflineAgentLaw):
    """The offline law, remembering the instant ``t_s`` each command was asked for: a tracking
    law's feedforward and ``q^d`` are read at that instant, so it must be the right one."""

    asked: list = field(default_factory=list)

    def command(self, q_h, t_s=0.0):
        self.asked.append(t_s)
        return super().command(q_h, t_s)

    def command_all(self, q, t_s=0.0):
        self.asked.append(t_s)
        return super().command_all(q, t_s)


def instants_agent(model, q_ref, **kwargs) -> AgentBehaviour:
    return AgentBehaviour(InstantsLaw(model, q_ref, K, 2), mode="offline", hold_s=T, watchdog_s=3 * T,
                          fallback_after_s=None, **kwargs)


def test_without_prediction_the_law_is_asked_at_the_sample_instant(model, q_ref):
    node = instants_agent(model, q_ref)
    (command,) = node.step(0.032, [measured(q_ref + OFFSET, 3, 0.03, 0.032)])
    assert node.law.asked == [0.03] and command.body["h"] == 3


def test_with_prediction_the_law_is_asked_at_each_commands_instant_fill_ins_too(model, q_ref):
    """Sample 0 (t = 0) with a 4 ms budget applies at 4 ms; its fill-in, sample 1, at 14 ms."""
    node = instants_agent(model, q_ref, compensation="predict", delay_budget_s=0.004, sample_time_s=lambda h: h * T)
    node.step(0.002, [measured(q_ref + OFFSET, 0, 0.0, 0.002)])
    assert node.law.asked == [0.004]
    node.step(0.004, [])
    (fill_in,) = node.step(0.014, [])
    assert fill_in.body["h"] == 1 and node.law.asked == [0.004, 0.014]


def test_a_repeated_measurement_does_not_start_the_fill_ins_over(model, q_ref):
    """Sample 0, then two fill-ins (samples 1, 2), then sample 0's measurement once more (long
    after its instant: late): it is no newer knowledge of q, so the fill-ins in a row go on
    counting from 2 and only sample 3 is filled in, then none."""
    node = predicting(model, q_ref, watchdog_s=1.0)
    q0 = q_ref + OFFSET
    node.step(0.0, [measured(q0, 0, 0.0, 0.0)])
    node.step(0.004, [])
    for h in (1, 2):
        (command,) = node.step(h * T + 0.004, [])
        assert command.body["h"] == h
    assert commands(node.step(0.025, [measured(q0, 0, 0.0, 0.025)])) == [] and node.stats()["late"] == 1
    (command,) = node.step(0.034, [])
    assert command.body["h"] == 3 and node.fill_ins.in_a_row == FILL_IN_LIMIT
    assert node.next_wakeup_s() == pytest.approx(0.034 + 1.0)
    assert commands(node.step(0.044, [])) == [] and node.stats()["filled_in"] == 3


def test_a_late_first_measurement_is_not_filled_in_after_its_instant(model, q_ref):
    """Sample 0's measurement arrives 3 ms after its instant (budget 5 ms): it is dropped as late.
    Its sample's instant (5 ms) is past, so a fill-in for it now would be the shifted step that
    dropping a late input avoids; the next command is sample 1's fill-in, at t_1 + d = 15 ms."""
    node = agent(model, q_ref, compensation="predict", delay_budget_s=0.005, sample_time_s=lambda h: h * T)
    out = node.step(0.008, [measured(q_ref + OFFSET, 0, 0.0, 0.008)])
    assert node.stats()["late"] == 1
    assert commands(out) == []
    assert node.next_wakeup_s() == pytest.approx(0.015)


def test_a_late_measurement_after_the_fill_in_limit_fills_in_no_past_samples(model, q_ref):
    """Sample 0 measured, samples 1-3 filled in (the limit), samples 4-6 lost; sample 7's
    measurement arrives 2 ms after its instant (t_7 + d = 74 ms): dropped as late. It is the
    newest knowledge of q, but samples 4 to 7 are past their instants: filling them in now
    would be a burst of shifted steps. The next command is sample 8's fill-in, at 84 ms."""
    node = predicting(model, q_ref, watchdog_s=1.0)
    q0 = q_ref + OFFSET
    node.step(0.0, [measured(q0, 0, 0.0, 0.0)])
    node.step(0.004, [])
    for h in (1, 2, 3):
        (command,) = node.step(h * T + 0.004, [])
        assert command.body["h"] == h
    out = node.step(0.076, [measured(q0, 7, 0.07, 0.076)])
    assert commands(out) == [] and node.stats()["late"] == 1 and node.stats()["filled_in"] == 3
    assert node.next_wakeup_s() == pytest.approx(0.084)
    (command,) = node.step(0.084, [])
    assert command.body["h"] == 8


def test_a_command_sent_after_its_instant_keeps_its_instant_for_the_plant_to_drop(model, q_ref):
    """Woken 5 ms after sample 1's fill-in was due (t_1 + d = 14 ms), the agent still sends it
    with apply_at_s 14 ms, the instant it was predicted for: the plant drops it as late rather
    than apply it 5 ms shifted (it once went out stamped with the late wake-up)."""
    node = predicting(model, q_ref, watchdog_s=10.0)
    node.step(0.001, [measured(q_ref + OFFSET, 0, 0.0, 0.001)])
    out = commands(node.step(0.019, []))
    assert [c.body["apply_at_s"] for c in out] == [0.014]
