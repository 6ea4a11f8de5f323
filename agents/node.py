"""The agent node: robot i's onboard computer (three processes, i = 1, 2, 3).

Subscribes:
    ``measurement`` (wireless), kind ``measurement``: ``h``, ``t_sample_s`` (s), ``q`` (9,).
    ``command/planner`` (wireless), kind ``plan``: the online planner's one broadcast per
    sample: ``h``, ``t_sample_s``, ``apply_at_s`` (s), ``u`` (9,) every robot's velocity (m/s),
    ``gain_per_s`` 1/s, ``hold_s`` s. The agent takes its own three rows.
Publishes (onboard, clean):
    ``command/robot/<i>``, kind ``command``: the velocity robot i's inner loop tracks, and
    ``apply_at_s`` the instant it applies at (with ``predict``; else the instant it is sent).
    ``event``: watchdog stops, fallback to the offline gain and back, late commands.
Publishes (wireless):
    ``fallback/<i>``, kind ``plan``: with prediction, each command this agent computes while it
    falls back, for all three robots (``u`` (9,)), with its ``apply_at_s`` and ``hold_s``: the
    planner records it, so that its predictions after a silence start from what was applied.

Modes:
- ``offline``: ``u_i = -k* A^(i)_(q_h) e_h`` from the measurement, with the static gain and
  this robot's own rows only: no planner, no other agent.
- ``online``: forward the planner's command. If the planner stays silent for
  ``fallback_after_s`` while measurements keep coming, and fallback is on, compute the offline
  command instead until the planner is heard again.

Compensation (``[control] compensation``, docs/delay.md):
- ``none`` (the paper's): a command applies on arrival.
- ``predict``: every command applies at its instant ``apply_at = t_h + d`` (``d`` the loop's
  delay budget), for one hold: it goes to the robot as soon as it is computed, with its
  ``apply_at_s``, and the plant applies it at that instant whatever its own wake-up (an agent
  that holds it until then releases it late on a busy host). One that arrives after its
  instant is late: dropped and counted (jitter becomes loss, never a shifted step). The offline law (and the fallback) acts on the configuration
  predicted at ``apply_at`` (:class:`agents.predict.CommandPredictor`): the agent computes the
  common law for all three robots, remembers it for its prediction, and applies its own rows,
  so the agents agree with no communication among them. In ``online`` mode the planner's
  broadcasts feed the same predictor, so a fallback predicts too. A sample whose measurement
  has not come by its instant (lost, or late) is filled in: predicted from the last
  measurement over the longer horizon (exact for the kinematic plant), at most
  :data:`agents.predict.FILL_IN_LIMIT` in a row (:class:`agents.predict.FillIns`, shared with the planner).
  A fill-in is decided ``fill_in_allowance_s`` before its instant (in wall time half a period:
  decided at the instant, its command reached the plant after it and was dropped as late).

Either way the agent owns safety. A measurement older than ``max_age_s`` when it arrives
(a backlog after a partition) is dropped, not acted on. A command lives for ``hold_s`` (one period by default: a
lost sample stops the robot rather than doubling a step). The watchdog sends an explicit stop
when no command has gone to the robot for ``watchdog_s``.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from skytow.agents.goal import apply_references
from skytow.agents.laws import OfflineAgentLaw
from skytow.agents.predict import COMPENSATIONS, FILL_IN_LIMIT, CommandPredictor, FillIns, is_late
from skytow.plant.model import KinematicsError
from skytow.transport import strategy as strategies
from skytow.transport.behaviour import Behaviour, Outgoing, Received, event
from skytow.transport.graph import GRAPH, agent_name, graph_for


class AgentBehaviour(Behaviour):
    def __init__(
        self,
        law: OfflineAgentLaw,
        *,
        mode: str,
        hold_s: float,
        watchdog_s: float,
        fallback_after_s: float | None,
        max_age_s: float = float("inf"),
        compensation: str = "none",
        delay_budget_s: float = 0.0,
        sample_time_s: Callable[[int], float] | None = None,
        system=None,
        fill_in_allowance_s: float = 0.0,
    ):
        if mode not in strategies.names():
            raise ValueError(f"mode: expected {strategies.choice_text()}, got {mode!r}")
        if compensation not in COMPENSATIONS:
            raise ValueError(f"compensation: expected one of {', '.join(COMPENSATIONS)}, got {compensation!r}")
        if not delay_budget_s >= 0.0:
            raise ValueError(f"delay_budget_s: expected a number >= 0, got {delay_budget_s!r}")
        self.law = law
        self.robot = law.robot
        self.name = agent_name(self.robot)
        # The entries of u (rows of A_q) this agent owns: the system's (plant.system); None is
        # the paper's, three per robot.
        self.rows = slice(3 * self.robot - 3, 3 * self.robot) if system is None else system.agent_rows(self.robot)
        graph = GRAPH if system is None else graph_for(system.agents)
        spec = graph.node(agent_name(self.robot))
        self.subscriptions, self.publications = spec.subscribes, spec.publishes
        self.mode = mode
        # The agents of a relaying strategy (online) apply the planner's command for their robot.
        self.relay = strategies.get(mode).relay
        self.hold_s = hold_s
        self.watchdog_s = watchdog_s
        self.fallback_after_s = fallback_after_s
        self.max_age_s = max_age_s
        self.compensation = compensation
        self.delay_budget_s = float(delay_budget_s)
        self.predictor = CommandPredictor(law.model) if compensation == "predict" else None
        # The sampling instants t_h (the sensor's schedule, known to all): with prediction, a
        # sample whose measurement has not come by its instant t_h + d is filled in, open loop
        # from a measurement no older than the budget and the fill-ins allow.
        self.sample_time_s = sample_time_s
        # A fill-in applies at t_h + d, and is decided fill_in_allowance_s before (wall time:
        # its command must still reach the plant before the plant moves past that instant).
        self.fill_ins = FillIns(sample_time_s if self.predictor is not None else None, self.delay_budget_s,
                                horizon_s=self.delay_budget_s + (FILL_IN_LIMIT + 1) * hold_s,
                                allowance_s=fill_in_allowance_s if self.predictor is not None else 0.0)
        # When the last command sent to the robot applies (with prediction, its apply_at_s):
        # the watchdog counts from there.
        self.last_input_s: float | None = None
        self.last_planner_s: float | None = None
        self.last_h = -1
        self.moving = False
        self.falling_back = False
        self.counts = {"commands": 0, "watchdog_stops": 0, "fallback_commands": 0, "stale": 0, "too_old": 0,
                       "late": 0, "fallback_reports": 0}

    def warm_up(self) -> None:
        """One command computed before the run, so the first sample pays no first-call costs."""
        self.law.command(self.law.q_ref + 0.01)
        if self.predictor is not None:
            self.law.command_all(self.law.q_ref + 0.01)
            CommandPredictor(self.law.model).predict(self.law.q_ref + 0.01, 0.0, 0.0)

    def next_wakeup_s(self) -> float | None:
        times = []
        fill_in = self._fill_in_due_s()
        if fill_in is not None:
            times.append(fill_in)
        if self.moving and self.last_input_s is not None:
            times.append(self.last_input_s + self.watchdog_s)
        return min(times) if times else None

    def step(self, now_s: float, inbox: Sequence[Received]) -> list[Outgoing]:
        inbox, out = apply_references(self, inbox)  # a new q^r first (agents.goal)
        # At one delivery instant the measurement comes before the planner's command, which
        # answers it: a step that has both sees them in the order they were caused.
        for message in sorted(inbox, key=lambda message: (message.deliver_s, message.kind != "measurement")):
            if message.kind == "plan":
                self.last_planner_s = now_s
                out.extend(self._from_planner(now_s, message))
            elif message.kind == "measurement":
                if now_s - float(message.body["t_sample_s"]) > self.max_age_s and not self._in_budget(now_s, message):
                    # A sample that waited out a partition describes where the load was,
                    # not where it is: acting on it would undo the motion since.
                    self.counts["too_old"] += 1
                    continue
                out.extend(self._from_measurement(now_s, message))
        while (due := self._fill_in_due_s()) is not None and not is_late(due, now_s):
            out.extend(self._fill_in(now_s))
        if self.moving and self.last_input_s is not None and now_s >= self.last_input_s + self.watchdog_s:
            self.moving = False
            self.counts["watchdog_stops"] += 1
            out.append(self._command(self.last_h, np.zeros(self.rows.stop - self.rows.start), 0.0, now_s))
            out.append(event(self.name, "warning",
                             f"watchdog: no input for {now_s - self.last_input_s:.3g} s, robot stopped"))
        return out

    def _from_planner(self, now_s: float, message: Received) -> list[Outgoing]:
        if not self.relay:
            return []
        out = []
        if self.falling_back:
            self.falling_back = False
            out.append(event(self.name, "info", "planner heard again: relaying its commands"))
        body = message.body
        h = int(body["h"])
        if self.predictor is None:
            if self._accept(h):
                out.append(self._release(now_s, h, np.asarray(body["u"][self.rows], dtype=float),
                                         float(body["gain_per_s"])))
            return out
        apply_at = float(body["apply_at_s"])
        if self._late(now_s, apply_at, h, "the planner's command", out) or not self._accept(h):
            return out
        self.predictor.record(apply_at, float(body["hold_s"]), body["u"])
        out.append(self._release(now_s, h, np.asarray(body["u"][self.rows], dtype=float), float(body["gain_per_s"]),
                                 apply_at))
        return out

    def _from_measurement(self, now_s: float, message: Received) -> list[Outgoing]:
        if self.relay:
            silent_since = self.last_planner_s if self.last_planner_s is not None else 0.0
            # With scheduled application the planner's answer is due only at its instant, a
            # delay budget after the sample: silence is counted from then.
            patience = None if self.fallback_after_s is None else self.fallback_after_s + (
                self.delay_budget_s if self.predictor is not None else 0.0)
            if patience is None or now_s - silent_since < patience:
                return []
        out = []
        if self.relay and not self.falling_back:
            self.falling_back = True
            out.append(event(self.name, "warning",
                             f"planner silent for {now_s - silent_since:.3g} s: falling back to the offline gain"))
        body = message.body
        h = int(body["h"])
        q = np.asarray(body["q"], dtype=float)
        if self.predictor is None:
            if not self._accept(h):
                return out
            if self.falling_back:
                self.counts["fallback_commands"] += 1
            out.append(self._release(now_s, h, self.law.command(q, float(body["t_sample_s"])), self.law.gain_per_s))
            return out
        t_sample = float(body["t_sample_s"])
        apply_at = t_sample + self.delay_budget_s
        # Even a late measurement is the newest knowledge of q: later fill-ins start from it.
        self.fill_ins.measured(t_sample, q)
        if self._late(now_s, apply_at, h, "a measurement", out):
            # Its sample's instant is past: no command for it, and no fill-in for it or any
            # sample before it either (each would be the shifted step dropping it avoids).
            self.last_h = max(self.last_h, h)
            return out
        if not self._accept(h):
            return out
        try:
            q_hat = self.predictor.predict(q, t_sample, apply_at)
        except KinematicsError as error:
            out.append(event(self.name, "error", f"sample {h}: no prediction ({error}); no command"))
            return out
        u = self.law.command_all(q_hat, apply_at)  # a tracking law: feedforward and q^d at the instant
        self.predictor.record(apply_at, self.hold_s, u)
        if self.falling_back:
            self.counts["fallback_commands"] += 1
            out.append(self._report(h, t_sample, apply_at, u))
        out.append(self._release(now_s, h, u[self.rows].copy(), self.law.gain_per_s, apply_at))
        return out

    def _fill_in_due_s(self) -> float | None:
        """The instant by which the next sample's command must exist, when this agent computes
        commands (offline, or falling back) and would fill a missing one in: None otherwise."""
        if self.relay and not self.falling_back:
            return None
        return self.fill_ins.due_s(self.last_h + 1)

    def _fill_in(self, now_s: float) -> list[Outgoing]:
        """The command of a sample whose measurement did not come in time (lost, or late):
        predicted from the last measurement over the longer horizon, exact for the kinematic
        plant, so the robots go on as if it had come and the agents stay in agreement. It
        applies at its sample's instant ``t_h + d``, which may still be ahead (the allowance)."""
        h = self.last_h + 1
        self.last_h = h
        apply_at_s = self.sample_time_s(h) + self.delay_budget_s
        t_sample, q = self.fill_ins.take()
        try:
            q_hat = self.predictor.predict(q, t_sample, apply_at_s)
        except KinematicsError as error:
            return [event(self.name, "error", f"sample {h}: no prediction ({error}); no command")]
        u = self.law.command_all(q_hat, apply_at_s)
        self.predictor.record(apply_at_s, self.hold_s, u)
        out = [self._release(now_s, h, u[self.rows].copy(), self.law.gain_per_s, apply_at_s)]
        if self.falling_back:
            self.counts["fallback_commands"] += 1
            out.append(self._report(h, self.sample_time_s(h), apply_at_s, u))
        return out

    def _report(self, h: int, t_sample_s: float, apply_at_s: float, u: np.ndarray) -> Outgoing:
        """A fallback command, all robots' (the agents agree on it), told to the planner: its
        predictor then knows what the robots did while it was silent."""
        self.counts["fallback_reports"] += 1
        return Outgoing(f"fallback/{self.robot}", "plan", {
            "h": h, "t_sample_s": t_sample_s, "apply_at_s": apply_at_s, "u": u.tolist(),
            "gain_per_s": self.law.gain_per_s, "hold_s": self.hold_s,
        })

    def _in_budget(self, now_s: float, message: Received) -> bool:
        """With scheduled application a measurement within the delay budget is never too old:
        the budget, not ``max_age_s``, says how old a sample may be (beyond it, it is late)."""
        return self.predictor is not None and not is_late(now_s, float(message.body["t_sample_s"]) + self.delay_budget_s)

    def _late(self, now_s: float, apply_at_s: float, h: int, what: str, out: list[Outgoing]) -> bool:
        """True (and counted) when ``what`` for sample ``h`` came after its instant."""
        if not is_late(now_s, apply_at_s):
            return False
        self.counts["late"] += 1
        if self.counts["late"] == 1:
            out.append(event(self.name, "warning",
                             f"sample {h}: {what} arrived {1e3 * (now_s - apply_at_s):.3g} ms after its instant "
                             f"(delay budget {1e3 * self.delay_budget_s:.3g} ms): dropped; later ones are counted"))
        return True

    def _accept(self, h: int) -> bool:
        """Inputs for a sample older than the last one acted on are stale: never applied."""
        if h <= self.last_h:
            self.counts["stale"] += 1
            return False
        self.last_h = h
        return True

    def _release(self, now_s: float, h: int, u: np.ndarray, gain_per_s: float,
                 apply_at_s: float | None = None) -> Outgoing:
        """The command to the robot, sent now; it applies at ``apply_at_s`` (None: on arrival)."""
        instant = now_s if apply_at_s is None else apply_at_s  # past: the plant drops it as late
        # The watchdog counts from the last instant a command applies at, whatever the order sent.
        self.last_input_s = instant if self.last_input_s is None else max(self.last_input_s, instant)
        return self._command(h, u, gain_per_s, instant)

    def _command(self, h: int, u: np.ndarray, gain_per_s: float, apply_at_s: float) -> Outgoing:
        self.moving = bool(np.any(u))
        self.counts["commands"] += 1
        return Outgoing(f"command/robot/{self.robot}", "command", {
            "robot": self.robot, "h": h, "u": u.tolist(), "gain_per_s": gain_per_s, "hold_s": self.hold_s,
            "apply_at_s": apply_at_s,
        })

    def stats(self) -> dict:
        stats = dict(self.counts, filled_in=self.fill_ins.count)
        if self.predictor is not None:
            stats["predictions"] = self.predictor.predictions
        return stats
