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


@dataclass(frozen=True)
class Outgoing:
    """A message a behaviour wants sent: on ``stream`` (the key below ``skytow/<run>/``),
    of ``kind`` (a codec kind), with ``body`` (the kind's fields; the runner adds the header)."""

    stream: str
    kind: str
    body: Mapping[str, Any]


class Received(Protocol):
    """What a behaviour reads from a delivered message (``transport.codec.Message``)."""

    kind: str
    sender: str
    seq: int
    t_s: float
    deliver_s: float
    body: Mapping[str, Any]


class Behaviour(Protocol):
    name: str
    subscriptions: tuple[str, ...]
    publications: tuple[str, ...]

    def step(self, now_s: float, inbox: Sequence[Received]) -> list[Outgoing]: ...

    def next_wakeup_s(self) -> float | None: ...

    def stats(self) -> dict[str, Any]: ...


def event(node: str, level: str, text: str) -> Outgoing:
    """A run event (node up/down, watchdog stop, singularity or tension warning)."""
    return Outgoing("event", "event", {"level": level, "text": text, "node": node})
