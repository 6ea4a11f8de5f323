"""The plant node: the physical world, and the truth about it.

Subscribes (onboard link, clean):
    ``command/robot/<i>`` (i = 1, 2, 3), kind ``command``: ``robot`` i, ``h`` sample index,
    ``u`` (3,) robot i's velocity in m/s, ``gain_per_s`` the gain that produced it,
    ``hold_s`` how long the command lives from its application, ``apply_at_s`` the instant it
    applies at (``scheduled``: with ``compensation = "predict"``; else it applies on arrival).
Publishes:
    ``truth``, kind ``truth``, at every sampling instant ``t_h``: ``h``, ``q`` (9,) the true
    configuration (rad, m), ``p`` (9,) the robots' positions (m), ``u`` (9,) the velocities
    in force right after the instant (m/s). The sensor turns it into a measurement.
    ``event``: tension or singularity warnings, on change.

The node keeps the commands (which ``u`` is in force and until when) and hands the motion
between two instants to a physics object (:mod:`plant.physics`). The default is the paper's:
the robots' inner loops are fast (4), ``p_dot = u``, with ``u`` piecewise constant between
events, so ``p`` moves on straight lines and ``q`` follows by inverse kinematics continued
from the previous ``q``: the motion is exact, there is no integration step. The dynamic plant
(:mod:`plant.dynamic_plant`) integrates masses, elastic cables and the inner loops instead,
and its events (slack cables, saturated thrust) go out as ``event`` messages.

Scheduled commands (``scheduled=True``, ``compensation = "predict"``): an agent sends each
command as soon as it is computed, and the plant applies it at its ``apply_at_s``, whatever
its own wake-up: a step integrates from where the plant last was through every instant due
by ``now_s`` in order (a command's application, a hold's end, a sample), so on a busy host
whose wake-ups come late the motion and the truth at ``t_h`` are those of the exact
instants. A command that comes after the plant has moved past its instant is late: dropped
and counted (``late_commands``), never applied as a shifted step; a late stop (``u = 0``,
the watchdog's) applies at once.
"""

from __future__ import annotations

from array import array
from typing import Callable, Sequence

import numpy as np

from skytow.plant.model import FlyCrane, KinematicsError
from skytow.plant.physics import KinematicPhysics
from skytow.transport.behaviour import Behaviour, Outgoing, Received, event
from skytow.transport.graph import GRAPH, graph_for

# Warn (once per crossing) when A_q gets this close to singular, or a cable goes slack.
SIGMA_MIN_WARNING = 0.05
TENSION_WARNING_N = 0.0
# A scheduled command for an instant the plant has moved past by no more than this is on time:
# the same 1 ns as the agents' and the planner's (agents.predict.ON_TIME_TOLERANCE_S).
ON_TIME_TOLERANCE_S = 1e-9


class PlantBehaviour(Behaviour):
    name = "plant"
    # A command is applied, never answered at the same instant: the truth goes out at the
    # sample instants, which are wake-ups (the graph's reactions).
    subscriptions, publications = GRAPH.node(name).subscribes, GRAPH.node(name).publishes

    def __init__(
        self,
        model: FlyCrane,
        q0: np.ndarray,
        *,
        periods: int,
        sample_time_s: Callable[[int], float],
        physics=None,
        scheduled: bool = False,
        system=None,
    ):
        self.model = model
        # The run's system (plant.system): its agents and the entries of u each commands;
        # None is the paper's (three robots of three entries each).
        self.system = system
        agents = (1, 2, 3) if system is None else system.agents
        self.rows = 3 if system is None else system.rows_per_agent
        n_robots = len(agents)
        if system is not None:
            spec = graph_for(agents).node(self.name)
            self.subscriptions, self.publications = spec.subscribes, spec.publishes
        self.physics = physics if physics is not None else KinematicPhysics(model, q0)
        self.u = np.zeros(self.rows * n_robots)
        self.expires_s = np.full(n_robots, np.inf)
        self.t_s = 0.0
        self.periods = periods
        self.sample_time_s = sample_time_s
        self.next_sample = 0
        self.applied = [0] * n_robots
        # Control-loop delay of each applied command, per robot: h and the time from t_h to
        # now (s), in flat arrays (12 bytes a command: a long run's memory stays small).
        self._delay_h = [array("i") for _ in range(n_robots)]
        self._delay_s = [array("d") for _ in range(n_robots)]
        self._lateness_s = array("d")
        self.kinematics_failures = 0
        # Scheduled commands not applied yet: (apply_at_s, arrival order, robot, message, on time).
        self.scheduled = scheduled
        self._waiting: list[tuple[float, int, int, Received]] = []
        self._arrivals = 0
        self.late_commands = 0
        self._wake_s = 0.0
        self._warned = {"singular": False, "slack": False}
        self._slack = np.zeros(self.rows * n_robots, dtype=bool)  # per cable, slack at the last sample
        # sigma_min(A_q) and the smallest tension, and the q (its bytes) they are of (_health).
        self._health_of, self._health_values = b"", (0.0, 0.0)

    @property
    def q(self) -> np.ndarray:
        return self.physics.q

    @q.setter
    def q(self, value: np.ndarray) -> None:
        self.physics.q = value  # the kinematic plant's state is q itself (the tests set it)

    @property
    def p(self) -> np.ndarray:
        return self.physics.p

    def warm_up(self) -> None:
        """Load what the physics needs before the run starts (the node process calls this
        before it says it is alive): the dynamic plant's compiled kernel takes about a second
        to load, which in wall time would cost the first samples."""
        self.physics.warm_up()

    def next_wakeup_s(self) -> float | None:
        candidates = [t for t in self.expires_s if np.isfinite(t) and t > self.t_s]
        if self.next_sample <= self.periods:
            candidates.append(self.sample_time_s(self.next_sample))
        return float(min(candidates)) if candidates else None

    def step(self, now_s: float, inbox: Sequence[Received]) -> list[Outgoing]:
        out: list[Outgoing] = []
        immediate = []
        for message in inbox:
            if self.scheduled:
                self._wait(message, out)
            else:
                immediate.append(message)
        self._wake_s = now_s
        # The instants due by now, each at its own time (a late wake-up changes nothing). A
        # scheduled plant stays at the last of them: a command may still come for any later
        # instant. Commands applied on arrival apply now, so the plant moves to now first.
        while (t := self._next_instant_s()) is not None and (t <= now_s if self.scheduled else t < now_s):
            self._at(t, out)
        if not self.scheduled:
            out += self._advance(now_s)
            for message in immediate:
                self._apply(message, message.deliver_s, now_s)
            self._at(now_s, out)
        return out

    def _wait(self, message: Received, out: list[Outgoing]) -> None:
        """Keep a scheduled command for its instant, or count it late (the plant is past it)."""
        robot = int(message.body["robot"]) - 1
        apply_at = float(message.body["apply_at_s"])
        if self.t_s > apply_at + ON_TIME_TOLERANCE_S:
            if np.any(message.body["u"]):
                self.late_commands += 1
                if self.late_commands == 1:
                    out.append(event(self.name, "warning",
                                     f"robot {robot + 1}, sample {int(message.body['h'])}: the command came "
                                     f"{1e3 * (self.t_s - apply_at):.3g} ms after its instant: dropped; "
                                     f"later ones are counted"))
                return
            # A stop (the watchdog's, or a law's u = 0 at q^r) applies at once: it is no step of
            # the loop, and its delay is not the loop's.
            apply_at, on_time = self.t_s, False
        else:
            on_time = True
        self._arrivals += 1
        self._waiting.append((max(apply_at, self.t_s), self._arrivals, robot, message, on_time))
        self._waiting.sort(key=lambda entry: entry[:2])

    def _next_instant_s(self) -> float | None:
        """The first instant the plant has to stop at: a waiting command's, a hold's end, a sample."""
        times = [t for t in self.expires_s if np.isfinite(t)]
        if self._waiting:
            times.append(self._waiting[0][0])
        if self.next_sample <= self.periods:
            times.append(self.sample_time_s(self.next_sample))
        return min(times) if times else None

    def _at(self, t_s: float, out: list[Outgoing]) -> None:
        """What happens at ``t_s``, the plant moved there: holds that end, waiting commands that
        apply, and the sample, in that order (a sample reports the velocities in force after)."""
        out += self._advance(t_s)
        # After the inbox: a command stepped after its hold ran out (wall time, a late step:
        # delivered at deliver_s, handed over later) moves nothing, like one that expired now.
        for robot in range(len(self.expires_s)):
            if self.expires_s[robot] <= t_s:
                self.u[self.rows * robot : self.rows * robot + self.rows] = 0.0
                self.expires_s[robot] = np.inf
        while self._waiting and self._waiting[0][0] <= t_s:
            apply_at, _, _, message, on_time = self._waiting.pop(0)
            self._apply(message, apply_at, apply_at, record=on_time)
        if self.next_sample <= self.periods and self.sample_time_s(self.next_sample) <= t_s:
            t_h = self.sample_time_s(self.next_sample)
            self._lateness_s.append(self._wake_s - t_h)
            self.physics.sample(self.next_sample, t_s)
            out.append(Outgoing("truth", "truth", {
                "h": self.next_sample, "q": self.q.tolist(), "p": self.p.tolist(),
                "u": self.physics.truth_velocities(self.u).tolist(),
            }))
            out.extend(self._warnings())
            self.next_sample += 1

    def _apply(self, message: Received, start_s: float, now_s: float, *, record: bool = True) -> None:
        """Put ``message``'s velocity in force from ``start_s`` (its hold counts from there);
        ``record``: its loop delay is one of the loop's (not a late stop's)."""
        robot = int(message.body["robot"]) - 1
        k = self.rows
        self.u[k * robot : k * robot + k] = np.asarray(message.body["u"], dtype=float)
        self.expires_s[robot] = start_s + float(message.body["hold_s"])
        self.applied[robot] += 1
        h = int(message.body["h"])
        if record and 0 <= h <= self.periods and message.body["gain_per_s"] > 0:
            self._delay_h[robot].append(h)
            self._delay_s[robot].append(now_s - self.sample_time_s(h))

    def _advance(self, now_s: float) -> list[Outgoing]:
        """Let the physics move the plant from ``t_s`` to ``now_s`` under the commands in force.

        Where the cables cannot follow (inverse kinematics fails: a singularity, or a
        configuration out of reach), the robots are stopped where the model last held and
        the failure becomes an error event; the plant itself carries on.
        """
        out = []
        if now_s > self.t_s:
            try:
                out += [event(self.name, level, text) for level, text in self.physics.advance(now_s, self.u)]
            except KinematicsError as error:
                self.u[:] = 0.0
                self.expires_s[:] = np.inf
                self.kinematics_failures += 1
                # The instant, and from the model which robot and what: a branch change names
                # the quantity whose sign it would flip (plant.model.BranchError).
                out.append(event(self.name, "error", f"robots stopped at t = {now_s:.6g} s: {error}"))
        self.t_s = max(self.t_s, now_s)
        return out

    def _health(self) -> tuple[float, float]:
        """``sigma_min(A_q)`` and the smallest cable tension at the current ``q``, computed
        once per ``q``: a run that has converged holds ``q`` still for many samples, and the
        two are most of a sample's work (an SVD and a 6x6 solve)."""
        key = self.q.tobytes()
        if key != self._health_of:
            self._health_of = key
            tensions = (self.model.cable_tensions(self.q) if self.system is None
                        else self.system.cable_tensions(self.q, self.p))
            self._health_values = self.model.sigma_min(self.q), float(np.min(tensions))
        return self._health_values

    def _warnings(self) -> list[Outgoing]:
        out = []
        sigma, tension = self._health()
        for flag, bad, text in (
            ("singular", sigma < SIGMA_MIN_WARNING, f"near a singularity: sigma_min(A_q) = {sigma:.3g}"),
            ("slack", tension < TENSION_WARNING_N, f"a cable would go slack: min tension {tension:.3g} N"),
        ):
            if bad != self._warned[flag]:
                self._warned[flag] = bad
                out.append(event(self.name, "warning" if bad else "info",
                                 text if bad else f"cleared: {text}"))
        if self.system is not None and not self.system.square:
            out.extend(self._slack_events())
        return out

    def _slack_events(self) -> list[Outgoing]:
        """A cable whose length exceeds the distance it spans (``system.slack_m``: the
        non-square camera's plant leaves one slack where the lengths are inconsistent), on change."""
        slack = self.system.slack_m(self.q, self.p)
        out = []
        for cable in np.flatnonzero((slack > 0) != self._slack):
            now = bool(slack[cable] > 0)
            self._slack[cable] = now
            out.append(event(self.name, "warning" if now else "info",
                             f"cable {cable + 1} slack by {slack[cable]:.3g} m" if now else f"cable {cable + 1} taut again"))
        return out

    @property
    def loop_delay_s(self) -> list[list[list[float]]]:
        """Per robot, ``[h, delay_s]`` of each command applied: from ``t_h`` to its application."""
        return [[[h, delay] for h, delay in zip(hs, delays)] for hs, delays in zip(self._delay_h, self._delay_s)]

    @property
    def sample_lateness_s(self) -> list[float]:
        """Per sample taken, how late after its instant (s)."""
        return self._lateness_s.tolist()

    def stats(self) -> dict:
        physics = self.physics.stats()
        return {
            "commands_applied": list(self.applied),
            "late_commands": self.late_commands,
            "kinematics_failures": self.kinematics_failures,
            "loop_delay_s": self.loop_delay_s,
            "sample_lateness_s": self.sample_lateness_s,
        } | ({"dynamic": physics} if physics else {})
