"""The online planner's prediction of the dynamic response (issue 23 item 4,
agents/dynamic_response.py, docs/dynamic.md) and starts nobody chose ([initial] random_radius)."""

from __future__ import annotations

import numpy as np
import pytest

from skytow.agents import dynamic_response as dr
from skytow.plant import dynamic_stability as ds
from skytow.plant.dynamic_plant import DynamicParams
from skytow.plant.model import FlyCrane
from skytow.system import build, simulate
from skytow.system import scenario as scenarios

MODEL = FlyCrane()
Q_REF = np.array([np.deg2rad(75.0)] * 3 + [0.5, 0.5, 0.0, 0.0, 0.0, 0.0])
FAR = "scenarios/paper-far-online.toml"
T = 0.01


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    """Each test its own analysis cache (the user's is never touched)."""
    monkeypatch.setenv("SKYTOW_CACHE_DIR", str(tmp_path / "cache"))
    build._dynamic_gain.cache_clear()
    build._response_design.cache_clear()
    yield
    build._dynamic_gain.cache_clear()
    build._response_design.cache_clear()


@pytest.fixture(scope="module")
def design_6ms():
    return dr.design(MODEL, Q_REF, DynamicParams(), T, 0.006)


def _closed_loop(design, lin, delay_s):
    """The linear plant (the command ``delay_s`` after its sample) under the filter and the
    gain: the state [y, u_prev, y_hat]."""
    a, b_1, b_2 = ds.period_map(lin, T, delay_s)
    n, m = b_2.shape
    k_y, k_u = design.k[:, :n], design.k[:, n:]
    lc = design.l @ design.c
    ic = np.eye(n) - lc
    u = np.hstack([-k_y @ lc, -k_u, -k_y @ ic])  # u_h as a row of the state
    z = np.zeros((2 * n + m, 2 * n + m))
    z[:n] = np.hstack([a, b_1, np.zeros((n, n))]) + b_2 @ u
    z[n:n + m] = u
    z[n + m:] = np.hstack([design.a @ lc, design.b_1, design.a @ ic]) + design.b_2 @ u
    return z


def _reduced(design):
    lin = ds.linearise(MODEL, Q_REF, DynamicParams())
    basis = dr.reduced_basis(MODEL, Q_REF, DynamicParams(), lin)
    return ds.Linearisation(a_c=basis.T @ lin.a_c @ basis, b_c=basis.T @ lin.b_c, c=lin.c @ basis,
                            jacobian=lin.jacobian), basis


def test_the_reduced_model_leaves_out_only_the_quaternion_norm_and_the_unread_observer(design_6ms):
    """67 states less the norm (1) and the static feedforward's unread observer (9): 57, and the
    reduced period map's output is the full one's for a state in the reduced space."""
    lin = ds.linearise(MODEL, Q_REF, DynamicParams())
    reduced, basis = _reduced(design_6ms)
    assert basis.shape == (67, 57) and np.allclose(basis.T @ basis, np.eye(57), atol=1e-12)
    rng = np.random.default_rng(0)
    z = rng.standard_normal(57) * 1e-3
    full = ds.period_map(lin, T, 0.006)[0] @ (basis @ z)
    assert np.allclose(lin.c @ full, reduced.c @ (design_6ms.a @ z), atol=1e-9)


def test_the_filter_recovers_the_linear_plant_s_state(design_6ms):
    """Fed the linear model's own output and commands, the prediction converges to its state
    from a wrong start (|y| 6.6e-3) at the filter's rate (0.907 per sample): 9.5e-11 after
    200 samples, its predicted output to about 1e-12."""
    d = design_6ms
    rng = np.random.default_rng(1)
    y = rng.standard_normal(d.a.shape[0]) * 1e-3
    predictor = dr.ResponsePredictor(d, Q_REF)
    u_prev = np.zeros(9)
    for h in range(200):
        predictor.measure(h, Q_REF + d.c @ y)
        u = rng.standard_normal(9) * 1e-3
        predictor.sent(u)
        y = d.a @ y + d.b_1 @ u_prev + d.b_2 @ u
        u_prev = u
    assert np.linalg.norm(predictor.y - y) < 1e-9 and np.linalg.norm(d.c @ (predictor.y - y)) < 1e-11
    assert d.rate_filter == pytest.approx(0.907, abs=0.001)


def test_a_lost_sample_is_predicted_through_with_no_command(design_6ms):
    d = design_6ms
    predictor = dr.ResponsePredictor(d, Q_REF)
    predictor.measure(0, Q_REF + 1e-4)
    u = np.full(9, 1e-3)
    predictor.sent(u)
    y, before = predictor.y.copy(), predictor.lost_samples
    predictor.measure(2, Q_REF + 1e-4)  # sample 1 never came
    expected = d.a @ y + d.b_1 @ u  # through sample 1 with u_1 = 0 (the robots' hold expired)
    e = np.full(9, 1e-4)
    assert predictor.lost_samples == before + 1
    assert np.allclose(predictor.y, expected + d.l @ (e - d.c @ expected), rtol=0, atol=1e-15)


@pytest.mark.parametrize("true_delay_s", [0.004, 0.006, 0.008])
def test_the_predicted_response_beats_the_best_proportional_gain_at_3_ms(design_6ms, true_delay_s):
    """On the linearised plant with the online loop's 6 ms (two hops of 3 ms), and with 4 or
    8 ms against it (1 ms of jitter per hop): the filter and the gain decay faster than the
    best proportional kT of plant.dynamic_stability at that delay (0.959 per period at 6 ms)."""
    reduced, _ = _reduced(design_6ms)
    eigenvalues = np.linalg.eigvals(_closed_loop(design_6ms, reduced, true_delay_s))
    rate = float(np.max(np.abs(eigenvalues[np.abs(eigenvalues - 1) > ds.NEUTRAL])))
    lin = ds.linearise(MODEL, Q_REF, DynamicParams())
    best = ds.analyse(MODEL, Q_REF, DynamicParams(), T, delay_s=true_delay_s, periods=False).rate_best
    assert rate < best - 0.03, (rate, best)
    assert lin is not None


def test_the_predictor_is_only_on_the_dynamic_plant_s_regulation_without_prediction():
    far = scenarios.load(FAR)
    assert build.response_predictor(far) is None  # the kinematic plant: the paper's planner, bit for bit
    dynamic = scenarios.with_overrides(far, {"plant": {"model": "dynamic"}})
    assert build.response_predictor(scenarios.with_overrides(dynamic, {"control": {"compensation": "predict"}})) is None
    assert isinstance(build.response_predictor(dynamic), dr.ResponsePredictor)
    law = build.behaviour("planner", dynamic, "online", 1.0).law
    assert law.predictor is not None
    assert build.behaviour("planner", far, "online", 1.0).law.__class__.__name__ == "OnlinePlannerLaw"


def test_the_design_is_cached_by_content():
    first = dr.cached_design(MODEL, Q_REF, DynamicParams(), T, 0.006)
    files = list(ds.cache_dir().glob("response-*.json"))
    again = dr.cached_design(MODEL, Q_REF, DynamicParams(), T, 0.006)
    assert len(files) == 1 and np.array_equal(first.k, again.k) and np.array_equal(first.l, again.l)
    dr.cached_design(MODEL, Q_REF, DynamicParams(), T, 0.003)
    assert len(list(ds.cache_dir().glob("response-*.json"))) == 2


def test_the_far_online_run_meets_the_goal_at_3_ms_and_5_percent_loss():
    """Issue 23's goal under the network (in process, sim time, network seed 0): online
    |e| < 1e-6 in <= 3 s (docs/dynamic.md prints 2.33 s; 3.68 s with the capped law alone),
    no slack, no saturation, every tension above the margin."""
    s = scenarios.with_overrides(scenarios.load(FAR), {
        "control": {"periods": 300}, "plant": {"model": "dynamic"},
        "network": {"latency_ms": 3.0, "loss": 0.05, "seed": 0}})
    trace, runners = simulate.simulate_sampled(s, "online", build.design_gain(s).gain_per_s)
    stats = runners["plant"].behaviour.stats()["dynamic"]
    assert trace.time_to_error_s() <= 3.0
    assert stats["slack_events"] == [] and max(stats["thrust_saturated_fraction"]) == 0.0
    assert min(stats["min_tension_n"]) > s.plant.tension_margin_n and stats["feasible"]
    predictor = runners["planner"].behaviour.law.predictor
    assert predictor.lost_samples > 0  # the loss reached the planner
    assert 50 < predictor.predicted_samples < 250  # the tail, from |e| < 1e-3 on (1.86 s of 3 s)


# -- starts nobody chose ----------------------------------------------------------------------------------
def test_a_random_start_is_seeded_inside_its_ball_and_admissible():
    base = scenarios.load(FAR)
    draws = [scenarios.with_overrides(base, {"initial": {"random_radius": 0.4, "seed": seed}}) for seed in range(8)]
    errors = [s.q0 - s.q_ref for s in draws]
    assert all(np.linalg.norm(e) <= 0.4 for e in errors)
    assert len({tuple(e) for e in errors}) == 8
    again = scenarios.with_overrides(base, {"initial": {"random_radius": 0.4, "seed": 3}})
    assert np.array_equal(again.q0, draws[3].q0)
    assert all(np.min(s.system_model.cable_tensions(s.q0)) >= scenarios.RANDOM_MIN_TENSION_N for s in draws)


def test_a_random_start_refuses_a_second_initial_condition_and_a_bad_radius():
    base = scenarios.load(FAR)
    with pytest.raises(scenarios.ScenarioError, match=r"\[initial\]: give one of q0, e0 or random_radius, not e0 and "
                                                      r"random_radius"):
        scenarios.with_overrides(base, {"initial": {"e0": (0.0,) * 9, "random_radius": 0.1}})
    with pytest.raises(scenarios.ScenarioError, match=r"\[initial\] random_radius: expected a positive number"):
        scenarios.with_overrides(base, {"initial": {"random_radius": -0.1}})
    with pytest.raises(scenarios.ScenarioError, match=r"\[initial\] seed: expected an integer"):
        scenarios.with_overrides(base, {"initial": {"random_radius": 0.1, "seed": 1.5}})


RANDOM_START = """[scenario]
name = "dynamic-random"
[initial]
random_radius = 0.4
seed = 5
[control]
periods = 400
mu = 0.5
[plant]
model = "dynamic"
"""


@pytest.mark.live
def test_both_strategies_as_processes_reach_the_reference_from_a_random_start(tmp_path):
    """Issue 23's "Done when": from a start drawn by the scenario (|e0| = 0.400, seed 5) and a
    scenario gain above the dynamic limit (mu = 0.5: kT 1, capped), both strategies as six
    processes over Zenoh (sim time) reach |e| < 1e-6 within 4 s of simulated time (in process
    2.65 s offline, 2.27 s online), no slack, no saturation, every tension above the margin."""
    from skytow.cli.main import main

    path = tmp_path / "dynamic-random.toml"
    path.write_text(RANDOM_START)
    assert main(["run", str(path), "--quiet", "--out", str(tmp_path), "--run-id", "random-start"]) == 0
    import json

    summary = json.loads((tmp_path / "random-start" / "summary.json").read_text())["scenarios"][0]
    gain = summary["offline_gain"]
    assert gain["requested_gain_per_s"] == pytest.approx(100.0) and gain["dynamic_cap_per_s"] < 50.0
    for strategy in ("offline", "online"):
        run = summary["strategies"][strategy]
        plant = run["plant"]
        assert run["time_to_1e-6_s"] is not None and run["time_to_1e-6_s"] <= 4.0, strategy
        assert plant["slack_events"] == [] and max(plant["thrust_saturated_fraction"]) == 0.0
        assert min(plant["min_tension_n"]) > 0.2 and plant["feasible"]


def test_a_noisy_sensor_makes_the_filter_trust_its_model_more(design_6ms):
    """[sensor] noise_std is the filter's measurement noise: at 1e-3 its gain is smaller and
    its error decays more slowly than with the exact sensor's."""
    noisy = dr.design(MODEL, Q_REF, DynamicParams(), T, 0.006, noise_std=1e-3)
    assert np.linalg.norm(noisy.l) < np.linalg.norm(design_6ms.l)
    assert noisy.rate_filter > design_6ms.rate_filter
    assert np.array_equal(noisy.k, design_6ms.k)  # the gain is the model's, not the sensor's
