"""Starting and stopping node processes: no orphans, whatever happens.

Each node is ``python -m nodes.main KIND ...`` (:func:`nodes.commands.node_command`), started with :class:`subprocess.Popen`
(fork-and-exec before anything else runs in the child: never a Python-level fork after a
Zenoh session is open). Its stdout and stderr go to ``<run>/logs/<node>.log``. Stopping is
SIGTERM, a grace period, then SIGKILL, always by the pid we started. The nodes also exit on
their own when their parent goes away (:mod:`transport.process`).

A node can be started again under the same name (a restart after a fault): its log is
appended to, and every pid the group ever started stays listed in :attr:`ProcessGroup.started`
so a caller can check that none is left behind.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from nodes.commands import STOP_GRACE_S


@dataclass
class NodeSpec:
    """One node to start: its name (``agent-2``), the ``skytow node`` arguments, environment.

    ``wrapper`` is put before the arguments, e.g. ``["ip", "netns", "exec", "ns-sensor"]``
    to start the node in a network namespace of its own (the wrapper must exec the node, so
    the pid we hold is the node's).
    """

    name: str
    args: list[str]
    env: dict[str, str] = field(default_factory=dict)
    wrapper: tuple[str, ...] = ()


class ProcessGroup:
    """The node processes of one run; a context manager that always stops them all."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.processes: dict[str, subprocess.Popen] = {}
        self.logs = {}
        self.started: list[tuple[str, int]] = []  # (name, pid) of every process ever started

    def start(self, spec: NodeSpec) -> subprocess.Popen:
        """Start ``spec`` (again, if a process of that name ran before and has exited)."""
        previous = self.processes.get(spec.name)
        if previous is not None and previous.poll() is None:
            raise RuntimeError(f"node {spec.name} is still running (pid {previous.pid}); kill it before a restart")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        if spec.name in self.logs:
            self.logs[spec.name].close()
        log = open(self.log_dir / f"{spec.name}.log", "ab")
        self.logs[spec.name] = log
        env = os.environ | {"PYTHONUNBUFFERED": "1"} | spec.env
        process = subprocess.Popen([*spec.wrapper, *spec.args], stdout=log, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL, env=env)
        self.processes[spec.name] = process
        self.started.append((spec.name, process.pid))
        return process

    def kill(self, name: str) -> int:
        """``kill -9`` node ``name`` by the pid we started, reap it; its pid."""
        process = self.processes[name]
        if process.poll() is None:
            process.send_signal(signal.SIGKILL)
        process.wait()
        return process.pid

    def exited(self) -> dict[str, int]:
        """Nodes that have exited, with their exit status."""
        return {name: p.returncode for name, p in self.processes.items() if p.poll() is not None}

    def log_tail(self, name: str, lines: int = 8) -> str:
        path = self.log_dir / f"{name}.log"
        if not path.exists():
            return ""
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])

    def stop(self, grace_s: float = STOP_GRACE_S) -> dict[str, int]:
        """SIGTERM every live node, wait up to ``grace_s``, SIGKILL the rest; exit statuses."""
        for process in self.processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for process in self.processes.values():
            try:
                process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        for log in self.logs.values():
            log.close()
        return {name: p.returncode for name, p in self.processes.items()}

    def wait(self, timeout_s: float) -> bool:
        """Wait for every node to exit by itself; True if they all did in time."""
        deadline = time.monotonic() + timeout_s
        for process in self.processes.values():
            try:
                process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                return False
        return True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
        return False
