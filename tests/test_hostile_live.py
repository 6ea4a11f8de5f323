"""A live injector during a sim-time multi-process run: malformed msgpack, wrong shapes, NaN,
out-of-range values, replays of old messages and sequence numbers, unknown senders, on the
run's own keys (measurement, command/..., each node's clock/grant/<node>). Every one is
rejected and counted by every node that receives it, and the trajectory is bit-identical to
the clean run."""

from __future__ import annotations

import queue
import time

import msgpack
import numpy as np
import zenoh

from faultkit import bus_run, execute_beside, scenario_file
from skytow.system import build
from skytow.transport import control
from skytow.transport.codec import decode, make_message
from skytow.transport.process import grant_key
from skytow.transport.session import declare_reliable_publisher, make_config, run_prefix, subscribe_to_queue

Q_REF = [1.309, 1.309, 1.309, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]
NODES = build.node_names("offline")
GRANT_KEYS = tuple(grant_key(node) for node in NODES)
CAPTURE_TIMEOUT_S = 60.0
SETTLE_S = 0.5


def forged(kind: str, sender: str, seq: int, body: dict) -> bytes:
    wire = make_message(kind, sender=sender, seq=seq, t_s=0.0, deliver_s=0.0,
                        body=body).to_wire() if kind != "raw" else body
    return msgpack.packb(wire, use_bin_type=True)


def measurement_attacks(captured: list[bytes]) -> list[bytes]:
    good = decode(captured[0]).to_wire()
    attacks = [b"\xc1", b"\x93\x01\x02", b"garbage" * 10, captured[0][:-3], msgpack.packb([1, 2, 3]),
               msgpack.packb(good | {"v": 1}), msgpack.packb(good | {"q": Q_REF[:8]}),
               msgpack.packb(good | {"q": [float("nan")] + Q_REF[1:]}),
               msgpack.packb(good | {"q": [4.0] + Q_REF[1:]}), msgpack.packb(good | {"h": -1}),
               msgpack.packb(good | {"sender": "intruder", "seq": 10**6}),
               msgpack.packb(good | {"sender": "sensor@x", "seq": 10**6}),
               msgpack.packb(good | {"seq": 0})]  # an old sequence number
    return attacks + captured[:3]  # replays of old messages, byte for byte


def command_attacks(robot: int, sender: str, captured: list[bytes]) -> list[bytes]:
    body = {"robot": robot, "h": 1, "u": [0.1, 0.1, 0.1], "gain_per_s": 25.0, "hold_s": 0.01, "apply_at_s": 0.01}
    good = make_message("command", sender=sender, seq=10**6, t_s=0.0, deliver_s=0.0, body=body).to_wire()
    attacks = [b"\xff\xff", msgpack.packb(good | {"u": [0.1, 0.1]}), msgpack.packb(good | {"u": [float("inf")] * 3}),
               msgpack.packb(good | {"u": [5000.0, 0.0, 0.0]}), msgpack.packb(good | {"robot": 7}),
               msgpack.packb(good | {"hold_s": 0.0}), msgpack.packb(good | {"sender": "intruder"})]
    return attacks + captured[:2]


def plan_attacks(captured: list[bytes]) -> list[bytes]:
    body = {"h": 1, "t_sample_s": 0.01, "apply_at_s": 0.01, "u": [0.1] * 9, "gain_per_s": 25.0, "hold_s": 0.01}
    good = make_message("plan", sender="planner", seq=10**6, t_s=0.0, deliver_s=0.0, body=body).to_wire()
    attacks = [b"\xff\xff", msgpack.packb(good | {"u": [0.1] * 3}), msgpack.packb(good | {"u": [float("inf")] * 9}),
               msgpack.packb(good | {"u": [5000.0] + [0.0] * 8}), msgpack.packb(good | {"apply_at_s": -1.0}),
               msgpack.packb(good | {"hold_s": 0.0}), msgpack.packb(good | {"sender": "intruder"})]
    return attacks + captured[:2]


def grant_attacks(captured: list[bytes]) -> list[bytes]:
    grant = {"v": control.CONTROL_VERSION, "kind": "grant", "step": 10**6, "t_s": 0.5, "work": {}}
    return [b"\xc1", msgpack.packb(grant | {"t_s": float("nan")}), msgpack.packb(grant | {"work": [1, 2]}),
            msgpack.packb(grant | {"work": {"plant": [["truth", "x"]]}}), msgpack.packb(grant | {"step": "9"}),
            msgpack.packb(grant | {"v": 9}), control.pack("stop"),  # a stop where only grants belong
            *captured[:2]]  # replays of this node's old grants


class Injector:
    """A client of the run's listening peer that captures real traffic, then attacks with it."""

    def __init__(self, endpoint: str, run_id: str):
        self.prefix = run_prefix(run_id)
        self.session = self._connect(endpoint)
        self.seen: queue.Queue = queue.Queue()
        self.subscribers = [subscribe_to_queue(self.session, self.prefix + key, self.seen)
                            for key in ("measurement", "command/robot/2", "clock/grant/*")]
        self.sent: dict[str, int] = {}

    @staticmethod
    def _connect(endpoint: str) -> zenoh.Session:
        """A client of the orchestrator's peer, once it listens (bounded retries)."""
        deadline = time.monotonic() + CAPTURE_TIMEOUT_S
        while True:
            try:
                return zenoh.open(make_config("client", connect=[endpoint]))
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def capture(self, count: int = 3) -> dict[str, list[bytes]]:
        captured = {key: [] for key in ("measurement", "command/robot/2", *GRANT_KEYS)}
        deadline = time.monotonic() + CAPTURE_TIMEOUT_S
        while min(map(len, captured.values())) < count and time.monotonic() < deadline:
            try:
                key, data = self.seen.get(timeout=0.1)
            except queue.Empty:
                continue
            captured[key[len(self.prefix):]].append(data)
        return captured

    def attack(self, captured: dict[str, list[bytes]]) -> None:
        plan = {"measurement": measurement_attacks(captured["measurement"]),
                "command/planner": plan_attacks([]),
                "command/robot/2": command_attacks(2, "agent-2", captured["command/robot/2"]),
                **{key: grant_attacks(captured[key]) for key in GRANT_KEYS}}
        for key, attacks in plan.items():
            publisher = declare_reliable_publisher(self.session, self.prefix + key)
            for data in attacks:
                publisher.put(data)
            self.sent[key] = len(attacks)

    def close(self) -> None:
        self.session.close()


def run(tmp_path, *, hostile: bool):
    scenario, path = scenario_file(tmp_path, periods=40)
    bus, _ = bus_run(tmp_path, scenario=scenario, scenario_path=path)
    injectors, errors = [], []

    def attack(_finished) -> None:
        try:
            injectors.append(Injector(bus.listen, bus.run_id))
            injectors[0].attack(injectors[0].capture())
        except Exception as error:  # reported by the test, never lost in a thread
            errors.append(error)

    try:
        result = execute_beside(bus, attack, enabled=hostile, join_timeout_s=CAPTURE_TIMEOUT_S)
    finally:
        for injector in injectors:
            injector.close()
    assert not errors, errors
    return result, injectors[0] if injectors else None


def rejected(counters: dict) -> int:
    return sum(counters["rejected"].values())


def test_injected_garbage_is_rejected_counted_and_changes_nothing(tmp_path):
    clean, _ = run(tmp_path / "clean", hostile=False)
    attacked, injector = run(tmp_path / "hostile", hostile=True)
    assert attacked.deaths == [] and clean.deaths == []
    assert set(injector.sent) == {"measurement", "command/planner", "command/robot/2", *GRANT_KEYS}
    counters = attacked.counters
    assert set(counters) == set(NODES)
    measurement, planner, robot = (injector.sent[k] for k in ("measurement", "command/planner", "command/robot/2"))
    # Every hostile message, counted by every node it reached, and nothing else rejected.
    # The planner's broadcast reaches every agent.
    assert rejected(counters["agent-1"]) == rejected(counters["agent-2"]) == rejected(counters["agent-3"]) \
        == measurement + planner
    assert rejected(counters["plant"]) == robot
    assert {"malformed", "version", "shape", "non_finite", "range", "sender", "stale"} <= set(counters["agent-2"]["rejected"])
    for node in counters:
        # Each node hears only its own grant key: it counts exactly what was put there.
        assert counters[node]["control_rejected"] == injector.sent[grant_key(node)], node
        assert counters[node]["applied"] == clean.counters[node]["applied"], node
        assert counters[node]["unapplied"] == clean.counters[node]["unapplied"], node
    # The trajectory is the clean one, bit for bit.
    assert attacked.trace.error_norm == clean.trace.error_norm
    np.testing.assert_array_equal(np.asarray(attacked.trace.q), np.asarray(clean.trace.q))
