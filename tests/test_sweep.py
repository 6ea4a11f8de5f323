"""``skytow sweep`` end to end: a tiny real sweep (2 x 2 cells of real multi-process sim-time runs,
offline, 8 periods), a repeat of one cell with both strategies, and the command line's
mistakes. The scenario is the paper's far one with ``mu`` fixed, so no test pays for the
``mu_hat`` estimate."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from skytow.cli.main import main
from skytow.orchestrator.sweep_plan import Cell
from skytow.results.sweep_report import ROW_KEYS
from skytow.results.sweep_report import row_of as _row
from skytow.results.run_result import StrategyReport

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
USAGE = 2
# mu_hat (19) of the paper-far ball (r = 0.5, 2000 samples, seed 0), rounded: any mu will do here.
PERIODS = 8
PERIOD_S = 0.01
REQUIRED_KEYS = {"strategy", "latency_ms", "loss", "loss_model", "hold", "seed", "final_error", "time_to_1e-6_s",
                 "max_error", "converged", "lost", "late"}
# Both runs of a repeat must agree on these exactly (sim time: bit-identical).
NUMBERS = ("error_0", "final_error", "time_to_1e-6_s", "max_error", "left_ball", "converged", "sent", "lost",
           "late", "duplicated", "commands_applied", "watchdog_stops")
SWEEP_TIMEOUT_S = 240.0


def sweep_json(run_cli, *args) -> list[dict]:
    result = run_cli("sweep", *map(str, args), "--periods", PERIODS, "--json", timeout_s=SWEEP_TIMEOUT_S)
    assert result.returncode == 0, result.stderr[-3000:]
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1, result.stdout[:500]
    rows = json.loads(lines[0])
    assert isinstance(rows, list)
    return rows


@pytest.fixture(scope="module")
def tiny_sweep(run_cli, far_scenario, tmp_path_factory):
    """Latency 0 and 20 ms (twice T: every sample late) x loss 0 and 0.3, offline, seed 0."""
    out = tmp_path_factory.mktemp("sweep")
    rows = sweep_json(run_cli, far_scenario, "--latency-ms", "0,20", "--loss", "0,0.3", "--strategy", "offline",
                      "--jobs", 2, "--out", out)
    return rows, out


def by_cell(rows: list[dict]) -> dict:
    return {(r["strategy"], r["latency_ms"], r["loss"]): r for r in rows}


def test_tiny_sweep_rows(tiny_sweep):
    rows, _ = tiny_sweep
    assert [(r["latency_ms"], r["loss"]) for r in rows] == [(0.0, 0.0), (0.0, 0.3), (20.0, 0.0), (20.0, 0.3)]
    for row in rows:
        assert REQUIRED_KEYS <= set(row) and set(row) == set(ROW_KEYS)
        assert (row["strategy"], row["loss_model"], row["hold"], row["seed"], row["status"]) == (
            "offline", "bernoulli", "period", 0, "ok")
        assert row["sent"] == PERIODS + 1  # one measurement per sample h = 0..N
        assert 0 < row["final_error"] < row["error_0"] == pytest.approx(0.3857, abs=1e-4)
        assert row["max_error"] == row["error_0"]  # a contraction: |e| never grows past |e(0)|
        # 8 periods is too few to reach 1e-6: the "never" of the issue is null.
        assert (row["converged"], row["time_to_1e-6_s"], row["left_ball"]) == (False, None, False)
        # Late means delayed by more than one period: every delivered sample at 20 ms, none at 0.
        assert row["late"] == (row["sent"] - row["lost"] if row["latency_ms"] == 20.0 else 0)
    cells = by_cell(rows)
    for latency in (0.0, 20.0):
        assert cells[("offline", latency, 0.0)]["lost"] == 0
        # The same seed loses the same samples whatever the latency (pure draws per seq).
        assert cells[("offline", latency, 0.3)]["lost"] == cells[("offline", 0.0, 0.3)]["lost"] > 0
    # Without delay a lost sample is a lost contraction step. (With 20 ms of delay, losses can
    # even help: the delayed loop rings, so no such order holds there.)
    assert cells[("offline", 0.0, 0.3)]["final_error"] > cells[("offline", 0.0, 0.0)]["final_error"]


def test_tiny_sweep_files(tiny_sweep):
    rows, out = tiny_sweep
    (sweep_dir,) = out.iterdir()
    with open(sweep_dir / "sweep.csv", newline="") as handle:
        table = list(csv.DictReader(handle))
    assert [float(r["final_error"]) for r in table] == [r["final_error"] for r in rows]
    assert table[0]["time_to_1e-6_s"] == ""  # never
    summary = json.loads((sweep_dir / "sweep.json").read_text())
    assert summary["status"] == "ok" and summary["rows"] == rows
    assert summary["axes"]["latency_ms"] == [0.0, 20.0] and summary["scenario"]["control"]["periods"] == PERIODS
    png = sweep_dir / "heatmap-offline-bernoulli-hold-period.png"
    assert summary["heatmaps"] == [str(png)]
    assert png.read_bytes()[:8] == PNG_MAGIC
    for row in rows:  # each cell leaves a skytow run folder with its trace
        run_dir = Path(row["run_dir"])
        assert run_dir.parent.parent == sweep_dir / "cells"
        assert (run_dir / "paper-far-online" / "trace-offline.csv").is_file()


def test_repeat_same_seed_same_numbers_and_one_realisation(run_cli, far_scenario, tiny_sweep, tmp_path):
    """One cell again, now with both strategies: the offline run repeats the first sweep's
    numbers exactly, and online meets the same network (the same samples lost and late)."""
    first, _ = tiny_sweep
    rows = sweep_json(run_cli, far_scenario, "--latency-ms", "20", "--loss", "0.3", "--strategy", "both",
                      "--out", tmp_path)
    again = by_cell(rows)
    before = by_cell(first)[("offline", 20.0, 0.3)]
    offline, online = again[("offline", 20.0, 0.3)], again[("online", 20.0, 0.3)]
    assert {k: offline[k] for k in NUMBERS} == {k: before[k] for k in NUMBERS}
    assert (online["sent"], online["lost"], online["late"]) == (offline["sent"], offline["lost"], offline["late"])
    assert online["commands_lost"] is not None and offline["commands_lost"] is None
    assert online["final_error"] != offline["final_error"]  # two laws, one network


def test_a_plant_error_event_marks_the_row_diverged():
    """The plant stops the robots with an error event when its inverse kinematics fails (the
    load has left the workspace): that row is ``diverged``, at the event's time."""
    summary = {"error_norm": [0.39, 0.5, 3.1], "final_error": 3.1, "time_to_1e-6_s": None, "max_error": 3.1,
               "left_ball": True, "converged": False, "commands_applied": 6, "wall_s": 1.0,
               "samples": {"sent": 3, "lost": 0, "late": 0, "duplicated": 0},
               "planner_commands": {"sent": 9, "lost": 0, "late": 0, "duplicated": 0},
               "agents": {"agent-1": {"watchdog_stops": 1, "fallback_commands": 0}},
               "events": [{"t_s": 0.0, "node": "plant", "level": "warning", "text": "near a singularity"},
                          {"t_s": 0.17, "node": "plant", "level": "error", "text": "robots stopped: ..."}]}
    summary |= {"strategy": "online", "status": "ok", "status_reason": None, "plant": {}}
    row = _row(Cell(10.0, 0.0, "bernoulli", "period", 0), "online", StrategyReport.from_summary(summary),
               radius=0.5, run_dir="x", error=None)
    assert (row["status"], row["diverged_after_s"], row["error"]) == ("diverged", 0.17, "robots stopped: ...")
    assert (row["outside_radius"], row["commands_lost"], row["watchdog_stops"]) == (True, 0, 1)
    summary["events"] = summary["events"][:1]
    assert _row(Cell(10.0, 0.0, "bernoulli", "period", 0), "online", StrategyReport.from_summary(summary),
                radius=0.5, run_dir="x", error=None)["status"] == "ok"


@pytest.mark.parametrize("args, message", [
    (["--loss", "0,1.5"], r"^skytow sweep: --loss: expected loss probabilities in \[0, 1\], got 1.5 in '0,1.5'$"),
    (["--latency-ms", "abc"], r"^skytow sweep: --latency-ms: expected comma-separated latencies in ms "
                              r"\(numbers >= 0\), got 'abc'"),
    (["--latency-ms", "5,-1"], r"^skytow sweep: --latency-ms: expected latencies in ms \(numbers >= 0\), got -1"),
    (["--loss", "0.1,0.1"], r"^skytow sweep: --loss: a value is given twice in '0.1,0.1'"),
    (["--loss-model", "bursty"], r"^skytow sweep: --loss-model: expected one or more of bernoulli, gilbert-elliott"),
    (["--hold", "forever"], r"^skytow sweep: --hold: expected one or more of period, last"),
    (["--seeds", "0"], r"^skytow sweep: --seeds: expected a number of seeds >= 1, got 0$"),
    (["--jobs", "0"], r"^skytow sweep: --jobs: expected a number of parallel cells >= 1, got 0$"),
    # Gilbert-Elliott with mean bursts of 4 messages cannot lose more than 4/5 of them.
    (["--loss-model", "gilbert-elliott", "--loss", "0.9"], r"^skytow sweep: cell latency 0 ms, loss 0.9, "
                                                            r"gilbert-elliott: .*unreachable with ge_burst_len=4.0"),
])
def test_bad_input_exits_2_with_one_line(args, message, far_scenario, tmp_path, capsys):
    assert main(["sweep", str(far_scenario), "--out", str(tmp_path), *args]) == USAGE
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert re.search(message, lines[0]), lines[0]
    assert not any(tmp_path.iterdir())  # nothing started, nothing written


def test_three_seeds_the_grid_and_heatmap_show_the_median_and_the_table_the_worst(run_cli, far_scenario, tmp_path):
    """One cell, three network seeds: the printed grid shows the median final |e| (none reaches
    1e-6 in 8 periods) and how many converged, the table the worst seed, read by hand from the
    three rows; the heatmap is a real picture of the figure's size (not only a PNG header)."""
    from matplotlib.image import imread

    result = run_cli("sweep", far_scenario, "--latency-ms", "0", "--loss", "0.3", "--seeds", "3", "--strategy",
                     "offline", "--periods", PERIODS, "--jobs", 2, "--out", tmp_path, timeout_s=SWEEP_TIMEOUT_S)
    assert result.returncode == 0, result.stderr[-3000:]
    (sweep_dir,) = tmp_path.iterdir()
    rows = json.loads((sweep_dir / "sweep.json").read_text())["rows"]
    assert sorted(r["seed"] for r in rows) == [0, 1, 2]
    finals = [r["final_error"] for r in rows]
    assert len(set(finals)) == 3  # three realisations of the losses
    assert all(r["time_to_1e-6_s"] is None for r in rows)
    grid = [line for line in result.stdout.splitlines() if line.startswith("latency 0 ms")]
    assert grid[-1].split("  ")[-1].strip() == f"never ({sorted(finals)[1]:.1e}) 0/3"
    worst = max(rows, key=lambda r: r["final_error"])
    (line,) = [line for line in result.stdout.splitlines() if line.startswith("offline   0 ms")]
    assert line.endswith(f"{worst['seed']}: never ({worst['final_error']:.1e})")
    image = imread(sweep_dir / "heatmap-offline-bernoulli-hold-period.png")
    assert image.shape[:2] == (round((1.3 * 1 + 2.6) * 120), round(11.5 * 120))  # figsize x dpi
    assert len(np.unique(image.reshape(-1, image.shape[-1]), axis=0)) > 50  # not blank
