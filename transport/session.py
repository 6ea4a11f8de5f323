"""Zenoh session set-up for skytow nodes (eclipse-zenoh 1.10).

Topology (measured with zenoh 1.10.2, three processes on loopback)
------------------------------------------------------------------
- Peers do **not** forward for each other in the default ``peer_to_peer`` routing: if the
  orchestrator listens on ``tcp/127.0.0.1:P`` and two nodes only connect to it (listening
  nowhere), a publisher on one node never reaches a subscriber on the other. Turning gossip
  off, or ``routing.peer.mode = "linkstate"`` without listeners, does not help either.
- What works in peer mode: every node **listens on its own loopback port**
  (``tcp/127.0.0.1:0`` is fine, the OS picks it) and connects to the orchestrator's, with
  **gossip scouting on**. Gossip tells each newcomer the others' locators and the peers
  form a full mesh by themselves. :func:`make_config` does exactly this by default in peer
  mode (``listen`` empty -> ``["tcp/127.0.0.1:0"]``), so "the orchestrator listens, every
  node connects to it" is all a caller writes.
- Client mode to a listening peer also works (the peer routes for its clients), as does
  client mode to a router (``SKYTOW_ZENOH_ROUTER=tcp/router:7447``, compose/multi-host).
- Samples published before the mesh has formed are simply not delivered: wait for
  :func:`wait_for_matching` (or a liveliness token) before the first put that matters.

Delivery
--------
Use :func:`declare_reliable_publisher`: reliable and ``CongestionControl.BLOCK``; Zenoh's
default for puts is ``DROP``, and Zenoh's own drops must never stand in for the link model.

Authentication
--------------
``user``/``password`` go to ``transport/auth/usrpwd``; the listening node also needs
``auth_dictionary_file`` (``user:password`` lines). Measured: a peer with the wrong password
is refused at link set-up (Zenoh logs an ERROR and retries) but its ``zenoh.open`` does not
fail; nothing it publishes arrives.

Liveliness
----------
``session.liveliness().declare_token(key)`` works in 1.10; a liveliness subscriber with
``history=True`` reports tokens already present as PUT samples, and DELETE samples when a
token goes (undeclared, session closed, or the process died: the TCP link closes and the
remote side drops the token within milliseconds; only a vanished host waits for the
transport lease). See :func:`declare_liveliness_token` and :class:`LivelinessWatcher`.

Clean shutdown
--------------
Measured: a process that declared a *callback* subscriber and reaches the end of its
script without closing the session hangs forever at interpreter exit; with
``with zenoh.open(config) as session:`` (or ``session.close()``, or undeclaring the
callback subscriber) it exits at once. The default SIGTERM action kills the process
without closing anything (exit status -15); to close cleanly, turn SIGTERM into an
exception in the main thread so the ``with`` block unwinds::

    install_sigterm_exit()            # SIGTERM -> SystemExit(0) in the main thread
    zenoh.init_log_from_env_or("error")
    with zenoh.open(make_config(connect=[orchestrator])) as session:
        token = declare_liveliness_token(session, node_key(run_id, "alive", "agent-1"))
        sub = subscribe_to_queue(session, node_key(run_id, "measurement"), inbox)
        while True:
            key, payload = inbox.get()   # blocking here is fine: the signal interrupts it

Callbacks run on Zenoh threads: never block in them; hand samples to a ``queue.Queue``.

Logging
-------
``zenoh.init_log_from_env_or("error")`` exists (and ``zenoh.try_init_log_from_env()``):
Zenoh logs go to stdout at the ``RUST_LOG`` level, or at the given level when ``RUST_LOG``
is unset. :func:`init_quiet_logging` calls it at most once per process.
"""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

ROUTER_ENV = "SKYTOW_ZENOH_ROUTER"
MODES = ("peer", "client")
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
KEY_ROOT = "skytow"
DEFAULT_LOG_LEVEL = "error"
_ENDPOINT_PATTERN = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
# Characters with a meaning in Zenoh key expressions; never inside one of our chunks.
_KEY_CHUNK_FORBIDDEN = re.compile(r"[*$?#/\s]")
_WILDCARD_CHUNKS = ("*", "**")
_MATCH_POLL_S = 0.01

_log_initialised = False
_log_lock = threading.Lock()


class SessionConfigError(ValueError):
    """A Zenoh session setting is invalid; the message names it and the fix."""


def _check_endpoints(name: str, endpoints: Sequence[str]) -> tuple[str, ...]:
    if isinstance(endpoints, str):
        raise SessionConfigError(f"{name}: expected a list of endpoints, got the single string {endpoints!r}; wrap it in []")
    for endpoint in endpoints:
        if not isinstance(endpoint, str) or not _ENDPOINT_PATTERN.match(endpoint):
            raise SessionConfigError(f"{name}: expected endpoints like 'tcp/127.0.0.1:7447', got {endpoint!r}")
    return tuple(endpoints)


@dataclass(frozen=True)
class ZenohEndpoints:
    """How a node joins the Zenoh network.

    Parameters
    ----------
    mode : str
        ``"peer"`` (local runs, tests) or ``"client"`` (to a router or a listening peer).
    listen, connect : tuple[str, ...]
        Zenoh endpoints, e.g. ``"tcp/127.0.0.1:7447"``. In peer mode an empty ``listen``
        becomes ``("tcp/127.0.0.1:0",)`` so gossip can mesh the peers on loopback only.
    multicast_scouting, gossip_scouting : bool
        Multicast is off by default (no traffic beyond the given endpoints); gossip is
        on, because peer mode needs it to form the mesh (module docstring).
    user, password : str or None
        Zenoh user/password authentication (``transport/auth/usrpwd``); both or neither.
    auth_dictionary_file : str or None
        ``user:password`` lines a *listening* node checks newcomers against.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    user: str | None = None
    password: str | None = None
    auth_dictionary_file: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise SessionConfigError(f"mode: expected one of {MODES}, got {self.mode!r}")
        object.__setattr__(self, "listen", _check_endpoints("listen", self.listen))
        object.__setattr__(self, "connect", _check_endpoints("connect", self.connect))
        if self.mode == "client" and self.listen:
            raise SessionConfigError(f"listen: a client does not listen, got {list(self.listen)}; drop it or use mode='peer'")
        if self.mode == "client" and not self.connect:
            raise SessionConfigError(f"connect: a client needs a router or peer to connect to; set connect or ${ROUTER_ENV}")
        if (self.user is None) != (self.password is None):
            raise SessionConfigError("user/password: give both for Zenoh usrpwd authentication, or neither")

    def as_json(self) -> dict[str, Any]:
        """The Zenoh configuration as a JSON-ready dictionary."""
        listen = list(self.listen) or ([LOOPBACK_ANY_PORT] if self.mode == "peer" else [])
        config: dict[str, Any] = {
            "mode": self.mode,
            "connect": {"endpoints": list(self.connect)},
            "listen": {"endpoints": listen},
            "scouting": {
                "multicast": {"enabled": self.multicast_scouting},
                "gossip": {"enabled": self.gossip_scouting},
            },
        }
        usrpwd = {"user": self.user, "password": self.password, "dictionary_file": self.auth_dictionary_file}
        usrpwd = {key: value for key, value in usrpwd.items() if value is not None}
        if usrpwd:
            config["transport"] = {"auth": {"usrpwd": usrpwd}}
        return config

    def to_config(self) -> zenoh.Config:
        return zenoh.Config.from_json5(json.dumps(self.as_json()))


def make_config(
    mode: str | None = None,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    multicast_scouting: bool = False,
    *,
    gossip_scouting: bool = True,
    user: str | None = None,
    password: str | None = None,
    auth_dictionary_file: str | None = None,
) -> zenoh.Config:
    """A Zenoh config for one node.

    With ``mode=None`` the node is a client of ``$SKYTOW_ZENOH_ROUTER`` when that variable
    is set (its value, e.g. ``tcp/router:7447``, is added to ``connect`` and ``listen`` is
    ignored), else a peer. See :class:`ZenohEndpoints` for the other parameters.
    """
    router = os.environ.get(ROUTER_ENV, "").strip()
    if mode is None and router:
        mode, listen, connect = "client", (), (router, *[c for c in connect if c != router])
    endpoints = ZenohEndpoints(
        mode=mode or "peer",
        listen=tuple(listen),
        connect=tuple(connect),
        multicast_scouting=multicast_scouting,
        gossip_scouting=gossip_scouting,
        user=user,
        password=password,
        auth_dictionary_file=auth_dictionary_file,
    )
    return endpoints.to_config()


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS's choice)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def loopback_endpoint(port: int) -> str:
    """``tcp/127.0.0.1:<port>``."""
    return f"tcp/127.0.0.1:{port}"


def node_key(run_id: str, *chunks: str) -> str:
    """The key expression ``skytow/<run_id>/<chunk>/...``.

    Chunks are plain words, or exactly ``*`` / ``**`` (Zenoh wildcards, for subscribers);
    the run id is always a plain word.
    """
    for index, chunk in enumerate((run_id, *chunks)):
        if index > 0 and chunk in _WILDCARD_CHUNKS:
            continue
        if not isinstance(chunk, str) or not chunk or _KEY_CHUNK_FORBIDDEN.search(chunk):
            raise SessionConfigError(
                f"key chunk: expected a non-empty word without '*$?#/' or spaces, got {chunk!r}"
            )
    return "/".join((KEY_ROOT, run_id, *chunks))


def run_prefix(run_id: str) -> str:
    """``skytow/<run_id>/``, the run id checked as :func:`node_key` checks it: every key of a
    run is this prefix and a stream or control name (which may hold slashes,
    ``command/robot/1``)."""
    return node_key(run_id) + "/"


def init_quiet_logging(level: str = DEFAULT_LOG_LEVEL) -> None:
    """Route Zenoh's logs to stdout at ``$RUST_LOG`` or ``level``; once per process."""
    global _log_initialised
    with _log_lock:
        if not _log_initialised:
            zenoh.init_log_from_env_or(level)
            _log_initialised = True


def install_sigterm_exit() -> None:
    """Make SIGTERM raise ``SystemExit(0)`` in the main thread, so ``with`` blocks close."""

    def _exit(_signum: int, _frame: Any) -> None:
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, _exit)


def declare_reliable_publisher(session: zenoh.Session, key_expr: str) -> zenoh.Publisher:
    """A publisher that never lets Zenoh drop a sample (reliable, blocking when congested).

    Not ``express``: Zenoh may then put messages sent back to back into one batch (a node's
    report and its data, a clock's grants), one write and one wake-up at the peer instead of
    one each. In four alternating pairs of 300-period sim-time runs on the shared 2-core
    machine, every process together spent 6.1-7.3 ms of CPU per period against 7.2-8.4 ms
    express (1.78x against 1.51x real time at the median); the one-way latency at 100 Hz
    and 1 kHz and the wall-time loop delay did not change beyond the machine's noise."""
    return session.declare_publisher(
        key_expr,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        express=False,
    )


def wait_for_matching(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Wait until some subscriber matches ``publisher``; False after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(_MATCH_POLL_S)
    return True


def subscribe_to_queue(session: zenoh.Session, key_expr: str, sink: queue.Queue) -> zenoh.Subscriber:
    """Subscribe, putting ``(key: str, payload: bytes)`` on ``sink`` from Zenoh's thread.

    The callback never blocks (use an unbounded queue); decode in your own thread.
    """

    def _on_sample(sample: zenoh.Sample) -> None:
        sink.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))

    return session.declare_subscriber(key_expr, _on_sample)


def declare_liveliness_token(session: zenoh.Session, key_expr: str) -> zenoh.LivelinessToken:
    """Announce this node as alive at ``key_expr`` until the token or session is closed."""
    return session.liveliness().declare_token(key_expr)


@dataclass(frozen=True)
class LivelinessEvent:
    """A token appeared (``alive=True``) or went away (``alive=False``)."""

    key: str
    alive: bool


class LivelinessWatcher:
    """Follows the liveliness tokens under a key expression (e.g. ``skytow/<run>/alive/*``).

    Tokens present at declaration are reported too (``history=True``). Events queue up in
    arrival order; :meth:`alive` is the current set of live keys.
    """

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self._events: queue.Queue[LivelinessEvent] = queue.Queue()
        self._alive: set[str] = set()
        self._changed = threading.Condition()
        # How many events have come so far: a cheap "anything new?" for pollers.
        self.events_seen = 0
        self._subscriber = session.liveliness().declare_subscriber(key_expr, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        event = LivelinessEvent(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        with self._changed:
            if event.alive:
                self._alive.add(event.key)
            else:
                self._alive.discard(event.key)
            self.events_seen += 1
            self._changed.notify_all()
        self._events.put_nowait(event)

    def alive(self) -> frozenset[str]:
        with self._changed:
            return frozenset(self._alive)

    def next_event(self, timeout_s: float) -> LivelinessEvent | None:
        """The next appearance/disappearance, or None after ``timeout_s``."""
        try:
            return self._events.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def wait_for(self, key: str, *, alive: bool, timeout_s: float) -> bool:
        """Wait until ``key`` is (or is no longer) alive; False after ``timeout_s``."""
        with self._changed:
            return self._changed.wait_for(lambda: (key in self._alive) == alive, timeout=timeout_s)

    def close(self) -> None:
        self._subscriber.undeclare()
