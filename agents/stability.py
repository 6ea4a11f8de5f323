"""Stability of the sampled loop under a loop delay: the scalar linearisation.

Near ``q^r`` each strategy is, per coordinate, the scalar loop ``e_{h+1} = e_h - kT e_h``
(offline ``kT = k* T = tau_o_bar(mu)``, online ``k_h T = tau_o(e_h)``, about 1 near
``q^r``). This module adds the loop delay ``d = D T + delta`` (``0 <= delta < T``, so
fractional delays too) between the sample ``t_h`` and the instant its command starts to
apply, for one period, and gives the characteristic polynomial of the loop, its spectral
radius ``rho`` (the contraction rate per period), the largest stable ``kT`` and a verdict.
numpy only; no Zenoh, no argv.

Notation: ``a = kT``, ``f = delta / T``, ``v_j = a * (the error the law used at sample j)``,
the command of sample ``j``, in the units of ``e``: applied on ``[t_j + d, t_j + d + T)`` it
removes ``v_j`` from ``e``. The robots realise ``gamma v_j`` (``gamma = 1``: exact gain).

**Without prediction** (the law uses ``e_h``: ``v_h = a e_h``), over ``[t_h, t_h + T)`` the
command of sample ``h - D`` is in force for ``T - delta`` and that of ``h - D - 1`` for
``delta``::

    e_{h+1} = e_h - gamma a (1 - f) e_{h-D} - gamma a f e_{h-D-1}
    z^{D+2} - z^{D+1} + gamma a (1 - f) z + gamma a f = 0

**With prediction** over an assumed delay ``d_hat = D_hat T + delta_hat`` (``f_hat``): the law
uses ``e_hat_h``, the error at ``t_h + d_hat`` predicted from ``e_h`` and the commands already
issued, each assumed in force on ``[t_j + d_hat, t_j + d_hat + T)``. Over ``[t_h, t_h +
d_hat)`` the commands ``h - 1 .. h - D_hat`` are in force for a whole period and ``h -
D_hat - 1`` for ``delta_hat``::

    e_hat_h = e_h - sum_{m=1}^{D_hat} v_{h-m} - f_hat v_{h-D_hat-1},   v_h = a e_hat_h

With ``R_hat(z) = sum_{m=1}^{D_hat} z^{-m} + f_hat z^{-D_hat-1}`` and
``P(z) = (1 - f) z^{-D} + f z^{-D-1}`` (the true delay), the z-transform gives::

    (z - 1) (1 + a R_hat(z)) + gamma a P(z) = 0          (times z^{max(D, D_hat) + 1})

- exact model (``d_hat = d``, ``gamma = 1``): ``(z - 1) R(z) = 1 - P(z)``, so the polynomial
  is ``z^N (z - (1 - a))``: rate ``|1 - a|`` whatever ``d``, largest stable ``a`` = 2;
- gain mismatch, integer ``D``: ``z^{D+1} - (1 - a) z^D + (gamma - 1) a = 0``;
- delay mismatch, integer ``D`` and ``D_hat``, ``M = max(D, D_hat)``:
  ``z^{M+1} - (1 - a) z^M - a z^{M-D_hat} + gamma a z^{M-D} = 0``
  (``D = 2, D_hat = 1, a = 1``: ``z^3 - z + 1``, rho = 1.3247, the plastic number).

Without prediction the polynomial is the same with ``R_hat = 0``. The largest stable ``kT`` is
found on the polynomial: a scan of ``kT`` for the first unstable value, then bisection on
``rho(kT) < 1``; the closed forms (integer ``D``: ``2 sin(pi / (2 (2D + 1)))``; ``0 < d < T``:
``min(2 / (1 - 2f), 1 / f)``) are the tests' oracles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from skytow.agents.predict import COMPENSATIONS  # defined once, beside the predictor it names
# Coefficients that cancel mathematically (the exact predictor's z^N factor) leave float
# residues of about 1e-17; left in, a D-fold zero root would read as eps^(1/D), 0.03 at D = 10.
CANCELLATION_TOLERANCE = 1e-13
# A delay within this many periods of a whole number of periods is that whole number (0.03 /
# 0.01 is 2.9999999999999996 in floating point).
WHOLE_PERIOD_TOLERANCE = 1e-9
# |rho - 1| below this is marginal (on the unit circle: d = T at kT = 1 has rho = 1 exactly).
MARGINAL_TOLERANCE = 1e-9
# The scan for the first unstable kT: this many steps up to KT_SCAN_MAX / min(gamma, 1). The
# largest of the stable limits is 4 / gamma (without prediction at d = T / 4); a step of
# 0.04 resolves the smallest one tabulated (0.149 at d = 10 T) with three stable points.
KT_SCAN_STEPS = 200
KT_SCAN_MAX = 8.0
KT_BISECTION_TOLERANCE = 1e-11
KT_REFINE_STEPS = 31
# The delays a verdict with an uncertain delay tries: this many across [d - u, d + u], plus
# every quarter period inside (where the largest stable kT has its corners).
UNCERTAINTY_GRID = 17


class StabilityError(ValueError):
    """An argument the analysis cannot take; the message names it and says what was expected."""


def _check(name: str, value: float, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise StabilityError(f"{name}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise StabilityError(f"{name}: expected a finite number {'> 0' if positive else '>= 0'}, got {value!r}")
    return value


def split_delay(delay_periods: float) -> tuple[int, float]:
    """``d / T`` as ``(D, f)``: whole periods and the fraction ``delta / T`` in ``[0, 1)``."""
    delay_periods = _check("delay_periods", delay_periods)
    whole = round(delay_periods)
    if abs(delay_periods - whole) < WHOLE_PERIOD_TOLERANCE:
        return int(whole), 0.0
    whole = math.floor(delay_periods)
    return whole, delay_periods - whole


def _loop_terms(delay_periods: float, compensation: str, gain_ratio: float,
                predicted_delay_periods: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The polynomial as ``base + kT * slope`` (coefficients by power of z, lowest first)."""
    if compensation not in COMPENSATIONS:
        raise StabilityError(f"compensation: expected one of {', '.join(COMPENSATIONS)}, got {compensation!r}")
    gain_ratio = _check("gain_ratio", gain_ratio, positive=True)
    if predicted_delay_periods is not None and compensation != "predict":
        raise StabilityError("predicted_delay_periods: only a predictor assumes a delay; "
                             "give it with compensation = 'predict'")
    whole, fraction = split_delay(delay_periods)
    predicted = delay_periods if predicted_delay_periods is None else predicted_delay_periods
    whole_hat, fraction_hat = split_delay(predicted) if compensation == "predict" else (0, 0.0)
    top = max(whole, whole_hat) + 1  # the polynomial is multiplied by z^top
    base, slope = np.zeros(top + 2), np.zeros(top + 2)
    base[top + 1], base[top] = 1.0, -1.0  # (z - 1) z^top
    if compensation == "predict":
        horizon = np.zeros(top + 2)  # R_hat(z) z^top
        horizon[top - whole_hat:top] = 1.0
        horizon[top - whole_hat - 1] += fraction_hat
        slope[1:] += horizon[:-1]  # (z - 1) R_hat(z) z^top
        slope -= horizon
    slope[top - whole] += gain_ratio * (1.0 - fraction)  # gamma P(z) z^top
    slope[top - whole - 1] += gain_ratio * fraction
    return base, slope


def characteristic_polynomial(kt: float, delay_periods: float, *, compensation: str = "none",
                              gain_ratio: float = 1.0, predicted_delay_periods: float | None = None) -> np.ndarray:
    """The loop's characteristic polynomial, coefficients highest power first (``np.roots``).

    kt : the loop gain ``kT`` (dimensionless); delay_periods : the true loop delay ``d / T``;
    compensation : ``"none"`` or ``"predict"``; gain_ratio : ``gamma``, what the robots
    realise of the command; predicted_delay_periods : ``d_hat / T`` the predictor assumes
    (default: the true delay). Cancelled coefficients are exact zeros and the roots at
    ``z = 0`` are divided out, so the degree is that of the nonzero roots.
    """
    kt = _check("kt", kt)
    return _polynomial(*_loop_terms(delay_periods, compensation, gain_ratio, predicted_delay_periods), kt)


def _polynomial(base: np.ndarray, slope: np.ndarray, kt: float) -> np.ndarray:
    coefficients = base + kt * slope
    scale = np.max(np.abs(base)) + kt * np.max(np.abs(slope))
    coefficients[np.abs(coefficients) <= CANCELLATION_TOLERANCE * scale] = 0.0
    lowest = np.flatnonzero(coefficients)[0]
    return coefficients[lowest:][::-1].copy()


def spectral_radius(coefficients: np.ndarray) -> float:
    """The largest root modulus of a polynomial (highest power first); 0 for a constant."""
    roots = np.roots(coefficients)
    return float(np.max(np.abs(roots))) if roots.size else 0.0


def rate(kt: float, delay_periods: float, *, compensation: str = "none", gain_ratio: float = 1.0,
         predicted_delay_periods: float | None = None) -> float:
    """``rho``: the contraction of ``|e|`` per period (asymptotically); >= 1 is not stable."""
    return spectral_radius(characteristic_polynomial(
        kt, delay_periods, compensation=compensation, gain_ratio=gain_ratio,
        predicted_delay_periods=predicted_delay_periods))


def _unstable_on_scan(base: np.ndarray, slope: np.ndarray, kts: np.ndarray) -> np.ndarray:
    """Whether each ``kT`` of ``kts`` is unstable, from one batch of companion matrices."""
    coefficients = base[None, :] + kts[:, None] * slope[None, :]  # lowest power first
    monic = coefficients[:, :-1] / coefficients[:, -1:]
    degree = monic.shape[1]
    companion = np.zeros((kts.size, degree, degree))
    companion[:, 0, :] = -monic[:, ::-1]
    companion[:, np.arange(1, degree), np.arange(degree - 1)] = 1.0
    return np.max(np.abs(np.linalg.eigvals(companion)), axis=1) >= 1.0


def largest_stable_kt(delay_periods: float, *, compensation: str = "none", gain_ratio: float = 1.0,
                      predicted_delay_periods: float | None = None) -> float:
    """The end of the interval ``0 < kT < kT_max`` on which the loop is stable.

    Scans ``kT`` in ``KT_SCAN_STEPS`` steps for the first unstable value, then bisects on
    ``rho(kT) < 1`` to ``KT_BISECTION_TOLERANCE``, ``KT_REFINE_STEPS`` sections per round
    (one batch of eigenvalue problems rather than one at a time). ``math.inf`` if nothing up
    to the scan's end (``KT_SCAN_MAX / min(gamma, 1)``) is unstable.
    """
    base, slope = _loop_terms(delay_periods, compensation, gain_ratio, predicted_delay_periods)
    scan_end = KT_SCAN_MAX / min(gain_ratio, 1.0)
    kts = np.linspace(0.0, scan_end, KT_SCAN_STEPS + 1)[1:]
    unstable = np.flatnonzero(_unstable_on_scan(base, slope, kts))
    if unstable.size == 0:
        return math.inf
    high = float(kts[unstable[0]])
    low = float(kts[unstable[0] - 1]) if unstable[0] > 0 else 0.0
    while high - low > KT_BISECTION_TOLERANCE:  # bisection, KT_REFINE_STEPS sections at once
        inner = np.linspace(low, high, KT_REFINE_STEPS + 2)[1:-1]
        first = np.flatnonzero(_unstable_on_scan(base, slope, inner))
        index = first[0] if first.size else inner.size
        low = float(inner[index - 1]) if index > 0 else low
        high = float(inner[index]) if index < inner.size else high
    return 0.5 * (low + high)


@dataclass(frozen=True)
class StabilityVerdict:
    """Whether a loop gain survives a loop delay, and by how much (``message`` says it in one line).

    ``status`` is ``"stable"``, ``"marginal"`` (``rho`` within ``MARGINAL_TOLERANCE`` of 1) or
    ``"unstable"``. ``rate`` and ``kt_max`` are the worst over the true delays in
    ``[delay_s - delay_uncertainty_s, delay_s + delay_uncertainty_s]`` (at ``worst_delay_s``);
    with ``compensation = "predict"`` the predictor assumes ``delay_s``. Each true delay is a
    constant one: a delay that changes from sample to sample (jitter) is not covered.
    """

    stable: bool
    status: str
    rate: float
    kt: float
    kt_max: float
    delay_s: float
    period_s: float
    compensation: str
    delay_uncertainty_s: float
    worst_delay_s: float
    message: str


def true_delays_periods(delay_periods: float, uncertainty_periods: float) -> np.ndarray:
    """The true delays a verdict tries, in periods: a grid across the uncertainty interval
    (clipped at 0) with its ends and every quarter period inside."""
    low, high = max(0.0, delay_periods - uncertainty_periods), delay_periods + uncertainty_periods
    if high == low:
        return np.array([delay_periods])
    quarters = np.arange(math.ceil(4 * low), math.floor(4 * high) + 1) / 4.0
    return np.unique(np.concatenate([np.linspace(low, high, UNCERTAINTY_GRID), quarters, [delay_periods]]))


@dataclass(frozen=True)
class WorstCase:
    """The worst over the true delays of an uncertainty interval: ``rates[i]`` at ``kts[i]``
    (reached at ``rate_delays_periods[i]``) and the smallest largest-stable-``kT``."""

    kts: tuple[float, ...]
    rates: tuple[float, ...]
    rate_delays_periods: tuple[float, ...]
    kt_max: float


def worst_case(delay_periods: float, uncertainty_periods: float, kts: tuple[float, ...], *,
               compensation: str = "none", gain_ratio: float = 1.0) -> WorstCase:
    """The loop at the nominal delay ``delay_periods`` (what a predictor assumes) when the true
    delay is anywhere in ``delay_periods +- uncertainty_periods`` (clipped at 0)."""
    predicted = delay_periods if compensation == "predict" else None
    options = dict(compensation=compensation, gain_ratio=gain_ratio, predicted_delay_periods=predicted)
    rates, where, kt_max = [-1.0] * len(kts), [delay_periods] * len(kts), math.inf
    for true_delay in true_delays_periods(delay_periods, uncertainty_periods):
        for index, kt in enumerate(kts):
            here = rate(kt, true_delay, **options)
            if here > rates[index]:
                rates[index], where[index] = here, float(true_delay)
        kt_max = min(kt_max, largest_stable_kt(true_delay, **options))
    return WorstCase(kts=tuple(kts), rates=tuple(rates), rate_delays_periods=tuple(where), kt_max=kt_max)


def verdict(kt: float, delay_s: float, period_s: float, *, compensation: str = "none",
            delay_uncertainty_s: float = 0.0, gain_ratio: float = 1.0) -> StabilityVerdict:
    """The verdict on the loop gain ``kt`` (offline ``k* T``, online about 1) at the loop delay
    ``delay_s`` (s) sampled every ``period_s`` (s), with ``compensation`` ``"none"`` or
    ``"predict"`` (over ``delay_s``), when the true delay may differ from ``delay_s`` by up to
    ``delay_uncertainty_s`` (s) and the robots realise ``gain_ratio`` of the command."""
    kt = _check("kt", kt)
    period_s = _check("period_s", period_s, positive=True)
    delay_periods = _check("delay_s", delay_s) / period_s
    uncertainty_periods = _check("delay_uncertainty_s", delay_uncertainty_s) / period_s
    if compensation not in COMPENSATIONS:
        raise StabilityError(f"compensation: expected one of {', '.join(COMPENSATIONS)}, got {compensation!r}")
    worst = worst_case(delay_periods, uncertainty_periods, (kt,), compensation=compensation, gain_ratio=gain_ratio)
    worst_rate, worst_delay, worst_kt_max = worst.rates[0], worst.rate_delays_periods[0], worst.kt_max
    status = ("marginal" if abs(worst_rate - 1.0) < MARGINAL_TOLERANCE
              else "stable" if worst_rate < 1.0 else "unstable")
    result = dict(stable=status == "stable", status=status, rate=worst_rate, kt=kt, kt_max=worst_kt_max,
                  delay_s=delay_s, period_s=period_s, compensation=compensation,
                  delay_uncertainty_s=delay_uncertainty_s, worst_delay_s=worst_delay * period_s)
    return StabilityVerdict(**result, message=_message(**result))


def _message(*, status, rate, kt, kt_max, delay_s, period_s, compensation, delay_uncertainty_s,
             worst_delay_s, **_unused) -> str:
    how = "with prediction" if compensation == "predict" else "without prediction"
    where = f"d = {1e3 * delay_s:.3g} ms = {delay_s / period_s:.3g} T"
    if delay_uncertainty_s > 0:
        where += f" +- {1e3 * delay_uncertainty_s:.3g} ms (worst at {worst_delay_s / period_s:.3g} T)"
    head = f"kT = {kt:.3g}, {where}, {how}: rho = {rate:.3g} per period, largest stable kT {kt_max:.3g}"
    if status == "stable":
        return f"stable: {head}"
    fix = "use compensation = predict" if compensation == "none" else "know the delay better"
    return (f"{status.upper()}: {head}; lower the gain below {kt_max:.3g} / T, shorten the delay or {fix}")


# The rows and gains of the delay table (docs/delay.md): d / T, and kT = 0.25 (the far
# scenario's offline gain, tau_o_bar(1.98) = 0.252) and kT = 1 (the online gain near q^r).
TABLE_DELAYS_PERIODS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)
TABLE_KTS = (0.25, 1.0)
# The columns: compensation and how uncertain (in periods) the true delay is.
TABLE_LOOPS = (("none", 0.0), ("predict", 0.0), ("predict", 1.0))


def delay_table(delays_periods=TABLE_DELAYS_PERIODS, kts=TABLE_KTS, loops=TABLE_LOOPS, *,
                progress=None) -> list[dict]:
    """One row per delay: for each loop ``(compensation, uncertainty_periods)`` the largest
    stable ``kT`` and the rate at each of ``kts`` (worst over the uncertainty)."""
    rows = []
    for count, delay in enumerate(delays_periods):
        row = {"delay_periods": float(delay)}
        for compensation, uncertainty in loops:
            worst = worst_case(delay, uncertainty, tuple(kts), compensation=compensation)
            row[loop_name(compensation, uncertainty)] = {
                "kt_max": worst.kt_max, "rates": dict(zip(map(str, kts), worst.rates))}
        rows.append(row)
        if progress is not None:
            progress(count + 1, len(delays_periods))
    return rows


def loop_name(compensation: str, uncertainty_periods: float) -> str:
    """``none``, ``predict`` or ``predict+-1T`` (a predictor whose delay is off by up to 1 T)."""
    return compensation if uncertainty_periods == 0 else f"{compensation}+-{uncertainty_periods:g}T"
