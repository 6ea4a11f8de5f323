"""Figure 3 of ``skytow bench``: one-way latency between two processes on loopback.

Two pairs of real processes, both connected as clients to a Zenoh peer that the bench opens
on 127.0.0.1 (the star ``skytow run`` uses), timed in the same invocation, in alternating
rounds (:func:`latency`):

- ``raw``: a Zenoh publisher puts a small msgpack map carrying ``time.time()``; the other
  process's callback takes the difference. Nothing of ours in between.
- ``skytow``: a source and a sink node, each a :class:`transport.process.NodeProcess` in
  wall-clock mode around a :class:`transport.runner.NodeRunner`: the behaviour's message is
  numbered, passed through the link model (clean: no injected delay), validated and encoded,
  queued from the callback, decoded and validated, and its latency taken on arrival.

Run as ``python -m skytow.bench.transport ROLE ...``: the roles are the child
processes; :func:`latency` is the parent.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
import uuid

import msgpack
import numpy as np
import zenoh

from skytow.bench.children import close_logs, spawn, stop_all, wait_until, why
from skytow.bench.figures import Figure, failed, percentiles
from skytow.transport import control
from skytow.transport.codec import CodecError, decode, encode_outgoing
from skytow.transport.behaviour import Behaviour, Outgoing
from skytow.transport.session import (LivelinessWatcher, declare_reliable_publisher, free_tcp_port, init_quiet_logging,
                               loopback_endpoint, make_config, run_prefix, wait_for_matching)

OVERHEAD_GOAL = 1.2
START_DELAY_S = 0.5
READY_TIMEOUT_S = 60.0
CHILD_TIMEOUT_S = 60.0
Q_REF = [1.309, 1.309, 1.309, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]


class SourceBehaviour(Behaviour):
    """Publishes one ``measurement`` every ``period_s`` until ``count`` were sent."""

    name = "source"
    subscriptions = ()
    publications = ("measurement",)

    def __init__(self, *, period_s: float, count: int):
        self.period_s, self.count, self.h = period_s, count, 0

    def next_wakeup_s(self) -> float | None:
        return self.h * self.period_s if self.h < self.count else None

    def step(self, now_s, inbox):
        if self.h >= self.count or now_s < self.h * self.period_s:
            return []
        self.h += 1
        return [Outgoing("measurement", "measurement", {"h": self.h, "t_sample_s": now_s, "q": Q_REF})]

    def stats(self) -> dict:
        return {"sent": self.h}


class SinkBehaviour(Behaviour):
    """Takes every ``measurement`` and does nothing with it."""

    name = "sink"
    subscriptions = ("measurement",)
    publications = ()

    def next_wakeup_s(self):
        return None

    def step(self, now_s, inbox):
        return []

    def stats(self) -> dict:
        return {}


# -- the child processes ------------------------------------------------------------------
def _node(args) -> int:
    from skytow.transport.process import NodeProcess
    from skytow.transport.runner import NodeRunner

    period_s = 1.0 / args.rate_hz
    behaviour = (SourceBehaviour(period_s=period_s, count=args.count) if args.role == "source" else SinkBehaviour())
    runner = NodeRunner(behaviour, links={}, senders={"measurement": ["source"]}, late_after_s=period_s)
    config = make_config("client", connect=[args.connect])
    return NodeProcess(runner, run_id=args.run_id, config=config, clock="wall").run()


def _raw_sub(args) -> int:
    """Prints the latencies and the process's CPU (all threads) from the first message to the
    last, per message, as one JSON object."""
    latencies: list[float] = []
    cpu_s: list[float] = []

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.time()
        latencies.append(now - msgpack.unpackb(sample.payload.to_bytes())["t"])
        if len(latencies) in (1, args.count):
            cpu_s.append(time.process_time())

    init_quiet_logging()
    with zenoh.open(make_config("client", connect=[args.connect])) as session:
        subscriber = session.declare_subscriber(args.key, on_sample)
        print("ready", flush=True)
        deadline = time.monotonic() + CHILD_TIMEOUT_S
        while len(latencies) < args.count and time.monotonic() < deadline:
            time.sleep(0.01)
        subscriber.undeclare()
    per_message = (cpu_s[1] - cpu_s[0]) / (len(latencies) - 1) if len(cpu_s) == 2 else None
    print(json.dumps({"latencies": latencies, "cpu_per_message_s": per_message}), flush=True)
    return 0


def _raw_pub(args) -> int:
    init_quiet_logging()
    period_s = 1.0 / args.rate_hz
    with zenoh.open(make_config("client", connect=[args.connect])) as session:
        publisher = declare_reliable_publisher(session, args.key)
        if not wait_for_matching(publisher, READY_TIMEOUT_S):
            return 1
        time.sleep(START_DELAY_S)
        start, cpu_start = time.monotonic(), time.process_time()
        for h in range(args.count):
            time.sleep(max(0.0, start + h * period_s - time.monotonic()))
            publisher.put(msgpack.packb({"t": time.time(), "h": h, "q": Q_REF}))
        print(json.dumps({"cpu_per_message_s": (time.process_time() - cpu_start) / max(1, args.count)}), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m skytow.bench.transport")
    parser.add_argument("role", choices=("source", "sink", "raw-pub", "raw-sub"))
    parser.add_argument("--connect", required=True)
    parser.add_argument("--run-id", default="bench")
    parser.add_argument("--key", default="")
    parser.add_argument("--rate-hz", type=float, default=100.0)
    parser.add_argument("--count", type=int, default=100)
    args = parser.parse_args(argv)
    if args.role in ("source", "sink"):
        return _node(args)
    return _raw_sub(args) if args.role == "raw-sub" else _raw_pub(args)


# -- the parent -----------------------------------------------------------------------------
def _child(role: str, endpoint: str, **options) -> subprocess.Popen:
    command = [sys.executable, "-m", "skytow.bench.transport", role, "--connect", endpoint]
    for name, value in options.items():
        command += [f"--{name.replace('_', '-')}", str(value)]
    return spawn(command, name=role)


def _raw_pair(endpoint: str, rate_hz: float, count: int) -> dict:
    """One raw publisher and subscriber through the peer at ``endpoint``: the subscriber's
    ``latencies`` (s), and each end's CPU per message (``pub_cpu_s``, ``sub_cpu_s``; None
    where a child could not say)."""
    key = f"skytow/bench-{uuid.uuid4().hex[:6]}/raw"
    children = [_child("raw-sub", endpoint, key=key, count=count)]
    try:
        children[0].stdout.readline()
        children.append(_child("raw-pub", endpoint, key=key, count=count, rate_hz=rate_hz))
        try:
            out, _ = children[0].communicate(timeout=CHILD_TIMEOUT_S + READY_TIMEOUT_S)
            sub = json.loads(out.strip().splitlines()[-1])
            pub_out, _ = children[1].communicate(timeout=CHILD_TIMEOUT_S)
            pub_lines = pub_out.strip().splitlines()
            pub = json.loads(pub_lines[-1]) if pub_lines else {}
            return {"latencies": sub["latencies"], "sub_cpu_s": sub["cpu_per_message_s"],
                    "pub_cpu_s": pub.get("cpu_per_message_s")}
        except (subprocess.TimeoutExpired, ValueError, IndexError, KeyError) as error:
            said = why(children, all_of_them=True)
            raise RuntimeError(f"raw Zenoh pair: {type(error).__name__}: {error}" + (f"\n{said}" if said else "")) from error
    finally:
        stop_all(children)
        close_logs(children)


def _raw_latencies(endpoint: str, rate_hz: float, count: int) -> list[float]:
    return _raw_pair(endpoint, rate_hz, count)["latencies"]


def raw_message_cpu(rate_hz: float, *, count: int) -> dict:
    """CPU time raw Zenoh spends per message on this machine, ``rate_hz`` messages a second
    from one client to another through a routing peer (the star of ``skytow run``): at the
    publisher (the put and the loop around it), at the routing peer (this process, all its
    threads, over the whole exchange: an upper bound by the peer's set-up), and at the
    subscriber (the callback and an unpack). Seconds per message, each end."""
    init_quiet_logging()
    endpoint = loopback_endpoint(free_tcp_port())
    with zenoh.open(make_config("peer", listen=[endpoint])):  # it only routes
        before = resource.getrusage(resource.RUSAGE_SELF)
        try:
            pair = _raw_pair(endpoint, rate_hz, count)
        except RuntimeError as error:
            return {"pub_s": None, "peer_s": None, "sub_s": None, "messages": 0, "rate_hz": rate_hz,
                    "error": str(error)}
        after = resource.getrusage(resource.RUSAGE_SELF)
    peer_s = (after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime) / max(1, len(pair["latencies"]))
    return {"pub_s": pair["pub_cpu_s"], "peer_s": peer_s, "sub_s": pair["sub_cpu_s"],
            "messages": len(pair["latencies"]), "rate_hz": rate_hz}


def _skytow_latencies(session: zenoh.Session, endpoint: str, rate_hz: float, count: int) -> list[float]:
    run_id = f"bench-{uuid.uuid4().hex[:6]}"
    prefix = run_prefix(run_id)
    finals: dict[str, dict] = {}

    def on_final(sample: zenoh.Sample) -> None:
        try:
            message = control.unpack(sample.payload.to_bytes())
        except CodecError:
            return
        if message["kind"] == "final":
            finals[message["node"]] = message["counters"]

    subscriber = session.declare_subscriber(prefix + "ctl/final/*", on_final)
    watcher = LivelinessWatcher(session, prefix + "alive/*")
    children = [_child(role, endpoint, run_id=run_id, rate_hz=rate_hz, count=count) for role in ("sink", "source")]
    try:
        for name in ("sink", "source"):
            wait_until(lambda timeout, key=prefix + f"alive/{name}": watcher.wait_for(key, alive=True, timeout_s=timeout),
                       children, READY_TIMEOUT_S, f"transport bench: node {name}")
        session.put(prefix + "ctl/start", control.pack("start", t0_unix_s=time.time() + START_DELAY_S))
        time.sleep(START_DELAY_S + count / rate_hz + 0.3)
        session.put(prefix + "ctl/stop", control.pack("stop"))
        deadline = time.monotonic() + 10.0
        while "sink" not in finals and time.monotonic() < deadline:
            time.sleep(0.02)
        if "sink" not in finals:
            said = why(children, all_of_them=True)
            raise RuntimeError("transport bench: the sink sent no final counters within 10 s of ctl/stop"
                               + (f"\n{said}" if said else ""))
        return list(finals["sink"].get("latencies_s", []))
    finally:
        stop_all(children)
        close_logs(children)
        watcher.close()
        subscriber.undeclare()


def _decode_times(data: bytes, *, count: int, idle_s: float) -> list[float]:
    """Seconds per :func:`transport.codec.decode` of ``data``, each after ``idle_s`` of sleep."""
    times = []
    for _ in range(count):
        if idle_s:
            time.sleep(idle_s)
        start = time.perf_counter()
        decode(data)
        times.append(time.perf_counter() - start)
    return times


def decode_after_idle(*, count: int, idle_s: float = 0.001) -> Figure:
    """What a receive costs a node that slept since the last one, as every node does between
    messages: one ``measurement`` decoded after ``idle_s`` of sleep (value) against the same
    decode back to back (baseline), in microseconds. A machine where the two differ much
    evicts a sleeping process's caches; every per-message cost of the runtime pays that."""
    data = encode_outgoing("measurement", sender="sensor", seq=1, t_s=0.1, deliver_s=0.1,
                           body={"h": 1, "t_sample_s": 0.1, "q": list(Q_REF)})
    _decode_times(data, count=200, idle_s=0.0)  # imports and first calls
    hot = np.asarray(_decode_times(data, count=count, idle_s=0.0)) * 1e6
    idle = np.asarray(_decode_times(data, count=count, idle_s=idle_s)) * 1e6
    idle_p50, hot_p50 = float(np.median(idle)), float(np.median(hot))
    return Figure("decode_after_idle", f"decode of one measurement after {idle_s * 1e3:g} ms idle vs back to back",
                  idle_p50, "us", p99=float(np.percentile(idle, 99)), baseline=hot_p50,
                  baseline_p99=float(np.percentile(hot, 99)), ratio=idle_p50 / hot_p50, ratio_kind="x slower",
                  detail={"count": count, "idle_s": idle_s})


def latency(rate_hz: float, *, count: int, rounds: int = 1) -> Figure:
    """One-way latency at ``rate_hz``: ours (value) against raw Zenoh (baseline), in ms.

    ``count`` messages each, in ``rounds`` rounds taken in the order raw, ours, ours, raw,
    raw, ours, ... (so a slow drift of the shared machine weighs on both alike); the
    figures pool every round. The ratio of each round is in ``detail``.
    """
    name, title = f"transport_{rate_hz:g}hz", f"one-way latency at {rate_hz:g} Hz, ours vs raw Zenoh"
    goal = f"p50 <= {OVERHEAD_GOAL} x raw"
    init_quiet_logging()
    endpoint = loopback_endpoint(free_tcp_port())
    per_round = max(1, count // rounds)
    raw: list[float] = []
    ours: list[float] = []
    round_ratios = []
    with zenoh.open(make_config("peer", listen=[endpoint])) as session:
        try:
            for index in range(rounds):
                order = ("raw", "ours") if index % 2 == 0 else ("ours", "raw")
                taken = {}
                for kind in order:
                    taken[kind] = (_raw_latencies(endpoint, rate_hz, per_round) if kind == "raw"
                                   else _skytow_latencies(session, endpoint, rate_hz, per_round))
                raw += taken["raw"]
                ours += taken["ours"]
                if taken["raw"] and taken["ours"]:
                    round_ratios.append(float(np.median(taken["ours"]) / np.median(taken["raw"])))
        except RuntimeError as error:
            return failed(name, title, "ms", goal, str(error))
    if not raw or not ours:
        return failed(name, title, "ms", goal, f"no latencies (raw {len(raw)}, ours {len(ours)})")
    mine, theirs = percentiles(ours), percentiles(raw)
    ratio = mine["p50"] / theirs["p50"]
    return Figure(name, title, mine["p50"], "ms", p99=mine["p99"], baseline=theirs["p50"],
                  baseline_p99=theirs["p99"], ratio=ratio, ratio_kind="x raw", goal=goal, met=ratio <= OVERHEAD_GOAL,
                  detail={"messages": len(ours), "raw_messages": len(raw), "max_ms": float(np.max(ours) * 1e3),
                          "rounds": rounds, "round_ratios": round_ratios})


if __name__ == "__main__":
    sys.exit(main())
