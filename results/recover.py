"""``python -m skytow.results.recover RUNS/<run-id>``: the traces of a run whose orchestrator died.

The orchestrator streams each part's trace to ``<scenario>/logs/<strategy>/trace.journal`` as
the run goes (:class:`system.trace.TraceJournal`, flushed at least every half second), and
writes ``trace-<strategy>.csv`` from it when the part ends. After a ``kill -9`` (or a power
cut) the parts that never ended have a journal and no CSV: this writes their CSV from the
journal, up to the last sample received with every sample before it, and says how far each
got. A part whose CSV exists is left alone.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from skytow.results.writers import write_trace_csv
from skytow.system import build
from skytow.system import scenario as scenarios
from skytow.system.trace import TraceRecorder

JOURNAL_NAME = "trace.journal"


def recover(run_dir: Path) -> list[tuple[Path, int, int]]:
    """Write the missing ``trace-<strategy>.csv`` of ``run_dir``'s parts from their journals:
    ``(csv, last sample written, samples the part was to have)`` of each."""
    written = []
    for journal in sorted(Path(run_dir).glob(f"*/logs/*/{JOURNAL_NAME}")):
        strategy, scenario_dir = journal.parent.name, journal.parents[2]
        out = scenario_dir / f"trace-{strategy}.csv"
        if out.exists():
            continue
        scenario = scenarios.load(scenario_dir / "scenario.json")
        q_ref, reference = build.trace_target(scenario)
        recorder = TraceRecorder(strategy=strategy, period_s=scenario.control.period_s,
                                 periods=scenario.control.periods, q_ref=q_ref, reference=reference,
                                 sample_time_s=build.sample_schedule(scenario), system=build.system_for(scenario))
        recorder.replay(journal)
        periods = scenario.control.periods
        trace = recorder.trace_so_far()
        write_trace_csv(trace, out)
        written.append((out, len(trace.t_s) - 1, periods))
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m skytow.results.recover", description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", help="the run's folder, runs/<run-id>")
    args = parser.parse_args(argv)
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        print(f"results.recover: no run folder {run_dir}", file=sys.stderr)
        return 2
    try:
        written = recover(run_dir)
    except (OSError, ValueError, RuntimeError, scenarios.ScenarioError) as error:
        print(f"results.recover: {error}", file=sys.stderr)
        return 1
    for out, last, periods in written:
        print(f"{out}: samples 0..{last} of 0..{periods} (from the journal)")
    if not written:
        print(f"results.recover: nothing to recover in {run_dir} (every part with a journal has its trace CSV)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
