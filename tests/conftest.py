"""Shared fixtures for the science-core tests: the Fly-Crane of MODEL.md, its reference
configuration q^r, the paper's sampling period, and a bounded ``skytow`` subprocess runner."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plant.model import FlyCrane

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "scenarios"
# MODEL.md, "Reference configuration": alpha^r = 75 deg each, q_L^r = [0.5, 0.5, 0, 0, 0, 0].
ALPHA_REF_DEG = 75.0
LOAD_REF = (0.5, 0.5, 0.0, 0.0, 0.0, 0.0)
PERIOD_S = 0.01
# A bound on any single CLI run; `skytow figures` takes ~10 s on two cores.
CLI_TIMEOUT_S = 120.0


def reference_q() -> np.ndarray:
    """``q^r``, shape (9,), rad and m."""
    return np.concatenate([np.full(3, np.deg2rad(ALPHA_REF_DEG)), LOAD_REF])


@pytest.fixture(scope="session")
def model() -> FlyCrane:
    return FlyCrane()


@pytest.fixture
def q_ref() -> np.ndarray:
    # A fresh copy per test: a test that mutates it cannot leak into another.
    return reference_q()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


@pytest.fixture(scope="session")
def run_cli():
    """``run_cli(*args)`` runs ``python -m orchestrator.cli *args`` in the repository root
    and returns the ``CompletedProcess`` (text stdout/stderr), never waiting longer than
    ``CLI_TIMEOUT_S``."""

    def run(*args: str, timeout_s: float = CLI_TIMEOUT_S) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "orchestrator.cli", *map(str, args)],
            cwd=REPO, capture_output=True, text=True, timeout=timeout_s,
        )

    return run


# -- hypothesis: derandomised in CI -------------------------------------------------------
# Locally the examples are random (new ones every run, failures kept in .hypothesis/); in CI
# (CI set) they are derived from each test alone, so whether a change is caught never
# depends on luck, and a CI failure reproduces bit for bit.
from hypothesis import settings as _hypothesis_settings  # noqa: E402

_hypothesis_settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI"):
    _hypothesis_settings.load_profile("ci")


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """In CI a skipped test is a finding, not a footnote: list every skip under a banner."""
    if not os.environ.get("CI"):
        return
    skipped = terminalreporter.stats.get("skipped", [])
    if not skipped:
        return
    terminalreporter.section(f"CI: {len(skipped)} TEST(S) SKIPPED: their checks did not run", sep="!", red=True)
    for report in skipped:
        location = report.nodeid or (report.location[0] if report.location else "?")
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        terminalreporter.write_line(f"SKIPPED IN CI: {location}: {reason}", red=True, bold=True)
