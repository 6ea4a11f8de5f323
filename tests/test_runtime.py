"""The distributed runtime with real processes: same numbers as the in-process loop,
determinism under impairment, wall time, process hygiene, and bad messages counted."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from skytow.system import build, scenario as scenarios, simulate
from skytow.transport.codec import SCHEMA_VERSION, encode, make_message
from skytow.transport.runner import NodeRunner, Scheduler

ROOT = Path(__file__).resolve().parent.parent
FAR = ROOT / "scenarios" / "paper-far-online.toml"
RUN_TIMEOUT_S = 240


def skytow(*args: str, timeout: float = RUN_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skytow.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def run_json(tmp_path: Path, *args: str) -> dict:
    result = skytow("run", str(FAR), "--out", str(tmp_path), "--json", *args)
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout)


def _untimed(counters: dict) -> dict:
    """A node's counters without its compute times and what is counted from them (the planner's
    ``missed_period``: a plan that took longer than T on a busy machine), the only parts that
    are not reproducible."""
    return counters | {"behaviour": {key: value for key, value in counters["behaviour"].items()
                                     if not key.startswith("compute_ms") and key != "missed_period"}}


def strategies(summary: dict) -> dict:
    (part,) = summary["scenarios"]
    return part["strategies"]


def test_multiprocess_run_equals_in_process_simulation(tmp_path):
    """Same law, same numbers: no impairment, sim time, to 1e-12 (in fact bit for bit)."""
    summary = run_json(tmp_path, "--periods", "20")
    scenario = scenarios.with_overrides(scenarios.load(FAR), {"control": {"periods": 20}})
    gain = summary["scenarios"][0]["offline_gain"]["gain_per_s"]
    assert gain == build.design_gain(scenario).gain_per_s
    for strategy, part in strategies(summary).items():
        trace, _ = simulate.simulate_sampled(scenario, strategy, gain)
        assert len(part["error_norm"]) == 21
        np.testing.assert_allclose(part["error_norm"], trace.error_norm, rtol=0, atol=1e-12)
        assert part["gain"] == trace.gain_per_s
    assert strategies(summary)["online"]["final_error"] < 1e-12 < strategies(summary)["offline"]["final_error"]


@pytest.mark.parametrize("strategy", ["offline", "online"])
@pytest.mark.parametrize("network", [
    {},
    {"latency_ms": 4.0, "jitter_ms": 3.0, "loss": 0.2, "duplicate": 0.1, "seed": 3},
    {"latency_ms": 12.0, "jitter_ms": 9.0, "jitter_dist": "exponential", "loss": 0.3, "loss_model": "gilbert-elliott"},
])
def test_a_lone_node_going_on_to_its_own_wake_ups_is_the_plain_schedule(strategy, network, monkeypatch):
    """The horizon of a lone grant saves round trips and changes nothing: same trace, same
    deliveries, same counters as granting every instant one by one."""
    scenario = scenarios.with_overrides(scenarios.load(FAR), {
        "control": {"periods": 40}, "network": network, "sensor": {"sampling_jitter_ms": 2.0, "seed": 5}})
    gain = build.design_gain(scenario).gain_per_s
    grants, next_grant = [], Scheduler.next_grant
    monkeypatch.setattr(Scheduler, "next_grant", lambda self, **kw: grants.append(1) or next_grant(self, **kw))
    fast, fast_runners = simulate.simulate_sampled(scenario, strategy, gain)
    fast_grants = len(grants)
    plain, plain_runners = simulate.simulate_sampled(scenario, strategy, gain, lone_horizon=False)
    assert fast_grants < len(grants) - fast_grants  # round trips saved
    assert fast.error_norm == plain.error_norm
    assert fast.q == plain.q and fast.t_s == plain.t_s
    np.testing.assert_array_equal(np.asarray(fast.u), np.asarray(plain.u))
    assert fast.deliveries == plain.deliveries
    for name, runner in fast_runners.items():
        assert _untimed(runner.counters()) == _untimed(plain_runners[name].counters()), name


@pytest.mark.parametrize("strategy", ["offline", "online"])
@pytest.mark.parametrize("network", [
    {},
    {"latency_ms": 4.0, "jitter_ms": 3.0, "loss": 0.2, "duplicate": 0.1, "seed": 3},
    {"loss": 0.5, "loss_model": "gilbert-elliott", "ge_burst_len": 6.0, "seed": 11},
])
def test_holding_a_node_back_for_what_is_still_coming_at_its_instant_changes_nothing(strategy, network, monkeypatch):
    """The same-instant graph grants each agent the measurement and the planner's command in
    one step instead of two: same trace, deliveries and counters, fewer node grants."""
    scenario = scenarios.with_overrides(scenarios.load(FAR), {
        "control": {"periods": 40}, "network": network, "sensor": {"sampling_jitter_ms": 2.0, "seed": 5}})
    gain = build.design_gain(scenario).gain_per_s
    node_grants, next_grant = [], Scheduler.next_grant

    def counting(self, **kw):
        grant = next_grant(self, **kw)
        node_grants.append(0 if grant is None else len(grant.work))
        return grant

    monkeypatch.setattr(Scheduler, "next_grant", counting)
    graph, graph_runners = simulate.simulate_sampled(scenario, strategy, gain)
    with_graph = sum(node_grants)
    node_grants.clear()
    flat, flat_runners = simulate.simulate_sampled(scenario, strategy, gain, same_instant_graph=False)
    if strategy == "online" and not network.get("latency_ms"):
        assert with_graph < sum(node_grants)  # zero delay: the agents' measurement-only steps are gone
    assert with_graph <= sum(node_grants)
    assert graph.error_norm == flat.error_norm and graph.q == flat.q and graph.t_s == flat.t_s
    np.testing.assert_array_equal(np.asarray(graph.u), np.asarray(flat.u))
    assert graph.deliveries == flat.deliveries
    for name, runner in graph_runners.items():
        assert _untimed(runner.counters()) == _untimed(flat_runners[name].counters()), name


def test_the_same_instant_graph_holds_back_what_may_still_be_fed_and_never_deadlocks():
    subscriptions = {"sensor": ["truth"], "planner": ["measurement"], "agent": ["measurement", "gain"],
                     "plant": ["command"]}
    publications = {"sensor": ["measurement"], "planner": ["gain"], "agent": ["command"], "plant": ["truth"]}
    reactions = {node: {stream: publications[node] for stream in streams} for node, streams in subscriptions.items()}
    # The plant answers no command at the same instant: without that, all four form a cycle.
    scheduler = Scheduler(subscriptions, end_s=1.0, publications=publications,
                          reactions=reactions | {"plant": {"command": []}})
    first = scheduler.next_grant()  # all woken at t = 0, each may send anything: they feed
    assert set(first.work) == set(subscriptions)  # each other, so all go at once
    for node in ("agent", "planner"):
        scheduler.done(node, [], None)
    scheduler.done("plant", [], 0.5)
    scheduler.done("sensor", [("measurement", "sensor", 0, 0.0)], None)
    planner = scheduler.next_grant()
    assert set(planner.work) == {"planner"} and planner.until_s == 0.0  # the agent waits at t = 0
    scheduler.done("planner", [("gain", "planner", 0, 0.0)], None)
    agent = scheduler.next_grant()
    assert (agent.t_s, agent.work) == (0.0, {"agent": (("gain", "planner", 0, 0.0), ("measurement", "sensor", 0, 0.0))})
    scheduler.done("agent", [("command", "agent", 0, 0.0)], None)
    assert scheduler.next_grant().work == {"plant": (("command", "agent", 0, 0.0),)}
    # Where the due nodes may all feed each other, they are granted together, as without the graph.
    cycle = Scheduler({"a": ["x"], "b": ["y"]}, end_s=1.0, publications={"a": ["y"], "b": ["x"]},
                      reactions={"a": {"x": ["y"]}, "b": {"y": ["x"]}})
    assert set(cycle.next_grant().work) == {"a", "b"}
    with pytest.raises(ValueError, match="together"):
        Scheduler(subscriptions, end_s=1.0, publications=publications)
    # A node the graph does not know (added later, no reactions given) may feed anyone: the
    # known node that it may feed waits for it.
    unknown = Scheduler({"a": ["x"]}, end_s=1.0, publications={"a": []}, reactions={"a": {"x": []}})
    unknown.add("b", ["y"], at_s=0.0)
    assert set(unknown.next_grant().work) == {"b"}
    unknown.done("b", [], None)
    assert set(unknown.next_grant().work) == {"a"}


def test_lone_grants_carry_a_horizon_that_stops_before_anything_else():
    scheduler = Scheduler({"plant": ["command"], "sensor": ["truth"]}, end_s=1.0)
    first = scheduler.next_grant()
    assert set(first.work) == {"plant", "sensor"} and first.until_s is None  # two nodes: no horizon
    scheduler.done("plant", [], 0.1)
    scheduler.done("sensor", [("truth", "plant", 0, 0.25)], None)
    lone = scheduler.next_grant(limit_s=0.5)
    assert (lone.t_s, set(lone.work), lone.until_s) == (0.1, {"plant"}, 0.25)  # the message to the sensor
    scheduler.done("plant", [], 0.3)
    assert scheduler.next_grant(limit_s=0.2).until_s == 0.2  # a fault comes first
    scheduler.done("sensor", [], None)
    last = scheduler.next_grant()
    assert (set(last.work), last.until_s) == ({"plant"}, math.nextafter(1.0, math.inf))  # up to the end, inclusive


def test_same_seed_same_trace_other_seed_other_realisation(tmp_path):
    impaired = ("--strategy", "offline", "--periods", "25", "--loss", "0.2", "--latency-ms", "5", "--jitter-ms", "2")
    first = strategies(run_json(tmp_path / "a", *impaired, "--seed", "7"))["offline"]
    again = strategies(run_json(tmp_path / "b", *impaired, "--seed", "7"))["offline"]
    other = strategies(run_json(tmp_path / "c", *impaired, "--seed", "8"))["offline"]
    assert first["error_norm"] == again["error_norm"]  # bit-identical, not merely close
    assert first["samples"] == again["samples"]
    assert first["samples"]["lost"] > 0
    assert other["error_norm"] != first["error_norm"]
    assert (other["samples"]["lost"], other["error_norm"]) != (first["samples"]["lost"], first["error_norm"])
    trace_a = (tmp_path / "a").glob("*/paper-far-online/trace-offline.csv")
    trace_b = (tmp_path / "b").glob("*/paper-far-online/trace-offline.csv")
    assert next(trace_a).read_text() == next(trace_b).read_text()


def test_wall_clock_run_reports_latency_and_missed_periods(tmp_path):
    part = strategies(run_json(tmp_path, "--clock", "wall", "--strategy", "offline", "--periods", "40"))["offline"]
    wall = part["wall"]
    latency = wall["one_way_latency_ms"]
    assert latency["count"] > 40 * 3
    assert 0 < latency["p50"] <= latency["p99"] < 1000
    assert isinstance(wall["missed_periods"], int)  # its value: the next test, by hand
    assert wall["loop_delay_ms"]["p50"] > 0
    assert len(part["error_norm"]) == 41
    assert part["final_error"] < part["error_norm"][0]


def test_missed_periods_of_a_wall_run_is_the_hand_count_of_its_loop_delays(tmp_path):
    """A period h < N closed when every robot had sample h's command applied less than T after
    t_h: counted here from the plant's own record of each applied command."""
    from faultkit import bus_run, scenario_file
    from skytow.results import report

    scenario, path = scenario_file(tmp_path, periods=40, clock="wall")
    bus, _ = bus_run(tmp_path, scenario=scenario, scenario_path=path)
    result = bus.execute()
    delays = result.counters["plant"]["behaviour"]["loop_delay_s"]
    assert len(delays) == 3 and any(delays)  # how many arrive in time depends on the machine's load
    closed = set(range(40))
    for robot in delays:
        closed &= {int(h) for h, delay in robot if delay < 0.01}
    summary = report.strategy_summary(result, period_s=0.01, periods=40, clock="wall")
    assert summary["wall"]["missed_periods"] == 40 - len(closed)


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT])
def test_stopping_the_orchestrator_mid_run_leaves_no_node(tmp_path, stop_signal):
    orchestrator = subprocess.Popen(
        [sys.executable, "-m", "skytow.cli.main", "run", str(FAR), "--clock", "wall", "--periods", "2000",
         "--strategy", "offline", "--out", str(tmp_path), "--quiet"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    nodes: list[int] = []
    try:
        deadline = time.monotonic() + 90
        while len(nodes) < 5 and time.monotonic() < deadline:
            nodes = _children(orchestrator.pid)
            time.sleep(0.2)
        assert len(nodes) == 5, "the five node processes never started"
        time.sleep(2.0)  # mid-run: the nodes are up and the clock is running
        orchestrator.send_signal(stop_signal)
        _, stderr = orchestrator.communicate(timeout=30)
        assert orchestrator.returncode != 0
        assert "stopped by a signal" in stderr
        deadline = time.monotonic() + 10
        while any(_alive(pid) for pid in nodes) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [pid for pid in nodes if _alive(pid)]
    finally:
        if orchestrator.poll() is None:
            orchestrator.kill()
            orchestrator.wait()
        for pid in nodes:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    summary = json.loads(next(tmp_path.glob("*/summary.json")).read_text())
    assert summary["status"] == "failed"


# -- bad messages: rejected with a reason, counted, never applied ---------------------------
def _agent_runner(strategy: str = "offline") -> NodeRunner:
    scenario = scenarios.load(FAR)
    return build.runner("agent-1", scenario, strategy, 25.0)


def _measurement(**changes) -> dict:
    wire = {"v": SCHEMA_VERSION, "kind": "measurement", "sender": "sensor", "seq": 0, "t_s": 0.0,
            "deliver_s": 0.0, "h": 0, "t_sample_s": 0.0, "q": [1.3, 1.3, 1.3, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]}
    wire.update(changes)
    return wire


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1 not msgpack", "malformed"),
    (msgpack.packb(_measurement(v=1)), "version"),
    (msgpack.packb(_measurement(q=[1.0] * 8)), "shape"),
    (msgpack.packb(_measurement(q=[math.nan] + [1.0] * 8)), "non_finite"),
    (msgpack.packb(_measurement(q=[math.inf] + [1.0] * 8)), "non_finite"),
    (msgpack.packb(_measurement(h=-1)), "range"),
    (msgpack.packb(_measurement(sender="intruder")), "sender"),
])
def test_a_bad_measurement_is_rejected_counted_and_never_applied(payload, reason):
    runner = _agent_runner()
    assert runner.receive("measurement", payload) is None
    assert runner.rejects.as_dict() == {reason: 1}
    assert runner.inbox == {}
    assert runner.step(0.0, []) == []


def test_stale_and_repeated_sequence_numbers_are_rejected_at_apply_time():
    runner = _agent_runner()
    fresh = [make_message("measurement", sender="sensor", seq=seq, t_s=0.01 * seq, deliver_s=0.01 * seq,
                          body={"h": seq, "t_sample_s": 0.01 * seq, "q": _measurement()["q"]}) for seq in range(3)]
    keys = [runner.receive("measurement", encode(message)) for message in fresh]
    assert runner.receive("measurement", encode(fresh[1])) is None  # the same copy again: a replay
    assert runner.rejects.as_dict() == {"duplicate": 1}
    sent = runner.step(0.02, [keys[2]])
    assert len(sent) == 1  # the newest measurement drives one command
    sent = runner.step(0.02, [keys[0], keys[1]])  # older ones come late: stale
    assert sent == []
    assert runner.rejects.as_dict() == {"duplicate": 1, "stale": 2}
    assert runner.counters()["rejected"] == {"duplicate": 1, "stale": 2}
