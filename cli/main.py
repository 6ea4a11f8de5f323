"""The ``skytow`` command line.

    skytow gain --radius R [--samples N] [--seed S] [--period T] [--json]
    skytow simulate [SCENARIO.toml] [--strategy continuous|offline|online] [--q0 ...] ...
    skytow figures [--out DIR]
    skytow run [SCENARIO.toml] [--strategy offline|online|both] [--clock sim|wall] ...
    skytow sweep [SCENARIO.toml] --latency-ms 0,5,10,20 --loss 0,0.1,0.3,0.5 [--loss-model ...] ...
    skytow bench [--quick] [--json] [--only GROUPS]
    skytow stability [SCENARIO.toml] [--latency-ms L] [--delay-budget-ms X] [--delay-uncertainty-ms U] ...
    skytow node plant|sensor|agent|planner [--index i] --scenario FILE ...
    skytow access [DIR] [--new-passwords]

Every mistake a user can make on the command line (an unknown key, a bad ``--q0``, a missing
file) ends with one line on stderr that says what was wrong and how to fix it, and exit
status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np

from skytow.nodes.main import add_arguments as node_arguments
from skytow.results.progress import Progress
from skytow.system.errors import UsageError
from skytow.system.scenario import DEFAULT_SCENARIO, ScenarioError, strategies as scenario_strategies
from skytow.transport import strategy as strategies

EXIT_USAGE = 2  # system.errors.EXIT_USAGE: a UsageError or a ScenarioError
# Where `skytow access` writes (from the folder of docker-compose.yml) and the override looks.
DEFAULT_ACCESS_DIR = "deploy/secure"
PAPER_SCENARIOS = ("paper-near", "paper-far")
PLANT_CHOICES = ("kinematic", "dynamic")
PLANT_HELP = ("the plant: kinematic (the paper's ideal velocity-controlled robots) or dynamic (masses, "
              "elastic cables that can go slack, thrust limits, an inner loop; [plant] in the scenario)")


def options_of(kind, args: argparse.Namespace):
    """The frozen options object ``kind`` of a command from its parsed arguments: an option not
    given (None) takes the object's default, and lists (repeatable options) become tuples, so
    nothing below the CLI sees argparse."""
    values = {}
    for field in dataclasses.fields(kind):
        value = getattr(args, field.name)
        if value is None and field.default is not dataclasses.MISSING:
            value = field.default
        values[field.name] = tuple(value) if isinstance(value, list) else value
    return kind(**values)


_COUNTS = {3: "three", 6: "six", 9: "nine"}


def parse_q0(text: str, system=None) -> list[float]:
    """``--q0``: the configuration of the scenario's system (``system``; None: the default
    system's), in the order and units of its coordinates."""
    if system is None:
        from skytow.plant.system import default_system

        system = default_system()
    count, names = system.n_q, ",".join(system.q_names)
    units = " and ".join(dict.fromkeys(system.q_units))
    spelled = _COUNTS.get(count, str(count))
    parts = [part.strip() for part in text.split(",")]
    try:
        values = [float(part) for part in parts]
    except ValueError:
        raise UsageError(
            f"--q0: expected {spelled} comma-separated numbers ({names} in {units}), got {text!r}"
        ) from None
    if len(values) != count or not all(np.isfinite(values)):
        raise UsageError(f"--q0: expected {spelled} finite numbers ({', '.join(dict.fromkeys(system.q_units))}), "
                            f"got {len(values)}: {text!r}")
    return values


def _system_of(path: str | None):
    """The system of the scenario at ``path``, for ``--q0``."""
    return load_scenario(path, {}).system_model


def load_scenario(path: str | None, overrides: dict):
    from skytow.system.scenario import load_with_overrides

    return load_with_overrides(path, overrides)


# -- skytow gain --------------------------------------------------------------------------
def cmd_gain(args) -> int:
    from skytow.agents.gain import estimate_mu, estimate_mu_system, offline_gain_per_s, rho, tau_o_bar, tau_s_bar
    from skytow.plant.system import DEFAULT_KIND

    for name, value, ok in (("--radius", args.radius, args.radius > 0), ("--samples", args.samples, args.samples >= 1),
                            ("--period", args.period, args.period > 0), ("--seed", args.seed, args.seed >= 0)):
        if not (ok and np.isfinite(value)):
            raise UsageError(f"{name}: expected a positive number{' or 0' if name == '--seed' else ''}, got {value}")
    scenario = load_scenario(getattr(args, "scenario", None), {})
    progress = Progress("mu_hat (19)", quiet=args.json)
    system = scenario.system_model
    if system.mu_kernel is not None:  # the system's own batch of (19) (the Fly-Crane's: the paper's digits)
        estimate = estimate_mu(system.mu_kernel, scenario.q_ref, radius=args.radius, samples=args.samples,
                               seed=args.seed, progress=progress)
    else:
        estimate = estimate_mu_system(system, scenario.q_ref, radius=args.radius,
                                      samples=args.samples, seed=args.seed, progress=progress)
    mu = estimate.mu_hat
    result = {
        "mu_hat": mu, "tau_s_bar": tau_s_bar(mu), "tau_o_bar": tau_o_bar(mu), "rho": rho(mu),
        "k": offline_gain_per_s(mu, args.period), "period_s": args.period,
        "samples": args.samples, "seed": args.seed, "radius": args.radius,
    }
    if args.json:
        print(json.dumps(result))
        return 0
    system = "" if scenario.system.kind == DEFAULT_KIND else f" ({scenario.system.kind}, q^r = {scenario.q_ref.tolist()})"
    print(f"offline gain design (Sec. IV-A) for the ball of radius r = {args.radius} around q^r{system}")
    print(f"  mu_hat     = {mu:.6f}   (19), {args.samples} samples, seed {args.seed}, {estimate.elapsed_s:.1f} s")
    print(f"  tau_s_bar  = {result['tau_s_bar']:.6f}   (21)")
    print(f"  tau_o_bar  = {result['tau_o_bar']:.6f}   (25)")
    print(f"  rho        = {result['rho']:.6f}   (26)")
    print(f"  k*         = {result['k']:.6f} 1/s   (22), T = {args.period} s")
    return 0


# -- skytow simulate -----------------------------------------------------------------------
def cmd_simulate(args) -> int:
    from skytow.system import build, simulate
    from skytow.results import plots, report
    from skytow.results.writers import write_json, write_scenario, write_trace_csv

    from skytow.orchestrator.options import SIMULATE_FLAGS, overrides_of

    overrides = overrides_of(args, SIMULATE_FLAGS)
    if args.q0:
        overrides["initial"] = {"q0": tuple(parse_q0(args.q0, _system_of(args.scenario)))}
    scenario = load_scenario(args.scenario, overrides)
    strategy = scenario.control.strategy
    from skytow.results.pathcheck import require_feasible

    require_feasible(scenario, source=args.scenario or "scenario")
    design, plant_stats = None, {}
    if strategy == "continuous" and scenario.has_path:
        raise UsageError("--strategy continuous: the continuous law (8) regulates to [reference] and has no path "
                            "tracking; use --strategy offline or online with [path]")
    if strategy == "continuous":
        if scenario.plant.model != "kinematic":
            raise UsageError("--plant dynamic: the continuous strategy (8) is the kinematic plant's; "
                                "use --strategy offline or online")
        trace = simulate.simulate_continuous(scenario)
    else:
        design = build.design_gain(scenario, progress=Progress("mu_hat (19)", quiet=args.json))
        trace, runners = simulate.simulate_sampled(scenario, strategy, design.gain_per_s)
        plant_stats = runners["plant"].behaviour.stats()
    plant = report.plant_summary(plant_stats, trace.q, build.model_for(scenario), p=trace.p, t_s=trace.t_s)
    result = trace.to_dict() | {"scenario": scenario.scenario.name,
                                "offline_gain": design.to_dict() if design else None,
                                "time_to_1e-6_s": trace.time_to_error_s(),
                                "plant": plant, "tensions_n": plant["tensions_n"],
                                "slack_events": plant["slack_events"]}
    if trace.reference is not None:
        result["tracking"] = report.tracking_summary(trace.tracking_error, cover_s=trace.time_to_cover_s())
    if build.waypoints_of(scenario) is not None:
        result["waypoints"] = report.waypoint_summary(trace.q, trace.t_s, *build.waypoints_of(scenario))
    # The verdict skytow run gives a strategy (results.report.strategy_status), and its exit status.
    # (in waypoint mode on the error to the active waypoint, as there)
    result["status"], result["status_reason"] = report.strategy_status(
        result["waypoints"]["error"] if "waypoints" in result else trace.error_norm, trace.events,
        build.system_for(scenario).divergence_bound)  # the system's bound, as run's report takes it
    result["events"] = trace.events
    exit_status = 0
    if result["status"] == report.STATUS_DIVERGED:
        from skytow.orchestrator.runs import EXIT_DIVERGED

        exit_status = EXIT_DIVERGED
        print(f"skytow simulate: diverged: {scenario.scenario.name} {strategy} ({result['status_reason']})",
              file=sys.stderr)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_scenario(out / "scenario.json", scenario)
        write_json(out / "trace.json", result)
        write_trace_csv(trace, out / "trace.csv", dynamic=plant.get("dynamic"))
        plots.figure_5(out / "error.png", [(scenario.scenario.name, [trace])])
    if args.out and trace.reference is not None:
        plots.tracking_error(out / "tracking.png", [(scenario.scenario.name, [trace])])
        plots.path_3d(out / "path3d.png", scenario.scenario.name, [trace])
    if args.json:
        print(json.dumps(result))
        return exit_status
    plant_note = "" if scenario.plant.model == "kinematic" else f", dynamic plant (w_n = {scenario.plant.inner_loop_rad_s:g} rad/s)"
    print(f"{scenario.scenario.name}: {strategy}, T = {scenario.control.period_s} s, "
          f"{scenario.control.periods} periods{plant_note}")
    if strategy != "continuous" and scenario.control.compensation != "none":
        print(f"  compensation {scenario.control.compensation}: commands apply at t_h + "
              f"{1e3 * build.delay_budget_s(scenario, strategy):.4g} ms (the delay budget)")
    if design is not None and strategy == "offline":
        print(f"  offline gain k* = {design.gain_per_s:.4f} 1/s (mu = {design.mu:.4f}, {design.source})")
    if design is not None and design.cap_text() is not None:
        print(f"  {design.cap_text()}")
        if strategy == "online":
            caps = build.online_cap(scenario)["kt_cap"]
            print(f"  online k_h T capped where the load is by the dynamic plant: {caps[-1]:.3g} at q0 to {caps[0]:.3g} "
                  "near q^r")
    errors = trace.error_norm
    print(f"  |e(0)| = {errors[0]:.4g}   |e(NT)| = {errors[-1]:.4g}   "
          f"time to |e| < 1e-6: {_seconds(trace.time_to_error_s())}")
    why = result["status_reason"]
    print(f"  status: {result['status']}" + (f": {why}" if why else ""))
    if trace.reference is not None:
        figures = result["tracking"]
        print(f"  tracking |q - q^d|: rms {figures['rms']:.3g}, max {figures['max']:.3g}, steady {figures['steady']:.3g}, "
              f"time to cover the path: {_seconds(figures['cover_s'])}")
    if "waypoints" in result:
        print("  " + report.waypoint_line(result["waypoints"]))
    if plant["model"] == "dynamic":
        smallest = min(t for t in plant["min_tension_n"] if t is not None)
        print(f"  min tension {smallest:.3g} N, thrust saturated {100 * max(plant['thrust_saturated_fraction']):.0f}% "
              f"of the time, tracking lag max {max(plant['tracking_lag_max_m']):.3g} m")
    for line in report.plant_lines([(scenario.scenario.name, {"strategy": strategy, "plant": plant})]):
        print("  " + line)
    if args.out:
        print(f"  wrote {args.out}/trace.csv, trace.json, error.png" + (", tracking.png, path3d.png" if trace.reference is not None else ""))
    return exit_status


# -- skytow path check --------------------------------------------------------------------
def cmd_path(args) -> int:
    from skytow.results import pathcheck

    scenario = load_scenario(args.scenario, {})
    report = pathcheck.check_path(scenario)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print("\n".join(report.lines(scenario.scenario.name)))
    return 0 if report.ok else 1


def _seconds(value: float | None) -> str:
    return "never" if value is None else f"{value:.2f} s"


# -- skytow figures ------------------------------------------------------------------------
def cmd_figures(args) -> int:
    from skytow.system import build, simulate
    from skytow.results import plots
    from skytow.system import scenario as scenarios

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    panels, marks = [], {}
    for name in PAPER_SCENARIOS:
        scenario = scenarios.load(DEFAULT_SCENARIO.parent / f"{name}-online.toml")
        design = build.design_gain(scenario, progress=Progress(f"mu_hat (19), r = {scenario.control.radius}"))
        marks[f"mu_hat(r={scenario.control.radius}) = {design.mu:.3f}"] = design.mu
        traces = [simulate.simulate_sampled(scenario, strategy, design.gain_per_s)[0] for strategy in ("offline", "online")]
        title = f"|e(0)| = {traces[0].error_norm[0]:.3f}, mu_hat = {design.mu:.3f} (r = {scenario.control.radius})"
        panels.append((title, traces))
    fig4 = plots.figure_4(out / "fig4-gain-design.png", mu_marks=marks)
    fig5 = plots.figure_5(out / "fig5-error-offline-vs-online.png", panels)
    print(f"wrote {fig4}\nwrote {fig5}")
    return 0


# -- skytow bench --------------------------------------------------------------------------
def cmd_bench(args) -> int:
    from skytow.bench import BenchOptions, bench_command

    return bench_command(options_of(BenchOptions, args))


# -- skytow stability ----------------------------------------------------------------------
def cmd_stability(args) -> int:
    from skytow.results.stability import StabilityOptions, stability_command

    return stability_command(options_of(StabilityOptions, args), progress=lambda label: Progress(label, quiet=args.json))


# -- skytow node ---------------------------------------------------------------------------
def cmd_node(args) -> int:
    from skytow.nodes.main import NodeOptions, run_node

    return run_node(NodeOptions.from_arguments(args))


# -- skytow view ---------------------------------------------------------------------------
def cmd_view(args) -> int:
    from skytow.results.view import view_command

    return view_command(args.run_dir, screenshot=args.screenshot, window_size=args.window_size)


# -- skytow access -------------------------------------------------------------------------
def cmd_access(args) -> int:
    from skytow.orchestrator.external import write_compose_access

    owner = None
    if args.owner is not None:
        uid, _, gid = args.owner.partition(":")
        if not (uid.isdigit() and gid.isdigit()):
            raise UsageError(f"--owner: expected UID:GID in digits, like 1000:1000, got {args.owner!r}")
        owner = (int(uid), int(gid))
    from skytow.plant.system import canonical_kind

    if args.system is not None:  # $SKYTOW_SYSTEM is not checked by argparse's choices
        try:
            canonical_kind(args.system)
        except ValueError as error:
            raise ScenarioError(f"--system (or $SKYTOW_SYSTEM): {error}") from None
    if args.compose_override:  # the override that runs the system's agents beyond docker-compose.yml's
        from skytow.orchestrator.external import compose_override, compose_override_name

        if args.system is None:
            raise ScenarioError("--compose-override: name the system, --system KIND (or $SKYTOW_SYSTEM)")
        try:
            text = compose_override(args.system)
        except ValueError as error:
            raise ScenarioError(f"--compose-override: {error}") from None
        path = Path(compose_override_name(canonical_kind(args.system)))
        path.write_text(text)
        print(f"wrote {path}\nthen: " + text.split("#   ", 1)[1].split("\n", 1)[0])
        return 0
    written = write_compose_access(args.directory, new_passwords=args.new_passwords, volume=args.compose_volume,
                                   owner=owner, system=args.system)
    if args.compose_volume:
        return 0
    for path in written:
        print(f"wrote {path}")
    hint = "" if Path(args.directory) == Path(DEFAULT_ACCESS_DIR) else f"SKYTOW_ACCESS_DIR={args.directory} "
    print(f"then: {hint}docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build "
          "--abort-on-container-exit --exit-code-from orchestrator")
    return 0


# -- skytow run ----------------------------------------------------------------------------
def cmd_run(args) -> int:
    from skytow.orchestrator.runs import RunOptions, run_command

    return run_command(options_of(RunOptions, args))


# -- skytow replay ---------------------------------------------------------------------------
def cmd_replay(args) -> int:
    from skytow.orchestrator.replay import replay_command

    return replay_command(args.run_dir, node=args.node, part=args.part, as_json=args.json)


# -- skytow bag ----------------------------------------------------------------------------
def cmd_bag(args) -> int:
    from skytow.results.rosbag import bag_command

    return bag_command(args.run_dir, args.out)


# -- skytow sweep --------------------------------------------------------------------------
def cmd_sweep(args) -> int:
    from skytow.orchestrator.sweep import SweepOptions, sweep_command

    return sweep_command(options_of(SweepOptions, args))


# -- argument parsing ----------------------------------------------------------------------
def version_text() -> str:
    """``skytow 0.1.0 (wire schema 3, control plane 2)``: the build, and the two versions a
    node and its orchestrator must share."""
    from importlib import metadata

    from skytow.transport.codec import SCHEMA_VERSION
    from skytow.transport.control import CONTROL_VERSION

    try:
        version = metadata.version("skytow")
    except metadata.PackageNotFoundError:
        version = "(not installed)"
    return f"skytow {version} (wire schema {SCHEMA_VERSION}, control plane {CONTROL_VERSION})"


class _VersionAction(argparse.Action):
    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


def command_list(usage: str, commands: tuple[tuple[str, str], ...]) -> str:
    """The usage line and every command with its one-line help (what a bare ``skytow`` prints)."""
    width = max(len(name) for name, _ in commands)
    lines = [usage.rstrip(), "", "commands:"] + [f"  {name:<{width}}  {text}" for name, text in commands]
    lines += ["", "skytow COMMAND --help lists a command's options; skytow --version says the build."]
    return "\n".join(lines)


def _compensation_arguments(command: argparse.ArgumentParser, *, axis: bool = False) -> None:
    if axis:
        command.add_argument("--compensation",
                             help="delay compensation: none, predict or none,predict (default none)")
    else:
        command.add_argument("--compensation", choices=("none", "predict"),
                             help="delay compensation: none (apply on arrival) or predict (apply at t_h + the "
                                  "delay budget, on the configuration predicted for then)")
    command.add_argument("--delay-budget-ms", type=float, metavar="MS",
                         help="the loop's delay budget d (default: the network's bound, see docs)")


def _length_and_output_arguments(command: argparse.ArgumentParser, what: str, *, json_help: str,
                                 quiet_help: str) -> None:
    """``--periods``, ``--period``, ``--plant``, ``--out``, ``--json`` and ``--quiet`` of a run or a sweep."""
    command.add_argument("--periods", type=int, help="number of sampling periods N")
    command.add_argument("--period", type=float, help="sampling period T in s")
    command.add_argument("--plant", choices=PLANT_CHOICES, help=PLANT_HELP)
    command.add_argument("--out", default="runs", help=f"runs folder (default runs/); the {what} goes in <out>/<{what}-id>")
    command.add_argument("--json", action="store_true", help=json_help)
    command.add_argument("--quiet", action="store_true", help=quiet_help)


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(
        prog="skytow",
        description="Cooperative aerial load transport over sampled, imperfect networks (the Fly-Crane).",
    )
    top.add_argument("--version", action=_VersionAction, help="print the version and the wire and control-plane "
                                                               "schema versions, and exit")
    sub = top.add_subparsers(dest="command", metavar="COMMAND")
    commands = []

    def command(name: str, text: str) -> argparse.ArgumentParser:
        commands.append((name, text))
        return sub.add_parser(name, help=text, description=text)

    gain = command("gain", "design the offline gain k* (Sec. IV-A) for a ball of radius R")
    gain.add_argument("scenario", nargs="?", help="scenario TOML whose system and q^r to design for "
                                                  "(default: the paper's Fly-Crane)")
    gain.add_argument("--radius", type=float, required=True, help="radius r of the ball B_r(q^r) (rad and m)")
    gain.add_argument("--samples", type=int, default=2000, help="samples for mu_hat (19) (default 2000)")
    gain.add_argument("--seed", type=int, default=0, help="seed of the sample stream (default 0)")
    gain.add_argument("--period", type=float, default=0.01, help="sampling period T in s (default 0.01)")
    gain.add_argument("--json", action="store_true", help="print one JSON object")
    gain.set_defaults(func=cmd_gain)

    sim = command("simulate", "the closed loop in one process")
    sim.add_argument("scenario", nargs="?", help=f"scenario TOML (default {DEFAULT_SCENARIO.name})")
    sim.add_argument("--strategy", choices=scenario_strategies())
    sim.add_argument("--q0", help="initial configuration: comma-separated numbers in the order and units of the "
                                  "scenario's system (the Fly-Crane's nine, rad and m)")
    gain_source = sim.add_mutually_exclusive_group()
    gain_source.add_argument("--mu", type=float, help="offline gain from this mu (skips the estimate)")
    gain_source.add_argument("--radius", type=float, help="estimate mu_hat on the ball of this radius")
    sim.add_argument("--periods", type=int, help="number of sampling periods N")
    sim.add_argument("--period", type=float, help="sampling period T in s")
    sim.add_argument("--plant", choices=PLANT_CHOICES, help=PLANT_HELP)
    sim.add_argument("--latency-ms", type=float, help="wireless latency per hop (ms)")
    sim.add_argument("--loss", type=float, help="wireless loss probability")
    sim.add_argument("--seed", type=int, help="network seed")
    _compensation_arguments(sim)
    sim.add_argument("--json", action="store_true", help="print one JSON object (the trace)")
    sim.add_argument("--out", help="write trace.csv, trace.json, scenario.json and error.png here")
    sim.set_defaults(func=cmd_simulate)

    figures = command("figures", "reproduce the paper's Fig. 4 and Fig. 5 as PNG")
    figures.add_argument("--out", default="runs/figures", help="output folder (default runs/figures)")
    figures.set_defaults(func=cmd_figures)

    run = command("run", "a scenario as real processes over Zenoh (default: the paper's comparison)")
    run.add_argument("scenario", nargs="?", help="scenario TOML (default: the paper's two initial conditions)")
    run.add_argument("--strategy", choices=(*strategies.names(), "both"), default="both")
    run.add_argument("--clock", choices=("sim", "wall"), help="sim (deterministic, fast) or wall (real time)")
    run.add_argument("--latency-ms", type=float, help="wireless latency, fixed part (ms)")
    run.add_argument("--jitter-ms", type=float, help="wireless latency jitter (ms)")
    run.add_argument("--jitter-dist", choices=("uniform", "normal", "exponential"))
    run.add_argument("--loss", type=float, help="wireless loss probability (or stationary rate)")
    run.add_argument("--loss-model", choices=("bernoulli", "gilbert-elliott"))
    run.add_argument("--duplicate", type=float, help="probability that a delivered message arrives twice")
    run.add_argument("--hold", choices=("period", "last"), help="command hold policy")
    _compensation_arguments(run)
    run.add_argument("--seed", type=int, help="network seed (every loss and delay draw derives from it)")
    _length_and_output_arguments(run, "run", json_help="print the summary as one JSON object",
                                 quiet_help="no live status on stderr")
    run.add_argument("--fault", action="append", metavar="ACTION:NODE@SECONDS",
                     help="inject a fault: kill:agent-1@0.2 (kill -9 at t = 0.2 s), restart:agent-1@0.3 (repeatable)")
    run.add_argument("--listen", action="append", metavar="ENDPOINT",
                     help="also listen on this Zenoh endpoint (repeatable), e.g. tcp/10.0.0.1:7447")
    security = run.add_mutually_exclusive_group()
    security.add_argument("--secure", action="store_true", default=None,
                          help="Zenoh user/password authentication and access-control rules (the default)")
    security.add_argument("--insecure", action="store_true",
                          help="no authentication, no access rules: anyone reaching the listener may put any "
                               "message (also: SKYTOW_SECURE=0)")
    run.add_argument("--exit-file", metavar="PATH",
                     help="also write the exit status to PATH, however the run ends (docker compose)")
    run.add_argument("--run-id", help="use this run id (results in <out>/<run-id>, replaced if present)")
    run.add_argument("--record-bus", action="store_true", default=None,
                     help="write runs/<id>/bus.mcap: every message as sent and as delivered (sim time; "
                          "also [record] bus = true); see 'skytow replay'")
    run.add_argument("--external-nodes", action="store_true",
                     help="start no nodes: wait for 'skytow node KIND --external --run-id ID' services, "
                          "through the router in $SKYTOW_ZENOH_ROUTER (docker compose)")
    run.add_argument("--ros2", action="store_true", default=None,
                     help="also start the ROS 2 bridge: the run's streams as ROS 2 topics over rmw_zenoh "
                          "(docs/ros2.md)")
    run.add_argument("--ros2-router", metavar="ENDPOINT",
                     help="with --ros2: the ROS 2 Zenoh router (default tcp/127.0.0.1:7447, rmw_zenohd's)")
    run.add_argument("--ros-domain-id", type=int, help="with --ros2: the ROS domain id (default $ROS_DOMAIN_ID or 0)")
    run.set_defaults(func=cmd_run)

    view = command("view", "open a run's Rerun recording in the viewer")
    view.add_argument("run_dir", help="a run folder (runs/<id>) or its recording.rrd")
    view.add_argument("--screenshot", help="render headless to this PNG instead of opening a window")
    view.add_argument("--window-size", default="1600x900", help="viewer size for --screenshot (default 1600x900)")
    view.set_defaults(func=cmd_view)

    replay = command("replay", "feed a recorded run's nodes their recorded inputs (bus.mcap) and compare what "
                               "they send, bit for bit")
    replay.add_argument("run_dir", help="a run folder recorded with --record-bus (runs/<id>) or its bus.mcap")
    replay.add_argument("--node", help="replay this node only (plant, sensor, agent-1..3, planner)")
    replay.add_argument("--part", help="replay this part only: SCENARIO/STRATEGY, the strategy, or the part id")
    replay.add_argument("--json", action="store_true", help="print one JSON list, a node each")
    replay.set_defaults(func=cmd_replay)

    bag = command("bag", "a run recorded with --record-bus as a rosbag2 (MCAP storage) of the ROS 2 bridge's topics")
    bag.add_argument("run_dir", help="a run folder recorded with --record-bus (runs/<id>) or its bus.mcap")
    bag.add_argument("--out", required=True, help="the rosbag2 folder to write (replaced if it is one)")
    bag.set_defaults(func=cmd_bag)

    sweep = command("sweep", "each strategy over a latency x loss grid, every cell a real sim-time run")
    sweep.add_argument("scenario", nargs="?", help=f"scenario TOML (default {DEFAULT_SCENARIO.name})")
    # The grid's defaults are in orchestrator.sweep.GRID_DEFAULTS (None here: --resume refuses them).
    sweep.add_argument("--latency-ms", help="one-way latencies, comma-separated ms (default 0,5,10,20)")
    sweep.add_argument("--loss", help="loss probabilities, comma-separated (default 0,0.1,0.3,0.5)")
    sweep.add_argument("--loss-model",
                       help="bernoulli, gilbert-elliott or both comma-separated (default bernoulli)")
    sweep.add_argument("--hold", help="command hold: period, last or period,last (default period)")
    _compensation_arguments(sweep, axis=True)
    sweep.add_argument("--strategy", choices=(*strategies.names(), "both"), help="(default both)")
    sweep.add_argument("--seeds", type=int, help="network seeds 0..N-1, a row each; with more than one the tables "
                                                 "and heatmaps show each cell's median and spread (default 1)")
    sweep.add_argument("--jobs", type=int, help="runs at once on this machine (default: the number of CPUs)")
    sweep.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="run every run on this Dask distributed cluster instead (see docs: dask scheduler, "
                            "dask worker)")
    sweep.add_argument("--resume", metavar="SWEEP_DIR",
                       help="finish an interrupted sweep in its folder: the runs already done are kept, "
                            "the others are run (the grid and scenario are the folder's)")
    _length_and_output_arguments(sweep, "sweep", json_help="print the rows as one JSON list",
                                 quiet_help="no progress on stderr")
    sweep.add_argument("--insecure", action="store_true", help="run every cell without authentication and access rules")
    sweep.set_defaults(func=cmd_sweep)

    access = command("access", "write the secure compose deployment's credentials and access rules")
    access.add_argument("directory", nargs="?", default=DEFAULT_ACCESS_DIR,
                        help=f"where to write them (default {DEFAULT_ACCESS_DIR}, what the override file mounts)")
    access.add_argument("--new-passwords", action="store_true",
                        help="draw fresh passwords (default: keep those already in DIR/auth.txt)")
    access.add_argument("--compose-volume", action="store_true",
                        help="write DIR as docker-compose.yml's secrets volume (its 'secrets' service, as root): "
                             "each service's file readable by that service's user only")
    access.add_argument("--owner", metavar="UID:GID", help="with --compose-volume: the orchestrator's user")
    from skytow.plant.system import KINDS as SYSTEM_KINDS

    access.add_argument("--system", choices=SYSTEM_KINDS, default=os.environ.get("SKYTOW_SYSTEM") or None,
                        help="the nodes of this system's runs (default $SKYTOW_SYSTEM, else the Fly-Crane's): cdpr6 "
                             "adds agent-4..6 (docker-compose.cdpr6.yml)")
    access.add_argument("--compose-override", action="store_true",
                        help="write docker-compose.KIND.yml here instead: the services of the system's agents beyond "
                             "docker-compose.yml's three, and say the command that runs it")
    access.set_defaults(func=cmd_access)

    bench = command("bench", "the performance figures, each against its baseline (README, Performance)")
    bench.add_argument("--quick", action="store_true", help="fewer repeats and a shorter period sweep (about half a minute)")
    bench.add_argument("--json", action="store_true", help="print one JSON object keyed by figure name")
    bench.add_argument("--only", metavar="GROUPS", help="comma-separated figure groups to run: online_gain, prediction, "
                                                        "mu_hat, transport, loop_delay, smallest_period, sim_throughput, plant, paths, "
                                                        "secure, soak, node_pool, sweep, bus_record, dynamic_control")
    bench.set_defaults(func=cmd_bench)

    stab = command("stability", "the largest stable kT and the rate against the loop delay, with and without "
                                "prediction, and the scenario's operating point")
    stab.add_argument("scenario", nargs="?", help=f"scenario TOML (default {DEFAULT_SCENARIO.name})")
    stab.add_argument("--latency-ms", type=float, help="wireless latency per hop, ms (default: the scenario's)")
    stab.add_argument("--delay-budget-ms", type=float,
                      help="the delay budget d of the predicting loop, ms (default: the scenario's, else the "
                           "network's bound)")
    stab.add_argument("--delay-uncertainty-ms", type=float,
                      help="how far the predicting loop's true delay may be from d, ms (default: the scenario's)")
    stab.add_argument("--period", type=float, help="sampling period T in s (default: the scenario's)")
    stab.add_argument("--plant", choices=("kinematic", "dynamic"),
                      help="dynamic: the dynamic plant's own linearised one-period map (radius against kT and T, "
                           "the largest stable kT, the best kT, the cap k_dyn; docs/dynamic.md)")
    stab.add_argument("--out", default="runs/stability", help="writes stability.png and stability.json here "
                                                              "(default runs/stability)")
    stab.add_argument("--json", action="store_true", help="print one JSON object")
    stab.set_defaults(func=cmd_stability)

    path = command("path", "a scenario's [path]: check walks the reference before flight (sigma_min, "
                           "tensions, robot speed and acceleration)")
    path.add_argument("action", choices=("check",))
    path.add_argument("scenario", help="scenario TOML with a [path] table")
    path.add_argument("--json", action="store_true", help="print one JSON object")
    path.set_defaults(func=cmd_path)

    node = command("node", "one node process (the orchestrator starts these; so can you)")
    node_arguments(node)
    node.set_defaults(func=cmd_node)
    top.set_defaults(commands=tuple(commands))
    return top


def main(argv: list[str] | None = None) -> int:
    top = parser()
    args = top.parse_args(argv)
    if args.command is None:
        print(command_list(top.format_usage(), args.commands), file=sys.stderr)
        return EXIT_USAGE
    try:
        return args.func(args)
    except (UsageError, ScenarioError) as error:
        print(f"skytow {args.command}: {error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"skytow {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
