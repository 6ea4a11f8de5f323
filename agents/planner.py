"""The planner node: the centralized online planner of Sec. IV-B.

Subscribes (wireless):
    ``measurement``, kind ``measurement``: ``h``, ``t_sample_s`` (s), ``q`` (9,) rad and m.
Publishes (wireless):
    ``command/planner/<i>`` for i = 1, 2, 3, kind ``command``: ``robot`` i, ``h``, ``u`` (3,)
    m/s, ``gain_per_s`` the online gain ``k_h = tau_o(e_h) / T`` (23), ``hold_s`` s.
    ``event``: a line search that failed (the first-order gain 1/T is used instead).

It needs the whole ``q_h``: the one part of the system that cannot be distributed. It times
each plan (wall clock, ``time.perf_counter``) and counts the plans that did not fit in the
period; those timings are reported in ``stats()``, never in the messages, so that a sim-time
run stays bit-identical.
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from agents.laws import OnlinePlannerLaw
from transport.behaviour import Outgoing, Received, event


class PlannerBehaviour:
    name = "planner"
    subscriptions = ("measurement",)
    publications = tuple(f"command/planner/{i}" for i in (1, 2, 3)) + ("event",)

    def __init__(self, law: OnlinePlannerLaw, *, hold_s: float):
        self.law = law
        self.hold_s = hold_s
        self.compute_s: list[float] = []
        self.last_h = -1
        self.failed = 0

    def next_wakeup_s(self) -> float | None:
        return None

    def warm_up(self) -> None:
        """One plan away from the reference, so the first real sample pays no first-call costs."""
        self.law.plan(self.law.q_ref + 0.01)

    def step(self, now_s: float, inbox: Sequence[Received]) -> list[Outgoing]:
        out: list[Outgoing] = []
        for message in inbox:
            h = int(message.body["h"])
            if h <= self.last_h:
                continue
            self.last_h = h
            start = time.perf_counter()
            plan = self.law.plan(np.asarray(message.body["q"], dtype=float))
            self.compute_s.append(time.perf_counter() - start)
            if plan.search.status == "failed":
                self.failed += 1
                out.append(event(self.name, "warning", f"sample {h}: {plan.search.message}; using k = 1/T"))
            for robot in (1, 2, 3):
                out.append(Outgoing(f"command/planner/{robot}", "command", {
                    "robot": robot, "h": h, "u": plan.u[3 * robot - 3 : 3 * robot].tolist(),
                    "gain_per_s": plan.gain_per_s, "hold_s": self.hold_s,
                }))
        return out

    def stats(self) -> dict:
        times = np.asarray(self.compute_s) if self.compute_s else np.zeros(1)
        return {
            "plans": len(self.compute_s),
            "failed_line_searches": self.failed,
            "compute_ms_median": float(np.median(times) * 1e3),
            "compute_ms_p99": float(np.percentile(times, 99) * 1e3),
            "compute_ms_max": float(np.max(times) * 1e3),
            "missed_period": int(np.sum(times > self.law.period_s)),
        }
