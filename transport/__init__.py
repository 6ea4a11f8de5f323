"""skytow's shared transport: wire codec, link impairments, Zenoh sessions.

- :mod:`transport.codec`: versioned msgpack messages (the wire-format table), validation,
  stale/duplicate filtering, reject counters. Pure.
- :mod:`transport.link`: the wireless-link model (latency, jitter, loss, duplication),
  every draw a pure function of ``(seed, link, seq)``. Pure.
- :mod:`transport.session`: Zenoh configuration, liveliness and shutdown helpers. The only
  module that imports Zenoh: the pure node behaviours never pull it in.

Import from the modules themselves; this package re-exports nothing.
"""
