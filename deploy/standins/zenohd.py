#!/usr/bin/env python
"""A stand-in for the ``zenohd`` of the ``eclipse/zenoh`` image: ``/zenohd -c CONFIG.json5``.

Opens one Zenoh session with that configuration (``mode: "router"`` in skytow's), so it routes
for its clients and enforces the configuration's ``transport.auth`` and ``access_control``, and
holds it until SIGTERM or SIGINT. Only ``-c`` is understood; anything else is an error.
"""

import signal
import sys
import threading

import zenoh
from importlib.metadata import version


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("-c", "--config"):
        print("zenohd (skytow stand-in): usage: /zenohd -c CONFIG.json5", file=sys.stderr)
        return 2
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    zenoh.init_log_from_env_or("error")
    config = zenoh.Config.from_file(argv[1])
    with zenoh.open(config) as session:
        print(f"zenohd (skytow stand-in, zenoh {version('eclipse-zenoh')}): "
              f"zid {session.zid()}, config {argv[1]}", flush=True)
        while not stop.wait(1.0):
            pass
    print("zenohd (skytow stand-in): stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
