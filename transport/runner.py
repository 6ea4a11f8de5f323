"""What every node does around its behaviour, with no network in it.

:class:`NodeRunner` decodes and checks what arrives, hands the behaviour the messages whose
time has come in a deterministic order, and turns what the behaviour returns into wire
messages: it numbers them per stream and applies each stream's link model (loss, delay,
duplication). The in-process simulation and the Zenoh node process both drive this class,
so a message goes through exactly the same code in both.

A message is identified by its :data:`MessageKey` ``(stream, sender, seq, deliver_s)``:
two copies of one duplicated message differ in ``deliver_s`` only, or, with equal delays (a
link without jitter), not at all: then the receiver refuses the second copy as a duplicate.

:class:`Scheduler` is the sim-time clock owner (DESIGN.md, "Time"): a conservative
discrete-event scheme. It grants an instant ``t`` to the nodes that have something due at
``t`` (a message whose delivery time has come, or a wake-up), listing exactly which messages
each must apply; it computes the next grant only once every granted node has reported what
it sent. Messages sent at ``t`` that are due at ``t`` (zero delay) are applied in a further
grant at the same ``t`` (a micro-step), so zero latency means the ideal sampled system (11).

A node is granted an instant only once nothing else due at that instant can still send it
something for the same instant: if the planner and the agents are both due at ``t_h`` (the
measurement), the planner goes first and each agent then applies the measurement and the
planner's command in one step, instead of one grant for each. What may cause what at the
same instant is the graph of the streams: a message on a stream a node subscribes to may make
it send on any of its publications, unless the stream graph narrows that
(:mod:`transport.graph`: the plant never answers a command at the same instant: its truth
goes out at its sample instants, which are wake-ups). Where the nodes due at ``t`` could all
feed each other, all of them are granted together, as without the graph.

The link model narrows it further (lookahead, as in Chandy-Misra-Bryant simulation): a stream
whose smallest delay is positive (:func:`smallest_delay_s`: a latency larger than any jitter
below it) cannot carry anything sent at ``t`` to a receiver at ``t``, so the walk of what may
cause what at one instant stops there. With a latency on the wireless links, the plant's
scheduled application at ``t`` then waits for the agents' commands at ``t`` (its truth reaches
the sensor at ``t``, but the sensor's measurement reaches no one before ``t`` plus the latency),
and both are applied in one grant instead of two.

A node granted alone also gets a horizon ``until_s``: the earliest instant at which anything
else could happen (another node's wake-up, a message due, the end, a fault). As long as it
sends nothing, it may step again at each of its own wake-ups before the horizon without
asking (:meth:`NodeRunner.step_until`): exactly the grants the clock would have sent it, one
round trip each, saved (the plant applying the robots' commands at ``t_h`` and then sampling
at ``t_(h+1)`` is one grant, not two).
"""

from __future__ import annotations

import heapq
import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

from skytow.transport.behaviour import Behaviour
from skytow.transport.codec import CodecError, Message, decode, encode_outgoing
from skytow.transport.receipt import RejectCounter, SequenceFilter, sender_id, split_sender
from skytow.transport.graph import StreamGraph
from skytow.transport.link import LinkModel, LinkSpec

MessageKey = tuple[str, str, int, float]
# Refused keys remembered for the grants that may list them; far above a run's late copies.
MAX_REFUSED_KEPT = 10_000
# Losses kept one by one per stream (the count is always exact); bounds a node's final report.
MAX_LOST_EVENTS = 10_000
# Grants in a row at one instant before the clock calls it a livelock. A period takes about
# six, a zero-delay chain one more per hop: only a node that keeps asking to be woken at the
# instant it was just granted, sending nothing new, comes anywhere near this.
MAX_GRANTS_PER_INSTANT = 1000


class ClockStuck(RuntimeError):
    """Sim time cannot advance: a node asks to be woken in the past, or at the same instant
    again and again (a livelock). The message names the nodes and the instant."""


def message_key(stream: str, message: Message) -> MessageKey:
    return (stream, message.sender, message.seq, message.deliver_s)


def _delivery_order(key: MessageKey) -> tuple:
    """The order a node applies the messages of one step in: by delivery time, then stream,
    sender and seq (deterministic whatever the order of arrival)."""
    return (key[3], key[0], key[1], key[2])


@dataclass
class LinkStats:
    """Per-stream counts at the sender: messages sent, lost, extra copies, and late
    (delayed by more than one sampling period); ``lost_events`` lists ``(seq, t_s)`` of the
    first ``MAX_LOST_EVENTS`` losses (for the run's recording)."""

    sent: int = 0
    lost: int = 0
    duplicated: int = 0
    late: int = 0
    lost_events: list[tuple[int, float]] = field(default_factory=list)


@dataclass(frozen=True)
class Sent:
    """One copy put on the bus: where, the wire bytes, and its key."""

    stream: str
    data: bytes
    key: MessageKey


class NodeRunner:
    """Runs one behaviour: receive, order, filter, step, number, impair, encode.

    Parameters
    ----------
    behaviour : Behaviour
    links : Mapping[str, LinkModel]
        The link model of each stream the behaviour publishes on; a stream not listed
        uses the clean onboard link.
    senders : Mapping[str, Iterable[str]]
        For each subscribed stream, the node names allowed to publish on it (in any
        incarnation). A message from anyone else is rejected (reason ``sender``) and never
        applied.
    late_after_s : float
        A copy delayed by more than this is counted as late (one sampling period).
    layout : WireLayout, optional
        The vector sizes of the run's system (:class:`transport.codec.WireLayout`; default the
        paper's): a message of other sizes is refused (reason ``shape``).
    """

    def __init__(
        self,
        behaviour: Behaviour,
        *,
        links: Mapping[str, LinkModel],
        senders: Mapping[str, Iterable[str]],
        late_after_s: float,
        layout=None,
    ):
        self.behaviour = behaviour
        self.layout = layout
        self.name = behaviour.name
        self.links = dict(links)
        self.senders = {stream: frozenset(names) for stream, names in senders.items()}
        self.late_after_s = late_after_s
        self.inbox: dict[MessageKey, Message] = {}
        self.sequence = SequenceFilter()
        self.rejects = RejectCounter()
        self.next_seq: Counter[str] = Counter()
        self.link_stats: dict[str, LinkStats] = defaultdict(LinkStats)
        self.applied = 0
        self.unsendable: list[str] = []
        self.sender = self.name
        # Well-formed arrivals refused on receipt (stale or duplicate): a grant may still list
        # one (a legitimate late copy), and then it counts as present and is skipped.
        self.refused: dict[MessageKey, None] = {}

    def set_incarnation(self, incarnation: int) -> None:
        """Sign outgoing messages as incarnation ``incarnation`` of this node (a restart)."""
        self.sender = sender_id(self.name, incarnation)

    # -- receiving ----------------------------------------------------------------------
    def receive(self, stream: str, data: bytes) -> MessageKey | None:
        """Decode and check one arrival; keep it for its delivery time. Never raises.

        A message older than what was applied already (a replay, a late duplicate) is
        rejected and counted now, so nothing unapplied lingers in the inbox.
        """
        try:
            message = decode(data, self.layout)
            allowed = self.senders.get(stream)
            if allowed is None or split_sender(message.sender)[0] not in allowed:
                raise CodecError("sender", f"{stream}: sender {message.sender!r} may not publish here")
        except CodecError as error:
            self.rejects.record(error)
            return None
        key = message_key(stream, message)
        if key in self.inbox or key in self.refused:
            self.rejects.record(CodecError("duplicate", f"{stream}: {key} arrived twice"))
            return None
        verdict = self.sequence.verdict(message, stream)
        if verdict is not None:
            self.rejects.record(verdict)
            self._refuse(key)
            return None
        self.inbox[key] = message
        return key

    def _refuse(self, key: MessageKey) -> None:
        self.refused[key] = None
        if len(self.refused) > MAX_REFUSED_KEPT:
            del self.refused[next(iter(self.refused))]

    def has_all(self, keys: Iterable[MessageKey]) -> bool:
        return all(tuple(key) in self.inbox or tuple(key) in self.refused for key in keys)

    # -- stepping -----------------------------------------------------------------------
    def step(self, now_s: float, keys: Sequence[MessageKey]) -> list[Sent]:
        """Apply exactly the messages ``keys`` at ``now_s`` (sim time) and return the copies
        to put on the bus. ``keys`` must all have been received (:meth:`has_all`).

        A key listed twice is applied once: two copies of a duplicated message with equal
        delays (a link without jitter) have one key, the second copy was refused and counted
        as a duplicate on receipt, and the clock lists the key once for each copy sent."""
        due = sorted(dict.fromkeys(tuple(key) for key in keys), key=_delivery_order)
        arrivals = []
        for key in due:
            if key in self.refused:
                del self.refused[key]  # rejected and counted on receipt
            else:
                arrivals.append((key[0], self.inbox.pop(key)))
        return self._step(now_s, arrivals)

    def step_until(self, now_s: float, keys: Sequence[MessageKey], until_s: float | None) -> tuple[list[Sent], float]:
        """:meth:`step`, then, while nothing was sent, :meth:`step` again with no messages at
        each own wake-up strictly between the last instant and ``until_s`` (a lone grant's
        horizon; None: no horizon). Returns what the last step sent and its instant."""
        sent = self.step(now_s, keys)
        while until_s is not None and not sent:
            wake = self.behaviour.next_wakeup_s()
            if wake is None or not now_s < wake < until_s:
                break
            now_s = wake
            sent = self.step(now_s, ())
        return sent, now_s

    def step_arrivals(self, now_s: float) -> list[Sent]:
        """Wall-clock mode: apply everything received so far, in delivery order."""
        self.refused.clear()
        due = sorted(self.inbox, key=_delivery_order) if len(self.inbox) > 1 else list(self.inbox)
        return self._step(now_s, [(key[0], self.inbox.pop(key)) for key in due])

    def _step(self, now_s: float, arrivals: list[tuple[str, Message]]) -> list[Sent]:
        accepted = []
        for stream, message in arrivals:
            try:
                self.sequence.check(message, stream)
            except CodecError as error:
                self.rejects.record(error)
                continue
            accepted.append(message)
        self.applied += len(accepted)
        out = []
        for outgoing in self.behaviour.step(now_s, accepted):
            out.extend(self._send(now_s, outgoing.stream, outgoing.kind, outgoing.body))
        return out

    def _send(self, now_s: float, stream: str, kind: str, body: Mapping) -> list[Sent]:
        seq = self.next_seq[stream]
        self.next_seq[stream] += 1
        stats = self.link_stats[stream]
        stats.sent += 1
        link = self.links.get(stream)
        delays = link.draw(seq).delays_s if link is not None else (0.0,)
        if not delays:
            stats.lost += 1
            if len(stats.lost_events) < MAX_LOST_EVENTS:
                stats.lost_events.append((seq, now_s))
            return []
        stats.duplicated += len(delays) - 1
        copies = []
        # A measurement leaves the sensor when it is taken: its link delay counts from its
        # sampling instant, not from when this process got round to sending it. In sim time the
        # two are the same instant; in wall time a loaded machine hands the plant's truth to the
        # sensor late, and that lateness is the simulation's, not the link's (it came on top of
        # the latency and made the loop's inputs late: issue 28). Sent later than its delay, it
        # goes at once (its t_s is still when it was sent).
        start_s = float(body["t_sample_s"]) if kind == "measurement" else now_s
        for delay in map(float, delays):
            stats.late += int(delay > self.late_after_s)
            deliver_s = max(now_s, float(start_s + delay))  # start_s + delay when start_s is now (delay >= 0)
            try:
                data = encode_outgoing(kind, sender=self.sender, seq=seq, t_s=now_s, deliver_s=deliver_s, body=body,
                                       layout=self.layout)
            except CodecError as error:
                # Our own behaviour produced something the schema refuses (a velocity out of
                # range, say): it is counted and not sent, and the node carries on.
                self.rejects.record(CodecError(error.reason, f"outgoing {stream}: {error}"))
                self.unsendable.append(str(error))
                return []
            copies.append(Sent(stream, data, (stream, self.sender, seq, deliver_s)))
        return copies

    def counters(self) -> dict:
        """What this node saw and did, for the run summary."""
        return {
            "applied": self.applied,
            # Accepted on receipt but never applied (sim time: never granted, e.g. due after the end).
            "unapplied": len(self.inbox),
            "rejected": self.rejects.as_dict(),
            "unsendable": self.unsendable[:20],
            "links": {
                stream: {"sent": s.sent, "lost": s.lost, "duplicated": s.duplicated, "late": s.late,
                         "lost_events": [list(event) for event in s.lost_events]}
                for stream, s in sorted(self.link_stats.items())
            },
            "behaviour": self.behaviour.stats(),
        }


@dataclass(frozen=True)
class Grant:
    """Sim time ``t_s`` granted to ``work``: node -> the keys it must apply now; with one node,
    ``until_s`` is its horizon (module docstring), else None."""

    step: int
    t_s: float
    work: Mapping[str, tuple[MessageKey, ...]]
    until_s: float | None = None


def smallest_delay_s(spec: LinkSpec) -> float:
    """The smallest delay a copy on a link of ``spec`` can draw (:meth:`LinkModel._delay_s`):
    the latency less a uniform jitter, 0 under a normal jitter (its tail is unbounded), the
    latency under an exponential one (it only adds); never below 0."""
    if spec.jitter_s == 0.0 or spec.jitter_dist == "exponential":
        return max(0.0, float(spec.latency_s))
    if spec.jitter_dist == "uniform":
        return max(0.0, float(spec.latency_s - spec.jitter_s))
    return 0.0


def _surely_later(delay_s: float, end_s: float) -> bool:
    """Whether ``t + delay_s`` lies strictly after ``t`` in floating point for every ``t`` in
    ``[0, end_s]``: a delay of more than an ulp of ``end_s`` is (one below half an ulp of ``t``
    would round back onto ``t``)."""
    return delay_s > math.ulp(abs(end_s))


class Scheduler:
    """The conservative sim-time clock: see the module docstring.

    Parameters
    ----------
    subscriptions : Mapping[str, Sequence[str]]
        Node name -> the streams it subscribes to.
    end_s : float
        Nothing after this sim time is granted.
    publications, reactions : Mapping or None
        Node name -> the streams it publishes, and -> subscribed stream -> the publications it
        may cause at one instant (module docstring; :meth:`transport.graph.NodeSpec.reacts`).
        Without them every node due at an instant is granted at once. :meth:`for_graph` gives
        all three.
    delayed : Iterable[str]
        The streams on which nothing sent at ``t`` can be due at ``t`` (smallest delay > 0,
        module docstring): the same-instant walk does not cross them. Empty (the default):
        every stream may deliver at once, the schedule without lookahead.
    """

    def __init__(self, subscriptions: Mapping[str, Sequence[str]], *, end_s: float,
                 publications: Mapping[str, Sequence[str]] | None = None,
                 reactions: Mapping[str, Mapping[str, Sequence[str]]] | None = None,
                 delayed: Iterable[str] = ()):
        if (publications is None) != (reactions is None):
            raise ValueError("Scheduler: give publications and reactions together, or neither")
        self.delayed = frozenset(delayed)
        if self.delayed and reactions is None:
            raise ValueError("Scheduler: delayed streams narrow the same-instant reactions; give publications "
                             "and reactions too (Scheduler.for_graph)")
        self.publications = {node: tuple(streams) for node, streams in (publications or {}).items()}
        self.reactions = {node: {stream: tuple(out) for stream, out in table.items()}
                          for node, table in (reactions or {}).items()}
        self.nodes = tuple(subscriptions)
        self.receivers: dict[str, list[str]] = defaultdict(list)
        for node, streams in subscriptions.items():
            for stream in streams:
                self.receivers[stream].append(node)
        self.end_s = end_s
        self.pending: list[tuple[float, str, MessageKey]] = []
        # Every node is stepped once at t = 0, before anything was sent.
        self.wakeups: dict[str, float | None] = {node: 0.0 for node in self.nodes}
        self.step = 0
        # The last instant granted and how many grants in a row it has had (a livelock bound).
        self.last_t_s = -math.inf
        self.grants_at_last = 0
        self.outstanding: set[str] = set()
        self._reach: dict[frozenset[str], frozenset[str]] = {}  # :meth:`_reached`

    @classmethod
    def for_graph(cls, graph: StreamGraph, strategy: str, *, end_s: float,
                  wireless: LinkSpec | None = None) -> "Scheduler":
        """The scheduler of a run of ``strategy``, with the same-instant reactions of ``graph``;
        with ``wireless`` (the link spec of ``graph``'s wireless streams), lookahead on them too
        (module docstring). None: no lookahead, every stream may deliver at once."""
        delayed = ()
        if wireless is not None and _surely_later(smallest_delay_s(wireless), end_s):
            delayed = graph.wireless()
        return cls(graph.subscriptions(strategy), end_s=end_s, publications=graph.publications(strategy),
                   reactions=graph.reactions(strategy), delayed=delayed)

    def _reached(self, streams: frozenset[str]) -> frozenset[str]:
        """The nodes that sending on ``streams`` may lead to a message for at this instant.
        The same few questions come every period: each is answered once, until the
        membership changes (:meth:`drop`, :meth:`add`)."""
        if streams not in self._reach:
            self._reach[streams] = frozenset(self._walk(streams))
        return self._reach[streams]

    def _walk(self, streams: Iterable[str]) -> set[str]:
        reached: set[str] = set()
        seen: set[tuple[str, str]] = set()
        frontier = list(streams)
        while frontier:
            stream = frontier.pop()
            if stream in self.delayed:
                continue  # what goes out on it now is due later: no one is fed at this instant
            for receiver in self.receivers.get(stream, ()):
                if (receiver, stream) not in seen:
                    seen.add((receiver, stream))
                    reached.add(receiver)
                    if receiver not in self.reactions:  # what it may send is unknown: anything
                        return {name for receivers in self.receivers.values() for name in receivers}
                    frontier.extend(self.reactions[receiver].get(stream, self.publications[receiver]))
        return reached

    def _held_back(self, woken: set[str], work: Mapping[str, Sequence[MessageKey]]) -> set[str]:
        """The due nodes another due node may still send something for this instant: they wait."""
        if not self.reactions or len(work) < 2:
            return set()
        fed = set()
        for node in work:
            if node not in self.reactions:
                fed |= set(work) - {node}  # a node the graph does not know may feed anyone
                continue
            if node in woken:
                streams = frozenset(self.publications[node])
            else:
                streams = frozenset(out for key in work[node] for out in self.reactions[node].get(key[0], ()))
            fed |= self._reached(streams) - {node}
        held = fed & set(work)
        return set() if held == set(work) else held  # all feeding each other: all at once

    def peek_time_s(self) -> float | None:
        """The instant :meth:`next_grant` would grant now, or None when the run is over."""
        times = [t for t in self.wakeups.values() if t is not None]
        if self.pending:
            times.append(self.pending[0][0])
        return min(times) if times and min(times) <= self.end_s else None

    def next_grant(self, *, limit_s: float = math.inf) -> Grant | None:
        """The next instant and who works at it, or None when the run is over.

        ``limit_s`` caps a lone node's horizon (the clock owner's next fault: nothing may be
        stepped at or after it before the fault has taken effect)."""
        if self.outstanding:
            raise RuntimeError(f"grant {self.step} still waits for {sorted(self.outstanding)}")
        now = self.peek_time_s()
        if now is None:
            return None
        woken = {node for node, t in self.wakeups.items() if t is not None and t <= now}
        if now < self.last_t_s:
            early = sorted(node for node in woken if self.wakeups[node] < self.last_t_s)
            raise ClockStuck(f"sim time cannot go back: {', '.join(early) or 'a message'} due at t = {now!r} s, "
                             f"after the clock granted t = {self.last_t_s!r} s (a behaviour's next_wakeup_s "
                             "must lie ahead of the instant it was stepped at)")
        self.grants_at_last = self.grants_at_last + 1 if now == self.last_t_s else 1
        self.last_t_s = now
        if self.grants_at_last > MAX_GRANTS_PER_INSTANT:
            raise ClockStuck(f"sim time stuck at t = {now!r} s: {MAX_GRANTS_PER_INSTANT} grants in a row at this "
                             f"instant, the last to {', '.join(sorted(woken)) or 'the receivers of its messages'} "
                             "(a node that asks to be woken at the instant it was just stepped at, again and "
                             "again, is a livelock: its next_wakeup_s must move on)")
        work: dict[str, list[MessageKey]] = {node: [] for node in woken}
        due = []
        while self.pending and self.pending[0][0] <= now:
            entry = heapq.heappop(self.pending)
            due.append(entry)
            work.setdefault(entry[1], []).append(entry[2])
        held = self._held_back(woken, work)
        for entry in due:
            if entry[1] in held:
                heapq.heappush(self.pending, entry)  # applied in a later grant at this instant
        for node in held:
            del work[node]
        until = None
        if len(work) == 1:
            (alone,) = work
            others = [t for node, t in self.wakeups.items() if t is not None and node != alone]
            if self.pending:
                others.append(self.pending[0][0])
            # Stepping at w < nextafter(end) is stepping at w <= end, as next_grant would.
            until = min([*others, limit_s, math.nextafter(self.end_s, math.inf)])
        self.step += 1
        self.outstanding = set(work)
        return Grant(self.step, now, {node: tuple(keys) for node, keys in sorted(work.items())}, until)

    def drop(self, node: str) -> None:
        """``node`` died: it is granted nothing more and what was due to it is discarded."""
        self.wakeups.pop(node, None)
        self.outstanding.discard(node)
        self._reach.clear()
        for receivers in self.receivers.values():
            if node in receivers:
                receivers.remove(node)
        self.pending = [entry for entry in self.pending if entry[1] != node]
        heapq.heapify(self.pending)

    def add(self, node: str, subscriptions: Sequence[str], *, at_s: float) -> None:
        """``node`` (re)joined: it is stepped at ``at_s`` and receives what is sent from then on."""
        if node in self.wakeups:
            raise RuntimeError(f"{node!r} is scheduled already; drop it before adding it again")
        self.wakeups[node] = at_s
        self._reach.clear()
        for stream in subscriptions:
            self.receivers[stream].append(node)

    def inject(self, key: MessageKey) -> float:
        """A message put by someone outside the schedule (the ROS 2 bridge's reference): due to
        its receivers at its delivery time, or at the last instant granted if that has passed
        (sim time does not go back); returns that instant."""
        at_s = max(float(key[3]), self.last_t_s)
        for receiver in self.receivers.get(key[0], ()):
            heapq.heappush(self.pending, (at_s, receiver, tuple(key)))
        return at_s

    def done(self, node: str, sent: Iterable[MessageKey], next_wakeup_s: float | None) -> None:
        """``node`` finished the current grant, having put ``sent`` on the bus."""
        if node not in self.outstanding:
            raise RuntimeError(f"{node!r} reported for grant {self.step} but was not granted")
        self.outstanding.discard(node)
        self.wakeups[node] = next_wakeup_s
        for key in sent:
            stream, deliver_s = key[0], key[3]
            for receiver in self.receivers.get(stream, ()):
                heapq.heappush(self.pending, (deliver_s, receiver, tuple(key)))
