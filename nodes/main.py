"""``skytow node KIND``: one node process (the orchestrator starts these; so can you).

Run as ``python -m skytow.nodes.main KIND ...`` (what the orchestrator's launcher starts) or as
``skytow node KIND ...``: the same arguments either way. A node builds its behaviour from the
scenario (:mod:`system.build`) and runs it in a :class:`transport.process.NodeProcess`; with
``--external`` it is a node service that takes each part from the orchestrator's plan board
(:mod:`nodes.service`); with ``--pool`` it serves part after part given on its stdin
(:mod:`transport.pool`: how ``skytow run`` and a sweep start their nodes). Nothing here
imports orchestrator code.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, fields

from skytow.results.progress import Progress
from skytow.system.errors import UsageError
from skytow.system.scenario import ScenarioError
from skytow.transport import strategy as strategies

EXIT_USAGE = 2
KINDS = ("plant", "sensor", "agent", "planner")


@dataclass(frozen=True)
class NodeOptions:
    """What ``skytow node`` was asked (the names of its command-line options)."""

    kind: str
    index: int | None = None
    scenario: str | None = None
    external: bool = False
    pool: bool = False
    strategy: str | None = None
    run_id: str = ""
    clock: str = "sim"
    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    gain_per_s: float | None = None
    incarnation: int = 0

    @classmethod
    def from_arguments(cls, args: argparse.Namespace) -> NodeOptions:
        values = {field.name: getattr(args, field.name) for field in fields(cls)}
        values["connect"] = tuple(values["connect"] or ())
        values["listen"] = tuple(values["listen"] or ())
        return cls(**values)

    @property
    def name(self) -> str:
        return self.kind if self.kind != "agent" else f"agent-{self.index}"


def add_arguments(node: argparse.ArgumentParser) -> None:
    """The node's options, on ``skytow node`` and on ``python -m skytow.nodes.main`` alike."""
    node.add_argument("kind", choices=KINDS)
    node.add_argument("--index", type=int, help="the robot of an agent: 1, 2 or 3 (the Fly-Crane's; 1..n for another system)")
    node.add_argument("--scenario", help="scenario TOML or a run's resolved scenario.json (not with --external)")
    node.add_argument("--external", action="store_true",
                      help="take scenario, strategy and gain from the orchestrator of --run-id "
                           "(skytow run --external-nodes) and serve every part of that run")
    node.add_argument("--pool", action="store_true",
                      help="serve part after part, each a JSON line on stdin (how skytow run starts its nodes)")
    node.add_argument("--strategy", choices=strategies.names(), help="default: the scenario's")
    node.add_argument("--run-id", default="", help="the run's id: keys live under skytow/<run-id>/ (not with --pool)")
    node.add_argument("--clock", choices=("sim", "wall"), default="sim")
    node.add_argument("--mode", choices=("peer", "client"),
                      help="Zenoh mode (default: client of $SKYTOW_ZENOH_ROUTER if set, else peer)")
    node.add_argument("--connect", action="append", help="Zenoh endpoint to connect to (repeatable)")
    node.add_argument("--listen", action="append", help="Zenoh endpoint to listen on (repeatable, peer mode)")
    node.add_argument("--gain-per-s", type=float, help="offline gain k* (default: designed from the scenario)")
    node.add_argument("--incarnation", type=int, default=0,
                      help="how many times this node was started before in this run (a restart: default 0)")


def run_node(options: NodeOptions) -> int:
    """Run one node until its run ends; its exit status."""
    from skytow.system import build, scenario as scenarios
    from skytow.transport import access
    from skytow.transport.process import NodeProcess
    from skytow.transport.session import make_config

    if options.kind == "agent" and (options.index is None or options.index < 1):
        # The scenario's system says how many agents there are (build.behaviour refuses one beyond them).
        raise UsageError("skytow node agent: give --index i, i >= 1 (which robot this agent flies: "
                            "1, 2 or 3 for the Fly-Crane, 1..6 for cdpr6, 1..4 for camera4)")
    name = options.name
    if options.pool:
        return _serve_pool(name)
    if not options.run_id:
        raise UsageError("skytow node: give --run-id ID (the run's id: keys live under skytow/<ID>/)")
    if options.external:
        return _serve_external(name, options)
    if options.scenario is None:
        raise UsageError("skytow node: give --scenario FILE (or --external to take it from the orchestrator)")
    scenario = scenarios.load(options.scenario)
    strategy = options.strategy or scenario.control.strategy
    gain = options.gain_per_s
    if gain is None and not name.startswith("agent-"):
        gain = 0.0  # only the agents apply the offline gain
    if gain is None:
        gain = build.design_gain(scenario, progress=Progress(f"{name}: mu_hat (19)")).gain_per_s
    runner = build.runner(name, scenario, strategy, gain)
    runner.set_incarnation(options.incarnation)
    user, password = access.credentials_from_env()
    config = make_config(options.mode, listen=options.listen, connect=options.connect, user=user, password=password)
    return NodeProcess(runner, run_id=options.run_id, config=config, clock=options.clock).run()


def _serve_pool(name: str) -> int:
    """``skytow node KIND --pool``: part after part from stdin (:mod:`transport.pool`)."""
    from skytow.system import build, scenario as scenarios
    from skytow.transport.access import PASSWORD_ENV, USER_ENV
    from skytow.transport.pool import serve_parts
    from skytow.transport.process import NodeProcess
    from skytow.transport.session import make_config

    def make_process(part: dict) -> NodeProcess:
        scenario = scenarios.load(part["scenario"])
        runner = build.runner(name, scenario, part["strategy"], float(part["gain_per_s"]))
        runner.set_incarnation(int(part["incarnation"]))
        env = part["env"]
        config = make_config("client", connect=(part["connect"],), user=env.get(USER_ENV),
                             password=env.get(PASSWORD_ENV))
        return NodeProcess(runner, run_id=part["part"], config=config, clock=part["clock"])

    return serve_parts(name, make_process)


def _serve_external(name: str, options: NodeOptions) -> int:
    from skytow.nodes.service import ExternalError, serve_node

    try:
        return serve_node(name, run_id=options.run_id, router=(options.connect or (None,))[0])
    except ExternalError as error:
        print(f"skytow node {name}: {error}", file=sys.stderr)
        return 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skytow node", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_node(NodeOptions.from_arguments(args))
    except (UsageError, ScenarioError) as error:
        print(f"skytow node: {error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
