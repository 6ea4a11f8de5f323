"""The bench's child processes: started with their stderr kept, stopped, and read when they fail.

A child's stderr goes to a temporary file (not a pipe: a chatty child can never block on a
full pipe nobody reads), so that a figure that could not be measured says why in its
``detail["error"]``: :func:`why` gives the exit status and the last lines each dead or
failing child wrote (a traceback ends there).
"""

from __future__ import annotations

import os
import subprocess
import tempfile
import time

TAIL_LINES = 6


def spawn(command: list[str], *, name: str, stdout=subprocess.PIPE, text: bool = True) -> subprocess.Popen:
    """``command`` as a child called ``name``, its stdin closed, its stderr kept (:func:`stderr_tail`)."""
    log = tempfile.TemporaryFile(mode="w+b")
    child = subprocess.Popen(command, stdout=stdout, stderr=log, stdin=subprocess.DEVNULL, text=text)
    child.bench_name = name
    child.bench_log = log
    return child


def stderr_tail(child: subprocess.Popen, lines: int = TAIL_LINES) -> str:
    """The last ``lines`` lines ``child`` wrote to its stderr so far ("" if none or not kept)."""
    log = getattr(child, "bench_log", None)
    if log is None or log.closed:
        return ""
    # pread, not seek and read: the child writes through the same open file (its stderr is a
    # dup of this descriptor), so the two share one offset. A seek(0) here between two of its
    # writes made its next one land at the start, over what it wrote first ("still loading"
    # then "\n" read back as "till loading").
    fd = log.fileno()
    text = os.pread(fd, os.fstat(fd).st_size, 0).decode("utf-8", errors="replace")
    return "\n".join(text.strip().splitlines()[-lines:])


def why(children: list[subprocess.Popen], *, all_of_them: bool = False) -> str:
    """What the children that died (or, with ``all_of_them``, every child) said: for each, its
    name, its exit status and the tail of its stderr; "" when none has anything to say."""
    parts = []
    for child in children:
        code = child.poll()
        if code is None and not all_of_them:
            continue
        tail = stderr_tail(child)
        if code in (None, 0) and not tail:
            continue
        status = "still running" if code is None else f"exit status {code}"
        name = getattr(child, "bench_name", " ".join(map(str, child.args[:4])))
        parts.append(f"{name} ({status})" + (f", its stderr ends:\n{tail}" if tail else ", nothing on its stderr"))
    return "\n".join(parts)


def first_dead(children: list[subprocess.Popen]) -> subprocess.Popen | None:
    """The first child that has already exited, if any."""
    return next((child for child in children if child.poll() is not None), None)


def wait_until(ready, children: list[subprocess.Popen], timeout_s: float, what: str, poll_s: float = 0.25) -> None:
    """Call ``ready(timeout)`` (True once what we wait for is there) until it is, raising a
    RuntimeError at once if a child dies meanwhile, or after ``timeout_s``, either way with
    what the children said (:func:`why`)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if ready(poll_s):
            return
        dead = first_dead(children)
        if dead is not None:
            raise RuntimeError(f"{what}: {dead.bench_name} exited before it came up\n{why(children)}")
        if time.monotonic() >= deadline:
            said = why(children, all_of_them=True)
            raise RuntimeError(f"{what}: not up in {timeout_s:.0f} s" + (f"\n{said}" if said else ""))


def stop_all(children: list[subprocess.Popen]) -> None:
    """SIGTERM each child still running, then SIGKILL any that has not gone within 5 s."""
    for child in children:
        if child.poll() is None:
            child.terminate()
    for child in children:
        try:
            child.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def close_logs(children: list[subprocess.Popen]) -> None:
    for child in children:
        log = getattr(child, "bench_log", None)
        if log is not None:
            log.close()
