"""Behaviour unchanged: the |e(hT)| traces of the four paper scenarios (both strategies, sim
time, clean and one impaired cell with loss and latency) are bit-identical to the committed
fixture ``tests/fixtures/paper_traces.json`` (written by ``tests/fixtures/make_paper_traces.py``).

The in-process simulation is held to every trace; one real multi-process run (the impaired
cell of the far scenario) is held to its two, so the processes over Zenoh give the same bits."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from fixtures.make_paper_traces import CELLS, FIXTURE, PAPER, ROOT, STRATEGIES, scenario_for, traces

RUN_TIMEOUT_S = 240


@pytest.fixture(scope="module")
def fixture() -> dict:
    return json.loads(FIXTURE.read_text())


@pytest.fixture(scope="module")
def computed() -> dict:
    return traces()


def test_the_fixture_covers_every_paper_scenario_cell_and_strategy(fixture):
    assert fixture["cells"] == CELLS
    assert set(fixture["traces"]) == set(PAPER)
    for name in PAPER:
        assert set(fixture["traces"][name]) == set(CELLS)
        for cell in CELLS:
            assert set(fixture["traces"][name][cell]) == set(STRATEGIES)
    scenario = scenario_for("paper-far-online", "impaired")
    assert (scenario.network.latency_ms, scenario.network.loss) == (5.0, 0.2)


@pytest.mark.parametrize("cell", list(CELLS))
@pytest.mark.parametrize("name", PAPER)
def test_in_process_traces_are_bit_identical_to_the_fixture(fixture, computed, name, cell):
    for strategy in STRATEGIES:
        want, got = fixture["traces"][name][cell][strategy], computed[name][cell][strategy]
        assert got["gain_per_s"] == want["gain_per_s"], (name, cell, strategy)
        assert got["error_norm"] == want["error_norm"], (name, cell, strategy)
        assert got["gain"] == want["gain"], (name, cell, strategy)


def test_the_impaired_cell_lost_something_and_the_online_gain_converged(fixture):
    """The fixture is not vacuous: loss shows as missing commands, and the traces differ."""
    far = fixture["traces"]["paper-far-online"]
    assert None in far["impaired"]["online"]["gain"]
    assert far["impaired"]["offline"]["error_norm"] != far["clean"]["offline"]["error_norm"]
    assert float.fromhex(far["clean"]["online"]["error_norm"][-1]) < 1e-12


def test_a_real_multiprocess_run_gives_the_fixture_bits(fixture, tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "skytow.cli.main", "run", str(ROOT / "scenarios" / "paper-far-online.toml"),
         "--out", str(tmp_path), "--json", "--quiet",
         "--latency-ms", str(CELLS["impaired"]["latency_ms"]), "--loss", str(CELLS["impaired"]["loss"])],
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    (part,) = json.loads(result.stdout)["scenarios"]
    want = fixture["traces"]["paper-far-online"]["impaired"]
    for strategy in STRATEGIES:
        got = part["strategies"][strategy]
        assert [x.hex() for x in got["error_norm"]] == want[strategy]["error_norm"], strategy
        assert [None if x is None else x.hex() for x in got["gain"]] == want[strategy]["gain"], strategy
