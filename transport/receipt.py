"""What a receiver checks of a message the codec let in: who sent it in which incarnation
(``agent-2@3``), whether it is stale or a duplicate of that sender's stream, and the count of
what was rejected, by reason (:data:`skytow.transport.codec.REJECT_REASONS`)."""

from __future__ import annotations

import functools
from collections import Counter

from skytow.transport.codec import CodecError, Message


INCARNATION_MARK = "@"
# Distinct senders whose split is remembered: a run has a handful (node x incarnation); a
# flood of forged names only cycles the cache.
SPLIT_SENDER_CACHE = 1024


@functools.lru_cache(maxsize=SPLIT_SENDER_CACHE)
def split_sender(sender: str) -> tuple[str, int]:
    """``"agent-2@3"`` -> ``("agent-2", 3)``; a sender without a mark is incarnation 0.

    A node process that is restarted numbers its messages from 0 again; its incarnation
    (how many times it was started before, or any larger number) keeps its new messages
    ahead of the old ones: a receiver orders a sender's messages by ``(incarnation, seq)``.
    A mark not followed by a plain decimal number is part of the name (an unknown sender).
    Each arrival asks this three times (the sender check, and the sequence filter on receipt
    and when applied): the answers are cached, a C-level lookup instead of a Python call.
    """
    name, mark, number = sender.rpartition(INCARNATION_MARK)
    if mark and number.isascii() and number.isdigit() and (number == "0" or not number.startswith("0")) and name:
        return name, int(number)
    return sender, 0


def sender_id(node: str, incarnation: int = 0) -> str:
    """The ``sender`` field of node ``node`` in its ``incarnation`` (0: the plain name)."""
    if incarnation < 0:
        raise ValueError(f"incarnation: expected an int >= 0, got {incarnation}")
    return node if incarnation == 0 else f"{node}{INCARNATION_MARK}{incarnation}"


class SequenceFilter:
    """Rejects stale and duplicate messages per (sender node, kind, stream).

    ``stream`` separates independent sequences of one sender and kind, e.g. the planner's
    command streams to robots 1, 2 and 3 (``stream=str(robot)``). A sender's messages are
    ordered by ``(incarnation, seq)`` (:func:`split_sender`): a restarted node is accepted
    from its first message on, and anything from its earlier life is stale from then on.
    """

    def __init__(self) -> None:
        self._last: dict[tuple[str, str, str], tuple[int, int]] = {}

    def verdict(self, msg: Message, stream: str = "") -> CodecError | None:
        """What :meth:`check` would raise for ``msg`` now, without remembering anything."""
        node, incarnation = split_sender(msg.sender)
        last = self._last.get((node, msg.kind, stream))
        if last is None or (incarnation, msg.seq) > last:
            return None
        if (incarnation, msg.seq) == last:
            return CodecError("duplicate", f"{msg.kind}.seq from {msg.sender!r}: expected > {last[1]}, got {msg.seq} again")
        if incarnation < last[0]:
            return CodecError("stale", f"{msg.kind} from {msg.sender!r}: incarnation {incarnation} of {node!r} "
                                       f"was replaced by incarnation {last[0]}")
        return CodecError("stale", f"{msg.kind}.seq from {msg.sender!r}: expected > {last[1]}, got {msg.seq}")

    def check(self, msg: Message, stream: str = "") -> None:
        """Accept ``msg`` (remember its seq) or raise CodecError("stale" | "duplicate")."""
        node, incarnation = split_sender(msg.sender)
        key = (node, msg.kind, stream)
        last = self._last.get(key)
        if last is not None and (incarnation, msg.seq) <= last:
            raise self.verdict(msg, stream)  # which error, said in one place
        self._last[key] = (incarnation, msg.seq)

    def last_accepted(self, sender: str, kind: str, stream: str = "") -> int | None:
        """The last accepted seq of ``sender``'s node for that stream, or None if none yet."""
        last = self._last.get((split_sender(sender)[0], kind, stream))
        return None if last is None else last[1]


class RejectCounter:
    """Counts rejected messages by reason."""

    def __init__(self) -> None:
        self._counts: Counter[str] = Counter()

    def record(self, error: CodecError) -> None:
        self._counts[error.reason] += 1

    def count(self, reason: str) -> int:
        return self._counts[reason]

    @property
    def total(self) -> int:
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """Reason -> count, only reasons seen, sorted by reason (for summary.json)."""
        return dict(sorted(self._counts.items()))
