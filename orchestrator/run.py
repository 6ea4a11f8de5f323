"""``skytow run``: one scenario as real processes over Zenoh, strategy by strategy.

For each strategy :class:`BusRun`:

1. opens a Zenoh session: a peer listening on a free loopback port that launched nodes
   connect to in client mode (so it routes for them: a star, as a router does under
   compose), or for external nodes a client of the router (the run's
   :class:`orchestrator.nodeset.NodeSet`: launched, pooled or external nodes);
2. starts every node (launched or pooled) and waits until each holds its liveliness token
   (:class:`orchestrator.membership.Membership`);
3. drives the clock (:mod:`orchestrator.clocks`: in ``sim`` time grant after grant, in
   ``wall`` time the time origin and a watch), carrying out the fault plan
   (:mod:`orchestrator.faults`) and recording what the nodes sent
   (:class:`orchestrator.recorder.Recorder`, by the same :class:`TraceRecorder` as
   ``skytow simulate``, by way of a journal on disk);
4. watches liveliness (tokens, and the exit of the processes it started): a node that dies
   is reported at once and the run goes on so the survivors can be watched, and ends failed;
   a node whose token comes back rejoins. A restarted node signs its messages with its
   incarnation (``agent-2@1``, :func:`transport.receipt.split_sender`), so receivers accept
   its fresh sequence numbers and refuse anything from its earlier life;
5. stops every node (``ctl/stop``, then SIGTERM, then SIGKILL) and collects their counters.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import zenoh

from skytow.system import build
from skytow.orchestrator.clocks import clock_for
from skytow.orchestrator.faults import Fault, FaultPlan
from skytow.orchestrator.launch import PartSpec, ProcessGroup
from skytow.orchestrator.membership import READY_TIMEOUT_S, Membership, RunFailure
from skytow.orchestrator.nodeset import ExternalNodes, LocalNodes, NodeSet, Placement
from skytow.orchestrator.recorder import Recorder
from skytow.system.scenario import Scenario
from skytow.system.trace import Trace
from skytow.transport import control
from skytow.transport.access import AUTH_FILE_ENV, Access
from skytow.transport.codec import CodecError
from skytow.transport.session import LivelinessWatcher, init_quiet_logging, run_prefix, wait_for_matching

__all__ = ["BusRun", "ExternalNodes", "Fault", "LocalNodes", "NodeSet", "Placement", "RunFailure", "StrategyResult",
           "new_run_id", "secure_access"]

FINAL_TIMEOUT_S = 10.0


@dataclass
class StrategyResult:
    strategy: str
    trace: Trace
    counters: dict[str, dict]
    wall_s: float
    events: list[dict] = field(default_factory=list)
    # One entry per death: node, t_s (the run's clock), clock, exit_status (None if unknown).
    deaths: list[dict] = field(default_factory=list)
    # One entry per rejoin: node, t_s, incarnation.
    rejoins: list[dict] = field(default_factory=list)
    # Every node pid the orchestrator started, restarts included.
    pids: dict[str, list[int]] = field(default_factory=dict)
    # Of wall_s, the time the clock was driven (the rest: the nodes coming up, and stopping).
    clock_s: float | None = None


def secure_access(scenario: Scenario, strategy: str, *, gain_per_s: float, run_id: str,
                  readers: Mapping[str, tuple[str, Sequence[str], Sequence[str]]] | None = None) -> Access:
    """User/password and access rules for one run's nodes (``skytow run --secure``).

    Passwords come from ``$SKYTOW_ZENOH_AUTH_FILE`` (``user:password`` lines) when set, else
    they are drawn afresh; the rules cover this run's keys only. ``readers``: user ->
    (password, the streams it may receive, the streams it may put) of users outside the
    run's schedule (the ROS 2 bridge, docs/ros2.md).
    """
    graph = build.graph_of(scenario)
    publications, subscriptions = graph.publications(strategy), graph.subscriptions(strategy)
    path = os.environ.get(AUTH_FILE_ENV)
    if path:
        access = Access.from_dictionary(path, publications, subscriptions, run_pattern=run_id)
    else:
        access = Access.generate(publications, subscriptions, run_pattern=run_id)
    if not readers:
        return access
    return Access({**access.passwords, **{user: password for user, (password, _, _) in readers.items()}},
                  {**access.publications, **{user: tuple(puts) for user, (_, _, puts) in readers.items()}},
                  {**access.subscriptions, **{user: tuple(streams) for user, (_, streams, _) in readers.items()}},
                  access.run_pattern, access.plan_board)


def new_run_id(name: str) -> str:
    """A key-safe run id: ``<scenario>-<time>-<random>``."""
    safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in name)[:40]
    return f"{safe}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"


class BusRun:
    """One strategy of one scenario on the bus (see the module docstring).

    ``nodes`` is who runs the nodes (:class:`LocalNodes`: launched here, from the job's pool
    if it has one, listening where it says, each node where its :class:`Placement` says;
    :class:`ExternalNodes`: joined through a router); ``access`` the secure run's rules
    (:func:`secure_access`) or None;
    ``cancel``, set by whoever runs the part in a thread (a sweep being stopped), ends it
    failed; ``readers_ready`` keys (below the prefix) a reader outside the run subscribes to
    once its data subscriptions are in place (the ROS 2 bridge): the clock waits for them."""

    def __init__(self, scenario: Scenario, strategy: str, *, gain_per_s: float, clock: str, run_id: str,
                 scenario_path: Path, log_dir: Path, status: Callable[[str], None] | None = None,
                 nodes: NodeSet | None = None, faults: Sequence[Fault] = (), access=None,
                 cancel: threading.Event | None = None, readers_ready: Sequence[str] = ()):
        self.scenario, self.strategy, self.gain_per_s, self.clock = scenario, strategy, gain_per_s, clock
        self.run_id, self.scenario_path, self.log_dir = run_id, scenario_path, log_dir
        self.status = status or (lambda text: None)
        self.node_set = nodes if nodes is not None else LocalNodes()
        self.access, self.cancel = access, cancel
        self.readers_ready = tuple(readers_ready)
        self.recorder = Recorder(scenario, strategy, clock, log_dir)
        self.nodes = build.node_names(strategy, scenario)
        self.faults = FaultPlan(faults, self.nodes, strategy)
        self.graph = build.graph_of(scenario)  # the run's system's (plant.system)
        self.prefix = run_prefix(run_id)
        # SimpleQueue: a C queue whose blocking get wakes faster than queue.Queue's Condition.
        self.inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self.events: list[dict] = []
        self.membership = Membership(self.nodes, prefix=self.prefix, clock=clock, strategy=strategy,
                                     event=self.event, status=lambda text: self.status(text))
        self.driver = clock_for(clock)
        self.dones: dict[str, dict] = {}
        self.finals: dict[str, dict] = {}
        # Node -> the error of its last report refused for its control version.
        self.foreign_versions: dict[str, str] = {}
        self.endpoint = ""
        self.group = None  # the node processes, by name (tests kill one by its pid)
        # Wall time the clock was driven (first grant or the start message, to the end).
        self.clock_s: float | None = None

    @property
    def listen(self) -> str | None:
        """The endpoint the run listens on (launched nodes) or connects to (external), if set before the run."""
        return self.node_set.listen

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))

    def execute(self) -> StrategyResult:
        init_quiet_logging()
        endpoint = self.endpoint = self.node_set.endpoint()
        start = time.perf_counter()
        with contextlib.ExitStack() as stack:
            self.recorder.open(stack, header={
                "part": self.run_id, "scenario": self.scenario.scenario.name, "strategy": self.strategy,
                "clock": self.clock, "gain_per_s": self.gain_per_s, "nodes": list(self.nodes),
                "scenario_file": str(self.scenario_path)})
            session = stack.enter_context(zenoh.open(self.node_set.config(endpoint, self.access, self.log_dir)))
            group = self.group = self.node_set.open(stack, self.log_dir)
            subscribers = [session.declare_subscriber(self.prefix + key, self._on_sample)
                           for key in self.driver.subscriptions]
            watcher = LivelinessWatcher(session, self.prefix + "alive/*")
            try:
                if self.node_set.launches:
                    for name in self.nodes:
                        self.start_node(group, name)
                self.membership.wait_ready(watcher, group, self.node_set, log_dir=self.log_dir, cancel=self.cancel)
                self._wait_readers(session)
                self.event("orchestrator", "info", f"all {len(self.nodes)} nodes up: {', '.join(self.nodes)}")
                if self.recorder.records_bus and self.clock != "sim":
                    self.event("orchestrator", "warning", "[record] bus: a wall-time part is not recorded "
                                                          "(only sim-time parts have grants to replay)")
                driven = time.perf_counter()
                self.drive(session, watcher, group)
                self.clock_s = time.perf_counter() - driven
                self._stop_nodes(session, group)
                if self.recorder.bus_journal is not None:
                    self.recorder.bus_journal.final(self.finals)
            finally:
                watcher.close()
                for subscriber in subscribers:
                    subscriber.undeclare()
        try:
            trace = self.recorder.trace(plant_died=self.membership.plant_died())
        except RuntimeError as error:
            raise RunFailure(f"{self.strategy}: {error}; {self.node_set.trace_logs_text(self.log_dir)}") from None
        trace.events = self.events + self.recorder.tracer.events
        pids: dict[str, list[int]] = {}
        for name, pid in group.started:
            pids.setdefault(name, []).append(pid)
        membership = self.membership
        return StrategyResult(self.strategy, trace, self.finals, time.perf_counter() - start, trace.events,
                              deaths=membership.deaths, rejoins=membership.rejoins, pids=pids, clock_s=self.clock_s)

    def drive(self, session: zenoh.Session, watcher: LivelinessWatcher, group) -> None:
        """Drive the run's clock from the nodes up to the end (:mod:`orchestrator.clocks`)."""
        self.driver.drive(self, session, watcher, group)

    def start_node(self, group, name: str) -> None:
        """Start node ``name`` as its current incarnation (a fault's restart too)."""
        env = self.access.node_env(name) if self.access is not None else {}
        self.node_set.start(group, PartSpec(name, part=self.run_id, scenario_path=self.scenario_path,
                                            strategy=self.strategy, clock=self.clock, connect=self.endpoint,
                                            gain_per_s=self.gain_per_s,
                                            incarnation=self.membership.incarnations[name], env=env))

    def _wait_readers(self, session: zenoh.Session) -> None:
        for key in self.readers_ready:
            publisher = session.declare_publisher(self.prefix + key)
            try:
                if not wait_for_matching(publisher, READY_TIMEOUT_S):
                    raise RunFailure(f"{self.strategy}: no subscriber on {self.prefix + key} within "
                                     f"{READY_TIMEOUT_S:.0f} s (the ROS 2 bridge did not join; see its log in "
                                     f"{self.log_dir.parent})")
            finally:
                publisher.undeclare()

    # -- the bus ---------------------------------------------------------------------------
    def drain(self, timeout_s: float) -> None:
        """Take what arrived: data to the recorder, reports to their tables."""
        if self.cancel is not None and self.cancel.is_set():
            raise RunFailure(f"{self.strategy}: stopped")
        try:
            key, data = self.inbox.get(timeout=timeout_s)
        except queue.Empty:
            self.recorder.flush_due()
            return
        while True:
            self.dispatch(key[len(self.prefix):], data)
            try:
                key, data = self.inbox.get_nowait()
            except queue.Empty:
                self.recorder.flush_due()
                return

    def dispatch(self, item: str, data: bytes) -> None:
        """One message heard (its key below the prefix): a report to its table, the rest to the clock."""
        if item.startswith("clock/done/") or item.startswith("ctl/final/"):
            try:
                message = control.unpack(data)
            except CodecError as error:
                if error.reason == "version":  # named when that node's answer is missed
                    self.foreign_versions[item.rsplit("/", 1)[-1]] = str(error)
                return
            table = self.dones if message["kind"] == "done" else self.finals
            if message["kind"] in ("done", "final") and isinstance(message.get("node"), str):
                table[message["node"]] = message
        else:
            self.driver.heard(self, item, data)

    def foreign_note(self, nodes) -> str:
        """What the reports refused for their control version said, for ``nodes``."""
        said = [f"{name}: {self.foreign_versions[name]}" for name in sorted(nodes) if name in self.foreign_versions]
        return f" (refused reports: {'; '.join(said)})" if said else ""

    @staticmethod
    def tails(group, nodes) -> str:
        """The last lines the silent ``nodes`` we started logged (an external node's log is not ours)."""
        tails = [(name, group.log_tail(name, 3)) for name in sorted(nodes) if name in group.processes]
        return "".join(f"\n  {name}'s log ends with:\n    " + tail.replace("\n", "\n    ")
                       for name, tail in tails if tail)

    def _stop_nodes(self, session: zenoh.Session, group) -> None:
        session.put(self.prefix + "ctl/stop", control.pack("stop"))
        deadline = time.monotonic() + FINAL_TIMEOUT_S
        alive = [name for name in self.nodes if name not in self.membership.dead]
        while any(name not in self.finals for name in alive) and time.monotonic() < deadline:
            self.drain(0.05)
        missing = [name for name in alive if name not in self.finals]
        if missing:
            self.event("orchestrator", "warning", f"no final counters from {', '.join(missing)}"
                                                  f"{self.foreign_note(missing)}")
        group.wait(FINAL_TIMEOUT_S)  # an external run's group is empty: nothing to wait for
        self.finals = {name: self.finals[name]["counters"] for name in self.nodes if name in self.finals}

    def event(self, node: str, level: str, text: str, *, t_s: float | None = None) -> dict:
        """Log an event of the run (the trace's events); returns it."""
        self.events.append({"t_s": t_s, "node": node, "level": level, "text": text})
        return self.events[-1]
