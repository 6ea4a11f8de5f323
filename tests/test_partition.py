"""A real network partition: the sensor in a Linux network namespace of its own, joined to the
orchestrator's namespace by a veth pair; the link is cut mid-run (``ip link set ... down``)
and restored. While it is down the robots stop (on the plant's truth); once it is back the
run resumes and converges. Wall time: real processes, a real link, real time.

Both ends live in namespaces this test creates (nothing leaves them); it skips, saying why,
where it may not create them (not root, no ``ip``, no netns support)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from faultkit import PERIOD_S, ROOT

HUB_ADDRESS, SENSOR_ADDRESS, PREFIX = "10.213.47.1", "10.213.47.2", "30"
PORT = 7447
CUT_AT_SAMPLE = 10
DOWN_S = 1.0
PERIODS = 300
BALL_RADIUS = 0.5
DRIVER_TIMEOUT_S = 150


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


@pytest.fixture
def namespaces():
    """``(hub, sensor, hub_veth)``: two fresh namespaces and the veth between them; removed after."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add); run as root to test the partition")
    if shutil.which("ip") is None:
        pytest.skip("the 'ip' command (iproute2) is not installed")
    tag = f"{os.getpid() % 100000}"
    hub, sensor, hub_veth, sensor_veth = f"sk-hub-{tag}", f"sk-sen-{tag}", f"skh{tag}", f"sks{tag}"
    made = []
    try:
        for name in (hub, sensor):
            result = ip("netns", "add", name, check=False)
            if result.returncode != 0:
                pytest.skip(f"cannot create a network namespace here: {result.stderr.strip()}")
            made.append(name)
        ip("link", "add", hub_veth, "type", "veth", "peer", "name", sensor_veth)
        ip("link", "set", hub_veth, "netns", hub)
        ip("link", "set", sensor_veth, "netns", sensor)
        for name, veth, address in ((hub, hub_veth, HUB_ADDRESS), (sensor, sensor_veth, SENSOR_ADDRESS)):
            ip("-n", name, "addr", "add", f"{address}/{PREFIX}", "dev", veth)
            ip("-n", name, "link", "set", veth, "up")
            ip("-n", name, "link", "set", "lo", "up")
        yield hub, sensor, hub_veth
    finally:
        for name in made:
            ip("netns", "del", name, check=False)


DRIVER = textwrap.dedent('''
    import json, subprocess, sys, threading, time
    sys.path.insert(0, {tests!r})
    from pathlib import Path
    from faultkit import applied_s, bus_run, scenario_file
    from skytow.orchestrator.run import LocalNodes, Placement
    hub, sensor, veth, out = {hub!r}, {sensor!r}, {veth!r}, Path({out!r})
    endpoint = "tcp/{address}:{port}"
    scenario, path = scenario_file(out, periods={periods}, clock="wall")
    # The sensor placed as a user would place it: in its namespace, connected over the veth.
    nodes = LocalNodes(extra_listen=[endpoint],
                       placement={{"sensor": Placement(wrapper=("ip", "netns", "exec", sensor), connect=endpoint)}})
    bus, tap = bus_run(out, scenario=scenario, scenario_path=path, nodes=nodes)
    marks = {{}}

    def partition():
        deadline = time.monotonic() + 90
        while len(tap.truth) <= {cut} and time.monotonic() < deadline:
            time.sleep(0.002)
        # Marked on the nodes' own clock, not by the last truth the orchestrator saw (it lags
        # under load): the instants below are all the plant's.
        subprocess.run(["ip", "-n", hub, "link", "set", veth, "down"], check=True)
        marks["cut_s"] = time.time() - bus.driver.t0_unix_s
        time.sleep({down})
        marks["restore_s"] = time.time() - bus.driver.t0_unix_s
        subprocess.run(["ip", "-n", hub, "link", "set", veth, "up"], check=True)

    threading.Thread(target=partition, daemon=True).start()
    result = bus.execute()
    samples = [[t, [float(x) for x in u]] for t, _, u in tap.samples()]
    applied = [[t for _, t in applied_s(result, robot)] for robot in (1, 2, 3)]
    behaviours = {{node: c.get("behaviour") for node, c in result.counters.items()}}
    print(json.dumps({{"marks": marks, "gain_per_s": bus.gain_per_s, "samples": samples, "applied": applied, "error_norm": result.trace.error_norm,
                      "behaviours": behaviours, "events": result.trace.events,
                      "deaths": result.deaths, "pids": result.pids, "measurements": tap.measurements}}))
''')


def test_partition_stops_the_robots_and_the_run_resumes(namespaces, tmp_path):
    hub, sensor, veth = namespaces
    driver = DRIVER.format(tests=str(ROOT / "tests"), hub=hub, sensor=sensor, veth=veth, out=str(tmp_path),
                           address=HUB_ADDRESS, port=PORT, periods=PERIODS, cut=CUT_AT_SAMPLE, down=DOWN_S)
    completed = subprocess.run(["ip", "netns", "exec", hub, sys.executable, "-c", driver], capture_output=True,
                               text=True, timeout=DRIVER_TIMEOUT_S, cwd=ROOT)
    assert completed.returncode == 0, completed.stderr[-3000:]
    report = json.loads(completed.stdout.strip().splitlines()[-1])
    (tmp_path / "report.json").write_text(json.dumps(report))
    cut_s, restore_s = report["marks"]["cut_s"], report["marks"]["restore_s"]
    assert report["deaths"] == [], "a 1 s partition is no death (the Zenoh lease is longer)"
    # While the link is down the robots stop: within two periods of the last command the plant
    # applied before the restore (the answers to what was in flight at the cut), until the
    # restore; all on the plant's own clock, so the machine's load moves none of it (timed
    # from the orchestrator's last truth sample, which lags under load, it did).
    last_applied = max(t for robot in report["applied"] for t in robot if t < restore_s)
    assert last_applied < restore_s - 0.5, "the answers to what was in flight at the cut took half the partition"
    down = [(t, u) for t, u in report["samples"] if last_applied + 2 * PERIOD_S <= t <= restore_s]
    moving = [round(t - cut_s, 4) for t, u in down if any(u)]
    assert len(down) > 40 and not moving, f"robots moving at these times after the cut (s): {moving[:20]}"
    moving_after = [t for t, u in report["samples"] if t > restore_s and any(u)]
    assert moving_after, "the robots never moved again after the link came back"
    errors = report["error_norm"]
    error_at_cut = errors[CUT_AT_SAMPLE]
    assert error_at_cut > 1e-2
    # The backlog queued in TCP during the cut arrives as a burst of old samples, acted on as
    # if fresh: a transient (measured up to |e| ~ 0.25), which stays inside the ball.
    assert max(errors) <= errors[0] and max(errors) < BALL_RADIUS
    # Converges: how fast is the load's, not the code's. In wall time with commands applied on
    # arrival, a loaded machine delays the loop by several periods and its measurements come in
    # bursts whose commands supersede each other at once: with two busy processes on both cores
    # the delayed offline loop fell 0.94 per sample instead of 0.75 and ended at 3.2e-6; at a
    # load average of 15 to 18 the loop delay after the restore was 58 ms at p50 (119 ms at
    # most), beyond the agents' max_age (5 periods), so most measurements were dropped as too
    # old and |e| went from 0.368 to 0.184 only. So: the run resumes and |e| falls (by a tenth
    # of its largest value after the restore at least), whatever the load; and where every
    # command after the restore applied within a period of its sample (the paper's setting,
    # an idle machine), to 1e-6. Both on the plant's own records (issue 28).
    after = errors[int(restore_s / PERIOD_S) + 1:]
    assert errors[-1] < 0.9 * max(after), f"|e| after the restore: {max(after):.3g} at most, {errors[-1]:.3g} at the end"
    delays = [delay for robot in report["behaviours"]["plant"]["loop_delay_s"] for h, delay in robot
              if h * PERIOD_S > restore_s]
    if max(delays) < PERIOD_S:
        assert errors[-1] < 1e-6, f"|e| {errors[-1]:.3g} with every loop delay after the restore within a period"
    for pids in report["pids"].values():
        for pid in pids:
            assert not os.path.exists(f"/proc/{pid}")
