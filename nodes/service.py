"""A node service: a node started by someone else (docker compose, another host) that learns
from the orchestrator's plan board what to run, part after part.

The protocol is in :mod:`orchestrator.external` (the board's side); this module is the
node's side, and imports no orchestrator code.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from skytow.nodes.commands import node_command, terminate
from skytow.transport.access import credentials_from_env
from skytow.transport.session import (ROUTER_ENV, LivelinessWatcher, declare_liveliness_token, init_quiet_logging,
                               install_sigterm_exit, make_config, run_prefix)

PLAN_KEY = "plan"
ORCHESTRATOR = "orchestrator"
# How long a node service waits for the orchestrator to appear (image start, the mu estimate).
ORCHESTRATOR_WAIT_S = 300.0
# Zenoh client sessions retry while the router is still starting.
OPEN_RETRY_S = 60.0
OPEN_RETRY_PAUSE_S = 1.0
PLAN_QUERY_TIMEOUT_S = 2.0
PLAN_POLL_S = 0.2
CHILD_STOP_GRACE_S = 5.0
PLAN_FIELDS = ("part", "strategy", "clock", "nodes", "gain_per_s", "scenario")
# Where the orchestrator's exit status is written under compose (docker-compose.yml).
EXIT_FILE_ENV = "SKYTOW_ORCHESTRATOR_EXIT_FILE"
# A file that old was left by an earlier run: written up to this long before our start counts.
EXIT_FILE_SLACK_S = 1.0


class ExternalError(RuntimeError):
    """An external node service cannot go on; the message says why."""


def client_config(connect: tuple[str, ...] = ()) -> zenoh.Config:
    """A client of ``connect`` (default ``$SKYTOW_ZENOH_ROUTER``) with this service's credentials."""
    user, password = credentials_from_env()
    return make_config("client" if connect else None, connect=connect, user=user, password=password)


def open_session(config_factory, *, retry_s: float = OPEN_RETRY_S) -> zenoh.Session:
    """``zenoh.open``, retried while the router is not up yet (a compose start race)."""
    deadline = time.monotonic() + retry_s
    while True:
        try:
            return zenoh.open(config_factory())
        except zenoh.ZError as error:
            if time.monotonic() > deadline:
                raise ExternalError(f"cannot reach the Zenoh router (${ROUTER_ENV}) within {retry_s:.0f} s: {error}") from None
            time.sleep(OPEN_RETRY_PAUSE_S)


def _query_plan(session: zenoh.Session, key: str) -> dict | None:
    for reply in session.get(key, timeout=PLAN_QUERY_TIMEOUT_S):
        if reply.ok is None:
            continue
        try:
            plan = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            return None
        if isinstance(plan, dict) and (plan.get("part") is None or all(name in plan for name in PLAN_FIELDS)):
            return plan
    return None


class NodeService:
    """One node's external service (module docstring)."""

    def __init__(self, name: str, *, run_id: str, router: str, workdir: Path, exit_file: str | None = None,
                 wait_s: float = ORCHESTRATOR_WAIT_S):
        self.name, self.run_id, self.router, self.workdir = name, run_id, router, workdir
        self.prefix = run_prefix(run_id)
        self.done: set[str] = set()
        self.exit_file = Path(exit_file) if exit_file else None
        self.wait_s = wait_s
        self.started = time.time()

    def orchestrator_exited(self) -> int | None:
        """The status the orchestrator wrote to the exit file after this service started, or None."""
        if self.exit_file is None:
            return None
        try:
            if self.exit_file.stat().st_mtime < self.started - EXIT_FILE_SLACK_S:
                return None  # an earlier run's
            text = self.exit_file.read_text().strip()
        except OSError:
            return None
        return int(text) if text.lstrip("-").isdigit() else None

    def log(self, text: str) -> None:
        print(f"{self.name} [{self.run_id}]: {text}", file=sys.stderr, flush=True)

    def serve(self) -> int:
        init_quiet_logging()
        with open_session(lambda: client_config((self.router,))) as session:
            watcher = LivelinessWatcher(session, self.prefix + f"alive/{ORCHESTRATOR}")
            token = declare_liveliness_token(session, self.prefix + f"alive/{self.name}")
            try:
                self._wait_for_orchestrator(watcher)
                self.log("orchestrator is up")
                while self._orchestrator_up(watcher):
                    plan = _query_plan(session, self.prefix + PLAN_KEY)
                    if plan and plan["part"] and plan["part"] not in self.done:
                        self.done.add(plan["part"])
                        if self.name in plan["nodes"]:
                            self._run_part(plan, watcher)
                    time.sleep(PLAN_POLL_S)
            finally:
                token.undeclare()
                watcher.close()
        self.log(f"orchestrator has gone; {len(self.done)} part(s) seen, exiting")
        return 0

    def _wait_for_orchestrator(self, watcher: LivelinessWatcher) -> None:
        key = self.prefix + f"alive/{ORCHESTRATOR}"
        deadline = time.monotonic() + self.wait_s
        while not watcher.wait_for(key, alive=True, timeout_s=min(PLAN_POLL_S * 5, self.wait_s)):
            status = self.orchestrator_exited()
            if status is not None:
                raise ExternalError(f"the orchestrator of run {self.run_id} exited with status {status} "
                                    "before it came up; its output says why (docker compose logs orchestrator)")
            if time.monotonic() > deadline:
                raise ExternalError(f"no orchestrator for run {self.run_id} within {self.wait_s:.0f} s; "
                                    f"start 'skytow run --external-nodes --run-id {self.run_id}'")

    def _orchestrator_up(self, watcher: LivelinessWatcher) -> bool:
        return self.prefix + f"alive/{ORCHESTRATOR}" in watcher.alive()

    def _run_part(self, plan: dict, watcher: LivelinessWatcher) -> None:
        scenario_path = self.workdir / f"{plan['part']}.json"
        scenario_path.write_text(plan["scenario"])
        command = node_command(self.name, scenario_path=scenario_path, strategy=plan["strategy"], run_id=plan["part"],
                               clock=plan["clock"], connect=self.router, gain_per_s=float(plan["gain_per_s"]))
        self.log(f"part {plan['part']}: starting the {plan['strategy']} node")
        child = subprocess.Popen(command, stdin=subprocess.DEVNULL)
        try:
            while child.poll() is None:
                if not self._orchestrator_up(watcher):
                    raise ExternalError(f"the orchestrator went away during part {plan['part']}")
                time.sleep(PLAN_POLL_S)
        finally:
            terminate(child, CHILD_STOP_GRACE_S)
        self.log(f"part {plan['part']}: node exited with status {child.returncode}")


def serve_node(name: str, *, run_id: str, router: str | None) -> int:
    """``skytow node KIND --external``: 0 when the orchestrator finished, 1 on failure."""
    router = router or os.environ.get(ROUTER_ENV, "").strip()
    if not router:
        raise ExternalError(f"--external: no router to connect to; set ${ROUTER_ENV}=tcp/HOST:7447 or give --connect")
    install_sigterm_exit()  # docker stop: unwind, stopping the node process we started
    with tempfile.TemporaryDirectory(prefix=f"skytow-{name}-") as workdir:
        return NodeService(name, run_id=run_id, router=router, workdir=Path(workdir),
                           exit_file=os.environ.get(EXIT_FILE_ENV) or None).serve()
