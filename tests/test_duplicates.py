"""Duplicated messages: the link's copies, the runner's keys, the clock, and whole runs.

With no jitter both copies of a duplicated message have the same delay, hence the same
message key ``(stream, sender, seq, deliver_s)``: the receiver must refuse the second copy as
a duplicate and count it, and a grant that lists the key once per copy sent must apply it
once. Before this was mended, the second ``inbox.pop`` raised ``KeyError`` and every agent
died at the first duplicated measurement.

The expectations are independent of the code under test: with equal delays a second copy
carries nothing new, so a run with duplication must equal the same run without it, bit for
bit; the counts are hand counts (every copy sent, every copy refused).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skytow.system import build, scenario as scenarios, simulate
from skytow.transport.codec import encode, make_message
from skytow.transport.link import LinkModel, LinkSpec
from skytow.transport.runner import NodeRunner, Scheduler

ROOT = Path(__file__).resolve().parent.parent
FAR = ROOT / "scenarios" / "paper-far-online.toml"
Q = [1.3, 1.3, 1.3, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]
N_DRAWS = 20_000


def measurement(seq: int, deliver_s: float) -> bytes:
    return encode(make_message("measurement", sender="sensor", seq=seq, t_s=0.01 * seq, deliver_s=deliver_s,
                               body={"h": seq, "t_sample_s": 0.01 * seq, "q": Q}))


# -- the link: two copies, two independent delays ------------------------------------------
def test_the_two_copies_of_a_message_draw_independent_delays():
    """With jitter the copies' delays are two independent uniforms on [latency - j, latency + j]:
    never equal, uncorrelated (|r| < 0.1, about 4.5 sigma for 20000 pairs), each with the
    uniform's mean and spread."""
    model = LinkModel(LinkSpec(latency_s=0.02, jitter_s=0.01, duplicate=1.0), 4, "measurement")
    pairs = np.array([model.draw(seq).delays_s for seq in range(N_DRAWS)])
    assert pairs.shape == (N_DRAWS, 2)
    assert np.all(pairs[:, 0] != pairs[:, 1])
    assert abs(np.corrcoef(pairs[:, 0], pairs[:, 1])[0, 1]) < 0.1
    for copy in pairs.T:
        assert abs(copy.mean() - 0.02) < 2e-4  # std of the mean 0.01/sqrt(3)/sqrt(20000) = 4e-5
        assert abs(copy.std() - 0.01 / np.sqrt(3)) < 2e-4
        assert 0.01 <= copy.min() and copy.max() <= 0.03


def test_without_jitter_both_copies_have_the_latency():
    model = LinkModel(LinkSpec(latency_s=0.004, duplicate=1.0), 0, "measurement")
    assert {model.draw(seq).delays_s for seq in range(100)} == {(0.004, 0.004)}


@pytest.mark.parametrize("loss, duplicate", [(0.2, 0.1), (0.5, 0.3), (0.05, 0.9)])
def test_the_duplication_rate_under_loss_is_the_duplicate_probability_of_what_is_delivered(loss, duplicate):
    """Loss and duplication are independent: ``loss`` of the messages are lost, and
    ``duplicate`` of the delivered ones arrive twice. Tolerances: 5 binomial sigmas."""
    realisation = [LinkModel(LinkSpec(latency_s=0.01, loss=loss, duplicate=duplicate), 8, "m").draw(seq)
                   for seq in range(N_DRAWS)]
    delivered = [d for d in realisation if not d.lost]
    lost_rate = 1 - len(delivered) / N_DRAWS
    duplicated_rate = sum(d.duplicated for d in delivered) / len(delivered)
    assert abs(lost_rate - loss) < 5 * np.sqrt(loss * (1 - loss) / N_DRAWS)
    assert abs(duplicated_rate - duplicate) < 5 * np.sqrt(duplicate * (1 - duplicate) / len(delivered))


# -- the runner: one key for two copies ---------------------------------------------------
def agent_runner() -> NodeRunner:
    return build.runner("agent-1", scenarios.load(FAR), "offline", 25.0)


def test_a_second_copy_with_the_same_key_is_refused_as_a_duplicate_and_the_key_applied_once():
    runner = agent_runner()
    data = measurement(0, 0.004)
    key = runner.receive("measurement", data)
    assert key == ("measurement", "sensor", 0, 0.004)
    assert runner.receive("measurement", data) is None  # the second copy of the same message
    assert runner.rejects.as_dict() == {"duplicate": 1}
    assert runner.has_all([key, key])
    sent = runner.step(0.004, [key, key])  # the clock lists the key once per copy sent
    assert [copy.stream for copy in sent] == ["command/robot/1"]
    assert runner.applied == 1 and runner.inbox == {}
    assert runner.counters()["rejected"] == {"duplicate": 1}


def test_a_refused_key_listed_twice_is_skipped_twice_without_a_crash():
    runner = agent_runner()
    newer = runner.receive("measurement", measurement(1, 0.014))
    runner.step(0.014, [newer])
    stale = measurement(0, 0.014)
    assert runner.receive("measurement", stale) is None  # older than what was applied: stale
    assert runner.receive("measurement", stale) is None  # and its second copy: a duplicate
    key = ("measurement", "sensor", 0, 0.014)
    assert runner.step(0.014, [key, key]) == []
    assert runner.rejects.as_dict() == {"stale": 1, "duplicate": 1}


def test_the_sender_puts_both_copies_on_the_bus_and_counts_one_duplicate_per_message():
    """duplicate = 1 and no loss: every message goes out twice (hand count: sent copies =
    2 x messages, duplicated = messages), also when both copies share one key."""
    scenario = scenarios.with_overrides(scenarios.load(FAR), {"network": {"latency_ms": 4.0, "duplicate": 1.0}})
    sensor = build.runner("sensor", scenario, "offline", 25.0)
    truth = encode(make_message("truth", sender="plant", seq=0, t_s=0.0, deliver_s=0.0,
                                body={"h": 0, "q": Q, "p": [0.0] * 9, "u": [0.0] * 9}))
    copies = sensor.step(0.0, [sensor.receive("truth", truth)])
    assert len(copies) == 2 and copies[0].key == copies[1].key == ("measurement", "sensor", 0, 0.004)
    links = sensor.counters()["links"]["measurement"]
    assert (links["sent"], links["lost"], links["duplicated"]) == (1, 0, 1)


def test_the_clock_grants_a_key_sent_twice_and_the_receiver_applies_it_once():
    scheduler = Scheduler({"sensor": [], "agent": ["measurement"]}, end_s=1.0)
    first = scheduler.next_grant()
    key = ("measurement", "sensor", 0, 0.004)
    scheduler.done("sensor", [key, key], None)
    scheduler.done("agent", [], None)
    grant = scheduler.next_grant()
    assert (grant.t_s, set(grant.work)) == (0.004, {"agent"}) and first.t_s == 0.0
    runner = agent_runner()
    data = measurement(0, 0.004)
    runner.receive("measurement", data)
    runner.receive("measurement", data)
    assert len(runner.step(grant.t_s, grant.work["agent"])) == 1


# -- whole runs ---------------------------------------------------------------------------
def duplicated(network: dict, periods: int = 20):
    base = scenarios.with_overrides(scenarios.load(FAR), {"control": {"periods": periods}, "network": network})
    return base, scenarios.with_overrides(base, {"network": {"duplicate": 0.3}})


@pytest.mark.parametrize("strategy", ["offline", "online"])
@pytest.mark.parametrize("network", [{"latency_ms": 4.0}, {"latency_ms": 4.0, "loss": 0.2, "seed": 3}, {}])
def test_in_process_duplication_without_jitter_changes_nothing_but_the_counts(strategy, network):
    """Equal delays: a second copy is pure redundancy. The run equals the run without
    duplication bit for bit, and each receiver refuses exactly the extra copies sent to it."""
    clean, dup = duplicated(network)
    gain = build.design_gain(clean).gain_per_s
    expected, _ = simulate.simulate_sampled(clean, strategy, gain)
    trace, runners = simulate.simulate_sampled(dup, strategy, gain)
    assert trace.error_norm == expected.error_norm and trace.q == expected.q
    extra = runners["sensor"].counters()["links"]["measurement"]["duplicated"]
    assert extra > 0
    for i in (1, 2, 3):
        refused = runners[f"agent-{i}"].counters()["rejected"].get("duplicate", 0)
        if strategy == "online":
            extra_commands = runners["planner"].counters()["links"]["command/planner"]["duplicated"]
            assert refused == extra + extra_commands
        else:
            assert refused == extra


def test_skytow_run_with_duplication_and_no_jitter_converges_with_no_node_dead(tmp_path):
    """The command of issue 19, which exited 3 with all three agents dead at t = 0.074 s."""
    result = subprocess.run(
        [sys.executable, "-m", "skytow.cli.main", "run", str(FAR), "--strategy", "offline", "--periods", "20",
         "--duplicate", "0.3", "--latency-ms", "4", "--out", str(tmp_path), "--json", "--quiet"],
        cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads(result.stdout)
    assert summary["status"] == "ok"
    (part,) = summary["scenarios"]
    offline = part["strategies"]["offline"]
    clean, _ = duplicated({"latency_ms": 4.0})
    expected, _ = simulate.simulate_sampled(clean, "offline", offline_gain(part))
    np.testing.assert_allclose(offline["error_norm"], expected.error_norm, rtol=0, atol=1e-12)
    # The offline gain's guaranteed contraction on r = 0.5 is rho = 0.874 per period (26).
    assert offline["final_error"] < 0.874 ** 20 * offline["error_norm"][0]
    assert offline["samples"]["duplicated"] > 0
    refused = [offline["rejected"].get(f"agent-{i}", {}).get("duplicate", 0) for i in (1, 2, 3)]
    # Every extra copy is refused as a duplicate, except perhaps those of the last sample: sent
    # at the end and due 4 ms after it, they are never granted, and whether their second copy
    # reaches an agent before it sends its final counters is a race (seen once in CI: 3 of 4).
    sent = offline["samples"]["duplicated"]
    last_copies = 1
    assert all(sent - last_copies <= count <= sent for count in refused), (refused, sent)


def offline_gain(part: dict) -> float:
    return part["offline_gain"]["gain_per_s"]

