"""Control-plane messages between the clock owner (the orchestrator) and the nodes.

They travel on ``skytow/<run>/clock/...`` and ``skytow/<run>/ctl/...`` as msgpack maps with
``v`` and ``kind``, like the data messages, and are validated on decode the same way: a
malformed control message raises :class:`transport.codec.CodecError` and is ignored.

``v`` is the control plane's own version, :data:`CONTROL_VERSION`, apart from the data
messages' :data:`transport.codec.SCHEMA_VERSION`: the clock protocol can change while the
data stays the same. Version 2 added ``done.data``, ``done.t_s`` and ``grant.until_s``. A
message of another version is refused with an error that names both versions, so an
orchestrator and nodes from different builds say what is wrong instead of timing out in
silence.

=========  ===========================  ===================================================
kind       key                          fields
=========  ===========================  ===================================================
grant      ``clock/grant/<node>``       ``step`` int, ``t_s`` float, ``work`` map node ->
                                        list of message keys ``[stream, sender, seq,
                                        deliver_s]`` the node must apply at ``t_s`` (only
                                        ``<node>``'s entry: each granted node gets its own),
                                        ``until_s`` float or nil: a lone node's horizon
                                        (:class:`transport.runner.Scheduler`)
done       ``clock/done/<node>``        ``node``, ``step``, ``sent`` list of message keys,
                                        ``data`` the wire bytes of each (same order),
                                        ``t_s`` the last instant stepped (past the
                                        grant's under a horizon), ``next_wakeup_s``
                                        float or nil
start      ``ctl/start``                ``t0_unix_s`` float: wall-clock runs' time origin
stop       ``ctl/stop``                 (none): publish ``final`` and exit
final      ``ctl/final/<node>``         ``node``, ``counters`` map (the node's statistics)
=========  ===========================  ===================================================
"""

from __future__ import annotations

import math
from typing import Any

import msgpack

from skytow.transport.codec import MAX_MESSAGE_BYTES, CodecError

# The control plane's version (module docstring); bump it with any change of its fields.
CONTROL_VERSION = 2
# The keys of the table above that belong to one node, below ``skytow/<run>/`` ({node}: its name).
GRANT_KEY = "clock/grant/{node}"
DONE_KEY = "clock/done/{node}"
FINAL_KEY = "ctl/final/{node}"
CONTROL_KINDS = ("grant", "done", "start", "stop", "final")
# A grant lists every message due at one instant; bounded so garbage cannot exhaust memory.
MAX_CONTROL_BYTES = 16 * MAX_MESSAGE_BYTES


def pack(kind: str, **fields: Any) -> bytes:
    return msgpack.packb({"v": CONTROL_VERSION, "kind": kind, **fields}, use_bin_type=True)


def _key(path: str, value: Any) -> tuple[str, str, int, float]:
    if (not isinstance(value, (list, tuple)) or len(value) != 4 or not isinstance(value[0], str)
            or not isinstance(value[1], str) or not isinstance(value[2], int) or isinstance(value[2], bool)
            or not isinstance(value[3], (int, float)) or not math.isfinite(value[3])):
        raise CodecError("shape", f"{path}: expected [stream, sender, seq, deliver_s], got {value!r}")
    return (value[0], value[1], int(value[2]), float(value[3]))


def _number(path: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CodecError("type", f"{path}: expected a finite number, got {value!r}")
    return float(value)


def unpack(data: bytes) -> dict[str, Any]:
    """Decode and validate one control message; raises only CodecError."""
    if len(data) > MAX_CONTROL_BYTES:
        raise CodecError("malformed", f"control: {len(data)} bytes is more than {MAX_CONTROL_BYTES}")
    try:
        message = msgpack.unpackb(bytes(data), raw=False)
    except Exception as error:
        raise CodecError("malformed", f"control: not msgpack ({error})") from None
    if not isinstance(message, dict):
        raise CodecError("malformed", f"control: expected a map, got {type(message).__name__}")
    version = message.get("v")
    if type(version) is not int or version != CONTROL_VERSION:
        raise CodecError("version", f"control: version {version!r}, this build speaks {CONTROL_VERSION}: run the "
                                    "orchestrator and every node from the same skytow (compose: rebuild the image; "
                                    "nodes on other hosts: install this version there)")
    kind = message.get("kind")
    if kind not in CONTROL_KINDS:
        raise CodecError("kind", f"control: expected kind in {CONTROL_KINDS}, got {kind!r}")
    try:
        if kind == "grant":
            message["t_s"] = _number("grant.t_s", message["t_s"])
            work = message["work"]
            if not isinstance(work, dict):
                raise CodecError("type", "grant.work: expected a map")
            message["work"] = {node: [_key(f"grant.work.{node}", key) for key in keys] for node, keys in work.items()}
            until = message.get("until_s")
            message["until_s"] = None if until is None else _number("grant.until_s", until)
        elif kind == "done":
            message["sent"] = [_key("done.sent", key) for key in message["sent"]]
            data = message["data"]
            if (not isinstance(data, list) or len(data) != len(message["sent"])
                    or not all(isinstance(item, bytes) and len(item) <= MAX_MESSAGE_BYTES for item in data)):
                raise CodecError("shape", f"done.data: expected {len(message['sent'])} byte strings of at most "
                                          f"{MAX_MESSAGE_BYTES} bytes, one per sent key")
            message["t_s"] = _number("done.t_s", message["t_s"])
            wake = message["next_wakeup_s"]
            message["next_wakeup_s"] = None if wake is None else _number("done.next_wakeup_s", wake)
        elif kind == "start":
            message["t0_unix_s"] = _number("start.t0_unix_s", message["t0_unix_s"])
    except (KeyError, TypeError, AttributeError) as error:
        raise CodecError("field", f"control {kind}: missing or malformed field ({error})") from None
    return message
