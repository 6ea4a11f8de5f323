"""The loop under a delay (agents/stability.py): known answers, closed forms against the
search on the polynomial, and the rate against an independent simulation of the recursion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from skytow.agents import stability
from skytow.agents.stability import (StabilityError, characteristic_polynomial, delay_table, largest_stable_kt, rate,
                              verdict)

# The delay table of the design notes (docs/delay.md) as printed there: d/T, largest stable
# kT, rho at kT = 0.25, rho at kT = 1. Each value must agree to half a unit of its last printed
# digit; the whole numbers (2, 4, 0) are exact values of the closed forms and get 1e-9.
PRINTED_TABLE = [
    ("0", "2", "0.75", "0"), ("0.25", "4", "0.73", "0.50"), ("0.5", "2", "0.70", "0.71"),
    ("0.75", "1.33", "0.65", "0.87"), ("1", "1.0", "0.50", "1.00"), ("1.5", "0.83", "0.68", "1.07"),
    ("2", "0.618", "0.77", "1.15"), ("3", "0.445", "0.89", "1.18"), ("4", "0.347", "0.95", "1.19"),
    ("5", "0.285", "0.983", "1.18"), ("6", "0.241", "1.004", "1.17"), ("8", "0.185", "1.026", "1.16"),
    ("10", "0.149", "1.036", "1.14"),
]


def printed_tolerance(text: str) -> float:
    decimals = len(text.split(".")[1]) if "." in text else None
    return 1e-9 if decimals is None else 0.5 * 10.0 ** -decimals + 1e-12


def assert_printed(value: float, text: str) -> None:
    assert abs(value - float(text)) <= printed_tolerance(text), (value, text)


# -- an independent simulation of the scalar loop ------------------------------------------
def overlap(a: tuple[float, float], b: tuple[float, float]) -> float:
    return max(0.0, min(a[1], b[1]) - max(a[0], b[0]))


def simulate_loop(kt: float, delay_periods: float, steps: int, *, predicted_delay_periods: float | None = None,
                  gain_ratio: float = 1.0, seed: int = 0) -> np.ndarray:
    """``log |e_h|`` of the scalar loop, h = 0..steps, in periods (T = 1), from the time
    domain: the command of sample j, ``v_j = kT * (the error the law used)``, is in force on
    ``[j + d, j + d + 1)`` and the robots realise ``gamma v_j``; a predictor (if
    ``predicted_delay_periods`` is given) subtracts from ``e_h`` the commands it believes in
    force over ``[h, h + d_hat)``. Random past commands and ``e_0`` excite every mode; the
    state is rescaled as it goes (decays of 0.5 per step underflow within 1100 steps)."""
    rng = np.random.default_rng(seed)
    past = int(math.ceil(max(delay_periods, predicted_delay_periods or 0.0))) + 2
    commands = {j: rng.normal() for j in range(-past, 0)}
    error, log_scale, log_error = rng.normal(), 0.0, []
    for h in range(steps + 1):
        log_error.append(math.log(abs(error)) + log_scale if error != 0 else -math.inf)
        used = error
        if predicted_delay_periods is not None:
            horizon = (h, h + predicted_delay_periods)
            used -= sum(v * overlap((j + predicted_delay_periods, j + predicted_delay_periods + 1), horizon)
                        for j, v in commands.items())
        commands[h] = kt * used
        error -= gain_ratio * sum(v * overlap((j + delay_periods, j + delay_periods + 1), (h, h + 1))
                                  for j, v in commands.items())
        commands = {j: v for j, v in commands.items() if j >= h - past}
        size = max(abs(error), *(abs(v) for v in commands.values()))
        if size > 0 and not 1e-100 < size < 1e100:
            error, log_scale = error / size, log_scale + math.log(size)
            commands = {j: v / size for j, v in commands.items()}
    return np.array(log_error)


def fitted_rate(log_error: np.ndarray, window: int = 25) -> float:
    """The decay per step: a least-squares line through the windowed maxima of ``log |e|``
    over the second half (the maxima smooth out the oscillation of complex roots)."""
    tail = log_error[len(log_error) // 2:]
    maxima = np.array([tail[i:i + window].max() for i in range(0, len(tail) - window + 1, window)])
    centres = np.arange(len(maxima)) * window
    return float(math.exp(np.polyfit(centres, maxima, 1)[0]))


# -- the printed table -------------------------------------------------------------------------
@pytest.mark.parametrize("row", PRINTED_TABLE, ids=[row[0] for row in PRINTED_TABLE])
def test_printed_delay_table_reproduced(row):
    delay, kt_max, rho_quarter, rho_one = row
    d = float(delay)
    assert_printed(largest_stable_kt(d), kt_max)
    assert_printed(rate(0.25, d), rho_quarter)
    assert_printed(rate(1.0, d), rho_one)


def test_delay_table_rows_are_the_functions():
    rows = delay_table((0.5, 2.0), (0.25, 1.0), (("none", 0.0), ("predict", 0.0)))
    assert [row["delay_periods"] for row in rows] == [0.5, 2.0]
    assert rows[1]["none"]["kt_max"] == pytest.approx(0.6180339887, abs=1e-9)
    assert rows[1]["none"]["rates"]["1.0"] == pytest.approx(rate(1.0, 2.0), abs=1e-15)
    assert rows[1]["predict"]["rates"] == {"0.25": pytest.approx(0.75, abs=1e-12), "1.0": pytest.approx(0.0, abs=1e-12)}


def test_offline_quarter_gain_unstable_from_5_8_periods():
    assert rate(0.25, 5.75) < 1.0 < rate(0.25, 5.85)


def test_online_rate_is_root_of_delay_below_one_period():
    for fraction in np.linspace(0.02, 0.98, 25):
        assert rate(1.0, fraction) == pytest.approx(math.sqrt(fraction), abs=1e-12)


# -- closed forms against the search on the polynomial -----------------------------------------
@pytest.mark.parametrize("whole", range(0, 13))
def test_largest_stable_kt_whole_periods_closed_form(whole):
    expected = 2.0 * math.sin(math.pi / (2.0 * (2 * whole + 1)))
    assert largest_stable_kt(whole) == pytest.approx(expected, abs=1e-9)


def test_largest_stable_kt_below_one_period_closed_form():
    # Jury on z^2 - (1 - a(1 - f)) z + a f: |a f| < 1 and P(-1) = 2 - a (1 - 2f) > 0.
    for fraction in np.linspace(0.01, 0.99, 99):
        expected = min(2.0 / (1.0 - 2.0 * fraction) if fraction < 0.5 else math.inf, 1.0 / fraction)
        assert largest_stable_kt(fraction) == pytest.approx(expected, abs=1e-9), fraction


def test_design_notes_form_between_quarter_and_half_period_overstates_the_limit():
    # The notes give kT < 2 / (1 - 2 delta/T) on the whole of 0 < d < T/2; above T/4 the
    # constant term a f reaches 1 first: at d = 0.4 T, kT = 3 < 10 is already unstable.
    assert 2.0 / (1.0 - 2.0 * 0.4) == pytest.approx(10.0)
    assert rate(3.0, 0.4) == pytest.approx(math.sqrt(1.2), abs=1e-12)
    assert largest_stable_kt(0.4) == pytest.approx(2.5, abs=1e-9)


def test_fractional_delay_polynomial_is_the_recursion():
    # e_{h+1} = e_h - a (1 - f) e_{h-D} - a f e_{h-D-1}, D = 3, f = 0.7, a = 0.2.
    np.testing.assert_allclose(characteristic_polynomial(0.2, 3.7), [1, -1, 0, 0, 0.2 * 0.3, 0.2 * 0.7], atol=1e-15)


# -- prediction ------------------------------------------------------------------------------
@pytest.mark.parametrize("delay", [0.0, 0.3, 1.0, 2.0, 3.7, 5.0, 8.0, 10.0])
def test_exact_prediction_rate_is_one_minus_kt_whatever_the_delay(delay):
    for kt in (0.1, 0.25, 0.5, 1.0, 1.5, 1.9):
        assert rate(kt, delay, compensation="predict") == pytest.approx(abs(1.0 - kt), abs=1e-9)
    assert largest_stable_kt(delay, compensation="predict") == pytest.approx(2.0, abs=1e-9)
    np.testing.assert_allclose(characteristic_polynomial(0.25, delay, compensation="predict"), [1.0, -0.75])


@pytest.mark.parametrize("whole", [1, 2])
def test_gain_mismatch_rates_of_the_notes(whole):
    expected = {1: "0.447", 2: "0.585"}[whole]
    assert_printed(rate(1.0, whole, compensation="predict", gain_ratio=1.2), expected)
    assert rate(1.0, whole, compensation="predict", gain_ratio=1.2) == pytest.approx(0.2 ** (1 / (whole + 1)), abs=1e-12)


@pytest.mark.parametrize("whole,kt,gamma", [(1, 0.5, 0.8), (2, 1.0, 1.2), (3, 0.3, 1.5), (5, 0.7, 0.6)])
def test_gain_mismatch_polynomial_of_the_notes(whole, kt, gamma):
    # z^{D+1} - (1 - kT) z^D + (gamma - 1) kT = 0
    expected = np.zeros(whole + 2)
    expected[0], expected[1], expected[-1] = 1.0, -(1.0 - kt), (gamma - 1.0) * kt
    np.testing.assert_allclose(characteristic_polynomial(kt, whole, compensation="predict", gain_ratio=gamma),
                               expected, atol=1e-15)
    for gamma_ok in (0.2, 1.0, 1.9):
        assert rate(1.0, whole, compensation="predict", gain_ratio=gamma_ok) < 1.0
    assert rate(1.0, whole, compensation="predict", gain_ratio=2.1) > 1.0


@pytest.mark.parametrize("whole,whole_hat", [(2, 1), (1, 2), (3, 1), (0, 2), (4, 5)])
def test_delay_mismatch_polynomial_as_documented(whole, whole_hat):
    # z^{M+1} - (1 - a) z^M - a z^{M - D_hat} + gamma a z^{M - D}, M = max(D, D_hat)
    a, gamma = 0.4, 1.1
    top = max(whole, whole_hat)
    by_power = np.zeros(top + 2)
    by_power[top + 1] += 1.0
    by_power[top] -= 1.0 - a
    by_power[top - whole_hat] -= a
    by_power[top - whole] += gamma * a
    expected = np.trim_zeros(by_power[::-1], "b")
    got = characteristic_polynomial(a, whole, compensation="predict", gain_ratio=gamma,
                                    predicted_delay_periods=whole_hat)
    np.testing.assert_allclose(got, expected, atol=1e-15)


def test_delay_mismatch_numbers_of_the_notes():
    quarter = rate(0.25, 2, compensation="predict", predicted_delay_periods=1)
    assert quarter == pytest.approx(0.677, abs=0.02)  # the notes' oracle and tolerance
    assert_printed(quarter, "0.677")
    dead_beat = rate(1.0, 2, compensation="predict", predicted_delay_periods=1)
    assert dead_beat == pytest.approx(1.3247179572, abs=1e-9)  # z^3 - z + 1: the plastic number
    assert_printed(dead_beat, "1.32")
    # "threshold kT about 0.67": exactly 2/3 here (the root -1 of z^3 - (1 - a) z^2 - a z + a)
    assert largest_stable_kt(2, compensation="predict", predicted_delay_periods=1) == pytest.approx(2 / 3, abs=1e-9)


def test_oracle_offline_quarter_gain_with_and_without_prediction():
    for delay in (1, 2, 5, 8):
        assert rate(0.25, delay, compensation="predict") == pytest.approx(0.75, abs=0.01)
    without = {delay: rate(0.25, delay) for delay in (1, 2, 5, 8)}
    assert without[1] == pytest.approx(0.50, abs=0.01)
    assert without[2] == pytest.approx(0.772, abs=0.01)
    assert without[5] == pytest.approx(0.983, abs=0.01)
    assert without[8] > 1.0


# -- against the independent simulation ------------------------------------------------------
SIMULATED = [
    # kT, d/T, d_hat/T (None: no prediction), gamma
    (0.25, 1.5, None, 1.0), (1.0, 0.5, None, 1.0), (0.25, 2.0, None, 1.0), (1.0, 2.0, None, 1.0),
    (0.25, 3.7, None, 1.0), (0.6, 0.3, None, 1.0), (0.25, 8.0, None, 1.0), (0.25, 1.0, None, 1.0),
    (0.25, 2.0, 2.0, 1.0), (0.5, 3.7, 3.7, 1.0), (1.0, 2.0, 2.0, 1.2), (1.0, 1.0, 1.0, 1.2),
    (0.25, 2.0, 1.0, 1.0), (1.0, 2.0, 1.0, 1.0), (0.5, 2.5, 3.2, 1.0), (0.25, 1.5, 2.5, 0.9),
    (0.8, 0.6, 1.4, 1.0),
]


@pytest.mark.parametrize("kt,delay,delay_hat,gamma", SIMULATED)
def test_rate_matches_simulated_recursion(kt, delay, delay_hat, gamma):
    compensation = "none" if delay_hat is None else "predict"
    expected = rate(kt, delay, compensation=compensation, gain_ratio=gamma, predicted_delay_periods=delay_hat)
    fitted = fitted_rate(simulate_loop(kt, delay, 3000, predicted_delay_periods=delay_hat, gain_ratio=gamma))
    # A double root (d = T, kT = 0.25: (z - 0.5)^2) biases the fit by about 1/h = 5e-4.
    assert fitted == pytest.approx(expected, rel=2e-3), (fitted, expected)


def test_online_two_periods_diverges_without_and_settles_with_prediction():
    without = simulate_loop(1.0, 2.0, 200)
    assert fitted_rate(without) == pytest.approx(1.151, abs=0.005)  # about 1.15 per step
    with_prediction = simulate_loop(1.0, 2.0, 10, predicted_delay_periods=2.0)
    assert np.all(with_prediction[6:] < math.log(1e-10))  # |e_h| < 1e-10 within 6 samples


# -- the verdict -------------------------------------------------------------------------------
def test_verdict_stable_offline_far_scenario():
    result = verdict(0.252164, 0.0, 0.01)
    assert (result.stable, result.status) == (True, "stable")
    assert result.rate == pytest.approx(1 - 0.252164, abs=1e-12)
    assert result.kt_max == pytest.approx(2.0, abs=1e-9)
    assert result.message.startswith("stable: kT = 0.252, d = 0 ms = 0 T, without prediction: rho = 0.748")


def test_verdict_online_two_periods():
    without = verdict(1.0, 0.02, 0.01)
    assert (without.stable, without.status) == (False, "unstable")
    assert without.rate == pytest.approx(1.151, abs=1e-3) and without.kt_max == pytest.approx(0.618034, abs=1e-6)
    assert without.message.startswith("UNSTABLE: kT = 1, d = 20 ms = 2 T, without prediction")
    assert "lower the gain below 0.618 / T" in without.message and "compensation = predict" in without.message
    predicted = verdict(1.0, 0.02, 0.01, compensation="predict")
    assert predicted.stable and predicted.rate == pytest.approx(0.0, abs=1e-9)


def test_verdict_marginal_at_one_period():
    result = verdict(1.0, 0.01, 0.01)
    assert (result.stable, result.status) == (False, "marginal")
    assert result.message.startswith("MARGINAL:")


def test_verdict_uncertain_delay_takes_the_worst_case():
    exact = verdict(1.0, 0.02, 0.01, compensation="predict")
    uncertain = verdict(1.0, 0.02, 0.01, compensation="predict", delay_uncertainty_s=0.01)
    assert exact.stable and not uncertain.stable
    grid = stability.true_delays_periods(2.0, 1.0)
    assert grid[0] == 1.0 and grid[-1] == 3.0 and {1.25, 1.5, 2.0, 2.75} <= set(grid.tolist())
    worst = max(rate(1.0, d, compensation="predict", predicted_delay_periods=2.0) for d in grid)
    assert uncertain.rate == worst and uncertain.worst_delay_s == pytest.approx(0.01)
    assert "+- 10 ms (worst at 1 T)" in uncertain.message
    # a cautious gain survives a period of uncertainty (the notes: cap kT at 0.5)
    assert verdict(0.5, 0.02, 0.01, compensation="predict", delay_uncertainty_s=0.01).stable


@pytest.mark.parametrize("call,match", [
    (lambda: verdict(float("nan"), 0.0, 0.01), r"kt: expected a finite number >= 0, got nan"),
    (lambda: verdict(1.0, -0.01, 0.01), r"delay_s: expected a finite number >= 0, got -0.01"),
    (lambda: verdict(1.0, 0.0, 0.0), r"period_s: expected a finite number > 0, got 0.0"),
    (lambda: verdict(1.0, 0.0, 0.01, compensation="smith"), r"compensation: expected one of none, predict, got 'smith'"),
    (lambda: verdict(1.0, 0.0, 0.01, delay_uncertainty_s=math.inf), r"delay_uncertainty_s: expected a finite"),
    (lambda: verdict("1", 0.0, 0.01), r"kt: expected a number, got '1'"),
    (lambda: rate(1.0, 2.0, predicted_delay_periods=1.0), r"predicted_delay_periods: only a predictor"),
    (lambda: rate(1.0, 2.0, compensation="predict", gain_ratio=0.0), r"gain_ratio: expected a finite number > 0"),
])
def test_bad_arguments_name_the_parameter(call, match):
    with pytest.raises(StabilityError, match=match):
        call()
    assert issubclass(StabilityError, ValueError)


def test_compensations_are_the_runtimes():
    from skytow.agents.predict import COMPENSATIONS

    assert stability.COMPENSATIONS is COMPENSATIONS
