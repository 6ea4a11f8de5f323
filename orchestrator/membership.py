"""Who of a bus run's nodes is in: readiness (every node's liveliness token), deaths (its
token goes, or its process exits) and rejoins (its token comes back).

A death is reported at once, as an error event naming the node and the time (sim time of
the current grant, or wall time since t = 0), and in :attr:`Membership.deaths`; the run goes
on so the survivors can be watched, and ends failed. A node whose token comes back (restarted
by hand, or by a ``restart`` fault) rejoins, with the incarnation it was started as."""

from __future__ import annotations

import time
from typing import Callable, Sequence

READY_TIMEOUT_S = 60.0
# Sim clock: between grants, who is alive is looked at on every liveliness event and at
# least this often (a process's exit is polled, and polling six of them each grant costs).
MEMBERSHIP_POLL_S = 0.05
# How long a death seen by its token waits for its process to be reaped, for its exit status.
UNREAPED_WAIT_S = 1.0


class RunFailure(RuntimeError):
    """A run that could not complete: a node did not come up, or stopped answering."""


class Membership:
    """The run's nodes as the liveliness tokens and the processes say they are.

    ``event(node, level, text, t_s=...)`` logs an event and returns it (a death's text is
    completed with its exit status once its process is reaped); ``status`` shows a line."""

    def __init__(self, nodes: Sequence[str], *, prefix: str, clock: str, strategy: str,
                 event: Callable[..., dict], status: Callable[[str], None]):
        self.nodes, self.prefix, self.clock, self.strategy = tuple(nodes), prefix, clock, strategy
        self.event, self.status = event, status
        self.dead: dict[str, bool] = {}  # dead node -> its token has been seen gone since
        self.buried: set[int] = set()  # pids whose death was recorded
        # Deaths seen by their liveliness token before their process was reaped (a killed
        # process's sockets close before it becomes a zombie): (death, pid, until, its event),
        # the exit status filled in if the process exits by ``until`` (monotonic; later, it was alive).
        self._unreaped: list[tuple[dict, int, float, dict]] = []
        # One entry per death: node, t_s (the run's clock), clock, exit_status (None if unknown).
        self.deaths: list[dict] = []
        # One entry per rejoin: node, t_s, incarnation.
        self.rejoins: list[dict] = []
        self.incarnations = {name: 0 for name in self.nodes}
        self._seen: tuple[int, float] = (-1, 0.0)

    def alive_key(self, name: str) -> str:
        return self.prefix + f"alive/{name}"

    def wait_ready(self, watcher, group, nodes, *, log_dir, cancel=None) -> None:
        """Until every node holds its token; a node (service) that exits or has gone fails the
        run at once, naming it; ``nodes`` is the run's :class:`orchestrator.nodeset.NodeSet`."""
        deadline = time.monotonic() + READY_TIMEOUT_S
        self.status(nodes.waiting_text(self.strategy, self.nodes))
        while True:
            missing = [name for name in self.nodes if self.alive_key(name) not in watcher.alive()]
            if not missing:
                return
            gone = sorted(set(missing) & nodes.gone())
            if gone:
                raise RunFailure(f"the service of node(s) {', '.join(gone)} has gone (its container stopped), "
                                 f"so the {self.strategy} part cannot run; see its output "
                                 f"(docker compose logs {' '.join(gone)})")
            exited = group.exited()
            for name in missing:
                if name in exited:
                    raise RunFailure(f"node {name} exited with status {exited[name]} before it came up; "
                                     f"its log ({log_dir / (name + '.log')}) ends with:\n{group.log_tail(name)}")
            if time.monotonic() > deadline:
                raise RunFailure(f"nodes {', '.join(missing)} did not come up within {READY_TIMEOUT_S:.0f} s; "
                                 f"{nodes.logs_text(log_dir, missing)}")
            if cancel is not None and cancel.is_set():
                raise RunFailure(f"{self.strategy}: stopped while the nodes came up")
            watcher.next_event(0.1)

    def due(self, watcher) -> bool:
        """A liveliness event came, or :data:`MEMBERSHIP_POLL_S` passed, since the last look."""
        events, last = self._seen
        now = time.monotonic()
        if watcher.events_seen != events or now - last >= MEMBERSHIP_POLL_S:
            self._seen = (watcher.events_seen, now)
            return True
        return False

    def watch(self, watcher, group, now_s: float) -> tuple[list[str], list[str]]:
        """Deaths and rejoins since the last look, recorded and reported: (died, rejoined).

        :attr:`dead` holds the outcome: a node is in it from its death to its rejoin."""
        alive, exited = watcher.alive(), group.exited()
        died, rejoined = [], []
        for name in self.nodes:
            token = self.alive_key(name) in alive
            process_died = name in exited and group.processes[name].pid not in self.buried
            if name not in self.dead:
                if not token or process_died:
                    died.append(name)
                    said = self._record_death(name, now_s, exited.get(name))
                    if name not in exited and name in group.processes:
                        self._unreaped.append((self.deaths[-1], group.processes[name].pid,
                                               time.monotonic() + UNREAPED_WAIT_S, said))
                    self.dead[name] = not token
                    if name in group.processes:
                        self.buried.add(group.processes[name].pid)
            elif not token:
                self.dead[name] = True
            elif self.dead[name] and not process_died:
                rejoined.append(name)
                del self.dead[name]
                self.rejoins.append({"node": name, "t_s": now_s, "incarnation": self.incarnations[name]})
                self.event("orchestrator", "info", f"node {name} rejoined at t = {now_s:.4f} s ({self.clock} time), "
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

    def _record_death(self, name: str, now_s: float, exit_status: int | None) -> dict:
        self.deaths.append({"node": name, "t_s": now_s, "clock": self.clock, "exit_status": exit_status})
        said = self.event("orchestrator", "error", self._death_text(name, now_s, exit_status), t_s=now_s)
        self.status(f"{self.strategy}: node {name} died at t = {now_s:.4f} s")
        return said

    def plant_died(self) -> bool:
        return any(death["node"] == "plant" for death in self.deaths)
