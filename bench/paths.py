"""The cost of tracking a path (issue 16): one offline agent's command with the secant
feedforward, and the centralized comparator's plan per sample, each beside the regulation law
it extends (the plain agent's rows, the online gain (23)) on the same configurations.

The configurations are R3's reference (``scenarios/path-r3-circle.toml``) at random instants
plus an error of 0.01 (rad and m) per coordinate: off the path, so the comparator searches (on
the path its error is zero and it returns at once). The two laws of a pair are timed
alternately on the same inputs, with ``time.perf_counter``.
"""

from __future__ import annotations

import time

import numpy as np

from skytow.agents.laws import OfflineAgentLaw, OnlinePlannerLaw, TrackingAgentLaw, TrackingPlannerLaw
from skytow.system import build
from skytow.system import scenario as scenarios
from skytow.bench.figures import Figure, percentiles

AGENT_MEDIAN_GOAL_MS = 0.2
COMPARATOR_MEDIAN_GOAL_MS = 1.0
GAIN_PER_S = 25.2  # about k* of the far ball: fixed, so the bench does not estimate mu
ERROR = 0.01


def _states(count: int, seed: int = 3):
    scenario = scenarios.load(scenarios.SCENARIO_DIR / "path-r3-circle.toml")
    reference = scenario.trajectory()
    rng = np.random.default_rng(seed)
    times = rng.uniform(0.0, reference.end_s, count)
    return scenario, reference, [(t, reference.q(t) + ERROR * rng.standard_normal(9)) for t in times]


def _alternate(first, second, states) -> tuple[list[float], list[float]]:
    a_s, b_s = [], []
    for index, (t, q) in enumerate(states):
        order = ((first, a_s), (second, b_s)) if index % 2 == 0 else ((second, b_s), (first, a_s))
        for call, times in order:
            start = time.perf_counter()
            call(q, t)
            times.append(time.perf_counter() - start)
    return a_s, b_s


def agent_feedforward(*, samples: int) -> Figure:
    """Robot 1's tracking command (feedback rows plus the secant feedforward) against the
    regulation agent's command (its rows only)."""
    scenario, reference, states = _states(samples)
    model, period = build.model_for(scenario), scenario.control.period_s
    tracking = TrackingAgentLaw(model, reference, GAIN_PER_S, 1, period)
    plain = OfflineAgentLaw(model, reference.q(0.0), GAIN_PER_S, 1)
    tracking.command(*states[0][::-1]), plain.command(states[0][1])  # first-call costs out of the figure
    return _against_regulation("agent_feedforward", "offline agent's command with the path's feedforward "
                               "(vs regulation)", tracking.command, plain.command, states,
                               ratio_kind="x the regulation agent", goal_ms=AGENT_MEDIAN_GOAL_MS)


def comparator(*, samples: int) -> Figure:
    """The centralized comparator's plan per sample (a bounded search over k, one inverse
    kinematics per trial) against the online gain's line search (23) on the same q."""
    scenario, reference, states = _states(samples, seed=5)
    model, period = build.model_for(scenario), scenario.control.period_s
    tracking = TrackingPlannerLaw(model, reference, period)
    plain = OnlinePlannerLaw(model, reference.q(0.0), period)
    tracking.plan(states[0][1], states[0][0]), plain.plan(states[0][1])
    return _against_regulation("comparator", "online comparator per sample on a path (vs the online gain (23))",
                               tracking.plan, plain.plan, states, ratio_kind="x the online gain",
                               goal_ms=COMPARATOR_MEDIAN_GOAL_MS)


def _against_regulation(name: str, title: str, tracking, plain, states, *, ratio_kind: str, goal_ms: float) -> Figure:
    """A path's law against the regulation law it extends, timed alternately on the same states."""
    with_s, without_s = _alternate(tracking, plain, states)
    fast, slow = percentiles(with_s), percentiles(without_s)
    return Figure(name, title, fast["p50"], "ms", p99=fast["p99"], baseline=slow["p50"], baseline_p99=slow["p99"],
                  ratio=fast["p50"] / slow["p50"], ratio_kind=ratio_kind, goal=f"median <= {goal_ms} ms",
                  met=fast["p50"] <= goal_ms, detail={"samples": len(states)})
