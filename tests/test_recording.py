"""The Rerun recording of ``skytow run``: written for every run, accepted by ``rerun rrd verify``,
and read back with the rerun-sdk reader (entities present, ``|e|`` equal to the trace)."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from faultkit import short_far_toml

from skytow.results.recording import RECORDING_NAME

REPO = Path(__file__).resolve().parents[1]
RUN_TIMEOUT_S = 240.0
VERIFY_TIMEOUT_S = 60.0
# Software rendering (llvmpipe) of the viewer's first frames, plus a bound for its start.
SCREENSHOT_TIMEOUT_S = 240.0
# A short, lossy far-start run: watchdog stops and lost messages show up in a few periods.
SCENARIO = short_far_toml("rec-lossy", periods=12, mu=1.98, network={"latency_ms": 2.0, "jitter_ms": 1.0, "loss": 0.3, "seed": 3})
STRATEGIES = ("offline", "online")


def rerun_cli() -> Path:
    return Path(sys.executable).parent / "rerun"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("recording")
    scenario = root / "rec-lossy.toml"
    scenario.write_text(SCENARIO)
    done = subprocess.run([sys.executable, "-m", "skytow.cli.main", "run", str(scenario), "--out", str(root / "runs"),
                           "--json", "--quiet"], cwd=REPO, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout)
    assert summary["recording"] == str(Path(summary["run_dir"]) / RECORDING_NAME)
    return Path(summary["run_dir"])


def read_chunks(path: Path) -> dict[str, list]:
    from rerun.chunk import RrdReader

    chunks: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        chunks.setdefault(chunk.entity_path, []).append(chunk)
    return chunks


def series(chunks: list) -> tuple[np.ndarray, np.ndarray]:
    """The (time s, value) rows of a Scalars entity, in time order."""
    times, values = [], []
    for chunk in chunks:
        batch = chunk.to_record_batch().to_pydict()
        if "sim_time" not in batch:
            continue
        times += [t.total_seconds() for t in batch["sim_time"]]
        values += [row[0] for row in batch["Scalars:scalars"]]
    order = np.argsort(times, kind="stable")
    return np.asarray(times)[order], np.asarray(values)[order]


def trace_errors(run_dir: Path, strategy: str) -> tuple[np.ndarray, np.ndarray]:
    with open(run_dir / "rec-lossy" / f"trace-{strategy}.csv") as handle:
        rows = list(csv.DictReader(handle))
    return np.array([float(r["t_s"]) for r in rows]), np.array([float(r["error_norm"]) for r in rows])


def test_rrd_verify_accepts_the_recording(run_dir):
    done = subprocess.run([str(rerun_cli()), "rrd", "verify", str(run_dir / RECORDING_NAME)],
                          capture_output=True, text=True, timeout=VERIFY_TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "without error" in done.stdout + done.stderr


def test_recording_has_every_entity(run_dir):
    chunks = read_chunks(run_dir / RECORDING_NAME)
    for strategy in STRATEGIES:
        for item in ("platform", "cables", "robots", "velocity", "reference/platform", "reference/cables",
                     "reference/robots"):
            assert f"/rec-lossy/{strategy}/world/{item}" in chunks, item
        for item in ("error_norm", "log10_error_norm", "gain_per_s", "events", "latency_ms/{}/measurement",
                     "lost/{}/measurement"):
            path = f"/rec-lossy/{item.format(strategy)}" + ("" if "{}" in item else f"/{strategy}")
            assert path in chunks, path
    assert "/rec-lossy/latency_ms/online/command/planner" in chunks
    from rerun.chunk import RrdReader

    assert len(RrdReader(run_dir / RECORDING_NAME).blueprints()) == 1


def test_error_series_equals_the_trace(run_dir):
    chunks = read_chunks(run_dir / RECORDING_NAME)
    for strategy in STRATEGIES:
        times, values = series(chunks[f"/rec-lossy/error_norm/{strategy}"])
        trace_t, trace_e = trace_errors(run_dir, strategy)
        # The timeline is in integer nanoseconds; the values are the trace's float64, exactly.
        np.testing.assert_allclose(times, trace_t, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(values, trace_e)


def test_robots_move_and_losses_are_counted(run_dir):
    chunks = read_chunks(run_dir / RECORDING_NAME)
    summary = json.loads((run_dir / "summary.json").read_text())
    lost = summary["scenarios"][0]["strategies"]["offline"]["samples"]["lost"]
    times, counts = series(chunks["/rec-lossy/lost/offline/measurement"])
    assert lost > 0, "the lossy scenario should lose some samples"
    assert counts[-1] == lost and counts[0] == 0
    rows = sum(chunk.num_rows for chunk in chunks["/rec-lossy/offline/world/robots"] if not chunk.is_static)
    assert rows == len(trace_errors(run_dir, "offline")[0])


def test_view_names_a_missing_recording(tmp_path):
    done = subprocess.run([sys.executable, "-m", "skytow.cli.main", "view", str(tmp_path)], cwd=REPO,
                          capture_output=True, text=True, timeout=VERIFY_TIMEOUT_S)
    assert done.returncode == 2
    assert f"no recording at {tmp_path / RECORDING_NAME}" in done.stderr


def test_view_without_a_display_says_so(run_dir):
    env = {key: value for key, value in os.environ.items() if key not in ("DISPLAY", "WAYLAND_DISPLAY")}
    done = subprocess.run([sys.executable, "-m", "skytow.cli.main", "view", str(run_dir)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=VERIFY_TIMEOUT_S)
    assert done.returncode == 1
    assert "no display here" in done.stderr and "--screenshot" in done.stderr


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="no xvfb-run (apt-get install xvfb mesa-vulkan-drivers)")
def test_view_screenshot_renders_headless(run_dir, tmp_path):
    png = tmp_path / "view.png"
    env = {key: value for key, value in os.environ.items() if key not in ("DISPLAY", "WAYLAND_DISPLAY")}
    done = subprocess.run([sys.executable, "-m", "skytow.cli.main", "view", str(run_dir), "--screenshot", str(png),
                           "--window-size", "1200x700"], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=SCREENSHOT_TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-2000:]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _strips(chunks: list, column: str) -> list:
    """The rows of a LineStrips3D / Points3D column, static chunks first, then in time order."""
    rows = []
    for chunk in sorted(chunks, key=lambda c: not c.is_static):
        batch = chunk.to_record_batch().to_pydict()
        if column in batch:
            times = batch.get("sim_time", [None] * len(batch[column]))
            rows += [row for _, row in sorted(zip(times, batch[column]), key=lambda pair: (pair[0] is not None,
                                                                                            pair[0]))]
    return rows


def test_a_path_records_the_reference_path_and_a_ghost_platform_moving_along_it(tmp_path):
    from skytow.system import build, scenario as scenarios, simulate
    from skytow.results import recording
    from skytow.results.recording import geometry

    periods = 30
    scenario = scenarios.with_overrides(scenarios.load(REPO / "scenarios" / "path-r1-constant-velocity.toml"),
                                        {"control": {"periods": periods},
                                         "initial": {"e0": [0.01, -0.01, 0.0, 0.02, 0.0, 0.01, 0.0, 0.0, 0.01]}})
    model = build.model_for(scenario)
    recorded = recording.RecordedScenario(scenario.scenario.name, model, scenario.q_ref)
    for strategy in STRATEGIES:
        recorded.traces[strategy], _ = simulate.simulate_sampled(scenario, strategy, 25.0)
    path = recording.write_recording(tmp_path / RECORDING_NAME, [recorded], recording_id="path-test")
    chunks = read_chunks(path)
    name = scenario.scenario.name
    for strategy in STRATEGIES:
        world = f"/{name}/{strategy}/world"
        reference = np.asarray(recorded.traces[strategy].reference)
        vertices, robots = geometry(model, reference)
        # The reference paths: one strip of N+1 centroids, three of N+1 robot positions (static).
        (centroid,) = _strips(chunks[f"{world}/path/centroid"], "LineStrips3D:strips")
        (strip,) = centroid
        assert len(strip) == periods + 1
        np.testing.assert_allclose(strip, reference[:, 3:6], rtol=0, atol=1e-6)  # stored as float32
        (robot_strips,) = _strips(chunks[f"{world}/path/robots"], "LineStrips3D:strips")
        assert len(robot_strips) == 3
        for i, strip in enumerate(robot_strips):
            np.testing.assert_allclose(strip, robots[:, i], rtol=0, atol=1e-6)
        # The ghost: one closed triangle (4 points) and three robots per sample, at q^d(t_h).
        ghost = _strips(chunks[f"{world}/ghost/platform"], "LineStrips3D:strips")
        assert len(ghost) == periods + 1
        for h, row in enumerate(ghost):
            (triangle,) = row
            np.testing.assert_allclose(triangle, np.vstack([vertices[h], vertices[h, :1]]), rtol=0, atol=1e-6)
        ghost_robots = _strips(chunks[f"{world}/ghost/robots"], "Points3D:positions")
        assert len(ghost_robots) == periods + 1
        np.testing.assert_allclose(np.asarray(ghost_robots), robots, rtol=0, atol=1e-6)
        # Beside the real platform, which starts off the path (e0) and so is elsewhere at t = 0.
        real = _strips(chunks[f"{world}/platform"], "LineStrips3D:strips")
        assert len(real) == periods + 1
        assert np.abs(np.asarray(real[0][0]) - np.asarray(ghost[0][0])).max() > 0.005
        # The reference's ghost is the one at q^d(t_h): no second one fixed at q^r (issue 28).
        assert not any(entity.startswith(f"{world}/reference/") for entity in chunks)
    done = subprocess.run([str(rerun_cli()), "rrd", "verify", str(path)], capture_output=True, text=True,
                          timeout=VERIFY_TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-2000:]


def test_a_run_without_a_path_records_no_path_entities(run_dir):
    chunks = read_chunks(run_dir / RECORDING_NAME)
    assert not [entity for entity in chunks if "/world/path/" in entity or "/world/ghost/" in entity]


def test_the_recording_is_written_scenario_by_scenario_with_one_blueprint_at_the_end(tmp_path):
    """RecordingWriter (skytow run's): each scenario goes into the file when added, so its
    traces need not stay in memory; the blueprint comes at close; nothing added, no file."""
    from rerun.chunk import RrdReader

    from skytow.system import build, scenario as scenarios, simulate
    from skytow.results import recording

    path = tmp_path / RECORDING_NAME
    writer = recording.RecordingWriter(path, recording_id="by-parts")
    sizes, errors = [], {}
    for name in ("paper-near-online", "paper-far-online"):
        scenario = scenarios.with_overrides(scenarios.load(REPO / "scenarios" / f"{name}.toml"),
                                            {"control": {"periods": 12}})
        part = recording.RecordedScenario(name, build.model_for(scenario), scenario.q_ref)
        part.traces["offline"], _ = simulate.simulate_sampled(scenario, "offline", 25.0)
        errors[name] = part.traces["offline"].error_norm
        writer.add(part)
        sizes.append(path.stat().st_size)  # on disk already, before the run is over
    assert 0 < sizes[0] < sizes[1]
    assert writer.close() == path
    chunks = read_chunks(path)
    for name in errors:
        assert f"/{name}/offline/world/platform" in chunks
        times, values = series(chunks[f"/{name}/error_norm/offline"])
        np.testing.assert_allclose(values, errors[name], rtol=1e-15, atol=0)
    assert len(RrdReader(path).blueprints()) == 1
    empty = recording.RecordingWriter(tmp_path / "none.rrd", recording_id="none")
    assert empty.close() is None and not (tmp_path / "none.rrd").exists()
