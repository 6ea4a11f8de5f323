"""The one progress printer: a status line on stderr that long work keeps up to date.

On a terminal the line is rewritten in place; elsewhere (a log, a pipe) it is printed as
whole lines, at most one every ``every_s`` seconds, and the final one always. Quiet prints
nothing. :class:`Progress` is the ``progress(done, total)`` callback of counted work (the
``mu_hat`` samples); ``skytow run`` and ``skytow sweep`` show their own text through
:class:`StatusLine`.
"""

from __future__ import annotations

import sys
import time

# Off a terminal, a status line at most this often (s): a log gets a few lines, not hundreds.
EVERY_S = 2.0


class StatusLine:
    def __init__(self, *, quiet: bool = False, every_s: float = EVERY_S):
        self.quiet, self.every_s = quiet, every_s
        self.tty = sys.stderr.isatty()
        self.start = time.perf_counter()
        self.last_print: float | None = None
        self.open = False  # a line rewritten in place is on the terminal, without its newline

    def elapsed_s(self) -> float:
        return time.perf_counter() - self.start

    def show(self, text: str, *, final: bool = False) -> None:
        """Show ``text``; ``final`` ends the line (and is never skipped)."""
        if self.quiet:
            return
        now = self.elapsed_s()
        if not self.tty and not final and self.last_print is not None and now - self.last_print < self.every_s:
            return
        self.last_print = now
        if self.tty:
            print("\r\033[K" + text, end="\n" if final else "", file=sys.stderr, flush=True)
            self.open = not final
        else:
            print(text, file=sys.stderr, flush=True)

    def clear(self) -> None:
        """Wipe a line left open on the terminal (before a table is printed under it)."""
        if self.open and not self.quiet:
            print("\r\033[K", end="", file=sys.stderr, flush=True)
            self.open = False


class Progress(StatusLine):
    """``label: done/total (pct%, t s)``, as a ``progress(done, total)`` callback."""

    def __init__(self, label: str, *, quiet: bool = False):
        super().__init__(quiet=quiet)
        self.label = label

    def __call__(self, done: int, total: int) -> None:
        self.show(f"{self.label}: {done}/{total} ({100 * done / max(total, 1):.0f}%, {self.elapsed_s():.1f} s)",
                  final=done >= total)
