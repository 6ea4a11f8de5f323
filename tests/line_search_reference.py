"""The online gain's line search as it was written first, all in numpy (every 9-vector an
array, the residual's max and the solve's finiteness checked by numpy): the slow, obvious
iteration ``agents.laws._line_search`` is held to, bit for bit. Nothing here is shipped."""

from __future__ import annotations

import math

import numpy as np

from skytow.agents.laws import (LINE_GATE_M, LINE_SEARCH_MAX_ITERATIONS, LINE_SEARCH_TOLERANCE, LINEAR_REGIME_ERROR,
                         ZERO_ERROR, LineSearchResult)
from skytow.plant.model import KinematicsError


def solve(jac: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    solution = np.linalg.solve(jac, rhs)
    if not math.isfinite(solution.sum()):
        raise np.linalg.LinAlgError("singular Jacobian on the line")
    return solution


def tau_o(model, q_h: np.ndarray, q_ref: np.ndarray) -> LineSearchResult:
    """``tau_o(e_h)`` by the numpy iteration of agents/laws.py before the plain-float one."""
    p_h, a_h = model.positions_and_jacobian_single(q_h)
    w = -(a_h @ (q_h - q_ref))
    e_h = q_h - q_ref
    norm_h = float(np.linalg.norm(e_h))
    if norm_h < ZERO_ERROR:
        return LineSearchResult(1.0, norm_h, q_h.copy(), "zero", 0)
    if norm_h < LINEAR_REGIME_ERROR:
        position, jac = model.positions_and_jacobian_single(q_ref)
        q = q_ref - solve(jac, (position - p_h - w)[:, None])[:, 0]
        return LineSearchResult(1.0, float(np.linalg.norm(q - q_ref)), q, "ok", 1)
    tau, q = 1.0, q_ref.copy()
    previous = None
    rhs = np.empty((len(w), 2))
    rhs[:, 1] = w
    try:
        for iteration in range(1, LINE_SEARCH_MAX_ITERATIONS + 1):
            position, jac = model.positions_and_jacobian_single(q)
            residual = position - p_h - tau * w
            rhs[:, 0] = residual
            both = solve(jac, rhs)
            q = q - both[:, 0]
            velocity = both[:, 1]
            slope = float((q - q_ref) @ velocity)
            curvature = float(velocity @ velocity)
            if previous is not None and slope != previous[1] and tau != previous[0]:
                curvature = (slope - previous[1]) / (tau - previous[0])
            step = -slope / curvature
            previous = (tau, slope)
            tau += step
            q = q + step * velocity
            if abs(residual).max() <= LINE_GATE_M and abs(step) <= LINE_SEARCH_TOLERANCE:
                break
        else:
            raise KinematicsError(f"no convergence in {LINE_SEARCH_MAX_ITERATIONS} iterations (tau = {tau:.6g})")
    except (KinematicsError, np.linalg.LinAlgError) as error:
        return LineSearchResult(1.0, norm_h, q_h.copy(), "failed", 0, str(error))
    e_norm = float(np.linalg.norm(q - q_ref))
    if not (0.0 < tau and e_norm < norm_h):
        return LineSearchResult(1.0, norm_h, q_h.copy(), "failed", iteration, "ended outside")
    return LineSearchResult(tau, e_norm, q, "ok", iteration)
