"""``skytow bench [--quick] [--json]``: what users pay, each figure against its baseline.

Six groups of figures (README, "Performance"): the online gain per sample, the ``mu_hat``
design, the transport's one-way latency, the control-loop delay in wall time and the
smallest period that holds, the sim-time throughput, and each node's memory. Every figure
is a median (and p99 where it is a distribution) and its baseline is measured in the same
invocation: the machine is shared and noisy, so ratios mean more than absolute times.
``--quick`` uses fewer repeats and a shorter period sweep. Nothing here asserts a time.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from orchestrator.bench import loop, numerics, transport
from orchestrator.bench.figures import Figure, table
from plant.model import FlyCrane

Q_REF = np.array([np.deg2rad(75.0)] * 3 + [0.5, 0.5, 0.0, 0.0, 0.0, 0.0])
PERIOD_S = 0.01


def _say(quiet: bool, text: str) -> None:
    if not quiet:
        print(text, file=sys.stderr, flush=True)


def run_bench(*, quick: bool, quiet: bool = False) -> list[Figure]:
    """Every figure, in the issue's order."""
    model = FlyCrane()
    figures = []
    _say(quiet, "bench: online gain")
    figures.append(numerics.online_gain(model, Q_REF, PERIOD_S, samples=50 if quick else 200,
                                        baseline_samples=5 if quick else 20, repeats=2 if quick else 5))
    _say(quiet, "bench: mu_hat")
    figures.append(numerics.mu_rate(model, Q_REF, batch=1024 if quick else 4096, loop=8 if quick else 32))
    figures.append(numerics.mu_goal(model, Q_REF, reference_samples=256 if quick else 2048))
    for rate_hz in (100.0, 1000.0):
        _say(quiet, f"bench: transport at {rate_hz:g} Hz")
        figures.append(transport.latency(rate_hz, count=int(rate_hz * (1.0 if quick else 4.0))))
    with loop.work_dir() as work:
        work = Path(work)
        for strategy in ("offline", "online"):
            _say(quiet, f"bench: loop delay {strategy}")
            figures.append(loop.loop_delay(strategy, work))
        _say(quiet, "bench: period sweep")
        sweep = [2.0] if quick else [20.0, 10.0, 5.0, 2.0, 1.0]
        figures.append(loop.smallest_period(sweep, work, duration_s=0.5 if quick else 1.0))
        _say(quiet, "bench: sim-time throughput")
        figures.extend(loop.sim_throughput(work, repeats=1 if quick else 3))
    return figures


def bench_command(args) -> int:
    figures = run_bench(quick=args.quick, quiet=args.json)
    if args.json:
        print(json.dumps({figure.name: figure.as_json() for figure in figures}))
    else:
        print(table(figures))
    return 0
