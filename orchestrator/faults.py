"""The fault plan of a bus run: ``kill`` (``kill -9`` by pid) or ``restart`` of a node at a
given time of the run's clock. In sim time a fault takes effect between two grants (the clock
stands still meanwhile), so a faulty run is as reproducible as a clean one; in wall time it is
carried out at the first look past its time."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Sequence

from skytow.orchestrator.membership import READY_TIMEOUT_S, RunFailure

FAULT_ACTIONS = ("kill", "restart")
# A killed node's token is gone within milliseconds on a live link; bound the wait anyway.
DEATH_NOTICE_TIMEOUT_S = 10.0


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


class FaultPlan:
    """The faults still to come, in time order; each refused at once if its node is not in the run."""

    def __init__(self, faults: Sequence[Fault], nodes: Sequence[str], strategy: str):
        unknown = sorted({fault.node for fault in faults} - set(nodes))
        if unknown:
            raise ValueError(f"fault: no node {unknown[0]!r} in a {strategy} run; nodes: {', '.join(nodes)}")
        self.pending = sorted(faults, key=lambda fault: fault.at_s)

    def __bool__(self) -> bool:
        return bool(self.pending)

    @property
    def next_at_s(self) -> float:
        """When the next fault is due (inf with none left): the sim clock grants no further."""
        return self.pending[0].at_s if self.pending else math.inf

    def due(self, now_s: float) -> list[Fault]:
        """The faults due by ``now_s``, taken off the plan."""
        due = [fault for fault in self.pending if fault.at_s <= now_s]
        self.pending = [fault for fault in self.pending if fault.at_s > now_s]
        return due

    @staticmethod
    def inject(fault: Fault, run, watcher, group, now_s: float) -> None:
        """Carry out one fault on ``run`` (:class:`orchestrator.run.BusRun`) and wait until its
        membership has seen the effect (the node dead, or back with a new incarnation)."""
        membership = run.membership
        if fault.action == "kill":
            pid = group.kill(fault.node)
            run.event("orchestrator", "warning", f"fault: kill -9 of {fault.node} (pid {pid}) at t = {now_s:.4f} s",
                      t_s=now_s)
        else:
            if group.processes[fault.node].poll() is None:
                raise RunFailure(f"fault restart:{fault.node}: the node is still running; kill it first")
            membership.incarnations[fault.node] += 1
            run.start_node(group, fault.node)
        deadline = time.monotonic() + (DEATH_NOTICE_TIMEOUT_S if fault.action == "kill" else READY_TIMEOUT_S)
        while time.monotonic() < deadline:
            membership.watch(watcher, group, now_s)
            settled = membership.dead.get(fault.node) is True if fault.action == "kill" else fault.node not in membership.dead
            if settled:
                return
            run.drain(0.05)
        raise RunFailure(f"fault {fault.action}:{fault.node}: no effect seen within the bound; see {run.log_dir}")
