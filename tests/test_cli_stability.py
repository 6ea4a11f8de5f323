"""``skytow stability`` as a real subprocess (bounded by the ``run_cli`` timeout): the table it
prints, the operating point it derives from a scenario, its plot and its usage errors."""

from __future__ import annotations

import dataclasses
import json

import pytest

from skytow.agents import stability
from skytow.agents.gain import tau_o_bar
from conftest import SCENARIOS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
USAGE = 2
MU = 1.982834  # the far scenario's mu_hat, given so that the tests skip the estimate


@pytest.fixture
def lossy_scenario(tmp_path):
    """The far scenario with mu given and a network of 5 ms per hop, jitter 1 ms per hop."""
    text = (SCENARIOS / "paper-far-online.toml").read_text()
    text = text.replace("[control]\n", f"[control]\nmu = {MU}\n").replace("samples = 2000\n", "")
    path = tmp_path / "far-5ms.toml"
    path.write_text(text + "\n[network]\nlatency_ms = 5.0\njitter_ms = 1.0\n")
    return path


def test_json_derives_the_operating_point_from_the_network(run_cli, lossy_scenario, tmp_path):
    out = tmp_path / "stability"
    result = run_cli("stability", lossy_scenario, "--json", "--out", out)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""  # --json keeps the progress lines quiet
    data = json.loads(result.stdout)
    assert data == json.loads((out / "stability.json").read_text())
    assert data["period_s"] == 0.01 and data["plot"] == str(out / "stability.png")
    assert [row["delay_periods"] for row in data["table"]] == list(stability.TABLE_DELAYS_PERIODS)
    two = data["table"][stability.TABLE_DELAYS_PERIODS.index(2.0)]
    assert two["none"]["kt_max"] == pytest.approx(0.618034, abs=1e-6)
    assert two["none"]["rates"]["1.0"] == pytest.approx(1.151, abs=1e-3)
    assert two["predict"]["rates"] == {"0.25": pytest.approx(0.75, abs=1e-9), "1.0": pytest.approx(0.0, abs=1e-9)}
    assert two["predict+-1T"]["kt_max"] == pytest.approx(0.682328, abs=1e-5)
    offline, online = data["operating_points"]
    assert (offline["strategy"], online["strategy"]) == ("offline", "online")
    assert offline["kt"] == pytest.approx(tau_o_bar(MU), rel=1e-12) and online["kt"] == 1.0

    def delays(point, compensation):
        verdict = point["verdicts"][compensation]
        return pytest.approx((verdict["delay_s"], verdict["delay_uncertainty_s"]), abs=1e-15)

    # applied on arrival: one hop (the measurement) offline, two (measurement + command) online,
    # +- the jitter per hop; predicted: the delay budget, the network's bound (latency + jitter)
    assert (delays(offline, "none"), delays(online, "none")) == ((0.005, 0.001), (0.01, 0.002))
    assert (delays(offline, "predict"), delays(online, "predict")) == ((0.006, 0.0), (0.012, 0.0))
    expected = stability.verdict(tau_o_bar(MU), 0.005, 0.01, delay_uncertainty_s=0.001)
    assert offline["verdicts"]["none"] == pytest.approx(dataclasses.asdict(expected))
    # d = T +- 0.2 T at kT = 1: past the marginal d = T without prediction; scheduled, exact
    assert online["verdicts"]["none"]["status"] == "unstable"
    assert online["verdicts"]["none"]["worst_delay_s"] == pytest.approx(0.012)
    assert online["verdicts"]["predict"]["status"] == "stable"
    assert online["verdicts"]["predict"]["rate"] == pytest.approx(0.0, abs=1e-9)
    png = (out / "stability.png").read_bytes()
    assert png[:8] == PNG_MAGIC and len(png) > 20_000


def test_text_output_at_10_ms_per_hop(run_cli, tmp_path):
    out = tmp_path / "latency"
    result = run_cli("stability", "--latency-ms", "10", "--out", out)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].startswith("loop stability under a loop delay d = D T + delta")
    assert lines[5].split() == ["kT", "max", "rho(0.25)", "rho(1)"] * 3
    rows = {line.split()[0]: line.split()[1:] for line in lines[7:20]}
    assert list(rows) == [f"{d:g}" for d in stability.TABLE_DELAYS_PERIODS]
    assert rows["2"] == ["0.618", "0.772", "1.151", "2.000", "0.750", "0.000", "0.682", "0.818", "1.211"]
    assert rows["6"][:3] == ["0.241", "1.004", "1.174"]
    assert "operating point of paper-far-online, T = 0.01 s" in lines
    assert any(line.startswith("  none:    applied on arrival: d = [network] latency_ms 10 ms x the wireless hops")
               for line in lines)
    verdicts = [line.strip() for line in lines if line.startswith(("    none", "    predict"))]
    assert verdicts[0].startswith("none     stable: kT = 0.252, d = 10 ms = 1 T, without prediction: rho = 0.502")
    assert verdicts[1].startswith("predict  stable: kT = 0.252, d = 10 ms = 1 T, with prediction: rho = 0.748")
    assert verdicts[2].startswith("none     UNSTABLE: kT = 1, d = 20 ms = 2 T, without prediction: rho = 1.15")
    assert verdicts[3].startswith("predict  stable: kT = 1, d = 20 ms = 2 T, with prediction: rho = 0 per period")
    assert lines[-1] == f"wrote {out / 'stability.png'}, {out / 'stability.json'}"
    assert (out / "stability.png").read_bytes()[:8] == PNG_MAGIC
    assert "delay table: 13/13" in result.stderr  # the progress line


def test_uncertain_delay_caps_the_online_gain(run_cli, lossy_scenario, tmp_path):
    result = run_cli("stability", lossy_scenario, "--delay-budget-ms", "20", "--delay-uncertainty-ms", "10",
                     "--json", "--out", tmp_path / "capped")
    assert result.returncode == 0, result.stderr
    offline, online = json.loads(result.stdout)["operating_points"]
    assert online["kt"] == 0.5 and "capped at 0.5 by the planner" in online["kt_source"]
    predicted = online["verdicts"]["predict"]
    assert (predicted["delay_s"], predicted["delay_uncertainty_s"]) == (0.02, 0.01)
    assert predicted["status"] == "stable" and predicted["kt_max"] == pytest.approx(0.6823, abs=1e-4)
    assert offline["kt"] == pytest.approx(tau_o_bar(MU), rel=1e-12)  # the offline gain is not capped
    assert online["verdicts"]["none"]["delay_s"] == pytest.approx(0.01)  # the budget only schedules predicted ones


@pytest.mark.parametrize("args,message", [
    (["--delay-budget-ms", "-1"], "skytow stability: --delay-budget-ms: expected a finite number >= 0, got -1.0"),
    (["--delay-uncertainty-ms", "nan"], "skytow stability: --delay-uncertainty-ms: expected a finite number >= 0"),
    (["--period", "0"], "skytow stability: --period: expected a finite number > 0, got 0.0"),
    (["--latency-ms", "-5"], "skytow stability: --latency-ms: expected a finite number >= 0, got -5.0"),
    (["no-such.toml"], "skytow stability: scenario file 'no-such.toml' not found"),
])
def test_usage_errors_are_one_line(run_cli, args, message):
    result = run_cli("stability", *args)
    assert result.returncode == USAGE, result.stderr
    assert result.stdout == ""
    assert result.stderr.strip().splitlines() == [result.stderr.strip()]
    assert result.stderr.startswith(message), result.stderr
