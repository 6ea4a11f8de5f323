"""The paper's local planners as pure functions of the measurement: no transport, no clock.

- :class:`ContinuousLaw`: (8)/(10), ``u = -A_q K (q - q^r)`` with a block-diagonal ``K``.
- :class:`OfflineAgentLaw`: the sampled law (11) with the static gain ``k*`` (22), one robot,
  its own three rows of ``A_q`` only.
- :class:`OnlinePlannerLaw`: the centralized online gain ``k_h = tau_o(e_h) / T`` (23).

``tau_o(e_h)`` is found on the inverse-kinematics line (MODEL.md): along (12) the robots move
on the straight line ``p(tau) = h(q_h) - tau A_(q_h) e_h``, so ``e'(tau)`` is inverse
kinematics continued along it, and ``|e'(tau)|^2`` is minimised by Newton's method in ``tau``
with ``d e'/d tau = A^-1 w``. :func:`auxiliary_trajectory_ivp` integrates (12) with scipy's
``solve_ivp`` instead: the slow, obvious version the tests hold the line search to.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.model import FlyCrane, KinematicsError, N_COORDS, robot_position_and_rows

# Below this |e_h| (mixed rad/m) the configuration is the reference to float64 precision:
# u = 0 and k_h takes its limit 1/T (Prop. 7).
ZERO_ERROR = 1e-14
LINE_SEARCH_TOLERANCE = 1e-9
LINE_SEARCH_MAX_ITERATIONS = 60
# Below this |e_h| the line search returns tau_o = 1 (Prop. 7): |tau_o - 1| is then below
# about 0.2 |e_h| = 2e-10, finer than rounding lets the iteration resolve.
LINEAR_REGIME_ERROR = 1e-9
# The line search's last iteration: the residual (m) before its Newton correction.
LINE_GATE_M = 1e-7


@dataclass(frozen=True)
class ContinuousLaw:
    """(8): ``u = -A_q K e`` with ``K = diag(gains_per_s)``, shape (9,), all > 0.

    A diagonal ``K`` is block-diagonal in the paper's sense, so robot i's velocity depends on
    its own ``alpha_i`` and on ``q_L`` only (10).
    """

    model: FlyCrane
    q_ref: np.ndarray
    gains_per_s: np.ndarray

    def __post_init__(self):
        gains = np.asarray(self.gains_per_s, dtype=float)
        if gains.shape != (N_COORDS,) or not np.all(gains > 0):
            raise ValueError(f"gains_per_s: expected 9 positive numbers, got {gains.tolist()}")

    def velocity(self, q: np.ndarray) -> np.ndarray:
        """All robots' velocities (m/s), shape (9,), each from its own rows."""
        error = self.gains_per_s * (q - self.q_ref)
        return -np.concatenate(
            [robot_position_and_rows(self.model, q, robot)[1] @ error for robot in (1, 2, 3)]
        )


@dataclass(frozen=True)
class OfflineAgentLaw:
    """Robot ``robot``'s share of (11) with the static gain: ``u_i = -k* A^(i)_(q_h) e_h``.

    ``A^(i)`` are the robot's own three rows, which depend on ``alpha_i`` and ``q_L`` only:
    the three agents need no communication among themselves.
    """

    model: FlyCrane
    q_ref: np.ndarray
    gain_per_s: float
    robot: int

    def command(self, q_h: np.ndarray) -> np.ndarray:
        """Velocity of this robot (m/s), shape (3,), for the measurement ``q_h``, shape (9,)."""
        rows = robot_position_and_rows(self.model, q_h, self.robot)[1]
        return -self.gain_per_s * (rows @ (q_h - self.q_ref))

    def command_all(self, q: np.ndarray) -> np.ndarray:
        """Every robot's velocity (m/s), shape (9,), by the same law: what an agent's predictor
        needs to know how the other robots move (the common law on the common broadcast)."""
        jacobian = self.model.positions_and_jacobian_single(q)[1]
        return -self.gain_per_s * (jacobian @ (q - self.q_ref))


@dataclass(frozen=True)
class LineSearchResult:
    """``tau_o(e_h)`` with the point it reaches.

    ``status`` is ``"ok"``, ``"zero"`` (``e_h ~ 0``: ``tau_o`` is its limit 1) or
    ``"failed"`` (``message`` says why; ``tau_o`` is then the first-order value 1).
    ``e_norm`` is ``|e'(tau_o)|``; ``iterations`` counts Newton steps in ``tau``.
    """

    tau_o: float
    e_norm: float
    q: np.ndarray
    status: str
    iterations: int
    message: str = ""


try:  # numpy's gufunc behind np.linalg.solve, without the Python wrapper's checks
    from numpy.linalg._umath_linalg import solve as _lapack_solve
except ImportError:  # pragma: no cover - other numpy layouts
    _lapack_solve = np.linalg.solve


def _solve(jac: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``jac^-1 rhs`` for a 9x9 ``jac`` and a (9, k) ``rhs``; singular raises LinAlgError."""
    solution = _lapack_solve(jac, rhs)
    if not math.isfinite(solution.sum()):  # a NaN or an infinity anywhere shows in the sum
        raise np.linalg.LinAlgError("singular Jacobian on the line")
    return solution


def tau_o_line_search(model: FlyCrane, q_h: np.ndarray, q_ref: np.ndarray) -> LineSearchResult:
    """``tau_o(e_h) = argmin |e'(tau; e_h)|`` on the inverse-kinematics line.

    Solves, together, ``h(q) = h(q_h) + tau w`` (the line, ``w = -A_(q_h) e_h``) and
    ``f'(tau) = e' . v = 0`` for ``f = |e'|^2 / 2`` and ``v = de'/dtau = A^-1 w``. Each
    iteration takes one Newton step of ``q`` onto the line at the current ``tau`` and, with
    the same factorised Jacobian, the tangent ``v``; then a step in ``tau``: Gauss-Newton
    (``f'' ~ v . v``) first, secant after. It starts at ``tau = 1``, ``q = q^r`` (the
    first-order solution) and stops once the residual before a correction is below
    ``LINE_GATE_M`` and the ``tau`` step below ``LINE_SEARCH_TOLERANCE`` (both applied). :func:`tau_o_ivp` is the slow,
    obvious reference.
    """
    p_h, a_h = model.positions_and_jacobian_single(q_h)
    return _line_search(model, q_h, q_ref, p_h, -(a_h @ (q_h - q_ref)))


def _line_search(model: FlyCrane, q_h, q_ref, p_h: np.ndarray, w: np.ndarray) -> LineSearchResult:
    """:func:`tau_o_line_search` given ``p_h = h(q_h)`` and ``w = -A_(q_h) e_h``."""
    e_h = q_h - q_ref
    norm_h = float(np.linalg.norm(e_h))
    if norm_h < ZERO_ERROR:
        return LineSearchResult(1.0, norm_h, q_h.copy(), "zero", 0)
    if norm_h < LINEAR_REGIME_ERROR:
        # tau_o = 1 + O(|e_h|) (Prop. 7), while the slope e'.v is only known to rounding over
        # |e_h|^2: tau = 1 is the answer to better than the iteration could give.
        position, jac = model.positions_and_jacobian_single(q_ref)
        q = q_ref - _solve(jac, (position - p_h - w)[:, None])[:, 0]
        return LineSearchResult(1.0, float(np.linalg.norm(q - q_ref)), q, "ok", 1)
    tau, q = 1.0, q_ref.copy()
    previous = None
    rhs = np.empty((len(w), 2))  # column 0: the residual of the line, column 1: w
    rhs[:, 1] = w
    try:
        for iteration in range(1, LINE_SEARCH_MAX_ITERATIONS + 1):
            position, jac = model.positions_and_jacobian_single(q)
            residual = position - p_h - tau * w
            rhs[:, 0] = residual
            both = _solve(jac, rhs)
            q = q - both[:, 0]
            velocity = both[:, 1]
            slope = float((q - q_ref) @ velocity)
            curvature = float(velocity @ velocity)
            if previous is not None and slope != previous[1] and tau != previous[0]:
                # Secant on f'(tau) = 0: superlinear, and it picks up the e'.dv/dtau term
                # that the Gauss-Newton curvature v.v leaves out.
                curvature = (slope - previous[1]) / (tau - previous[0])
            step = -slope / curvature
            previous = (tau, slope)
            tau += step
            q = q + step * velocity
            # Both updates converge superlinearly: a residual r measured before the Newton
            # correction leaves O(r^2) after it, a tau step s leaves O(s^1.6). Stopping here,
            # after applying them, puts q on the line and tau at tau_o to far below 1e-12.
            if abs(residual).max() <= LINE_GATE_M and abs(step) <= LINE_SEARCH_TOLERANCE:
                break
        else:
            raise KinematicsError(f"no convergence in {LINE_SEARCH_MAX_ITERATIONS} iterations (tau = {tau:.6g})")
    except (KinematicsError, np.linalg.LinAlgError) as error:
        return LineSearchResult(1.0, norm_h, q_h.copy(), "failed", 0, str(error))
    e_norm = float(np.linalg.norm(q - q_ref))
    if not (0.0 < tau and e_norm < norm_h):
        return LineSearchResult(
            1.0, norm_h, q_h.copy(), "failed", iteration,
            f"line search ended at tau={tau:.6g} with |e'|={e_norm:.3g} >= |e_h|={norm_h:.3g}",
        )
    return LineSearchResult(tau, e_norm, q, "ok", iteration)


@dataclass(frozen=True)
class OnlinePlan:
    """One sample's online plan: the gain ``k_h`` (1/s), the line search behind it, and the
    three robots' velocities ``u`` (m/s), shape (9,)."""

    gain_per_s: float
    search: LineSearchResult
    u: np.ndarray


@dataclass(frozen=True)
class OnlinePlannerLaw:
    """(23): ``k_h = tau_o(e_h) / T`` and ``u_h = -k_h A_(q_h) e_h`` for all robots.

    Centralized: it needs the whole measurement ``q_h``.
    """

    model: FlyCrane
    q_ref: np.ndarray
    period_s: float

    def plan(self, q_h: np.ndarray) -> OnlinePlan:
        p_h, a_h = self.model.positions_and_jacobian_single(q_h)
        w = -(a_h @ (q_h - self.q_ref))  # the robots' direction: u_h = k_h w = -k_h A e_h
        search = _line_search(self.model, q_h, self.q_ref, p_h, w)
        gain = search.tau_o / self.period_s
        if search.status == "zero":
            return OnlinePlan(gain, search, np.zeros(len(q_h)))
        return OnlinePlan(gain, search, gain * w)


def auxiliary_trajectory_ivp(
    model: FlyCrane, q_h: np.ndarray, q_ref: np.ndarray, tau_end: float, *, rtol=1e-9, atol=1e-12
):
    """Integrate (12), ``de'/dtau = -A_(e')^-1 A_(e_h) e_h`` from ``e'(0) = e_h``, to
    ``tau_end`` with RK45; returns scipy's ``OdeResult`` (``dense_output`` on, ``y`` is ``e'``)
    and the right-hand side used, as ``(solution, rhs)``."""
    # scipy is imported here, not at the top: node processes never need it, and it costs
    # them a second of start-up.
    from scipy.integrate import solve_ivp

    e_h = q_h - q_ref
    w = -(model.jacobian(q_h) @ e_h)

    def rhs(_tau, e_prime):
        return np.linalg.solve(model.jacobian(q_ref + e_prime), w)

    solution = solve_ivp(rhs, (0.0, tau_end), e_h, method="RK45", rtol=rtol, atol=atol, dense_output=True)
    return solution, rhs


def tau_o_ivp(
    model: FlyCrane, q_h: np.ndarray, q_ref: np.ndarray, *, tau_end: float = 2.5, rtol=1e-9, atol=1e-12
) -> float:
    """The baseline ``tau_o``: integrate (12) with ``solve_ivp`` and minimise ``|e'|`` over its
    dense output: the first sign change of ``d|e'|^2/dtau = 2 e' . f(e')`` on a grid, refined
    by Brent's method (the root of the slope is well conditioned, the flat minimum is not)."""
    from scipy.optimize import brentq

    solution, rhs = auxiliary_trajectory_ivp(model, q_h, q_ref, tau_end, rtol=rtol, atol=atol)

    def slope(tau: float) -> float:
        e_prime = solution.sol(tau)
        return float(e_prime @ rhs(tau, e_prime))

    grid = np.linspace(0.0, solution.t[-1], 251)
    slopes = [slope(tau) for tau in grid]
    for left, right, s_left, s_right in zip(grid, grid[1:], slopes, slopes[1:]):
        if s_left < 0.0 <= s_right:
            return float(brentq(slope, left, right, xtol=1e-15, rtol=4 * np.finfo(float).eps))
    return float(grid[int(np.argmin(np.linalg.norm(solution.sol(grid), axis=0)))])
