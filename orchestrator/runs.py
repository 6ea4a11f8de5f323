"""The ``skytow run`` command: scenarios in, ``runs/<id>/`` and a comparison table out.

``runs/<id>/`` holds ``summary.json`` (everything below, one object), and per scenario a
folder with the resolved ``scenario.json`` (the offline ``mu`` filled in), one
``trace-<strategy>.csv`` per strategy, ``comparison.png`` and the nodes' logs (with each
part's ``trace.journal``, :class:`system.trace.TraceJournal`); and one Rerun recording of every
scenario and strategy, ``recording.rrd``, written scenario by scenario (:mod:`results.recording`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from skytow.agents import design_cache
from skytow.system import build

from skytow.orchestrator.launch import NodePool
from skytow.results import busrecord, recording, report, writers  # results.plots (matplotlib) only once a plot is drawn
from skytow.results.run_result import RunResult, ScenarioReport, StrategyReport
from skytow.system import scenario as scenarios
from skytow.orchestrator.options import RUN_FLAGS, LengthAndOutput, overrides_of
from skytow.orchestrator.run import BusRun, ExternalNodes, Fault, LocalNodes, RunFailure, new_run_id, secure_access
from skytow.results.progress import Progress, StatusLine
from skytow.system.errors import UsageError
from skytow.system.scenario import SCENARIO_DIR, Scenario, ScenarioError
from skytow.transport import access
from skytow.transport import strategy as strategy_registry
from skytow.transport.session import ROUTER_ENV, SessionConfigError, node_key

PAPER_SCENARIOS = ("paper-near-online", "paper-far-online")
# Exit statuses (README, "Exit status"): 0 every strategy ok, 1 failed, 2 a usage error (cli),
# 3 a node died (summary.json: "deaths"), 4 the run completed but a strategy diverged
# (report.strategy_status: farther from q^r at the end than at the start, |e| past the bound,
# or the load out of the workspace).
EXIT_FAILED = 1
EXIT_NODE_DIED = 3
EXIT_DIVERGED = 4
# A run folder skytow made (so a later run with the same --run-id may replace it).
RUN_MARKER = ".skytow-run"
# Under compose the results folder is a bind mount: the paths printed and stored are the
# host's when this names the mount's host side (e.g. ./runs for --out /runs).
OUT_AS_ENV = "SKYTOW_OUT_AS"
# The plots and the recording of runs in threads of one process (a sweep's cells): one at a time.
OUTPUT_LOCK = threading.Lock()


class OutputWorker:
    """The plots and the recording of a run, written in order by one thread while the run goes
    on to its next scenario (they need nothing of it); :meth:`finish` waits for them and
    raises what one of them raised. Without a worker (``None`` where one is taken) they are
    written at once, in the caller's thread."""

    def __init__(self):
        import queue

        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="skytow-output", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            if self._error is not None:
                continue  # the first failure is the one reported; the rest are not written
            try:
                job()
            except BaseException as error:  # noqa: BLE001 - handed to finish() in the run's thread
                self._error = error

    def submit(self, job) -> None:
        self._jobs.put(job)

    def finish(self) -> None:
        self._jobs.put(None)
        self._thread.join()
        if self._error is not None:
            error, self._error = self._error, None
            raise error


def _output(outputs: OutputWorker | None, job) -> None:
    if outputs is None:
        job()
    else:
        outputs.submit(job)


class _Terminated(Exception):
    pass


@dataclass(frozen=True)
class RunOptions(LengthAndOutput):
    """What ``skytow run`` was asked: the scenario (None: the paper's comparison), the overrides
    of its tables (None: the scenario's own), and how to run and report it."""

    scenario: str | None = None
    strategy: str = "both"
    clock: str | None = None
    latency_ms: float | None = None
    jitter_ms: float | None = None
    jitter_dist: str | None = None
    loss: float | None = None
    loss_model: str | None = None
    duplicate: float | None = None
    hold: str | None = None
    compensation: str | None = None
    delay_budget_ms: float | None = None
    seed: int | None = None
    fault: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    secure: bool | None = None
    insecure: bool = False
    exit_file: str | None = None
    run_id: str | None = None
    external_nodes: bool = False
    record_bus: bool = False
    ros2: bool = False
    ros2_router: str | None = None
    ros_domain_id: int | None = None


@dataclass(frozen=True)
class Job:
    """How a run's parts are carried out: on the node processes of ``pool`` (the job's; None:
    each part starts its own), ended when ``cancel`` is set (a sweep's thread), stability
    warnings printed or (``warn=False``) kept to the trace's events."""

    pool: NodePool | None = None
    cancel: threading.Event | None = None
    warn: bool = True
    # Users who only read (the ROS 2 bridge, orchestrator.ros2): user -> (password, streams).
    readers: dict | None = None
    # Keys those readers subscribe to when ready (BusRun.readers_ready).
    readers_ready: tuple[str, ...] = ()


def _terminate(_signum, _frame):
    raise _Terminated()


def _scenario_paths(args: RunOptions) -> list[Path]:
    if args.scenario:
        return [scenarios.resolve(args.scenario)]
    return [SCENARIO_DIR / f"{name}.toml" for name in PAPER_SCENARIOS]


def _status(line):
    """The live status: a line about a death is shown at once (and kept on a terminal)."""
    return lambda text: line.show(text, final=" died at " in text)


@dataclass(frozen=True)
class RunPlan:
    """What ``skytow run``'s options resolve to before anything starts: each scenario loaded and
    overridden once by the flags (:func:`orchestrator.options.overrides_of`), with the file it
    came from; the strategies; the faults; whether the run is secure; its id and folder."""

    scenarios: tuple[Scenario, ...]
    sources: tuple[str, ...]
    strategies: tuple[str, ...]
    faults: tuple[Fault, ...]
    secure: bool
    run_id: str
    run_dir: Path


@dataclass(frozen=True)
class ExecuteOptions:
    """How :func:`execute` carries a run out and where it leaves it: the run's folder (its name
    is the run id), the file each scenario came from (the summary's ``scenario_file``), the
    faults to inject, extra Zenoh listeners, authentication and access rules, and what it
    prints on stderr (the gain design's progress unless ``quiet``; the live ``status`` line)."""

    run_dir: Path
    sources: tuple[str, ...] = ()
    faults: tuple[Fault, ...] = ()
    listen: tuple[str, ...] = ()
    secure: bool = True
    quiet: bool = True
    status: bool = False

    @property
    def run_id(self) -> str:
        return Path(self.run_dir).name


def plan_run(args: RunOptions) -> RunPlan:
    """``args`` checked and resolved: every mistake (a typo in a scenario, a path through a
    singularity or a negative tension, a fault naming no node, a bad ``--run-id``) fails now,
    before anything starts or is written."""
    from skytow.results.pathcheck import require_feasible

    overrides = overrides_of(args, RUN_FLAGS)
    paths = _scenario_paths(args)
    loaded = []
    for path in paths:
        scenario = scenarios.with_overrides(scenarios.load(path), overrides)
        require_feasible(scenario, source=str(path))
        loaded.append(scenario)
    faults = _faults(args)
    if args.ros2 and args.external_nodes:
        raise UsageError("--ros2 with --external-nodes: the bridge joins a run's own listener; under compose "
                         "use the ros2 profile (docs/ros2.md)")
    for path, scenario in zip(paths, loaded) if args.ros2 else ():
        if not scenario.system_model.ros2_bridge:  # the bridge's topics (a capability of the system)
            raise UsageError(f"--ros2: the ROS 2 bridge's topics are the Fly-Crane's (its load pose and three "
                             f"robots, docs/ros2.md); {Path(path).name} is a {scenario.system.kind}: run it without --ros2")
    run_id = _external_run_id(args) or new_run_id("paper" if not args.scenario else Path(args.scenario).stem)
    secure = False if args.external_nodes else _secure(args)  # external nodes: the router's rules
    return RunPlan(tuple(loaded), tuple(str(path) for path in paths), _strategies(args), tuple(faults), secure,
                   run_id, Path(args.out) / run_id)


def run_scenario(scenario: Scenario, source: str, strategies: tuple[str, ...], options: ExecuteOptions, status,
                 recorded: list | None = None, board=None, job: Job | None = None,
                 outputs: OutputWorker | None = None) -> ScenarioReport:
    """The strategies of one (loaded, overridden) scenario in turn; appends what the recording
    needs to ``recorded``. With a ``board`` (:class:`orchestrator.external.PlanBoard`) the nodes
    are external: each part is announced on it and the orchestrator joins them through the
    router instead of launching them. Otherwise the node processes of ``job.pool`` (the job's)
    serve each part in turn. The nodes get the resolved scenario (the offline ``mu`` in it) once,
    as the part's ``scenario.json``."""
    job = job or Job()
    run_dir = Path(options.run_dir)
    name = scenario.scenario.name
    out = run_dir / name
    out.mkdir(parents=True, exist_ok=True)
    design = build.design_gain(scenario, progress=Progress(f"{name}: mu_hat (19)", quiet=options.quiet))
    resolved = scenarios.with_overrides(scenario, {"control": {"mu": design.mu}})
    build.dynamic_gain(resolved, "online")  # the planner's analysis into the cache before its process starts
    scenario_path = writers.write_scenario(out / "scenario.json", resolved)
    warnings = stability_warnings(resolved, design, strategies)
    for text in warnings.values() if job.warn else ():  # else in the trace's events only
        print(f"skytow run: warning: {name} {text}", file=sys.stderr, flush=True)
    results = {}
    if recorded is not None:  # another system records its own drawing (plant.system.System.drawing)
        model = build.model_for(resolved)  # the Fly-Crane's plant.model.FlyCrane, else the system object
        recorded.append(recording.RecordedScenario(name, model, resolved.q_ref))
    for strategy in strategies:
        part = f"{run_dir.name}-{name}-{strategy}"
        nodes, access = LocalNodes(job.pool, extra_listen=options.listen), None
        if board is not None:
            board.announce(part=part, strategy=strategy, clock=resolved.run.clock, nodes=build.node_names(strategy, resolved),
                           gain_per_s=design.gain_per_s, scenario_json=resolved.to_json())
            # Not launching: BusRun connects to this endpoint (the router) as a client; the
            # router's configuration decides authentication and access there.
            nodes = ExternalNodes(os.environ[ROUTER_ENV], board.gone)
        elif options.secure:
            access = secure_access(resolved, strategy, gain_per_s=design.gain_per_s, run_id=part,
                                   readers=job.readers)
        bus = BusRun(resolved, strategy, gain_per_s=design.gain_per_s, clock=resolved.run.clock,
                     run_id=part, scenario_path=scenario_path,
                     log_dir=out / "logs" / strategy, status=lambda text, n=name: status(f"{n} {text}"),
                     faults=list(options.faults), access=access, nodes=nodes,
                     cancel=job.cancel, readers_ready=job.readers_ready)
        try:
            result = bus.execute()
        except (RunFailure, _Terminated, KeyboardInterrupt) as error:
            # What finished (an earlier strategy, its deaths) stays in the summary.
            error.part = _scenario_report(source, resolved, design, results, out, run_dir) if results else None
            raise
        if strategy in warnings:
            result.trace.events.insert(0, {"t_s": None, "node": "orchestrator", "level": "warning",
                                           "text": warnings[strategy]})
        writers.write_trace_csv(result.trace, out / f"trace-{strategy}.csv",
                                dynamic=result.counters.get("plant", {}).get("behaviour", {}).get("dynamic"))
        results[strategy] = result
        if recorded is not None:
            recorded[-1].traces[strategy] = result.trace
            recorded[-1].counters[strategy] = result.counters
    return _scenario_report(source, resolved, design, results, out, run_dir, outputs)


def _write_plots(out: Path, name: str, title: str, traces: list, tracking: bool) -> None:
    from skytow.results import plots  # matplotlib: a second of import, paid only here

    with OUTPUT_LOCK:  # pyplot keeps its figures in one table: one thread at a time
        plots.figure_5(out / "comparison.png", [(title, traces)])
        if tracking:
            plots.tracking_error(out / "tracking.png", [(name, traces)])
            plots.path_3d(out / "path3d.png", name, traces)


def _scenario_report(source: str, resolved, design, results: dict, out: Path, run_dir: Path,
                     outputs: OutputWorker | None = None) -> ScenarioReport:
    """One scenario's report, from the strategies that finished; its plots are written now or
    (``outputs``) by the output thread."""
    name = resolved.scenario.name
    first = next(iter(results.values())).trace
    title = f"{name}: |e(0)| = {first.error_norm[0]:.3g}, {resolved.run.clock} time"
    tracking_plot = path_plot = None
    traces = [r.trace for r in results.values()]
    if first.reference is not None:
        tracking_plot, path_plot = str(out / "tracking.png"), str(out / "path3d.png")
    _output(outputs, lambda: _write_plots(out, name, title, traces, tracking_plot is not None))
    control = resolved.control
    strategies = {s: StrategyReport.from_summary(
        report.strategy_summary(r, period_s=control.period_s, periods=control.periods, clock=resolved.run.clock,
                                compensation=control.compensation, delay_budget_s=build.delay_budget_s(resolved, s),
                                model=build.model_for(resolved), waypoints=build.waypoints_of(resolved))
        | {"deaths": r.deaths, "rejoins": r.rejoins, "pids": r.pids, "clock_s": r.clock_s}) for s, r in results.items()}
    summary = {
        "scenario": name,
        "scenario_file": source,
        "clock": resolved.run.clock,
        "network": resolved.to_dict()["network"],
        "offline_gain": design.to_dict(),
        **({"online_gain_cap": build.online_cap(resolved)} if resolved.plant.model == "dynamic" else {}),
        "period_s": control.period_s,
        "strategies": None,  # its place among the keys; ScenarioReport.to_dict fills it
        "plot": shown(out / "comparison.png", run_dir.parent),
    } | ({"tracking_plot": shown(Path(tracking_plot), run_dir.parent),
          "path_plot": shown(Path(path_plot), run_dir.parent)} if tracking_plot else {})
    return ScenarioReport(name=name, source=source, clock=resolved.run.clock, period_s=control.period_s,
                                 offline_gain=summary["offline_gain"], strategies=strategies, summary=summary)


def shown(path: Path, out: Path) -> str:
    """``path`` as the user sees it: under compose (``$SKYTOW_OUT_AS``, the host side of the
    results mount ``out``) the host's path, not the container's."""
    host = os.environ.get(OUT_AS_ENV, "").strip()
    if not host:
        return str(path)
    try:
        return str(Path(host) / Path(path).relative_to(out))
    except ValueError:
        return str(path)


def prepare_run_dir(run_dir: Path) -> None:
    """A fresh, empty ``run_dir``: one skytow made before (a fixed ``--run-id``) is replaced,
    so nothing of the previous run stays beside the new one; any other folder is refused."""
    if run_dir.exists():
        if not run_dir.is_dir():
            raise UsageError(f"--run-id: {run_dir} exists and is not a folder; remove it or pick another id")
        entries = list(run_dir.iterdir())
        if entries and not (run_dir / RUN_MARKER).exists() and not (run_dir / "summary.json").exists():
            raise UsageError(f"--run-id: {run_dir} exists and is not a skytow run folder; "
                                "remove it or pick another id")
        # The folder itself stays (under compose it may be a mount point); its contents go.
        for entry in entries:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / RUN_MARKER).write_text("A skytow run folder: replaced by the next run with the same --run-id.\n")


def _strategies(args: RunOptions) -> tuple[str, ...]:
    return strategy_registry.PAPER if args.strategy == "both" else (args.strategy,)


def stability_warnings(scenario, design, strategies) -> dict[str, str]:
    """Strategy -> what the linearised loop (``skytow stability``) says of its gain and delay,
    for the strategies it calls unstable or marginal with the scenario's compensation."""
    from skytow.results import stability

    compensation = scenario.control.compensation
    points = stability.operating_points(scenario, design.tau_o_bar, "k* T = tau_o_bar(mu) (22)")
    return {point.strategy: f"{point.strategy}: {point.verdicts[compensation]['message']}"
            for point in points if point.strategy in strategies and not point.verdicts[compensation]["stable"]}


def _faults(args: RunOptions) -> list[Fault]:
    """``--fault`` parsed, each naming a node that every strategy of the run has (a usage
    error otherwise, before anything starts)."""
    texts = args.fault
    if texts and args.external_nodes:
        raise UsageError("--fault: with --external-nodes this orchestrator starts no node, so it cannot kill "
                            "one; stop or kill its container instead (docker compose kill agent-2)")
    faults = []
    for text in texts:
        try:
            fault = Fault.parse(text)
        except ValueError as error:
            raise UsageError(str(error)) from None
        for strategy in _strategies(args):
            nodes = build.node_names(strategy)
            if fault.node in nodes:
                continue
            if fault.node in build.node_names("online"):
                raise UsageError(f"--fault {text}: there is no {fault.node} in an {strategy} run; "
                                    "add --strategy online")
            raise UsageError(f"--fault {text}: no node {fault.node!r}; the nodes are "
                                f"{', '.join(build.node_names('online'))} (planner: online only)")
        faults.append(fault)
    return faults


def _secure(args: RunOptions) -> bool:
    """Authentication and access rules unless ``--insecure`` (or ``$SKYTOW_SECURE=0``)."""
    return secure_of(insecure=args.insecure, secure=args.secure)


def secure_of(*, insecure: bool = False, secure: bool | None = None) -> bool:
    """Authentication and access rules unless ``insecure`` (or ``$SKYTOW_SECURE=0``); ``secure``
    forces them."""
    if insecure:
        return False
    if secure:
        return True
    try:
        return access.secure_from_env()
    except access.AccessConfigError as error:
        raise UsageError(str(error)) from None


def _deaths_failure(parts: list[ScenarioReport]) -> str | None:
    """One line naming every node that died, and when; None if none did."""
    deaths = [f"{death['node']} at t = {death['t_s']:.4f} s ({part.name} {strategy}, {death['clock']} time)"
              for part in parts for strategy, one in part.strategies.items() for death in one.deaths]
    return f"node(s) died: {'; '.join(deaths)}" if deaths else None


def _external_run_id(args: RunOptions) -> str | None:
    """``--run-id`` checked; with ``--external-nodes`` it is required, and so is the router."""
    run_id, external = args.run_id, args.external_nodes
    if run_id is not None:
        try:
            node_key(run_id)
        except SessionConfigError:
            raise UsageError(f"--run-id: expected one word of letters, digits, '-' or '_', got {run_id!r}") from None
    if external and run_id is None:
        raise UsageError("--external-nodes: give --run-id ID, the id the node services were started with")
    if external and not os.environ.get(ROUTER_ENV, "").strip():
        raise UsageError(f"--external-nodes: set {ROUTER_ENV}=tcp/HOST:7447, the Zenoh router the nodes connect to")
    return run_id


def run_command(args: RunOptions) -> int:
    """``skytow run``; with ``--exit-file PATH`` its exit status is also written there, on every
    way out (a usage error, a crash, a signal), for whoever waits on it (the compose router)."""
    exit_file = args.exit_file
    if not exit_file:
        return _run_command(args)
    status = EXIT_FAILED
    try:
        status = _run_command(args)
    except (UsageError, ScenarioError):
        status = 2  # cli.EXIT_USAGE: main() prints the error
        raise
    except KeyboardInterrupt:
        status = 130
        raise
    finally:
        Path(exit_file).write_text(f"{status}\n")
    return status


def _run_command(args: RunOptions) -> int:
    plan = plan_run(args)
    prepare_run_dir(plan.run_dir)
    options = ExecuteOptions(run_dir=plan.run_dir, sources=plan.sources, faults=plan.faults, listen=args.listen,
                             secure=plan.secure, quiet=args.quiet, status=not (args.quiet or args.json))
    if args.external_nodes:
        from skytow.orchestrator.external import PlanBoard

        # The board's token goes last: the node services exit once the results are written,
        # and the orchestrator once they (and the router) are gone.
        with PlanBoard(plan.run_id) as board:
            status = _report(args, execute(plan.scenarios, plan.strategies, options, board=board))
            board.finish(status, args.exit_file)
            return status
    # One process per node kind for the whole job, started now (their imports overlap with
    # the gain design): each serves every part that needs it.
    with NodePool() as pool, contextlib.ExitStack() as stack:
        readers = None
        if args.ros2:  # the ROS 2 bridge beside the run (docs/ros2.md)
            from skytow.orchestrator import ros2

            endpoint, readers = stack.enter_context(ros2.bridge(router=args.ros2_router, domain=args.ros_domain_id,
                                                                secure=plan.secure, log_dir=plan.run_dir / "logs"))
            options = dataclasses.replace(options, listen=(*options.listen, endpoint))
        # One agent per agent of each scenario's system.
        pool.prestart(dict.fromkeys(name for scenario in plan.scenarios for strategy in plan.strategies
                                    for name in build.node_names(strategy, scenario)), plan.run_dir / "logs")
        ready = (ros2.READY_KEY,) if args.ros2 else ()
        job = Job(pool, readers=readers, readers_ready=ready)
        return _report(args, execute(plan.scenarios, plan.strategies, options, job))


def run_in_process(args: RunOptions, pool: NodePool, cancel: threading.Event | None = None) -> RunResult:
    """What ``skytow run`` does for ``args``, run inside this process (a thread of a sweep, the
    bench) on the node processes of ``pool``, printing nothing but the gain design's progress
    (unless ``quiet``; a stability warning goes to the trace's events only); ``cancel`` set ends
    it (failed, "stopped"). The run folder is the one the command would write."""
    plan = plan_run(args)
    prepare_run_dir(plan.run_dir)
    options = ExecuteOptions(run_dir=plan.run_dir, sources=plan.sources, faults=plan.faults, listen=args.listen,
                             secure=plan.secure, quiet=args.quiet)
    return execute(plan.scenarios, plan.strategies, options, Job(pool, cancel, warn=False))


def _report(args: RunOptions, result: RunResult) -> int:
    """The run's table (or with ``--json`` its summary) on stdout, its error on stderr; its exit status."""
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        _print_human(result.to_dict())
    if result.error:
        print(f"skytow run: {result.error}", file=sys.stderr)
    return result.exit_status


def execute(scenario: Scenario | Sequence[Scenario], strategies: Sequence[str], options: ExecuteOptions,
            job: Job | None = None, *, board=None) -> RunResult:
    """A run as a library call: each scenario (loaded and overridden: :func:`plan_run`, or a
    sweep's cell) with each of ``strategies``, as real node processes over Zenoh, leaving
    ``options.run_dir`` (made by :func:`prepare_run_dir`) as ``skytow run`` does; the typed
    result. ``job``: whose node processes serve the parts (None: each part starts its own), a
    cancel event, readers; ``board``: the nodes are external (compose)."""
    job = job or Job()
    loaded = [scenario] if isinstance(scenario, Scenario) else list(scenario)
    sources = tuple(options.sources) or tuple("(given)" for _ in loaded)
    strategies = tuple(strategies)
    run_dir = Path(options.run_dir)
    run_id = options.run_id
    line = StatusLine(quiet=not options.status)
    status, clear = _status(line), line.clear
    # A signal stops the run in the main thread; a sweep's thread is stopped by its cancel event.
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    start = time.perf_counter()
    design_cache.take_computed()  # what this run computes of the gain design, below
    parts, recorded, failure = [], [], None
    # The recording is written scenario by scenario as each ends; its traces are then dropped.
    writer = recording.RecordingWriter(run_dir / recording.RECORDING_NAME, recording_id=run_id)
    outputs = OutputWorker()  # the plots and the recording, while the next scenario runs

    def record(part) -> None:
        with OUTPUT_LOCK:  # one thread of a sweep at a time through rerun and pyplot
            writer.add(part)

    try:
        for one, source in zip(loaded, sources):
            parts.append(run_scenario(one, source, strategies, options, status, recorded, board, job, outputs))
            while recorded:
                outputs.submit(functools.partial(record, recorded.pop(0)))
    except RunFailure as error:
        failure = str(error)
        parts += [error.part] if getattr(error, "part", None) else []
    except (_Terminated, KeyboardInterrupt) as error:
        failure = "stopped by a signal; every node was stopped"
        parts += [error.part] if getattr(error, "part", None) else []
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
        clear()
        outputs.finish()
    died = _deaths_failure(parts)
    if died:
        failure = died if failure is None else f"{died}; then: {failure}"
    diverged = [f"{part.name} {strategy} ({one.status_reason})" for part in parts
                for strategy, one in part.strategies.items() if one.status == report.STATUS_DIVERGED]
    status_word = "failed" if failure else report.STATUS_DIVERGED if diverged else report.STATUS_OK
    # What completed is recorded even when a later part failed.
    with OUTPUT_LOCK:
        for part in recorded:
            writer.add(part)
        rrd = writer.close()
    bus = busrecord.write_run_mcap(run_dir)  # the parts that recorded their bus, even when a later one failed
    out = run_dir.parent
    seen = {"run_dir": shown(run_dir, out)} | ({} if rrd is None else {"recording": shown(rrd, out)}) \
        | ({} if bus is None else {"bus_recording": shown(bus, out)})
    result = RunResult(run_id=run_id, run_dir=run_dir, wall_s=time.perf_counter() - start, status=status_word,
                       exit_status=EXIT_NODE_DIED if died else EXIT_FAILED if failure else EXIT_DIVERGED if diverged
                       else 0, error=failure or (f"diverged: {'; '.join(diverged)}" if diverged else None),
                       scenarios=parts, recording=rrd, bus_recording=bus,
                       gain_design=_gain_design_note(design_cache.take_computed()), shown=seen)
    writers.write_summary(run_dir, result)
    return result




def cap_text(gain: dict) -> str:
    """The dynamic plant's gain cap as the status line says it (``system.build.GainDesign.cap_text``)."""
    from skytow.system.build import GainDesign

    return GainDesign(**gain).cap_text()


def _gain_design_note(computed: list[dict]) -> dict:
    """The gain design's cache as this run used it: the folder (None when disabled) and the
    estimates it had to compute (each with its seconds: what a later run no longer pays)."""
    return {"cache": str(design_cache.cache_dir() / design_cache.SUBFOLDER) if design_cache.enabled() else None,
            "computed": computed, "computed_s": sum(item["elapsed_s"] for item in computed)}


def _gain_design_line(note: dict | None, parts: list[dict]) -> str | None:
    estimated = [part for part in parts if part["offline_gain"]["source"] == "estimate"]
    if not note or not estimated:
        return None
    if note["cache"] is None:
        return (f"gain design: mu_hat (19) computed in {note['computed_s']:.2f} s "
                f"(the cache is off: {design_cache.NO_CACHE_ENV} is set)")
    if note["computed"]:
        return (f"gain design: mu_hat (19) computed in {note['computed_s']:.2f} s, the first run's extra cost "
                f"({len(note['computed'])} estimate(s), now cached in {note['cache']}/: a later run reads them)")
    return (f"gain design: mu_hat (19) read from the cache {note['cache']}/ "
            f"(remove the folder to clear it; {design_cache.NO_CACHE_ENV}=1 to compute it every run)")


def _print_human(summary: dict) -> None:
    rows = [(part["scenario"], s) for part in summary["scenarios"] for s in part["strategies"].values()]
    if rows:
        print(report.comparison_table(rows))
        for line in report.compensation_lines(rows) + report.wall_lines(rows) + report.plant_lines(rows):
            print(line)
    for part in summary["scenarios"]:
        gain = part["offline_gain"]
        print(f"{part['scenario']}: offline k* = {gain['gain_per_s']:.4g} 1/s from mu = {gain['mu']:.4g} "
              f"({gain['source']}); plot {part['plot']}"
              + (f", tracking plot {part['tracking_plot']}" if part.get("tracking_plot") else "")
              + (f", path plot {part['path_plot']}" if part.get("path_plot") else ""))
        if gain.get("dynamic_cap_per_s") is not None:
            print(f"{part['scenario']}: {cap_text(gain)}")
        if part.get("online_gain_cap"):
            caps = part["online_gain_cap"]["kt_cap"]
            print(f"{part['scenario']}: online k_h T capped where the load is by the dynamic plant: {caps[-1]:.3g} at q0 "
                  f"to {caps[0]:.3g} near q^r")
    line = _gain_design_line(summary.get("gain_design"), summary["scenarios"])
    if line:
        print(line)
    if summary.get("recording"):
        print(f"recording {summary['recording']} (open it with: skytow view {summary['run_dir']})")
    if summary.get("bus_recording"):
        print(f"bus {summary['bus_recording']} (replay it with: skytow replay {summary['run_dir']})")
    print(f"run {summary['run_id']}: {summary['wall_s']:.1f} s, results in {summary['run_dir']}/ (summary.json)")


__all__ = ["RunOptions", "RunPlan", "ExecuteOptions", "plan_run", "execute", "run_in_process", "run_command",
           "RunResult", "ScenarioError", "UsageError"]
