"""A sweep's executor: its runs carried out, one interface (:class:`Executor`) over the
local jobs (:class:`LocalExecutor`: threads of this process, each with its own pool of node
processes) and a Dask cluster (:class:`DaskExecutor`: a task per run on the workers, each
through the same :meth:`CellRunner.run`). Each run is :func:`orchestrator.runs.execute` on the
cell's scenario, and its row is read from the :class:`results.run_result.RunResult` it returns
(:func:`results.sweep_report.row_of`).

Runs go ``jobs`` at a time (default: the CPUs this process may use), each job a thread of
this process with its own pool of node processes (:class:`orchestrator.launch.NodePool`):
one process per node kind serves the job's cells in turn (:mod:`transport.pool`), so a cell
costs no process start, and a node that died in a cell is replaced for the next. Each run has
its own Zenoh session and free port and every node builds its part afresh, so a cell's
numbers do not depend on what ran before it in the same processes; a stopped sweep cancels
the live runs (:meth:`CellRunner.stop`).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Protocol

from skytow.orchestrator.launch import NodePool
from skytow.orchestrator.run import new_run_id
from skytow.orchestrator.runs import ExecuteOptions, Job, execute, prepare_run_dir, secure_of
from skytow.orchestrator.sweep_plan import Cell, Task
from skytow.results.pathcheck import require_feasible
from skytow.results.run_result import RunResult
from skytow.results.sweep_report import row_of
from skytow.system import scenario as scenarios
from skytow.system.scenario import Scenario

CELL_ATTEMPTS = 2
STOPPED_ERROR = "the sweep was stopped"


class SweepStopped(Exception):
    """SIGTERM or Ctrl-C: the live cells were stopped."""


# -- one run --------------------------------------------------------------------------------
class CellRunner:
    """Runs (cell, strategy) pairs, each as ``skytow run --strategy S --json`` would, inside this
    process on the node processes of the calling thread's :class:`NodePool` (a pool per job:
    each serves cell after cell, and one that died is replaced); :meth:`stop` ends every live
    one, :meth:`close` stops the pools' processes."""

    def __init__(self, *, radius: float, cells_dir: Path, insecure: bool = False):
        self.radius, self.cells_dir = radius, cells_dir
        # Every cell's run authenticates and enforces access rules, as skytow run does, unless this.
        self.insecure = insecure
        self.lock = threading.Lock()
        self.cancel = threading.Event()
        self.local = threading.local()
        self.pools: list[NodePool] = []
        self.stopped = False

    def _pool(self) -> NodePool:
        """The calling thread's (job's) node processes."""
        pool = getattr(self.local, "pool", None)
        if pool is None:
            pool = self.local.pool = NodePool()
            with self.lock:
                self.pools.append(pool)
        return pool

    def close(self) -> None:
        """Stop every pool's node processes (the jobs are done)."""
        with self.lock:
            pools, self.pools = self.pools, []
        for pool in pools:
            pool.close()

    def run(self, cell: Cell, strategy: str, scenario: Scenario, source: Path) -> dict:
        """The row of one strategy in one cell (its ``scenario``, recorded at ``source``);
        whatever goes wrong, a row with the reason."""
        try:
            return self._run(cell, strategy, scenario, source)
        except Exception as error:  # noqa: BLE001 - one broken run must not end the sweep
            return row_of(cell, strategy, None, radius=self.radius, run_dir=None,
                        error=f"{type(error).__name__}: {error}")

    def _run(self, cell: Cell, strategy: str, scenario: Scenario, source: Path) -> dict:
        """The row of one strategy in one cell, after up to :data:`CELL_ATTEMPTS` tries."""
        error = "not started"
        out = self.cells_dir / f"{cell.label}-{strategy}"
        for _attempt in range(CELL_ATTEMPTS):
            result, error = self._attempt(scenario, source, strategy, out)
            if result is not None:
                return row_of(cell, strategy, result.strategy(strategy), radius=self.radius,
                            run_dir=result.to_dict()["run_dir"], error=None)
            if self.stopped:
                break
        return row_of(cell, strategy, None, radius=self.radius, run_dir=None, error=error)

    def _attempt(self, scenario: Scenario, source: Path, strategy: str, out: Path) -> tuple[RunResult | None, str]:
        """One run of the cell's scenario as it is (no file read back): ``execute`` in this thread."""
        if self.stopped:
            return None, STOPPED_ERROR
        require_feasible(scenario, source=str(source))
        run_dir = Path(out) / new_run_id(Path(source).stem)
        prepare_run_dir(run_dir)
        options = ExecuteOptions(run_dir=run_dir, sources=(str(source),), secure=secure_of(insecure=self.insecure))
        # Every step of the run is bounded (a node that stops answering fails it): no cell hangs.
        result = execute(scenario, (strategy,), options, Job(self._pool(), self.cancel, warn=False))
        if self.stopped:
            return None, STOPPED_ERROR
        if result.status not in ("ok", "diverged"):  # a diverged run is a result (its row says so)
            return None, result.error
        return result, ""

    def stop(self) -> None:
        with self.lock:
            self.stopped = True
        self.cancel.set()


# -- one run on a Dask worker ---------------------------------------------------------------------
# One CellRunner per worker process and sweep, so that whatever a runner keeps between runs
# (a pool of node processes, say) is kept across the tasks a worker takes.
_WORKER_RUNNERS: dict[tuple, CellRunner] = {}
_WORKER_RUNNERS_LOCK = threading.Lock()


def task_payload(cell: Cell, strategy: str, scenario: Scenario, source: Path, *, radius: float, cells_dir: Path,
                 insecure: bool) -> dict:
    """Everything a Dask worker needs for one run, as plain data (absolute paths; the cell's
    scenario as its JSON, the one crossing of a process boundary)."""
    return {"cell": asdict(cell), "strategy": strategy, "scenario_path": str(Path(source).resolve()),
            "scenario_json": scenario.to_json(), "radius": radius,
            "cells_dir": str(Path(cells_dir).resolve()), "insecure": insecure}


def run_on_worker(payload: dict) -> dict:
    """The Dask task: one run on this worker through :meth:`CellRunner.run` (the same seam as
    the local pool), its row back; it never raises for a failed run."""
    path = Path(payload["scenario_path"])
    scenario = scenarios.from_json(payload["scenario_json"], source=str(path))
    key = (payload["radius"], payload["cells_dir"], payload["insecure"])
    with _WORKER_RUNNERS_LOCK:
        runner = _WORKER_RUNNERS.get(key)
        if runner is None:
            runner = _WORKER_RUNNERS[key] = CellRunner(radius=payload["radius"], cells_dir=Path(payload["cells_dir"]),
                                                       insecure=payload["insecure"])
    return runner.run(Cell(**payload["cell"]), payload["strategy"], scenario, path)


def release_on_worker(cells_dir: str) -> int:
    """Run on every worker when a sweep ends: stop the node processes its runs kept on this
    worker (the runners of the sweep whose cells are in ``cells_dir``); how many runners."""
    with _WORKER_RUNNERS_LOCK:
        runners = [_WORKER_RUNNERS.pop(key) for key in [key for key in _WORKER_RUNNERS if key[1] == cells_dir]]
    for runner in runners:
        runner.close()
    return len(runners)


# -- the executors ---------------------------------------------------------------------------------
def default_jobs() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def run_cells(runner: CellRunner, tasks: list[Task], *, jobs: int,
              on_row) -> None:
    """Every (cell, strategy) on this machine, ``jobs`` at a time, each row handed to
    ``on_row(index, row)`` as it finishes. SIGTERM or Ctrl-C stops every live run and raises
    :class:`SweepStopped` (the rows of the stopped runs are not handed on)."""
    pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="sweep-run")
    try:
        futures = {pool.submit(runner.run, *task): i for i, task in enumerate(tasks)}
        for future in as_completed(futures):
            on_row(futures[future], future.result())
    except (SweepStopped, KeyboardInterrupt):
        runner.stop()
        raise SweepStopped() from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


class Executor(Protocol):
    """Carries out a sweep's runs: :meth:`run` hands each row to ``on_row(index, row)`` (the
    index in ``tasks``) as the run finishes, and raises :class:`SweepStopped` (or
    KeyboardInterrupt) when stopped; :meth:`close` releases what the runs kept (node processes)."""

    backend: str  # "local" or "dask" (sweep.json)

    def describe(self, runs: int) -> str: ...

    def run(self, tasks: list[Task], on_row: Callable[[int, dict], None]) -> None: ...

    def close(self) -> None: ...


class LocalExecutor:
    """``jobs`` threads of this process, each a job with its own node processes (:class:`CellRunner`)."""

    backend = "local"

    def __init__(self, runner: CellRunner, jobs: int):
        self.runner, self.jobs = runner, jobs

    def describe(self, runs: int) -> str:
        return f"{min(self.jobs, runs)} local jobs"

    def run(self, tasks: list[Task], on_row: Callable[[int, dict], None]) -> None:
        run_cells(self.runner, tasks, jobs=min(self.jobs, len(tasks)), on_row=on_row)

    def close(self) -> None:
        self.runner.close()  # the jobs' node processes


class DaskExecutor:
    """A task per run on the Dask cluster of ``client`` (:func:`run_on_worker`), the workers'
    node processes released when the runs are done."""

    backend = "dask"

    def __init__(self, client, scheduler: str, *, radius: float, cells_dir: Path, insecure: bool, sweep_id: str):
        self.client, self.scheduler, self.sweep_id = client, scheduler, sweep_id
        self.radius, self.cells_dir, self.insecure = radius, cells_dir, insecure

    def describe(self, runs: int) -> str:
        return f"Dask {self.scheduler}"

    def run(self, tasks: list[Task], on_row: Callable[[int, dict], None]) -> None:
        from skytow.orchestrator import dask_backend

        payloads = [task_payload(*task, radius=self.radius, cells_dir=self.cells_dir, insecure=self.insecure)
                    for task in tasks]

        def failed_row(j: int, reason: str) -> dict:
            return row_of(tasks[j].cell, tasks[j].strategy, None, radius=self.radius, run_dir=None, error=reason)

        try:
            dask_backend.run_dask(self.client, run_on_worker, [task.key for task in tasks], payloads, on_row=on_row,
                                  failed_row=failed_row, sweep_id=self.sweep_id)
        finally:
            dask_backend.on_every_worker(self.client, release_on_worker, str(Path(self.cells_dir).resolve()))

    def close(self) -> None:
        pass  # the client is the command's (it connected before anything was written)
