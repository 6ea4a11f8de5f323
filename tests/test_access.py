"""Access control for deployments: Zenoh user/password authentication and deny-by-default
access rules (transport.access) on the orchestrator's listening peer. A secure run behaves
as a plain one; an intruder with a wrong password gets no link, and one with valid
credentials that puts on keys it may not is dropped at the listener: nothing it sends
reaches a robot, the orchestrator's recorder or any node."""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from faultkit import bus_run, execute_beside, scenario_file
from skytow.system import build
from skytow.orchestrator.run import secure_access
from skytow.transport.access import AUTH_FILE_ENV, ORCHESTRATOR, Access
from skytow.transport import control
from skytow.transport.codec import make_message
from skytow.transport.session import declare_reliable_publisher, make_config

INTRUDER_SEQ = 10**6
CONNECT_TIMEOUT_S = 60.0
PASSWORDS = {name: f"pw-{name}-0123456789" for name in (*build.node_names("online"), ORCHESTRATOR)}


def forged_puts() -> dict[str, bytes]:
    """Well-formed messages under legitimate sender names: only the rules can stop these."""
    command = {"robot": 2, "h": 3, "u": [0.5, 0.5, 0.5], "gain_per_s": 25.0, "hold_s": 0.01, "apply_at_s": 0.03}
    measurement = {"h": 3, "t_sample_s": 0.03, "q": [1.309, 1.309, 1.309, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]}
    wire = lambda kind, sender, body: msgpack.packb(make_message(  # noqa: E731
        kind, sender=sender, seq=INTRUDER_SEQ, t_s=0.03, deliver_s=0.03, body=body).to_wire())
    return {"measurement": wire("measurement", "sensor", measurement),
            "command/robot/2": wire("command", "agent-2", command),
            "command/planner": wire("plan", "planner", {"h": 3, "t_sample_s": 0.03, "apply_at_s": 0.03, "u": [0.5] * 9, "gain_per_s": 25.0, "hold_s": 0.01}),
            "clock/grant/plant": msgpack.packb({"v": control.CONTROL_VERSION, "kind": "grant",
                                                 "step": INTRUDER_SEQ, "t_s": 0.0, "work": {"plant": []}}),
            # A report the orchestrator would take (it subscribes to clock/done/*): only the rules stop it.
            "clock/done/plant": control.pack("done", node="plant", step=INTRUDER_SEQ, sent=[], data=[], t_s=0.0,
                                             next_wakeup_s=None)}


def connect(endpoint: str, mode: str, user: str, password: str) -> zenoh.Session:
    deadline = time.monotonic() + CONNECT_TIMEOUT_S
    while True:
        try:
            return zenoh.open(make_config(mode, connect=[endpoint], user=user, password=password))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def secure_run(tmp_path, monkeypatch, *, intruders: bool, secure: bool = True):
    dictionary = tmp_path / "auth.txt"
    tmp_path.mkdir(parents=True, exist_ok=True)
    dictionary.write_text("".join(f"{user}:{password}\n" for user, password in PASSWORDS.items()))
    monkeypatch.setenv(AUTH_FILE_ENV, str(dictionary))
    scenario, path = scenario_file(tmp_path, periods=30)
    gain = build.design_gain(scenario).gain_per_s
    bus, _ = bus_run(tmp_path, scenario=scenario, scenario_path=path, gain_per_s=gain)
    bus.access = secure_access(scenario, "offline", gain_per_s=gain, run_id=bus.run_id) if secure else None
    report: dict = {}

    def intrude(finished: threading.Event) -> None:
        try:
            # A valid user on keys it may not use (agent-1 may put command/robot/1 only).
            valid = connect(bus.listen, "client", "agent-1", PASSWORDS["agent-1"])
            try:
                client = zenoh.open(make_config("client", connect=[bus.listen], user="sensor", password="wrong"))
                client.close()
                report["wrong_client"] = "connected"
            except zenoh.ZError:
                report["wrong_client"] = "refused"
            wrong_peer = zenoh.open(make_config("peer", connect=[bus.listen], user="sensor", password="wrong"))
            deadline = time.monotonic() + CONNECT_TIMEOUT_S
            while not finished.is_set() and time.monotonic() < deadline:  # all through the run
                for key, data in forged_puts().items():
                    for session in (valid, wrong_peer):
                        declare_reliable_publisher(session, f"skytow/{bus.run_id}/{key}").put(data)
                time.sleep(0.02)
            report["puts"] = True
            valid.close()
            wrong_peer.close()
        except Exception as error:  # reported by the test
            report["error"] = error

    # What reached the orchestrator's own subscriptions (its reports and finals in sim time).
    report["orchestrator_took"] = taken = []
    dispatch = bus.dispatch
    bus.dispatch = lambda item, data: (taken.append((item, bytes(data))), dispatch(item, data))
    result = execute_beside(bus, intrude, enabled=intruders, join_timeout_s=CONNECT_TIMEOUT_S)
    return result, bus, report


def test_intruders_reach_no_robot_under_access_control(tmp_path, monkeypatch):
    clean, _, _ = secure_run(tmp_path / "clean", monkeypatch, intruders=False)
    attacked, bus, report = secure_run(tmp_path / "attacked", monkeypatch, intruders=True)
    assert "error" not in report, report
    taken = report.pop("orchestrator_took")
    assert report == {"wrong_client": "refused", "puts": True}
    assert clean.deaths == attacked.deaths == []
    assert clean.trace.error_norm[-1] < 1e-3  # a secure run is a working run
    # Nothing the intruders put arrived anywhere: not at the orchestrator (which took the
    # nodes' own reports all along), not at a node.
    forged_report = forged_puts()["clock/done/plant"]
    assert any(item == "clock/done/plant" for item, _ in taken)
    assert all(data != forged_report for _, data in taken)
    assert all(seq != INTRUDER_SEQ for _, _, seq, _, _ in bus.recorder.tracer.deliveries)
    for node, counters in attacked.counters.items():
        assert counters["rejected"] == {}, node
        assert counters["control_rejected"] == 0, node
        assert counters["unapplied"] == clean.counters[node]["unapplied"], node
        assert counters["applied"] == clean.counters[node]["applied"], node
    assert attacked.counters["plant"]["behaviour"]["commands_applied"] == clean.counters["plant"]["behaviour"]["commands_applied"]
    assert attacked.trace.error_norm == clean.trace.error_norm
    np.testing.assert_array_equal(np.asarray(attacked.trace.q), np.asarray(clean.trace.q))


def test_the_rules_allow_each_node_only_its_own_streams():
    scenario_nodes = {"sensor": ("measurement",), "agent-1": ("command/robot/1", "event"),
                      "planner": ("command/planner", "event")}
    access = Access.generate(scenario_nodes, {"sensor": ("truth",)}, run_pattern="r1")
    rules = {rule["id"]: rule for rule in access.acl_json()["rules"]}
    assert access.acl_json()["default_permission"] == "deny"
    assert rules["sensor: put"]["key_exprs"] == ["skytow/r1/measurement", "skytow/r1/clock/done/sensor",
                                                 "skytow/r1/ctl/final/sensor"]
    assert "skytow/r1/measurement" not in rules["agent-1: put"]["key_exprs"]
    assert "skytow/r1/command/robot/2" not in rules["agent-1: put"]["key_exprs"]
    assert rules["orchestrator: put"]["key_exprs"] == ["skytow/r1/clock/grant/*", "skytow/r1/ctl/start", "skytow/r1/ctl/stop"]
    # A node is sent its own grants only.
    assert rules["sensor: receive"]["key_exprs"] == ["skytow/r1/truth", "skytow/r1/clock/grant/sensor", "skytow/r1/ctl/*"]
    assert "skytow/r1/clock/grant/sensor" not in rules["agent-1: receive"]["key_exprs"]


def test_a_dictionary_without_a_node_is_refused_with_the_fix(tmp_path):
    path = tmp_path / "auth.txt"
    path.write_text("sensor:secret\n")
    with pytest.raises(ValueError, match=r"no password for node 'agent-1'.*add a 'agent-1:<password>' line"):
        Access.from_dictionary(path, {"agent-1": ("command/robot/1",), "sensor": ("measurement",)}, {})


def test_the_plan_board_rules_come_only_with_plan_board_and_only_the_orchestrator_serves_the_plan():
    streams = {"sensor": ("measurement",)}
    plain = {rule["id"] for rule in Access.generate(streams, {}).acl_json()["rules"]}
    rules = {rule["id"]: rule for rule in Access.generate(streams, {}, plan_board=True).acl_json()["rules"]}
    assert not any("plan" in rule_id for rule_id in plain) and "orchestrator: own token" not in plain
    assert rules["orchestrator: plan board"]["messages"] == ["declare_queryable", "reply"]
    assert rules["orchestrator: plan board"]["flows"] == ["ingress"]
    assert rules["orchestrator: own token"]["key_exprs"] == ["skytow/*/alive/orchestrator"]
    assert rules["sensor: plan query"] == {"id": "sensor: plan query", "permission": "allow", "flows": ["ingress"],
                                           "messages": ["query"], "key_exprs": ["skytow/*/plan"]}
    served = [rule for rule in rules.values() if "declare_queryable" in rule["messages"] and "ingress" in rule["flows"]]
    assert [rule["id"] for rule in served] == ["orchestrator: plan board"]
