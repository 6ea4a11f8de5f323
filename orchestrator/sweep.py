"""``skytow sweep``: the strategies across a grid of network impairments, every cell a real run.

A *cell* is one ``(latency_ms, loss, loss_model, hold, compensation, seed)``; each strategy of a cell is one
run (:func:`orchestrator.runs.execute`, what ``skytow run --strategy S`` does) in sim time on
the cell's resolved scenario. The strategies of a cell share its network seed, and every loss
and delay draw is a pure function of ``(seed, link, seq)`` (:mod:`transport.link`), so both meet
the same network realisation: the same measurements lost, each delayed by the same amount.
Every run leaves the same ``runs/<id>/`` folder as ``skytow run`` (traces, logs, comparison
plot) for a closer look at any cell.

The sweep is three rooms and this command: the plan (:mod:`orchestrator.sweep_plan`: the axes,
the cells and seeds, the base scenario, ``--resume``), the executor
(:mod:`orchestrator.sweep_executor`: local jobs or Dask behind one interface) and the report
(:mod:`results.sweep_report`: rows, statistics, tables; :mod:`results.sweep_heatmaps`).

Outcomes (``status`` of a row):
    ``ok``        the run finished: final ``|e|``, time to ``|e| < 1e-6`` (None if never), ...
    ``diverged``  the robots drove the load out of the Fly-Crane's workspace: the plant's
                  inverse kinematics failed and it stopped the robots (its error event, at
                  ``diverged_after_s``); the numbers are those of the stopped run.
    ``failed``    anything else (a node that never came up, say), after one retry; the sweep
                  goes on and exits with status 1.

Results, in ``<out>/<sweep-id>/``:
    ``sweep.json``  the axes, the base scenario and every row (one per cell and strategy)
    ``sweep.csv``   the rows
    ``heatmap-<strategy>-<loss model>-hold-<hold>[-predict].png``  final ``|e|`` and the time
                    to ``|e| < 1e-6`` over latency x loss (``-predict``: with delay compensation)
    ``cells/``      each cell's scenario JSON and its runs' folders
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

from skytow.orchestrator.sweep_executor import (STOPPED_ERROR, CellRunner, DaskExecutor, Executor, LocalExecutor,
                                                SweepStopped, default_jobs, release_on_worker, run_on_worker)
from skytow.orchestrator.sweep_plan import (BASE_FILE, GRID_DEFAULTS, JOURNAL_FILE, PLAN_FILE, Cell, Journal,
                                            SweepAxes, SweepOptions, SweepPlan, Task, _base_scenario, _grid,
                                            _new_plan, _resume_plan, plan_tasks, task_key)
from skytow.results.progress import StatusLine
from skytow.results.sweep_heatmaps import heatmaps
from skytow.results.sweep_report import (ROW_KEYS, all_cell_stats, cell_stats, cell_table, grid_table, in_block,
                                         pair_table, quantile, stats_table, stats_text, write_csv)
from skytow.results.writers import write_json
from skytow.system.errors import UsageError
from skytow.system.scenario import COMPENSATIONS, HOLD_POLICIES
from skytow.system.trace import CONVERGED_ERROR

EXIT_FAILED = 1
EXIT_STOPPED = 130


# -- progress ------------------------------------------------------------------------------------
def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60} min {seconds % 60:02d} s" if seconds >= 60 else f"{seconds} s"


class SweepProgress:
    """``sweep: 5/32 runs (16%), 1 min 02 s, 4.8 runs/min, ETA 5 min 20 s; last ...`` on stderr,
    a line a finished run (:class:`results.progress.StatusLine`). ``already`` runs were done
    before (a resumed sweep): they count as done, the rate and the time left are this
    invocation's own."""

    def __init__(self, total: int, *, quiet: bool, already: int = 0):
        self.total, self.already, self.done = total, already, 0
        self.line = StatusLine(quiet=quiet, every_s=0.0)

    def __call__(self, cell: Cell, row: dict) -> None:
        self.done += 1
        elapsed = self.line.elapsed_s()
        left = self.total - self.already - self.done
        eta = elapsed / self.done * left
        done = self.already + self.done
        self.line.show(f"sweep: {done}/{self.total} runs ({100 * done / self.total:.0f}%), "
                       f"{_duration(elapsed)}, {throughput(self.done, elapsed):.1f} runs/min, ETA {_duration(eta)}; "
                       f"last: {row['strategy']} {cell.loss_model} "
                       f"hold={cell.hold} {cell.compensation} latency {cell.latency_ms:g} ms loss {cell.loss:g} "
                       f"seed {cell.seed}: {_brief(row)}", final=left == 0)


def throughput(runs: int, wall_s: float) -> float:
    """Runs per minute."""
    return 60.0 * runs / wall_s if wall_s > 0 else 0.0


def _brief(row: dict) -> str:
    if row["status"] == "diverged":
        return f"DIVERGED after {row['diverged_after_s']:.2f} s"
    if row["status"] != "ok":
        return "FAILED"
    t = row["time_to_1e-6_s"]
    return f"|e| {row['final_error']:.2g}" + (f" at {t:.2f} s" if t is not None else ", never < 1e-6")


# -- the command --------------------------------------------------------------------------------
def _jobs(args: SweepOptions) -> int:
    jobs = args.jobs if args.jobs is not None else default_jobs()
    if jobs < 1:
        raise UsageError(f"--jobs: expected a number of parallel cells >= 1, got {jobs}")
    if args.jobs is not None and args.scheduler:
        raise UsageError("--jobs: with --scheduler the cluster's workers decide how many runs go at once "
                            "(dask worker --nthreads); drop --jobs")
    return jobs


def sweep_command(args: SweepOptions) -> int:
    jobs = _jobs(args)
    resume = args.resume
    plan = _resume_plan(args) if resume else None
    if plan is None:
        axes, base = _grid(args)
    client = None
    if args.scheduler:
        from skytow.orchestrator import dask_backend

        client = dask_backend.connect(args.scheduler)  # no scheduler: an error before anything is written
    try:
        if plan is None:
            plan = _new_plan(args, axes, base)
        return _run_plan(plan, args, jobs=jobs, client=client)
    finally:
        if client is not None:
            client.close()


def _run_plan(plan: SweepPlan, args: SweepOptions, *, jobs: int, client) -> int:
    sweep_dir, base, axes = plan.sweep_dir, plan.base, plan.axes
    quiet = args.json or args.quiet
    tasks = plan_tasks(plan)
    keys = [task.key for task in tasks]
    results = {i: plan.done[key] for i, key in enumerate(keys) if key in plan.done}
    kept = len(results)
    todo = [i for i in range(len(tasks)) if i not in results]
    radius, cells_dir = base.control.radius, sweep_dir / "cells"
    executor: Executor = (
        DaskExecutor(client, args.scheduler, radius=radius, cells_dir=cells_dir, insecure=plan.insecure,
                     sweep_id=sweep_dir.name) if client is not None
        else LocalExecutor(CellRunner(radius=radius, cells_dir=cells_dir, insecure=plan.insecure), jobs))
    backend = executor.describe(len(todo)) if todo else "nothing to run"
    if args.resume and not quiet:
        print(f"sweep: resuming {sweep_dir}: {kept} of {len(tasks)} runs already done, {len(todo)} to run "
              f"({backend})", file=sys.stderr)
    progress = SweepProgress(len(tasks), quiet=quiet, already=kept)
    journal = Journal(sweep_dir / JOURNAL_FILE)

    def on_row(j: int, row: dict) -> None:
        index = todo[j]
        results[index] = row
        journal.add(keys[index], row)
        progress(tasks[index].cell, row)

    def stop_signal(_signum, _frame):
        raise SweepStopped()

    start = time.perf_counter()
    stopped = False
    previous = signal.signal(signal.SIGTERM, stop_signal)
    try:
        if todo:
            executor.run([tasks[i] for i in todo], on_row)
    except (SweepStopped, KeyboardInterrupt):
        stopped = True
    finally:
        signal.signal(signal.SIGTERM, previous)
        journal.close()
        executor.close()
    wall_s = time.perf_counter() - start
    ran = len(results) - kept
    rows = [results[i] for i in sorted(results) if results[i]["error"] != STOPPED_ERROR]
    failed = sum(r["status"] == "failed" for r in rows)
    status = "stopped" if stopped else "failed" if failed else "ok"
    title = f"{base.scenario.name}, N = {base.control.periods} x T = {base.control.period_s * 1e3:g} ms"
    pngs = [str(p) for p in heatmaps(sweep_dir, rows, axes, title=title)]
    rate = throughput(ran, wall_s)
    write_json(sweep_dir / "sweep.json", {
        "sweep_dir": str(sweep_dir), "status": status, "wall_s": wall_s, "jobs": None if client is not None else jobs,
        "backend": executor.backend, "scheduler": args.scheduler,
        "runs_total": len(tasks), "runs_kept": kept, "runs_run": ran, "runs_per_min": rate,
        "scenario": base.to_dict(), "axes": axes.to_dict(), "converged_error": CONVERGED_ERROR,
        "heatmaps": pngs, "cells": all_cell_stats(rows, axes), "rows": rows,
    })
    write_csv(sweep_dir / "sweep.csv", rows)
    if args.json:
        print(json.dumps(rows, allow_nan=False))
    else:
        cost = f"{ran} runs in {_duration(wall_s)}, {rate:.1f} runs/min on {backend}" if ran else "nothing to run"
        kept_text = f"; {kept} runs kept from before" if kept else ""
        _print_human(rows, axes, title=title, sweep_dir=sweep_dir, pngs=pngs, cost=cost + kept_text)
    if stopped:
        print(f"skytow sweep: stopped by a signal; every live run was stopped; the {len(rows)} rows done "
              f"are in {sweep_dir}/sweep.json; finish it with: skytow sweep --resume {sweep_dir}", file=sys.stderr)
        return EXIT_STOPPED
    if failed:
        print(f"skytow sweep: {failed} of {len(rows)} rows failed; see their 'error' in {sweep_dir}/sweep.json "
              f"(skytow sweep --resume {sweep_dir} runs them again)", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _print_human(rows: list[dict], axes: SweepAxes, *, title: str, sweep_dir: Path, pngs: list[str],
                 cost: str) -> None:
    seeds = len(axes.seeds)
    for model, hold, compensation in axes.blocks():
        block = [r for r in rows if in_block(r, (model, hold, compensation))]
        if not block:
            continue
        label = "" if len(axes.compensations) == 1 and compensation == "none" else f", compensation {compensation}"
        print(f"\n{title}, {model} loss, hold = {hold}{label}")
        if seeds == 1:
            print(cell_table(block))
        else:
            print(f"{seeds} seeds per cell: the median and interquartile range; converged: final |e| < 1e-6")
            print(stats_table(block, axes))
        for strategy in axes.strategies:
            print()
            print(grid_table(block, strategy, axes))
    if len(axes.holds) == 2:
        print("\nhold policies side by side (worst seed per cell): time to |e| < 1e-6 (s), final and max |e|")
        print(pair_table([r for r in rows if r.get("compensation", "none") == axes.compensations[0]],
                         axes, "hold", HOLD_POLICIES))
    if len(axes.compensations) == 2:
        print("\ncompensations side by side (worst seed per cell): time to |e| < 1e-6 (s), final and max |e|")
        print(pair_table([r for r in rows if r["hold"] == axes.holds[0]], axes, "compensation", COMPENSATIONS))
    print()
    for png in pngs:
        print(f"heatmap {png}")
    print(f"sweep: {len(rows)} rows ({cost}), results in {sweep_dir}/ (sweep.json, sweep.csv)")


__all__ = ["SweepOptions", "SweepAxes", "Cell", "CellRunner", "Task", "sweep_command", "ROW_KEYS", "cell_stats",
           "quantile", "stats_text", "stats_table", "heatmaps", "Journal", "JOURNAL_FILE", "PLAN_FILE", "BASE_FILE",
           "GRID_DEFAULTS", "release_on_worker", "run_on_worker", "task_key", "_base_scenario"]
