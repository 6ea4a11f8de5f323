"""The trace journal: a run's trace streamed to disk as it comes, and read back into the same
trace (issue 18, item 4: memory bounded in long runs; a ``kill -9`` of the orchestrator loses
at most the last second)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from skytow.system import build, scenario as scenarios, simulate
from skytow.results.recover import recover
from skytow.system.trace import JOURNAL_FLUSH_S, JOURNAL_MAGIC, TraceJournal, TraceRecorder, read_journal

ROOT = Path(__file__).resolve().parent.parent
FAR = ROOT / "scenarios" / "paper-far-online.toml"


class FakeClock:
    def __init__(self, now: float = 1000.0):
        self.now = now

    def __call__(self) -> float:
        return self.now


def _messages(strategy: str, **network) -> tuple[list[tuple[str, bytes]], object, object]:
    """Every copy an in-process sim-time run put on the bus, in order, its trace and scenario."""
    scenario = scenarios.with_overrides(scenarios.load(FAR), {"control": {"periods": 25}, "network": network})
    sent: list[tuple[str, bytes]] = []
    trace, _ = simulate.simulate_sampled(
        scenario, strategy, build.design_gain(scenario).gain_per_s,
        observe=lambda grant, sent_by: sent.extend((copy.stream, copy.data) for name in sorted(sent_by)
                                                   for copy in sent_by[name]))
    return sent, trace, scenario


def _recorder(scenario, strategy: str) -> TraceRecorder:
    q_ref, reference = build.trace_target(scenario)
    return TraceRecorder(strategy=strategy, period_s=scenario.control.period_s, periods=scenario.control.periods,
                         q_ref=q_ref, reference=reference)


@pytest.mark.parametrize("strategy", ["offline", "online"])
def test_journal_replays_to_the_trace_the_messages_make_in_memory(tmp_path, strategy):
    """The slow obvious path (each message received in memory as it comes) against the journal
    written and read back: the same trace, to the bit, deliveries and events included."""
    sent, _, scenario = _messages(strategy, latency_ms=5.0, jitter_ms=3.0, loss=0.2, duplicate=0.1, seed=4)
    in_memory = _recorder(scenario, strategy)
    with TraceJournal(tmp_path / "trace.journal") as journal:
        for stream, data in sent:
            in_memory.receive(stream, data)
            journal.write(stream, data)
    replayed = _recorder(scenario, strategy)
    replayed.replay(tmp_path / "trace.journal")
    expected, got = in_memory.trace(), replayed.trace()
    assert json.dumps(got.to_dict()) == json.dumps(expected.to_dict())
    assert got.deliveries == expected.deliveries and got.events == expected.events
    assert len(got.deliveries) == len(sent) > 100
    assert journal.records == len(sent)
    assert journal.bytes == (tmp_path / "trace.journal").stat().st_size


def test_journal_keeps_the_records_in_order_with_their_arrival_times(tmp_path):
    clock = FakeClock()
    with TraceJournal(tmp_path / "j", clock=clock) as journal:
        for index, stream in enumerate(["truth", "command/robot/1", "measurement", "event"]):
            clock.now += 0.25
            journal.write(stream, bytes([index]) * (index + 1))
    records = list(read_journal(tmp_path / "j"))
    assert records == [(1000.25, "truth", b"\x00"), (1000.5, "command/robot/1", b"\x01\x01"),
                       (1000.75, "measurement", b"\x02" * 3), (1001.0, "event", b"\x03" * 4)]


def test_journal_reaches_the_file_within_the_flush_interval(tmp_path):
    """What a ``kill -9`` would find on disk: nothing older than JOURNAL_FLUSH_S is left in the
    buffer, whether more messages come (write) or the loop only looks (flush_due)."""
    path, clock = tmp_path / "trace.journal", FakeClock()
    journal = TraceJournal(path, clock=clock)
    try:
        assert list(read_journal(path)) == []  # the header is on disk at once
        journal.write("truth", b"a" * 100)
        assert list(read_journal(path)) == []  # buffered: not yet due
        clock.now += JOURNAL_FLUSH_S * 0.9
        journal.flush_due()
        assert list(read_journal(path)) == []
        clock.now += JOURNAL_FLUSH_S * 0.2
        journal.flush_due()
        assert [r[2] for r in read_journal(path)] == [b"a" * 100]
        journal.write("truth", b"b")
        clock.now += JOURNAL_FLUSH_S
        journal.write("truth", b"c")  # the write that comes after the interval flushes both
        assert [r[2] for r in read_journal(path)] == [b"a" * 100, b"b", b"c"]
        journal.flush_due()  # nothing waiting: no flush needed, nothing lost
        assert len(list(read_journal(path))) == 3
    finally:
        journal.close()


def test_trace_so_far_stops_before_the_first_missing_sample():
    sent, _, scenario = _messages("offline")
    recorder = _recorder(scenario, "offline")
    truths = 0
    for stream, data in sent:
        if stream == "truth":
            truths += 1
            if truths == 12:  # sample 11 lost: 0..10 is the trace so far, whatever came after
                continue
        recorder.receive(stream, data)
    trace = recorder.trace_so_far()
    full = _recorder(scenario, "offline")
    for stream, data in sent:
        full.receive(stream, data)
    whole = full.trace()
    assert trace.t_s == whole.t_s[:11] and trace.q == whole.q[:11] and trace.u == whole.u[:10]
    assert trace.gain_per_s == whole.gain_per_s[:10]
    with pytest.raises(RuntimeError, match="no sample at all"):
        _recorder(scenario, "offline").trace_so_far()


def test_a_record_cut_short_is_left_out_and_a_foreign_file_refused(tmp_path):
    path = tmp_path / "trace.journal"
    with TraceJournal(path) as journal:
        journal.write("truth", b"x" * 50)
        journal.write("truth", b"y" * 50)
    whole = path.read_bytes()
    for cut in (1, 10, 40, 60):  # inside the second record's head, stream or message
        path.write_bytes(whole[:-cut])
        assert [r[2] for r in read_journal(path)] == [b"x" * 50]
    path.write_bytes(b"id,t_s\n0,0.0\n")
    with pytest.raises(ValueError, match="not a skytow trace journal.*expected"):
        list(read_journal(path))
    assert JOURNAL_MAGIC.startswith(b"skytow trace journal")


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(child) for child in text.split()]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def test_kill_9_of_the_orchestrator_loses_at_most_the_last_second(tmp_path):
    """A wall-time run killed with ``kill -9`` mid-run: its journal holds the trace up to less
    than a second before the kill (the records' arrival times say so), reads back whole, and the
    nodes go away on their own (they watch their parent)."""
    command = [sys.executable, "-m", "skytow.cli.main", "run", str(FAR), "--strategy", "offline", "--clock", "wall",
               "--periods", "2000", "--out", str(tmp_path), "--run-id", "killed", "--quiet", "--insecure"]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    journal = tmp_path / "killed" / "paper-far-online" / "logs" / "offline" / "trace.journal"
    nodes: list[int] = []
    try:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and process.poll() is None:
            if journal.exists() and sum(1 for r in read_journal(journal) if r[1] == "truth") >= 50:
                break
            time.sleep(0.1)
        assert process.poll() is None, process.stderr.read().decode()[-2000:]
        assert journal.exists(), "no journal within 120 s"
        time.sleep(1.5)
        nodes = _children(process.pid)
        killed_at = time.time()
        os.kill(process.pid, signal.SIGKILL)
        process.wait(timeout=10.0)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    records = list(read_journal(journal))
    truths = [arrival for arrival, stream, _ in records if stream == "truth"]
    assert len(truths) >= 50
    assert killed_at - records[-1][0] < 1.0, f"the last record came {killed_at - records[-1][0]:.3f} s before the kill"
    assert killed_at - truths[-1] < 1.0
    # The trace CSV the part never wrote, from the journal: samples 0..h, every one of them.
    (out, last, periods), = recover(tmp_path / "killed")
    assert out == journal.parents[2] / "trace-offline.csv" and periods == 2000
    rows = out.read_text().splitlines()
    assert len(rows) == last + 2 and last + 1 == len(truths)  # the header, samples 0..last: all received
    assert [int(row.split(",")[0]) for row in rows[1:]] == list(range(last + 1))
    assert recover(tmp_path / "killed") == []  # done once: the CSV is left alone
    assert len(nodes) >= 5
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline and any(_alive(pid) for pid in nodes):
        time.sleep(0.1)
    left = [pid for pid in nodes if _alive(pid)]
    for pid in left:  # never leave them behind, even when the test fails
        os.kill(pid, signal.SIGKILL)
    assert not left, f"node processes outlived the orchestrator: {left}"
