"""The fill-in rule and the list of compensations, each written once (issue 28, item 7).

The agents and the planner fill in a sample whose measurement has not come by its due instant
from the last measurement, at most FILL_IN_LIMIT in a row: one class, agents.predict.FillIns,
holds that rule and its counters for both. The expectations are hand counts on a schedule of
instants ``t_h = h T``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from skytow.agents import predict, stability
from skytow.agents.predict import FILL_IN_LIMIT, FillIns
from skytow.system import scenario as scenarios

ROOT = Path(__file__).resolve().parents[1]
T = 0.01
PACKAGES = ("transport", "plant", "sensor", "agents", "system", "results", "nodes", "orchestrator", "bench", "cli")


def test_a_fill_in_is_due_its_delay_after_its_sample_at_most_the_limit_in_a_row():
    fill_ins = FillIns(lambda h: h * T, 0.004)
    assert fill_ins.due_s(1) is None  # no measurement yet: nothing to fill in from
    q = np.arange(9.0)
    fill_ins.measured(0.0, q)
    assert fill_ins.due_s(1) == pytest.approx(0.014)
    for count in range(1, FILL_IN_LIMIT + 1):
        t_s, q_from = fill_ins.take()
        assert t_s == 0.0 and q_from is q and (fill_ins.in_a_row, fill_ins.count) == (count, count)
    assert FILL_IN_LIMIT == 3 and fill_ins.due_s(4) is None  # the limit: no more in a row
    fill_ins.measured(0.0, q)  # the same measurement again is no newer knowledge
    assert fill_ins.due_s(4) is None
    fill_ins.measured(0.05, q + 1)  # a newer one starts the count over; the total stays
    assert fill_ins.due_s(6) == pytest.approx(0.064) and (fill_ins.in_a_row, fill_ins.count) == (0, 3)
    assert fill_ins.last_measurement[0] == 0.05


def test_no_fill_in_without_instants_or_a_delay_and_none_beyond_the_horizon():
    q = np.zeros(9)
    for fill_ins in (FillIns(None, 0.004), FillIns(lambda h: h * T, 0.0)):
        fill_ins.measured(0.0, q)
        assert fill_ins.due_s(1) is None
    bounded = FillIns(lambda h: h * T, 0.004, horizon_s=0.024)
    bounded.measured(0.0, q)
    assert bounded.due_s(2) == pytest.approx(0.024)  # 24 ms after the measurement: within
    assert bounded.due_s(3) is None  # 34 ms: beyond the open loop allowed


def _defined(path: Path) -> set[str]:
    return {node.name for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, (ast.FunctionDef, ast.ClassDef))}


def test_the_agent_and_the_planner_share_the_one_fill_in_rule():
    """Neither node keeps a fill-in state or limit of its own; both construct the class."""
    for module in ("agents/node.py", "agents/planner.py"):
        source = (ROOT / module).read_text()
        for own in ("filled_in_a_row", "last_measurement", "FILL_IN_LIMIT =", "self.sample_time_s(self.last_h + 1)"):
            assert own not in source, (module, own)
        assert "FillIns(" in source, module
    assert "FillIns" in _defined(ROOT / "agents" / "predict.py")


def test_the_compensations_are_defined_once_and_everyone_reads_that_list():
    literal = []
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if (isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "COMPENSATIONS"
                                                         for t in node.targets)):
                    literal.append(str(path.relative_to(ROOT)))
    assert literal == ["agents/predict.py"]
    assert stability.COMPENSATIONS is predict.COMPENSATIONS is scenarios.COMPENSATIONS
    assert predict.COMPENSATIONS == ("none", "predict")


def _wall_offline(clock: str):
    """The far scenario, offline with prediction, a 29 ms budget (its instants t_h + 29 ms fall
    1 ms before the next sample), 22 ms per measurement hop (inside the budget)."""
    return scenarios.with_overrides(scenarios.load(ROOT / "scenarios" / "paper-far-online.toml"), {
        "control": {"mu": 1.983, "strategy": "offline", "compensation": "predict", "delay_budget_ms": 29.0,
                    "periods": 8},
        "network": {"latency_ms": 22.0}, "run": {"clock": clock}})


def _drive(scenario, *, agent_late_s: float, lost: set[int], end_s: float = 0.08, tick_s: float = 0.0005):
    """Agents and plant from the build, driven on a wall-like clock of ``tick_s`` ticks: the
    plant wakes on time, each agent ``agent_late_s`` after the instant it asked for (a busy
    host), a measurement of sample h reaches the agents 22 ms after t_h unless h is lost, and a
    command reaches the plant at the tick it was sent. Returns the plant's behaviour."""
    from skytow.system import build
    from skytow.transport.codec import make_message

    agents = [build.behaviour(f"agent-{i}", scenario, "offline", 25.0) for i in (1, 2, 3)]
    plant = build.behaviour("plant", scenario, "offline", 25.0)
    truth: dict[int, list] = {}
    measurements: list[tuple[float, int]] = []  # (deliver_s, h)
    to_plant = []
    seq = 0
    for tick in range(int(round(end_s / tick_s)) + 1):
        now = tick * tick_s
        for agent in agents:
            inbox = [make_message("measurement", sender="sensor", seq=h + 1, t_s=h * T, deliver_s=d,
                                  body={"h": h, "t_sample_s": h * T, "q": truth[h]})
                     for d, h in measurements if d <= now + 1e-12 and (d, h) not in agent.__dict__.setdefault("_seen", set())]
            for message in inbox:
                agent._seen.add((message.deliver_s, int(message.body["h"])))
            wake = agent.next_wakeup_s()
            if inbox or (wake is not None and wake + agent_late_s <= now + 1e-12):
                for outgoing in agent.step(now, inbox):
                    if outgoing.kind == "command":
                        seq += 1
                        to_plant.append(make_message("command", sender=agent.name, seq=seq, t_s=now, deliver_s=now,
                                                     body=outgoing.body))
        wake = plant.next_wakeup_s()
        if to_plant or (wake is not None and wake <= now + 1e-12):
            for outgoing in plant.step(now, to_plant):
                if outgoing.kind == "truth":
                    h = int(outgoing.body["h"])
                    truth[h] = outgoing.body["q"]
                    if h not in lost:
                        measurements.append((h * T + 0.022, h))
            to_plant = []
    return plant


def test_in_wall_time_a_fill_in_is_decided_before_its_instant_and_the_plant_applies_it_there():
    """Issue 28: a fill-in applies at ``t_h + d`` and, decided at that instant, reached the plant
    after it: the plant (awake on time for sample h + 3, 1 ms later) had moved past and dropped
    it as late, so the robots stood still for the sample the fill-in was for. Decided half a
    period before (wall time), with the agents 1.5 ms late at every wake-up, each robot's
    fill-in for the lost sample 1 is applied at its instant, t_1 + 29 ms, and none is late. In
    sim time the allowance is 0 (the onboard link takes no time): a fill-in is decided at its
    instant, as before."""
    from skytow.system import build

    wall, sim = _wall_offline("wall"), _wall_offline("sim")
    assert build.fill_in_allowance_s(wall, "offline") == pytest.approx(T / 2)
    assert build.fill_in_allowance_s(sim, "offline") == 0.0
    agent = build.behaviour("agent-1", wall, "offline", 25.0)
    agent.fill_ins.measured(0.0, wall.q0)
    agent.last_h = 0
    assert agent.next_wakeup_s() == pytest.approx(T + 0.029 - T / 2)  # decided 5 ms before t_1 + d
    (command,) = [o for o in agent.step(T + 0.029 - T / 2, []) if o.kind == "command"]
    assert command.body["h"] == 1 and command.body["apply_at_s"] == pytest.approx(T + 0.029)
    plant = _drive(wall, agent_late_s=0.0015, lost={1})
    assert plant.late_commands == 0
    for robot in plant.loop_delay_s:
        delays = {int(h): delay for h, delay in robot}
        assert delays[1] == pytest.approx(0.029, abs=1e-12)  # the fill-in, at its instant
        assert set(delays) == {0, 1, 2, 3, 4, 5}
    assert build.behaviour("agent-1", sim, "offline", 25.0).fill_ins.allowance_s == 0.0


def test_a_fill_in_allowance_must_lie_below_the_delay_it_is_taken_from():
    assert FillIns(lambda h: h * T, 0.004, allowance_s=0.0).allowance_s == 0.0
    fill_ins = FillIns(lambda h: h * T, 0.004, allowance_s=0.001)
    fill_ins.measured(0.0, np.zeros(9))
    assert fill_ins.due_s(1) == pytest.approx(0.013)
    for bad in (-0.001, 0.004, 0.005, float("nan")):
        with pytest.raises(ValueError, match=r"fill-in allowance_s: expected a number >= 0 and below the delay"):
            FillIns(lambda h: h * T, 0.004, allowance_s=bad)
