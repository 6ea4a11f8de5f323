"""What a run and a sweep share on the command line: how long, which plant, where the results
go and how they are shown (``--periods``, ``--period``, ``--plant``, ``--out``, ``--json``,
``--quiet``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LengthAndOutput:
    """None: the scenario's own value."""

    periods: int | None = None
    period: float | None = None
    plant: str | None = None
    out: str = "runs"
    json: bool = False
    quiet: bool = False
