"""Shared fixtures for the science-core tests: the Fly-Crane of MODEL.md, its reference
configuration q^r, the paper's sampling period, and a bounded ``skytow`` subprocess runner."""

from __future__ import annotations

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
