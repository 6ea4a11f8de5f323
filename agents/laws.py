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

import functools
import math
from dataclasses import dataclass

import numpy as np

from skytow.plant.model import FlyCrane, KinematicsError, N_COORDS, robot_position_and_rows
from skytow.plant.system import Kinematics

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

    model: Kinematics
    q_ref: np.ndarray
    gains_per_s: np.ndarray

    def __post_init__(self):
        gains = np.asarray(self.gains_per_s, dtype=float)
        n_q = len(np.asarray(self.q_ref))
        if gains.shape != (n_q,) or not np.all(gains > 0):
            raise ValueError(f"gains_per_s: expected {n_q} positive numbers, got {gains.tolist()}")

    def velocity(self, q: np.ndarray) -> np.ndarray:
        """All robots' velocities (m/s), shape (n_p,), each from its own rows."""
        error = self.gains_per_s * (q - self.q_ref)
        return -np.concatenate(
            [self.model.agent_position_and_rows(q, robot)[1] @ error for robot in self.model.agents]
        )


@dataclass(frozen=True)
class OfflineAgentLaw:
    """Robot ``robot``'s share of (11) with the static gain: ``u_i = -k* A^(i)_(q_h) e_h``.

    ``A^(i)`` are the robot's own three rows, which depend on ``alpha_i`` and ``q_L`` only:
    the three agents need no communication among themselves.
    """

    model: Kinematics
    q_ref: np.ndarray
    gain_per_s: float
    robot: int

    def command(self, q_h: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """Velocity of this robot (m/s), shape (3,), for the measurement ``q_h``, shape (9,)
        (``t_s``, the instant, is the tracking law's; regulation ignores it)."""
        rows = self.model.agent_position_and_rows(q_h, self.robot)[1]
        return -self.gain_per_s * (rows @ (q_h - self.q_ref))

    def command_all(self, q: np.ndarray, t_s: float = 0.0) -> np.ndarray:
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


def tau_o_line_search(model: Kinematics, q_h: np.ndarray, q_ref: np.ndarray) -> LineSearchResult:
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


def _line_search(model: Kinematics, q_h, q_ref, p_h: np.ndarray, w: np.ndarray, at_reference=None) -> LineSearchResult:
    """:func:`tau_o_line_search` given ``p_h = h(q_h)`` and ``w = -A_(q_h) e_h``;
    ``at_reference``, if given, is ``(h(q^r) as a list, A_(q^r))``, where the first iteration
    starts (:class:`OnlinePlannerLaw` keeps it).

    The iteration's elementwise arithmetic is on plain floats (a 9-vector through numpy costs
    more in calls than in arithmetic), in the order numpy would take it, so every value is the
    same bits; the dot products stay numpy's (their summation order is BLAS's) and the solve
    LAPACK's: the answer is bit for bit the one the all-numpy iteration gave."""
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
    reference, target, direction = q_ref.tolist(), p_h.tolist(), w.tolist()
    tau, q = 1.0, reference
    previous = None
    rhs = np.empty((len(direction), 2))  # column 0: the residual of the line, column 1: w
    rhs[:, 1] = w
    try:
        for iteration in range(1, LINE_SEARCH_MAX_ITERATIONS + 1):
            if iteration == 1 and at_reference is not None:
                position, jac = at_reference
            else:
                position, jac = model.positions_and_jacobian_single(q)
                position = position.tolist()
            # position - p_h - tau * w, as numpy evaluates it: (position - p_h) - (tau * w)
            residual = [(p - t) - tau * d for p, t, d in zip(position, target, direction)]
            rhs[:, 0] = residual
            both = _lapack_solve(jac, rhs)
            velocity = both[:, 1]
            q = [a - b for a, (b, _) in zip(q, both.tolist())]
            slope = float(np.array([a - b for a, b in zip(q, reference)]) @ velocity)
            curvature = float(velocity @ velocity)
            if not (math.isfinite(slope) and math.isfinite(curvature)):
                # a NaN or an infinity anywhere in the solve reaches one of the two
                raise np.linalg.LinAlgError("singular Jacobian on the line")
            if previous is not None and slope != previous[1] and tau != previous[0]:
                # Secant on f'(tau) = 0: superlinear, and it picks up the e'.dv/dtau term
                # that the Gauss-Newton curvature v.v leaves out.
                curvature = (slope - previous[1]) / (tau - previous[0])
            step = -slope / curvature
            previous = (tau, slope)
            tau += step
            q = [a + step * v for a, v in zip(q, velocity.tolist())]
            # Both updates converge superlinearly: a residual r measured before the Newton
            # correction leaves O(r^2) after it, a tau step s leaves O(s^1.6). Stopping here,
            # after applying them, puts q on the line and tau at tau_o to far below 1e-12.
            if max(map(abs, residual)) <= LINE_GATE_M and abs(step) <= LINE_SEARCH_TOLERANCE:
                break
        else:
            raise KinematicsError(f"no convergence in {LINE_SEARCH_MAX_ITERATIONS} iterations (tau = {tau:.6g})")
    except (KinematicsError, np.linalg.LinAlgError) as error:
        return LineSearchResult(1.0, norm_h, q_h.copy(), "failed", 0, str(error))
    q = np.array(q)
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

    model: Kinematics
    q_ref: np.ndarray
    period_s: float

    @functools.cached_property
    def _at_reference(self) -> tuple[list, np.ndarray]:
        """``h(q^r)`` (a list) and ``A_(q^r)``: where every line search's first iteration is."""
        position, jac = self.model.positions_and_jacobian_single(self.q_ref)
        jac.flags.writeable = False
        return position.tolist(), jac

    def plan(self, q_h: np.ndarray, t_s: float = 0.0) -> OnlinePlan:
        """The plan for ``q_h`` (``t_s``, the instant, is the tracking comparator's)."""
        p_h, a_h = self.model.positions_and_jacobian_single(q_h)
        w = -(a_h @ (q_h - self.q_ref))  # the robots' direction: u_h = k_h w = -k_h A e_h
        search = _line_search(self.model, q_h, self.q_ref, p_h, w, self._at_reference)
        gain = search.tau_o / self.period_s
        if search.status == "zero":
            return OnlinePlan(gain, search, np.zeros(len(q_h)))
        return OnlinePlan(gain, search, gain * w)


# The online gain of a non-square system: tau_o searched on [0, FORWARD_TAU_MAX] (tau_s_bar <= 2
# for every mu the design admits, (21)), to this tolerance in tau (Brent's method, bounded).
FORWARD_TAU_MAX = 2.0
FORWARD_TAU_TOLERANCE = 1e-12


def forward_line_search(model, q_h: np.ndarray, q_ref: np.ndarray, p_h: np.ndarray, w: np.ndarray) -> LineSearchResult:
    """``tau_o(e_h) = argmin |e'(tau)|`` for a system whose ``A_q`` is not square: along (12) the
    robots move on the line ``p(tau) = h(q_h) + tau w`` and the load goes where the plant's
    forward map puts it, ``e'(tau) = F(p(tau)) - q^r`` (``model.forward``; the camera's lowest
    point, a cable slack off the manifold ``p = h(q)``), searched by Brent's bounded method.
    The slow, obvious reference is a grid of ``tau`` (the tests'); there is no ``A^-1`` here."""
    from scipy.optimize import minimize_scalar

    e_h = q_h - q_ref
    norm_h = float(np.linalg.norm(e_h))
    if norm_h < ZERO_ERROR:
        return LineSearchResult(1.0, norm_h, q_h.copy(), "zero", 0)

    def error(tau: float) -> float:
        try:
            return float(np.linalg.norm(model.forward(p_h + tau * w, q_h) - q_ref))
        except KinematicsError:
            return math.inf

    if norm_h < LINEAR_REGIME_ERROR:
        return LineSearchResult(1.0, error(1.0), model.forward(p_h + w, q_h), "ok", 1)
    result = minimize_scalar(error, bounds=(0.0, FORWARD_TAU_MAX), method="bounded",
                             options={"xatol": FORWARD_TAU_TOLERANCE, "maxiter": 200})
    tau = float(result.x)
    e_norm = float(result.fun)
    if not (tau > 0.0 and e_norm < norm_h):
        return LineSearchResult(1.0, norm_h, q_h.copy(), "failed", int(result.nfev),
                                f"forward line search ended at tau={tau:.6g} with |e'|={e_norm:.3g} >= |e_h|={norm_h:.3g}")
    return LineSearchResult(tau, e_norm, model.forward(p_h + tau * w, q_h), "ok", int(result.nfev))


@dataclass(frozen=True)
class ForwardLinePlannerLaw:
    """(23) for a non-square system (the four-cable camera): ``k_h = tau_o(e_h) / T`` with
    ``tau_o`` from :func:`forward_line_search`, and ``u_h = -k_h A_(q_h) e_h`` for all robots
    (each winch's entry its own row of the 4 x 3 ``A_q``)."""

    model: Kinematics
    q_ref: np.ndarray
    period_s: float

    def plan(self, q_h: np.ndarray, t_s: float = 0.0) -> OnlinePlan:
        p_h, a_h = self.model.positions_and_jacobian_single(q_h)
        w = -(a_h @ (q_h - self.q_ref))
        search = forward_line_search(self.model, q_h, self.q_ref, p_h, w)
        gain = search.tau_o / self.period_s
        if search.status == "zero":
            return OnlinePlan(gain, search, np.zeros(len(w)))
        return OnlinePlan(gain, search, gain * w)


def auxiliary_trajectory_ivp(
    model: Kinematics, q_h: np.ndarray, q_ref: np.ndarray, tau_end: float, *, rtol=1e-9, atol=1e-12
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
    model: Kinematics, q_h: np.ndarray, q_ref: np.ndarray, *, tau_end: float = 2.5, rtol=1e-9, atol=1e-12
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


# -- tracking a reference q^d(t) (docs/paths.md) ----------------------------------------------

def secant_feedforward(model: FlyCrane, reference, t_s: float, period_s: float) -> np.ndarray:
    """The reference's secant in robot space, ``ff(t) = (h(q^d(t + T)) - h(q^d(t))) / T`` (m/s),
    shape (9,): what every tracking law adds to its feedback (docs/paths.md)."""
    later = model.positions_and_jacobian_single(reference.q(t_s + period_s), with_jacobian=False)[0]
    now = model.positions_and_jacobian_single(reference.q(t_s), with_jacobian=False)[0]
    return (later - now) / period_s


@dataclass(frozen=True)
class TrackingAgentLaw:
    """Robot ``robot``'s share of the tracking law (docs/paths.md), one command per period:
    over ``[t, t + T)`` it applies ``u_i = ff_i(t) - k [A_(q)]_i (q - q^d(t))`` with the
    feedforward the *secant* of the reference in robot space,
    ``ff_i(t) = (h_i(q^d(t + T)) - h_i(q^d(t))) / T``, computed onboard from the shared
    reference (its own robot's position only: no communication). For the kinematic plant
    ``z = p - h(q^d)`` then follows ``z_(h+1) = z_h - k T A_(q_h) e_h`` exactly at the samples.
    ``feedforward=False`` drops it (the steady lag ``|dp^d| / k`` of 3.3)."""

    model: FlyCrane
    reference: object  # agents.reference.Reference
    gain_per_s: float
    robot: int
    period_s: float
    feedforward: bool = True

    @property
    def q_ref(self) -> np.ndarray:
        return self.reference.q(0.0)

    def feedforward_all(self, t_s: float) -> np.ndarray:
        """``ff(t)`` for all robots (m/s), shape (9,)."""
        return secant_feedforward(self.model, self.reference, t_s, self.period_s) if self.feedforward else np.zeros(N_COORDS)

    def command(self, q_h: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """This robot's velocity (m/s), shape (3,), over ``[t_s, t_s + T)`` from ``q_h`` (the
        configuration at ``t_s``: measured, or predicted for the instant of application)."""
        rows = robot_position_and_rows(self.model, q_h, self.robot)[1]
        u = -self.gain_per_s * (rows @ (q_h - self.reference.q(t_s)))
        if self.feedforward:
            later = robot_position_and_rows(self.model, self.reference.q(t_s + self.period_s), self.robot)[0]
            now = robot_position_and_rows(self.model, self.reference.q(t_s), self.robot)[0]
            u = u + (later - now) / self.period_s
        return u

    def command_all(self, q: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """Every robot's velocity (m/s), shape (9,), by the same law (for the predictor)."""
        jacobian = self.model.positions_and_jacobian_single(q)[1]
        return self.feedforward_all(t_s) - self.gain_per_s * (jacobian @ (q - self.reference.q(t_s)))


# The comparator's Gauss-Newton in k: at most this many steps, settled when a step in k T is below the tolerance.
COMPARATOR_MAX_ITERATIONS = 12
COMPARATOR_TOLERANCE = 1e-10


@dataclass(frozen=True)
class TrackingPlannerLaw:
    """The centralized comparator (docs/paths.md): ``k_h`` minimising the predicted
    ``|e_(h+1)(k)| = |IK(h(q_h) + T ff(t_h) - k T A_(q_h) e_h) - q^d(t_h + T)|`` over
    ``k in [0, 2/T]`` (a bounded 1-D search, one inverse kinematics per trial), and
    ``u = ff(t_h) - k_h A_(q_h) e_h`` for all robots (the same secant feedforward as the agents)."""

    model: FlyCrane
    reference: object  # agents.reference.Reference
    period_s: float
    feedforward: bool = True

    @property
    def q_ref(self) -> np.ndarray:
        return self.reference.q(0.0)

    def predicted_error(self, q_h: np.ndarray, t_s: float, gain_per_s: float) -> tuple[float, np.ndarray]:
        """``|e_(h+1)(k)|`` and the configuration reached, for ``k = gain_per_s``."""
        p_h, a_h = self.model.positions_and_jacobian_single(q_h)
        ff = self._feedforward(t_s)
        target = p_h + self.period_s * (ff - gain_per_s * (a_h @ (q_h - self.reference.q(t_s))))
        q_next = self.model.inverse(target, q_h)
        return float(np.linalg.norm(q_next - self.reference.q(t_s + self.period_s))), q_next

    def _feedforward(self, t_s: float) -> np.ndarray:
        return secant_feedforward(self.model, self.reference, t_s, self.period_s) if self.feedforward else np.zeros(N_COORDS)

    def plan(self, q_h: np.ndarray, t_s: float = 0.0) -> OnlinePlan:
        """Gauss-Newton in ``k`` from ``k = 1/T`` (``de_(h+1)/dk = -T A_(q_(h+1))^-1 A_(q_h) e_h``,
        each iteration one inverse kinematics warm-started at the last), clipped to ``[0, 2/T]``;
        a bounded scalar search (scipy) where it does not settle in
        :data:`COMPARATOR_MAX_ITERATIONS`."""
        period = self.period_s
        q_d = self.reference.q(t_s)
        e_h = q_h - q_d
        p_h, a_h = self.model.positions_and_jacobian_single(q_h)
        ff = self._feedforward(t_s)
        norm_h = float(np.linalg.norm(e_h))
        if norm_h < ZERO_ERROR:
            return OnlinePlan(1.0 / period, LineSearchResult(1.0, norm_h, q_h.copy(), "zero", 0), ff.copy())
        w = a_h @ e_h  # u = ff - k w
        base = p_h + period * ff
        q_next_d = self.reference.q(t_s + period)
        gain, guess, iterations = 1.0 / period, q_h, 0
        try:
            for iterations in range(1, COMPARATOR_MAX_ITERATIONS + 1):
                q_next = self.model.inverse(base - gain * period * w, guess)
                jacobian = self.model.positions_and_jacobian_single(q_next)[1]
                v = _solve(jacobian, (-period * w)[:, None])[:, 0]
                error = q_next - q_next_d
                step = -float(error @ v) / float(v @ v)
                new_gain = min(max(gain + step, 0.0), 2.0 / period)
                guess = q_next
                settled = abs(new_gain - gain) <= COMPARATOR_TOLERANCE / period
                gain = new_gain
                if settled:
                    break
            else:
                gain = self._bounded_search(q_h, t_s)
        except (KinematicsError, np.linalg.LinAlgError):
            gain = self._bounded_search(q_h, t_s)
        try:
            e_next, q_next = self.predicted_error(q_h, t_s, gain)
            search = LineSearchResult(gain * period, e_next, q_next, "ok", iterations)
        except (KinematicsError, np.linalg.LinAlgError) as error:
            gain = 1.0 / period
            search = LineSearchResult(1.0, norm_h, q_h.copy(), "failed", iterations, str(error))
        return OnlinePlan(gain, search, ff - gain * w)

    def _bounded_search(self, q_h: np.ndarray, t_s: float) -> float:
        """The slow, obvious comparator: scipy's bounded scalar minimisation of the predicted
        ``|e_(h+1)(k)|`` over ``[0, 2/T]`` (one inverse kinematics per trial)."""
        from scipy.optimize import minimize_scalar

        def cost(gain: float) -> float:
            try:
                return self.predicted_error(q_h, t_s, gain)[0]
            except (KinematicsError, np.linalg.LinAlgError):
                return 1e6 + abs(gain)  # unreachable: worse than any reachable trial, and finite for the search

        result = minimize_scalar(cost, bounds=(0.0, 2.0 / self.period_s), method="bounded",
                                 options={"xatol": 1e-6 / self.period_s})
        return float(result.x)


class WaypointSequence:
    """Waypoint mode (the paper's Sec. III: a global planner hands the local planner waypoints):
    the regulation target is waypoint ``index``, and it moves to the next one at the first
    sample whose measurement is within ``switch_radius`` of it (``|q_h - w_index|``, rad and m
    mixed as in the paper's norm). Every node sees the same broadcast, so all switch at the
    same sample. ``observe(q, t_s)`` switches only on a sample newer than the last one seen."""

    def __init__(self, waypoints, switch_radius: float):
        self.waypoints = np.asarray(waypoints, dtype=float)
        self.switch_radius = float(switch_radius)
        self.index = 0
        self.last_t_s = -math.inf
        self.switches: list[tuple[float, int]] = []  # (t_s, new index)

    def observe(self, q: np.ndarray, t_s: float | None) -> np.ndarray:
        """The target for a measurement ``q`` at ``t_s`` (None: evaluate without switching)."""
        if t_s is not None and t_s > self.last_t_s:
            self.last_t_s = t_s
            while (self.index + 1 < len(self.waypoints)
                   and np.linalg.norm(q - self.waypoints[self.index]) < self.switch_radius):
                self.index += 1
                self.switches.append((float(t_s), self.index))
        return self.waypoints[self.index]


class WaypointAgentLaw:
    """Robot ``robot``'s regulation law (11) with the static gain, to the current waypoint."""

    def __init__(self, model: FlyCrane, waypoints, gain_per_s: float, robot: int, switch_radius: float):
        self.model, self.gain_per_s, self.robot = model, gain_per_s, robot
        self.sequence = WaypointSequence(waypoints, switch_radius)
        self.q_ref = self.sequence.waypoints[-1]

    def command(self, q_h: np.ndarray, t_s: float | None = None) -> np.ndarray:
        target = self.sequence.observe(q_h, t_s)
        return OfflineAgentLaw(self.model, target, self.gain_per_s, self.robot).command(q_h)

    def command_all(self, q: np.ndarray, t_s: float | None = None) -> np.ndarray:
        target = self.sequence.observe(q, t_s)
        return OfflineAgentLaw(self.model, target, self.gain_per_s, self.robot).command_all(q)


class WaypointPlannerLaw:
    """The online gain (23) to the current waypoint."""

    def __init__(self, model: FlyCrane, waypoints, period_s: float, switch_radius: float):
        self.model, self.period_s = model, period_s
        self.sequence = WaypointSequence(waypoints, switch_radius)
        self.q_ref = self.sequence.waypoints[-1]

    def plan(self, q_h: np.ndarray, t_s: float | None = None) -> OnlinePlan:
        target = self.sequence.observe(q_h, t_s)
        return OnlinePlannerLaw(self.model, target, self.period_s).plan(q_h)
