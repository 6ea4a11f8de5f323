"""``skytow replay RUN_DIR [--node NAME] [--part PART]``: a recorded run's nodes fed their
recorded inputs, compared with what they sent (docs/recording.md#replay).

For each node of each part of ``bus.mcap`` (:mod:`results.busrecord`), this process builds the
node as its process builds it (:func:`system.build.runner`, the current code, the part's
resolved ``scenario.json`` and gain), then walks the node's recorded grants in order: the
copies each grant lists are handed to it (their recorded bytes), it steps at the grant's
instant up to its horizon, exactly as :meth:`transport.process.NodeProcess._serve_grant`
does, and what it returns is compared with the copies it reported in that grant, byte for
byte. The first message that differs is reported with its instant, stream, seq and the first
field that differs (exit status 1).

There is no network and no wall clock in it: the node runs as fast as it steps, and every
input is handed over directly, so none can be dropped; the replay counts them anyway (the
deliveries fed against the deliveries recorded, the sends compared against the sends
recorded) and fails if they disagree.

Each node is fed the *recorded* inputs, not the other nodes' replayed outputs: a change in one
node's law shows as a difference of that node alone, at the first message it changed.
"""

from __future__ import annotations

import base64
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from skytow.results.busrecord import GRANT_TOPIC, MCAP_NAME, BusRecordError, read_parts
from skytow.system import build
from skytow.system import scenario as scenarios
from skytow.system.errors import UsageError

EXIT_EQUAL = 0
EXIT_DIFFERENT = 1
EXIT_USAGE = 2


@dataclass
class Difference:
    """The first message of a replayed node that differs from the recorded one."""

    t_s: float
    step: int
    stream: str
    seq: int | None
    field: str
    recorded: Any
    replayed: Any

    def text(self) -> str:
        seq = "" if self.seq is None else f" seq {self.seq}"
        return (f"first difference at t = {self.t_s:.6f} s (grant {self.step}): {self.stream}{seq}, "
                f"{self.field}: recorded {self.recorded!r}, replayed {self.replayed!r}")


@dataclass
class NodeReplay:
    """One node's replay: its counts and, if any, its first difference."""

    part: str
    node: str
    grants: int = 0
    fed: int = 0
    recorded_deliveries: int = 0
    compared: int = 0
    recorded_sends: int = 0
    difference: Difference | None = None
    note: str = ""
    skipped: list[str] = field(default_factory=list)

    @property
    def equal(self) -> bool:
        return self.difference is None and self.fed == self.recorded_deliveries and self.compared == self.recorded_sends

    def as_dict(self) -> dict:
        out = {"part": self.part, "node": self.node, "equal": self.equal, "grants": self.grants, "fed": self.fed,
               "recorded_deliveries": self.recorded_deliveries, "compared": self.compared,
               "recorded_sends": self.recorded_sends, "note": self.note}
        if self.difference is not None:
            out["difference"] = {**self.difference.__dict__, "text": self.difference.text()}
        return out


def _raw(event: dict) -> bytes:
    return base64.b64decode(event["raw"])


def first_field_difference(recorded: bytes, replayed: bytes) -> tuple[str, Any, Any]:
    """The first field (in the recorded message's order; a vector's first differing entry) in
    which two msgpack messages differ: ``(name, recorded value, replayed value)``."""
    try:
        old, new = msgspec.msgpack.decode(recorded), msgspec.msgpack.decode(replayed)
    except msgspec.DecodeError:
        return "bytes", recorded.hex(), replayed.hex()
    if not isinstance(old, dict) or not isinstance(new, dict):
        return "message", old, new
    for name in list(old) + [name for name in new if name not in old]:
        a, b = old.get(name), new.get(name)
        if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
            for index, (x, y) in enumerate(zip(a, b)):
                if x != y or type(x) is not type(y):
                    return f"{name}[{index}]", x, y
        elif a != b or type(a) is not type(b):
            return name, a, b
    return "encoding", recorded.hex(), replayed.hex()  # equal fields, other bytes (field order, types)


def _scenario_of(run_dir: Path, header: dict):
    path = run_dir / header["scenario"] / "scenario.json"
    if not path.is_file():
        path = Path(header.get("scenario_file", path))
    return scenarios.load(path)


def replay_node(run_dir: Path, part: dict, node: str) -> NodeReplay:
    """Replay ``node`` of one part (:func:`results.busrecord.read_parts`'s entry)."""
    header, events = part["header"], part["events"]
    result = NodeReplay(header["part"], node)
    if header.get("clock") != "sim":
        raise BusRecordError(f"part {header['part']}: recorded in {header.get('clock')} time; replay needs sim time")
    scenario = _scenario_of(run_dir, header)
    runner = build.runner(node, scenario, header["strategy"], float(header["gain_per_s"]))
    copies: dict[tuple, bytes] = {}
    sends: dict[int, list[dict]] = {}
    for stream, stream_events in events.items():
        if stream == GRANT_TOPIC:
            continue
        for event in stream_events:
            if event["event"] == "sent":
                key = (stream, event["sender"], event["seq"], event["deliver_s"])
                copies[key] = _raw(event)
                if event["node"] == node:
                    sends.setdefault(event["step"], []).append(event)
            elif event["event"] == "delivered" and event["receiver"] == node:
                result.recorded_deliveries += 1
    for step_sends in sends.values():
        step_sends.sort(key=lambda event: event["_sequence"])
    result.recorded_sends = sum(len(step_sends) for step_sends in sends.values())
    grants = sorted((grant for grant in events.get(GRANT_TOPIC, ()) if grant["node"] == node),
                    key=lambda grant: grant["step"])
    for grant in grants:
        recorded = sends.get(grant["step"], [])
        if any(event["sender"] != runner.sender for event in recorded):
            result.note = (f"stopped at grant {grant['step']} (t = {grant['t_s']} s): the node was restarted "
                           "(a later incarnation's messages are not replayed)")
            result.recorded_sends = result.compared
            result.recorded_deliveries = result.fed
            break
        keys = [tuple(key) for key in grant["keys"]]
        for key in keys:
            data = copies.get(key)
            if data is None:
                raise BusRecordError(f"part {header['part']}: grant {grant['step']} lists {key}, which no sent copy "
                                     "in the recording has: the recording is incomplete")
            runner.receive(key[0], data)
            result.fed += 1
        result.grants += 1
        until = grant["until_s"]
        sent, _ = runner.step_until(grant["t_s"], keys, None if until is None else float(until))
        for index in range(max(len(sent), len(recorded))):
            mine = sent[index] if index < len(sent) else None
            theirs = recorded[index] if index < len(recorded) else None
            if mine is not None and theirs is not None and mine.stream == theirs["stream"] \
                    and mine.data == _raw(theirs):
                result.compared += 1
                continue
            result.difference = _difference(grant, mine, theirs)
            return result
    return result


def _difference(grant: dict, mine, theirs: dict | None) -> Difference:
    if theirs is None:
        message = msgspec.msgpack.decode(mine.data)
        return Difference(float(message.get("t_s", grant["t_s"])), grant["step"], mine.stream,
                          message.get("seq"), "message", None, "an extra message")
    if mine is None:
        return Difference(float(theirs["t_s"]), grant["step"], theirs["stream"], theirs["seq"], "message",
                          "a message", None)
    if mine.stream != theirs["stream"]:
        return Difference(float(theirs["t_s"]), grant["step"], theirs["stream"], theirs["seq"], "stream",
                          theirs["stream"], mine.stream)
    name, old, new = first_field_difference(_raw(theirs), mine.data)
    return Difference(float(theirs["t_s"]), grant["step"], theirs["stream"], theirs["seq"], name, old, new)


def _select_parts(parts: dict[str, dict], wanted: str | None) -> list[dict]:
    if wanted is None:
        return list(parts.values())
    chosen = [part for pid, part in parts.items()
              if wanted in (pid, part["header"]["strategy"], f"{part['header']['scenario']}/{part['header']['strategy']}")]
    if not chosen:
        names = ", ".join(f"{p['header']['scenario']}/{p['header']['strategy']}" for p in parts.values())
        raise BusRecordError(f"--part: no part {wanted!r} in the recording; its parts: {names}")
    return chosen


def replay_run(run_dir: Path, *, node: str | None = None, part: str | None = None) -> list[NodeReplay]:
    """Every node (or ``node``) of every part (or ``part``) replayed."""
    run_dir = Path(run_dir)
    parts = read_parts(run_dir / MCAP_NAME if run_dir.is_dir() else run_dir)
    if run_dir.is_file():
        run_dir = run_dir.parent
    results = []
    for chosen in _select_parts(parts, part):
        nodes = chosen["header"]["nodes"]
        if node is not None and node not in nodes:
            if part is not None:
                raise BusRecordError(f"--node: no node {node!r} in part {chosen['header']['part']}; "
                                     f"its nodes: {', '.join(nodes)}")
            continue
        for name in ([node] if node is not None else nodes):
            results.append(replay_node(run_dir, chosen, name))
    if node is not None and not results:
        raise BusRecordError(f"--node: no part of the recording has a node {node!r}")
    return results


def replay_command(run_dir: str, *, node: str | None = None, part: str | None = None, as_json: bool = False) -> int:
    try:
        results = replay_run(Path(run_dir), node=node, part=part)
    except (BusRecordError, scenarios.ScenarioError, UsageError) as error:
        print(f"skytow replay: {error}", file=sys.stderr)
        return EXIT_USAGE
    if as_json:
        print(json.dumps([result.as_dict() for result in results]))
    else:
        _print(results)
    return EXIT_EQUAL if all(result.equal for result in results) else EXIT_DIFFERENT


def _print(results: list[NodeReplay]) -> None:
    header = ("part", "node", "grants", "fed/recorded", "sent/recorded", "result")
    rows = [(r.part, r.node, str(r.grants), f"{r.fed}/{r.recorded_deliveries}", f"{r.compared}/{r.recorded_sends}",
             "equal" if r.equal else "DIFFERENT") for r in results]
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]
    for row in [header, tuple("-" * w for w in widths), *rows]:
        print("  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip())
    for r in results:
        if r.difference is not None:
            print(f"{r.part} {r.node}: {r.difference.text()}")
        elif not r.equal:
            print(f"{r.part} {r.node}: fed {r.fed} of {r.recorded_deliveries} recorded deliveries, "
                  f"compared {r.compared} of {r.recorded_sends} recorded sends")
        if r.note:
            print(f"{r.part} {r.node}: {r.note}")
    differing = sum(not r.equal for r in results)
    print(f"{len(results) - differing} of {len(results)} nodes equal bit for bit" +
          ("" if not differing else f"; {differing} differ"))


__all__ = ["replay_run", "replay_node", "replay_command", "first_field_difference", "NodeReplay", "Difference"]
