"""The sim-time throughput's ceiling: a run's message pattern over raw Zenoh, with no work.

The paper's far scenario is simulated in this process first (:func:`pattern`), recording each
grant: which nodes it went to, and the streams each of them then sent on. Six child processes,
one per node, then replay exactly that over Zenoh, in the topology of ``skytow run`` (clients
of the parent's listening peer, which routes between them): a grant on the node's own key,
the node puts the same wire bytes on the same streams, to the same subscribers, then a
report with copies of them; the parent sends the next grant when every granted node has
reported. The nodes' Zenoh callbacks queue what arrives for the main thread, as the real
nodes' do. Nothing is decoded, checked, computed or recorded: what is left is what the
design's messages cost on this machine, so the real run can be no faster than this.

Run as ``python -m skytow.bench.skeleton node ...``: that is a child process;
:func:`ceiling` is the parent.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Callable

import msgpack
import zenoh

from skytow.system import build, simulate
from skytow.system import scenario as scenarios
from skytow.bench.figures import Figure, failed
from skytow.bench.children import close_logs, spawn, stop_all, wait_until, why
from skytow.transport import control
from skytow.transport.process import grant_key
from skytow.transport.session import (LivelinessWatcher, declare_liveliness_token, declare_reliable_publisher,
                               free_tcp_port, init_quiet_logging, loopback_endpoint, make_config, run_prefix)

READY_TIMEOUT_S = 60.0
REPORT_TIMEOUT_S = 10.0
SETTLE_S = 0.5
PARENT_POLL_S = 0.5

# One grant: (node, the streams of what it sent, in order) for each node granted.
Grant = list[tuple[str, list[str]]]


def pattern(scenario_path: Path, strategy: str = "online") -> tuple[list[Grant], dict[str, bytes],
                                                                     dict[str, tuple[str, ...]], float]:
    """The grants of ``scenario_path`` simulated in process, a wire message of each stream,
    each node's subscriptions, and the simulated time."""
    scenario = scenarios.load(scenario_path)
    gain = build.design_gain(scenario).gain_per_s
    grants: list[Grant] = []
    payloads: dict[str, bytes] = {}

    def observe(grant, sent_by) -> None:
        grants.append([(name, [copy.stream for copy in sent_by[name]]) for name in grant.work])
        for sent in sent_by.values():
            for copy in sent:
                payloads.setdefault(copy.stream, copy.data)

    _, runners = simulate.simulate_sampled(scenario, strategy, gain, observe=observe)
    subscriptions = {name: runner.behaviour.subscriptions for name, runner in runners.items()}
    return grants, payloads, subscriptions, build.end_time_s(scenario)


# -- the child: one node ------------------------------------------------------------------
def _node(args) -> int:
    spec = json.loads(Path(args.spec).read_text())
    payloads = {stream: bytes.fromhex(data) for stream, data in spec["payloads"].items()}
    prefix = run_prefix(args.run_id)
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    def on_sample(sample: zenoh.Sample) -> None:
        inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))

    init_quiet_logging()
    granted, stop_key = prefix + grant_key(args.name), prefix + "ctl/stop"
    chain = _Chain(spec["chain"]) if spec.get("chain") is not None else None
    done_prefix = prefix + control.DONE_KEY.format(node="")
    with zenoh.open(make_config("client", connect=[args.connect])) as session:
        keys = [prefix + stream for stream in spec["subscriptions"]] + [granted, stop_key]
        if chain is not None:  # the reports of the nodes whose turns come just before ours
            keys += [prefix + control.DONE_KEY.format(node=name) for name in chain.predecessors()]
        subscribers = [session.declare_subscriber(key, on_sample) for key in keys]
        publishers = {stream: declare_reliable_publisher(session, prefix + stream) for stream in spec["publishes"]}
        done = declare_reliable_publisher(session, prefix + control.DONE_KEY.format(node=args.name))
        token = declare_liveliness_token(session, prefix + f"alive/{args.name}")
        received, parent = 0, os.getppid()
        while True:
            try:
                key, data = inbox.get(timeout=PARENT_POLL_S)
            except queue.Empty:
                if os.getppid() != parent:
                    break  # the bench went away: no orphan
                continue
            if key == stop_key:
                break
            if chain is not None:
                if key == granted:
                    chain.go(msgpack.unpackb(data)["base"])
                elif key.startswith(done_prefix):
                    chain.heard(key.rsplit("/", 1)[-1], msgpack.unpackb(data)["step"])
                else:
                    received += 1
                    continue
                while (turn := chain.ready()) is not None:
                    step, streams = turn
                    sent = [payloads[stream] for stream in streams]
                    for stream, payload in zip(streams, sent):
                        publishers[stream].put(payload)
                    done.put(msgpack.packb({"step": step, "data": sent, "received": received}))
                continue
            if key != granted:
                received += 1  # data: held for a grant that would apply it
                continue
            grant = msgpack.unpackb(data)
            sent = [payloads[stream] for stream in grant["send"]]
            for stream, payload in zip(grant["send"], sent):
                publishers[stream].put(payload)
            done.put(msgpack.packb({"step": grant["step"], "data": sent, "received": received}))
        token.undeclare()
        for subscriber in subscribers:
            subscriber.undeclare()
    return 0


class _Chain:
    """A node's turns in a chained replay (:func:`chained_ceiling`): each turn is
    ``[index, streams, waits]``, taken once every node in ``waits`` has reported the turn before
    (``index - 1``, counted from the replay's base step), the first on the parent's go."""

    def __init__(self, turns: list) -> None:
        self.turns = [(int(index), list(streams), set(waits)) for index, streams, waits in turns]
        self.base: int | None = None
        self.next = 0
        self.seen: dict[int, set[str]] = {}

    def predecessors(self) -> set[str]:
        return {name for _, _, waits in self.turns for name in waits}

    def go(self, base: int) -> None:
        self.base, self.next = base, 0
        self.seen = {step: names for step, names in self.seen.items() if step >= base}

    def heard(self, name: str, step: int) -> None:
        self.seen.setdefault(step, set()).add(name)

    def ready(self) -> tuple[int, list[str]] | None:
        if self.base is None or self.next >= len(self.turns):
            return None
        index, streams, waits = self.turns[self.next]
        step = self.base + index
        if waits and not waits <= self.seen.get(step - 1, set()):
            return None
        self.next += 1
        return step, streams


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m skytow.bench.skeleton")
    parser.add_argument("role", choices=("node",))
    parser.add_argument("--name", required=True)
    parser.add_argument("--connect", required=True)
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--spec", required=True)
    return _node(parser.parse_args(argv))


# -- the parent -----------------------------------------------------------------------------
def _replay(grants: list[Grant], reports: queue.SimpleQueue, publishers: dict, first_step: int) -> int:
    """Each grant in turn, the next one once every granted node reported; the last step."""
    step = first_step
    for grant in grants:
        step += 1
        for name, streams in grant:
            publishers[name].put(msgpack.packb({"step": step, "send": streams}))
        waiting = {name for name, _ in grant}
        while waiting:
            key, data = reports.get(timeout=REPORT_TIMEOUT_S)
            if msgpack.unpackb(data)["step"] == step:
                waiting.discard(key.rsplit("/", 1)[-1])
    return step


def _replay_chained(grants: list[Grant], reports: queue.SimpleQueue, publishers: dict, first_step: int) -> int:
    """One go to every node, then each node takes its turns on the reports of the turn before
    (:class:`_Chain`); the last step, once the last grant's nodes reported it."""
    base = first_step + 1
    for publisher in publishers.values():
        publisher.put(msgpack.packb({"base": base}))
    last = base + len(grants) - 1
    waiting = {name for name, _ in grants[-1]}
    while waiting:
        key, data = reports.get(timeout=REPORT_TIMEOUT_S)
        if msgpack.unpackb(data)["step"] == last:
            waiting.discard(key.rsplit("/", 1)[-1])
    return last


def _chain_of(grants: list[Grant], node: str) -> list:
    return [[index, streams, [] if index == 0 else [other for other, _ in grants[index - 1]]]
            for index, grant in enumerate(grants) for name, streams in grant if name == node]


def ceiling(scenario_path: Path, work: Path, *, repeats: int = 3, between: Callable[[], None] | None = None,
            every: int = 1, chained: bool = False) -> Figure:
    """Simulated s per wall s of ``scenario_path``'s message pattern with no work (module
    docstring): the median of ``repeats`` replays. ``between()`` is called after every
    ``every`` replays (the real runs, so that a shared machine's slow spells weigh on both
    alike); the skeleton's processes wait meanwhile.

    ``chained``: the same grants, but no grant message after the first: each node takes its
    turn when the nodes of the grant before have reported (it hears their reports itself),
    as it would if every node ran the scheduler on the reports it hears (docs/performance.md,
    "Sim time by lookahead"): one message per hop instead of a grant and a report."""
    name, title = "sim_ceiling", "sim-time ceiling: the same messages, raw Zenoh, no work"
    if chained:
        name, title = "sim_ceiling_chained", "sim-time ceiling, chained: reports as the next grants, raw Zenoh, no work"
    try:
        grants, payloads, subscriptions, simulated_s = pattern(scenario_path)
    except (OSError, ValueError) as error:
        return failed(name, title, "sim s / wall s", None, str(error))
    run_id = f"bench-skeleton-{uuid.uuid4().hex[:6]}"
    prefix = run_prefix(run_id)
    endpoint = loopback_endpoint(free_tcp_port())
    publishes = {node: sorted({stream for grant in grants for name, streams in grant if name == node
                               for stream in streams}) for node in subscriptions}
    children = []
    init_quiet_logging()
    with zenoh.open(make_config("peer", listen=[endpoint])) as session:
        reports: queue.SimpleQueue = queue.SimpleQueue()
        subscriber = session.declare_subscriber(
            prefix + control.DONE_KEY.format(node="*"), lambda sample: reports.put_nowait((str(sample.key_expr), sample.payload.to_bytes())))
        watcher = LivelinessWatcher(session, prefix + "alive/*")
        try:
            for node, streams in subscriptions.items():
                spec = work / f"skeleton-{node}.json"
                spec.write_text(json.dumps({"subscriptions": list(streams), "publishes": publishes[node],
                                            "payloads": {s: payloads[s].hex() for s in publishes[node]},
                                            "chain": _chain_of(grants, node) if chained else None}))
                children.append(spawn(
                    [sys.executable, "-m", "skytow.bench.skeleton", "node", "--name", node, "--connect", endpoint,
                     "--run-id", run_id, "--spec", str(spec)], name=f"skeleton node {node}", stdout=subprocess.DEVNULL))
            for node in subscriptions:
                wait_until(lambda timeout, key=prefix + f"alive/{node}": watcher.wait_for(key, alive=True, timeout_s=timeout),
                           children, READY_TIMEOUT_S, f"skeleton node {node}")
            publishers = {node: declare_reliable_publisher(session, prefix + grant_key(node))
                          for node in subscriptions}
            time.sleep(SETTLE_S)  # the routes settle after the tokens are seen
            step, speeds = 0, []
            for replay in range(1, repeats + 1):
                start = time.perf_counter()
                step = (_replay_chained if chained else _replay)(grants, reports, publishers, step)
                speeds.append(simulated_s / (time.perf_counter() - start))
                if between is not None and replay % every == 0:
                    between()
        except (RuntimeError, queue.Empty) as error:
            said = "" if isinstance(error, RuntimeError) else why(children, all_of_them=True)
            return failed(name, title, "sim s / wall s", None,
                          f"skeleton: {str(error) or 'a report never came'}" + (f"\n{said}" if said else ""))
        finally:
            session.put(prefix + "ctl/stop", b"")
            time.sleep(SETTLE_S)  # time to leave by themselves, before the rest are stopped
            stop_all(children)
            close_logs(children)
            watcher.close()
            subscriber.undeclare()
    speeds.sort()
    speed = speeds[len(speeds) // 2]
    node_grants = sum(len(grant) for grant in grants)
    return Figure(name, title, speed, "sim s / wall s", baseline=1.0, ratio=speed, ratio_kind="x real time",
                  detail={"grants": len(grants), "node_grants": node_grants,
                          "data_messages": sum(len(streams) for grant in grants for _, streams in grant),
                          "simulated_s": simulated_s, "replays": repeats, "speeds": speeds})


if __name__ == "__main__":
    sys.exit(main())
