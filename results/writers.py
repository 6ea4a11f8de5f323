"""Every file a run, a simulation or a sweep leaves that is a table or a JSON document: the
writers are here, at the edge, and take the typed results (:mod:`results.run_result`) or the
rows the reports build; nothing below ``results/`` writes JSON or CSV.

- :func:`write_json`: one JSON document (``summary.json``, ``trace.json``, ``sweep.json``, ``plan.json``);
- :func:`write_summary`: a run's ``summary.json``, from its :class:`results.run_result.RunResult`;
- :func:`write_trace_csv`: a strategy's ``trace-<strategy>.csv`` (or ``skytow simulate``'s ``trace.csv``);
- :func:`write_rows_csv`: rows of fixed columns (a sweep's ``sweep.csv``);
- :func:`write_scenario`: a resolved scenario (``scenario.json``, a sweep's cells and base);
- :class:`JsonLines`: a journal of one JSON object a line (a sweep's ``rows.jsonl``).
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path


def write_json(path: Path, data) -> None:
    Path(path).write_text(json.dumps(data, indent=2, allow_nan=False))


class JsonLines:
    """A file of one JSON object a line, appended to: each line written and flushed to disk the
    moment it is added (a crash loses at most the line being written: a sweep's journal)."""

    def __init__(self, path: Path):
        self.handle = open(path, "a", encoding="utf-8")

    def add(self, data) -> None:
        self.handle.write(json.dumps(data, allow_nan=False) + "\n")
        self.handle.flush()
        os.fsync(self.handle.fileno())

    def close(self) -> None:
        self.handle.close()


def write_summary(run_dir: Path, result) -> Path:
    """``run_dir/summary.json``: the run's :meth:`RunResult.to_dict`, what ``skytow run --json`` prints."""
    path = Path(run_dir) / "summary.json"
    write_json(path, result.to_dict())
    return path


def write_rows_csv(path: Path, rows: list[dict], columns: tuple[str, ...]) -> None:
    """One line per row in ``columns``' order: None as an empty cell, a float as its ``repr``
    (every digit, so it reads back to the same number)."""
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row[k] is None else repr(row[k]) if isinstance(row[k], float) else row[k])
                             for k in columns})


def write_trace_csv(trace, path: Path, *, dynamic: dict | None = None) -> None:
    """A :class:`system.trace.Trace` as one row per sample. With the dynamic plant's report
    (``dynamic``, the plant's ``stats()["dynamic"]``) the row also has the six tensions (N), the
    thrusts (N), which robots were saturated at the sample and ``|q - q_kin|``."""
    names = list(trace.q_names)
    extra = [] if dynamic is None else [
        *[f"tension_{j}_n" for j in range(1, 7)], *[f"thrust_{i}_{a}_n" for i in (1, 2, 3) for a in "xyz"],
        *[f"saturated_{i}" for i in (1, 2, 3)], "kinematic_distance"]
    if trace.reference is not None:
        extra = [*extra, *[f"qd_{n}" for n in names]]
    if trace.p is not None:  # its system keeps p (System.trace_keeps_p): the robots' coordinates (cable lengths) too
        extra = [*extra, *[f"p_{i}" for i in range(1, len(trace.p[0]) + 1)]]
    with_reference = trace.reference is not None
    header = ["h", "t_s", "error_norm", "gain_per_s", *[f"q_{n}" for n in names], *trace.u_names, *extra]
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for h, (t, q, error) in enumerate(zip(trace.t_s, trace.q, trace.error_norm)):
            gain = trace.gain_per_s[h] if h < len(trace.gain_per_s) else None
            u = trace.u[h] if h < len(trace.u) else [math.nan] * len(trace.u_names)
            writer.writerow([h, repr(t), repr(error), "" if gain is None else repr(gain),
                             *map(repr, q), *map(repr, u), *_dynamic_cells(dynamic, h),
                             *(map(repr, trace.reference[h]) if with_reference else ()),
                             *(map(repr, trace.p[h]) if trace.p is not None else ())])


def _dynamic_cells(dynamic: dict | None, h: int) -> list[str]:
    if dynamic is None:
        return []
    if h >= len(dynamic["tensions_n"]):
        return [""] * 19
    distance = dynamic["kinematic_distance"][h]
    return [*map(repr, dynamic["tensions_n"][h]), *map(repr, dynamic["thrust_n"][h]),
            *(str(int(x)) for x in dynamic["saturated"][h]), "" if distance is None else repr(distance)]


def write_scenario(path: Path, scenario) -> Path:
    """A resolved :class:`system.scenario.Scenario` as JSON (a run's ``scenario.json``, a sweep's
    cells): what a node process loads, and what ``skytow run`` and ``sweep --resume`` read back."""
    Path(path).write_text(scenario.to_json())
    return Path(path)
