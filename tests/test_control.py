"""The control plane's own version: a message of another build is refused with an error that
names both versions, and a run between builds says so instead of timing out in silence."""

from __future__ import annotations

import msgpack
import pytest

from skytow.orchestrator import clocks as clocks_module
from skytow.orchestrator.run import RunFailure
from faultkit import bus_run
from skytow.transport import control
from skytow.transport.codec import CodecError


def test_control_messages_carry_their_own_version():
    # The clock protocol and the data have versions of their own (both 2 today, by coincidence).
    message = control.unpack(control.pack("grant", step=3, t_s=0.5, until_s=None, work={"plant": []}))
    assert message["v"] == control.CONTROL_VERSION and message["work"] == {"plant": []}


@pytest.mark.parametrize("version", [1, control.CONTROL_VERSION + 1, "2", None, True, 2.0])
def test_a_control_message_of_another_version_is_refused_naming_both(version):
    wire = {"v": version, "kind": "done", "node": "sensor", "step": 1, "sent": [], "data": [], "t_s": 0.0,
            "next_wakeup_s": None}
    with pytest.raises(CodecError) as refused:
        control.unpack(msgpack.packb(wire))
    assert refused.value.reason == "version"
    assert f"version {version!r}" in str(refused.value)
    assert f"this build speaks {control.CONTROL_VERSION}" in str(refused.value)
    assert "same skytow" in str(refused.value)


def test_a_control_message_that_is_not_a_map_is_malformed():
    with pytest.raises(CodecError) as refused:
        control.unpack(msgpack.packb([1, 2]))
    assert refused.value.reason == "malformed"


def test_the_orchestrator_names_the_version_of_a_report_it_refused(tmp_path):
    bus, _ = bus_run(tmp_path)
    old = msgpack.packb({"v": 1, "kind": "done", "node": "sensor", "step": 1, "sent": [], "next_wakeup_s": None})
    bus.dispatch("clock/done/sensor", old)
    assert bus.dones == {}  # refused: nothing of it is used
    note = bus.foreign_note({"sensor", "plant"})
    assert "sensor: control: version 1, this build speaks" in note and "plant" not in note
    assert bus.foreign_note({"plant"}) == ""


def test_nodes_of_another_build_say_so_and_the_run_fails_with_their_words(tmp_path, monkeypatch):
    """An orchestrator that speaks control version 1 (an older build) grants; the real node
    processes (this build) refuse every grant, log why once, and the run fails naming it."""
    monkeypatch.setattr(control, "CONTROL_VERSION", 1)
    monkeypatch.setattr(clocks_module, "STEP_TIMEOUT_S", 3.0)
    bus, _ = bus_run(tmp_path)
    with pytest.raises(RunFailure) as failure:
        bus.execute()
    text = str(failure.value)
    assert "no answer from" in text
    assert "refused a control message on clock/grant/" in text
    assert "version 1, this build speaks 2" in text
    logs = [path.read_text() for path in (tmp_path / "logs").rglob("*.log")]
    assert logs and all(log.count("refused a control message") <= 1 for log in logs)


def test_keys_as_tuples_pack_to_the_same_bytes_as_lists():
    """The clock packs a grant's and a report's message keys as the tuples they are (no list
    copies on the grant path): msgpack writes a tuple as an array, the bytes the lists made."""
    keys = (("measurement", "sensor", 12, 0.12), ("command/planner", "planner@1", 3, 0.125))
    for kind, fields in (("grant", {"step": 5, "t_s": 0.12, "until_s": None}),
                         ("done", {"node": "agent-1", "step": 5, "data": [b"a", b"b"], "t_s": 0.12,
                                   "next_wakeup_s": 0.13})):
        listed = {"work": {"agent-1": [list(k) for k in keys]}} if kind == "grant" else {"sent": [list(k) for k in keys]}
        tupled = {"work": {"agent-1": keys}} if kind == "grant" else {"sent": list(keys)}
        assert control.pack(kind, **fields, **tupled) == control.pack(kind, **fields, **listed)
        decoded = control.unpack(control.pack(kind, **fields, **tupled))
        assert (decoded["work"]["agent-1"] if kind == "grant" else decoded["sent"]) == [tuple(k) for k in keys]
