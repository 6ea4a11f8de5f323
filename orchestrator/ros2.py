"""``skytow run --ros2``: the ROS 2 bridge (:mod:`nodes.ros2_bridge`) beside a run (docs/ros2.md).

The bridge is its own process with two sessions: to the run's bus, a client of an extra
loopback endpoint every part of the run listens on (so one bridge follows the run part by
part; Zenoh reconnects it when the next part's listener opens), and to the ROS 2 router. In a
secure run it is the user :data:`BRIDGE_USER`, with a password drawn for the run and rules
that let it receive the streams it publishes to ROS and put one: ``reference``, a goal
from ``/skytow/goal``.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import subprocess
import sys
from pathlib import Path
from typing import Iterator

from skytow.transport.access import PASSWORD_ENV, USER_ENV
import skytow.plant  # noqa: F401  (its system registry installs the default wire layout: transport names no system)
from skytow.transport.graph import GRAPH, ROS2_BRIDGE
from skytow.transport.session import free_tcp_port, loopback_endpoint

BRIDGE_USER = ROS2_BRIDGE
# Below a part's prefix: the bridge subscribes here after its data subscriptions; the part's
# clock starts once it matches (no sample goes out before the bridge can see it).
READY_KEY = "ros2-bridge/ready"
BRIDGE_STREAMS = GRAPH.node(ROS2_BRIDGE).subscribes
BRIDGE_PUTS = GRAPH.node(ROS2_BRIDGE).publishes  # the reference alone
STOP_TIMEOUT_S = 10.0
LOG_NAME = "ros2-bridge.log"


@contextlib.contextmanager
def bridge(*, router: str | None, domain: int | None, secure: bool, log_dir: Path
           ) -> Iterator[tuple[str, dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]]]]:
    """Start the bridge; yield the endpoint the parts must also listen on and the access
    ``readers`` of a secure run (:func:`orchestrator.run.secure_access`); stop it at the end
    (SIGTERM, then SIGKILL past :data:`STOP_TIMEOUT_S`)."""
    endpoint = loopback_endpoint(free_tcp_port())
    env = dict(os.environ)
    readers: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]] = {}
    if secure:
        password = secrets.token_urlsafe(24)
        readers[BRIDGE_USER] = (password, BRIDGE_STREAMS, BRIDGE_PUTS)
        env.update({USER_ENV: BRIDGE_USER, PASSWORD_ENV: password})
    command = [sys.executable, "-m", "skytow.nodes.ros2_bridge", "--connect", endpoint]
    if router:
        command += ["--ros2-router", router]
    if domain is not None:
        command += ["--ros-domain-id", str(domain)]
    log_dir.mkdir(parents=True, exist_ok=True)
    with open(log_dir / LOG_NAME, "w") as log:
        process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT,
                                   cwd=Path(__file__).resolve().parents[1])
    try:
        yield endpoint, readers
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
