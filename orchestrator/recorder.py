"""What a bus run records: the messages of the trace, on disk as they come, and the trace
made from them at the end.

The messages go to ``trace.journal`` in the part's log folder (:class:`system.trace.TraceJournal`,
flushed at least every :data:`system.trace.JOURNAL_FLUSH_S`) and are read back into the same
:class:`system.trace.TraceRecorder` as ``skytow simulate`` uses when the run is over, so the
orchestrator's memory does not grow with the run's length. In sim time they come from the
bytes each node's report carries, in wall time straight off the bus. With ``[record] bus`` a
sim-time part also writes every grant and report to ``bus.journal`` (:mod:`results.busrecord`).
Of the data, only the plant's latest truth stays in memory (for the status line), undecoded
until it is shown."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from skytow.system import build
from skytow.system.scenario import Scenario
from skytow.system.trace import Trace, TraceJournal, TraceRecorder
from skytow.transport.codec import CodecError, decode

# The trace's messages as they came, in the part's log folder (TraceJournal).
JOURNAL_NAME = "trace.journal"


class Recorder:
    """The trace of one part (module docstring); :meth:`open` it on the run's exit stack."""

    def __init__(self, scenario: Scenario, strategy: str, clock: str, log_dir: Path):
        self.scenario, self.strategy, self.clock, self.log_dir = scenario, strategy, clock, log_dir
        control = scenario.control
        # The run's system (plant.system): the sizes its messages have.
        system = build.system_for(scenario)
        self.layout = system.wire_layout()
        q_ref, reference = build.trace_target(scenario)
        self.tracer = TraceRecorder(strategy=strategy, period_s=control.period_s, periods=control.periods,
                                    q_ref=q_ref, reference=reference, sample_time_s=build.sample_schedule(scenario),
                                    system=system)
        self.journal_path = log_dir / JOURNAL_NAME
        self.journal: TraceJournal | None = None
        # Sim time with [record] bus: every grant and report to bus.journal (results.busrecord).
        self.bus_journal = None
        self.latest_truth: bytes | None = None
        self._truth_decoded: tuple[bytes | None, tuple | None] = (None, None)

    @property
    def records_bus(self) -> bool:
        """``[record] bus`` is asked for (only a sim-time part has grants to record)."""
        return getattr(self.scenario, "record", None) is not None and bool(self.scenario.record.bus)

    def open(self, stack: contextlib.ExitStack, header: dict) -> None:
        self.journal = stack.enter_context(TraceJournal(self.journal_path))
        if self.records_bus and self.clock == "sim":
            from skytow.results.busrecord import JOURNAL_NAME as BUS_JOURNAL, BusJournal
            self.bus_journal = stack.enter_context(BusJournal(self.log_dir / BUS_JOURNAL, header=header))

    def record(self, stream: str, data: bytes) -> None:
        """One data message of the trace: to the journal, undecoded."""
        self.journal.write(stream, data)
        if stream == "truth":
            self.latest_truth = data

    def flush_due(self) -> None:
        self.journal.flush_due()

    def trace(self, *, plant_died: bool) -> Trace:
        """The trace, read back from the journal (closed by now); with the plant dead it stops
        at its last sample. A RuntimeError says what the trace lacks."""
        self.tracer.replay(self.journal_path)
        if plant_died:  # no truth after the plant died: the trace stops at its last sample
            tracer = self.tracer
            last = max(tracer.truth, default=0)
            tracer.periods = min(tracer.periods, last)
            tracer.u = tracer.u[: tracer.periods]
            tracer.truth = {h: truth for h, truth in tracer.truth.items() if h <= tracer.periods}
        return self.tracer.trace()

    def has_last_truth(self) -> bool:
        """Whether the plant's truth of the last sample has been heard (wall time: the plant
        sends its samples in order, the last one last)."""
        latest = self._latest_truth()
        return latest is not None and latest[0] >= self.scenario.control.periods

    def status_line(self, t_s: float, end_s: float) -> str:
        latest = self._latest_truth()
        error = ""
        if latest is not None:
            _, sampled_s, q = latest
            # With a path the error is to the reference at that sample, as in the trace.
            target = self.tracer.q_ref if self.tracer.reference is None else self.tracer.reference.q(sampled_s)
            error = f"  |e| = {np.linalg.norm(q - target):.3g}"
        return f"{self.strategy}: t = {t_s:.3f} / {end_s:.3f} s ({self.clock} time){error}"

    def _latest_truth(self) -> tuple[int, float, np.ndarray] | None:
        """``(h, t_s, q)`` of the plant's latest truth, or None. Only that one message is
        decoded here (once): the rest waits for the end of the run, off the clock's path."""
        data = self.latest_truth
        if data is None:
            return None
        if self._truth_decoded[0] is data:
            return self._truth_decoded[1]
        try:
            message = decode(data, self.layout)
            latest = (int(message.body["h"]), message.t_s, np.asarray(message.body["q"], dtype=float))
        except (CodecError, KeyError, TypeError, ValueError):
            latest = None
        self._truth_decoded = (data, latest)
        return latest
