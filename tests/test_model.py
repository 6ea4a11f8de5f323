"""plant.model: the Fly-Crane kinematics, Jacobian, inverse kinematics and statics of MODEL.md.

Tolerances:
- analytic Jacobian vs central differences with step 1e-5: 1e-7 (truncation ~1e-10 and
  rounding ~1e-11 at that step; observed worst ~3e-11);
- fast path vs reference path, per-robot rows vs full Jacobian: 1e-12 (same formulas,
  different rounding);
- inverse kinematics: ``|h(q) - p|_inf <= 1e-12`` m (the Newton tolerance);
- MODEL.md's facts at q^r: to the digits it prints.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy.optimize import brentq

from skytow.plant.model import (
    GRAVITY_M_S2,
    FlyCrane,
    IK_CONTINUATION_STEP_M,
    KinematicsError,
    ModelShapeError,
    flat_kinematics,
    max_abs,
    robot_position_and_rows,
    rotation_matrix,
    star_kinematics,
)
import kinematics_reference as reference

FD_STEP = 1e-5
FD_TOLERANCE = 1e-7
PATH_TOLERANCE = 1e-12
IK_TOLERANCE_M = 1e-12


def central_differences(model: FlyCrane, q: np.ndarray, step: float = FD_STEP) -> np.ndarray:
    columns = [(model.positions(q + step * e) - model.positions(q - step * e)) / (2 * step) for e in np.eye(9)]
    return np.stack(columns, axis=1)


def near_reference(q_ref: np.ndarray, rng: np.random.Generator, count: int, spread: float = 0.3) -> np.ndarray:
    return q_ref + spread * rng.uniform(-1.0, 1.0, size=(count, 9))


def equal_angles_level(alpha: float) -> np.ndarray:
    return np.array([alpha, alpha, alpha, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


# -- known answers: geometry ---------------------------------------------------------------
def test_robot_positions_at_q_ref_match_the_geometry_of_model_md(model, q_ref):
    vertices = (1.0 / np.sqrt(3.0)) * np.array(
        [[np.cos(b), np.sin(b), 0.0] for b in np.deg2rad([90.0, 210.0, 330.0])]
    )
    d = np.sqrt(1.5**2 - 0.5**2)
    assert model.radius_m == pytest.approx(np.sqrt(2.0), abs=1e-15)
    alpha = np.deg2rad(75.0)
    expected = []
    for i in range(3):
        c = 0.5 * (vertices[i] + vertices[(i + 1) % 3])
        n = c / np.linalg.norm(c)
        expected.append(np.array([0.5, 0.5, 0.0]) + c + d * (np.cos(alpha) * n + np.sin(alpha) * np.array([0, 0, 1.0])))
    np.testing.assert_allclose(model.positions(q_ref), np.concatenate(expected), rtol=0, atol=1e-14)


@pytest.mark.parametrize("geometry", [{}, {"edge_m": 0.8, "cable_m": 1.2}])
def test_every_cable_has_its_length_at_random_configurations(geometry, rng):
    model = FlyCrane(**geometry)
    for q in rng.uniform(-np.pi, np.pi, size=(20, 9)):
        robots = model.positions(q).reshape(3, 3)
        rotation = _rotation(*q[6:9])
        vertices = q[3:6] + model.vertices_b @ rotation.T
        for i in range(3):
            for vertex in (i, (i + 1) % 3):
                assert np.linalg.norm(robots[i] - vertices[vertex]) == pytest.approx(model.cable_m, abs=1e-12)


def _rotation(phi, theta, psi):
    return reference.rotation_and_derivatives(phi, theta, psi)[0]  # Rz @ Ry @ Rx, as MODEL.md reads


# -- known answers: the Jacobian -------------------------------------------------------------
def test_jacobian_matches_central_differences_near_q_ref(model, q_ref, rng):
    for q in near_reference(q_ref, rng, 8):
        np.testing.assert_allclose(model.jacobian(q), central_differences(model, q), rtol=0, atol=FD_TOLERANCE)


def test_jacobian_matches_central_differences_for_another_geometry(rng, q_ref):
    model = FlyCrane(edge_m=0.8, cable_m=1.2)
    for q in near_reference(q_ref, rng, 3, spread=1.0):
        np.testing.assert_allclose(model.jacobian(q), central_differences(model, q), rtol=0, atol=FD_TOLERANCE)


def test_jacobian_has_the_star_structure_of_eq_3(model, q_ref, rng):
    for q in near_reference(q_ref, rng, 8, spread=1.0):
        jac = model.jacobian(q)
        for robot in range(3):
            rows = slice(3 * robot, 3 * robot + 3)
            for alpha in range(3):
                column = jac[rows, alpha]
                if alpha == robot:
                    assert np.linalg.norm(column) == pytest.approx(model.radius_m, rel=1e-12)
                else:
                    assert np.all(column == 0.0), f"robot {robot + 1} rows, alpha_{alpha + 1} column: {column}"
            np.testing.assert_array_equal(jac[rows, 3:6], np.eye(3))
            # The six load columns are full: every robot's rows use every load coordinate.
            # (Within a column, the yaw z-entry is zero by geometry: e_z x w has no z part.)
            for load in range(3, 9):
                assert np.linalg.norm(jac[rows, load]) > 1e-6, f"robot {robot + 1}, column {load}"


def test_jacobian_does_not_depend_on_the_load_position(model, q_ref, rng):
    q = near_reference(q_ref, rng, 1)[0]
    moved = q.copy()
    moved[3:6] += [3.0, -2.0, 7.0]
    np.testing.assert_array_equal(model.jacobian(q), model.jacobian(moved))


def test_fast_path_equals_reference_path_on_random_batches(model, rng):
    for spread in (0.3, np.pi, 10.0):
        q = rng.uniform(-spread, spread, size=(200, 9))
        p_fast, jac_fast = model.positions_and_jacobian_batch(q)
        p_slow, jac_slow = reference.positions_and_jacobian(model, q)
        np.testing.assert_allclose(p_fast, p_slow, rtol=0, atol=PATH_TOLERANCE * max(1.0, spread))
        np.testing.assert_allclose(jac_fast, jac_slow, rtol=0, atol=PATH_TOLERANCE)
        p_only, nothing = model.positions_and_jacobian_batch(q, with_jacobian=False)
        assert nothing is None
        np.testing.assert_array_equal(p_only, p_fast)


def test_the_batched_kernel_is_the_scalar_kernel_to_rounding_and_the_batch_methods_its_dense_form(model, rng):
    """One layout, (9, M): the star blocks are the dense Jacobian's entries, and each column
    is the scalar kernel's answer for that configuration (different rounding: 1e-12)."""
    q = np.pi * rng.uniform(-1.0, 1.0, size=(9, 64))
    p, (d_alpha, d_orient) = star_kinematics(model, q)
    assert p.shape == (9, 64) and d_alpha.shape == (3, 3, 64) and d_orient.shape == (3, 3, 3, 64)
    p_dense, jac_dense = model.positions_and_jacobian_batch(q.T)
    np.testing.assert_array_equal(p_dense, p.T)
    for i in range(3):
        rows = slice(3 * i, 3 * i + 3)
        np.testing.assert_array_equal(jac_dense[:, rows, i], d_alpha[i].T)
        np.testing.assert_array_equal(jac_dense[:, rows, 6:], np.moveaxis(d_orient[i], -1, 0))
        np.testing.assert_array_equal(jac_dense[:, rows, 3:6], np.broadcast_to(np.eye(3), (64, 3, 3)))
        others = [j for j in range(3) if j != i]
        assert not jac_dense[:, rows][:, :, others].any()  # the star structure
    for column in range(64):
        p_one, jac_one = flat_kinematics(model, q[:, column])
        np.testing.assert_allclose(p_one, p[:, column], rtol=0, atol=PATH_TOLERANCE)
        np.testing.assert_allclose(np.reshape(jac_one, (9, 9)), jac_dense[column], rtol=0, atol=PATH_TOLERANCE)
    assert star_kinematics(model, q, with_jacobian=False)[1] is None
    np.testing.assert_array_equal(star_kinematics(model, q, with_jacobian=False)[0], p)


def test_rotation_matrix_takes_arrays_of_angles_too(rng):
    angles = rng.uniform(-np.pi, np.pi, size=(3, 7))
    batch = rotation_matrix(*angles)
    assert batch.shape == (7, 3, 3)
    for k in range(7):
        np.testing.assert_allclose(batch[k], rotation_matrix(*angles[:, k]), rtol=0, atol=1e-16)
    np.testing.assert_allclose(batch, reference.rotation_and_derivatives(*angles)[0], rtol=0, atol=1e-15)


def test_rotation_matrix_of_angle_arrays_of_any_shape_is_one_matrix_per_entry(rng):
    """Angles of shape (2, 5), and a scalar broadcast against them: shape (2, 5, 3, 3), entry
    (j, k) the matrix of angles (j, k) (a mutation survivor of issue 28: the entries stacked on
    axis +1 instead of -1 is the same for a 1-D batch only)."""
    phi, theta, psi = rng.uniform(-np.pi, np.pi, size=(3, 2, 5))
    for angles in ((phi, theta, psi), (phi, 0.3, psi)):
        batch = rotation_matrix(*angles)
        assert batch.shape == (2, 5, 3, 3)
        for j in range(2):
            for k in range(5):
                one = [angle if np.ndim(angle) == 0 else angle[j, k] for angle in angles]
                np.testing.assert_allclose(batch[j, k], rotation_matrix(*one), rtol=0, atol=1e-16)


def test_robot_position_and_rows_stack_to_positions_and_jacobian(model, q_ref, rng):
    for q in near_reference(q_ref, rng, 10, spread=1.0):
        parts = [robot_position_and_rows(model, q, robot) for robot in (1, 2, 3)]
        np.testing.assert_allclose(np.concatenate([p for p, _ in parts]), model.positions(q), rtol=0, atol=PATH_TOLERANCE)
        np.testing.assert_allclose(np.vstack([rows for _, rows in parts]), model.jacobian(q), rtol=0, atol=PATH_TOLERANCE)
        for robot in (1, 2, 3):
            np.testing.assert_allclose(model.robot_rows(q, robot), parts[robot - 1][1], rtol=0, atol=PATH_TOLERANCE)


def test_robot_position_and_rows_ignore_the_other_robots_angles(model, q_ref, rng):
    q = near_reference(q_ref, rng, 1)[0]
    for robot in (1, 2, 3):
        changed = q.copy()
        others = [j for j in range(3) if j != robot - 1]
        changed[others] += [0.4, -0.7]
        p_a, rows_a = robot_position_and_rows(model, q, robot)
        p_b, rows_b = robot_position_and_rows(model, changed, robot)
        np.testing.assert_array_equal(p_a, p_b)
        np.testing.assert_array_equal(rows_a, rows_b)


# -- known answers: facts at q^r (MODEL.md) ---------------------------------------------------
def test_determinant_condition_and_sigma_min_at_q_ref(model, q_ref):
    jac = model.jacobian(q_ref)
    assert round(float(np.linalg.det(jac)), 2) == -4.83
    assert round(float(np.linalg.cond(jac)), 1) == 7.0
    assert round(model.sigma_min(q_ref), 3) == 0.456
    assert model.sigma_min(q_ref) == pytest.approx(np.linalg.svd(jac, compute_uv=False).min(), rel=1e-14)


@pytest.mark.parametrize("load_mass_kg", [1.0, 2.5, 0.3])
def test_six_equal_tensions_at_q_ref(q_ref, load_mass_kg):
    model = FlyCrane(load_mass_kg=load_mass_kg)
    tensions = model.cable_tensions(q_ref)
    assert tensions.shape == (6,)
    # By symmetry each cable carries m_L g / 6 vertically; its vertical direction cosine is
    # d sin(alpha) / L, so t = L / (6 d sin alpha) m_L g = 0.1830... m_L g.
    fraction = 1.5 / (6 * np.sqrt(2.0) * np.sin(np.deg2rad(75.0)))
    assert round(fraction, 3) == 0.183
    np.testing.assert_allclose(tensions, fraction * load_mass_kg * GRAVITY_M_S2, rtol=1e-12)
    if load_mass_kg == 1.0:
        assert np.all(np.round(tensions, 3) == 1.795)


def test_tensions_balance_the_load_at_random_configurations(q_ref, rng):
    model = FlyCrane(edge_m=0.9, cable_m=1.3, load_mass_kg=2.0)
    for q in q_ref + 0.2 * rng.uniform(-1.0, 1.0, size=(5, 9)):
        tensions = model.cable_tensions(q)
        robots = model.positions(q).reshape(3, 3)
        vertices = q[3:6] + model.vertices_b @ _rotation(*q[6:9]).T
        force, torque = np.zeros(3), np.zeros(3)
        # Cable 2(i-1) joins robot i to v_i, cable 2(i-1)+1 to v_(i+1).
        for cable, (robot, vertex) in enumerate((i, v) for i in range(3) for v in (i, (i + 1) % 3)):
            pull = tensions[cable] * (robots[robot] - vertices[vertex]) / model.cable_m
            force += pull
            torque += np.cross(vertices[vertex] - q[3:6], pull)
        np.testing.assert_allclose(force, [0.0, 0.0, 2.0 * GRAVITY_M_S2], rtol=0, atol=1e-12)
        np.testing.assert_allclose(torque, 0.0, rtol=0, atol=1e-12)


def test_rotation_matrix_matches_the_product_of_the_three_rotations(rng):
    for phi, theta, psi in rng.uniform(-np.pi, np.pi, size=(50, 3)):
        np.testing.assert_allclose(rotation_matrix(phi, theta, psi), _rotation(phi, theta, psi), rtol=0, atol=1e-15)


def test_tensions_all_columns_at_once_match_the_cable_by_cable_reference(q_ref, rng):
    model = FlyCrane(edge_m=0.9, cable_m=1.3, load_mass_kg=2.0)
    for q in [q_ref, *(q_ref + 0.3 * rng.uniform(-1.0, 1.0, size=(20, 9)))]:
        np.testing.assert_allclose(model.cable_tensions(q), reference.cable_tensions(model, q), rtol=1e-12, atol=1e-12)


def test_tensions_are_negative_on_the_inverted_branch(model, q_ref):
    # The platform mirrored above the robots (alpha = -75 deg, z = 2 d sin 75 deg) puts the
    # robots in the same places; its cables would have to push.
    inverted = q_ref.copy()
    inverted[:3] = -q_ref[:3]
    inverted[5] = 2 * model.radius_m * np.sin(q_ref[0])
    np.testing.assert_allclose(model.positions(inverted), model.positions(q_ref), atol=1e-14)
    np.testing.assert_allclose(model.cable_tensions(inverted), -model.cable_tensions(q_ref), rtol=1e-12)


def test_singular_at_zero_cable_angle(model):
    assert model.sigma_min(equal_angles_level(0.0)) < 1e-12


def test_singular_near_101_8_degrees_for_equal_angles(model, q_ref):
    # Three singular values vanish together there, so det A_q has a triple root: its cube
    # root crosses zero transversally and Brent's method brackets it cleanly.
    def det_cbrt(alpha_deg):
        return float(np.cbrt(np.linalg.det(model.jacobian(equal_angles_level(np.deg2rad(alpha_deg))))))

    assert det_cbrt(95.0) < 0 < det_cbrt(110.0)
    root_deg = brentq(det_cbrt, 95.0, 110.0, xtol=1e-12)
    assert round(root_deg, 1) == 101.8
    assert model.sigma_min(equal_angles_level(np.deg2rad(root_deg))) < 1e-9
    assert model.sigma_min(equal_angles_level(np.deg2rad(101.8))) < 1e-3 * model.sigma_min(q_ref)


def test_singular_where_cos_theta_is_zero(model, q_ref):
    q = q_ref.copy()
    q[7] = np.pi / 2
    assert model.sigma_min(q) < 1e-12


# -- inverse kinematics ------------------------------------------------------------------------
def test_inverse_reproduces_the_target_and_recovers_the_nearby_q(model, q_ref, rng):
    for _ in range(8):
        q_true = q_ref + 0.2 * rng.uniform(-1.0, 1.0, size=9)
        q_near = q_true + 0.05 * rng.uniform(-1.0, 1.0, size=9)
        target = model.positions(q_true)
        q = model.inverse(target, q_near)
        assert np.max(np.abs(model.positions(q) - target)) <= IK_TOLERANCE_M
        np.testing.assert_allclose(q, q_true, rtol=0, atol=1e-10)


def test_inverse_follows_the_branch_of_q_near(model, q_ref):
    inverted = q_ref.copy()
    inverted[:3] = -q_ref[:3]
    inverted[5] = 2 * model.radius_m * np.sin(q_ref[0])
    step = np.array([0.02, -0.01, 0.03, 0.05, -0.02, 0.04, 0.01, -0.02, 0.03])
    target = model.positions(q_ref + step)
    hanging = model.inverse(target, q_ref)
    pushed = model.inverse(target, inverted)
    np.testing.assert_allclose(hanging, q_ref + step, atol=1e-10)
    for q in (hanging, pushed):
        assert np.max(np.abs(model.positions(q) - target)) <= IK_TOLERANCE_M
    assert np.linalg.norm(pushed - inverted) < 0.2
    assert np.linalg.norm(pushed - hanging) > 2.0


def test_inverse_of_a_long_move_uses_continuation(model, q_ref):
    # 0.6 m for robot 1 alone is twelve continuation steps of 0.05 m.
    target = model.positions(q_ref) + np.array([0.0, 0.0, 0.6, 0, 0, 0, 0, 0, 0])
    q = model.inverse(target, q_ref)
    assert np.max(np.abs(model.positions(q) - target)) <= IK_TOLERANCE_M


@pytest.mark.parametrize(
    ("p", "q_near", "match"),
    [
        (np.zeros(8), None, r"^p: expected shape \(9,\), got \(8,\)"),
        (np.zeros((3, 3)), None, r"^p: expected shape \(9,\), got \(3, 3\)"),
        (np.r_[np.nan, np.zeros(8)], None, r"^p: expected finite numbers"),
        (None, np.zeros(10), r"^q_near: expected shape \(9,\), got \(10,\)"),
        (None, np.r_[np.zeros(8), np.inf], r"^q_near: expected finite numbers"),
    ],
)
def test_inverse_rejects_bad_arrays_naming_the_argument(model, q_ref, p, q_near, match):
    p = model.positions(q_ref) if p is None else p
    q_near = q_ref if q_near is None else q_near
    with pytest.raises(ModelShapeError, match=match):
        model.inverse(p, q_near)


def test_model_shape_error_is_a_value_error(model):
    with pytest.raises(ValueError, match=r"^q: expected shape \(9,\), got \(3,\)"):
        model.jacobian([1.0, 2.0, 3.0])
    with pytest.raises(ModelShapeError, match=r"^q: expected finite numbers"):
        model.positions(np.full(9, np.nan))


@pytest.mark.parametrize("move", [[10.0, 0, 0, 0, 0, 0, 0, 0, 0], [3.0, 0, 0, -3.0, 0, 0, 0, 0, 0]])
def test_inverse_out_of_reach_raises_kinematics_error(model, q_ref, move):
    target = model.positions(q_ref) + np.array(move)
    with pytest.raises(KinematicsError, match=r"did not converge|singular") as caught:
        model.inverse(target, q_ref)
    assert "continuation step" in str(caught.value)


def test_geometry_errors_name_the_parameter():
    with pytest.raises(ValueError, match=r"^FlyCrane.cable_m: a cable of 0.4 m cannot reach both ends"):
        FlyCrane(cable_m=0.4)
    # Exactly half the edge is refused too: the robot's circle about the edge has radius 0
    # (a mutation survivor of issue 28: `<` for `<=` passed every test).
    with pytest.raises(ValueError, match=r"^FlyCrane.cable_m: a cable of 0.5 m cannot reach both ends of a 1.0 m"):
        FlyCrane(edge_m=1.0, cable_m=0.5)
    assert FlyCrane(edge_m=1.0, cable_m=np.nextafter(0.5, 1.0)).radius_m > 0.0
    with pytest.raises(ValueError, match=r"^FlyCrane.load_mass_kg: expected a positive number, got 0"):
        FlyCrane(load_mass_kg=0)
    with pytest.raises(ValueError, match=r"^robot: expected 1, 2 or 3, got 4"):
        FlyCrane().robot_rows(np.zeros(9), 4)


# -- mutation survivors of plant/model.py worth a test (docs/development.md) -------------------------
def test_the_flat_kernel_takes_a_list_as_it_takes_an_array(model, q_ref):
    """A list of floats (as a message body holds) gives the same floats as the array, bit for
    bit, for every robot subset and with or without the Jacobian."""
    q = q_ref + np.array([0.1, -0.2, 0.05, 0.3, -0.1, 0.2, 0.1, -0.05, 0.2])
    for robots in ((0, 1, 2), (1,), (0, 2)):
        for with_jacobian in (True, False):
            assert flat_kinematics(model, q.tolist(), robots, with_jacobian) == flat_kinematics(model, q, robots,
                                                                                               with_jacobian)
    p, jac = flat_kinematics(model, list(q))
    np.testing.assert_array_equal(np.array(p), model.positions(q))
    np.testing.assert_array_equal(np.array(jac).reshape(9, 9), model.jacobian(q))


@pytest.mark.parametrize("pull", [[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, -10.0, 0.0]])
def test_newtons_failure_says_the_residual_where_and_why(model, q_ref, pull):
    """Out of reach: robot 1 10 m away from the others (the cables do not stretch). The text
    names the context, the count of iterations, the residual's size (positive, in m), the q it
    ended at and the hint."""
    p = model.positions(q_ref) + np.array(pull + [0.0] * 6)
    with pytest.raises(KinematicsError) as caught:
        model.newton(p, q_ref.copy(), context="a test")
    text = str(caught.value)
    assert text.startswith("inverse kinematics (a test) did not converge in 30 Newton iterations: residual ")
    residual = float(text.split("residual ")[1].split(" m at q=")[0])
    q_end = np.array(json.loads(text.split(" m at q=")[1].split("; ")[0]))
    # the largest distance it could not close, at the q it names
    assert residual == float(f"{np.max(np.abs(model.positions(q_end) - p)):.3g}") and residual > 0.1
    assert text.endswith("; the target is probably near a singularity or out of reach")
    assert " m at q=[" in text


def test_bad_input_to_the_tensions_names_q(model):
    with pytest.raises(ModelShapeError, match=r"^q: expected shape \(9,\), got \(8,\)$"):
        model.cable_tensions(np.zeros(8))
    with pytest.raises(ModelShapeError, match=r"^q: expected finite numbers, got \[nan"):
        model.cable_tensions([np.nan] + [0.0] * 8)


def test_newton_from_the_answer_or_within_the_tolerance_returns_it(model, q_ref):
    """From the answer itself the residual is 0 <= IK_TOLERANCE_M: converged at once, one
    polishing step, the answer unchanged to rounding."""
    from skytow.plant.model import IK_TOLERANCE_M

    target = model.positions(q_ref)
    np.testing.assert_allclose(model.newton(target, q_ref.copy()), q_ref, rtol=0, atol=1e-14)
    # a target off by exactly less than the tolerance is accepted without a second solve
    nudged = target + IK_TOLERANCE_M / 2
    q = model.newton(nudged, q_ref.copy())
    assert np.max(np.abs(model.positions(q) - nudged)) < IK_TOLERANCE_M / 100


def test_max_abs_is_the_largest_size_and_nan_if_any_is_nan():
    assert max_abs([]) == 0.0
    assert max_abs([-3.0, 2.0, 1.0]) == 3.0 and max_abs([0.25, -0.5, 0.5]) == 0.5
    values = np.random.default_rng(3).normal(size=9)
    assert max_abs(values.tolist()) == float(np.max(np.abs(values)))
    for spoilt in ([float("nan")], [1.0, float("nan"), 5.0], [5.0, 1.0, float("nan")]):
        assert np.isnan(max_abs(spoilt))


def test_newtons_failure_without_a_context_says_so_in_empty_brackets(model, q_ref):
    p = model.positions(q_ref) + np.array([10.0] + [0.0] * 8)
    with pytest.raises(KinematicsError, match=r"^inverse kinematics \(\) did not converge in 30 Newton iterations"):
        model.newton(p, q_ref.copy())


class _CountingFlyCrane(FlyCrane):
    """The Fly-Crane counting its evaluations of h (True: with A_q)."""

    calls: list = []

    def positions_and_jacobian_single(self, q, *, with_jacobian: bool = True):
        self.calls.append(with_jacobian)
        return super().positions_and_jacobian_single(q, with_jacobian=with_jacobian)


def test_inverse_is_the_plain_continuation_bit_for_bit_and_evaluates_h_once_per_newton_iteration(q_ref):
    """The continuation hands each Newton solve the evaluation its branch check made at the
    step's start (issue 27's speed-up): the same q to the bit as plain Newton from point to point
    of the straight path in ceil(max |dp| / 0.05) steps, with one evaluation fewer per step, and
    that one spent on the branch check. (Mutation survivors of issue 28: the evaluation dropped or
    used at the wrong iteration, the step count, the path's points.)"""
    counting = _CountingFlyCrane()
    q_end = q_ref + np.array([0.3, -0.2, 0.25, 0.1, 0.05, -0.1, 0.1, 0.05, -0.1])
    p, start = counting.positions(q_end), counting.positions(q_ref)
    steps = int(np.ceil(np.max(np.abs(p - start)) / IK_CONTINUATION_STEP_M))
    assert steps > 3
    counting.calls.clear()
    q = q_ref.copy()
    for step in range(1, steps + 1):
        q = counting.newton(start + (step / steps) * (p - start), q)
    plain = len(counting.calls)
    assert plain > 2 * steps  # more than one Newton iteration a step
    counting.calls.clear()
    np.testing.assert_array_equal(counting.inverse(p, q_ref), q)
    assert counting.calls == [True] * (1 + plain)
    # a move within one step is one Newton solve from q_near
    near = start + 0.01
    counting.calls.clear()
    q = counting.newton(near, q_ref.copy())
    plain = len(counting.calls)
    counting.calls.clear()
    np.testing.assert_array_equal(counting.inverse(near, q_ref), q)
    assert counting.calls == [True] * (1 + plain)
    at_start = counting.positions_and_jacobian_single(q_ref)
    counting.calls.clear()
    given = counting.newton(start + (1 / steps) * (p - start), q_ref.copy(), at_start=at_start)
    with_given = len(counting.calls)
    np.testing.assert_array_equal(given, counting.newton(start + (1 / steps) * (p - start), q_ref.copy()))
    assert len(counting.calls) == 2 * with_given + 1 and with_given > 0


def test_a_continuation_step_that_jumps_to_another_branch_is_refused_naming_it(model, q_ref):
    """h(q^r + 1.2 in alpha_1) in three robot steps of at most 0.5 m: Newton's second solve
    leaves the branch by more than IK_MAX_JUMP; the text names the step, the jump, the step
    size and sigma_min where it left (the first step's q)."""
    q_far = q_ref.copy()
    q_far[0] += 1.2
    p, start = model.positions(q_far), model.positions(q_ref)
    with pytest.raises(KinematicsError) as caught:
        model.inverse(p, q_ref, max_step_m=0.5)
    text = str(caught.value)
    left = model.newton(start + (1 / 3) * (p - start), q_ref.copy())
    assert re.fullmatch(
        r"inverse kinematics \(continuation step 2/3\) jumped by ([0-9.e+]+) in q for a robot step of at most 0\.5 m: "
        r"another branch, near a singularity \(sigma_min\(A_q\) = "
        + re.escape(f"{model.sigma_min(left):.3g}") + r" where it left\)", text), text
    assert float(re.search(r"jumped by ([0-9.e+]+)", text).group(1)) > 1.0
    assert f"{model.sigma_min(left):.3g}" != f"{model.sigma_min(q_ref):.3g}"
