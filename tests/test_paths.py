"""Transport along a path (docs/paths.md): the reference, the tracking laws' oracles,
the path check's rejections, waypoint mode, and one path run as processes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skytow.agents.laws import TrackingAgentLaw, TrackingPlannerLaw
from skytow.agents.reference import Reference
from skytow.system import build, scenario as scenarios, simulate
from skytow.results import pathcheck
from skytow.system.scenario import ScenarioError

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
R1 = SCENARIOS / "path-r1-constant-velocity.toml"
R2 = SCENARIOS / "path-r2-point-to-point.toml"
R3 = SCENARIOS / "path-r3-circle.toml"
LONG = SCENARIOS / "path-long-transport.toml"
ALPHA = float(np.deg2rad(75.0))
START = [ALPHA] * 3 + [0.5, 0.5, 0.0, 0.0, 0.0, 0.0]
RUN_TIMEOUT_S = 240


def load(file: Path, **overrides) -> scenarios.Scenario:
    return scenarios.with_overrides(scenarios.load(file), overrides)


def stacked_command(laws, q, t):
    return np.concatenate([law.command(q, t) for law in laws])


def kinematic_step(model, q, u, period):
    """The kinematic plant over one period: p moves by u T on straight lines, q follows."""
    return model.inverse(model.positions(q) + period * u, q)


def z_of(model, reference, q, t):
    return model.positions(q) - model.positions(reference.q(t))


# -- the reference ------------------------------------------------------------------------

@pytest.mark.parametrize("path", [R1, R2, R3, LONG])
def test_reference_passes_its_waypoints_and_its_derivative_is_the_finite_difference(path):
    scenario = load(path)
    reference = scenario.trajectory()
    for waypoint, t in zip(scenario.path.waypoints, scenario.path.times_s):
        np.testing.assert_allclose(reference.q(t), waypoint, atol=1e-12)
    step = 1e-6
    for t in np.linspace(0.05, reference.end_s - 0.05, 17):
        central = (reference.q(t + step) - reference.q(t - step)) / (2 * step)
        np.testing.assert_allclose(reference.dq(t), central, atol=1e-7)
        second = (reference.dq(t + step) - reference.dq(t - step)) / (2 * step)
        np.testing.assert_allclose(reference.ddq(t), second, atol=1e-5)


def test_spline_and_quintic_are_at_rest_at_their_ends_and_c2_at_interior_waypoints():
    reference = load(LONG).trajectory()
    for t in (0.0, reference.end_s):
        np.testing.assert_allclose(reference.dq(t), 0.0, atol=1e-12)
    for t in (4.0, 8.0, 10.5, 12.5, 16.0):  # interior waypoints: velocity and acceleration continuous
        np.testing.assert_allclose(reference.ddq(t - 1e-9), reference.ddq(t + 1e-9), atol=1e-6)
    quintic = load(R2).trajectory()
    for t in (0.0, 5.0):
        np.testing.assert_allclose(quintic.dq(t), 0.0, atol=1e-12)
        np.testing.assert_allclose(quintic.ddq(t), 0.0, atol=1e-12)


def test_r3_is_a_circle_of_radius_half_a_metre():
    reference = load(R3).trajectory()
    xy = np.array([reference.q(t)[3:5] for t in np.linspace(0, 5, 101)])
    np.testing.assert_allclose(np.linalg.norm(xy - [0.0, 0.5], axis=1), 0.5, atol=1e-12)
    np.testing.assert_allclose(np.rad2deg(reference.q(1.25)[0]), 80.0, atol=1e-9)


# -- oracle 1: e(0) = 0 stays 0 at the samples, both laws, through the runtime -------------

@pytest.mark.parametrize("path", [R1, R2, R3])
@pytest.mark.parametrize("strategy", ["offline", "online"])
def test_oracle_1_zero_initial_error_stays_zero_on_the_kinematic_plant(path, strategy):
    scenario = load(path)
    gain = build.design_gain(scenario).gain_per_s
    trace, _ = simulate.simulate_sampled(scenario, strategy, gain)
    assert trace.tracking_error[0] == 0.0
    assert max(trace.tracking_error) < 1e-9
    reference = scenario.trajectory()
    np.testing.assert_allclose(trace.reference, [reference.q(t) for t in trace.t_s], atol=0)
    # The load did move along the path (not a test of a load at rest).
    assert max(np.linalg.norm(np.asarray(trace.q) - trace.q[0], axis=1)) > 0.3


# -- oracles 2 and 3: the rate |1 - kT| of z, from |e_0| = 1e-4 ------------------------------

def _z_ratios(k_t: float, steps: int, *, e0_norm=1e-4, path=R3):
    scenario = load(path)
    model, reference, period = build.model_for(scenario), scenario.trajectory(), scenario.control.period_s
    laws = [TrackingAgentLaw(model, reference, k_t / period, robot, period) for robot in (1, 2, 3)]
    direction = np.array([1.0, -0.5, 0.3, 0.8, -0.6, 0.4, 0.2, -0.3, 0.5])
    t0 = 1.0  # on the curved part of the circle
    q = reference.q(t0) + e0_norm * direction / np.linalg.norm(direction)
    zs, es = [], []
    for h in range(steps + 1):
        t = t0 + h * period
        zs.append(z_of(model, reference, q, t))
        es.append(np.linalg.norm(q - reference.q(t)))
        q = kinematic_step(model, q, stacked_command(laws, q, t), period)
    return zs, np.asarray(es)


@pytest.mark.parametrize("k_t", [0.25, 0.5, 1.5])
def test_oracle_2_z_contracts_at_the_rate_one_minus_kt(k_t):
    zs, _ = _z_ratios(k_t, 6)
    ratios = [np.linalg.norm(b) / np.linalg.norm(a) for a, b in zip(zs, zs[1:])]
    np.testing.assert_allclose(ratios, abs(1 - k_t), atol=1e-3)


def test_oracle_2_dead_beat_at_kt_one_is_quadratic():
    _, errors = _z_ratios(1.0, 2)
    assert errors[1] / errors[0] ** 2 < 10
    assert errors[1] < 1e-6


def test_oracle_3_kt_2_2_grows_by_1_2_and_kt_1_9_converges_alternating():
    zs, _ = _z_ratios(2.2, 8)
    ratios = [np.linalg.norm(b) / np.linalg.norm(a) for a, b in zip(zs, zs[1:])]
    np.testing.assert_allclose(ratios, 1.2, atol=1e-2)
    zs, _ = _z_ratios(1.9, 8)
    norms = [np.linalg.norm(z) for z in zs]
    assert all(b < a for a, b in zip(norms, norms[1:]))
    signs = [np.sign(z[3]) for z in zs]
    assert all(a == -b for a, b in zip(signs, signs[1:]))


# -- oracle 4: the steady lag without the feedforward -----------------------------------------

def test_oracle_4_r1_without_feedforward_lags_by_dp_over_k_and_with_it_not_at_all():
    scenario = load(R1, path={"feedforward": False})
    model, reference = build.model_for(scenario), scenario.trajectory()
    gain = build.design_gain(scenario).gain_per_s
    trace, _ = simulate.simulate_sampled(scenario, "offline", gain)
    t_end = trace.t_s[-1]
    z = z_of(model, reference, np.asarray(trace.q[-1]), t_end)
    robot_speed = np.linalg.norm(model.jacobian(reference.q(t_end)) @ reference.dq(t_end))
    assert robot_speed == pytest.approx(0.2 * np.sqrt(3), rel=1e-12)
    assert np.linalg.norm(z) == pytest.approx(robot_speed / gain, rel=0.01)
    with_ff, _ = simulate.simulate_sampled(load(R1), "offline", gain)
    assert max(with_ff.tracking_error) < 1e-9


# -- oracle 5: the robots' own rows stack to the centralized law --------------------------------

def test_oracle_5_stacked_local_commands_equal_the_centralized_ones():
    scenario = load(R3)
    model, reference, period = build.model_for(scenario), scenario.trajectory(), scenario.control.period_s
    gain = 25.0
    laws = [TrackingAgentLaw(model, reference, gain, robot, period) for robot in (1, 2, 3)]
    rng = np.random.default_rng(4)
    for t in rng.uniform(0, 5, 10):
        q = reference.q(t) + 0.02 * rng.standard_normal(9)
        centralized = ((model.positions(reference.q(t + period)) - model.positions(reference.q(t))) / period
                       - gain * model.jacobian(q) @ (q - reference.q(t)))
        np.testing.assert_allclose(stacked_command(laws, q, t), centralized, rtol=0, atol=1e-12)
        np.testing.assert_allclose(laws[0].command_all(q, t), centralized, rtol=0, atol=1e-12)


# -- the centralized comparator (3.4) ----------------------------------------------------------

def test_comparator_predicts_the_kinematic_plant_exactly_and_beats_the_static_gain():
    scenario = load(R3)
    model, reference, period = build.model_for(scenario), scenario.trajectory(), scenario.control.period_s
    planner = TrackingPlannerLaw(model, reference, period)
    static = [TrackingAgentLaw(model, reference, 25.2, robot, period) for robot in (1, 2, 3)]
    rng = np.random.default_rng(7)
    for t in (0.5, 2.0, 3.7):
        q = reference.q(t) + 0.02 * rng.standard_normal(9)
        plan = planner.plan(q, t)
        assert 0.0 <= plan.gain_per_s <= 2.0 / period
        q_next = kinematic_step(model, q, plan.u, period)
        achieved = np.linalg.norm(q_next - reference.q(t + period))
        assert achieved == pytest.approx(plan.search.e_norm, abs=1e-9)
        offline_next = kinematic_step(model, q, stacked_command(static, q, t), period)
        assert achieved <= np.linalg.norm(offline_next - reference.q(t + period)) + 1e-12
        assert achieved < 0.1 * np.linalg.norm(q - reference.q(t))


# -- delay compensation with a path -------------------------------------------------------------

@pytest.mark.parametrize("strategy", ["offline", "online"])
def test_with_prediction_a_20_ms_loop_tracks_exactly_after_the_first_budget(strategy):
    """Commands apply at t_h + d with the feedforward of that instant and the feedback on the
    configuration predicted for it: after the start (the robots wait d before the first
    command) z vanishes at the instants of application, and between them only the chord of the
    reference is left (sampling at t_h, half-way for d = 2T is at an application instant)."""
    scenario = load(R3, network={"latency_ms": 10.0}, control={"compensation": "predict", "periods": 300})
    gain = build.design_gain(scenario).gain_per_s
    trace, _ = simulate.simulate_sampled(scenario, strategy, gain)
    errors = np.asarray(trace.tracking_error)
    assert errors[1] > 1e-4  # the start: nothing applied before t = d
    assert errors[-100:].max() < 1e-9


# -- the path check ----------------------------------------------------------------------------

def test_path_check_reports_the_walk_of_r3():
    report = pathcheck.check_path(load(R3))
    assert report.ok
    assert report.points == 5001
    assert 0.3 < report.sigma_min < 0.46 and report.min_tension_n > 0
    # The circle's robot speed: 2 pi 0.2 x 0.5 m = 0.63 m/s for the load, more for a robot.
    assert 0.6 < report.max_speed_m_s < 0.7
    assert 0 < report.intersample_max < 1e-4


def _path(waypoints, times, **extra):
    return {"path": {"waypoints": waypoints, "times_s": times, "interpolation": "quintic", **extra},
            "control": {"periods": 100}}


def test_a_path_needing_a_negative_tension_is_rejected_naming_time_and_cable():
    rolled = START[:6] + [0.4, 0.0, 0.0]
    scenario = scenarios.from_dict(_path([START, rolled], [0.0, 1.0]))
    report = pathcheck.check_path(scenario)
    assert not report.ok
    (problem,) = report.problems
    assert "negative tension" in problem and "cable" in problem and "at t = " in problem
    with pytest.raises(ScenarioError, match="rejected before any process starts: negative tension"):
        pathcheck.require_feasible(scenario)


def test_a_path_through_a_singularity_is_rejected_naming_the_time():
    bent = [1.9] * 3 + START[3:]
    scenario = scenarios.from_dict(_path([START, bent], [0.0, 1.0]))
    problems = pathcheck.check_path(scenario).problems
    assert any(p.startswith("singular: sigma_min(A)") and "at t = " in p for p in problems), problems


def test_a_path_over_the_speed_limit_is_rejected_naming_the_robot():
    far = START[:3] + [2.5, 0.5, 0.0, 0.0, 0.0, 0.0]
    scenario = scenarios.from_dict(_path([START, far], [0.0, 1.0], max_speed_m_s=1.0))
    (problem,) = pathcheck.check_path(scenario).problems
    assert problem.startswith("too fast: robot") and "max_speed_m_s = 1" in problem


def test_simulate_and_run_refuse_an_infeasible_path_before_anything_starts(tmp_path):
    rolled = START[:6] + [0.4, 0.0, 0.0]
    path = tmp_path / "rolled.toml"
    path.write_text(f"[path]\nwaypoints = [{START}, {rolled}]\ntimes_s = [0.0, 1.0]\ninterpolation = \"quintic\"\n"
                    "[control]\nperiods = 100\nmu = 1.98\n")
    for command in ("simulate", "run"):
        result = subprocess.run([sys.executable, "-m", "skytow.cli.main", command, str(path), "--out",
                                 str(tmp_path / command)], capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert result.returncode == 2, result.stderr
        assert "rejected before any process starts: negative tension" in result.stderr
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").rglob("trace-*.csv"))


# -- scenario validation -------------------------------------------------------------------------

@pytest.mark.parametrize("table, message", [
    ({"waypoints": [START], "times_s": [0.0], "speed": 1}, "unknown key 'speed' in \\[path\\]"),
    ({"waypoints": [[1, 2, 3]], "times_s": [0.0]}, "\\[path\\] waypoints: expected a list of configurations of 9"),
    ({"waypoints": [START, START]}, "\\[path\\] waypoints need times_s"),
    ({"waypoints": [START, START], "times_s": [0.0]}, "times_s: expected one time per waypoint"),
    ({"waypoints": [START, START], "times_s": [0.0, 0.0]}, "strictly increasing"),
    ({"waypoints": [START, START], "times_s": [1.0, 2.0]}, "the first waypoint is the start"),
    ({"waypoints": [START, START, START], "times_s": [0, 1, 2], "interpolation": "linear"}, "exactly 2 waypoints"),
    ({"waypoints": [START], "times_s": [0.0], "mode": "follow"}, "\\[path\\] mode: expected one of track, waypoints"),
    ({"waypoints": [START], "times_s": [0.0, float("nan")]}, "\\[path\\] times_s: expected a finite number"),
])
def test_bad_path_tables_are_named(table, message):
    with pytest.raises(ScenarioError, match=message):
        scenarios.from_dict({"path": table})


def test_a_path_starts_on_the_path_unless_an_initial_condition_is_given():
    scenario = load(R2)
    np.testing.assert_array_equal(scenario.q0, scenario.trajectory().q(0.0))
    offset = load(R2, initial={"e0": [0.01] * 9})
    np.testing.assert_allclose(offset.q0, scenario.q_ref + 0.01)


# -- waypoint mode ------------------------------------------------------------------------------

@pytest.mark.parametrize("strategy", ["offline", "online"])
def test_waypoint_mode_visits_every_waypoint_and_ends_at_the_last(strategy):
    scenario = load(SCENARIOS / "path-waypoints.toml", control={"periods": 80})
    gain = build.design_gain(scenario).gain_per_s
    trace, runners = simulate.simulate_sampled(scenario, strategy, gain)
    law = runners["agent-1" if strategy == "offline" else "planner"].behaviour.law
    assert [index for _, index in law.sequence.switches] == [1, 2, 3]
    assert trace.error_norm[-1] < 1e-6  # the error is to the last waypoint
    waypoints = np.asarray(scenario.path.waypoints)
    for index in (1, 2):  # each intermediate waypoint was passed within the switch radius
        closest = min(np.linalg.norm(np.asarray(q) - waypoints[index]) for q in trace.q)
        assert closest < scenario.path.switch_radius


def test_waypoints_farther_apart_than_the_design_radius_are_rejected():
    far = START[:3] + [1.5, 0.5, 0.0, 0.0, 0.0, 0.0]
    scenario = scenarios.from_dict({"path": {"waypoints": [START, far], "mode": "waypoints"},
                                    "control": {"radius": 0.5}})
    (problem,) = pathcheck.check_path(scenario).problems
    assert problem.startswith("waypoint 1 is 1 from waypoint 0, beyond the offline gain's design radius")


# -- as processes ---------------------------------------------------------------------------------

def test_r1_as_processes_equals_the_in_process_run(tmp_path):
    result = subprocess.run([sys.executable, "-m", "skytow.cli.main", "run", str(R1), "--periods", "40",
                             "--out", str(tmp_path), "--json"], capture_output=True, text=True,
                            timeout=RUN_TIMEOUT_S, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads(result.stdout)
    (part,) = summary["scenarios"]
    scenario = load(R1, control={"periods": 40})
    gain = part["offline_gain"]["gain_per_s"]
    for strategy, block in part["strategies"].items():
        trace, _ = simulate.simulate_sampled(scenario, strategy, gain)
        assert len(block["reference"]) == 41 and len(block["reference"][0]) == 9
        np.testing.assert_allclose(block["tracking_error"], trace.tracking_error, rtol=0, atol=1e-12)
        np.testing.assert_allclose(block["reference"], trace.reference, rtol=0, atol=0)
        assert block["tracking"]["max"] < 1e-9
    assert Path(part["tracking_plot"]).is_file()
    assert Path(part["path_plot"]).name == "path3d.png" and Path(part["path_plot"]).is_file()
    # 40 periods end at 0.4 s, long before R1's last waypoint (5 s): the path is never covered.
    assert all(block["tracking"]["cover_s"] is None for block in part["strategies"].values())
    from rerun.chunk import RrdReader

    ghost = [c for c in RrdReader(summary["recording"]).stream() if not c.is_static
             and c.entity_path == f"/{part['scenario']}/offline/world/ghost/platform"]
    assert sum(c.num_rows for c in ghost) == 41


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("path-*.toml")), ids=lambda p: p.stem)
def test_every_shipped_path_scenario_loads_and_passes_its_check(path):
    scenario = scenarios.load(path)
    assert scenario.scenario.name == path.stem and scenario.has_path
    assert pathcheck.check_path(scenario, intersample=False).ok


@pytest.mark.parametrize("path", [R3, SCENARIOS / "path-waypoints.toml"], ids=lambda p: p.stem)
def test_a_path_scenario_round_trips_through_its_resolved_json(path, tmp_path):
    scenario = scenarios.load(path)
    (tmp_path / "scenario.json").write_text(scenario.to_json())
    assert scenarios.load(tmp_path / "scenario.json") == scenario


def test_comparator_gauss_newton_finds_the_bounded_search_s_minimum():
    """The fast comparator (Gauss-Newton in k) against the slow, obvious one (scipy's bounded
    scalar search over [0, 2/T]) on the same configurations: the same predicted |e_(h+1)|."""
    scenario = load(R3)
    model, reference, period = build.model_for(scenario), scenario.trajectory(), scenario.control.period_s
    planner = TrackingPlannerLaw(model, reference, period)
    rng = np.random.default_rng(11)
    for t in rng.uniform(0, 5, 6):
        q = reference.q(t) + 0.03 * rng.standard_normal(9)
        plan = planner.plan(q, t)
        slow_gain = planner._bounded_search(q, t)
        slow_error = planner.predicted_error(q, t, slow_gain)[0]
        assert plan.search.e_norm <= slow_error + 1e-9
        assert plan.gain_per_s == pytest.approx(slow_gain, rel=1e-3)


# -- time to cover the path, the 3D plot -------------------------------------------------

def _trace(t_s, errors, end_s):
    from skytow.system.trace import Trace

    return Trace(strategy="offline", period_s=0.1, t_s=t_s, q=[[0.0] * 9] * len(t_s), error_norm=errors,
                 gain_per_s=[None] * (len(t_s) - 1), u=[[0.0] * 9] * (len(t_s) - 1),
                 reference=[[0.0] * 9] * len(t_s), tracking_error=errors, reference_end_s=end_s)


def test_time_to_cover_is_the_first_sample_at_or_after_the_last_waypoint_time_below_1e_6():
    t_s = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    # Below 1e-6 at 0.1 s (before the end, does not count), above at the end time 0.3, below at 0.4.
    errors = [1e-3, 1e-7, 1e-7, 2e-6, 5e-7, 1e-8]
    assert _trace(t_s, errors, 0.3).time_to_cover_s() == 0.4
    # 0.1 + 0.1 + 0.1 is 0.30000000000000004 > 0.3: the sample at the end time still counts.
    assert _trace(t_s, [1e-3, 1e-3, 1e-3, 1e-7, 1e-7, 1e-7], 0.1 + 0.1 + 0.1).time_to_cover_s() == 0.3
    assert _trace(t_s, errors, 0.6).time_to_cover_s() is None  # the run ends before the path does
    assert _trace(t_s, [1e-3] * 6, 0.0).time_to_cover_s() is None  # never below 1e-6


@pytest.mark.parametrize("strategy", ["offline", "online"])
def test_time_to_cover_r1_is_its_last_waypoint_time_or_never(strategy):
    """R1: times_s = [0, 5], T = 10 ms, from on the path |q - q^d| stays at round-off, so the
    path is covered at the first sample at t >= 5 s, h = 500: 5.00 s; with its own 200 periods
    (2 s) never. From off the path (|e(0)| = 0.0735) the offline error is below 1e-6 from
    0.39 s on, long before 5 s: again 5.00 s."""
    from skytow.results import report

    scenario = load(R1, control={"periods": 520})
    gain = 25.2164
    trace, _ = simulate.simulate_sampled(scenario, strategy, gain)
    assert trace.reference_end_s == 5.0
    assert trace.time_to_cover_s() == pytest.approx(5.0, abs=1e-12)
    assert trace.t_s.index(trace.time_to_cover_s()) == 500
    short, _ = simulate.simulate_sampled(load(R1), strategy, gain)
    assert short.time_to_cover_s() is None
    rows = [("r1", {"strategy": strategy, "error_norm": t.error_norm, "final_error": t.error_norm[-1],
                    "time_to_1e-6_s": t.time_to_error_s(), "samples": {"sent": 1, "lost": 0, "late": 0},
                    "commands_applied": 1,
                    "tracking": report.tracking_summary(t.tracking_error, cover_s=t.time_to_cover_s())})
            for t in (trace, short)]
    table = report.comparison_table(rows).splitlines()
    assert table[0].split()[-1] == "t(cover)"
    assert table[2].endswith("5.00 s") and table[3].endswith("never")


def test_simulate_out_writes_the_3d_path_plot_and_prints_the_time_to_cover(tmp_path):
    import matplotlib.colors
    import matplotlib.image

    from skytow.results import plots

    result = subprocess.run([sys.executable, "-m", "skytow.cli.main", "simulate", str(R1), "--periods", "520",
                             "--q0", "1.3289969389957472,1.2989969389957472,1.3189969389957472,0.55,0.47,0.02,"
                             "0.01,0.0,0.03", "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "time to |e| < 1e-6: 0.39 s" in result.stdout
    assert "time to cover the path: 5.00 s" in result.stdout
    assert "path3d.png" in result.stdout
    image = matplotlib.image.imread(tmp_path / "path3d.png")
    # One panel per strategy, 6.5 x 6.0 in at 110 dpi.
    assert image.shape[:2] == (660, 715)
    rgb = image[..., :3]
    assert rgb.std() > 0.05 and len(np.unique(rgb.reshape(-1, 3), axis=0)) > 100
    # The load's line (the strategy colour) is drawn, not only axes.
    offline = np.asarray(matplotlib.colors.to_rgb(plots.strategy_style("offline")["color"]))
    assert (np.abs(rgb - offline).max(axis=2) < 0.15).sum() > 200
    summary = json.loads((tmp_path / "trace.json").read_text())
    assert summary["tracking"]["cover_s"] == pytest.approx(5.0, abs=1e-12)


# -- issue 19: survivors of the mutation run on agents/laws.py ----------------------------------------
def test_without_feedforward_the_agents_feedforward_is_zero_and_command_all_defaults_to_t_zero():
    scenario = load(R3)
    model, reference, period = build.model_for(scenario), scenario.trajectory(), scenario.control.period_s
    bare = TrackingAgentLaw(model, reference, 25.0, 1, period, feedforward=False)
    assert bare.feedforward_all(1.0).tolist() == [0.0] * 9
    law = TrackingAgentLaw(model, reference, 25.0, 1, period)
    q = reference.q(1.0) + 1e-3
    assert law.command_all(q).tolist() == law.command_all(q, 0.0).tolist()
    assert law.command_all(q).tolist() != law.command_all(q, 1.0).tolist()  # the circle moves: t matters


def _waypoints():
    scenario = load(R1)
    return build.model_for(scenario), np.array([START, START, START]) + np.array([[0.0] * 9, [0.0, 0.0, 0.0, 0.25] + [0.0] * 5,
                                                                                [0.0, 0.0, 0.0, 0.5] + [0.0] * 5])


def test_the_waypoint_sequence_switches_strictly_within_the_radius_and_on_newer_samples_only():
    from skytow.agents.laws import WaypointSequence
    _, w = _waypoints()
    sequence = WaypointSequence(w, 0.25)
    assert sequence.observe(w[0], None).tolist() == w[0].tolist() and sequence.index == 0  # no instant: no switch
    far = w[0] + np.array([0.0] * 5 + [0.25, 0.0, 0.0, 0.0])  # exactly the radius away: not within it
    assert sequence.observe(far, 1.0).tolist() == w[0].tolist()
    assert sequence.observe(w[0], 1.0).tolist() == w[0].tolist()  # the same sample again: no switch
    assert sequence.observe(w[0], 2.0).tolist() == w[1].tolist() and sequence.switches == [(2.0, 1)]
    assert sequence.observe(w[1], 3.0).tolist() == w[2].tolist() and sequence.switches == [(2.0, 1), (3.0, 2)]


def test_the_waypoint_agents_command_all_is_the_offline_law_to_the_current_waypoint():
    from skytow.agents.laws import WaypointAgentLaw
    model, w = _waypoints()
    law = WaypointAgentLaw(model, w, 20.0, 2, 0.02)
    q = w[0] + 0.01  # 0.03 from w[0]: not within 0.02
    np.testing.assert_allclose(law.command_all(q, 0.0), -20.0 * model.jacobian(q) @ (q - w[0]), rtol=0, atol=1e-12)
    q = w[0] + 0.001  # 0.003 from w[0], within 0.02: at a newer sample the target is w[1]
    np.testing.assert_allclose(law.command_all(q, 0.1), -20.0 * model.jacobian(q) @ (q - w[1]), rtol=0, atol=1e-12)
    assert law.sequence.index == 1


def test_the_comparator_on_its_reference_plans_the_feedforward_alone_with_k_one_over_t():
    """q_h = q^d(t) exactly: |e_h| = 0, the 'zero' plan: k = 1/T, the search's fields those
    of the measurement, and u the secant feedforward (robot space, by hand from h(q^d))."""
    scenario = load(R3)
    model, reference, period = build.model_for(scenario), scenario.trajectory(), scenario.control.period_s
    t = 1.0
    q_h = reference.q(t)
    plan = TrackingPlannerLaw(model, reference, period).plan(q_h, t)
    assert plan.gain_per_s == 1.0 / period
    s = plan.search
    assert (s.tau_o, s.e_norm, s.status, s.iterations) == (1.0, 0.0, "zero", 0) and s.q.tolist() == q_h.tolist()
    ff = (model.positions(reference.q(t + period)) - model.positions(reference.q(t))) / period
    np.testing.assert_allclose(plan.u, ff, rtol=0, atol=1e-12)
    assert np.max(np.abs(ff)) > 0.01  # the circle moves: the feedforward is not zero


def test_the_comparators_default_instant_is_t_zero():
    scenario = load(R3)
    model, reference, period = build.model_for(scenario), scenario.trajectory(), scenario.control.period_s
    law = TrackingPlannerLaw(model, reference, period)
    q = reference.q(0.0) + 1e-3
    assert law.plan(q).u.tolist() == law.plan(q, 0.0).u.tolist() != law.plan(q, 1.0).u.tolist()


def test_the_comparators_search_reports_its_gain_and_prediction_and_a_failure_the_first_order_plan():
    from skytow.plant.model import KinematicsError
    scenario = load(R3)
    model, reference, period = build.model_for(scenario), scenario.trajectory(), scenario.control.period_s
    t = 1.0
    q_h = reference.q(t) + 1e-3
    plan = TrackingPlannerLaw(model, reference, period).plan(q_h, t)
    s = plan.search
    assert s.status == "ok" and s.tau_o == plan.gain_per_s * period and 1 <= s.iterations
    # The search's point is the prediction: the kinematic plant moved one period by u, by hand.
    q_next = model.inverse(model.positions(q_h) + period * plan.u, q_h)
    np.testing.assert_allclose(s.q, q_next, rtol=0, atol=1e-9)
    assert s.e_norm == pytest.approx(float(np.linalg.norm(s.q - reference.q(t + period))), abs=1e-12)

    class OutOfReach:
        def __getattr__(self, name):
            return getattr(model, name)

        def inverse(self, *args, **kwargs):
            raise KinematicsError("out of reach")

    failed = TrackingPlannerLaw(OutOfReach(), reference, period).plan(q_h, t)
    f = failed.search
    assert failed.gain_per_s == 1.0 / period
    assert (f.tau_o, f.status, f.message) == (1.0, "failed", "out of reach") and f.q.tolist() == q_h.tolist()
    assert f.e_norm == float(np.linalg.norm(q_h - reference.q(t))) and f.iterations == 1


def test_the_off_path_results_table_has_its_time_to_cover_as_simulate_prints_it():
    """docs/paths.md's table from off the path has the run table's t(cover) column (issue 28),
    and its R2 offline row is what the in-process run gives (time to cover, rms, steady)."""
    from pathlib import Path

    from skytow.system import build, scenario as scenarios, simulate

    text = (Path(__file__).resolve().parents[1] / "docs" / "paths.md").read_text()
    start = text.index("| path | law |")
    import re

    rows = [re.split(r"(?<!\\)\|", line)[1:-1] for line in text[start:].splitlines()[:10] if line.startswith("|")]
    header = [cell.strip() for cell in rows[0]]
    assert header[-1] == "t(cover)" and len(rows) == 10
    body = {(row[0].strip(), row[1].strip()): [cell.strip() for cell in row] for row in rows[2:]}
    q0 = [1.3289969389957472, 1.2989969389957472, 1.3189969389957472, 0.55, 0.47, 0.02, 0.01, 0.0, 0.03]
    scenario = scenarios.with_overrides(scenarios.load(SCENARIOS / "path-r2-point-to-point.toml"),
                                        {"initial": {"q0": tuple(q0)}, "control": {"mu": 1.9828}})
    trace, _ = simulate.simulate_sampled(scenario, "offline", build.design_gain(scenario).gain_per_s)
    row = body[("R2 point to point", "offline")]
    assert row[-1] == f"{trace.time_to_cover_s():.2f} s" == "5.00 s"
    assert float(row[2]) == pytest.approx(float(np.sqrt(np.mean(np.square(trace.tracking_error)))), rel=5e-3)
    assert all(cells[-1] == "never" or cells[-1].endswith(" s") for cells in body.values())


# -- waypoint mode's tracking figures (issue 28 item 9) -----------------------------------------

def _line(xs):
    """Configurations that differ from START only in x (so |q - w| is the difference in x)."""
    return [START[:3] + [x] + START[4:] for x in xs]


def test_waypoint_figures_are_the_hand_count_of_a_small_case():
    """Waypoints at x = 0, 0.3, 0.5, radius 0.05, eight samples 0.1 s apart, by hand: x = 0 is
    within 0.05 of w_0 (reached at 0.0, active w_1, error 0.3); 0.2: 0.1 from w_1; 0.26: within
    0.04 of w_1 (reached at 0.2, active w_2, error 0.24); 0.29: 0.21 (w_1 is behind it); 0.4:
    0.1; 0.47: within 0.03 of w_2 (reached at 0.5); 0.4999999: 1e-7 < 1e-6, arrived at 0.6;
    0.5: 0."""
    from skytow.results import report

    t_s = [0.1 * h for h in range(8)]
    q = _line([0.5, 0.7, 0.76, 0.79, 0.9, 0.97, 0.9999999, 1.0])
    figures = report.waypoint_summary(q, t_s, _line([0.5, 0.8, 1.0]), 0.05)
    assert figures["active"] == [1, 1, 2, 2, 2, 2, 2, 2]
    np.testing.assert_allclose(figures["error"], [0.3, 0.1, 0.24, 0.21, 0.1, 0.03, 1e-7, 0.0], rtol=0, atol=1e-12)
    assert figures["reached_s"] == [0.0, t_s[2], t_s[5]] and figures["reached"] == 3 and figures["count"] == 3
    assert figures["arrived_s"] == t_s[6]
    assert figures["max"] == pytest.approx(0.3, abs=1e-12)
    squares = 0.09 + 0.01 + 0.0576 + 0.0441 + 0.01 + 0.0009 + 1e-14
    assert figures["rms"] == pytest.approx((squares / 8) ** 0.5, abs=1e-12)
    assert figures["final_error"] == pytest.approx(0.0, abs=1e-12)
    table = report.comparison_table([("w", {"strategy": "offline", "error_norm": [0.5], "final_error": 0.0,
                                           "time_to_1e-6_s": 0.6, "samples": {"sent": 8, "lost": 0, "late": 0},
                                           "commands_applied": 21, "waypoints": figures})]).splitlines()
    import re

    assert re.split(r"\s{2,}", table[0])[-4:] == ["reached", "t(reached)", "max |q-w|", "t(arrive)"]
    assert re.split(r"\s{2,}", table[2])[-4:] == ["3/3", "0.00/0.20/0.50 s", "0.3", "0.60 s"]


def test_the_last_waypoint_counts_only_after_the_others_and_unreached_ones_say_never():
    """A route out and back (x = 0.5 -> 0.8 -> 0.5): the start is at the last waypoint too, but
    w_1 is not reached yet, so it has not arrived; a load that never gets within 0.05 of w_1
    reaches 1 of 3 and its error stays the one to w_1. Two waypoints within the radius of one
    sample are both reached at it."""
    from skytow.results import report

    t_s = [0.0, 0.1, 0.2]
    stuck = report.waypoint_summary(_line([0.5, 0.6, 0.5]), t_s, _line([0.5, 0.8, 0.5]), 0.05)
    assert stuck["reached_s"] == [0.0, None, None] and stuck["reached"] == 1 and stuck["arrived_s"] is None
    assert stuck["active"] == [1, 1, 1]
    np.testing.assert_allclose(stuck["error"], [0.3, 0.2, 0.3], rtol=0, atol=1e-12)
    assert report._waypoint_cells({"waypoints": stuck}) == ["1/3", "0.00/never/never s", "0.3", "never"]
    close = report.waypoint_summary(_line([0.5, 0.79, 0.8]), t_s, _line([0.5, 0.78, 0.8]), 0.05)
    assert close["reached_s"] == [0.0, 0.1, 0.1] and close["active"] == [1, 2, 2] and close["arrived_s"] == 0.2


@pytest.mark.parametrize("strategy", ["offline", "online"])
def test_waypoint_mode_reports_its_figures_with_the_agents_switching_instants_and_an_ok_status(strategy):
    """The shipped waypoint scenario: its route is 1.2 long, so |q - w_4| starts at 1.12, past the
    divergence bound 1; the verdict is on the error to the active waypoint (at most 0.5) and is
    ok. Without noise or loss the instants w_0..w_2 are reached are the agents' own switches (the
    law's record), the start is reached at 0, and the figures are the run's."""
    from types import SimpleNamespace

    from skytow.results import report

    scenario = load(SCENARIOS / "path-waypoints.toml", control={"periods": 80})
    gain = build.design_gain(scenario).gain_per_s
    trace, runners = simulate.simulate_sampled(scenario, strategy, gain)
    law = runners["agent-1" if strategy == "offline" else "planner"].behaviour.law
    result = SimpleNamespace(trace=trace, counters={}, strategy=strategy, wall_s=0.0)
    summary = report.strategy_summary(result, period_s=0.01, periods=80, clock="sim", model=build.model_for(scenario),
                                      waypoints=build.waypoints_of(scenario))
    assert trace.error_norm[0] > 1.0 and summary["status"] == "ok", summary["status_reason"]
    figures = summary["waypoints"]
    # The law's record: (t, new index), the switch away from a waypoint once it is reached; none past the last.
    assert [index for _, index in law.sequence.switches] == [1, 2, 3]
    assert figures["reached_s"][:3] == [t for t, _ in law.sequence.switches] and figures["reached_s"][0] == 0.0
    assert figures["reached_s"][2] < figures["reached_s"][3] < figures["arrived_s"]
    assert figures["reached"] == 4 and figures["max"] < 0.51
    assert figures["final_error"] == trace.error_norm[-1] < 1e-6
    assert figures["arrived_s"] == trace.time_to_error_s()
    if strategy == "online":  # dead-beat: each waypoint one period after the last
        assert figures["reached_s"] == pytest.approx([0.0, 0.01, 0.02, 0.03], abs=1e-12)
    else:  # |1 - k* T| = 0.748 per period: 0.316, 0.436, 0.458 apart, about 7, 8, 8 periods to within 0.05
        assert figures["reached_s"] == pytest.approx([0.0, 0.07, 0.15, 0.23], abs=1e-12)
    assert build.waypoints_of(load(R3)) is None and "waypoints" not in report.strategy_summary(
        SimpleNamespace(trace=trace, counters={}, strategy=strategy, wall_s=0.0), period_s=0.01, periods=80, clock="sim")


def test_simulate_prints_the_waypoint_figures_and_says_ok():
    result = subprocess.run([sys.executable, "-m", "skytow.cli.main", "simulate", str(SCENARIOS / "path-waypoints.toml"),
                             "--periods", "80"], capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "  status: ok\n" in result.stdout
    assert "waypoints |q - w|: reached 4/4 (within 0.05) at 0.00, 0.07, 0.15, 0.23 s" in result.stdout
