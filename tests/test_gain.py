"""agents.gain: g, (21), (25), (26), the offline gain (22) and the estimate mu_hat (19).

The closed forms are held to their defining properties rather than to themselves:
``g(tau_s_bar; mu) = 1`` to 1e-12, ``g < 1`` strictly inside ``(0, tau_s_bar)`` and ``> 1``
beyond it, ``tau_o_bar`` the minimiser of ``g`` against a grid of step 1e-4 (so to 1e-4 in
tau and 1e-7 in g), ``rho = g(tau_o_bar)`` to 1e-14. mu_hat is checked against an
independent ``solve_ivp`` of (12) at the sample that set it (relative 1e-6), with 100-400
samples per estimate. Its fast pieces are held to their slow twins: the star-structured
solve to ``np.linalg.solve`` on the reference Jacobian (relative 1e-13), and the compacted
tau loop to the reference loop on the same samples (relative 1e-7, the same tau).
"""

from __future__ import annotations

import numpy as np
import pytest

from skytow.agents.gain import (
    MU_BLOCK,
    _mu_batch,
    _StarFactor,
    estimate_mu,
    g,
    offline_gain_per_s,
    rho,
    sample_ball,
    tau_o_bar,
    tau_s_bar,
)
from skytow.agents.laws import auxiliary_trajectory_ivp
from conftest import PERIOD_S
from kinematics_reference import positions_and_jacobian as reference_kinematics
from skytow.bench.numerics import mu_batch_baseline
from skytow.plant.model import star_kinematics

# (0, 3] with both branches of (21) (mu < 1, mu >= 1) and of (25)-(26) (mu < 1/2, >= 1/2).
MU_GRID = np.concatenate([np.linspace(0.05, 3.0, 30), [0.25, 0.5, 0.75, 1.0, 2.0, 3.0]])
TAU_GRID_STEP = 1e-4
EDGE = 1e-9


@pytest.mark.parametrize("mu", MU_GRID)
def test_g_equals_one_at_tau_s_bar(mu):
    assert g(tau_s_bar(mu), mu) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("mu", MU_GRID)
def test_g_below_one_exactly_on_the_open_interval(mu):
    end = tau_s_bar(mu)
    inside = np.linspace(0.0, end, 2001)[1:-1]
    assert np.all(g(inside, mu) < 1.0)
    beyond = np.linspace(end, 4.0 * end, 2001)[1:]
    assert np.all(g(beyond, mu) > 1.0)


@pytest.mark.parametrize("mu", MU_GRID)
def test_tau_o_bar_minimises_g_and_rho_is_the_minimum(mu):
    taus = np.arange(0.0, 3.0, TAU_GRID_STEP)
    values = g(taus, mu)
    assert tau_o_bar(mu) == pytest.approx(taus[np.argmin(values)], abs=TAU_GRID_STEP)
    assert g(tau_o_bar(mu), mu) <= values.min() + 1e-15
    assert g(tau_o_bar(mu), mu) >= values.min() - 1e-7
    assert rho(mu) == pytest.approx(float(g(tau_o_bar(mu), mu)), abs=1e-14)
    assert 0.0 < rho(mu) < 1.0
    assert 0.0 < tau_o_bar(mu) < tau_s_bar(mu)


def test_closed_forms_of_prop_4_and_5():
    assert (tau_s_bar(0.0), tau_o_bar(0.0), rho(0.0)) == (2.0, 1.0, 0.0)  # dead-beat
    assert tau_s_bar(2.0) == 0.5
    assert tau_s_bar(0.75) == pytest.approx(4.0 / (1.0 + np.sqrt(7.0)), rel=1e-15)
    assert (tau_o_bar(0.3), rho(0.3)) == (1.0, 0.3)
    assert (tau_o_bar(2.0), rho(2.0)) == (0.25, 0.875)


@pytest.mark.parametrize("function", [tau_s_bar, tau_o_bar, rho])
@pytest.mark.parametrize("mu", [0.5, 1.0])
def test_continuous_at_the_branch_points(function, mu):
    assert function(mu - EDGE) == pytest.approx(function(mu + EDGE), abs=1e-8)
    assert function(mu) == pytest.approx(function(mu + EDGE), abs=1e-8)


@pytest.mark.parametrize("mu", [0.0, 0.1, 0.3, 0.4999])
def test_offline_gain_below_one_half_is_one_over_t(mu):
    assert offline_gain_per_s(mu, PERIOD_S) == 1.0 / PERIOD_S
    assert offline_gain_per_s(mu, 0.02) == 50.0


def test_offline_gain_above_one_half():
    mu = 0.8
    assert offline_gain_per_s(mu, PERIOD_S) == pytest.approx(1.0 / (2 * mu * PERIOD_S), rel=1e-15)


@pytest.mark.parametrize("function", [tau_s_bar, tau_o_bar, rho])
@pytest.mark.parametrize("mu", [-0.1, np.nan, np.inf])
def test_bad_mu_is_a_value_error(function, mu):
    with pytest.raises(ValueError, match=r"^mu: expected a finite number >= 0, got "):
        function(mu)


@pytest.mark.parametrize("period_s", [0.0, -0.01, np.nan, np.inf])
def test_bad_period_is_a_value_error(period_s):
    with pytest.raises(ValueError, match=r"^period_s: expected a positive number of seconds, got "):
        offline_gain_per_s(0.3, period_s)


def test_offline_gain_with_bad_mu_names_mu():
    with pytest.raises(ValueError, match=r"^mu: expected a finite number >= 0, got -1"):
        offline_gain_per_s(-1.0, PERIOD_S)


# -- sampling the ball ---------------------------------------------------------------------
def test_sample_ball_points_lie_within_the_radius():
    points = sample_ball(0.3, 700, seed=5)
    assert points.shape == (700, 9)
    assert np.all(np.linalg.norm(points, axis=1) <= 0.3)
    assert sample_ball(0.3, 0, seed=5).shape == (0, 9)


def test_sample_ball_is_uniform_in_volume():
    # For a uniform 9-ball, (|x| / r)^9 is uniform on [0, 1]: mean 1/2, std 0.29/sqrt(n).
    points = sample_ball(2.0, 2000, seed=1)
    assert np.mean((np.linalg.norm(points, axis=1) / 2.0) ** 9) == pytest.approx(0.5, abs=0.03)
    directions = points / np.linalg.norm(points, axis=1, keepdims=True)
    np.testing.assert_allclose(directions.mean(axis=0), 0.0, atol=0.08)


@pytest.mark.parametrize("first", [1, 100, MU_BLOCK, MU_BLOCK + 1])
def test_first_samples_do_not_depend_on_the_total(first):
    total = sample_ball(0.5, 3 * MU_BLOCK + 7, seed=3)
    np.testing.assert_array_equal(sample_ball(0.5, first, seed=3), total[:first])


def test_seed_changes_the_samples():
    assert not np.allclose(sample_ball(0.5, 10, seed=0), sample_ball(0.5, 10, seed=1))


# -- the estimate mu_hat (19) ----------------------------------------------------------------
@pytest.mark.parametrize("radius", [0.08, 0.5])
def test_mu_hat_grows_weakly_with_the_sample_count(model, q_ref, radius):
    estimates = [estimate_mu(model, q_ref, radius=radius, samples=n, seed=0) for n in (100, 200, 400)]
    values = [e.mu_hat for e in estimates]
    assert values[0] <= values[1] <= values[2], values
    assert [e.samples for e in estimates] == [100, 200, 400]
    assert all(e.seed == 0 and e.radius == radius and e.unconverged == 0 for e in estimates)


@pytest.fixture(scope="module")
def estimates(model):
    from conftest import reference_q

    return {radius: estimate_mu(model, reference_q(), radius=radius, samples=300, seed=0) for radius in (0.08, 0.5)}


def test_mu_hat_on_the_paper_balls(estimates):
    # Sec. V: r1 = 0.08 gives mu_hat < 1/2, r2 = 0.5 gives mu_hat > 1/2.
    assert 0.0 < estimates[0.08].mu_hat < 0.5
    assert estimates[0.5].mu_hat > 0.5


@pytest.mark.parametrize("radius", [0.08, 0.5])
def test_mu_hat_matches_solve_ivp_at_the_sample_that_set_it(model, q_ref, estimates, radius):
    estimate = estimates[radius]
    e_h, tau = estimate.e_h_at_max, estimate.tau_at_max
    assert np.linalg.norm(e_h) <= radius
    assert 0.0 < tau <= 3.0
    solution, _ = auxiliary_trajectory_ivp(model, q_ref + e_h, q_ref, tau, rtol=1e-11, atol=1e-13)
    e_prime = solution.sol(tau)
    assert np.linalg.norm(e_prime) < np.linalg.norm(e_h)  # tau is inside (0, tau_s(e_h))
    ratio = np.linalg.norm(e_prime - (1.0 - tau) * e_h) / (tau**2 * np.linalg.norm(e_h))
    assert estimate.mu_hat == pytest.approx(ratio, rel=1e-6)


def test_progress_is_reported(model, q_ref):
    calls = []
    estimate_mu(model, q_ref, radius=0.08, samples=20, seed=0, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(20, 20)]


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"radius": 0.0, "samples": 10}, r"^radius: expected a positive number, got 0.0"),
        ({"radius": np.nan, "samples": 10}, r"^radius: expected a positive number, got nan"),
        ({"radius": 0.1, "samples": 0}, r"^samples: expected a positive integer, got 0"),
        ({"radius": 0.1, "samples": 2.5}, r"^samples: expected a positive integer, got 2.5"),
    ],
)
def test_estimate_mu_rejects_bad_options(model, q_ref, options, match):
    with pytest.raises(ValueError, match=match):
        estimate_mu(model, q_ref, **options)


# -- the fast pieces of (19) against their slow, obvious twins -------------------------------
# Relative to the solution's size; measured <= 4e-15, also at cond(A_q) ~ 190 (alpha = 100 deg,
# near the singular ~101.8 deg), so 1e-13 leaves a margin of 25.
STAR_SOLVE_RTOL = 1e-13
# Both loops stop Newton at 1e-12 m but predict differently (quadratic against secant);
# measured <= 2e-9 on 1024 samples at r = 0.08 and at r = 0.5.
MU_BATCH_RTOL = 1e-7


@pytest.mark.parametrize(("alpha_deg", "radius", "count"), [(75.0, 0.5, 256), (75.0, 0.5, 1), (100.0, 0.02, 64)])
def test_star_factor_solves_like_a_dense_solve(model, q_ref, alpha_deg, radius, count):
    centre = q_ref.copy()
    centre[:3] = np.deg2rad(alpha_deg)
    q = centre + sample_ball(radius, count, seed=4)
    _, jac = reference_kinematics(model, q)
    rhs = np.random.default_rng(0).normal(size=(count, 9))
    exact = np.linalg.solve(jac, rhs[..., None])[..., 0]
    _, blocks = star_kinematics(model, np.ascontiguousarray(q.T))
    x = _StarFactor(*blocks).solve(np.ascontiguousarray(rhs.T)).T
    assert np.max(np.abs(x - exact) / np.abs(exact).max(axis=1, keepdims=True)) < STAR_SOLVE_RTOL


def test_fast_mu_batch_follows_each_sample_like_the_reference(model, q_ref):
    # Samples of very different sizes leave the ball at different steps, so the fast loop's
    # working set is compressed many times; a zero sample has no path at all (0 at tau 0).
    points = np.concatenate([sample_ball(0.5, 40, seed=2), np.zeros((1, 9)), sample_ball(0.08, 40, seed=3)])
    fast, fast_tau, fast_failed = _mu_batch(model, q_ref, points)
    slow, slow_tau, slow_failed = mu_batch_baseline(model, q_ref, points)
    assert fast[40] == slow[40] == 0.0 and fast_tau[40] == slow_tau[40] == 0.0
    np.testing.assert_allclose(fast, slow, rtol=MU_BATCH_RTOL, atol=0.0)
    assert np.array_equal(fast_tau, slow_tau)
    assert fast_failed == slow_failed == 0


def test_newton_batch_says_per_sample_whether_it_reached_its_target(model, q_ref):
    """One batch, two targets: ``h`` of a nearby configuration (reached: the reference
    kinematics of the tests put its answer on the target to the tolerance) and one with robot 1
    10 m from where the cables and the platform let it be (not reached in ``NEWTON_MAX_ITERATIONS``: False, the batch still
    returns, and the other sample's answer is kept)."""
    from skytow.agents.gain import NEWTON_TOLERANCE_M, _newton_batch

    def h(q):
        return reference_kinematics(model, q[None, :])[0][0]

    near = q_ref + 0.02 * np.linspace(-1.0, 1.0, 9)
    reachable = h(near)
    unreachable = h(q_ref) + np.r_[10.0, 0, 0, 0, 0, 0, 0, 0, 0]  # robot 1 alone 10 m off: no rigid shape has it
    start = np.ascontiguousarray(np.stack([q_ref, q_ref], axis=1))
    q, converged = _newton_batch(model, start, np.ascontiguousarray(np.stack([reachable, unreachable], axis=1)))
    assert converged.tolist() == [True, False]
    assert np.max(np.abs(h(q[:, 0]) - reachable)) <= NEWTON_TOLERANCE_M
    assert np.allclose(q[:, 0], near, atol=1e-9)


def test_estimate_mu_defaults_to_seed_0_and_takes_a_single_sample(model, q_ref):
    """The README prints ``mu_hat`` "2000 samples, seed 0": the default seed is 0 (the same
    points as seed 0, not as seed 1); one sample is a valid (if weak) estimate: the ratio of
    that one point, the same as the first of seed 0's points on its own."""
    default = estimate_mu(model, q_ref, radius=0.08, samples=20)
    assert default.mu_hat == estimate_mu(model, q_ref, radius=0.08, samples=20, seed=0).mu_hat
    assert default.mu_hat != estimate_mu(model, q_ref, radius=0.08, samples=20, seed=1).mu_hat
    one = estimate_mu(model, q_ref, radius=0.08, samples=1, seed=0)
    ratio, _, _ = _mu_batch(model, q_ref, sample_ball(0.08, 1, 0))
    assert one.mu_hat == float(ratio[0]) > 0
