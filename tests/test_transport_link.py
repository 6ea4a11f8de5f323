"""The link model: purity, statistics (tolerances stated per test), and spec errors."""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np
import pytest

from skytow.transport.link import (
    GilbertElliott,
    CLEAN_LINK,
    Draw,
    LinkConfigError,
    LinkModel,
    LinkSpec,
    stable_hash,
)

N_DRAWS = 20_000
# Binomial std of a 20% rate over 20000 draws is 0.28%; 1.5% is > 5 sigma for Bernoulli
# and leaves room for the positive correlation of Gilbert-Elliott bursts (mean length 4).
LOSS_TOLERANCE = 0.015

IMPAIRED = LinkSpec(latency_s=0.02, jitter_s=0.01, jitter_dist="normal", loss=0.2, duplicate=0.1)
BURSTY = LinkSpec(latency_s=0.02, jitter_s=0.005, loss=0.2, loss_model="gilbert-elliott", duplicate=0.05)


def draws(spec: LinkSpec, seed: int = 1, link: str = "sensor->agent-1", n: int = N_DRAWS) -> list[Draw]:
    model = LinkModel(spec, seed, link)
    return [model.draw(seq) for seq in range(n)]


def loss_runs(realisation: list[Draw]) -> list[int]:
    runs, current = [], 0
    for draw in realisation:
        if draw.lost:
            current += 1
        elif current:
            runs.append(current)
            current = 0
    return runs + ([current] if current else [])


# --------------------------------------------------------------------------- purity


def test_stable_hash_is_a_fixed_known_value():
    # BLAKE2b is the same in every process; Python's hash() of a str is salted.
    # Pinned: changing the hash would change every recorded network realisation.
    assert stable_hash("sensor->agent-1") == 17928562466061576340
    assert stable_hash("a") != stable_hash("b")


@pytest.mark.parametrize("spec", [IMPAIRED, BURSTY], ids=["bernoulli", "gilbert-elliott"])
def test_draws_are_pure_in_any_query_order_and_fresh_objects(spec):
    forward = draws(spec, n=500)
    order = list(range(500))
    random.Random(3).shuffle(order)
    shuffled_model = LinkModel(spec, 1, "sensor->agent-1")
    shuffled = {seq: shuffled_model.draw(seq) for seq in order}
    assert [shuffled[seq] for seq in range(500)] == forward
    # A fresh object asked for one late seq first agrees too.
    assert LinkModel(spec, 1, "sensor->agent-1").draw(499) == forward[499]
    assert LinkModel(spec, 1, "sensor->agent-1").draw(123) == shuffled_model.draw(123)


def test_draws_are_pure_across_processes():
    import subprocess
    import sys

    code = (
        "from skytow.transport.link import LinkModel, LinkSpec;"
        "m = LinkModel(LinkSpec(latency_s=0.02, jitter_s=0.01, jitter_dist='normal', loss=0.2, duplicate=0.1), 1, 'sensor->agent-1');"
        "print(repr([m.draw(s) for s in range(50)]))"
    )
    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True, cwd=repo)
    assert out.stdout.strip() == repr(draws(IMPAIRED, n=50))


@pytest.mark.parametrize("spec", [IMPAIRED, BURSTY], ids=["bernoulli", "gilbert-elliott"])
def test_other_seed_or_link_gives_another_realisation(spec):
    base = draws(spec, n=300)
    assert draws(spec, seed=2, n=300) != base
    assert draws(spec, link="sensor->agent-2", n=300) != base


def test_common_random_numbers_across_specs():
    # Same seed and link: more jitter delays the same messages, more loss loses a superset.
    light = draws(LinkSpec(latency_s=0.01, jitter_s=0.001, loss=0.1), n=2000)
    heavy = draws(LinkSpec(latency_s=0.01, jitter_s=0.004, loss=0.3), n=2000)
    assert {d.seq for d in light if d.lost} <= {d.seq for d in heavy if d.lost}
    for a, b in zip(light, heavy):
        if not a.lost and not b.lost:
            assert math.isclose(b.delays_s[0] - 0.01, 4 * (a.delays_s[0] - 0.01), abs_tol=1e-12)


# --------------------------------------------------------------------------- statistics


@pytest.mark.parametrize("model", ["bernoulli", "gilbert-elliott"])
def test_empirical_loss_rate_within_tolerance(model):
    realisation = draws(LinkSpec(loss=0.2, loss_model=model), seed=11)
    rate = sum(d.lost for d in realisation) / N_DRAWS
    assert abs(rate - 0.2) < LOSS_TOLERANCE


def test_explicit_gilbert_elliott_stationary_rate():
    spec = LinkSpec(
        loss_model="gilbert-elliott", ge_p_good_to_bad=0.05, ge_p_bad_to_good=0.25, ge_loss_good=0.01, ge_loss_bad=0.6
    )
    expected = spec.gilbert_elliott().stationary_loss
    assert math.isclose(expected, (0.25 * 0.01 + 0.05 * 0.6) / 0.3)
    rate = sum(d.lost for d in draws(spec, seed=5)) / N_DRAWS
    assert abs(rate - expected) < LOSS_TOLERANCE


def test_gilbert_elliott_is_burstier_than_bernoulli():
    bernoulli_runs = loss_runs(draws(LinkSpec(loss=0.2), seed=4))
    ge_runs = loss_runs(draws(LinkSpec(loss=0.2, loss_model="gilbert-elliott", ge_burst_len=4), seed=4))
    # Bernoulli runs are geometric with mean 1/(1-0.2) = 1.25; the derived chain's mean is 4.
    assert abs(np.mean(bernoulli_runs) - 1.25) < 0.1
    assert abs(np.mean(ge_runs) - 4.0) < 0.5
    assert np.mean(ge_runs) > 2 * np.mean(bernoulli_runs)


def test_duplication_rate():
    realisation = draws(LinkSpec(duplicate=0.1, latency_s=0.01), seed=8)
    rate = sum(d.duplicated for d in realisation) / N_DRAWS
    assert abs(rate - 0.1) < 0.01  # binomial std 0.21%
    assert all(len(d.delays_s) in (1, 2) and not d.lost for d in realisation)


def test_lost_draw_has_no_copies():
    realisation = draws(LinkSpec(loss=0.5, duplicate=1.0), n=200)
    assert all((d.delays_s == ()) if d.lost else len(d.delays_s) == 2 for d in realisation)


def delays(spec: LinkSpec) -> np.ndarray:
    return np.array([d.delays_s[0] for d in draws(spec, seed=9)])


def test_uniform_jitter_mean_and_bounds():
    sample = delays(LinkSpec(latency_s=0.05, jitter_s=0.02, jitter_dist="uniform"))
    assert sample.min() >= 0.03 and sample.max() <= 0.07
    assert abs(sample.mean() - 0.05) < 3e-4  # std of the mean: 0.02/sqrt(3)/sqrt(20000) = 8e-5
    assert abs(sample.std() - 0.02 / math.sqrt(3)) < 3e-4


def test_uniform_jitter_clips_at_zero():
    sample = delays(LinkSpec(latency_s=0.01, jitter_s=0.02, jitter_dist="uniform"))
    assert sample.min() == 0.0
    assert abs((sample == 0.0).mean() - 0.25) < 0.015  # P(X < -0.01) = 1/4


def test_normal_jitter_mean_and_std():
    sample = delays(LinkSpec(latency_s=0.1, jitter_s=0.01, jitter_dist="normal"))
    assert sample.min() >= 0.0
    assert abs(sample.mean() - 0.1) < 3e-4  # std of the mean: 7e-5
    assert abs(sample.std() - 0.01) < 3e-4


def test_exponential_jitter_only_adds():
    sample = delays(LinkSpec(latency_s=0.02, jitter_s=0.01, jitter_dist="exponential"))
    assert sample.min() >= 0.02
    assert abs(sample.mean() - 0.03) < 3e-4  # std of the mean: 7e-5


def test_clean_link_is_perfect():
    model = LinkModel.clean()
    assert model.spec is CLEAN_LINK and CLEAN_LINK.is_clean
    assert all(model.draw(seq) == Draw(seq, False, (0.0,)) for seq in range(100))
    assert LinkModel(LinkSpec(latency_s=0.003), 0, "x").delivery_times_s(4, 1.0) == (1.003,)


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("values", "pattern"),
    [
        ({"latency_s": -0.1}, r"LinkSpec\.latency_s: expected a finite number >= 0, got -0\.1"),
        ({"jitter_s": math.nan}, r"LinkSpec\.jitter_s: expected a finite number >= 0, got nan"),
        ({"jitter_dist": "pareto"}, r"LinkSpec\.jitter_dist: expected one of \('uniform', 'normal', 'exponential'\), got 'pareto'"),
        ({"loss": 1.5}, r"LinkSpec\.loss: expected a probability in \[0, 1\], got 1\.5"),
        ({"duplicate": -0.1}, r"LinkSpec\.duplicate: expected a probability in \[0, 1\]"),
        ({"loss_model": "markov"}, r"LinkSpec\.loss_model: expected one of \('bernoulli', 'gilbert-elliott'\)"),
        ({"ge_burst_len": 0.5}, r"LinkSpec\.ge_burst_len: expected a number of messages >= 1, got 0\.5"),
        ({"ge_p_good_to_bad": 0.1}, r"ge_\* parameters given with loss_model='bernoulli'"),
        (
            {"loss_model": "gilbert-elliott", "ge_p_good_to_bad": 0.1},
            r"needs both ge_p_good_to_bad and ge_p_bad_to_good",
        ),
        (
            {"loss_model": "gilbert-elliott", "loss": 0.1, "ge_p_good_to_bad": 0.1, "ge_p_bad_to_good": 0.2},
            r"give either loss \(got 0\.1\) with ge_burst_len, or the explicit ge_\* parameters, not both",
        ),
        (
            {"loss_model": "gilbert-elliott", "loss": 0.9},
            r"loss=0\.9 is unreachable with ge_burst_len=4\.0 \(at most 0\.8\); raise ge_burst_len",
        ),
        ({"loss_model": "gilbert-elliott", "ge_p_good_to_bad": 0.1, "ge_p_bad_to_good": 2.0}, r"ge_p_bad_to_good: expected a probability"),
    ],
)
def test_bad_specs_raise_clear_errors(values, pattern):
    with pytest.raises(LinkConfigError, match=pattern):
        LinkSpec(**values)


def test_from_mapping_names_unknown_keys():
    assert LinkSpec.from_mapping({"loss": 0.1}) == LinkSpec(loss=0.1)
    with pytest.raises(LinkConfigError, match=r"unknown keys \['latency_ms'\]; known keys are \['latency_s'"):
        LinkSpec.from_mapping({"latency_ms": 5})


def test_bad_model_arguments():
    with pytest.raises(LinkConfigError, match=r"LinkModel\.seed: expected an int >= 0, got -1"):
        LinkModel(CLEAN_LINK, -1, "x")
    with pytest.raises(LinkConfigError, match=r"LinkModel\.link: expected a non-empty link name"):
        LinkModel(CLEAN_LINK, 0, "")
    with pytest.raises(ValueError, match=r"LinkModel\.draw: expected seq an int >= 0, got -3"):
        LinkModel(IMPAIRED, 0, "x").draw(-3)


# --------------------------------------------------------------------------- Gilbert-Elliott by hand
def test_explicit_gilbert_elliott_state_loss_rates_default_to_zero_and_one():
    chain = LinkSpec(loss_model="gilbert-elliott", ge_p_good_to_bad=0.1, ge_p_bad_to_good=0.3).gilbert_elliott()
    assert chain == GilbertElliott(0.1, 0.3, 0.0, 1.0)
    assert chain.stationary_loss == pytest.approx(0.1 / 0.4)  # p / (p + r)


def test_explicit_gilbert_elliott_needs_both_transition_probabilities():
    with pytest.raises(LinkConfigError) as caught:
        LinkSpec(loss_model="gilbert-elliott", ge_p_good_to_bad=0.1)
    assert str(caught.value) == "LinkSpec: explicit Gilbert-Elliott needs both ge_p_good_to_bad and ge_p_bad_to_good"


def test_derived_gilbert_elliott_by_hand():
    """loss 0.2, bursts of 4: r = 1/4, p = 0.2 r / 0.8 = 0.0625, loss 0 in Good and 1 in Bad."""
    assert LinkSpec(loss=0.2, loss_model="gilbert-elliott").gilbert_elliott() == GilbertElliott(0.0625, 0.25, 0.0, 1.0)


def test_gilbert_elliott_at_loss_one_loses_everything():
    spec = LinkSpec(loss=1.0, loss_model="gilbert-elliott")
    assert spec.gilbert_elliott() == GilbertElliott(1.0, 0.0, 0.0, 1.0)
    assert all(d.lost and d.channel_bad for d in draws(spec, n=500))


def test_gilbert_elliott_reach_boundary():
    """Bursts of 1 reach at most loss B / (B + 1) = 0.5, where p = 1 exactly; beyond, an error."""
    assert LinkSpec(loss=0.5, loss_model="gilbert-elliott", ge_burst_len=1.0).gilbert_elliott().p_good_to_bad == 1.0
    with pytest.raises(LinkConfigError, match=r"loss=0\.6 is unreachable with ge_burst_len=1\.0 \(at most 0\.5\)"):
        LinkSpec(loss=0.6, loss_model="gilbert-elliott", ge_burst_len=1.0)


def test_a_bernoulli_link_is_never_in_the_bad_state():
    assert all(d.channel_bad is False for d in draws(LinkSpec(loss=0.5), n=500))


def test_the_first_channel_state_is_drawn_from_the_stationary_distribution():
    """p = 0.3, r = 0.1: the chain is Bad a fraction p / (p + r) = 0.75 of the time, and so is
    the state at seq 0 over 2000 links (binomial std 0.0097; 5 sigma is 0.05)."""
    spec = LinkSpec(loss_model="gilbert-elliott", ge_p_good_to_bad=0.3, ge_p_bad_to_good=0.1)
    first = [LinkModel(spec, 5, f"link-{i}").channel_bad(0) for i in range(2000)]
    assert abs(np.mean(first) - 0.75) < 0.05


def test_a_jitter_of_one_second_is_a_jitter_like_any_other():
    delays_s = np.array([d.delays_s[0] for d in draws(LinkSpec(latency_s=2.0, jitter_s=1.0), n=2000)])
    assert 1.0 <= delays_s.min() < 1.1 and 2.9 < delays_s.max() <= 3.0
    assert abs(delays_s.mean() - 2.0) < 0.05


def test_every_draw_carries_its_seq_and_the_channel_state_it_was_sent_in():
    spec = LinkSpec(loss_model="gilbert-elliott", ge_p_good_to_bad=0.2, ge_p_bad_to_good=0.2, ge_loss_bad=0.5)
    model = LinkModel(spec, 3, "measurement")
    realisation = [model.draw(seq) for seq in range(400)]
    assert [d.seq for d in realisation] == list(range(400))
    assert [d.channel_bad for d in realisation] == [model.channel_bad(seq) for seq in range(400)]
    bad_delivered = [d for d in realisation if d.channel_bad and not d.lost]
    assert bad_delivered and all(d.channel_bad is True for d in realisation if d.channel_bad)
    assert model.link == "measurement" and model.seed == 3 and model.spec == spec


@pytest.mark.parametrize("make", [
    lambda: LinkSpec(loss=True), lambda: LinkSpec(duplicate=True), lambda: LinkSpec(latency_s=True),
    lambda: LinkSpec(ge_burst_len=True), lambda: LinkModel(LinkSpec(), True, "m"),
    lambda: LinkModel(LinkSpec(), 0, "m").draw(True),
])
def test_a_bool_is_not_a_number_here(make):
    with pytest.raises((LinkConfigError, ValueError), match="True"):
        make()


def test_the_wording_of_two_more_spec_errors():
    with pytest.raises(LinkConfigError) as caught:
        LinkModel({"loss": 0.1}, 0, "m")
    assert str(caught.value) == "LinkModel.spec: expected a LinkSpec, got dict"
    with pytest.raises(LinkConfigError) as caught:
        LinkSpec(ge_p_good_to_bad=0.1)
    assert str(caught.value) == ("LinkSpec: ge_* parameters given with loss_model='bernoulli'; "
                                 "set loss_model='gilbert-elliott' or drop them")
