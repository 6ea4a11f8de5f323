"""``skytow run``: one scenario as real processes over Zenoh, strategy by strategy.

For each strategy the orchestrator:

1. opens a Zenoh peer session listening on a free loopback port (the nodes connect to it
   in client mode, so it routes for them: a star, as a router does under compose);
2. starts every node as its own process and waits until each holds its liveliness token;
3. drives the clock: in ``sim`` time it grants instant after instant
   (:class:`transport.runner.Scheduler`), in ``wall`` time it publishes the time origin and
   waits; meanwhile it records everything on the bus (the trace is built from the plant's
   truth as it crossed the bus, by the same :class:`TraceRecorder` as ``skytow simulate``);
4. watches liveliness: a node that dies ends the run with a clear error naming it and when;
5. stops every node (``ctl/stop``, then SIGTERM, then SIGKILL) and collects their counters.
"""

from __future__ import annotations

import queue
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import zenoh

from orchestrator import build
from orchestrator.launch import NodeSpec, ProcessGroup, node_command
from orchestrator.scenario import Scenario
from orchestrator.trace import Trace, TraceRecorder
from transport import control
from transport.codec import CodecError
from transport.runner import Scheduler
from transport.session import LivelinessWatcher, free_tcp_port, init_quiet_logging, loopback_endpoint, make_config

READY_TIMEOUT_S = 60.0
STEP_TIMEOUT_S = 30.0
FINAL_TIMEOUT_S = 10.0
# Wall clock: the nodes get this long between the start message and t = 0.
WALL_START_DELAY_S = 0.5
WALL_END_MARGIN_S = 0.2


class RunFailure(RuntimeError):
    """A run that could not complete: a node did not come up, died, or stopped answering."""


@dataclass
class StrategyResult:
    strategy: str
    trace: Trace
    counters: dict[str, dict]
    wall_s: float
    events: list[dict] = field(default_factory=list)


def new_run_id(name: str) -> str:
    """A key-safe run id: ``<scenario>-<time>-<random>``."""
    safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in name)[:40]
    return f"{safe}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"


class BusRun:
    """One strategy of one scenario on the bus (see the module docstring)."""

    def __init__(self, scenario: Scenario, strategy: str, *, gain_per_s: float, clock: str, run_id: str,
                 scenario_path: Path, log_dir: Path, status: Callable[[str], None] | None = None,
                 launch: bool = True, listen: str | None = None):
        self.scenario, self.strategy, self.gain_per_s, self.clock = scenario, strategy, gain_per_s, clock
        self.run_id, self.scenario_path, self.log_dir = run_id, scenario_path, log_dir
        self.status = status or (lambda text: None)
        self.launch = launch
        self.listen = listen
        self.nodes = build.node_names(strategy)
        self.prefix = f"skytow/{run_id}/"
        self.inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
        control_ = scenario.control
        self.recorder = TraceRecorder(strategy=strategy, period_s=control_.period_s, periods=control_.periods,
                                      q_ref=scenario.q_ref)
        self.dones: dict[str, dict] = {}
        self.finals: dict[str, dict] = {}
        self.events: list[dict] = []

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))

    def execute(self) -> StrategyResult:
        init_quiet_logging()
        endpoint = self.listen or loopback_endpoint(free_tcp_port())
        start = time.perf_counter()
        config = make_config("peer", listen=[endpoint]) if self.launch else make_config(connect=[endpoint])
        with zenoh.open(config) as session, ProcessGroup(self.log_dir) as group:
            subscriber = session.declare_subscriber(self.prefix + "**", self._on_sample)
            watcher = LivelinessWatcher(session, self.prefix + "alive/*")
            try:
                if self.launch:
                    for name in self.nodes:
                        group.start(NodeSpec(name, node_command(
                            name, scenario_path=self.scenario_path, strategy=self.strategy, run_id=self.run_id,
                            clock=self.clock, connect=endpoint, gain_per_s=self.gain_per_s)))
                self._wait_ready(watcher, group)
                self._event("orchestrator", "info", f"all {len(self.nodes)} nodes up: {', '.join(self.nodes)}")
                if self.clock == "sim":
                    self._drive_sim(session, watcher, group)
                else:
                    self._drive_wall(session, watcher, group)
                self._stop_nodes(session, group)
            finally:
                watcher.close()
                subscriber.undeclare()
        trace = self.recorder.trace()
        trace.events = self.events + self.recorder.events
        return StrategyResult(self.strategy, trace, self.finals, time.perf_counter() - start, trace.events)

    # -- readiness and liveliness --------------------------------------------------------
    def _alive_key(self, name: str) -> str:
        return self.prefix + f"alive/{name}"

    def _wait_ready(self, watcher: LivelinessWatcher, group: ProcessGroup) -> None:
        deadline = time.monotonic() + READY_TIMEOUT_S
        self.status(f"{self.strategy}: starting {len(self.nodes)} node processes")
        while True:
            missing = [name for name in self.nodes if self._alive_key(name) not in watcher.alive()]
            if not missing:
                return
            exited = group.exited()
            for name in missing:
                if name in exited:
                    raise RunFailure(f"node {name} exited with status {exited[name]} before it came up; "
                                     f"its log ({self.log_dir / (name + '.log')}) ends with:\n{group.log_tail(name)}")
            if time.monotonic() > deadline:
                raise RunFailure(f"nodes {', '.join(missing)} did not come up within {READY_TIMEOUT_S:.0f} s; "
                                 f"see their logs in {self.log_dir}")
            watcher.next_event(0.1)

    def _check_alive(self, watcher: LivelinessWatcher, now_s: float) -> None:
        alive = watcher.alive()
        dead = [name for name in self.nodes if self._alive_key(name) not in alive]
        if dead:
            text = f"node {', '.join(dead)} died at t = {now_s:.4f} s (sim time of the last grant)"
            self._event("orchestrator", "error", text)
            raise RunFailure(text)

    # -- the bus ---------------------------------------------------------------------------
    def _drain(self, timeout_s: float) -> None:
        """Take what arrived: data to the recorder, reports to their tables."""
        try:
            key, data = self.inbox.get(timeout=timeout_s)
        except queue.Empty:
            return
        while True:
            self._dispatch(key[len(self.prefix):], data)
            try:
                key, data = self.inbox.get_nowait()
            except queue.Empty:
                return

    def _dispatch(self, item: str, data: bytes) -> None:
        if item.startswith("clock/done/") or item.startswith("ctl/final/"):
            try:
                message = control.unpack(data)
            except CodecError:
                return
            table = self.dones if message["kind"] == "done" else self.finals
            if message["kind"] in ("done", "final") and isinstance(message.get("node"), str):
                table[message["node"]] = message
        elif not (item.startswith("clock/") or item.startswith("ctl/") or item.startswith("alive/")):
            self.recorder.receive(item, data)

    def _drive_sim(self, session: zenoh.Session, watcher: LivelinessWatcher, group: ProcessGroup) -> None:
        subscriptions = {name: build.behaviour(name, self.scenario, self.strategy, self.gain_per_s).subscriptions
                         for name in self.nodes}
        scheduler = Scheduler(subscriptions, end_s=build.end_time_s(self.scenario))
        grant_publisher = session.declare_publisher(self.prefix + "clock/grant",
                                                    congestion_control=zenoh.CongestionControl.BLOCK)
        end_s = build.end_time_s(self.scenario)
        last_status = 0.0
        while (grant := scheduler.next_grant()) is not None:
            self.dones.clear()
            grant_publisher.put(control.pack("grant", step=grant.step, t_s=grant.t_s,
                                             work={n: [list(k) for k in keys] for n, keys in grant.work.items()}))
            deadline = time.monotonic() + STEP_TIMEOUT_S
            while any(name not in self.dones or self.dones[name]["step"] != grant.step for name in grant.work):
                self._drain(0.05)
                self._check_alive(watcher, grant.t_s)
                if time.monotonic() > deadline:
                    waiting = [n for n in grant.work if n not in self.dones]
                    raise RunFailure(f"grant {grant.step} at t = {grant.t_s} s: no answer from {', '.join(waiting)} "
                                     f"within {STEP_TIMEOUT_S:.0f} s")
            for name in grant.work:
                report = self.dones[name]
                scheduler.done(name, report["sent"], report["next_wakeup_s"])
            if time.perf_counter() - last_status > 0.25:
                last_status = time.perf_counter()
                self.status(self._status_line(grant.t_s, end_s))
        self._drain(0.05)

    def _drive_wall(self, session: zenoh.Session, watcher: LivelinessWatcher, group: ProcessGroup) -> None:
        t0 = time.time() + WALL_START_DELAY_S
        session.put(self.prefix + "ctl/start", control.pack("start", t0_unix_s=t0))
        end_s = build.end_time_s(self.scenario)
        while time.time() < t0 + end_s + WALL_END_MARGIN_S:
            self._drain(0.05)
            now = time.time() - t0
            self._check_alive(watcher, max(now, 0.0))
            self.status(self._status_line(max(now, 0.0), end_s))

    def _status_line(self, t_s: float, end_s: float) -> str:
        truths = self.recorder.truth
        error = ""
        if truths:
            import numpy as np

            h = max(truths)
            error = f"  |e| = {np.linalg.norm(truths[h][1] - self.recorder.q_ref):.3g}"
        return f"{self.strategy}: t = {t_s:.3f} / {end_s:.3f} s ({self.clock} time){error}"

    def _stop_nodes(self, session: zenoh.Session, group: ProcessGroup) -> None:
        session.put(self.prefix + "ctl/stop", control.pack("stop"))
        deadline = time.monotonic() + FINAL_TIMEOUT_S
        while any(name not in self.finals for name in self.nodes) and time.monotonic() < deadline:
            self._drain(0.05)
        missing = [name for name in self.nodes if name not in self.finals]
        if missing:
            self._event("orchestrator", "warning", f"no final counters from {', '.join(missing)}")
        if self.launch:
            group.wait(FINAL_TIMEOUT_S)
        self.finals = {name: self.finals[name]["counters"] for name in self.nodes if name in self.finals}

    def _event(self, node: str, level: str, text: str) -> None:
        self.events.append({"t_s": None, "node": node, "level": level, "text": text})
