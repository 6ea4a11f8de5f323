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
# Samples processed together: each tau step costs a fixed Python overhead per batch, so
# bigger batches are cheaper per sample (the per-sample numbers do not depend on it).
MU_CHUNK = 16 * MU_BLOCK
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


# Chord Newton on the line: the Jacobian is factorised at the predictor and reused; it is
# refreshed every this many iterations in case a sample converges slowly.
NEWTON_JACOBIAN_REFRESH = 3
_EYE3 = np.eye(3)[:, :, None]


def _star_terms(model: FlyCrane, q: np.ndarray, *, with_jacobian: bool = True):
    """``h(q)`` and the star blocks of ``A_q``, batch axis last (contiguous per entry).

    ``q`` has shape (9, M); returns ``p`` (9, M) and, with the Jacobian, robot i's alpha
    column ``d_alpha[i]`` (3, M) and its orientation columns ``d_orient[i]`` (3, 3, M), the
    angle index second; the position columns are the identity (MODEL.md). The same formulas
    as :meth:`FlyCrane.positions_and_jacobian_batch`.
    """
    cf, sf = np.cos(q[6]), np.sin(q[6])
    ct, st = np.cos(q[7]), np.sin(q[7])
    cp, sp = np.cos(q[8]), np.sin(q[8])
    r = ((cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf),
         (sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf),
         (-st, ct * sf, ct * cf))
    d = model.radius_m
    p = np.empty_like(q)
    d_alpha = np.empty((3, 3) + q.shape[1:])
    d_orient = np.zeros((3, 3, 3) + q.shape[1:])
    for i, (cx, cy, nx, ny) in enumerate(model._planar):
        ca, sa = np.cos(q[i]), np.sin(q[i])
        sx, sy, sz = cx + (d * nx) * ca, cy + (d * ny) * ca, d * sa
        w = [r[k][0] * sx + r[k][1] * sy + r[k][2] * sz for k in range(3)]
        for k in range(3):
            p[3 * i + k] = q[3 + k] + w[k]
        if not with_jacobian:
            continue
        dx, dy, dz = (-d * nx) * sa, (-d * ny) * sa, d * ca
        for k in range(3):
            d_alpha[i, k] = r[k][0] * dx + r[k][1] * dy + r[k][2] * dz
        # roll: (R e_x) x w; pitch: (-sin psi, cos psi, 0) x w; yaw: e_z x w
        o = d_orient[i]
        o[0, 0], o[1, 0], o[2, 0] = r[1][0] * w[2] - r[2][0] * w[1], r[2][0] * w[0] - r[0][0] * w[2], \
            r[0][0] * w[1] - r[1][0] * w[0]
        o[0, 1], o[1, 1], o[2, 1] = cp * w[2], sp * w[2], -sp * w[1] - cp * w[0]
        o[0, 2], o[1, 2] = -w[1], w[0]
    return p, ((d_alpha, d_orient) if with_jacobian else None)


class _StarFactor:
    """``A_q x = b`` for a batch, solved through the star structure of ``A_q``.

    Robot i's rows read ``a_i x_alpha_i + x_pos + C_i x_orient = b_i``: projecting them on
    the plane normal to ``a_i`` removes ``alpha_i``, and the six load unknowns solve the
    normal equations ``sum_i G_i^T P_i G_i y = sum_i G_i^T P_i b_i`` (``G_i = [I, C_i]``,
    symmetric positive definite while ``A_q`` is regular), eliminated without pivoting over
    the whole batch at once. Then ``x_alpha_i = a_i . (b_i - x_pos - C_i x_orient) / |a_i|^2``.
    """

    def __init__(self, d_alpha: np.ndarray, d_orient: np.ndarray):
        self.d_alpha, self.d_orient = d_alpha, d_orient
        self.norm2 = np.einsum("ixm,ixm->im", d_alpha, d_alpha)
        self.projectors = _EYE3 - d_alpha[:, :, None] * d_alpha[:, None, :] / self.norm2[:, None, None]
        normal = np.zeros((6, 6) + d_alpha.shape[2:])
        normal[:3, :3] = self.projectors.sum(axis=0)
        pc = np.einsum("ixym,iyam->ixam", self.projectors, d_orient)
        normal[:3, 3:] = pc.sum(axis=0)
        normal[3:, :3] = normal[:3, 3:].transpose(1, 0, 2)
        normal[3:, 3:] = np.einsum("ixam,ixbm->abm", d_orient, pc)
        self.multipliers = []
        for k in range(5):
            factor = normal[k + 1:, k] / normal[k, k]
            normal[k + 1:, k:] -= factor[:, None] * normal[k, k:][None]
            self.multipliers.append(factor)
        self.upper = normal

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """``x`` (9, M) with ``A_q x = rhs`` for ``rhs`` of shape (9, M)."""
        blocks = rhs.reshape((3, 3) + rhs.shape[1:])
        projected = np.einsum("ixym,iym->ixm", self.projectors, blocks)
        g = np.concatenate([projected.sum(axis=0), np.einsum("ixam,ixm->am", self.d_orient, projected)])
        for k, factor in enumerate(self.multipliers):
            g[k + 1:] -= factor * g[k]
        y = np.empty_like(g)
        for k in range(5, -1, -1):
            y[k] = (g[k] - np.einsum("jm,jm->m", self.upper[k, k + 1:], y[k + 1:])) / self.upper[k, k]
        load = y[:3][None] + np.einsum("ixam,am->ixm", self.d_orient, y[3:])
        alpha = np.einsum("ixm,ixm->im", self.d_alpha, blocks - load) / self.norm2
        return np.concatenate([alpha, y])


def _newton_batch(model: FlyCrane, q: np.ndarray, target: np.ndarray):
    """Batched chord Newton for ``h(q) = target`` (shapes (M, 9)); returns ``(q, converged)``.

    The fast path: star-structured solves (:class:`_StarFactor`), one Jacobian per
    ``NEWTON_JACOBIAN_REFRESH`` iterations. Same stopping rule as the reference.
    """
    q_t, target_t = np.ascontiguousarray(q.T), np.ascontiguousarray(target.T)
    for iteration in range(NEWTON_MAX_ITERATIONS):
        refresh = iteration % NEWTON_JACOBIAN_REFRESH == 0
        position, blocks = _star_terms(model, q_t, with_jacobian=refresh)
        residual = position - target_t
        converged = np.max(np.abs(residual), axis=0) <= NEWTON_TOLERANCE_M
        if converged.all():
            return q_t.T, converged
        if refresh:
            factor = _StarFactor(*blocks)
        q_t = q_t - factor.solve(residual)
    position = _star_terms(model, q_t, with_jacobian=False)[0]
    return q_t.T, np.max(np.abs(position - target_t), axis=0) <= NEWTON_TOLERANCE_M


def _newton_batch_reference(model: FlyCrane, q: np.ndarray, target: np.ndarray):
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


def _mu_batch(
    model: FlyCrane, q_ref: np.ndarray, e_h: np.ndarray, *, reference: bool = False
) -> tuple[np.ndarray, np.ndarray, int]:
    """Per sample, the largest (19) ratio on ``(0, tau_s)`` and where it was reached.

    With ``reference=True`` each Newton step is the slow, obvious one (dense 9x9 Jacobians,
    ``np.linalg.solve``) that the tests hold the fast :func:`_newton_batch` to."""
    q = q_ref + e_h
    p_h, a_h = model.positions_and_jacobian_batch(q)
    w = -np.einsum("mab,mb->ma", a_h, e_h)
    norm_h = np.linalg.norm(e_h, axis=1)
    active = norm_h > 0
    best = np.zeros(len(e_h))
    best_tau = np.zeros(len(e_h))
    # The last step of each sample's path, and (fast path) its change from the step before:
    # the quadratic predictor q + delta + bend is accurate to O(step^3), so one Newton step
    # from it converges. The first step is the tangent, de'/dtau(0) = -e_h.
    delta = -MU_TAU_STEP * e_h
    bend = np.zeros_like(e_h)
    failed = 0
    newton = _newton_batch_reference if reference else _newton_batch
    for step in range(1, int(round(MU_TAU_MAX / MU_TAU_STEP)) + 1):
        if not active.any():
            break
        tau = step * MU_TAU_STEP
        index = np.flatnonzero(active)
        predicted = q[index] + delta[index] + bend[index]
        q_new, converged = newton(model, predicted, p_h[index] + tau * w[index])
        failed += int((~converged).sum())
        active[index[~converged]] = False
        index, q_new = index[converged], q_new[converged]
        # The reference predicts on the secant (O(step^2)), as it always has.
        change = q_new - q[index]
        if not reference:
            bend[index] = change - delta[index]
        delta[index] = change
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
    chunk = MU_CHUNK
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
