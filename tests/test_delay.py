"""Delay compensation (issue 14, docs/delay.md): scheduled application and prediction.

The oracles are the model's own kinematics (the undelayed trajectory, shifted, rebuilt from
its commands by the inverse kinematics alone), the rates of the scalar linearisation printed
in docs/delay.md, and hand counts of the link model's draws.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skytow.agents.node import AgentBehaviour
from skytow.agents.predict import CommandPredictor
from skytow.system import build, simulate
from skytow.system import scenario as scenarios
from skytow.transport.link import LinkModel

ROOT = Path(__file__).resolve().parent.parent
FAR = ROOT / "scenarios" / "paper-far-online.toml"
NEAR = ROOT / "scenarios" / "paper-near-online.toml"
T = 0.01
MU_FAR = 1.983  # the far ball's mu_hat (skytow run estimates 1.983), fixed to skip (19)
SHIFT_TOLERANCE = 1e-9  # docs/delay.md, oracle 1
ROUNDING_FLOOR = 1e-12  # |e| below this is float rounding: rates are fitted above it


def far(**tables) -> scenarios.Scenario:
    control = {"mu": MU_FAR, "compensation": "predict"} | tables.pop("control", {})
    return scenarios.with_overrides(scenarios.load(FAR), {"control": control, **tables})


def near_direction() -> np.ndarray:
    """The unit direction of the near scenario's initial error."""
    scenario = scenarios.load(NEAR)
    e0 = scenario.q0 - scenario.q_ref
    return e0 / np.linalg.norm(e0)


def with_error(norm: float, **tables) -> scenarios.Scenario:
    """The far scenario's system with ``|e(0)| = norm`` along the near scenario's direction."""
    return far(initial={"e0": tuple((norm * near_direction()).tolist())}, **tables)


def per_hop_ms(d_s: float, strategy: str) -> float:
    return 1e3 * d_s / build.loop_hops(strategy)


def undelayed_q_at(model, trace, t_s: float, q0: np.ndarray) -> np.ndarray:
    """The undelayed trajectory at ``t_s``, rebuilt from the model alone: the robots move on a
    straight line from the sample before ``t_s`` with that sample's command, and q follows by
    inverse kinematics continued from the sample's q."""
    if t_s < 0.0:
        return q0
    j = int(math.floor(t_s / T + 1e-9))
    q_j = np.asarray(trace.q[j])
    u_j = np.asarray(trace.u[j])
    return model.inverse(model.positions(q_j) + u_j * (t_s - trace.t_s[j]), q_j)


@pytest.mark.parametrize("strategy", ["offline", "online"])
@pytest.mark.parametrize("d_periods", [0.0, 0.5, 1.0, 2.0, 3.7])
def test_with_prediction_the_delayed_trajectory_is_the_undelayed_one_shifted(strategy, d_periods):
    """Oracle 1: kinematic plant, constant latency, budget d: q(t + d) = q_0delay(t) to 1e-9."""
    d = d_periods * T
    periods = 40
    extra = math.ceil(d_periods)
    undelayed = far(control={"compensation": "none", "periods": periods + extra + 1})
    delayed = far(control={"periods": periods + extra}, network={"latency_ms": per_hop_ms(d, strategy)})
    assert build.delay_budget_s(delayed, strategy) == pytest.approx(d, abs=1e-15)
    gain = build.design_gain(undelayed).gain_per_s
    reference, _ = simulate.simulate_sampled(undelayed, strategy, gain)
    shifted, runners = simulate.simulate_sampled(delayed, strategy, gain)
    model = build.model_for(delayed)
    worst = 0.0
    for k, t_k in enumerate(shifted.t_s):
        expected = undelayed_q_at(model, reference, t_k - d, undelayed.q0)
        worst = max(worst, float(np.max(np.abs(np.asarray(shifted.q[k]) - expected))))
    assert worst < SHIFT_TOLERANCE
    # Every command applied exactly at its instant, none late.
    plant = runners["plant"].behaviour
    delays = [delay for robot in plant.loop_delay_s for _, delay in robot]
    assert delays and max(abs(delay - d) for delay in delays) < 1e-9
    assert all(r.behaviour.stats()["late"] == 0 for name, r in runners.items() if name.startswith("agent-"))


def test_as_processes_in_sim_time_the_shift_holds_and_equals_the_in_process_run(tmp_path):
    """The same oracle through ``skytow run``: 10 ms per hop is d = T offline, 2T online."""
    periods = 24
    scenario = far(control={"periods": periods}, network={"latency_ms": 10.0})
    path = tmp_path / "scenario.json"
    path.write_text(scenario.to_json())
    result = subprocess.run([sys.executable, "-m", "skytow.cli.main", "run", str(path), "--json", "--quiet",
                             "--out", str(tmp_path / "runs")], capture_output=True, text=True, cwd=ROOT, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    (part,) = json.loads(result.stdout)["scenarios"]
    undelayed = far(control={"compensation": "none", "periods": periods})
    gain = build.design_gain(undelayed).gain_per_s
    for strategy, shift in (("offline", 1), ("online", 2)):
        summary = part["strategies"][strategy]
        in_process, _ = simulate.simulate_sampled(scenario, strategy, gain)
        np.testing.assert_allclose(summary["error_norm"], in_process.error_norm, rtol=0, atol=1e-12)
        reference, _ = simulate.simulate_sampled(undelayed, strategy, gain)
        np.testing.assert_allclose(summary["error_norm"][shift:], reference.error_norm[:periods + 1 - shift],
                                   rtol=0, atol=SHIFT_TOLERANCE)
        assert summary["error_norm"][:shift + 1] == [summary["error_norm"][0]] * (shift + 1)  # at rest until d


def growth_rate(errors, start: int, stop: int) -> float:
    """The rate per sample of ``|e|`` over ``[start, stop)``: the slope of a least-squares fit
    of log |e| (the envelope of an oscillating decay)."""
    errors = np.asarray(errors[:stop])
    floor = np.flatnonzero(errors[start:] < ROUNDING_FLOOR)
    stop = start + int(floor[0]) if floor.size else len(errors)  # rounding, not the loop, below there
    assert stop - start >= 8, f"too few samples above the rounding floor to fit a rate ({stop - start})"
    h = np.arange(start, stop)
    slope = np.polyfit(h, np.log(errors[start:stop]), 1)[0]
    return float(np.exp(slope))


def test_online_at_two_periods_diverges_without_prediction_and_converges_in_six_samples_with_it():
    """Oracle 2: d = 2T, |e0| = 0.05: about 1.15 per step without, |e| < 1e-10 in 6 samples with."""
    without = with_error(0.05, control={"compensation": "none", "periods": 30}, network={"latency_ms": 10.0})
    trace, _ = simulate.simulate_sampled(without, "online", 25.0)
    assert trace.error_norm[-1] > trace.error_norm[0]
    assert growth_rate(trace.error_norm, 4, 20) == pytest.approx(1.15, abs=0.05)
    predicted = with_error(0.05, control={"periods": 12}, network={"latency_ms": 10.0})
    trace, _ = simulate.simulate_sampled(predicted, "online", 25.0)
    # The first command applies at d = 2T; six samples later the error is gone.
    assert trace.error_norm[2] == trace.error_norm[0]
    assert trace.error_norm[2 + 6] < 1e-10


@pytest.mark.parametrize(("d_periods", "rate_without"), [(1, 0.50), (2, 0.772), (5, 0.983), (8, None)])
def test_offline_quarter_gain_contracts_at_three_quarters_with_prediction_at_any_delay(d_periods, rate_without):
    """Oracle 3: kT = 0.25: 0.75 +- 0.01 with prediction for d/T in 1, 2, 5, 8; without, the
    rates of the linearisation (0.50, 0.772, 0.983) and divergence at 8."""
    gain = 0.25 / T
    periods = 320
    network = {"latency_ms": d_periods * T * 1e3}
    control = {"periods": periods, "max_age_periods": 1000.0}
    predicted = with_error(1e-3, control=control | {"periods": 60}, network=network)
    trace, _ = simulate.simulate_sampled(predicted, "offline", gain)
    start = d_periods + 5
    assert growth_rate(trace.error_norm, start, start + 30) == pytest.approx(0.75, abs=0.01)
    plain = with_error(1e-3, control=control | {"compensation": "none"}, network=network)
    trace, _ = simulate.simulate_sampled(plain, "offline", gain)
    if rate_without is None:
        assert trace.error_norm[-1] > 10 * trace.error_norm[0]
    else:
        stop = 120 if rate_without < 0.9 else periods
        # At d = T the two roots coincide (z = 0.5 twice): |e_h| ~ h 0.5^h, whose fitted rate
        # sits above 0.5 by the factor (h + 1) / h over the window; hence the wider tolerance.
        tolerance = 0.03 if d_periods == 1 else 0.015
        assert growth_rate(trace.error_norm, 10, stop) == pytest.approx(rate_without, abs=tolerance)


def mismatched_loop(model, q_ref, *, kT: float, delay: int, assumed_delay: int, gamma: float,
                    periods: int = 90, error: float = 1e-3) -> list[float]:
    """The sampled loop with the predictor told ``assumed_delay`` periods while commands apply
    ``delay`` periods after their sample, and robots that realise ``gamma u``: the plant here
    is the model's kinematics, integrated exactly (p moves on straight lines)."""
    q = q_ref + error * near_direction()
    p = model.positions(q)
    predictor = CommandPredictor(model)
    applied: dict[int, np.ndarray] = {}
    errors = []
    for h in range(periods):
        errors.append(float(np.linalg.norm(q - q_ref)))
        q_hat = predictor.predict(q, h * T, (h + assumed_delay) * T)
        u = -(kT / T) * (model.jacobian(q_hat) @ (q_hat - q_ref))
        predictor.record((h + assumed_delay) * T, T, u)
        applied[h + delay] = u
        p = p + gamma * T * applied.get(h, np.zeros(9))
        q = model.inverse(p, q)
    return errors


@pytest.mark.parametrize(("kT", "delay", "assumed", "gamma", "rate"), [
    (1.0, 2, 2, 1.2, 0.585),  # robots 20% faster than commanded
    (1.0, 1, 1, 1.2, 0.447),
    (0.25, 2, 1, 1.0, 0.677),  # the predictor one period short
    (1.0, 2, 1, 1.0, 1.32),  # ... which a dead-beat gain does not survive
])
def test_gain_and_delay_mismatch_rates_are_those_of_the_linearisation(model, q_ref, kT, delay, assumed, gamma, rate):
    """Oracle 4 (docs/delay.md), with the real predictor and kinematics."""
    # A diverging loop starts at 1e-4 and stops at 22 samples, still in the linear regime (4e-3);
    # its |e| then grows as the Padovan numbers 1, 1, 1, 2, 2, 3, 4, 5, 7, ... (the real root of
    # z^3 = z + 1 is 1.3247, the rho of 1.5 for kT = 1, D = 2, D_hat = 1).
    diverging = rate > 1
    errors = mismatched_loop(model, q_ref, kT=kT, delay=delay, assumed_delay=assumed, gamma=gamma,
                             periods=22 if diverging else 90, error=1e-4 if diverging else 1e-3)
    start, stop = (8, 22) if diverging else (6, 40 if rate < 0.6 else 80)
    assert growth_rate(errors, start, stop) == pytest.approx(rate, abs=0.02)


def test_decentralised_agents_agree_on_the_prediction_and_resynchronise_after_a_lost_broadcast(monkeypatch):
    """Oracle 5: identical broadcasts, identical q_hat (bit for bit); one lost at agent 2 only,
    agreement again within ceil(d/T) + 1 samples."""
    scenario = far(control={"periods": 20}, network={"latency_ms": 20.0})  # d = 2T, one hop
    gain = build.design_gain(scenario).gain_per_s
    predictions: dict[int, list[tuple[float, np.ndarray]]] = {}
    deliveries: list[tuple[float, list]] = []
    original_predict, original_step = CommandPredictor.predict, AgentBehaviour.step

    def predict(self, q, t_s, to_s):
        q_hat = original_predict(self, q, t_s, to_s)
        predictions.setdefault(id(self), []).append((t_s, q_hat))
        return q_hat

    def step(self, now_s, inbox):
        if self.robot == 1:
            deliveries.append((now_s, list(inbox)))
        return original_step(self, now_s, inbox)

    monkeypatch.setattr(CommandPredictor, "predict", predict)
    monkeypatch.setattr(AgentBehaviour, "step", step)
    _, runners = simulate.simulate_sampled(scenario, "offline", gain)
    agents = [runners[f"agent-{i}"].behaviour for i in (1, 2, 3)]
    runs = [predictions[id(agent.predictor)] for agent in agents]
    # A measurement arrives 2T after its sample: the last two arrive after the run's end.
    assert len(runs[0]) == 21 - 2 and all(len(run) == len(runs[0]) for run in runs)
    for (t1, q1), (t2, q2), (t3, q3) in zip(*runs):
        assert t1 == t2 == t3
        assert q1.tobytes() == q2.tobytes() == q3.tobytes()

    # The same deliveries again, to fresh agents; agent 2 misses the measurement of sample 5.
    lost = 5
    fresh = [build.behaviour(f"agent-{i}", scenario, "offline", gain) for i in (1, 2)]
    predictions.clear()
    monkeypatch.setattr(AgentBehaviour, "step", original_step)
    for now_s, inbox in deliveries:
        fresh[0].step(now_s, inbox)
        fresh[1].step(now_s, [m for m in inbox if not (m.kind == "measurement" and int(m.body["h"]) == lost)])
    # Agent 2 fills the missing sample in at its instant t_5 + d, predicting from the sample
    # before over the longer horizon: exact for this plant, so it agrees with agent 1 (which
    # predicted from sample 5) to rounding, then and on every later sample.
    assert fresh[0].stats()["filled_in"] == 0 and fresh[1].stats()["filled_in"] == 1
    first = [q for _, q in predictions[id(fresh[0].predictor)]]
    second = [q for _, q in predictions[id(fresh[1].predictor)]]
    assert len(first) == len(second) == 19
    for h, (q1, q2) in enumerate(zip(first, second)):
        np.testing.assert_allclose(q2, q1, rtol=0, atol=1e-12, err_msg=f"sample {h}")
        if h < lost:
            assert q1.tobytes() == q2.tobytes()


def test_jitter_beyond_the_budget_becomes_loss_never_a_shifted_step():
    """Uniform jitter around 10 ms with a 12 ms budget: every measurement copy delayed more
    than 12 ms is late at every agent (hand count from the link's draws), and every command
    the plant applied came exactly 12 ms after its sample."""
    scenario = far(control={"periods": 40, "delay_budget_ms": 12.0},
                   network={"latency_ms": 10.0, "jitter_ms": 4.0, "seed": 7})
    _, runners = simulate.simulate_sampled(scenario, "offline", build.design_gain(scenario).gain_per_s)
    link = LinkModel(build.wireless_link(scenario), scenario.network.seed, "measurement")
    end_s = 40 * T
    # Measurement h leaves at hT; the copies that arrive by the end are the ones seen at all.
    arrivals = [(h, delay) for h in range(41) for delay in link.draw(h).delays_s[:1] if h * T + delay <= end_s]
    late = sum(1 for _, delay in arrivals if delay > 0.012 + 1e-9)
    on_time = sum(1 for h, delay in arrivals if delay <= 0.012 + 1e-9 and h * T + 0.012 <= end_s)
    assert 5 <= late <= 35 and on_time >= 5  # the case tests something: some late, some on time
    agents = [runners[f"agent-{i}"].behaviour.stats() for i in (1, 2, 3)]
    assert [a["late"] for a in agents] == [late] * 3
    # A sample whose measurement is late is filled in (at most three in a row), never applied late.
    filled = agents[0]["filled_in"]
    assert 0 < filled <= late and [a["filled_in"] for a in agents] == [filled] * 3
    plant = runners["plant"].behaviour
    delays = [delay for robot in plant.loop_delay_s for _, delay in robot]
    assert len(delays) == 3 * (on_time + filled)
    assert max(abs(delay - 0.012) for delay in delays) < 1e-9


def test_an_uncertain_delay_caps_the_online_gain_at_half_and_says_so():
    scenario = far(control={"periods": 10, "delay_uncertainty_ms": 10.0}, network={"latency_ms": 5.0})
    trace, runners = simulate.simulate_sampled(scenario, "online", 25.0)
    gains = [g for g in trace.gain_per_s if g is not None]
    assert gains and max(gains) == pytest.approx(0.5 / T, rel=1e-12)
    assert runners["planner"].behaviour.stats()["capped_gains"] == len(gains)
    assert any("capped at 0.5" in e["text"] for e in trace.events)
    uncapped = far(control={"periods": 10, "delay_uncertainty_ms": 9.0}, network={"latency_ms": 5.0})
    trace, _ = simulate.simulate_sampled(uncapped, "online", 25.0)
    assert max(g for g in trace.gain_per_s if g is not None) > 0.9 / T


def test_the_default_budget_is_the_networks_bound_for_the_loop():
    s = far(network={"latency_ms": 4.0, "jitter_ms": 1.0})
    assert build.delay_budget_s(s, "offline") == pytest.approx(0.005)
    assert build.delay_budget_s(s, "online") == pytest.approx(0.010)
    s = far(network={"latency_ms": 4.0, "jitter_ms": 1.0, "jitter_dist": "normal"})
    assert build.delay_budget_s(s, "online") == pytest.approx(0.014)
    s = far(network={"latency_ms": 4.0}, run={"clock": "wall"})
    # Wall time: 30 ms per hop for the processing and the scheduling (measured under load,
    # docs/delay.md), whatever the period (it was two periods for the loop: 20 ms at T = 10 ms).
    assert build.delay_budget_s(s, "offline") == pytest.approx(0.004 + 0.030)
    assert build.delay_budget_s(s, "online") == pytest.approx(2 * (0.004 + 0.030))
    slow = far(network={"latency_ms": 4.0}, run={"clock": "wall"}, control={"period_s": 0.1})
    assert build.delay_budget_s(slow, "online") == pytest.approx(2 * (0.004 + 0.030))
    assert build.delay_budget_s(far(network={"latency_ms": 20.0}, run={"clock": "wall"}), "online") == pytest.approx(0.1)
    s = far(control={"delay_budget_ms": 30.0}, network={"latency_ms": 4.0})
    assert build.delay_budget_s(s, "online") == pytest.approx(0.030)


def test_in_wall_time_the_delay_uncertainty_is_the_measured_one_not_a_period_more():
    """Issue 28 item 4: the robots apply every command at its instant, so the loop delay the plant
    measures is the budget exactly and its spread is what the cap rule gets: [control]
    delay_uncertainty_ms alone (it used to add a period in wall time, capping k_h T at 0.5)."""
    wall = far(network={"latency_ms": 5.0}, run={"clock": "wall"}, control={"compensation": "predict"})
    assert build.delay_uncertainty_s(wall) == 0.0
    assert build.behaviour("planner", wall, "online", 25.0).cap_per_s is None
    said = far(network={"latency_ms": 5.0}, run={"clock": "wall"},
               control={"compensation": "predict", "delay_uncertainty_ms": 10.0})
    assert build.delay_uncertainty_s(said) == pytest.approx(T)
    assert build.behaviour("planner", said, "online", 25.0).cap_per_s == pytest.approx(0.5 / T)


def test_the_loop_delays_spread_is_max_minus_min_over_every_robot():
    from skytow.results.report import loop_delay_spread_ms

    assert loop_delay_spread_ms([[[0, 0.06], [1, 0.06]], [[0, 0.061]], []]) == pytest.approx(1.0)
    assert loop_delay_spread_ms([[[3, 0.06]]]) == 0.0 and loop_delay_spread_ms([[], []]) is None


@pytest.mark.parametrize(("control", "match"), [
    ({"compensation": "smith"}, r"\[control\] compensation: expected one of none, predict, got 'smith'"),
    ({"delay_budget_ms": -1.0}, r"\[control\] delay_budget_ms: expected a number >= 0, got -1.0"),
    ({"delay_uncertainty_ms": float("nan")}, r"\[control\] delay_uncertainty_ms: expected a finite number"),
])
def test_bad_compensation_settings_are_named(control, match):
    with pytest.raises(scenarios.ScenarioError, match=match):
        far(control=control)


def test_in_wall_time_on_a_loaded_machine_prediction_holds_the_online_strategy(tmp_path):
    """Issue 14, item 5: two busy processes of the test's own (bounded, killed after) load both
    cores while the online strategy runs in real time with prediction: it converges, never
    leaves the ball, and the summary reports the late inputs and the loop delay against the
    budget (without prediction this run was seen to end at |e| = 2.48 on the busy machine).
    Load-proof (issue 28): the robots apply every command at its instant, so what the load
    decides is only whether a plan reaches them before it; the budget, 40 periods, covers the
    loop delays of a machine loaded far beyond the two busy processes (one-way latencies of
    250 ms at p50 were seen with five other test suites running), over 150 periods."""
    spin = "import time\nend = time.monotonic() + 240\nwhile time.monotonic() < end:\n    pass\n"
    busy = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(2)]
    try:
        result = subprocess.run([sys.executable, "-m", "skytow.cli.main", "run", str(FAR), "--clock", "wall",
                                 "--strategy", "online", "--compensation", "predict", "--delay-budget-ms", "400",
                                 "--periods", "150",
                                 "--json", "--quiet",
                                 "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=240)
    finally:
        for process in busy:
            process.kill()
            process.wait()
    assert result.returncode == 0, result.stderr[-3000:]
    (part,) = json.loads(result.stdout)["scenarios"]
    online = part["strategies"]["online"]
    # Stable: the error falls and stays bounded. How far it falls depends on the load (on this
    # machine: 4.9e-4 and 0.061 of 0.386 in two runs at load averages of 11 and 4); the
    # transient once reached 0.506 (the agents' fallback moved the robots while the planner
    # was starved, which its prediction did not know: the agents now report their fallback
    # commands, test_after_a_silence_the_planner_predicts_from_what_the_agents_applied); with
    # a dead-beat gain it once diverged (2.21), hence the cap checked below.
    assert online["final_error"] < 0.5 * online["error_norm"][0]
    assert online["max_error"] < 2 * online["error_norm"][0]
    assert not any(e["node"] == "plant" and e["level"] == "error" for e in online["events"])
    wall, compensation = online["wall"], online["compensation"]
    assert wall["delay_budget_ms"] == compensation["delay_budget_ms"] == pytest.approx(400.0)
    # Every command applied at its instant (issue 28): the loop delay is the budget, its spread
    # 0, so no cap (it was capped at 0.5 while a period of uncertainty was assumed).
    # (each to rounding: a delay is an instant minus t_h, 400.0000000000001 ms at some h)
    assert wall["loop_delay_ms"]["p50"] == pytest.approx(400.0, abs=1e-9)
    assert wall["loop_delay_ms"]["max"] == pytest.approx(400.0, abs=1e-9)
    assert wall["loop_delay_spread_ms"] == pytest.approx(0.0, abs=1e-9)
    assert compensation["capped_gains"] == 0
    assert wall["late"] == compensation["late"] >= 0
    # Load-proof where it can be: a run in which no input came after its instant applied every
    # command at its instant, and then the prediction is exact and the run converges as in sim
    # time (load decides only whether that happened; the bounds above hold either way).
    if wall["late"] == 0 and wall["applied_after_budget"] == 0:
        assert online["final_error"] < 1e-6, online["final_error"]


@pytest.mark.parametrize("strategy", ["offline", "online"])
def test_a_measurement_on_time_is_never_preempted_by_a_fill_in(strategy):
    """Fill-ins are for measurements that did not come: on a clean link none is filled in,
    whatever the delay (at d = 0 a measurement sent at the instant its command is due used to
    lose to a fill-in computed from the sample before, open loop, at every sample)."""
    for latency_ms in (0.0, 5.0, 10.0):
        scenario = far(control={"periods": 20}, network={"latency_ms": latency_ms})
        _, runners = simulate.simulate_sampled(scenario, strategy, build.design_gain(scenario).gain_per_s)
        stats = [r.behaviour.stats() for name, r in runners.items() if name.startswith("agent-") or name == "planner"]
        assert [s.get("filled_in", 0) for s in stats] == [0] * len(stats), latency_ms
        assert all(s.get("stale", 0) == 0 for s in stats), latency_ms


def test_after_a_silence_the_planner_predicts_from_what_the_agents_applied(monkeypatch):
    """Issue 28, item 5: the planner gets no measurement for the first 80 ms (as when it is
    starved: its measurements late or lost), so the agents fall back to the offline law and
    move the robots. Their fallback commands, reported on ``fallback/<i>``, are in the
    planner's predictor when it plans again: every prediction it makes equals the plant's true
    configuration at the instant its plan applies (d = 20 ms = 2 T, so a sample instant of the
    trace), and ``|e|`` never rises once it is back. Without the reports its first four
    predictions were off by up to 0.099 and ``|e|`` rose from 0.090 to 0.144."""
    silent_until = 0.08
    scenario = far(control={"periods": 30}, network={"latency_ms": 10.0})
    original = build.behaviour
    predictions = []

    def behaviour(name, scenario, strategy, gain_per_s):
        node = original(name, scenario, strategy, gain_per_s)
        if name == "planner":
            step, predict = node.step, node.predictor.predict

            def starved(now_s, inbox):
                return step(now_s, [m for m in inbox if m.kind != "measurement" or now_s >= silent_until])

            def recorded(q, t_s, to_s, **kwargs):
                q_hat = predict(q, t_s, to_s, **kwargs)
                predictions.append((to_s, q_hat))
                return q_hat

            node.step, node.predictor.predict = starved, recorded
        return node

    monkeypatch.setattr(build, "behaviour", behaviour)
    trace, runners = simulate.simulate_sampled(scenario, "online", build.design_gain(scenario).gain_per_s)
    q, e = np.asarray(trace.q), np.asarray(trace.error_norm)
    back = [(to_s, q_hat) for to_s, q_hat in predictions if to_s > silent_until and to_s / T < len(q) - 0.5]
    assert len(back) >= 10
    for to_s, q_hat in back:
        assert np.max(np.abs(q_hat - q[round(to_s / T)])) < 1e-12, to_s
    first = round(silent_until / T)
    assert all(later <= earlier * (1 + 1e-9) + 1e-15 for earlier, later in zip(e[first:], e[first + 1:]))
    assert e[-1] < 1e-6
    fallbacks = [runners[f"agent-{i}"].behaviour.stats()["fallback_commands"] for i in (1, 2, 3)]
    assert fallbacks[0] > 0 and fallbacks == [fallbacks[0]] * 3
    assert runners["planner"].behaviour.stats()["fallback_reports"] == 3 * fallbacks[0]


@pytest.mark.parametrize("reported_first", [False, True])
def test_a_reported_piece_is_what_the_predictor_holds_for_its_instant_whatever_the_order(reported_first):
    """The planner's own plan for an instant and an agent's fallback report for the same one:
    the robots applied the reported one, so the displacement over its hold is its ``u T``."""
    predictor = CommandPredictor(build.model_for(scenarios.load(FAR)))
    own, reported = np.full(9, 1.0), np.full(9, 2.0)
    calls = [lambda: predictor.record(0.02, T, own), lambda: predictor.record(0.02, T, reported, applied=True)]
    for call in (reversed(calls) if reported_first else calls):
        call()
    np.testing.assert_allclose(predictor.displacement(0.0, 0.05), reported * T, rtol=1e-12)
    assert len(predictor.pieces) == 1


def test_the_predictor_refuses_a_command_of_another_length_and_forgets_what_ended():
    """The commands' own length sizes the predictor (a system's n_p); a command of another
    length is refused naming both. A prediction forgets the pieces that ended by its
    measurement, and over pieces that move nothing it is the measurement itself."""
    predictor = CommandPredictor(build.model_for(scenarios.load(FAR)))
    assert predictor.displacement(0.0, 1.0).shape == (0,)
    predictor.record(0.0, T, np.zeros(9))
    predictor.record(T, T, np.zeros(9))
    with pytest.raises(ValueError, match=r"u: expected 9 velocities \(as the commands recorded before\), got 8"):
        predictor.record(2 * T, T, np.zeros(8))
    q = scenarios.load(FAR).q0
    q_hat = predictor.predict(q, T, 3 * T)
    assert q_hat.tobytes() == np.asarray(q, dtype=float).tobytes() and len(predictor.pieces) == 1
    np.testing.assert_array_equal(predictor.displacement(0.0, 1.0), np.zeros(9))
