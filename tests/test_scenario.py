"""system.scenario: the shipped scenarios load, and every mistake in a scenario file is
a ScenarioError whose message names the table or key and says what was expected."""

from __future__ import annotations

import re

import numpy as np
import pytest
from pathlib import Path

from conftest import SCENARIOS, reference_q
from skytow.system import scenario as scenarios
from skytow.system.scenario import ScenarioError

# The paper's four; the path scenarios (path-*.toml) are tests/test_paths.py's.
SHIPPED = sorted(SCENARIOS.glob("paper-*.toml"))
E0 = "[initial]\ne0 = [0, 0, 0, 0, 0, 0, 0, 0, 0]\n"
KNOWN_TABLES = ("[scenario], [system], [reference], [initial], [control], [network], [sensor], [run], [plant], [path], "
                "[record]")
KNOWN_CONTROL_KEYS = (
    "strategy, period_s, periods, mu, radius, samples, seed, hold, watchdog_periods, "
    "fallback, fallback_periods, max_age_periods, continuous_gain_per_s, compensation, delay_budget_ms, "
    "delay_uncertainty_ms"
)


def write(tmp_path, text: str, name: str = "case.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_the_four_paper_scenarios_are_shipped():
    assert [p.name for p in SHIPPED] == [
        "paper-far-offline.toml", "paper-far-online.toml", "paper-near-offline.toml", "paper-near-online.toml",
    ]


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_every_shipped_scenario_loads(path):
    scenario = scenarios.load(path)
    assert scenario.scenario.name == path.stem
    assert scenario.control.strategy == path.stem.rsplit("-", 1)[1]
    np.testing.assert_allclose(scenario.q_ref, reference_q(), rtol=0, atol=1e-15)
    assert scenario.control.period_s == 0.01
    # MODEL.md: one initial condition inside r1 = 0.08, one with r1 < |e(0)| < r2 = 0.5.
    error = np.linalg.norm(scenario.q0 - scenario.q_ref)
    if "near" in path.stem:
        assert scenario.control.radius == 0.08 and error < 0.08
        assert round(error, 3) == 0.055
    else:
        assert scenario.control.radius == 0.5 and 0.08 < error < 0.5
        assert round(error, 3) == 0.386


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_resolved_json_round_trips(path, tmp_path):
    scenario = scenarios.load(path)
    assert scenarios.load(write(tmp_path, scenario.to_json(), "scenario.json")) == scenario


def test_minimal_scenario_takes_the_defaults(tmp_path):
    scenario = scenarios.load(write(tmp_path, E0))
    assert scenario.control.strategy == "offline"
    assert scenario.control.periods == 40
    np.testing.assert_array_equal(scenario.q0, scenario.q_ref)


def test_q0_is_taken_as_given(tmp_path):
    scenario = scenarios.load(write(tmp_path, "[initial]\nq0 = [1.3, 1.3, 1.3, 0.5, 0.5, 0.1, 0, 0, 0]\n"))
    np.testing.assert_array_equal(scenario.q0, [1.3, 1.3, 1.3, 0.5, 0.5, 0.1, 0, 0, 0])


def test_override_of_q0_replaces_e0():
    base = scenarios.load(SCENARIOS / "paper-far-online.toml")
    q0 = tuple(base.q_ref + 0.01)
    changed = scenarios.with_overrides(base, {"initial": {"q0": q0}, "control": {"periods": 5}})
    assert changed.initial.e0 is None and changed.initial.q0 == q0
    assert changed.control.periods == 5
    assert base.control.periods == 60  # the original is untouched


def test_unknown_table_is_named_and_known_ones_listed(tmp_path):
    path = write(tmp_path, E0 + "[controller]\nperiod_s = 0.01\n")
    with pytest.raises(ScenarioError) as caught:
        scenarios.load(path)
    message = str(caught.value)
    assert message == f"{path}: unknown table [controller]; known tables are {KNOWN_TABLES}"


def test_unknown_key_is_named_and_known_ones_listed(tmp_path):
    path = write(tmp_path, E0 + "[control]\ngain = 100\n")
    with pytest.raises(ScenarioError, match=r"unknown key 'gain' in \[control\]; known keys are ") as caught:
        scenarios.load(path)
    assert str(caught.value).endswith(KNOWN_CONTROL_KEYS)
    assert str(caught.value).startswith(str(path))


# Values of the wrong type: each named with its table, key and what was expected.
WRONG_TYPES = [
        ("[control]\nperiods = 2.5\n", r"\.toml: \[control\] periods: expected an integer, got 2.5$"),
        ("[control]\nsamples = true\n", r"\.toml: \[control\] samples: expected an integer, got True$"),
        ("[control]\nperiod_s = \"fast\"\n", r"\.toml: \[control\] period_s: expected a finite number, got 'fast'$"),
        ("[control]\nfallback = 1\n", r"\.toml: \[control\] fallback: expected true or false, got 1$"),
        ("[control]\nstrategy = 3\n", r"\.toml: \[control\] strategy: expected a string, got 3$"),
        ("[scenario]\nname = 5\n", r"\.toml: \[scenario\] name: expected a string, got 5$"),
        ("[reference]\nalpha_deg = [75, 75]\n", r"\.toml: \[reference\] alpha_deg: expected a list of 3 numbers, got \[75, 75\]$"),
        ("[reference]\nload = 0.5\n", r"\.toml: \[reference\] load: expected a list of 6 numbers, got 0.5$"),
        ("[network]\nlatency_ms = true\n", r"\.toml: \[network\] latency_ms: expected a finite number, got True$"),
]


def test_a_table_that_is_not_a_table(tmp_path):
    # A root-level key must come before the first table in TOML.
    path = write(tmp_path, "control = 5\n" + E0)
    with pytest.raises(ScenarioError, match=rf"^{re.escape(str(path))}: \[control\] must be a table, got 5$"):
        scenarios.load(path)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[network]\nloss = 1.5\n", r"\.toml: \[network\] loss: expected a probability in \[0, 1\], got 1.5$"),
        ("[network]\nduplicate = -0.1\n", r"\.toml: \[network\] duplicate: expected a probability in \[0, 1\], got -0.1$"),
        ("[control]\nperiod_s = -0.01\n", r"\.toml: \[control\] period_s: expected a positive number, got -0.01$"),
        ("[control]\nperiods = 0\n", r"\.toml: \[control\] periods: expected a positive number, got 0$"),
        ("[control]\nmu = -1\n", r"\.toml: \[control\] mu: expected a number >= 0, got -1.0$"),
        ("[control]\nmu = nan\n", r"\.toml: \[control\] mu: expected a finite number, got nan$"),
        ("[sensor]\nnoise_std = -1e-3\n", r"\.toml: \[sensor\] noise_std: expected a number >= 0, got -0.001$"),
        ("[control]\nstrategy = \"pid\"\n", r"\.toml: \[control\] strategy: expected one of continuous, offline, online, got 'pid'$"),
        ("[run]\nclock = \"gps\"\n", r"\.toml: \[run\] clock: expected one of sim, wall, got 'gps'$"),
        ("[system]\ncable_m = 0.4\n", r"\.toml: \[system\] cable_m = 0.4 cannot reach both ends of a 1.0 m edge: use cable_m > edge_m / 2$"),
    ] + WRONG_TYPES,
)
def test_wrong_types_and_out_of_range_values_are_named(tmp_path, text, match):
    with pytest.raises(ScenarioError, match=match):
        scenarios.load(write(tmp_path, E0 + text))


def test_both_q0_and_e0_is_an_error(tmp_path):
    with pytest.raises(ScenarioError, match=r"\.toml: \[initial\]: give q0 or e0, not both$"):
        scenarios.load(write(tmp_path, E0 + "q0 = [0, 0, 0, 0, 0, 0, 0, 0, 0]\n"))


def test_no_initial_condition_is_an_error(tmp_path):
    with pytest.raises(ScenarioError, match=r"\.toml: \[initial\]: give q0 \(9 numbers\) or e0 \(9 numbers\)$"):
        scenarios.load(write(tmp_path, "[control]\nperiods = 3\n"))


def test_initial_vector_of_the_wrong_length(tmp_path):
    with pytest.raises(ScenarioError, match=r"\.toml: \[initial\] e0: expected a list of 9 numbers, got \[0, 0\]$"):
        scenarios.load(write(tmp_path, "[initial]\ne0 = [0, 0]\n"))


SHIPPED_NAMES = sorted(path.stem for path in (Path(__file__).resolve().parents[1] / "scenarios").glob("*.toml"))


def test_missing_file_lists_the_shipped_ones_with_their_absolute_folder(tmp_path, monkeypatch):
    """Issue 28, item 10: from a folder other than the checkout, the error names that folder,
    the shipped scenarios' absolute folder and every one of them, and how to name one."""
    monkeypatch.chdir(tmp_path)
    folder = str(Path(__file__).resolve().parents[1] / "scenarios")
    for missing in ("scenarios/paper-far-online.toml", "nope", str(tmp_path / "nope.toml")):
        with pytest.raises(ScenarioError) as caught:
            scenarios.load(missing)
        text = str(caught.value)
        assert text.startswith(f"scenario file {missing!r} not found (from {tmp_path}); the shipped ones, in {folder}, "
                               f"are {', '.join(SHIPPED_NAMES)}: name one from any folder (skytow run paper-far-online)")
    assert len(SHIPPED_NAMES) >= 4 and "paper-far-online" in SHIPPED_NAMES


@pytest.mark.parametrize("name", ["paper-far-online", "paper-near-offline.toml", "path-r3-circle"])
def test_a_shipped_scenario_is_named_from_any_folder(tmp_path, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    stem = name.removesuffix(".toml")
    assert scenarios.resolve(name) == Path(__file__).resolve().parents[1] / "scenarios" / f"{stem}.toml"
    assert scenarios.load(name) == scenarios.load(Path(__file__).resolve().parents[1] / "scenarios" / f"{stem}.toml")


def test_a_file_of_that_name_in_the_folder_comes_before_the_shipped_one(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper-far-online.toml").write_text((Path(__file__).resolve().parents[1] / "scenarios" /
                                                     "paper-far-online.toml").read_text().replace("periods = 60", "periods = 7"))
    assert scenarios.load("paper-far-online.toml").control.periods == 7
    assert scenarios.load("paper-far-online").control.periods == 60  # a bare name: the shipped one


def test_the_shipped_scenarios_are_installed_with_the_package():
    """What an installed (not editable) skytow finds them by: the wheel's scenarios/ beside
    system/ (a wheel built from this pyproject holds every scenarios/*.toml)."""
    import tomllib

    config = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "skytow.scenarios" in config["packages"] and config["package-data"]["skytow.scenarios"] == ["*.toml"]
    assert scenarios.SCENARIO_DIR == Path(scenarios.__file__).resolve().parent.parent / "scenarios"


def test_invalid_toml_is_a_scenario_error(tmp_path):
    with pytest.raises(ScenarioError, match=r"case.toml: not valid TOML: "):
        scenarios.load(write(tmp_path, "[control\nperiods = 3\n"))


def test_overrides_are_validated_too():
    base = scenarios.load(SCENARIOS / "paper-near-offline.toml")
    with pytest.raises(ScenarioError, match=r"^overrides: \[control\] period_s: expected a positive number, got 0.0$"):
        scenarios.with_overrides(base, {"control": {"period_s": 0.0}})
    with pytest.raises(ScenarioError, match=r"^overrides: unknown key 'gain' in \[control\]"):
        scenarios.with_overrides(base, {"control": {"gain": 1.0}})


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)


def test_skytow_run_and_simulate_take_a_shipped_name_from_any_folder(tmp_path, monkeypatch):
    """``skytow run paper-far-online``: the run's scenario is the shipped file (absolute); and
    ``skytow simulate paper-far-online`` from a folder with no scenarios/ runs it."""
    import subprocess
    import sys

    from skytow.orchestrator.runs import RunOptions, _scenario_paths

    monkeypatch.chdir(tmp_path)
    folder = Path(__file__).resolve().parents[1] / "scenarios"
    assert _scenario_paths(RunOptions(scenario="paper-far-online")) == [folder / "paper-far-online.toml"]
    result = subprocess.run([sys.executable, "-m", "skytow.cli.main", "simulate", "paper-far-online", "--strategy", "offline",
                             "--mu", "1.983", "--periods", "3"], capture_output=True, text=True, cwd=tmp_path,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("paper-far-online: offline, T = 0.01 s, 3 periods")
