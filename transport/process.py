"""A node as an OS process on the Zenoh bus: the thin runner around a :class:`NodeRunner`.

Keys (all under ``skytow/<run>/``): the node subscribes to each stream of its behaviour and
to the control keys of :mod:`transport.control`; it publishes on the streams its behaviour
returns, on ``clock/done/<node>`` and ``ctl/final/<node>``, and holds the liveliness token
``alive/<node>`` while it is up.

Clocks:
- ``sim``: nothing happens until the clock owner grants an instant. The node waits until
  every message the grant lists has arrived, applies them (and, granted alone, goes on to
  its own wake-ups before the grant's horizon while it sends nothing), publishes what it
  sent and reports ``done`` with a copy of it: the clock owner records the run from the
  reports and never has to take the data streams. The trace is a function of the scenario
  and seeds alone.
- ``wall``: after ``ctl/start`` the node runs in real time on ``time.time() - t0``: it
  applies each message as it arrives and wakes at its behaviour's wake-up times. The link
  delay is served at the sender, which holds each copy until its delivery time.

A Zenoh callback only queues ``(key, bytes)``; all work happens in the main thread. The callback
runs on Zenoh's receiving thread (:func:`direct_callback`), not on a Python thread of its own
that a sample would have to wake first (docs/delay.md, "Under load, measured"). SIGTERM
and SIGINT end the loop, and the ``with`` block closes the session (a callback subscriber on a
session never closed would keep the process alive). The node also exits when its parent
(the orchestrator) goes away, so a ``kill -9`` of the orchestrator leaves no orphans.
"""

from __future__ import annotations

import gc
import heapq
import os
import queue
import signal
import sys
import time
from array import array
from collections import Counter
from typing import Any

import zenoh

from skytow.transport import control
from skytow.transport.codec import CodecError
from skytow.transport.runner import NodeRunner, Sent
from skytow.transport.session import declare_liveliness_token, declare_reliable_publisher, init_quiet_logging, run_prefix

# How long a granted node waits for the messages the grant lists before it gives up:
# far above any loopback delivery, short enough that a lost message fails the run clearly.
GRANT_WAIT_TIMEOUT_S = 20.0
# Exit status of a node that could not open its Zenoh session (a port in use, no router).
EXIT_NO_NETWORK = 2
IDLE_POLL_S = 0.05
# Samples of measured one-way latency kept for the summary (wall clock only).
MAX_LATENCY_SAMPLES = 100_000


# The control keys a node obeys, each with the one kind it may carry; grants come on
# ``clock/grant/<node>``, so a node wakes only for the instants it works at.
_CONTROL_KEYS = {"ctl/start": "start", "ctl/stop": "stop"}


def direct_callback(on_sample):
    """``on_sample`` called on Zenoh's receiving thread (it takes the GIL there).

    A plain Python callable is run by zenoh-python on a Python thread of its own, fed through a
    channel: each sample then wakes that thread, which queues it and wakes the main thread, two
    wake-ups where one will do. On a loaded machine every wake-up waits for a core; with the
    direct callback the plans reached the agents late less often (docs/delay.md). The
    callback must stay short: it holds up the session's receiving while it runs."""
    return zenoh.handlers.Callback(on_sample, indirect=False)


def grant_key(node: str) -> str:
    """Where the clock owner grants ``node`` its instants (below ``skytow/<run>/``)."""
    return control.GRANT_KEY.format(node=node)


def settle_heap() -> None:
    """Collect what start-up left behind and freeze the rest out of the garbage collector's
    view (:func:`gc.freeze`): the tens of thousands of objects the imports made would
    otherwise be scanned again by the first collections of the run, which took up to 4.6 ms
    at once in a node, most of a 5 ms period. The run's own objects are collected as usual."""
    gc.collect()
    gc.freeze()


class NodeFailure(RuntimeError):
    """The node cannot go on (a message it was told to apply never came)."""


class _Stop(Exception):
    pass


def _raise_stop(_signum, _frame):
    raise _Stop()


class NodeProcess:
    """The bus side of one node; :meth:`run` is the process's main loop."""

    def __init__(self, runner: NodeRunner, *, run_id: str, config: zenoh.Config, clock: str):
        if clock not in ("sim", "wall"):
            raise ValueError(f"clock: expected 'sim' or 'wall', got {clock!r}")
        self.runner, self.run_id, self.config, self.clock = runner, run_id, config, clock
        self.name = runner.name
        self.prefix = run_prefix(run_id)
        self.grant_item = grant_key(self.name)
        self.control_keys = {**_CONTROL_KEYS, self.grant_item: "grant"}
        # SimpleQueue: a C queue whose blocking get wakes faster than queue.Queue's Condition.
        self.inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self.publishers: dict[str, Any] = {}
        self.parent = os.getppid()
        self.control_rejects: Counter[str] = Counter()
        # Grants are numbered by the clock owner; one not newer than the last seen is a
        # replay (or garbage) and is never served.
        self.last_grant_step = 0
        self.latencies_s = array("d")  # 8 bytes a sample
        self.t0_unix_s: float | None = None
        self.delayed: list[tuple[float, int, Sent]] = []
        self.sequence = 0
        # Why run() returned 0: False after ctl/stop (the part is over; a pooled process
        # goes on to the next, transport.pool), True on a signal or the parent's exit.
        self.interrupted = False

    # -- plumbing -----------------------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))

    def _publisher(self, session: zenoh.Session, key: str):
        publisher = self.publishers.get(key)
        if publisher is None:
            publisher = self.publishers[key] = declare_reliable_publisher(session, self.prefix + key)
        return publisher

    def _publish(self, session: zenoh.Session, key: str, data: bytes) -> None:
        self._publisher(session, key).put(data)

    def run(self) -> int:
        init_quiet_logging()
        signal.signal(signal.SIGTERM, _raise_stop)
        signal.signal(signal.SIGINT, _raise_stop)
        try:
            session_context = zenoh.open(self.config)
        except zenoh.ZError as error:
            print(f"{self.name}: could not join the Zenoh network: {error}\n"
                  f"{self.name}: if an address is in use, pick another --listen port; if a router or "
                  "peer is unreachable, check --connect or $SKYTOW_ZENOH_ROUTER", file=sys.stderr, flush=True)
            return EXIT_NO_NETWORK
        try:
            with session_context as session:
                on_sample = direct_callback(self._on_sample)
                subscribers = [session.declare_subscriber(self.prefix + stream, on_sample)
                               for stream in self.runner.behaviour.subscriptions]
                subscribers.append(session.declare_subscriber(self.prefix + self.grant_item, on_sample))
                subscribers.append(session.declare_subscriber(self.prefix + "ctl/*", on_sample))
                for stream in self.runner.behaviour.publications:
                    self._publisher(session, stream)
                self._publisher(session, control.DONE_KEY.format(node=self.name))
                self.runner.behaviour.warm_up()
                settle_heap()
                token = declare_liveliness_token(session, self.prefix + f"alive/{self.name}")
                try:
                    self._loop(session)
                finally:
                    token.undeclare()
                    for subscriber in subscribers:
                        subscriber.undeclare()
        except _Stop:
            self.interrupted = True
            return 0
        except NodeFailure as error:
            print(f"{self.name}: {error}", file=sys.stderr, flush=True)
            return 1
        return 0

    def _loop(self, session: zenoh.Session) -> None:
        grant = None
        while True:
            if os.getppid() != self.parent:
                raise _Stop()
            try:
                key, data = self.inbox.get(timeout=self._timeout_s(grant))
            except queue.Empty:
                key, data = None, None
            if key is not None:
                item = key[len(self.prefix):]
                if item == self.grant_item or item.startswith("ctl/"):
                    message = self._control(item, data)
                    if message is None:
                        continue
                    if message["kind"] == "stop":
                        self._publish(session, control.FINAL_KEY.format(node=self.name), control.pack(
                            "final", node=self.name, counters=self.counters()))
                        return
                    if message["kind"] == "start":
                        self.t0_unix_s = message["t0_unix_s"]
                    if message["kind"] == "grant" and self.name in message["work"]:
                        grant = (message, time.monotonic())
                else:
                    self._arrival(item, data)
            grant = self._serve_grant(session, grant)
            self._serve_wall(session)

    def _control(self, item: str, data: bytes) -> dict | None:
        expected = self.control_keys.get(item)
        if expected is None:
            return None  # our own final and other nodes' reports travel on ctl/* too: not for us
        try:
            message = control.unpack(data)
            if message["kind"] != expected:
                raise CodecError("kind", f"{item}: expected a {expected} message, got {message['kind']!r}")
            if expected == "grant":
                self._check_grant_step(message.get("step"))
        except CodecError as error:
            self.control_rejects[error.reason] += 1
            if error.reason == "version" and self.control_rejects["version"] == 1:
                # Said once: an orchestrator of another build would otherwise only time out.
                print(f"{self.name}: refused a control message on {item}: {error}", file=sys.stderr, flush=True)
            return None
        return message

    def _check_grant_step(self, step: Any) -> None:
        if isinstance(step, bool) or not isinstance(step, int):
            raise CodecError("type", f"grant.step: expected an int, got {type(step).__name__}")
        if step <= self.last_grant_step:
            raise CodecError("stale", f"grant.step: expected > {self.last_grant_step}, got {step}")
        self.last_grant_step = step

    def _arrival(self, stream: str, data: bytes) -> None:
        key = self.runner.receive(stream, data)
        if key is not None and self.clock == "wall" and self.t0_unix_s is not None:
            if len(self.latencies_s) < MAX_LATENCY_SAMPLES:
                message = self.runner.inbox[key]
                self.latencies_s.append(self._now_s() - message.t_s)

    # -- sim clock ----------------------------------------------------------------------
    def _serve_grant(self, session: zenoh.Session, grant):
        if grant is None:
            return None
        message, since = grant
        keys = message["work"][self.name]
        if not self.runner.has_all(keys):
            if time.monotonic() - since > GRANT_WAIT_TIMEOUT_S:
                missing = [key for key in keys if tuple(key) not in self.runner.inbox]
                raise NodeFailure(f"grant {message['step']} at t = {message['t_s']} s: "
                                  f"{len(missing)} message(s) never arrived, first {missing[0]}")
            return grant
        sent, t_s = self.runner.step_until(message["t_s"], keys, message["until_s"])
        for copy in sent:
            self._publish(session, copy.stream, copy.data)
        self._publish(session, control.DONE_KEY.format(node=self.name), control.pack(
            "done", node=self.name, step=message["step"], sent=[copy.key for copy in sent],
            data=[copy.data for copy in sent], t_s=t_s, next_wakeup_s=self.runner.behaviour.next_wakeup_s()))
        return None

    def _timeout_s(self, grant) -> float:
        if grant is not None:
            return 0.01
        if self.clock != "wall" or self.t0_unix_s is None:
            return IDLE_POLL_S
        deadlines = [t for t in (self.runner.behaviour.next_wakeup_s(),) if t is not None]
        if self.delayed:
            deadlines.append(self.delayed[0][0])
        if not deadlines:
            return IDLE_POLL_S
        return min(IDLE_POLL_S, max(0.0, min(deadlines) - self._now_s()))

    # -- wall clock ---------------------------------------------------------------------
    def _now_s(self) -> float:
        return time.time() - self.t0_unix_s

    def _serve_wall(self, session: zenoh.Session) -> None:
        if self.clock != "wall" or self.t0_unix_s is None:
            return
        now = self._now_s()
        wake = self.runner.behaviour.next_wakeup_s()
        if self.runner.inbox or (wake is not None and wake <= now):
            for copy in self.runner.step_arrivals(now):
                self.sequence += 1
                heapq.heappush(self.delayed, (copy.key[3], self.sequence, copy))
        while self.delayed and self.delayed[0][0] <= self._now_s():
            copy = heapq.heappop(self.delayed)[2]
            self._publish(session, copy.stream, copy.data)

    def counters(self) -> dict:
        counters = self.runner.counters()
        counters["control_rejected"] = sum(self.control_rejects.values())
        counters["control_rejected_by_reason"] = dict(sorted(self.control_rejects.items()))
        if self.latencies_s:
            counters["latencies_s"] = self.latencies_s.tolist()
        return counters
