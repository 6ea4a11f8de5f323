"""The system seam (plant/system.py, docs/systems.md): the registry, the Fly-Crane wrapper's
numbers, the six-cable parallel robot and the four-cable camera against independent
implementations of their geometry, and `skytow simulate` of both from initial conditions drawn
at random here (the seed is in every failure message)."""

from __future__ import annotations

import json
import secrets

import numpy as np
import pytest
from scipy.optimize import least_squares, minimize, minimize_scalar
from scipy.spatial.transform import Rotation

from skytow.cli.main import main as skytow
from skytow.cli.main import parse_q0
from skytow.plant.camera import Camera4
from skytow.plant.cdpr import Cdpr6
from skytow.plant.flycrane_system import FlyCraneSystem
from skytow.plant.model import FlyCrane, robot_position_and_rows
from skytow.plant.system import KINDS, make_system
from skytow.system import build
from skytow.results.writers import write_trace_csv
from skytow.system.errors import UsageError
from skytow.system.scenario import SCENARIO_DIR, ScenarioError, load, with_overrides
from skytow.transport.codec import CodecError, decode, encode_outgoing

# -- independent geometry (the issue's words, with scipy's rotations) ---------------------------


def _ring(radius, angles_deg, z):
    return [np.array([radius * np.cos(np.radians(a)), radius * np.sin(np.radians(a)), z]) for a in angles_deg]


ANCHORS = _ring(2.0, (-15, 15, 105, 135, 225, 255), 3.0)
POINTS = _ring(0.25, (-45, 45, 75, 165, 195, 285), 0.0)


def cdpr_lengths(q):
    """p_i = |a_i - (x + R b_i)|, R = Rz(psi) Ry(theta) Rx(phi) (scipy's intrinsic ZYX)."""
    rotation = Rotation.from_euler("ZYX", [q[5], q[4], q[3]]).as_matrix()
    return np.array([np.linalg.norm(a - (q[:3] + rotation @ b)) for a, b in zip(ANCHORS, POINTS)])


def cdpr_jacobian(q, step=1e-6):
    return np.array([(cdpr_lengths(q + step * e) - cdpr_lengths(q - step * e)) / (2 * step) for e in np.eye(6)]).T


def cdpr_inverse(p, q_near):
    return least_squares(lambda q: cdpr_lengths(q) - p, q_near, xtol=1e-15, ftol=1e-15, gtol=1e-15).x


def cdpr_tensions(q, mass_kg=2.0):
    rotation = Rotation.from_euler("ZYX", [q[5], q[4], q[3]]).as_matrix()
    columns = []
    for a, b in zip(ANCHORS, POINTS):
        arm = rotation @ b
        pull = (a - (q[:3] + arm)) / np.linalg.norm(a - (q[:3] + arm))
        columns.append(np.concatenate([pull, np.cross(arm, pull)]))
    return np.linalg.solve(np.array(columns).T, [0, 0, mass_kg * 9.81, 0, 0, 0])


CAMERA_ANCHORS = np.array([[30, 20, 25], [-30, 20, 25], [-30, -20, 25], [30, -20, 25]], dtype=float)


def camera_lowest_point(lengths, start):
    """min z subject to |x - a_i| <= l_i, by SLSQP (a general solver, not the closed form)."""
    constraints = [{"type": "ineq", "fun": lambda x, a=a, l=l: l**2 - np.sum((x - a) ** 2)}
                   for a, l in zip(CAMERA_ANCHORS, lengths)]
    return minimize(lambda x: x[2], start, constraints=constraints, method="SLSQP",
                    options={"ftol": 1e-14, "maxiter": 500}).x


# -- the registry and the Fly-Crane's wrapper ---------------------------------------------------


def test_the_registry_names_three_systems_and_accepts_the_issues_spelling():
    assert KINDS == ("flycrane", "cdpr6", "camera4")
    assert isinstance(make_system("cdpr"), Cdpr6) and isinstance(make_system("camera4"), Camera4)
    with pytest.raises(ValueError, match="expected one of flycrane, cdpr6, camera4"):
        make_system("hexapod")
    scenario = load(SCENARIO_DIR / "cdpr6-near.toml")
    assert with_overrides(scenario, {"system": {"kind": "cdpr"}}).system.kind == "cdpr6"


def test_the_flycrane_wrapper_changes_no_number():
    system, crane = FlyCraneSystem(), FlyCrane()
    q = system.q_ref_default() + np.linspace(-0.05, 0.05, 9)
    assert (system.n_q, system.n_p, system.agents, system.square) == (9, 9, (1, 2, 3), True)
    p, jac = system.positions_and_jacobian_single(q)
    assert p.tolist() == crane.positions(q).tolist() and jac.tolist() == crane.jacobian(q).tolist()
    for robot in (1, 2, 3):
        own = system.agent_position_and_rows(q, robot)
        assert own[1].tolist() == robot_position_and_rows(crane, q, robot)[1].tolist()
        assert own[1].tolist() == jac[system.agent_rows(robot)].tolist()
    assert system.cable_tensions(q).tolist() == crane.cable_tensions(q).tolist()
    assert system.wire_layout() == build.system_for(load(SCENARIO_DIR / "paper-far-online.toml")).wire_layout()


# -- the six-cable parallel robot --------------------------------------------------------------


def test_cdpr_kinematics_match_the_independent_geometry_and_finite_differences():
    system = Cdpr6()
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = system.q_ref_default() + rng.uniform(-0.3, 0.3, 6)
        p, jac = system.positions_and_jacobian_single(q)
        np.testing.assert_allclose(p, cdpr_lengths(q), rtol=1e-14)
        np.testing.assert_allclose(jac, cdpr_jacobian(q), atol=1e-8)
        batch_p, batch_jac = system.positions_and_jacobian_batch(q[None])
        np.testing.assert_allclose(batch_p[0], p, rtol=1e-15)
        np.testing.assert_allclose(batch_jac[0], jac, atol=1e-15)
        np.testing.assert_allclose(system.inverse(p, system.q_ref_default()), q, atol=1e-12)


def test_cdpr_static_tensions_at_the_reference_are_all_equal_about_5_09_newtons():
    system = Cdpr6()
    tensions = system.cable_tensions(system.q_ref_default())
    np.testing.assert_allclose(tensions, 5.087614951, rtol=1e-9)
    q = system.q_ref_default() + np.array([0.1, -0.05, 0.1, 0.02, 0.03, -0.05])
    np.testing.assert_allclose(system.cable_tensions(q), cdpr_tensions(q), rtol=1e-10)
    assert system.feasible(q)


def _simulate(capsys, scenario: str, *options: str) -> dict:
    assert skytow(["simulate", str(SCENARIO_DIR / scenario), "--json", *options]) == 0
    return json.loads(capsys.readouterr().out)


def _random_cdpr_start(rng):
    """|e(0)| in (0.37, 0.45), between r1 = 0.36 and r2 = 0.5, where every cable pulls."""
    while True:
        direction = rng.normal(size=6)
        e0 = rng.uniform(0.37, 0.45) * direction / np.linalg.norm(direction)
        q0 = np.array([0.0, 0.0, 1.5, 0.0, 0.0, 0.0]) + e0
        if np.min(cdpr_tensions(q0)) > 0.5:
            return q0


@pytest.mark.parametrize("strategy", ["offline", "online"])
def test_simulate_cdpr6_matches_an_independent_implementation_at_every_sample(capsys, strategy):
    seed = secrets.randbits(32)
    q0 = _random_cdpr_start(np.random.default_rng(seed))
    mu, period, q_ref = 1.2245, 0.01, np.array([0.0, 0.0, 1.5, 0.0, 0.0, 0.0])
    result = _simulate(capsys, "cdpr6-far.toml", "--strategy", strategy, "--mu", str(mu),
                       "--q0=" + ",".join(repr(float(x)) for x in q0), "--periods", "40")
    q_sim = np.array(result["q"])
    assert q_sim.shape == (41, 6), seed
    gain = (1.0 / (2 * mu)) / period  # (22), mu > 1/2
    q, p = q0.copy(), cdpr_lengths(q0)
    for h in range(41):
        np.testing.assert_allclose(q_sim[h], q, rtol=1e-6, atol=1e-6, err_msg=f"seed {seed}, sample {h}")
        if h == 40:
            break
        e = q - q_ref
        w = -cdpr_jacobian(q) @ e
        if strategy == "online":  # (23): tau_o minimises |e'(tau)| on the line, IK along it
            if np.linalg.norm(e) < 1e-9:
                tau = 1.0
            else:
                tau = minimize_scalar(lambda t: np.linalg.norm(cdpr_inverse(p + t * w, q) - q_ref), bounds=(0.0, 2.0),
                                      method="bounded", options={"xatol": 1e-10}).x
            gain = tau / period
        p = p + period * gain * w  # the robots' lengths move on straight lines for one period
        q = cdpr_inverse(p, q)
    assert np.linalg.norm(q_sim[-1] - q_ref) < 1e-6, seed


def test_a_cdpr6_run_refuses_a_flycrane_sized_message():
    scenario = load(SCENARIO_DIR / "cdpr6-near.toml")
    runner = build.runner("agent-5", scenario, "offline", 100.0)
    nine = encode_outgoing("measurement", sender="sensor", seq=1, t_s=0.0, deliver_s=0.0,
                           body={"h": 0, "t_sample_s": 0.0, "q": [0.0] * 9})
    assert runner.receive("measurement", nine) is None
    assert runner.rejects.as_dict() == {"shape": 1}
    layout = build.system_for(scenario).wire_layout()
    six = encode_outgoing("measurement", sender="sensor", seq=2, t_s=0.0, deliver_s=0.0,
                          body={"h": 0, "t_sample_s": 0.0, "q": [0.0, 0.0, 1.5, 0.0, 0.0, 0.0]}, layout=layout)
    assert runner.receive("measurement", six) is not None
    with pytest.raises(CodecError, match="expected 9 numbers, got 6"):
        decode(six)
    assert build.node_names("online", scenario) == ("plant", "sensor", *(f"agent-{i}" for i in range(1, 7)), "planner")


def test_scenario_errors_name_the_system():
    scenario = load(SCENARIO_DIR / "cdpr6-near.toml")
    with pytest.raises(ScenarioError, match="expected a list of 6 numbers"):
        with_overrides(scenario, {"initial": {"q0": [0.0] * 9}})
    with pytest.raises(ScenarioError, match="the dynamic plant is the Fly-Crane's"):
        with_overrides(scenario, {"plant": {"model": "dynamic"}})
    with pytest.raises(UsageError, match="expected six finite numbers"):  # --q0: the command line's
        parse_q0("1,2,3", Cdpr6())
    assert parse_q0("1,2,3", Camera4()) == [1.0, 2.0, 3.0]


# -- the four-cable camera ---------------------------------------------------------------------


def test_the_camera_forward_map_is_the_lowest_point_an_independent_solver_finds():
    camera = Camera4()
    rng = np.random.default_rng(11)
    q_ref = camera.q_ref_default()
    for _ in range(25):
        q = q_ref + rng.uniform(-6, 6, 3)
        lengths = camera.positions(q) + rng.uniform(-0.5, 0.5, 4)
        x = camera.forward(lengths)
        reference = camera_lowest_point(lengths, q)
        np.testing.assert_allclose(x, reference, atol=1e-6)
        assert np.all(np.linalg.norm(x - CAMERA_ANCHORS, axis=1) <= lengths + 1e-9)
        slack = camera.slack_m(x, lengths)
        np.testing.assert_allclose(slack, np.maximum(lengths - np.linalg.norm(x - CAMERA_ANCHORS, axis=1), 0), atol=1e-8)
        assert np.count_nonzero(slack) <= 3  # at least one cable holds the camera
    consistent = camera.positions(q_ref)
    np.testing.assert_allclose(camera.forward(consistent), q_ref, atol=1e-12)
    assert not camera.slack_m(q_ref, consistent).any()


def test_the_camera_jacobian_and_tensions():
    camera = Camera4()
    q = camera.q_ref_default()
    step = 1e-5
    numeric = np.array([(camera.positions(q + step * e) - camera.positions(q - step * e)) / (2 * step) for e in np.eye(3)]).T
    np.testing.assert_allclose(camera.jacobian(q), numeric, atol=1e-9)
    tensions = camera.cable_tensions(q)
    pull = (CAMERA_ANCHORS - q) / np.linalg.norm(CAMERA_ANCHORS - q, axis=1)[:, None]
    np.testing.assert_allclose(pull.T @ tensions, [0, 0, 5 * 9.81], atol=1e-9)
    assert camera.feasible(q) and tensions.min() > 0


@pytest.mark.parametrize("strategy", ["offline", "online"])
def test_simulate_the_camera_converges_and_reports_its_slack_cable(capsys, strategy):
    seed = secrets.randbits(32)
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=3)
    q0 = np.array([5.0, -3.0, 10.0]) + rng.uniform(3.0, 6.0) * direction / np.linalg.norm(direction)
    result = _simulate(capsys, "camera4-far.toml", "--strategy", strategy, "--mu", "0.8917",
                       "--q0=" + ",".join(repr(float(x)) for x in q0))
    assert result["error_norm"][-1] < 1e-9, seed
    camera = Camera4()
    assert np.array(result["plant"]["tensions_n"]).shape == (61, 4)
    assert np.array(result["p"]).shape == (61, 4), "simulate --json carries the lengths p per sample"
    slack = np.array([camera.slack_m(q, lengths) for q, lengths in zip(result["q"], result["p"])])
    # The planner's lines leave the manifold p = h(q) at second order: some cable goes slack,
    # and every interval of it is reported.
    assert slack.max() > 1e-6 and result["slack_events"], seed
    np.testing.assert_allclose(result["plant"]["slack_max_m"], slack.max(axis=0), rtol=1e-12)
    for cable, start, end in result["slack_events"]:
        assert slack[round(start / 0.01), cable - 1] > 0, seed


def test_the_camera_plant_node_says_when_a_cable_goes_slack_and_the_trace_has_its_columns(tmp_path):
    from skytow.system import simulate

    scenario = with_overrides(load(SCENARIO_DIR / "camera4-far.toml"), {"control": {"mu": 0.8917, "periods": 10}})
    trace, _ = simulate.simulate_sampled(scenario, "offline", build.design_gain(scenario).gain_per_s)
    slack_events = [e["text"] for e in trace.events if e["node"] == "plant" and "slack by" in e["text"]]
    assert slack_events and slack_events[0].startswith("cable 3 slack by "), trace.events
    write_trace_csv(trace, tmp_path / "trace.csv")
    header = (tmp_path / "trace.csv").read_text().splitlines()[0].split(",")
    assert header == ["h", "t_s", "error_norm", "gain_per_s", "q_x", "q_y", "q_z", "u_1", "u_2", "u_3", "u_4",
                      "p_1", "p_2", "p_3", "p_4"]


def test_a_node_beyond_the_systems_agents_is_refused_naming_them():
    with pytest.raises(ScenarioError, match="agent-1, agent-2, agent-3 or planner, got 'agent-4'"):
        build.behaviour("agent-4", load(SCENARIO_DIR / "paper-near-online.toml"), "offline", 100.0)
    camera = load(SCENARIO_DIR / "camera4-near.toml")
    assert build.behaviour("agent-4", camera, "offline", 100.0).rows == slice(3, 4)
    with pytest.raises(ScenarioError, match="agent-4 or planner, got 'agent-5'"):
        build.behaviour("agent-5", camera, "offline", 100.0)


def test_a_camera_run_is_recorded_with_its_drawing_and_the_recording_verifies(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from skytow.results import recording
    from skytow.system import simulate

    scenario = with_overrides(load(SCENARIO_DIR / "camera4-near.toml"), {"control": {"mu": 0.3929, "periods": 8}})
    trace, _ = simulate.simulate_sampled(scenario, "offline", build.design_gain(scenario).gain_per_s)
    path = recording.write_recording(tmp_path / "recording.rrd", [recording.RecordedScenario(
        "camera4-near", build.system_for(scenario), scenario.q_ref, traces={"offline": trace})], recording_id="test")
    done = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "without error" in done.stdout + done.stderr, done.stderr[-2000:]
