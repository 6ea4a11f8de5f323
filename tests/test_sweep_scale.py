"""Sweeps at scale: seeds as statistics, the journal and ``--resume``, and the Dask backend
(a real ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1, started and stopped
here by pid)."""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import REPO
from skytow.cli.main import main
from skytow.orchestrator.dask_backend import LocalDaskCluster
from skytow.orchestrator.sweep import JOURNAL_FILE, Journal, cell_stats, quantile, stats_text

USAGE = 2
PERIODS = 8
# The grid every live test here runs: 2 cells x 2 seeds of the offline strategy, 4 runs.
GRID = ("--latency-ms", "0,20", "--loss", "0.3", "--strategy", "offline", "--seeds", "2", "--periods", str(PERIODS))
RUNS = 4
SWEEP_TIMEOUT_S = 600.0
# The numbers of a row that are a function of the scenario and seed alone (not wall_s, run_dir).
VARYING = {"wall_s", "run_dir"}


# -- seeds as statistics (no process) ----------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(min_value=0.0, max_value=10.0, allow_nan=False), min_size=1, max_size=12),
       st.sampled_from([0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0]))
def test_quantile_is_numpys_linear_quantile_on_finite_values(values, q):
    assert quantile(values, q) == pytest.approx(float(np.quantile(values, q)), rel=1e-12, abs=1e-300)


def test_quantile_with_never_is_never_once_it_weighs():
    inf = math.inf
    assert quantile([0.4, 0.5, inf], 0.5) == 0.5
    assert quantile([0.4, inf, inf], 0.5) == inf
    assert quantile([0.4, 0.5, 0.6, inf], 0.5) == pytest.approx(0.55)
    assert quantile([0.4, 0.5, 0.6, inf], 0.75) == inf  # between 0.6 and never: never
    assert quantile([0.4, 0.5, 0.6, 0.7, inf], 0.75) == 0.7  # lands on a finite value
    assert quantile([inf], 0.0) == inf


def _row(seed, *, status="ok", time_s=None, final=1e-3, converged=False, after=None):
    return {"strategy": "online", "latency_ms": 10.0, "loss": 0.1, "loss_model": "bernoulli", "hold": "period",
            "compensation": "none", "seed": seed, "status": status, "time_to_1e-6_s": time_s, "final_error": final,
            "converged": converged, "diverged_after_s": after}


def test_cell_stats_by_hand():
    """Five seeds: three reach 1e-6 (0.2, 0.3, 0.5 s), one never, one diverges."""
    rows = [_row(0, time_s=0.3, final=1e-9, converged=True), _row(1, time_s=0.2, final=1e-10, converged=True),
            _row(2, time_s=0.5, final=2e-7, converged=True), _row(3, final=3e-3),
            _row(4, status="diverged", final=2.5, after=0.17)]
    stats = cell_stats(rows)
    # times 0.2, 0.3, 0.5, inf, inf: q25 = 0.3, median 0.5, q75 = inf (never)
    assert (stats["time_q25_s"], stats["time_median_s"], stats["time_q75_s"]) == (0.3, 0.5, None)
    # finals 1e-10, 1e-9, 2e-7, 3e-3, inf (diverged): median 2e-7, q75 3e-3
    assert (stats["final_q25"], stats["final_median"], stats["final_q75"]) == (1e-9, 2e-7, 3e-3)
    assert (stats["converged_fraction"], stats["diverged_fraction"], stats["reached_fraction"]) == (0.6, 0.2, 0.6)
    assert (stats["runs"], stats["seeds"], stats["failed"]) == (5, 5, 0)
    assert (stats["worst_seed"], stats["worst"]) == (4, "DIVERGED (0.17 s)")
    assert stats_text(stats) == "0.50 s [0.30, never] 3/5"
    # Three of five diverged: the median is "diverged".
    rows = [_row(0, time_s=0.3, final=1e-9, converged=True)] + [
        _row(s, status="diverged", final=2.0, after=0.2) for s in (1, 2, 3)] + [_row(4, final=1e-2)]
    stats = cell_stats(rows)
    assert stats["final_median"] is None and stats["time_median_s"] is None
    assert stats_text(stats) == "DIVERGED (3/5) 1/5"
    # Most never reach it: "never" with the median final |e|.
    stats = cell_stats([_row(0, final=1e-2), _row(1, final=3e-2), _row(2, time_s=0.4, final=1e-8, converged=True)])
    assert stats_text(stats) == "never (1.0e-02) 1/3"
    failed = cell_stats([_row(0, status="failed"), _row(1, time_s=0.4, final=1e-8, converged=True)])
    assert (failed["failed"], failed["runs"]) == (1, 1) and stats_text(failed) == "1 FAILED"


def test_the_journal_keeps_each_tasks_last_row_and_skips_a_torn_line(tmp_path):
    path = tmp_path / JOURNAL_FILE
    journal = Journal(path)
    journal.add("a", {"status": "failed"})
    journal.add("b", {"status": "ok"})
    journal.add("a", {"status": "ok"})
    journal.close()
    with open(path, "a") as handle:
        handle.write('{"task": "c", "row": {"sta')  # a crash mid-line
    assert Journal.read(path) == {"a": {"status": "ok"}, "b": {"status": "ok"}}
    assert Journal.read(tmp_path / "none.jsonl") == {}


# -- bad input: one line, exit 2, nothing written ------------------------------------------------
@pytest.mark.parametrize("args, message", [
    (["--resume", "{tmp}", "--seeds", "3"], r"^skytow sweep: --resume takes the grid from .*plan.json; drop --seeds$"),
    (["--resume", "{tmp}", "--periods", "5"], r"^skytow sweep: --resume takes the scenario from .*; drop --periods$"),
    (["--resume", "{tmp}"], r"^skytow sweep: --resume .*: not a sweep folder \(no plan.json\)"),
    (["--scheduler", "127.0.0.1:8786"], r"^skytow sweep: --scheduler: expected a Dask scheduler address like "
                                        r"tcp://HOST:8786, got '127.0.0.1:8786'$"),
    (["--scheduler", "tcp://127.0.0.1:8786", "--jobs", "2"], r"^skytow sweep: --jobs: with --scheduler the "),
])
def test_bad_resume_or_scheduler_exits_2_with_one_line(args, message, tmp_path, capsys):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    assert main(["sweep", "--out", str(tmp_path), *args]) == USAGE
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and len(lines) == 1, captured.err
    assert re.search(message, lines[0]), lines[0]
    assert not any(tmp_path.iterdir())


@pytest.mark.live
def test_no_scheduler_at_the_address_is_a_clear_error_before_anything_is_written(far_scenario, tmp_path, capsys):
    from skytow.transport.session import free_tcp_port

    address = f"tcp://127.0.0.1:{free_tcp_port()}"
    assert main(["sweep", str(far_scenario), *GRID, "--out", str(tmp_path), "--scheduler", address]) == USAGE
    line = capsys.readouterr().err.strip()
    assert line.startswith(f"skytow sweep: --scheduler {address}: no Dask scheduler answered within 10 s"), line
    assert "dask scheduler --port 8786" in line
    assert not any(tmp_path.iterdir())


# -- the live layer: real sweeps -------------------------------------------------------------------
def sweep(*args, timeout_s: float = SWEEP_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skytow.cli.main", "sweep", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout_s)


def sweep_dir_of(out: Path) -> Path:
    (found,) = [p for p in out.iterdir() if p.is_dir()]
    return found


def rows_of(sweep_dir: Path) -> list[dict]:
    return json.loads((sweep_dir / "sweep.json").read_text())["rows"]


def numbers(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in VARYING} for row in rows]


def error_norms(rows: list[dict]) -> list[list[float]]:
    """Each run's |e(hT)|, read from its own run folder's summary.json."""
    out = []
    for row in rows:
        summary = json.loads((Path(row["run_dir"]) / "summary.json").read_text())
        out.append(summary["scenarios"][0]["strategies"][row["strategy"]]["error_norm"])
    return out


@pytest.fixture(scope="module")
def local_sweep(far_scenario, tmp_path_factory):
    """The grid on the local pool: the reference every other backend must equal bit for bit."""
    out = tmp_path_factory.mktemp("local")
    result = sweep(far_scenario, *GRID, "--jobs", 2, "--out", out)
    assert result.returncode == 0, result.stderr[-3000:]
    return result, sweep_dir_of(out)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A Dask scheduler and two workers (``--no-nanny --nthreads 1``) on 127.0.0.1."""
    with LocalDaskCluster(2, log_dir=tmp_path_factory.mktemp("dask-logs")) as running:
        yield running
    for process in [running.scheduler, *running.worker_processes]:
        assert process.poll() is not None  # stopped by pid, none left


@pytest.mark.live
def test_local_sweep_prints_seed_statistics_and_throughput(local_sweep):
    result, sweep_dir = local_sweep
    rows = rows_of(sweep_dir)
    assert len(rows) == RUNS and all(r["status"] == "ok" for r in rows)
    summary = json.loads((sweep_dir / "sweep.json").read_text())
    assert (summary["runs_total"], summary["runs_kept"], summary["runs_run"], summary["backend"]) == (RUNS, 0, RUNS,
                                                                                                      "local")
    # The table's median and IQR are those of the rows, read by hand (8 periods: never 1e-6).
    for cell in summary["cells"]:
        finals = sorted(r["final_error"] for r in rows if r["latency_ms"] == cell["latency_ms"])
        assert cell["final_median"] == pytest.approx((finals[0] + finals[1]) / 2, rel=1e-12)
        assert cell["final_q25"] == pytest.approx(finals[0] + 0.25 * (finals[1] - finals[0]), rel=1e-12)
        assert (cell["time_median_s"], cell["converged_fraction"], cell["seeds"]) == (None, 0.0, 2)
        line = next(line for line in result.stdout.splitlines()
                    if line.startswith("offline") and f" {cell['latency_ms']:g} ms " in line)
        assert f"{cell['final_median']:.1e}" in line and "0/2" in line
    assert "2 seeds per cell: the median and interquartile range" in result.stdout
    last = result.stdout.strip().splitlines()[-1]
    match = re.match(r"^sweep: 4 rows \(4 runs in .+, ([0-9.]+) runs/min on 2 local jobs\), results in ", last)
    assert match and float(match.group(1)) > 0, last
    assert re.search(r"sweep: 4/4 runs \(100%\), .*, [0-9.]+ runs/min, ETA 0 s", result.stderr), result.stderr[-800:]
    assert len(Journal.read(sweep_dir / JOURNAL_FILE)) == RUNS


@pytest.mark.live
def test_dask_runs_are_bit_identical_to_the_local_backend(far_scenario, local_sweep, cluster, tmp_path):
    _, local_dir = local_sweep
    result = sweep(far_scenario, *GRID, "--out", tmp_path, "--scheduler", cluster.address)
    assert result.returncode == 0, result.stderr[-3000:]
    dask_dir = sweep_dir_of(tmp_path)
    local, dask = rows_of(local_dir), rows_of(dask_dir)
    assert numbers(dask) == numbers(local)
    assert error_norms(dask) == error_norms(local)
    assert f"runs/min on Dask {cluster.address})" in result.stdout.strip().splitlines()[-1]
    assert json.loads((dask_dir / "sweep.json").read_text())["backend"] == "dask"


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _wait(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


@pytest.mark.live
def test_a_stopped_sweep_resumes_and_redoes_nothing_that_finished(far_scenario, local_sweep, tmp_path):
    """SIGTERM after the first runs: exit 130 and the finished rows in the journal; --resume
    runs only the others (the finished runs keep their one run folder) and the rows equal the
    uninterrupted sweep's."""
    _, local_dir = local_sweep
    process = subprocess.Popen([sys.executable, "-m", "skytow.cli.main", "sweep", str(far_scenario), *GRID,
                                "--jobs", "1", "--out", str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        _wait(lambda: any(tmp_path.glob(f"*/{JOURNAL_FILE}")) and
              len(Journal.read(next(tmp_path.glob(f"*/{JOURNAL_FILE}")))) >= 1, SWEEP_TIMEOUT_S, "a first row")
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 130, stderr[-2000:]
    sweep_dir = sweep_dir_of(tmp_path)
    assert f"finish it with: skytow sweep --resume {sweep_dir}" in stderr
    done = Journal.read(sweep_dir / JOURNAL_FILE)
    assert 1 <= len(done) < RUNS and all(row["status"] == "ok" for row in done.values())
    folders = {key: sorted((sweep_dir / "cells" / key).iterdir()) for key in done}
    assert all(len(f) == 1 for f in folders.values())

    result = sweep("--resume", sweep_dir, "--jobs", 2)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (f"sweep: resuming {sweep_dir}: {len(done)} of {RUNS} runs already done, {RUNS - len(done)} to run"
            in result.stderr)
    for key, before in folders.items():  # nothing that finished was run again
        assert sorted((sweep_dir / "cells" / key).iterdir()) == before
    rows = rows_of(sweep_dir)
    assert numbers(rows) == numbers(rows_of(local_dir))
    for row in rows:  # the kept rows are the journal's, their run folders the first ones
        key = Path(row["run_dir"]).parent.name
        if key in done:
            assert row == done[key]
    summary = json.loads((sweep_dir / "sweep.json").read_text())
    assert (summary["runs_kept"], summary["runs_run"]) == (len(done), RUNS - len(done))
    # Resuming a finished sweep runs nothing and prints the same tables.
    again = sweep("--resume", sweep_dir)
    assert again.returncode == 0 and f"{RUNS} of {RUNS} runs already done, 0 to run" in again.stderr
    assert "(nothing to run; 4 runs kept from before)" in again.stdout


@pytest.mark.live
def test_a_worker_killed_mid_sweep_loses_no_result(far_scenario, local_sweep, cluster, tmp_path):
    """SIGKILL a worker while it runs a cell: the scheduler gives its run to the other worker and
    every row is there, equal to the local backend's. The killed worker's run (an orphan now)
    ends by itself."""
    _, local_dir = local_sweep
    process = subprocess.Popen([sys.executable, "-m", "skytow.cli.main", "sweep", str(far_scenario), *GRID,
                                "--out", str(tmp_path), "--scheduler", cluster.address], cwd=REPO,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    orphans: list[int] = []
    try:
        # A worker runs its cells in itself, on a pool of node processes it starts with its
        # first cell (their start takes a second or more): a worker with node children has
        # taken a run and not handed its row back yet.
        def busy_worker():
            for worker in cluster.worker_processes:
                nodes = [c for c in _children(worker.pid) if " skytow.nodes.main " in _cmdline(c)]
                if worker.poll() is None and nodes:
                    return worker, nodes
            return None

        _wait(lambda: busy_worker() is not None, SWEEP_TIMEOUT_S, "a worker running a cell")
        victim, orphans = busy_worker()
        victim.kill()
        victim.wait(timeout=30)
        stdout, stderr = process.communicate(timeout=SWEEP_TIMEOUT_S)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, stderr[-3000:]
    rows = rows_of(sweep_dir_of(tmp_path))
    assert len(rows) == RUNS and numbers(rows) == numbers(rows_of(local_dir))
    assert error_norms(rows) == error_norms(rows_of(local_dir))
    # The killed worker's node processes (orphans now) see their parent gone and exit.
    _wait(lambda: not any(_running(pid) for pid in orphans), 300, f"the killed worker's nodes {orphans} to end")


def test_the_bench_figures_compare_median_rates_side_by_side(monkeypatch, tmp_path):
    """The sweep figures from made-up sweeps: the best backend's median runs/min over --jobs 1's,
    and Dask's overhead per run as the one-worker cluster's median wall per run minus --jobs 1's."""
    from skytow.bench import sweeps

    class FakeCluster:
        count = 0

        def __init__(self, workers, **_):
            FakeCluster.count += 1
            self.address = f"tcp://fake-{workers}"

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

    wall_per_run = {("--jobs", "1"): [6.0, 6.4], ("--jobs", "2"): [3.5, 3.9],
                    ("--scheduler", "tcp://fake-2"): [3.2, 4.6], ("--scheduler", "tcp://fake-1"): [6.3, 6.5]}
    calls = []

    def fake_sweep(out, seeds, *extra):
        calls.append(extra)
        wall = wall_per_run[extra][sum(c == extra for c in calls) - 1] * 2 * seeds
        return {"runs_run": 2 * seeds, "wall_s": wall, "runs_per_min": 60 * 2 * seeds / wall}

    monkeypatch.setattr(sweeps, "LocalDaskCluster", FakeCluster)
    monkeypatch.setattr(sweeps, "_sweep", fake_sweep)
    throughput, overhead = sweeps.sweep_backends(tmp_path, seeds=3, rounds=2)
    assert FakeCluster.count == 2 and len(calls) == 8
    assert calls[:4] == calls[4:][::-1]  # alternating rounds
    median_rate = lambda walls: (60 / walls[0] + 60 / walls[1]) / 2  # noqa: E731
    assert throughput.detail["best"] == "jobs 2"  # 16.0 runs/min against Dask's 15.9
    assert throughput.value == pytest.approx(median_rate([3.5, 3.9]))
    assert throughput.baseline == pytest.approx(median_rate([6.0, 6.4]))
    assert throughput.ratio == pytest.approx(throughput.value / throughput.baseline)
    assert throughput.met is (throughput.ratio >= 1.5)
    assert overhead.value == pytest.approx(6.4 - 6.2) and overhead.baseline == pytest.approx(6.2)
    assert overhead.ratio == pytest.approx(0.2 / 6.2) and overhead.met is True
