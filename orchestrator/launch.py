"""Starting and stopping node processes: no orphans, whatever happens.

Each node is ``python -m skytow.nodes.main KIND ...`` (:func:`nodes.commands.node_command`), started with :class:`subprocess.Popen`
(fork-and-exec before anything else runs in the child: never a Python-level fork after a
Zenoh session is open). Its stdout and stderr go to ``<run>/logs/<node>.log``. Stopping is
SIGTERM, a grace period, then SIGKILL, always by the pid we started. The nodes also exit on
their own when their parent goes away (:mod:`transport.process`).

A node can be started again under the same name (a restart after a fault): its log is
appended to, and every pid the group ever started stays listed in :attr:`ProcessGroup.started`
so a caller can check that none is left behind.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from skytow.nodes.commands import STOP_GRACE_S, pool_command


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


class _NodeProcesses:
    """What every group of node processes offers the run: the process of each node by name
    (:attr:`processes`), every (name, pid) it used (:attr:`started`), a kill, the exits, the logs."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.processes: dict[str, subprocess.Popen] = {}
        self.started: list[tuple[str, int]] = []  # (name, pid) of every process ever started

    def _may_start(self, name: str) -> None:
        """Refuse to start ``name`` while its last process runs; make the log folder."""
        previous = self.processes.get(name)
        if previous is not None and previous.poll() is None:
            raise RuntimeError(f"node {name} is still running (pid {previous.pid}); kill it before a restart")
        self.log_dir.mkdir(parents=True, exist_ok=True)

    def kill(self, name: str) -> int:
        """``kill -9`` node ``name`` by the pid we started, reap it; its pid."""
        process = self.processes[name]
        if process.poll() is None:
            process.send_signal(signal.SIGKILL)
        process.wait()
        return process.pid

    def exited(self) -> dict[str, int]:
        """Nodes whose process has exited, with their exit status."""
        return {name: p.returncode for name, p in self.processes.items() if p.poll() is not None}

    def log_tail(self, name: str, lines: int = 8) -> str:
        path = self.log_dir / f"{name}.log"
        if not path.exists():
            return ""
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])


class ProcessGroup(_NodeProcesses):
    """The node processes of one run; a context manager that always stops them all."""

    def __init__(self, log_dir: Path):
        super().__init__(log_dir)
        self.logs = {}

    def start(self, spec: NodeSpec) -> subprocess.Popen:
        """Start ``spec`` (again, if a process of that name ran before and has exited)."""
        self._may_start(spec.name)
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


# -- node processes that serve many parts ----------------------------------------------------
# How often a waiting orchestrator looks at its pooled nodes' answers.
POOL_POLL_S = 0.01


@dataclass
class PartSpec:
    """One node's share of one part (a strategy of a scenario, a sweep cell), for a pooled
    node: the command :mod:`transport.pool` reads, and the launch wrapper of its process."""

    name: str
    part: str
    scenario_path: Path
    strategy: str
    clock: str
    connect: str
    gain_per_s: float
    incarnation: int = 0
    env: dict[str, str] = field(default_factory=dict)
    wrapper: tuple[str, ...] = ()

    def command(self, log: Path) -> dict:
        return {"part": self.part, "scenario": str(self.scenario_path), "strategy": self.strategy,
                "clock": self.clock, "connect": self.connect, "gain_per_s": self.gain_per_s,
                "incarnation": self.incarnation, "env": dict(self.env), "log": str(log)}


class _Pooled:
    """One pooled node process and the parts it has said it finished."""

    def __init__(self, process: subprocess.Popen, wrapper: tuple[str, ...], log):
        self.process, self.wrapper, self.log = process, wrapper, log
        self.part: str | None = None  # the part it was last given
        self.finished: set[str] = set()
        self.buffer = b""
        os.set_blocking(process.stdout.fileno(), False)

    def read(self) -> None:
        """Take what the process said (a JSON line per finished part), without blocking."""
        while True:
            try:
                chunk = os.read(self.process.stdout.fileno(), 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            self.buffer += chunk
        *lines, self.buffer = self.buffer.split(b"\n")
        for line in lines:
            try:
                reply = json.loads(line)
            except ValueError:
                continue  # not ours: a line the node printed before its first part
            if isinstance(reply, dict) and isinstance(reply.get("part"), str):
                self.finished.add(reply["part"])

    def idle(self) -> bool:
        """Alive and done with every part it was given."""
        self.read()
        return self.process.poll() is None and (self.part is None or self.part in self.finished)

    def give(self, command: dict) -> None:
        self.process.stdin.write((json.dumps(command) + "\n").encode())
        self.process.stdin.flush()
        self.part = command["part"]


class NodePool:
    """Node processes that outlive a part: one per node name, started when a part first needs
    it, handed part after part (:mod:`transport.pool`), replaced when it died or did not
    finish its last part. A context manager that always stops them all; every pid it ever
    started is in :attr:`started`."""

    def __init__(self, grace_s: float = STOP_GRACE_S):
        self.grace_s = grace_s
        self.nodes: dict[str, _Pooled] = {}
        self.started: list[tuple[str, int]] = []

    def prestart(self, names, log_dir: Path) -> None:
        """Start a process for each of ``names`` now, ahead of the first part that needs it
        (its imports then overlap with the orchestrator's own work); what each says before
        its first part goes to ``log_dir/<name>.log``."""
        for name in names:
            if name not in self.nodes:
                self._start(name, (), log_dir / f"{name}.log")

    def part(self, log_dir: Path) -> "PartGroup":
        """The processes of one part, as the part sees them (a :class:`ProcessGroup` in kind)."""
        return PartGroup(self, log_dir)

    def acquire(self, spec: PartSpec, log: Path) -> subprocess.Popen:
        """A process of ``spec.name`` idle and given ``spec``'s part: the one that served the
        last part if it is, else a fresh one."""
        node = self.nodes.get(spec.name)
        if node is not None and not (node.idle() and node.wrapper == tuple(spec.wrapper)):
            self.retire(spec.name)
            node = None
        if node is not None:
            try:
                node.give(spec.command(log))
                return node.process
            except BrokenPipeError:  # it died since it was looked at
                self.retire(spec.name)
        node = self._start(spec.name, tuple(spec.wrapper), log)
        node.give(spec.command(log))
        return node.process

    def _start(self, name: str, wrapper: tuple[str, ...], log_path: Path) -> _Pooled:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(log_path, "ab")  # what it says before its first part, an import error say
        process = subprocess.Popen([*wrapper, *pool_command(name)], stdin=subprocess.PIPE,
                                   stdout=subprocess.PIPE, stderr=log, env=os.environ | {"PYTHONUNBUFFERED": "1"})
        node = self.nodes[name] = _Pooled(process, wrapper, log)
        self.started.append((name, process.pid))
        return node

    def finished(self, name: str, part: str) -> bool:
        node = self.nodes.get(name)
        if node is None:
            return False
        node.read()
        return part in node.finished

    def retire(self, name: str, grace_s: float | None = None) -> None:
        """Stop node ``name``'s process (end of stdin, SIGTERM, then SIGKILL), by its pid."""
        node = self.nodes.pop(name, None)
        if node is None:
            return
        self._close_stdin(node)
        if node.process.poll() is None:
            node.process.send_signal(signal.SIGTERM)
        try:
            node.process.wait(timeout=self.grace_s if grace_s is None else grace_s)
        except subprocess.TimeoutExpired:
            node.process.kill()
            node.process.wait()
        node.process.stdout.close()
        node.log.close()

    @staticmethod
    def _close_stdin(node: _Pooled) -> None:
        try:
            node.process.stdin.close()
        except BrokenPipeError:
            pass

    def close(self) -> None:
        """Every process stopped: told (end of stdin, SIGTERM) at once, SIGKILL after the grace."""
        nodes, self.nodes = list(self.nodes.values()), {}
        for node in nodes:
            self._close_stdin(node)
            if node.process.poll() is None:
                node.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        for node in nodes:
            try:
                node.process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                node.process.kill()
                node.process.wait()
            node.process.stdout.close()
            node.log.close()

    def __enter__(self) -> "NodePool":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False


class PartGroup(_NodeProcesses):
    """One part's view of a :class:`NodePool`, with :class:`ProcessGroup`'s interface: the
    process serving each node in this part (:attr:`processes`), the pids it used
    (:attr:`started`), the part's logs. Leaving it retires every node that has not finished
    the part, so nothing of an unfinished part reaches the next."""

    def __init__(self, pool: NodePool, log_dir: Path):
        super().__init__(log_dir)
        self.pool = pool
        self.parts: dict[str, str] = {}

    def start(self, spec: PartSpec) -> subprocess.Popen:
        """Give ``spec`` to a pooled process (again, after a fault, if the last one has exited)."""
        self._may_start(spec.name)
        process = self.pool.acquire(spec, self.log_dir / f"{spec.name}.log")
        self.processes[spec.name], self.parts[spec.name] = process, spec.part
        self.started.append((spec.name, process.pid))
        return process

    def _settled(self, name: str) -> bool:
        return self.processes[name].poll() is not None or self.pool.finished(name, self.parts[name])

    def wait(self, timeout_s: float) -> bool:
        """Wait for every node to finish the part (or exit); True if they all did in time."""
        deadline = time.monotonic() + timeout_s
        while not all(self._settled(name) for name in self.processes):
            if time.monotonic() > deadline:
                return False
            time.sleep(POOL_POLL_S)
        return True

    def stop(self, grace_s: float = STOP_GRACE_S) -> dict[str, int]:
        """Retire the nodes still in the part; the exit status of those that exited (None: serving on)."""
        for name, process in self.processes.items():
            if not self._settled(name) and self.pool.nodes.get(name) is not None \
                    and self.pool.nodes[name].process is process:
                self.pool.retire(name, grace_s)
        return {name: p.poll() for name, p in self.processes.items()}

    def __enter__(self) -> "PartGroup":
        return self

    def __exit__(self, *exc) -> bool:
        self.stop()
        return False
