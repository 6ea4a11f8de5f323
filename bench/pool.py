"""What node processes that outlive a part buy (``skytow bench --only node_pool``).

- ``main_job``: the wall time of ``skytow run`` with no arguments (the paper's comparison,
  four parts: a subprocess, timed from its start to its exit, as a user waits for it), warm
  (the gain design read from its cache, agents/design_cache.py), against the sum of its parts'
  clock-driven time (``clock_s`` in its ``summary.json``: what the simulation itself takes).
  Goal: at most 1.5x, so that start-up no longer dominates. ``main_job_first``: the first run,
  with an empty cache, against the warm one (what the first run pays more).
- ``sweep_cells``: sweep cells per minute run as a sweep's job runs them (one
  :class:`orchestrator.launch.NodePool` serving every cell; its start-up counted) against the
  same cells with one process start per node per cell (a fresh pool per cell), alternating
  the two in rounds so that both see the same machine. Goal: at least 2x.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from skytow.agents import design_cache
from skytow.bench.figures import Figure, failed
from skytow.orchestrator.launch import NodePool
from skytow.orchestrator.run import new_run_id
from skytow.orchestrator.runs import ExecuteOptions, Job, execute, prepare_run_dir, secure_of
from skytow.system import scenario as scenarios

ROOT = Path(__file__).resolve().parents[1]
MAIN_JOB_GOAL = 1.5
SWEEP_GOAL = 2.0
MAIN_JOB_TIMEOUT_S = 600
# The sweep's cells: the far scenario, mu fixed (as a sweep writes it into every cell), offline.
SWEEP_SCENARIO = scenarios.SCENARIO_DIR / "paper-far-online.toml"
SWEEP_MU = 1.983
SWEEP_PERIODS = 20
SWEEP_CELLS = ((0.0, 0.0), (0.0, 0.3), (20.0, 0.0), (20.0, 0.3), (5.0, 0.1), (10.0, 0.2))


def _skytow_run(work: Path, cache: Path) -> tuple[float, dict]:
    """One ``skytow run`` (no arguments) with the gain design's cache in ``cache``: its wall
    time from start to exit, and its summary (a RuntimeError saying why if it did not finish ok)."""
    start = time.perf_counter()
    completed = subprocess.run([sys.executable, "-m", "skytow.cli.main", "run", "--out", str(work / "main-job"),
                                "--json", "--quiet"], capture_output=True, text=True, cwd=ROOT,
                               timeout=MAIN_JOB_TIMEOUT_S, env=os.environ | {design_cache.CACHE_DIR_ENV: str(cache)},
                               stdin=subprocess.DEVNULL)
    wall_s = time.perf_counter() - start
    try:
        summary = json.loads(completed.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        tail = "\n".join(completed.stderr.strip().splitlines()[-6:])
        raise RuntimeError(f"skytow run exited with status {completed.returncode}, its stderr ends:\n{tail}") from None
    if summary["status"] != "ok":
        raise RuntimeError(f"skytow run ended {summary['status']}: {summary['error']}")
    return wall_s, summary


def main_job(work: Path, *, runs: int = 1) -> list[Figure]:
    """``skytow run`` with no arguments: once with an empty gain-design cache (the first run),
    then ``runs`` times with it warm (the median); the first run against the warm one."""
    name, title = "main_job", "skytow run (no arguments), warm: wall vs its parts' clock-driven time"
    cold_name, cold_title = "main_job_first", "skytow run, first run (empty gain-design cache) vs warm"
    goal = f"<= {MAIN_JOB_GOAL:g}x"
    cache = work / "gain-design-cache"
    shutil.rmtree(cache, ignore_errors=True)
    walls, clocks, details = [], [], []
    try:
        cold_wall_s, cold_summary = _skytow_run(work, cache)
        for _ in range(runs):
            wall_s, summary = _skytow_run(work, cache)
            parts = [strategy for part in summary["scenarios"] for strategy in part["strategies"].values()]
            clock_s = sum(part["clock_s"] for part in parts)
            pids = {pid for part in parts for found in part["pids"].values() for pid in found}
            walls.append(wall_s)
            clocks.append(clock_s)
            details.append({"wall_s": wall_s, "clock_driven_s": clock_s, "parts": len(parts),
                            "parts_wall_s": [part["wall_s"] for part in parts],
                            "parts_clock_s": [part["clock_s"] for part in parts], "node_processes": len(pids),
                            "orchestrator_wall_s": summary["wall_s"],
                            "gain_design_s": sum(part["offline_gain"]["estimate_s"] for part in summary["scenarios"]),
                            "gain_design_computed": len(summary.get("gain_design", {}).get("computed", []))})
    except (RuntimeError, subprocess.TimeoutExpired) as error:
        return [failed(name, title, "s", goal, str(error)), failed(cold_name, cold_title, "s", None, str(error))]
    middle = sorted(range(runs), key=lambda i: walls[i])[runs // 2]
    wall_s, clock_s = walls[middle], clocks[middle]
    ratio = wall_s / clock_s
    warm = Figure(name, title, wall_s, "s", baseline=clock_s, ratio=ratio, ratio_kind="x clock-driven", goal=goal,
                  met=ratio <= MAIN_JOB_GOAL, detail=details[middle] | {"runs": details})
    computed = cold_summary.get("gain_design", {})
    first = Figure(cold_name, cold_title, cold_wall_s, "s", baseline=wall_s, ratio=cold_wall_s / wall_s,
                   ratio_kind="x warm", detail={"extra_s": cold_wall_s - wall_s,
                                                "gain_design_computed_s": computed.get("computed_s"),
                                                "gain_design_computed": len(computed.get("computed", []))})
    return [warm, first]


def _cell_scenarios(count: int) -> list:
    """The cells' scenarios, each as a sweep hands it to a run (no file between)."""
    base = scenarios.with_overrides(scenarios.load(SWEEP_SCENARIO),
                                    {"control": {"mu": SWEEP_MU, "periods": SWEEP_PERIODS}})
    return [scenarios.with_overrides(base, {"network": {"latency_ms": latency_ms, "loss": loss}})
            for latency_ms, loss in SWEEP_CELLS[:count]]


def _cells(cells: list, out: Path, *, pooled: bool) -> float:
    """Wall time of the cells in turn, on one pool (its start counted) or a fresh pool each."""
    def one(index: int, scenario, pool: NodePool) -> None:
        run_dir = out / new_run_id(f"cell-{index}")
        prepare_run_dir(run_dir)
        result = execute(scenario, ("offline",), ExecuteOptions(run_dir=run_dir, secure=secure_of()),
                         Job(pool, warn=False))
        if result.status != "ok":
            raise RuntimeError(f"cell {index}: {result.status}: {result.error}")

    start = time.perf_counter()
    if pooled:
        with NodePool() as pool:
            for index, scenario in enumerate(cells):
                one(index, scenario, pool)
    else:
        for index, scenario in enumerate(cells):
            with NodePool() as pool:
                one(index, scenario, pool)
    return time.perf_counter() - start


def sweep_cells(work: Path, *, cells: int, rounds: int) -> Figure:
    """Cells per minute with the job's pool against a process start per node per cell."""
    name, title = "sweep_cells", f"sweep cells per minute ({cells} cells, offline, {SWEEP_PERIODS} periods)"
    goal = f">= {SWEEP_GOAL:g}x"
    paths = _cell_scenarios(cells)
    times: dict[bool, list[float]] = {True: [], False: []}
    try:
        for round_ in range(rounds):
            for pooled in ((True, False) if round_ % 2 == 0 else (False, True)):
                times[pooled].append(_cells(paths, work / "sweep-cells", pooled=pooled))
    except RuntimeError as error:  # a RunFailure too
        return failed(name, title, "cells/min", goal, str(error))
    pooled_s, fresh_s = (sorted(times[flag])[len(times[flag]) // 2] for flag in (True, False))
    rate, baseline = 60.0 * cells / pooled_s, 60.0 * cells / fresh_s
    ratio = rate / baseline
    return Figure(name, title, rate, "cells/min", baseline=baseline, ratio=ratio, ratio_kind="x a start per cell",
                  goal=goal, met=ratio >= SWEEP_GOAL,
                  detail={"pooled_s": times[True], "fresh_per_cell_s": times[False], "cells": cells, "rounds": rounds})
