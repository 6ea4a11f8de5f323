"""The cost of delay compensation (issue 14): the online planner's and an offline agent's time
per sample with prediction, side by side with the same node without it.

Both replay the measurements of real in-process runs of the far scenario's ball (initial
errors drawn in ``B_0.5(q^r)``, loop delay ``d = 2T``, prediction on): each measurement goes
to a fresh node with prediction (which issues, and so predicts from, the same commands as in
the run) and to one without, alternately, and each ``step`` is timed with
``time.perf_counter``. The two see the same inputs in the same invocation.
"""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from skytow.agents import gain
from skytow.system import build, simulate
from skytow.system import scenario as scenarios
from skytow.bench.figures import Figure, percentiles

PLANNER_RATIO_GOAL = 1.3
AGENT_MEDIAN_GOAL_MS = 0.2
DELAY_PERIODS = 2
MU_FAR = 1.983  # the far ball's mu_hat: fixed, so the bench does not estimate it
RADIUS = 0.5


def _scenario_path() -> Path:
    return scenarios.SCENARIO_DIR / "paper-far-online.toml"


def _runs(strategy: str, count: int, periods: int) -> list[tuple[scenarios.Scenario, list]]:
    """``count`` runs with prediction at ``d = 2T``: each scenario and its measurements
    (``h``, ``t_sample_s``, ``q``) as the nodes received them (the sensor adds no noise)."""
    base = scenarios.load(_scenario_path())
    period = base.control.period_s
    latency_ms = 1e3 * DELAY_PERIODS * period / build.loop_hops(strategy)
    errors = gain.sample_ball(RADIUS * 0.8, count, seed=7)
    runs = []
    for e0 in errors:
        scenario = scenarios.with_overrides(base, {
            "control": {"mu": MU_FAR, "compensation": "predict", "periods": periods},
            "network": {"latency_ms": latency_ms}, "initial": {"e0": tuple(e0.tolist())}})
        trace, _ = simulate.simulate_sampled(scenario, strategy, build.design_gain(scenario).gain_per_s)
        runs.append((scenario, [(h, t, np.asarray(q)) for h, (t, q) in enumerate(zip(trace.t_s, trace.q))]))
    return runs


def _message(h: int, t_s: float, q: np.ndarray, deliver_s: float):
    body = {"h": h, "t_sample_s": t_s, "q": q}
    return SimpleNamespace(kind="measurement", sender="sensor", seq=h, t_s=t_s, deliver_s=deliver_s, body=body)


def _replay(strategy: str, node: str, runs) -> tuple[list[float], list[float]]:
    """Per-sample ``step`` times (s) of ``node`` with and without prediction, alternately."""
    with_s, without_s = [], []
    for scenario, measurements in runs:
        plain = scenarios.with_overrides(scenario, {"control": {"compensation": "none"}})
        gain_per_s = build.design_gain(scenario).gain_per_s
        nodes = {"predict": build.behaviour(node, scenario, strategy, gain_per_s),
                 "none": build.behaviour(node, plain, strategy, gain_per_s)}
        for behaviour in nodes.values():
            behaviour.warm_up()
        hop_s = build.delay_budget_s(scenario, strategy) / build.loop_hops(strategy)
        for index, (h, t_s, q) in enumerate(measurements):
            arrival = t_s + hop_s
            order = ("predict", "none") if index % 2 == 0 else ("none", "predict")
            for mode in order:
                start = time.perf_counter()
                nodes[mode].step(arrival, [_message(h, t_s, q, arrival)])
                (with_s if mode == "predict" else without_s).append(time.perf_counter() - start)
    return with_s, without_s


def planner_prediction(*, runs: int, periods: int) -> Figure:
    """The online planner's time per sample with prediction at d = 2T against without."""
    with_s, without_s = _replay("online", "planner", _runs("online", runs, periods))
    fast, slow = percentiles(with_s), percentiles(without_s)
    ratio = fast["p50"] / slow["p50"]
    return Figure(
        "planner_prediction", "online planner per sample with prediction at d = 2T (vs without)", fast["p50"], "ms",
        p99=fast["p99"], baseline=slow["p50"], baseline_p99=slow["p99"], ratio=ratio, ratio_kind="x the plain planner",
        goal=f"median <= {PLANNER_RATIO_GOAL}x without", met=ratio <= PLANNER_RATIO_GOAL,
        detail={"samples": len(with_s), "runs": runs},
    )


def agent_prediction(*, runs: int, periods: int) -> Figure:
    """An offline agent's time per sample with prediction at d = 2T (the full 9x9 law and the
    inverse kinematics), against the same agent without (its own three rows)."""
    with_s, without_s = _replay("offline", "agent-1", _runs("offline", runs, periods))
    fast, slow = percentiles(with_s), percentiles(without_s)
    return Figure(
        "agent_prediction", "offline agent per sample with prediction at d = 2T (vs without)", fast["p50"], "ms",
        p99=fast["p99"], baseline=slow["p50"], baseline_p99=slow["p99"], ratio=fast["p50"] / slow["p50"],
        ratio_kind="x the plain agent", goal=f"median <= {AGENT_MEDIAN_GOAL_MS} ms",
        met=fast["p50"] <= AGENT_MEDIAN_GOAL_MS, detail={"samples": len(with_s), "runs": runs},
    )
