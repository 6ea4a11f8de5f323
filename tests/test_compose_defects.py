"""The defects a real Docker engine found in the compose path (issue 13), each held here
without an engine; tests/test_compose_engine.py holds them under a real one."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from skytow.results import report
from skytow.orchestrator.run import BusRun, ExternalNodes, RunFailure

REPO = Path(__file__).resolve().parents[1]
SKYTOW = [sys.executable, "-m", "skytow.cli.main"]
RUN_TIMEOUT_S = 300.0


def skytow(*args: str, env: dict | None = None, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([*SKYTOW, *args], cwd=cwd, capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
                          env=os.environ | (env or {}), stdin=subprocess.DEVNULL)


# -- 8: the live status without a terminal --------------------------------------------------
def test_status_without_a_tty_prints_every_few_seconds_even_under_a_steady_stream(capsys, monkeypatch):
    """Updates came every 0.25 s and each one moved the 'last printed' time, so nothing after
    the first line ever printed (a death among them neither)."""
    from skytow.results.progress import StatusLine
    from skytow.orchestrator.runs import _status

    now = [0.0]
    line = StatusLine()
    line.tty = False
    monkeypatch.setattr(line, "elapsed_s", lambda: now[0])
    status = _status(line)
    for step in range(41):  # 10 s of updates, 0.25 s apart
        now[0] = step * 0.25
        status(f"t = {now[0]:.2f}")
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) >= 4 and lines[0] == "t = 0.00" and lines[-1] != "t = 0.00", lines
    assert len(lines) < 41, lines
    now[0] += 0.1
    status("offline: node agent-2 died at t = 0.1000 s")  # at once, whenever it comes
    assert capsys.readouterr().err == "offline: node agent-2 died at t = 0.1000 s\n"


# -- 10: what the orchestrator says it starts ----------------------------------------------
class _AllAlive:
    def __init__(self, keys=()):
        self.keys = set(keys)

    def alive(self):
        return self.keys

    def next_event(self, timeout_s):
        time.sleep(min(timeout_s, 0.01))


class _NoProcesses:
    processes: dict = {}

    def exited(self):
        return {}


def _bus(tmp_path: Path, **options) -> BusRun:
    from skytow.system import scenario as scenarios

    scenario = scenarios.load(REPO / "scenarios" / "paper-near-online.toml")
    return BusRun(scenario, "offline", gain_per_s=100.0, clock="sim", run_id="defects", scenario_path=tmp_path / "s.json",
                  log_dir=tmp_path / "logs", **options)


def test_external_nodes_are_waited_for_not_started(tmp_path):
    said = []
    bus = _bus(tmp_path, nodes=ExternalNodes("tcp/127.0.0.1:7447"), status=said.append)
    bus.membership.wait_ready(_AllAlive({bus.membership.alive_key(name) for name in bus.nodes}), _NoProcesses(),
                              bus.node_set, log_dir=bus.log_dir)
    assert said == ["offline: waiting for 5 external nodes: plant, sensor, agent-1, agent-2, agent-3"]
    said.clear()
    local = _bus(tmp_path, status=said.append)
    local.membership.wait_ready(_AllAlive({local.membership.alive_key(name) for name in local.nodes}), _NoProcesses(),
                                local.node_set, log_dir=local.log_dir)
    assert said == ["offline: starting 5 node processes"]


# -- 3: a node service that has gone is not waited for in the next part ---------------------
def test_a_gone_node_service_fails_the_part_at_once_naming_it_and_no_log_path(tmp_path):
    """It waited READY_TIMEOUT_S (60 s) for a container that had stopped, then quoted a log
    path that only exists for nodes the orchestrator starts itself."""
    bus = _bus(tmp_path, nodes=ExternalNodes("tcp/127.0.0.1:7447", lambda: {"agent-2"}))
    up = {bus.membership.alive_key(name) for name in bus.nodes if name != "agent-2"}
    with pytest.raises(RunFailure) as failure:
        bus.membership.wait_ready(_AllAlive(up), _NoProcesses(), bus.node_set, log_dir=bus.log_dir)
    text = str(failure.value)
    assert "agent-2 has gone" in text and "docker compose logs agent-2" in text, text
    assert str(tmp_path) not in text


def test_the_plan_board_knows_a_service_that_came_and_went():
    from skytow.orchestrator.external import PlanBoard

    board = PlanBoard("r")
    board.services = _AllAlive({"skytow/r/alive/plant", "skytow/r/alive/agent-2", "skytow/r/alive/orchestrator"})
    assert board.gone() == set()
    board.services.keys.discard("skytow/r/alive/agent-2")
    assert board.gone() == {"agent-2"}


def test_a_failed_part_keeps_what_finished_and_the_deaths(monkeypatch, tmp_path):
    """The finished offline part and its death were lost ("scenarios": [], "deaths": [])."""
    from skytow.orchestrator import runs
    from skytow.system.trace import Trace

    def fake_execute(self):
        if self.strategy == "online":
            raise RunFailure("the service of node(s) agent-2 has gone (its container stopped)")
        q_ref = [float(x) for x in self.scenario.q_ref]
        trace = Trace(strategy="offline", period_s=0.01, t_s=[0.0, 0.01], q=[q_ref] * 2, error_norm=[0.1, 0.05],
                      gain_per_s=[1.0], u=[[0.0] * 9])
        return SimpleNamespace(strategy="offline", trace=trace, counters={}, wall_s=0.1, events=[],
                               deaths=[{"node": "agent-2", "t_s": 0.05, "clock": "sim", "exit_status": None}],
                               rejoins=[], pids={}, clock_s=0.05)

    monkeypatch.setattr(runs.BusRun, "execute", fake_execute)
    monkeypatch.setattr(runs.NodePool, "prestart", lambda self, names, log_dir: None)  # the fake parts need none
    monkeypatch.setattr(runs.build, "design_gain", lambda scenario, progress=None: SimpleNamespace(
        mu=0.15, gain_per_s=100.0, tau_o_bar=1.0, to_dict=lambda: {"mu": 0.15, "gain_per_s": 100.0, "source": "given"}))
    monkeypatch.setattr(runs, "stability_warnings", lambda scenario, design, strategies: {})
    monkeypatch.setattr(runs.recording.RecordingWriter, "add", lambda self, scenario: None)  # no recording
    args = runs_args(tmp_path, scenario=str(REPO / "scenarios" / "paper-near-online.toml"))
    status = runs.run_command(args)
    summary = json.loads((tmp_path / "out" / "r1" / "summary.json").read_text())
    assert status == runs.EXIT_NODE_DIED == summary["exit_status"]
    assert [part["scenario"] for part in summary["scenarios"]] == ["paper-near-online"]
    assert list(summary["scenarios"][0]["strategies"]) == ["offline"]
    assert [death["node"] for death in summary["deaths"]] == ["agent-2"]
    assert "agent-2 at t = 0.0500 s" in summary["error"] and "has gone" in summary["error"]


def runs_args(tmp_path: Path, *, scenario: str):
    from skytow.orchestrator.runs import RunOptions

    return RunOptions(scenario=scenario, out=str(tmp_path / "out"), run_id="r1", quiet=True)


# -- 4: --fault with external nodes --------------------------------------------------------
def test_fault_with_external_nodes_is_refused_clearly():
    """It crashed the orchestrator with KeyError: 'agent-2' (launch.py, kill), exit 1."""
    done = skytow("run", "--external-nodes", "--run-id", "x", "--fault", "kill:agent-2@0.1",
                  env={"SKYTOW_ZENOH_ROUTER": "tcp/127.0.0.1:9"})
    assert done.returncode == 2, done.stderr
    assert "--fault" in done.stderr and "docker compose kill" in done.stderr and "Traceback" not in done.stderr


# -- 5: a fixed run id replaces the previous run -------------------------------------------
def test_a_fixed_run_id_replaces_the_previous_runs_folder(tmp_path):
    from skytow.orchestrator.runs import RUN_MARKER, prepare_run_dir

    run_dir = tmp_path / "compose"
    prepare_run_dir(run_dir)
    (run_dir / "old-scenario").mkdir()
    (run_dir / "old-scenario" / "trace-online.csv").write_text("h\n")
    (run_dir / "summary.json").write_text('{"status": "ok"}')
    prepare_run_dir(run_dir)
    assert sorted(p.name for p in run_dir.iterdir()) == [RUN_MARKER]


def test_a_folder_skytow_did_not_make_is_never_emptied(tmp_path):
    from skytow.orchestrator.runs import prepare_run_dir
    from skytow.system.errors import UsageError

    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "chapter1.tex").write_text("keep me")
    with pytest.raises(UsageError, match="not a skytow run folder"):
        prepare_run_dir(mine)
    assert (mine / "chapter1.tex").read_text() == "keep me"


# -- 7: the paths a user sees are the host's -----------------------------------------------
def test_paths_under_the_results_mount_are_shown_as_the_hosts(monkeypatch):
    from skytow.orchestrator.runs import OUT_AS_ENV, shown

    monkeypatch.setenv(OUT_AS_ENV, "./runs")
    assert shown(Path("/runs/compose/recording.rrd"), Path("/runs")) == "runs/compose/recording.rrd"
    assert shown(Path("/elsewhere/x"), Path("/runs")) == "/elsewhere/x"
    monkeypatch.delenv(OUT_AS_ENV)
    assert shown(Path("/runs/compose"), Path("/runs")) == "/runs/compose"


# -- 9: a failed start does not keep the node services waiting -----------------------------
def test_a_node_service_stops_waiting_once_the_orchestrator_wrote_its_exit_status(tmp_path):
    """The nodes waited 300 s for an orchestrator that had exited at once (a usage error)."""
    from skytow.nodes.service import ExternalError, NodeService

    exit_file = tmp_path / "orchestrator-exit"
    service = NodeService("plant", run_id="r", router="tcp/127.0.0.1:9", workdir=tmp_path, exit_file=str(exit_file),
                          wait_s=120.0)

    class Never:
        def wait_for(self, key, *, alive, timeout_s):
            exit_file.write_text("2\n")  # the orchestrator failed meanwhile
            return False

    with pytest.raises(ExternalError, match="exited with status 2 before it came up"):
        service._wait_for_orchestrator(Never())
    # An exit file from an earlier run (older than the service) does not count.
    os.utime(exit_file, (time.time() - 3600, time.time() - 3600))
    assert service.orchestrator_exited() is None


def test_run_writes_its_exit_file_even_on_a_usage_error(tmp_path):
    exit_file = tmp_path / "exit"
    done = skytow("run", str(tmp_path / "missing.toml"), "--exit-file", str(exit_file))
    assert done.returncode == 2
    assert exit_file.read_text() == "2\n"


# -- 11: a diverged run says so ------------------------------------------------------------
@pytest.mark.parametrize(("errors", "events", "expected"), [
    ([0.386, 0.1, 1e-9], [], "ok"),
    ([0.0, 1e-16, 3e-16], [], "ok"),  # started at q^r, stays at rounding level
    ([0.386, 0.385, 0.385], [], "ok"),  # stalled, not farther
    ([0.386, 0.9, 2.67], [], "diverged"),  # the online run at 20 ms
    ([0.386, 1.2, 0.01], [], "diverged"),  # past the bound, whatever came after
    ([0.386, 0.5, 0.39], [], "diverged"),  # ended farther than it started
    ([0.386, 0.2], [{"node": "plant", "level": "error", "text": "robots stopped: ..."}], "diverged"),
])
def test_strategy_status(errors, events, expected):
    status, why = report.strategy_status(errors, events)
    assert status == expected
    assert (why is None) == (expected == "ok")


def test_a_diverging_run_reports_diverged_in_the_table_the_summary_and_exit_status_4(tmp_path):
    """An online run at 20 ms per hop drives the load away (README, Robustness); it said "ok".
    Also secure by default: the run's listener had an auth dictionary with no flag given."""
    done = skytow("run", "scenarios/paper-far-online.toml", "--strategy", "online", "--latency-ms", "20",
                  "--out", str(tmp_path), "--run-id", "diverge", "--quiet")
    assert done.returncode == 4, done.stdout + done.stderr
    summary = json.loads((tmp_path / "diverge" / "summary.json").read_text())
    assert summary["status"] == "diverged" and summary["exit_status"] == 4
    online = summary["scenarios"][0]["strategies"]["online"]
    assert online["status"] == "diverged", online["status_reason"]
    row = next(line for line in done.stdout.splitlines() if line.startswith("paper-far-online"))
    assert row.split()[:3] == ["paper-far-online", "online", "diverged"]
    assert "diverged: paper-far-online online" in done.stderr
    assert (tmp_path / "diverge" / "paper-far-online" / "logs" / "online" / "zenoh-auth.txt").exists()


# -- 12: secure by default -----------------------------------------------------------------
def test_run_and_sweep_are_secure_unless_told_otherwise(monkeypatch):
    from skytow.cli.main import options_of, parser
    from skytow.orchestrator.runs import RunOptions, _secure
    from skytow.system.errors import UsageError

    monkeypatch.delenv("SKYTOW_SECURE", raising=False)
    assert _secure(options_of(RunOptions, parser().parse_args(["run"]))) is True
    assert _secure(options_of(RunOptions, parser().parse_args(["run", "--insecure"]))) is False
    monkeypatch.setenv("SKYTOW_SECURE", "0")
    assert _secure(options_of(RunOptions, parser().parse_args(["run"]))) is False
    assert _secure(options_of(RunOptions, parser().parse_args(["run", "--secure"]))) is True
    monkeypatch.setenv("SKYTOW_SECURE", "maybe")
    with pytest.raises(UsageError, match="SKYTOW_SECURE"):
        _secure(options_of(RunOptions, parser().parse_args(["run"])))
    assert parser().parse_args(["sweep", "--insecure"]).insecure is True


def test_credentials_come_from_the_services_own_file(tmp_path, monkeypatch):
    from skytow.transport.access import AccessConfigError, credentials_from_env

    for name in ("SKYTOW_ZENOH_USER", "SKYTOW_ZENOH_PASSWORD"):
        monkeypatch.delenv(name, raising=False)
    path = tmp_path / "plant.env"
    path.write_text("SKYTOW_ZENOH_USER=plant\nSKYTOW_ZENOH_PASSWORD=s3cret\n")
    monkeypatch.setenv("SKYTOW_ZENOH_CREDENTIALS_FILE", str(path))
    assert credentials_from_env() == ("plant", "s3cret")
    path.chmod(0o000)
    if os.geteuid() != 0:  # root reads it anyway
        with pytest.raises(AccessConfigError, match="cannot read"):
            credentials_from_env()
    monkeypatch.setenv("SKYTOW_ZENOH_CREDENTIALS_FILE", str(tmp_path / "none.env"))
    with pytest.raises(AccessConfigError, match="cannot read"):
        credentials_from_env()


def test_the_secrets_volume_gives_each_service_its_own_file(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("writing files for other users (chown) needs root, as the secrets service has in its container")
    from skytow.orchestrator.external import SERVICE_UIDS, write_compose_access

    write_compose_access(tmp_path, volume=True, owner=(1234, 1234))
    for name, uid in SERVICE_UIDS.items():
        stat = (tmp_path / f"{name}.env").stat()
        assert (stat.st_uid, stat.st_mode & 0o777) == (uid, 0o400), name
    assert (tmp_path / "orchestrator.env").stat().st_uid == 1234
    assert (tmp_path / "router").stat().st_mode & 0o777 == 0o700
    assert "/secrets/router/auth.txt" in (tmp_path / "router" / "zenoh-router.json5").read_text()
    passwords = (tmp_path / "router" / "auth.txt").read_text()
    write_compose_access(tmp_path, volume=True, owner=(1234, 1234))  # the next `up`: kept
    assert (tmp_path / "router" / "auth.txt").read_text() == passwords
    write_compose_access(tmp_path, volume=True, new_passwords=True)
    assert (tmp_path / "router" / "auth.txt").read_text() != passwords
