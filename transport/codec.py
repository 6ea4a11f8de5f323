"""Versioned msgpack messages: the one place the wire format is defined.

Wire format (schema version 3)
------------------------------
Every message is a single msgpack map with string keys. The header and the payload fields
share the top level (a flat map, no nesting):

=============  =======  ==============================================================
key            type     meaning
=============  =======  ==============================================================
``v``          int      schema version, must equal :data:`SCHEMA_VERSION`
``kind``       str      one of the kinds in :data:`KINDS` (``truth``, ``measurement``,
                        ``command``, ``plan``, ``event``)
``sender``     str      node name, 1..64 characters; a restarted node adds its
                        incarnation: ``agent-2@1`` (see :func:`split_sender`)
``seq``        int      0..MAX_SEQ, per sender, per stream; rises by one per message sent
``t_s``        float    simulated send time, s, finite, >= 0
``deliver_s``  float    simulated time at which the receiver may apply it, s, finite,
                        >= ``t_s``; set by the sender's link model (:mod:`transport.link`)
=============  =======  ==============================================================

Payload fields per kind are in the table :data:`KINDS` (printed by :func:`describe_kinds`).
Vectors are msgpack arrays of floats (ints are accepted and converted). Their sizes, the
names and bounds of ``q``'s coordinates and the ids a command's ``robot`` may carry are the run's
system's (:class:`WireLayout`, from :mod:`plant.system`: the run's scenario names the system);
without a layout, the default layout: the codec names no system, and the system registry
(:mod:`plant.system`) installs its default system's layout when the plant package is imported
(:func:`install_default_layout`; :data:`DEFAULT_LAYOUT` and :data:`KINDS` are then that layout's).
Simulated time travels here, never in Zenoh's own timestamp.

Decoded representation
----------------------
:func:`decode` returns a :class:`Message`, a frozen msgspec Struct whose ``body`` is a read-only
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
from dataclasses import dataclass
import sys
from collections.abc import Mapping
from types import MappingProxyType
from typing import Annotated, Any, Literal, Union

import msgpack
import msgspec
import numpy as np
from msgspec import Meta
from msgspec import inspect as schema

SCHEMA_VERSION = 3
# What each earlier version lacked, for the reason a message of that version is refused.
RETIRED_VERSIONS = {
    1: "version 1 (skytow before delay compensation) sent the planner's commands as three "
       "'command' messages on command/planner/<i>, without the instant they apply at",
    2: "version 2 (skytow before issue 28) sent a robot's command without the instant it applies "
       "at (apply_at_s), had no fallback reports and no reference, and did not bound sample indices",
}

# A message is at most a few kilobytes (an event text is <= 2000 characters); anything much
# larger is garbage or an attack, refused before msgpack allocates for it.
MAX_MESSAGE_BYTES = 64 * 1024
MAX_SENDER_CHARS = 64
MAX_EVENT_TEXT_CHARS = 2000
MAX_NODE_CHARS = 64
# The ints on the wire are bounded by what a run can reach, not by what msgpack carries (up to
# 2**64 - 1): a receiver that accepted a sample index or a sequence number no run reaches would
# take every later, real one for stale. A run has at most MAX_SAMPLE_INDEX + 1 samples (the
# scenario refuses more periods: at T = 1 ms that is 11.6 days); a stream carries at most
# MESSAGES_PER_SAMPLE messages a sample (one measurement, one plan, a command or two and a few
# events each sample are what the nodes send).
MAX_SAMPLE_INDEX = 10**9
MESSAGES_PER_SAMPLE = 1000
MAX_SEQ = MESSAGES_PER_SAMPLE * MAX_SAMPLE_INDEX
_INT_BOUNDS_WHY = {"h": "a sample index a run can reach", "seq": "a sequence number a run can reach"}

# The paper's kinematic planner asks for k |A e| with k up to 1/T = 100/s: tens of m/s far
# from the reference. The bound only refuses garbage.
MAX_ROBOT_SPEED_M_PER_S = 1000.0
MAX_GAIN_PER_S = 1.0e6
MAX_POSITION_M = 1.0e3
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


# --------------------------------------------------------------------------- the kinds table
# Each kind is one msgspec Struct: the header fields, then its payload in wire order. The
# constraints in the annotations are the schema: msgspec checks them in C when it decodes
# (the wire's common case), and :func:`validate_fields` reads the same annotations, through
# ``msgspec.inspect``, to name what is wrong when it does not hold.

_FLOAT_MAX = sys.float_info.max  # a float bounded by +-this is finite: inf and NaN fail it


def _float(*, ge: float = -_FLOAT_MAX, le: float = _FLOAT_MAX, gt: float | None = None, unit: str = ""):
    """A finite float in ``[ge, le]`` (``gt`` for a strict lower bound)."""
    bounds = {"le": le, **({"gt": gt} if gt is not None else {"ge": ge})}
    return Annotated[float, Meta(**bounds, extra={"unit": unit})]


def _magnitude(limit: float, *, strict: bool = False, unit: str = ""):
    """A vector element with ``|value| <= limit`` (``< limit`` when ``strict``)."""
    bounds = {"gt": -limit, "lt": limit} if strict else {"ge": -limit, "le": limit}
    return Annotated[float, Meta(**bounds, extra={"unit": unit, "magnitude": True})]


def _vector(*elements, names: tuple[str, ...] | None = None):
    """An array of ``len(elements)`` floats (msgpack array, a tuple here), decoded as a
    read-only float64 array; ``names`` labels the elements in error messages."""
    return Annotated[tuple[elements], Meta(extra={"names": names})]


def _one_of(choices: tuple):
    """One of ``choices`` (ints or strs), named in their order in error messages."""
    return Annotated[Literal[choices], Meta(extra={"choices": choices})]


SAMPLE_INDEX = Annotated[int, Meta(ge=0, le=MAX_SAMPLE_INDEX)]
_TIME = _float(ge=0.0)
_FINITE = _float()
_POSITION = _magnitude(MAX_POSITION_M, unit="m")
_ROLL_YAW = _magnitude(2.0 * math.pi, unit="rad")
_PITCH = _magnitude(math.pi / 2.0, strict=True, unit="rad")
_SPEED = _magnitude(MAX_ROBOT_SPEED_M_PER_S, unit="m/s")
LOAD_POSE_NAMES = ("x", "y", "z", "phi", "theta", "psi")
_GAIN = _float(ge=0.0, le=MAX_GAIN_PER_S)
_HOLD = _float(gt=0.0)


class _Header(msgspec.Struct, tag_field="kind", forbid_unknown_fields=True, frozen=True):
    v: Literal[SCHEMA_VERSION]
    sender: Annotated[str, Meta(min_length=1, max_length=MAX_SENDER_CHARS)]
    seq: Annotated[int, Meta(ge=0, le=MAX_SEQ)]
    t_s: _TIME
    deliver_s: _TIME

    def __post_init__(self) -> None:
        # What one annotation cannot say: the order of the two times.
        if self.deliver_s < self.t_s:
            raise ValueError("see validate_fields")


class Event(_Header, tag="event"):
    level: _one_of(EVENT_LEVELS)
    text: Annotated[str, Meta(max_length=MAX_EVENT_TEXT_CHARS)]
    node: Annotated[str, Meta(max_length=MAX_NODE_CHARS)]


class Reference(_Header, tag="reference"):
    """A new regulation target for the load (stream ``reference``, from the ROS 2 bridge's
    ``/skytow/goal``, docs/ros2.md): the load pose of ``q^r``; the cable angles stay."""

    load: _vector(_POSITION, _POSITION, _POSITION, _ROLL_YAW, _PITCH, _ROLL_YAW, names=LOAD_POSE_NAMES)


def _bare(info):
    """A field's type info without its ``Meta(extra=...)`` wrapper, and the extra."""
    if isinstance(info, schema.Metadata):
        return info.type, info.extra or {}
    return info, {}


@dataclass(frozen=True)
class WireLayout:
    """The vector sizes of a run's system (:mod:`plant.system`): ``q`` of ``n_q`` coordinates
    (``q_names``, each ``(limit, strict, unit)`` in ``q_bounds``), ``p`` and the truth's and the
    plan's ``u`` of ``n_p``, the agents (the ``robot`` ids a command may carry) and the entries of
    ``u`` each agent's command has (``rows_per_agent``). A node decodes with its run's layout
    (the run's scenario says which system), so a message of another system's sizes is refused
    (reason ``shape``). The default, :data:`DEFAULT_LAYOUT`, is the one the system registry
    installs (:func:`install_default_layout`)."""

    n_q: int
    n_p: int
    agents: tuple[int, ...]
    rows_per_agent: int
    q_names: tuple[str, ...]
    q_bounds: tuple[tuple[float, bool, str], ...]

    @classmethod
    def of(cls, system) -> "WireLayout":
        """The layout of a :class:`plant.system.System`: its sizes, agents and coordinates."""
        return cls(n_q=system.n_q, n_p=system.n_p, agents=tuple(system.agents), rows_per_agent=system.rows_per_agent,
                   q_names=system.q_names, q_bounds=tuple((c.limit, c.strict, c.unit) for c in system.coordinates))


_INT_FIELDS: dict[type, tuple[str, ...]] = {}
# Struct -> (kind, its payload fields in wire order, each with whether it is a vector), every layout's.
_PAYLOAD: dict[type, tuple[str, tuple[tuple[str, bool], ...]]] = {}


class _Schema:
    """The kinds table of one :class:`WireLayout`: its Structs, their type info, the decoder."""

    def __init__(self, layout: WireLayout, structs: tuple[type, ...]):
        self.layout = layout
        self.structs: dict[str, type[_Header]] = {cls.__struct_config__.tag: cls for cls in structs}
        self.info = {kind: {field.name: field.type for field in schema.type_info(cls).fields}
                     for kind, cls in self.structs.items()}
        for kind, cls in self.structs.items():
            _INT_FIELDS[cls] = tuple(name for name, info in self.info[kind].items()
                                     if isinstance(_bare(info)[0], schema.IntType))
        self.kinds: Mapping[str, Mapping[str, Any]] = MappingProxyType({
            kind: MappingProxyType({name: info for name, info in fields.items() if name not in HEADER_FIELDS})
            for kind, fields in self.info.items()})
        for kind, cls in self.structs.items():
            _PAYLOAD[cls] = (kind, tuple((name, isinstance(_bare(info)[0], schema.TupleType))
                                         for name, info in self.kinds[kind].items()))
        self.union = Union[tuple(self.structs.values())]
        self.decoder = msgspec.msgpack.Decoder(self.union)
        self.wire_order = {kind: ("v", "kind") + HEADER_FIELDS[2:] + tuple(fields) for kind, fields in self.kinds.items()}


_COMMAND_DOC = """Robot i's velocity (command/robot/<i>) and the instant it applies at: with compensation
"predict" the plan's (t_sample_s plus the delay budget), which the plant keeps to; with
"none" the instant it was sent, applied on arrival."""
_PLAN_DOC = """The online planner's one broadcast per sample (command/planner): every robot's
velocity, and the instant it applies at (t_sample_s plus the loop's delay budget; with
compensation "none" the instant it was computed, applied on arrival)."""


def _layout_structs(layout: WireLayout) -> tuple[type, ...]:
    """The six kinds' Structs for ``layout``: ``truth``, ``measurement``, ``command`` and ``plan``
    of its sizes, then ``event`` and ``reference`` (every layout's)."""
    q = _vector(*(_magnitude(limit, strict=strict, unit=unit) for limit, strict, unit in layout.q_bounds),
                names=layout.q_names)
    p = _vector(*(_FINITE,) * layout.n_p)
    speeds = _vector(*(_SPEED,) * layout.n_p)
    make = functools.partial(msgspec.defstruct, bases=(_Header,), module=__name__)
    command = make("Command", [("robot", _one_of(tuple(layout.agents))), ("h", SAMPLE_INDEX),
                               ("u", _vector(*(_SPEED,) * layout.rows_per_agent)), ("gain_per_s", _GAIN),
                               ("hold_s", _HOLD), ("apply_at_s", _TIME)], tag="command")
    plan = make("Plan", [("h", SAMPLE_INDEX), ("t_sample_s", _TIME), ("apply_at_s", _TIME), ("u", speeds),
                         ("gain_per_s", _GAIN), ("hold_s", _HOLD)], tag="plan")
    command.__doc__, plan.__doc__ = _COMMAND_DOC, _PLAN_DOC  # the bus recording's schemas carry them
    return (
        make("Truth", [("h", SAMPLE_INDEX), ("q", q), ("p", p), ("u", p)], tag="truth"),
        make("Measurement", [("h", SAMPLE_INDEX), ("t_sample_s", _TIME), ("q", q)], tag="measurement"),
        command,
        plan,
        Event,
        Reference,  # a load pose (the ROS 2 bridge's goal, docs/ros2.md), every layout's
    )


_SCHEMAS: dict[WireLayout, _Schema] = {}
_DEFAULT: list[WireLayout] = []  # the default layout, once installed


def install_default_layout(layout: WireLayout) -> None:
    """Make ``layout`` the one a call that names none uses (:mod:`plant.system` installs its
    default system's; installing another one later is refused: every message of a process that
    names no layout must have the same sizes)."""
    if _DEFAULT and _DEFAULT[0] != layout:
        raise ValueError(f"transport.codec: the default wire layout is installed already ({_DEFAULT[0].n_q} "
                         f"coordinates, agents {_DEFAULT[0].agents}); pass the run's layout instead")
    _schema_of(layout)
    _DEFAULT[:] = [layout]


def _default_schema() -> _Schema:
    if not _DEFAULT:
        raise RuntimeError("transport.codec: no default wire layout: import skytow.plant (its system registry "
                           "installs the default system's) or pass the run's layout (System.wire_layout())")
    return _SCHEMAS[_DEFAULT[0]]


# The default layout's tables by name (the bus recording's schemas, results/busrecord.py; the docs).
_DEFAULT_NAMES = {"Truth": "truth", "Measurement": "measurement", "Command": "command", "Plan": "plan"}


def __getattr__(name: str):
    """``DEFAULT_LAYOUT``, ``KINDS`` (read-only: kind -> {payload field name -> its
    ``msgspec.inspect`` type}, in wire order, printed by :func:`describe_kinds`) and the Structs
    ``Truth``, ``Measurement``, ``Command``, ``Plan``: the default layout's."""
    if name == "DEFAULT_LAYOUT":
        return _default_schema().layout
    if name == "KINDS":
        return _default_schema().kinds
    if name in _DEFAULT_NAMES:
        return _default_schema().structs[_DEFAULT_NAMES[name]]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _schema_of(layout: WireLayout | None) -> _Schema:
    if layout is None:
        return _default_schema()
    found = _SCHEMAS.get(layout)
    if found is None:
        if len(layout.q_bounds) != layout.n_q or len(layout.q_names) != layout.n_q:
            raise ValueError(f"WireLayout: {layout.n_q} coordinates need as many names and bounds")
        found = _SCHEMAS[layout] = _Schema(layout, _layout_structs(layout))
    return found


_ENCODER = msgspec.msgpack.Encoder()
_MSGSPEC_ERRORS = (msgspec.ValidationError, msgspec.DecodeError)


def describe_kinds(layout: WireLayout | None = None) -> str:
    """The kinds table as text, one ``kind.field: spec`` line per field (for docs)."""
    return "\n".join(f"{kind}.{name}: {_describe(info)}" for kind, fields in _schema_of(layout).kinds.items()
                     for name, info in fields.items())


def _describe(info) -> str:
    kind, extra = _bare(info)
    if isinstance(kind, schema.LiteralType):
        # In the schema's order (a set of strings would print in the order of the process's hashing).
        return f"{type(kind.values[0]).__name__} in {{{', '.join(map(repr, extra['choices']))}}}"
    if isinstance(kind, schema.IntType):
        return f"int in [{kind.ge}, {kind.le}]"
    if isinstance(kind, schema.FloatType):
        return f"float {_float_bounds(kind)}"
    if isinstance(kind, schema.StrType):
        return f"str of {kind.min_length or 0}..{kind.max_length} chars"
    bounded = any(_bare(item)[1].get("magnitude") for item in kind.item_types)
    return f"{len(kind.item_types)} floats" + (" (bounded)" if bounded else "")


def _float_bounds(kind) -> str:
    parts = [f"{op} {bound}" for op, bound in ((">", kind.gt), (">=", kind.ge), ("<", kind.lt), ("<=", kind.le))
             if bound is not None and abs(bound) != _FLOAT_MAX]
    return " and ".join(parts) if parts else "(any finite)"


# --------------------------------------------------------------------------- messages


class Message(msgspec.Struct, frozen=True, eq=False):
    """A validated message (immutable; built in C, a twentieth of a frozen dataclass's cost).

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
    kind: str, *, sender: str, seq: int, t_s: float, deliver_s: float, body: Mapping[str, Any],
    layout: WireLayout | None = None,
) -> Message:
    """Build and validate a message (the version is filled in); raises CodecError."""
    wire = {"v": SCHEMA_VERSION, "kind": kind, "sender": sender, "seq": seq, "t_s": t_s, "deliver_s": deliver_s}
    wire.update(body)
    return validate(wire, layout)


def _frozen_array(items) -> np.ndarray:
    numbers = np.array(items, dtype=np.float64)
    numbers.setflags(write=False)
    return numbers


def _message(struct: _Header) -> Message:
    """The :class:`Message` of a Struct msgspec has validated."""
    kind, payload = _PAYLOAD[type(struct)]
    values = msgspec.structs.astuple(struct)
    body = {name: _frozen_array(value) if vector else value for (name, vector), value in zip(payload, values[5:])}
    return Message(kind, values[1], values[2], values[3], values[4], MappingProxyType(body))


def validate(msg: Mapping[str, Any], layout: WireLayout | None = None) -> Message:
    """Check a flat message map against the schema and return the immutable Message.

    The wire's common case (a ``dict`` of plain Python values that holds) is checked by
    msgspec in C; anything else, and every error, goes through :func:`validate_fields`,
    so the result and the error are the same either way (the tests hold the two against
    each other).

    Raises
    ------
    CodecError
        With ``reason`` in :data:`REJECT_REASONS` and a message naming the field.
    """
    message = _validate_fast(msg, layout)
    return validate_fields(msg, layout) if message is None else message


def _validate_fast(msg: Any, layout: WireLayout | None = None) -> Message | None:
    """msgspec's verdict on a ``dict``: its Message, or None (take the field-by-field path)."""
    if type(msg) is not dict:
        return None
    try:
        return _message(msgspec.convert(msg, _schema_of(layout).union))
    except (msgspec.ValidationError, OverflowError, TypeError):
        return None


def encode_outgoing(kind: str, *, sender: str, seq: int, t_s: float, deliver_s: float,
                    body: Mapping[str, Any], layout: WireLayout | None = None) -> bytes:
    """``encode(make_message(...))``, the same bytes, for a message a node builds itself.

    msgspec validates the message in C and the values it returns (ints converted where
    floats belong) are packed in the schema's field order, without building the decoded
    :class:`Message` and its arrays only to turn them back into lists; anything msgspec
    refuses takes ``encode(make_message(...))`` and raises what it raises.
    """
    table = _schema_of(layout)
    cls = table.structs.get(kind) if type(kind) is str else None
    if cls is not None and type(body) is dict:
        wire = {"v": SCHEMA_VERSION, "kind": kind, "sender": sender, "seq": seq, "t_s": t_s, "deliver_s": deliver_s}
        wire.update(body)
        try:
            values = msgspec.structs.astuple(msgspec.convert(wire, cls))
        except (msgspec.ValidationError, OverflowError, TypeError):
            pass
        else:
            return _ENCODER.encode(dict(zip(table.wire_order[kind], (SCHEMA_VERSION, kind) + values[1:])))
    return encode(make_message(kind, sender=sender, seq=seq, t_s=t_s, deliver_s=deliver_s, body=body, layout=layout))



def encode(msg: Mapping[str, Any] | Message, layout: WireLayout | None = None) -> bytes:
    """Validate a message (a flat map with ``v``, or a Message) and pack it to msgpack bytes."""
    message = msg if isinstance(msg, Message) else validate(msg, layout)
    return _ENCODER.encode(message.to_wire())


def decode(data: bytes, layout: WireLayout | None = None) -> Message:
    """Unpack and validate msgpack bytes (of ``layout``'s sizes, default the paper's system's);
    raises only CodecError, whatever the input."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError("malformed", f"decode: expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise CodecError("malformed", f"decode: expected at most {MAX_MESSAGE_BYTES} bytes, got {len(data)}")
    try:
        return _message(_schema_of(layout).decoder.decode(data))
    except _MSGSPEC_ERRORS:
        pass  # the field-by-field path below names what is wrong
    try:
        unpacked = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False)
    except Exception as error:  # msgpack raises many types for garbage; all mean "malformed"
        raise CodecError("malformed", f"decode: expected one msgpack map, got bytes that fail: {error}") from None
    try:
        return validate_fields(unpacked) if layout is None else validate_fields(unpacked, layout)
    except CodecError:
        raise
    except Exception as error:  # a defence in depth: decode's contract is CodecError only
        raise CodecError("malformed", f"decode: unexpected content ({type(error).__name__}: {error})") from None


# --------------------------------------------------------------------------- field by field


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


def validate_fields(msg: Mapping[str, Any], layout: WireLayout | None = None) -> Message:
    """:func:`validate` field by field, every case: the path every rejection takes, which
    names the field, what was expected and what came (the kinds' annotations read through
    ``msgspec.inspect``). It also takes what msgspec does not: numpy arrays and scalars,
    tuples, any Mapping."""
    if not isinstance(msg, Mapping):
        raise CodecError("malformed", f"message: expected a map, got {type(msg).__name__}")
    non_str_keys = [key for key in msg if not isinstance(key, str)]
    if non_str_keys:
        raise CodecError("malformed", f"message: expected str keys, got {non_str_keys[0]!r}")
    table = _schema_of(layout)
    kind = _check_version_and_kind(msg, table.kinds)
    _check_field_set(kind, msg, table.kinds)
    fields = table.info[kind]
    sender = _check(f"{kind}.sender", msg["sender"], fields["sender"])
    seq = _check(f"{kind}.seq", msg["seq"], fields["seq"])
    t_s = _check(f"{kind}.t_s", msg["t_s"], fields["t_s"])
    deliver_s = _to_float(f"{kind}.deliver_s", msg["deliver_s"])
    if deliver_s < t_s:
        raise CodecError("range", f"{kind}.deliver_s: expected a float >= {t_s}, got {deliver_s!r}")
    body = {name: _check(f"{kind}.{name}", msg[name], info) for name, info in table.kinds[kind].items()}
    return Message(kind, sender, seq, t_s, deliver_s, MappingProxyType(body))


def _check_version_and_kind(msg: Mapping[str, Any], kinds: Mapping[str, Any]) -> str:
    version = msg.get("v")
    if not _is_int(version) or int(version) != SCHEMA_VERSION:
        why = RETIRED_VERSIONS.get(int(version)) if _is_int(version) else None
        hint = f" ({why}); run every node from the same skytow build" if why else ""
        raise CodecError("version", f"message.v: expected schema version {SCHEMA_VERSION}, got {version!r}{hint}")
    kind = msg.get("kind")
    if not isinstance(kind, str) or kind not in kinds:
        shown = kind[:80] if isinstance(kind, str) else kind
        raise CodecError("kind", f"message.kind: expected one of {sorted(kinds)}, got {shown!r}")
    return kind


def _check_field_set(kind: str, msg: Mapping[str, Any], kinds: Mapping[str, Any]) -> None:
    expected = set(HEADER_FIELDS) | set(kinds[kind])
    missing = sorted(expected - set(msg))
    if missing:
        raise CodecError("field", f"{kind}: missing fields {missing}; a {kind} needs {sorted(expected)}")
    extra = sorted(map(repr, set(msg) - expected))
    if extra:
        raise CodecError("field", f"{kind}: unexpected fields [{', '.join(extra)}]; a {kind} has {sorted(expected)}")


def _check(path: str, value: Any, info) -> Any:
    """One field against its type info: the normalised value, or CodecError naming it."""
    kind, extra = _bare(info)
    if isinstance(kind, schema.TupleType):
        return _check_vector(path, value, kind.item_types, extra.get("names"))
    if isinstance(kind, schema.FloatType):
        number = _to_float(path, value)
        if not _within(number, kind):
            raise CodecError("range", f"{path}: expected a float {_float_bounds(kind)}, got {number!r}")
        return number
    if isinstance(kind, schema.LiteralType) and type(kind.values[0]) is str or isinstance(kind, schema.StrType):
        if not isinstance(value, str):
            raise CodecError("type", f"{path}: expected a str, got {type(value).__name__}")
        if isinstance(kind, schema.LiteralType):
            if value not in kind.values:
                raise CodecError("range", f"{path}: expected one of {extra['choices']}, got {value[:80]!r}")
        elif not (kind.min_length or 0) <= len(value) <= kind.max_length:
            raise CodecError("range", f"{path}: expected {kind.min_length or 0}..{kind.max_length} characters, "
                                      f"got {len(value)}")
        return value
    if not _is_int(value):
        raise CodecError("type", f"{path}: expected an int, got {type(value).__name__}")
    number = int(value)
    if isinstance(kind, schema.LiteralType):
        if number not in kind.values:
            raise CodecError("range", f"{path}: expected one of {extra['choices']}, got {number}")
    elif not kind.ge <= number <= kind.le:
        why = _INT_BOUNDS_WHY.get(path.rpartition(".")[2], "an int")
        raise CodecError("range", f"{path}: expected {why}, an int in [{kind.ge}, {kind.le}], got {number}")
    return number


def _within(number: float, kind) -> bool:
    return ((kind.ge is None or number >= kind.ge) and (kind.gt is None or number > kind.gt)
            and (kind.le is None or number <= kind.le) and (kind.lt is None or number < kind.lt))


def _check_vector(path: str, value: Any, items, names) -> np.ndarray:
    length = len(items)
    if isinstance(value, np.ndarray):
        if value.ndim != 1:
            raise CodecError("shape", f"{path}: expected shape ({length},), got {value.shape}")
        value = value.tolist()
    # msgpack's ExtType is a namedtuple: refuse it before it passes for a 2-vector.
    if not isinstance(value, (list, tuple)) or isinstance(value, msgpack.ExtType):
        raise CodecError("type", f"{path}: expected an array of {length} numbers, got {type(value).__name__}")
    if len(value) != length:
        raise CodecError("shape", f"{path}: expected {length} numbers, got {len(value)}")
    numbers = np.empty(length, dtype=np.float64)
    for index, (item, info) in enumerate(zip(value, items)):
        label = f"{path}[{index}]" + (f" ({names[index]})" if names else "")
        number = _to_float(label, item)
        bound, extra = _bare(info)
        if not _within(number, bound):
            limit, strict = (bound.lt, True) if bound.lt is not None else (bound.le, False)
            unit = f" {extra['unit']}" if extra.get("unit") else ""
            raise CodecError("range", f"{label}: expected |value| {'<' if strict else '<='} {limit}{unit}, got {number!r}")
        numbers[index] = number
    numbers.setflags(write=False)
    return numbers
