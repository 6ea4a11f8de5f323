"""Nodes started by someone else (docker compose, another host): how they learn what to run.

``skytow run --external-nodes --run-id ID`` does not start node processes. It joins the Zenoh
network as a client of ``$SKYTOW_ZENOH_ROUTER`` and, for the whole command, holds the
liveliness token ``skytow/ID/alive/orchestrator`` and answers queries on ``skytow/ID/plan``
with the part of the run under way: one strategy of one scenario, as a JSON object

    {"part": "ID-<scenario>-<strategy>", "strategy": "offline", "clock": "sim",
     "nodes": ["plant", "sensor", "agent-1", ...], "gain_per_s": 25.2,
     "scenario": "<the resolved scenario, JSON>"}

or ``{"part": null}`` before the first part. Each part then runs exactly as a local
``skytow run`` would, under ``skytow/<part>/...``.

``skytow node KIND --external --run-id ID`` (one per compose service) is the other side: it
holds the token ``skytow/ID/alive/<node>`` for its whole life (so the orchestrator knows a
service that has gone, a stopped or killed container, and does not wait for it in the next
part), waits for the orchestrator's token, polls the plan, and for every part that needs it starts
the ordinary node process (``skytow node KIND --scenario ... --run-id <part>``, the very
command a local run launches) and waits for it to finish. It exits 0 once the orchestrator
has gone (the orchestrator waits for the services to leave before it exits: PlanBoard.finish);
it exits 1 if the orchestrator never comes or vanishes in the middle of a part, after
stopping its node process. Under compose the orchestrator also writes its exit status to a
shared file (``$SKYTOW_ORCHESTRATOR_EXIT_FILE``): a service that sees it written after its own
start stops waiting at once (an orchestrator that failed before it ever came up, a usage
error, no longer keeps the services waiting :data:`ORCHESTRATOR_WAIT_S`). So one set of services runs the whole comparison, both strategies
and every scenario, in sequence; the planner's service simply sits out the offline parts.

Access control under compose
----------------------------
Every session here (and the node processes a service starts, which inherit its environment)
authenticates with ``$SKYTOW_ZENOH_USER`` / ``$SKYTOW_ZENOH_PASSWORD`` when they are set.
:func:`write_compose_access` (``skytow access DIR``) writes what the secure deployment
(``docker-compose.secure.yml``) mounts: the router's config with the auth dictionary and the
access rules of :mod:`transport.access` for every node of either strategy plus the plan
board (``plan_board=True``), the dictionary itself, and one ``<service>.env`` per service.
The rules cover every run id (``skytow/*/...``), so ``SKYTOW_RUN_ID`` may change freely.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import zenoh

from skytow.nodes.service import (ORCHESTRATOR, PLAN_KEY, PLAN_POLL_S, client_config,
                           open_session)
import skytow.plant  # noqa: F401  (its system registry installs the default wire layout: transport names no system)
from skytow.transport.graph import GRAPH
from skytow.transport.access import Access
from skytow.transport.session import LivelinessWatcher, declare_liveliness_token, init_quiet_logging, run_prefix

# At the end of a compose run the orchestrator waits this long at most for the node services
# to leave, and then for the router (PlanBoard.finish).
SERVICES_LEAVE_S = 15.0
ROUTER_LEAVE_S = 10.0
SECRETS_GONE_NAME = "secrets-gone"
SECRETS_LEAVE_S = 5.0
# What write_compose_access writes, and where the router container finds the dictionary.
ROUTER_CONFIG_NAME = "zenoh-router.json5"
DICTIONARY_NAME = "auth.txt"
ROUTER_DICTIONARY_PATH = "/etc/zenoh/auth.txt"
# The compose deployment's secrets volume (write_compose_access(volume=True)): the router's
# files in a folder only root reads, and each service's credentials readable only by the user
# its container runs as (docker-compose.yml gives each node service this uid; the
# orchestrator's file goes to the owner of the results, who the orchestrator runs as).
VOLUME_ROUTER_DIR = "router"
VOLUME_DICTIONARY_PATH = "/secrets/router/auth.txt"
SERVICE_UIDS = {"plant": 10001, "sensor": 10002, "planner": 10003, "agent-1": 10004, "agent-2": 10005,
                "agent-3": 10006}
# An agent beyond the Fly-Crane's three (docker-compose.cdpr6.yml: agent-4..6) runs as 10003 + i.
AGENT_UID_BASE = 10003


def service_uid(name: str) -> int:
    """The uid a node service's container runs as (its secret file's owner); 0 for none."""
    if name in SERVICE_UIDS:
        return SERVICE_UIDS[name]
    prefix, _, index = name.partition("-")
    return AGENT_UID_BASE + int(index) if prefix == "agent" and index.isdigit() and int(index) > 0 else 0


class PlanBoard:
    """The orchestrator's side (module docstring): its token, the ``plan`` queryable, and
    which node services are up, or were and have gone."""

    def __init__(self, run_id: str):
        self.run_id = run_id
        self.plan: dict = {"part": None}
        self.session = None
        self.seen: set[str] = set()

    def __enter__(self) -> PlanBoard:
        init_quiet_logging()
        self.session = open_session(client_config)
        prefix = self.prefix = run_prefix(self.run_id)
        self.queryable = self.session.declare_queryable(prefix + PLAN_KEY, self._on_query)
        self.services = LivelinessWatcher(self.session, prefix + "alive/*")
        self.token = declare_liveliness_token(self.session, prefix + f"alive/{ORCHESTRATOR}")
        return self

    def gone(self) -> set[str]:
        """Node services that were up during this run and are no longer (their container stopped)."""
        up = {key.rsplit("/", 1)[-1] for key in self.services.alive()} - {ORCHESTRATOR}
        self.seen |= up
        return self.seen - up

    def _on_query(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps(self.plan).encode())

    def announce(self, *, part: str, strategy: str, clock: str, nodes, gain_per_s: float, scenario_json: str) -> None:
        self.plan = {"part": part, "strategy": strategy, "clock": clock, "nodes": list(nodes),
                     "gain_per_s": gain_per_s, "scenario": scenario_json}

    def finish(self, status: int, exit_file: str | None) -> None:
        """The end of a compose run, in order, so that nothing of it outlives the orchestrator
        (a `docker compose run` right after finds no service still on its way out): the token
        goes, the node services leave (their tokens go, bounded by :data:`SERVICES_LEAVE_S`),
        the exit status is written (the router ends on it), and the router's link drops
        (bounded by :data:`ROUTER_LEAVE_S`). A SIGTERM meanwhile (compose stopping the rest
        once a node service exited) ends the waiting; the status stays, and later ones are ignored."""
        import signal

        class _Stop(Exception):
            pass

        def stop(_signum, _frame):
            raise _Stop()

        signal.signal(signal.SIGTERM, stop)
        try:
            self.token.undeclare()
            self.token = None
            deadline = time.monotonic() + SERVICES_LEAVE_S
            while {key for key in self.services.alive() if not key.endswith(f"/{ORCHESTRATOR}")} \
                    and time.monotonic() < deadline:
                time.sleep(PLAN_POLL_S)
            if exit_file:
                Path(exit_file).write_text(f"{status}\n")
                deadline = time.monotonic() + ROUTER_LEAVE_S
                while self.session.info.routers_zid() and time.monotonic() < deadline:
                    time.sleep(PLAN_POLL_S)
                # docker-compose.yml's secrets service says when it is leaving too.
                gone, written = Path(exit_file).parent / SECRETS_GONE_NAME, Path(exit_file).stat().st_mtime
                deadline = time.monotonic() + SECRETS_LEAVE_S
                while time.monotonic() < deadline and not (gone.exists() and gone.stat().st_mtime >= written):
                    time.sleep(PLAN_POLL_S)
        except _Stop:
            pass
        finally:
            # The run is over and its status decided: a SIGTERM from here on (compose stopping
            # everything once a service left) must not turn it into 143.
            signal.signal(signal.SIGTERM, signal.SIG_IGN)

    def __exit__(self, *exc) -> bool:
        if self.token is not None:
            self.token.undeclare()
        self.services.close()
        self.queryable.undeclare()
        self.session.close()
        return False


# -- access control under compose ------------------------------------------------------------
def compose_streams(system: str | None = None) -> tuple[dict[str, tuple[str, ...]], dict[str, tuple[str, ...]]]:
    """Node -> the streams it puts on, and subscribes to, in either strategy, in a run of the
    system ``system`` (a ``[system] kind``; None: the default system's graph)."""
    from skytow.plant.system import system_class
    from skytow.transport.graph import graph_for

    graph = GRAPH if system is None else graph_for(system_class(system).agents)
    names = [name for name in graph.all_node_names() if graph.node(name).strategies]  # not the ROS 2 bridge
    return ({name: graph.node(name).publishes for name in names}, {name: graph.node(name).subscribes for name in names})


_OVERRIDE_HEAD = """\
# The {kind} system (`[system] kind = "{kind}"`, docs/systems.md) under docker compose: an
# override of docker-compose.yml that adds its agents {names} (the base file has
# {base}, the Fly-Crane's), one service each, and tells the secrets service to write their
# credentials and access rules (`skytow access --system {kind}`, through SKYTOW_SYSTEM).
# Written by `skytow access --system {kind} --compose-override` (orchestrator/external.py):
# regenerate it, do not edit it.
#
#   SKYTOW_SCENARIO={scenario} docker compose -f docker-compose.yml -f {file} run --build --rm orchestrator
#
# Each agent service is the base file's {last} but for its index, its own user (10003 + i,
# orchestrator/external.py service_uid) and its own secret file; the orchestrator waits for
# them as for the others. A secrets volume written for the Fly-Crane is completed (the new
# agents get new passwords, the others are kept). With the secrets in a host folder
# (docker-compose.secure.yml) this file is not enough: that override gives {base} their env
# files only.

x-{kind}-agent: &{kind}-agent
  image: skytow:local
  depends_on:
    secrets:
      condition: service_healthy
    router:
      condition: service_started
  volumes:
    - secrets:/secrets:ro
    - control:/control:ro
  init: true
  restart: "no"

services:
  secrets:
    environment:
      SKYTOW_SYSTEM: {kind}

  # The router reads its configuration once: from a volume written for the Fly-Crane it would
  # start before the secrets service has added {names} and refuse them. So here it waits for
  # the secrets service of this run (the base file's router does not, and needs not).
  router:
    depends_on:
      secrets:
        condition: service_healthy
"""
_OVERRIDE_AGENT = """
  agent-{i}:
    <<: *{kind}-agent
    user: "{uid}:{uid}"
    environment:
      SKYTOW_ZENOH_ROUTER: tcp/router:7447
      SKYTOW_ORCHESTRATOR_EXIT_FILE: /control/orchestrator-exit
      PYTHONUNBUFFERED: "1"
      SKYTOW_ZENOH_CREDENTIALS_FILE: /secrets/agent-{i}.env
    command: skytow node agent --index {i} --external --run-id ${{SKYTOW_RUN_ID:-compose}}
"""


def compose_override_name(system: str) -> str:
    return f"docker-compose.{system}.yml"


def compose_override(system: str) -> str:
    """The docker compose override that runs ``system`` (a ``[system] kind``): a service for each
    of its agents beyond docker-compose.yml's (the default system's), the orchestrator waiting
    for them, the secrets service told the system. ValueError for a system with no agent beyond."""
    from skytow.plant.system import canonical_kind, system_class
    from skytow.system.scenario import SCENARIO_DIR

    kind = canonical_kind(system)
    base = GRAPH.agents
    extra = [i for i in system_class(kind).agents if i not in base]
    if not extra:
        raise ValueError(f"{kind}: docker-compose.yml has its agents already ({', '.join(map(str, base))}): "
                         "no override is needed")
    scenario = f"scenarios/{kind}-far.toml" if (SCENARIO_DIR / f"{kind}-far.toml").exists() else "<a scenario>"
    names = (f"agent-{extra[0]}..{extra[-1]}" if len(extra) > 2 else " and ".join(f"agent-{i}" for i in extra))
    text = _OVERRIDE_HEAD.format(kind=kind, names=names, base=f"agent-{base[0]}..{base[-1]}", scenario=scenario,
                                 file=compose_override_name(kind), last=f"agent-{base[-1]}")
    text += "".join(_OVERRIDE_AGENT.format(kind=kind, i=i, uid=service_uid(f"agent-{i}")) for i in extra)
    text += "\n  orchestrator:\n    depends_on:\n" + "".join(
        f"      agent-{i}:\n        condition: service_started\n" for i in extra)
    return text


def write_compose_access(directory: str | Path, *, new_passwords: bool = False,
                         dictionary_path: str = ROUTER_DICTIONARY_PATH, volume: bool = False,
                         owner: tuple[int, int] | None = None, system: str | None = None) -> list[Path]:
    """The secure compose deployment's files in ``directory`` (module docstring); the paths.

    Passwords already in ``directory``'s dictionary are kept unless ``new_passwords``; the
    router config names the dictionary by its path inside the router container. With
    ``volume`` (the ``secrets`` service, as root) the router's files go in ``router/`` (mode
    0700) and each ``<service>.env`` is made read-only for that service's user
    (:func:`service_uid`; the orchestrator's for ``owner``, uid and gid). ``system`` (a
    ``[system] kind``, None: the default system) says which nodes there are: ``cdpr6`` adds
    agent-4..6 (docker-compose.cdpr6.yml); a node the kept dictionary lacks gets a new password.
    """
    if volume:
        return _write_volume(Path(directory), new_passwords=new_passwords, owner=owner, system=system)
    directory = Path(directory)
    publications, subscriptions = compose_streams(system)
    dictionary = directory / DICTIONARY_NAME
    access = Access.generate(publications, subscriptions, plan_board=True)
    if dictionary.exists() and not new_passwords:
        kept = Access.from_dictionary(dictionary, {}, {}, plan_board=True).passwords
        access = Access({**access.passwords, **kept}, publications, subscriptions, plan_board=True)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / ".gitignore").write_text("# Secrets written by 'skytow access': never commit them.\n*\n")
    written = [access.write_dictionary(dictionary)]
    router = directory / ROUTER_CONFIG_NAME
    router.write_text("// Written by 'skytow access' (transport/access.py): regenerate, do not edit.\n"
                      + json.dumps(access.router_json(dictionary_path), indent=2) + "\n")
    written.append(router)
    written.extend(access.write_env_file(user, directory / f"{user}.env") for user in access.passwords)
    return written


def _write_volume(directory: Path, *, new_passwords: bool, owner: tuple[int, int] | None,
                  system: str | None = None) -> list[Path]:
    """The secrets volume, each file replaced atomically (the router may be reading its
    configuration from an earlier start while this runs)."""
    router = directory / VOLUME_ROUTER_DIR
    staging = directory / ".staging"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(mode=0o700, parents=True)
    kept = (router / DICTIONARY_NAME).exists() and not new_passwords
    if kept:
        shutil.copy2(router / DICTIONARY_NAME, staging / DICTIONARY_NAME)
    router.mkdir(mode=0o700, exist_ok=True)
    os.chmod(router, 0o700)
    directory.chmod(0o755)
    written = []
    for path in write_compose_access(staging, new_passwords=new_passwords, dictionary_path=VOLUME_DICTIONARY_PATH,
                                     system=system):
        if path.suffix == ".env":  # the services' files live beside the router's folder, not in it
            uid, gid = owner if path.stem == ORCHESTRATOR and owner else (service_uid(path.stem),) * 2
            os.chown(path, uid, gid)
            os.chmod(path, 0o400)
            target = directory / path.name
        else:
            target = router / path.name
        os.replace(path, target)
        written.append(target)
    shutil.rmtree(staging, ignore_errors=True)
    print(f"secrets: {'kept the' if kept else 'generated new'} passwords of {len(written) - 2} services "
          f"in {directory} (each readable by its own service only)")
    return written
