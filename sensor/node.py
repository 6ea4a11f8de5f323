"""The sensor node: the load's sensor suite, on the far side of the wireless link.

Subscribes (clean, physical):
    ``truth``, kind ``truth``: the plant's ``q`` (9,) at each sampling instant ``t_h``.
Publishes (wireless: the transport layer samples, delays, drops and duplicates it):
    ``measurement``, kind ``measurement``: ``h`` sample index, ``t_sample_s`` the sampling
    instant (s), ``q`` (9,) the measured configuration (rad, m), with optional Gaussian noise.

The sampling instants ``t_h = h T + jitter_h`` are :func:`sample_time_s`, a pure function of
the sensor's seed and ``h``; the plant exposes its truth at exactly those instants.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from skytow.transport.behaviour import Behaviour, Outgoing, Received
import skytow.plant  # noqa: F401  (its system registry installs the default wire layout: transport names no system)
from skytow.transport.graph import GRAPH

# The sampling jitter is kept below half a period so the instants stay in order.
MAX_JITTER_FRACTION = 0.5


def _rng(seed: int, stream: int, h: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, stream, h])))


def sample_time_s(h: int, *, period_s: float, jitter_s: float = 0.0, seed: int = 0) -> float:
    """The ``h``-th sampling instant: ``h T`` plus a jitter uniform on ``[0, jitter_s]``."""
    if jitter_s <= 0.0 or h == 0:
        return h * period_s
    jitter = min(jitter_s, MAX_JITTER_FRACTION * period_s)
    return h * period_s + jitter * float(_rng(seed, 1, h).random())


class SensorBehaviour(Behaviour):
    name = "sensor"
    subscriptions, publications = GRAPH.node("sensor").subscribes, GRAPH.node("sensor").publishes

    def __init__(self, *, noise_std: float = 0.0, seed: int = 0, sample_time_s: Callable[[int], float] | None = None):
        self.noise_std = noise_std
        self.seed = seed
        # The schedule t_h: the truth of sample h is the plant's at t_h, whenever it is sent (a
        # plant that woke late integrates to the instant). Without it, the truth's send time.
        self.sample_time_s = sample_time_s
        self.samples = 0

    def next_wakeup_s(self) -> float | None:
        return None

    def step(self, now_s: float, inbox: Sequence[Received]) -> list[Outgoing]:
        out = []
        for message in inbox:
            h = int(message.body["h"])
            q = np.asarray(message.body["q"], dtype=float)
            if self.noise_std > 0.0:
                q = q + self.noise_std * _rng(self.seed, 2, h).normal(size=q.shape)
            # The sampling instant is the truth's, not our clock's: a sample that waited (a
            # partition, a busy host) must not pass for a fresh one.
            t_sample = message.t_s if self.sample_time_s is None else self.sample_time_s(h)
            out.append(Outgoing("measurement", "measurement", {"h": h, "t_sample_s": t_sample, "q": q.tolist()}))
            self.samples += 1
        return out

    def stats(self) -> dict:
        return {"samples": self.samples}
