"""Process faults with real processes: kill -9 of an agent, the sensor, the plant, the planner
mid-run; the survivors go on, silent inputs stop the robots within two periods (seen on the
plant's truth), the orchestrator names the dead and when, ends failed, leaves no process; a
restarted agent rejoins; a dead planner falls back to the offline gain (unless turned off).

Sim time where a fault must fall at a chosen instant (the clock waits while it takes effect,
so the run is reproducible); wall time for a kill from outside, as a real crash comes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from faultkit import PERIOD_S, ROOT, applied_s, assert_no_process_left, bus_run, last_moving_s, scenario_file

TWO_PERIODS_S = 2 * PERIOD_S
CONVERGED = 1e-6
CLI_TIMEOUT_S = 120
KILL_WAIT_S = 60.0


def test_killed_agent_its_robot_stops_the_others_go_on(tmp_path):
    scenario, path = scenario_file(tmp_path, periods=30)
    bus, tap = bus_run(tmp_path, scenario=scenario, scenario_path=path, faults=["kill:agent-1@0.1"])
    result = bus.execute()
    samples = tap.samples()
    assert [(d["node"], d["t_s"], d["exit_status"]) for d in result.deaths] == [("agent-1", 0.1, -signal.SIGKILL)]
    assert any("node agent-1 died at t = 0.1000 s" in e["text"] for e in result.events)
    assert last_moving_s(samples, 1) <= 0.1 + TWO_PERIODS_S
    for robot in (2, 3):  # survivors keep steering their robots to the end
        assert last_moving_s(samples, robot) >= samples[-1][0] - PERIOD_S
    assert result.counters["agent-2"]["behaviour"]["commands"] == 31
    assert "agent-1" not in result.counters  # dead: no final counters
    assert_no_process_left(result)


def test_sensor_killed_from_outside_every_robot_stops_within_two_periods(tmp_path):
    scenario, path = scenario_file(tmp_path, periods=80, clock="wall")
    bus, tap = bus_run(tmp_path, scenario=scenario, scenario_path=path)
    killed: dict[str, int] = {}

    def killer() -> None:
        deadline = time.monotonic() + KILL_WAIT_S
        while time.monotonic() < deadline and len(tap.truth) < 15:
            time.sleep(0.005)
        if bus.group is not None and "sensor" in bus.group.processes:
            killed["pid"] = bus.group.processes["sensor"].pid
            os.kill(killed["pid"], signal.SIGKILL)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    result = bus.execute()
    thread.join(timeout=5)
    assert killed, "the sensor was never killed"
    (death,) = result.deaths
    assert death["node"] == "sensor" and death["clock"] == "wall" and death["exit_status"] == -signal.SIGKILL
    samples = tap.samples()
    last_input = max(tap.measurements)
    assert samples[-1][0] > last_input + 5 * PERIOD_S, "the plant must outlive the sensor"
    # Timed on the plant's own clock (issue 28): the last command each robot had was the answer
    # to the last measurement, and the robot stopped within two periods of applying it (its
    # hold, and a sample's granularity), however late the loaded processes handled it (timed
    # from the measurement's instant, the bound measured the machine's load).
    last_h = round(last_input / PERIOD_S)
    for robot in (1, 2, 3):
        applied = applied_s(result, robot)
        assert applied and max(h for h, _ in applied) <= last_h
        # None: it never moved at a sample (a command handed over after its hold moves nothing).
        assert (last_moving_s(samples, robot) or 0.0) <= max(t for _, t in applied) + TWO_PERIODS_S
    assert_no_process_left(result)


def test_killed_plant_agents_stop_their_robots_by_watchdog(tmp_path):
    scenario, path = scenario_file(tmp_path, periods=30)
    bus, tap = bus_run(tmp_path, scenario=scenario, scenario_path=path, faults=["kill:plant@0.1"])
    result = bus.execute()
    assert [d["node"] for d in result.deaths] == ["plant"]
    last_input = max(tap.measurements)
    for robot in (1, 2, 3):
        t_s, u, gain = tap.commands[robot][-1]
        assert not np.any(u) and gain == 0.0, "the last command must be the watchdog's stop"
        assert t_s <= last_input + TWO_PERIODS_S
        assert result.counters[f"agent-{robot}"]["behaviour"]["watchdog_stops"] == 1
    assert_no_process_left(result)


def test_killed_planner_agents_fall_back_to_the_offline_gain_and_converge(tmp_path):
    scenario, path = scenario_file(tmp_path, periods=60)
    bus, tap = bus_run(tmp_path, "online", scenario=scenario, scenario_path=path, faults=["kill:planner@0.005"])
    result = bus.execute()
    assert [d["node"] for d in result.deaths] == ["planner"]
    assert all(result.counters[f"agent-{i}"]["behaviour"]["fallback_commands"] > 40 for i in (1, 2, 3))
    assert any("falling back to the offline gain" in e["text"] for e in result.events)
    assert result.trace.error_norm[-1] < CONVERGED
    offline_gain = build_gain(scenario)
    assert {gain for _, _, gain in tap.commands[1][5:]} == {offline_gain}
    assert_no_process_left(result)


def test_killed_planner_without_fallback_robots_stop(tmp_path):
    scenario, path = scenario_file(tmp_path, periods=30, fallback=False)
    bus, tap = bus_run(tmp_path, "online", scenario=scenario, scenario_path=path, faults=["kill:planner@0.005"])
    result = bus.execute()
    assert [d["node"] for d in result.deaths] == ["planner"]
    samples = tap.samples()
    last_plan = max(t for robot in (1, 2, 3) for t, _, gain in tap.commands[robot] if gain > 0)
    for robot in (1, 2, 3):
        # None: the one plan's step was over before the next truth instant.
        assert (last_moving_s(samples, robot) or 0.0) <= last_plan + TWO_PERIODS_S
        assert all(not np.any(u) for t, u, _ in tap.commands[robot] if t > last_plan)
        assert result.counters[f"agent-{robot}"]["behaviour"]["fallback_commands"] == 0
    assert result.trace.error_norm[-1] > CONVERGED  # stopped short of the reference
    assert_no_process_left(result)


def test_restarted_agent_rejoins_and_the_run_converges_but_ends_failed(tmp_path):
    """Through the command line: exit status 3, the death and the rejoin in summary.json."""
    _, path = scenario_file(tmp_path, periods=60)
    completed = subprocess.run(
        [sys.executable, "-m", "skytow.cli.main", "run", str(path), "--strategy", "offline", "--out", str(tmp_path),
         "--json", "--quiet", "--fault", "kill:agent-2@0.05", "--fault", "restart:agent-2@0.08"],
        capture_output=True, text=True, timeout=CLI_TIMEOUT_S, cwd=ROOT)
    assert completed.returncode == 3, completed.stderr[-2000:]
    assert "node(s) died: agent-2 at t = 0.0500 s" in completed.stderr
    summary = json.loads(completed.stdout)
    assert summary["status"] == "failed" and [d["node"] for d in summary["deaths"]] == ["agent-2"]
    offline = summary["scenarios"][0]["strategies"]["offline"]
    assert offline["rejoins"] == [{"node": "agent-2", "t_s": 0.08, "incarnation": 1}]
    assert len(offline["pids"]["agent-2"]) == 2
    # The new incarnation numbers from 0 again and the plant takes every one of its commands.
    assert offline["rejected"] == {}
    assert offline["agents"]["agent-2"]["commands"] == 53
    assert offline["final_error"] < CONVERGED
    for pids in offline["pids"].values():
        for pid in pids:
            assert not os.path.exists(f"/proc/{pid}") or b"nodes.main" not in open(f"/proc/{pid}/cmdline", "rb").read()


def build_gain(scenario) -> float:
    from skytow.system import build

    return build.design_gain(scenario).gain_per_s


class _Process:
    def __init__(self, pid: int):
        self.pid, self.returncode = pid, None

    def poll(self):
        return self.returncode


class _Group:
    def __init__(self, names):
        self.processes = {name: _Process(1000 + i) for i, name in enumerate(names)}

    def exited(self):
        return {name: p.returncode for name, p in self.processes.items() if p.returncode is not None}


class _Watcher:
    def __init__(self, keys):
        self.keys = set(keys)

    def alive(self):
        return set(self.keys)


def test_a_death_seen_by_its_token_before_its_process_is_reaped_gets_its_exit_status(tmp_path, monkeypatch):
    """A SIGKILLed process's sockets close before it is a zombie, so the orchestrator may see
    its liveliness token go before its exit: the death is recorded then, and its exit status
    filled in when the process is reaped within the wait; a process still alive past the
    wait (a node cut off, not killed) leaves it unknown."""
    from skytow.orchestrator import membership as membership_module

    bus, _ = bus_run(tmp_path)
    group = _Group(bus.nodes)
    watcher = _Watcher(bus.membership.alive_key(name) for name in bus.nodes)
    assert bus.membership.watch(watcher, group, 0.10) == ([], [])
    watcher.keys.discard(bus.membership.alive_key("sensor"))
    assert bus.membership.watch(watcher, group, 0.11) == (["sensor"], [])
    assert bus.membership.deaths == [{"node": "sensor", "t_s": 0.11, "clock": "sim", "exit_status": None}]
    bus.membership.watch(watcher, group, 0.12)
    assert bus.membership.deaths[0]["exit_status"] is None  # not reaped yet
    group.processes["sensor"].returncode = -signal.SIGKILL
    bus.membership.watch(watcher, group, 0.13)
    assert bus.membership.deaths == [{"node": "sensor", "t_s": 0.11, "clock": "sim", "exit_status": -signal.SIGKILL}]
    # The death's event says the status too, as a death reaped at once does (issue 28).
    (said,) = [e["text"] for e in bus.events if e["text"].startswith("node sensor died")]
    assert said == (f"node sensor died at t = 0.1100 s (sim time, exit status {-signal.SIGKILL}); "
                    "the others go on, the run will end failed")
    # Past the wait: the process that exits later is not this death's.
    monkeypatch.setattr(membership_module, "UNREAPED_WAIT_S", -1.0)
    watcher.keys.discard(bus.membership.alive_key("agent-1"))
    assert bus.membership.watch(watcher, group, 0.14) == (["agent-1"], [])
    group.processes["agent-1"].returncode = 0
    bus.membership.watch(watcher, group, 0.15)
    assert bus.membership.deaths[1] == {"node": "agent-1", "t_s": 0.14, "clock": "sim", "exit_status": None}
