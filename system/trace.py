"""The trace of a run: what the plant really did at each sampling instant, and the commands.

Rows are samples ``h = 0..N``. A :class:`TraceRecorder` listens to the bus (the in-process
bus or Zenoh: the same bytes) and builds the :class:`Trace` from ``truth`` and
``command/robot/<i>`` messages, so both runners produce their traces the same way.
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from skytow.transport.codec import CodecError, decode
import skytow.plant  # noqa: F401  (its system registry installs the default wire layout: transport names no system)
from skytow.plant.system import default_system

# The stream of the plant's truth, which the trace is built from with the commands it applies
# (the run's system's command/robot/<i>, TraceRecorder).
TRUTH = "truth"
# |e| below which a run counts as converged (the "time to |e| < 1e-6").
CONVERGED_ERROR = 1e-6
# The trace journal (:class:`TraceJournal`): its first line, and each record's head (the
# orchestrator's wall clock when the message came, Unix s; the stream name's and the
# message's lengths in bytes).
JOURNAL_MAGIC = b"skytow trace journal 1\n"
_RECORD = struct.Struct("<dHI")
# A journal's buffer reaches the file at least this often while messages come (and on every
# look of the orchestrator's loop): a ``kill -9`` loses at most about this much of the trace.
JOURNAL_FLUSH_S = 0.5


@dataclass
class Trace:
    """Per sample ``h = 0..N``: ``t_s`` (N+1,), ``q`` (N+1, 9), ``error_norm`` (N+1,);
    per period ``h = 0..N-1``: ``gain_per_s`` (N,) the gain of robot 1's command for sample h
    (None where no command for h reached the robot) and ``u`` (N, 9) the commanded velocities
    (NaN where missing)."""

    strategy: str
    period_s: float
    t_s: list[float]
    q: list[list[float]]
    error_norm: list[float]
    gain_per_s: list[float | None]
    u: list[list[float]]
    events: list[dict] = field(default_factory=list)
    # Every data message the recorder saw, in arrival order: (stream, sender, seq, t_s,
    # deliver_s); the link latency of a copy is deliver_s - t_s (sim time).
    deliveries: list[tuple[str, str, int, float, float]] = field(default_factory=list)
    # With a path (docs/paths.md): q^d(t_h) per sample (N+1, 9) and |q(t_h) - q^d(t_h)| (N+1,),
    # which is then also ``error_norm`` (the law's error is q - q^d).
    reference: list[list[float]] | None = None
    tracking_error: list[float] | None = None
    # With a path: the reference's last waypoint time (s), where q^d comes to rest.
    reference_end_s: float | None = None
    # The column names of q and u (the system's, plant.system; the default system's by default)
    # and, per sample, the robots' coordinates p the plant reported (N+1, n_p; None where the
    # system's traces do not keep them, System.trace_keeps_p).
    q_names: tuple[str, ...] = field(default_factory=lambda: default_system().q_names)
    u_names: tuple[str, ...] = field(default_factory=lambda: default_system().u_names())
    p: list[list[float]] | None = None

    def time_to_error_s(self, threshold: float = CONVERGED_ERROR) -> float | None:
        """The first sampling instant with ``|e| < threshold``, or None if never."""
        for t, error in zip(self.t_s, self.error_norm):
            if error < threshold:
                return t
        return None

    def time_to_cover_s(self, threshold: float = CONVERGED_ERROR) -> float | None:
        """With a path: the first sampling instant at or after the reference's last waypoint
        time with ``|q - q^d| < threshold`` (the load has arrived), or None if never (or no path)."""
        if self.reference_end_s is None or self.tracking_error is None:
            return None
        # A sample within 1 ns of the end time is at it (the instants are h T in float64).
        for t, error in zip(self.t_s, self.tracking_error):
            if t >= self.reference_end_s - 1e-9 and error < threshold:
                return t
        return None

    def to_dict(self) -> dict:
        return {
            "strategy": self.strategy, "period_s": self.period_s, "t_s": self.t_s,
            "error_norm": self.error_norm, "gain": self.gain_per_s, "q": self.q,
            "u": [[None if math.isnan(x) else x for x in row] for row in self.u],
        } | ({} if self.reference is None else {"reference": self.reference, "tracking_error": self.tracking_error}) \
          | ({} if self.p is None else {"p": self.p, "q_names": list(self.q_names)})


class TraceRecorder:
    """Collects ``truth``, ``command/robot/<i>`` and ``event`` messages into a :class:`Trace`."""

    def __init__(self, *, strategy: str, period_s: float, periods: int, q_ref: np.ndarray, reference=None,
                 sample_time_s=None, system=None):
        """``reference`` (an :class:`agents.reference.Reference`, optional): the path tracked;
        the error is then ``q(t_h) - q^d(t_h)`` at the true sampling instants. ``sample_time_s``
        (the schedule ``h -> t_h``, optional): the instant of truth ``h``, which a plant that woke
        late sends after it (without it, the truth's send time, the same in sim time). ``system``
        (a :class:`plant.system.System`; None: the default system, the paper's) gives the sizes,
        the agents, the wire layout of the messages and the trace's columns."""
        self.strategy, self.period_s, self.periods = strategy, period_s, periods
        self.sample_time_s = sample_time_s
        self.reference = reference
        self.system = system = default_system() if system is None else system
        self.layout = system.wire_layout()
        self.rows = system.rows_per_agent
        self.robot_commands = frozenset(f"command/robot/{i}" for i in system.agents)
        self.q_ref = np.asarray(q_ref, dtype=float)
        self.truth: dict[int, tuple[float, np.ndarray]] = {}
        self.p: dict[int, np.ndarray] = {}
        self.gain: dict[int, float] = {}
        self.u = np.full((periods, system.n_p), np.nan)
        self.events: list[dict] = []
        self.deliveries: list[tuple[str, str, int, float, float]] = []
        self.undecodable = 0

    def receive(self, stream: str, data: bytes) -> None:
        try:
            message = decode(data, self.layout)
        except CodecError:
            self.undecodable += 1
            return
        body = message.body
        self.deliveries.append((stream, message.sender, message.seq, message.t_s, message.deliver_s))
        if stream == TRUTH:
            h = int(body["h"])
            t_h = message.t_s if self.sample_time_s is None else self.sample_time_s(h)
            self.truth.setdefault(h, (t_h, np.asarray(body["q"], dtype=float)))
            self.p.setdefault(h, body["p"])
        elif stream in self.robot_commands:
            h, robot = int(body["h"]), int(body["robot"])
            # A watchdog stop carries gain 0: it is not the command of sample h.
            if 0 <= h < self.periods and body["gain_per_s"] > 0:
                self.u[h, self.rows * (robot - 1) : self.rows * robot] = body["u"]
                if robot == 1:
                    self.gain.setdefault(h, float(body["gain_per_s"]))
        elif stream == "event":
            self.events.append({"t_s": message.t_s, "node": body["node"], "level": body["level"], "text": body["text"]})

    def replay(self, path: Path) -> None:
        """Receive every message of the journal at ``path``, in the order it was written."""
        for _, stream, data in read_journal(path):
            self.receive(stream, data)

    def trace_so_far(self) -> Trace:
        """The trace up to the last sample ``h`` with every sample ``0..h`` received (a journal
        of a run cut short: a killed orchestrator's). Raises if not even sample 0 came."""
        last = -1
        while last + 1 in self.truth and last + 1 <= self.periods:
            last += 1
        if last < 0:
            raise RuntimeError("the trace has no sample at all (no truth for h = 0)")
        self.periods = last
        self.u = self.u[:last]
        self.truth = {h: truth for h, truth in self.truth.items() if h <= last}
        return self.trace()

    def trace(self) -> Trace:
        missing = [h for h in range(self.periods + 1) if h not in self.truth]
        if missing:
            raise RuntimeError(f"the trace lacks the plant's truth for samples {missing[:5]}...")
        rows = [self.truth[h] for h in range(self.periods + 1)]
        q = [row[1] for row in rows]
        reference = None if self.reference is None else [self.reference.q(row[0]) for row in rows]
        targets = [self.q_ref] * len(q) if reference is None else reference
        errors = [float(np.linalg.norm(x - target)) for x, target in zip(q, targets)]
        return Trace(
            strategy=self.strategy, period_s=self.period_s,
            t_s=[row[0] for row in rows], q=[x.tolist() for x in q],
            error_norm=errors,
            reference=None if reference is None else [x.tolist() for x in reference],
            tracking_error=None if reference is None else errors,
            reference_end_s=None if self.reference is None else float(self.reference.end_s),
            gain_per_s=[self.gain.get(h) for h in range(self.periods)],
            u=self.u.tolist(), events=self.events,
            deliveries=sorted(self.deliveries, key=lambda d: (d[3], d[0], d[1], d[2], d[4])),
            q_names=self.system.q_names, u_names=self.system.u_names(),
            p=[np.asarray(self.p[h]).tolist() for h in range(self.periods + 1)] if self.system.trace_keeps_p else None,
        )


class TraceJournal:
    """What a run's trace is made of, appended to a file as it comes: every data message the
    orchestrator records (the stream and the wire bytes, undecoded), so that nothing of the
    trace grows in memory however long the run, and a ``kill -9`` of the orchestrator loses
    at most the last :data:`JOURNAL_FLUSH_S` of it. :meth:`TraceRecorder.replay` reads it
    back into the same trace the messages would have made in memory (the same order, the
    same bits).

    The file: :data:`JOURNAL_MAGIC`, then records of ``<dHI`` (arrival, Unix s; the stream's
    length; the message's length), the stream (UTF-8) and the message. :func:`read_journal`
    stops at a record cut short (the last one of a killed run)."""

    def __init__(self, path: Path, *, clock=time.time):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._clock = clock
        self._file = open(self.path, "wb")
        self._file.write(JOURNAL_MAGIC)
        self._file.flush()
        self.records = 0
        self.bytes = len(JOURNAL_MAGIC)
        self._flushed_at = clock()
        self._dirty = False

    def write(self, stream: str, data: bytes) -> None:
        name = stream.encode()
        now = self._clock()
        record = _RECORD.pack(now, len(name), len(data)) + name + data
        self._file.write(record)
        self.records += 1
        self.bytes += len(record)
        self._dirty = True
        if now - self._flushed_at >= JOURNAL_FLUSH_S:
            self.flush()

    def flush_due(self) -> None:
        """Flush if anything waits and :data:`JOURNAL_FLUSH_S` has passed since the last flush."""
        if self._dirty and self._clock() - self._flushed_at >= JOURNAL_FLUSH_S:
            self.flush()

    def flush(self) -> None:
        if not self._file.closed:
            self._file.flush()
        self._flushed_at = self._clock()
        self._dirty = False

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> "TraceJournal":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


def read_journal(path: Path) -> Iterator[tuple[float, str, bytes]]:
    """``(arrival Unix s, stream, message bytes)`` of each whole record of the journal at
    ``path`` (:class:`TraceJournal`), in order; a last record cut short is left out."""
    with open(path, "rb") as handle:
        head = handle.read(len(JOURNAL_MAGIC))
        if head != JOURNAL_MAGIC:
            raise ValueError(f"{path}: not a skytow trace journal (it starts {head[:24]!r}, "
                             f"expected {JOURNAL_MAGIC!r})")
        while True:
            fixed = handle.read(_RECORD.size)
            if len(fixed) < _RECORD.size:
                return
            arrival, name_length, data_length = _RECORD.unpack(fixed)
            body = handle.read(name_length + data_length)
            if len(body) < name_length + data_length:
                return
            yield arrival, body[:name_length].decode(), body[name_length:]

