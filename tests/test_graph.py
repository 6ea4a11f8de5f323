"""The stream graph (transport/graph.py) is the one declaration of the topology: every real
behaviour's streams are its entry, the readers agree with it, and a wrong graph is refused."""

from __future__ import annotations

import pytest

from skytow.plant.model import N_ROBOTS
from skytow.system import build
from skytow.system import scenario as scenarios
from skytow.transport.graph import GRAPH, ROBOTS, NodeSpec, Stream, StreamGraph
from skytow.transport.runner import Scheduler

SCENARIO = scenarios.load(scenarios.SCENARIO_DIR / "paper-far-online.toml")


def test_the_graph_names_the_model_s_robots_and_the_paper_s_nodes():
    assert len(ROBOTS) == N_ROBOTS
    assert GRAPH.node_names("offline") == ("plant", "sensor", "agent-1", "agent-2", "agent-3")
    assert GRAPH.node_names("online") == GRAPH.node_names("offline") + ("planner",)
    assert GRAPH.wireless() == ("measurement", "command/planner", "fallback/1", "fallback/2", "fallback/3")
    assert [GRAPH.publisher(key) for key in GRAPH.robot_commands()] == ["agent-1", "agent-2", "agent-3"]


@pytest.mark.parametrize("strategy", ["offline", "online"])
def test_every_behaviour_s_streams_are_its_entry_in_the_graph(strategy):
    for name in GRAPH.node_names(strategy):
        node = build.behaviour(name, SCENARIO, strategy, 25.0)
        assert (node.name, node.subscriptions, node.publications) == \
            (name, GRAPH.node(name).subscribes, GRAPH.node(name).publishes)
        node.warm_up()  # part of the protocol: every kind has it


def test_the_plant_answers_a_command_only_with_an_event_at_the_same_instant():
    reactions = GRAPH.reactions("online")
    assert reactions["plant"] == {key: ("event",) for key in GRAPH.robot_commands()}
    assert reactions["planner"] == {"measurement": ("command/planner", "event"), "reference": ("event",),
                                    **{f"fallback/{i}": ("event",) for i in (1, 2, 3)}}
    # An agent's fallback report holds no one back at its instant (not awaited).
    assert reactions["agent-2"] == {"measurement": ("command/robot/2", "event"),
                                    "command/planner": ("command/robot/2", "event"), "reference": ("event",)}
    assert GRAPH.node("agent-2").reacts()["measurement"] == ("command/robot/2", "fallback/2", "event")
    assert reactions["sensor"] == {"truth": ("measurement",)}


def test_the_sim_clock_and_the_wiring_read_the_graph():
    scheduler = Scheduler.for_graph(GRAPH, "offline", end_s=1.0)
    assert scheduler.nodes == GRAPH.node_names("offline")
    assert scheduler.receivers["measurement"] == ["agent-1", "agent-2", "agent-3"]
    runner = build.runner("agent-2", SCENARIO, "online", 25.0)
    assert set(runner.links) == set(GRAPH.wireless())
    assert runner.senders == {"measurement": {"sensor"}, "command/planner": {"planner"}, "reference": {"ros2-bridge"}}


def test_compose_access_covers_every_node_of_either_strategy():
    from skytow.orchestrator.external import compose_streams

    publications, subscriptions = compose_streams()
    assert set(publications) == set(subscriptions) == set(GRAPH.node_names("online"))
    assert publications["agent-3"] == ("command/robot/3", "fallback/3", "event") and subscriptions["plant"] == GRAPH.robot_commands()


@pytest.mark.parametrize("nodes, streams, says", [
    ((NodeSpec("a", ("x",), ()),), (), "a subscribes to 'x', which no stream declares"),
    ((NodeSpec("a", (), ("x",)), NodeSpec("b", (), ())), (Stream("x", "k", "b"),), "a publishes 'x', declared as b's"),
    ((NodeSpec("a", ("x",), (), reactions={"y": ()}), NodeSpec("b", (), ("x",))), (Stream("x", "k", "b"),),
     "a's reactions name streams it does not subscribe to: \\['y'\\]"),
    ((NodeSpec("a", (), ()),), (Stream("x", "k", "a"),), "'x' names 'a' as its publisher, which does not publish it"),
])
def test_a_wrong_graph_is_refused_naming_what_is_wrong(nodes, streams, says):
    with pytest.raises(ValueError, match=says):
        StreamGraph(nodes, streams)


def test_an_unknown_node_or_strategy_is_named():
    with pytest.raises(ValueError, match="expected one of plant, sensor, agent-1"):
        GRAPH.node("agent-9")
    with pytest.raises(scenarios.ScenarioError, match="strategy: a run needs one of offline, online"):
        build.node_names("continuous")
