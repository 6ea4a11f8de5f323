"""``skytow bench [--quick] [--json] [--only GROUPS]``: what users pay, each figure against its baseline.

Fifteen groups of figures (README, "Performance"; :data:`GROUPS` names them for ``--only``; ``paths``: the path-tracking agent and comparator per sample, :mod:`bench.paths`):
the online gain per sample, delay compensation's cost per sample, the ``mu_hat`` design, the transport's one-way latency (with what
a decode costs a node that slept), the control-loop delay in wall time, the smallest period
that holds (with its floor: raw Zenoh's CPU for one period's messages), and the sim-time
throughput (with its ceiling, the same messages with no work, and the CPU per simulated
period and each node's memory from the same runs), and what security costs (a sim-time run
with authentication and access rules, ``skytow run``'s default, against ``--insecure``), and what
node processes that serve many parts buy (``node_pool``: the main job's wall time against its
parts' clock-driven time, sweep cells per minute against a process start per node per cell,
:mod:`bench.pool`), and what recording the bus costs (``bus_record``, :mod:`bench.busrecord`), and what the dynamic
plant's control costs (``dynamic_control``: the online planner per sample with the dynamic
plant's cap and shaping against the kinematic planner, and the dynamic stability analysis
once per plant against its cached lookup, :mod:`bench.dynamic`).
Every figure is a median (and p99 where it is a distribution) and its baseline is measured
in the same invocation: the machine is shared and noisy, so ratios mean more than absolute
times. ``--quick`` uses fewer repeats and a shorter period sweep. Nothing here asserts a time.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skytow.bench import busrecord, dynamic, loop, numerics, paths, pool, prediction, skeleton, sweeps, transport
from skytow.bench.figures import Figure, table
from skytow.orchestrator.run import RunFailure
from skytow.plant.model import FlyCrane

Q_REF = np.array([np.deg2rad(75.0)] * 3 + [0.5, 0.5, 0.0, 0.0, 0.0, 0.0])
PERIOD_S = 0.01


def _say(quiet: bool, text: str) -> None:
    if not quiet:
        print(text, file=sys.stderr, flush=True)


# The figure groups, in the order, as ``skytow bench --only`` names them.
GROUPS = ("online_gain", "prediction", "mu_hat", "transport", "loop_delay", "smallest_period", "sim_throughput",
          "plant", "paths", "secure", "soak", "node_pool", "sweep", "bus_record",
          "dynamic_control")


def run_bench(*, quick: bool, quiet: bool = False, only: tuple[str, ...] = GROUPS,
              smallest: bool = False) -> list[Figure]:
    """Every figure of the groups in ``only`` (default: all), in the issue's order.

    ``sim_throughput`` also gives the CPU per simulated period and each node's memory.
    ``smallest`` (with ``quick``) takes every group at its smallest size: the figures then mean
    little, but every code path that makes them runs (the live test that no figure fails in
    silence, tests/test_bench_live.py)."""
    unknown = sorted(set(only) - set(GROUPS))
    if unknown:
        raise ValueError(f"--only: no figure group {unknown[0]!r}; the groups are {', '.join(GROUPS)}")
    quick = quick or smallest

    def size(full, fast, tiny=None):
        """The size of a figure's sample: the full suite's, ``--quick``'s, or the smallest."""
        return (fast if tiny is None else tiny) if smallest else fast if quick else full
    model = FlyCrane()
    figures = []
    if "online_gain" in only:
        _say(quiet, "bench: online gain")
        figures.append(numerics.online_gain(model, Q_REF, PERIOD_S, samples=size(200, 50, 10),
                                            baseline_samples=size(20, 5, 2), repeats=size(5, 2, 1)))
    if "prediction" in only:
        _say(quiet, "bench: delay compensation's cost per sample (planner and offline agent, with and without)")
        figures.append(prediction.planner_prediction(runs=size(12, 4, 2), periods=12))
        figures.append(prediction.agent_prediction(runs=size(12, 4, 2), periods=12))
    if "paths" in only:
        _say(quiet, "bench: tracking a path (the agent's feedforward, the centralized comparator)")
        figures.append(paths.agent_feedforward(samples=size(1000, 200, 20)))
        figures.append(paths.comparator(samples=size(200, 50, 5)))
    if "mu_hat" in only:
        _say(quiet, "bench: mu_hat")
        figures.append(numerics.mu_rate(model, Q_REF, batch=size(4096, 1024, 256), loop=size(32, 8, 2)))
        figures.append(numerics.mu_goal(model, Q_REF, reference_samples=size(2048, 256, 64)))
    if "plant" in only:
        _say(quiet, "bench: the plant's period, dynamic vs kinematic")
        figures.append(_plant_figure(model, repeats=size(5, 1)))
    if "dynamic_control" in only:
        _say(quiet, "bench: the online planner on the dynamic plant per sample (cap and shaping, vs kinematic)")
        figures.append(dynamic.dynamic_planner(periods=size(100, 40, 10), rounds=size(5, 2, 1)))
        _say(quiet, "bench: the dynamic plant's stability analysis, uncached, vs its cached lookup")
        figures.append(dynamic.dynamic_stability(repeats=size(3, 1), lookups=size(20, 5, 2)))
    if "transport" in only:
        _say(quiet, "bench: decode after idle")
        figures.append(transport.decode_after_idle(count=size(1000, 300, 20)))
        for rate_hz in (100.0, 1000.0):
            _say(quiet, f"bench: transport at {rate_hz:g} Hz")
            figures.append(transport.latency(rate_hz, count=int(rate_hz * size(4.0, 1.0, 0.2)),
                                             rounds=size(2, 1)))
    with loop.work_dir() as work:
        work = Path(work)
        if "loop_delay" in only:
            cpu = []
            for strategy in ("offline", "online"):
                _say(quiet, f"bench: loop delay {strategy}")
                delay, spent = loop.loop_delay(strategy, work)
                figures.append(delay)
                cpu.append(spent)
            figures += cpu
        if "smallest_period" in only:
            _say(quiet, "bench: period sweep")
            sweep = [20.0] if smallest else [2.0] if quick else [20.0, 10.0, 7.0, 5.0, 3.5, 2.0, 1.0]
            held, messages = loop.smallest_period(sweep, work, duration_s=size(1.0, 0.5, 0.3))
            _say(quiet, "bench: raw Zenoh's CPU per message (the smallest period's floor)")
            # At the goal's period each node sees a message about every period.
            raw = transport.raw_message_cpu(1e3 / loop.PERIOD_GOAL_MS, count=size(1000, 300, 60))
            floor = loop.period_floor(raw, messages)
            figures += [held, floor, loop.period_against_floor(held, floor)]
        if "sim_throughput" in only:
            _say(quiet, "bench: sim-time throughput, in rounds with its ceiling (the same messages, no work)")
            runs, errors = [], []

            def sim_run() -> None:
                try:
                    runs.append(loop.sim_run(work))
                except (RunFailure, RuntimeError) as error:
                    errors.append(str(error))

            # Three replays of the ceiling, then a real run, and again: both see the same machine.
            rounds = size(3, 1)
            ceiling = skeleton.ceiling(loop.PAPER_SCENARIO, work, repeats=3 * rounds, between=sim_run, every=3)
            while len(runs) + len(errors) < rounds:  # the ceiling failed before its rounds were done
                sim_run()
            throughput, cpu, memory = loop.sim_throughput(runs, error=errors[0] if errors else None)
            figures += [throughput, ceiling, loop.throughput_against_ceiling(throughput, ceiling), cpu, memory]
        if "secure" in only:
            _say(quiet, "bench: the cost of security, secure against --insecure in alternating pairs")
            figures.append(loop.secure_cost(work, pairs=size(2, 1)))
        if "bus_record" in only:
            _say(quiet, "bench: recording the bus (bus.mcap) against not, in alternating pairs")
            figures.append(busrecord.bus_record_cost(work, pairs=size(3, 1)))
        if "soak" in only:
            periods = size(loop.SOAK_PERIODS, 500, 300)
            _say(quiet, f"bench: soak, every process's RSS over a {periods}-period wall-time run "
                        f"at T = {loop.SOAK_PERIOD_MS:g} ms")
            figures.append(loop.soak(work, periods=periods))
        if "node_pool" in only:
            _say(quiet, "bench: the main job (skytow run, no arguments) against its parts' clock-driven time")
            figures += pool.main_job(work, runs=size(3, 1, 1))
            _say(quiet, "bench: sweep cells per minute, one pool per job against a process start per node per cell")
            figures.append(pool.sweep_cells(work, cells=size(6, 3, 2), rounds=size(2, 1)))
        if "sweep" in only:
            _say(quiet, "bench: the sweep's throughput, --jobs 1 against --jobs 2 and a local Dask cluster")
            figures += sweeps.sweep_backends(work, seeds=size(4, 2, 1), rounds=size(2, 1))
    return figures


def _plant_figure(model: FlyCrane, *, repeats: int):
    from skytow.system import build, simulate
    from skytow.system import scenario as scenarios
    from skytow.bench import plant

    far = scenarios.SCENARIO_DIR / "paper-far-online.toml"
    scenario = scenarios.with_overrides(scenarios.load(far), {"control": {"periods": 60}})
    trace, _ = simulate.simulate_sampled(scenario, "offline", build.design_gain(scenario).gain_per_s)
    commands = np.nan_to_num(np.array(trace.u))
    return plant.plant_period(model, scenario.q0, commands, scenario.control.period_s, repeats=repeats)


@dataclass(frozen=True)
class BenchOptions:
    """What ``skytow bench`` was asked: ``only`` is a comma-separated list of groups (None: all)."""

    quick: bool = False
    json: bool = False
    only: str | None = None


def bench_command(args: BenchOptions) -> int:
    only = tuple(name.strip() for name in args.only.split(",") if name.strip()) if args.only else GROUPS
    try:
        figures = run_bench(quick=args.quick, quiet=args.json, only=only)
    except ValueError as error:
        print(f"skytow bench: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({figure.name: figure.as_json() for figure in figures}))
    else:
        print(table(figures))
    for figure in figures:  # a figure that could not be measured says why (a child's stderr included)
        if "error" in figure.detail:
            print(f"skytow bench: {figure.title}: not measured: {figure.detail['error']}", file=sys.stderr)
        elif figure.detail.get("none_held"):
            print(f"skytow bench: {figure.title}: measured, and no period held: every one tried missed 1% "
                  f"or more ({figure.detail.get('tried', 'see smallest_period')})", file=sys.stderr)
    return 0
