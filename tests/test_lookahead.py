"""Lookahead on the links' smallest delay (transport.runner, module docstring; issue 27 item 4):
the sim-time trace, deliveries and counters are those of the schedule without it, bit for
bit, in every scenario family; with a latency on the wireless links it takes fewer grants."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from skytow.system import build, simulate
from skytow.system import scenario as scenarios
from skytow.transport.link import LinkSpec
from skytow.transport.runner import Scheduler, smallest_delay_s

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
FAR = SCENARIOS / "paper-far-online.toml"


def _untimed(counters: dict) -> dict:
    """Without the compute times and what is counted from them (not reproducible)."""
    return counters | {"behaviour": {key: value for key, value in counters["behaviour"].items()
                                     if not key.startswith("compute_ms") and key != "missed_period"}}


def _counting(monkeypatch) -> list[int]:
    node_grants, next_grant = [], Scheduler.next_grant

    def counting(self, **kw):
        grant = next_grant(self, **kw)
        if grant is not None:
            node_grants.append(len(grant.work))
        return grant

    monkeypatch.setattr(Scheduler, "next_grant", counting)
    return node_grants


DELAYED = {"latency_ms": 5.0, "jitter_ms": 2.0, "loss": 0.1, "duplicate": 0.1, "seed": 3}
FAMILIES = {
    # family: (scenario file, overrides, strategies, whether lookahead must save grants)
    "paper": (FAR, {"control": {"periods": 40}}, ("offline", "online"), False),
    "paper-delayed": (FAR, {"control": {"periods": 40}, "network": DELAYED}, ("offline", "online"), True),
    "delay-predict": (FAR, {"control": {"periods": 40, "compensation": "predict"},
                            "network": {"latency_ms": 5.0}}, ("offline", "online"), True),
    "path": (SCENARIOS / "path-r2-point-to-point.toml", {"network": {"latency_ms": 4.0, "jitter_ms": 1.0}},
             ("online",), True),
    "dynamic-plant": (FAR, {"control": {"periods": 40}, "plant": {"model": "dynamic"},
                            "network": {"latency_ms": 3.0}}, ("online",), True),
    "cdpr6": (SCENARIOS / "cdpr6-far.toml", {"network": {"latency_ms": 3.0}}, ("online",), True),
}


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_lookahead_changes_no_digit_of_the_sim_time_run(family, monkeypatch):
    path, overrides, strategies, saves = FAMILIES[family]
    scenario = scenarios.with_overrides(scenarios.load(path), overrides)
    for strategy in strategies:
        gain = build.design_gain(scenario).gain_per_s
        node_grants = _counting(monkeypatch)
        ahead, ahead_runners = simulate.simulate_sampled(scenario, strategy, gain)
        with_lookahead, grants_with = sum(node_grants), len(node_grants)
        node_grants.clear()
        plain, plain_runners = simulate.simulate_sampled(scenario, strategy, gain, lookahead=False)
        assert ahead.t_s == plain.t_s and ahead.q == plain.q and ahead.error_norm == plain.error_norm, strategy
        np.testing.assert_array_equal(np.asarray(ahead.u), np.asarray(plain.u))
        assert ahead.gain_per_s == plain.gain_per_s
        assert ahead.deliveries == plain.deliveries and ahead.events == plain.events
        for name, runner in ahead_runners.items():
            mine, theirs = _untimed(runner.counters()), _untimed(plain_runners[name].counters())
            # The one value that may move, by ulps: a scheduled command (compensation) whose
            # apply_at_s lies a few ulps before the instant the plant was woken at. Granted
            # apart, the plant is past it and applies it at its own time; held back for it
            # (lookahead), the plant applies it at apply_at_s exactly. The trace is the same.
            ours_delay = mine["behaviour"].pop("loop_delay_s", None)
            plain_delay = theirs["behaviour"].pop("loop_delay_s", None)
            assert mine == theirs, (strategy, name)
            if ours_delay is not None:
                assert [[h for h, _ in robot] for robot in ours_delay] == [[h for h, _ in robot] for robot in plain_delay]
                np.testing.assert_allclose([d for robot in ours_delay for _, d in robot],
                                           [d for robot in plain_delay for _, d in robot], rtol=0, atol=1e-15)
        assert with_lookahead <= sum(node_grants)
        if saves and strategy == "online":
            assert grants_with < len(node_grants), (strategy, grants_with, len(node_grants))
        elif not saves:
            assert grants_with == len(node_grants)  # zero delay: nothing to look ahead on


@pytest.mark.parametrize(("spec", "smallest"), [
    (LinkSpec(), 0.0),
    (LinkSpec(latency_s=0.004), 0.004),
    (LinkSpec(latency_s=0.004, jitter_s=0.003), 0.004 - 0.003),
    (LinkSpec(latency_s=0.004, jitter_s=0.005), 0.0),  # clipped at 0
    (LinkSpec(latency_s=0.004, jitter_s=0.001, jitter_dist="normal"), 0.0),  # an unbounded tail
    (LinkSpec(latency_s=0.004, jitter_s=0.009, jitter_dist="exponential"), 0.004),  # only adds
])
def test_the_smallest_delay_is_below_every_draw(spec, smallest):
    from skytow.transport.link import LinkModel
    assert smallest_delay_s(spec) == pytest.approx(smallest, abs=1e-18)
    model = LinkModel(spec, 7, "measurement")
    delays = [delay for seq in range(2000) for delay in model.draw(seq).delays_s]
    assert min(delays) >= smallest_delay_s(spec)


def test_a_delayed_stream_ends_the_same_instant_walk_and_a_tiny_delay_does_not():
    graph = build.graph_of(scenarios.load(FAR))
    plain = Scheduler.for_graph(graph, "online", end_s=1.0)
    delayed = Scheduler.for_graph(graph, "online", end_s=1.0, wireless=LinkSpec(latency_s=0.001))
    # The plant's truth feeds the sensor at once; its measurement reaches the rest only later.
    assert plain._walk(["truth"]) == {"sensor", "planner", "agent-1", "agent-2", "agent-3", "plant"}
    assert delayed._walk(["truth"]) == {"sensor"}
    # A delay below half an ulp of the run's instants would round back onto the instant.
    tiny = Scheduler.for_graph(graph, "online", end_s=1.0, wireless=LinkSpec(latency_s=1e-17))
    assert tiny.delayed == frozenset() and 1.0 + 1e-17 == 1.0
    assert 0.5 + 2.3e-16 > 0.5 and Scheduler.for_graph(graph, "online", end_s=0.5, wireless=LinkSpec(
        latency_s=2.3e-16)).delayed == frozenset(graph.wireless())
    with pytest.raises(ValueError, match="reactions"):
        Scheduler({"a": ["x"]}, end_s=1.0, delayed=["x"])


@pytest.mark.live
def test_as_processes_the_run_with_lookahead_is_the_run_without(tmp_path, monkeypatch):
    """The node processes under the orchestrator's clock, ``SimClock.lookahead`` on and off (a
    5 ms latency: the plant's scheduled step waits for the agents' commands): the same trace
    bit for bit, and that trace is the in-process one."""
    from faultkit import MU, bus_run

    from skytow.orchestrator import clocks
    scenario = scenarios.with_overrides(scenarios.load(FAR), {
        "control": {"mu": MU, "periods": 30}, "run": {"clock": "sim"}, "network": {"latency_ms": 5.0}})
    path = tmp_path / "scenario.json"
    path.write_text(scenario.to_json())
    traces = {}
    for lookahead in (True, False):
        monkeypatch.setattr(clocks.SimClock, "lookahead", lookahead)
        bus, _ = bus_run(tmp_path / str(lookahead), "online", scenario=scenario, scenario_path=path)
        traces[lookahead] = bus.execute().trace
    ahead, plain = traces[True], traces[False]
    assert ahead.t_s == plain.t_s and ahead.q == plain.q and ahead.error_norm == plain.error_norm
    np.testing.assert_array_equal(np.asarray(ahead.u), np.asarray(plain.u))
    assert sorted(ahead.deliveries) == sorted(plain.deliveries)  # the orchestrator hears them in its own order
    in_process, _ = simulate.simulate_sampled(scenario, "online", build.design_gain(scenario).gain_per_s)
    assert ahead.q == in_process.q and ahead.error_norm == in_process.error_norm


def test_the_chained_ceiling_takes_each_turn_on_the_reports_of_the_turn_before():
    """bench.skeleton's chained replay (docs/performance.md, "Sim time by lookahead"): a node
    takes its turn once every node of the grant before has reported it, and not sooner."""
    from skytow.bench.skeleton import _Chain, _chain_of
    grants = [[("sensor", ["measurement"])], [("planner", ["command/planner"])],
              [("agent-1", ["command/robot/1"]), ("agent-2", ["command/robot/2"])], [("plant", ["truth"])],
              [("sensor", ["measurement"])]]
    assert _chain_of(grants, "plant") == [[3, ["truth"], ["agent-1", "agent-2"]]]
    sensor, plant = _Chain(_chain_of(grants, "sensor")), _Chain(_chain_of(grants, "plant"))
    assert sensor.predecessors() == {"plant"} and plant.predecessors() == {"agent-1", "agent-2"}
    assert sensor.ready() is None  # no go yet
    sensor.go(10)
    assert sensor.ready() == (10, ["measurement"]) and sensor.ready() is None
    plant.go(10)
    plant.heard("agent-1", 12)
    assert plant.ready() is None  # agent-2 has not reported
    plant.heard("agent-2", 11)
    assert plant.ready() is None  # a report of another step does not count
    plant.heard("agent-2", 12)
    assert plant.ready() == (13, ["truth"])
    sensor.heard("plant", 13)
    assert sensor.ready() == (14, ["measurement"]) and sensor.ready() is None
