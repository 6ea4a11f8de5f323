"""``skytow stability``: the loop under a delay, as a table, a plot and a verdict on a scenario.

The numbers come from ``agents.stability`` (the scalar linearisation of both strategies).
This module adds the scenario's operating point: its gain (offline ``k* T = tau_o_bar(mu)``,
online ``k_h T = tau_o(e_h)``, 1 near ``q^r``) and its loop delay: ``--delay-budget-ms``, or
the scenario's ``[control] delay_budget_ms`` where the scenario has one, or else the scenario's ``[network] latency_ms`` per hop times the wireless hops of the loop (the
offline loop has one, the measurement; the online loop two, the measurement and the planner's
command; the robots' own link is onboard). The delay's uncertainty is ``--delay-uncertainty-ms``,
or else ``[network] jitter_ms`` per hop times the hops.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from agents import stability
from orchestrator.scenario import Scenario, ScenarioError

HOPS = {"offline": 1, "online": 2}
HOP_NAMES = {"offline": "measurement", "online": "measurement + command"}
# Near q^r the online gain k_h T = tau_o(e_h) is 1 (mu(e) < 1/2 there, (25)).
ONLINE_KT = 1.0
# The plot's curves: this many steps of d/T over [0, 10] (or to past the operating point), plus
# the table's rows (the curve of the largest stable kT has corners there).
CURVE_STEPS = 200
TABLE_HEADERS = {"none": "no prediction", "predict": "prediction, exact model",
                 "predict+-1T": "prediction, true d in d +- T"}


@dataclass(frozen=True)
class OperatingPoint:
    """One strategy of a scenario as the stability analysis sees it (delays in s)."""

    strategy: str
    kt: float
    kt_source: str
    delay_s: float
    delay_uncertainty_s: float
    verdicts: dict

    def to_dict(self) -> dict:
        return asdict(self)


def _check_option(name: str, value: float | None, *, positive: bool = False) -> None:
    if value is None:
        return
    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise ScenarioError(f"{name}: expected a finite number {'> 0' if positive else '>= 0'}, got {value}")


def delay_budget(scenario: Scenario, option_ms: float | None) -> tuple[float | None, str]:
    """The loop's delay budget in ms and where it came from: the option, else the scenario's
    ``[control] delay_budget_ms`` where the scenario has that key, else none (the delay then
    comes from the network)."""
    if option_ms is not None:
        return option_ms, f"--delay-budget-ms {option_ms:g}"
    scenario_ms = getattr(scenario.control, "delay_budget_ms", None)
    return scenario_ms, f"[control] delay_budget_ms = {scenario_ms:g}" if scenario_ms is not None else ""


def delay_source(scenario: Scenario, budget: tuple[float | None, str], delay_uncertainty_ms: float | None) -> list[str]:
    """Where the operating point's delay and its uncertainty come from: two lines."""
    network = scenario.network
    if budget[0] is not None:
        delay = f"loop delay d: {budget[1]} (the loop's delay budget), both strategies"
    else:
        delay = (f"loop delay d: [network] latency_ms = {network.latency_ms:g} ms per hop x the loop's wireless hops "
                 f"(offline 1: {HOP_NAMES['offline']}; online 2: {HOP_NAMES['online']}); --delay-budget-ms sets it")
    if delay_uncertainty_ms is not None:
        spread = f"uncertainty of d: --delay-uncertainty-ms {delay_uncertainty_ms:g}"
    else:
        spread = (f"uncertainty of d: [network] jitter_ms = {network.jitter_ms:g} ms per hop x the hops; "
                  "--delay-uncertainty-ms sets it")
    return [delay, spread]


def operating_points(scenario: Scenario, offline_kt: float, offline_source: str, *,
                     delay_budget_ms: float | None, delay_uncertainty_ms: float | None) -> list[OperatingPoint]:
    """The offline and online strategies of ``scenario`` with both compensations' verdicts."""
    period_s, network = scenario.control.period_s, scenario.network
    points = []
    for strategy, kt, source in (("offline", offline_kt, offline_source),
                                 ("online", ONLINE_KT, "k_h T = tau_o(e_h) (23), 1 near q^r")):
        hops = HOPS[strategy]
        delay_ms = delay_budget_ms if delay_budget_ms is not None else hops * network.latency_ms
        spread_ms = delay_uncertainty_ms if delay_uncertainty_ms is not None else hops * network.jitter_ms
        verdicts = {compensation: stability.verdict(kt, 1e-3 * delay_ms, period_s, compensation=compensation,
                                                    delay_uncertainty_s=1e-3 * spread_ms).to_dict()
                    for compensation in stability.COMPENSATIONS}
        points.append(OperatingPoint(strategy=strategy, kt=kt, kt_source=source, delay_s=1e-3 * delay_ms,
                                     delay_uncertainty_s=1e-3 * spread_ms, verdicts=verdicts))
    return points


def table_lines(rows: list[dict]) -> list[str]:
    """The delay table as printed: d/T, then per loop kT max and rho at each tabulated kT."""
    loops = [key for key in rows[0] if key != "delay_periods"]
    kts = list(rows[0][loops[0]]["rates"])
    cell = 10
    width = cell * (1 + len(kts))
    labels = ["kT max"] + [f"rho({float(kt):g})" for kt in kts]
    lines = ["d/T     " + "".join(TABLE_HEADERS.get(loop, loop).ljust(width) for loop in loops),
             "        " + "".join("".join(label.ljust(cell) for label in labels) for _ in loops),
             "------  " + "".join("".join(("-" * len(label)).ljust(cell) for label in labels) for _ in loops)]
    for row in rows:
        numbers = [value for loop in loops
                   for value in [row[loop]["kt_max"]] + [row[loop]["rates"][kt] for kt in kts]]
        lines.append(f"{row['delay_periods']:<8g}" + "".join(f"{value:<{cell}.3f}" for value in numbers))
    return [line.rstrip() for line in lines]


def curves(delays_periods: np.ndarray, kts: dict[str, float], *, progress=None) -> dict:
    """The plot's lines: per compensation the largest stable kT and the rate at each of
    ``kts`` (``{label: kT}``) at each delay."""
    result = {"delay_periods": delays_periods.tolist()}
    for count, compensation in enumerate(stability.COMPENSATIONS):
        result[compensation] = {
            "kt_max": [stability.largest_stable_kt(d, compensation=compensation) for d in delays_periods],
            "rates": {label: [stability.rate(kt, d, compensation=compensation) for d in delays_periods]
                      for label, kt in kts.items()},
        }
        if progress is not None:
            progress(count + 1, len(stability.COMPENSATIONS))
    return result


def plot(path: Path, lines: dict, rows: list[dict], points: list[OperatingPoint], *, title: str) -> Path:
    """Two panels against d/T: the largest stable kT, and the rate at each strategy's kT; with
    and without prediction, the table's uncertain-delay rows as markers, the operating points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from orchestrator.plots import STRATEGY_STYLE

    delays = np.asarray(lines["delay_periods"])
    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 4.8), layout="constrained")
    left.plot(delays, lines["none"]["kt_max"], color="k", label="no prediction (commands applied on arrival)")
    left.plot(delays, lines["predict"]["kt_max"], color="tab:green", linestyle="--", label="prediction, exact model")
    table_delays = [row["delay_periods"] for row in rows]
    left.plot(table_delays, [row["predict+-1T"]["kt_max"] for row in rows], color="tab:green", linestyle=":",
              marker="^", markersize=4, label="prediction, true delay in d +- T (worst; at the table's delays)")
    for point in points:
        style = STRATEGY_STYLE[point.strategy]
        d = point.delay_s / point.verdicts["none"]["period_s"]
        left.plot([d], [point.kt], linestyle="none", marker=style["marker"], markersize=9, color=style["color"],
                  label=f"{point.strategy}: kT = {point.kt:.3g}, d = {d:.3g} T")
    xlim = (-0.02 * delays[-1], delays[-1])
    left.set(xlabel="loop delay d / T", ylabel="largest stable kT", ylim=(0, 4.3), xlim=xlim,
             title="stable below the curve")
    right.axhline(1.0, color="0.5", linewidth=0.8)
    for point in points:
        style = STRATEGY_STYLE[point.strategy]
        label = f"kT = {point.kt:.3g} ({point.strategy})"
        right.plot(delays, lines["none"]["rates"][point.strategy], color=style["color"],
                   label=f"{label}, no prediction")
        right.plot(delays, lines["predict"]["rates"][point.strategy], color=style["color"], linestyle="--",
                   label=f"{label}, prediction")
        d = point.delay_s / point.verdicts["none"]["period_s"]
        for compensation, fill in (("none", style["color"]), ("predict", "white")):
            right.plot([d], [point.verdicts[compensation]["rate"]], linestyle="none", marker=style["marker"],
                       markersize=9, color=style["color"], markerfacecolor=fill)
    right.set(xlabel="loop delay d / T", ylabel="rate rho (|e| per period; < 1 converges)", ylim=(-0.03, 1.4),
              xlim=xlim, title="rate at the operating gains (markers: the operating point, open: with prediction)")
    for axis in (left, right):
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8, loc="upper right")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def stability_command(args, *, progress: Callable[[str], Callable[[int, int], None]]) -> int:
    """``skytow stability``; ``progress(label)`` gives a ``(done, total)`` callback."""
    from orchestrator import build
    from orchestrator.cli import load_scenario

    for name, value, positive in (("--delay-budget-ms", args.delay_budget_ms, False),
                                  ("--delay-uncertainty-ms", args.delay_uncertainty_ms, False),
                                  ("--period", args.period, True)):
        _check_option(name, value, positive=positive)
    scenario = load_scenario(args.scenario, {"control": {"period_s": args.period}})
    budget = delay_budget(scenario, args.delay_budget_ms)
    design = build.design_gain(scenario, progress=progress("mu_hat (19)"))
    offline_source = f"k* T = tau_o_bar(mu) (22), mu = {design.mu:.4g} ({design.source})"
    points = operating_points(scenario, design.tau_o_bar, offline_source, delay_budget_ms=budget[0],
                              delay_uncertainty_ms=args.delay_uncertainty_ms)
    rows = stability.delay_table(progress=progress("delay table"))
    last = max(stability.TABLE_DELAYS_PERIODS[-1], 1.1 * max(point.delay_s for point in points) / scenario.control.period_s)
    grid = np.union1d(np.linspace(0.0, last, CURVE_STEPS + 1), stability.TABLE_DELAYS_PERIODS)
    lines = curves(grid, {point.strategy: point.kt for point in points}, progress=progress("plot curves"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source = delay_source(scenario, budget, args.delay_uncertainty_ms)
    delays = ", ".join(f"{point.strategy} d = {1e3 * point.delay_s:g} ms" for point in points)
    title = (f"{scenario.scenario.name}, T = {1e3 * scenario.control.period_s:g} ms ({delays}): the sampled loop "
             "under a loop delay d, scalar linearisation near q^r")
    png = plot(out / "stability.png", lines, rows, points, title=title)
    result = {"scenario": scenario.scenario.name, "period_s": scenario.control.period_s, "delay_source": source,
              "table": rows, "operating_points": [point.to_dict() for point in points],
              "plot": str(png)}
    (out / "stability.json").write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result))
        return 0
    for line in report_lines(scenario, rows, points, source):
        print(line)
    print(f"wrote {png}, {out / 'stability.json'}")
    return 0


def report_lines(scenario: Scenario, rows: list[dict], points: list[OperatingPoint], source: list[str]) -> list[str]:
    lines = [
        "loop stability under a loop delay d = D T + delta (scalar linearisation of both strategies near q^r)",
        "  e_{h+1} = e_h - kT (1 - delta/T) e_{h-D} - kT (delta/T) e_{h-D-1} without prediction;",
        "  rho = contraction of |e| per period (< 1: converges), kT max = the largest stable kT",
        "",
        *table_lines(rows),
        "",
        f"operating point of {scenario.scenario.name}, T = {scenario.control.period_s:g} s",
        *(f"  {line}" for line in source),
    ]
    for point in points:
        lines.append(f"  {point.strategy:<8} kT = {point.kt:.4g}: {point.kt_source}")
        for compensation, result in point.verdicts.items():
            lines.append(f"    {compensation:<8} {result['message']}")
    return lines
