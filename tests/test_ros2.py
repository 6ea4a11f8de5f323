"""The ROS 2 side (docs/ros2.md): rmw_zenoh's keys, tokens, attachment and CDR written by
transport/ros2_wire.py, the bridge of ``skytow run --ros2`` against a plain Zenoh router with an
independent client, and ``skytow bag`` read back with rosbags' AnyReader."""

from __future__ import annotations

import base64
import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest

from skytow.transport import ros2_wire as wire
from skytow.plant.model import rotation_matrix

REPO = Path(__file__).resolve().parents[1]
# x, y, z m; phi, theta, psi rad: where /skytow/goal sends the load (q^r's load: 0.5, 0.5, 0, 0, 0, 0)
GOAL = [0.55, 0.45, 0.05, 0.0, 0.0, 0.1]
PERIODS = 300
POSE_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
TWIST_HASH = "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"


# --------------------------------------------------------------------------- the wire, no process


def test_the_data_key_has_the_design_documents_form():
    # rmw_zenoh's docs/design.md: 0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74...
    assert wire.data_key(0, "/chatter", "std_msgs/msg/String").startswith(
        "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74")
    assert wire.data_key(3, "/skytow/load/pose/", wire.POSE) == \
        f"3/skytow/load/pose/geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}"
    with pytest.raises(wire.Ros2WireError, match="pkg/msg/Name"):
        wire.dds_type_name("PoseStamped")


@pytest.mark.parametrize("store", ["ROS2_HUMBLE", "ROS2_JAZZY", "ROS2_KILTED"])
def test_the_type_hashes_are_rosbags_in_every_distribution(store):
    from rosbags.typesys import Stores, get_typestore

    types = get_typestore(getattr(Stores, store))
    assert types.hash_rihs01(wire.POSE) == wire.type_hash(wire.POSE) == POSE_HASH
    assert types.hash_rihs01(wire.TWIST) == wire.type_hash(wire.TWIST) == TWIST_HASH


def test_the_tokens_have_rmw_zenohs_form():
    assert wire.node_token(0, "aabb", 5) == "@ros2_lv/0/aabb/5/5/NN/%/%/skytow_bridge"
    token = wire.endpoint_token(0, "aabb", 5, 7, "MP", "/skytow/load/pose", wire.POSE, qos=wire.qos_key(7))
    assert token == ("@ros2_lv/0/aabb/5/7/MP/%/%/skytow_bridge/%skytow%load%pose/"
                     f"geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}/::,7:,:,:,,")
    assert wire.qos_key() == wire.DEFAULT_QOS == "::,:,:,:,,"
    assert wire.node_token(2, "z", 0, namespace="/a/b", enclave="/e") == "@ros2_lv/2/z/0/0/NN/%e/%a%b/skytow_bridge"
    with pytest.raises(wire.Ros2WireError, match="MP"):
        wire.endpoint_token(0, "z", 0, 1, "XX", "/t", wire.POSE)


def test_the_attachment_is_what_zenoh_ext_serialises_and_33_bytes():
    from zenoh.ext import Int64, z_serialize

    gid = wire.gid("@ros2_lv/0/aabb/0/1/MP/%/%/skytow_bridge/%t/x/y/z")
    data = wire.attachment(42, 1_700_000_000_123_456_789, gid)
    assert len(data) == wire.ATTACHMENT_BYTES == 33
    assert data == z_serialize((Int64(42), Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert wire.parse_attachment(data) == (42, 1_700_000_000_123_456_789, gid)
    with pytest.raises(wire.Ros2WireError, match="16 bytes"):
        wire.attachment(1, 1, b"short")


def test_the_gid_is_xxh3_128_of_the_token_low_half_first():
    import xxhash

    key = "@ros2_lv/0/aabb/0/0/NN/%/%/skytow_bridge"
    digest = xxhash.xxh3_128(key.encode()).digest()  # canonical: big endian, high half first
    assert wire.gid(key) == digest[8:][::-1] + digest[:8][::-1]


def _matrix(x, y, z, w):
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_the_quaternion_is_the_models_rotation(rng):
    for phi, theta, psi in rng.uniform([-math.pi, -1.5, -math.pi], [math.pi, 1.5, math.pi], size=(200, 3)):
        q = wire.quaternion(phi, theta, psi)
        assert math.isclose(sum(v * v for v in q), 1.0, abs_tol=1e-15) and q[3] >= 0
        assert np.allclose(_matrix(*q), rotation_matrix(phi, theta, psi), atol=1e-14)
        assert np.allclose(wire.euler(*q), (phi, theta, psi), atol=1e-12)
    with pytest.raises(wire.Ros2WireError, match="non-zero quaternion"):
        wire.euler(0.0, 0.0, 0.0, 0.0)


def test_the_cdr_is_byte_for_byte_mcap_ros2s():
    from mcap_ros2._dynamic import serialize_dynamic

    text, _ = wire.typestore().generate_msgdef(wire.POSE, ros_version=2)
    encode = serialize_dynamic(wire.POSE, text)[wire.POSE]
    q = [1.3, 1.3, 1.3, 0.5, 0.4, 0.3, 0.1, 0.2, 0.3]
    data = wire.cdr(wire.load_pose(0.25, q), wire.POSE)
    assert data[:4] == wire.CDR_HEADER
    assert data == bytes(encode({"header": {"stamp": {"sec": 0, "nanosec": 250_000_000}, "frame_id": "world"},
                                 "pose": {"position": {"x": 0.5, "y": 0.4, "z": 0.3},
                                          "orientation": dict(zip("xyzw", wire.quaternion(0.1, 0.2, 0.3)))}}))
    with pytest.raises(wire.Ros2WireError, match="does not decode"):
        wire.from_cdr(b"\x00\x01\x00\x00\x01", wire.POSE)


# --------------------------------------------------------------------------- the bridge, live


@pytest.fixture(scope="module")
def bridged(tmp_path_factory):
    """A secure sim-time run with --ros2 --record-bus against a plain Zenoh router on a free
    port, and an independent client on that router (tokens, poses, attachments)."""
    import zenoh
    from skytow.transport.session import free_tcp_port

    out = tmp_path_factory.mktemp("ros2")
    port = free_tcp_port()
    plain = {"scouting": {"multicast": {"enabled": False}}}
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(
        {"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}, **plain})))
    client = zenoh.open(zenoh.Config.from_json5(json.dumps(
        {"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}, **plain})))
    tokens, poses, stop = [], [], threading.Event()
    liveliness = client.liveliness().declare_subscriber("@ros2_lv/0/**", lambda s: s.kind == zenoh.SampleKind.PUT and tokens.append(str(s.key_expr)),
                                                        history=True)
    data = client.declare_subscriber(wire.data_key(0, "/skytow/load/pose", wire.POSE),
                                     lambda s: poses.append((s.payload.to_bytes(), s.attachment.to_bytes())))
    goal_key = wire.data_key(0, wire.GOAL.name, wire.GOAL.msgtype)
    goal = wire.cdr(wire.load_pose(0.0, [0, 0, 0, *GOAL]), wire.POSE)

    def put_goals():
        sequence = 0
        while not stop.wait(0.1):
            sequence += 1
            client.put(goal_key, goal, attachment=wire.attachment(sequence, time.time_ns(), bytes(16)))

    putter = threading.Thread(target=put_goals, daemon=True)
    putter.start()
    try:
        run = subprocess.run([sys.executable, "-m", "skytow.cli.main", "run", "scenarios/paper-far-online.toml", "--periods",
                              str(PERIODS), "--strategy", "online", "--ros2", "--ros2-router", f"tcp/127.0.0.1:{port}",
                              "--record-bus", "--out", out, "--run-id", "r", "--json", "--quiet"],
                             cwd=REPO, capture_output=True, text=True, timeout=180)
        time.sleep(0.3)
    finally:
        stop.set()
        putter.join()
        liveliness.undeclare()
        data.undeclare()
        client.close()
        router.close()
    assert run.returncode == 0, run.stderr[-2000:]
    return out / "r", tokens, poses


def test_an_independent_client_finds_the_node_and_publisher_tokens(bridged):
    _, tokens, _ = bridged
    nodes = [t for t in tokens if "/NN/" in t]
    assert len(nodes) == 1
    _, domain, zid, nid, eid, kind, enclave, namespace, name = nodes[0].split("/")
    assert (domain, nid, eid, kind, enclave, namespace, name) == ("0", "0", "0", "NN", "%", "%", "skytow_bridge")
    publishers = {t.split("/")[9]: t.split("/") for t in tokens if "/MP/" in t}
    assert set(publishers) == {"%skytow%load%pose", "%clock", *(f"%skytow%robot_{i}%{what}" for i in (1, 2, 3)
                                                               for what in ("cmd_vel", "pose"))}
    pose = publishers["%skytow%load%pose"]
    assert pose[2] == zid and pose[10:] == ["geometry_msgs::msg::dds_::PoseStamped_", POSE_HASH, wire.DEFAULT_QOS]
    assert any("/MS/" in t and "%skytow%goal" in t for t in tokens)


def test_the_load_pose_topic_carries_the_measurements(bridged):
    run_dir, _, poses = bridged
    from skytow.results.busrecord import read_parts

    [part] = read_parts(run_dir / "bus.mcap").values()
    measurements = {}
    for event in part["events"]["measurement"]:
        if event["event"] == "sent":
            body = msgspec.msgpack.decode(base64.b64decode(event["raw"]))
            measurements[round(body["t_sample_s"] * 1e9)] = body["q"]
    # the clock starts once the bridge's subscriptions reached the part (orchestrator.ros2)
    assert len(poses) == len(measurements) == PERIODS + 1
    sequences = []
    for payload, attachment in poses:
        message = wire.from_cdr(payload, wire.POSE)
        q = measurements[message.header.stamp.sec * 10**9 + message.header.stamp.nanosec]
        p, o = message.pose.position, message.pose.orientation
        assert message.header.frame_id == "world"
        assert (p.x, p.y, p.z) == tuple(q[3:6])
        assert (o.x, o.y, o.z, o.w) == wire.quaternion(*q[6:9])
        sequence, stamp, gid = wire.parse_attachment(attachment)
        sequences.append(sequence)
        assert abs(stamp - time.time_ns()) < 600e9 and len(gid) == 16
    assert sequences == list(range(1, len(poses) + 1))


def test_the_bridge_decodes_and_counts_the_goals(bridged):
    run_dir, _, _ = bridged
    log = (run_dir / "logs" / "ros2-bridge.log").read_text()
    counts = json.loads(log.strip().splitlines()[-1])
    assert counts["ros2_bridge"]["goals"] >= 1 and "goals_rejected" not in counts["ros2_bridge"]
    assert np.allclose(counts["goals"][0], GOAL, atol=1e-12)
    assert counts["ros2_bridge"]["load_pose"] == PERIODS + 1 and counts["ros2_bridge"]["cmd_vel"] == 3 * (PERIODS + 1)
    assert "goal 1 on /skytow/goal: load pose x, y, z = 0.5500, 0.4500, 0.0500 m" in log
    assert "put on skytow/r-paper-far-online-online/reference at t = " in log


def test_a_goal_on_skytow_goal_moves_the_load_there(bridged, run_cli):
    """rmw_zenoh's key for /skytow/goal, a PoseStamped put by a plain Zenoh client (as a ROS 2
    node would put it): the load ends at the goal's pose, not at the scenario's q^r; the
    recorded run, reference included, replays equal."""
    import csv

    run_dir, _, _ = bridged
    with open(run_dir / "paper-far-online" / "trace-online.csv") as handle:
        rows = list(csv.DictReader(handle))
    final = [float(rows[-1][f"q_{name}"]) for name in ("x", "y", "z", "phi", "theta", "psi")]
    assert np.allclose(final, GOAL, atol=1e-9)
    summary = json.loads((run_dir / "summary.json").read_text())
    events = summary["scenarios"][0]["strategies"]["online"]["events"]
    assert any(e["node"] == "planner" and "reference 1 from ros2-bridge: load pose 0.5500, 0.4500" in e["text"]
               for e in events)
    replay = run_cli("replay", run_dir, "--json")
    assert replay.returncode == 0, replay.stdout[-2000:]
    planner = [node for node in json.loads(replay.stdout) if node["node"] == "planner"][0]
    assert planner["equal"] and planner["fed"] > PERIODS


def test_skytow_bag_writes_a_rosbag2_that_anyreader_opens(bridged, run_cli, tmp_path):
    from rosbags.highlevel import AnyReader

    run_dir, _, _ = bridged
    result = run_cli("bag", run_dir, "--out", tmp_path / "bag")
    assert result.returncode == 0, result.stderr
    assert f"/skytow/load/pose: {PERIODS + 1}" in result.stdout
    with AnyReader([tmp_path / "bag"]) as reader:
        topics = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        assert topics["/skytow/load/pose"] == (wire.POSE, PERIODS + 1)
        assert topics["/skytow/robot_2/cmd_vel"][0] == wire.TWIST and topics["/clock"] == (wire.CLOCK, PERIODS + 1)
        stamps = [t for c, t, _ in reader.messages() if c.topic == "/skytow/load/pose"]
    assert stamps == [round(h * 0.01 * 1e9) for h in range(PERIODS + 1)]
    again = run_cli("bag", run_dir, "--out", tmp_path)
    assert again.returncode == 2 and "not a rosbag2 folder" in again.stderr


# --------------------------------------------------------------------------- the reference, no process


def test_a_reference_retargets_the_regulation_laws_and_not_a_tracking_one(model, q_ref):
    from skytow.agents import goal
    from skytow.agents.laws import OfflineAgentLaw, OnlinePlannerLaw

    target = np.array(GOAL)
    for law in (OfflineAgentLaw(model, q_ref, 25.0, 2), OnlinePlannerLaw(model, q_ref, 0.01)):
        moved = goal.retarget(law, target)
        assert np.array_equal(moved.q_ref[:3], q_ref[:3]) and np.array_equal(moved.q_ref[3:], target)
        assert np.array_equal(law.q_ref, q_ref)  # the old law is untouched
    at_goal = np.concatenate([q_ref[:3], target])
    assert np.array_equal(goal.retarget(OfflineAgentLaw(model, q_ref, 25.0, 2), target).command(at_goal), np.zeros(3))

    class Tracking:  # a law whose target is a path: q_ref is derived, not a field
        q_ref = property(lambda self: q_ref)

    assert goal.retarget(Tracking(), target) is None


def test_an_agent_applies_a_reference_before_the_measurement_of_the_same_step(model, q_ref):
    from skytow.system import build
    from skytow.system import scenario as scenarios
    from skytow.transport.codec import decode, encode_outgoing

    scenario = scenarios.load(scenarios.SCENARIO_DIR / "paper-far-online.toml")
    node = build.behaviour("agent-1", scenario, "offline", 25.0)
    reference = decode(encode_outgoing("reference", sender="ros2-bridge", seq=0, t_s=0.0, deliver_s=0.0,
                                       body={"load": GOAL}))
    q = np.concatenate([scenario.q_ref[:3], GOAL])  # at the goal
    measurement = decode(encode_outgoing("measurement", sender="sensor", seq=0, t_s=0.0, deliver_s=0.0,
                                         body={"h": 0, "t_sample_s": 0.0, "q": q.tolist()}))
    out = node.step(0.0, [measurement, reference])
    commands = [o for o in out if o.kind == "command"]
    assert commands and np.allclose(commands[0].body["u"], 0.0, atol=1e-15)
    assert any(o.kind == "event" and "reference 1 from ros2-bridge" in o.body["text"] for o in out)


def test_an_injected_message_is_due_now_never_in_the_past():
    from skytow.transport.graph import GRAPH
    from skytow.transport.runner import Scheduler

    scheduler = Scheduler.for_graph(GRAPH, "offline", end_s=1.0)
    first = scheduler.next_grant()
    for node in first.work:
        scheduler.done(node, (), 0.5)
    assert scheduler.next_grant().t_s == 0.5
    key = ("reference", "ros2-bridge", 0, 0.2)  # put at the bridge's t = 0.2, heard at 0.5
    assert scheduler.inject(key) == 0.5
    assert sorted(receiver for t, receiver, k in scheduler.pending if k == key) == ["agent-1", "agent-2", "agent-3"]


def test_ros2_under_external_nodes_is_a_usage_error_naming_the_compose_profile(run_cli):
    result = run_cli("run", "--ros2", "--external-nodes")
    assert result.returncode == 2 and "use the ros2 profile" in result.stderr
