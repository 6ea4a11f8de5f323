"""The two kinds of mistake a user can make. Each ends a command with one line on stderr that
says what was wrong and how to fix it, and exit status 2 (README, "Exit status"), and each is
caught by name where a command ends:

- :class:`UsageError`: the command line's: a flag's value (``--q0``, ``--jobs``, ``--fault``),
  two flags that do not go together, a folder or id given that is not what it should be, a
  tool the command needs that is missing;
- :class:`system.scenario.ScenarioError`: a scenario's own: its file (not TOML, an unknown
  table or key, a value out of range) or its content as loaded (a path the load cannot
  follow); the message names the file.

A flag that overrides a scenario's table is checked where the table is, so a bad
``--latency-ms`` is a :class:`ScenarioError` naming ``overrides``, as it always was.
"""

from __future__ import annotations

# The exit status of both kinds (cli.main).
EXIT_USAGE = 2


class UsageError(Exception):
    """A mistake on the command line (not in a scenario file): exit status 2, one line."""
