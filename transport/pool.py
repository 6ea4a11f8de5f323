"""A node process that serves the parts of a job in turn (``skytow node KIND --pool``).

Starting a node costs far more than running it (the imports of numpy, scipy and Zenoh), so
the orchestrator of a job (``skytow run``, a sweep's worker) starts each node kind once and
hands it part after part (one strategy of one scenario, or a sweep cell) over the process's
stdin, one JSON object a line:

    {"part": "<run id of the part>", "scenario": "<resolved scenario file>", "strategy": "online",
     "clock": "sim", "connect": "tcp/127.0.0.1:PORT", "gain_per_s": 25.2, "incarnation": 0,
     "env": {"SKYTOW_ZENOH_USER": ..., "SKYTOW_ZENOH_PASSWORD": ...}, "log": "<part>/logs/<node>.log"}

For each part the process points its stdout and stderr (Zenoh's log too) at the part's log,
builds everything of the part afresh (the behaviour, its links, a new Zenoh session with the
part's credentials) and runs it exactly as a node started for that part alone would
(:meth:`transport.process.NodeProcess.run`, until ``ctl/stop``). It then closes the session,
lets go of the part's objects and says so on its original stdout:

    {"part": "<run id>", "status": 0}

Nothing of a part survives into the next but the imported modules and their read-only
caches: the trace of a part does not depend on what the process ran before.

A part that does not end by ``ctl/stop`` ends the process, with the status a node started
for that part alone would have had (1 when a message it was told to apply never came, 2
when it could not join the network or its part is unreadable), so the orchestrator sees
that death in the part it happened in and starts a fresh process for the next. SIGTERM,
SIGINT and the end of stdin (the orchestrator has gone, or is done) end it with status 0.
"""

from __future__ import annotations

import gc
import json
import os
import signal
import sys
from typing import Callable

from skytow.transport.process import NodeProcess, _raise_stop, _Stop

# What a part's command must carry (module docstring).
PART_FIELDS = ("part", "scenario", "strategy", "clock", "connect", "gain_per_s", "incarnation", "env", "log")
EXIT_BAD_PART = 2


class PartError(ValueError):
    """A part's command that cannot be served; the message names what was wrong."""


def parse_part(line: str) -> dict:
    """One command line -> the part's dict, or :class:`PartError` naming what was wrong."""
    try:
        part = json.loads(line)
    except ValueError as error:
        raise PartError(f"a part's command is not JSON: {error}") from None
    if not isinstance(part, dict):
        raise PartError(f"a part's command: expected a JSON object, got {type(part).__name__}")
    missing = [name for name in PART_FIELDS if name not in part]
    if missing:
        raise PartError(f"a part's command lacks {', '.join(missing)}; it needs {', '.join(PART_FIELDS)}")
    if not isinstance(part["env"], dict) or not all(isinstance(v, str) for v in part["env"].values()):
        raise PartError("a part's command: 'env' must map names to strings")
    return part


def _point_output_at(path: str) -> None:
    """stdout and stderr (file descriptors 1 and 2, Zenoh's Rust log included) to ``path``."""
    sys.stdout.flush()
    sys.stderr.flush()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.dup2(fd, 1)
        os.dup2(fd, 2)
    finally:
        os.close(fd)


def serve_parts(name: str, make_process: Callable[[dict], NodeProcess], *, commands=None) -> int:
    """The pooled node's life (module docstring); its exit status.

    ``make_process(part)`` builds the part's :class:`NodeProcess`; a part it cannot build
    (an unreadable scenario, say) is reported in the part's log and ends the process (2)."""
    commands = commands if commands is not None else sys.stdin
    # Replies go to the stdout we were started with; fds 1 and 2 follow each part's log.
    replies = os.fdopen(os.dup(1), "w", buffering=1)
    signal.signal(signal.SIGTERM, _raise_stop)
    signal.signal(signal.SIGINT, _raise_stop)
    try:
        while True:
            line = commands.readline()
            if not line:
                return 0  # the orchestrator closed our stdin
            try:
                part = parse_part(line)
            except PartError as error:
                # Our orchestrator wrote it: say so, and wait for a part we can serve.
                print(f"{name}: {error}", file=sys.stderr, flush=True)
                replies.write(json.dumps({"part": None, "error": str(error)}) + "\n")
                continue
            _point_output_at(part["log"])
            try:
                node = make_process(part)
            except Exception as error:  # noqa: BLE001 - any part we cannot build ends the process, said
                print(f"{name}: part {part['part']}: cannot build it: {type(error).__name__}: {error}",
                      file=sys.stderr, flush=True)
                return EXIT_BAD_PART
            status = node.run()
            if node.interrupted or status != 0:
                return status
            del node
            # The part's objects that start-up froze (process.settle_heap) go back to the
            # collector, so the next part's settle_heap frees them.
            gc.unfreeze()
            gc.collect()
            replies.write(json.dumps({"part": part["part"], "status": status}) + "\n")
    except _Stop:
        return 0
    except BrokenPipeError:
        return 0  # the orchestrator has gone while we answered
