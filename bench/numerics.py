"""Figures 1 and 2 of ``skytow bench``: the online gain per sample and the ``mu_hat`` design.

Both are timed in this process with ``time.perf_counter``; each fast path is timed on the
same inputs as its slow, obvious twin, in the same invocation.
"""

from __future__ import annotations

import time

import numpy as np

from skytow.agents import gain
from skytow.agents.laws import OnlinePlannerLaw, tau_o_ivp
from skytow.bench.figures import Figure, percentiles
from skytow.plant.model import FlyCrane

# The online gain's goals (issue: "median <= 0.3 ms, p99 <= 1 ms, >= 20x, tau_o to 1e-8").
ONLINE_MEDIAN_GOAL_MS = 0.3
ONLINE_P99_GOAL_MS = 1.0
ONLINE_SPEEDUP_GOAL = 20.0
TAU_AGREEMENT = 1e-8
# The measurements q_h are drawn in the design ball of the paper's far scenario.
SAMPLE_RADIUS = 0.5
MU_GOAL_SAMPLES = 10_000
MU_GOAL_S = 5.0
# mu_hat of the fast path against the baseline on the same samples (relative).
MU_AGREEMENT = 1e-6


def _newton_baseline(model: FlyCrane, q: np.ndarray, target: np.ndarray):
    """Batched Newton for ``h(q) = target``, shapes (M, 9), each step a dense 9x9
    ``np.linalg.solve``; returns ``(q, converged mask)``."""
    for _ in range(gain.NEWTON_MAX_ITERATIONS):
        position, jac = model.positions_and_jacobian_batch(q)
        residual = position - target
        converged = np.max(np.abs(residual), axis=1) <= gain.NEWTON_TOLERANCE_M
        if converged.all():
            return q, converged
        q = q - np.linalg.solve(jac, residual[..., None])[..., 0]
    position = model.positions_batch(q)
    return q, np.max(np.abs(position - target), axis=1) <= gain.NEWTON_TOLERANCE_M


def mu_batch_baseline(model: FlyCrane, q_ref: np.ndarray, e_h: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`agents.gain._mu_batch` written the slow, obvious way, the baseline of the
    ``mu_10k`` figure and the tests' reference: dense Newton steps, the samples in the
    (M, 9) layout gathered and scattered by index on every step, a secant predictor."""
    q, p_h, w, norm_h = gain._line_start(model, q_ref, e_h)
    active = norm_h > 0
    best = np.zeros(len(e_h))
    best_tau = np.zeros(len(e_h))
    delta = -gain.MU_TAU_STEP * e_h
    failed = 0
    for step in range(1, int(round(gain.MU_TAU_MAX / gain.MU_TAU_STEP)) + 1):
        if not active.any():
            break
        tau = step * gain.MU_TAU_STEP
        index = np.flatnonzero(active)
        q_new, converged = _newton_baseline(model, q[index] + delta[index], p_h[index] + tau * w[index])
        failed += int((~converged).sum())
        active[index[~converged]] = False
        index, q_new = index[converged], q_new[converged]
        delta[index] = q_new - q[index]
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


def online_gain(model: FlyCrane, q_ref: np.ndarray, period_s: float, *, samples: int, baseline_samples: int,
                repeats: int) -> Figure:
    """``OnlinePlannerLaw.plan`` per sample against ``tau_o_ivp`` (RK45, rtol 1e-9, atol 1e-12)."""
    law = OnlinePlannerLaw(model, q_ref, period_s)
    points = q_ref + gain.sample_ball(SAMPLE_RADIUS, samples, seed=1)
    law.plan(points[0])
    fast_s, taus = [], []
    for _ in range(repeats):
        for q_h in points:
            start = time.perf_counter()
            plan = law.plan(q_h)
            fast_s.append(time.perf_counter() - start)
            taus.append(plan.search.tau_o)
    slow_s, worst = [], 0.0
    for q_h, tau in zip(points[:baseline_samples], taus):
        start = time.perf_counter()
        tau_ivp = tau_o_ivp(model, q_h, q_ref)
        slow_s.append(time.perf_counter() - start)
        worst = max(worst, abs(tau_ivp - tau))
    fast, slow = percentiles(fast_s), percentiles(slow_s)
    ratio = slow["p50"] / fast["p50"]
    met = (fast["p50"] <= ONLINE_MEDIAN_GOAL_MS and fast["p99"] <= ONLINE_P99_GOAL_MS
           and ratio >= ONLINE_SPEEDUP_GOAL and worst <= TAU_AGREEMENT)
    return Figure(
        "online_gain", "online gain k_h per sample (line search vs solve_ivp RK45)", fast["p50"], "ms",
        p99=fast["p99"], baseline=slow["p50"], baseline_p99=slow["p99"], ratio=ratio, ratio_kind="x faster",
        goal=f"p50 <= {ONLINE_MEDIAN_GOAL_MS} ms, p99 <= {ONLINE_P99_GOAL_MS} ms, >= {ONLINE_SPEEDUP_GOAL:g}x, "
             f"|d tau_o| <= {TAU_AGREEMENT:g}",
        met=met, detail={"samples": len(fast_s), "baseline_samples": len(slow_s), "max_tau_difference": worst},
    )


def mu_rate(model: FlyCrane, q_ref: np.ndarray, *, batch: int, loop: int) -> Figure:
    """Samples per second of (19): one batch against a loop of one-sample batches."""
    points = gain.sample_ball(SAMPLE_RADIUS, batch, seed=2)
    start = time.perf_counter()
    gain._mu_batch(model, q_ref, points)
    batched = batch / (time.perf_counter() - start)
    per_sample_s = []
    for point in points[:loop]:
        start = time.perf_counter()
        gain._mu_batch(model, q_ref, point[None])
        per_sample_s.append(time.perf_counter() - start)
    looped = 1.0 / float(np.median(per_sample_s))
    return Figure(
        "mu_rate", "mu_hat (19) samples/s, batched vs per-sample loop", batched, "samples/s",
        baseline=looped, ratio=batched / looped, ratio_kind="x faster", goal=None, met=None,
        detail={"batch": batch, "loop_samples": loop},
    )


def mu_goal(model: FlyCrane, q_ref: np.ndarray, *, reference_samples: int) -> Figure:
    """10,000 samples at r = 0.5 with :func:`gain.estimate_mu`, against
    :func:`mu_batch_baseline` timed on the first ``reference_samples`` of them and scaled to
    10,000."""
    estimate = gain.estimate_mu(model, q_ref, radius=SAMPLE_RADIUS, samples=MU_GOAL_SAMPLES, seed=0)
    points = gain.sample_ball(SAMPLE_RADIUS, reference_samples, seed=0)
    start = time.perf_counter()
    reference = mu_batch_baseline(model, q_ref, points)[0]
    reference_s = (time.perf_counter() - start) * MU_GOAL_SAMPLES / reference_samples
    fast = gain._mu_batch(model, q_ref, points)[0]
    difference = float(abs(fast.max() - reference.max()) / reference.max())
    return Figure(
        "mu_10k", f"mu_hat, {MU_GOAL_SAMPLES} samples at r = {SAMPLE_RADIUS}", estimate.elapsed_s, "s",
        baseline=reference_s, ratio=reference_s / estimate.elapsed_s, ratio_kind="x faster",
        goal=f"<= {MU_GOAL_S:g} s, mu_hat within {MU_AGREEMENT:g} (relative) of the reference",
        met=estimate.elapsed_s <= MU_GOAL_S and difference <= MU_AGREEMENT,
        detail={"mu_hat": estimate.mu_hat, "reference_timed_on": reference_samples,
                "baseline_is": "reference implementation, scaled from its subset",
                "mu_relative_difference_on_subset": difference},
    )
