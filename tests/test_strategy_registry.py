"""Strategies as a registry (transport/strategy.py): a new strategy is one module
(tests/toy_strategy.py), and the graph, the wiring, the in-process and the bus runs, the
scenario check, the CLI's choices and the plots read it from the registry."""

from __future__ import annotations

import os

import matplotlib.image
import matplotlib.colors
import numpy as np
import pytest

from conftest import SCENARIOS
from faultkit import bus_run
from skytow.system import build, scenario as scenarios, simulate
from skytow.transport import strategy as strategies
from skytow.transport.graph import GRAPH

NEAR = SCENARIOS / "paper-near-online.toml"
PERIODS = 30


@pytest.fixture
def toy():
    import toy_strategy

    strategies.register(toy_strategy.TOY, replace=True)
    yield toy_strategy
    strategies.unregister(toy_strategy.NAME)


def _near(**control):
    return scenarios.with_overrides(scenarios.load(NEAR), {"control": {"mu": 0.152, "periods": PERIODS, **control}})


def test_the_paper_strategies_are_registered_with_what_they_need():
    assert strategies.PAPER == ("offline", "online") == strategies.names()[:2]
    assert GRAPH.node_names("offline") == ("plant", "sensor", "agent-1", "agent-2", "agent-3")
    assert GRAPH.node_names("online") == ("plant", "sensor", "agent-1", "agent-2", "agent-3", "planner")
    assert (build.loop_hops("offline"), build.loop_hops("online")) == (1, 2)
    assert GRAPH.node("planner").strategies == ("online",) and GRAPH.node("ros2-bridge").strategies == ()


def test_an_unknown_strategy_is_refused_naming_the_registered_ones():
    with pytest.raises(ValueError, match="strategy: a run needs one of offline, online, got 'nope'"):
        GRAPH.node_names("nope")
    with pytest.raises(scenarios.ScenarioError, match=r"\[control\] strategy: expected one of continuous, offline, online"):
        scenarios.with_overrides(scenarios.load(NEAR), {"control": {"strategy": "nope"}})


def test_a_strategy_is_checked_when_registered():
    with pytest.raises(ValueError, match="'both' is taken"):
        strategies.Strategy("both")
    with pytest.raises(ValueError, match="loop_hops: expected at least 1"):
        strategies.Strategy("x", loop_hops=0)
    with pytest.raises(ValueError, match="registered already"):
        strategies.register(strategies.Strategy("offline"))
    with pytest.raises(ValueError, match="the paper's"):
        strategies.unregister("online")
    strategies.register(strategies.Strategy("needs-a-ghost", needs=("ghost",)))
    try:
        with pytest.raises(ValueError, match="needs 'ghost', which is no node a strategy may need"):
            GRAPH.node_names("needs-a-ghost")
    finally:
        strategies.unregister("needs-a-ghost")


def test_the_toy_strategy_runs_in_process_as_offline_at_half_the_gain(toy):
    scenario = _near()
    gain = build.design_gain(scenario).gain_per_s
    assert GRAPH.node_names(toy.NAME) == GRAPH.node_names("offline")
    assert _near(strategy=toy.NAME).control.strategy == toy.NAME  # the scenario check knows it
    toy_trace, _ = simulate.simulate_sampled(scenario, toy.NAME, gain)
    half, _ = simulate.simulate_sampled(scenario, "offline", toy.GAIN_FRACTION * gain)
    full, _ = simulate.simulate_sampled(scenario, "offline", gain)
    # Its law is offline's at half the gain: the same trace bit for bit, and not offline's own.
    assert toy_trace.strategy == toy.NAME
    assert [x.hex() for x in toy_trace.error_norm] == [x.hex() for x in half.error_norm]
    assert toy_trace.error_norm[-1] > 10 * full.error_norm[-1]
    assert toy_trace.error_norm[-1] < 0.5 * toy_trace.error_norm[0]  # it converges, slower


def test_the_cli_and_the_node_process_offer_a_registered_strategy(toy):
    from skytow.cli.main import parser as build_parser

    parser = build_parser()
    assert parser.parse_args(["run", "--strategy", toy.NAME]).strategy == toy.NAME
    assert parser.parse_args(["simulate", "--strategy", toy.NAME]).strategy == toy.NAME
    with pytest.raises(SystemExit):
        parser.parse_args(["run", "--strategy", "nope"])


def test_the_toy_strategy_is_drawn_in_its_own_colour(toy, tmp_path):
    from skytow.results import plots

    scenario = _near()
    gain = build.design_gain(scenario).gain_per_s
    traces = [simulate.simulate_sampled(scenario, name, gain)[0] for name in ("offline", toy.NAME)]
    assert plots.strategy_style(toy.NAME)["color"] == "tab:green"
    path = plots.figure_5(tmp_path / "comparison.png", [("near", traces)])
    pixels = matplotlib.image.imread(path)[..., :3]

    def share(colour: str) -> float:
        return float(np.mean(np.all(np.abs(pixels - np.asarray(matplotlib.colors.to_rgb(colour))) < 0.02, axis=-1)))

    assert share("tab:green") > 1e-4 and share("tab:blue") > 1e-4  # both curves are there
    assert share("tab:red") == 0.0  # and no online curve


def test_the_toy_strategy_runs_over_zenoh_as_in_process(toy, tmp_path, monkeypatch):
    """Node processes learn the strategy from $SKYTOW_STRATEGIES (the module, on PYTHONPATH):
    the bus run's trace is the in-process one bit for bit (no impairment)."""
    tests = os.path.dirname(os.path.abspath(__file__))
    monkeypatch.setenv(strategies.MODULES_ENV, "toy_strategy")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [tests, os.environ.get("PYTHONPATH")])))
    scenario = _near()
    path = tmp_path / "scenario.json"
    path.write_text(scenario.to_json())
    gain = build.design_gain(scenario).gain_per_s
    bus, _ = bus_run(tmp_path, toy.NAME, scenario=scenario, scenario_path=path, gain_per_s=gain)
    result = bus.execute()
    in_process, _ = simulate.simulate_sampled(scenario, toy.NAME, gain)
    assert result.deaths == []
    assert [x.hex() for x in result.trace.error_norm] == [x.hex() for x in in_process.error_norm]
