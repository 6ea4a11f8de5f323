"""The wire codec: round trips, every rejection reason with its wording, fuzzed decode."""

from __future__ import annotations

import math
import os

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skytow.transport.codec import (
    KINDS,
    MAX_SAMPLE_INDEX,
    MAX_SEQ,
    REJECT_REASONS,
    SCHEMA_VERSION,
    CodecError,
    Message,
    decode,
    describe_kinds,
    encode,
    make_message,
    encode_outgoing,
    validate,
    validate_fields,
)
from skytow.transport.receipt import RejectCounter, SequenceFilter
from skytow.transport.codec import _validate_fast

Q_OK = [0.1, -0.2, 0.3, 1.0, 2.0, 3.0, 0.01, 0.02, 0.03]


def header(kind: str, **overrides) -> dict:
    base = {"v": SCHEMA_VERSION, "kind": kind, "sender": "sensor", "seq": 7, "t_s": 1.5, "deliver_s": 1.55}
    base.update(overrides)
    return base


def measurement(**overrides) -> dict:
    msg = header("measurement") | {"h": 3, "t_sample_s": 1.5, "q": list(Q_OK)}
    msg.update(overrides)
    return msg


def command(**overrides) -> dict:
    msg = header("command", sender="planner") | {
        "robot": 2,
        "h": 3,
        "u": [0.5, -1, 0.0],
        "gain_per_s": 2.0,
        "hold_s": 0.1,
        "apply_at_s": 0.08,
    }
    msg.update(overrides)
    return msg


def truth(**overrides) -> dict:
    msg = header("truth", sender="plant") | {"h": 0, "q": Q_OK, "p": [0.0] * 9, "u": list(range(9))}
    msg.update(overrides)
    return msg


def event(**overrides) -> dict:
    msg = header("event", sender="agent-1") | {"level": "warning", "text": "near singularity", "node": "agent-1"}
    msg.update(overrides)
    return msg


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("build", [measurement, command, truth, event])
def test_round_trip_keeps_every_value(build):
    wire = build()
    message = decode(encode(wire))
    assert isinstance(message, Message)
    back = message.to_wire()
    assert back.keys() == wire.keys()
    for key, value in wire.items():
        if isinstance(value, list):
            assert back[key] == [float(x) for x in value]
        else:
            assert back[key] == value
    assert decode(encode(message)).to_wire() == back


def test_vectors_are_read_only_float64_and_body_is_read_only():
    message = decode(encode(measurement()))
    q = message.body["q"]
    assert q.dtype == np.float64 and q.shape == (9,)
    assert not q.flags.writeable
    with pytest.raises(ValueError):
        q[0] = 1.0
    with pytest.raises(TypeError):
        message.body["q"] = None  # type: ignore[index]
    with pytest.raises(AttributeError):
        message.seq = 8  # type: ignore[misc]


def test_ints_in_vectors_become_floats_and_numpy_input_is_accepted():
    message = decode(encode(command(u=np.array([1, 2, 3]))))
    assert message.body["u"].tolist() == [1.0, 2.0, 3.0]
    assert isinstance(decode(encode(truth())).body["u"][3], np.floating)


def test_make_message_fills_the_version():
    message = make_message(
        "event", sender="orchestrator", seq=0, t_s=0.0, deliver_s=0.0, body={"level": "info", "text": "", "node": "x"}
    )
    assert decode(encode(message)).body["level"] == "info"


def test_describe_kinds_lists_every_field():
    text = describe_kinds()
    for kind, fields in KINDS.items():
        for name in fields:
            assert f"{kind}.{name}:" in text


# --------------------------------------------------------------------------- rejections


REJECTIONS = [
    (measurement(v=1), "version", r"message\.v: expected schema version 3, got 1 \(version 1 \(skytow before "
                                  r"delay compensation\).*run every node from the same skytow build"),
    (measurement(v=2), "version", r"message\.v: expected schema version 3, got 2 \(version 2 \(skytow before issue 28\) "
                                    r"sent a robot's command without the instant it applies at"),
    (measurement(v=4), "version", r"message\.v: expected schema version 3, got 4$"),
    (measurement(v=True), "version", r"message\.v"),
    ({k: v for k, v in measurement().items() if k != "v"}, "version", r"got None"),
    (measurement(kind="telemetry"), "kind", r"message\.kind: expected one of .*got 'telemetry'"),
    ({k: v for k, v in measurement().items() if k != "q"}, "field", r"measurement: missing fields \['q'\]"),
    (measurement(extra=1), "field", r"measurement: unexpected fields \['extra'\]"),
    (measurement(q=Q_OK[:8]), "shape", r"measurement\.q: expected 9 numbers, got 8"),
    (measurement(q="not a vector"), "type", r"measurement\.q: expected an array of 9 numbers, got str"),
    (measurement(q=Q_OK[:8] + ["x"]), "type", r"measurement\.q\[8\] \(psi\): expected a number, got str"),
    (measurement(q=Q_OK[:8] + [True]), "type", r"got bool"),
    (measurement(q=Q_OK[:8] + [math.nan]), "non_finite", r"measurement\.q\[8\] \(psi\): expected a finite number, got nan"),
    (measurement(t_sample_s=math.inf), "non_finite", r"measurement\.t_sample_s: expected a finite number, got inf"),
    (measurement(q=[4.0] + Q_OK[1:]), "range", r"q\[0\] \(alpha_1\): expected \|value\| <= 3\.14\d* rad, got 4\.0"),
    (measurement(q=Q_OK[:7] + [math.pi / 2, 0.0]), "range", r"q\[7\] \(theta\): expected \|value\| < 1\.57\d* rad"),
    (measurement(q=Q_OK[:5] + [1e3 + 1] + Q_OK[6:]), "range", r"q\[5\] \(z\): expected \|value\| <= 1000\.0 m"),
    (measurement(q=Q_OK[:6] + [7.0] + Q_OK[7:]), "range", r"q\[6\] \(phi\)"),
    (measurement(h=-1), "range", r"measurement\.h: expected a sample index a run can reach, an int in \[0, "),
    (measurement(h=1.0), "type", r"measurement\.h: expected an int, got float"),
    (measurement(sender=""), "range", r"measurement\.sender: expected 1\.\.64 characters, got 0"),
    (measurement(sender="s" * 65), "range", r"expected 1\.\.64 characters, got 65"),
    (measurement(sender=5), "type", r"measurement\.sender: expected a str, got int"),
    (measurement(seq=-1), "range", r"measurement\.seq"),
    (measurement(t_s=-0.1), "range", r"measurement\.t_s: expected a float >= 0\.0, got -0\.1"),
    (measurement(deliver_s=1.4), "range", r"measurement\.deliver_s: expected a float >= 1\.5, got 1\.4"),
    (command(robot=4), "range", r"command\.robot: expected one of \(1, 2, 3\), got 4"),
    (command(u=[1000.5, 0, 0]), "range", r"command\.u\[0\]: expected \|value\| <= 1000\.0 m/s, got 1000\.5"),
    (command(gain_per_s=2e6), "range", r"command\.gain_per_s: expected a float >= 0\.0 and <= 1000000\.0"),
    (command(gain_per_s=-1.0), "range", r"command\.gain_per_s"),
    (command(hold_s=0.0), "range", r"command\.hold_s: expected a float > 0\.0, got 0\.0"),
    (event(level="debug"), "range", r"event\.level: expected one of \('info', 'warning', 'error'\), got 'debug'"),
    (event(text="x" * 2001), "range", r"event\.text: expected 0\.\.2000 characters, got 2001"),
    (truth(p=[0.0] * 10), "shape", r"truth\.p: expected 9 numbers, got 10"),
    (truth(u=np.zeros((3, 3))), "shape", r"truth\.u: expected shape \(9,\), got \(3, 3\)"),
]


@pytest.mark.parametrize(("wire", "reason", "pattern"), REJECTIONS)
def test_encode_rejects_with_reason_and_wording(wire, reason, pattern):
    with pytest.raises(CodecError, match=pattern) as caught:
        encode(wire)
    assert caught.value.reason == reason


@pytest.mark.parametrize(("wire", "reason", "pattern"), REJECTIONS)
def test_decode_rejects_the_same_bytes_the_same_way(wire, reason, pattern):
    if isinstance(wire.get("u"), np.ndarray):
        wire = wire | {"u": wire["u"].tolist()}
    data = msgpack.packb(wire, use_bin_type=True)
    with pytest.raises(CodecError) as caught:
        decode(data)
    assert caught.value.reason == reason


# Each garbage input and the reason its rejection must carry.
GARBAGE = [
    (b"", "malformed"),
    (b"\xc1", "malformed"),  # never-used msgpack byte
    (msgpack.packb(measurement())[:-3], "malformed"),  # truncated
    (msgpack.packb(measurement()) + b"\x00", "malformed"),  # trailing bytes
    (msgpack.packb([1, 2, 3]), "malformed"),  # not a map
    (msgpack.packb(7), "malformed"),
    (msgpack.packb({b"v": 1}, use_bin_type=True), "malformed"),  # bytes keys
    (msgpack.packb({1: 1}), "malformed"),  # int keys
    (msgpack.packb(measurement(q=[[1.0]] * 9)), "type"),  # nested garbage
    (b"\x91" * 100_000, "malformed"),  # deep nesting beyond the size limit
    (b"\x91" * 60_000 + b"\xc0", "malformed"),  # deep nesting within it
    (msgpack.packb(measurement(sender=b"bytes")), "type"),
    (msgpack.packb(measurement(q=msgpack.ExtType(5, b"x"))), "type"),  # a namedtuple of length 2 in Python
    (b"\xa3\xff\xfe\xfd", "malformed"),  # invalid utf-8 str
]


@pytest.mark.parametrize("data, reason", GARBAGE)
def test_decode_rejects_garbage_with_its_reason(data, reason):
    with pytest.raises(CodecError) as caught:
        decode(data)
    assert caught.value.reason == reason


def test_ints_on_the_wire_are_bounded_by_what_a_run_can_reach_and_beyond_is_refused_with_why():
    """A sample index ``h`` is at most MAX_SAMPLE_INDEX = 1e9 (the scenario refuses more
    periods) and a sequence number at most MAX_SEQ = 1e12: those decode exactly. One more, an
    int64's largest and msgpack's largest, 2**64 - 1 (which made every later sample look
    stale), are refused as out of range, with the range and why in the message, by decode,
    encode and encode_outgoing alike."""
    assert (MAX_SAMPLE_INDEX, MAX_SEQ) == (10**9, 10**12)
    message = decode(msgpack.packb(measurement(h=MAX_SAMPLE_INDEX, seq=MAX_SEQ)))
    assert (message.body["h"], message.seq) == (MAX_SAMPLE_INDEX, MAX_SEQ)
    for field, bound, why in (("h", MAX_SAMPLE_INDEX, "a sample index a run can reach"),
                              ("seq", MAX_SEQ, "a sequence number a run can reach")):
        for value in (bound + 1, 2**63 - 1, 2**64 - 1):
            with pytest.raises(CodecError, match=rf"measurement\.{field}: expected {why}, an int in "
                                                 rf"\[0, {bound}\], got {value}") as error:
                decode(msgpack.packb(measurement(**{field: value})))
            assert error.value.reason == "range"
            with pytest.raises(CodecError) as error:
                encode(measurement(**{field: value}))
            assert error.value.reason == "range"
            wire = measurement(**{field: value})
            header = {name: wire.pop(name) for name in ("sender", "seq", "t_s", "deliver_s")}
            wire.pop("v"), wire.pop("kind")
            with pytest.raises(CodecError) as error:
                encode_outgoing("measurement", **header, body=wire)
            assert error.value.reason == "range"


def test_a_scenario_refuses_more_periods_than_the_wire_has_sample_indices():
    from skytow.system import scenario as scenarios

    with pytest.raises(scenarios.ScenarioError,
                       match=r"\[control\] periods: expected at most 1000000000 \(the largest sample index the wire "
                             r"carries\), got 1000000001"):
        scenarios.from_dict({"control": {"periods": MAX_SAMPLE_INDEX + 1}})


def test_decode_refuses_ext_types_as_vectors():
    with pytest.raises(CodecError, match=r"measurement\.q: expected an array of 9 numbers, got ExtType") as caught:
        decode(msgpack.packb(measurement(q=msgpack.ExtType(5, b"x"))))
    assert caught.value.reason == "type"


def test_decode_rejects_non_bytes():
    with pytest.raises(CodecError, match="decode: expected bytes, got str") as caught:
        decode("text")  # type: ignore[arg-type]
    assert caught.value.reason == "malformed"


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300))
def test_decode_fuzz_random_bytes(data):
    try:
        decode(data)
    except CodecError:
        pass


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=10) | st.dictionaries(st.text(max_size=8), children, max_size=8),
    max_leaves=30,
)


@settings(max_examples=400, deadline=None)
@given(st.dictionaries(st.sampled_from(sorted(measurement()) + ["x"]), msgpack_values, max_size=4))
def test_decode_fuzz_near_miss_maps(fields):
    """A valid measurement with up to four fields replaced by arbitrary msgpack values (a near
    miss: the arbitrary maps and bytes are test_hostile_decoder's): refused or sound."""
    wire = measurement() | fields
    try:
        message = decode(msgpack.packb(wire, use_bin_type=True))
    except CodecError:
        return
    assert message.kind in KINDS


# --------------------------------------------------------------------------- fast path


def outcome(check, wire):
    """What ``check`` makes of ``wire``: the message's fields and body types, or the error."""
    try:
        message = check(wire)
    except CodecError as error:
        return ("error", error.reason, str(error))
    body = {name: (type(value), value.tolist() if isinstance(value, np.ndarray) else value,
                   getattr(value, "flags", None) is not None and not value.flags.writeable)
            for name, value in message.body.items()}
    return ("ok", message.kind, message.sender, type(message.seq), message.seq, type(message.t_s), message.t_s,
            type(message.deliver_s), message.deliver_s, body)


@pytest.mark.parametrize("build", [measurement, command, truth, event])
def test_the_fast_path_takes_the_wire_s_own_case_and_agrees_with_the_full_path(build):
    # What a node sends: floats as floats, ints as ints, vectors as lists of floats.
    wire = build()
    wire = {key: [float(x) for x in value] if isinstance(value, list) else value for key, value in wire.items()}
    assert _validate_fast(wire) is not None
    assert outcome(validate, wire) == outcome(validate_fields, wire)
    decoded = msgpack.unpackb(msgpack.packb(wire, use_bin_type=True), raw=False)
    assert _validate_fast(decoded) is not None


edge_values = (st.none() | st.booleans() | st.integers(min_value=-3, max_value=2**64 + 1)
               | st.sampled_from([0.0, -0.0, 1e-300, 1.5, 1.55, 3.0, math.pi, math.pi / 2, 1e3, 1e3 + 1e-9, 1e6, 2e6,
                                  -1.0, math.inf, -math.inf, math.nan, 2**64, float(2**64)])
               | st.floats(allow_nan=True, allow_infinity=True)
               | st.sampled_from(["", "x", "sensor", "agent-2@1", "info", "warning", "error", "e" * 65, "t" * 2001])
               | st.lists(st.floats(allow_nan=True, allow_infinity=True) | st.integers(-5, 5) | st.booleans(),
                          min_size=2, max_size=10)
               | st.tuples(st.floats(), st.floats(), st.floats()))


@settings(max_examples=1500, deadline=None)
@given(st.sampled_from([measurement, command, truth, event]),
       st.dictionaries(st.sampled_from(sorted(set(measurement()) | set(command()) | set(truth()) | set(event()))
                                       + ["x"]), edge_values, max_size=4),
       st.lists(st.sampled_from(sorted(set(measurement()) | set(command()) | set(truth()) | set(event()))),
                max_size=2))
def test_fast_and_full_paths_agree_on_near_misses(build, changes, dropped):
    """Same message or the same error, reason and words, whatever the mutation."""
    wire = build() | changes
    for key in dropped:
        wire.pop(key, None)
    assert outcome(validate, wire) == outcome(validate_fields, wire)


def sent(check, wire):
    """What sending ``wire`` (a flat map) through ``check`` gives: the bytes, or the error."""
    header = {key: wire[key] for key in ("sender", "seq", "t_s", "deliver_s") if key in wire}
    body = {key: value for key, value in wire.items() if key not in ("v", "kind", "sender", "seq", "t_s", "deliver_s")}
    try:
        return ("ok", check(wire.get("kind"), body=body, **header))
    except (CodecError, TypeError) as error:
        return ("error", type(error).__name__, getattr(error, "reason", None), str(error))


def encode_made(kind, **fields):
    return encode(make_message(kind, **fields))


@pytest.mark.parametrize("build", [measurement, command, truth, event])
def test_the_send_path_packs_the_same_bytes_as_make_message_then_encode(build):
    wire = {key: [float(x) for x in value] if isinstance(value, list) else value for key, value in build().items()}
    # The behaviour's own field order does not matter: the bytes follow the schema's.
    shuffled = dict(reversed(list(wire.items())))
    assert sent(encode_outgoing, shuffled) == sent(encode_made, shuffled) == sent(encode_made, wire)
    assert sent(encode_outgoing, shuffled)[0] == "ok"


@settings(max_examples=1000, deadline=None)
@given(st.sampled_from([measurement, command, truth, event]),
       st.dictionaries(st.sampled_from(sorted(set(measurement()) | set(command()) | set(truth()) | set(event()))
                                       + ["x"]), edge_values, max_size=4))
def test_the_send_path_agrees_with_make_message_then_encode_on_near_misses(build, changes):
    wire = build() | changes
    wire.pop("v", None)
    assert sent(encode_outgoing, wire) == sent(encode_made, wire)


# --------------------------------------------------------------------------- sequence filter


def test_sequence_filter_accepts_rising_rejects_duplicate_and_stale():
    filt = SequenceFilter()
    counter = RejectCounter()
    for seq in (0, 1, 5):
        filt.check(decode(encode(measurement(seq=seq))))
    for seq, reason in ((5, "duplicate"), (3, "stale")):
        with pytest.raises(CodecError, match=rf"measurement\.seq from 'sensor': expected > 5, got {seq}") as caught:
            filt.check(decode(encode(measurement(seq=seq))))
        assert caught.value.reason == reason
        counter.record(caught.value)
    assert filt.last_accepted("sensor", "measurement") == 5
    assert counter.as_dict() == {"duplicate": 1, "stale": 1}
    assert counter.total == 2


def test_sequence_filter_keys_by_sender_kind_and_stream():
    filt = SequenceFilter()
    filt.check(decode(encode(command(seq=4))), stream="1")
    filt.check(decode(encode(command(seq=4))), stream="2")
    filt.check(decode(encode(command(seq=4, sender="agent-1"))), stream="1")
    filt.check(decode(encode(event(seq=4))))
    with pytest.raises(CodecError, match="got 4 again"):
        filt.check(decode(encode(command(seq=4))), stream="2")


def test_codec_error_rejects_unknown_reason():
    with pytest.raises(ValueError, match="CodecError reason: expected one of"):
        CodecError("nope", "x")


def test_the_pure_transport_modules_keep_zenoh_out():
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys, skytow.transport.codec, skytow.transport.link, skytow.transport.runner, skytow.transport.behaviour; "
            "assert 'zenoh' not in sys.modules; import skytow.transport.session; assert 'zenoh' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60, cwd=Path(__file__).resolve().parents[1])


# --------------------------------------------------------------------------- the wire is plain msgpack


def test_a_map_written_by_hand_with_plain_msgpack_decodes_in_any_key_order():
    """The wire is a plain msgpack map: a peer that packs it with msgpack itself, keys in any
    order, ints where floats belong, is understood."""
    by_hand = {"q": [1, 0.5, 0.25, 0, 0, 0, 0, 0, 0], "kind": "measurement", "t_sample_s": 1, "h": 3,
               "deliver_s": 1.5, "seq": 2, "sender": "a-peer", "t_s": 1.25, "v": SCHEMA_VERSION}
    message = decode(msgpack.packb(by_hand, use_bin_type=True))
    assert (message.kind, message.sender, message.seq, message.t_s, message.deliver_s) == (
        "measurement", "a-peer", 2, 1.25, 1.5)
    assert message.body["t_sample_s"] == 1.0 and type(message.body["t_sample_s"]) is float
    assert message.body["q"].tolist() == [1.0, 0.5, 0.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # The bytes of a hand-written event, spelled out: fixmap of 9, then key/value pairs.
    raw = (b"\x89" + b"\xa1v" + bytes([SCHEMA_VERSION]) + b"\xa4kind\xa5event" + b"\xa6sender\xa1x"
           + b"\xa3seq\x00" + b"\xa3t_s\x00" + b"\xa9deliver_s\x00" + b"\xa5level\xa4info" + b"\xa4text\xa0"
           + b"\xa4node\xa1x")
    event_message = decode(raw)
    assert (event_message.kind, event_message.t_s, dict(event_message.body)) == (
        "event", 0.0, {"level": "info", "text": "", "node": "x"})


@pytest.mark.parametrize("build", [measurement, command, truth, event])
def test_plain_msgpack_reads_what_we_write_and_packs_the_same_bytes(build):
    wire = {key: [float(x) for x in value] if isinstance(value, list) else value for key, value in build().items()}
    body = {key: value for key, value in wire.items() if key not in ("v", "kind", "sender", "seq", "t_s", "deliver_s")}
    ours = encode_outgoing(wire["kind"], sender=wire["sender"], seq=wire["seq"], t_s=wire["t_s"],
                           deliver_s=wire["deliver_s"], body=body)
    assert msgpack.unpackb(ours, raw=False) == wire
    assert ours == encode(wire) == msgpack.packb(wire, use_bin_type=True)  # the same bytes, key for key
    assert list(msgpack.unpackb(ours, raw=False)) == ["v", "kind", "sender", "seq", "t_s", "deliver_s", *body]


def test_a_plan_travels_as_plain_msgpack_too():
    body = {"h": 4, "t_sample_s": 0.04, "apply_at_s": 0.06, "u": [0.5] * 9, "gain_per_s": 50.0, "hold_s": 0.01}
    ours = encode_outgoing("plan", sender="planner", seq=4, t_s=0.04, deliver_s=0.05, body=body)
    assert msgpack.unpackb(ours, raw=False) == header("plan", sender="planner", seq=4, t_s=0.04, deliver_s=0.05) | body
    assert decode(msgpack.packb(msgpack.unpackb(ours, raw=False))).body["apply_at_s"] == 0.06


# --------------------------------------------------------------------------- issue 19: mutation survivors
def test_a_sequence_filter_says_nothing_before_its_first_message_and_knows_no_seq():
    first = validate(measurement())
    sequence = SequenceFilter()
    assert sequence.verdict(first) is None and sequence.last_accepted("sensor", "measurement") is None
    sequence.check(first)
    again = sequence.verdict(first)  # the default stream of verdict is check's
    assert again.reason == "duplicate" and sequence.last_accepted("sensor", "measurement") == 7


def test_an_earlier_incarnation_is_stale_named_with_both_incarnations():
    sequence = SequenceFilter()
    sequence.check(validate(measurement(sender="sensor@2", seq=0)))
    error = sequence.verdict(validate(measurement(sender="sensor@1", seq=9)))
    assert error.reason == "stale"
    assert str(error) == "measurement from 'sensor@1': incarnation 1 of 'sensor' was replaced by incarnation 2"


def test_a_number_too_large_for_a_float_is_out_of_range_named():
    with pytest.raises(CodecError) as caught:
        validate(measurement(t_s=10**400))
    assert caught.value.reason == "range"
    assert str(caught.value) == f"measurement.t_s: expected a float-sized number, got {10**400}"


def test_the_field_by_field_path_takes_the_bounds_themselves():
    """Closed bounds hold at the bound on the full path too: t_s = 0, a gain of exactly
    MAX_GAIN_PER_S, alpha = pi."""
    from skytow.transport.codec import MAX_GAIN_PER_S
    at_bounds = command(t_s=0.0, deliver_s=0.0, gain_per_s=MAX_GAIN_PER_S)
    message = validate_fields(at_bounds)
    assert (message.t_s, message.body["gain_per_s"]) == (0.0, MAX_GAIN_PER_S)
    q = list(Q_OK)
    q[0] = math.pi
    assert validate_fields(measurement(q=q)).body["q"][0] == math.pi


def test_describe_kinds_gives_one_line_per_payload_field_with_its_spec():
    lines = describe_kinds().split("\n")
    assert len(lines) == 4 + 3 + 6 + 6 + 3 + 1  # truth, measurement, command, plan, event, reference: the table
    assert "reference.load: 6 floats (bounded)" in lines
    for line in ("truth.q: 9 floats (bounded)", "truth.p: 9 floats", "command.robot: int in {1, 2, 3}",
                 "command.u: 3 floats (bounded)", "event.text: str of 0..2000 chars", "event.node: str of 0..64 chars",
                 "command.hold_s: float > 0.0", "command.gain_per_s: float >= 0.0 and <= 1000000.0"):
        assert line in lines
    (level,) = [line for line in lines if line.startswith("event.level: ")]
    assert level.startswith("event.level: str in {") and all(f"'{name}'" in level for name in ("info", "warning", "error"))


def test_describe_kinds_prints_the_event_levels_in_their_order_in_every_process():
    """The levels in the codec's order, whatever the string hashing of the process (a set of
    strings printed them in an order that changed from one process to the next)."""
    import subprocess
    import sys

    from skytow.transport.codec import EVENT_LEVELS

    code = "import skytow.plant; from skytow.transport.codec import describe_kinds; print(describe_kinds())"
    outputs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                              env={**os.environ, "PYTHONHASHSEED": str(seed)}).stdout for seed in range(6)}
    assert len(outputs) == 1
    (level,) = [line for line in outputs.pop().splitlines() if line.startswith("event.level: ")]
    assert level == "event.level: str in {" + ", ".join(repr(name) for name in EVENT_LEVELS) + "}"


def test_the_full_path_refuses_what_is_not_a_map_or_has_other_keys_naming_it():
    for wire, text in (([1], "message: expected a map, got list"), ({1: 2}, "message: expected str keys, got 1")):
        with pytest.raises(CodecError) as caught:
            validate_fields(wire)
        assert (caught.value.reason, str(caught.value)) == ("malformed", text)


def test_decode_names_size_garbage_int_keys_and_anything_unexpected(monkeypatch):
    from skytow.transport import codec
    def refusal(data):
        with pytest.raises(CodecError) as caught:
            decode(data)
        return caught.value.reason, str(caught.value)
    assert refusal(b"\x00" * (codec.MAX_MESSAGE_BYTES + 1)) == (
        "malformed", f"decode: expected at most {codec.MAX_MESSAGE_BYTES} bytes, got {codec.MAX_MESSAGE_BYTES + 1}")
    at_limit = refusal(b"\x00" * codec.MAX_MESSAGE_BYTES)  # not too large: garbage
    assert at_limit[1].startswith("decode: expected one msgpack map, got bytes that fail: ")
    assert refusal(msgpack.packb({1: 2})) == ("malformed", "message: expected str keys, got 1")
    def broken(_):
        raise RuntimeError("boom")
    monkeypatch.setattr(codec, "validate_fields", broken)
    assert refusal(msgpack.packb({"v": 1})) == ("malformed", "decode: unexpected content (RuntimeError: boom)")


def test_long_names_are_shown_cut_at_80_characters():
    for wire, shown in ((measurement(kind="k" * 100), "k" * 80), (event(level="l" * 100), "l" * 80)):
        with pytest.raises(CodecError) as caught:
            validate_fields(wire)
        assert f"got {shown!r}" in str(caught.value)


def test_two_unexpected_fields_are_listed_comma_separated():
    with pytest.raises(CodecError, match=r"measurement: unexpected fields \['a', 'b'\]; a measurement has"):
        validate_fields(measurement(a=1, b=2))


def test_the_full_path_takes_the_string_and_int_bounds_themselves():
    assert validate_fields(event(text="")).body["text"] == ""
    assert validate_fields(event(text="t" * 2000)).body["text"] == "t" * 2000
    assert validate_fields(measurement(sender="s" * 64)).sender == "s" * 64
    assert validate_fields(measurement(seq=MAX_SEQ)).seq == MAX_SEQ
    assert validate_fields(measurement(h=MAX_SAMPLE_INDEX)).body["h"] == MAX_SAMPLE_INDEX


def test_a_reject_counter_counts_every_rejection():
    counter = RejectCounter()
    for _ in range(2):
        counter.record(CodecError("stale", "x"))
    assert counter.count("stale") == 2 and counter.total == 2 and counter.as_dict() == {"stale": 2}


def test_what_the_send_path_refuses_or_cannot_take_fast_goes_through_make_message():
    """A refused command raises make_message's own error; a body that is not a dict (a
    read-only mapping) is packed to make_message-then-encode's bytes."""
    from types import MappingProxyType
    wire = command(u=[2000.0, 0.0, 0.0])  # beyond MAX_ROBOT_SPEED_M_PER_S
    refused = sent(encode_outgoing, wire)
    assert refused[:3] == ("error", "CodecError", "range") and refused == sent(encode_made, wire)
    header = {key: command()[key] for key in ("sender", "seq", "t_s", "deliver_s")}
    body = {key: value for key, value in command().items() if key not in ("v", "kind", *header)}
    packed = encode_outgoing("command", body=MappingProxyType(body), **header)
    assert packed == encode(make_message("command", body=body, **header))
    assert decode(packed).body["robot"] == 2
