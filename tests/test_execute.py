"""A run as a library call: ``execute(scenario, strategies, options) -> RunResult``, typed, what
``skytow run``, ``skytow sweep`` and the bench consume; JSON only at the edge
(``RunResult.to_dict`` is ``summary.json`` key for key), a new output format one function over
the typed result; and the one flag-to-override mapper every command reads its flags through."""

from __future__ import annotations

import csv
import json

import pytest

from conftest import FAR_MU, SCENARIOS
from skytow.orchestrator.options import FLAG_KEYS, RUN_FLAGS, SIMULATE_FLAGS, SWEEP_FLAGS, overrides_of
from skytow.orchestrator.runs import RunOptions
from skytow.results.run_result import LinkCounts, RunResult, StrategyReport
from skytow.system import scenario as scenarios

PERIODS = 12


def test_the_one_mapper_puts_each_flag_on_its_scenario_key():
    options = RunOptions(latency_ms=5.0, loss=0.1, periods=30, period=0.02, plant="dynamic", clock="wall",
                         record_bus=True, hold="last", strategy="online")
    assert overrides_of(options, RUN_FLAGS) == {
        "network": {"latency_ms": 5.0, "loss": 0.1}, "control": {"periods": 30, "period_s": 0.02, "hold": "last"},
        "run": {"clock": "wall"}, "plant": {"model": "dynamic"}, "record": {"bus": True}}  # --strategy: no key
    assert overrides_of(RunOptions(), RUN_FLAGS) == {}  # nothing given: the scenario's own
    from types import SimpleNamespace

    simulate = SimpleNamespace(strategy="online", mu=0.5, radius=None, periods=None, seed=3)
    assert overrides_of(simulate, SIMULATE_FLAGS) == {"control": {"strategy": "online", "mu": 0.5},
                                                      "network": {"seed": 3}}
    assert set(SWEEP_FLAGS) <= set(RUN_FLAGS) and set(RUN_FLAGS) | set(SIMULATE_FLAGS) <= set(FLAG_KEYS)
    # Every key the mapper writes is a key the scenario takes.
    base = scenarios.load(SCENARIOS / "paper-far-online.toml")
    values = {"latency_ms": 1.0, "jitter_ms": 0.5, "jitter_dist": "normal", "loss": 0.2, "loss_model": "gilbert-elliott",
              "duplicate": 0.1, "seed": 2, "strategy": "offline", "periods": 5, "period": 0.02, "hold": "last",
              "compensation": "predict", "delay_budget_ms": 5.0, "mu": 0.4, "radius": 0.3, "clock": "wall",
              "plant": "dynamic", "record_bus": True}
    scenarios.with_overrides(base, overrides_of(SimpleNamespace(**values), tuple(FLAG_KEYS)))


def _markdown(result: RunResult) -> str:
    """A toy output format, written in the test as a user would add one: one function over the
    typed result, nothing else to touch."""
    lines = ["| scenario | strategy | status | final e | sent | lost |", "| --- | --- | --- | --- | --- | --- |"]
    for part in result.scenarios:
        for name, one in part.strategies.items():
            lines.append(f"| {part.name} | {name} | {one.status} | {one.final_error:.3g} | {one.samples.sent} "
                         f"| {one.samples.lost} |")
    return "\n".join(lines) + "\n"


def test_execute_returns_the_typed_result_and_summary_json_is_its_edge(tmp_path):
    from skytow.orchestrator.launch import NodePool
    from skytow.orchestrator.runs import ExecuteOptions, Job, execute, prepare_run_dir

    far = scenarios.with_overrides(scenarios.load(SCENARIOS / "paper-far-online.toml"),
                                   {"control": {"mu": FAR_MU, "periods": PERIODS}, "run": {"clock": "sim"},
                                    "network": {"loss": 0.3, "seed": 4}})
    run_dir = tmp_path / "lib-run"
    prepare_run_dir(run_dir)
    with NodePool() as pool:
        result = execute(far, ("offline", "online"), ExecuteOptions(run_dir=run_dir, sources=("far",), secure=False),
                         Job(pool, warn=False))
    assert isinstance(result, RunResult) and result.run_id == "lib-run"
    assert (result.status, result.exit_status, result.error) == ("ok", 0, None), result.error
    offline, online = result.strategy("offline"), result.strategy("online")
    assert isinstance(offline, StrategyReport) and isinstance(offline.samples, LinkCounts)
    # Sample h = 0..N; both strategies meet the same network realisation (one seed).
    assert offline.samples.sent == online.samples.sent == PERIODS + 1
    assert offline.samples.lost == online.samples.lost > 0
    assert offline.planner_commands is None and online.planner_commands is not None
    assert len(offline.error_norm) == PERIODS + 1 and offline.final_error == offline.error_norm[-1]
    assert offline.wall_s > 0 and offline.clock_s is not None and offline.deaths == []
    assert offline.plant["model"] == "kinematic" and len(offline.plant["tensions_n"]) == PERIODS + 1
    # The trace CSV says the same final |e| to the last digit.
    with open(run_dir / far.scenario.name / "trace-offline.csv", newline="") as handle:
        last = list(csv.DictReader(handle))[-1]
    assert float(last["error_norm"]) == offline.final_error
    # summary.json is the result's dict, and the dict is JSON all through.
    assert json.loads((run_dir / "summary.json").read_text()) == json.loads(json.dumps(result.to_dict()))
    assert result.to_dict()["scenarios"][0]["scenario_file"] == "far"
    # A new output format: one function over the typed result.
    table = _markdown(result)
    assert table.count("\n") == 4 and f"| {far.scenario.name} | online | ok |" in table


def test_a_sweep_row_is_read_from_the_typed_report():
    from skytow.orchestrator.sweep_plan import Cell
    from skytow.results.sweep_report import row_of as _row

    summary = {"strategy": "online", "status": "ok", "status_reason": None, "error_norm": [0.4, 0.1, 1e-9],
               "final_error": 1e-9, "time_to_1e-6_s": 0.02, "max_error": 0.4, "left_ball": False, "converged": True,
               "samples": {"sent": 3, "lost": 1, "late": 0, "duplicated": 0}, "planner_commands": None,
               "commands_applied": 9, "wall_s": 1.5, "events": [], "plant": {}, "agents": {},
               "compensation": {"delay_budget_ms": 0.0, "late": 0, "filled_in": 0}}
    row = _row(Cell(5.0, 0.1, "bernoulli", "period", 0), "online", StrategyReport.from_summary(summary), radius=0.5,
               run_dir="r", error=None)
    assert (row["final_error"], row["lost"], row["sent"], row["commands_lost"], row["wall_s"]) == (1e-9, 1, 3, None, 1.5)
    with pytest.raises(KeyError):  # a summary without its counts is refused, not read as zeros
        StrategyReport.from_summary({k: v for k, v in summary.items() if k != "samples"})
