"""The command that starts one node process, and stopping a process we started.

A node is ``python -m skytow.nodes.main KIND ...`` (what ``skytow node KIND ...`` runs): it imports
no orchestrator code.
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

STOP_GRACE_S = 5.0


def _node_argv(name: str) -> list[str]:
    kind, _, index = name.partition("-")
    return [sys.executable, "-m", "skytow.nodes.main", kind, *(["--index", index] if index else [])]


def pool_command(name: str) -> list[str]:
    """``python -m skytow.nodes.main KIND [--index i] --pool``: a node that serves part after part
    given on its stdin (:mod:`transport.pool`, :class:`orchestrator.launch.NodePool`)."""
    return [*_node_argv(name), "--pool"]


def node_command(name: str, *, scenario_path: Path, strategy: str, run_id: str, clock: str,
                 connect: str, gain_per_s: float, incarnation: int = 0) -> list[str]:
    command = _node_argv(name)
    if incarnation:
        command += ["--incarnation", str(incarnation)]
    return command + [
        "--scenario", str(scenario_path), "--strategy", strategy, "--run-id", run_id,
        "--clock", clock, "--mode", "client", "--connect", connect, "--gain-per-s", repr(gain_per_s),
    ]


def terminate(process: subprocess.Popen, grace_s: float = STOP_GRACE_S) -> None:
    """Stop one process we started: SIGTERM, up to ``grace_s`` to exit, then SIGKILL.

    ``communicate`` rather than ``wait``, so a child writing into our pipes cannot block
    its own exit."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
    try:
        process.communicate(timeout=grace_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.communicate()
