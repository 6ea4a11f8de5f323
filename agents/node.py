"""The agent node: robot i's onboard computer (three processes, i = 1, 2, 3).

Subscribes:
    ``measurement`` (wireless), kind ``measurement``: ``h``, ``t_sample_s`` (s), ``q`` (9,).
    ``command/planner/<i>`` (wireless), kind ``command``: the online planner's command for
    robot i: ``robot``, ``h``, ``u`` (3,) m/s, ``gain_per_s`` 1/s, ``hold_s`` s.
Publishes (onboard, clean):
    ``command/robot/<i>``, kind ``command``: the velocity robot i's inner loop tracks.
    ``event``: watchdog stops, fallback to the offline gain and back.

Modes:
- ``offline``: ``u_i = -k* A^(i)_(q_h) e_h`` from the measurement, with the static gain and
  this robot's own rows only: no planner, no other agent.
- ``online``: forward the planner's command. If the planner stays silent for
  ``fallback_after_s`` while measurements keep coming, and fallback is on, compute the offline
  command instead until the planner is heard again.

Either way the agent owns safety. A measurement older than ``max_age_s`` when it arrives
(a backlog after a partition) is dropped, not acted on. A command lives for ``hold_s`` (one period by default: a
lost sample stops the robot rather than doubling a step). The watchdog sends an explicit stop
when no input has arrived for ``watchdog_s``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from agents.laws import OfflineAgentLaw
from transport.behaviour import Outgoing, Received, event


class AgentBehaviour:
    def __init__(
        self,
        law: OfflineAgentLaw,
        *,
        mode: str,
        hold_s: float,
        watchdog_s: float,
        fallback_after_s: float | None,
        max_age_s: float = float("inf"),
    ):
        if mode not in ("offline", "online"):
            raise ValueError(f"mode: expected 'offline' or 'online', got {mode!r}")
        self.law = law
        self.robot = law.robot
        self.name = f"agent-{self.robot}"
        self.subscriptions = ("measurement", f"command/planner/{self.robot}")
        self.publications = (f"command/robot/{self.robot}", "event")
        self.mode = mode
        self.hold_s = hold_s
        self.watchdog_s = watchdog_s
        self.fallback_after_s = fallback_after_s
        self.max_age_s = max_age_s
        self.last_input_s: float | None = None
        self.last_planner_s: float | None = None
        self.last_h = -1
        self.moving = False
        self.falling_back = False
        self.counts = {"commands": 0, "watchdog_stops": 0, "fallback_commands": 0, "stale": 0, "too_old": 0}

    def warm_up(self) -> None:
        """One command computed before the run, so the first sample pays no first-call costs."""
        self.law.command(self.law.q_ref + 0.01)

    def next_wakeup_s(self) -> float | None:
        if self.moving and self.last_input_s is not None:
            return self.last_input_s + self.watchdog_s
        return None

    def step(self, now_s: float, inbox: Sequence[Received]) -> list[Outgoing]:
        out: list[Outgoing] = []
        # At one delivery instant the measurement comes before the planner's command, which
        # answers it: a step that has both sees them in the order they were caused.
        for message in sorted(inbox, key=lambda message: (message.deliver_s, message.kind != "measurement")):
            if message.kind == "command":
                self.last_planner_s = now_s
                out.extend(self._from_planner(now_s, message))
            elif message.kind == "measurement":
                if now_s - float(message.body["t_sample_s"]) > self.max_age_s:
                    # A sample that waited out a partition describes where the load was,
                    # not where it is: acting on it would undo the motion since.
                    self.counts["too_old"] += 1
                    continue
                out.extend(self._from_measurement(now_s, message))
        if self.moving and self.last_input_s is not None and now_s >= self.last_input_s + self.watchdog_s:
            self.moving = False
            self.counts["watchdog_stops"] += 1
            out.append(self._command(self.last_h, np.zeros(3), 0.0))
            out.append(event(self.name, "warning",
                             f"watchdog: no input for {now_s - self.last_input_s:.3g} s, robot stopped"))
        return out

    def _from_planner(self, now_s: float, message: Received) -> list[Outgoing]:
        if self.mode != "online":
            return []
        out = []
        if self.falling_back:
            self.falling_back = False
            out.append(event(self.name, "info", "planner heard again: relaying its commands"))
        body = message.body
        if not self._accept(now_s, int(body["h"])):
            return out
        out.append(self._command(int(body["h"]), np.asarray(body["u"], dtype=float), float(body["gain_per_s"])))
        return out

    def _from_measurement(self, now_s: float, message: Received) -> list[Outgoing]:
        if self.mode == "online":
            silent_since = self.last_planner_s if self.last_planner_s is not None else 0.0
            if self.fallback_after_s is None or now_s - silent_since < self.fallback_after_s:
                return []
        out = []
        if self.mode == "online" and not self.falling_back:
            self.falling_back = True
            out.append(event(self.name, "warning",
                             f"planner silent for {now_s - silent_since:.3g} s: falling back to the offline gain"))
        h = int(message.body["h"])
        if not self._accept(now_s, h):
            return out
        u = self.law.command(np.asarray(message.body["q"], dtype=float))
        if self.falling_back:
            self.counts["fallback_commands"] += 1
        out.append(self._command(h, u, self.law.gain_per_s))
        return out

    def _accept(self, now_s: float, h: int) -> bool:
        """Inputs for a sample older than the last one acted on are stale: never applied."""
        if h <= self.last_h:
            self.counts["stale"] += 1
            return False
        self.last_h = h
        self.last_input_s = now_s
        return True

    def _command(self, h: int, u: np.ndarray, gain_per_s: float) -> Outgoing:
        self.moving = bool(np.any(u))
        self.counts["commands"] += 1
        return Outgoing(f"command/robot/{self.robot}", "command", {
            "robot": self.robot, "h": h, "u": u.tolist(), "gain_per_s": gain_per_s, "hold_s": self.hold_s,
        })

    def stats(self) -> dict:
        return dict(self.counts)
