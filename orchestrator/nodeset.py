"""The nodes of a bus run, behind one interface: nodes the run launches as processes of its
own, nodes served by the processes of a job's :class:`orchestrator.launch.NodePool`, and
external nodes (compose services, another host: :mod:`orchestrator.external`) that the run
only joins through a router.

A :class:`NodeSet` says how the orchestrator's Zenoh session is made (a listening peer the
launched nodes connect to, or a client of the router), opens the part's processes (a
:class:`orchestrator.launch.PartGroup`, or for external nodes an empty group), starts a node
(a fault's restart too), and what to tell a user waiting for the nodes or looking for their
output. Where a launched node runs is its :class:`Placement` (a launch wrapper such as ``ip
netns exec NS``, and the endpoint it connects to)."""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence


from skytow.orchestrator.launch import NodePool, PartSpec, ProcessGroup
from skytow.transport.access import credentials_from_env
from skytow.transport.session import free_tcp_port, loopback_endpoint, make_config

AUTH_DICTIONARY_NAME = "zenoh-auth.txt"


@dataclass(frozen=True)
class Placement:
    """Where one launched node runs: ``wrapper`` is put before its command (``["ip", "netns",
    "exec", "ns-sensor"]``: in a network namespace of its own; it must exec the node, so the
    pid held is the node's), and it connects to ``connect`` instead of the run's endpoint (one
    of the run's ``extra_listen`` endpoints the namespace reaches)."""

    wrapper: tuple[str, ...] = ()
    connect: str | None = None


class NodeSet:
    """What a bus run needs of its nodes (module docstring)."""

    launches = True
    # The endpoint the run's session listens on (launched nodes; None: a free loopback port
    # when the run starts) or connects to (external nodes: the router).
    listen: str | None = None

    def endpoint(self) -> str:
        raise NotImplementedError

    def config(self, endpoint: str, access, log_dir: Path):
        """The Zenoh configuration of the run's own session (``access``: a secure run's rules, or None)."""
        raise NotImplementedError

    def open(self, stack: contextlib.ExitStack, log_dir: Path):
        """The part's processes by name (entered on ``stack``: left, they are stopped or retired)."""
        raise NotImplementedError

    def start(self, group, spec: PartSpec) -> None:
        raise NotImplementedError

    def gone(self) -> set[str]:
        """The nodes known to have gone for good (an external service whose container stopped)."""
        return set()

    def waiting_text(self, strategy: str, nodes: Sequence[str]) -> str:
        raise NotImplementedError

    def logs_text(self, log_dir: Path, nodes: Sequence[str]) -> str:
        """Where the output of ``nodes`` is, for a failure's message."""
        raise NotImplementedError

    def trace_logs_text(self, log_dir: Path) -> str:
        raise NotImplementedError


class LocalNodes(NodeSet):
    """Node processes on this machine: those of ``pool`` (a job's, serving its parts in turn)
    or, with no pool, of a pool of this part's own, stopped at its end; the run listens on
    ``listen`` (default: a free loopback port) and on ``extra_listen`` (``skytow run --listen``:
    a veth address a namespaced node connects to, say); each node runs where its
    :class:`Placement` says (by default: here, connected to the run's endpoint)."""

    def __init__(self, pool: NodePool | None = None, *, listen: str | None = None, extra_listen: Sequence[str] = (),
                 placement: Mapping[str, Placement] | None = None):
        self.pool, self.listen, self.extra_listen = pool, listen, tuple(extra_listen)
        self.placement = dict(placement or {})

    def endpoint(self) -> str:
        return self.listen or loopback_endpoint(free_tcp_port())

    def config(self, endpoint: str, access, log_dir: Path):
        listen = [endpoint, *self.extra_listen]
        if access is None:
            return make_config("peer", listen=listen)
        dictionary = access.write_dictionary(log_dir / AUTH_DICTIONARY_NAME)
        return access.listener_config(listen, dictionary)

    def open(self, stack: contextlib.ExitStack, log_dir: Path):
        pool = self.pool if self.pool is not None else stack.enter_context(NodePool())
        return stack.enter_context(pool.part(log_dir))

    def start(self, group, spec: PartSpec) -> None:
        place = self.placement.get(spec.name)
        if place is not None:
            spec = dataclasses.replace(spec, wrapper=tuple(place.wrapper), connect=place.connect or spec.connect)
        group.start(spec)

    def waiting_text(self, strategy: str, nodes: Sequence[str]) -> str:
        return f"{strategy}: starting {len(nodes)} node processes"

    def logs_text(self, log_dir: Path, nodes: Sequence[str]) -> str:
        return f"see their logs in {log_dir}"

    def trace_logs_text(self, log_dir: Path) -> str:
        return f"the nodes' logs are in {log_dir}"


class ExternalNodes(NodeSet):
    """Nodes someone else started (:mod:`orchestrator.external`): the run connects to
    ``router`` as a client (with ``$SKYTOW_ZENOH_USER``'s credentials; the router's
    configuration decides access), starts nothing, and ``gone()`` names the services that
    have gone (:meth:`orchestrator.external.PlanBoard.gone`)."""

    launches = False

    def __init__(self, router: str, gone: Callable[[], set[str]] | None = None):
        self.listen = router
        self._gone = gone or (lambda: set())

    def endpoint(self) -> str:
        return self.listen

    def config(self, endpoint: str, access, log_dir: Path):
        user, password = credentials_from_env()  # a client of the router (compose): its credentials
        return make_config(connect=[endpoint], user=user, password=password)

    def open(self, stack: contextlib.ExitStack, log_dir: Path):
        return stack.enter_context(ProcessGroup(log_dir))  # none of ours: an empty group

    def start(self, group, spec: PartSpec) -> None:
        raise RuntimeError(f"node {spec.name} is external: the run does not start it")

    def gone(self) -> set[str]:
        return self._gone()

    def waiting_text(self, strategy: str, nodes: Sequence[str]) -> str:
        return f"{strategy}: waiting for {len(nodes)} external nodes: {', '.join(nodes)}"

    def logs_text(self, log_dir: Path, nodes: Sequence[str]) -> str:
        return f"see their services' output (docker compose logs {' '.join(nodes)})"

    def trace_logs_text(self, log_dir: Path) -> str:
        return "see the node services' output (docker compose logs)"
