"""``skytow run``: one scenario as real processes over Zenoh, strategy by strategy.

For each strategy the orchestrator:

1. opens a Zenoh peer session listening on a free loopback port (the nodes connect to it
   in client mode, so it routes for them: a star, as a router does under compose);
2. starts every node as its own process and waits until each holds its liveliness token;
3. drives the clock: in ``sim`` time it grants instant after instant
   (:class:`transport.runner.Scheduler`, each node on its own key), in ``wall`` time it
   publishes the time origin and waits; meanwhile it records what the nodes sent, by the
   same :class:`TraceRecorder` as ``skytow simulate`` (sim time: from the bytes each report
   carries, so it never takes the data streams whose routing it serves; wall time: from
   the bus), by way of a :class:`TraceJournal` on disk: the messages are appended to
   ``trace.journal`` in the log folder as they come (flushed at least every
   :data:`system.trace.JOURNAL_FLUSH_S`), and read back into the trace at the end, so
   the orchestrator's memory does not grow with the run's length;
4. watches liveliness (tokens, and the exit of the processes it started): see "Faults";
5. stops every node (``ctl/stop``, then SIGTERM, then SIGKILL) and collects their counters.

Faults
------
A node that dies (its token goes, or its process exits) is reported at once, as an error
event naming it and the time (sim time of the current grant, or wall time since t = 0), and
in :attr:`StrategyResult.deaths`; the run goes on so the survivors can be watched (agents
whose inputs go silent stop their robots by their watchdog), and ends failed. In sim time
the dead node is dropped from the schedule: it is granted nothing more and whatever was
due to it is gone, so the clock keeps moving for the others. A node whose token comes
back (restarted by hand, or by a ``restart`` fault) rejoins: in sim time it is stepped from
the current instant on. A restarted node signs its messages with its incarnation
(``agent-2@1``, :func:`transport.receipt.split_sender`), so receivers accept its fresh
sequence numbers and refuse anything from its earlier life.

:class:`Fault` schedules a fault for experiments and tests: ``kill`` (``kill -9`` by pid) or
``restart`` of a node at a given time. In sim time it takes effect between two grants, so a
faulty run is as reproducible as a clean one.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh

from skytow.system import build
from skytow.orchestrator.launch import NodePool, PartSpec, ProcessGroup
from skytow.system.scenario import Scenario
from skytow.system.trace import Trace, TraceJournal, TraceRecorder
from skytow.transport import control
from skytow.transport.access import AUTH_FILE_ENV, Access, credentials_from_env
from skytow.transport.codec import CodecError, decode
from skytow.transport.graph import GRAPH  # the streams outside every schedule (the same in every system's graph)
from skytow.transport.process import grant_key
from skytow.transport.runner import ClockStuck, Scheduler
from skytow.transport.session import (LivelinessWatcher, declare_reliable_publisher, free_tcp_port, init_quiet_logging,
                               loopback_endpoint, make_config, run_prefix, wait_for_matching)

READY_TIMEOUT_S = 60.0
STEP_TIMEOUT_S = 30.0
FINAL_TIMEOUT_S = 10.0
# A killed node's token is gone within milliseconds on a live link; bound the wait anyway.
DEATH_NOTICE_TIMEOUT_S = 10.0
FAULT_ACTIONS = ("kill", "restart")
AUTH_DICTIONARY_NAME = "zenoh-auth.txt"
# The trace's messages as they came, in the part's log folder (TraceJournal).
JOURNAL_NAME = "trace.journal"
# Sim clock: between grants, who is alive is looked at on every liveliness event and at
# least this often (a process's exit is polled, and polling six of them each grant costs).
MEMBERSHIP_POLL_S = 0.05
# How long a death seen by its token waits for its process to be reaped, for its exit status.
UNREAPED_WAIT_S = 1.0
# Wall clock: the nodes get this long between the start message and t = 0.
WALL_START_DELAY_S = 0.5
WALL_END_MARGIN_S = 0.2
# How long past the end a wall-time run waits for the plant's last sample before it stops.
WALL_END_GRACE_S = 10.0
# Wall clock: faults, deaths and the status line are looked at this often, not on every
# message (at a thousand messages a second that work competes with the nodes for the cores).
WALL_LOOK_S = 0.01
# Streams whose publisher is outside every run's schedule (the ROS 2 bridge's reference): in
# sim time the orchestrator takes them and schedules them for their receivers.
EXTERNAL_STREAMS = tuple(key for key, stream in GRAPH.streams.items() if not GRAPH.node(stream.publisher).strategies)


class RunFailure(RuntimeError):
    """A run that could not complete: a node did not come up, or stopped answering."""


@dataclass(frozen=True)
class Fault:
    """``action`` (``kill`` or ``restart``) on node ``node`` at time ``at_s`` (s, the run's clock)."""

    action: str
    node: str
    at_s: float

    def __post_init__(self) -> None:
        if self.action not in FAULT_ACTIONS:
            raise ValueError(f"fault action: expected one of {FAULT_ACTIONS}, got {self.action!r}")
        if not self.at_s >= 0.0:
            raise ValueError(f"fault time: expected a time >= 0 s, got {self.at_s!r}")

    @classmethod
    def parse(cls, text: str) -> "Fault":
        """``"kill:agent-1@0.2"`` -> ``Fault("kill", "agent-1", 0.2)``."""
        action, _, rest = text.partition(":")
        node, _, at = rest.partition("@")
        try:
            return cls(action, node, float(at))
        except ValueError as error:
            raise ValueError(f"--fault: expected ACTION:NODE@SECONDS like kill:agent-1@0.2, got {text!r} ({error})") from None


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
    """One strategy of one scenario on the bus (see the module docstring)."""

    def __init__(self, scenario: Scenario, strategy: str, *, gain_per_s: float, clock: str, run_id: str,
                 scenario_path: Path, log_dir: Path, status: Callable[[str], None] | None = None,
                 launch: bool = True, listen: str | None = None, extra_listen: Sequence[str] = (),
                 faults: Sequence[Fault] = (), wrappers: Mapping[str, Sequence[str]] | None = None,
                 connect_of: Mapping[str, str] | None = None, access=None,
                 gone: Callable[[], set[str]] | None = None, pool: NodePool | None = None,
                 cancel: threading.Event | None = None, readers_ready: Sequence[str] = ()):
        self.scenario, self.strategy, self.gain_per_s, self.clock = scenario, strategy, gain_per_s, clock
        self.run_id, self.scenario_path, self.log_dir = run_id, scenario_path, log_dir
        self.status = status or (lambda text: None)
        self.launch = launch
        self.listen = listen
        # More endpoints to listen on (e.g. a veth address a namespaced node connects to),
        # and per node a launch wrapper and the endpoint it connects to instead of ours.
        self.extra_listen = tuple(extra_listen)
        self.wrappers = {name: tuple(wrapper) for name, wrapper in (wrappers or {}).items()}
        self.connect_of = dict(connect_of or {})
        # User/password and access-control rules (secure_access), or None.
        self.access = access
        # External nodes (launch=False): the node services that have gone (orchestrator.external).
        self.gone = gone or (lambda: set())
        # The node processes of the job this part belongs to (they serve its parts in turn);
        # None: processes of this part's own, stopped at its end.
        self.pool = pool
        # Set by whoever runs this part in a thread (a sweep being stopped): the part ends failed.
        self.cancel = cancel
        unknown = sorted({fault.node for fault in faults} - set(build.node_names(strategy, scenario)))
        if unknown:
            raise ValueError(f"fault: no node {unknown[0]!r} in a {strategy} run; nodes: "
                             f"{', '.join(build.node_names(strategy, scenario))}")
        self.faults = sorted(faults, key=lambda fault: fault.at_s)
        self.nodes = build.node_names(strategy, scenario)
        # The run's system (plant.system): its graph, and the sizes its messages have.
        self.graph = build.graph_of(scenario)
        system = None if scenario.system.kind == "flycrane" else build.system_for(scenario)
        self.layout = None if system is None else system.wire_layout()
        self.prefix = run_prefix(run_id)
        # SimpleQueue: a C queue whose blocking get wakes faster than queue.Queue's Condition.
        self.inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        # What the trace is made of goes to disk as it comes (read back at the end); the
        # plant's latest truth, undecoded, is all that stays (for the status line).
        self.journal_path = log_dir / JOURNAL_NAME
        self.journal: TraceJournal | None = None
        self.latest_truth: bytes | None = None
        self._truth_decoded: tuple[bytes | None, tuple | None] = (None, None)
        self.membership_seen: tuple[int, float] = (-1, 0.0)
        control_ = scenario.control
        self.recorder = TraceRecorder(strategy=strategy, period_s=control_.period_s, periods=control_.periods,
                                      q_ref=build.trace_target(scenario)[0], reference=build.trace_target(scenario)[1],
                                      sample_time_s=build.sample_schedule(scenario), system=system)
        self.dones: dict[str, dict] = {}
        # Node -> the error of its last report refused for its control version.
        self.foreign_versions: dict[str, str] = {}
        self.finals: dict[str, dict] = {}
        self.events: list[dict] = []
        self.dead: dict[str, bool] = {}  # dead node -> its token has been seen gone since
        self.buried: set[int] = set()  # pids whose death was recorded
        # Deaths seen by their liveliness token before their process was reaped (a killed
        # process's sockets close before it becomes a zombie): (death, pid, until), the exit
        # status filled in if the process exits by ``until`` (monotonic; later, it was alive).
        self._unreaped: list[tuple[dict, int, float, dict]] = []  # death, pid, until, its event
        self.deaths: list[dict] = []
        self.rejoins: list[dict] = []
        self.incarnations = {name: 0 for name in self.nodes}
        self.endpoint = ""
        self.group: ProcessGroup | None = None
        # Wall time the clock was driven (first grant or the start message, to the end).
        self.clock_s: float | None = None
        # Sim time with [record] bus: every grant and report to bus.journal (results.busrecord).
        self.bus_journal = None
        # Sim time: messages on EXTERNAL_STREAMS heard since the last grant, to schedule.
        self.external: list[tuple[str, bytes]] = []
        # Keys (below the prefix) a reader outside the run subscribes to once its data
        # subscriptions are in place (the ROS 2 bridge): the clock waits for them to match.
        self.readers_ready = tuple(readers_ready)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))

    def execute(self) -> StrategyResult:
        init_quiet_logging()
        endpoint = self.endpoint = self.listen or loopback_endpoint(free_tcp_port())
        start = time.perf_counter()
        with contextlib.ExitStack() as stack:
            self.journal = stack.enter_context(TraceJournal(self.journal_path))
            if getattr(self.scenario, "record", None) is not None and self.scenario.record.bus and self.clock == "sim":
                from skytow.results.busrecord import JOURNAL_NAME as BUS_JOURNAL, BusJournal
                self.bus_journal = stack.enter_context(BusJournal(self.log_dir / BUS_JOURNAL, header={
                    "part": self.run_id, "scenario": self.scenario.scenario.name, "strategy": self.strategy,
                    "clock": self.clock, "gain_per_s": self.gain_per_s, "nodes": list(self.nodes),
                    "scenario_file": str(self.scenario_path)}))
            pool = self.pool
            if self.launch and pool is None:
                pool = stack.enter_context(NodePool())  # this part alone: its processes end with it
            session = stack.enter_context(zenoh.open(self._config(endpoint)))
            group = stack.enter_context(pool.part(self.log_dir) if self.launch else ProcessGroup(self.log_dir))
            self.group = group  # the node processes, by name (tests kill one by its pid)
            # Sim time: the reports carry what each node sent, so the orchestrator takes only the
            # control plane. Were it to take every data stream too, its callbacks would hold up the
            # very messages its peer routes between the nodes (measured: twice the time per grant).
            subscribers = [session.declare_subscriber(self.prefix + key, self._on_sample)
                           for key in (("clock/done/*", "ctl/final/*", *EXTERNAL_STREAMS) if self.clock == "sim"
                                       else ("**",))]
            watcher = LivelinessWatcher(session, self.prefix + "alive/*")
            try:
                if self.launch:
                    for name in self.nodes:
                        self._start_node(group, name)
                self._wait_ready(watcher, group)
                self._wait_readers(session)
                self._event("orchestrator", "info", f"all {len(self.nodes)} nodes up: {', '.join(self.nodes)}")
                if getattr(self.scenario, "record", None) is not None and self.scenario.record.bus and self.clock != "sim":
                    self._event("orchestrator", "warning", "[record] bus: a wall-time part is not recorded "
                                                           "(only sim-time parts have grants to replay)")
                driven = time.perf_counter()
                if self.clock == "sim":
                    self._drive_sim(session, watcher, group)
                else:
                    self._drive_wall(session, watcher, group)
                self.clock_s = time.perf_counter() - driven
                self._stop_nodes(session, group)
                if self.bus_journal is not None:
                    self.bus_journal.final(self.finals)
            finally:
                watcher.close()
                for subscriber in subscribers:
                    subscriber.undeclare()
        self._flush_recorder()
        if any(death["node"] == "plant" for death in self.deaths):
            self._end_trace_with_the_plant()
        try:
            trace = self.recorder.trace()
        except RuntimeError as error:
            where = (f"the nodes' logs are in {self.log_dir}" if self.launch else
                     "see the node services' output (docker compose logs)")
            raise RunFailure(f"{self.strategy}: {error}; {where}") from None
        trace.events = self.events + self.recorder.events
        pids: dict[str, list[int]] = {}
        for name, pid in group.started:
            pids.setdefault(name, []).append(pid)
        return StrategyResult(self.strategy, trace, self.finals, time.perf_counter() - start, trace.events,
                              deaths=self.deaths, rejoins=self.rejoins, pids=pids, clock_s=self.clock_s)

    def _end_trace_with_the_plant(self) -> None:
        """No truth after the plant died: the trace stops at its last sample."""
        recorder = self.recorder
        last = max(recorder.truth, default=0)
        recorder.periods = min(recorder.periods, last)
        recorder.u = recorder.u[: recorder.periods]
        recorder.truth = {h: truth for h, truth in recorder.truth.items() if h <= recorder.periods}

    def _config(self, endpoint: str) -> zenoh.Config:
        if not self.launch:
            user, password = credentials_from_env()  # a client of the router (compose): its credentials
            return make_config(connect=[endpoint], user=user, password=password)
        listen = [endpoint, *self.extra_listen]
        if self.access is None:
            return make_config("peer", listen=listen)
        dictionary = self.access.write_dictionary(self.log_dir / AUTH_DICTIONARY_NAME)
        return self.access.listener_config(listen, dictionary)

    def _start_node(self, group, name: str) -> None:
        env = self.access.node_env(name) if self.access is not None else {}
        group.start(PartSpec(name, part=self.run_id, scenario_path=self.scenario_path, strategy=self.strategy,
                             clock=self.clock, connect=self.connect_of.get(name, self.endpoint),
                             gain_per_s=self.gain_per_s, incarnation=self.incarnations[name], env=env,
                             wrapper=tuple(self.wrappers.get(name, ()))))

    # -- readiness and liveliness --------------------------------------------------------
    def _alive_key(self, name: str) -> str:
        return self.prefix + f"alive/{name}"

    def _wait_ready(self, watcher: LivelinessWatcher, group: ProcessGroup) -> None:
        deadline = time.monotonic() + READY_TIMEOUT_S
        if self.launch:
            self.status(f"{self.strategy}: starting {len(self.nodes)} node processes")
        else:
            self.status(f"{self.strategy}: waiting for {len(self.nodes)} external nodes: {', '.join(self.nodes)}")
        while True:
            missing = [name for name in self.nodes if self._alive_key(name) not in watcher.alive()]
            if not missing:
                return
            gone = sorted(set(missing) & self.gone())
            if gone:
                raise RunFailure(f"the service of node(s) {', '.join(gone)} has gone (its container stopped), "
                                 f"so the {self.strategy} part cannot run; see its output "
                                 f"(docker compose logs {' '.join(gone)})")
            exited = group.exited()
            for name in missing:
                if name in exited:
                    raise RunFailure(f"node {name} exited with status {exited[name]} before it came up; "
                                     f"its log ({self.log_dir / (name + '.log')}) ends with:\n{group.log_tail(name)}")
            if time.monotonic() > deadline:
                where = (f"see their logs in {self.log_dir}" if self.launch else
                         f"see their services' output (docker compose logs {' '.join(missing)})")
                raise RunFailure(f"nodes {', '.join(missing)} did not come up within {READY_TIMEOUT_S:.0f} s; {where}")
            if self.cancel is not None and self.cancel.is_set():
                raise RunFailure(f"{self.strategy}: stopped while the nodes came up")
            watcher.next_event(0.1)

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

    def _watch(self, watcher: LivelinessWatcher, group: ProcessGroup, now_s: float) -> tuple[list[str], list[str]]:
        """Deaths and rejoins since the last look, recorded and reported: (died, rejoined).

        :attr:`dead` holds the outcome: a node is in it from its death to its rejoin."""
        alive, exited = watcher.alive(), group.exited() if self.launch else {}
        died, rejoined = [], []
        for name in self.nodes:
            token = self._alive_key(name) in alive
            process_died = name in exited and group.processes[name].pid not in self.buried
            if name not in self.dead:
                if not token or process_died:
                    died.append(name)
                    self._record_death(name, now_s, exited.get(name))
                    if name not in exited and name in group.processes:
                        self._unreaped.append((self.deaths[-1], group.processes[name].pid,
                                               time.monotonic() + UNREAPED_WAIT_S, self.events[-1]))
                    self.dead[name] = not token
                    if name in group.processes:
                        self.buried.add(group.processes[name].pid)
            elif not token:
                self.dead[name] = True
            elif self.dead[name] and not process_died:
                rejoined.append(name)
                del self.dead[name]
                self.rejoins.append({"node": name, "t_s": now_s, "incarnation": self.incarnations[name]})
                self._event("orchestrator", "info", f"node {name} rejoined at t = {now_s:.4f} s ({self.clock} time), "
                                                    f"incarnation {self.incarnations[name]}", t_s=now_s)
        pending = []
        for death, pid, until, said in self._unreaped:
            process = group.processes.get(death["node"])
            if process is None or process.pid != pid or time.monotonic() > until:
                continue  # replaced, or alive past the wait (cut off, not killed): unknown
            if process.poll() is None:
                pending.append((death, pid, until, said))
            else:
                death["exit_status"] = process.returncode
                said["text"] = self._death_text(death["node"], death["t_s"], process.returncode)
        self._unreaped = pending
        return died, rejoined

    def _death_text(self, name: str, now_s: float, exit_status: int | None) -> str:
        how = "" if exit_status is None else f", exit status {exit_status}"
        return (f"node {name} died at t = {now_s:.4f} s ({self.clock} time{how}); "
                "the others go on, the run will end failed")

    def _record_death(self, name: str, now_s: float, exit_status: int | None) -> None:
        self.deaths.append({"node": name, "t_s": now_s, "clock": self.clock, "exit_status": exit_status})
        self._event("orchestrator", "error", self._death_text(name, now_s, exit_status), t_s=now_s)
        self.status(f"{self.strategy}: node {name} died at t = {now_s:.4f} s")

    def _due_faults(self, now_s: float) -> list[Fault]:
        due = [fault for fault in self.faults if fault.at_s <= now_s]
        self.faults = [fault for fault in self.faults if fault.at_s > now_s]
        return due

    def _inject(self, fault: Fault, watcher: LivelinessWatcher, group: ProcessGroup, now_s: float) -> None:
        """Carry out one scheduled fault and wait until the orchestrator has seen its effect."""
        if fault.action == "kill":
            pid = group.kill(fault.node)
            self._event("orchestrator", "warning", f"fault: kill -9 of {fault.node} (pid {pid}) at t = {now_s:.4f} s",
                        t_s=now_s)
        else:
            if group.processes[fault.node].poll() is None:
                raise RunFailure(f"fault restart:{fault.node}: the node is still running; kill it first")
            self.incarnations[fault.node] += 1
            self._start_node(group, fault.node)
        deadline = time.monotonic() + (DEATH_NOTICE_TIMEOUT_S if fault.action == "kill" else READY_TIMEOUT_S)
        while time.monotonic() < deadline:
            self._watch(watcher, group, now_s)
            settled = self.dead.get(fault.node) is True if fault.action == "kill" else fault.node not in self.dead
            if settled:
                return
            self._drain(0.05)
        raise RunFailure(f"fault {fault.action}:{fault.node}: no effect seen within the bound; see {self.log_dir}")

    # -- the bus ---------------------------------------------------------------------------
    def _drain(self, timeout_s: float) -> None:
        """Take what arrived: data to the recorder, reports to their tables."""
        if self.cancel is not None and self.cancel.is_set():
            raise RunFailure(f"{self.strategy}: stopped")
        try:
            key, data = self.inbox.get(timeout=timeout_s)
        except queue.Empty:
            self.journal.flush_due()
            return
        while True:
            self._dispatch(key[len(self.prefix):], data)
            try:
                key, data = self.inbox.get_nowait()
            except queue.Empty:
                self.journal.flush_due()
                return

    def _dispatch(self, item: str, data: bytes) -> None:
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
        elif self.clock == "sim" and item in EXTERNAL_STREAMS:
            self.external.append((item, data))
        elif not (item.startswith("clock/") or item.startswith("ctl/") or item.startswith("alive/")):
            self._record(item, data)  # wall time: data comes straight off the bus

    def _foreign_note(self, nodes) -> str:
        """What the reports refused for their control version said, for ``nodes``."""
        said = [f"{name}: {self.foreign_versions[name]}" for name in sorted(nodes) if name in self.foreign_versions]
        return f" (refused reports: {'; '.join(said)})" if said else ""

    @staticmethod
    def _tails(group: ProcessGroup, nodes) -> str:
        """The last lines the silent ``nodes`` we started logged (an external node's log is not ours)."""
        tails = [(name, group.log_tail(name, 3)) for name in sorted(nodes) if name in group.processes]
        return "".join(f"\n  {name}'s log ends with:\n    " + tail.replace("\n", "\n    ")
                       for name, tail in tails if tail)

    def _record(self, stream: str, data: bytes) -> None:
        """One data message of the trace: to the journal, undecoded."""
        self.journal.write(stream, data)
        if stream == "truth":
            self.latest_truth = data

    def _flush_recorder(self) -> None:
        """Read the run's journal back into the trace recorder (the journal is closed)."""
        self.recorder.replay(self.journal_path)

    def _drive_sim(self, session: zenoh.Session, watcher: LivelinessWatcher, group: ProcessGroup) -> None:
        subscriptions = self.graph.subscriptions(self.strategy)
        end_s = build.end_time_s(self.scenario)
        scheduler = Scheduler.for_graph(self.graph, self.strategy, end_s=end_s)
        grant_publishers = {name: declare_reliable_publisher(session, self.prefix + grant_key(name))
                            for name in self.nodes}
        last_status, now_s = 0.0, 0.0
        while True:
            self._sim_faults(scheduler, subscriptions, watcher, group, now_s)
            self._schedule_external(scheduler)
            try:
                grant = scheduler.next_grant(limit_s=self.faults[0].at_s if self.faults else math.inf)
            except ClockStuck as error:
                raise RunFailure(f"{self.strategy}: {error}; the nodes' logs are in {self.log_dir}") from None
            if grant is None:
                break
            now_s = grant.t_s
            self.dones.clear()
            # Packed first, then put back to back: the nodes woken by the first grants would
            # otherwise hold up the packing of the last on two cores. The keys go as they are
            # (msgpack packs a tuple as an array: the same bytes as lists, without the copies).
            packed = [(grant_publishers[name], control.pack("grant", step=grant.step, t_s=grant.t_s,
                                                            until_s=grant.until_s, work={name: keys}))
                      for name, keys in grant.work.items()]
            if self.bus_journal is not None:
                self.bus_journal.grant(grant)
            for publisher, data in packed:
                publisher.put(data)
            # A lone node may have gone on past the grant's instant (its horizon).
            now_s = max([now_s, *(report["t_s"] for report in self._await_dones(grant, scheduler, subscriptions,
                                                                                 watcher, group))])
            if time.perf_counter() - last_status > 0.25:
                last_status = time.perf_counter()
                self.status(self._status_line(now_s, end_s))

    def _await_dones(self, grant, scheduler: Scheduler, subscriptions, watcher: LivelinessWatcher,
                     group: ProcessGroup) -> list[dict]:
        """Wait for every granted node's report, and return them; a node that dies meanwhile is dropped."""
        waiting, reports = set(grant.work), []
        deadline = time.monotonic() + STEP_TIMEOUT_S
        while waiting:
            self._drain(0.05)
            for name in sorted(waiting):
                report = self.dones.get(name)
                if report is not None and report["step"] == grant.step:
                    scheduler.done(name, report["sent"], report["next_wakeup_s"])
                    reports.append(report)
                    if self.bus_journal is not None:
                        self.bus_journal.done(name, report)
                    # Decoded at the end of the run, off the clock's critical path.
                    for key, data in zip(report["sent"], report["data"]):
                        self._record(key[0], data)
                    waiting.discard(name)
            if self._membership_due(watcher):
                self._sim_membership(scheduler, subscriptions, watcher, group, grant.t_s)
            waiting -= set(self.dead)
            if waiting and time.monotonic() > deadline:
                raise RunFailure(f"grant {grant.step} at t = {grant.t_s} s: no answer from {', '.join(sorted(waiting))} "
                                 f"within {STEP_TIMEOUT_S:.0f} s{self._foreign_note(waiting)}"
                                 f"{self._tails(group, waiting)}")
        return reports

    def _schedule_external(self, scheduler: Scheduler) -> None:
        """The reference messages heard since the last grant, due to their receivers now
        (their senders are outside the schedule; docs/ros2.md). One that does not decode, or
        comes from anyone but the stream's publisher, is dropped here: the receivers refuse it."""
        for stream, data in self.external:
            try:
                message = decode(data)
            except CodecError:
                continue
            if message.sender != GRAPH.publisher(stream):
                continue
            key = (stream, message.sender, message.seq, message.deliver_s)
            at_s = scheduler.inject(key)
            self._event("orchestrator", "info", f"{stream} from {message.sender} (seq {message.seq}) due at "
                                                f"t = {at_s:.4f} s", t_s=at_s)
            if self.bus_journal is not None:
                self.bus_journal.done(message.sender, {"step": scheduler.step, "t_s": at_s, "sent": [key], "data": [data]})
        self.external.clear()

    def _sim_membership(self, scheduler: Scheduler, subscriptions, watcher: LivelinessWatcher,
                        group: ProcessGroup, now_s: float) -> None:
        self._watch(watcher, group, now_s)
        for name in self.nodes:
            scheduled = name in scheduler.wakeups
            if scheduled and name in self.dead:
                scheduler.drop(name)
            elif not scheduled and name not in self.dead:
                scheduler.add(name, subscriptions[name], at_s=now_s)

    def _sim_faults(self, scheduler: Scheduler, subscriptions, watcher: LivelinessWatcher, group: ProcessGroup,
                    now_s: float) -> None:
        """Between two grants: apply the faults due by the next instant, and any death seen."""
        upcoming = scheduler.peek_time_s() if self.faults else None  # no faults: nothing to look ahead for
        for fault in self._due_faults(now_s if upcoming is None else upcoming):
            # The clock stands still while the fault takes effect: the run stays reproducible.
            self._inject(fault, watcher, group, fault.at_s)
            self._sim_membership(scheduler, subscriptions, watcher, group, fault.at_s)
        if self._membership_due(watcher):
            self._sim_membership(scheduler, subscriptions, watcher, group, now_s)

    def _membership_due(self, watcher: LivelinessWatcher) -> bool:
        """A liveliness event came, or :data:`MEMBERSHIP_POLL_S` passed, since the last look."""
        events, last = self.membership_seen
        now = time.monotonic()
        if watcher.events_seen != events or now - last >= MEMBERSHIP_POLL_S:
            self.membership_seen = (watcher.events_seen, now)
            return True
        return False

    def _drive_wall(self, session: zenoh.Session, watcher: LivelinessWatcher, group: ProcessGroup) -> None:
        t0 = time.time() + WALL_START_DELAY_S
        self.wall_t0_unix_s = t0  # the nodes' clock is time.time() - t0 (a test marks its faults on it)
        session.put(self.prefix + "ctl/start", control.pack("start", t0_unix_s=t0))
        end_s = build.end_time_s(self.scenario)
        rejoins_told, next_look = 0, time.monotonic()
        # The end is the last sample's truth, or the end of time plus a grace: on a loaded
        # machine the plant's last samples may go out well after their instants.
        while time.time() < t0 + end_s + WALL_END_MARGIN_S or (
                not self._has_last_truth() and time.time() < t0 + end_s + WALL_END_GRACE_S):
            # Nothing here is on the loop's path: the bus is taken in batches, once a look, not
            # woken for each message (a process that sleeps between messages pays this
            # machine's after-idle cost on each; back to back, the decodes stay cheap).
            time.sleep(max(0.0, next_look - time.monotonic()))
            next_look = time.monotonic() + WALL_LOOK_S
            self._drain(0.0)
            now = max(time.time() - t0, 0.0)
            for fault in self._due_faults(now):
                self._inject(fault, watcher, group, now)
            self._watch(watcher, group, now)
            if len(self.rejoins) > rejoins_told:
                # A node that (re)joined missed the time origin: say it again (the nodes up
                # already just set the same t0).
                rejoins_told = len(self.rejoins)
                session.put(self.prefix + "ctl/start", control.pack("start", t0_unix_s=t0))
            self.status(self._status_line(now, end_s))

    def _has_last_truth(self) -> bool:
        """Whether the plant's truth of the last sample has been heard (wall time: the plant
        sends its samples in order, the last one last)."""
        if any(d["node"] == "plant" for d in self.deaths):
            return True
        latest = self._latest_truth()
        return latest is not None and latest[0] >= self.scenario.control.periods

    def _status_line(self, t_s: float, end_s: float) -> str:
        latest = self._latest_q()
        error = ""
        if latest is not None:
            sampled_s, q = latest
            # With a path the error is to the reference at that sample, as in the trace.
            target = self.recorder.q_ref if self.recorder.reference is None else self.recorder.reference.q(sampled_s)
            error = f"  |e| = {np.linalg.norm(q - target):.3g}"
        return f"{self.strategy}: t = {t_s:.3f} / {end_s:.3f} s ({self.clock} time){error}"

    def _latest_q(self) -> tuple[float, np.ndarray] | None:
        """The latest sampled configuration and its instant (the plant sends its samples in
        order)."""
        latest = self._latest_truth()
        return None if latest is None else latest[1:]

    def _latest_truth(self) -> tuple[int, float, np.ndarray] | None:
        """``(h, t_s, q)`` of the plant's latest truth, or None. Only that one message is
        decoded here (once): the rest waits for the end of the run, off the clock's path."""
        data = self.latest_truth
        if data is None:
            return None
        if self._truth_decoded[0] is data:
            return self._truth_decoded[1]
        try:
            message = decode(data, self.layout)
            latest = (int(message.body["h"]), message.t_s, np.asarray(message.body["q"], dtype=float))
        except (CodecError, KeyError, TypeError, ValueError):
            latest = None
        self._truth_decoded = (data, latest)
        return latest

    def _stop_nodes(self, session: zenoh.Session, group: ProcessGroup) -> None:
        session.put(self.prefix + "ctl/stop", control.pack("stop"))
        deadline = time.monotonic() + FINAL_TIMEOUT_S
        alive = [name for name in self.nodes if name not in self.dead]
        while any(name not in self.finals for name in alive) and time.monotonic() < deadline:
            self._drain(0.05)
        missing = [name for name in alive if name not in self.finals]
        if missing:
            self._event("orchestrator", "warning", f"no final counters from {', '.join(missing)}"
                                                   f"{self._foreign_note(missing)}")
        if self.launch:
            group.wait(FINAL_TIMEOUT_S)
        self.finals = {name: self.finals[name]["counters"] for name in self.nodes if name in self.finals}

    def _event(self, node: str, level: str, text: str, *, t_s: float | None = None) -> None:
        self.events.append({"t_s": t_s, "node": node, "level": level, "text": text})
