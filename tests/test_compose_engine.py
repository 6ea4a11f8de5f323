"""docker compose, run for real (``make test-compose``; skipped by plain ``make test``).

Starts ``dockerd`` itself when none answers (and stops it, by its pid, at the end), pulls the
base images or builds the stand-ins when they cannot be pulled (deploy/standins/build.sh, and
says which), then runs the README's compose commands in a copy of the project owned by a
non-root user and checks what the README says of them: exit statuses, the table,
``summary.json``, the recording, who owns the results; offline with ``--scale planner=0``, an
impaired network, the host-secrets override with an intruder refused, a node container
killed mid-run, ``docker compose stop`` and Ctrl-C leaving a summary, a failed start that
ends at once. Skips, saying why, where no engine can be had.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from skytow.nodes.commands import terminate

REPO = Path(__file__).resolve().parents[1]
ENABLE_ENV = "SKYTOW_COMPOSE_ENGINE"
# The owner of the project copy: results must end up theirs, and removable by them.
OWNER_UID = 4242
ENGINE_START_TIMEOUT_S = 60.0
ENGINE_STOP_TIMEOUT_S = 30.0
STANDINS_TIMEOUT_S = 900.0
COMPOSE_TIMEOUT_S = 600.0
WAIT_FOR_OUTPUT_S = 180.0
PROJECT = f"skytow-test-{os.getpid()}"
HEADER = ("scenario", "strategy", "status")
# The offline gain's run against the in-process simulation of the same resolved scenario.
REPRODUCE_TOLERANCE = 1e-12

# Cold, the first test carries the module's setup: the stand-in images (about 2.5 min here)
# and the image build (about 2 min), past pytest-timeout's 300 s default.
pytestmark = [pytest.mark.skipif(os.environ.get(ENABLE_ENV) != "1",
                                 reason=f"the real-engine compose test runs with `make test-compose` ({ENABLE_ENV}=1)"),
              pytest.mark.timeout(1800)]


def say(text: str) -> None:
    print(f"test-compose: {text}", file=sys.__stderr__, flush=True)


# -- the engine -----------------------------------------------------------------------------
def _docker_info(docker: str) -> subprocess.CompletedProcess:
    return subprocess.run([docker, "info", "--format", "{{.ServerVersion}} {{.Driver}}"], capture_output=True,
                          text=True, timeout=30)


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    """``docker`` with an engine behind it: the running one, or a ``dockerd`` started here."""
    docker = shutil.which("docker")
    if docker is None:
        pytest.skip("no docker client on PATH (Debian: apt-get install docker.io)")
    info = _docker_info(docker)
    daemon = None
    if info.returncode != 0:
        dockerd = shutil.which("dockerd")
        if dockerd is None or os.geteuid() != 0:
            pytest.skip(f"no Docker engine answers and none can be started here "
                        f"({'no dockerd' if dockerd is None else 'not root'}): {info.stderr.strip()}")
        log = tmp_path_factory.mktemp("dockerd") / "dockerd.log"
        daemon = subprocess.Popen([dockerd], stdout=open(log, "wb"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + ENGINE_START_TIMEOUT_S
        while _docker_info(docker).returncode != 0:
            if daemon.poll() is not None or time.monotonic() > deadline:
                daemon.poll() is None and daemon.terminate()
                pytest.skip(f"dockerd did not come up: {log.read_text()[-1500:]}")
            time.sleep(0.5)
        say(f"started dockerd (pid {daemon.pid}): {_docker_info(docker).stdout.strip()}")
    else:
        say(f"using the running Docker engine: {info.stdout.strip()}")
    yield docker
    if daemon is not None:
        terminate(daemon, ENGINE_STOP_TIMEOUT_S)  # SIGTERM, then SIGKILL after the grace
        say(f"stopped dockerd (pid {daemon.pid}, exit status {daemon.returncode})")


@pytest.fixture(scope="module")
def compose(engine, tmp_path_factory):
    """A copy of the project owned by a non-root user, its base images, and a ``compose(...)``
    that runs the compose client there (v2's ``docker compose`` if installed, else v1)."""
    probe = subprocess.run([engine, "compose", "version"], capture_output=True, text=True, timeout=30)
    if probe.returncode == 0:
        client = [engine, "compose"]
    elif shutil.which("docker-compose"):
        client = [shutil.which("docker-compose")]
    else:
        pytest.skip("no compose client: neither `docker compose` (v2) nor `docker-compose` (v1)")
    say(f"compose client: {' '.join(client)} ({subprocess.run([*client, 'version'], capture_output=True, text=True).stdout.strip().splitlines()[0]})")
    standins = subprocess.run(["bash", str(REPO / "deploy" / "standins" / "build.sh")], capture_output=True, text=True,
                              timeout=STANDINS_TIMEOUT_S)
    for line in standins.stdout.splitlines():
        say(line)
    assert standins.returncode == 0, standins.stdout + standins.stderr
    # Not under pytest's own temporary folder: that one is root's alone (0700), and the
    # project's owner must reach the results to remove them.
    top = Path(tempfile.mkdtemp(prefix="skytow-compose-test-"))
    top.chmod(0o755)
    project = top / "skytow"
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                           capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, files):
        source = REPO / name
        if source.is_file():
            (project / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, project / name)
    subprocess.run(["chown", "-R", f"{OWNER_UID}:{OWNER_UID}", str(project)], check=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SKYTOW_")} | {"COMPOSE_PROJECT_NAME": PROJECT}

    def run(*args: str, extra: dict | None = None, files: tuple[str, ...] = (), timeout: float = COMPOSE_TIMEOUT_S,
            background: Path | None = None):
        command = [*client, *(word for name in files for word in ("-f", name)), *args]
        if background is not None:
            return subprocess.Popen(command, cwd=project, env=env | (extra or {}), stdout=open(background, "wb"),
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        done = subprocess.run(command, cwd=project, env=env | (extra or {}), capture_output=True, text=True,
                              timeout=timeout, stdin=subprocess.DEVNULL)
        return done

    run.project, run.client, run.engine = project, client, engine
    yield run
    down = run("down", "-v", "--remove-orphans", "-t", "5", timeout=120)
    say(f"docker compose down: exit status {down.returncode}")
    shutil.rmtree(top, ignore_errors=True)


def summary_of(compose, run_id: str = "compose") -> dict:
    return json.loads((compose.project / "runs" / run_id / "summary.json").read_text())


def table_rows(output: str) -> list[list[str]]:
    lines = output.splitlines()
    start = next(i for i, line in enumerate(lines) if tuple(line.split()[:3]) == HEADER[:3])
    rows = []
    for line in lines[start + 2:]:
        words = line.split()
        if len(words) < 10 or words[1] not in ("offline", "online") or words[2] not in ("ok", "diverged"):
            break
        rows.append(words)
    return rows


def containers(compose, service: str, *, all_: bool = False) -> list[str]:
    done = subprocess.run([compose.engine, "ps", *(["-a"] if all_ else []), "-q", "--filter",
                           f"label=com.docker.compose.project={PROJECT}", "--filter",
                           f"label=com.docker.compose.service={service}"], capture_output=True, text=True, timeout=30)
    return done.stdout.split()


def started_at(compose, service: str) -> dict[str, str]:
    """Every container of ``service`` (running or not) -> when it last started."""
    ids = containers(compose, service, all_=True)
    if not ids:
        return {}
    done = subprocess.run([compose.engine, "inspect", "-f", "{{.Id}} {{.State.StartedAt}}", *ids], capture_output=True,
                          text=True, timeout=30)
    return dict(line.split(" ", 1) for line in done.stdout.splitlines() if line.strip())


def wait_for_text(path: Path, text: str, process: subprocess.Popen) -> None:
    deadline = time.monotonic() + WAIT_FOR_OUTPUT_S
    while text not in path.read_text(errors="replace"):
        assert process.poll() is None, f"ended before {text!r}: {path.read_text()[-3000:]}"
        assert time.monotonic() < deadline, f"no {text!r} within {WAIT_FOR_OUTPUT_S:.0f} s: {path.read_text()[-3000:]}"
        time.sleep(0.2)


def finish(process: subprocess.Popen) -> int:
    try:
        return process.wait(timeout=COMPOSE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        raise


def reference_errors(compose, summary: dict, scenario: str) -> dict[str, list[float]]:
    """``|e|`` of the in-process simulation of the run's resolved scenario, per strategy."""
    from skytow.system import scenario as scenarios
    from skytow.system.simulate import simulate_sampled

    part = next(part for part in summary["scenarios"] if part["scenario"] == scenario)
    resolved = scenarios.load(compose.project / "runs" / "compose" / scenario / "scenario.json")
    gain = part["offline_gain"]["gain_per_s"]
    return {strategy: simulate_sampled(resolved, strategy, gain)[0].error_norm for strategy in part["strategies"]}


CLEAN: dict = {}


# -- the README's commands ------------------------------------------------------------------
def test_the_readme_command_runs_the_paper_comparison(compose):
    done = compose("run", "--build", "--rm", "orchestrator")
    output = done.stdout + done.stderr
    assert done.returncode == 0, output[-4000:]
    rows = table_rows(done.stdout)
    assert [row[:3] for row in rows] == [["paper-near-online", strategy, "ok"] for strategy in ("offline", "online")] \
        + [["paper-far-online", strategy, "ok"] for strategy in ("offline", "online")], done.stdout
    summary = summary_of(compose)
    assert (summary["status"], summary["exit_status"], summary["error"]) == ("ok", 0, None)
    # Host paths, printed and stored (defect 7); the external nodes are waited for (defect 10).
    assert summary["run_dir"] == "runs/compose" and summary["recording"] == "runs/compose/recording.rrd"
    assert "open it with: skytow view runs/compose)" in done.stdout
    assert "waiting for 5 external nodes" in output and "starting 5 node processes" not in output
    # The numbers are the model's: every |e| of every strategy equals the in-process loop.
    for scenario in ("paper-near-online", "paper-far-online"):
        part = next(part for part in summary["scenarios"] if part["scenario"] == scenario)
        for strategy, reference in reference_errors(compose, summary, scenario).items():
            errors = part["strategies"][strategy]["error_norm"]
            assert len(errors) == len(reference)
            assert max(abs(a - b) for a, b in zip(errors, reference)) <= REPRODUCE_TOLERANCE, (scenario, strategy)
            CLEAN[(scenario, strategy)] = errors
    far = next(part for part in summary["scenarios"] if part["scenario"] == "paper-far-online")
    assert abs(far["strategies"]["offline"]["time_to_1e-6_s"] - 0.45) < 1e-9  # README: 0.45 s
    verify = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify",
                             str(compose.project / "runs" / "compose" / "recording.rrd")],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    say("clean run: exit 0, table of 4 rows, summary ok, recording verified")


def test_offline_without_a_planner_service_replaces_the_previous_run(compose):
    done = compose("up", "--scale", "planner=0", "--abort-on-container-exit", "--exit-code-from", "orchestrator",
                   extra={"SKYTOW_STRATEGY": "offline"})
    assert done.returncode == 0, (done.stdout + done.stderr)[-4000:]
    assert containers(compose, "planner", all_=True) == []
    summary = summary_of(compose)
    assert summary["status"] == "ok"
    assert [list(part["strategies"]) for part in summary["scenarios"]] == [["offline"], ["offline"]]
    # Defect 5: nothing of the previous run (its online traces) stays beside this one.
    run_dir = compose.project / "runs" / "compose"
    assert sorted(p.name for p in run_dir.glob("*/trace-*.csv")) == ["trace-offline.csv", "trace-offline.csv"]
    for scenario in ("paper-near-online", "paper-far-online"):
        part = next(part for part in summary["scenarios"] if part["scenario"] == scenario)
        assert part["strategies"]["offline"]["error_norm"] == CLEAN[(scenario, "offline")]
    say("offline, --scale planner=0: exit 0, no planner container, the previous run's files gone")


def test_an_impaired_network_reaches_the_nodes_and_the_status_says_what_happened(compose):
    done = compose("run", "--rm", "orchestrator", extra={"SKYTOW_RUN_ARGS": "--latency-ms 20 --jitter-ms 10 --loss 0.2"})
    summary = summary_of(compose)
    assert done.returncode == summary["exit_status"], (done.stdout + done.stderr)[-4000:]
    rows = table_rows(done.stdout)
    statuses = {(row[0], row[1]): row[2] for row in rows}
    for part in summary["scenarios"]:
        assert part["network"]["latency_ms"] == 20 and part["network"]["loss"] == 0.2
        for strategy, result in part["strategies"].items():
            assert result["samples"]["lost"] > 0, (part["scenario"], strategy)
            assert statuses[(part["scenario"], strategy)] == result["status"]
    diverged = [s for s in statuses.values() if s == "diverged"]
    assert summary["exit_status"] == (4 if diverged else 0)
    assert summary["status"] == ("diverged" if diverged else "ok")
    say(f"impaired network: exit {done.returncode}, statuses {statuses}")


def test_the_host_secrets_override_refuses_an_intruder(compose):
    secrets = compose.project / "secrets-here"
    access = subprocess.run([str(Path(sys.executable).parent / "skytow"), "access", str(secrets)], capture_output=True,
                            text=True, timeout=120, cwd=compose.project)
    assert access.returncode == 0, access.stderr
    credentials = dict(line.split("=", 1) for line in (secrets / "agent-1.env").read_text().splitlines() if "=" in line)
    files = ("docker-compose.yml", "docker-compose.secure.yml")
    extra = {"SKYTOW_ACCESS_DIR": str(secrets), "SKYTOW_SCENARIO": "scenarios/paper-far-online.toml"}
    up = compose("up", "-d", "router", files=files, extra=extra)
    assert up.returncode == 0, up.stderr
    parts = [f"compose-paper-far-online-{strategy}" for strategy in ("offline", "online")]
    intruder = subprocess.run(
        [compose.engine, "run", "-d", "--network", f"{PROJECT}_default", "--name", f"{PROJECT}-intruder",
         "-e", f"SKYTOW_ZENOH_USER={credentials['SKYTOW_ZENOH_USER']}",
         "-e", f"SKYTOW_ZENOH_PASSWORD={credentials['SKYTOW_ZENOH_PASSWORD']}",
         "-v", f"{REPO / 'tests' / 'compose_intruder.py'}:/intruder.py:ro", "skytow:local",
         "python", "/intruder.py", "tcp/router:7447", *parts], capture_output=True, text=True, timeout=60)
    assert intruder.returncode == 0, intruder.stderr
    name = f"{PROJECT}-intruder"
    try:
        deadline = time.monotonic() + WAIT_FOR_OUTPUT_S
        while "intruder: up" not in subprocess.run([compose.engine, "logs", name], capture_output=True, text=True).stdout:
            assert time.monotonic() < deadline, subprocess.run([compose.engine, "logs", name], capture_output=True,
                                                               text=True).stdout
            time.sleep(0.5)
        done = compose("run", "--rm", "orchestrator", files=files, extra=extra)
    finally:
        subprocess.run([compose.engine, "stop", "-t", "10", name], capture_output=True, timeout=60)
        logs = subprocess.run([compose.engine, "logs", name], capture_output=True, text=True).stdout
        subprocess.run([compose.engine, "rm", "-f", name], capture_output=True, timeout=60)
    assert done.returncode == 0, (done.stdout + done.stderr)[-4000:]
    report = json.loads(logs.strip().splitlines()[-1])
    assert report["wrong_password"] == "refused" and report["no_password"] == "refused", report
    assert report["puts"] > 100, report
    summary = summary_of(compose)
    # Nothing forged was delivered: no node saw (and so rejected) anything, and the trajectory
    # is the clean run's, bit for bit.
    for strategy, result in summary["scenarios"][0]["strategies"].items():
        assert result["rejected"] == {}, (strategy, result["rejected"])
        assert result["error_norm"] == CLEAN[("paper-far-online", strategy)], strategy
    say(f"host-secrets override: exit 0; {report['puts']} forged puts delivered nothing; "
        "wrong and missing passwords refused")


def test_a_killed_node_container_is_reported_and_ends_with_status_3(compose, tmp_path):
    log = tmp_path / "kill.log"
    extra = {"SKYTOW_SCENARIO": "scenarios/paper-far-online.toml", "SKYTOW_RUN_ARGS": "--clock wall --periods 300"}
    process = compose("run", "--rm", "orchestrator", extra=extra, background=log)
    wait_for_text(log, "offline: t = ", process)
    time.sleep(0.5)
    [agent_2] = containers(compose, "agent-2")
    subprocess.run([compose.engine, "kill", agent_2], check=True, capture_output=True, timeout=60)
    status = finish(process)
    output = log.read_text()
    assert status == 3, output[-4000:]
    death = output.index("node agent-2 died at t = ")
    assert death < output.index("scenario          strategy"), "the death was not told live"
    summary = summary_of(compose)
    assert summary["exit_status"] == 3 and [d["node"] for d in summary["deaths"]] == ["agent-2"]
    assert [list(part["strategies"]) for part in summary["scenarios"]] == [["offline"]]
    assert "has gone" in summary["error"] and "docker compose logs agent-2" in summary["error"]
    say(f"agent-2 killed mid-run: exit 3, death told live, offline part kept ({summary['error'][:80]}...)")


def _interrupted_summary_left(compose, tmp_path, how: str) -> dict:
    log = tmp_path / f"{how}.log"
    extra = {"SKYTOW_SCENARIO": "scenarios/paper-far-online.toml", "SKYTOW_RUN_ARGS": "--clock wall --periods 300"}
    process = compose("up", extra=extra, background=log)
    wait_for_text(log, "offline: t = ", process)
    if how == "stop":
        stop = compose("stop", timeout=120)
        assert stop.returncode == 0, stop.stderr
    else:
        process.send_signal(signal.SIGINT)  # Ctrl-C
    finish(process)
    return summary_of(compose)


@pytest.mark.parametrize("how", ["stop", "ctrl-c"])
def test_stopping_the_deployment_leaves_a_summary(compose, tmp_path, how):
    """Defect 2: the sh wrapper took the SIGTERM and no summary was written."""
    before = time.time()
    summary = _interrupted_summary_left(compose, tmp_path, how)
    assert (compose.project / "runs" / "compose" / "summary.json").stat().st_mtime >= before
    assert (summary["status"], summary["exit_status"]) == ("failed", 1), summary["error"]
    assert summary["error"].startswith("stopped by a signal")
    say(f"{how}: summary written ({summary['error']})")


def test_a_failed_start_ends_at_once(compose):
    """Defect 9: the node services waited 300 s for an orchestrator that had exited."""
    done = compose("up", extra={"SKYTOW_SCENARIO": "scenarios/no-such-file.toml"}, timeout=150)
    assert "no-such-file" in done.stdout + done.stderr
    states = subprocess.run([compose.engine, "ps", "-a", "--filter", f"label=com.docker.compose.project={PROJECT}",
                             "--format", '{{.Label "com.docker.compose.service"}} {{.Status}}'],
                            capture_output=True, text=True, timeout=30).stdout
    assert "orchestrator Exited (2)" in states, states
    for node in ("plant", "sensor", "agent-1"):
        assert f"{node} Exited (1)" in states, states
    say("failed start: orchestrator exit 2, the node services left at once")


def test_the_dask_profile_runs_a_sweep_on_two_workers(compose):
    """docs/robustness.md's command: a scheduler, two workers and a sweep on them; every run
    done on the cluster, its row in the sweep's folder under ./runs (the next test checks who
    owns them), and the deployment's own services not started beside it."""
    args = "--latency-ms 0,10 --loss 0.3 --strategy offline --seeds 2 --periods 20"
    deployment = ("orchestrator", "plant", "router")
    before = {service: started_at(compose, service) for service in deployment}  # earlier tests' containers
    done = compose("--profile", "dask", "up", "--build", "--scale", "dask-worker=2", "--exit-code-from", "sweep",
                   "sweep", extra={"SKYTOW_SWEEP_ARGS": args})
    output = done.stdout + done.stderr
    try:
        assert done.returncode == 0, output[-4000:]
        assert {service: started_at(compose, service) for service in deployment} == before, "deployment started"
        assert len(containers(compose, "dask-worker", all_=True)) == 2
        (sweep_dir,) = (compose.project / "runs").glob("sweep-*")
        summary = json.loads((sweep_dir / "sweep.json").read_text())
        assert (summary["status"], summary["backend"], summary["runs_total"], summary["runs_run"]) == \
            ("ok", "dask", 4, 4), summary["status"]
        assert sorted((row["latency_ms"], row["seed"]) for row in summary["rows"]) == [
            (0.0, 0), (0.0, 1), (10.0, 0), (10.0, 1)]
        assert all(row["status"] in ("ok", "diverged") and row["error"] is None for row in summary["rows"])
        assert all((compose.project / "runs" / Path(row["run_dir"]).relative_to("/runs")).is_dir()
                   for row in summary["rows"])
        # The results are the checkout's owner's, even where ./runs did not exist before.
        owners = {(path.stat().st_uid, path.stat().st_gid) for path in [sweep_dir, *sweep_dir.rglob("*")]}
        assert owners == {(OWNER_UID, OWNER_UID)}, owners
    finally:
        down = compose("--profile", "dask", "down", "-t", "5", timeout=120)
        say(f"dask profile: exit {done.returncode}; down: exit status {down.returncode}")
    say(f"dask profile: a sweep of 4 runs on 2 workers, status ok, in {sweep_dir.name}")


def test_the_six_cable_robot_runs_under_compose_with_its_six_winch_agents(compose):
    """docs/compose.md's command for another system: the cdpr6 override adds agent-4..6 (and
    their credentials to the secrets already written); both strategies converge as containers."""
    files = ("docker-compose.yml", "docker-compose.cdpr6.yml")
    done = compose("run", "--rm", "orchestrator", files=files,
                   extra={"SKYTOW_SCENARIO": "scenarios/cdpr6-far.toml", "SKYTOW_RUN_ARGS": "--periods 60"})
    try:
        if done.returncode != 0:
            logs = compose("logs", "--no-color", "--tail", "30", "agent-4", "agent-1", files=files, timeout=60)
            pytest.fail((done.stdout + done.stderr)[-3000:] + "\n--- agent logs ---\n" + (logs.stdout + logs.stderr)[-4000:])
        summary = summary_of(compose)
        (part,) = summary["scenarios"]
        assert part["scenario"] == "cdpr6-far"
        for strategy in ("offline", "online"):
            result = part["strategies"][strategy]
            assert result["status"] == "ok" and result["error_norm"][-1] < 1e-6, (strategy, result["status"])
        agents = sorted(service for service in (f"agent-{i}" for i in range(1, 7)) if containers(compose, service, all_=True))
        assert agents == [f"agent-{i}" for i in range(1, 7)], agents
    finally:
        down = compose("down", "-t", "5", "--remove-orphans", files=files, timeout=120)
        say(f"cdpr6 override: exit {done.returncode}; down: exit status {down.returncode}")
    say(f"cdpr6 under compose: six winch agents, final |e| "
        f"{ {s: r['error_norm'][-1] for s, r in part['strategies'].items()} }")


def test_the_results_belong_to_the_checkouts_owner(compose):
    runs = compose.project / "runs"
    owners = {(path.stat().st_uid, path.stat().st_gid) for path in [runs, *runs.rglob("*")]}
    assert owners == {(OWNER_UID, OWNER_UID)}, owners
    removed = subprocess.run(["setpriv", f"--reuid={OWNER_UID}", f"--regid={OWNER_UID}", "--clear-groups",
                              "rm", "-rf", str(runs)], capture_output=True, text=True, timeout=60)
    assert removed.returncode == 0 and not runs.exists(), removed.stderr
    say(f"results owned by uid {OWNER_UID}, who removed them")
