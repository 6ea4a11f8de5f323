"""The wireless-link model, applied by the transport layer at the sender.

A :class:`LinkModel` decides, for each message ``seq`` sent on a named link, whether it is
lost and, if not, the delay of each delivered copy (two copies when duplicated). The sender
stamps ``deliver_s = t_s + delay_s`` into each copy (see :mod:`transport.codec`); Zenoh then
carries every copy reliably. Zenoh's own drops never stand in for this model.

Purity
------
Every draw is a pure function of ``(seed, link, seq)``: the random numbers for ``seq`` come
from ``np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, stable_hash(link),
seq, purpose])))``, where ``stable_hash`` is BLAKE2b (Python's ``hash`` is salted per process)
and ``purpose`` separates the message draws from the Gilbert-Elliott channel-state draws.
Each message uses four uniforms, always all drawn, in this order: loss, duplication, delay
of copy 1, delay of copy 2. Delays are inverse-CDF transforms of their uniforms, so two
specs with the same seed share one realisation (common random numbers): a link with more
jitter delays the *same* messages more, and a lossier Bernoulli link loses a superset of
the messages the less lossy one loses.

Delay semantics
---------------
``delay_s = max(0, latency_s + X)`` with X by ``jitter_dist``:

- ``"uniform"``: X uniform on ``[-jitter_s, +jitter_s]``;
- ``"normal"``: X normal with mean 0 and standard deviation ``jitter_s``;
- ``"exponential"``: X exponential with mean ``jitter_s`` (always >= 0, only adds).

The clip at 0 only acts when ``jitter_s`` exceeds ``latency_s`` (uniform) or in the normal
tail; it then raises the mean delay slightly above ``latency_s``. Each copy of a duplicated
message draws its own delay, so the copies may arrive in either order. Jitter reorders
messages; the receiver's :class:`transport.receipt.SequenceFilter` then drops the late ones.

Loss models
-----------
- ``"bernoulli"``: each message is lost independently with probability ``loss``.
- ``"gilbert-elliott"``: a two-state Markov chain over ``seq`` (Good, Bad). From Good the
  chain moves to Bad with ``ge_p_good_to_bad`` (p), from Bad back to Good with
  ``ge_p_bad_to_good`` (r); a message is lost with ``ge_loss_good`` in Good and
  ``ge_loss_bad`` in Bad. The stationary loss rate is
  ``(r * ge_loss_good + p * ge_loss_bad) / (p + r)``. The state at seq 0 is drawn from the
  stationary distribution, and each later state from the previous one, with one pure
  uniform per seq: so ``state(seq)`` is itself a pure function of ``(seed, link, seq)``.

  Given only ``loss`` (the simple Gilbert model, ``ge_loss_good = 0``,
  ``ge_loss_bad = 1``), the parameters are derived from ``loss`` and the mean loss-burst
  length ``ge_burst_len`` (B, messages, >= 1):  ``r = 1 / B``,
  ``p = loss * r / (1 - loss)``, so the stationary loss rate is ``p / (p + r) = loss`` and
  bursts of losses last ``1 / r = B`` messages on average. It needs ``p <= 1``, i.e.
  ``loss <= B / (B + 1)``.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from statistics import NormalDist

JITTER_DISTRIBUTIONS = ("uniform", "normal", "exponential")
LOSS_MODELS = ("bernoulli", "gilbert-elliott")
DEFAULT_GE_BURST_LEN = 4.0

# Second-to-last SeedSequence word: which family of draws a generator serves.
_PURPOSE_MESSAGE = 0
_PURPOSE_CHANNEL_STATE = 1
# Uniforms per message: loss, duplicate, delay of copy 1, delay of copy 2.
_UNIFORMS_PER_MESSAGE = 4
# Keeps the inverse normal CDF finite for a uniform of exactly 0.
_SMALLEST_UNIFORM = 1e-300
# The inverse normal CDF from the standard library: scipy's costs node processes a second of
# start-up for one function.
_STANDARD_NORMAL = NormalDist()


class LinkConfigError(ValueError):
    """A link specification is invalid; the message names the field and the fix."""


def stable_hash(link: str) -> int:
    """A 64-bit hash of a link name that is the same in every process and run."""
    return int.from_bytes(hashlib.blake2b(link.encode("utf-8"), digest_size=8).digest(), "little")


def _check_probability(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise LinkConfigError(f"LinkSpec.{name}: expected a probability in [0, 1], got {value!r}")


def _check_nonnegative(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
        raise LinkConfigError(f"LinkSpec.{name}: expected a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class GilbertElliott:
    """Resolved Gilbert-Elliott parameters (probabilities per message)."""

    p_good_to_bad: float
    p_bad_to_good: float
    loss_good: float
    loss_bad: float

    @property
    def stationary_bad(self) -> float:
        """Long-run fraction of messages sent in the Bad state."""
        total = self.p_good_to_bad + self.p_bad_to_good
        return 0.5 if total == 0.0 else self.p_good_to_bad / total

    @property
    def stationary_loss(self) -> float:
        bad = self.stationary_bad
        return (1.0 - bad) * self.loss_good + bad * self.loss_bad


@dataclass(frozen=True)
class LinkSpec:
    """One link's impairments. The default is the perfect link (no delay, loss or copies).

    Parameters
    ----------
    latency_s : float
        Fixed part of the delay, s, >= 0.
    jitter_s : float
        Scale of the random part, s, >= 0 (see the module docstring per distribution).
    jitter_dist : str
        One of :data:`JITTER_DISTRIBUTIONS`.
    loss : float
        Loss probability (bernoulli) or stationary loss rate (gilbert-elliott from ``loss``).
    loss_model : str
        One of :data:`LOSS_MODELS`.
    ge_p_good_to_bad, ge_p_bad_to_good, ge_loss_good, ge_loss_bad : float or None
        Explicit Gilbert-Elliott parameters; give the two transition probabilities (the
        state loss rates default to 0 and 1) and leave ``loss`` at 0, or give none of them.
    ge_burst_len : float
        Mean loss-burst length, messages, >= 1; used to derive the chain from ``loss``.
    duplicate : float
        Probability that a delivered message arrives twice.
    """

    latency_s: float = 0.0
    jitter_s: float = 0.0
    jitter_dist: str = "uniform"
    loss: float = 0.0
    loss_model: str = "bernoulli"
    ge_p_good_to_bad: float | None = None
    ge_p_bad_to_good: float | None = None
    ge_loss_good: float | None = None
    ge_loss_bad: float | None = None
    ge_burst_len: float = DEFAULT_GE_BURST_LEN
    duplicate: float = 0.0

    def __post_init__(self) -> None:
        _check_nonnegative("latency_s", self.latency_s)
        _check_nonnegative("jitter_s", self.jitter_s)
        if self.jitter_dist not in JITTER_DISTRIBUTIONS:
            raise LinkConfigError(f"LinkSpec.jitter_dist: expected one of {JITTER_DISTRIBUTIONS}, got {self.jitter_dist!r}")
        if self.loss_model not in LOSS_MODELS:
            raise LinkConfigError(f"LinkSpec.loss_model: expected one of {LOSS_MODELS}, got {self.loss_model!r}")
        _check_probability("loss", self.loss)
        _check_probability("duplicate", self.duplicate)
        for name in ("ge_p_good_to_bad", "ge_p_bad_to_good", "ge_loss_good", "ge_loss_bad"):
            if getattr(self, name) is not None:
                _check_probability(name, getattr(self, name))
        if isinstance(self.ge_burst_len, bool) or not isinstance(self.ge_burst_len, (int, float)) or not (
            math.isfinite(self.ge_burst_len) and self.ge_burst_len >= 1.0
        ):
            raise LinkConfigError(f"LinkSpec.ge_burst_len: expected a number of messages >= 1, got {self.ge_burst_len!r}")
        if self.loss_model == "gilbert-elliott":
            self.gilbert_elliott()  # raises for inconsistent parameters
        elif self._explicit_ge_given():
            raise LinkConfigError(
                "LinkSpec: ge_* parameters given with loss_model='bernoulli'; set loss_model='gilbert-elliott' or drop them"
            )

    def _explicit_ge_given(self) -> bool:
        explicit = (self.ge_p_good_to_bad, self.ge_p_bad_to_good, self.ge_loss_good, self.ge_loss_bad)
        return any(value is not None for value in explicit)

    def gilbert_elliott(self) -> GilbertElliott:
        """The resolved chain (explicit parameters, or derived from ``loss`` and ``ge_burst_len``)."""
        if self._explicit_ge_given():
            if self.ge_p_good_to_bad is None or self.ge_p_bad_to_good is None:
                raise LinkConfigError(
                    "LinkSpec: explicit Gilbert-Elliott needs both ge_p_good_to_bad and ge_p_bad_to_good"
                )
            if self.loss != 0.0:
                raise LinkConfigError(
                    f"LinkSpec: give either loss (got {self.loss}) with ge_burst_len, or the explicit ge_* parameters, not both"
                )
            loss_good = 0.0 if self.ge_loss_good is None else self.ge_loss_good
            loss_bad = 1.0 if self.ge_loss_bad is None else self.ge_loss_bad
            return GilbertElliott(self.ge_p_good_to_bad, self.ge_p_bad_to_good, loss_good, loss_bad)
        return self._derived_gilbert_elliott()

    def _derived_gilbert_elliott(self) -> GilbertElliott:
        if self.loss == 1.0:
            return GilbertElliott(1.0, 0.0, 0.0, 1.0)
        p_bad_to_good = 1.0 / self.ge_burst_len
        p_good_to_bad = self.loss * p_bad_to_good / (1.0 - self.loss)
        if p_good_to_bad > 1.0:
            most = self.ge_burst_len / (self.ge_burst_len + 1.0)
            raise LinkConfigError(
                f"LinkSpec: loss={self.loss} is unreachable with ge_burst_len={self.ge_burst_len} "
                f"(at most {most:.4g}); raise ge_burst_len or lower loss"
            )
        return GilbertElliott(p_good_to_bad, p_bad_to_good, 0.0, 1.0)

    @property
    def is_clean(self) -> bool:
        """True for a link with no delay randomness, no loss and no duplication."""
        no_loss = self.loss == 0.0 and not self._explicit_ge_given()
        return self.jitter_s == 0.0 and no_loss and self.duplicate == 0.0

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> LinkSpec:
        """Build from a scenario table; an unknown key is an error naming the known ones."""
        known = [field.name for field in fields(cls)]
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise LinkConfigError(f"LinkSpec: unknown keys {unknown}; known keys are {known}")
        return cls(**dict(values))


CLEAN_LINK = LinkSpec()
"""The perfect link: zero delay, no loss, no duplicates (the onboard agent-robot link)."""


@dataclass(frozen=True)
class Draw:
    """The fate of one message.

    Attributes
    ----------
    seq : int
    lost : bool
    delays_s : tuple[float, ...]
        Delay of each delivered copy, s: one normally, two when duplicated, none when lost.
    channel_bad : bool
        Gilbert-Elliott channel state when sent (always False for bernoulli).
    """

    seq: int
    lost: bool
    delays_s: tuple[float, ...]
    channel_bad: bool = False

    @property
    def duplicated(self) -> bool:
        return len(self.delays_s) > 1


class LinkModel:
    """Draws each message's fate on one named link, purely from ``(seed, link, seq)``.

    Parameters
    ----------
    spec : LinkSpec
    seed : int
        The run's network seed, >= 0.
    link : str
        The link's stable name, e.g. ``"sensor->agent-1"``; part of every draw.
    """

    def __init__(self, spec: LinkSpec, seed: int, link: str) -> None:
        if not isinstance(spec, LinkSpec):
            raise LinkConfigError(f"LinkModel.spec: expected a LinkSpec, got {type(spec).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise LinkConfigError(f"LinkModel.seed: expected an int >= 0, got {seed!r}")
        if not isinstance(link, str) or not link:
            raise LinkConfigError(f"LinkModel.link: expected a non-empty link name, got {link!r}")
        self.spec = spec
        self.seed = seed
        self.link = link
        self._link_hash = stable_hash(link)
        self._chain = spec.gilbert_elliott() if spec.loss_model == "gilbert-elliott" else None
        # Channel state per seq, 1 = Bad; extended forward on demand, never recomputed.
        self._states = bytearray()

    @classmethod
    def clean(cls, link: str = "onboard") -> LinkModel:
        """The perfect link: every message delivered once, with zero delay."""
        return cls(CLEAN_LINK, 0, link)

    def _uniforms(self, seq: int, purpose: int, count: int) -> np.ndarray:
        entropy = np.random.SeedSequence([self.seed, self._link_hash, seq, purpose])
        return np.random.Generator(np.random.PCG64(entropy)).random(count)

    def channel_bad(self, seq: int) -> bool:
        """Gilbert-Elliott state when ``seq`` is sent (False for bernoulli links)."""
        if self._chain is None:
            return False
        while len(self._states) <= seq:
            step = len(self._states)
            uniform = self._uniforms(step, _PURPOSE_CHANNEL_STATE, 1)[0]
            if step == 0:
                bad = uniform < self._chain.stationary_bad
            elif self._states[step - 1]:
                bad = uniform >= self._chain.p_bad_to_good
            else:
                bad = uniform < self._chain.p_good_to_bad
            self._states.append(1 if bad else 0)
        return bool(self._states[seq])

    def _delay_s(self, uniform: float) -> float:
        spec = self.spec
        if spec.jitter_s == 0.0:
            return float(spec.latency_s)
        if spec.jitter_dist == "uniform":
            offset = spec.jitter_s * (2.0 * uniform - 1.0)
        elif spec.jitter_dist == "normal":
            offset = spec.jitter_s * _STANDARD_NORMAL.inv_cdf(max(uniform, _SMALLEST_UNIFORM))
        else:
            offset = -spec.jitter_s * math.log1p(-uniform)
        return max(0.0, spec.latency_s + offset)

    def draw(self, seq: int) -> Draw:
        """The fate of message ``seq`` (int >= 0) on this link."""
        if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or seq < 0:
            raise ValueError(f"LinkModel.draw: expected seq an int >= 0, got {seq!r}")
        seq = int(seq)
        if self.spec.is_clean:
            return Draw(seq, False, (float(self.spec.latency_s),))
        u_loss, u_duplicate, u_delay_1, u_delay_2 = self._uniforms(seq, _PURPOSE_MESSAGE, _UNIFORMS_PER_MESSAGE)
        bad = self.channel_bad(seq)
        if self._chain is None:
            loss_probability = self.spec.loss
        else:
            loss_probability = self._chain.loss_bad if bad else self._chain.loss_good
        if u_loss < loss_probability:
            return Draw(seq, True, (), bad)
        delays = (self._delay_s(u_delay_1),)
        if u_duplicate < self.spec.duplicate:
            delays += (self._delay_s(u_delay_2),)
        return Draw(seq, False, delays, bad)

    def delivery_times_s(self, seq: int, t_s: float) -> tuple[float, ...]:
        """Simulated delivery time of each copy of message ``seq`` sent at ``t_s``, s."""
        return tuple(t_s + delay for delay in self.draw(seq).delays_s)
