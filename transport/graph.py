"""The stream graph, declared once: which streams exist, who publishes and who subscribes to
each, which cross the wireless link, and which same-instant reactions each node has.

Everything that needs the topology reads it from here: the behaviours (their subscriptions and
publications), the wiring (:mod:`system.build`: the links of the wireless streams, the allowed
sender of each stream), the sim-time clock (:meth:`transport.runner.Scheduler.for_graph`), the
trace and the recording (which streams are truth, robot commands, wireless), the access rules
of a secure run and of compose, the launcher and the CLI (the node names). It is plain data:
no behaviour is built to learn a stream's name.

Adding a node kind is its behaviour plus one :class:`NodeSpec` here (and its construction in
:func:`system.build.behaviour`).

Same-instant reactions: a message delivered to a node at ``t`` may make it send, at that same
``t``, on some of its publications. By default it may send on all of them; a node that answers
later says so (the plant answers a robot command only at its next sample instant, so a command
can make it send only an ``event`` at once). The sim clock holds a node back while something
due at the same instant can still reach it through these reactions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

from skytow.transport import codec
from skytow.transport import strategy as strategies

ROS2_BRIDGE = "ros2-bridge"
# NodeSpec.runs: in every strategy's runs, only in those whose strategy needs it, in none.
RUNS = ("every", "needed", "none")


@dataclass(frozen=True)
class Stream:
    """One stream: its key below ``skytow/<run>/``, the codec kind it carries, its one
    publisher, and whether the link model impairs it (wireless) or it is onboard or physical."""

    key: str
    kind: str
    publisher: str
    wireless: bool = False
    # False: no receiver waits for it at the instant it is sent (what it carries is read by
    # later steps only); one that comes at that instant after the receiver's step is applied
    # in a further step at the same instant.
    awaited: bool = True


@dataclass(frozen=True)
class NodeSpec:
    """One node: the runs it is in (``runs``: every strategy's; ``"needed"``: those whose
    :class:`transport.strategy.Strategy` needs it; ``"none"``: outside every schedule), what
    it subscribes to and publishes, and its same-instant reactions (subscribed stream -> the
    publications it may cause at once; a stream not named may cause every publication)."""

    name: str
    subscribes: tuple[str, ...]
    publishes: tuple[str, ...]
    runs: str = "every"
    reactions: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.runs not in RUNS:
            raise ValueError(f"stream graph: {self.name}'s runs: expected one of {RUNS}, got {self.runs!r}")

    @property
    def strategies(self) -> tuple[str, ...]:
        """The registered strategies whose runs have this node."""
        if self.runs == "none":
            return ()
        return tuple(name for name in strategies.names()
                     if self.runs == "every" or self.name in strategies.get(name).needs)

    def reacts(self) -> dict[str, tuple[str, ...]]:
        """Every subscribed stream -> the publications a message on it may cause at once."""
        return {stream: tuple(self.reactions.get(stream, self.publishes)) for stream in self.subscribes}


class StreamGraph:
    """The nodes and streams of a run (module docstring); checked whole when built."""

    def __init__(self, nodes: tuple[NodeSpec, ...], streams: tuple[Stream, ...], agents: tuple[int, ...] | None = None):
        self.agents = default_agents() if agents is None else tuple(agents)
        self.nodes = MappingProxyType({node.name: node for node in nodes})
        self.streams = MappingProxyType({stream.key: stream for stream in streams})
        self._check()

    def _check(self) -> None:
        for node in self.nodes.values():
            for key in node.subscribes:
                if key not in self.streams:
                    raise ValueError(f"stream graph: {node.name} subscribes to {key!r}, which no stream declares")
            for key in node.publishes:
                if key not in self.streams and key != "event":
                    raise ValueError(f"stream graph: {node.name} publishes {key!r}, which no stream declares")
                if key in self.streams and self.streams[key].publisher != node.name:
                    raise ValueError(f"stream graph: {node.name} publishes {key!r}, declared as "
                                     f"{self.streams[key].publisher}'s")
            unknown = set(node.reactions) - set(node.subscribes)
            if unknown:
                raise ValueError(f"stream graph: {node.name}'s reactions name streams it does not subscribe to: "
                                 f"{sorted(unknown)}")
        for stream in self.streams.values():
            if stream.key not in self.nodes.get(stream.publisher, NodeSpec("", (), ())).publishes:
                raise ValueError(f"stream graph: {stream.key!r} names {stream.publisher!r} as its publisher, "
                                 "which does not publish it")

    def node(self, name: str) -> NodeSpec:
        try:
            return self.nodes[name]
        except KeyError:
            raise ValueError(f"node: expected one of {', '.join(self.nodes)}, got {name!r}") from None

    def node_names(self, strategy: str) -> tuple[str, ...]:
        """The nodes a run of ``strategy`` needs, in launch order."""
        needs = strategies.get(strategy).needs
        unknown = [name for name in needs if name not in self.nodes or self.nodes[name].runs != "needed"]
        if unknown:
            raise ValueError(f"strategy {strategy}: needs {unknown[0]!r}, which is no node a strategy may need "
                             f"({', '.join(n for n, node in self.nodes.items() if node.runs == 'needed')})")
        return tuple(name for name, node in self.nodes.items()
                     if node.runs == "every" or (node.runs == "needed" and name in needs))

    def all_node_names(self) -> tuple[str, ...]:
        return tuple(self.nodes)

    def subscriptions(self, strategy: str) -> dict[str, tuple[str, ...]]:
        return {name: self.nodes[name].subscribes for name in self.node_names(strategy)}

    def publications(self, strategy: str) -> dict[str, tuple[str, ...]]:
        return {name: self.nodes[name].publishes for name in self.node_names(strategy)}

    def reactions(self, strategy: str) -> dict[str, dict[str, tuple[str, ...]]]:
        """Node -> subscribed stream -> the publications the clock holds receivers back for (a
        stream that is not awaited holds no one back)."""
        awaited = {key for key, stream in self.streams.items() if stream.awaited} | {"event"}
        return {name: {stream: tuple(out for out in outs if out in awaited)
                       for stream, outs in self.nodes[name].reacts().items()}
                for name in self.node_names(strategy)}

    def publisher(self, key: str) -> str:
        return self.streams[key].publisher

    def wireless(self) -> tuple[str, ...]:
        """The streams the link model impairs; every other one is onboard or physical (clean)."""
        return tuple(key for key, stream in self.streams.items() if stream.wireless)

    def robot_commands(self) -> tuple[str, ...]:
        """The streams the plant applies, one per agent of the graph's system."""
        return tuple(f"command/robot/{i}" for i in self.agents)


def agent_name(robot: int) -> str:
    return f"agent-{robot}"


def default_agents() -> tuple[int, ...]:
    """The agents of a graph built with none named: the default wire layout's (the transport
    layer names no system: :mod:`plant.system`'s registry installs its default system's)."""
    return codec.DEFAULT_LAYOUT.agents


def graph_for(agents: tuple[int, ...] | None = None) -> StreamGraph:
    """The stream graph of a run whose agents are ``agents`` (the system's, :mod:`plant.system`;
    none: :func:`default_agents`): one ``agent-<i>`` node and one ``command/robot/<i>`` stream per
    agent. Built once per agent set."""
    agents = default_agents() if agents is None else tuple(agents)
    graph = _GRAPHS.get(agents)
    if graph is None:
        graph = _GRAPHS[agents] = _build_graph(agents)
    return graph


def _build_graph(agents: tuple[int, ...]) -> StreamGraph:
    commands = tuple(f"command/robot/{i}" for i in agents)
    return StreamGraph(
        nodes=(
            NodeSpec("plant", subscribes=commands, publishes=("truth", "event"),
                     # a command takes effect at once but is answered at the next sample instant
                     reactions={key: ("event",) for key in commands}),
            NodeSpec("sensor", subscribes=("truth",), publishes=("measurement",)),
            *(NodeSpec(agent_name(i), subscribes=("measurement", "command/planner", "reference"),
                       publishes=(f"command/robot/{i}", f"fallback/{i}", "event"),
                       # a new reference changes the law; the next command answers the next sample
                       reactions={"reference": ("event",)}) for i in agents),
            NodeSpec("planner", subscribes=("measurement", "reference", *(f"fallback/{i}" for i in agents)),
                     publishes=("command/planner", "event"), runs="needed",
                     # a fallback report is recorded for later predictions, never answered at once;
                     # a new reference changes the law, the next command answers the next sample
                     reactions={"reference": ("event",), **{f"fallback/{i}": ("event",) for i in agents}}),
            # Outside every run's schedule (no strategy): ``skytow run --ros2`` starts it beside the
            # run (docs/ros2.md); it reads what it bridges and puts only a new reference.
            NodeSpec(ROS2_BRIDGE, subscribes=("measurement", "truth", *commands),
                     publishes=("reference",), runs="none"),
        ),
        streams=(
            Stream("truth", "truth", "plant"),
            Stream("measurement", "measurement", "sensor", wireless=True),
            Stream("command/planner", "plan", "planner", wireless=True),
            *(Stream(key, "command", agent_name(i)) for i, key in zip(agents, commands)),
            # With prediction, an agent that falls back reports the command it computed for all
            # robots (the agents agree on it): the planner's predictor then knows what was applied
            # while it was silent.
            # A prediction reads only the reports sent before its sample's instant (a report's piece
            # starts a delay budget after its own sample): not awaited.
            *(Stream(f"fallback/{i}", "plan", agent_name(i), wireless=True, awaited=False) for i in agents),
            Stream("reference", "reference", ROS2_BRIDGE),
        ),
        agents=agents,
    )


_GRAPHS: dict[tuple[int, ...], StreamGraph] = {}


def __getattr__(name: str):
    """``GRAPH``, the default system's graph (:func:`graph_for` of :func:`default_agents`), and
    ``ROBOTS``, its agents."""
    if name == "GRAPH":
        return graph_for()
    if name == "ROBOTS":
        return default_agents()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
