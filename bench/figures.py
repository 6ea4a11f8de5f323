"""One benchmark figure, and the table and JSON ``skytow bench`` prints."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Iterable

import numpy as np

from skytow.results.report import text_table


@dataclass
class Figure:
    """A measured figure against its baseline from the same invocation.

    ``value`` and ``p99`` are in ``unit`` (a median and a 99th percentile where the figure
    is a distribution); ``ratio`` compares ``value`` with ``baseline`` in the direction
    ``ratio_kind`` says; ``met`` is None where the issue sets no goal.
    """

    name: str
    title: str
    value: float | None
    unit: str
    p99: float | None = None
    baseline: float | None = None
    baseline_p99: float | None = None
    ratio: float | None = None
    ratio_kind: str = ""
    goal: str | None = None
    met: bool | None = None
    detail: dict = field(default_factory=dict)

    def as_json(self) -> dict:
        return {key: value for key, value in asdict(self).items() if key != "name"}


def percentiles(seconds: Iterable[float]) -> dict:
    """Median and 99th percentile of durations, in ms."""
    values = np.asarray(list(seconds), dtype=float) * 1e3
    if values.size == 0:
        return {"p50": None, "p99": None}
    return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99))}


def failed(name: str, title: str, unit: str, goal: str | None, reason: str) -> Figure:
    """A figure that could not be measured: no value, the goal not met, and why."""
    return Figure(name, title, None, unit, goal=goal, met=False if goal else None, detail={"error": reason})


def _number(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:.3g}" if abs(value) < 1e4 else f"{value:.0f}"


def table(figures: list[Figure]) -> str:
    """The figures as an aligned text table, one row each."""
    header = ("figure", "value", "p99", "unit", "baseline", "ratio", "goal", "met")
    rows = []
    for f in figures:
        baseline = _number(f.baseline) + (f" (p99 {_number(f.baseline_p99)})" if f.baseline_p99 is not None else "")
        ratio = f"{_number(f.ratio)} {f.ratio_kind}".strip() if f.ratio is not None else "-"
        met = "-" if f.met is None else ("yes" if f.met else "NO")
        rows.append((f.title, _number(f.value), _number(f.p99), f.unit, baseline, ratio, f.goal or "-", met))
    return text_table(header, rows)
