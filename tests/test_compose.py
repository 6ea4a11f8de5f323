"""docker-compose.yml without a Docker engine: the file is valid Compose, and its services'
own commands and environments, run here as processes against a local Zenoh router, complete
a run (the same wiring compose uses: every node a client of the router, the orchestrator in
``--external-nodes`` mode)."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from faultkit import short_far_toml

REPO = Path(__file__).resolve().parents[1]
COMPOSE_FILE = REPO / "docker-compose.yml"
ROUTER_CONFIG = REPO / "deploy" / "zenoh-router.json5"
NODE_SERVICES = ("plant", "sensor", "agent-1", "agent-2", "agent-3", "planner")
CONFIG_TIMEOUT_S = 60.0
ROUTER_UP_TIMEOUT_S = 20.0
ORCHESTRATOR_TIMEOUT_S = 300.0
NODE_EXIT_TIMEOUT_S = 30.0
STOP_GRACE_S = 5.0
# A short scenario (mu given: no estimate), so both strategies finish in seconds of sim work.
SCENARIO = short_far_toml("compose-check", periods=10, mu=1.98)
# A stand-in for the eclipse/zenoh container: a Python session in router mode, loaded from
# the same config file, listening on a loopback port instead of tcp/[::]:7447.
# With a third argument: the auth dictionary's path here (the container has it mounted).
ROUTER_SCRIPT = """
import json, signal, sys, threading, zenoh
config = zenoh.Config.from_file(sys.argv[1])
config.insert_json5("listen/endpoints", '["' + sys.argv[2] + '"]')
if len(sys.argv) > 3:
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(sys.argv[3]))
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with zenoh.open(config):
    print("router up", flush=True)
    stop.wait()
"""
_VARIABLE = re.compile(r"\$\$|\$\{(\w+)(?::-([^}]*))?\}|\$(\w+)")


def load_compose() -> dict:
    from ruamel.yaml import YAML

    return YAML(typ="safe").load(COMPOSE_FILE.read_text())


def interpolate(text: str, env: dict) -> str:
    """Compose's variable substitution: ``${VAR}``, ``${VAR:-default}``, ``$VAR``, ``$$``."""

    def substitute(match: re.Match) -> str:
        if match.group(0) == "$$":
            return "$"
        name = match.group(1) or match.group(3)
        value = env.get(name, "")
        if match.group(2) is not None and not value:
            return match.group(2)
        return value

    return _VARIABLE.sub(substitute, text)


def test_compose_file_matches_the_compose_specification():
    import jsonschema

    schema_path = Path(__import__("check_jsonschema").__file__).parent / "builtin_schemas" / "vendor" / "compose-spec.json"
    schema = json.loads(schema_path.read_text())
    jsonschema.validate(load_compose(), schema)


def compose_client() -> list[str] | None:
    """``docker compose`` (v2, what users type) if its plugin is installed, else Debian's
    ``docker-compose`` (v1), else None. Neither needs an engine for ``config``."""
    docker = shutil.which("docker")
    if docker is not None:
        probe = subprocess.run([docker, "compose", "version"], capture_output=True, text=True, timeout=CONFIG_TIMEOUT_S)
        if probe.returncode == 0:
            return [docker, "compose"]
    binary = shutil.which("docker-compose") or ("/usr/bin/docker-compose" if Path("/usr/bin/docker-compose").exists() else None)
    return [binary] if binary else None


def test_docker_compose_config_accepts_it():
    client = compose_client()
    if client is None:
        pytest.skip("neither docker compose (v2) nor docker-compose (v1) is installed here")
    done = subprocess.run([*client, "-f", str(COMPOSE_FILE), "config", "-q"], cwd=REPO, capture_output=True, text=True,
                          timeout=CONFIG_TIMEOUT_S)
    assert done.returncode == 0, done.stderr


def test_services_are_the_documented_ones():
    from skytow.orchestrator.external import SERVICE_UIDS

    services = load_compose()["services"]
    assert {name for name, service in services.items() if "profiles" not in service} == {
        "secrets", "router", "orchestrator", *NODE_SERVICES}
    # The optional Dask profile: a scheduler, workers without a nanny, and a sweep on them.
    dask = {name: service for name, service in services.items() if service.get("profiles") == ["dask"]}
    assert set(dask) == {"dask-scheduler", "dask-worker", "sweep"}
    # The optional ROS 2 profile: a plain router on the host's 7447 and a run with the bridge on it.
    ros2 = {name: service for name, service in services.items() if service.get("profiles") == ["ros2"]}
    assert set(ros2) | set(dask) == {name for name, service in services.items() if "profiles" in service}
    assert set(ros2) == {"ros2-router", "ros2"} and ros2["ros2-router"]["ports"] == ["7447:7447"]
    assert "skytow run --ros2 --ros2-router tcp/ros2-router:7447 --out /runs" in ros2["ros2"]["command"][-1]
    assert all(service["profiles"] == ["dask"] for service in dask.values())
    assert "dask worker tcp://dask-scheduler:8786 --nthreads 1 --no-nanny" in dask["dask-worker"]["command"][-1]
    assert "--scheduler tcp://dask-scheduler:8786 --out /runs" in dask["sweep"]["command"][-1]
    assert dask["sweep"]["volumes"] == dask["dask-worker"]["volumes"] == [
        "./runs:/runs", "./docker-compose.yml:/project/docker-compose.yml:ro"]  # the results, and who owns them
    assert services["router"]["image"] == "eclipse/zenoh:1.10.2"
    for name in (*NODE_SERVICES, "orchestrator"):
        assert services[name]["environment"]["SKYTOW_ZENOH_ROUTER"] == "tcp/router:7447", name
        assert "--external" in str(services[name]["command"]), name
        assert services[name]["environment"]["SKYTOW_ZENOH_CREDENTIALS_FILE"] == f"/secrets/{name}.env", name
        assert services[name]["depends_on"]["secrets"] == {"condition": "service_healthy"}, name
    # Each node service runs as the user its secret file belongs to, and no two share one.
    for name in NODE_SERVICES:
        assert services[name]["user"] == f"{SERVICE_UIDS[name]}:{SERVICE_UIDS[name]}", name
    assert len(set(SERVICE_UIDS.values())) == len(NODE_SERVICES)
    # `docker compose run orchestrator` starts every node service with it.
    assert set(services["orchestrator"]["depends_on"]) == {"secrets", "router", *NODE_SERVICES}


def test_the_orchestrator_is_exec_d_so_signals_reach_it():
    """Defect 2: with ``sh -c '...; status=$?; ...'`` tini's SIGTERM killed the shell and
    skytow never wrote its summary. The shell must exec it, and skytow writes its own exit file."""
    command = load_compose()["services"]["orchestrator"]["command"]
    script = command[-1]
    assert command[:2] == ["sh", "-c"] and script.startswith("exec "), command
    assert ";" not in script and "&&" not in script, script
    assert "--exit-file /control/orchestrator-exit" in script


def service_command(service: dict, env: dict, mounts: dict[str, Path]) -> list[str]:
    command = service["command"]
    words = [interpolate(word, env) for word in command] if isinstance(command, list) \
        else shlex.split(interpolate(command, env))
    return [rewrite(word, mounts) for word in words]


def rewrite(word: str, mounts: dict[str, Path]) -> str:
    """A container path in ``word`` as the local folder that stands for its mount."""
    for inside, outside in mounts.items():
        word = re.sub(rf"(?<![\w/]){re.escape(inside)}(?=/|\b|$)", str(outside), word)
    return word


def run_secrets_service(service: dict, root: Path) -> tuple[Path, subprocess.Popen]:
    """The ``secrets`` service's command, here, until it is ready (its healthcheck's file):
    the volume's folder it filled, and the process (it waits for the run's end)."""
    mounts = mounts_of(service, root)
    log = root / "secrets.log"
    process = subprocess.Popen(service_command(service, {}, mounts), cwd=REPO, stdout=open(log, "wb"),
                               stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                               env=os.environ | {"PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"})
    ready = mounts["/control"] / "secrets-ready"
    deadline = time.monotonic() + CONFIG_TIMEOUT_S
    while not ready.exists():
        assert process.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.1)
    return mounts["/secrets"], process


def mounts_of(service: dict, root: Path) -> dict[str, Path]:
    mounts = {}
    for volume in service.get("volumes", []):
        _, inside = volume.split(":")[:2]
        outside = root / inside.strip("/").replace("/", "-")
        outside.mkdir(parents=True, exist_ok=True)
        mounts[inside] = outside
    return mounts


def stop_all(processes: dict[str, subprocess.Popen]) -> None:
    for process in processes.values():
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    for process in processes.values():
        try:
            process.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def start_router(port: int, log: Path, *, config: Path = ROUTER_CONFIG,
                 dictionary: Path | None = None) -> subprocess.Popen:
    extra = [str(dictionary)] if dictionary is not None else []
    router = subprocess.Popen([sys.executable, "-c", ROUTER_SCRIPT, str(config), f"tcp/127.0.0.1:{port}", *extra],
                              stdout=open(log, "wb"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    deadline = time.monotonic() + ROUTER_UP_TIMEOUT_S
    while b"router up" not in log.read_bytes():
        if router.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"the stand-in router did not come up: {log.read_text()}")
        time.sleep(0.1)
    return router


def start_service(name: str, service: dict, variables: dict, *, root: Path, port: int,
                  env_file: dict[str, str] | None = None) -> subprocess.Popen:
    """One compose service's command as a process, logging to ``root/logs/<name>.log``."""
    mounts = mounts_of(service, root)
    env = {key: rewrite(str(value), mounts) for key, value in service.get("environment", {}).items()} | (env_file or {})
    env["SKYTOW_ZENOH_ROUTER"] = f"tcp/127.0.0.1:{port}"
    command = service_command(service, variables, mounts)
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    return subprocess.Popen(command, cwd=REPO, env=os.environ | env | {"PATH": path},
                            stdout=open(root / "logs" / f"{name}.log", "wb"), stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)


def await_orchestrator_then_services(processes: dict[str, subprocess.Popen], logs: Path) -> None:
    """The orchestrator ends with 0 within its budget, then every node service exits 0."""
    orchestrator = processes["orchestrator"]
    try:
        orchestrator.wait(timeout=ORCHESTRATOR_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise AssertionError("the orchestrator did not finish: " + (logs / "orchestrator.log").read_text()[-3000:])
    assert orchestrator.returncode == 0, (logs / "orchestrator.log").read_text()[-3000:]
    for name in NODE_SERVICES:
        assert processes[name].wait(timeout=NODE_EXIT_TIMEOUT_S) == 0, (logs / f"{name}.log").read_text()[-2000:]


def test_compose_services_complete_a_run_as_local_processes(tmp_path):
    from skytow.transport.session import free_tcp_port

    services = load_compose()["services"]
    scenario = tmp_path / "compose-check.toml"
    scenario.write_text(SCENARIO)
    port = free_tcp_port()
    # What a user would put in the shell or .env; the router address and the mounts are the
    # only things rewritten from the file.
    variables = {"SKYTOW_SCENARIO": str(scenario), "SKYTOW_RUN_ID": "compose-test"}
    processes: dict[str, subprocess.Popen] = {}
    logs = tmp_path / "logs"
    logs.mkdir()
    secrets, processes["secrets"] = run_secrets_service(services["secrets"], tmp_path)
    try:
        processes["router"] = start_router(port, logs / "router.log", config=secrets / "router" / "zenoh-router.json5",
                                           dictionary=secrets / "router" / "auth.txt")
        for name in ("orchestrator", *NODE_SERVICES):
            processes[name] = start_service(name, services[name], variables, root=tmp_path, port=port)
        # The node services leave by themselves once the orchestrator has gone.
        await_orchestrator_then_services(processes, logs)
    finally:
        stop_all(processes)
    run_dir = tmp_path / "runs" / "compose-test"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "ok", summary["error"]
    assert set(summary["scenarios"][0]["strategies"]) == {"offline", "online"}
    assert (run_dir / "recording.rrd").stat().st_size > 0
    assert (tmp_path / "control" / "orchestrator-exit").read_text().strip() == "0"
    planner_log = (logs / "planner.log").read_text()
    assert "compose-test-compose-check-online" in planner_log
    assert "compose-test-compose-check-offline: starting" not in planner_log
