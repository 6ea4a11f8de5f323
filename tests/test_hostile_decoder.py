"""Property-based fuzz of the decoder: whatever the bytes, decode raises only CodecError, and
whatever it accepts is a valid message (it re-validates and round-trips bit for bit)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings, strategies as st

from skytow.transport.codec import KINDS, CodecError, Message, decode, encode, make_message, validate

FUZZ = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
Q_REF = [1.309, 1.309, 1.309, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]
VALID_BODIES = {
    "truth": {"h": 3, "q": Q_REF, "p": [0.1] * 9, "u": [0.0] * 9},
    "measurement": {"h": 3, "t_sample_s": 0.03, "q": Q_REF},
    "command": {"robot": 2, "h": 3, "u": [0.1, -0.2, 0.3], "gain_per_s": 25.0, "hold_s": 0.01, "apply_at_s": 0.03},
    "event": {"level": "warning", "text": "watchdog", "node": "agent-1"},
}

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20), st.binary(max_size=20),
)
structures = st.recursive(
    scalars, lambda children: st.one_of(st.lists(children, max_size=10),
                                        st.dictionaries(st.one_of(st.text(max_size=12), st.integers(-(2**63), 2**64 - 1)), children,
                                                        max_size=10)),
    max_leaves=40)


DECODE_REASONS = ("malformed", "version", "kind", "field", "type", "shape", "non_finite", "range")
MAX_MESSAGE_BYTES = 65536  # the codec's documented size limit


def readable_map(data: bytes) -> bool:
    """Whether msgpack (not the codec) reads ``data`` as one map with str keys, within the size limit."""
    if len(data) > MAX_MESSAGE_BYTES:
        return False
    try:
        value = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:
        return False
    return isinstance(value, dict) and all(isinstance(key, str) for key in value)


def valid_wire(kind: str) -> dict:
    return make_message(kind, sender="sensor", seq=7, t_s=0.03, deliver_s=0.035, body=VALID_BODIES[kind]).to_wire()


def assert_sound(data: bytes) -> None:
    """The decoder's contract on ``data``: CodecError, or a message that holds up."""
    try:
        message = decode(data)
    except CodecError as error:
        # Decoding judges one message alone: the receiver's reasons (stale, duplicate,
        # sender) never come from it. Bytes that msgpack itself cannot read as one map with
        # str keys are malformed, whatever else is wrong with them.
        assert error.reason in DECODE_REASONS, error.reason
        if not readable_map(data):
            assert error.reason == "malformed", (error.reason, str(error))
        assert str(error)
        return
    assert isinstance(message, Message)
    wire = message.to_wire()
    again = validate(wire)  # re-validates
    assert encode(again) == encode(message)
    assert decode(encode(message)).to_wire() == wire  # round-trips
    for value in wire.values():
        if isinstance(value, float):
            assert math.isfinite(value)
        if isinstance(value, list):
            assert all(math.isfinite(x) for x in value)


@FUZZ
@given(st.binary(max_size=300))
def test_arbitrary_bytes_never_crash_the_decoder(data):
    assert_sound(data)


@FUZZ
@given(structures)
def test_arbitrary_msgpack_structures_are_rejected_or_sound(value):
    assert_sound(msgpack.packb(value, use_bin_type=True))


@FUZZ
@given(st.sampled_from(sorted(VALID_BODIES)), st.data())
def test_mutated_valid_messages_are_rejected_or_sound(kind, data):
    wire = valid_wire(kind)
    fields = sorted(wire)
    mutation = data.draw(st.sampled_from(["replace", "delete", "add", "element", "bytes"]))
    if mutation == "replace":
        wire[data.draw(st.sampled_from(fields))] = data.draw(structures)
    elif mutation == "delete":
        del wire[data.draw(st.sampled_from(fields))]
    elif mutation == "add":
        wire[data.draw(st.text(max_size=8))] = data.draw(scalars)
    elif mutation == "element":
        vectors = [name for name, value in wire.items() if isinstance(value, list)]
        if vectors:
            name = data.draw(st.sampled_from(vectors))
            index = data.draw(st.integers(min_value=0, max_value=len(wire[name]) - 1))
            wire[name][index] = data.draw(scalars)
    packed = msgpack.packb(wire, use_bin_type=True)
    if mutation == "bytes":
        raw = bytearray(packed)
        for _ in range(data.draw(st.integers(min_value=1, max_value=4))):
            raw[data.draw(st.integers(min_value=0, max_value=len(raw) - 1))] = data.draw(st.integers(0, 255))
        packed = bytes(raw[: data.draw(st.integers(min_value=0, max_value=len(raw)))])
    assert_sound(packed)


def test_the_mutations_start_from_valid_messages_of_every_base_kind():
    assert set(VALID_BODIES) <= set(KINDS)
    for kind in VALID_BODIES:
        assert decode(encode(valid_wire(kind))).kind == kind


def test_non_finite_and_out_of_range_never_pass():
    for bad, reason in (([np.nan] + Q_REF[1:], "non_finite"), ([4.0] + Q_REF[1:], "range"), (Q_REF[:8], "shape")):
        wire = valid_wire("measurement") | {"q": bad}
        try:
            decode(msgpack.packb(wire))
        except CodecError as error:
            assert error.reason == reason
        else:
            raise AssertionError(f"{bad} passed")
