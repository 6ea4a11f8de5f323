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

from skytow.plant.model import BRANCH_QUANTITIES, FlyCrane, N_COORDS, leaving_robot, star_kinematics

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
    ``unconverged`` counts samples abandoned because inverse kinematics failed on the line;
    ``left_branch`` those abandoned because the line would take the load to another branch of
    ``h^-1`` (a sign change of ``det A_q`` or of ``cos(phi) cos(theta)``,
    :data:`plant.model.BRANCH_QUANTITIES`: the point there is not the continuation), and
    ``branch_note`` says where the first of them left (sample, tau, robot, quantity), or "".
    """

    mu_hat: float
    radius: float
    samples: int
    seed: int
    tau_at_max: float
    e_h_at_max: np.ndarray
    unconverged: int
    elapsed_s: float
    left_branch: int = 0
    branch_note: str = ""


def sample_ball(radius: float, count: int, seed: int, dim: int = N_COORDS) -> np.ndarray:
    """``count`` points uniform in the ``dim``-ball of ``radius`` (the Fly-Crane's 9 by
    default), shape (count, dim).

    Block ``b`` of ``MU_BLOCK`` points comes from the stream ``(seed, b)``: the first N
    points do not depend on ``count``.
    """
    blocks = []
    for block in range(-(-count // MU_BLOCK)):
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, block])))
        direction = rng.normal(size=(MU_BLOCK, dim))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        scale = radius * rng.random(MU_BLOCK) ** (1.0 / dim)
        blocks.append(direction * scale[:, None])
    return np.concatenate(blocks)[:count] if blocks else np.zeros((0, dim))


# Chord Newton on the line: the Jacobian is factorised at the predictor and reused; it is
# refreshed every this many iterations in case a sample converges slowly.
NEWTON_JACOBIAN_REFRESH = 3


class _StarFactor:
    """``A_q x = b`` for a batch, solved through the star structure of ``A_q``.

    Robot i's rows read ``a_i x_alpha_i + x_pos + C_i x_orient = b_i``. Robot 1's rows give
    ``x_pos = b_1 - a_1 x_alpha_1 - C_1 x_orient``; subtracting them from robot 2's and 3's
    leaves six equations ``B z = c`` in ``z = (x_alpha, x_orient)``, with
    ``c_j = b_j - b_1`` and ``B``'s rows ``[-a_1, a_2, 0, C_2 - C_1]`` and
    ``[-a_1, 0, a_3, C_3 - C_1]``. ``B`` is regular exactly when ``A_q`` is, so the normal
    equations ``B^T B z = B^T c`` are symmetric positive definite and are factorised as
    ``L D L^T`` without pivoting over the whole batch at once; only its upper triangle is
    built and eliminated. That is half the element operations of projecting ``alpha_i`` out
    of each robot's rows and eliminating the full load block: for 1500 samples, about the
    mean working set of :func:`_mu_batch`, 0.40-0.44 against 0.83-0.92 ms per factorisation
    and 0.23-0.26 against 0.33-0.36 ms per solve. It is also closer to a dense solve: 1e-14
    against 2e-13 from ``np.linalg.solve`` for 4096 samples in the ball of radius 0.5, and
    relative 4e-15 near the alpha ~ 101.8 deg singularity (cond ``A_q`` ~ 190).
    """

    def __init__(self, d_alpha: np.ndarray, d_orient: np.ndarray):
        self.d_alpha, self.d_orient = d_alpha, d_orient
        self.differences = d_orient[1:] - d_orient[0]
        first, others = d_alpha[0], d_alpha[1:]
        normal = np.empty((6, 6) + d_alpha.shape[2:])
        norm2 = np.einsum("ixm,ixm->im", d_alpha, d_alpha)
        np.multiply(norm2[0], 2.0, out=normal[0, 0])
        np.negative(np.einsum("xm,jxm->jm", first, others), out=normal[0, 1:3])
        normal[1, 1], normal[1, 2], normal[2, 2] = norm2[1], 0.0, norm2[2]
        np.negative(np.einsum("xm,xam->am", first, self.differences.sum(axis=0)), out=normal[0, 3:])
        np.einsum("jxm,jxam->jam", others, self.differences, out=normal[1:3, 3:])
        np.einsum("jxam,jxbm->abm", self.differences, self.differences, out=normal[3:, 3:])
        # Row k of the upper triangle ends as D_k L[k+1:, k]^T; the multipliers are L's columns.
        self.multipliers = []
        for k in range(5):
            factor = normal[k, k + 1:] / normal[k, k]
            for j in range(k + 1, 6):
                normal[j, j:] -= factor[j - k - 1] * normal[k, j:]
            self.multipliers.append(factor)
        self.upper = normal

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """``x`` (9, M) with ``A_q x = rhs`` for ``rhs`` of shape (9, M)."""
        blocks = rhs.reshape((3, 3) + rhs.shape[1:])
        c = blocks[1:] - blocks[0]
        z = np.empty((6,) + rhs.shape[1:])
        np.negative(np.einsum("xm,xm->m", self.d_alpha[0], c.sum(axis=0)), out=z[0])
        np.einsum("jxm,jxm->jm", self.d_alpha[1:], c, out=z[1:3])
        np.einsum("jxam,jxm->am", self.differences, c, out=z[3:])
        for k, factor in enumerate(self.multipliers):
            z[k + 1:] -= factor * z[k]
        for k in range(5, -1, -1):
            if k < 5:
                z[k] -= np.einsum("jm,jm->m", self.upper[k, k + 1:], z[k + 1:])
            z[k] /= self.upper[k, k]
        x = np.empty_like(rhs)
        x[:3], x[6:] = z[:3], z[3:]
        np.subtract(blocks[0], self.d_alpha[0] * z[0], out=x[3:6])
        x[3:6] -= np.einsum("xam,am->xm", self.d_orient[0], z[3:])
        return x


def _newton_batch(model: FlyCrane, q: np.ndarray, target: np.ndarray, *, first_blocks: list | None = None):
    """Batched chord Newton for ``h(q) = target``, shapes (9, M) (batch axis last, the
    layout :func:`_mu_batch` keeps); returns ``(q, converged)``. ``first_blocks``, a list: the
    star blocks at the start ``q`` are appended to it.

    Star-structured solves (:class:`_StarFactor`) on the model's batched kernel
    (:func:`plant.model.star_kinematics`), one Jacobian per ``NEWTON_JACOBIAN_REFRESH``
    iterations; the tests hold it to dense Newton steps with ``np.linalg.solve``.
    """
    for iteration in range(NEWTON_MAX_ITERATIONS):
        refresh = iteration % NEWTON_JACOBIAN_REFRESH == 0
        residual, blocks = star_kinematics(model, q, with_jacobian=refresh)
        if iteration == 0 and first_blocks is not None:
            first_blocks.append(blocks)
        residual -= target
        converged = np.max(np.abs(residual), axis=0) <= NEWTON_TOLERANCE_M
        if converged.all():
            return q, converged
        if refresh:
            factor = _StarFactor(*blocks)
        q = q - factor.solve(residual)
    position = star_kinematics(model, q, with_jacobian=False)[0]
    return q, np.max(np.abs(position - target), axis=0) <= NEWTON_TOLERANCE_M


def _line_start(model: FlyCrane, q_ref: np.ndarray, e_h: np.ndarray):
    """``q_h``, ``p_h = h(q_h)``, the line's direction ``w = -A_(q_h) e_h`` and ``|e_h|``."""
    q = q_ref + e_h
    p_h, a_h = model.positions_and_jacobian_batch(q)
    return q, p_h, -np.einsum("mab,mb->ma", a_h, e_h), np.linalg.norm(e_h, axis=1)


def _branch_signs(model: FlyCrane, q: np.ndarray, blocks=None) -> np.ndarray:
    """The signs of :func:`plant.model.branch_signature` for ``q`` of shape (9, M): (2, M)
    bools, the first flipped (compared with the start's only). Subtracting robot 1's rows from
    the others' (which keeps the determinant) leaves ``A_q`` block-triangular, ``I_3`` beside
    the six rows of :class:`_StarFactor`'s ``B`` (``[-a_1, a_2, 0, C_2 - C_1]``,
    ``[-a_1, 0, a_3, C_3 - C_1]``): ``det A_q = -det B`` (the column order), whose sign
    :func:`_star_determinant` finds. ``blocks``: the star blocks, if known (at ``q``, or at the
    predictor Newton started from, within ``O(step^3)`` of it)."""
    d_alpha, d_orient = star_kinematics(model, q)[1] if blocks is None else blocks
    return np.stack([_star_determinant(d_alpha, d_orient) > 0.0, np.cos(q[6]) * np.cos(q[7]) > 0.0])


def _star_determinant(d_alpha: np.ndarray, d_orient: np.ndarray) -> np.ndarray:
    """A positive multiple of ``det B``, which is ``-det A_q`` in this column order, per sample,
    batch axis last.

    In robot j's three rows of ``B`` (j = 2, 3) alpha_j's column is ``a_j`` and nothing else:
    with ``u = a_j x r`` (``r`` the axis least along ``a_j``) and ``v = a_j x u``, the rows
    ``a_j, u, v`` make a matrix of determinant ``|a_j|^2 |u|^2 > 0``; multiplied into those
    rows it leaves ``|a_j|^2`` alone in alpha_j's column, so expanding along the two columns
    (the cofactor signs cancel) ``det B`` has the sign of the 4x4 of the ``u``, ``v`` rows of
    both robots in the columns ``(alpha_1, phi, theta, psi)``, whose determinant is the sum of
    products of 2x2 minors (Laplace on the two row pairs). The tests hold its sign to minus
    that of ``np.linalg.det`` of the dense ``A_q``; a twentieth of its cost for a batch."""
    rows = []
    for robot in (1, 2):
        a = d_alpha[robot]
        r = np.zeros_like(a)
        np.put_along_axis(r, np.argmin(np.abs(a), axis=0)[None], 1.0, axis=0)
        u = np.cross(a, r, axis=0)
        v = np.cross(a, u, axis=0)
        block = np.concatenate([-d_alpha[0][:, None], d_orient[robot] - d_orient[0]], axis=1)  # (3, 4, M)
        rows += [np.einsum("xm,xcm->cm", u, block), np.einsum("xm,xcm->cm", v, block)]
    top, bottom = rows[:2], rows[2:]
    total = np.zeros(d_alpha.shape[2:])
    columns = range(4)
    for c1 in columns:
        for c2 in columns:
            if c1 < c2:
                rest = [c for c in columns if c not in (c1, c2)]
                sign = (-1) ** (c1 + c2 + 1)  # (-1)^((0 + 1) + (c1 + c2)) for the rows 0, 1
                total += sign * (top[0][c1] * top[1][c2] - top[0][c2] * top[1][c1]) * (
                    bottom[0][rest[0]] * bottom[1][rest[1]] - bottom[0][rest[1]] * bottom[1][rest[0]])
    return total


def _mu_batch(model: FlyCrane, q_ref: np.ndarray, e_h: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`_mu_batch_with_branches` without the branch count and note."""
    return _mu_batch_with_branches(model, q_ref, e_h)[:3]


def _mu_batch_with_branches(model: FlyCrane, q_ref: np.ndarray,
                            e_h: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int, str]:
    """Per sample, the largest (19) ratio on ``(0, tau_s)`` and where it was reached; the
    samples abandoned because Newton failed, those abandoned because their line left the branch
    of ``h^-1`` it started on (a sign change of :func:`_branch_signs` between two steps: that
    point and what follows are not the continuation), and a note on the first of those.

    It keeps its working set in the (9, M) layout of :func:`_newton_batch`,
    compacted to the samples still on their path, and compresses it (``np.compress``, 1.8x
    faster here than a boolean index) only on the steps where a sample leaves, about half
    of them. Gathering every array by an index and scattering the results back on every
    step, with a transpose per Newton call, cost a fifth of the run.
    """
    q, p_h, w, norm_h = _line_start(model, q_ref, e_h)
    best = np.zeros(len(e_h))
    best_tau = np.zeros(len(e_h))
    index = np.flatnonzero(norm_h > 0)
    q, p_h, w, e_h = (np.ascontiguousarray(a[index].T) for a in (q, p_h, w, e_h))
    norm_h = norm_h[index]
    q_ref = q_ref[:, None]
    # The last step of each sample's path and its change from the step before: the
    # quadratic predictor q + delta + bend is accurate to O(step^3), so one Newton step
    # from it converges. The first step is the tangent, de'/dtau(0) = -e_h.
    delta = -MU_TAU_STEP * e_h
    bend = np.zeros_like(e_h)
    top, top_tau = np.zeros(len(index)), np.zeros(len(index))
    failed = left = 0
    note = ""
    signs = _branch_signs(model, q)
    for step in range(1, int(round(MU_TAU_MAX / MU_TAU_STEP)) + 1):
        if not len(index):
            break
        tau = step * MU_TAU_STEP
        at_predictor: list = []
        q_new, converged = _newton_batch(model, q + delta + bend, p_h + tau * w, first_blocks=at_predictor)
        change = q_new - q
        bend = change - delta
        delta = change
        q = q_new
        e_prime = q_new - q_ref
        still_inside = np.sqrt(np.einsum("km,km->m", e_prime, e_prime)) < norm_h
        off = e_prime - (1.0 - tau) * e_h
        ratio = np.sqrt(np.einsum("km,km->m", off, off)) / (tau**2 * norm_h)
        same_branch = np.all(_branch_signs(model, q_new, at_predictor[0] if at_predictor else None) == signs, axis=0)
        keep = converged & still_inside & same_branch
        improved = keep & (ratio > top)
        top = np.where(improved, ratio, top)
        top_tau = np.where(improved, tau, top_tau)
        if keep.all():
            continue
        failed += int(len(index) - np.count_nonzero(converged))
        leaving = converged & ~same_branch
        if leaving.any():
            left += int(np.count_nonzero(leaving))
            if not note:
                j = int(np.flatnonzero(leaving)[0])
                column = int(np.argmax(_branch_signs(model, q_new[:, j:j + 1])[:, 0] != signs[:, j]))
                note = (f"sample {int(index[j])} left its branch at tau = {tau:.3g}, robot "
                        f"{leaving_robot(np.zeros(N_COORDS), w[:, j])} moving most: "
                        f"{BRANCH_QUANTITIES[column]} changed sign")
        gone = ~keep
        best[index[gone]], best_tau[index[gone]] = top[gone], top_tau[gone]
        index, norm_h, top, top_tau = index[keep], norm_h[keep], top[keep], top_tau[keep]
        q, delta, bend, p_h, w, e_h, signs = (np.compress(keep, a, axis=1) for a in (q, delta, bend, p_h, w, e_h, signs))
    best[index], best_tau[index] = top, top_tau
    return best, best_tau, failed, left, note


def _design_inputs(radius: float, samples: int, q_ref) -> tuple[float, np.ndarray]:
    """(19)'s inputs checked (a positive radius, a positive whole number of samples): the start
    time and ``q_ref`` as an array."""
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius: expected a positive number, got {radius!r}")
    if int(samples) != samples or samples < 1:
        raise ValueError(f"samples: expected a positive integer, got {samples!r}")
    return time.perf_counter(), np.asarray(q_ref, dtype=float)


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
    start, q_ref = _design_inputs(radius, samples, q_ref)
    points = sample_ball(radius, int(samples), int(seed))
    best, best_tau, failed, left, note = np.zeros(0), np.zeros(0), 0, 0, ""
    chunk = MU_CHUNK
    for first in range(0, len(points), chunk):
        ratio, tau, bad, gone, chunk_note = _mu_batch_with_branches(model, q_ref, points[first : first + chunk])
        best, best_tau, failed = np.concatenate([best, ratio]), np.concatenate([best_tau, tau]), failed + bad
        left += gone
        if chunk_note and not note:
            number, _, rest = chunk_note.removeprefix("sample ").partition(" ")
            note = f"sample {first + int(number)} {rest}"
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
        left_branch=left,
        branch_note=note,
    )


# -- any system (plant.system): the same (19) on the plant's forward map ---------------------

def _mu_lines(system, q_ref: np.ndarray, e_h: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`_mu_batch` for any system: per sample the largest (19) ratio on ``(0, tau_s)``
    and where it was reached, following ``e'(tau) = F(h(q_h) + tau w) - q^r`` with the plant's
    forward map ``F`` (``system.forward_batch``: continued inverse kinematics for a square
    system, the camera's lowest point for the non-square one) on the grid of ``MU_TAU_STEP``."""
    q_h = q_ref + e_h
    p_h, a_h = system.positions_and_jacobian_batch(q_h)
    w = -np.einsum("mab,mb->ma", a_h, e_h)
    norm_h = np.linalg.norm(e_h, axis=1)
    top, top_tau = np.zeros(len(e_h)), np.zeros(len(e_h))
    active = norm_h > 0
    q = q_h.copy()
    failed = 0
    for step in range(1, int(round(MU_TAU_MAX / MU_TAU_STEP)) + 1):
        index = np.flatnonzero(active)
        if not len(index):
            break
        tau = step * MU_TAU_STEP
        q_new, converged = system.forward_batch(p_h[index] + tau * w[index], q[index])
        q[index[converged]] = q_new[converged]
        e_prime = q_new - q_ref
        inside = np.linalg.norm(e_prime, axis=1) < norm_h[index]
        ratio = np.linalg.norm(e_prime - (1.0 - tau) * e_h[index], axis=1) / (tau**2 * norm_h[index])
        keep = converged & inside
        improved = keep & (ratio > top[index])
        top[index[improved]], top_tau[index[improved]] = ratio[improved], tau
        failed += int(np.count_nonzero(~converged))
        active[index[~keep]] = False
    return top, top_tau, failed


def estimate_mu_system(system, q_ref, *, radius: float, samples: int, seed: int = 0,
                       progress: Callable[[int, int], None] | None = None) -> MuEstimate:
    """(19) for any system (:mod:`plant.system`): ``mu_hat`` from ``samples`` points uniform in
    the ``n_q``-ball ``B_radius(q_ref)``, the Euclidean norm of ``q`` (docs/systems.md says why
    for the non-square camera). The Fly-Crane's own :func:`estimate_mu` is the same definition
    with its star-structured batch (its digits are the paper's)."""
    start, q_ref = _design_inputs(radius, samples, q_ref)
    points = sample_ball(radius, int(samples), int(seed), dim=len(q_ref))
    best, best_tau, failed = [], [], 0
    for first in range(0, len(points), MU_CHUNK):
        ratio, tau, bad = _mu_lines(system, q_ref, points[first : first + MU_CHUNK])
        best.append(ratio)
        best_tau.append(tau)
        failed += bad
        if progress is not None:
            progress(min(first + MU_CHUNK, len(points)), len(points))
    best, best_tau = np.concatenate(best), np.concatenate(best_tau)
    where = int(np.argmax(best))
    return MuEstimate(mu_hat=float(best[where]), radius=float(radius), samples=int(samples), seed=int(seed),
                      tau_at_max=float(best_tau[where]), e_h_at_max=points[where].copy(), unconverged=failed,
                      elapsed_s=time.perf_counter() - start)
