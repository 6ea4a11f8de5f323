"""The planner node: the centralized online planner of Sec. IV-B.

Subscribes (wireless):
    ``measurement``, kind ``measurement``: ``h``, ``t_sample_s`` (s), ``q`` (9,) rad and m.
    ``fallback/<i>``, kind ``plan``: a command the agents computed while they fell back (the
    planner silent), for all robots: with prediction it replaces in the predictor whatever the
    planner had for that instant (its own plan, which the agents did not apply), so the first
    predictions after a silence start from what the robots did. The agents agree on it, so the
    three reports of one sample are the same piece.
Publishes (wireless):
    ``command/planner``, kind ``plan``: one broadcast per sample for all three robots (each
    agent takes its own rows): ``h``, ``t_sample_s``, ``apply_at_s``, ``u`` (9,) m/s,
    ``gain_per_s`` the online gain ``k_h = tau_o(e_h) / T`` (23), ``hold_s`` s.
    ``event``: a line search that failed (the first-order gain 1/T is used instead), a
    prediction that failed, the gain cap.

It needs the whole ``q_h``: the one part of the system that cannot be distributed. It times
each plan (wall clock, ``time.perf_counter``, the prediction included) and counts the plans
that did not fit in the period; those timings are reported in ``stats()``, never in the
messages, so that a sim-time run stays bit-identical.

With ``compensation = "predict"`` (docs/delay.md) the plan applies at
``apply_at = t_h + d`` (``d`` the delay budget) and is computed on the configuration predicted
for that instant from ``q_h`` and the plans already issued; without, it applies on arrival and
``apply_at_s`` is the instant it was computed. A measurement that arrives after its instant
is late: no plan for it. A sample whose measurement has not come by ``t_h + d / 2`` (the
measurement's share of the budget) is filled in: planned on the configuration predicted from
the last measurement, at most :data:`agents.predict.FILL_IN_LIMIT` in a row (:class:`agents.predict.FillIns`, shared with the agents). When the loop delay is uncertain by a period or more
(``delay_uncertainty_s >= T``), the dead-beat gain loses its margin (docs/delay.md: one
period of delay mismatch makes ``k T = 1`` unstable, ``k T = 0.5`` stays stable): ``k_h T`` is
capped at :data:`UNCERTAIN_DELAY_MAX_KT`.
"""

from __future__ import annotations

import time
from array import array
from typing import Callable, Sequence

import numpy as np

from skytow.agents.goal import apply_references
from skytow.agents.laws import OnlinePlannerLaw
from skytow.agents.predict import COMPENSATIONS, CommandPredictor, FillIns, is_late
from skytow.plant.model import KinematicsError
from skytow.transport.behaviour import Behaviour, Outgoing, Received, event
from skytow.transport.graph import GRAPH, graph_for


UNCERTAIN_DELAY_MAX_KT = 0.5


class PlannerBehaviour(Behaviour):
    name = "planner"
    subscriptions, publications = GRAPH.node("planner").subscribes, GRAPH.node("planner").publishes

    def __init__(self, law: OnlinePlannerLaw, *, hold_s: float, compensation: str = "none",
                 delay_budget_s: float = 0.0, delay_uncertainty_s: float = 0.0,
                 sample_time_s: Callable[[int], float] | None = None, agents: Sequence[int] | None = None):
        if compensation not in COMPENSATIONS:
            raise ValueError(f"compensation: expected one of {', '.join(COMPENSATIONS)}, got {compensation!r}")
        # Its streams are its run's graph's (a fallback/<i> per agent of the system, ``agents``);
        # the class's own, without agents, are the default graph's: the paper's three.
        if agents is not None:
            streams = graph_for(tuple(agents)).node("planner")
            self.subscriptions, self.publications = streams.subscribes, streams.publishes
        self.law = law
        self.hold_s = hold_s
        self.compensation = compensation
        self.delay_budget_s = float(delay_budget_s)
        self.predictor = CommandPredictor(law.model) if compensation == "predict" else None
        self.cap_per_s = (UNCERTAIN_DELAY_MAX_KT / law.period_s
                          if delay_uncertainty_s >= law.period_s else None)
        self.delay_uncertainty_s = delay_uncertainty_s
        self.sample_time_s = sample_time_s
        # A sample whose measurement has not come by t_h + d / 2 (its share of the budget).
        self.fill_ins = FillIns(sample_time_s if self.predictor is not None else None, self.delay_budget_s / 2)
        # Where the last plan's line search ended: the configuration at the end of its hold if
        # the robots follow it, within rounding of the next prediction (its warm start).
        self.plan_end: np.ndarray | None = None
        self.compute_s = array("d")  # per plan, 8 bytes each (a long run stays small)
        self.last_h = -1
        self.failed = 0
        self.late = 0
        self.capped = 0
        self.fallback_reports = 0

    def next_wakeup_s(self) -> float | None:
        return self.fill_ins.due_s(self.last_h + 1)

    def warm_up(self) -> None:
        """One plan away from the reference, so the first real sample pays no first-call costs."""
        self.law.plan(self.law.q_ref + 0.01)
        if hasattr(self.law, "reset"):  # a law that keeps state (the dynamic plant's predictor)
            self.law.reset()
        if self.predictor is not None:
            CommandPredictor(self.law.model).predict(self.law.q_ref + 0.01, 0.0, 0.0)

    def step(self, now_s: float, inbox: Sequence[Received]) -> list[Outgoing]:
        inbox, out = apply_references(self, inbox)  # a new q^r first (agents.goal)
        # What the agents applied at an instant comes before a measurement that predicts over it.
        reports = [message for message in inbox if message.kind == "plan"]
        for message in reports:
            self._fallback_report(message)
        for message in inbox:
            if message.kind != "measurement":
                continue
            h = int(message.body["h"])
            if h <= self.last_h:
                continue
            self.last_h = h
            t_sample = float(message.body["t_sample_s"])
            q = np.asarray(message.body["q"], dtype=float)
            self.fill_ins.measured(t_sample, q)
            out.extend(self._plan(now_s, h, t_sample, q, t_sample))
        while (due := self.fill_ins.due_s(self.last_h + 1)) is not None and not is_late(due, now_s):
            self.last_h += 1
            t_last, q_last = self.fill_ins.take()
            out.extend(self._plan(now_s, self.last_h, self.sample_time_s(self.last_h), q_last, t_last))
        return out

    def _fallback_report(self, message: Received) -> None:
        if self.predictor is None:
            return
        body = message.body
        self.predictor.record(float(body["apply_at_s"]), float(body["hold_s"]), body["u"], applied=True)
        self.fallback_reports += 1

    def _plan(self, now_s: float, h: int, t_sample: float, q: np.ndarray, measured_s: float) -> list[Outgoing]:
        """The plan of sample ``h`` (sampled at ``t_sample``) from ``q`` measured at ``measured_s``
        (the sample's own instant, or an earlier one for a sample filled in)."""
        out: list[Outgoing] = []
        apply_at = now_s
        start = time.perf_counter()
        if self.predictor is not None:
            apply_at = t_sample + self.delay_budget_s
            if is_late(now_s, apply_at):
                self.late += 1
                if self.late == 1:
                    out.append(event(self.name, "warning",
                                     f"sample {h}: the measurement arrived {1e3 * (now_s - apply_at):.3g} ms after "
                                     f"its instant (delay budget {1e3 * self.delay_budget_s:.3g} ms): no plan; "
                                     f"later ones are counted"))
                return out
            try:
                q = self.predictor.predict(q, measured_s, apply_at, guess=self.plan_end)
            except KinematicsError as error:
                out.append(event(self.name, "error", f"sample {h}: no prediction ({error}); no plan"))
                return out
        # A tracking comparator plans for the instant its command applies (t_h, or t_h + d).
        plan = self.law.plan(q, t_sample if self.predictor is None else apply_at)
        gain, u = plan.gain_per_s, plan.u
        if self.cap_per_s is not None and gain > self.cap_per_s:
            u, gain = u * (self.cap_per_s / gain), self.cap_per_s
            self.capped += 1
            if self.capped == 1:
                out.append(event(self.name, "info",
                                 f"k_h T capped at {UNCERTAIN_DELAY_MAX_KT}: the loop delay is uncertain by "
                                 f"{1e3 * self.delay_uncertainty_s:.3g} ms >= T (docs/delay.md)"))
        if self.predictor is not None:
            self.predictor.record(apply_at, self.hold_s, u)
            self.plan_end = plan.search.q if plan.search.status == "ok" and u is plan.u else None
        self.compute_s.append(time.perf_counter() - start)
        if plan.search.status == "failed":
            self.failed += 1
            out.append(event(self.name, "warning", f"sample {h}: {plan.search.message}; using k = 1/T"))
        out.append(Outgoing("command/planner", "plan", {
            "h": h, "t_sample_s": t_sample, "apply_at_s": apply_at, "u": u.tolist(),
            "gain_per_s": gain, "hold_s": self.hold_s,
        }))
        return out

    def stats(self) -> dict:
        times = np.asarray(self.compute_s) if self.compute_s else np.zeros(1)
        return {
            "plans": len(self.compute_s),
            "failed_line_searches": self.failed,
            "late_measurements": self.late,
            "filled_in": self.fill_ins.count,
            "capped_gains": self.capped,
            "fallback_reports": self.fallback_reports,
            "compute_ms_median": float(np.median(times) * 1e3),
            "compute_ms_p99": float(np.percentile(times, 99) * 1e3),
            "compute_ms_max": float(np.max(times) * 1e3),
            "missed_period": int(np.sum(times > self.law.period_s)),
        }
