"""Zenoh sessions: config building, and real processes on loopback (every wait bounded)."""

from __future__ import annotations

import json
import queue
import select
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from skytow.transport.codec import decode, encode, make_message
from skytow.transport.process import direct_callback
from skytow.transport.session import (
    ROUTER_ENV,
    LivelinessWatcher,
    SessionConfigError,
    ZenohEndpoints,
    declare_reliable_publisher,
    free_tcp_port,
    init_quiet_logging,
    loopback_endpoint,
    make_config,
    node_key,
    subscribe_to_queue,
    wait_for_matching,
)

REPO = Path(__file__).resolve().parents[1]
STARTUP_TIMEOUT_S = 15.0
MESSAGE_TIMEOUT_S = 10.0
EXIT_TIMEOUT_S = 10.0
NEGATIVE_TIMEOUT_S = 3.0

# A node that announces itself and echoes every ping back as a pong, until SIGTERM.
ECHO_NODE = """
import json, queue, sys
import zenoh
from skytow.transport.session import *
install_sigterm_exit()
init_quiet_logging()
run_id, endpoints = sys.argv[1], ZenohEndpoints(**json.loads(sys.argv[2]))
inbox = queue.Queue()
with zenoh.open(endpoints.to_config()) as session:
    token = declare_liveliness_token(session, node_key(run_id, "alive", "echo"))
    pong = declare_reliable_publisher(session, node_key(run_id, "pong"))
    sub = subscribe_to_queue(session, node_key(run_id, "ping"), inbox)
    print("ready", flush=True)
    while True:
        key, payload = inbox.get()
        pong.put(payload)
"""

# A node that only holds a session open (the orchestrator's listening role).
HUB_NODE = """
import json, sys, time
import zenoh
from skytow.transport.session import *
install_sigterm_exit()
init_quiet_logging()
with zenoh.open(ZenohEndpoints(**json.loads(sys.argv[2])).to_config()) as session:
    print("ready", flush=True)
    while True:
        time.sleep(1.0)
"""


def endpoints_json(**fields) -> str:
    return json.dumps(fields)


def spawn(code: str, run_id: str, endpoints: str) -> subprocess.Popen:
    child = subprocess.Popen(
        [sys.executable, "-c", code, run_id, endpoints],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return child


def wait_ready(child: subprocess.Popen) -> None:
    """Wait for the child's "ready" line; select() bounds the wait (readline alone would not)."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while (remaining := deadline - time.monotonic()) > 0:
        readable, _, _ = select.select([child.stdout], [], [], remaining)
        if not readable:
            break
        line = child.stdout.readline()
        if line.strip() == "ready":
            return
        if not line:  # end of file: the child died
            raise AssertionError(f"child exited with {child.wait(EXIT_TIMEOUT_S)}: {child.stderr.read()}")
    raise AssertionError(f"child not ready within {STARTUP_TIMEOUT_S} s")


@pytest.fixture
def children() -> Iterator[list[subprocess.Popen]]:
    started: list[subprocess.Popen] = []
    try:
        yield started
    finally:
        for child in started:
            if child.poll() is None:
                child.terminate()
        for child in started:
            try:
                child.wait(timeout=EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait(timeout=EXIT_TIMEOUT_S)


@pytest.fixture
def run_id() -> str:
    return "test" + uuid.uuid4().hex[:8]


def ping_until_pong(session: zenoh.Session, run_id: str, timeout_s: float = MESSAGE_TIMEOUT_S) -> bytes | None:
    """Send a codec message as ping until a pong comes back (the mesh may still be forming)."""
    inbox: queue.Queue = queue.Queue()
    sub = subscribe_to_queue(session, node_key(run_id, "pong"), inbox)
    ping = declare_reliable_publisher(session, node_key(run_id, "ping"))
    wait_for_matching(ping, timeout_s)
    deadline = time.monotonic() + timeout_s
    seq = 0
    try:
        while time.monotonic() < deadline:
            body = {"level": "info", "text": f"ping {seq}", "node": "test"}
            ping.put(encode(make_message("event", sender="test", seq=seq, t_s=0.0, deliver_s=0.0, body=body)))
            seq += 1
            try:
                return inbox.get(timeout=0.2)[1]
            except queue.Empty:
                continue
    finally:
        sub.undeclare()
        ping.undeclare()
    return None


# --------------------------------------------------------------------------- config


def test_peer_default_listens_on_loopback_only_with_multicast_off(monkeypatch):
    monkeypatch.delenv(ROUTER_ENV, raising=False)
    config = make_config(connect=["tcp/127.0.0.1:7447"])
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("listen"))["endpoints"] == ["tcp/127.0.0.1:0"]
    assert json.loads(config.get_json("scouting/multicast"))["enabled"] is False
    assert json.loads(config.get_json("scouting/gossip"))["enabled"] is True


def test_router_env_switches_to_client(monkeypatch):
    monkeypatch.setenv(ROUTER_ENV, "tcp/router:7447")
    config = make_config(listen=["tcp/127.0.0.1:9"])
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect"))["endpoints"] == ["tcp/router:7447"]
    assert json.loads(config.get_json("listen"))["endpoints"] == []
    assert json.loads(make_config("peer").get_json("mode")) == "peer"


def test_user_password_lands_in_usrpwd(monkeypatch):
    monkeypatch.delenv(ROUTER_ENV, raising=False)
    config = make_config(user="agent", password="s3cret")
    usrpwd = json.loads(config.get_json("transport/auth/usrpwd"))
    assert usrpwd["user"] == "agent" and usrpwd["password"] == "s3cret"


@pytest.mark.parametrize(
    ("fields", "pattern"),
    [
        ({"mode": "router"}, r"mode: expected one of \('peer', 'client'\), got 'router'"),
        ({"mode": "client"}, r"connect: a client needs a router or peer to connect to; set connect or \$SKYTOW_ZENOH_ROUTER"),
        ({"mode": "client", "connect": ("tcp/a:1",), "listen": ("tcp/b:2",)}, r"listen: a client does not listen"),
        ({"connect": "tcp/127.0.0.1:7447"}, r"connect: expected a list of endpoints, got the single string"),
        ({"listen": ("127.0.0.1:7447",)}, r"listen: expected endpoints like 'tcp/127\.0\.0\.1:7447', got '127\.0\.0\.1:7447'"),
        ({"user": "u"}, r"user/password: give both"),
    ],
)
def test_bad_endpoints_raise_clear_errors(fields, pattern):
    with pytest.raises(SessionConfigError, match=pattern):
        ZenohEndpoints(**fields)


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "udp/[::1]:7447", "unixsock-stream//tmp/skytow.sock",
                                      "tls/router.local:7447", "quic/10.0.0.2:7447"])
def test_every_zenoh_link_protocol_is_an_endpoint(endpoint):
    # Zenoh's protocol names include hyphens (unixsock-stream): all of them pass the check.
    assert ZenohEndpoints(mode="client", connect=(endpoint,)).connect == (endpoint,)


def test_node_key_and_its_errors():
    assert node_key("run1", "alive", "agent-1") == "skytow/run1/alive/agent-1"
    with pytest.raises(SessionConfigError, match=r"key chunk: expected a non-empty word .*got 'a/b'"):
        node_key("run1", "a/b")
    assert node_key("run1", "alive", "*") == "skytow/run1/alive/*"
    with pytest.raises(SessionConfigError, match=r"got '\*'"):
        node_key("*")
    with pytest.raises(SessionConfigError, match=r"got 'a\*'"):
        node_key("run1", "a*")


def test_free_tcp_port_is_bindable():
    import socket

    port = free_tcp_port()
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", port))
    assert loopback_endpoint(port) == f"tcp/127.0.0.1:{port}"


def _thread_that_heard(callback_of) -> threading.Thread | None:
    """The thread a subscriber's callback ran on for a sample from another session."""
    threads: queue.SimpleQueue[threading.Thread] = queue.SimpleQueue()
    endpoint = loopback_endpoint(free_tcp_port())
    with zenoh.open(make_config("peer", listen=[endpoint])) as listener, \
            zenoh.open(make_config("client", connect=[endpoint])) as sender:
        subscriber = listener.declare_subscriber("probe/thread", callback_of(
            lambda _sample: threads.put(threading.current_thread())))
        publisher = sender.declare_publisher("probe/thread")
        deadline = time.monotonic() + MESSAGE_TIMEOUT_S
        while threads.empty() and time.monotonic() < deadline:
            publisher.put(b"x")  # again until the subscription has reached the sender
            time.sleep(0.05)
        subscriber.undeclare()
    return None if threads.empty() else threads.get()


def test_a_node_callback_runs_on_zenohs_receiving_thread_not_a_python_thread_of_its_own():
    # A plain callable runs on a thread zenoh-python starts for it (one more wake-up a sample,
    # docs/delay.md); the node's runs on Zenoh's own thread, which Python sees as a dummy.
    init_quiet_logging()
    plain = _thread_that_heard(lambda on_sample: on_sample)
    assert type(plain) is threading.Thread and plain is not threading.main_thread()
    assert isinstance(_thread_that_heard(direct_callback), threading._DummyThread)


# --------------------------------------------------------------------------- real processes


def test_two_process_round_trip(children, run_id):
    init_quiet_logging()
    port = free_tcp_port()
    with zenoh.open(make_config("peer", listen=[loopback_endpoint(port)])) as session:
        children.append(spawn(ECHO_NODE, run_id, endpoints_json(connect=[loopback_endpoint(port)])))
        wait_ready(children[0])
        pong = ping_until_pong(session, run_id)
    assert pong is not None, f"no pong within {MESSAGE_TIMEOUT_S} s"
    message = decode(pong)
    assert message.kind == "event" and message.body["text"].startswith("ping")


def test_two_leaves_reach_each_other_through_one_listener(children, run_id):
    # Hub listens; the echo node and this process only connect to it (each listens on an
    # OS-chosen loopback port, which gossip passes on so the leaves mesh directly).
    init_quiet_logging()
    hub = loopback_endpoint(free_tcp_port())
    children.append(spawn(HUB_NODE, run_id, endpoints_json(listen=[hub])))
    wait_ready(children[0])
    children.append(spawn(ECHO_NODE, run_id, endpoints_json(connect=[hub])))
    wait_ready(children[1])
    with zenoh.open(make_config("peer", connect=[hub])) as session:
        pong = ping_until_pong(session, run_id)
    assert pong is not None and decode(pong).sender == "test"


def test_without_gossip_leaves_of_one_listener_do_not_meet(children, run_id):
    # Documents zenoh 1.10's peer_to_peer routing: the hub peer does not forward between
    # its peers, so the gossip default in make_config is load-bearing.
    init_quiet_logging()
    hub = loopback_endpoint(free_tcp_port())
    children.append(spawn(HUB_NODE, run_id, endpoints_json(listen=[hub], gossip_scouting=False)))
    wait_ready(children[0])
    children.append(spawn(ECHO_NODE, run_id, endpoints_json(connect=[hub], gossip_scouting=False)))
    wait_ready(children[1])
    with zenoh.open(make_config("peer", connect=[hub], gossip_scouting=False)) as session:
        assert ping_until_pong(session, run_id, timeout_s=NEGATIVE_TIMEOUT_S) is None


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_liveliness_token_appears_and_disappears(children, run_id, stop):
    init_quiet_logging()
    port = free_tcp_port()
    key = node_key(run_id, "alive", "echo")
    with zenoh.open(make_config("peer", listen=[loopback_endpoint(port)])) as session:
        watcher = LivelinessWatcher(session, node_key(run_id, "alive", "*"))
        children.append(spawn(ECHO_NODE, run_id, endpoints_json(connect=[loopback_endpoint(port)])))
        wait_ready(children[0])
        assert watcher.wait_for(key, alive=True, timeout_s=MESSAGE_TIMEOUT_S)
        children[0].send_signal(stop)
        assert watcher.wait_for(key, alive=False, timeout_s=MESSAGE_TIMEOUT_S)
        status = children[0].wait(timeout=EXIT_TIMEOUT_S)
        watcher.close()
    # SIGTERM unwinds the child's `with zenoh.open(...)` and it exits 0.
    assert status == (0 if stop == signal.SIGTERM else -signal.SIGKILL)


@pytest.mark.parametrize(("password", "delivered"), [("s3cret", True), ("wrong", False)])
def test_usrpwd_auth_admits_only_the_right_password(tmp_path, password, delivered):
    init_quiet_logging()
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("agent:s3cret\n")
    endpoint = loopback_endpoint(free_tcp_port())
    listener_config = make_config("peer", listen=[endpoint], auth_dictionary_file=str(dictionary))
    with zenoh.open(listener_config) as listener:
        inbox: queue.Queue = queue.Queue()
        subscribe_to_queue(listener, "skytow/auth/probe", inbox)
        # A refused peer does not fail zenoh.open: the link is refused and retried.
        with zenoh.open(make_config("peer", connect=[endpoint], user="agent", password=password)) as node:
            deadline = time.monotonic() + NEGATIVE_TIMEOUT_S
            got = None
            while got is None and time.monotonic() < deadline:
                node.put("skytow/auth/probe", b"x")
                try:
                    got = inbox.get(timeout=0.2)
                except queue.Empty:
                    pass
    assert (got is not None) == delivered
