"""The sweep's throughput (runs per minute) on this machine, each backend against the sequential
baseline, measured side by side in one bench run: the same small sweep (``skytow sweep``, a
subprocess each) with ``--jobs 1``, with ``--jobs 2``, on a local Dask cluster of two workers,
and on one of one worker, in alternating rounds. The time is the sweep's own ``wall_s`` (its runs, not the gain design
before them nor the cluster's start). The one-worker cluster against ``--jobs 1`` is what going
through Dask costs per run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from skytow.bench.figures import Figure, failed
from skytow.orchestrator.dask_backend import LocalDaskCluster

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper-far-online.toml"
CLI = [sys.executable, "-m", "skytow.cli.main"]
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


def sweep_backends(work: Path, *, seeds: int, rounds: int) -> list[Figure]:
    """The throughput of the best backend against ``--jobs 1``, and Dask's overhead per run.

    The four sweeps go in alternating rounds (jobs 1, jobs 2, Dask 2, Dask 1, then backwards),
    both clusters up throughout, so a slow spell of the shared machine weighs on all of them;
    each backend's figure is the median over its rounds."""
    names = ("sweep_throughput", "sweep_dask_overhead")
    titles = (f"sweep throughput, best backend vs --jobs 1 ({2 * seeds} runs, {PERIODS} periods)",
              "sweep: Dask's overhead per run (1 worker vs --jobs 1)")
    order = ("jobs 1", "jobs 2", "Dask, 2 workers", "Dask, 1 worker")
    measured: dict[str, list[dict]] = {name: [] for name in order}
    try:
        with LocalDaskCluster(2, log_dir=work / "dask2-logs") as two, LocalDaskCluster(1, log_dir=work / "dask1-logs") as one:
            extra = {"jobs 1": ("--jobs", "1"), "jobs 2": ("--jobs", "2"),
                     "Dask, 2 workers": ("--scheduler", two.address), "Dask, 1 worker": ("--scheduler", one.address)}
            for round_ in range(rounds):
                for name in (order if round_ % 2 == 0 else order[::-1]):
                    folder = work / f"sweep-{name.replace(' ', '').replace(',', '-')}-{round_}"
                    measured[name].append(_sweep(folder, seeds, *extra[name]))
    except (RuntimeError, subprocess.TimeoutExpired) as error:
        return [failed(names[0], titles[0], "runs/min", f">= {THROUGHPUT_GOAL:g}x --jobs 1", str(error)),
                failed(names[1], titles[1], "s/run", f"<= {OVERHEAD_GOAL:.0%} of a run", str(error))]
    rate = {name: _median([s["runs_per_min"] for s in sweeps]) for name, sweeps in measured.items()}
    per_run = {name: _median([s["wall_s"] / s["runs_run"] for s in sweeps]) for name, sweeps in measured.items()}
    detail = {"rounds": rounds, "runs_per_sweep": 2 * seeds, "runs_per_min": rate, "wall_s_per_run": per_run,
              "every_runs_per_min": {name: [s["runs_per_min"] for s in sweeps] for name, sweeps in measured.items()}}
    sequential = rate["jobs 1"]
    best = max(("jobs 2", "Dask, 2 workers"), key=lambda name: rate[name])
    throughput = Figure(names[0], titles[0], rate[best], "runs/min", baseline=sequential,
                        ratio=rate[best] / sequential, ratio_kind="x --jobs 1", goal=f">= {THROUGHPUT_GOAL:g}x",
                        met=rate[best] / sequential >= THROUGHPUT_GOAL, detail=detail | {"best": best})
    overhead = per_run["Dask, 1 worker"] - per_run["jobs 1"]
    cost = Figure(names[1], titles[1], overhead, "s/run", baseline=per_run["jobs 1"],
                  ratio=overhead / per_run["jobs 1"], ratio_kind="of a run", goal=f"<= {OVERHEAD_GOAL:g}",
                  met=overhead / per_run["jobs 1"] <= OVERHEAD_GOAL, detail=detail)
    return [throughput, cost]


def _median(values: list[float]) -> float:
    ordered = sorted(values)
    middle = len(ordered) // 2
    return ordered[middle] if len(ordered) % 2 else (ordered[middle - 1] + ordered[middle]) / 2
