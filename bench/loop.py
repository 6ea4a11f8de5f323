"""Figures 4 to 6 of ``skytow bench``: the closed loop as real processes (``skytow run``'s
:class:`orchestrator.run.BusRun`), in wall time and in sim time, and each node's memory."""

from __future__ import annotations

import os
import resource
import tempfile
import threading
import time
from pathlib import Path

from skytow.system import build

from skytow.results import report, writers
from skytow.system import scenario as scenarios
from skytow.bench.figures import Figure, failed
from skytow.orchestrator.run import BusRun, RunFailure, secure_access
import skytow.plant  # noqa: F401  (its system registry installs the default wire layout: transport names no system)
from skytow.transport.graph import GRAPH

SCENARIO_DIR = scenarios.SCENARIO_DIR
PAPER_SCENARIO = SCENARIO_DIR / "paper-far-online.toml"
# The period sweep measures timing, not stability: it starts at the reference, where every
# command is u = 0 whatever the loop delay (a dead-beat gain 1/T with a delay near T would
# otherwise drive the robots out of reach and end the run at short periods).
SWEEP_SCENARIO = SCENARIO_DIR / "paper-near-online.toml"
AT_REFERENCE = {"e0": [0.0] * 9}
MISSED_GOAL = 0.01
# Enough periods that "fewer than 1% missed" is not decided by a single period (300: < 3).
MIN_SWEEP_PERIODS = 300
PERIOD_GOAL_MS = 2.0
# The goals against the machine's limits (issue 18), each a ratio measured in the same run:
# the smallest period within this many floor periods (the floor's CPU for one period's
# messages over the cores), and sim time at least this fraction of its ceiling.
PERIOD_FLOOR_GOAL = 2.0
SIM_CEILING_GOAL = 0.8
# The soak: a long wall-time run, each process's RSS looked at once a second; its start is
# the look SOAK_SETTLE_S into the clock-driven part (the first periods fill caches and pools).
SOAK_PERIODS = 3000
SOAK_PERIOD_MS = 10.0
SOAK_SETTLE_S = 2.0
SOAK_LOOK_S = 1.0
SOAK_GOAL_MB_PER_10K = 1.0
SOAK_UNIT = "MB / 10k periods"


class _MeasuredRun(BusRun):
    """A :class:`BusRun` that also times the clock-driven part, and reads each node's peak RSS
    and the CPU time every process (the orchestrator too) spent in it."""

    drive_s: float = 0.0
    rss_mb: dict[str, float] = {}
    cpu_s: dict[str, float] = {}

    def _measure(self, drive, session, watcher, group) -> None:
        before = self._cpu_s(group)
        start = time.perf_counter()
        drive(session, watcher, group)
        self.drive_s = time.perf_counter() - start
        after = self._cpu_s(group)
        self.cpu_s = {name: after[name] - before[name] for name in before if after.get(name) is not None
                      and before[name] is not None}
        self.rss_mb = {name: _peak_rss_mb(process.pid) for name, process in group.processes.items()}

    @staticmethod
    def _cpu_s(group) -> dict[str, float | None]:
        usage = resource.getrusage(resource.RUSAGE_SELF)  # every thread of this process
        return {"orchestrator": usage.ru_utime + usage.ru_stime,
                **{name: _cpu_time_s(process.pid) for name, process in group.processes.items()}}

    def drive(self, session, watcher, group) -> None:
        self._measure(super().drive, session, watcher, group)


def _cpu_time_s(pid: int) -> float | None:
    """User + system CPU time of process ``pid`` (all its threads) so far, from /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_mb(pid: int) -> float | None:
    """The resident set of process ``pid`` now (VmRSS), MB; None if it has gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class _SoakRun(_MeasuredRun):
    """A wall-time :class:`BusRun` whose every process's RSS is looked at once a second
    during the clock-driven part: ``rss_series`` is a list of ``(s since the drive began,
    {process: MB})``, the orchestrator (this process) included."""

    rss_series: list = []

    def drive(self, session, watcher, group) -> None:
        self.rss_series = []
        stop = threading.Event()
        began = time.monotonic()
        pids = {"orchestrator": os.getpid(), **{name: p.pid for name, p in group.processes.items()}}

        def look() -> None:
            while True:
                self.rss_series.append((time.monotonic() - began, {name: _rss_mb(pid) for name, pid in pids.items()}))
                if stop.wait(SOAK_LOOK_S):
                    return

        looker = threading.Thread(target=look, name="soak-rss", daemon=True)
        looker.start()
        try:
            super().drive(session, watcher, group)
        finally:
            stop.set()
            looker.join()
        self.rss_series.append((time.monotonic() - began, {name: _rss_mb(pid) for name, pid in pids.items()}))


def soak(work: Path, *, periods: int = SOAK_PERIODS, period_ms: float = SOAK_PERIOD_MS) -> Figure:
    """Memory in a long wall-time run (the paper's far scenario, online, ``periods`` periods at
    ``period_ms``): each process's RSS at the start (:data:`SOAK_SETTLE_S` into the run) and at
    the end of the clock-driven part, its growth scaled to 10,000 periods; the value is the
    largest growth of any process, against the goal of under 1 MB per 10,000 periods."""
    name = "soak"
    title = f"soak: RSS growth per 10k periods, largest process ({periods} periods, T = {period_ms:g} ms, wall)"
    goal = f"< {SOAK_GOAL_MB_PER_10K:g} MB / 10k periods, every process"
    try:
        bus, summary = _run(PAPER_SCENARIO, "online", "wall", work, run_class=_SoakRun, periods=periods,
                            period_s=period_ms * 1e-3)
    except (RunFailure, RuntimeError) as error:
        return failed(name, title, SOAK_UNIT, goal, str(error))
    return soak_figure(bus.rss_series, name=name, title=title, goal=goal, periods=periods, period_ms=period_ms,
                       missed_periods=summary["wall"]["missed_periods"],
                       journal_bytes=bus.recorder.journal_path.stat().st_size if bus.recorder.journal_path.exists() else None)


def soak_figure(series: list, *, name: str, title: str, goal: str, periods: int, period_ms: float,
                missed_periods: int | None = None, journal_bytes: int | None = None) -> Figure:
    """The soak figure from ``series`` (``(s since the drive began, {process: RSS MB})``, a look
    a second): from the first look at or after :data:`SOAK_SETTLE_S` to the last, each
    process's growth scaled to 10,000 periods of ``period_ms``; the largest is the value."""
    settled = [entry for entry in series if entry[0] >= SOAK_SETTLE_S]
    if len(settled) < 2:
        return failed(name, title, SOAK_UNIT, goal, f"the run was too short for a soak: {len(series)} looks")
    (start_s, start), (end_s, end) = settled[0], settled[-1]
    periods_between = (end_s - start_s) / (period_ms * 1e-3)
    growth = {process: {"start_mb": start[process], "end_mb": end[process],
                        "growth_mb_per_10k": (end[process] - start[process]) * 1e4 / periods_between}
              for process in start if start[process] is not None and end.get(process) is not None}
    if not growth:
        return failed(name, title, SOAK_UNIT, goal, "no process's RSS could be read")
    largest = max(growth.values(), key=lambda g: g["growth_mb_per_10k"])["growth_mb_per_10k"]
    return Figure(name, title, largest, SOAK_UNIT, baseline=SOAK_GOAL_MB_PER_10K,
                  ratio=largest / SOAK_GOAL_MB_PER_10K, ratio_kind="x goal", goal=goal,
                  met=largest < SOAK_GOAL_MB_PER_10K,
                  detail={"per_process": growth, "from_s": start_s, "to_s": end_s, "periods": periods,
                          "periods_between": periods_between, "missed_periods": missed_periods,
                          "journal_bytes": journal_bytes})


def _peak_rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _run(path: Path, strategy: str, clock: str, work: Path, *, initial: dict | None = None, secure: bool = False,
         run_class: type | None = None, **control) -> tuple[_MeasuredRun, dict]:
    overrides = {"control": control, "run": {"clock": clock}} | ({"initial": initial} if initial else {})
    scenario = scenarios.with_overrides(scenarios.load(path), overrides)
    design = build.design_gain(scenario)
    resolved = scenarios.with_overrides(scenario, {"control": {"mu": design.mu}})
    tag = f"{strategy}-{clock}-{len(list(work.iterdir()))}"
    scenario_path = work / f"{tag}.json"
    writers.write_scenario(scenario_path, resolved)
    run_id = f"bench-{tag}-{int(time.time())}"
    access = secure_access(resolved, strategy, gain_per_s=design.gain_per_s, run_id=run_id) if secure else None
    bus = (run_class or _MeasuredRun)(resolved, strategy, gain_per_s=design.gain_per_s, clock=clock,
                       run_id=run_id, scenario_path=scenario_path, log_dir=work / tag, access=access)
    result = bus.execute()
    summary = report.strategy_summary(result, period_s=resolved.control.period_s, periods=resolved.control.periods,
                                      clock=clock)
    return bus, summary


def loop_delay(strategy: str, work: Path) -> tuple[Figure, Figure]:
    """Sample instant to the plant applying the command, wall time, T = 10 ms, paper's far run;
    and the CPU time every process spent per period in that run."""
    name, title = f"loop_delay_{strategy}", f"control-loop delay, {strategy}, T = 10 ms (wall)"
    cpu_name, cpu_title = f"wall_cpu_{strategy}", f"CPU per period, {strategy}, all processes, T = 10 ms (wall)"
    goal = "p99 < T = 10 ms"
    try:
        bus, summary = _run(PAPER_SCENARIO, strategy, "wall", work)
    except (RunFailure, RuntimeError) as error:
        return failed(name, title, "ms", goal, str(error)), failed(cpu_name, cpu_title, "ms", None, str(error))
    wall = summary["wall"]
    delay = wall["loop_delay_ms"] or {}
    p99 = delay.get("p99")
    figure = Figure(name, title, delay.get("p50"), "ms", p99=p99, goal=goal, met=p99 is not None and p99 < 10.0,
                    detail={"missed_periods": wall["missed_periods"], "one_way_latency_ms": wall["one_way_latency_ms"],
                            "final_error": summary.get("final_error")})
    return figure, _cpu_per_period(cpu_name, cpu_title, [bus], period_ms=bus.scenario.control.period_s * 1e3)


def _cpu_per_period(name: str, title: str, runs: list[_MeasuredRun], *, period_ms: float | None = None) -> Figure:
    """User + system CPU of every process per period over ``runs``, against the wall time per
    period (or, in wall time, the period itself): n cores give at most n s of CPU per wall s,
    so CPU per period over n bounds the wall time a period can take from below, whatever the
    latencies. /proc counts CPU time in clock ticks (10 ms): the runs are summed. A wall-time
    run's count includes its start delay and end margin, when the nodes only idle."""
    count = sum(run.scenario.control.periods for run in runs)
    cpu_s: dict[str, float] = {}
    for run in runs:
        for process, seconds in run.cpu_s.items():
            cpu_s[process] = cpu_s.get(process, 0.0) + seconds
    per_period_ms = {process: 1e3 * seconds / count for process, seconds in sorted(cpu_s.items())}
    total_ms = sum(per_period_ms.values()) if per_period_ms else None
    wall_ms = 1e3 * sum(run.drive_s for run in runs) / count
    per_ms = wall_ms if period_ms is None else period_ms
    return Figure(name, title, total_ms, "ms", baseline=per_ms, ratio=(total_ms / per_ms) if total_ms else None,
                  ratio_kind="cores busy" if period_ms is None else "cores at this period",
                  detail={"per_process_ms": per_period_ms, "wall_ms_per_period": wall_ms, "cores": os.cpu_count(),
                          "periods": count})


def messages_per_period(bus: BusRun) -> dict[str, float]:
    """What a wall-time run put on the bus per period, from its nodes' counters: ``puts``
    (copies sent) and ``deliveries`` (each copy reaches every subscriber of its stream, and
    the orchestrator, which takes the whole bus in wall time)."""
    subscribers: dict[str, int] = {}
    for streams in GRAPH.subscriptions(bus.strategy).values():
        for stream in streams:
            subscribers[stream] = subscribers.get(stream, 0) + 1
    puts = deliveries = 0
    for counters in bus.finals.values():
        for stream, link in counters.get("links", {}).items():
            copies = link["sent"] - link["lost"] + link["duplicated"]
            puts += copies
            deliveries += copies * (subscribers.get(stream, 0) + 1)
    periods = bus.scenario.control.periods
    return {"puts": puts / periods, "deliveries": deliveries / periods}


def smallest_period(periods_ms: list[float], work: Path, *, duration_s: float) -> tuple[Figure, dict | None]:
    """The smallest period (online, all processes, wall time) with < 1% of periods missed,
    and the messages per period of the first run (:func:`messages_per_period`; None if none ran)."""
    name, title = "smallest_period", "smallest period with < 1% missed (online, at q^r, wall)"
    goal = None  # stated against the floor period: period_against_floor
    tried, holding, messages = {}, [], None
    for period_ms in sorted(periods_ms, reverse=True):
        periods = max(MIN_SWEEP_PERIODS, int(round(duration_s / (period_ms * 1e-3))))
        try:
            bus, summary = _run(SWEEP_SCENARIO, "online", "wall", work, initial=AT_REFERENCE,
                                period_s=period_ms * 1e-3, periods=periods)
        except (RunFailure, RuntimeError) as error:
            tried[f"{period_ms:g} ms"] = {"error": str(error)[:200]}
            continue
        messages = messages or messages_per_period(bus)
        fraction = summary["wall"]["missed_periods"] / periods
        delay = summary["wall"]["loop_delay_ms"] or {}
        tried[f"{period_ms:g} ms"] = {"missed_fraction": fraction, "loop_delay_ms": delay}
        if fraction < MISSED_GOAL:
            holding.append(period_ms)
    if not holding:
        if all("error" in outcome for outcome in tried.values()):
            return failed(name, title, "ms", goal, f"no period could be run: {tried}"), messages
        # Measured: every period that ran missed 1% or more (a machine too busy for any of them).
        return Figure(name, title, None, "ms", goal=goal, detail={"tried": tried, "none_held": True}), messages
    best = min(holding)
    return Figure(name, title, best, "ms", detail={"tried": tried}), messages


def period_floor(raw: dict, messages: dict | None) -> Figure:
    """The CPU raw Zenoh alone needs for one period's messages of the online loop: every put
    pays the publisher's and the routing peer's cost per message, every delivery the
    subscriber's (``raw``: :func:`bench.transport.raw_message_cpu`, at the rate a
    node sees messages at the goal's period). A floor: the peer's fan-out to more than one
    subscriber and all of our own work come on top. Against the goal's period, the ratio is
    the cores the messages alone keep busy."""
    name, title = "period_floor", f"floor at T = {PERIOD_GOAL_MS:g} ms: raw Zenoh CPU for one period's messages"
    if messages is None or None in (raw.get("pub_s"), raw.get("sub_s")):
        return failed(name, title, "ms", None, f"not measured: messages {messages}, raw {raw}")
    per_put_s = raw["pub_s"] + raw["peer_s"]
    floor_ms = 1e3 * (messages["puts"] * per_put_s + messages["deliveries"] * raw["sub_s"])
    return Figure(name, title, floor_ms, "ms", baseline=PERIOD_GOAL_MS, ratio=floor_ms / PERIOD_GOAL_MS,
                  ratio_kind=f"cores at {PERIOD_GOAL_MS:g} ms",
                  detail={"cpu_per_message_us": {end: 1e6 * raw[f"{end}_s"] for end in ("pub", "peer", "sub")},
                          "raw_rate_hz": raw["rate_hz"], "raw_messages": raw["messages"], **messages,
                          "cores": os.cpu_count()})


def period_against_floor(smallest: Figure, floor: Figure) -> Figure:
    """The smallest period that held (``smallest``) against the floor period: the floor's CPU
    for one period's messages (``floor``, :func:`period_floor`) divided by the cores, the
    shortest period those messages alone would allow. Goal: within :data:`PERIOD_FLOOR_GOAL`
    of it. The smallest period's own figure keeps its absolute goal; this one is the ratio."""
    name, title = "period_vs_floor", "smallest period against the floor period (floor CPU / cores)"
    goal = f"<= {PERIOD_FLOOR_GOAL:g}x floor period"
    cores = os.cpu_count() or 1
    if smallest.detail.get("none_held") and floor.value is not None:
        return Figure(name, title, None, "ms", baseline=floor.value / cores, goal=goal, met=False,
                      detail={"none_held": True, "floor_cpu_ms": floor.value, "cores": cores})
    if smallest.value is None or floor.value is None:
        return failed(name, title, "ms", goal, f"not measured: smallest period {smallest.value}, floor {floor.value}")
    floor_period_ms = floor.value / cores
    ratio = smallest.value / floor_period_ms
    return Figure(name, title, smallest.value, "ms", baseline=floor_period_ms, ratio=ratio, ratio_kind="x floor period",
                  goal=goal, met=ratio <= PERIOD_FLOOR_GOAL,
                  detail={"floor_cpu_ms": floor.value, "cores": cores, "floor_measured_at_ms": PERIOD_GOAL_MS})


def throughput_against_ceiling(throughput: Figure, ceiling: Figure) -> Figure:
    """Sim-time throughput (``throughput``, :func:`sim_throughput`) against its ceiling
    (:func:`bench.skeleton.ceiling`, the same messages over raw Zenoh with no
    work, replayed in rounds with the real runs). Goal: at least :data:`SIM_CEILING_GOAL` of it."""
    name, title = "sim_vs_ceiling", "sim-time throughput against its ceiling (same run)"
    goal = f">= {SIM_CEILING_GOAL:g}x ceiling"
    if throughput.value is None or ceiling.value is None:
        return failed(name, title, "sim s / wall s", goal,
                      f"not measured: throughput {throughput.value}, ceiling {ceiling.value}")
    ratio = throughput.value / ceiling.value
    return Figure(name, title, throughput.value, "sim s / wall s", baseline=ceiling.value, ratio=ratio,
                  ratio_kind="x ceiling", goal=goal, met=ratio >= SIM_CEILING_GOAL,
                  detail={"speeds": throughput.detail.get("speeds"), "ceiling_speeds": ceiling.detail.get("speeds")})


def sim_run(work: Path) -> tuple[_MeasuredRun, dict]:
    """One sim-time run of the paper's far scenario, online, all six processes."""
    return _run(PAPER_SCENARIO, "online", "sim", work)


def sim_throughput(runs: list[tuple[_MeasuredRun, dict]], *,
                   error: str | None = None) -> tuple[Figure, Figure, Figure]:
    """Simulated s per wall s of the paper's far scenario, online (all six processes), the
    median of ``runs`` (:func:`sim_run`); over those runs, the CPU time all processes spend
    per simulated period; and the peak RSS of each node in the median run. ``error``: why a
    run could not be made (then all three figures say so)."""
    title = "sim-time throughput, paper's far scenario, online"
    cpu_title = "CPU per simulated period, all 7 processes (vs wall)"
    problem = error if error is not None else (None if runs else "no sim-time run was made")
    if problem is not None:
        return (failed("sim_throughput", title, "sim s / wall s", None, problem),
                failed("cpu_per_period", cpu_title, "ms", None, problem),
                failed("rss", "peak RSS per node", "MB", None, problem))
    runs = sorted(runs, key=lambda run: run[0].drive_s)
    bus, summary = runs[len(runs) // 2]
    simulated_s = build.end_time_s(bus.scenario)
    speed = simulated_s / bus.drive_s
    throughput = Figure("sim_throughput", title, speed, "sim s / wall s", baseline=1.0, ratio=speed,
                        ratio_kind="x real time",  # its goal is against the ceiling: throughput_against_ceiling
                        detail={"simulated_s": simulated_s, "clock_driven_wall_s": bus.drive_s,
                                "whole_run_wall_s_with_startup": summary["wall_s"], "runs": len(runs),
                                "speeds": [simulated_s / run[0].drive_s for run in runs]})
    rss = {name: value for name, value in bus.rss_mb.items() if value is not None}
    memory = Figure("rss", "peak RSS per node (largest)", max(rss.values()) if rss else None, "MB",
                    detail={"per_node_mb": rss})
    return throughput, _cpu_per_period("cpu_per_period", cpu_title, [run for run, _ in runs]), memory


SECURE_PERIODS = 300


def secure_cost(work: Path, *, pairs: int, periods: int = SECURE_PERIODS) -> Figure:
    """The clock-driven time of a sim-time run (the paper's far scenario, online, ``periods``
    periods) with authentication and access rules (``skytow run``'s default) against the same
    run without (``--insecure``), in alternating pairs (insecure, secure, secure, insecure, ...)
    so that a slow spell of the machine weighs on both; the medians side by side."""
    name, title = "secure_cost", f"sim-time run, secure vs --insecure ({periods} periods, online)"
    times: dict[bool, list[float]] = {False: [], True: []}
    try:
        for pair in range(pairs):
            for secure in ((False, True) if pair % 2 == 0 else (True, False)):
                bus, _ = _run(PAPER_SCENARIO, "online", "sim", work, secure=secure, periods=periods)
                times[secure].append(bus.drive_s)
    except (RunFailure, RuntimeError) as error:
        return failed(name, title, "s", None, str(error))
    secure_s, insecure_s = (sorted(times[flag])[len(times[flag]) // 2] for flag in (True, False))
    return Figure(name, title, secure_s, "s", baseline=insecure_s, ratio=secure_s / insecure_s, ratio_kind="x insecure",
                  detail={"secure_s": times[True], "insecure_s": times[False], "periods": periods, "pairs": pairs})


def work_dir() -> tempfile.TemporaryDirectory:
    return tempfile.TemporaryDirectory(prefix="skytow-bench-")
