"""Versioned msgpack messages: the one place the wire format is defined.

Wire format (schema version 2)
------------------------------
Every message is a single msgpack map with string keys. The header and the payload fields
share the top level (a flat map, no nesting):

=============  =======  ==============================================================
key            type     meaning
=============  =======  ==============================================================
``v``          int      schema version, must equal :data:`SCHEMA_VERSION`
``kind``       str      one of the kinds in :data:`KINDS` (``truth``, ``measurement``,
                        ``command``, ``plan``, ``event``; more via :func:`register_kind`)
``sender``     str      node name, 1..64 characters; a restarted node adds its
                        incarnation: ``agent-2@1`` (see :func:`split_sender`)
``seq``        int      >= 0, per sender, per stream; rises by one per message sent
``t_s``        float    simulated send time, s, finite, >= 0
``deliver_s``  float    simulated time at which the receiver may apply it, s, finite,
                        >= ``t_s``; set by the sender's link model (:mod:`transport.link`)
=============  =======  ==============================================================

Payload fields per kind are in the table :data:`KINDS` (printed by :func:`describe_kinds`).
Vectors are msgpack arrays of floats (ints are accepted and converted). The load
configuration is ``q = [alpha_1, alpha_2, alpha_3, x, y, z, phi, theta, psi]`` (rad, m).
Simulated time travels here, never in Zenoh's own timestamp.

Decoded representation
----------------------
:func:`decode` returns a :class:`Message`, a frozen dataclass whose ``body`` is a read-only
mapping. Vector fields are numpy ``float64`` arrays of shape ``(n,)`` with
``writeable=False`` (ready for numerics, immutable in place); scalars are Python ``int``,
``float`` or ``str``. Because numpy arrays have no single truth value, ``Message`` compares
by identity; compare ``m.to_wire()`` dictionaries instead.

Errors
------
Anything wrong raises :class:`CodecError` (a ``ValueError``) whose ``reason`` is one of
:data:`REJECT_REASONS`; :func:`decode` raises nothing else, for any input bytes.
"""

from __future__ import annotations

import functools
import math
import operator
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, NamedTuple, Protocol

import msgpack
import numpy as np

SCHEMA_VERSION = 2
# What each earlier version lacked, for the reason a message of that version is refused.
RETIRED_VERSIONS = {
    1: "version 1 (skytow before delay compensation) sent the planner's commands as three "
       "'command' messages on command/planner/<i>, without the instant they apply at",
}

# A message is at most a few kilobytes (an event text is <= 2000 characters); anything much
# larger is garbage or an attack, refused before msgpack allocates for it.
MAX_MESSAGE_BYTES = 64 * 1024
MAX_SENDER_CHARS = 64
MAX_EVENT_TEXT_CHARS = 2000
MAX_NODE_CHARS = 64
# Largest integer msgpack can carry (uint64).
MAX_WIRE_INT = 2**64 - 1

# The paper's kinematic planner asks for k |A e| with k up to 1/T = 100/s: tens of m/s far
# from the reference. The bound only refuses garbage.
MAX_ROBOT_SPEED_M_PER_S = 1000.0
MAX_GAIN_PER_S = 1.0e6
MAX_POSITION_M = 1.0e3
ROBOT_IDS = (1, 2, 3)
EVENT_LEVELS = ("info", "warning", "error")

REJECT_REASONS = (
    "malformed",  # not msgpack, not a map, trailing bytes, too large, non-string keys
    "version",  # v missing or not SCHEMA_VERSION
    "kind",  # unknown kind
    "field",  # missing or extra field
    "type",  # wrong type (e.g. str where a number belongs, bool for int)
    "shape",  # vector of the wrong length
    "non_finite",  # NaN or inf
    "range",  # a value out of its documented range
    "stale",  # seq lower than the last accepted one (SequenceFilter)
    "duplicate",  # seq equal to the last accepted one (SequenceFilter)
    "sender",  # a sender not allowed on that stream (transport.runner.NodeRunner)
)

HEADER_FIELDS = ("v", "kind", "sender", "seq", "t_s", "deliver_s")


class CodecError(ValueError):
    """A message could not be encoded, decoded or accepted.

    Attributes
    ----------
    reason : str
        A short stable code, one of :data:`REJECT_REASONS`; use it for counters.
    """

    def __init__(self, reason: str, message: str) -> None:
        if reason not in REJECT_REASONS:
            raise ValueError(f"CodecError reason: expected one of {REJECT_REASONS}, got {reason!r}")
        super().__init__(message)
        self.reason = reason


# --------------------------------------------------------------------------- field specs


def _is_number(value: Any) -> bool:
    """True for ints and floats (Python or numpy), never for bools."""
    if isinstance(value, (bool, np.bool_)):
        return False
    return isinstance(value, (int, float, np.integer, np.floating))


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _to_float(path: str, value: Any) -> float:
    """Convert a number to a finite float, or raise ``type`` / ``non_finite``."""
    if not _is_number(value):
        raise CodecError("type", f"{path}: expected a number, got {type(value).__name__}")
    try:
        number = float(value)
    except OverflowError:
        raise CodecError("range", f"{path}: expected a float-sized number, got {value}") from None
    if not math.isfinite(number):
        raise CodecError("non_finite", f"{path}: expected a finite number, got {number}")
    return number


class FieldSpec(Protocol):
    """A payload field: validates and normalises one value, raising CodecError.

    A spec may also say what the wire's common case is (exact Python types, in range), so
    that such values skip the full path: as Python source, ``fast_source(v, const)``, which
    the per-kind fast paths inline (:class:`_FastPlan`; the built-in specs do this), or as
    ``fast(value)``, called from them: the same result as :meth:`validate`, or :data:`SLOW`
    whenever it is not sure. Anything else takes the full path, which names what is wrong.
    """

    def validate(self, path: str, value: Any) -> Any: ...

    def describe(self) -> str: ...


# "Not sure: take the full path" (FieldSpec.fast).
SLOW = object()
_JUST_FLOAT = {float}


@dataclass(frozen=True)
class IntField:
    """An integer in ``[min_value, max_value]``, or one of ``choices`` when given."""

    min_value: int = 0
    max_value: int = MAX_WIRE_INT
    choices: tuple[int, ...] | None = None

    def validate(self, path: str, value: Any) -> int:
        if not _is_int(value):
            raise CodecError("type", f"{path}: expected an int, got {type(value).__name__}")
        number = int(value)
        if self.choices is not None and number not in self.choices:
            raise CodecError("range", f"{path}: expected one of {self.choices}, got {number}")
        if not self.min_value <= number <= self.max_value:
            raise CodecError(
                "range", f"{path}: expected an int in [{self.min_value}, {self.max_value}], got {number}"
            )
        return number

    def fast_source(self, v: str, const) -> str:
        """The wire's common case as a Python expression on the variable ``v``, which is then
        its own decoded value (:class:`FieldSpec`); ``const(x)`` names a constant for the
        generated code. NaN fails every comparison and inf fails ``isfinite``."""
        test = f"type({v}) is int and {const(self.min_value)} <= {v} <= {const(self.max_value)}"
        return test if self.choices is None else f"{test} and {v} in {const(self.choices)}"

    def describe(self) -> str:
        if self.choices is not None:
            return f"int in {set(self.choices)}"
        upper = "" if self.max_value == MAX_WIRE_INT else f" and <= {self.max_value}"
        return f"int >= {self.min_value}{upper}"


@dataclass(frozen=True)
class FloatField:
    """A finite float with optional bounds; ``*_exclusive`` makes a bound strict."""

    min_value: float | None = None
    max_value: float | None = None
    min_exclusive: bool = False
    max_exclusive: bool = False

    def validate(self, path: str, value: Any) -> float:
        number = _to_float(path, value)
        too_low = self.min_value is not None and (
            number < self.min_value or (self.min_exclusive and number == self.min_value)
        )
        too_high = self.max_value is not None and (
            number > self.max_value or (self.max_exclusive and number == self.max_value)
        )
        if too_low or too_high:
            raise CodecError("range", f"{path}: expected a float {self.describe_bounds()}, got {number!r}")
        return number

    def fast_source(self, v: str, const) -> str:
        """The common case as an expression on ``v`` (see :meth:`IntField.fast_source`)."""
        test = f"type({v}) is float and isfinite({v})"
        if self.min_value is not None:
            test += f" and {v} {'>' if self.min_exclusive else '>='} {const(self.min_value)}"
        if self.max_value is not None:
            test += f" and {v} {'<' if self.max_exclusive else '<='} {const(self.max_value)}"
        return test

    def describe_bounds(self) -> str:
        parts = []
        if self.min_value is not None:
            parts.append(f"{'>' if self.min_exclusive else '>='} {self.min_value}")
        if self.max_value is not None:
            parts.append(f"{'<' if self.max_exclusive else '<='} {self.max_value}")
        return " and ".join(parts) if parts else "(any finite)"

    def describe(self) -> str:
        return f"float {self.describe_bounds()}"


@dataclass(frozen=True)
class StrField:
    """A string of ``min_chars..max_chars`` characters, or one of ``choices`` when given."""

    max_chars: int
    min_chars: int = 0
    choices: tuple[str, ...] | None = None

    def validate(self, path: str, value: Any) -> str:
        if not isinstance(value, str):
            raise CodecError("type", f"{path}: expected a str, got {type(value).__name__}")
        if self.choices is not None and value not in self.choices:
            raise CodecError("range", f"{path}: expected one of {self.choices}, got {value[:80]!r}")
        if not self.min_chars <= len(value) <= self.max_chars:
            raise CodecError(
                "range",
                f"{path}: expected {self.min_chars}..{self.max_chars} characters, got {len(value)}",
            )
        return value

    def fast_source(self, v: str, const) -> str:
        """The common case as an expression on ``v`` (see :meth:`IntField.fast_source`)."""
        test = f"type({v}) is str and {const(self.min_chars)} <= len({v}) <= {const(self.max_chars)}"
        return test if self.choices is None else f"{test} and {v} in {const(self.choices)}"

    def describe(self) -> str:
        if self.choices is not None:
            return f"str in {set(self.choices)}"
        return f"str of {self.min_chars}..{self.max_chars} chars"


@dataclass(frozen=True)
class Bound:
    """``|value| <= limit`` (or ``< limit`` when ``strict``), with a unit for messages."""

    limit: float
    strict: bool = False
    unit: str = ""

    def holds(self, number: float) -> bool:
        return abs(number) < self.limit if self.strict else abs(number) <= self.limit

    def describe(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        return f"|value| {'<' if self.strict else '<='} {self.limit}{unit}"


@dataclass(frozen=True)
class VectorField:
    """An array of ``length`` finite numbers, decoded as a read-only float64 array.

    ``bounds`` is None (finite only) or one :class:`Bound` per element; ``names`` labels
    the elements in error messages.
    """

    length: int
    bounds: tuple[Bound, ...] | None = None
    names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        # The fast path's limits: |x| <= limit, a strict bound as the float just below it.
        limits = None
        if self.bounds is not None:
            limits = tuple(math.nextafter(b.limit, 0.0) if b.strict else b.limit for b in self.bounds)
        object.__setattr__(self, "_limits", limits)

    def validate(self, path: str, value: Any) -> np.ndarray:
        items = self._items(path, value)
        # The wire's own case, floats all finite and in bounds, checked in a few C-level
        # passes; anything else (ints, a bad value) takes the element-by-element path below,
        # which names the offending element. :meth:`validate_reference` is that path alone.
        if all(type(item) is float for item in items) and all(map(math.isfinite, items)) and (
            self._limits is None or all(abs(item) <= limit for item, limit in zip(items, self._limits))
        ):
            numbers = np.array(items, dtype=np.float64)
            numbers.setflags(write=False)
            return numbers
        return self._validate_items(path, items)

    def fast_source(self, v: str, const) -> str:
        """A list of ``length`` finite floats within bounds, as an expression on ``v``, every
        pass in C (map over builtins); it decodes to ``frozen_array(v)``, exactly its items
        (see :meth:`IntField.fast_source`)."""
        test = (f"type({v}) is list and len({v}) == {const(self.length)} and set(map(type, {v})) == JUST_FLOAT"
                f" and all(map(isfinite, {v}))")
        return test if self._limits is None else f"{test} and all(map(le, map(abs, {v}), {const(self._limits)}))"

    fast_result = staticmethod(lambda v: f"frozen_array({v})")

    def validate_reference(self, path: str, value: Any) -> np.ndarray:
        """The slow, obvious validation, element by element (the tests' reference)."""
        return self._validate_items(path, self._items(path, value))

    def _validate_items(self, path: str, items: list[Any]) -> np.ndarray:
        numbers = np.empty(self.length, dtype=np.float64)
        for index, item in enumerate(items):
            label = f"{path}[{index}]" + (f" ({self.names[index]})" if self.names else "")
            number = _to_float(label, item)
            if self.bounds is not None and not self.bounds[index].holds(number):
                raise CodecError("range", f"{label}: expected {self.bounds[index].describe()}, got {number!r}")
            numbers[index] = number
        numbers.setflags(write=False)
        return numbers

    def _items(self, path: str, value: Any) -> list[Any]:
        if isinstance(value, np.ndarray):
            if value.ndim != 1:
                raise CodecError("shape", f"{path}: expected shape ({self.length},), got {value.shape}")
            value = value.tolist()
        # msgpack's ExtType is a namedtuple: refuse it before it passes for a 2-vector.
        if not isinstance(value, (list, tuple)) or isinstance(value, msgpack.ExtType):
            raise CodecError("type", f"{path}: expected an array of {self.length} numbers, got {type(value).__name__}")
        if len(value) != self.length:
            raise CodecError("shape", f"{path}: expected {self.length} numbers, got {len(value)}")
        return list(value)

    def describe(self) -> str:
        return f"{self.length} floats" + (" (bounded)" if self.bounds else "")


# --------------------------------------------------------------------------- the kinds table

_ALPHA = Bound(math.pi, unit="rad")
_POSITION = Bound(MAX_POSITION_M, unit="m")
_ROLL_YAW = Bound(2.0 * math.pi, unit="rad")
_PITCH = Bound(math.pi / 2.0, strict=True, unit="rad")
Q_BOUNDS = (_ALPHA, _ALPHA, _ALPHA, _POSITION, _POSITION, _POSITION, _ROLL_YAW, _PITCH, _ROLL_YAW)
Q_NAMES = ("alpha_1", "alpha_2", "alpha_3", "x", "y", "z", "phi", "theta", "psi")
Q_FIELD = VectorField(9, bounds=Q_BOUNDS, names=Q_NAMES)
SAMPLE_INDEX_FIELD = IntField(min_value=0)

_KINDS: dict[str, Mapping[str, FieldSpec]] = {
    "truth": {
        "h": SAMPLE_INDEX_FIELD,
        "q": Q_FIELD,
        "p": VectorField(9),
        "u": VectorField(9),
    },
    "measurement": {
        "h": SAMPLE_INDEX_FIELD,
        "t_sample_s": FloatField(min_value=0.0),
        "q": Q_FIELD,
    },
    "command": {
        "robot": IntField(choices=ROBOT_IDS),
        "h": SAMPLE_INDEX_FIELD,
        "u": VectorField(3, bounds=(Bound(MAX_ROBOT_SPEED_M_PER_S, unit="m/s"),) * 3),
        "gain_per_s": FloatField(min_value=0.0, max_value=MAX_GAIN_PER_S),
        "hold_s": FloatField(min_value=0.0, min_exclusive=True),
    },
    # The online planner's one broadcast per sample (command/planner): every robot's velocity,
    # and the instant it applies at (t_sample_s plus the loop's delay budget; with
    # compensation "none" the instant it was computed, applied on arrival).
    "plan": {
        "h": SAMPLE_INDEX_FIELD,
        "t_sample_s": FloatField(min_value=0.0),
        "apply_at_s": FloatField(min_value=0.0),
        "u": VectorField(9, bounds=(Bound(MAX_ROBOT_SPEED_M_PER_S, unit="m/s"),) * 9),
        "gain_per_s": FloatField(min_value=0.0, max_value=MAX_GAIN_PER_S),
        "hold_s": FloatField(min_value=0.0, min_exclusive=True),
    },
    "event": {
        "level": StrField(max_chars=max(map(len, EVENT_LEVELS)), choices=EVENT_LEVELS),
        "text": StrField(max_chars=MAX_EVENT_TEXT_CHARS),
        "node": StrField(max_chars=MAX_NODE_CHARS),
    },
}

KINDS: Mapping[str, Mapping[str, FieldSpec]] = MappingProxyType(_KINDS)
"""Read-only view of the kinds table: kind -> {field name -> FieldSpec}."""


def register_kind(kind: str, fields: Mapping[str, FieldSpec], *, replace: bool = False) -> None:
    """Add a message kind (or replace one with ``replace=True``) to the kinds table.

    Parameters
    ----------
    kind : str
        The new kind's name, as it appears in the ``kind`` header field.
    fields : Mapping[str, FieldSpec]
        Payload field name -> spec; names must not clash with :data:`HEADER_FIELDS`.
    """
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"register_kind: expected a non-empty str kind, got {kind!r}")
    if kind in _KINDS and not replace:
        raise ValueError(f"register_kind: kind {kind!r} exists already; pass replace=True to redefine it")
    clashes = sorted(set(fields) & set(HEADER_FIELDS))
    if clashes:
        raise ValueError(f"register_kind: fields {clashes} clash with the header fields {HEADER_FIELDS}; rename them")
    for name, spec in fields.items():
        if not callable(getattr(spec, "validate", None)):
            raise ValueError(f"register_kind: field {name!r} needs a FieldSpec with validate(), got {spec!r}")
    _KINDS[kind] = MappingProxyType(dict(fields))
    _FAST_PLANS.pop(kind, None)


def describe_kinds() -> str:
    """The kinds table as text, one ``kind.field: spec`` line per field (for docs)."""
    lines = []
    for kind, fields in _KINDS.items():
        lines.extend(f"{kind}.{name}: {spec.describe()}" for name, spec in fields.items())
    return "\n".join(lines)


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True, eq=False)
class Message:
    """A validated message.

    Attributes
    ----------
    kind, sender : str
    seq : int
        Per-sender, per-stream sequence number, >= 0.
    t_s : float
        Simulated send time, s.
    deliver_s : float
        Simulated time at which the receiver may apply the message, s (>= t_s).
    body : Mapping[str, Any]
        Read-only payload; vectors are read-only ``float64`` arrays, shape ``(n,)``.
    """

    kind: str
    sender: str
    seq: int
    t_s: float
    deliver_s: float
    body: Mapping[str, Any]

    def to_wire(self) -> dict[str, Any]:
        """The flat msgpack-ready map (vectors as lists of floats), version included."""
        wire: dict[str, Any] = {
            "v": SCHEMA_VERSION,
            "kind": self.kind,
            "sender": self.sender,
            "seq": self.seq,
            "t_s": self.t_s,
            "deliver_s": self.deliver_s,
        }
        for name, value in self.body.items():
            wire[name] = value.tolist() if isinstance(value, np.ndarray) else value
        return wire


def make_message(
    kind: str, *, sender: str, seq: int, t_s: float, deliver_s: float, body: Mapping[str, Any]
) -> Message:
    """Build and validate a message (the version is filled in); raises CodecError."""
    wire = {"v": SCHEMA_VERSION, "kind": kind, "sender": sender, "seq": seq, "t_s": t_s, "deliver_s": deliver_s}
    wire.update(body)
    return validate(wire)


def _check_version_and_kind(msg: Mapping[str, Any]) -> str:
    version = msg.get("v")
    if not _is_int(version) or int(version) != SCHEMA_VERSION:
        why = RETIRED_VERSIONS.get(int(version)) if _is_int(version) else None
        hint = f" ({why}); run every node from the same skytow build" if why else ""
        raise CodecError("version", f"message.v: expected schema version {SCHEMA_VERSION}, got {version!r}{hint}")
    kind = msg.get("kind")
    if not isinstance(kind, str) or kind not in _KINDS:
        shown = kind[:80] if isinstance(kind, str) else kind
        raise CodecError("kind", f"message.kind: expected one of {sorted(_KINDS)}, got {shown!r}")
    return kind


def _check_field_set(kind: str, msg: Mapping[str, Any]) -> None:
    expected = set(HEADER_FIELDS) | set(_KINDS[kind])
    missing = sorted(expected - set(msg))
    if missing:
        raise CodecError("field", f"{kind}: missing fields {missing}; a {kind} needs {sorted(expected)}")
    extra = sorted(map(repr, set(msg) - expected))
    if extra:
        raise CodecError("field", f"{kind}: unexpected fields [{', '.join(extra)}]; a {kind} has {sorted(expected)}")


_SENDER_FIELD = StrField(max_chars=MAX_SENDER_CHARS, min_chars=1)
# kind -> fast-path plan (:func:`_fast_plan`): the built-in kinds' at import, a registered
# kind's on first use (dropped by register_kind).
_FAST_PLANS: dict[str, "_FastPlan"] = {}
_SEQ_FIELD = IntField(min_value=0)
_TIME_FIELD = FloatField(min_value=0.0)


def validate(msg: Mapping[str, Any]) -> Message:
    """Check a flat message map against the schema and return the immutable Message.

    The wire's common case (a ``dict`` with the exact fields, exact Python types, every
    value in range) is checked by one pass over per-kind fast checks; anything else, and
    every error, goes through :func:`validate_reference`, so the result and the error are
    the same either way (the tests hold the two paths against each other).

    Raises
    ------
    CodecError
        With ``reason`` in :data:`REJECT_REASONS` and a message naming the field.
    """
    message = _validate_fast(msg)
    return validate_reference(msg) if message is None else message


def _frozen_array(items: list) -> np.ndarray:
    numbers = np.array(items, dtype=np.float64)
    numbers.setflags(write=False)
    return numbers


class _FastPlan(NamedTuple):
    """A kind's fast paths, generated from its specs by :func:`_fast_plan`.

    ``decode(msg)``: the :class:`Message` of a ``dict`` in the wire's common case (exactly
    the kind's fields, exact Python types, every value in range), else None; ``encode(sender,
    seq, t_s, deliver_s, body)``: the msgpack bytes of such a message, else None. None means
    "take the full path", which gives the same result or names the error. ``source`` is the
    generated code, one function each, every test in one expression: on a machine that
    evicts a sleeping process's caches, each Python call the common case makes costs several
    microseconds (``skytow bench``'s decode-after-idle row), so it makes as few as it can.
    """

    decode: Any
    encode: Any
    source: str


def _fast_plan(kind: str) -> _FastPlan | None:
    """Kind -> its :class:`_FastPlan`, built on first use (dropped by :func:`register_kind`);
    None for a kind that is not registered."""
    plan = _FAST_PLANS.get(kind)
    if plan is None and kind in _KINDS:
        plan = _FAST_PLANS[kind] = _generate_plan(kind, _KINDS[kind])
    return plan


def _generate_plan(kind: str, fields: Mapping[str, Any]) -> _FastPlan:
    names: dict[str, Any] = {"isfinite": math.isfinite, "le": operator.le, "inf": math.inf, "JUST_FLOAT": _JUST_FLOAT,
                             "frozen_array": _frozen_array, "Message": Message, "MappingProxyType": MappingProxyType,
                             "packb": msgpack.packb, "SLOW": SLOW}

    def const(value: Any) -> str:
        name = f"c{len(names)}"
        names[name] = value
        return name

    def tests_and_result(spec: Any, v: str) -> tuple[str, str, str]:
        """The decoder's test on ``v``, the encoder's (``v`` packs as its own result), and
        the decoded value."""
        source = getattr(spec, "fast_source", None)
        if callable(source):
            result = getattr(spec, "fast_result", None)
            test = f"({source(v, const)})"
            return test, test, (result(v) if callable(result) else v)
        fast = getattr(spec, "fast", None)
        if callable(fast):  # a spec of a user's own with fast() only: called, not inlined
            fast_name = const(fast)
            return f"({v}_ := {fast_name}({v})) is not SLOW", f"{fast_name}({v}) is {v}", f"{v}_"
        return "False", "False", v  # no fast path at all: always the full path

    header = " and ".join([
        f"({_SENDER_FIELD.fast_source('sender', const)})", f"({_SEQ_FIELD.fast_source('seq', const)})",
        f"({_TIME_FIELD.fast_source('t_s', const)})", "type(deliver_s) is float and t_s <= deliver_s < inf"])
    variables = [f"f{index}" for index in range(len(fields))]
    tests = [tests_and_result(spec, v) for spec, v in zip(fields.values(), variables)]
    decode_tests = "".join(f" and {test}" for test, _, _ in tests)
    encode_tests = "".join(f" and {test}" for _, test, _ in tests)
    kind_name, all_fields, payload = const(kind), const(frozenset(HEADER_FIELDS) | frozenset(fields)), const(fields.keys())
    take = lambda source: "".join(f"    {v} = {source}[{name!r}]\n" for name, v in zip(fields, variables))  # noqa: E731
    decoded = ", ".join(f"{name!r}: {result}" for name, (_, _, result) in zip(fields, tests))
    packed = "".join(f", {name!r}: {v}" for name, v in zip(fields, variables))
    source = (
        f"def decode(msg):\n"
        f"    if msg.keys() != {all_fields}:\n"
        f"        return None\n"
        f"    v, sender, seq, t_s, deliver_s = msg['v'], msg['sender'], msg['seq'], msg['t_s'], msg['deliver_s']\n"
        f"{take('msg')}"
        f"    if type(v) is int and v == {const(SCHEMA_VERSION)} and {header}{decode_tests}:\n"
        f"        return Message({kind_name}, sender, seq, t_s, deliver_s, MappingProxyType({{{decoded}}}))\n"
        f"    return None\n"
        f"\n"
        f"def encode(sender, seq, t_s, deliver_s, body):\n"
        f"    if body.keys() != {payload}:\n"
        f"        return None\n"
        f"{take('body')}"
        f"    if {header}{encode_tests}:\n"
        f"        return packb({{'v': {const(SCHEMA_VERSION)}, 'kind': {kind_name}, 'sender': sender, 'seq': seq, "
        f"'t_s': t_s, 'deliver_s': deliver_s{packed}}}, use_bin_type=True)\n"
        f"    return None\n"
    )
    exec(compile(source, f"<fast paths of {kind!r}>", "exec"), names)
    return _FastPlan(names["decode"], names["encode"], source)


# The built-in kinds' fast paths are generated here, at import: generating one takes about a
# millisecond, which the first message of each kind in each process would otherwise pay
# (measured: the first period's loop delay in wall time, the p99 of a 60-period run).
for _kind in _KINDS:
    _fast_plan(_kind)
del _kind


def _validate_fast(msg: Any) -> Message | None:
    if type(msg) is not dict:
        return None
    kind = msg.get("kind")
    if type(kind) is not str:
        return None
    plan = _fast_plan(kind)
    return None if plan is None else plan.decode(msg)


def validate_reference(msg: Mapping[str, Any]) -> Message:
    """:func:`validate` field by field, every case (the full path, and the tests' reference)."""
    if not isinstance(msg, Mapping):
        raise CodecError("malformed", f"message: expected a map, got {type(msg).__name__}")
    non_str_keys = [key for key in msg if not isinstance(key, str)]
    if non_str_keys:
        raise CodecError("malformed", f"message: expected str keys, got {non_str_keys[0]!r}")
    kind = _check_version_and_kind(msg)
    _check_field_set(kind, msg)
    sender = _SENDER_FIELD.validate(f"{kind}.sender", msg["sender"])
    seq = _SEQ_FIELD.validate(f"{kind}.seq", msg["seq"])
    t_s = _TIME_FIELD.validate(f"{kind}.t_s", msg["t_s"])
    deliver_s = FloatField(min_value=t_s).validate(f"{kind}.deliver_s", msg["deliver_s"])
    body = {name: spec.validate(f"{kind}.{name}", msg[name]) for name, spec in _KINDS[kind].items()}
    return Message(kind, sender, seq, t_s, deliver_s, MappingProxyType(body))


def encode_outgoing(kind: str, *, sender: str, seq: int, t_s: float, deliver_s: float,
                    body: Mapping[str, Any]) -> bytes:
    """``encode(make_message(...))``, the same bytes, for a message a node builds itself.

    The sender's common case (exact Python types, in range) is checked in place and packed
    as is, in the schema's field order, without building the decoded :class:`Message` and
    its arrays only to turn them back into lists; anything else takes
    ``encode(make_message(...))`` and raises what it raises.
    """
    plan = _fast_plan(kind) if type(kind) is str else None
    if plan is not None and type(body) is dict:
        data = plan.encode(sender, seq, t_s, deliver_s, body)
        if data is not None:
            return data
    return encode(make_message(kind, sender=sender, seq=seq, t_s=t_s, deliver_s=deliver_s, body=body))


def encode(msg: Mapping[str, Any] | Message) -> bytes:
    """Validate a message (a flat map with ``v``, or a Message) and pack it to msgpack bytes."""
    message = msg if isinstance(msg, Message) else validate(msg)
    return msgpack.packb(message.to_wire(), use_bin_type=True)


def decode(data: bytes) -> Message:
    """Unpack and validate msgpack bytes; raises only CodecError, whatever the input."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError("malformed", f"decode: expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise CodecError("malformed", f"decode: expected at most {MAX_MESSAGE_BYTES} bytes, got {len(data)}")
    try:
        unpacked = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False)
    except Exception as error:  # msgpack raises many types for garbage; all mean "malformed"
        raise CodecError("malformed", f"decode: expected one msgpack map, got bytes that fail: {error}") from None
    try:
        return validate(unpacked)
    except CodecError:
        raise
    except Exception as error:  # a defence in depth: decode's contract is CodecError only
        raise CodecError("malformed", f"decode: unexpected content ({type(error).__name__}: {error})") from None


# --------------------------------------------------------------------------- receiver-side checks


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
