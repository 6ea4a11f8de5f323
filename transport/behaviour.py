"""The contract between a node's behaviour and whatever runs it.

A behaviour is a pure object: no Zenoh, no clock of its own. A runner (the in-process
simulation, or a node process on the bus) calls ``step(now_s, inbox)`` with the messages
whose delivery time has come, in a deterministic order, and publishes what it returns;
``next_wakeup_s()`` tells the runner when the behaviour wants to be stepped again without
any message (a sample instant, a command expiry, a watchdog).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Protocol, Sequence

from skytow.transport.codec import Message


@dataclass(frozen=True)
class Outgoing:
    """A message a behaviour wants sent: on ``stream`` (the key below ``skytow/<run>/``),
    of ``kind`` (a codec kind), with ``body`` (the kind's fields; the runner adds the header)."""

    stream: str
    kind: str
    body: Mapping[str, Any]


# What a behaviour reads from a delivered message: kind, sender, seq, t_s, deliver_s, body.
Received = Message


class Behaviour(Protocol):
    """A node's behaviour. Its ``subscriptions`` and ``publications`` are its entry in the
    stream graph (:data:`transport.graph.GRAPH`), which also holds its same-instant reactions.
    The node kinds subclass it, so they inherit :meth:`warm_up`."""

    name: str
    subscriptions: tuple[str, ...]
    publications: tuple[str, ...]

    def step(self, now_s: float, inbox: Sequence[Received]) -> list[Outgoing]: ...

    def next_wakeup_s(self) -> float | None: ...

    def stats(self) -> dict[str, Any]: ...

    def warm_up(self) -> None:
        """Pay one-off costs (compilation, first-call caches) before the clock starts; a node
        process calls it once its session is up. Default: nothing to warm."""


def event(node: str, level: str, text: str) -> Outgoing:
    """A run event (node up/down, watchdog stop, singularity or tension warning)."""
    return Outgoing("event", "event", {"level": level, "text": text, "node": node})
