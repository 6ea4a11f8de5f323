"""Control that works on the dynamic plant (issue 23, docs/dynamic.md): the linearised
one-period map against runs, the setpoint shaping's limits at every RK4 step, the gain cap
in the summary, the cache, the commands' sqrt shaping, and the paper's far start reached."""

from __future__ import annotations

import json

import numpy as np
import pytest

from skytow.agents.dynamic_command import shape, sqrt_speed
from skytow.cli.main import main
from skytow.plant import dynamic
from skytow.plant import dynamic_stability as ds
from skytow.plant.dynamic_plant import DynamicParams, DynamicPhysics, rest_state
from skytow.plant.model import FlyCrane
from skytow.system import build, simulate
from skytow.system import scenario as scenarios

MODEL = FlyCrane()
Q_REF = np.array([np.deg2rad(75.0)] * 3 + [0.5, 0.5, 0.0, 0.0, 0.0, 0.0])
FAR = "scenarios/paper-far-online.toml"


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    """Each test its own analysis cache (the user's is never touched)."""
    monkeypatch.setenv("SKYTOW_CACHE_DIR", str(tmp_path / "cache"))
    build._dynamic_gain.cache_clear()
    yield
    build._dynamic_gain.cache_clear()


def _fitted_rate(errors, first, last):
    errors = np.asarray(errors)
    h = np.arange(len(errors))
    keep = (h >= first) & (h <= last)
    return float(np.exp(np.polyfit(h[keep], np.log(errors[keep]), 1)[0]))


# -- the linearised map against runs ------------------------------------------------------------
@pytest.mark.parametrize("k_t, latency_ms", [(0.25, 0.0), (0.5, 0.0), (0.25, 3.0)])
def test_the_linearised_radius_is_the_rate_of_a_small_error_run(k_t, latency_ms):
    """From |e(0)| = 1e-4 (the shaping's limits idle) the offline law at a fixed kT decays at
    the spectral radius of plant.dynamic_stability's map (the command delay included) to 0.01."""
    base = scenarios.load(FAR)
    s = scenarios.with_overrides(base, {
        "initial": {"e0": tuple(np.full(9, 1e-4 / 3))}, "control": {"periods": 160, "mu": 0.1},
        "network": {"latency_ms": latency_ms}, "plant": {"model": "dynamic"}})
    trace, _ = simulate.simulate_sampled(s, "offline", k_t / 0.01)
    lin = ds.linearise(MODEL, Q_REF, build.dynamic_params(s))
    predicted = ds.radius(lin, k_t, 0.01, delay_s=build.command_delay_s(s, "offline"))
    assert _fitted_rate(trace.error_norm, 60, 160) == pytest.approx(predicted, abs=0.01)


def test_the_exponential_map_is_the_kernel_s_rk4_map():
    """One linearisation, every kT: the expm map's radius is the RK4 one-period map's."""
    params = DynamicParams()
    lin = ds.linearise(MODEL, Q_REF, params)
    for k_t in (0.05, 0.5):
        assert ds.radius(lin, k_t, 0.01) == pytest.approx(ds.rk4_period_map_radius(MODEL, Q_REF, params, 0.01, k_t),
                                                          abs=1e-4)


def test_the_inner_loop_before_issue_23_is_the_issue_s_measurement():
    """The observer's feedforward, no shaping: stable for kT <= 0.084, best 0.978 at kT 0.023
    (issue 23's table), and unstable at every kT near q^r once the observer is at w_n."""
    old = DynamicParams(tension_feedforward="observer", accel_max_m_s2=0.0, damping_ramp_m=1e-4,
                        thrust_saturation="box", thrust_max_n=1e6, thrust_min_z_n=-1e6)
    analysis = ds.analyse(MODEL, Q_REF, old, 0.01, periods=False)
    assert analysis.kt_max == pytest.approx(0.084, abs=0.001)
    assert analysis.kt_best == pytest.approx(0.023, abs=0.001) and analysis.rate_best == pytest.approx(0.978, abs=0.001)


def test_a_delay_of_zero_is_the_undelayed_map():
    lin = ds.linearise(MODEL, Q_REF, DynamicParams())
    a_d, b_1, b_2 = ds.period_map(lin, 0.01, 0.0)
    assert not np.any(b_1)
    a_late, b_late, b_now = ds.period_map(lin, 0.01, 1e-9)
    np.testing.assert_allclose(b_now, b_2, rtol=1e-5, atol=1e-9)
    assert np.max(np.abs(b_late)) < 2e-9 * np.max(np.abs(lin.b_c))  # the old command acts for 1e-9 s
    with pytest.raises(ValueError, match="delay_s: expected 0 <= d < T"):
        ds.period_map(lin, 0.01, 0.01)


# -- the setpoint shaping ---------------------------------------------------------------------------
def _limit_numpy(y, params):
    """The tension-aware limit from the cables' geometry with numpy (independent of the kernel):
    the largest |a| with every static tension t + m_L W^-1 [a; 0] above the margin."""
    rotation = dynamic.rotation_from_quaternion(y[dynamic.QUAT])
    anchors = y[dynamic.X_L] + MODEL.vertices_b[list(dynamic.CABLE_VERTEX)] @ rotation.T
    robots = y[dynamic.P].reshape(3, 3)[list(dynamic.CABLE_ROBOT)]
    directions = (robots - anchors) / np.linalg.norm(robots - anchors, axis=1, keepdims=True)
    wrench = np.vstack([directions.T, np.cross(anchors - y[dynamic.X_L], directions).T])
    inverse = np.linalg.inv(wrench)
    static = inverse @ np.array([0, 0, MODEL.load_mass_kg * 9.81, 0, 0, 0])
    room = (static - params.tension_margin_n) / (MODEL.load_mass_kg * np.linalg.norm(inverse[:, :3], axis=1))
    return max(min(params.accel_max_m_s2, room.min()), 0.05 * params.accel_max_m_s2)


def test_the_shaping_limits_hold_at_every_rk4_step():
    """A 2 m/s step on every robot at the far start: at every step the shaped acceleration is
    within the tension-aware limit (which is below accel_max there), the jerk within jerk_max,
    the shaped velocity moves by at most limit x dt (no step reaches the force loop)."""
    scenario = scenarios.load(FAR)
    params = DynamicParams()
    y, _ = rest_state(MODEL, scenario.q0, params)
    par, verts = params.packed(MODEL), np.ascontiguousarray(MODEL.vertices_b)
    u = np.tile([2.0, -1.0, 0.5], 3)
    limits, step = [], params.step_s
    for k in range(3000):  # 0.3 s
        before = y.copy()
        dynamic.integrate(y, u, par, verts, t0_s=k * step, dt_s=step, steps=1, acc=dynamic.new_accumulators(),
                          events=np.zeros((8, 3)), n_events=0, taut=np.ones(6))
        dy, diag = dynamic.rhs(y, u, par, verts)
        limit = diag[dynamic.DIAG_ACCEL_LIMIT]
        limits.append(limit)
        accel = np.linalg.norm(y[dynamic.SHAPED_A].reshape(3, 3), axis=1)
        assert np.all(accel <= limit * (1 + 1e-9)) and limit <= params.accel_max_m_s2
        jerk = np.linalg.norm(dy[dynamic.SHAPED_A].reshape(3, 3), axis=1)
        assert np.all(jerk <= params.jerk_max_m_s3 * (1 + 1e-9))
        moved = np.linalg.norm((y[dynamic.SHAPED_U] - before[dynamic.SHAPED_U]).reshape(3, 3), axis=1)
        assert np.all(moved <= params.accel_max_m_s2 * step * (1 + 1e-9))
        if k % 500 == 0:
            assert limit == pytest.approx(_limit_numpy(y, params), rel=1e-9)
    assert min(limits) < 0.7 * params.accel_max_m_s2  # the tensions, not accel_max, bind at the far start


def test_without_shaping_the_command_reaches_the_force_loop_as_a_step():
    params = DynamicParams(accel_max_m_s2=0.0)
    y, _ = rest_state(MODEL, Q_REF, params)
    dy, diag = dynamic.rhs(y, np.full(9, 0.01), params.packed(MODEL), np.ascontiguousarray(MODEL.vertices_b))
    assert diag[dynamic.DIAG_ACCEL_LIMIT] == 0.0 and not np.any(dy[dynamic.SHAPED_U])
    np.testing.assert_allclose(dy[dynamic.R_REF], 0.01)  # the reference moves at the command at once


def test_the_static_feedforward_is_the_rest_state_s_forces():
    """At rest the static load share equals the cables' forces (so the inner loop holds still)."""
    y, tensions = rest_state(MODEL, Q_REF, DynamicParams())
    _, diag = dynamic.rhs(y, np.zeros(9), DynamicParams().packed(MODEL), np.ascontiguousarray(MODEL.vertices_b))
    np.testing.assert_allclose(diag[dynamic.DIAG_STATIC_TENSION], tensions, atol=1e-9)


def test_vertical_first_saturation_keeps_the_vertical_and_the_horizontal_direction():
    params = DynamicParams(inner_loop_rad_s=50.0)
    y, _ = rest_state(MODEL, Q_REF, params)
    y[dynamic.SHAPED_U] = np.tile([3.0, 4.0, 0.0], 3)  # a large horizontal setpoint
    _, diag = dynamic.rhs(y, y[dynamic.SHAPED_U].copy(), params.packed(MODEL), np.ascontiguousarray(MODEL.vertices_b))
    thrust = diag[dynamic.DIAG_THRUST].reshape(3, 3)
    assert np.all(diag[dynamic.DIAG_SATURATED] == 1)
    np.testing.assert_allclose(np.linalg.norm(thrust[:, :2], axis=1), 20.06 / 3, rtol=1e-12)
    unsaturated = DynamicParams(inner_loop_rad_s=50.0, thrust_max_n=1e6, thrust_min_z_n=-1e6)
    wanted = dynamic.rhs(y, y[dynamic.SHAPED_U].copy(), unsaturated.packed(MODEL),
                         np.ascontiguousarray(MODEL.vertices_b))[1][dynamic.DIAG_THRUST].reshape(3, 3)
    np.testing.assert_allclose(thrust[:, 2], wanted[:, 2], rtol=1e-12)  # the vertical kept
    cosines = np.einsum("ij,ij->i", thrust[:, :2], wanted[:, :2]) / (
        np.linalg.norm(thrust[:, :2], axis=1) * np.linalg.norm(wanted[:, :2], axis=1))
    np.testing.assert_allclose(cosines, 1.0, atol=1e-12)  # the horizontal direction kept


def test_the_damper_ramp_is_a_quarter_of_the_static_stretch():
    for stiffness in (1e4, 1e5):
        params = DynamicParams(cable_stiffness_n_per_m=stiffness)
        assert params.ramp_m(MODEL) == pytest.approx(0.25 * 9.81 / (6 * stiffness))
    assert DynamicParams(damping_ramp_m=1e-4).ramp_m(MODEL) == 1e-4


# -- the commands' sqrt shaping ---------------------------------------------------------------------
def test_the_sqrt_controller_is_linear_near_zero_and_continuous_in_slope():
    k, a = 20.0, 0.5
    linear = a / k**2
    assert sqrt_speed(0.5 * linear, k, a) == pytest.approx(k * 0.5 * linear)
    h = 1e-9
    assert sqrt_speed(linear + h, k, a) == pytest.approx(sqrt_speed(linear - h, k, a), abs=1e-7)
    slope = (sqrt_speed(linear + 1e-7, k, a) - sqrt_speed(linear, k, a)) / 1e-7
    assert slope == pytest.approx(k, rel=1e-3)
    assert sqrt_speed(0.5, k, a) == pytest.approx(np.sqrt(2 * a * (0.5 - linear / 2)))


def test_shaping_cuts_each_robot_s_speed_and_keeps_its_direction():
    u = np.array([3.0, 4.0, 0.0, 1e-5, 0.0, 0.0, 0.0, 0.0, -2.0])
    shaped = shape(u, 10.0, 0.5)
    rows, original = shaped.reshape(3, 3), u.reshape(3, 3)
    np.testing.assert_allclose(rows[1], original[1])  # within the linear range: unchanged
    for i in (0, 2):
        assert np.linalg.norm(rows[i]) < np.linalg.norm(original[i])
        np.testing.assert_allclose(rows[i] / np.linalg.norm(rows[i]), original[i] / np.linalg.norm(original[i]))
        assert np.linalg.norm(rows[i]) == pytest.approx(sqrt_speed(np.linalg.norm(original[i]) / 10.0, 10.0, 0.5))


# -- the cap: where it comes from, where it is said ---------------------------------------------------
def test_the_analysis_is_cached_by_content(tmp_path):
    params = DynamicParams()
    q0 = scenarios.load(FAR).q0
    first = ds.dynamic_gain(MODEL, Q_REF, q0, params, 0.01)
    again = ds.dynamic_gain(MODEL, Q_REF, q0, params, 0.01)
    assert not first.cached and again.cached and again.key == first.key
    assert again.kt_dyn == first.kt_dyn and again.kt_cap == first.kt_cap
    other = ds.dynamic_gain(MODEL, Q_REF, q0, DynamicParams(cable_stiffness_n_per_m=2e4), 0.01)
    assert other.key != first.key and not other.cached
    assert len(list(ds.cache_dir().glob("*.json"))) == 2


def test_the_far_start_caps_the_offline_gain_and_the_run_says_so(capsys):
    assert main(["simulate", FAR, "--plant", "dynamic", "--strategy", "offline", "--periods", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    gain = result["offline_gain"]
    assert gain["requested_gain_per_s"] == pytest.approx(25.216, abs=1e-3)
    assert gain["gain_per_s"] == pytest.approx(gain["dynamic_cap_per_s"]) and gain["gain_per_s"] < 10.0
    assert gain["dynamic"]["segment_kt_max"][-1] < 0.2 < gain["dynamic"]["segment_kt_max"][0]
    assert result["gain"][0] == pytest.approx(gain["gain_per_s"])
    assert main(["simulate", FAR, "--plant", "dynamic", "--strategy", "offline", "--periods", "3"]) == 0
    text = capsys.readouterr().out
    assert f"gain capped by the dynamic plant: kT 0.252 -> {gain['gain_per_s'] * 0.01:.3g}" in text
    assert "time-optimal bound under the acceleration limit 1.44 s" in text


def test_the_kinematic_plant_s_gain_is_the_paper_s():
    design = build.design_gain(scenarios.load(FAR))
    assert design.dynamic_cap_per_s is None and design.cap_text() is None
    assert set(design.to_dict()) == {"mu", "source", "samples", "seed", "radius", "tau_s_bar", "tau_o_bar", "rho",
                                     "gain_per_s", "estimate_s"}


def test_the_online_planner_caps_its_gain_where_it_is():
    s = scenarios.with_overrides(scenarios.load(FAR), {"plant": {"model": "dynamic"}})
    schedule = build.dynamic_gain(s, "online")
    law = build.behaviour("planner", s, "online", 1.0).law
    far, near = law.plan(s.q0), law.plan(s.q_ref + 1e-4)
    assert far.gain_per_s == pytest.approx(schedule.kt_online[-1] / 0.01)
    assert near.gain_per_s == pytest.approx(min(schedule.kt_online[:2]) / 0.01)
    assert far.gain_per_s < near.gain_per_s < 100.0


# -- the paper's far start on the default dynamic plant ------------------------------------------------
def test_both_strategies_reach_the_reference_from_the_far_start_within_the_plant_s_limits():
    """Issue 23's goal on the default dynamic plant (in process, sim time): |e| < 1e-6 in
    <= 3 s online and <= 6 s offline, no slack, no thrust saturation, every tension above
    the margin (docs/dynamic.md prints the runs: 2.58 s and 3.98 s)."""
    s = scenarios.with_overrides(scenarios.load(FAR), {"control": {"periods": 420}, "plant": {"model": "dynamic"}})
    gain = build.design_gain(s).gain_per_s
    for strategy, goal_s in (("online", 3.0), ("offline", 6.0)):
        trace, runners = simulate.simulate_sampled(s, strategy, gain)
        stats = runners["plant"].behaviour.stats()["dynamic"]
        assert trace.time_to_error_s() <= goal_s, strategy
        assert stats["slack_events"] == [] and max(stats["thrust_saturated_fraction"]) == 0.0
        assert min(stats["min_tension_n"]) > s.plant.tension_margin_n and stats["feasible"]


@pytest.mark.parametrize("plant, node", [("kinematic", "agent-1"), ("kinematic", "planner"), ("dynamic", "agent-1"),
                                         ("dynamic", "sensor")])
def test_a_node_that_does_not_need_the_kernel_does_not_load_the_compiler(plant, node):
    """Issue 28 item 7: reading a scenario and building a node other than the dynamic plant
    (and the planner's first analysis) imports neither numba nor the kernel."""
    import subprocess
    import sys

    code = ("import sys\nfrom skytow.system import build, scenario as scenarios\n"
            f"s = scenarios.with_overrides(scenarios.load({FAR!r}), {{'plant': {{'model': {plant!r}}}}})\n"
            f"build.behaviour({node!r}, s, 'online', 1.0)\n"
            "assert 'numba' not in sys.modules and 'skytow.plant.dynamic' not in sys.modules, sorted(m for m in sys.modules "
            "if 'numba' in m or m == 'skytow.plant.dynamic')[:5]\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_the_dynamic_plant_s_parameters_are_light():
    """PlantConfig and DynamicParams share plant/params.py, which packs the kernel's array
    without importing the kernel."""
    import subprocess
    import sys

    code = ("import sys\nfrom skytow.plant.params import DynamicParams\nfrom skytow.system.scenario import PlantConfig\n"
            "from skytow.plant.model import FlyCrane\n"
            "assert issubclass(PlantConfig, DynamicParams.__mro__[1]) and DynamicParams().packed(FlyCrane()).size == 26\n"
            "assert 'numba' not in sys.modules and 'skytow.plant.dynamic' not in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_the_online_run_says_where_its_gain_is_capped(capsys):
    assert main(["simulate", FAR, "--plant", "dynamic", "--strategy", "online", "--periods", "3"]) == 0
    schedule = build.dynamic_gain(scenarios.with_overrides(scenarios.load(FAR), {"plant": {"model": "dynamic"}}), "online")
    assert (f"online k_h T capped where the load is by the dynamic plant: {schedule.kt_online[-1]:.3g} at q0 to "
            f"{schedule.kt_online[0]:.3g} near q^r") in capsys.readouterr().out
