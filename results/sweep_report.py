"""A sweep's report: its rows (one per run, from the run's :class:`results.run_result.RunResult`),
the statistics of a cell over its seeds, and the tables ``skytow sweep`` prints; the heatmaps
are :mod:`results.sweep_heatmaps`, the files :mod:`results.writers`.

The report reads the plan's axes (``latencies_ms``, ``losses``, ``loss_models``, ``holds``,
``compensations``, ``seeds``, ``strategies``, ``blocks()``: :class:`orchestrator.sweep_plan.SweepAxes`)
and a row's cell (``latency_ms``, ``loss``, ``loss_model``, ``hold``, ``compensation``, ``seed``)
by their attributes.
"""

from __future__ import annotations

import math
from pathlib import Path

from skytow.results import writers
from skytow.results.report import fmt, text_table
from skytow.results.run_result import StrategyReport
from skytow.system.scenario import HOLD_POLICIES

# The columns of sweep.csv, and the keys every row of --json has (in this order).
ROW_KEYS = (
    "strategy", "latency_ms", "loss", "loss_model", "hold", "compensation", "seed", "status",
    "error_0", "final_error", "time_to_1e-6_s", "max_error", "left_ball", "outside_radius", "converged",
    "sent", "lost", "late", "duplicated", "commands_lost", "commands_applied", "watchdog_stops",
    "fallback_commands", "delay_budget_ms", "late_inputs", "filled_in", "diverged_after_s", "wall_s", "run_dir",
    "error",
)


def in_block(row: dict, block: tuple[str, str, str]) -> bool:
    return (row["loss_model"], row["hold"], row.get("compensation", "none")) == block


# -- a row ------------------------------------------------------------------------------------------
def row_of(cell, strategy: str, report: StrategyReport | None, *, radius: float, run_dir: str | None,
         error: str | None) -> dict:
    """One row from a strategy's report in its run's :class:`RunResult`."""
    row = dict.fromkeys(ROW_KEYS)
    row.update(strategy=strategy, latency_ms=cell.latency_ms, loss=cell.loss, loss_model=cell.loss_model,
               hold=cell.hold, compensation=cell.compensation, seed=cell.seed, run_dir=run_dir,
               status="failed" if report is None else "ok",
               error=error)
    if report is None:
        return row
    # The plant's only error event: the cables could not follow the robots (inverse kinematics
    # failed), so it stopped them. The load has left the workspace: the run diverged.
    failure = next((e for e in report.events if e["node"] == "plant" and e["level"] == "error"), None)
    if failure is not None:
        row.update(status="diverged", diverged_after_s=failure["t_s"], error=failure["text"])
    samples, planner = report.samples, report.planner_commands
    agents = list(report.agents.values())
    row.update({
        "error_0": report.error_norm[0], "final_error": report.final_error,
        "time_to_1e-6_s": report.time_to_converge_s, "max_error": report.max_error,
        "left_ball": report.left_ball, "outside_radius": report.max_error > radius,
        "converged": report.converged, "sent": samples.sent, "lost": samples.lost,
        "late": samples.late, "duplicated": samples.duplicated,
        "commands_lost": planner.lost if planner else None,
        "commands_applied": report.commands_applied,
        "watchdog_stops": sum(a.get("watchdog_stops", 0) for a in agents),
        "fallback_commands": sum(a.get("fallback_commands", 0) for a in agents),
        "wall_s": report.wall_s,
    })
    compensation = report.compensation
    if compensation:
        row.update(delay_budget_ms=compensation["delay_budget_ms"], late_inputs=compensation["late"],
                   filled_in=compensation["filled_in"])
    return row


def write_csv(path: Path, rows: list[dict]) -> None:
    """``sweep.csv``: the rows in :data:`ROW_KEYS`' order."""
    writers.write_rows_csv(path, rows, ROW_KEYS)


# -- the tables ---------------------------------------------------------------------------------
def cell_table(rows: list[dict]) -> str:
    """One line per row: what ``skytow sweep`` prints for a (loss model, hold) block."""
    header = ["strategy", "latency", "loss", "seed", "final |e|", "t(|e|<1e-6)", "max |e|", "left ball",
              "converged", "lost/sent", "late", "stops"]
    lines = []
    for row in rows:
        if row["status"] == "failed":
            lines.append([row["strategy"], f"{row['latency_ms']:g} ms", f"{row['loss']:g}", str(row["seed"]),
                          "FAILED", "-", "-", "-", "-", "-", "-", "-"])
            continue
        diverged = row["status"] == "diverged"
        lines.append([row["strategy"], f"{row['latency_ms']:g} ms", f"{row['loss']:g}", str(row["seed"]),
                      f"DIVERGED {row['diverged_after_s']:.2f} s" if diverged else f"{row['final_error']:.3g}",
                      fmt(row["time_to_1e-6_s"], ".2f") + ("" if row["time_to_1e-6_s"] is None else " s"),
                      f"{row['max_error']:.3g}",
                      "yes" if row["left_ball"] else "no", "yes" if row["converged"] else "no",
                      f"{row['lost']}/{row['sent']}", str(row["late"]), str(row["watchdog_stops"])])
    return text_table(header, lines)


def grid_table(rows: list[dict], strategy: str, axes) -> str:
    """Latency down, loss across: the time to ``|e| < 1e-6``, else ``never (|e|)``; of the one
    seed, or with several the median [q25, q75] and how many converged (:func:`stats_text`)."""
    what = "t(|e|<1e-6)" if len(axes.seeds) == 1 else "median t(|e|<1e-6) [IQR] converged"
    header = [f"{strategy}: {what}"] + [f"loss {p:g}" for p in axes.losses]
    lines = []
    for latency in axes.latencies_ms:
        line = [f"latency {latency:g} ms"]
        for loss in axes.losses:
            cell = [r for r in rows if r["strategy"] == strategy and r["latency_ms"] == latency and r["loss"] == loss]
            line.append(stats_text(cell_stats(cell)) if len(cell) > 1 else _grid_text(cell))
        lines.append(line)
    return text_table(header, lines)


def _grid_text(cell_rows: list[dict]) -> str:
    if not cell_rows or any(r["status"] == "failed" for r in cell_rows):
        return "FAILED"
    worst = _worst(cell_rows)
    if worst["status"] == "diverged":
        return f"DIVERGED ({worst['diverged_after_s']:.2f} s)"
    if worst["time_to_1e-6_s"] is None:
        return f"never ({worst['final_error']:.1e})"
    return f"{worst['time_to_1e-6_s']:.2f} s"


def _worst(cell_rows: list[dict]) -> dict:
    """The seed that did worst: diverged, then never converged, then slow; then final ``|e|``."""
    return max(cell_rows, key=_badness)


def _badness(row: dict) -> tuple:
    diverged = row["status"] == "diverged"
    never = diverged or row["time_to_1e-6_s"] is None
    return (diverged, never, 0.0 if never else row["time_to_1e-6_s"],
            -row["diverged_after_s"] if diverged else row["final_error"])


def pair_table(rows: list[dict], axes, axis: str, values: tuple[str, str]) -> str:
    """The two values of ``axis`` (``hold``: period, last; ``compensation``: none, predict)
    side by side, cell by cell (worst seed), per loss model and strategy."""
    a, b = values
    header = ["loss model", "strategy", "latency", "loss", f"t {a}", f"t {b}", f"final {a}", f"final {b}",
              f"max {a}", f"max {b}", "better"]
    lines = []
    for model in axes.loss_models:
        for strategy in axes.strategies:
            for latency in axes.latencies_ms:
                for loss in axes.losses:
                    pair = {}
                    for value in values:
                        cell = [r for r in rows if (r["loss_model"], r["strategy"], r["latency_ms"], r["loss"],
                                                    r.get(axis, "none")) == (model, strategy, latency, loss, value)]
                        if not cell or any(r["status"] == "failed" for r in cell):
                            break
                        pair[value] = _worst(cell)
                    if len(pair) != 2:
                        continue
                    p, q = pair[a], pair[b]
                    lines.append([model, strategy, f"{latency:g} ms", f"{loss:g}",
                                  fmt(p["time_to_1e-6_s"], ".2f"), fmt(q["time_to_1e-6_s"], ".2f"),
                                  _final_text(p), _final_text(q), _max_text(p), _max_text(q), _faster(p, q, values)])
    return text_table(header, lines) if lines else ""


def _final_text(row: dict) -> str:
    return "diverged" if row["status"] == "diverged" else f"{row['final_error']:.2g}"


def _max_text(row: dict) -> str:
    return f"{row['max_error']:.3g}"


# Final errors closer than this (relative) count as a tie when neither reached 1e-6 sooner.
TIE_RELATIVE = 0.05
# Final errors both below this are rounding (|q^r| is about 1.9): a tie whatever their ratio.
ROUNDING_ERROR = 1e-12


def _faster(first: dict, second: dict, names: tuple[str, str] = HOLD_POLICIES) -> str:
    """Which of the pair did better: sooner below 1e-6 (or not diverged, or converged at all),
    else a clearly smaller final ``|e|``."""
    a, b = _badness(first), _badness(second)
    if a[:3] == b[:3]:
        rounding = max(a[3], b[3]) < ROUNDING_ERROR  # both at the reference to float precision
        if a[0] or rounding or abs(a[3] - b[3]) <= TIE_RELATIVE * max(abs(a[3]), abs(b[3])):
            return "same"
    return names[0] if a < b else names[1]


# -- seeds as statistics -------------------------------------------------------------------------
# The spread of a cell over its seeds: the interquartile range, q25 and q75 (numpy's default,
# linear, definition of a quantile). A run that never reached 1e-6 counts as an infinite time,
# and a diverged one as an infinite time and an infinite final |e|, so the median says "never"
# or "diverged" exactly when more than half the seeds did.
SPREAD_QUANTILES = (0.25, 0.5, 0.75)


def quantile(values: list[float], q: float) -> float:
    """The ``q`` quantile of ``values`` (``numpy.quantile``'s linear rule), where ``inf`` may
    appear: interpolating towards an ``inf`` neighbour is ``inf``, landing on a finite one is not."""
    ordered = sorted(values)
    if not ordered:
        raise ValueError("quantile of no values")
    position = q * (len(ordered) - 1)
    low = math.floor(position)
    fraction = position - low
    if fraction == 0.0 or low + 1 >= len(ordered):
        return ordered[low]
    a, b = ordered[low], ordered[low + 1]
    if math.isinf(b):
        return b
    return a + (b - a) * fraction


def _time_value(row: dict) -> float:
    if row["status"] == "diverged" or row["time_to_1e-6_s"] is None:
        return math.inf
    return row["time_to_1e-6_s"]


def _final_value(row: dict) -> float:
    return math.inf if row["status"] == "diverged" else row["final_error"]


def _finite(value: float) -> float | None:
    return None if math.isinf(value) else value


def cell_stats(cell_rows: list[dict]) -> dict:
    """One cell's seeds as statistics: the median and quartiles of the time to ``|e| < 1e-6``
    and of the final ``|e|`` (``None``: never, or diverged), the fractions that converged
    (final ``|e| < 1e-6``) and diverged, how many failed, and the worst seed's row."""
    runs = [r for r in cell_rows if r["status"] != "failed"]
    first = cell_rows[0]
    stats = {key: first[key] for key in ("strategy", "latency_ms", "loss", "loss_model", "hold", "compensation")}
    stats.update(seeds=len(cell_rows), failed=len(cell_rows) - len(runs))
    if not runs:
        return stats | {"runs": 0}
    times, finals = [_time_value(r) for r in runs], [_final_value(r) for r in runs]
    t25, t50, t75 = (_finite(quantile(times, q)) for q in SPREAD_QUANTILES)
    f25, f50, f75 = (_finite(quantile(finals, q)) for q in SPREAD_QUANTILES)
    worst = _worst(runs)
    return stats | {
        "runs": len(runs), "time_median_s": t50, "time_q25_s": t25, "time_q75_s": t75,
        "final_median": f50, "final_q25": f25, "final_q75": f75,
        "converged_fraction": sum(bool(r["converged"]) and r["status"] != "diverged" for r in runs) / len(runs),
        "diverged_fraction": sum(r["status"] == "diverged" for r in runs) / len(runs),
        "reached_fraction": sum(not math.isinf(t) for t in times) / len(runs),
        "worst_seed": worst["seed"], "worst": _grid_text([worst]),
    }


def all_cell_stats(rows: list[dict], axes) -> list[dict]:
    """:func:`cell_stats` of every (strategy, cell) of the grid that has rows, in the grid's order."""
    out = []
    for model, hold, compensation in axes.blocks():
        for strategy in axes.strategies:
            for latency in axes.latencies_ms:
                for loss in axes.losses:
                    cell = [r for r in rows if r["strategy"] == strategy and r["latency_ms"] == latency
                            and r["loss"] == loss and in_block(r, (model, hold, compensation))]
                    if cell:
                        out.append(cell_stats(cell))
    return out


def _seconds(value: float | None) -> str:
    return "never" if value is None else f"{value:.2f}"


def _error(value: float | None) -> str:
    return "diverged" if value is None else f"{value:.1e}"


def _fraction(value: float, runs: int) -> str:
    return f"{round(value * runs)}/{runs}"


def stats_text(stats: dict) -> str:
    """What a grid cell says with several seeds: the median time to ``1e-6`` and its IQR, or
    ``never`` / ``DIVERGED`` with the median final ``|e|``; then how many converged."""
    if not stats["runs"] or stats["failed"]:
        return "FAILED" if not stats["runs"] else f"{stats['failed']} FAILED"
    runs = stats["runs"]
    if stats["time_median_s"] is not None:
        text = (f"{stats['time_median_s']:.2f} s [{stats['time_q25_s']:.2f}, {_seconds(stats['time_q75_s'])}]")
    elif stats["final_median"] is None:
        text = f"DIVERGED ({_fraction(stats['diverged_fraction'], runs)})"
    else:
        text = f"never ({stats['final_median']:.1e})"
    return f"{text} {_fraction(stats['converged_fraction'], runs)}"


def stats_table(rows: list[dict], axes) -> str:
    """One line per (strategy, cell) of a block, over its seeds: the median and IQR of the time
    to ``|e| < 1e-6`` and of the final ``|e|``, the converged and diverged fractions, the worst seed."""
    header = ["strategy", "latency", "loss", "seeds", "t(|e|<1e-6) median", "t IQR", "final |e| median",
              "final IQR", "converged", "diverged", "worst seed"]
    lines = []
    for stats in all_cell_stats(rows, axes):
        head = [stats["strategy"], f"{stats['latency_ms']:g} ms", f"{stats['loss']:g}", str(stats["seeds"])]
        if not stats["runs"]:
            lines.append(head + ["FAILED"] + ["-"] * 6)
            continue
        runs = stats["runs"]
        lines.append(head + [
            _seconds(stats["time_median_s"]) + ("" if stats["time_median_s"] is None else " s"),
            f"{_seconds(stats['time_q25_s'])}-{_seconds(stats['time_q75_s'])}",
            _error(stats["final_median"]), f"{_error(stats['final_q25'])}-{_error(stats['final_q75'])}",
            _fraction(stats["converged_fraction"], runs), _fraction(stats["diverged_fraction"], runs),
            f"{stats['worst_seed']}: {stats['worst']}" + (f" ({stats['failed']} failed)" if stats["failed"] else ""),
        ])
    return text_table(header, lines)
