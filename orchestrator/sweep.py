"""``skytow sweep``: the strategies across a grid of network impairments, every cell a real run.

A *cell* is one ``(latency_ms, loss, loss_model, hold, compensation, seed)``; each strategy of a cell is one
``skytow run --strategy S --json`` in sim time on the cell's resolved scenario (the
offline ``mu`` is designed once for the whole sweep and written into every cell's scenario, so
no run re-estimates it). The strategies of a cell share its network seed, and every loss and
delay draw is a pure function of ``(seed, link, seq)`` (:mod:`transport.link`), so both meet
the same network realisation: the same measurements lost, each delayed by the same amount.

Runs go ``jobs`` at a time (default: the CPUs this process may use), each job a thread of
this process with its own pool of node processes (:class:`orchestrator.launch.NodePool`):
one process per node kind serves the job's cells in turn (:mod:`transport.pool`), so a cell
costs no process start, and a node that died in a cell is replaced for the next. Each run has
its own Zenoh session and free port and every node builds its part afresh, so a cell's
numbers do not depend on what ran before it in the same processes; a stopped sweep cancels
the live runs (:meth:`CellRunner.stop`). Every run leaves the same ``runs/<id>/`` folder as
``skytow run`` (traces, logs, comparison plot) for a closer look at any cell.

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
import math
import os
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

from skytow.system import build
from skytow.orchestrator.launch import NodePool
from skytow.results.progress import Progress, StatusLine
from skytow.results.report import fmt, text_table
from skytow.system import scenario as scenarios
from skytow.orchestrator.options import SWEEP_FLAGS, LengthAndOutput, overrides_of
from skytow.orchestrator.run import new_run_id
from skytow.orchestrator.runs import ExecuteOptions, Job, execute, prepare_run_dir, secure_of
from skytow.results.pathcheck import require_feasible
from skytow.results.run_result import RunResult, StrategyReport
from skytow.system.errors import UsageError
from skytow.system.scenario import COMPENSATIONS, HOLD_POLICIES, LOSS_MODELS, Scenario, ScenarioError
from skytow.system.trace import CONVERGED_ERROR
from skytow.results import writers
from skytow.results.writers import write_json
from skytow.transport.link import LinkConfigError, LinkModel

DEFAULT_SCENARIO = scenarios.DEFAULT_SCENARIO
CELL_ATTEMPTS = 2
EXIT_FAILED = 1
EXIT_STOPPED = 130
STOPPED_ERROR = "the sweep was stopped"
# The columns of sweep.csv, and the keys every row of --json has (in this order).
ROW_KEYS = (
    "strategy", "latency_ms", "loss", "loss_model", "hold", "compensation", "seed", "status",
    "error_0", "final_error", "time_to_1e-6_s", "max_error", "left_ball", "outside_radius", "converged",
    "sent", "lost", "late", "duplicated", "commands_lost", "commands_applied", "watchdog_stops",
    "fallback_commands", "delay_budget_ms", "late_inputs", "filled_in", "diverged_after_s", "wall_s", "run_dir",
    "error",
)


# What the grid options of the command line default to. They are None on the command line
# itself, so that --resume (which takes its grid from the sweep folder) can refuse them.
GRID_DEFAULTS = {"latency_ms": "0,5,10,20", "loss": "0,0.1,0.3,0.5", "loss_model": "bernoulli", "hold": "period",
                 "compensation": "none", "strategy": "both", "seeds": 1}
# Options that shape the runs' scenario: also refused with --resume.
SCENARIO_OPTIONS = {"scenario": "SCENARIO", "periods": "--periods", "period": "--period", "plant": "--plant",
                    "delay_budget_ms": "--delay-budget-ms"}
# A sweep folder: the plan (what to run), the base scenario, and the journal (a line per run done).
PLAN_FILE, BASE_FILE, JOURNAL_FILE = "plan.json", "base-scenario.json", "rows.jsonl"


class SweepStopped(Exception):
    """SIGTERM or Ctrl-C: the live cells were stopped."""


# -- the axes --------------------------------------------------------------------------------
def _numbers(option: str, text: str, *, low: float, high: float, what: str) -> tuple[float, ...]:
    values = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            raise UsageError(f"{option}: expected comma-separated {what}, got {part.strip()!r} in {text!r} "
                                f"(for example {option} 0,0.1,0.3)") from None
        if not (math.isfinite(value) and low <= value <= high):
            raise UsageError(f"{option}: expected {what}, got {value:g} in {text!r}")
        values.append(value)
    if len(set(values)) != len(values):
        raise UsageError(f"{option}: a value is given twice in {text!r}; give each once")
    return tuple(values)


def _choices(option: str, text: str, known: tuple[str, ...]) -> tuple[str, ...]:
    values = tuple(part.strip() for part in text.split(","))
    for value in values:
        if value not in known:
            raise UsageError(f"{option}: expected one or more of {', '.join(known)} (comma-separated), "
                                f"got {value!r}")
    if len(set(values)) != len(values):
        raise UsageError(f"{option}: a value is given twice in {text!r}; give each once")
    return values


@dataclass(frozen=True)
class SweepOptions(LengthAndOutput):
    """What ``skytow sweep`` was asked; the axes are comma-separated texts, checked by
    :meth:`SweepAxes.from_args`."""

    scenario: str | None = None
    # The grid: None takes GRID_DEFAULTS (so that --resume can tell what was given).
    latency_ms: str | None = None
    loss: str | None = None
    loss_model: str | None = None
    hold: str | None = None
    compensation: str | None = None
    delay_budget_ms: float | None = None
    strategy: str | None = None
    seeds: int | None = None
    jobs: int | None = None
    scheduler: str | None = None
    resume: str | None = None
    insecure: bool = False


@dataclass(frozen=True)
class SweepAxes:
    """What a sweep varies. Every cell is one element of the product; rows are per strategy."""

    latencies_ms: tuple[float, ...]
    losses: tuple[float, ...]
    loss_models: tuple[str, ...]
    holds: tuple[str, ...]
    seeds: tuple[int, ...]
    strategies: tuple[str, ...]
    compensations: tuple[str, ...] = ("none",)
    delay_budget_ms: float | None = None

    @classmethod
    def from_args(cls, args: SweepOptions) -> "SweepAxes":
        """The axes from the command line (:data:`GRID_DEFAULTS` for those not given); a bad
        value raises :class:`UsageError`."""
        given = {key: getattr(args, key, None) for key in GRID_DEFAULTS}
        grid = {key: default if given[key] is None else given[key] for key, default in GRID_DEFAULTS.items()}
        if grid["seeds"] < 1:
            raise UsageError(f"--seeds: expected a number of seeds >= 1, got {grid['seeds']}")
        strategies = ("offline", "online") if grid["strategy"] == "both" else (grid["strategy"],)
        return cls(
            latencies_ms=_numbers("--latency-ms", grid["latency_ms"], low=0.0, high=math.inf,
                                  what="latencies in ms (numbers >= 0)"),
            losses=_numbers("--loss", grid["loss"], low=0.0, high=1.0, what="loss probabilities in [0, 1]"),
            loss_models=_choices("--loss-model", grid["loss_model"], LOSS_MODELS),
            holds=_choices("--hold", grid["hold"], HOLD_POLICIES),
            seeds=tuple(range(grid["seeds"])), strategies=strategies,
            compensations=_choices("--compensation", grid["compensation"], COMPENSATIONS),
            delay_budget_ms=_budget(args.delay_budget_ms),
        )

    @classmethod
    def from_dict(cls, data: dict) -> "SweepAxes":
        """The axes as :meth:`to_dict` wrote them (a sweep's ``plan.json`` or ``sweep.json``)."""
        return cls(latencies_ms=tuple(float(x) for x in data["latency_ms"]),
                   losses=tuple(float(x) for x in data["loss"]), loss_models=tuple(data["loss_model"]),
                   holds=tuple(data["hold"]), seeds=tuple(int(x) for x in data["seed"]),
                   strategies=tuple(data["strategy"]), compensations=tuple(data.get("compensation", ["none"])),
                   delay_budget_ms=data.get("delay_budget_ms"))

    def cells(self) -> list["Cell"]:
        return [Cell(latency, loss, model, hold, seed, compensation, self.delay_budget_ms)
                for model in self.loss_models for hold in self.holds for compensation in self.compensations
                for seed in self.seeds for latency in self.latencies_ms for loss in self.losses]

    def blocks(self) -> list[tuple[str, str, str]]:
        """The (loss model, hold, compensation) blocks a sweep prints and plots, in order."""
        return [(model, hold, compensation) for model in self.loss_models for hold in self.holds
                for compensation in self.compensations]

    def to_dict(self) -> dict:
        return {"latency_ms": list(self.latencies_ms), "loss": list(self.losses),
                "loss_model": list(self.loss_models), "hold": list(self.holds),
                "compensation": list(self.compensations), "delay_budget_ms": self.delay_budget_ms,
                "seed": list(self.seeds), "strategy": list(self.strategies)}


def _budget(value: float | None) -> float | None:
    if value is not None and not (math.isfinite(value) and value >= 0):
        raise UsageError(f"--delay-budget-ms: expected a number of ms >= 0, got {value!r}")
    return value


def in_block(row: dict, block: tuple[str, str, str]) -> bool:
    return (row["loss_model"], row["hold"], row.get("compensation", "none")) == block


@dataclass(frozen=True)
class Cell:
    latency_ms: float
    loss: float
    loss_model: str
    hold: str
    seed: int
    compensation: str = "none"
    delay_budget_ms: float | None = None

    @property
    def label(self) -> str:
        model = "ge" if self.loss_model == "gilbert-elliott" else "bern"
        compensation = "" if self.compensation == "none" else f"-{self.compensation}"
        return f"{model}-{self.hold}{compensation}-lat{self.latency_ms:g}-loss{self.loss:g}-seed{self.seed}"

    def overrides(self) -> dict:
        control = {"hold": self.hold, "compensation": self.compensation}
        if self.delay_budget_ms is not None:
            control["delay_budget_ms"] = self.delay_budget_ms
        return {"network": {"latency_ms": self.latency_ms, "loss": self.loss, "loss_model": self.loss_model,
                            "seed": self.seed},
                "control": control}


def cell_scenario(base: Scenario, cell: Cell) -> Scenario:
    """The cell's scenario, checked down to its link model before anything starts."""
    try:
        scenario = scenarios.with_overrides(base, cell.overrides())
        LinkModel(build.wireless_link(scenario), scenario.network.seed, "measurement")
    except (ScenarioError, LinkConfigError) as error:
        raise UsageError(f"cell latency {cell.latency_ms:g} ms, loss {cell.loss:g}, {cell.loss_model}: "
                            f"{error}") from None
    return scenario


# -- one run --------------------------------------------------------------------------------
def _row(cell: Cell, strategy: str, report: StrategyReport | None, *, radius: float, run_dir: str | None,
         error: str | None) -> dict:
    """One row from a strategy's report in its run's :class:`RunResult`."""
    row = dict.fromkeys(ROW_KEYS)
    row.update(strategy=strategy, latency_ms=cell.latency_ms, loss=cell.loss, loss_model=cell.loss_model,
               hold=cell.hold, compensation=cell.compensation, seed=cell.seed, run_dir=run_dir,
               status="failed" if report is None else "ok",
               error=error)
    if report is None:
        return row
    # The plant's only error event: the cables could not follow the robots (inverse kinematics
    # failed), so it stopped them. The load has left the workspace: the run diverged.
    failure = next((e for e in report.events if e["node"] == "plant" and e["level"] == "error"), None)
    if failure is not None:
        row.update(status="diverged", diverged_after_s=failure["t_s"], error=failure["text"])
    samples, planner = report.samples, report.planner_commands
    agents = list(report.agents.values())
    row.update({
        "error_0": report.error_norm[0], "final_error": report.final_error,
        "time_to_1e-6_s": report.time_to_converge_s, "max_error": report.max_error,
        "left_ball": report.left_ball, "outside_radius": report.max_error > radius,
        "converged": report.converged, "sent": samples.sent, "lost": samples.lost,
        "late": samples.late, "duplicated": samples.duplicated,
        "commands_lost": planner.lost if planner else None,
        "commands_applied": report.commands_applied,
        "watchdog_stops": sum(a.get("watchdog_stops", 0) for a in agents),
        "fallback_commands": sum(a.get("fallback_commands", 0) for a in agents),
        "wall_s": report.wall_s,
    })
    compensation = report.compensation
    if compensation:
        row.update(delay_budget_ms=compensation["delay_budget_ms"], late_inputs=compensation["late"],
                   filled_in=compensation["filled_in"])
    return row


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
            return _row(cell, strategy, None, radius=self.radius, run_dir=None,
                        error=f"{type(error).__name__}: {error}")

    def _run(self, cell: Cell, strategy: str, scenario: Scenario, source: Path) -> dict:
        """The row of one strategy in one cell, after up to :data:`CELL_ATTEMPTS` tries."""
        error = "not started"
        out = self.cells_dir / f"{cell.label}-{strategy}"
        for _attempt in range(CELL_ATTEMPTS):
            result, error = self._attempt(scenario, source, strategy, out)
            if result is not None:
                return _row(cell, strategy, result.strategy(strategy), radius=self.radius,
                            run_dir=result.to_dict()["run_dir"], error=None)
            if self.stopped:
                break
        return _row(cell, strategy, None, radius=self.radius, run_dir=None, error=error)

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


# -- the grid -----------------------------------------------------------------------------------
def default_jobs() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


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


def run_cells(runner: CellRunner, tasks: list[tuple[Cell, str, Scenario, Path]], *, jobs: int,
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


class Journal:
    """``rows.jsonl`` in the sweep folder: one line per finished run, ``{"task": key, "row": row}``,
    written and flushed to disk the moment the run's row comes back, whichever backend ran
    it. ``--resume`` keeps the runs it finds here (a line torn by a crash is ignored)."""

    def __init__(self, path: Path):
        self.path = path
        self.handle = open(path, "a", encoding="utf-8")

    def add(self, key: str, row: dict) -> None:
        self.handle.write(json.dumps({"task": key, "row": row}, allow_nan=False) + "\n")
        self.handle.flush()
        os.fsync(self.handle.fileno())

    def close(self) -> None:
        self.handle.close()

    @staticmethod
    def read(path: Path) -> dict[str, dict]:
        """The last row of each task in the journal (none if there is no journal)."""
        rows: dict[str, dict] = {}
        if not path.is_file():
            return rows
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                entry = json.loads(line)
                rows[entry["task"]] = entry["row"]
            except (json.JSONDecodeError, KeyError, TypeError):
                continue  # the line a crash cut short
        return rows


def task_key(cell: Cell, strategy: str) -> str:
    """A run's name in the sweep folder (its run folder is ``cells/<key>/``)."""
    return f"{cell.label}-{strategy}"


# -- outputs ------------------------------------------------------------------------------------
def write_csv(path: Path, rows: list[dict]) -> None:
    writers.write_rows_csv(path, rows, ROW_KEYS)




def cell_table(rows: list[dict]) -> str:
    """One line per row: what ``skytow sweep`` prints for a (loss model, hold) block."""
    header = ["strategy", "latency", "loss", "seed", "final |e|", "t(|e|<1e-6)", "max |e|", "left ball",
              "converged", "lost/sent", "late", "stops"]
    lines = []
    for row in rows:
        if row["status"] == "failed":
            lines.append([row["strategy"], f"{row['latency_ms']:g} ms", f"{row['loss']:g}", str(row["seed"]),
                          "FAILED", "-", "-", "-", "-", "-", "-", "-"])
            continue
        diverged = row["status"] == "diverged"
        lines.append([row["strategy"], f"{row['latency_ms']:g} ms", f"{row['loss']:g}", str(row["seed"]),
                      f"DIVERGED {row['diverged_after_s']:.2f} s" if diverged else f"{row['final_error']:.3g}",
                      fmt(row["time_to_1e-6_s"], ".2f") + ("" if row["time_to_1e-6_s"] is None else " s"),
                      f"{row['max_error']:.3g}",
                      "yes" if row["left_ball"] else "no", "yes" if row["converged"] else "no",
                      f"{row['lost']}/{row['sent']}", str(row["late"]), str(row["watchdog_stops"])])
    return text_table(header, lines)


def grid_table(rows: list[dict], strategy: str, axes: SweepAxes) -> str:
    """Latency down, loss across: the time to ``|e| < 1e-6``, else ``never (|e|)``; of the one
    seed, or with several the median [q25, q75] and how many converged (:func:`stats_text`)."""
    what = "t(|e|<1e-6)" if len(axes.seeds) == 1 else "median t(|e|<1e-6) [IQR] converged"
    header = [f"{strategy}: {what}"] + [f"loss {p:g}" for p in axes.losses]
    lines = []
    for latency in axes.latencies_ms:
        line = [f"latency {latency:g} ms"]
        for loss in axes.losses:
            cell = [r for r in rows if r["strategy"] == strategy and r["latency_ms"] == latency and r["loss"] == loss]
            line.append(stats_text(cell_stats(cell)) if len(cell) > 1 else _grid_text(cell))
        lines.append(line)
    return text_table(header, lines)


def _grid_text(cell_rows: list[dict]) -> str:
    if not cell_rows or any(r["status"] == "failed" for r in cell_rows):
        return "FAILED"
    worst = _worst(cell_rows)
    if worst["status"] == "diverged":
        return f"DIVERGED ({worst['diverged_after_s']:.2f} s)"
    if worst["time_to_1e-6_s"] is None:
        return f"never ({worst['final_error']:.1e})"
    return f"{worst['time_to_1e-6_s']:.2f} s"


def _worst(cell_rows: list[dict]) -> dict:
    """The seed that did worst: diverged, then never converged, then slow; then final ``|e|``."""
    return max(cell_rows, key=_badness)


def _badness(row: dict) -> tuple:
    diverged = row["status"] == "diverged"
    never = diverged or row["time_to_1e-6_s"] is None
    return (diverged, never, 0.0 if never else row["time_to_1e-6_s"],
            -row["diverged_after_s"] if diverged else row["final_error"])


def pair_table(rows: list[dict], axes: SweepAxes, axis: str, values: tuple[str, str]) -> str:
    """The two values of ``axis`` (``hold``: period, last; ``compensation``: none, predict)
    side by side, cell by cell (worst seed), per loss model and strategy."""
    a, b = values
    header = ["loss model", "strategy", "latency", "loss", f"t {a}", f"t {b}", f"final {a}", f"final {b}",
              f"max {a}", f"max {b}", "better"]
    lines = []
    for model in axes.loss_models:
        for strategy in axes.strategies:
            for latency in axes.latencies_ms:
                for loss in axes.losses:
                    pair = {}
                    for value in values:
                        cell = [r for r in rows if (r["loss_model"], r["strategy"], r["latency_ms"], r["loss"],
                                                    r.get(axis, "none")) == (model, strategy, latency, loss, value)]
                        if not cell or any(r["status"] == "failed" for r in cell):
                            break
                        pair[value] = _worst(cell)
                    if len(pair) != 2:
                        continue
                    p, q = pair[a], pair[b]
                    lines.append([model, strategy, f"{latency:g} ms", f"{loss:g}",
                                  fmt(p["time_to_1e-6_s"], ".2f"), fmt(q["time_to_1e-6_s"], ".2f"),
                                  _final_text(p), _final_text(q), _max_text(p), _max_text(q), _faster(p, q, values)])
    return text_table(header, lines) if lines else ""


def _final_text(row: dict) -> str:
    return "diverged" if row["status"] == "diverged" else f"{row['final_error']:.2g}"


def _max_text(row: dict) -> str:
    return f"{row['max_error']:.3g}"


# Final errors closer than this (relative) count as a tie when neither reached 1e-6 sooner.
TIE_RELATIVE = 0.05
# Final errors both below this are rounding (|q^r| is about 1.9): a tie whatever their ratio.
ROUNDING_ERROR = 1e-12


def _faster(first: dict, second: dict, names: tuple[str, str] = HOLD_POLICIES) -> str:
    """Which of the pair did better: sooner below 1e-6 (or not diverged, or converged at all),
    else a clearly smaller final ``|e|``."""
    a, b = _badness(first), _badness(second)
    if a[:3] == b[:3]:
        rounding = max(a[3], b[3]) < ROUNDING_ERROR  # both at the reference to float precision
        if a[0] or rounding or abs(a[3] - b[3]) <= TIE_RELATIVE * max(abs(a[3]), abs(b[3])):
            return "same"
    return names[0] if a < b else names[1]


# -- seeds as statistics -------------------------------------------------------------------------
# The spread of a cell over its seeds: the interquartile range, q25 and q75 (numpy's default,
# linear, definition of a quantile). A run that never reached 1e-6 counts as an infinite time,
# and a diverged one as an infinite time and an infinite final |e|, so the median says "never"
# or "diverged" exactly when more than half the seeds did.
SPREAD_QUANTILES = (0.25, 0.5, 0.75)


def quantile(values: list[float], q: float) -> float:
    """The ``q`` quantile of ``values`` (``numpy.quantile``'s linear rule), where ``inf`` may
    appear: interpolating towards an ``inf`` neighbour is ``inf``, landing on a finite one is not."""
    ordered = sorted(values)
    if not ordered:
        raise ValueError("quantile of no values")
    position = q * (len(ordered) - 1)
    low = math.floor(position)
    fraction = position - low
    if fraction == 0.0 or low + 1 >= len(ordered):
        return ordered[low]
    a, b = ordered[low], ordered[low + 1]
    if math.isinf(b):
        return b
    return a + (b - a) * fraction


def _time_value(row: dict) -> float:
    if row["status"] == "diverged" or row["time_to_1e-6_s"] is None:
        return math.inf
    return row["time_to_1e-6_s"]


def _final_value(row: dict) -> float:
    return math.inf if row["status"] == "diverged" else row["final_error"]


def _finite(value: float) -> float | None:
    return None if math.isinf(value) else value


def cell_stats(cell_rows: list[dict]) -> dict:
    """One cell's seeds as statistics: the median and quartiles of the time to ``|e| < 1e-6``
    and of the final ``|e|`` (``None``: never, or diverged), the fractions that converged
    (final ``|e| < 1e-6``) and diverged, how many failed, and the worst seed's row."""
    runs = [r for r in cell_rows if r["status"] != "failed"]
    first = cell_rows[0]
    stats = {key: first[key] for key in ("strategy", "latency_ms", "loss", "loss_model", "hold", "compensation")}
    stats.update(seeds=len(cell_rows), failed=len(cell_rows) - len(runs))
    if not runs:
        return stats | {"runs": 0}
    times, finals = [_time_value(r) for r in runs], [_final_value(r) for r in runs]
    t25, t50, t75 = (_finite(quantile(times, q)) for q in SPREAD_QUANTILES)
    f25, f50, f75 = (_finite(quantile(finals, q)) for q in SPREAD_QUANTILES)
    worst = _worst(runs)
    return stats | {
        "runs": len(runs), "time_median_s": t50, "time_q25_s": t25, "time_q75_s": t75,
        "final_median": f50, "final_q25": f25, "final_q75": f75,
        "converged_fraction": sum(bool(r["converged"]) and r["status"] != "diverged" for r in runs) / len(runs),
        "diverged_fraction": sum(r["status"] == "diverged" for r in runs) / len(runs),
        "reached_fraction": sum(not math.isinf(t) for t in times) / len(runs),
        "worst_seed": worst["seed"], "worst": _grid_text([worst]),
    }


def all_cell_stats(rows: list[dict], axes: "SweepAxes") -> list[dict]:
    """:func:`cell_stats` of every (strategy, cell) of the grid that has rows, in the grid's order."""
    out = []
    for model, hold, compensation in axes.blocks():
        for strategy in axes.strategies:
            for latency in axes.latencies_ms:
                for loss in axes.losses:
                    cell = [r for r in rows if r["strategy"] == strategy and r["latency_ms"] == latency
                            and r["loss"] == loss and in_block(r, (model, hold, compensation))]
                    if cell:
                        out.append(cell_stats(cell))
    return out


def _seconds(value: float | None) -> str:
    return "never" if value is None else f"{value:.2f}"


def _error(value: float | None) -> str:
    return "diverged" if value is None else f"{value:.1e}"


def _fraction(value: float, runs: int) -> str:
    return f"{round(value * runs)}/{runs}"


def stats_text(stats: dict) -> str:
    """What a grid cell says with several seeds: the median time to ``1e-6`` and its IQR, or
    ``never`` / ``DIVERGED`` with the median final ``|e|``; then how many converged."""
    if not stats["runs"] or stats["failed"]:
        return "FAILED" if not stats["runs"] else f"{stats['failed']} FAILED"
    runs = stats["runs"]
    if stats["time_median_s"] is not None:
        text = (f"{stats['time_median_s']:.2f} s [{stats['time_q25_s']:.2f}, {_seconds(stats['time_q75_s'])}]")
    elif stats["final_median"] is None:
        text = f"DIVERGED ({_fraction(stats['diverged_fraction'], runs)})"
    else:
        text = f"never ({stats['final_median']:.1e})"
    return f"{text} {_fraction(stats['converged_fraction'], runs)}"


def stats_table(rows: list[dict], axes: "SweepAxes") -> str:
    """One line per (strategy, cell) of a block, over its seeds: the median and IQR of the time
    to ``|e| < 1e-6`` and of the final ``|e|``, the converged and diverged fractions, the worst seed."""
    header = ["strategy", "latency", "loss", "seeds", "t(|e|<1e-6) median", "t IQR", "final |e| median",
              "final IQR", "converged", "diverged", "worst seed"]
    lines = []
    for stats in all_cell_stats(rows, axes):
        head = [stats["strategy"], f"{stats['latency_ms']:g} ms", f"{stats['loss']:g}", str(stats["seeds"])]
        if not stats["runs"]:
            lines.append(head + ["FAILED"] + ["-"] * 6)
            continue
        runs = stats["runs"]
        lines.append(head + [
            _seconds(stats["time_median_s"]) + ("" if stats["time_median_s"] is None else " s"),
            f"{_seconds(stats['time_q25_s'])}-{_seconds(stats['time_q75_s'])}",
            _error(stats["final_median"]), f"{_error(stats['final_q25'])}-{_error(stats['final_q75'])}",
            _fraction(stats["converged_fraction"], runs), _fraction(stats["diverged_fraction"], runs),
            f"{stats['worst_seed']}: {stats['worst']}" + (f" ({stats['failed']} failed)" if stats["failed"] else ""),
        ])
    return text_table(header, lines)


# -- the heatmaps -------------------------------------------------------------------------------
def heatmaps(sweep_dir: Path, rows: list[dict], axes: SweepAxes, *, title: str) -> list[Path]:
    """One PNG per (strategy, loss model, hold, compensation), colour scales shared so they compare."""
    ok = [r for r in rows if r["status"] == "ok"]
    if not any(r["status"] != "failed" for r in rows):
        return []
    finals = [r["final_error"] for r in ok] or [1e-16, 1.0]
    error_range = (max(min(finals), 1e-16), max(max(finals), 1e-15))
    times = [r["time_to_1e-6_s"] for r in ok if r["time_to_1e-6_s"] is not None]
    time_range = (min(times, default=0.0), max(times, default=1.0))
    paths = []
    for strategy in axes.strategies:
        for model, hold, compensation in axes.blocks():
            block = [r for r in rows if r["strategy"] == strategy and in_block(r, (model, hold, compensation))]
            suffix, label = ("", "") if compensation == "none" else (f"-{compensation}", f", compensation {compensation}")
            path = sweep_dir / f"heatmap-{strategy}-{model}-hold-{hold}{suffix}.png"
            _heatmap(path, block, axes, error_range=error_range, time_range=time_range,
                     title=f"{title}: {strategy}, {model} loss, hold = {hold}{label}")
            paths.append(path)
    return paths


def _grid_values(block: list[dict], axes: SweepAxes):
    import numpy as np

    final = np.full((len(axes.latencies_ms), len(axes.losses)), np.nan)
    reach = np.full_like(final, np.nan)
    words = np.full(final.shape, "failed", dtype=object)  # what each cell says, panel by panel
    times = np.full(final.shape, "failed", dtype=object)
    for i, latency in enumerate(axes.latencies_ms):
        for j, loss in enumerate(axes.losses):
            cell = [r for r in block if r["latency_ms"] == latency and r["loss"] == loss]
            if not cell or any(r["status"] == "failed" for r in cell):
                continue
            if len(cell) > 1:
                _median_values(cell_stats(cell), (i, j), final, reach, words, times)
                continue
            worst = _worst(cell)
            if worst["status"] == "diverged":
                words[i, j] = times[i, j] = f"diverged\nafter {worst['diverged_after_s']:.2f} s"
                continue
            final[i, j] = max(worst["final_error"], 1e-16)
            words[i, j] = f"{final[i, j]:.1e}"
            if worst["time_to_1e-6_s"] is None:
                times[i, j] = "never"
            else:
                reach[i, j] = worst["time_to_1e-6_s"]
                times[i, j] = f"{reach[i, j]:.2f} s"
    return final, reach, words, times


# Inches of heatmap per latency row: one seed's one line, or a median with its IQR.
HEATMAP_ROW_IN, HEATMAP_SEEDS_ROW_IN = 0.9, 1.3


def _median_values(stats: dict, at: tuple[int, int], final, reach, words, times) -> None:
    """One cell of the heatmaps over several seeds: the medians, coloured; the IQR and how many
    seeds converged (final ``|e| < 1e-6``) written under them."""
    runs = stats["runs"]
    converged = f"{_fraction(stats['converged_fraction'], runs)} converged"
    if stats["final_median"] is None:
        words[at] = times[at] = f"diverged\n({_fraction(stats['diverged_fraction'], runs)})"
        return
    final[at] = max(stats["final_median"], 1e-16)
    words[at] = f"{final[at]:.1e}\n[{_error(stats['final_q25'])},\n{_error(stats['final_q75'])}]"
    if stats["time_median_s"] is None:
        times[at] = f"never\n{converged}"
    else:
        reach[at] = stats["time_median_s"]
        times[at] = (f"{reach[at]:.2f} s [{stats['time_q25_s']:.2f},\n{_seconds(stats['time_q75_s'])}]"
                     f"\n{converged}")


def _heatmap(path: Path, block: list[dict], axes: SweepAxes, *, error_range, time_range, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize

    final, reach, words, times = _grid_values(block, axes)
    seeds = len(axes.seeds)
    row_in = HEATMAP_ROW_IN if seeds == 1 else HEATMAP_SEEDS_ROW_IN  # room for the IQR under the median
    fig, panels = plt.subplots(1, 2, figsize=(11.5, row_in * len(axes.latencies_ms) + 2.6), layout="constrained")
    error_norm = LogNorm(*error_range)
    time_norm = Normalize(*time_range) if time_range[1] > time_range[0] else Normalize(time_range[0] - 0.01,
                                                                                         time_range[1] + 0.01)
    worst = f", median of {seeds} seeds [IQR]" if seeds > 1 else ""
    specs = [
        (panels[0], final, error_norm, r"final $|e(NT)|$ (rad and m)", r"final $|e(NT)|$" + worst, words),
        (panels[1], reach, time_norm, r"time to $|e| < 10^{-6}$ (s)",
         r"time to $|e| < 10^{-6}$" + worst + r" (grey: never within $NT$)", times),
    ]
    for ax, values, norm, label, heading, text in specs:
        ax.set_facecolor("0.82")  # never, diverged (the load left the workspace) or failed: no colour
        image = ax.imshow(values, norm=norm, cmap="viridis", origin="lower", aspect="auto")
        fig.colorbar(image, ax=ax, label=label)
        for i in range(values.shape[0]):
            for j in range(values.shape[1]):
                colour = "black" if math.isnan(values[i, j]) or norm(values[i, j]) > 0.6 else "white"
                ax.text(j, i, text[i, j], ha="center", va="center", fontsize=9 if seeds == 1 else 8, color=colour)
        ax.set_xticks(range(len(axes.losses)), [f"{p:g}" for p in axes.losses])
        ax.set_yticks(range(len(axes.latencies_ms)), [f"{x:g}" for x in axes.latencies_ms])
        ax.set(xlabel="loss probability (per message, stationary rate)", ylabel="latency per wireless hop (ms)",
               title=heading)
    fig.suptitle(title, fontsize=11)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# -- the command --------------------------------------------------------------------------------
def _base_scenario(args: SweepOptions) -> Scenario:
    """The scenario every cell starts from; its offline ``mu`` is designed by :func:`_with_gain`."""
    overrides = overrides_of(args, SWEEP_FLAGS)
    overrides["run"] = {"clock": "sim"}
    return scenarios.with_overrides(scenarios.load(args.scenario or DEFAULT_SCENARIO), overrides)


def _with_gain(base: Scenario, *, quiet: bool) -> Scenario:
    design = build.design_gain(base, progress=Progress(f"{base.scenario.name}: mu_hat (19)", quiet=quiet))
    return scenarios.with_overrides(base, {"control": {"mu": design.mu}})


def _prepare_cells(base: Scenario, axes: SweepAxes, cells_dir: Path) -> list[tuple[Cell, Scenario, Path]]:
    """Each cell with its scenario, which is also written to ``cells/<label>.json`` (for a
    closer look; the runs take the scenario itself)."""
    cells_dir.mkdir(parents=True, exist_ok=True)
    prepared = []
    for cell in axes.cells():
        scenario = cell_scenario(base, cell)
        prepared.append((cell, scenario, writers.write_scenario(cells_dir / f"{cell.label}.json", scenario)))
    return prepared


@dataclass
class SweepPlan:
    """What a sweep runs, where, and the rows an earlier invocation already has (``--resume``)."""

    sweep_dir: Path
    base: Scenario
    axes: SweepAxes
    insecure: bool
    done: dict[str, dict]


def _grid(args: SweepOptions) -> tuple[SweepAxes, Scenario]:
    """The axes and the base scenario, every cell checked: a bad one fails before anything runs."""
    axes = SweepAxes.from_args(args)
    base = _base_scenario(args)
    for cell in axes.cells():
        cell_scenario(base, cell)
    return axes, base


def _new_plan(args: SweepOptions, axes: SweepAxes, base: Scenario) -> SweepPlan:
    base = _with_gain(base, quiet=args.json or args.quiet)
    sweep_dir = Path(args.out) / new_run_id(f"sweep-{base.scenario.name}")
    sweep_dir.mkdir(parents=True)
    insecure = args.insecure
    writers.write_scenario(sweep_dir / BASE_FILE, base)
    write_json(sweep_dir / PLAN_FILE, {"axes": axes.to_dict(), "insecure": insecure, "base_scenario": BASE_FILE})
    return SweepPlan(sweep_dir, base, axes, insecure, {})


def _resume_plan(args: SweepOptions) -> SweepPlan:
    """The plan of the sweep in ``--resume DIR`` and the runs it already has: those of its
    journal, or of its ``sweep.json`` for a sweep written before there was a journal."""
    for key in GRID_DEFAULTS:
        if getattr(args, key, None) is not None:
            raise UsageError(f"--resume takes the grid from {args.resume}/{PLAN_FILE}; "
                                f"drop --{key.replace('_', '-')}")
    for key, option in SCENARIO_OPTIONS.items():
        if getattr(args, key, None) is not None:
            raise UsageError(f"--resume takes the scenario from {args.resume}/{BASE_FILE}; drop {option}")
    sweep_dir = Path(args.resume)
    plan_path, summary_path = sweep_dir / PLAN_FILE, sweep_dir / "sweep.json"
    done: dict[str, dict] = {}
    try:
        if plan_path.is_file():
            plan = json.loads(plan_path.read_text())
            axes, insecure = SweepAxes.from_dict(plan["axes"]), bool(plan["insecure"])
        elif summary_path.is_file():
            summary = json.loads(summary_path.read_text())
            axes, insecure = SweepAxes.from_dict(summary["axes"]), args.insecure
            (sweep_dir / BASE_FILE).write_text(json.dumps(summary["scenario"], indent=2))
            for row in summary["rows"]:
                cell = Cell(row["latency_ms"], row["loss"], row["loss_model"], row["hold"], row["seed"],
                            row.get("compensation", "none"), axes.delay_budget_ms)
                done[task_key(cell, row["strategy"])] = row
        else:
            raise UsageError(f"--resume {sweep_dir}: not a sweep folder (no {PLAN_FILE}); give the folder "
                                "skytow sweep printed, runs/sweep-<name>-<time>-<id>")
        base = scenarios.load(sweep_dir / BASE_FILE)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise UsageError(f"--resume {sweep_dir}: its {PLAN_FILE} is unreadable ({type(error).__name__}: "
                            f"{error}); start the sweep anew") from None
    if args.insecure and not insecure:
        raise UsageError(f"--resume {sweep_dir}: the sweep ran with authentication; drop --insecure")
    done.update(Journal.read(sweep_dir / JOURNAL_FILE))
    # Only results are kept: a failed run (or one a stop cut short) is run again.
    done = {key: row for key, row in done.items() if row["status"] in ("ok", "diverged")}
    return SweepPlan(sweep_dir, base, axes, insecure, done)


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
    tasks = [(cell, strategy, scenario, path) for cell, scenario, path in _prepare_cells(base, axes, sweep_dir / "cells")
             for strategy in axes.strategies]
    keys = [task_key(cell, strategy) for cell, strategy, _, _ in tasks]
    results = {i: plan.done[key] for i, key in enumerate(keys) if key in plan.done}
    kept = len(results)
    todo = [i for i in range(len(tasks)) if i not in results]
    backend = (f"Dask {args.scheduler}" if client is not None else f"{min(jobs, len(todo))} local jobs" if todo
               else "nothing to run")
    if args.resume and not quiet:
        print(f"sweep: resuming {sweep_dir}: {kept} of {len(tasks)} runs already done, {len(todo)} to run "
              f"({backend})", file=sys.stderr)
    runner = CellRunner(radius=base.control.radius, cells_dir=sweep_dir / "cells", insecure=plan.insecure)
    progress = SweepProgress(len(tasks), quiet=quiet, already=kept)
    journal = Journal(sweep_dir / JOURNAL_FILE)

    def on_row(j: int, row: dict) -> None:
        index = todo[j]
        results[index] = row
        journal.add(keys[index], row)
        progress(tasks[index][0], row)

    def stop_signal(_signum, _frame):
        raise SweepStopped()

    start = time.perf_counter()
    stopped = False
    previous = signal.signal(signal.SIGTERM, stop_signal)
    try:
        if todo and client is not None:
            from skytow.orchestrator import dask_backend

            payloads = [task_payload(*tasks[i], radius=base.control.radius, cells_dir=sweep_dir / "cells",
                                     insecure=plan.insecure) for i in todo]

            def failed_row(j: int, reason: str) -> dict:
                cell, strategy, _, _ = tasks[todo[j]]
                return _row(cell, strategy, None, radius=base.control.radius, run_dir=None, error=reason)

            try:
                dask_backend.run_dask(client, run_on_worker, [keys[i] for i in todo], payloads, on_row=on_row,
                                      failed_row=failed_row, sweep_id=sweep_dir.name)
            finally:
                dask_backend.on_every_worker(client, release_on_worker, str((sweep_dir / "cells").resolve()))
        elif todo:
            run_cells(runner, [tasks[i] for i in todo], jobs=min(jobs, len(todo)), on_row=on_row)
    except (SweepStopped, KeyboardInterrupt):
        stopped = True
    finally:
        signal.signal(signal.SIGTERM, previous)
        journal.close()
        runner.close()  # the jobs' node processes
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
        "backend": "dask" if client is not None else "local", "scheduler": args.scheduler,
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


__all__ = ["SweepOptions", "SweepAxes", "Cell", "CellRunner", "sweep_command", "ROW_KEYS", "cell_stats",
           "quantile"]
