"""What a run is, once it has run: :class:`RunResult`, typed, as
:func:`orchestrator.runs.execute` returns it to ``skytow run``, ``skytow sweep``, the bench and
the tests alike. JSON is only its edge: :meth:`RunResult.to_dict` is ``summary.json`` and what
``skytow run --json`` prints (:func:`results.writers.write_summary`), key for key.

Per scenario a :class:`ScenarioReport` (its gain design, its plots), and in it per strategy a
:class:`StrategyReport`: the status and why, the errors ``|e(hT)|``, the counts of what crossed
the network and what the plant applied, the timings, the plant's report, the deaths.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class LinkCounts:
    """A stream's messages (the sensor's measurements, the planner's commands): sent, and of
    them lost, later than one period, delivered twice."""

    sent: int
    lost: int
    late: int
    duplicated: int

    @classmethod
    def of(cls, counts: dict | None) -> "LinkCounts | None":
        return None if counts is None else cls(counts["sent"], counts["lost"], counts["late"], counts["duplicated"])


@dataclass(frozen=True)
class StrategyReport:
    """One strategy of one scenario. ``summary`` is its block of ``summary.json``
    (:func:`results.report.strategy_summary` with the deaths, rejoins, pids and clock time),
    from which the typed fields are read once."""

    strategy: str
    status: str
    status_reason: str | None
    error_norm: list[float]
    time_to_converge_s: float | None  # the first t_h with |e| < 1e-6; None: never
    samples: LinkCounts
    planner_commands: LinkCounts | None  # online only
    commands_applied: int
    wall_s: float
    clock_s: float | None
    events: list[dict]
    plant: dict  # results.report.plant_summary
    compensation: dict
    agents: dict[str, dict]
    deaths: list[dict]
    rejoins: list[dict]
    summary: dict = field(repr=False, compare=False)

    @classmethod
    def from_summary(cls, summary: dict) -> "StrategyReport":
        return cls(strategy=summary["strategy"], status=summary["status"], status_reason=summary["status_reason"],
                   error_norm=summary["error_norm"], time_to_converge_s=summary["time_to_1e-6_s"],
                   samples=LinkCounts.of(summary["samples"]), planner_commands=LinkCounts.of(summary["planner_commands"]),
                   commands_applied=summary["commands_applied"], wall_s=summary["wall_s"],
                   clock_s=summary.get("clock_s"), events=summary["events"], plant=summary["plant"],
                   compensation=summary.get("compensation") or {}, agents=summary.get("agents", {}),
                   deaths=summary.get("deaths", []), rejoins=summary.get("rejoins", []), summary=summary)

    @property
    def final_error(self) -> float:
        return self.error_norm[-1]

    @property
    def max_error(self) -> float:
        return max(self.error_norm)

    @property
    def left_ball(self) -> bool:
        return self.summary["left_ball"]

    @property
    def converged(self) -> bool:
        return self.summary["converged"]

    def to_dict(self) -> dict:
        return self.summary


@dataclass(frozen=True)
class ScenarioReport:
    """One scenario of a run: where it came from, its offline gain design, its strategies."""

    name: str
    source: str
    clock: str
    period_s: float
    offline_gain: dict  # system.build.GainDesign.to_dict
    strategies: dict[str, StrategyReport]
    summary: dict = field(repr=False, compare=False)  # its part of summary.json, strategies aside

    def to_dict(self) -> dict:
        out = dict(self.summary)
        out["strategies"] = {name: report.to_dict() for name, report in self.strategies.items()}
        return out


@dataclass(frozen=True)
class RunResult:
    """A whole run: its id and folder, the outcome and exit status (README, "Exit status"), each
    scenario's report, and what it wrote beside them (recording, bus, gain-design cache note)."""

    run_id: str
    run_dir: Path
    wall_s: float
    status: str  # ok, diverged, failed
    exit_status: int
    error: str | None
    scenarios: list[ScenarioReport]
    recording: Path | None = None
    bus_recording: Path | None = None
    gain_design: dict | None = None
    # The paths as the user sees them (under compose, the host's: orchestrator.runs.shown).
    shown: dict = field(default_factory=dict, repr=False, compare=False)

    def strategy(self, name: str, scenario: int = 0) -> StrategyReport:
        """The report of strategy ``name`` in the ``scenario``-th scenario (a sweep cell's one)."""
        return self.scenarios[scenario].strategies[name]

    @property
    def deaths(self) -> list[dict]:
        return [death | {"scenario": part.name, "strategy": strategy} for part in self.scenarios
                for strategy, report in part.strategies.items() for death in report.deaths]

    def to_dict(self) -> dict:
        """``summary.json``, and what ``skytow run --json`` prints."""
        shown = self.shown
        summary = {"run_id": self.run_id, "run_dir": shown.get("run_dir", str(self.run_dir)), "wall_s": self.wall_s,
                   "status": self.status, "exit_status": self.exit_status, "error": self.error,
                   "scenarios": [part.to_dict() for part in self.scenarios], "deaths": self.deaths,
                   "recording": None if self.recording is None else shown.get("recording", str(self.recording)),
                   "gain_design": self.gain_design}
        if self.bus_recording is not None:
            summary["bus_recording"] = shown.get("bus_recording", str(self.bus_recording))
        return summary
