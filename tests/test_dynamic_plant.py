"""The dynamic plant (docs/dynamic.md): its oracles and the plumbing around it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from skytow.system import build, simulate

from skytow.results import dynamics_study
from skytow.system import scenario as scenarios
from skytow.cli.main import main
from skytow.system.scenario import ScenarioError
from skytow.plant import dynamic
from skytow.plant.dynamic_plant import DynamicParams, DynamicPhysics, configuration, energy_j, rest_state
from skytow.plant.model import FlyCrane

MODEL = FlyCrane()
Q_REF = np.array([np.deg2rad(75.0)] * 3 + [0.5, 0.5, 0.0, 0.0, 0.0, 0.0])
FAR = "scenarios/paper-far-online.toml"
# Thrust without limits, for the oracles about the loop rather than the actuators.
UNLIMITED = {"thrust_max_n": 1e6, "thrust_min_z_n": -1e6}


def _integrate(y, params, seconds, u=np.zeros(9), step_s=1e-4):
    par, verts = params.packed(MODEL), np.ascontiguousarray(MODEL.vertices_b)
    acc, events, taut = dynamic.new_accumulators(), np.zeros((64, 3)), np.ones(6)
    dynamic.integrate(y, np.asarray(u, dtype=float), par, verts, t0_s=0.0, dt_s=step_s,
                      steps=int(round(seconds / step_s)), acc=acc, events=events, n_events=0, taut=taut)
    return acc


def _kicked(params, speed=0.01):
    y, _ = rest_state(MODEL, Q_REF, params)
    y[dynamic.V] += np.random.default_rng(0).normal(0.0, speed, 9)
    y[dynamic.OMEGA] += [0.02, -0.01, 0.03]
    return y


# -- the kernel against the obvious numpy version ------------------------------------------
@pytest.mark.parametrize("observer, feedforward, saturation, accel", [
    (0.0, "observer", "box", None), (20.0, "observer", "box", None), (20.0, "static", "vertical-first", 1.0),
    (20.0, "observer", "vertical-first", 1.0), (0.0, "static", "box", 0.5)])
def test_the_compiled_rhs_is_the_reference_rhs(observer, feedforward, saturation, accel):
    """The kernel and its numpy twin, with each tension feedforward, each thrust saturation,
    with and without setpoint shaping (the shaped states away from rest, some cables slack)."""
    params = DynamicParams(inner_loop_rad_s=50.0, tension_observer_rad_s=observer, thrust_max_n=25.0,
                           tension_feedforward=feedforward, thrust_saturation=saturation, accel_max_m_s2=accel)
    y = _kicked(params, speed=0.3)
    y[dynamic.P] += np.random.default_rng(1).normal(0.0, 2e-4, 9)  # some cables slack, some taut
    y[dynamic.SHAPED_U] = np.random.default_rng(3).normal(0.0, 0.5, 9)
    y[dynamic.SHAPED_A] = np.random.default_rng(4).normal(0.0, 0.3, 9)
    u = np.random.default_rng(2).normal(0.0, 2.0, 9)
    dy, diag = dynamic.rhs(y, u, params.packed(MODEL), np.ascontiguousarray(MODEL.vertices_b))
    reference, tensions = dynamic.rhs_reference(
        y, u, robot_mass_kg=1.145, load_mass_kg=1.0, inertia_kg_m2=params.inertia(MODEL), stiffness_n_per_m=1e4,
        damping_n_s_per_m=20.0, ramp_m=params.ramp_m(MODEL), kp=2500.0, kv=100.0, cap_m=0.3, thrust_max_n=25.0,
        thrust_min_z_n=0.981, gravity_m_s2=9.81, cable_m=1.5, vertices_b=MODEL.vertices_b, observer_rad_s=observer,
        accel_max_m_s2=accel, jerk_max_m_s3=params.jerk_max_m_s3, accel_floor_m_s2=0.05 * (accel or 0.0),
        static_feedforward=feedforward == "static", vertical_first=saturation == "vertical-first")
    assert np.any(tensions == 0) and np.any(tensions > 0)
    assert np.all(diag[dynamic.DIAG_SATURATED] == 1)  # u ~ 2 m/s against 25 N: every robot at its limit
    np.testing.assert_allclose(diag[:6], tensions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(dy, reference, rtol=1e-10, atol=1e-9)


# -- 1. rest ------------------------------------------------------------------------------
def test_at_rest_at_q_ref_nothing_moves_and_the_tensions_are_model_md_s():
    plant = DynamicPhysics(MODEL, Q_REF, DynamicParams(), period_s=0.01)
    for k in range(1, 501):  # 5 s
        plant.advance(0.01 * k, np.zeros(9))
    assert np.max(np.abs(plant.q - Q_REF)) < 1e-6
    assert np.max(np.abs(plant.p - rest_state(MODEL, Q_REF, DynamicParams())[0][dynamic.P])) < 1e-6
    plant.sample(0, plant.t_s)
    np.testing.assert_allclose(plant.samples["tensions_n"][-1], 1.7954, atol=1e-3)
    np.testing.assert_allclose(plant.static_tensions_n, MODEL.cable_tensions(Q_REF), atol=1e-3)
    thrust = np.array(plant.samples["thrust_n"][-1]).reshape(3, 3)
    np.testing.assert_allclose(np.linalg.norm(thrust, axis=1), 14.53, atol=0.01)  # docs/dynamic.md
    assert plant.stats()["slack_events"] == [] and plant.stats()["feasible"]


def test_the_read_out_of_q_inverts_the_rest_state():
    q0 = Q_REF + np.array([0.1, -0.05, 0.08, 0.2, -0.1, 0.05, 0.05, -0.04, 0.3])
    y, _ = rest_state(MODEL, q0, DynamicParams())
    q, residual = configuration(MODEL, y)
    np.testing.assert_allclose(q, q0, atol=1e-12)
    assert 1e-5 < residual < 1e-3  # the stretched cables: the robots are t / k_c outside the circle


# -- 2. energy ------------------------------------------------------------------------------
def test_energy_is_conserved_without_damping():
    params = DynamicParams(passive=True, cable_damping_n_s_per_m=0.0)
    y = _kicked(params)
    y[dynamic.X_L][2] = 2.0  # E_0 well away from 0 (the platform's height enters it)
    y[dynamic.P][2::3] += 2.0
    start = energy_j(MODEL, y, params)
    energies = [start]
    for _ in range(20):  # 2 s
        acc = _integrate(y, params, 0.1)
        energies.append(energy_j(MODEL, y, params))
        assert np.min(acc[:6]) > 0  # taut throughout: the cables' kink is not crossed
    assert np.max(np.abs(np.array(energies) - start)) / abs(start) < 1e-6


def test_energy_never_increases_with_damping():
    params = DynamicParams(passive=True)
    y = _kicked(params, speed=0.05)  # some cables go slack and taut again
    energies = [energy_j(MODEL, y, params)]
    for _ in range(2000):  # 0.2 s, one step at a time
        _integrate(y, params, 1e-4, step_s=1e-4)
        energies.append(energy_j(MODEL, y, params))
    assert energies[-1] < energies[0] and np.max(np.diff(energies)) < 1e-9


# -- 3. momentum ---------------------------------------------------------------------------
def test_momentum_is_conserved_with_no_gravity_and_no_thrust():
    params = DynamicParams(passive=True, gravity_m_s2=0.0, robot_mass_kg=1.145)
    y = _kicked(params, speed=0.2)
    y[dynamic.V] += 0.05  # a drift of the whole

    def momenta(state):
        rotation = dynamic.rotation_from_quaternion(state[dynamic.QUAT])
        masses = np.array([1.145] * 3 + [1.0])
        positions = np.vstack([state[dynamic.P].reshape(3, 3), state[dynamic.X_L]])
        velocities = np.vstack([state[dynamic.V].reshape(3, 3), state[dynamic.V_L]])
        linear = masses @ velocities
        centre = masses @ positions / masses.sum()
        angular = sum(m * np.cross(x - centre, v) for m, x, v in zip(masses, positions, velocities))
        angular = angular + rotation @ (np.array(params.inertia(MODEL)) * state[dynamic.OMEGA])
        return linear, angular

    linear0, angular0 = momenta(y)
    _integrate(y, params, 1.0)
    linear1, angular1 = momenta(y)
    assert np.linalg.norm(linear1 - linear0) <= 1e-9 * np.linalg.norm(linear0)
    assert np.linalg.norm(angular1 - angular0) <= 1e-9 * max(np.linalg.norm(angular0), 1e-3)


# -- 4./5. the loop: towards the kinematic plant, and the linear rates -----------------------
def _small_error_run(w_n, gain_per_s, **plant):
    base = scenarios.load(FAR)
    s = scenarios.with_overrides(base, {
        "initial": {"e0": tuple(np.full(9, 1e-4 / 3))}, "control": {"periods": 60, "mu": 0.1},
        "plant": {"model": "dynamic", "inner_loop_rad_s": w_n, **UNLIMITED, **plant}})
    trace, runners = simulate.simulate_sampled(s, "offline", gain_per_s)
    return np.array(trace.error_norm), runners["plant"].behaviour.stats()["dynamic"]


def _rate(errors, first=20):
    h = np.arange(len(errors))
    keep = (h >= first) & (errors > 1e-13)
    return float(np.exp(np.polyfit(h[keep], np.log(errors[keep]), 1)[0]))


# Stiff, well damped cables and the ideal tension feedforward: the scalar model of 2.5.
STIFF = {**dynamics_study.STIFF_CABLES, "step_s": 2e-5}
OLD = dynamics_study.OLD_INNER_LOOP


@pytest.mark.parametrize("w_n, k_t", [(5.0, 1.0), (20.0, 1.0), (20.0, 0.25), (50.0, 1.0), (50.0, 0.25),
                                      (100.0, 1.0), (100.0, 0.25), (200.0, 0.25), (1000.0, 0.25)])
def test_the_linearised_loop_on_stiff_cables_decays_at_the_rate_of_table_2_5(w_n, k_t):
    """The one-period map's spectral radius (docs/dynamic.md, oracle 5, tolerance 0.02)."""
    radius, _ = dynamics_study.period_map_radius(w_n, k_t, step_s=2e-5, **UNLIMITED, **dynamics_study.STIFF_CABLES)
    table = dynamics_study.LINEAR_TABLE[w_n][0 if k_t == 1.0 else 1]
    assert radius == pytest.approx(table, abs=0.02)


def test_a_run_from_a_small_error_decays_at_the_linearised_rate():
    errors, _ = _small_error_run(100.0, 100.0, **STIFF)
    radius, _ = dynamics_study.period_map_radius(100.0, 1.0, step_s=2e-5, **UNLIMITED, **dynamics_study.STIFF_CABLES)
    assert _rate(errors) == pytest.approx(radius, abs=0.01)


@pytest.mark.parametrize("w_n, k_t", [(20.0, 1.0), (20.0, 0.25), (200.0, 0.25)])
def test_the_inner_loop_before_issue_23_is_unstable_near_q_ref(w_n, k_t):
    """The inner loop before issue 23 (the observer's feedforward, no shaping) on the default
    cables: the sampled loop is unstable near q^r, even at kT = 0.25 (docs/dynamic.md: the
    20 rad/s observer at the inner loop's own frequency, not the platform's sway)."""
    radius, angle = dynamics_study.period_map_radius(w_n, k_t, **UNLIMITED, **OLD)
    assert radius > 1.0 and 0.1 < angle < 1.0


def test_the_dynamic_plant_approaches_the_kinematic_one_as_the_inner_loop_gets_faster():
    distances = [_small_error_run(w_n, 25.0, **STIFF)[1]["kinematic_distance_max"] for w_n in (50.0, 100.0, 200.0)]
    assert distances[0] > distances[1] > distances[2]
    assert distances[2] < 0.5 * 1e-4  # a fraction of |e(0)|


# -- 6. slack -----------------------------------------------------------------------------
def test_a_robot_commanded_down_slackens_its_cables_and_they_come_back():
    params = DynamicParams(inner_loop_rad_s=20.0, **OLD)  # no setpoint shaping
    plant = DynamicPhysics(MODEL, Q_REF, params, period_s=0.01)
    down = np.zeros(9)
    down[2] = -0.5
    events = []
    for k in range(1, 41):
        events += plant.advance(0.01 * k, down)
        plant.sample(k, plant.t_s)
    for k in range(41, 121):
        events += plant.advance(0.01 * k, -down if k <= 80 else np.zeros(9))
        plant.sample(k, plant.t_s)
    stats = plant.stats()
    slack_cables = {e["cable"] for e in stats["slack_events"]}
    assert {1, 2} <= slack_cables
    for cable in (1, 2):  # slack on the way down, taut again on the way up
        first = next(e for e in stats["slack_events"] if e["cable"] == cable)
        assert first["start_s"] < 0.4 < first["end_s"] < 0.8
    assert any("went slack" in text for _, text in events) and any("taut again" in text for _, text in events)
    assert any("tension below" in text for _, text in events)  # warned on the way down
    assert min(min(row) for row in stats["tensions_n"]) >= 0.0
    assert not stats["feasible"] and "longer than a period" in " ".join(stats["infeasible"])


# -- 7. thrust ------------------------------------------------------------------------------
def test_thrust_never_exceeds_its_limit_and_saturation_is_counted():
    base = scenarios.load(FAR)
    s = scenarios.with_overrides(base, {"control": {"periods": 20}, "plant": {"model": "dynamic", **OLD}})
    trace, runners = simulate.simulate_sampled(s, "offline", 25.0)  # the paper's k*, unshaped: saturates
    stats = runners["plant"].behaviour.stats()["dynamic"]
    assert stats["thrust_max_n"] <= 20.06 + 1e-9
    assert max(np.linalg.norm(np.reshape(row, (3, 3)), axis=1).max() for row in stats["thrust_n"]) <= 20.06 + 1e-9
    assert max(stats["thrust_saturated_fraction"]) > 0 and "thrust saturated" in " ".join(stats["infeasible"])
    assert any("thrust saturated" in e["text"] for e in trace.events)


def test_a_command_beyond_the_speed_limit_is_cut_and_counted():
    plant = DynamicPhysics(MODEL, Q_REF, DynamicParams(speed_max_m_s=1.0), period_s=0.01)
    fast = np.zeros(9)
    fast[3:6] = [3.0, 0.0, 4.0]  # robot 2 at 5 m/s
    events = plant.advance(0.01, fast) + plant.advance(0.02, fast) + plant.advance(0.03, np.zeros(9))
    assert np.linalg.norm(plant.u[3:6]) == 0.0 and plant.speed_saturated == [0, 2, 0]
    assert [text for _, text in events if "m/s" in text] == ["robot 2 commanded 5 m/s, cut to 1 m/s",
                                                            "robot 2 back within 1 m/s"]
    assert "commands beyond 1 m/s cut (2 interval(s))" in plant.stats()["infeasible"]


# -- scenario, command line ---------------------------------------------------------------
@pytest.mark.parametrize("table, match", [
    ({"model": "rigid"}, r"\[plant\] model: expected one of kinematic, dynamic, got 'rigid'"),
    ({"robot_mass_kg": -1.0}, r"\[plant\] robot_mass_kg: expected a positive number"),
    ({"stifness": 1.0}, r"unknown key 'stifness' in \[plant\]; known keys are robot_mass_kg, .*, model"),
    ({"model": "dynamic", "step_s": 0.02}, r"\[plant\] step_s = 0.02 s is longer than the period"),
    ({"model": "dynamic", "step_s": 0.008}, r"\[plant\] step_s = 0.008 s is too long for RK4 .* use step_s <= "),
    ({"model": "dynamic", "thrust_max_n": 10.0}, r"\[plant\] thrust_max_n = 10.0 N cannot hover"),
    ({"load_inertia_kg_m2": [1.0, 0.0, 1.0]}, r"\[plant\] load_inertia_kg_m2: expected three positive numbers"),
    ({"cable_damping_n_s_per_m": float("nan")}, r"\[plant\] cable_damping_n_s_per_m: expected a finite number"),
])
def test_a_bad_plant_key_is_named(table, match):
    with pytest.raises(ScenarioError, match=match):
        scenarios.with_overrides(scenarios.load(FAR), {"plant": table})


def test_the_kinematic_plant_ignores_the_dynamic_plant_s_step():
    s = scenarios.with_overrides(scenarios.load(FAR), {"control": {"period_s": 5e-5}})
    assert s.plant.model == "kinematic" and s.plant.step_s > s.control.period_s


def test_the_kinematic_default_is_the_paper_s_plant_bit_for_bit():
    s = scenarios.with_overrides(scenarios.load(FAR), {"control": {"periods": 60}})
    explicit = scenarios.with_overrides(s, {"plant": {"model": "kinematic", "cable_stiffness_n_per_m": 5e3}})
    gain = build.design_gain(s).gain_per_s
    assert simulate.simulate_sampled(s, "offline", gain)[0].error_norm == \
        simulate.simulate_sampled(explicit, "offline", gain)[0].error_norm
    assert simulate.simulate_sampled(s, "offline", gain)[0].error_norm[-1] == pytest.approx(1.034e-08, rel=1e-3)


def test_simulate_json_carries_tensions_and_slack_events(capsys):
    assert main(["simulate", FAR, "--strategy", "offline", "--plant", "dynamic", "--periods", "10", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result["tensions_n"]) == 11 and all(len(row) == 6 for row in result["tensions_n"])
    assert result["tensions_n"][0] == pytest.approx([1.795] * 6, abs=0.01) or min(result["tensions_n"][0]) > 0
    assert isinstance(result["slack_events"], list) and result["plant"]["model"] == "dynamic"
    assert main(["simulate", FAR, "--strategy", "offline", "--periods", "10", "--json"]) == 0
    kinematic = json.loads(capsys.readouterr().out)
    assert kinematic["slack_events"] == [] and len(kinematic["tensions_n"]) == 11


def test_simulate_continuous_refuses_the_dynamic_plant(capsys):
    assert main(["simulate", FAR, "--strategy", "continuous", "--plant", "dynamic"]) == 2
    assert "--plant dynamic: the continuous strategy" in capsys.readouterr().err


@pytest.mark.live
def test_run_as_processes_gives_the_in_process_bits(tmp_path):
    """``skytow run --plant dynamic`` (six processes over Zenoh, sim time) against
    ``simulate_sampled`` on the same scenario: the same |e(hT)| and tensions, bit for bit."""
    assert main(["run", FAR, "--plant", "dynamic", "--strategy", "offline", "--periods", "10", "--quiet",
                 "--out", str(tmp_path), "--run-id", "dynamic-bits"]) == 0
    summary = json.loads((tmp_path / "dynamic-bits" / "summary.json").read_text())
    run = summary["scenarios"][0]["strategies"]["offline"]
    s = scenarios.with_overrides(scenarios.load(FAR), {"control": {"periods": 10}, "plant": {"model": "dynamic"}})
    trace, runners = simulate.simulate_sampled(s, "offline", build.design_gain(s).gain_per_s)
    assert run["error_norm"] == trace.error_norm
    assert run["tensions_n"] == runners["plant"].behaviour.stats()["dynamic"]["tensions_n"]
    assert run["plant"]["model"] == "dynamic" and "slack_events" in run
    header = (tmp_path / "dynamic-bits" / "paper-far-online" / "trace-offline.csv").read_text().splitlines()[0]
    assert "tension_1_n" in header and "kinematic_distance" in header
    # the recording: the tension plots equal the summary's, and the thrust arrows are there
    from rerun.chunk import RrdReader

    chunks: dict[str, list] = {}
    for chunk in RrdReader(tmp_path / "dynamic-bits" / "recording.rrd").stream():
        chunks.setdefault(chunk.entity_path, []).append(chunk)
    assert "/paper-far-online/offline/world/thrust" in chunks
    for cable in range(6):
        values = [row[0] for chunk in chunks[f"/paper-far-online/tension_n/offline/cable_{cable + 1}"]
                  for row in chunk.to_record_batch().to_pydict().get("Scalars:scalars", [])]
        assert values == [row[cable] for row in run["tensions_n"]]


# -- the cross-check model D1 (all cables taut, reduced coordinates) ---------------------------
def _taut():
    from skytow.plant.taut import TautModel

    return TautModel(MODEL, robot_mass_kg=1.145, inertia_kg_m2=DynamicParams().inertia(MODEL))


def _hover_thrust(q):
    """Each robot's weight plus the pull of its two cables at MODEL.md's static tensions."""
    tensions = MODEL.cable_tensions(q)
    y, _ = rest_state(MODEL, q, DynamicParams(cable_stiffness_n_per_m=1e12))
    _, diag = dynamic.rhs(y, np.zeros(9), DynamicParams(passive=True).packed(MODEL), np.ascontiguousarray(MODEL.vertices_b))
    robots, anchors = MODEL.positions(q).reshape(3, 3), q[3:6] + MODEL.vertices_b @ _rotation(q).T
    thrust = np.tile([0.0, 0.0, 1.145 * 9.81], 3)
    for j, (robot, vertex) in enumerate(zip(dynamic.CABLE_ROBOT, dynamic.CABLE_VERTEX)):
        chord = robots[robot] - anchors[vertex]
        thrust[3 * robot:3 * robot + 3] += tensions[j] * chord / np.linalg.norm(chord)
    return thrust


def _rotation(q):
    from skytow.plant.model import rotation_matrix

    return rotation_matrix(q[6], q[7], q[8])


def test_d1_at_rest_holds_still_with_model_md_s_tensions():
    qdd, tensions, residual = _taut().accelerations(Q_REF, np.zeros(9), _hover_thrust(Q_REF))
    assert np.max(np.abs(qdd)) < 1e-9 and residual < 1e-9
    np.testing.assert_allclose(tensions, MODEL.cable_tensions(Q_REF), atol=1e-9)


def test_d2_approaches_d1_as_its_cables_stiffen():
    """Passive robots (thrust = their weight), a kick, 0.2 s: |q_D2 - q_D1| shrinks with k_c
    (measured 1.2e-5, 1.0e-6, 6.1e-7 at 0.2 s; 2.7e-5, 6.1e-6, 1.3e-7 at 0.3 s)."""
    from skytow.plant.taut import euler_rate_matrix

    taut, qd0, end_s = _taut(), np.random.default_rng(3).normal(0.0, 0.05, 9), 0.2
    q, qd = Q_REF.copy(), qd0.copy()
    for _ in range(int(end_s / 1e-3)):
        q, qd, tensions, negative = taut.step(q, qd, np.tile([0.0, 0.0, 1.145 * 9.81], 3), 1e-3)
        assert not negative
    distances = []
    for stiffness, step in ((1e4, 1e-4), (1e5, 3e-5), (1e6, 1e-5)):
        params = DynamicParams(passive=True, cable_stiffness_n_per_m=stiffness, cable_damping_n_s_per_m=0.0)
        y, _ = rest_state(MODEL, Q_REF, params)
        y[dynamic.V], y[dynamic.V_L] = MODEL.jacobian(Q_REF) @ qd0, qd0[3:6]
        y[dynamic.OMEGA] = euler_rate_matrix(Q_REF[6], Q_REF[7]) @ qd0[6:9]
        _integrate(y, params, end_s, step_s=step)
        distances.append(float(np.max(np.abs(configuration(MODEL, y)[0] - q))))
    # the stretch's oscillation sets the phase at the end: monotone, and two decades over the two
    assert distances[0] < 1e-4 and distances[0] > distances[1] > distances[2] and distances[2] < 0.1 * distances[0]


def test_d1_flags_a_cable_that_would_have_to_push():
    thrust = _hover_thrust(Q_REF)
    thrust[2] = -5.0  # robot 1 driven down harder than gravity: its cables would push
    _, tensions, _ = _taut().accelerations(Q_REF, np.zeros(9), thrust)
    assert np.min(tensions[:2]) < 0
    assert _taut().step(Q_REF, np.zeros(9), thrust, 1e-3)[3]


@pytest.mark.parametrize("command", [["sweep", FAR], ["run", FAR], ["simulate", FAR]])
def test_every_command_takes_plant(command):
    from skytow.orchestrator import sweep
    from skytow.orchestrator.options import RUN_FLAGS, SIMULATE_FLAGS, overrides_of
    from skytow.cli.main import parser

    args = parser().parse_args(command + ["--plant", "dynamic"])
    assert args.plant == "dynamic"
    if command[0] == "sweep":
        assert sweep._base_scenario(args).plant.model == "dynamic"
    if command[0] == "run":
        assert overrides_of(args, RUN_FLAGS)["plant"] == {"model": "dynamic"}
    if command[0] == "simulate":
        assert overrides_of(args, SIMULATE_FLAGS)["plant"] == {"model": "dynamic"}
    with pytest.raises(SystemExit):
        parser().parse_args(command + ["--plant", "rigid"])


def test_the_plant_warms_the_kernel_up_without_moving():
    """A wall-clock plant loads its kernel before it says it is alive (else the load, about a
    second, costs the first samples); the warm-up changes nothing."""
    s = scenarios.with_overrides(scenarios.load(FAR), {"plant": {"model": "dynamic"}})
    plant = build.behaviour("plant", s, "offline", 25.0)
    before = plant.physics.y.copy()
    plant.warm_up()
    np.testing.assert_array_equal(plant.physics.y, before)
    assert plant.physics.t_s == 0.0 and plant.physics.n_events == 0
    build.behaviour("plant", scenarios.load(FAR), "offline", 25.0).warm_up()  # the kinematic plant: nothing to do
