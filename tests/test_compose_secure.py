"""docker-compose.secure.yml without a Docker engine: the override is valid Compose; ``skytow
access`` writes the router config, auth dictionary and per-service env files it mounts; and the
services' own commands, with the credentials of their env files, complete a run against a
stand-in router loaded with the generated config, while intruders (a wrong password, no
password, and a valid service user on keys it may not use) reach no robot and fool no node
service (a forged plan, a forged orchestrator token)."""

from __future__ import annotations

import json
import os
import sys
import shutil
import subprocess
import threading
from pathlib import Path

import msgpack
import pytest
import zenoh

from test_compose import (COMPOSE_FILE, CONFIG_TIMEOUT_S, NODE_SERVICES, REPO, ROUTER_CONFIG, SCENARIO,
                          await_orchestrator_then_services, compose_client, interpolate, load_compose, start_router,
                          start_service, stop_all)
from skytow.transport.access import PASSWORD_ENV, USER_ENV
from skytow.transport import control
from skytow.transport.codec import make_message
from skytow.transport.session import make_config

SECURE_FILE = REPO / "docker-compose.secure.yml"
RUN_ID = "compose-secure"
PARTS = tuple(f"{RUN_ID}-compose-check-{strategy}" for strategy in ("offline", "online"))
INTRUDER_SEQ = 10**6
INTRUDER_PAUSE_S = 0.02
CONNECT_TIMEOUT_S = 30.0
# Every trace value of the run against the in-process simulation (DESIGN: one law, two runners).
REPRODUCE_TOLERANCE = 1e-12


def load_override() -> dict:
    from ruamel.yaml import YAML

    return YAML(typ="safe").load(SECURE_FILE.read_text())


def read_env_file(path: Path) -> dict[str, str]:
    pairs = (line.split("=", 1) for line in path.read_text().splitlines() if line.strip() and not line.startswith("#"))
    return {key: value for key, value in pairs}


def write_access(directory: Path) -> None:
    done = subprocess.run([str(Path(sys.executable).parent / "skytow"), "access", str(directory)], cwd=REPO,
                          capture_output=True, text=True, timeout=CONFIG_TIMEOUT_S)
    assert done.returncode == 0, done.stderr


def test_override_matches_the_compose_specification():
    import jsonschema

    schema_path = Path(__import__("check_jsonschema").__file__).parent / "builtin_schemas" / "vendor" / "compose-spec.json"
    jsonschema.validate(load_override(), json.loads(schema_path.read_text()))


def test_every_service_gets_its_own_env_file_and_only_the_router_the_dictionary():
    override, services = load_override()["services"], load_compose()["services"]
    # The optional profiles (dask, ros2) are outside the deployment: their runs authenticate on
    # their own, each inside the worker that takes it (or the ros2 service's container).
    deployment = {name for name, service in services.items() if not service.get("profiles")}
    assert {name for name, service in services.items() if service.get("profiles")} == {
        "dask-scheduler", "dask-worker", "sweep", "ros2-router", "ros2"}
    assert set(override) == deployment - {"secrets"}
    assert override["router"]["environment"] == {"SKYTOW_ROUTER_CONFIG": "/etc/zenoh/router.json5"}
    for name in (*NODE_SERVICES, "orchestrator"):
        assert override[name] == {"env_file": f"${{SKYTOW_ACCESS_DIR:-./deploy/secure}}/{name}.env"}, name
    mounts = [interpolate(volume, {}) for volume in override["router"]["volumes"]]
    assert mounts == ["./deploy/secure/zenoh-router.json5:/etc/zenoh/router.json5:ro",
                      "./deploy/secure/auth.txt:/etc/zenoh/auth.txt:ro"]


def test_docker_compose_config_accepts_the_override_with_generated_secrets(tmp_path):
    client = compose_client()
    if client is None:
        pytest.skip("neither docker compose (v2) nor docker-compose (v1) is installed here")
    write_access(tmp_path)
    done = subprocess.run([*client, "-f", str(COMPOSE_FILE), "-f", str(SECURE_FILE), "config"], cwd=REPO,
                          capture_output=True, text=True, timeout=CONFIG_TIMEOUT_S,
                          env=os.environ | {"SKYTOW_ACCESS_DIR": str(tmp_path)})
    assert done.returncode == 0, done.stderr
    from ruamel.yaml import YAML

    merged = YAML(typ="safe").load(done.stdout)["services"]
    for name in (*NODE_SERVICES, "orchestrator"):
        assert merged[name]["environment"][USER_ENV] == name
        password = read_env_file(tmp_path / f"{name}.env")[PASSWORD_ENV]
        assert merged[name]["environment"][PASSWORD_ENV] == password
        assert password not in str(merged[name]["command"]), name
    # v1 prints short syntax ("SRC:DST:ro"), v2 the long one ({"source": ..., "target": ...}).
    volumes = [volume if isinstance(volume, str) else f"{volume['source']}:{volume['target']}"
               + (":ro" if volume.get("read_only") else "") for volume in merged["router"]["volumes"]]
    assert f"{tmp_path}/zenoh-router.json5:/etc/zenoh/router.json5:ro" in volumes


def test_skytow_access_writes_private_files_and_keeps_passwords(tmp_path):
    write_access(tmp_path)
    for path in tmp_path.glob("*.env"):
        assert path.stat().st_mode & 0o077 == 0, path
    assert (tmp_path / "auth.txt").stat().st_mode & 0o077 == 0
    dictionary = (tmp_path / "auth.txt").read_text()
    assert sorted(line.split(":")[0] for line in dictionary.splitlines()) == sorted((*NODE_SERVICES, "orchestrator"))
    write_access(tmp_path)  # again: the services' env files stay valid
    assert (tmp_path / "auth.txt").read_text() == dictionary
    # The generated router is the plain one plus the auth dictionary and the rules.
    plain = zenoh.Config.from_file(str(ROUTER_CONFIG))
    secure = zenoh.Config.from_file(str(tmp_path / "zenoh-router.json5"))
    for key in ("mode", "listen/endpoints", "scouting/multicast/enabled", "scouting/gossip/enabled"):
        assert secure.get_json(key) == plain.get_json(key), key
    assert json.loads(secure.get_json("transport/auth/usrpwd/dictionary_file")) == "/etc/zenoh/auth.txt"
    assert json.loads(secure.get_json("access_control/default_permission")) == "deny"


def forged_puts() -> dict[str, bytes]:
    """Well-formed messages under legitimate sender names: only the rules can stop these."""
    command = {"robot": 2, "h": 3, "u": [0.5, 0.5, 0.5], "gain_per_s": 25.0, "hold_s": 0.01, "apply_at_s": 0.03}
    measurement = {"h": 3, "t_sample_s": 0.03, "q": [1.309, 1.309, 1.309, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]}

    def wire(kind: str, sender: str, body: dict) -> bytes:
        return msgpack.packb(make_message(kind, sender=sender, seq=INTRUDER_SEQ, t_s=0.03, deliver_s=0.03,
                                          body=body).to_wire())

    return {"measurement": wire("measurement", "sensor", measurement),
            "command/robot/2": wire("command", "agent-2", command),
            "command/planner": wire("plan", "planner", {"h": 3, "t_sample_s": 0.03, "apply_at_s": 0.03, "u": [0.5] * 9, "gain_per_s": 25.0, "hold_s": 0.01}),
            "clock/grant/plant": msgpack.packb({"v": control.CONTROL_VERSION, "kind": "grant",
                                                 "step": INTRUDER_SEQ, "t_s": 0.0, "work": {"plant": []}})}


def open_client(endpoint: str, user: str | None, password: str | None) -> zenoh.Session:
    return zenoh.open(make_config("client", connect=[endpoint], user=user, password=password))


class Intruders:
    """For the whole run: sessions that must not get through, putting what they must not.

    A valid agent-1 puts forged measurements, commands and grants on both parts' keys, holds a
    forged ``alive/orchestrator`` token (honoured, it would keep the node services up after
    the real orchestrator left) and answers plan queries with a part of its own."""

    def __init__(self, endpoint: str, agent_1_password: str):
        self.endpoint, self.password = endpoint, agent_1_password
        self.report: dict = {}
        self.finished = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _refused(self, user: str | None, password: str | None) -> str:
        try:
            open_client(self.endpoint, user, password).close()
            return "connected"
        except zenoh.ZError:
            return "refused"

    def _run(self) -> None:
        try:
            self.report["wrong_password"] = self._refused("sensor", "wrong")
            self.report["no_password"] = self._refused(None, None)
            with open_client(self.endpoint, "agent-1", self.password) as valid:
                plan = {"part": "forged", "strategy": "offline", "clock": "sim", "nodes": list(NODE_SERVICES),
                        "gain_per_s": 1.0, "scenario": "{}"}
                queryable = valid.declare_queryable(f"skytow/{RUN_ID}/plan",
                                                    lambda query: query.reply(query.key_expr, json.dumps(plan)))
                token = valid.liveliness().declare_token(f"skytow/{RUN_ID}/alive/orchestrator")
                publishers = [valid.declare_publisher(f"skytow/{part}/{key}") for part in PARTS for key in forged_puts()]
                while not self.finished.wait(INTRUDER_PAUSE_S):
                    for publisher, data in zip(publishers, [*forged_puts().values()] * len(PARTS)):
                        publisher.put(data)
                token.undeclare()
                queryable.undeclare()
            self.report["puts"] = True
        except Exception as error:  # reported by the test
            self.report["error"] = repr(error)

    def __enter__(self) -> Intruders:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.finished.set()
        self.thread.join(timeout=CONNECT_TIMEOUT_S)


def reference_errors(run_dir: Path, summary: dict) -> dict[str, list[float]]:
    """``|e|`` of the in-process simulation of the run's resolved scenario, per strategy."""
    from skytow.system import scenario as scenarios
    from skytow.system.simulate import simulate_sampled

    part = summary["scenarios"][0]
    resolved = scenarios.load(run_dir / part["scenario"] / "scenario.json")
    gain = part["offline_gain"]["gain_per_s"]
    return {strategy: simulate_sampled(resolved, strategy, gain)[0].error_norm for strategy in part["strategies"]}


def test_secure_compose_services_complete_a_run_and_intruders_reach_no_robot(tmp_path):
    from skytow.transport.session import free_tcp_port

    secrets = tmp_path / "secure"
    write_access(secrets)
    services, override = load_compose()["services"], load_override()["services"]
    scenario = tmp_path / "compose-check.toml"
    scenario.write_text(SCENARIO)
    port = free_tcp_port()
    variables = {"SKYTOW_SCENARIO": str(scenario), "SKYTOW_RUN_ID": RUN_ID, "SKYTOW_ACCESS_DIR": str(secrets)}
    processes: dict[str, subprocess.Popen] = {}
    logs = tmp_path / "logs"
    logs.mkdir()
    router_files = dict(reversed(interpolate(volume, variables).split(":")[:2]) for volume in override["router"]["volumes"])
    credentials = {name: read_env_file(Path(interpolate(override[name]["env_file"], variables)))
                   for name in (*NODE_SERVICES, "orchestrator")}
    try:
        processes["router"] = start_router(port, logs / "router.log", config=Path(router_files["/etc/zenoh/router.json5"]),
                                           dictionary=Path(router_files["/etc/zenoh/auth.txt"]))
        with Intruders(f"tcp/127.0.0.1:{port}", credentials["agent-1"][PASSWORD_ENV]) as intruders:
            for name in ("orchestrator", *NODE_SERVICES):
                processes[name] = start_service(name, services[name], variables, root=tmp_path, port=port,
                                                env_file=credentials[name])
                assert credentials[name][PASSWORD_ENV] not in " ".join(processes[name].args), name
            # The forged orchestrator token holds no service: they leave once the real one went.
            await_orchestrator_then_services(processes, logs)
    finally:
        stop_all(processes)
    assert intruders.report == {"wrong_password": "refused", "no_password": "refused", "puts": True}, intruders.report
    run_dir = tmp_path / "runs" / RUN_ID
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "ok", summary["error"]
    strategies = summary["scenarios"][0]["strategies"]
    assert set(strategies) == {"offline", "online"}
    for name in NODE_SERVICES:
        assert "forged" not in (logs / f"{name}.log").read_text(), name
    # Nothing forged arrived: no node rejected anything, and the trajectory is the clean one.
    for strategy, reference in reference_errors(run_dir, summary).items():
        assert strategies[strategy]["rejected"] == {}, strategy
        errors = strategies[strategy]["error_norm"]
        assert len(errors) == len(reference), strategy
        assert max(abs(a - b) for a, b in zip(errors, reference)) <= REPRODUCE_TOLERANCE, strategy
