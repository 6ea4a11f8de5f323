"""``skytow gain``, ``skytow simulate`` and ``skytow figures`` as real subprocesses, each bounded
by the ``run_cli`` timeout. Sample counts are small (300) where the command allows it."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from skytow.agents.gain import estimate_mu, rho, tau_o_bar, tau_s_bar
from conftest import PERIOD_S, SCENARIOS, reference_q
from skytow.plant.model import FlyCrane

GAIN_KEYS = {"mu_hat", "tau_s_bar", "tau_o_bar", "rho", "k", "period_s", "samples", "seed", "radius"}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
NEAR_OFFLINE = SCENARIOS / "paper-near-offline.toml"
FAR_OFFLINE = SCENARIOS / "paper-far-offline.toml"
USAGE = 2


def ok_json(result) -> dict:
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1, result.stdout[:500]
    return json.loads(lines[0])


def usage_error(result, prefix: str) -> str:
    """The contract of cli.py: one line on stderr, exit status 2, nothing on stdout."""
    assert result.returncode == USAGE, (result.returncode, result.stderr[-2000:])
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr[-2000:]
    assert lines[0].startswith(prefix), lines[0]
    return lines[0]


# -- skytow gain ------------------------------------------------------------------------------
def test_gain_json_small_ball(run_cli):
    result = run_cli("gain", "--radius", "0.08", "--samples", "300", "--json")
    data = ok_json(result)
    assert set(data) == GAIN_KEYS
    assert result.stderr == ""  # --json keeps the progress line quiet
    assert 0.0 < data["mu_hat"] < 0.5
    assert (data["samples"], data["seed"], data["radius"], data["period_s"]) == (300, 0, 0.08, 0.01)
    mu = data["mu_hat"]
    assert data["tau_s_bar"] == pytest.approx(tau_s_bar(mu), rel=1e-15)
    assert (data["tau_o_bar"], data["rho"], data["k"]) == (1.0, pytest.approx(mu, rel=1e-15), 100.0)
    in_process = estimate_mu(FlyCrane(), reference_q(), radius=0.08, samples=300, seed=0)
    assert mu == pytest.approx(in_process.mu_hat, rel=1e-12)


def test_gain_json_large_ball(run_cli):
    data = ok_json(run_cli("gain", "--radius", "0.5", "--samples", "300", "--json"))
    mu = data["mu_hat"]
    assert mu > 0.5
    assert data["tau_o_bar"] == pytest.approx(tau_o_bar(mu), rel=1e-15)
    assert data["rho"] == pytest.approx(rho(mu), rel=1e-15)
    assert data["k"] == pytest.approx(1.0 / (2.0 * mu * PERIOD_S), rel=1e-12)


def test_gain_text_report(run_cli):
    result = run_cli("gain", "--radius", "0.08", "--samples", "50", "--seed", "2")
    assert result.returncode == 0, result.stderr
    assert "mu_hat" in result.stdout and "50 samples, seed 2" in result.stdout
    assert "k*         = 100.000000 1/s" in result.stdout


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--radius", "-1"], "radius"),
        (["--radius", "0.08", "--samples", "0"], "samples"),
        (["--radius", "0.08", "--samples", "20", "--period", "0"], "period"),
        (["--radius", "0.08", "--samples", "20", "--seed", "-1"], "seed"),
    ],
)
def test_gain_bad_option_is_a_usage_error(run_cli, args, match):
    line = usage_error(run_cli("gain", *args, "--json"), "skytow gain: ")
    assert match in line


# -- skytow simulate ----------------------------------------------------------------------------
def test_simulate_near_offline_json(run_cli):
    data = ok_json(run_cli("simulate", NEAR_OFFLINE, "--json"))
    periods = 30
    assert data["scenario"] == "paper-near-offline" and data["strategy"] == "offline"
    assert len(data["error_norm"]) == periods + 1
    assert len(data["gain"]) == periods
    assert len(data["q"]) == periods + 1 and all(len(row) == 9 for row in data["q"])
    assert data["error_norm"][0] == pytest.approx(0.0545, abs=1e-4)
    assert data["error_norm"][3] < 1e-12 < data["error_norm"][0]
    design = data["offline_gain"]
    assert design["source"] == "estimate" and design["samples"] == 2000 and design["radius"] == 0.08
    assert design["mu"] < 0.5
    assert data["gain"] == [1.0 / PERIOD_S] * periods
    np.testing.assert_allclose(np.linalg.norm(np.asarray(data["q"]) - reference_q(), axis=1),
                               data["error_norm"], rtol=1e-12, atol=1e-15)


def test_simulate_with_mu_skips_the_estimate(run_cli):
    data = ok_json(run_cli("simulate", NEAR_OFFLINE, "--mu", "0.2", "--json"))
    design = data["offline_gain"]
    assert (design["source"], design["mu"], design["samples"], design["estimate_s"]) == ("scenario", 0.2, None, 0.0)
    assert data["gain"] == [1.0 / PERIOD_S] * 30


def test_simulate_with_mu_above_one_half_uses_tau_o_bar(run_cli):
    data = ok_json(run_cli("simulate", FAR_OFFLINE, "--mu", "0.8", "--periods", "5", "--json"))
    assert data["gain"] == [pytest.approx(1.0 / (2 * 0.8 * PERIOD_S), rel=1e-12)] * 5
    errors = data["error_norm"]
    assert all(after < before for before, after in zip(errors, errors[1:]))


def test_simulate_continuous(run_cli):
    data = ok_json(run_cli("simulate", NEAR_OFFLINE, "--strategy", "continuous", "--periods", "5", "--json"))
    assert data["offline_gain"] is None
    t = np.asarray(data["t_s"])
    np.testing.assert_allclose(data["error_norm"], np.exp(-100.0 * t) * data["error_norm"][0], rtol=1e-6)


def test_simulate_q0_with_eight_numbers(run_cli):
    line = usage_error(run_cli("simulate", NEAR_OFFLINE, "--q0", "1,1,1,0.5,0.5,0,0,0"), "skytow simulate: --q0: ")
    assert "expected nine finite numbers" in line and "got 8" in line


def test_simulate_q0_that_is_not_numbers(run_cli):
    line = usage_error(run_cli("simulate", NEAR_OFFLINE, "--q0", "a,b"), "skytow simulate: --q0: ")
    assert "nine comma-separated numbers" in line


def test_simulate_missing_scenario_file(run_cli, tmp_path):
    line = usage_error(run_cli("simulate", tmp_path / "nope.toml"), "skytow simulate: scenario file ")
    assert "not found" in line


def test_simulate_unknown_key_in_scenario(run_cli, tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[initial]\ne0 = [0, 0, 0, 0, 0, 0, 0, 0, 0]\n[control]\nkp = 3\n")
    line = usage_error(run_cli("simulate", path), "skytow simulate: ")
    assert "unknown key 'kp' in [control]; known keys are strategy" in line


def test_simulate_bad_override_is_a_usage_error(run_cli):
    line = usage_error(run_cli("simulate", NEAR_OFFLINE, "--mu", "-1"), "skytow simulate: ")
    assert "[control] mu: expected a number >= 0" in line


def test_simulate_out_writes_the_trace_files(run_cli, tmp_path):
    out = tmp_path / "run"
    periods = 10
    result = run_cli("simulate", "--mu", "1.0", "--periods", str(periods), "--out", out)
    assert result.returncode == 0, result.stderr
    assert "wrote" in result.stdout
    for name in ("trace.csv", "trace.json", "error.png", "scenario.json"):
        assert (out / name).is_file(), name
    assert (out / "error.png").read_bytes()[:8] == PNG_MAGIC
    with open(out / "trace.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == periods + 1
    trace = json.loads((out / "trace.json").read_text())
    assert trace["scenario"] == "paper-far-online" and trace["strategy"] == "online"
    assert len(trace["error_norm"]) == periods + 1
    np.testing.assert_allclose([float(row["error_norm"]) for row in rows], trace["error_norm"], rtol=0, atol=0)
    scenario = json.loads((out / "scenario.json").read_text())
    assert scenario["control"]["mu"] == 1.0 and scenario["control"]["periods"] == periods


# -- skytow figures ---------------------------------------------------------------------------
def test_figures_writes_two_pngs(run_cli, tmp_path):
    out = tmp_path / "figures"
    result = run_cli("figures", "--out", out)
    assert result.returncode == 0, result.stderr
    pngs = sorted(out.glob("*.png"))
    assert [p.name for p in pngs] == ["fig4-gain-design.png", "fig5-error-offline-vs-online.png"]
    for png in pngs:
        assert png.read_bytes()[:8] == PNG_MAGIC
        assert png.stat().st_size > 10_000
    assert result.stdout.count("wrote ") == 2


def test_simulate_gives_runs_verdict_diverged_with_runs_exit_status(run_cli):
    """At 20 ms per hop without compensation the far online loop leaves the workspace (|e| from
    0.386 to 6.3): `skytow run` calls it diverged (exit status 4); `skytow simulate` says the
    same, in its text, on stderr and in its JSON, with the same reason (it used to print the
    numbers and exit 0). The verdict is the report's own rule on the same trace."""
    from skytow.orchestrator.runs import EXIT_DIVERGED
    from skytow.results.report import strategy_status

    far = SCENARIOS / "paper-far-online.toml"
    args = ("simulate", far, "--strategy", "online", "--latency-ms", "20", "--mu", "1.983")
    data = json.loads(run_cli(*args, "--json").stdout)
    assert data["error_norm"][-1] > data["error_norm"][0] > 0.3
    status, why = strategy_status(data["error_norm"], data["events"])
    assert (data["status"], data["status_reason"]) == (status, why) and status == "diverged"
    assert why.startswith("the load left the workspace: robots stopped at t = ")
    text = run_cli(*args)
    assert text.returncode == EXIT_DIVERGED, text.stderr[-2000:]
    assert f"  status: diverged: {why}" in text.stdout.splitlines()
    assert text.stderr.strip().splitlines()[-1] == f"skytow simulate: diverged: paper-far-online online ({why})"
    ok = run_cli("simulate", far, "--strategy", "online", "--mu", "1.983")
    assert ok.returncode == 0 and "  status: ok" in ok.stdout.splitlines()
