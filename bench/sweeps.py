"""The sweep's throughput (runs per minute) on this machine, each backend against the sequential
baseline, measured side by side in one bench run: the same small sweep (``skytow sweep``, a
subprocess each) with ``--jobs 1``, with ``--jobs 2``, on a local Dask cluster of two workers,
and on one of one worker. The time is the sweep's own ``wall_s`` (its runs, not the gain design
before them nor the cluster's start). The one-worker cluster against ``--jobs 1`` is what going
through Dask costs per run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from bench.figures import Figure, failed
from orchestrator.dask_backend import LocalDaskCluster

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper-far-online.toml"
CLI = [sys.executable, "-m", "cli.main"]
THROUGHPUT_GOAL = 1.5  # x the sequential runs per minute, the best backend (issue 17)
OVERHEAD_GOAL = 0.10  # of a run's wall time, per run through Dask
SWEEP_TIMEOUT_S = 1800.0
PERIODS = 20


def _sweep(out: Path, seeds: int, *extra: str) -> dict:
    """One sweep of ``2 x seeds`` runs (both strategies, latency 5 ms, loss 0.1): its sweep.json."""
    out.mkdir(parents=True, exist_ok=True)
    command = [*CLI, "sweep", str(SCENARIO), "--latency-ms", "5", "--loss", "0.1", "--seeds", str(seeds),
               "--periods", str(PERIODS), "--out", str(out), "--quiet", "--json", *extra]
    result = subprocess.run(command, capture_output=True, text=True, timeout=SWEEP_TIMEOUT_S,
                            stdin=subprocess.DEVNULL)
    if result.returncode != 0:
        tail = " | ".join(result.stderr.strip().splitlines()[-2:])
        raise RuntimeError(f"skytow sweep {' '.join(extra)} exited {result.returncode}: {tail}")
    (sweep_dir,) = [p for p in out.iterdir() if p.is_dir()]
    return json.loads((sweep_dir / "sweep.json").read_text())


def sweep_backends(work: Path, *, seeds: int) -> list[Figure]:
    """The throughput of the best backend against ``--jobs 1``, and Dask's overhead per run."""
    names = ("sweep_throughput", "sweep_dask_overhead")
    titles = (f"sweep throughput, best backend vs --jobs 1 ({2 * seeds} runs, {PERIODS} periods)",
              "sweep: Dask's overhead per run (1 worker vs --jobs 1)")
    measured: dict[str, dict] = {}
    try:
        measured["jobs 1"] = _sweep(work / "sweep-jobs1", seeds, "--jobs", "1")
        measured["jobs 2"] = _sweep(work / "sweep-jobs2", seeds, "--jobs", "2")
        with LocalDaskCluster(2, log_dir=work / "dask2-logs") as cluster:
            measured["Dask, 2 workers"] = _sweep(work / "sweep-dask2", seeds, "--scheduler", cluster.address)
        with LocalDaskCluster(1, log_dir=work / "dask1-logs") as cluster:
            measured["Dask, 1 worker"] = _sweep(work / "sweep-dask1", seeds, "--scheduler", cluster.address)
    except (RuntimeError, subprocess.TimeoutExpired) as error:
        return [failed(names[0], titles[0], "runs/min", f">= {THROUGHPUT_GOAL:g}x --jobs 1", str(error)),
                failed(names[1], titles[1], "s/run", f"<= {OVERHEAD_GOAL:.0%} of a run", str(error))]
    runs = {name: s["runs_run"] for name, s in measured.items()}
    wall = {name: s["wall_s"] for name, s in measured.items()}
    rate = {name: s["runs_per_min"] for name, s in measured.items()}
    detail = {"runs": runs, "wall_s": wall, "runs_per_min": rate}
    sequential = rate["jobs 1"]
    best = max(("jobs 2", "Dask, 2 workers"), key=lambda name: rate[name])
    throughput = Figure(names[0], titles[0], rate[best], "runs/min", baseline=sequential,
                        ratio=rate[best] / sequential, ratio_kind="x --jobs 1", goal=f">= {THROUGHPUT_GOAL:g}x",
                        met=rate[best] / sequential >= THROUGHPUT_GOAL, detail=detail | {"best": best})
    per_run = wall["jobs 1"] / runs["jobs 1"]
    overhead = (wall["Dask, 1 worker"] - wall["jobs 1"]) / runs["jobs 1"]
    cost = Figure(names[1], titles[1], overhead, "s/run", baseline=per_run, ratio=overhead / per_run,
                  ratio_kind="of a run", goal=f"<= {OVERHEAD_GOAL:g}", met=overhead / per_run <= OVERHEAD_GOAL,
                  detail=detail)
    return [throughput, cost]
