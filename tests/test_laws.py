"""agents.laws: the continuous law (8)-(10), the sampled offline law (11), the online planner
(23), and the inverse-kinematics line against an ODE solver on (12).

Tolerances:
- line points vs ``solve_ivp`` on (12) with rtol 1e-10, atol 1e-12: 1e-8 per coordinate
  (observed ~4e-11);
- ``tau_o_line_search`` vs ``tau_o_ivp`` (rtol 1e-10): 1e-8 (observed ~3e-11);
- Prop. 1, ``e(t) = exp(-K t) e(0)`` with DOP853 at rtol 1e-10: 1e-8 (observed ~4e-12);
- a law's stacked commands vs the full-Jacobian formula: 1e-12;
- quadratic convergence online: ``|e_(h+1)| <= C |e_h|^2`` with ``C = 0.6`` while
  ``|e_h| > 1e-10``; the observed ratios on paper-far-online are 0.44, 0.27, 0.33, 0.47.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from skytow.agents.gain import sample_ball
from skytow.agents.laws import (
    ZERO_ERROR,
    ContinuousLaw,
    OfflineAgentLaw,
    OnlinePlannerLaw,
    WaypointAgentLaw,
    WaypointPlannerLaw,
    auxiliary_trajectory_ivp,
    tau_o_ivp,
    tau_o_line_search,
)
from conftest import PERIOD_S, SCENARIOS
from skytow.system import scenario as scenarios
from skytow.system import simulate

IVP_RTOL = 1e-10
IVP_ATOL = 1e-12
LINE_VS_IVP = 1e-8
TAU_O_TOLERANCE = 1e-8
PROP_1_TOLERANCE = 1e-8
STACK_TOLERANCE = 1e-12
# Quadratic convergence constant for the online strategy on paper-far-online (see above).
QUADRATIC_C = 0.6
QUADRATIC_UNTIL = 1e-10
# |k_h T - 1| <= TAU_O_SLOPE |e_h|: tau_o -> 1 at first order (observed ratios <= 0.1).
TAU_O_SLOPE = 0.2

BALL_RADIUS = 0.45


@pytest.fixture(scope="module")
def errors_in_ball() -> np.ndarray:
    """Four e_h uniform in the 9-ball of radius 0.45, shape (4, 9)."""
    return sample_ball(BALL_RADIUS, 4, seed=11)


def line_point(model, q_h, q_ref, tau):
    """``e'(tau; e_h)`` as inverse kinematics along ``p_h + tau w`` from ``q_h``."""
    w = -(model.jacobian(q_h) @ (q_h - q_ref))
    return model.inverse(model.positions(q_h) + tau * w, q_h) - q_ref


# -- (12) against its closed form: the inverse-kinematics line --------------------------------
def test_inverse_kinematics_line_equals_solve_ivp_on_12(model, q_ref, errors_in_ball):
    taus = (0.25, 0.5, 1.0, 1.5)
    for e_h in errors_in_ball:
        q_h = q_ref + e_h
        solution, _ = auxiliary_trajectory_ivp(model, q_h, q_ref, max(taus), rtol=IVP_RTOL, atol=IVP_ATOL)
        assert solution.success, solution.message
        w = -(model.jacobian(q_h) @ e_h)
        for tau in taus:
            e_prime = solution.sol(tau)
            np.testing.assert_allclose(line_point(model, q_h, q_ref, tau), e_prime, rtol=0, atol=LINE_VS_IVP)
            # Along (12) the robots move on a straight line.
            np.testing.assert_allclose(model.positions(q_ref + e_prime), model.positions(q_h) + tau * w,
                                       rtol=0, atol=LINE_VS_IVP)
        search = tau_o_line_search(model, q_h, q_ref)
        np.testing.assert_allclose(search.q - q_ref, solution.sol(search.tau_o), rtol=0, atol=LINE_VS_IVP)


def test_tau_o_line_search_agrees_with_tau_o_ivp(model, q_ref, errors_in_ball):
    for e_h in errors_in_ball:
        q_h = q_ref + e_h
        search = tau_o_line_search(model, q_h, q_ref)
        assert search.status == "ok", search.message
        assert search.tau_o == pytest.approx(tau_o_ivp(model, q_h, q_ref, rtol=IVP_RTOL), abs=TAU_O_TOLERANCE)
        assert search.e_norm == pytest.approx(np.linalg.norm(search.q - q_ref), rel=1e-14)
        assert search.e_norm < np.linalg.norm(e_h)


def test_tau_o_is_a_minimum_of_the_error_on_the_line(model, q_ref, errors_in_ball):
    e_h = errors_in_ball[0]
    search = tau_o_line_search(model, q_ref + e_h, q_ref)
    for offset in (-0.05, -0.01, 0.01, 0.05):
        assert np.linalg.norm(line_point(model, q_ref + e_h, q_ref, search.tau_o + offset)) > search.e_norm
    np.testing.assert_allclose(model.positions(search.q),
                               model.positions(q_ref + e_h) - search.tau_o * model.jacobian(q_ref + e_h) @ e_h,
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("size", [0.0, 1e-15, 0.3 * ZERO_ERROR])
def test_zero_error_gives_tau_o_one_and_no_motion(model, q_ref, size):
    q_h = q_ref + size * np.ones(9) / 3.0
    search = tau_o_line_search(model, q_h, q_ref)
    assert (search.status, search.tau_o, search.iterations) == ("zero", 1.0, 0)
    np.testing.assert_array_equal(search.q, q_h)
    plan = OnlinePlannerLaw(model, q_ref, PERIOD_S).plan(q_h)
    assert plan.gain_per_s == 1.0 / PERIOD_S
    # Below ZERO_ERROR the configuration is the reference: u = 0 exactly (not -k A e_h, which
    # would be ~1e-13 m/s of rounding).
    assert plan.u.tolist() == [0.0] * 9


def test_online_plan_is_the_sampled_law_with_k_h_equal_tau_o_over_T(model, q_ref, errors_in_ball):
    q_h = q_ref + errors_in_ball[1]
    plan = OnlinePlannerLaw(model, q_ref, PERIOD_S).plan(q_h)
    assert plan.gain_per_s == pytest.approx(plan.search.tau_o / PERIOD_S, rel=1e-15)
    np.testing.assert_allclose(plan.u, -plan.gain_per_s * model.jacobian(q_h) @ (q_h - q_ref), rtol=0, atol=STACK_TOLERANCE)


# -- Prop. 1 and the continuous law (8)-(10) ----------------------------------------------------
@pytest.mark.parametrize("gain_per_s", [100.0, 30.0])
def test_simulate_continuous_gives_exponential_decay(gain_per_s):
    scenario = scenarios.with_overrides(
        scenarios.load(SCENARIOS / "paper-far-online.toml"),
        {"control": {"strategy": "continuous", "periods": 10, "continuous_gain_per_s": gain_per_s}},
    )
    trace = simulate.simulate_continuous(scenario)
    t = np.asarray(trace.t_s)
    np.testing.assert_allclose(t, PERIOD_S * np.arange(11), rtol=0, atol=1e-15)
    e0 = scenario.q0 - scenario.q_ref
    expected = np.exp(-gain_per_s * t)[:, None] * e0
    np.testing.assert_allclose(np.asarray(trace.q) - scenario.q_ref, expected, rtol=0, atol=PROP_1_TOLERANCE)
    assert trace.gain_per_s == [gain_per_s] * 10


def test_continuous_law_with_non_uniform_diagonal_k(model, q_ref):
    gains = np.array([50.0, 80.0, 120.0, 60.0, 90.0, 100.0, 70.0, 110.0, 130.0])
    law = ContinuousLaw(model, q_ref, gains)
    e0 = np.array([0.2, -0.15, 0.12, 0.15, -0.12, 0.1, 0.04, -0.03, 0.15])

    def q_dot(_t, q):
        return np.linalg.solve(model.jacobian(q), law.velocity(q))

    times = np.linspace(0.0, 0.05, 6)
    solution = solve_ivp(q_dot, (0.0, times[-1]), q_ref + e0, t_eval=times, method="DOP853",
                         rtol=1e-10, atol=1e-12)
    assert solution.success, solution.message
    expected = np.exp(-np.outer(times, gains)) * e0
    np.testing.assert_allclose(solution.y.T - q_ref, expected, rtol=0, atol=PROP_1_TOLERANCE)


def test_continuous_law_is_minus_a_k_e(model, q_ref, rng):
    gains = rng.uniform(10.0, 200.0, size=9)
    law = ContinuousLaw(model, q_ref, gains)
    for q in q_ref + 0.3 * rng.uniform(-1, 1, size=(5, 9)):
        np.testing.assert_allclose(law.velocity(q), -model.jacobian(q) @ (gains * (q - q_ref)),
                                   rtol=0, atol=STACK_TOLERANCE)


def test_continuous_law_robot_velocity_ignores_other_robots_angles(model, q_ref, rng):
    law = ContinuousLaw(model, q_ref, rng.uniform(10.0, 200.0, size=9))
    q = q_ref + 0.3 * rng.uniform(-1, 1, size=9)
    base = law.velocity(q)
    for j in range(3):
        changed = q.copy()
        changed[j] += 0.3
        moved = law.velocity(changed)
        for robot in range(3):
            rows = slice(3 * robot, 3 * robot + 3)
            if robot == j:
                assert not np.allclose(moved[rows], base[rows])
            else:
                np.testing.assert_array_equal(moved[rows], base[rows])


@pytest.mark.parametrize("gains", [np.ones(8), np.r_[np.ones(8), 0.0], np.r_[np.ones(8), -1.0], np.r_[np.ones(8), np.nan]])
def test_continuous_law_rejects_bad_gains(model, q_ref, gains):
    with pytest.raises(ValueError, match=r"^gains_per_s: expected 9 positive numbers, got \["):
        ContinuousLaw(model, q_ref, gains)


# -- the sampled offline law (11) ----------------------------------------------------------------
def test_offline_agents_stacked_equal_the_full_sampled_law(model, q_ref, rng):
    gain_per_s = 73.0
    laws = [OfflineAgentLaw(model, q_ref, gain_per_s, robot) for robot in (1, 2, 3)]
    for q_h in q_ref + 0.3 * rng.uniform(-1, 1, size=(5, 9)):
        stacked = np.concatenate([law.command(q_h) for law in laws])
        np.testing.assert_allclose(stacked, -gain_per_s * model.jacobian(q_h) @ (q_h - q_ref),
                                   rtol=0, atol=STACK_TOLERANCE)


def test_offline_agent_command_ignores_other_robots_angles(model, q_ref, rng):
    q_h = q_ref + 0.3 * rng.uniform(-1, 1, size=9)
    for robot in (1, 2, 3):
        law = OfflineAgentLaw(model, q_ref, 100.0, robot)
        changed = q_h.copy()
        changed[[j for j in range(3) if j != robot - 1]] += [0.25, -0.4]
        np.testing.assert_array_equal(law.command(changed), law.command(q_h))
        own = q_h.copy()
        own[robot - 1] += 0.25
        assert not np.allclose(law.command(own), law.command(q_h))


# -- Prop. 7: the online strategy converges quadratically ----------------------------------------
@pytest.fixture(scope="module")
def far_online_trace():
    scenario = scenarios.load(SCENARIOS / "paper-far-online.toml")
    trace, _ = simulate.simulate_sampled(scenario, "online", 1.0 / scenario.control.period_s)
    return scenario, trace


def test_online_error_shrinks_quadratically(far_online_trace):
    scenario, trace = far_online_trace
    errors = np.asarray(trace.error_norm)
    assert len(errors) == scenario.control.periods + 1
    assert errors[0] == pytest.approx(0.386, abs=5e-4)
    checked = 0
    for before, after in zip(errors, errors[1:]):
        if before <= QUADRATIC_UNTIL:
            break
        assert after <= QUADRATIC_C * before**2, f"|e_h| = {before:.3g} -> {after:.3g}: ratio {after / before**2:.3g}"
        checked += 1
    assert checked >= 4
    assert errors[-1] < 1e-14


def test_online_gains_tend_to_one_over_t(far_online_trace):
    scenario, trace = far_online_trace
    period_s = scenario.control.period_s
    gains = np.asarray(trace.gain_per_s, dtype=float)
    errors = np.asarray(trace.error_norm)[:-1]
    assert len(gains) == scenario.control.periods
    assert np.all(np.abs(gains * period_s - 1.0) <= TAU_O_SLOPE * errors + 1e-12)
    assert np.all(gains[errors < ZERO_ERROR] == 1.0 / period_s)
    assert gains[0] * period_s < 0.99  # far from q^r the optimal tau_o is not 1


# -- the sampled closed loop against (13) ---------------------------------------------------------
def test_online_loop_steps_to_the_line_search_point(model, far_online_trace):
    scenario, trace = far_online_trace
    q = np.asarray(trace.q)
    for h in range(4):
        np.testing.assert_allclose(q[h + 1], tau_o_line_search(model, q[h], scenario.q_ref).q, rtol=0, atol=1e-10)


@pytest.fixture(scope="module")
def far_offline_run(model):
    from skytow.agents.gain import estimate_mu, offline_gain_per_s, rho

    scenario = scenarios.load(SCENARIOS / "paper-far-offline.toml")
    mu = estimate_mu(model, scenario.q_ref, radius=scenario.control.radius, samples=300, seed=0).mu_hat
    gain_per_s = offline_gain_per_s(mu, scenario.control.period_s)
    trace, _ = simulate.simulate_sampled(scenario, "offline", gain_per_s)
    return scenario, trace, gain_per_s, rho(mu)


def test_offline_loop_steps_along_the_auxiliary_trajectory(model, far_offline_run):
    # (13): e((h+1)T) = e'(k T; e_h), the inverse-kinematics line at tau = k T.
    scenario, trace, gain_per_s, _ = far_offline_run
    q = np.asarray(trace.q)
    assert trace.gain_per_s == [gain_per_s] * scenario.control.periods
    for h in range(5):
        expected = line_point(model, q[h], scenario.q_ref, gain_per_s * scenario.control.period_s)
        np.testing.assert_allclose(q[h + 1] - scenario.q_ref, expected, rtol=0, atol=1e-10)


def test_offline_error_contracts_at_least_at_rate_rho(far_offline_run):
    # Prop. 6 with mu = mu_hat(r = 0.5, 300 samples) ~ 1.53, rho ~ 0.836; observed <= 0.68.
    _, trace, _, rate = far_offline_run
    errors = np.asarray(trace.error_norm)
    active = errors[:-1] > 1e-12
    assert np.all(errors[1:][active] <= rate * errors[:-1][active])


# -- issue 19: survivors of the mutation run on agents/laws.py ----------------------------------------
def test_continuous_law_takes_positive_gains_below_one(model, q_ref):
    """Any positive gain is a gain: 0.5/s is accepted and the law is -A_q K e with it."""
    law = ContinuousLaw(model, q_ref, np.full(9, 0.5))
    q = q_ref + 0.01
    np.testing.assert_allclose(law.velocity(q), -0.5 * model.jacobian(q) @ (q - q_ref), rtol=0, atol=STACK_TOLERANCE)


def test_offline_command_all_is_the_full_sampled_law_and_holds_each_robots_command(model, q_ref, rng):
    gain_per_s = 73.0
    for q_h in q_ref + 0.3 * rng.uniform(-1, 1, size=(3, 9)):
        expected = -gain_per_s * model.jacobian(q_h) @ (q_h - q_ref)
        for robot in (1, 2, 3):
            law = OfflineAgentLaw(model, q_ref, gain_per_s, robot)
            np.testing.assert_allclose(law.command_all(q_h), expected, rtol=0, atol=STACK_TOLERANCE)


def test_tau_o_ivp_with_its_default_tolerances_agrees_with_the_line_search(model, q_ref, errors_in_ball):
    q_h = q_ref + errors_in_ball[0]
    assert tau_o_ivp(model, q_h, q_ref) == pytest.approx(tau_o_line_search(model, q_h, q_ref).tau_o, abs=1e-7)


def test_tau_o_ivp_ends_at_its_horizon_when_the_error_still_falls_there(model, q_ref):
    """|e'| falls until tau_o ~ 1 (a small e_h: the linear regime); integrated only to 0.5 it
    still falls at the end, so the smallest |e'| on the grid is at its last point, 0.5."""
    q_h = q_ref + 1e-3 * np.ones(9)
    assert tau_o_ivp(model, q_h, q_ref, tau_end=0.5) == 0.5


def test_the_waypoint_laws_q_ref_is_the_last_waypoint(model, q_ref):
    waypoints = [q_ref + 0.02, q_ref + 0.01, q_ref]
    assert WaypointPlannerLaw(model, waypoints, PERIOD_S, 0.05).q_ref.tolist() == q_ref.tolist()
    assert WaypointAgentLaw(model, waypoints, 10.0, 1, 0.05).q_ref.tolist() == q_ref.tolist()


def test_the_ivp_with_its_default_tolerances_follows_the_line(model, q_ref, errors_in_ball):
    q_h = q_ref + errors_in_ball[1]
    solution, _ = auxiliary_trajectory_ivp(model, q_h, q_ref, 1.0)  # rtol 1e-9, atol 1e-12: observed 2e-12
    np.testing.assert_allclose(solution.sol(1.0), line_point(model, q_h, q_ref, 1.0), rtol=0, atol=1e-10)


def test_in_the_linear_regime_the_line_search_takes_one_newton_step_onto_the_line(model, q_ref):
    """1e-14 <= |e_h| < 1e-9: tau_o = 1 and q is one Newton step from q^r onto the line at
    tau = 1, which reaches the reference to first order (Prop. 7): |e'| << |e_h|. At |e_h| =
    ZERO_ERROR exactly this branch answers, not the zero one."""
    for e_h in (1e-11 * np.ones(9) / 3.0, np.r_[np.zeros(8), ZERO_ERROR]):
        q_h = q_ref + e_h
        search = tau_o_line_search(model, q_h, q_ref)
        assert (search.status, search.tau_o, search.iterations) == ("ok", 1.0, 1)
        assert isinstance(search.q, np.ndarray) and search.e_norm == float(np.linalg.norm(search.q - q_ref))
        assert search.e_norm < 1e-2 * np.linalg.norm(e_h) or search.e_norm < 1e-15
    zero = tau_o_line_search(model, q_ref + np.r_[np.zeros(8), 0.5 * ZERO_ERROR], q_ref)
    assert (zero.status, zero.e_norm) == ("zero", 0.5 * ZERO_ERROR)


def test_the_line_search_counts_one_iteration_per_jacobian_on_the_line(model, q_ref, errors_in_ball):
    """Each iteration factorises the Jacobian once (one positions_and_jacobian_single call);
    the search itself makes one more, at q_h."""
    calls = []
    real = model.positions_and_jacobian_single

    class Counting:
        def __getattr__(self, name):
            return getattr(model, name)

        def positions_and_jacobian_single(self, *args, **kwargs):
            calls.append(1)
            return real(*args, **kwargs)

    search = tau_o_line_search(Counting(), q_ref + errors_in_ball[2], q_ref)
    assert search.status == "ok" and search.iterations >= 2 and search.iterations == len(calls) - 1


def test_a_line_search_that_cannot_follow_the_line_fails_with_the_first_order_answer(model, q_ref, errors_in_ball):
    """The Jacobian on the line turns out singular: status 'failed' with the reason, tau_o the
    first-order value 1, |e'| and q those of the measurement, no iterations counted."""
    real = model.positions_and_jacobian_single
    calls = []

    class SingularOnTheLine:
        def __getattr__(self, name):
            return getattr(model, name)

        def positions_and_jacobian_single(self, *args, **kwargs):
            calls.append(1)
            if len(calls) > 1:
                raise np.linalg.LinAlgError("singular on the line")
            return real(*args, **kwargs)

    q_h = q_ref + errors_in_ball[3]
    search = tau_o_line_search(SingularOnTheLine(), q_h, q_ref)
    assert (search.tau_o, search.status, search.iterations, search.message) == (1.0, "failed", 0, "singular on the line")
    assert search.e_norm == float(np.linalg.norm(q_h - q_ref)) and search.q.tolist() == q_h.tolist()


@pytest.mark.parametrize("radius", [1e-6, 0.08, 0.5, 0.9])
def test_the_plain_float_line_search_is_the_numpy_iteration_bit_for_bit(model, q_ref, radius):
    """The online gain's line search against the all-numpy iteration it replaced
    (tests/line_search_reference.py), on 300 measurements in each ball (and far ones, where
    searches also fail): the same tau_o, q, |e'| and iterations to the last bit (the issue
    asks for 1e-12 on tau_o); the planner law's plan, which starts from its kept h(q^r) and
    A_(q^r), gives the same."""
    import line_search_reference
    from skytow.agents import gain

    law = OnlinePlannerLaw(model, q_ref, 0.01)
    statuses = set()
    for q_h in q_ref + gain.sample_ball(radius, 300, seed=7):
        want = line_search_reference.tau_o(model, q_h, q_ref)
        got = tau_o_line_search(model, q_h, q_ref)
        planned = law.plan(q_h).search
        for search in (got, planned):
            assert search.status == want.status and search.iterations == want.iterations
            assert search.tau_o.hex() == want.tau_o.hex() and search.e_norm.hex() == want.e_norm.hex()
            assert search.q.tobytes() == want.q.tobytes()
        statuses.add(want.status)
    assert "ok" in statuses
