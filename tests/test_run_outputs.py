"""skytow run's outputs off the critical path: the plots and the recording written in order by
one thread while the run goes on, and matplotlib not imported until a plot is drawn."""

from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import REPO
from skytow.orchestrator.runs import OutputWorker


def test_the_output_worker_runs_its_jobs_in_order_in_another_thread():
    import threading

    done, threads = [], set()
    worker = OutputWorker()
    for index in range(5):
        worker.submit(lambda index=index: (done.append(index), threads.add(threading.current_thread().name)))
    worker.finish()
    assert done == [0, 1, 2, 3, 4] and threads == {"skytow-output"}


def test_the_first_failure_is_raised_by_finish_and_the_jobs_after_it_are_not_run():
    done = []
    worker = OutputWorker()
    worker.submit(lambda: done.append("plot"))
    worker.submit(lambda: (_ for _ in ()).throw(OSError("disk full")))
    worker.submit(lambda: done.append("recording"))
    with pytest.raises(OSError, match="disk full"):
        worker.finish()
    assert done == ["plot"]


def test_skytow_run_imports_no_matplotlib_until_it_draws():
    code = "import sys, skytow.cli.main, skytow.orchestrator.runs; print('matplotlib' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"
