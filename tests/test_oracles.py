"""Tests that catch the deliberate bugs of issue 19, each against an expectation that does not
come from the code under test: a model-only oracle (the Fly-Crane's own kinematics and the
paper's definitions), a hand count, or a known answer.

Each test names the bug it was seen to catch (made by hand in a work tree, the test run,
the bug reverted):

1. ``FlyCrane.inverse`` without continuation -> ``test_inverse_kinematics_continues_in_steps_*``
2. the branch-jump guard off -> ``test_inverse_kinematics_refuses_a_jump_*``
3. ``mu_hat`` at the first tau -> ``test_mu_hat_is_the_largest_ratio_over_tau_*``
4. duplication from the loss uniform -> tests/test_duplicates.py (the rate under loss)
5. no finiteness check on vectors -> ``test_no_vector_field_of_any_kind_accepts_*``
6. the agent's too-old check off -> ``test_an_agent_drops_a_measurement_older_than_max_age``
7. ``hold = "last"`` ignored -> ``test_hold_last_keeps_the_robots_moving_through_a_lost_sample``
8. the ``duplicated`` counter at 0 -> tests/test_duplicates.py (one duplicate per message)
9. ``step_until`` stepping at its horizon -> ``test_lone_horizon_equals_the_plain_schedule_on_exact_ties``
10. the sweep's best seed, the heatmap transposed -> ``test_the_sweep_reports_the_worst_seed``,
    ``test_the_heatmap_grid_is_latency_by_loss``
11. ``missed_periods`` at 0, time to 1e-6 one sample off -> ``test_missed_periods_by_hand``,
    ``test_time_to_error_is_the_first_sample_below``
and the agent's watchdog with the plant's hold out of the way -> ``test_the_watchdog_*``.
"""

from __future__ import annotations

import math
from pathlib import Path

import msgpack
import numpy as np
import pytest

from skytow.agents import gain
from skytow.agents.laws import OfflineAgentLaw
from skytow.agents.node import AgentBehaviour
from skytow.system import build, scenario as scenarios, simulate
from skytow.results import report
from skytow.orchestrator import sweep
from skytow.results import sweep_heatmaps
from skytow.system.trace import Trace
from skytow.plant.model import FlyCrane, KinematicsError
from skytow.transport.codec import SCHEMA_VERSION, CodecError, decode, encode, make_message
from skytow.transport.runner import ClockStuck, Scheduler

ROOT = Path(__file__).resolve().parent.parent
FAR = ROOT / "scenarios" / "paper-far-online.toml"
T = 0.01


def far(**overrides) -> scenarios.Scenario:
    return scenarios.with_overrides(scenarios.load(FAR), overrides)


# -- 1, 2: inverse kinematics ----------------------------------------------------------------
def test_inverse_kinematics_continues_in_steps_along_the_straight_line(model, q_ref, monkeypatch):
    """MODEL.md: the robots move from h(q_near) to p on a straight line in steps of at most
    max_step_m. Hand count: a move of 0.23 m with steps of 0.05 m is ceil(0.23 / 0.05) = 5
    Newton solves, at 1/5, 2/5, ... of the way; and the answer is the configuration the
    target was computed from."""
    direction = np.zeros(9)
    direction[3] = 1.0  # the load 0.23 m along x: every robot moves 0.23 m along x
    q_true = q_ref + 0.23 * direction
    p = model.positions(q_true)
    start = model.positions(q_ref)
    assert np.max(np.abs(p - start)) == pytest.approx(0.23, abs=1e-12)
    targets = []
    newton = FlyCrane.newton

    def counting(self, target, q0, **kwargs):
        targets.append(np.array(target))
        return newton(self, target, q0, **kwargs)

    monkeypatch.setattr(FlyCrane, "newton", counting)
    q = model.inverse(p, q_ref, max_step_m=0.05)
    assert len(targets) == 5
    for step, target in enumerate(targets, start=1):
        np.testing.assert_allclose(target, start + step / 5 * (p - start), rtol=0, atol=1e-12)
    np.testing.assert_allclose(q, q_true, rtol=0, atol=1e-12)


def test_inverse_kinematics_reaches_a_far_target_one_newton_solve_cannot(model, q_ref):
    """A known answer: 1.5 away from q^r in a fixed random direction (seed 0), the robots
    2 m from where they start. Newton from q^r alone fails there; the continuation finds
    the configuration the target came from."""
    direction = np.random.default_rng(0).normal(size=9)
    q_true = q_ref + 1.5 * direction / np.linalg.norm(direction)
    p = model.positions(q_true)
    with pytest.raises(KinematicsError):
        model.newton(p, q_ref.copy())
    np.testing.assert_allclose(model.inverse(p, q_ref), q_true, rtol=0, atol=1e-9)


def test_inverse_kinematics_refuses_a_jump_larger_than_its_guard_for_one_step(model, q_ref):
    """A step whose Newton solve moves q by more than IK_MAX_JUMP = 1 (here 1.2 rad in
    alpha_1 for one robot step) is reported as a branch jump, not returned."""
    q_far = q_ref.copy()
    q_far[0] += 1.2
    p = model.positions(q_far)
    np.testing.assert_allclose(model.newton(p, q_ref.copy()), q_far, rtol=0, atol=1e-9)  # Newton gets there
    with pytest.raises(KinematicsError, match="jumped by 1.2"):
        model.inverse(p, q_ref, max_step_m=10.0)


# -- 3: mu_hat --------------------------------------------------------------------------------
def ratio_oracle(model: FlyCrane, q_ref: np.ndarray, e_h: np.ndarray) -> float:
    """(19) for one e_h from MODEL.md's definitions alone: follow
    e'(tau) = h^-1(h(q_h) - tau A_(q_h) e_h) - q^r with FlyCrane.inverse on the design's tau
    grid (step 0.01) while |e'| < |e_h|, and take the largest |e' - (1 - tau) e_h| / (tau^2 |e_h|)."""
    q_h = q_ref + e_h
    p_h, w = model.positions(q_h), -model.jacobian(q_h) @ e_h
    norm_h, q, best = np.linalg.norm(e_h), q_h, 0.0
    for step in range(1, 301):
        tau = 0.01 * step
        try:
            q = model.inverse(p_h + tau * w, q)
        except KinematicsError:
            break
        e_prime = q - q_ref
        if np.linalg.norm(e_prime) >= norm_h:
            break
        best = max(best, np.linalg.norm(e_prime - (1 - tau) * e_h) / (tau**2 * norm_h))
    return best


@pytest.mark.parametrize("radius", [0.08, 0.5])
def test_mu_hat_is_the_largest_ratio_over_tau_of_the_model_only_oracle(model, q_ref, radius):
    """Each sample's ratio and mu_hat equal the oracle's largest ratio over the same 12 samples
    (to 1e-7: the Newton tolerances differ); a first-tau estimate falls short of it."""
    points = gain.sample_ball(radius, 12, 3)
    oracle = np.array([ratio_oracle(model, q_ref, e) for e in points])
    estimate = gain.estimate_mu(model, q_ref, radius=radius, samples=12, seed=3)
    assert estimate.mu_hat == pytest.approx(oracle.max(), rel=1e-7)
    fast, _, _ = gain._mu_batch(model, q_ref, points)
    np.testing.assert_allclose(fast, oracle, rtol=1e-7)


def test_mu_hat_on_the_paper_balls_is_the_known_value():
    """The README's known answers (2000 samples, seed 0), to the printed six digits."""
    model = FlyCrane()
    q_ref = np.concatenate([np.full(3, np.deg2rad(75.0)), [0.5, 0.5, 0, 0, 0, 0]])
    assert gain.estimate_mu(model, q_ref, radius=0.08, samples=2000, seed=0).mu_hat == pytest.approx(0.152008, abs=1e-6)


# -- 5: no NaN or inf in any vector ------------------------------------------------------------
VECTORS = {"measurement": ("q",), "truth": ("q", "p", "u"), "command": ("u",)}


def wire(kind: str) -> dict:
    """A valid message of ``kind``, written out by hand (not from the codec's tables)."""
    q = [1.3, 1.3, 1.3, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]
    bodies = {
        "measurement": {"h": 3, "t_sample_s": 0.03, "q": q},
        "truth": {"h": 3, "q": q, "p": [0.1] * 9, "u": [0.01] * 9},
        "command": {"robot": 2, "h": 3, "u": [0.01, -0.02, 0.0], "gain_per_s": 25.0, "hold_s": 0.01,
                    "apply_at_s": 0.03},
    }
    return {"v": SCHEMA_VERSION, "kind": kind, "sender": "plant", "seq": 7, "t_s": 0.03, "deliver_s": 0.03,
            **bodies[kind]}


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("kind, name", [(kind, name) for kind, names in VECTORS.items() for name in names])
def test_no_vector_field_of_any_kind_accepts_nan_or_inf(kind, name, bad):
    message = wire(kind)
    decode(msgpack.packb(message))  # the valid one passes
    for index in range(len(message[name])):
        broken = dict(message, **{name: [bad if i == index else x for i, x in enumerate(message[name])]})
        with pytest.raises(CodecError) as error:
            decode(msgpack.packb(broken))
        assert error.value.reason == "non_finite", (kind, name, index)
        assert f"{name}[{index}]" in str(error.value)
        with pytest.raises(CodecError) as error:
            encode(broken)
        assert error.value.reason == "non_finite"


# -- 6, watchdog: the agent's policies through its step() ---------------------------------------
def agent(*, max_age_s: float = math.inf, watchdog_s: float = 2 * T, hold_s: float = T) -> AgentBehaviour:
    scenario = far()
    law = OfflineAgentLaw(build.model_for(scenario), scenario.q_ref, 25.0, 1)
    return AgentBehaviour(law, mode="offline", hold_s=hold_s, watchdog_s=watchdog_s, fallback_after_s=None,
                          max_age_s=max_age_s)


def measured(h: int, t_sample_s: float, deliver_s: float):
    q = far().q_ref + 0.01
    return make_message("measurement", sender="sensor", seq=h, t_s=t_sample_s, deliver_s=deliver_s,
                        body={"h": h, "t_sample_s": t_sample_s, "q": q.tolist()})


def test_an_agent_drops_a_measurement_older_than_max_age():
    """max_age = 0.05 s: a sample taken 0.06 s before it arrives is dropped and counted, one
    taken 0.04 s before drives a command."""
    node = agent(max_age_s=0.05)
    assert node.step(1.0, [measured(0, 0.94, 1.0)]) == []
    assert node.stats()["too_old"] == 1 and node.stats()["commands"] == 0
    (command,) = node.step(1.0, [measured(1, 0.96, 1.0)])
    assert command.stream == "command/robot/1" and any(command.body["u"])
    assert node.stats()["too_old"] == 1 and node.stats()["commands"] == 1


def test_the_watchdog_stops_the_robot_when_the_commands_hold_outlives_it():
    """The plant's hold out of the way (hold 10 s): only the watchdog (0.02 s) can stop the
    robot. It wakes the agent 0.02 s after the last input and sends a zero command, gain 0."""
    node = agent(watchdog_s=0.02, hold_s=10.0)
    (command,) = node.step(0.0, [measured(0, 0.0, 0.0)])
    assert command.body["hold_s"] == 10.0 and any(command.body["u"])
    assert node.next_wakeup_s() == 0.02
    assert node.step(0.015, []) == []  # not yet
    stop, warning = node.step(0.02, [])
    assert (stop.stream, stop.body["u"], stop.body["gain_per_s"]) == ("command/robot/1", [0.0, 0.0, 0.0], 0.0)
    assert warning.stream == "event" and "watchdog" in warning.body["text"]
    assert node.stats()["watchdog_stops"] == 1 and node.next_wakeup_s() is None


def test_the_watchdog_alone_stops_every_robot_of_a_run_whose_sensor_goes_silent(monkeypatch):
    """In-process loop, the command hold set to 1 s (out of the way) and the sensor silent
    from t = 0.1 s: every robot stops by the watchdog, 2 periods after the last measurement
    (hand count: the truth's velocities are zero from t = 0.12 s on, and not before)."""
    from skytow.sensor.node import SensorBehaviour

    monkeypatch.setattr(build, "hold_s", lambda scenario: 1.0)
    step = SensorBehaviour.step
    monkeypatch.setattr(SensorBehaviour, "step", lambda self, now, inbox: step(self, now, inbox) if now <= 0.1 + 1e-9 else [])
    scenario = far(control={"periods": 30, "mu": 1.983})
    truths = {}

    def observe(grant, sent_by):
        for copy in sent_by.get("plant", ()):
            if copy.stream == "truth":
                message = decode(copy.data)
                truths[message.body["h"]] = np.asarray(message.body["u"])

    _, runners = simulate.simulate_sampled(scenario, "offline", build.design_gain(scenario).gain_per_s, observe=observe)
    moving = [h for h, u in sorted(truths.items()) if np.any(u)]
    # The stop comes at t = 0.1 + 0.02, which in floats is just after the sample at 12 T = 0.12:
    # sample 12 still sees the robots move, sample 13 and every later one does not.
    assert moving[-1] == 12 and 0.1 + 0.02 > 12 * T
    assert all(not np.any(truths[h]) for h in range(13, 31))
    for i in (1, 2, 3):
        assert runners[f"agent-{i}"].behaviour.stats()["watchdog_stops"] == 1


# -- 7: hold = "last" ---------------------------------------------------------------------------
@pytest.mark.parametrize("hold, expected_hold_s", [("period", 0.01), ("last", 0.03)])
def test_hold_last_keeps_the_robots_moving_through_a_lost_sample(hold, expected_hold_s):
    """Hand expectation: a command lives one period (hold = period) or watchdog_periods = 3
    periods (hold = last). With 30% of the samples lost and no delay, over the period of a
    lost sample h (the one before it arrived) the robots stand still under ``period``, and
    under ``last`` move on with the command of sample h - 1: p(t_(h+1)) - p(t_h) = T u_(h-1)."""
    scenario = far(control={"periods": 40, "mu": 1.983, "hold": hold, "watchdog_periods": 3.0},
                   network={"loss": 0.3, "seed": 2})
    holds, positions = set(), {}

    def observe(grant, sent_by):
        for name, copies in sent_by.items():
            for copy in copies:
                message = decode(copy.data)
                if copy.stream.startswith("command/robot/"):
                    holds.add(message.body["hold_s"])
                elif copy.stream == "truth":
                    positions[message.body["h"]] = np.asarray(message.body["p"])

    trace, runners = simulate.simulate_sampled(scenario, "offline", build.design_gain(scenario).gain_per_s,
                                               observe=observe)
    assert len(holds) == 1 and holds.pop() == pytest.approx(expected_hold_s, abs=1e-15)
    lost = {seq for seq, _ in runners["sensor"].link_stats["measurement"].lost_events}
    after_a_command = [h for h in sorted(lost) if h - 1 not in lost and 0 < h < 40]
    assert len(after_a_command) >= 3
    for h in after_a_command:
        moved = positions[h + 1] - positions[h]
        expected = T * np.asarray(trace.u[h - 1]) if hold == "last" else np.zeros(9)
        assert np.any(trace.u[h - 1])
        np.testing.assert_allclose(moved, expected, rtol=0, atol=1e-12, err_msg=f"sample {h}")


# -- 9: the lone horizon on exact ties ------------------------------------------------------------
@pytest.mark.parametrize("strategy", ["offline", "online"])
@pytest.mark.parametrize("network", [{"loss": 0.3, "seed": 0}, {"loss": 0.5, "seed": 1},
                                     {"loss": 0.5, "loss_model": "gilbert-elliott", "seed": 1}])
def test_lone_horizon_equals_the_plain_schedule_on_exact_ties(strategy, network):
    """No jitter anywhere and no delay: deliveries, watchdogs and samples fall on the same
    instants (exact ties), and losses make lone grants. Going on to one's own wake-ups must
    stop strictly before the horizon: the same trace, deliveries and counters as one grant
    per instant, and as granting every due node at once. (Stepping at the horizon too
    differed in 10 of 64 such runs: all of them with no delay.)"""
    scenario = far(control={"periods": 40, "mu": 1.983}, network=network)
    g = build.design_gain(scenario).gain_per_s
    fast, fast_runners = simulate.simulate_sampled(scenario, strategy, g)
    plain, plain_runners = simulate.simulate_sampled(scenario, strategy, g, lone_horizon=False)
    flat, _ = simulate.simulate_sampled(scenario, strategy, g, same_instant_graph=False)
    assert fast.error_norm == plain.error_norm == flat.error_norm
    assert fast.deliveries == plain.deliveries == flat.deliveries
    for name, runner in fast_runners.items():
        mine, theirs = runner.counters(), plain_runners[name].counters()
        assert (mine["applied"], mine["links"], mine["rejected"]) == (theirs["applied"], theirs["links"],
                                                                      theirs["rejected"]), name


# -- latency: a model-only oracle -------------------------------------------------------------------
def test_a_constant_delay_against_the_model_only_oracle(model):
    """Offline, k = 1/T (mu < 1/2), a constant delay d = 4 ms, hold one period, no loss. From
    the model alone: u_h = -k A(q_h) e_h acts from t_h + d to t_(h+1) + d, so
    p(t_h + d) = p(t_h) + d u_(h-1) and p(t_(h+1)) = p(t_h + d) + (T - d) u_h (u_(-1) = 0),
    and q follows by the inverse kinematics, continued."""
    delay, k = 0.004, 1.0 / T
    scenario = far(control={"periods": 25, "mu": 0.3}, network={"latency_ms": delay * 1e3})
    assert build.design_gain(scenario).gain_per_s == pytest.approx(k, rel=1e-12)
    trace, _ = simulate.simulate_sampled(scenario, "offline", k)
    q_ref = scenario.q_ref
    q, u_before = scenario.q0.copy(), np.zeros(9)
    p = model.positions(q)
    expected = [q]
    for _ in range(25):
        u = -k * model.jacobian(q) @ (q - q_ref)
        if np.any(u_before):
            p = p + delay * u_before
            q = model.inverse(p, q)
        p = p + (T - delay) * u
        q = model.inverse(p, q)
        expected.append(q)
        u_before = u
    np.testing.assert_allclose(np.asarray(trace.q), np.asarray(expected), rtol=0, atol=1e-10)
    # The delay costs the dead-beat step its one-period convergence; the loop still converges.
    assert 1e-12 < trace.error_norm[-1] < 1e-3 * trace.error_norm[0]


# -- 10: the sweep's worst seed and the heatmap's axes ---------------------------------------------
def row(latency, loss, seed, *, final, reach=None, status="ok", diverged_after=None):
    return {"strategy": "offline", "latency_ms": latency, "loss": loss, "loss_model": "bernoulli", "hold": "period",
            "compensation": "none", "seed": seed, "status": status, "final_error": final, "time_to_1e-6_s": reach,
            "converged": status == "ok" and final < 1e-6, "diverged_after_s": diverged_after}


def test_the_sweep_reports_the_worst_seed():
    axes = sweep.SweepAxes(latencies_ms=(0.0,), losses=(0.3,), loss_models=("bernoulli",), holds=("period",),
                           strategies=("offline",), seeds=(0, 1, 2))
    cells = [
        [row(0.0, 0.3, 0, final=1e-9, reach=0.2), row(0.0, 0.3, 1, final=1e-8, reach=0.3),
         row(0.0, 0.3, 2, final=1e-10, reach=0.1)],  # all converge: the slowest, 0.30 s
        [row(0.0, 0.3, 0, final=1e-9, reach=0.2), row(0.0, 0.3, 1, final=2e-3)],  # one never does
        [row(0.0, 0.3, 0, final=3e-3), row(0.0, 0.3, 1, final=2e-3)],  # neither: the larger |e|
        [row(0.0, 0.3, 0, final=1e-9, reach=0.2),
         row(0.0, 0.3, 1, final=5.0, status="diverged", diverged_after=0.07)],
    ]
    # The worst seed of each cell, by hand: the slowest; the one that never converged; the
    # larger final |e|; the one that diverged.
    worst = [(stats["worst_seed"], stats["worst"]) for stats in map(sweep.cell_stats, cells)]
    assert worst == [(1, "0.30 s"), (1, "never (2.0e-03)"), (0, "never (3.0e-03)"), (1, "DIVERGED (0.07 s)")]
    # The stats table says the same in its last column.
    table = sweep.stats_table(cells[0], axes).splitlines()[-1]
    assert table.rstrip().endswith("1: 0.30 s")


def test_the_heatmap_grid_is_latency_by_loss():
    """2 latencies x 3 losses, every cell its own final |e|: value [i, j] is latency i, loss j."""
    axes = sweep.SweepAxes(latencies_ms=(0.0, 20.0), losses=(0.0, 0.1, 0.3), loss_models=("bernoulli",),
                           holds=("period",), strategies=("offline",), seeds=(0,))
    finals = {(0.0, 0.0): 1e-9, (0.0, 0.1): 2e-9, (0.0, 0.3): 3e-9, (20.0, 0.0): 4e-9, (20.0, 0.1): 5e-9,
              (20.0, 0.3): 6e-3}
    block = [row(lat, loss, 0, final=f, reach=None if f > 1e-6 else 0.01 * (1 + 3 * i + j))
             for (i, lat) in enumerate(axes.latencies_ms) for (j, loss) in enumerate(axes.losses)
             for f in [finals[(lat, loss)]]]
    final, reach, words, times = sweep_heatmaps._grid_values(block, axes)
    assert final.shape == (2, 3)
    for i, lat in enumerate(axes.latencies_ms):
        for j, loss in enumerate(axes.losses):
            assert final[i, j] == finals[(lat, loss)]
            assert words[i, j] == f"{finals[(lat, loss)]:.1e}"
    assert math.isnan(reach[1, 2]) and times[1, 2] == "never"
    assert reach[0, 1] == pytest.approx(0.02) and reach[1, 0] == pytest.approx(0.04)


# -- 11: the report's counts ----------------------------------------------------------------------
def test_missed_periods_by_hand():
    """4 periods, three robots. Robot 1 gets sample 2's command 0.012 s late (> T), robot 3
    never gets sample 3's: periods 2 and 3 did not close, 0 and 1 did."""
    on_time = [[h, 0.004] for h in range(4)]
    robot_1 = [[0, 0.004], [1, 0.004], [2, 0.012], [3, 0.004]]
    robot_3 = [[0, 0.004], [1, 0.004], [2, 0.004]]
    assert report.missed_periods([robot_1, on_time, robot_3], period_s=T, periods=4) == 2
    assert report.missed_periods([on_time, on_time, on_time], period_s=T, periods=4) == 0
    assert report.missed_periods([[], on_time, on_time], period_s=T, periods=4) == 4
    assert report.missed_periods([[[4, 0.001]], on_time, on_time], period_s=T, periods=4) == 4  # h = N is no period


def test_time_to_error_is_the_first_sample_below():
    trace = Trace(strategy="offline", period_s=T, t_s=[0.0, 0.01, 0.02, 0.03, 0.04], q=[[0.0] * 9] * 5,
                  error_norm=[0.3, 1e-3, 9e-7, 1e-5, 1e-9], gain_per_s=[1.0] * 4, u=[[0.0] * 9] * 4)
    assert trace.time_to_error_s(1e-6) == 0.02
    assert trace.time_to_error_s(1e-8) == 0.04
    assert trace.time_to_error_s(1e-12) is None
    assert trace.time_to_error_s(1.0) == 0.0


# -- a sim-time livelock fails instead of hanging --------------------------------------------------
def test_a_node_that_asks_for_the_instant_it_was_just_granted_again_and_again_fails_the_clock():
    """An agent whose watchdog never fires asks to be woken at the same past instant forever:
    the clock gives up after a bounded number of grants at that instant, naming it."""
    scheduler = Scheduler({"agent": [], "plant": []}, end_s=1.0)
    scheduler.next_grant()
    scheduler.done("agent", [], 0.05)
    scheduler.done("plant", [], None)
    grants = 0
    with pytest.raises(ClockStuck, match=r"stuck at t = 0.05 s: 1000 grants in a row at this instant, the last to agent"):
        while grants < 5000:
            grant = scheduler.next_grant()
            grants += 1
            assert (grant.t_s, set(grant.work)) == (0.05, {"agent"})
            scheduler.done("agent", [], 0.05)
    assert grants == 1000


def test_a_node_that_asks_to_be_woken_in_the_past_fails_the_clock():
    scheduler = Scheduler({"agent": [], "plant": []}, end_s=1.0)
    scheduler.next_grant()
    scheduler.done("agent", [], 0.05)
    scheduler.done("plant", [], None)
    assert scheduler.next_grant().t_s == 0.05
    scheduler.done("agent", [], 0.02)
    with pytest.raises(ClockStuck, match=r"cannot go back: agent due at t = 0.02 s, after the clock granted t = 0.05 s"):
        scheduler.next_grant()
