"""The bus recorded: ``runs/<id>/bus.mcap`` (``skytow run --record-bus``, ``[record] bus = true``).

Every message of a sim-time part on the run's key space, as sent and as delivered, in one
MCAP file for the whole run (docs/recording.md#the-bus-as-mcap):

- while a part runs, :class:`BusJournal` appends what the clock owner already holds to
  ``bus.journal`` in the part's log folder: each grant (node, instant, horizon, the keys it
  must apply) and each report (the copies the node sent, their bytes as they went on the
  bus). Nothing is decoded on the clock's path: a record is a msgpack array written to a
  buffered file.
- at the end of the run :func:`write_run_mcap` turns the parts' journals into ``bus.mcap``:
  one channel per stream and part (topic ``/<scenario>/<strategy>/<stream>``, JSON messages
  with a JSON schema derived from the wire's msgspec Structs, so Foxglove shows the fields),
  and one ``clock/grant`` channel per part (what :mod:`orchestrator.replay` feeds a node).

A stream's channel holds three events, each one MCAP message:

- ``sent``: one per copy put on the bus (a duplicated message has two, ``copy`` 0 and 1), at
  its send instant;
- ``delivered``: one per copy and receiver, at the instant the clock granted it, with the
  receiver's verdict (``applied``, or ``duplicate`` / ``stale``: refused by its sequence
  filter, :class:`transport.receipt.SequenceFilter`, exactly as the receiver refuses it);
- ``lost``: one per message the link model lost (it has no bytes: it never went on the bus).

Each carries the Zenoh key, the sender, its node and incarnation, seq, the send instant
``t_s`` and planned delivery ``deliver_s``, and the raw msgpack bytes unchanged (``raw``,
base64) besides the decoded fields (``message``).
"""

from __future__ import annotations

import base64
import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import msgpack
import msgspec

import skytow.plant  # noqa: F401  (its system registry installs the default wire layout: transport names no system)
from skytow.transport import codec
from skytow.transport.codec import CodecError, decode
from skytow.transport.receipt import SequenceFilter, split_sender
from skytow.transport.graph import GRAPH, graph_for

JOURNAL_NAME = "bus.journal"
MCAP_NAME = "bus.mcap"
PROFILE = "skytow"
# MCAP metadata record naming a part (one per part).
PART_METADATA = "skytow.part"
GRANT_TOPIC = "clock/grant"
EVENT_STREAM = "event"
# Bytes buffered before the journal writes them out (the run's reports are small).
JOURNAL_BUFFER = 1 << 16
STRUCTS = {cls.__struct_config__.tag: cls
           for cls in (codec.Truth, codec.Measurement, codec.Command, codec.Plan, codec.Event, codec.Reference)}
VERDICTS = ("applied", "duplicate", "stale")


class BusRecordError(ValueError):
    """A bus recording is missing or unreadable; the message names the file and the fix."""


def ns(t_s: float) -> int:
    """Seconds of sim time -> MCAP nanoseconds."""
    return int(round(t_s * 1e9))


# --------------------------------------------------------------------------- during the run


class BusJournal:
    """What one part's clock owner saw, appended as it comes (module docstring)."""

    def __init__(self, path: Path, *, header: dict[str, Any]):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "wb", buffering=JOURNAL_BUFFER)
        self._packer = msgpack.Packer(use_bin_type=True)
        self._write(["header", header])

    def _write(self, record: list) -> None:
        self._file.write(self._packer.pack(record))

    def grant(self, grant) -> None:
        """One grant of the clock (:class:`transport.runner.Grant`): a record per node."""
        for node, keys in grant.work.items():
            self._write(["grant", grant.step, grant.t_s, grant.until_s, node, keys])

    def done(self, node: str, report: dict) -> None:
        """A node's report of a grant: the copies it sent, keys and bytes."""
        self._write(["done", report["step"], node, report["t_s"], report["sent"], report["data"]])

    def final(self, counters: dict[str, dict]) -> None:
        """The nodes' final counters (their losses, one by one)."""
        self._write(["final", counters])

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> "BusJournal":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_journal(path: Path) -> Iterator[list]:
    with open(path, "rb") as file:
        yield from msgpack.Unpacker(file, raw=False, strict_map_key=False, use_list=True)


# --------------------------------------------------------------------------- the schema


def message_schema(kind: str) -> dict[str, Any]:
    """The JSON schema of a bus event carrying ``kind`` (module docstring), with the wire's
    fields from msgspec's schema of its Struct (:mod:`transport.codec`)."""
    wire = msgspec.json.schema(STRUCTS[kind])
    number, integer, string = {"type": "number"}, {"type": "integer"}, {"type": "string"}
    return {
        "title": f"skytow.{kind} on the bus",
        "type": "object",
        "properties": {
            "event": {"enum": ["sent", "delivered", "lost"]},
            "key": string, "stream": string, "sender": string, "node": string, "incarnation": integer,
            "seq": integer, "t_s": number, "deliver_s": number,
            "copy": integer, "step": integer,
            "receiver": string, "t_delivered_s": number, "verdict": {"enum": list(VERDICTS)},
            "message": {"$ref": wire["$ref"]},
            "raw": {"type": "string", "contentEncoding": "base64", "description": "the msgpack bytes as sent"},
        },
        "required": ["event", "key", "stream", "sender", "seq"],
        "$defs": wire.get("$defs", {}),
    }


GRANT_SCHEMA = {
    "title": "skytow grant", "type": "object",
    "properties": {"step": {"type": "integer"}, "t_s": {"type": "number"},
                   "until_s": {"type": ["number", "null"]}, "node": {"type": "string"},
                   "keys": {"type": "array", "items": {"type": "array",
                                                       "description": "stream, sender, seq, deliver_s"}}},
}


def stream_kind(stream: str, graph=None) -> str:
    """The codec kind ``stream`` carries in ``graph`` (a part's; default the default system's)."""
    return EVENT_STREAM if stream == EVENT_STREAM else (graph or GRAPH).streams[stream].kind


def topic(scenario: str, strategy: str, stream: str) -> str:
    return f"/{scenario}/{strategy}/{stream}"


# --------------------------------------------------------------------------- after the run


def _delivery_order(key) -> tuple:
    return (key[3], key[0], key[1], key[2])


def _system_of(header: dict[str, Any]):
    """The part's system (:mod:`plant.system`; its scenario file names it), or None (the
    default system's layout and graph) when the file is gone."""
    from skytow.system.scenario import ScenarioError, load

    try:
        return load(header["scenario_file"]).system_model
    except (KeyError, OSError, ScenarioError):
        return None


def _layout_of(header: dict[str, Any]):
    system = _system_of(header)
    return None if system is None else system.wire_layout()


def part_events(journal: Path) -> tuple[dict[str, Any], list[tuple[str, int, dict]]]:
    """A part's header and its bus events ``(channel stream, log_time ns, event)``, from its
    journal; the grant channel's stream is :data:`GRANT_TOPIC`."""
    header: dict[str, Any] = {}
    events: list[tuple[str, int, dict]] = []
    copies: dict[tuple, tuple[bytes, Any, int]] = {}  # key -> (bytes, decoded, copy index)
    seen_copies: Counter = Counter()
    filters: dict[str, SequenceFilter] = defaultdict(SequenceFilter)
    delivered: dict[str, set] = defaultdict(set)
    prefix, layout = "", None
    for record in read_journal(journal):
        tag = record[0]
        if tag == "header":
            header = record[1]
            prefix = f"skytow/{header['part']}/"
            layout = _layout_of(header)
        elif tag == "grant":
            _, step, t_s, until_s, node, keys = record
            events.append((GRANT_TOPIC, ns(t_s), {"step": step, "t_s": t_s, "until_s": until_s, "node": node,
                                                  "keys": keys}))
            steps_keys = set()
            for key in sorted((tuple(k) for k in keys), key=_delivery_order):
                stream = key[0]
                found = copies.get(key)
                if found is None:
                    continue  # cannot happen in a complete journal: a grant lists what was sent
                data, message, copy = found
                if key in steps_keys or key in delivered[node]:
                    verdict = "duplicate"
                else:
                    error = filters[node].verdict(message, stream)
                    verdict = "applied" if error is None else error.reason
                    if error is None:
                        filters[node].check(message, stream)
                steps_keys.add(key)
                delivered[node].add(key)
                events.append((stream, ns(t_s), _event("delivered", prefix, stream, data, message, copy, step,
                                                       receiver=node, t_delivered_s=t_s, verdict=verdict)))
        elif tag == "done":
            _, step, node, _t_s, keys, datas = record
            for key, data in zip(keys, datas):
                key = tuple(key)
                stream = key[0]
                try:
                    message = decode(data, layout)
                except CodecError:
                    message = None
                base = (stream, key[1], key[2])
                copy = seen_copies[base]
                seen_copies[base] += 1
                copies[key] = (data, message, copy)
                t_send = message.t_s if message is not None else _t_s
                events.append((stream, ns(t_send), _event("sent", prefix, stream, data, message, copy, step)))
        elif tag == "final":
            for node, counters in record[1].items():
                for stream, link in counters.get("links", {}).items():
                    for seq, t_s in link.get("lost_events", ()):
                        events.append((stream, ns(t_s), {
                            "event": "lost", "key": prefix + stream, "stream": stream, "sender": node,
                            "node": node, "incarnation": 0, "seq": seq, "t_s": t_s}))
    return header, events


def _event(event: str, prefix: str, stream: str, data: bytes, message, copy: int, step: int, **extra) -> dict:
    node, incarnation = split_sender(message.sender) if message is not None else ("", 0)
    out = {"event": event, "key": prefix + stream, "stream": stream,
           "sender": message.sender if message is not None else "", "node": node, "incarnation": incarnation,
           "seq": message.seq if message is not None else -1,
           "t_s": message.t_s if message is not None else None,
           "deliver_s": message.deliver_s if message is not None else None,
           "copy": copy, "step": step, **extra,
           "message": msgspec.msgpack.decode(data) if message is not None else None,
           "raw": base64.b64encode(data).decode("ascii")}
    return out


def write_run_mcap(run_dir: Path) -> Path | None:
    """``run_dir/bus.mcap`` from the parts' journals (``<scenario>/logs/<strategy>/bus.journal``);
    None when no part recorded its bus."""

    journals = sorted(Path(run_dir).glob(f"*/logs/*/{JOURNAL_NAME}"))
    if not journals:
        return None
    return write_mcap(Path(run_dir) / MCAP_NAME, journals)


def write_mcap(path: Path, journals) -> Path:
    """One MCAP file at ``path`` of the parts whose journals are ``journals``."""
    from mcap.writer import CompressionType, Writer

    encoder = msgspec.json.Encoder()
    with open(path, "wb") as file:
        writer = Writer(file, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="skytow")
        schemas: dict[str, int] = {}

        def schema_id(name: str, schema: dict) -> int:
            if name not in schemas:
                schemas[name] = writer.register_schema(name=name, encoding="jsonschema",
                                                       data=json.dumps(schema).encode())
            return schemas[name]

        for journal in journals:
            header, events = part_events(journal)
            system = _system_of(header)
            graph = None if system is None else graph_for(system.agents)
            writer.add_metadata(PART_METADATA, {key: json.dumps(value) for key, value in header.items()})
            channels: dict[str, int] = {}
            for stream in sorted({stream for stream, _, _ in events}):
                if stream == GRANT_TOPIC:
                    sid = schema_id("skytow.grant", GRANT_SCHEMA)
                else:
                    kind = stream_kind(stream, graph)
                    sid = schema_id(f"skytow.{kind}", message_schema(kind))
                channels[stream] = writer.register_channel(
                    topic=topic(header["scenario"], header["strategy"], stream), message_encoding="json",
                    schema_id=sid, metadata={"part": header["part"], "stream": stream,
                                             "scenario": header["scenario"], "strategy": header["strategy"]})
            events.sort(key=lambda item: item[1])  # stable: the journal's order within an instant
            for sequence, (stream, log_time, event) in enumerate(events):
                writer.add_message(channels[stream], log_time=log_time, data=encoder.encode(event),
                                   publish_time=log_time, sequence=sequence)
        writer.finish()
    return path


# --------------------------------------------------------------------------- reading it back


def read_parts(path: Path) -> dict[str, dict[str, Any]]:
    """A bus.mcap's parts: part id -> its header and its events by stream, in log order
    (``{"header": {...}, "events": {stream: [event, ...]}}``)."""
    from mcap.reader import make_reader

    path = Path(path)
    if not path.is_file():
        raise BusRecordError(f"{path}: no bus recording; record one with 'skytow run --record-bus' "
                             "(or [record] bus = true in the scenario)")
    parts: dict[str, dict[str, Any]] = {}
    with open(path, "rb") as file:
        reader = make_reader(file)
        for record in reader.iter_metadata():
            if record.name == PART_METADATA:
                header = {key: json.loads(value) for key, value in record.metadata.items()}
                parts[header["part"]] = {"header": header, "events": defaultdict(list)}
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            part = parts.get(channel.metadata.get("part"))
            if part is not None:
                event = json.loads(message.data)
                event["_sequence"] = message.sequence  # the order written (within an instant: the journal's)
                part["events"][channel.metadata["stream"]].append(event)
    return parts
