"""Inverse kinematics never lands on another branch without saying so (issue 28, item 2).

The branches of h^-1 are told apart by the signs of det A_q and of cos(phi) cos(theta), the
vertical component of the load's up axis (plant.model.BRANCH_QUANTITIES). The known case: the
straight robot path from q^r to h(q^r + 1.2 in alpha_1) was followed, smoothly, to a load
turned over (phi = -2.72 rad), and returned. Each place the continuation runs (the plant, the
predictor, the path check, the gain design) now refuses it, naming what and where. The
expectations are independent of the check: the turned-over end is found by plain Newton
continuation written here, and the load's up axis read off the rotation matrix.
"""

from __future__ import annotations

import numpy as np
import pytest

from skytow.agents import gain
from skytow.agents.predict import CommandPredictor
from skytow.plant.model import BranchError, KinematicsError, check_branch, leaving_robot, rotation_matrix
from skytow.plant.node import PlantBehaviour
from skytow.results.pathcheck import check_path
from skytow.system import scenario as scenarios
from skytow.transport.codec import make_message

T = 0.01


def q_far(q_ref: np.ndarray) -> np.ndarray:
    q = q_ref.copy()
    q[0] += 1.2
    return q


def up(q) -> float:
    """The vertical component of the load's own z axis, from the rotation matrix."""
    return float(rotation_matrix(q[6], q[7], q[8])[2, 2])


def plain_continuation(model, p, q, steps: int = 200) -> list[np.ndarray]:
    """Newton from each point of the straight robot path to the next, nothing checked."""
    start, path = model.positions(q), [q]
    for step in range(1, steps + 1):
        q = model.newton(start + step / steps * (p - start), q)
        path.append(q)
    return path


def test_the_straight_path_to_the_far_alpha_turns_the_load_over_and_is_refused(model, q_ref):
    path = plain_continuation(model, model.positions(q_far(q_ref)), q_ref)
    assert up(path[0]) == pytest.approx(1.0) and up(path[-1]) < -0.5  # the unchecked end: turned over
    with pytest.raises(BranchError) as caught:
        model.inverse(model.positions(q_far(q_ref)), q_ref)
    error = caught.value
    assert (error.quantity, error.robot) == ("cos(phi) cos(theta)", 1)
    assert error.before > 0 > error.after
    assert "robot 1's path leaves the branch it started on" in str(error)
    assert "cos(phi) cos(theta) changes sign" in str(error) and f"step {error.step}/{error.steps}" in str(error)
    # where it is refused is where the plain continuation's load passes its edge
    fraction = error.step / error.steps
    ups = [up(q) for q in path]
    crossing = next(i for i, value in enumerate(ups) if value <= 0) / (len(path) - 1)
    assert abs(fraction - crossing) <= 1.0 / error.steps + 1.0 / (len(path) - 1)


def test_a_short_move_on_the_branch_is_still_solved(model, q_ref):
    q = q_ref.copy()
    q[0] += 0.3
    np.testing.assert_allclose(model.inverse(model.positions(q), q_ref), q, atol=1e-9)


def test_the_predictor_refuses_to_predict_across_a_branch(model, q_ref):
    predictor = CommandPredictor(model)
    move = model.positions(q_far(q_ref)) - model.positions(q_ref)
    predictor.record(0.0, 1.0, move)  # 1 s at this velocity: exactly the move
    with pytest.raises(BranchError, match=r"robot 1's path .* cos\(phi\) cos\(theta\) changes sign"):
        predictor.predict(q_ref, 0.0, 1.0)


def test_a_run_that_would_turn_the_load_over_stops_the_robots_and_says_so(model, q_ref):
    """Robot 1 commanded along the straight line to h(q^r + 1.2 alpha_1) over 40 periods: the
    plant stops every robot at the sample the load would pass its edge, in an error event that
    names the instant, the robot and the quantity; the load stays on its branch."""
    plant = PlantBehaviour(model, q_ref, periods=40, sample_time_s=lambda h: h * T)
    velocity = (model.positions(q_far(q_ref)) - model.positions(q_ref))[0:3] / (40 * T)
    out = plant.step(0.0, [make_message("command", sender="agent-1", seq=1, t_s=0.0, deliver_s=0.0, body={
        "robot": 1, "h": 0, "u": velocity.tolist(), "gain_per_s": 1.0, "hold_s": 40 * T, "apply_at_s": 0.0})])
    errors, truths = [], []
    for h in range(1, 41):
        out = plant.step(h * T, [])
        errors += [o.body["text"] for o in out if o.kind == "event" and o.body["level"] == "error"]
        truths += [o.body for o in out if o.kind == "truth"]
    assert len(errors) == 1, errors
    assert errors[0].startswith("robots stopped at t = ")
    assert "robot 1's path" in errors[0] and "cos(phi) cos(theta) changes sign" in errors[0]
    assert all(up(b["q"]) > 0 for b in truths)
    stopped = [b for b in truths if not any(b["u"])]
    assert stopped and truths[-1]["u"] == [0.0] * 9 and plant.stats()["kinematics_failures"] == 1


def test_the_path_check_refuses_a_reference_across_the_singular_surface(q_ref):
    """q^d from q^r to q^r + 1.2 alpha_1 in 5 s crosses the alpha ~ 101.8 deg singular surface:
    det A_q changes sign on it, which the check names, with the instant and robot 1."""
    scenario = scenarios.from_dict({
        "scenario": {"name": "across"},
        "path": {"waypoints": [q_ref.tolist(), q_far(q_ref).tolist()], "times_s": [0.0, 5.0],
                 "interpolation": "linear", "mode": "track", "min_sigma": 0.0},
        "control": {"strategy": "offline", "periods": 500, "mu": 1.0},
    })
    report = check_path(scenario)
    (problem,) = [p for p in report.problems if p.startswith("another branch")]
    assert "robot 1 moving most" in problem and "det A_q changes sign" in problem and "t = " in problem


def test_the_gain_design_abandons_lines_that_leave_their_branch(model, q_ref):
    """On the ball of radius 1.2, some of the 400 lines cross the singular surface between two
    steps: they are abandoned there and counted, and the first is named; each such sample's
    line, followed by the model's checked continuation, is refused too."""
    estimate = gain.estimate_mu(model, q_ref, radius=1.2, samples=400, seed=0)
    assert estimate.left_branch > 0
    assert estimate.branch_note.startswith("sample ") and "changed sign" in estimate.branch_note
    number = int(estimate.branch_note.split()[1])
    e_h = gain.sample_ball(1.2, 400, 0)[number]
    q_h = q_ref + e_h
    p_h, w = model.positions(q_h), -model.jacobian(q_h) @ e_h
    with pytest.raises(KinematicsError):
        q = q_h
        for step in range(1, 101):
            q = model.inverse(p_h + 0.01 * step * w, q)
    assert gain.estimate_mu(model, q_ref, radius=0.5, samples=400, seed=0).left_branch == 0


def test_the_gain_designs_determinant_sign_is_minus_the_dense_one(model, q_ref):
    """4000 configurations of a ball of radius 1.5 (both signs of det A_q occur)."""
    from skytow.plant.model import star_kinematics

    q = np.ascontiguousarray((q_ref + gain.sample_ball(1.5, 4000, 3)).T)
    _, (d_alpha, d_orient) = star_kinematics(model, q)
    dense = np.sign(np.linalg.det(model.positions_and_jacobian_batch(np.ascontiguousarray(q.T))[1]))
    assert 0.05 < np.mean(dense > 0) < 0.95
    np.testing.assert_array_equal(np.sign(gain._star_determinant(d_alpha, d_orient)), -dense)


# -- mutation survivors of plant/model.py's branch checks worth a test (docs/development.md) ---
def test_the_leaving_robot_is_the_one_whose_largest_coordinate_move_is_largest():
    """Robot r moves 0.5 m back along one axis; the others move 0.3 m along all three (more in
    sum, less in max), from a start that is not the origin."""
    p_from = np.arange(9.0) / 10.0
    for robot in (1, 2, 3):
        for axis in range(3):
            move = np.full(9, 0.3)
            move[3 * (robot - 1):3 * robot] = 0.0
            move[3 * (robot - 1) + axis] = -0.5
            assert leaving_robot(p_from, p_from + move) == robot
            assert leaving_robot(p_from + move, p_from) == robot


def test_the_branch_check_names_the_quantity_that_changes_sign_the_robot_and_the_step():
    check_branch((2.0, 0.5), (0.1, 0.9), robot=2, step=1, steps=3, context="c")  # both keep their sign
    check_branch((-2.0, -0.5), (-0.1, -0.9), robot=2, step=1, steps=3, context="c")
    with pytest.raises(BranchError) as caught:
        check_branch((-2.0, 0.5), (0.3, 0.4), robot=3, step=2, steps=5, context="here")
    error = caught.value
    assert (error.quantity, error.before, error.after, error.robot, error.step, error.steps) == (
        "det A_q", -2.0, 0.3, 3, 2, 5)
    assert str(error) == ("inverse kinematics (here): robot 3's path leaves the branch it started on, across a "
                          "singular surface: det A_q changes sign (-2 -> 0.3); refused, the robots' motion would "
                          "put the load on another branch of h^-1")
    with pytest.raises(BranchError) as caught:
        check_branch((1.5, 0.5), (1.0, -0.25), robot=1, step=4, steps=4, context="there")
    error = caught.value
    assert (error.quantity, error.before, error.after, error.robot, error.step, error.steps) == (
        "cos(phi) cos(theta)", 0.5, -0.25, 1, 4, 4)
    assert str(error) == ("inverse kinematics (there): robot 1's path leaves the branch it started on, the load "
                          "turning over: cos(phi) cos(theta) changes sign (0.5 -> -0.25); refused, the robots' "
                          "motion would put the load on another branch of h^-1")
    with pytest.raises(BranchError) as caught:  # both change: the determinant is named
        check_branch((1.0, 1.0), (-1.0, -1.0), robot=1, step=1, steps=1, context="")
    assert caught.value.quantity == "det A_q"


def test_the_refusal_names_the_robot_that_moves_and_newtons_failure_names_the_step(model, q_ref):
    q = q_ref.copy()
    q[1] += 1.2  # robot 2's turn: the far alpha of the first test, for alpha_2
    with pytest.raises(BranchError) as caught:
        model.inverse(model.positions(q), q_ref)
    assert caught.value.robot == 2 and "robot 2's path" in str(caught.value)
    q = q_ref.copy()
    q[0] += 1.3  # one robot step of at most 10 m: Newton from q^r does not converge
    with pytest.raises(KinematicsError, match=r"^inverse kinematics \(continuation step 1/1\) did not converge in 30 "):
        model.inverse(model.positions(q), q_ref, max_step_m=10.0)
