"""Figure of ``skytow bench``: the plant's cost of one period, dynamic against kinematic.

Both plants are driven through :mod:`plant.physics`'s interface (``advance`` over one period
T = 10 ms, then ``sample``), by the commands of the paper's far scenario's offline run on the
kinematic plant, in this process; the dynamic plant at its default step (1e-4 s: 100 RK4
steps a period), compiled before the clock starts.
"""

from __future__ import annotations

import time

import numpy as np

from skytow.bench.figures import Figure, percentiles
from skytow.plant.model import FlyCrane
from skytow.plant.physics import KinematicPhysics

# The goal: one period of the dynamic plant in at most 1 ms at the median.
PLANT_PERIOD_GOAL_MS = 1.0


def _period_times_s(physics, commands: np.ndarray, period_s: float, repeats: int) -> list[float]:
    times, t_s = [], 0.0
    for _ in range(repeats):
        for u in commands:
            t_s += period_s
            start = time.perf_counter()
            physics.advance(t_s, u)
            physics.sample(0, t_s)
            times.append(time.perf_counter() - start)
    return times


def plant_period(model: FlyCrane, q0: np.ndarray, commands: np.ndarray, period_s: float, *, repeats: int) -> Figure:
    """``commands`` (N, 9): the velocity command of each period (m/s)."""
    from skytow.plant.dynamic_plant import DynamicParams, DynamicPhysics

    params = DynamicParams()
    DynamicPhysics(model, q0, params, period_s=period_s).advance(period_s, commands[0])  # compile (or load)
    dynamic_s = _period_times_s(DynamicPhysics(model, q0, params, period_s=period_s), commands, period_s, repeats)
    kinematic_s = _period_times_s(KinematicPhysics(model, q0), commands, period_s, repeats)
    fast, slow = percentiles(dynamic_s), percentiles(kinematic_s)
    return Figure(
        "plant_period", f"one plant period (T = {period_s * 1e3:g} ms), dynamic vs kinematic", fast["p50"], "ms",
        p99=fast["p99"], baseline=slow["p50"], baseline_p99=slow["p99"], ratio=fast["p50"] / slow["p50"],
        ratio_kind="x the kinematic", goal=f"p50 <= {PLANT_PERIOD_GOAL_MS:g} ms", met=fast["p50"] <= PLANT_PERIOD_GOAL_MS,
        detail={"periods": len(dynamic_s), "step_s": params.step_s,
                "real_time_factor": period_s * 1e3 / fast["p50"]},
    )
