"""Gain design of Sec. IV-A: ``g(tau; mu)``, ``tau_s_bar`` (21), ``tau_o_bar`` and ``rho``
(25)-(26), the static offline gain ``k* = tau_o_bar / T`` (22), and the estimate ``mu_hat`` (19).

``mu_hat`` is estimated by following the auxiliary trajectory ``e'(tau; e_h)`` of (12) for
many ``e_h`` drawn uniformly in the 9-ball of radius ``r``. Along (12) the robots move on a
straight line (MODEL.md), so ``e'`` is inverse kinematics continued along that line; the
samples are processed as one batch of 9x9 Newton solves per ``tau`` step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from plant.model import FlyCrane, N_COORDS

# The grid on which e'(tau) is followed for (19). The ratio in (19) is smooth in tau, so a
# step of 0.01 resolves its maximum to well below the sampling error of mu_hat itself.
MU_TAU_STEP = 0.01
# tau_s(e_h) is infinite when |e'| never returns to |e_h|; the search stops here. For
# mu < 1 the bound (21) gives tau_s_bar <= 2, so 3 covers every case the design uses.
MU_TAU_MAX = 3.0
# Samples are drawn in fixed blocks, each block from its own (seed, block) stream, so the
# first N samples are the same whatever the total: mu_hat can only grow with the count.
MU_BLOCK = 256
NEWTON_TOLERANCE_M = 1e-12
NEWTON_MAX_ITERATIONS = 12


def g(tau, mu):
    """``g(tau; mu) = |1 - tau| + mu tau^2`` (Sec. IV-A)."""
    tau = np.asarray(tau, dtype=float)
    return np.abs(1.0 - tau) + mu * tau**2


def _check_mu(mu: float) -> float:
    if not (np.isfinite(mu) and mu >= 0):
        raise ValueError(f"mu: expected a finite number >= 0, got {mu!r}")
    return float(mu)


def tau_s_bar(mu: float) -> float:
    """(21): the end of the interval ``(0, tau_s_bar)`` on which ``g < 1``."""
    mu = _check_mu(mu)
    return 4.0 / (1.0 + np.sqrt(1.0 + 8.0 * mu)) if mu < 1.0 else 1.0 / mu


def tau_o_bar(mu: float) -> float:
    """(25): the minimiser of ``g(.; mu)``."""
    mu = _check_mu(mu)
    return 1.0 if mu < 0.5 else 1.0 / (2.0 * mu)


def rho(mu: float) -> float:
    """(26): the guaranteed contraction rate ``g(tau_o_bar; mu)``."""
    mu = _check_mu(mu)
    return mu if mu < 0.5 else 1.0 - 1.0 / (4.0 * mu)


def offline_gain_per_s(mu: float, period_s: float) -> float:
    """(22): ``k* = tau_o_bar(mu) / T`` in 1/s."""
    if not (np.isfinite(period_s) and period_s > 0):
        raise ValueError(f"period_s: expected a positive number of seconds, got {period_s!r}")
    return tau_o_bar(mu) / period_s


@dataclass(frozen=True)
class MuEstimate:
    """The result of (19) with what it depends on.

    ``tau_at_max`` and ``e_h_at_max`` (shape (9,)) locate the sample that set ``mu_hat``;
    ``unconverged`` counts samples abandoned because inverse kinematics failed on the line.
    """

    mu_hat: float
    radius: float
    samples: int
    seed: int
    tau_at_max: float
    e_h_at_max: np.ndarray
    unconverged: int
    elapsed_s: float


def sample_ball(radius: float, count: int, seed: int) -> np.ndarray:
    """``count`` points uniform in the 9-ball of ``radius``, shape (count, 9).

    Block ``b`` of ``MU_BLOCK`` points comes from the stream ``(seed, b)``: the first N
    points do not depend on ``count``.
    """
    blocks = []
    for block in range(-(-count // MU_BLOCK)):
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, block])))
        direction = rng.normal(size=(MU_BLOCK, N_COORDS))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        scale = radius * rng.random(MU_BLOCK) ** (1.0 / N_COORDS)
        blocks.append(direction * scale[:, None])
    return np.concatenate(blocks)[:count] if blocks else np.zeros((0, N_COORDS))


def _newton_batch(model: FlyCrane, q: np.ndarray, target: np.ndarray):
    """Batched Newton for ``h(q) = target``; returns ``(q, converged mask)``."""
    for _ in range(NEWTON_MAX_ITERATIONS):
        position, jac = model.positions_and_jacobian_batch(q)
        residual = position - target
        converged = np.max(np.abs(residual), axis=1) <= NEWTON_TOLERANCE_M
        if converged.all():
            return q, converged
        q = q - np.linalg.solve(jac, residual[..., None])[..., 0]
    position = model.positions_batch(q)
    return q, np.max(np.abs(position - target), axis=1) <= NEWTON_TOLERANCE_M


def _mu_batch(model: FlyCrane, q_ref: np.ndarray, e_h: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Per sample, the largest (19) ratio on ``(0, tau_s)`` and where it was reached."""
    q = q_ref + e_h
    p_h, a_h = model.positions_and_jacobian_batch(q)
    w = -np.einsum("mab,mb->ma", a_h, e_h)
    norm_h = np.linalg.norm(e_h, axis=1)
    active = norm_h > 0
    best = np.zeros(len(e_h))
    best_tau = np.zeros(len(e_h))
    velocity = -e_h
    failed = 0
    for step in range(1, int(round(MU_TAU_MAX / MU_TAU_STEP)) + 1):
        if not active.any():
            break
        tau = step * MU_TAU_STEP
        index = np.flatnonzero(active)
        predicted = q[index] + MU_TAU_STEP * velocity[index]
        q_new, converged = _newton_batch(model, predicted, p_h[index] + tau * w[index])
        failed += int((~converged).sum())
        active[index[~converged]] = False
        index, q_new = index[converged], q_new[converged]
        # Secant predictor for the next step: as accurate as the tangent A^-1 w to O(step^2)
        # and one batched solve cheaper.
        velocity[index] = (q_new - q[index]) / MU_TAU_STEP
        q[index] = q_new
        e_prime = q_new - q_ref
        still_inside = np.linalg.norm(e_prime, axis=1) < norm_h[index]
        ratio = np.linalg.norm(e_prime - (1.0 - tau) * e_h[index], axis=1) / (tau**2 * norm_h[index])
        inside = index[still_inside]
        improved = ratio[still_inside] > best[inside]
        best[inside[improved]] = ratio[still_inside][improved]
        best_tau[inside[improved]] = tau
        active[index[~still_inside]] = False
    return best, best_tau, failed


def estimate_mu(
    model: FlyCrane,
    q_ref,
    *,
    radius: float,
    samples: int,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> MuEstimate:
    """(19): ``mu_hat`` from ``samples`` points uniform in ``B_radius(q_ref)``.

    ``progress(done, total)`` is called after each block of samples.
    """
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius: expected a positive number, got {radius!r}")
    if int(samples) != samples or samples < 1:
        raise ValueError(f"samples: expected a positive integer, got {samples!r}")
    start = time.perf_counter()
    q_ref = np.asarray(q_ref, dtype=float)
    points = sample_ball(radius, int(samples), int(seed))
    best, best_tau, failed = np.zeros(0), np.zeros(0), 0
    chunk = 8 * MU_BLOCK
    for first in range(0, len(points), chunk):
        ratio, tau, bad = _mu_batch(model, q_ref, points[first : first + chunk])
        best, best_tau, failed = np.concatenate([best, ratio]), np.concatenate([best_tau, tau]), failed + bad
        if progress is not None:
            progress(min(first + chunk, len(points)), len(points))
    where = int(np.argmax(best))
    return MuEstimate(
        mu_hat=float(best[where]),
        radius=float(radius),
        samples=int(samples),
        seed=int(seed),
        tau_at_max=float(best_tau[where]),
        e_h_at_max=points[where].copy(),
        unconverged=failed,
        elapsed_s=time.perf_counter() - start,
    )
