"""What recording the bus costs (``skytow bench --only bus_record``; docs/recording.md#what-it-costs).

A sim-time run of the paper's far scenario, online (all six processes), with ``[record] bus``
against the same run without, in alternating pairs so that a slow spell of the machine weighs
on both: the clock-driven time of each (sim s per wall s), the median ratio (goal
:data:`GOAL_RATIO`), the time to write ``bus.mcap`` from the journal after the run (off the
clock), and the file's size per simulated period.
"""

from __future__ import annotations

import time
from pathlib import Path

from skytow.bench.figures import Figure, failed
from skytow.bench.loop import PAPER_SCENARIO, _MeasuredRun
from skytow.orchestrator.run import RunFailure
from skytow.results import busrecord, writers
from skytow.system import build
from skytow.system import scenario as scenarios

GOAL_RATIO = 1.15
PERIODS = 300


def _run(work: Path, *, record: bool, periods: int, index: int) -> tuple[float, Path]:
    overrides = {"control": {"periods": periods}, "run": {"clock": "sim"}, "record": {"bus": record}}
    scenario = scenarios.with_overrides(scenarios.load(PAPER_SCENARIO), overrides)
    design = build.design_gain(scenario)
    resolved = scenarios.with_overrides(scenario, {"control": {"mu": design.mu}})
    tag = f"bus-{'rec' if record else 'plain'}-{index}"
    scenario_path = work / f"{tag}.json"
    writers.write_scenario(scenario_path, resolved)
    bus = _MeasuredRun(resolved, "online", gain_per_s=design.gain_per_s, clock="sim",
                       run_id=f"bench-{tag}-{int(time.time())}", scenario_path=scenario_path, log_dir=work / tag)
    bus.execute()
    return bus.drive_s, work / tag / busrecord.JOURNAL_NAME


def bus_record_cost(work: Path, *, pairs: int, periods: int = PERIODS) -> Figure:
    name, title = "bus_record", f"sim-time run with the bus recorded vs without ({periods} periods, online)"
    goal = f"<= {GOAL_RATIO:g}x without"
    times: dict[bool, list[float]] = {False: [], True: []}
    writes, sizes, journals = [], [], []
    try:
        for pair in range(pairs):
            for record in ((False, True) if pair % 2 == 0 else (True, False)):
                drive_s, journal = _run(work, record=record, periods=periods, index=2 * pair + record)
                times[record].append(drive_s)
                if record:
                    start = time.perf_counter()
                    path = busrecord.write_mcap(journal.parent / busrecord.MCAP_NAME, [journal])
                    writes.append(time.perf_counter() - start)
                    sizes.append(path.stat().st_size)
                    journals.append(journal.stat().st_size)
    except (RunFailure, RuntimeError) as error:
        return failed(name, title, "x", goal, str(error))
    with_s, without_s = (sorted(times[flag])[len(times[flag]) // 2] for flag in (True, False))
    ratio = with_s / without_s
    simulated_s = periods * 0.01
    return Figure(name, title, with_s, "s", baseline=without_s, ratio=ratio, ratio_kind="x without",
                  goal=goal, met=ratio <= GOAL_RATIO,
                  detail={"with_s": times[True], "without_s": times[False], "periods": periods, "pairs": pairs,
                          "sim_s_per_wall_s_with": simulated_s / with_s, "sim_s_per_wall_s_without": simulated_s / without_s,
                          "mcap_write_s": writes, "mcap_bytes_per_period": [size / periods for size in sizes],
                          "journal_bytes_per_period": [size / periods for size in journals]})
