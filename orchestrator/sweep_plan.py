"""A sweep's plan: what it varies (the axes, parsed from the command line), its cells and
seeds, the scenario every cell starts from (the offline ``mu`` designed once for the whole
sweep and written into every cell's scenario, so no run re-estimates it), and what an
interrupted sweep already has (``--resume``: the plan and base scenario in the sweep folder,
the journal of finished runs).

A sweep folder holds ``plan.json`` (the axes), ``base-scenario.json`` and ``rows.jsonl`` (the
journal, :class:`Journal`), and ``cells/<label>.json``, each cell's resolved scenario (for a
closer look: the runs take the scenario itself, :class:`Task`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from skytow.orchestrator.options import SWEEP_FLAGS, LengthAndOutput, overrides_of
from skytow.orchestrator.run import new_run_id
from skytow.results import writers
from skytow.results.progress import Progress
from skytow.results.writers import write_json
from skytow.system import build
from skytow.system import scenario as scenarios
from skytow.system.errors import UsageError
from skytow.system.scenario import COMPENSATIONS, HOLD_POLICIES, LOSS_MODELS, Scenario, ScenarioError
from skytow.transport import strategy as strategy_registry
from skytow.transport.link import LinkConfigError, LinkModel

DEFAULT_SCENARIO = scenarios.DEFAULT_SCENARIO
# What the grid options of the command line default to. They are None on the command line
# itself, so that --resume (which takes its grid from the sweep folder) can refuse them.
GRID_DEFAULTS = {"latency_ms": "0,5,10,20", "loss": "0,0.1,0.3,0.5", "loss_model": "bernoulli", "hold": "period",
                 "compensation": "none", "strategy": "both", "seeds": 1}
# Options that shape the runs' scenario: also refused with --resume.
SCENARIO_OPTIONS = {"scenario": "SCENARIO", "periods": "--periods", "period": "--period", "plant": "--plant",
                    "delay_budget_ms": "--delay-budget-ms"}
# A sweep folder: the plan (what to run), the base scenario, and the journal (a line per run done).
PLAN_FILE, BASE_FILE, JOURNAL_FILE = "plan.json", "base-scenario.json", "rows.jsonl"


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
        strategies = strategy_registry.PAPER if grid["strategy"] == "both" else (grid["strategy"],)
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


class Task(NamedTuple):
    """One run of the sweep: a strategy in a cell, on the cell's scenario (``source``: where it
    is also written, ``cells/<label>.json``)."""

    cell: Cell
    strategy: str
    scenario: Scenario
    source: Path

    @property
    def key(self) -> str:
        return task_key(self.cell, self.strategy)


# -- resume ------------------------------------------------------------------------------------
class Journal:
    """``rows.jsonl`` in the sweep folder: one line per finished run, ``{"task": key, "row": row}``,
    written and flushed to disk the moment the run's row comes back, whichever backend ran
    it. ``--resume`` keeps the runs it finds here (a line torn by a crash is ignored)."""

    def __init__(self, path: Path):
        self.path = path
        self.lines = writers.JsonLines(path)

    def add(self, key: str, row: dict) -> None:
        self.lines.add({"task": key, "row": row})

    def close(self) -> None:
        self.lines.close()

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


# -- the plan ------------------------------------------------------------------------------------
def _base_scenario(args: SweepOptions) -> Scenario:
    """The scenario every cell starts from; its offline ``mu`` is designed by :func:`_with_gain`."""
    overrides = overrides_of(args, SWEEP_FLAGS)  # the one flag-to-override mapper (orchestrator.options)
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
            write_json(sweep_dir / BASE_FILE, summary["scenario"])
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


def plan_tasks(plan: SweepPlan) -> list[Task]:
    """Every run of the plan, in the grid's order (cells, then strategies); writes ``cells/``."""
    return [Task(cell, strategy, scenario, path)
            for cell, scenario, path in _prepare_cells(plan.base, plan.axes, plan.sweep_dir / "cells")
            for strategy in plan.axes.strategies]
