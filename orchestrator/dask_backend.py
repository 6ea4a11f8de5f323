"""``skytow sweep --scheduler tcp://HOST:PORT``: a sweep's runs on a Dask distributed cluster.

Each run of a sweep (one strategy of one cell) is one Dask task. The task is
:func:`orchestrator.sweep_executor.run_on_worker`: on the worker that takes it, it calls the same
:meth:`orchestrator.sweep_executor.CellRunner.run` as the local pool, so a run is the same real
multi-process ``skytow run`` over Zenoh (its own free ports, on node processes the worker
started and keeps for the sweep's later runs, as a local job does: stopped when the sweep
ends, through :func:`on_every_worker`), and its row is the same bits whichever backend ran it. Only the scheduling and the
collection differ: the client submits every run, takes the rows back in the order they finish
and hands each to the sweep (which writes it to its journal at once, see
:mod:`orchestrator.sweep`, its :class:`orchestrator.sweep_executor.DaskExecutor`).

A worker lost mid-run (killed, its host gone) loses nothing: the scheduler gives its runs to
another worker (:data:`ALLOWED_FAILURES` losses of one run's worker before the run is given up
as failed). A task cannot be interrupted once it runs, so Ctrl-C (or SIGTERM) on the sweep
cancels the runs not yet started; the runs under way finish on their workers, and their rows
are not collected (``--resume`` runs them again).

Workers need the project installed (the same skytow as the client) and a folder at the sweep
folder's path: each run writes its run folder there, on the worker's
host (one shared folder, or the same path on every host).

:class:`LocalDaskCluster` starts a scheduler and workers as processes on 127.0.0.1 (the tests
and the bench use it) and stops them, by pid, whatever happens.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

from skytow.system.errors import UsageError

# How long the client waits for the scheduler to answer before it gives up.
CONNECT_TIMEOUT_S = 10.0
# A run whose worker died this many times is given up (Dask's distributed.scheduler.allowed-failures).
ALLOWED_FAILURES = 3
CLUSTER_READY_TIMEOUT_S = 90.0
CLUSTER_STOP_GRACE_S = 10.0

def connect(address: str):
    """A Dask client of the scheduler at ``address``; a clear :class:`UsageError` if none answers."""
    from distributed import Client

    if "://" not in address:
        raise UsageError(f"--scheduler: expected a Dask scheduler address like tcp://HOST:8786, got {address!r}")
    try:
        return Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as error:
        raise UsageError(f"--scheduler {address}: no Dask scheduler answered within {CONNECT_TIMEOUT_S:.0f} s "
                            f"({type(error).__name__}); start one with: dask scheduler --port 8786, and a worker "
                            f"with: dask worker {address} --nthreads 1") from None


def run_dask(client, task: Callable[[dict], dict], keys: list[str], payloads: list[dict], *,
             on_row: Callable[[int, dict], None], failed_row: Callable[[int, str], dict], sweep_id: str) -> None:
    """Submit ``task(payload)`` for every run (:func:`orchestrator.sweep_executor.run_on_worker`: a
    function the workers import by name), hand each row to ``on_row(index, row)`` as it comes back. A run the
    cluster gave up on (its worker died :data:`ALLOWED_FAILURES` times) comes back as
    ``failed_row(index, reason)``. Raises what stopped it (SweepStopped, KeyboardInterrupt)
    after cancelling the runs not yet collected."""
    from distributed import as_completed

    futures = {}
    for index, (key, payload) in enumerate(zip(keys, payloads)):
        future = client.submit(task, payload, key=f"skytow-{sweep_id}-{key}", pure=False)
        futures[future] = index
    try:
        for future in as_completed(list(futures), loop=client.loop):
            index = futures[future]
            try:
                row = future.result()
            except Exception as error:  # noqa: BLE001 - KilledWorker, a worker without skytow, ...
                row = failed_row(index, f"Dask: {type(error).__name__}: {error}")
            on_row(index, row)
    except BaseException:
        client.cancel(list(futures))
        raise


def on_every_worker(client, function: Callable, *args) -> None:
    """``function(*args)`` on every worker still connected (a sweep's clean-up): a worker
    that is gone or fails it is skipped, with nothing raised."""
    try:
        client.run(function, *args, on_error="return")
    except Exception:  # noqa: BLE001 - the scheduler gone: nothing is left to clean on its workers
        pass


# -- a cluster on this machine: the tests and the bench -----------------------------------------
def _free_port() -> int:
    from skytow.transport.session import free_tcp_port

    return free_tcp_port()


class LocalDaskCluster:
    """``dask scheduler`` and ``workers`` x ``dask worker --nthreads 1`` as processes on
    127.0.0.1, stopped by pid (SIGTERM, then SIGKILL) when the ``with`` block ends.

    ``nanny=False`` runs each worker in the ``dask worker`` process itself (its pid is the
    worker's: killing it loses the worker for good); with a nanny, the nanny restarts a worker
    process that dies. Either way a run's node processes are children of the worker process."""

    def __init__(self, workers: int = 2, *, nanny: bool = False, log_dir: Path | None = None):
        self.workers, self.nanny, self.log_dir = workers, nanny, log_dir
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.scheduler: subprocess.Popen | None = None
        self.worker_processes: list[subprocess.Popen] = []
        self._logs = []

    def _start(self, name: str, args: list[str]) -> subprocess.Popen:
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log = open(self.log_dir / f"{name}.log", "ab")
            self._logs.append(log)
            out = err = log
        else:
            out = err = subprocess.DEVNULL
        return subprocess.Popen([sys.executable, "-m", "dask", *args], stdin=subprocess.DEVNULL, stdout=out,
                                stderr=err)

    def start_worker(self, name: str) -> subprocess.Popen:
        process = self._start(name, ["worker", self.address, "--nthreads", "1", "--name", name,
                                     "--no-dashboard", "--death-timeout", "30", "--host", "127.0.0.1",
                                     "--nanny" if self.nanny else "--no-nanny"])
        self.worker_processes.append(process)
        return process

    def __enter__(self) -> "LocalDaskCluster":
        try:
            self.scheduler = self._start("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                                       "--no-dashboard"])
            for i in range(self.workers):
                self.start_worker(f"worker-{i + 1}")
            self.wait_for_workers(self.workers)
        except BaseException:
            self.close()
            raise
        return self

    def wait_for_workers(self, count: int, timeout_s: float = CLUSTER_READY_TIMEOUT_S) -> None:
        from distributed import Client

        deadline = time.monotonic() + timeout_s
        while True:
            if self.scheduler.poll() is not None:
                raise RuntimeError(f"the Dask scheduler exited with status {self.scheduler.returncode}")
            try:
                with Client(self.address, timeout=5, set_as_default=False) as client:
                    client.wait_for_workers(count, timeout=max(1.0, deadline - time.monotonic()))
                    return
            except (OSError, TimeoutError) as error:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the local Dask cluster did not get {count} workers within "
                                       f"{timeout_s:.0f} s: {error}") from None
                time.sleep(0.5)

    def close(self) -> None:
        processes = [*self.worker_processes, *([self.scheduler] if self.scheduler else [])]
        for process in processes:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + CLUSTER_STOP_GRACE_S
        for process in processes:
            try:
                process.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        for log in self._logs:
            log.close()
        self._logs = []

    def __exit__(self, *exc) -> None:
        self.close()
