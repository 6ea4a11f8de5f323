"""The command line as a new user meets it: a bare ``skytow`` lists the commands, ``--version``
says the build, and a ``--fault`` naming no node of the run is a one-line usage error."""

from __future__ import annotations

import re

import pytest

from skytow.cli import main as cli
from skytow.transport.codec import SCHEMA_VERSION
from skytow.transport.control import CONTROL_VERSION


def test_a_bare_skytow_lists_every_command_with_one_line_each(run_cli):
    result = run_cli()
    assert result.returncode == cli.EXIT_USAGE
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert lines[0].startswith("usage: skytow")
    rows = [match.groups() for line in lines if (match := re.fullmatch(r"  (\S+) +(\S.*)", line))]
    assert [name for name, _ in rows] == ["gain", "simulate", "figures", "run", "view", "replay", "bag", "sweep",
                                          "access", "bench", "stability", "path", "node"]
    for name, text in rows:
        assert len(text) > 20, text  # a real description, on its one line


def test_the_list_is_the_parser_s_own_commands():
    top = cli.parser()
    listed = [name for name, _ in top.parse_args([]).commands]
    required = {"gain": ["--radius", "0.1"], "view": ["runs/x"], "node": ["plant", "--run-id", "x"],
                "path": ["check", "scenarios/path-r3-circle.toml"], "replay": ["runs/x"],
                "bag": ["runs/x", "--out", "runs/x/bag"]}
    for name in listed:
        assert top.parse_args([name] + required.get(name, [])).command == name
    with pytest.raises(SystemExit):
        top.parse_args(["no-such-command"])


def test_version_names_the_build_and_the_two_schema_versions(run_cli):
    result = run_cli("--version")
    assert result.returncode == 0, result.stderr
    assert re.fullmatch(rf"skytow \d+\.\d+\.\d+ \(wire schema {SCHEMA_VERSION}, control plane {CONTROL_VERSION}\)\n",
                        result.stdout), result.stdout


@pytest.mark.parametrize("fault, says", [
    ("kill:agent-9@0.1", "no node 'agent-9'; the nodes are plant, sensor, agent-1, agent-2, agent-3, planner"),
    ("kill:planner@0.1", "there is no planner in an offline run; add --strategy online"),
    ("kill:agent-1", "expected ACTION:NODE@SECONDS like kill:agent-1@0.2"),
    ("explode:agent-1@0.1", "fault action: expected one of ('kill', 'restart'), got 'explode'"),
    ("kill:agent-1@-1", "fault time: expected a time >= 0 s"),
])
def test_a_fault_the_run_cannot_carry_out_is_a_one_line_usage_error(run_cli, tmp_path, fault, says):
    result = run_cli("run", "--quiet", "--out", tmp_path, "--fault", fault)
    assert result.returncode == cli.EXIT_USAGE, result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result.stderr
    assert result.stderr.startswith("skytow run: ") and says in result.stderr, result.stderr
    assert list(tmp_path.iterdir()) == []  # refused before anything started


def test_a_planner_fault_is_accepted_when_the_run_is_online_only():
    from skytow.orchestrator.runs import RunOptions, _faults

    args = cli.options_of(RunOptions, cli.parser().parse_args(["run", "--strategy", "online", "--fault", "kill:planner@0.1"]))

    (fault,) = _faults(args)
    assert (fault.action, fault.node, fault.at_s) == ("kill", "planner", 0.1)


@pytest.mark.parametrize("command, kind", [("run", "skytow.orchestrator.runs:RunOptions"),
                                           ("sweep", "skytow.orchestrator.sweep:SweepOptions"),
                                           ("stability", "skytow.results.stability:StabilityOptions"),
                                           ("bench", "skytow.bench:BenchOptions"), ("node plant --run-id r", "skytow.nodes.main:NodeOptions")])
def test_every_option_of_a_command_reaches_its_options_object(command, kind):
    """The CLI hands the layer below a frozen options object, not argparse: each option the
    command parses is a field of it, and each field an option (none dropped, none invented)."""
    import dataclasses
    import importlib

    module, _, name = kind.partition(":")
    options_type = getattr(importlib.import_module(module), name)
    args = cli.parser().parse_args(command.split())
    given = set(vars(args)) - {"func", "command", "commands"}
    assert given == {field.name for field in dataclasses.fields(options_type)}
    options = cli.options_of(options_type, args)
    assert dataclasses.is_dataclass(options) and options_type.__dataclass_params__.frozen


def test_a_flag_s_mistake_and_a_scenario_file_s_are_errors_of_two_kinds(tmp_path, capsys):
    """A mistake on the command line is a UsageError, one in a scenario file a ScenarioError:
    neither is the other, and both end the command with its one line and exit status 2."""
    from skytow.orchestrator.runs import RunOptions, _faults
    from skytow.orchestrator.sweep import SweepAxes, SweepOptions
    from skytow.system import scenario as scenarios
    from skytow.system.errors import EXIT_USAGE, UsageError

    assert not issubclass(UsageError, scenarios.ScenarioError) and not issubclass(scenarios.ScenarioError, UsageError)
    with pytest.raises(UsageError, match=r"^--fault kill:agent-9@0.1: no node 'agent-9'"):
        _faults(RunOptions(fault=("kill:agent-9@0.1",)))
    with pytest.raises(UsageError, match=r"^--seeds: expected a number of seeds >= 1, got 0$"):
        SweepAxes.from_args(SweepOptions(seeds=0))
    bad = tmp_path / "bad.toml"
    bad.write_text("[control]\ngain = 3\n")
    with pytest.raises(scenarios.ScenarioError, match=r"bad.toml: unknown key 'gain' in \[control\]"):
        scenarios.load(bad)

    assert cli.EXIT_USAGE == EXIT_USAGE == 2
    assert cli.main(["sweep", "--jobs", "0", "--out", str(tmp_path)]) == EXIT_USAGE
    assert capsys.readouterr().err == "skytow sweep: --jobs: expected a number of parallel cells >= 1, got 0\n"
    assert cli.main(["simulate", str(bad)]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith(f"skytow simulate: {bad}: unknown key 'gain' in [control]") and err.count("\n") == 1, err
