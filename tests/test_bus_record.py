"""The bus recorded as MCAP (results/busrecord.py) and replayed (orchestrator/replay.py):
docs/recording.md#the-bus-as-mcap and #replay.

One recorded sim-time run (the far scenario, both strategies, 10 periods, a lossy, jittery,
duplicating link) is read back with the mcap package's own reader and checked against the
summary's counts, the trace journal's bytes and the wire's schema; then replayed, unchanged
(every node equal) and with a changed gain (the first differing command)."""

from __future__ import annotations

import base64
import json
from collections import Counter
from pathlib import Path

import msgspec
import pytest

from skytow.orchestrator import replay
from skytow.results import busrecord
from skytow.system import scenario as scenarios
from skytow.system.trace import read_journal as read_trace_journal

RUN_ARGS = ("run", "scenarios/paper-far-online.toml", "--periods", "10", "--record-bus", "--insecure",
            "--loss", "0.2", "--duplicate", "0.3", "--latency-ms", "3", "--jitter-ms", "2", "--json", "--quiet")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, run_cli):
    out = tmp_path_factory.mktemp("bus")
    result = run_cli(*RUN_ARGS, "--out", out, "--run-id", "rec")
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout)
    return out / "rec", summary


def _channels(path: Path) -> dict[str, list[dict]]:
    """topic -> events, with the mcap package's reader (not ours)."""
    from mcap.reader import make_reader

    events: dict[str, list[dict]] = {}
    with open(path, "rb") as file:
        reader = make_reader(file)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            events.setdefault(channel.topic, []).append(json.loads(message.data))
        counted = sum(summary.statistics.channel_message_counts.values())
    assert counted == sum(len(v) for v in events.values())
    return events


def test_the_mcap_counts_per_stream_equal_the_summary(recorded):
    run_dir, summary = recorded
    assert summary["bus_recording"].endswith("rec/bus.mcap")
    events = _channels(run_dir / "bus.mcap")
    strategies = summary["scenarios"][0]["strategies"]
    assert {topic.split("/")[2] for topic in events} == {"offline", "online"}
    for strategy, result in strategies.items():
        measurement = events[f"/paper-far-online/{strategy}/measurement"]
        sent = [e for e in measurement if e["event"] == "sent"]
        lost = [e for e in measurement if e["event"] == "lost"]
        samples = result["samples"]
        assert len({e["seq"] for e in sent}) + len(lost) == samples["sent"]
        assert len(lost) == samples["lost"] and samples["lost"] > 0
        assert sum(e["copy"] == 1 for e in sent) == samples["duplicated"] > 0
        # every copy sent is one message; every delivered copy one per receiver
        receivers = {"offline": 3, "online": 4}[strategy]
        delivered = [e for e in measurement if e["event"] == "delivered"]
        assert len(delivered) <= len(sent) * receivers
        assert {e["receiver"] for e in delivered} == ({"agent-1", "agent-2", "agent-3"} |
                                                      ({"planner"} if strategy == "online" else set()))
        applied = sum(e["event"] == "delivered" and e["verdict"] == "applied" and e["receiver"] == "plant"
                      for robot in (1, 2, 3) for e in events[f"/paper-far-online/{strategy}/command/robot/{robot}"])
        assert applied == result["commands_applied"] == 27
        refused = Counter(e["receiver"] for topic, stream in events.items() if topic.split("/")[2] == strategy
                          for e in stream if e.get("event") == "delivered" and e["verdict"] != "applied")
        assert refused
        for node, count in refused.items():  # copies refused after their instant; the rest on receipt
            assert count <= sum(result["rejected"].get(node, {}).values())
        if strategy == "online":
            planner = events["/paper-far-online/online/command/planner"]
            assert sum(e["event"] == "lost" for e in planner) == result["planner_commands"]["lost"]


def test_the_raw_bytes_are_the_bytes_that_went_on_the_bus(recorded):
    """Against the trace journal, which the orchestrator writes from the same reports."""
    run_dir, _ = recorded
    events = _channels(run_dir / "bus.mcap")
    for strategy in ("offline", "online"):
        journal = run_dir / "paper-far-online" / "logs" / strategy / "trace.journal"
        from_trace = sorted((stream, data) for _, stream, data in read_trace_journal(journal))
        from_mcap = sorted((e["stream"], base64.b64decode(e["raw"])) for topic, stream in events.items()
                           if topic.split("/")[2] == strategy for e in stream if e.get("event") == "sent")
        assert from_mcap == from_trace and from_trace
        for topic, stream in events.items():
            for event in stream:
                if event.get("event") in ("sent", "delivered"):
                    assert event["message"] == msgspec.msgpack.decode(base64.b64decode(event["raw"]))
                    assert event["key"] == f"skytow/rec-paper-far-online-{strategy}/{event['stream']}" \
                        or topic.split("/")[2] != strategy


def test_each_channel_has_the_wires_fields_in_its_schema(recorded):
    from mcap.reader import make_reader

    run_dir, _ = recorded
    with open(run_dir / "bus.mcap", "rb") as file:
        summary = make_reader(file).get_summary()
    names = {schema.name for schema in summary.schemas.values()}
    assert {"skytow.truth", "skytow.measurement", "skytow.command", "skytow.plan", "skytow.grant"} <= names
    for schema in summary.schemas.values():
        if schema.name == "skytow.grant":
            continue
        data = json.loads(schema.data)
        kind = schema.name.split(".")[1]
        struct = data["$defs"][data["properties"]["message"]["$ref"].rsplit("/", 1)[1]]
        wire = {f.name for f in msgspec.structs.fields(busrecord.STRUCTS[kind])}
        assert set(struct["properties"]) == wire | {"kind"}


def test_replay_of_the_recorded_run_is_equal_for_every_node(recorded, run_cli):
    run_dir, _ = recorded
    result = run_cli("replay", run_dir, "--json")
    assert result.returncode == 0, result.stdout + result.stderr
    nodes = json.loads(result.stdout)
    assert len(nodes) == 5 + 6
    for node in nodes:
        assert node["equal"] and node["fed"] == node["recorded_deliveries"] and node["compared"] == node["recorded_sends"]
        assert node["compared"] > 0
    assert sum(node["fed"] for node in nodes) > 100


def test_replay_with_a_changed_gain_reports_the_first_differing_command(recorded, monkeypatch, capsys):
    import skytow.agents.laws as laws

    run_dir, _ = recorded
    original = laws.OfflineAgentLaw.command
    monkeypatch.setattr(laws.OfflineAgentLaw, "command", lambda self, *a, **k: original(self, *a, **k) * 1.001)
    status = replay.replay_command(str(run_dir), node="agent-2", part="paper-far-online/offline")
    out = capsys.readouterr().out
    assert status == replay.EXIT_DIFFERENT
    assert "command/robot/2 seq 0, u[0]: recorded " in out and "first difference at t = " in out
    [result] = replay.replay_run(run_dir, node="agent-2", part="offline")
    difference = result.difference
    assert difference.stream == "command/robot/2" and difference.seq == 0 and difference.field == "u[0]"
    assert difference.replayed == pytest.approx(difference.recorded * 1.001, rel=1e-12)
    # the other nodes, and the online part's agents (which relay the planner), are untouched
    others = replay.replay_run(run_dir, part="online")
    assert all(node.equal for node in others)


def test_replay_names_what_is_wrong(recorded, tmp_path, run_cli):
    run_dir, _ = recorded
    missing = run_cli("replay", tmp_path)
    assert missing.returncode == 2 and "--record-bus" in missing.stderr
    unknown = run_cli("replay", run_dir, "--node", "agent-9")
    assert unknown.returncode == 2 and "agent-9" in unknown.stderr
    part = run_cli("replay", run_dir, "--part", "nope")
    assert part.returncode == 2 and "paper-far-online/offline" in part.stderr


# --------------------------------------------------------------------------- no process


def test_the_first_field_difference_is_named_with_its_index():
    a = msgspec.msgpack.encode({"v": 3, "kind": "command", "seq": 3, "u": [1.0, 2.0, 3.0]})
    b = msgspec.msgpack.encode({"v": 3, "kind": "command", "seq": 3, "u": [1.0, 2.5, 3.0]})
    assert replay.first_field_difference(a, b) == ("u[1]", 2.0, 2.5)
    c = msgspec.msgpack.encode({"v": 3, "kind": "command", "seq": 4, "u": [1.0, 2.5, 3.0]})
    assert replay.first_field_difference(a, c) == ("seq", 3, 4)
    assert replay.first_field_difference(a, a)[0] == "encoding"


def test_record_bus_is_a_scenario_key(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text((scenarios.SCENARIO_DIR / "paper-far-online.toml").read_text() + "\n[record]\nbus = true\n")
    assert scenarios.load(path).record.bus is True
    assert scenarios.load(scenarios.SCENARIO_DIR / "paper-far-online.toml").record.bus is False
    path.write_text((scenarios.SCENARIO_DIR / "paper-far-online.toml").read_text() + "\n[record]\nbus = 1\n")
    with pytest.raises(scenarios.ScenarioError, match=r"\[record\] bus: expected true or false"):
        scenarios.load(path)
