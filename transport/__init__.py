"""skytow's shared transport: wire codec, link impairments, Zenoh sessions.

- :mod:`transport.codec`: versioned msgpack messages (the wire-format table), validation,
  stale/duplicate filtering, reject counters. Pure.
- :mod:`transport.link`: the wireless-link model (latency, jitter, loss, duplication),
  every draw a pure function of ``(seed, link, seq)``. Pure.
- :mod:`transport.session`: Zenoh configuration, liveliness and shutdown helpers. The only
  module that imports Zenoh; its names are loaded lazily here, so ``import transport`` (and
  the pure node behaviours that use it) never pulls Zenoh in.
"""

from __future__ import annotations

import importlib
from typing import Any

from transport.codec import (
    KINDS,
    REJECT_REASONS,
    SCHEMA_VERSION,
    CodecError,
    Message,
    RejectCounter,
    SequenceFilter,
    decode,
    encode,
    make_message,
    register_kind,
    validate,
)
from transport.link import CLEAN_LINK, Draw, LinkConfigError, LinkModel, LinkSpec

_SESSION_NAMES = (
    "ROUTER_ENV",
    "LivelinessEvent",
    "LivelinessWatcher",
    "SessionConfigError",
    "ZenohEndpoints",
    "declare_liveliness_token",
    "declare_reliable_publisher",
    "free_tcp_port",
    "init_quiet_logging",
    "install_sigterm_exit",
    "loopback_endpoint",
    "make_config",
    "node_key",
    "subscribe_to_queue",
    "wait_for_matching",
)

__all__ = [
    "CLEAN_LINK",
    "KINDS",
    "REJECT_REASONS",
    "SCHEMA_VERSION",
    "CodecError",
    "Draw",
    "LinkConfigError",
    "LinkModel",
    "LinkSpec",
    "Message",
    "RejectCounter",
    "SequenceFilter",
    "decode",
    "encode",
    "make_message",
    "register_kind",
    "validate",
    *_SESSION_NAMES,
]


def __getattr__(name: str) -> Any:
    if name in _SESSION_NAMES:
        return getattr(importlib.import_module("transport.session"), name)
    raise AttributeError(f"module 'transport' has no attribute {name!r}")
