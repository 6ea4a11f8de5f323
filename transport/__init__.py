"""skytow's shared transport: wire codec, link impairments, Zenoh sessions.

- :mod:`transport.codec`: versioned msgpack messages (the wire-format table), validation,
  stale/duplicate filtering, reject counters. Pure.
- :mod:`transport.link`: the wireless-link model (latency, jitter, loss, duplication),
  every draw a pure function of ``(seed, link, seq)``. Pure.
- :mod:`transport.session`: Zenoh configuration, liveliness and shutdown helpers. Zenoh is
  imported by the modules that talk to the bus and by nothing else: here
  :mod:`transport.session`, :mod:`transport.process` (a node's bus loop) and
  :mod:`transport.access` (its configuration objects); above, :mod:`nodes.service`,
  :mod:`nodes.ros2_bridge` (the ROS 2 bridge's two sessions), :mod:`orchestrator.run`, :mod:`orchestrator.external` and the bench's bus measurements. The
  codec, the link model, the runner, the stream graph, the behaviours and ``system/`` never pull
  it in (``tests/test_architecture.py`` holds both).

It knows no scenario: nothing here imports ``system/`` or a behaviour (a part's scenario is a
file path :mod:`transport.pool` hands on, the link model is built from a plain table).

Import from the modules themselves; this package re-exports nothing.
"""
