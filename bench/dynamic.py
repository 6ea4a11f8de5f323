"""Figures of ``skytow bench``: what the dynamic plant's control costs (issue 23, item 6).

- ``dynamic_planner``: the online planner's ``step`` per sample on the dynamic plant (its
  ``k_h`` capped where ``q_h`` is and each robot's command shaped, agents.dynamic_command via
  system.build's ``dynamic_law``), against the plain kinematic planner fed the same
  measurements, alternately, in the same invocation. The measurements are those of a real
  in-process run of the paper's far scenario on the dynamic plant (``q`` as the planner
  received it, the sensor adding no noise), each handed to both planners as it arrived.
- ``dynamic_stability``: the dynamic plant's stability analysis (plant.dynamic_stability's
  ``dynamic_gain``: the loop linearised at q^r and along the way from q0, what a run is capped
  at) computed once per plant, uncached (a fresh cache folder of its own), against the cached
  lookup of the same analysis (the entry the first call wrote).
"""

from __future__ import annotations

import os
import tempfile
import time
from contextlib import contextmanager
from types import SimpleNamespace

import numpy as np

from skytow.bench.figures import Figure, percentiles
from skytow.system import build, simulate
from skytow.system import scenario as scenarios

# The goals: the planner per sample within a quarter of T = 10 ms; the analysis of one
# plant within 5 s.
PLANNER_GOAL_FRACTION = 0.25
STABILITY_GOAL_S = 5.0


def far_scenario(periods: int, model: str = "dynamic") -> scenarios.Scenario:
    base = scenarios.load(scenarios.SCENARIO_DIR / "paper-far-online.toml")
    return scenarios.with_overrides(base, {"control": {"periods": periods}, "plant": {"model": model}})


def _message(h: int, t_s: float, q: np.ndarray, deliver_s: float):
    body = {"h": h, "t_sample_s": t_s, "q": q}
    return SimpleNamespace(kind="measurement", sender="sensor", seq=h, t_s=t_s, deliver_s=deliver_s, body=body)


def planner_times(scenario: scenarios.Scenario, measurements, rounds: int) -> tuple[list[float], list[float], dict]:
    """Per-sample ``step`` times (s) of the dynamic plant's planner and of the kinematic one,
    alternately on the same measurements ``(h, t_sample_s, q)``, ``rounds`` times over (a
    fresh pair of planners each round); and each planner's applied gains (1/s), sample by sample."""
    plain = scenarios.with_overrides(scenario, {"plant": {"model": "kinematic"}})
    gain_per_s = build.design_gain(scenario).gain_per_s
    dynamic_s, kinematic_s = [], []
    applied = {"dynamic": [], "kinematic": []}
    for _ in range(rounds):
        nodes = {"dynamic": build.behaviour("planner", scenario, "online", gain_per_s),
                 "kinematic": build.behaviour("planner", plain, "online", gain_per_s)}
        for node in nodes.values():
            node.warm_up()
        for index, (h, t_s, q) in enumerate(measurements):
            order = ("dynamic", "kinematic") if index % 2 == 0 else ("kinematic", "dynamic")
            for mode in order:
                message = _message(h, t_s, q, t_s)
                start = time.perf_counter()
                sent = nodes[mode].step(t_s, [message])
                (dynamic_s if mode == "dynamic" else kinematic_s).append(time.perf_counter() - start)
                applied[mode].extend(float(out.body["gain_per_s"]) for out in sent if out.kind == "plan")
    return dynamic_s, kinematic_s, applied


def dynamic_planner(*, periods: int, rounds: int) -> Figure:
    """The online planner per sample on the dynamic plant (cap and shaping) against the plain
    kinematic planner (see the module)."""
    scenario = far_scenario(periods)
    period_s = scenario.control.period_s
    trace, _ = simulate.simulate_sampled(scenario, "online", build.design_gain(scenario).gain_per_s)
    measurements = [(h, t, np.asarray(q)) for h, (t, q) in enumerate(zip(trace.t_s, trace.q))]
    dynamic_s, kinematic_s, applied = planner_times(scenario, measurements, rounds)
    fast, slow = percentiles(dynamic_s), percentiles(kinematic_s)
    goal_ms = PLANNER_GOAL_FRACTION * period_s * 1e3
    return Figure(
        "dynamic_planner", f"online planner per sample, dynamic plant's cap and shaping (T = {period_s * 1e3:g} ms, "
                           "vs kinematic)", fast["p50"], "ms",
        p99=fast["p99"], baseline=slow["p50"], baseline_p99=slow["p99"], ratio=fast["p50"] / slow["p50"],
        ratio_kind="x the kinematic planner", goal=f"p50 <= T/4 = {goal_ms:g} ms", met=fast["p50"] <= goal_ms,
        detail={"samples": len(dynamic_s), "rounds": rounds, "periods": len(measurements),
                # the samples at which the cap took the dynamic planner's gain below the kinematic one's
                "capped_samples": sum(d < k for d, k in zip(applied["dynamic"], applied["kinematic"])),
                "plans": len(applied["dynamic"])},
    )


@contextmanager
def fresh_cache():
    """A cache folder of its own (``$SKYTOW_CACHE_DIR``) for the block, removed after it."""
    before = os.environ.get("SKYTOW_CACHE_DIR")
    with tempfile.TemporaryDirectory(prefix="skytow-bench-cache-") as folder:
        os.environ["SKYTOW_CACHE_DIR"] = folder
        try:
            yield folder
        finally:
            if before is None:
                os.environ.pop("SKYTOW_CACHE_DIR", None)
            else:
                os.environ["SKYTOW_CACHE_DIR"] = before


def stability_times(scenario: scenarios.Scenario, *, repeats: int, lookups: int) -> dict:
    """The analysis a run of ``scenario`` is capped at, computed ``repeats`` times, each in a
    fresh cache folder (s), each followed by ``lookups`` lookups of the entry it wrote (s each).
    The plant's compiled kernel is loaded first (one linearisation, timed on its own): a run
    loads it for its plant anyway, and the first call in a process pays it."""
    from skytow.plant.dynamic_stability import dynamic_gain, linearise

    model, params = build.model_for(scenario), build.dynamic_params(scenario)
    start = time.perf_counter()
    linearise(model, scenario.q_ref, params)
    kernel_s = time.perf_counter() - start
    args = (model, scenario.q_ref, scenario.q0, params, scenario.control.period_s,
            build.command_delay_s(scenario, "online"))
    uncached_s, cached_s, results = [], [], []
    for _ in range(repeats):
        with fresh_cache():
            start = time.perf_counter()
            computed = dynamic_gain(*args)
            uncached_s.append(time.perf_counter() - start)
            for _ in range(lookups):
                start = time.perf_counter()
                looked_up = dynamic_gain(*args)
                cached_s.append(time.perf_counter() - start)
                results.append((computed, looked_up))
    return {"uncached_s": uncached_s, "cached_s": cached_s, "kernel_s": kernel_s, "results": results}


def dynamic_stability(*, repeats: int, lookups: int) -> Figure:
    """The dynamic plant's stability analysis once per plant, uncached, against its cached lookup."""
    scenario = far_scenario(1)
    times = stability_times(scenario, repeats=repeats, lookups=max(lookups, 1))
    uncached_s = float(np.median(times["uncached_s"]))
    cached = percentiles(times["cached_s"])
    cached_s = cached["p50"] * 1e-3
    results = times["results"]
    return Figure(
        "dynamic_stability", "dynamic plant's stability analysis, once per plant, uncached (vs its cached lookup)",
        uncached_s, "s", baseline=cached_s, ratio=uncached_s / cached_s, ratio_kind="x the cached lookup",
        goal=f"<= {STABILITY_GOAL_S:g} s", met=uncached_s <= STABILITY_GOAL_S,
        detail={"every_uncached_s": times["uncached_s"], "lookups": len(times["cached_s"]),
                "cached_p99_s": cached["p99"] * 1e-3, "kernel_load_s": times["kernel_s"],
                "kt_dyn": results[0][0].kt_dyn,
                "every_lookup_cached": all(looked.cached for _, looked in results),
                "lookup_same_as_computed": all(looked.kt_online == computed.kt_online for computed, looked in results)},
    )
