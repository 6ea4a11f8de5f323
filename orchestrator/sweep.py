"""``skytow sweep``: the strategies across a grid of network impairments, every cell a real run.

A *cell* is one ``(latency_ms, loss, loss_model, hold, compensation, seed)``; each strategy of a cell is one
``skytow run --strategy S --json`` subprocess in sim time on the cell's resolved scenario (the
offline ``mu`` is designed once for the whole sweep and written into every cell's scenario, so
no run re-estimates it). The strategies of a cell share its network seed, and every loss and
delay draw is a pure function of ``(seed, link, seq)`` (:mod:`transport.link`), so both meet
the same network realisation: the same measurements lost, each delayed by the same amount.

Runs go ``jobs`` at a time (default: the CPUs this process may use), each its own group of
node processes. A run is a subprocess rather than a thread because that isolates it (its own
Zenoh session, plotting state and signal handling), lets a stuck run be stopped by its pid
(its nodes follow their parent), and leaves the same ``runs/<id>/`` folder as ``skytow run``
(traces, logs, comparison plot) for a closer look at any cell.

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

import csv
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from system import build
from nodes.commands import terminate
from results.progress import Progress, StatusLine
from results.report import fmt, text_table
from system import scenario as scenarios
from orchestrator.run import new_run_id
from system.scenario import COMPENSATIONS, HOLD_POLICIES, LOSS_MODELS, Scenario, ScenarioError
from system.trace import CONVERGED_ERROR, write_json
from transport.link import LinkConfigError, LinkModel

DEFAULT_SCENARIO = scenarios.DEFAULT_SCENARIO
STRATEGY_CHOICES = ("offline", "online", "both")
# One cell (all its strategies) never runs longer than this; its run bounds each step itself.
CELL_TIMEOUT_S = 900.0
CELL_ATTEMPTS = 2
STOP_GRACE_S = 15.0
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


class SweepStopped(Exception):
    """SIGTERM or Ctrl-C: the live cells were stopped."""


# -- the axes --------------------------------------------------------------------------------
def _numbers(option: str, text: str, *, low: float, high: float, what: str) -> tuple[float, ...]:
    values = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            raise ScenarioError(f"{option}: expected comma-separated {what}, got {part.strip()!r} in {text!r} "
                                f"(for example {option} 0,0.1,0.3)") from None
        if not (math.isfinite(value) and low <= value <= high):
            raise ScenarioError(f"{option}: expected {what}, got {value:g} in {text!r}")
        values.append(value)
    if len(set(values)) != len(values):
        raise ScenarioError(f"{option}: a value is given twice in {text!r}; give each once")
    return tuple(values)


def _choices(option: str, text: str, known: tuple[str, ...]) -> tuple[str, ...]:
    values = tuple(part.strip() for part in text.split(","))
    for value in values:
        if value not in known:
            raise ScenarioError(f"{option}: expected one or more of {', '.join(known)} (comma-separated), "
                                f"got {value!r}")
    if len(set(values)) != len(values):
        raise ScenarioError(f"{option}: a value is given twice in {text!r}; give each once")
    return values


@dataclass(frozen=True)
class SweepOptions:
    """What ``skytow sweep`` was asked; the axes are comma-separated texts, checked by
    :meth:`SweepAxes.from_args`."""

    scenario: str | None = None
    latency_ms: str = "0,5,10,20"
    loss: str = "0,0.1,0.3,0.5"
    loss_model: str = "bernoulli"
    hold: str = "period"
    compensation: str = "none"
    delay_budget_ms: float | None = None
    strategy: str = "both"
    seeds: int = 1
    jobs: int | None = None
    periods: int | None = None
    period: float | None = None
    plant: str | None = None
    out: str = "runs"
    json: bool = False
    quiet: bool = False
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
        """The axes from the command line; a bad value raises :class:`ScenarioError`."""
        if args.seeds < 1:
            raise ScenarioError(f"--seeds: expected a number of seeds >= 1, got {args.seeds}")
        strategies = ("offline", "online") if args.strategy == "both" else (args.strategy,)
        return cls(
            latencies_ms=_numbers("--latency-ms", args.latency_ms, low=0.0, high=math.inf,
                                  what="latencies in ms (numbers >= 0)"),
            losses=_numbers("--loss", args.loss, low=0.0, high=1.0, what="loss probabilities in [0, 1]"),
            loss_models=_choices("--loss-model", args.loss_model, LOSS_MODELS),
            holds=_choices("--hold", args.hold, HOLD_POLICIES),
            seeds=tuple(range(args.seeds)), strategies=strategies,
            compensations=_choices("--compensation", args.compensation or "none", COMPENSATIONS),
            delay_budget_ms=_budget(args.delay_budget_ms),
        )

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
        raise ScenarioError(f"--delay-budget-ms: expected a number of ms >= 0, got {value!r}")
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
        raise ScenarioError(f"cell latency {cell.latency_ms:g} ms, loss {cell.loss:g}, {cell.loss_model}: "
                            f"{error}") from None
    return scenario


# -- one run --------------------------------------------------------------------------------
def _row(cell: Cell, strategy: str, summary: dict | None, *, radius: float, run_dir: str | None,
         error: str | None) -> dict:
    """One row from a strategy's run summary (:func:`results.report.strategy_summary`)."""
    row = dict.fromkeys(ROW_KEYS)
    row.update(strategy=strategy, latency_ms=cell.latency_ms, loss=cell.loss, loss_model=cell.loss_model,
               hold=cell.hold, compensation=cell.compensation, seed=cell.seed, run_dir=run_dir,
               status="failed" if summary is None else "ok",
               error=error)
    if summary is None:
        return row
    # The plant's only error event: the cables could not follow the robots (inverse kinematics
    # failed), so it stopped them. The load has left the workspace: the run diverged.
    failure = next((e for e in summary.get("events", []) if e["node"] == "plant" and e["level"] == "error"), None)
    if failure is not None:
        row.update(status="diverged", diverged_after_s=failure["t_s"], error=failure["text"])
    samples, planner = summary["samples"], summary.get("planner_commands")
    agents = list(summary.get("agents", {}).values())
    row.update({
        "error_0": summary["error_norm"][0], "final_error": summary["final_error"],
        "time_to_1e-6_s": summary["time_to_1e-6_s"], "max_error": summary["max_error"],
        "left_ball": summary["left_ball"], "outside_radius": summary["max_error"] > radius,
        "converged": summary["converged"], "sent": samples["sent"], "lost": samples["lost"],
        "late": samples["late"], "duplicated": samples["duplicated"],
        "commands_lost": planner["lost"] if planner else None,
        "commands_applied": summary["commands_applied"],
        "watchdog_stops": sum(a.get("watchdog_stops", 0) for a in agents),
        "fallback_commands": sum(a.get("fallback_commands", 0) for a in agents),
        "wall_s": summary.get("wall_s"),
    })
    compensation = summary.get("compensation") or {}
    if compensation:
        row.update(delay_budget_ms=compensation["delay_budget_ms"], late_inputs=compensation["late"],
                   filled_in=compensation["filled_in"])
    return row


class CellRunner:
    """Runs (cell, strategy) pairs as ``skytow run`` subprocesses; :meth:`stop` ends every live one."""

    def __init__(self, *, radius: float, cells_dir: Path, insecure: bool = False):
        self.radius, self.cells_dir = radius, cells_dir
        # Every cell's run authenticates and enforces access rules, as skytow run does, unless this.
        self.insecure = insecure
        self.lock = threading.Lock()
        self.live: set[subprocess.Popen] = set()
        self.stopped = False

    def run(self, cell: Cell, strategy: str, scenario_path: Path) -> dict:
        """The row of one strategy in one cell; whatever goes wrong, a row with the reason."""
        try:
            return self._run(cell, strategy, scenario_path)
        except Exception as error:  # noqa: BLE001 - one broken run must not end the sweep
            return _row(cell, strategy, None, radius=self.radius, run_dir=None,
                        error=f"{type(error).__name__}: {error}")

    def _run(self, cell: Cell, strategy: str, scenario_path: Path) -> dict:
        """The row of one strategy in one cell, after up to :data:`CELL_ATTEMPTS` tries."""
        error = "not started"
        out = self.cells_dir / f"{cell.label}-{strategy}"
        for _attempt in range(CELL_ATTEMPTS):
            summary, error = self._attempt(scenario_path, strategy, out)
            if summary is not None:
                return _row(cell, strategy, summary["scenarios"][0]["strategies"][strategy], radius=self.radius,
                            run_dir=summary["run_dir"], error=None)
            if self.stopped:
                break
        return _row(cell, strategy, None, radius=self.radius, run_dir=None, error=error)

    def _attempt(self, scenario_path: Path, strategy: str, out: Path) -> tuple[dict | None, str]:
        command = [sys.executable, "-m", "cli.main", "run", str(scenario_path), "--strategy", strategy,
                   "--clock", "sim", "--out", str(out), "--json", "--quiet", *(["--insecure"] if self.insecure else [])]
        with self.lock:
            if self.stopped:
                return None, STOPPED_ERROR
            process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                       stdin=subprocess.DEVNULL)
            self.live.add(process)
        try:
            stdout, stderr = process.communicate(timeout=CELL_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            # SIGTERM (the run stops its nodes), then SIGKILL (its nodes follow their parent).
            terminate(process, STOP_GRACE_S)
            return None, f"the run did not finish within {CELL_TIMEOUT_S:.0f} s and was stopped"
        finally:
            with self.lock:
                self.live.discard(process)
        try:
            summary = json.loads(stdout.strip().splitlines()[-1])
        except (IndexError, json.JSONDecodeError):
            tail = " | ".join(stderr.strip().splitlines()[-3:])
            return None, f"skytow run exited with status {process.returncode}: {tail or 'no output'}"
        if summary["status"] not in ("ok", "diverged"):  # a diverged run is a result (its row says so)
            return None, summary["error"]
        return summary, ""

    def stop(self) -> None:
        with self.lock:
            self.stopped = True
            live = list(self.live)
        for process in live:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)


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
    """``sweep: 5/32 runs (16%), 1 min 02 s, ETA 5 min 20 s; last ...`` on stderr, a line a
    finished cell (:class:`results.progress.StatusLine`)."""

    def __init__(self, total: int, *, quiet: bool):
        self.total, self.done = total, 0
        self.line = StatusLine(quiet=quiet, every_s=0.0)

    def __call__(self, cell: Cell, row: dict) -> None:
        self.done += 1
        elapsed = self.line.elapsed_s()
        eta = elapsed / self.done * (self.total - self.done)
        self.line.show(f"sweep: {self.done}/{self.total} runs ({100 * self.done / self.total:.0f}%), "
                       f"{_duration(elapsed)}, ETA {_duration(eta)}; last: {row['strategy']} {cell.loss_model} "
                       f"hold={cell.hold} {cell.compensation} latency {cell.latency_ms:g} ms loss {cell.loss:g} "
                       f"seed {cell.seed}: {_brief(row)}", final=self.done == self.total)


def _brief(row: dict) -> str:
    if row["status"] == "diverged":
        return f"DIVERGED after {row['diverged_after_s']:.2f} s"
    if row["status"] != "ok":
        return "FAILED"
    t = row["time_to_1e-6_s"]
    return f"|e| {row['final_error']:.2g}" + (f" at {t:.2f} s" if t is not None else ", never < 1e-6")


def run_cells(runner: CellRunner, tasks: list[tuple[Cell, str, Path]], *, jobs: int,
              progress) -> tuple[list[dict], bool]:
    """Every (cell, strategy), ``jobs`` at a time: the rows in the tasks' order whatever order
    they finish in, and whether a signal stopped the sweep (then the rows are those done)."""
    results: dict[int, dict] = {}

    def stop_signal(_signum, _frame):
        raise SweepStopped()

    previous = signal.signal(signal.SIGTERM, stop_signal)
    pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="sweep-run")
    stopped = False
    try:
        futures = {pool.submit(runner.run, *task): i for i, task in enumerate(tasks)}
        for future in as_completed(futures):
            index = futures[future]
            results[index] = future.result()
            progress(tasks[index][0], results[index])
    except (SweepStopped, KeyboardInterrupt):
        stopped = True
        runner.stop()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        signal.signal(signal.SIGTERM, previous)
    rows = [results[i] for i in sorted(results)]
    return ([r for r in rows if r["error"] != STOPPED_ERROR] if stopped else rows), stopped


# -- outputs ------------------------------------------------------------------------------------
def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=ROW_KEYS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row[k] is None else repr(row[k]) if isinstance(row[k], float) else row[k])
                             for k in ROW_KEYS})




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
    """Latency down, loss across: the time to ``|e| < 1e-6`` (worst seed), else ``never (|e|)``."""
    header = [f"{strategy}: t(|e|<1e-6)"] + [f"loss {p:g}" for p in axes.losses]
    lines = []
    for latency in axes.latencies_ms:
        line = [f"latency {latency:g} ms"]
        for loss in axes.losses:
            cell = [r for r in rows if r["strategy"] == strategy and r["latency_ms"] == latency and r["loss"] == loss]
            line.append(_grid_text(cell))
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


def hold_table(rows: list[dict], axes: SweepAxes) -> str:
    """Both hold policies side by side, cell by cell (worst seed), per loss model and strategy."""
    return pair_table(rows, axes, "hold", HOLD_POLICIES)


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


def _heatmap(path: Path, block: list[dict], axes: SweepAxes, *, error_range, time_range, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize

    final, reach, words, times = _grid_values(block, axes)
    seeds = len(axes.seeds)
    fig, panels = plt.subplots(1, 2, figsize=(11.5, 0.9 * len(axes.latencies_ms) + 2.6), layout="constrained")
    error_norm = LogNorm(*error_range)
    time_norm = Normalize(*time_range) if time_range[1] > time_range[0] else Normalize(time_range[0] - 0.01,
                                                                                         time_range[1] + 0.01)
    worst = f", worst of {seeds} seeds" if seeds > 1 else ""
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
                ax.text(j, i, text[i, j], ha="center", va="center", fontsize=9, color=colour)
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
    base = scenarios.load(args.scenario or DEFAULT_SCENARIO)
    control = {k: v for k, v in {"periods": args.periods, "period_s": args.period}.items() if v is not None}
    plant = {"model": args.plant} if args.plant else {}
    return scenarios.with_overrides(base, {"control": control, "run": {"clock": "sim"}, "plant": plant})


def _with_gain(base: Scenario, *, quiet: bool) -> Scenario:
    design = build.design_gain(base, progress=Progress(f"{base.scenario.name}: mu_hat (19)", quiet=quiet))
    return scenarios.with_overrides(base, {"control": {"mu": design.mu}})


def _prepare_cells(base: Scenario, axes: SweepAxes, cells_dir: Path) -> list[tuple[Cell, Path]]:
    cells_dir.mkdir(parents=True, exist_ok=True)
    prepared = []
    for cell in axes.cells():
        path = cells_dir / f"{cell.label}.json"
        path.write_text(cell_scenario(base, cell).to_json())
        prepared.append((cell, path))
    return prepared


def sweep_command(args: SweepOptions) -> int:
    axes = SweepAxes.from_args(args)
    jobs = args.jobs if args.jobs is not None else default_jobs()
    if jobs < 1:
        raise ScenarioError(f"--jobs: expected a number of parallel cells >= 1, got {jobs}")
    base = _base_scenario(args)
    for cell in axes.cells():
        cell_scenario(base, cell)  # a bad cell fails now, before the gain design and any run
    base = _with_gain(base, quiet=args.json or args.quiet)
    name = base.scenario.name
    sweep_dir = Path(args.out) / new_run_id(f"sweep-{name}")
    tasks = [(cell, strategy, path) for cell, path in _prepare_cells(base, axes, sweep_dir / "cells")
             for strategy in axes.strategies]
    runner = CellRunner(radius=base.control.radius, cells_dir=sweep_dir / "cells",
                        insecure=args.insecure)
    start = time.perf_counter()
    rows, stopped = run_cells(runner, tasks, jobs=min(jobs, len(tasks)),
                              progress=SweepProgress(len(tasks), quiet=args.json or args.quiet))
    failed = sum(r["status"] == "failed" for r in rows)
    status = "stopped" if stopped else "failed" if failed else "ok"
    title = f"{name}, N = {base.control.periods} x T = {base.control.period_s * 1e3:g} ms"
    pngs = [str(p) for p in heatmaps(sweep_dir, rows, axes, title=title)]
    write_json(sweep_dir / "sweep.json", {
        "sweep_dir": str(sweep_dir), "status": status, "wall_s": time.perf_counter() - start, "jobs": jobs,
        "scenario": base.to_dict(), "axes": axes.to_dict(), "converged_error": CONVERGED_ERROR,
        "heatmaps": pngs, "rows": rows,
    })
    write_csv(sweep_dir / "sweep.csv", rows)
    if args.json:
        print(json.dumps(rows, allow_nan=False))
    else:
        _print_human(rows, axes, title=title, sweep_dir=sweep_dir, pngs=pngs, wall_s=time.perf_counter() - start)
    if stopped:
        print(f"skytow sweep: stopped by a signal; every live cell was stopped; the {len(rows)} rows done "
              f"are in {sweep_dir}/sweep.json", file=sys.stderr)
        return EXIT_STOPPED
    if failed:
        print(f"skytow sweep: {failed} of {len(rows)} rows failed; see their 'error' in {sweep_dir}/sweep.json",
              file=sys.stderr)
        return EXIT_FAILED
    return 0


def _print_human(rows: list[dict], axes: SweepAxes, *, title: str, sweep_dir: Path, pngs: list[str],
                 wall_s: float) -> None:
    for model, hold, compensation in axes.blocks():
        block = [r for r in rows if in_block(r, (model, hold, compensation))]
        if not block:
            continue
        label = "" if len(axes.compensations) == 1 and compensation == "none" else f", compensation {compensation}"
        print(f"\n{title}, {model} loss, hold = {hold}{label}")
        print(cell_table(block))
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
    print(f"sweep: {len(rows)} rows in {_duration(wall_s)}, results in {sweep_dir}/ (sweep.json, sweep.csv)")


__all__ = ["SweepOptions", "SweepAxes", "Cell", "sweep_command", "ROW_KEYS"]
