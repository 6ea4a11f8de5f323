"""Node processes that outlive a part (orchestrator.launch.NodePool, transport.pool): one
process per node kind serves part after part, and nothing of a part reaches the next.

- the same part run first and last in one pool gives the same trace bits, with another
  scenario and strategy (and a node killed mid-part) in between;
- a node killed in a part is reported in that part, and a fresh process serves the next;
- ``skytow run`` with no arguments starts six node processes for its four parts;
- a pooled node refuses a malformed command and serves on, and ends on the end of stdin."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest

from conftest import SCENARIOS
from faultkit import ROOT, bus_run
from skytow.system import build
from skytow.system import scenario as scenarios
from skytow.nodes.commands import pool_command
from skytow.orchestrator.launch import NodePool
from skytow.orchestrator.nodeset import LocalNodes
from skytow.transport.pool import PartError, parse_part

CLI_TIMEOUT_S = 240
POOL_TIMEOUT_S = 30


def _scenario(tmp_path, paper: str, *, mu: float, periods: int, network: dict | None = None):
    """A paper scenario with ``mu`` fixed (no estimate), written as JSON."""
    scenario = scenarios.with_overrides(scenarios.load(SCENARIOS / f"{paper}.toml"), {
        "control": {"mu": mu, "periods": periods}, "network": network or {}})
    path = tmp_path / f"{paper}-{periods}-{len(network or {})}.json"
    path.write_text(scenario.to_json())
    return scenario, path


def _impaired(tmp_path, periods: int = 25):
    """The far paper scenario with loss and latency, so the links' draws and the receivers'
    sequence state matter."""
    return _scenario(tmp_path, "paper-far-online", mu=1.983, periods=periods,
                     network={"latency_ms": 5.0, "loss": 0.2, "seed": 3})


def _part(tmp_path, pool, name: str, strategy: str, scenario, path, faults=()):
    bus, _ = bus_run(tmp_path / name, strategy, scenario=scenario, scenario_path=path, faults=faults,
                     gain_per_s=build.design_gain(scenario).gain_per_s, nodes=LocalNodes(pool))
    return bus.execute()


def _bits(result) -> tuple:
    """Every number of the trace, bit for bit (NaN where a command is missing)."""
    trace = result.trace

    def hexes(values):
        return [None if v is None else float(v).hex() for v in values]

    return (hexes(trace.error_norm), hexes(trace.gain_per_s), [hexes(q) for q in trace.q],
            [hexes(u) for u in trace.u])


def _pid_set(result) -> set[int]:
    return {pid for pids in result.pids.values() for pid in pids}


def test_the_same_part_first_or_last_gives_the_same_trace(tmp_path):
    far, far_path = _impaired(tmp_path)
    near, near_path = _scenario(tmp_path, "paper-near-online", mu=0.152, periods=20)
    with NodePool() as pool:
        first = _part(tmp_path, pool, "first", "online", far, far_path)
        between = _part(tmp_path, pool, "between", "offline", near, near_path)
        last = _part(tmp_path, pool, "last", "online", far, far_path)
        pids = _pid_set(first) | _pid_set(between) | _pid_set(last)
    assert not first.deaths and not between.deaths and not last.deaths
    assert len(pids) == 6, "one process per node kind served all three parts"
    assert _pid_set(between) <= _pid_set(first)
    assert _bits(last) == _bits(first)
    assert None in first.trace.gain_per_s, "the impaired link lost something: its draws were exercised"
    assert _bits(between) != _bits(first)


def test_a_node_killed_in_a_part_is_reported_there_and_replaced_for_the_next(tmp_path):
    far, far_path = _impaired(tmp_path, periods=20)
    with NodePool() as pool:
        clean = _part(tmp_path, pool, "clean", "offline", far, far_path)
        killed = _part(tmp_path, pool, "killed", "offline", far, far_path, faults=["kill:agent-2@0.05"])
        after = _part(tmp_path, pool, "after", "offline", far, far_path)
    assert not clean.deaths and not after.deaths
    assert [(d["node"], d["t_s"], d["exit_status"]) for d in killed.deaths] == [("agent-2", 0.05, -signal.SIGKILL)]
    assert after.pids["agent-2"] != killed.pids["agent-2"], "a fresh agent-2 served the next part"
    assert {name: pids for name, pids in after.pids.items() if name != "agent-2"} == \
        {name: pids for name, pids in clean.pids.items() if name != "agent-2"}
    assert _bits(after) == _bits(clean)
    assert _bits(killed) != _bits(clean)


def test_skytow_run_with_no_arguments_starts_six_node_processes(tmp_path):
    completed = subprocess.run([sys.executable, "-m", "skytow.cli.main", "run", "--out", str(tmp_path), "--json",
                                "--quiet"], capture_output=True, text=True, timeout=CLI_TIMEOUT_S, cwd=ROOT)
    assert completed.returncode == 0, completed.stderr[-3000:]
    summary = json.loads(completed.stdout)
    parts = [(part["scenario"], strategy, summary_) for part in summary["scenarios"]
             for strategy, summary_ in part["strategies"].items()]
    assert [(name, strategy) for name, strategy, _ in parts] == [
        ("paper-near-online", "offline"), ("paper-near-online", "online"),
        ("paper-far-online", "offline"), ("paper-far-online", "online")]
    pids = {name: {pid for *_, s in parts for pid in s["pids"].get(name, ())} for name in build.node_names("online")}
    assert {name: len(found) for name, found in pids.items()} == dict.fromkeys(build.node_names("online"), 1)
    for _, _, part in parts:
        assert part["status"] == "ok" and part["final_error"] < 1e-6


@pytest.mark.parametrize("line, message", [
    ("not json", "not JSON"),
    ("[1, 2]", "expected a JSON object, got list"),
    ('{"part": "x"}', "lacks scenario, strategy"),
])
def test_a_malformed_part_command_is_named(line, message):
    with pytest.raises(PartError, match=message):
        parse_part(line)


def test_a_pooled_node_refuses_a_bad_command_serves_on_and_ends_with_its_stdin(tmp_path):
    node = subprocess.Popen(pool_command("sensor"), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=ROOT)
    try:
        node.stdin.write(b"{not a command\n")
        node.stdin.flush()
        reply = json.loads(node.stdout.readline())
        assert reply["part"] is None and "not JSON" in reply["error"]
        assert node.poll() is None, "a bad command must not end the node"
        node.stdin.write(b'{"part": "p"}\n')
        node.stdin.flush()
        assert "lacks" in json.loads(node.stdout.readline())["error"]
        node.stdin.close()
        assert node.wait(timeout=POOL_TIMEOUT_S) == 0
        assert b"lacks scenario" in node.stderr.read()
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()


@pytest.mark.live  # its processes start inside bench.pool, out of the marker's sight
def test_the_bench_sweep_figure_states_its_goal_as_a_ratio(tmp_path):
    """The figure is measured, not asserted: its ratio is its value over its baseline, and
    ``met`` is that ratio against the goal (no time is asserted)."""
    from skytow.bench.pool import SWEEP_GOAL, sweep_cells

    figure = sweep_cells(tmp_path, cells=1, rounds=1)
    assert "error" not in figure.detail, figure.detail
    assert figure.value > 0 and figure.baseline > 0
    assert figure.ratio == pytest.approx(figure.value / figure.baseline)
    assert figure.goal == f">= {SWEEP_GOAL:g}x" and figure.met == (figure.ratio >= SWEEP_GOAL)
    assert len(figure.detail["pooled_s"]) == len(figure.detail["fresh_per_cell_s"]) == 1
